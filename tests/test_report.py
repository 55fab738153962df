"""Tests of the report: statistics against hand-computed cases, figures and tables on a real
temporary SQLite database filled with hand-made jobs and metrics (as the worker writes them)."""

from __future__ import annotations

import io
import json
import math
from dataclasses import FrozenInstanceError
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest
from matplotlib.colors import to_hex, to_rgb
from rich.console import Console
from sqlalchemy import insert

from fa_cli import plots, records
from fa_cli.config import JobConfig, NoiseConfig
from fa_cli.presets import ANT, LUNAR, preset_for
from fa_cli.cli.display import print_report
from fa_cli.watch.status import compact_label
from fa_cli.report import ReportError, build_report
from fa_cli.report.data import Condition, load_runs
from fa_cli.report.tables import cost_line
from fa_cli.report.estimators import (
    align_curves,
    curve_auc,
    iqm,
    mean_and_std,
    moving_average,
    probability_of_improvement,
    t_interval,
)
from fa_cli.report.stats import ANT_HIGH_RETURN, reward_without_locomotion
from fa_cli.db.engine import open_store
from fa_cli.db.models import Job, Metric

BUDGET = 10_000
EVAL_POINTS = 5
STEPS = [2000, 4000, 6000, 8000, 10_000]
SHAPE = np.array([0.2, 0.4, 0.6, 0.8, 1.0])  # each seed's curve is final * SHAPE: AUC = 0.6 * final


# --- statistics by hand -------------------------------------------------------------------


def test_iqm_of_known_values() -> None:
    # 8 values: the 25% trimmed mean keeps 3, 4, 5, 6.
    assert iqm([1, 2, 3, 4, 5, 6, 7, 8]) == pytest.approx(4.5)
    assert iqm([8, 1, 100, 4, 5, 3, 6, -50]) == pytest.approx(4.5)
    # Fewer than 4 seeds: nothing is trimmed.
    assert iqm([1, 2, 9]) == pytest.approx(4.0)


def test_auc_of_known_curves() -> None:
    assert curve_auc(np.array([0, 50, 100]), np.array([0.0, 10.0, 10.0])) == pytest.approx(7.5)
    assert curve_auc(np.array(STEPS), 100 * SHAPE) == pytest.approx(60.0)
    assert curve_auc(np.array([500]), np.array([3.0])) == pytest.approx(3.0)


def test_mean_and_sample_std() -> None:
    assert mean_and_std([1, 2, 3]) == pytest.approx((2.0, 1.0))
    mean, std = mean_and_std([5])
    assert mean == 5 and math.isnan(std)


def test_probability_of_improvement() -> None:
    # A clean sweep of 3 against 3: P = 1, but the interval is honest about three seeds.
    p, low, high = probability_of_improvement([10, 11, 12], [1, 2, 3])
    assert p == 1.0 and high == 1.0 and 0.45 < low < 0.55
    p, low, high = probability_of_improvement([1, 2, 3], [1, 2, 3])
    assert p == pytest.approx(0.5)
    assert low < 0.5 < high
    # One tie among 9 pairs, no wins: 0.5 / 9.
    p, _, _ = probability_of_improvement([180, 190, 200], [200, 210, 220])
    assert p == pytest.approx(1 / 18)


def test_reward_without_locomotion_flag() -> None:
    assert reward_without_locomotion(ANT, ANT_HIGH_RETURN + 400, 0.3)
    assert not reward_without_locomotion(ANT, ANT_HIGH_RETURN + 400, 12.0)
    assert not reward_without_locomotion(ANT, ANT_HIGH_RETURN - 100, 0.1)
    assert not reward_without_locomotion(LUNAR, 2000.0, 0.0)
    assert not reward_without_locomotion(ANT, 2000.0, None)


@pytest.mark.parametrize("n", [3, 5, 10])
def test_the_reports_95_percent_interval_covers_the_mean_at_least_93_percent_of_the_time(n: int) -> None:
    # The very function the report labels "95% CI" with, on 2,000 simulated sets of n normal seeds.
    rng = np.random.default_rng(31)
    true_mean = 150.0
    seeds = rng.normal(true_mean, 60.0, size=(2000, n))
    _, low, high = t_interval(seeds, axis=1)
    coverage = float(np.mean((low <= true_mean) & (true_mean <= high)))
    assert coverage >= 0.93, coverage
    # A percentile bootstrap over 3 seeds is their min-max: far below 95% (the label it used to carry).
    if n == 3:
        assert float(np.mean((seeds.min(axis=1) <= true_mean) & (true_mean <= seeds.max(axis=1)))) < 0.8


def test_t_interval_of_known_values_and_one_seed() -> None:
    mean, low, high = t_interval([1.0, 2.0, 3.0])
    half = 4.302652729911275 / np.sqrt(3)  # t_{0.975, 2} * s / sqrt(n), s = 1
    assert (mean, low, high) == pytest.approx((2.0, 2.0 - half, 2.0 + half))
    mean, low, high = t_interval([5.0])
    assert mean == 5.0 and math.isnan(low) and math.isnan(high)


def test_curve_helpers() -> None:
    assert moving_average(np.array([0.0, 2.0, 4.0, 6.0]), 2) == pytest.approx([0.0, 1.0, 3.0, 5.0])
    assert moving_average(np.array([[0.0, 3.0, 6.0]]), 3) == pytest.approx(np.array([[0.0, 1.5, 3.0]]))
    # A seed that stopped early truncates the common range.
    grid, matrix = align_curves([(np.array([1.0, 2, 3]), np.array([1.0, 2, 3])), (np.array([1.0, 2]), np.array([5.0, 6]))])
    assert grid == pytest.approx([1, 2]) and matrix == pytest.approx(np.array([[1, 2], [5, 6]]))


# --- a hand-made database -----------------------------------------------------------------


