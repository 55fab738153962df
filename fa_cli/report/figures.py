"""Which figures a report draws, for which conditions, and from which numbers.

Each ``*_figure`` function selects the conditions one figure shows (by their typed
:class:`~fa_cli.report.data.Condition` fields), turns them into curves or points
with :mod:`fa_cli.report.stats`, and calls :mod:`fa_cli.plots` to draw them; where a
figure cannot be drawn it says why. :func:`draw_figures` draws them all, in the
order ``index.md`` lists them.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fa_cli import plots
from fa_cli.plots import ARCH_LABELS, CurveSeries, PointSeries
from fa_cli.report.data import ARCH_ORDER, ENV_ORDER, NOISE_ORDER, ReportError, Run, load_attention_matrix, order_index
from fa_cli.report.diagnostics import diagnostics_figures
from fa_cli.report.estimators import align_curves, curve_band, moving_average
from fa_cli.report.panels import noise_row, noise_row_title, ordered_noise_rows, preferred_stack
from fa_cli.report.stats import ConditionSummary
from fa_cli.db.engine import Store

CLEAN_ARCHS = ("mlp", "frame_attention")  # paper Figs 2-3


@dataclass
class AttentionFigure:
    """The job whose attention is drawn, and the matrix of its last eval that has one."""

    run: Run
    matrix: np.ndarray
    step: int


def choose_attention(store: Store, runs: Sequence[Run], job_id: int | None) -> AttentionFigure | None:
    """The attention figure's job: ``job_id``, or else the finished noisy frame_attention job of the paper's
    setup (no control) with the most eval points that recorded attention (None when there is none).

    :raises ReportError: ``job_id`` is not in the database, or has no attention matrix
    """
    if job_id is not None:
        chosen = next((r for r in runs if r.job_id == job_id), None)
        if chosen is None:
            raise ReportError(f"no job {job_id} in {store.url}: see `fa status` for job ids")
    else:
        candidates = [r for r in runs if r.condition.arch == "frame_attention" and r.status == "done"
                      and not r.condition.clean and not r.condition.variant and r.attention]
        if not candidates:
            return None
        chosen = max(candidates, key=lambda r: (len(r.attention), -r.job_id))
    found = load_attention_matrix(store, chosen.job_id)
    if found is None:
        if job_id is not None:
            raise ReportError(
                f"job {job_id} ({chosen.condition}, {chosen.status}) has no attention data: "
                "pick an attention-arch job that has been evaluated (see `fa status`)"
            )
        return None
    step, matrix = found
    return AttentionFigure(run=chosen, matrix=matrix, step=step)


def curve_ylabel(metric: str, smoothing: int) -> str:
    label = "eval return (deterministic)" if metric == "eval" else "training episode return"
    if smoothing > 1:
        label += f"\n(moving average of {smoothing})"
    return label


class CurveMaker:
    """Aggregated learning curves of conditions (mean over seeds with a 95% band), computed once each."""

    def __init__(self, metric: str, smoothing: int):
        self.metric, self.smoothing = metric, smoothing
        self._cache: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None] = {}

    def __call__(self, s: ConditionSummary) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
        key = id(s)
        if key not in self._cache:
            self._cache[key] = self._make(s)
        return self._cache[key]

    def _make(self, s: ConditionSummary):
        if self.metric == "eval":
            raw = [(r.eval_t, r.eval_y) for r in s.used]
        else:
            # The same seeds as the tables use, so figures and tables agree.
            raw = [(r.train_t, r.train_y) for r in s.used if len(r.train_t)]
        aligned = align_curves(raw)
        if aligned is None:
            return None
        grid, matrix = aligned
        return (grid, *curve_band(moving_average(matrix, self.smoothing)))

    def series(self, s: ConditionSummary, label: str, dims: int = 0) -> CurveSeries | None:
        made = self(s)
        if made is None:
            return None
        grid, mean, low, high = made
        n = len(s.used)
        text = f"{label} (n={n}{', partial' if s.partial else ''})"
        return CurveSeries(label=text, arch=s.arch, timesteps=grid, mean=mean, low=low, high=high,
                           dims=dims, partial=s.partial)


def _best(candidates: Iterable[ConditionSummary]) -> ConditionSummary | None:
    """Among groups of one condition (different budgets), the one to draw: most finished seeds, then biggest budget."""
    found = [c for c in candidates if c.has_data]
    if not found:
        return None
    return max(found, key=lambda c: (not c.partial, c.n_used, c.budget))


def _envs(conditions: Iterable[ConditionSummary]) -> list[str]:
    envs = {c.env_id for c in conditions}
    return [e for e in ENV_ORDER if e in envs] + sorted(envs - set(ENV_ORDER))


def _archs(conditions: Iterable[ConditionSummary]) -> list[str]:
    return sorted({c.arch for c in conditions}, key=lambda a: order_index(a, ARCH_ORDER))


def clean_figures(conditions, curve: CurveMaker, ylabel: str, out_dir: Path, figures, skipped) -> None:
    """``clean_<env>`` (paper Figs 2-3): PPO against Frame Attention on clean observations, one per env."""
    drawn = False
    for env in _envs(conditions):
        clean = [c for c in conditions if c.env_id == env and c.condition.clean
                 and c.arch in CLEAN_ARCHS and curve(c) is not None]
        if not clean:
            continue
        # Prefer a stack both archs share (F=4 first); else each arch's own preferred stack.
        by_arch = {a: {c.frame_stack for c in clean if c.arch == a} for a in CLEAN_ARCHS}
        shared = by_arch["mlp"] & by_arch["frame_attention"]
        series = []
        for arch in CLEAN_ARCHS:
            stack = preferred_stack(shared) if shared else preferred_stack(by_arch[arch])
            if stack is None:
                continue
            chosen = _best(c for c in clean if c.arch == arch and c.frame_stack == stack)
            if chosen is None:
                continue
            made = curve.series(chosen, f"{ARCH_LABELS[arch]}, F={stack}")
            if made is not None:
                series.append(made)
        if series:
            name = f"clean_{plots.safe_name(env)}"
            figures[name] = plots.plot_clean(env, series, ylabel=ylabel, out_dir=out_dir, name=name)
            drawn = True
    if not drawn:
        skipped["clean_<env>"] = "no runs of mlp or frame_attention on clean observations with data"


def noise_grid_figure(conditions, curve: CurveMaker, ylabel: str, out_dir: Path, figures, skipped) -> None:
    """``noise_grid`` (paper Fig 4): rows noise types (appended, then added to real features), columns envs,
    one curve per arch and noise width."""
    noisy = [c for c in conditions if c.noise_type in NOISE_ORDER[1:] and curve(c) is not None]
    if not noisy:
        skipped["noise_grid"] = "no runs with observation noise have data"
        return
    envs = _envs(noisy)
    stacks: dict[str, int] = {}
    panels: dict[tuple[str, str], list[CurveSeries]] = defaultdict(list)
    for env in envs:
        mine = [c for c in noisy if c.env_id == env]
        stacks[env] = preferred_stack(c.frame_stack for c in mine)
        mine = [c for c in mine if c.frame_stack == stacks[env]]
        # Fewer dims first, then the archs in their order (an arch fa does not list last, by name).
        keys = sorted({(c.noise_type, c.noise_mode, c.noise_dims, c.arch) for c in mine},
                      key=lambda k: (k[2], order_index(k[3], ARCH_ORDER), k[3]))
        for noise_type, mode, dims, arch in keys:
            chosen = _best(c for c in mine if (c.noise_type, c.noise_mode, c.noise_dims, c.arch) == (noise_type, mode, dims, arch))
            made = chosen and curve.series(chosen, f"{ARCH_LABELS.get(arch, arch)}, {dims} dims", dims=dims)
            if made:
                panels[(noise_row(noise_type, mode), env)].append(made)
    rows = ordered_noise_rows(row for row, _ in panels)
    figures["noise_grid"] = plots.plot_noise_grid(panels, rows, envs, stacks=stacks, ylabel=ylabel, out_dir=out_dir,
                                                  row_titles={r: noise_row_title(r) for r in rows})


def _points(groups: list[ConditionSummary], x: Callable[[ConditionSummary], Any]) -> PointSeries:
    return PointSeries(
        arch=groups[0].arch, x=[x(c) for c in groups],
        mean=np.array([c.final_mean for c in groups]), low=np.array([c.final_low for c in groups]),
        high=np.array([c.final_high for c in groups]), partial=[c.partial for c in groups],
    )


def stack_sweep_figure(conditions, out_dir: Path, figures, skipped) -> None:
    """``stack_sweep``: final return against frame stack on clean observations, per arch with two or more stacks."""
    panels: dict[str, list[PointSeries]] = {}
    for env in _envs(conditions):
        clean = [c for c in conditions if c.env_id == env and c.condition.clean and c.has_data]
        series = []
        for arch in _archs(clean):
            stacks = sorted({c.frame_stack for c in clean if c.arch == arch})
            # A sweep needs at least two stacks; a lone point belongs to the ablation figure.
            if len(stacks) < 2:
                continue
            groups = [_best(c for c in clean if c.arch == arch and c.frame_stack == f) for f in stacks]
            series.append(_points(groups, lambda c: c.frame_stack))
        if series:
            panels[env] = series
    if not panels:
        skipped["stack_sweep"] = "no architecture has clean-observation results at two or more frame stacks"
        return
    figures["stack_sweep"] = plots.plot_stack_sweep(panels, out_dir=out_dir)


def ablation_figure(conditions, out_dir: Path, figures, skipped) -> None:
    """``ablation``: final return per arch and noise condition at one stack per env (the noise runs' stack)."""
    panels: dict[str, tuple[list[str], list[PointSeries]]] = {}
    stacks: dict[str, int] = {}
    for env in _envs(conditions):
        mine = [c for c in conditions if c.env_id == env and c.has_data]
        noisy_stacks = [c.frame_stack for c in mine if not c.condition.clean]
        stack = preferred_stack(noisy_stacks or [c.frame_stack for c in mine])
        mine = [c for c in mine if c.frame_stack == stack]
        if not mine:
            continue
        stacks[env] = stack
        # One x position per noise condition (type, dims, mode), in report order, shown by its label.
        noises = list(dict.fromkeys(_noise(c) for c in sorted(mine, key=ConditionSummary.sort_key)))
        labels = [next(c.noise_label for c in mine if _noise(c) == n) for n in noises]
        series = []
        for arch in _archs(mine):
            groups = [_best(c for c in mine if c.arch == arch and _noise(c) == n) for n in noises]
            groups = [g for g in groups if g is not None]
            series.append(_points(groups, lambda c: c.noise_label))
        panels[env] = (labels, series)
    if not panels:
        skipped["ablation"] = "no condition has a final eval return"
        return
    figures["ablation"] = plots.plot_ablation(panels, stacks=stacks, out_dir=out_dir)


def robustness_figure(conditions, out_dir: Path, figures, skipped) -> None:
    """``robustness``: final return against the number of noisy dims, a panel per env and noise row of the
    noise grid, a line per arch, each arch's clean final return (same stack) as a dashed level."""
    panels: dict[tuple[str, str], list[PointSeries]] = {}
    clean_levels: dict[str, dict[str, float]] = {}
    stacks: dict[str, int] = {}
    for env in _envs(conditions):
        mine = [c for c in conditions if c.env_id == env and c.has_data]
        noisy = [c for c in mine if not c.condition.clean]
        if not noisy:
            continue
        stacks[env] = stack = preferred_stack(c.frame_stack for c in noisy)
        clean_levels[env] = {c.arch: c.final_mean for c in
                             (_best(x for x in mine if x.condition.clean and x.frame_stack == stack and x.arch == a)
                              for a in _archs(mine)) if c is not None}
        for row in dict.fromkeys(noise_row(c.noise_type, c.noise_mode) for c in sorted(noisy, key=ConditionSummary.sort_key)):
            here = [c for c in noisy if c.frame_stack == stack and noise_row(c.noise_type, c.noise_mode) == row]
            series = []
            for arch in _archs(here):
                widths = sorted({c.noise_dims for c in here if c.arch == arch})
                groups = [_best(c for c in here if c.arch == arch and c.noise_dims == w) for w in widths]
                groups = [g for g in groups if g is not None]
                if groups:
                    series.append(_points(groups, lambda c: c.noise_dims))
            if series:
                panels[(row, env)] = series
    if not panels:
        skipped["robustness"] = "no run with observation noise has a final eval return"
        return
    rows = ordered_noise_rows(row for row, _ in panels)
    figures["robustness"] = plots.plot_robustness(
        panels, {r: noise_row_title(r) for r in rows}, [e for e in stacks if any(k[1] == e for k in panels)],
        clean=clean_levels, stacks=stacks, out_dir=out_dir)


def _noise(c: ConditionSummary) -> tuple[str, int, str]:
    return (c.noise_type, c.noise_dims, c.noise_mode)


def attention_figure(attention: AttentionFigure | None, out_dir: Path, figures, skipped) -> None:
    """``attention_<job>``: one job's mean attention matrix and its attention on noisy features over training."""
    if attention is None:
        skipped["attention"] = "no finished frame_attention job with noise has attention data"
        return
    run = attention.run
    name = f"attention_{run.job_id}"
    figures[name] = plots.plot_attention(
        title=f"job {run.job_id}: {run.condition.label}, seed {run.seed} ({run.status})",
        matrix=attention.matrix, matrix_step=attention.step, noisy_positions=run.noisy_positions,
        points=run.attention, out_dir=out_dir, name=name,
    )


def draw_figures(
    store: Store,
    conditions: Sequence[ConditionSummary],
    attention: AttentionFigure | None,
    *,
    metric: str,
    smoothing: int,
    out_dir: Path,
) -> tuple[dict[str, list[Path]], dict[str, str]]:
    """Draw every figure into ``out_dir``: (figure name -> [PNG, SVG], figure name -> why it was not drawn).

    The paper's figures show the paper's conditions only; the controls (conditions with a variant) are
    in controls.md and in the diagnostics figure, each on its own row.
    """

    figures: dict[str, list[Path]] = {}
    skipped: dict[str, str] = {}
    ylabel = curve_ylabel(metric, smoothing)
    curve = CurveMaker(metric, smoothing)
    paper = [c for c in conditions if not c.condition.variant]
    clean_figures(paper, curve, ylabel, out_dir, figures, skipped)
    noise_grid_figure(paper, curve, ylabel, out_dir, figures, skipped)
    stack_sweep_figure(paper, out_dir, figures, skipped)
    ablation_figure(paper, out_dir, figures, skipped)
    robustness_figure(paper, out_dir, figures, skipped)
    diagnostics_figures(store, conditions, out_dir, figures, skipped)
    attention_figure(attention, out_dir, figures, skipped)
    return figures, skipped