def _add_job(conn, cfg: JobConfig, status: str, finals_steps: int = len(STEPS), *, final: float = 0.0,
             behaviour: dict | None = None, noisy: list[int] | None = None, attention_d: int = 0,
             error: str | None = None, train: bool = True) -> int:
    """Insert one job with ``finals_steps`` eval rows on the curve ``final * SHAPE``."""
    job_id = conn.execute(
        insert(Job).values(
            key=cfg.key, phase=cfg.phase, env_id=cfg.env_id, arch=cfg.arch, condition=cfg.condition,
            seed=cfg.seed, config=cfg.to_dict(), status=status, timesteps=cfg.timesteps,
            steps_done=STEPS[finals_steps - 1] if finals_steps else 0, noisy_positions=noisy, error=error,
            frame_stack=cfg.frame_stack, noise_type=cfg.noise.type, noise_dims=cfg.noise.dims, noise_mode=cfg.noise.mode,
        )
    ).inserted_primary_key[0]
    rows = []
    for i in range(finals_steps):
        data = {"returns": [final * SHAPE[i]] * 3, "lengths": [100] * 3, "behaviour": behaviour or {}}
        if attention_d:
            matrix = np.full((attention_d, attention_d), 1.0 / attention_d)
            data["attention"] = {"noise_share": 0.5 - 0.1 * i, "real_to_noisy": 0.3 - 0.05 * i + 0.01 * cfg.seed,
                                 "noisy_to_noisy": 0.9, "entropy": 1.5, "uniform_share": len(noisy or []) / attention_d,
                                 "matrix": matrix.tolist()}
        rows.append({"job_id": job_id, "kind": "eval", "timestep": STEPS[i], "value": final * SHAPE[i],
                     "data": data, "attempt": 1})
    if train and finals_steps:
        end = STEPS[finals_steps - 1]
        episodes = [(t, final * t / BUDGET, 250) for t in range(250, end + 1, 250)]
        rows.append({**records.episodes_row(episodes, end), "job_id": job_id, "attempt": 1})
    if rows:
        conn.execute(insert(Metric), rows)
    return job_id


def _cfg(env: str, arch: str, seed: int, stack: int = 4, noise: NoiseConfig | None = None) -> JobConfig:
    return JobConfig(env_id=env, arch=arch, frame_stack=stack, noise=noise or NoiseConfig(), seed=seed,
                     normalize=preset_for(env)["normalize"], timesteps=BUDGET, eval_points=EVAL_POINTS, phase="test")


LANDED = {"landed": 0.8, "fuel": 30.0}


def _fill(conn) -> dict[str, int]:
    ids: dict[str, int] = {}
    ramp10 = NoiseConfig("ramp", 10)
    uni20 = NoiseConfig("uniform", 20)
    gauss10 = NoiseConfig("gaussian", 10)
    for seed, (m, f) in enumerate([(200, 180), (210, 190), (220, 200)]):
        _add_job(conn, _cfg(LUNAR, "mlp", seed), "done", final=m, behaviour=LANDED)
        _add_job(conn, _cfg(LUNAR, "frame_attention", seed), "done", final=f, behaviour=LANDED, attention_d=8)
        for stack in (1, 2):
            _add_job(conn, _cfg(LUNAR, "mlp", seed, stack), "done", final=100 * stack + seed)
        # Clearly separated: Frame Attention beats PPO on every pair.
        _add_job(conn, _cfg(LUNAR, "mlp", seed, noise=ramp10), "done", final=50 + 10 * seed, behaviour=LANDED)
        ids[f"ramp_fa_{seed}"] = _add_job(conn, _cfg(LUNAR, "frame_attention", seed, noise=ramp10), "done",
                                          final=150 + 10 * seed, noisy=[0, 2, 5, 7, 9, 11, 12, 13, 15, 17],
                                          attention_d=18, behaviour=LANDED)
        # Identical groups.
        _add_job(conn, _cfg(LUNAR, "mlp", seed, noise=uni20), "done", final=100 + 10 * seed)
        _add_job(conn, _cfg(LUNAR, "frame_attention", seed, noise=uni20), "done", final=100 + 10 * seed,
                 noisy=list(range(20)), attention_d=28)
        # Ant, clean: PPO scores but stands still, Frame Attention walks.
        _add_job(conn, _cfg(ANT, "mlp", seed), "done", final=900 + 50 * seed,
                 behaviour={"forward_distance": 0.2, "forward_speed": 0.01})
        _add_job(conn, _cfg(ANT, "frame_attention", seed), "done", final=800 + 50 * seed,
                 behaviour={"forward_distance": 10.0, "forward_speed": 0.6})
    # Ant under gaussian noise: unfinished and failed jobs.
    _add_job(conn, _cfg(ANT, "mlp", 0, noise=gauss10), "done", final=400, behaviour={"forward_distance": 3.0})
    _add_job(conn, _cfg(ANT, "mlp", 1, noise=gauss10), "running", 2, final=300, behaviour={"forward_distance": 1.0})
    _add_job(conn, _cfg(ANT, "mlp", 2, noise=gauss10), "queued", 0)
    ids["failed"] = _add_job(conn, _cfg(ANT, "frame_attention", 0, noise=gauss10), "failed", 3, final=500,
                             error="Traceback ...\nRuntimeError: NaN in policy logits")
    for seed in (1, 2):
        _add_job(conn, _cfg(ANT, "frame_attention", seed, noise=gauss10), "done", final=450,
                 behaviour={"forward_distance": 5.0}, noisy=list(range(10)), attention_d=38)
    # Only unfinished seeds: the condition is reported as partial.
    _add_job(conn, _cfg(ANT, "mlp", 0, noise=NoiseConfig("ramp", 20)), "running", 2, final=100)
    _add_job(conn, _cfg(ANT, "mlp", 1, noise=NoiseConfig("ramp", 20)), "running", 3, final=200)
    return ids


@pytest.fixture(scope="module")
def filled_db(tmp_path_factory) -> tuple[str, dict[str, int]]:
    path = tmp_path_factory.mktemp("db") / "runs.sqlite"
    store = open_store(str(path))
    with store.write() as conn:
        ids = _fill(conn)
    store.dispose()
    return str(path), ids


@pytest.fixture(scope="module")
def built(filled_db, tmp_path_factory):
    """The report on the filled database, drawn once for the module, and what each figure was given to draw."""
    db, _ = filled_db
    drawn: dict[str, object] = {}
    real_clean, real_grid, real_robustness = plots.plot_clean, plots.plot_noise_grid, plots.plot_robustness

    def clean(env_id, series, **kwargs):
        drawn[env_id] = series
        return real_clean(env_id, series, **kwargs)

    def grid(panels, *args, **kwargs):
        drawn["noise_grid"] = panels
        return real_grid(panels, *args, **kwargs)

    def robustness(panels, columns, envs, **kwargs):
        drawn["robustness"] = dict(panels=panels, columns=columns, envs=envs, clean=kwargs["clean"])
        return real_robustness(panels, columns, envs, **kwargs)

    store = open_store(db, create=False)
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(plots, "plot_clean", clean)
        patch.setattr(plots, "plot_noise_grid", grid)
        patch.setattr(plots, "plot_robustness", robustness)
        result = build_report(store, tmp_path_factory.mktemp("out") / "report")
    store.dispose()
    return result, drawn


@pytest.fixture(scope="module")
def report(built):
    return built[0]


@pytest.fixture(scope="module")
def drawn(built) -> dict[str, object]:
    return built[1]


def _row(result, condition: str) -> dict:
    rows = json.loads((result.out_dir / "summary.json").read_text())["conditions"]
    matches = [r for r in rows if r["condition"] == condition]
    assert len(matches) == 1, condition
    return matches[0]


# --- the report on it ---------------------------------------------------------------------


def _pixels(png: Path, colour: str, tol: float = 0.03) -> tuple[int, float]:
    """Pixels of ``png`` drawn in ``colour``: how many, and the share of the image's width their columns span."""
    image = matplotlib.image.imread(png)[..., :3]
    mask = np.abs(image - np.array(to_rgb(colour))).max(axis=-1) < tol
    columns = np.flatnonzero(mask.any(axis=0))
    return int(mask.sum()), (columns[-1] - columns[0] + 1) / image.shape[1] if len(columns) else 0.0


def test_every_figure_is_written(report, filled_db) -> None:
    _, ids = filled_db
    attention = f"attention_{ids['ramp_fa_0']}"
    # Each figure's series in their colours (one palette: ARCH_COLOURS everywhere; red strips mark noisy features).
    colours = {f"clean_{LUNAR}": ("tab:orange", "tab:purple"), f"clean_{ANT}": ("tab:orange", "tab:purple"),
               "noise_grid": ("tab:orange", "tab:purple"), "stack_sweep": ("tab:orange",),
               "ablation": ("tab:orange", "tab:purple"), "robustness": ("tab:orange", "tab:purple"),
               attention: ("tab:blue", "tab:red", "tab:pink")}
    expected = set(colours)
    assert set(report.figures) == expected
    assert report.skipped == {}
    for name in expected:
        png, svg = report.out_dir / f"{name}.png", report.out_dir / f"{name}.svg"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000
        assert "<svg" in svg.read_text()[:2000] and svg.stat().st_size > 5000
        # Content, not only size (a blank plot would pass that): every series is drawn, in its colour,
        # across its axes, not just as a legend entry (a legend's line is a few percent of the width).
        for colour in colours[name]:
            count, span = _pixels(png, colour)
            assert count > 150 and span > 0.2, (name, colour, count, span)
            assert to_hex(colour) in svg.read_text(), (name, colour)
    index = report.index.read_text()
    for name in expected:
        assert f"({name}.png)" in index and f"({name}.svg)" in index
    for table in ("summary.md", "summary.csv", "summary.json"):
        assert (report.out_dir / table).stat().st_size > 0 and f"({table})" in index


def test_a_report_redrawn_from_the_same_data_writes_the_same_svgs(report, filled_db, tmp_path) -> None:
    db, _ = filled_db
    second = build_report(db, tmp_path / "b")
    assert set(report.figures) == set(second.figures)
    for name, paths in report.figures.items():
        svg = [p for p in paths if p.suffix == ".svg"][0]
        assert svg.read_bytes() == (tmp_path / "b" / svg.name).read_bytes(), name


def test_figures_draw_the_chosen_conditions_curves(drawn) -> None:
    """What the figures are given: the right conditions' mean curves and bands, not only some picture."""
    mlp, fa = drawn[LUNAR]
    assert (mlp.arch, mlp.label) == ("mlp", "PPO (MLP), F=4 (n=3)")
    assert (fa.arch, fa.label) == ("frame_attention", "Frame Attention, F=4 (n=3)")
    for series, final in ((mlp, 210.0), (fa, 190.0)):  # seeds' finals 200/210/220 and 180/190/200
        assert series.timesteps == pytest.approx(STEPS) and series.mean == pytest.approx(final * SHAPE)
        assert np.all(series.low <= series.mean) and np.all(series.mean <= series.high)
        assert np.all(series.high[1:] > series.low[1:])  # three seeds that differ: a real band
    panels = drawn["noise_grid"]
    assert set(panels) == {("ramp", LUNAR), ("uniform", LUNAR), ("gaussian", ANT), ("ramp", ANT)}
    ramp = {(s.arch, s.dims): s for s in panels[("ramp", LUNAR)]}
    assert set(ramp) == {("mlp", 10), ("frame_attention", 10)}
    assert ramp[("mlp", 10)].mean == pytest.approx(60.0 * SHAPE)
    assert ramp[("frame_attention", 10)].mean == pytest.approx(160.0 * SHAPE)
    (gauss_mlp, gauss_fa) = panels[("gaussian", ANT)]
    # One finished seed has no interval: its band is its line. The failed seed is left out.
    assert gauss_mlp.mean == pytest.approx(400.0 * SHAPE) and gauss_mlp.low == pytest.approx(gauss_mlp.mean)
    assert gauss_fa.mean == pytest.approx(450.0 * SHAPE) and "n=2" in gauss_fa.label
    (partial,) = panels[("ramp", ANT)]
    assert partial.partial and "partial" in partial.label


def test_noise_added_to_real_features_gets_its_own_noise_grid_row(tmp_path, monkeypatch) -> None:
    # The appended ramp (a clean clock) and the additive ramp (corrupt mode) are two readings: never one panel.
    store = open_store(str(tmp_path / "runs.sqlite"))
    with store.write() as conn:
        for seed in (0, 1):
            for arch, final in (("mlp", 200), ("frame_attention", 100)):
                _add_job(conn, _cfg(LUNAR, arch, seed, noise=NoiseConfig("ramp", 10)), "done", final=final)
                _add_job(conn, _cfg(LUNAR, arch, seed, noise=NoiseConfig("ramp", 8, "corrupt")), "done", final=final - 50)
    drawn: dict[str, object] = {}
    real_grid = plots.plot_noise_grid

    def grid(panels, rows, *args, **kwargs):
        drawn.update(panels=panels, rows=rows, titles=kwargs["row_titles"])
        return real_grid(panels, rows, *args, **kwargs)

    monkeypatch.setattr(plots, "plot_noise_grid", grid)
    result = build_report(store, tmp_path / "r")
    assert "noise_grid" in result.figures
    assert drawn["rows"] == ["ramp", "ramp-corrupt"]
    assert drawn["titles"] == {"ramp": "ramp noise, appended dims", "ramp-corrupt": "ramp noise, added to real features"}
    appended = {(s.arch, s.dims): s.mean[-1] for s in drawn["panels"][("ramp", LUNAR)]}
    added = {(s.arch, s.dims): s.mean[-1] for s in drawn["panels"][("ramp-corrupt", LUNAR)]}
    assert appended == pytest.approx({("mlp", 10): 200.0, ("frame_attention", 10): 100.0})
    assert added == pytest.approx({("mlp", 8): 150.0, ("frame_attention", 8): 50.0})
    svg = (tmp_path / "r" / "noise_grid.svg").read_text()
    assert "added to real features" in svg and "appended dims" in svg
    store.dispose()


def test_robustness_figure_puts_final_returns_against_noise_width(report, drawn) -> None:
    assert "robustness" in report.figures
    drawn = drawn["robustness"]
    assert drawn["envs"] == [ANT, LUNAR] and list(drawn["columns"]) == ["ramp", "uniform", "gaussian"]
    points = {key: {(s.arch, tuple(s.x)): (list(s.mean), list(s.partial)) for s in series}
              for key, series in drawn["panels"].items()}
    # Seeds' finals: ramp-10 PPO 50/60/70, Frame Attention 150/160/170; uniform-20 100/110/120 both.
    assert points[("ramp", LUNAR)] == {("mlp", (10,)): ([60.0], [False]), ("frame_attention", (10,)): ([160.0], [False])}
    assert points[("uniform", LUNAR)] == {("mlp", (20,)): ([110.0], [False]),
                                          ("frame_attention", (20,)): ([110.0], [False])}
    assert points[("ramp", ANT)] == {("mlp", (20,)): ([pytest.approx(80.0)], [True])}  # unfinished seeds only
    assert drawn["clean"][LUNAR] == {"mlp": pytest.approx(210.0), "frame_attention": pytest.approx(190.0)}


def test_a_condition_is_a_typed_record_labelled_as_the_config_labels_it(report) -> None:
    for noise in (NoiseConfig(), NoiseConfig("uniform", 20), NoiseConfig("ramp", 8, "corrupt")):
        cfg = _cfg(LUNAR, "frame_attention", 0, 2, noise)
        condition = Condition(cfg.env_id, cfg.arch, cfg.frame_stack, noise.type, noise.dims, noise.mode)
        assert condition.label == str(condition) == cfg.condition and condition.noise_label == noise.label
    with pytest.raises(FrozenInstanceError):
        condition.arch = "mlp"  # type: ignore[misc]
    gaussian = Condition(ANT, "mlp", 4, "gaussian", 10, "append")
    (summary,) = [c for c in report.conditions if c.condition == gaussian]
    assert all(r.condition == gaussian for r in summary.runs) and summary.noise_label == "gaussian-10"
    # Report order: Ant before LunarLander, clean before noise, fewer dims first, MLP first.
    keys = [c.condition.sort_key() for c in report.conditions]
    assert keys == sorted(keys) and report.conditions[0].condition == Condition(ANT, "mlp", 4)


def test_statistics_in_the_tables_match_hand_computation(report) -> None:
    lunar = _row(report, f"{LUNAR}|mlp|F4|clean")
    assert lunar["done"] == 3 and lunar["planned"] == 3 and not lunar["partial"]
    assert lunar["final_mean"] == pytest.approx(210.0) and lunar["final_std"] == pytest.approx(10.0)
    assert lunar["iqm"] == pytest.approx(210.0)
    assert lunar["auc"] == pytest.approx(0.6 * 210.0)
    assert lunar["landed"] == pytest.approx(0.8) and lunar["fuel"] == pytest.approx(30.0)
    assert lunar["p_beats_mlp"] is None  # the baseline itself
    assert _row(report, f"{LUNAR}|frame_attention|F4|clean")["p_beats_mlp"] == pytest.approx(1 / 18)
    assert _row(report, f"{LUNAR}|frame_attention|F4|ramp-10")["p_beats_mlp"] == pytest.approx(1.0)
    assert _row(report, f"{LUNAR}|frame_attention|F4|uniform-20")["p_beats_mlp"] == pytest.approx(0.5)
    assert _row(report, f"{ANT}|mlp|F4|clean")["reward_without_locomotion"] is True
    assert _row(report, f"{ANT}|frame_attention|F4|clean")["reward_without_locomotion"] is False
    assert "reward without locomotion" in (report.out_dir / "summary.md").read_text()
    csv_text = (report.out_dir / "summary.csv").read_text().splitlines()
    assert len(csv_text) == 1 + len(report.conditions)


def test_unfinished_and_failed_jobs_are_counted(report, filled_db) -> None:
    _, ids = filled_db
    mlp = _row(report, f"{ANT}|mlp|F4|gaussian-10")
    assert (mlp["done"], mlp["running"], mlp["queued"], mlp["planned"]) == (1, 1, 1, 3)
    assert mlp["n_used"] == 1 and mlp["final_mean"] == pytest.approx(400.0)  # the finished seed only
    fa = _row(report, f"{ANT}|frame_attention|F4|gaussian-10")
    assert (fa["done"], fa["failed"], fa["n_used"]) == (2, 1, 2)
    assert fa["final_mean"] == pytest.approx(450.0)
    partial = _row(report, f"{ANT}|mlp|F4|ramp-20")
    assert partial["partial"] is True and partial["done"] == 0 and partial["running"] == 2
    # Latest evals: seed 0 at step 4000 (100 * 0.4), seed 1 at 6000 (200 * 0.6).
    assert partial["final_mean"] == pytest.approx((40.0 + 120.0) / 2)
    assert partial["finals_by_seed"] == "0:40.0 1:120.0"  # three seeds are shown, not only summarized
    assert _row(report, f"{LUNAR}|mlp|F4|ramp-10")["finals_by_seed"] == "0:50.0 1:60.0 2:70.0"
    md = (report.out_dir / "summary.md").read_text()
    assert "| 0:50.0 1:60.0 2:70.0 |" in md
    assert "1/3 (1 running, 1 queued)" in md and "2/3 (1 failed)" in md and "partial" in md
    assert f"| {ids['failed']} |" in md and "NaN in policy logits" in md
    assert report.status_counts == {"done": 33, "failed": 1, "queued": 1, "running": 3}


def test_versus_table_sets_each_arch_beside_ppo_in_the_same_setting(report) -> None:
    text = (report.out_dir / "versus.md").read_text()
    # Clean LunarLander: PPO 200/210/220, Frame Attention 180/190/200; Welch: se^2 = 2 x 100/3, df 4, t 2.776.
    clean = [line for line in text.splitlines() if line.startswith(f"| `{LUNAR}\\|F4\\|clean`")]
    assert clean == [f"| `{LUNAR}\\|F4\\|clean` | 10,000 | frame_attention | 3 / 3 | 210.0 ± 10.0 | 190.0 ± 10.0 "
                     "| -20.0 [-42.7, 2.7] | 0.06 [0.00, 0.55] | ended (landed or crashed) 100% (derived from lengths), fuel 30.0 / ended (landed or crashed) 100% (derived from lengths), fuel 30.0 |  |"]
    ramp = [line for line in text.splitlines() if f"{LUNAR}\\|F4\\|ramp-10" in line]
    assert len(ramp) == 1 and "| 100.0 [" in ramp[0] and "1.00 [0.50, 1.00]" in ramp[0]
    # One PPO seed against two: no interval, said so; a setting whose PPO seeds are all unfinished has no row.
    gauss = [line for line in text.splitlines() if f"{ANT}\\|F4\\|gaussian-10" in line]
    assert len(gauss) == 1 and "| 2 / 1 |" in gauss[0] and "| 50.0 [n/a] |" in gauss[0]
    assert f"{ANT}\\|F4\\|ramp-20" not in text and "| mlp |" not in text
    assert "[versus.md](versus.md)" in report.index.read_text()
    row = _row(report, f"{LUNAR}|frame_attention|F4|clean")
    assert (row["minus_mlp"], row["minus_mlp_ci_low"], row["minus_mlp_ci_high"]) == pytest.approx((-20.0, -42.67, 2.67), abs=0.01)


def test_ranking_orders_the_architectures_of_each_ablation_setting(tmp_path: Path) -> None:
    path = tmp_path / "runs.sqlite"
    store = open_store(str(path))
    uni, gauss, ramp = NoiseConfig("uniform", 20), NoiseConfig("gaussian", 20), NoiseConfig("ramp", 20)
    finals = {
        uni: {"frame_attention": [200, 210, 220], "feature_attention": [190, 200, 210], "mlp": [10, 20, 30]},
        gauss: {"mlp": [300, 310, 320], "frame_attention": [100, 110, 120], "feature_attention": [50, 60, 70],
                "selective_attention": [80]},
        ramp: {"mlp": [1, 2, 3], "frame_attention": [4, 5, 6]},  # a pair, not an ablation: no section
    }
    with store.write() as conn:
        for noise, by_arch in finals.items():
            for arch, values in by_arch.items():
                for seed, final in enumerate(values):
                    _add_job(conn, _cfg(LUNAR, arch, seed, noise=noise), "done", final=final)
        for seed in (1, 2):  # the single-seed arch's other seeds are still queued
            _add_job(conn, _cfg(LUNAR, "selective_attention", seed, noise=gauss), "queued", 0)
    result = build_report(store, tmp_path / "report")
    store.dispose()
    text = (result.out_dir / "ranking.md").read_text()
    assert "[ranking.md](ranking.md)" in result.index.read_text()
    sections = text.split("\n## ")[1:]
    assert [s.splitlines()[0] for s in sections] == [
        f"`{LUNAR}\\|F4\\|uniform-20` at 10,000 steps", f"`{LUNAR}\\|F4\\|gaussian-20` at 10,000 steps", "Mean rank"]
    # 210 vs 200: Welch se^2 = 2 x 100/3, df 4, t 2.776: 10 [-12.7, 32.7] reaches 0; 200 vs 20 does not.
    uniform = sections[0].splitlines()
    assert "Order: frame_attention ≈ feature_attention > mlp" in uniform
    assert [line.split(" | ")[1] for line in uniform if line.startswith("| ") and line[2].isdigit()] == [
        "frame_attention", "feature_attention", "mlp"]
    assert "| 1 | frame_attention | 3/3 | 210.0 ± 10.0 | 0:200.0 1:210.0 2:220.0 | 210.0 [" in sections[0]
    assert "| 10.0 [-12.7, 32.7] |" in sections[0] and "| 180.0 [157.3, 202.7] |" in sections[0]
    # A single seed forms no interval: its steps are "≈", its difference has no interval.
    assert "Order: mlp > frame_attention ≈ selective_attention ≈ feature_attention" in sections[1]
    assert "| 3 | selective_attention | 1/3 (2 queued) | 80.0 ± n/a |" in sections[1]
    assert "| 20.0 [n/a] |" in sections[1]
    # Mean rank: over the one setting that ranks all four; every rank listed.
    mean_rank = {line.split(" | ")[2]: line.split(" | ")[3:] for line in sections[2].splitlines()
                 if line.startswith(f"| {LUNAR}")}
    assert mean_rank["frame_attention"] == ["F4 uniform-20: 1 of 3, F4 gaussian-20: 2 of 4", "2.00 |"]
    assert mean_rank["feature_attention"] == ["F4 uniform-20: 2 of 3, F4 gaussian-20: 4 of 4", "4.00 |"]
    assert mean_rank["selective_attention"] == ["F4 gaussian-20: 3 of 4", "3.00 |"]
    assert list(mean_rank) == ["mlp", "frame_attention", "selective_attention", "feature_attention"]


def test_no_ranking_without_three_architectures_in_a_setting(report) -> None:
    assert not (report.out_dir / "ranking.md").exists()
    assert "ranking.md" not in report.index.read_text()


def test_the_terminal_summary_has_a_row_per_condition(report) -> None:
    console = Console(file=io.StringIO(), width=260, force_terminal=True)
    print_report(report, console)
    text = console.file.getvalue()
    for c in report.conditions:  # every condition by its compact label (a budget beside it where it has several)
        assert compact_label(c.condition.env_id, c.condition.arch, c.condition.frame_stack, c.condition.noise_label,
                             c.condition.variant or "") in text, c.condition.label
    assert "reward without locomotion" in text and "1/3 (1 running, 1 queued)" in text


def test_train_metric_smoothing_and_chosen_attention_job(filled_db, tmp_path) -> None:
    db, ids = filled_db
    chosen = ids["ramp_fa_1"]
    result = build_report(db, tmp_path / "train", metric="train", smoothing=3, attention_job=chosen,
                          seeds_required=4)
    assert f"clean_{LUNAR}" in result.figures and "noise_grid" in result.figures
    assert f"attention_{chosen}" in result.figures and result.attention_job == chosen
    assert (tmp_path / "train" / f"clean_{LUNAR}.png").stat().st_size > 5000
    assert "training episode returns" in result.index.read_text()
    assert _row(result, f"{LUNAR}|mlp|F4|clean")["planned"] == 4


def test_training_episodes_are_binned_per_run(tmp_path: Path) -> None:
    store = open_store(str(tmp_path / "bins.sqlite"))
    with store.write() as conn:
        job_id = _add_job(conn, _cfg(LUNAR, "mlp", 0), "running", 1, train=False)
        # 50 bins of 200 steps: 100 and 150 share bin 0; the episode ending at the budget joins the last bin.
        # Two stretches of training, as the worker writes them (one row per stretch).
        first, second = [(100, 1.0, 1), (150, 3.0, 1), (4100, 5.0, 1)], [(9900, 7.0, 1), (10_000, 9.0, 1)]
        conn.execute(insert(Metric), [{**records.episodes_row(part, end), "job_id": job_id, "attempt": 1}
                                      for part, end in ((first, 5000), (second, 10_000))])
    (run,) = load_runs(store, "train")
    store.dispose()
    assert run.train_t == pytest.approx([100, 4100, 9900])
    assert run.train_y == pytest.approx([2.0, 5.0, 8.0])
    assert run.eval_t == pytest.approx([2000])


def test_bad_attention_job_is_a_clear_error(filled_db, tmp_path) -> None:
    db, _ = filled_db
    with pytest.raises(ReportError, match="no job 99999"):
        build_report(db, tmp_path / "x", attention_job=99999)
    store = open_store(db, create=False)
    with store.read() as conn:
        mlp_job = conn.execute(Job.__table__.select().where(Job.arch == "mlp").limit(1)).first().id
    store.dispose()
    with pytest.raises(ReportError, match="no attention data"):
        build_report(db, tmp_path / "x", attention_job=mlp_job)
    assert not (tmp_path / "x").exists()


def test_empty_database_is_a_clear_error(tmp_path: Path) -> None:
    db = str(tmp_path / "empty.sqlite")
    open_store(db).dispose()
    with pytest.raises(ReportError, match=r"no jobs in .*fa plan"):
        build_report(db, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_jobs_without_metrics_is_a_clear_error(tmp_path: Path) -> None:
    db = str(tmp_path / "queued.sqlite")
    store = open_store(db)
    with store.write() as conn:
        _add_job(conn, _cfg(LUNAR, "mlp", 0), "queued", 0)
    with pytest.raises(ReportError, match=r"no metrics .*1 queued.*fa work"):
        build_report(store, tmp_path / "out")
    with pytest.raises(ReportError, match="no metrics"):
        build_report(store, tmp_path / "out", metric="train")
    store.dispose()
    assert not (tmp_path / "out").exists()


def test_attention_split_and_software_versions_per_condition(tmp_path: Path) -> None:
    from fa_cli.db.models import Attempt

    store = open_store(str(tmp_path / "attn.sqlite"))
    noise = NoiseConfig("uniform", 20)
    versions = {"python": "3.11.7", "packages": {"torch": "2.13.0", "stable-baselines3": "2.7.0"}}
    with store.write() as conn:
        for seed in range(3):
            job_id = _add_job(conn, _cfg(LUNAR, "frame_attention", seed, noise=noise), "done", final=100,
                              noisy=list(range(20)), attention_d=28)
            torch_version = "2.13.0" if seed < 2 else "2.12.0"  # the third seed ran on another torch
            conn.execute(insert(Attempt).values(
                job_id=job_id, attempt=1, owner="h/1", start_step=0,
                provenance={**versions, "packages": {**versions["packages"], "torch": torch_version}}))
    (condition,) = build_report(store, tmp_path / "r").conditions
    last = len(STEPS) - 1
    expected = [0.3 - 0.05 * last + 0.01 * seed for seed in range(3)]
    assert condition.real_to_noisy == pytest.approx(np.mean(expected))
    assert condition.real_to_noisy_low <= condition.real_to_noisy <= condition.real_to_noisy_high
    assert condition.noisy_to_noisy == pytest.approx(0.9) and condition.uniform_share == pytest.approx(20 / 28)
    assert condition.attention_entropy == pytest.approx(1.5)
    assert condition.version_sets == 2
    table = (tmp_path / "r" / "summary.md").read_text()
    assert "mixed versions (2 sets)" in table and f"{np.mean(expected):.2f}" in table
    index = (tmp_path / "r" / "index.md").read_text()
    assert "## What trained these jobs" in index and "2.12.0" in index
    store.dispose()


def test_what_it_cost_sums_attempts_against_the_plan(tmp_path: Path) -> None:
    from fa_cli.planning.estimate import planned_steps_per_second
    from fa_cli.db.models import Attempt

    store = open_store(str(tmp_path / "cost.sqlite"))
    with store.write() as conn:
        done = [_add_job(conn, _cfg(LUNAR, "mlp", seed), "done") for seed in range(2)]
        left = _add_job(conn, _cfg(LUNAR, "mlp", 2), "queued", 2)  # 4,000 of 10,000 steps done, released
        never = _add_job(conn, _cfg(LUNAR, "frame_attention", 0), "queued", 0)
        # mlp: job 1 ran 0-10,000 in 100 s; job 2 was released at 4,000 after 50 s, then ran 4,000-10,000 in
        # 60 s; job 3 ran 0-4,000 in 40 s and was released. Attempts 1 and 2 overlap (1,000-1,125 s), the rest
        # follow with gaps: busy wall time 125 + 60 + 40 = 225 s, though 250 worker-seconds were spent.
        spans = [(done[0], "done", 0, 10_000, 1000.0, 1100.0), (done[1], "released", 0, 4_000, 1075.0, 1125.0),
                 (done[1], "done", 4_000, 10_000, 2000.0, 2060.0), (left, "released", 0, 4_000, 3000.0, 3040.0)]
        for n, (job, outcome, start, end, started, ended) in enumerate(spans):
            conn.execute(insert(Attempt).values(job_id=job, attempt=n + 1, owner="h/1", start_step=start, end_step=end,
                                                started_at=started, ended_at=ended, outcome=outcome, provenance={}))
        conn.execute(insert(Attempt).values(job_id=never, attempt=1, owner="h/2", start_step=0, started_at=3100.0,
                                            provenance={}))  # still running: no time counted yet
    result = build_report(store, tmp_path / "r")
    mlp, attention = result.compute
    assert (mlp.arch, mlp.jobs, mlp.done, mlp.attempts) == ("mlp", 3, 2, {"done": 2, "released": 2})
    assert mlp.worker_seconds == pytest.approx(250.0) and mlp.steps_trained == 24_000
    assert mlp.measured_rate == pytest.approx(24_000 / 250) and mlp.steps_left == 6_000
    assert mlp.planned_hours == pytest.approx(30_000 / planned_steps_per_second(LUNAR, "mlp", 8) / 3600)
    slowdown = planned_steps_per_second(LUNAR, "mlp", 8) / (24_000 / 250)
    assert mlp.projected_hours == pytest.approx((250 + 6_000 / (24_000 / 250)) / 3600) and not mlp.estimated
    # Frame Attention: nothing measured, its plan-time hours slowed as much as mlp's measured group ran slower.
    assert attention.attempts == {"running": 1} and attention.measured_rate is None and attention.estimated
    assert attention.planned_hours == pytest.approx(10_000 / planned_steps_per_second(LUNAR, "frame_attention", 8) / 3600)
    assert attention.projected_hours == pytest.approx(attention.planned_hours * slowdown)
    assert result.busy_seconds == pytest.approx(225.0)
    payload = json.loads((tmp_path / "r" / "summary.json").read_text())["compute"]
    assert payload["worker_hours"] == pytest.approx(250 / 3600, abs=1e-4)
    assert [g["projection_measured"] for g in payload["groups"]] == [True, False]
    index = (tmp_path / "r" / "index.md").read_text()
    row = [line for line in index.splitlines() if line.startswith("| LunarLanderContinuous-v3 | mlp |")][0]
    assert "| 2 / 3 | 2 done, 2 released | 0.07 | 96 |" in row
    assert "Busy wall time (at least one attempt running): 0.06 h." in index
    assert f"{attention.projected_hours:.2f}* |" in index
    assert cost_line(result).startswith("cost: 0.07 worker-hours in 0.06 h of busy wall time; the plan estimated ")
    store.dispose()


def test_sittings_are_the_stretches_between_stops_with_what_each_stop_released(tmp_path: Path) -> None:
    from fa_cli.report.data import SITTING_GAP_SECONDS
    from fa_cli.db.models import Attempt

    store = open_store(str(tmp_path / "sittings.sqlite"))
    first = {"git_commit": "aaaaaaa1234", "host": "laptop"}
    second = {"git_commit": "bbbbbbb5678", "host": "server", "cpu": "AMD EPYC"}
    with store.write() as conn:
        a, b, c = (_add_job(conn, _cfg(LUNAR, "mlp", seed), "done") for seed in range(3))
        # Sitting 1, one worker: job a done, b claimed 5 s later (the same fa work), then a stop at 1300
        # released b. Sitting 2, ten minutes later on another machine and commit, two workers: b resumed
        # and done, c released by a stop at 2001. Sitting 3: a restart 9 s after that stop; c still runs.
        spans = [(a, "done", 0, 10_000, 1000.0, 1100.0, first), (b, "released", 0, 6_000, 1105.0, 1300.0, first),
                 (b, "done", 6_000, 10_000, 1900.0, 2000.0, second), (c, "released", 0, 2_000, 1901.0, 2001.0, second),
                 (c, None, 2_000, None, 2010.0, None, second)]
        for n, (job, outcome, start, end, started, ended, prov) in enumerate(spans):
            conn.execute(insert(Attempt).values(job_id=job, attempt=1, owner=f"h/{n}", start_step=start, end_step=end,
                                                started_at=started, ended_at=ended, outcome=outcome, provenance=prov))
    assert 1105.0 - 1100.0 < SITTING_GAP_SECONDS and 2010.0 - 2001.0 < SITTING_GAP_SECONDS < 1900.0 - 1300.0
    result = build_report(store, tmp_path / "r")
    one, two, three = result.sittings
    assert (one.number, one.started_at, one.ended_at) == (1, 1000.0, 1300.0)
    assert one.busy_seconds == pytest.approx(295.0) and one.worker_seconds == pytest.approx(295.0)
    assert one.outcomes == {"done": 1, "released": 1} and one.resumed == [] and one.released == [(b, 6_000)]
    assert one.commits == ["aaaaaaa"] and one.hosts == ["laptop"]
    assert (two.started_at, two.ended_at, two.busy_seconds, two.worker_seconds) == (1900.0, 2001.0, 101.0, 200.0)
    assert two.resumed == [(b, 6_000)] and two.released == [(c, 2_000)] and two.commits == ["bbbbbbb"]
    assert two.hosts == ["server (AMD EPYC)"]
    # Pace: the run trained 22,000 steps in 495 s; sitting 1's 16,000 would have taken 360 s at that rate
    # and took 295, sitting 2's 6,000 took 200 s for 135.
    assert one.pace == pytest.approx(16_000 / (22_000 / 495) / 295) and one.pace > 1
    assert two.pace == pytest.approx(6_000 / (22_000 / 495) / 200) and two.pace < 1
    assert (three.number, three.started_at, three.ended_at) == (3, 2010.0, None)  # an attempt still runs
    assert three.outcomes == {"running": 1} and three.resumed == [(c, 2_000)] and three.busy_seconds == 0.0
    assert three.pace is None
    index = (tmp_path / "r" / "index.md").read_text()
    rows = [line for line in index.split("## Sittings")[1].splitlines() if line.startswith(("| 1 |", "| 3 |"))]
    assert rows == [
        f"| 1 | 1970-01-01 00:16 | 1970-01-01 00:21 | 0.08 | 0.08 | 1.22x | 1 done, 1 released | - | {b} at 6,000 "
        "| aaaaaaa | laptop |",
        f"| 3 | 1970-01-01 00:33 | running | 0.00 | 0.00 | - | 1 running | {c} from 2,000 | - | bbbbbbb "
        "| server (AMD EPYC) |",
    ]
    payload = json.loads((tmp_path / "r" / "summary.json").read_text())["sittings"]
    assert [s["released"] for s in payload] == [[[b, 6_000]], [[c, 2_000]], []]
    assert [s["pace"] for s in payload] == [round(one.pace, 3), round(two.pace, 3), None]
    store.dispose()


def test_diagnostics_figure_has_a_column_per_observation_setting(tmp_path: Path, monkeypatch) -> None:
    store = open_store(str(tmp_path / "diag.sqlite"))
    conditions = [("mlp", 4, None), ("frame_attention", 4, None), ("mlp", 2, None), ("mlp", 4, NoiseConfig("uniform", 20)),
                  ("frame_attention", 4, NoiseConfig("uniform", 20)), ("mlp", 4, NoiseConfig("ramp", 8, "corrupt"))]
    with store.write() as conn:
        for n, (arch, stack, noise) in enumerate(conditions):
            job_id = _add_job(conn, _cfg(LUNAR, arch, 0, stack, noise), "done", final=100)
            updates = [(t, {"train/approx_kl": n + t / 1e4, "train/clip_fraction": 0.1}) for t in range(1000, 10_001, 1000)]
            conn.execute(insert(Metric).values(**records.ppo_row(updates, 10_000), job_id=job_id, attempt=1))
    drawn: dict[str, object] = {}
    real = plots.plot_diagnostics

    def capture(env_id, panels, **kwargs):
        drawn.update(panels=panels, columns=kwargs["columns"])
        return real(env_id, panels, **kwargs)

    monkeypatch.setattr(plots, "plot_diagnostics", capture)
    result = build_report(store, tmp_path / "r")
    assert f"diagnostics_{LUNAR}" in result.figures
    assert drawn["columns"] == {"clean": "clean (F=4)", "clean-stacks": "clean, other frame stacks",
                                "ramp-corrupt": "ramp noise, added to real features (F=4)",
                                "uniform": "uniform noise, appended dims (F=4)"}
    kl = {column: [(s.label, s.arch, s.dims, s.colour, s.mean[-1]) for s in series]
          for (key, column), series in drawn["panels"].items() if key == "train/approx_kl"}
    assert kl["clean"] == [("PPO (MLP), F=4 (n=1)", "mlp", 0, None, pytest.approx(1.0)),
                           ("Frame Attention, F=4 (n=1)", "frame_attention", 0, None, pytest.approx(2.0))]
    ((label, arch, dims, colour, last),) = kl["clean-stacks"]
    assert (label, dims, last) == ("PPO (MLP), F=2 (n=1)", 0, pytest.approx(3.0)) and colour.startswith("#")
    assert [(s[0], s[2], s[3]) for s in kl["uniform"]] == [("PPO (MLP), 20 dims (n=1)", 20, None),
                                                            ("Frame Attention, 20 dims (n=1)", 20, None)]
    assert [s[0] for s in kl["ramp-corrupt"]] == ["PPO (MLP), 8 dims (n=1)"]
    assert ("train/explained_variance", "clean") not in drawn["panels"]  # not recorded: an empty panel says so
    store.dispose()


def test_late_training_diagnostics_are_medians_over_the_last_fifth_of_updates(tmp_path: Path) -> None:
    store = open_store(str(tmp_path / "diag.sqlite"))
    with store.write() as conn:
        for seed in range(2):
            job_id = _add_job(conn, _cfg(LUNAR, "mlp", seed), "done", final=100)
            # Updates every 1,000 steps of the 10,000 budget; the last fifth is steps 8,000-10,000 (3 updates).
            updates = [(t, {"train/approx_kl": t / 1e5 + seed, "train/clip_fraction": 0.1,
                            "train/explained_variance": 0.5 if t < 8000 else 0.9}) for t in range(1000, 10_001, 1000)]
            conn.execute(insert(Metric).values(**records.ppo_row(updates, 10_000), job_id=job_id, attempt=1))
    result = build_report(store, tmp_path / "r")
    table = (tmp_path / "r" / "diagnostics.md").read_text()
    row = [line for line in table.splitlines() if "mlp\\|F4\\|clean" in line][0]
    # Pooled KL late: seed 0 0.08, 0.09, 0.10 and seed 1 1.08, 1.09, 1.10 -> median (0.10 + 1.08) / 2.
    assert row.endswith("| 2 | 6 | 0.590 | 0.100 | n/a | 0.900 |"), row
    assert (tmp_path / "r" / "diagnostics.md") in result.tables
    assert "[diagnostics.md](diagnostics.md)" in (tmp_path / "r" / "index.md").read_text()
    store.dispose()
