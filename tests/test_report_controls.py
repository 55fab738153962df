"""The controls table: each control against the paper's condition it departs from, with Welch intervals."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.stats

from fa_cli.report.controls import control_rows, question_of, write_controls
from fa_cli.report.data import Condition, Run
from fa_cli.report.stats import summarize

LUNAR = "LunarLanderContinuous-v3"
BUDGET = 8000


def _runs(arch: str, noise: tuple[str, int], variant: str, returns: list[float]) -> list[Run]:
    condition = Condition(LUNAR, arch, 4, noise[0], noise[1], "append", variant)
    return [Run(100 + i, condition, "p", seed, "done", BUDGET, BUDGET, [], None,
                eval_t=np.arange(1, 9) * 1000.0, eval_y=np.full(8, value))
            for i, (seed, value) in enumerate(enumerate(returns))]


def _welch(a: list[float], b: list[float]) -> tuple[float, float, float]:
    a_, b_ = np.array(a), np.array(b)
    va, vb = a_.var(ddof=1) / len(a_), b_.var(ddof=1) / len(b_)
    df = (va + vb) ** 2 / (va ** 2 / (len(a_) - 1) + vb ** 2 / (len(b_) - 1))
    half = scipy.stats.t.ppf(0.975, df) * np.sqrt(va + vb)
    effect = a_.mean() - b_.mean()
    return effect, effect - half, effect + half


def test_each_control_is_read_against_its_paper_condition(tmp_path: Path) -> None:
    fa_paper, ppo_paper = [150.0, 170.0, 160.0], [-30.0, 10.0, -40.0]
    fa_norm, ppo_norm = [180.0, 190.0, 200.0], [150.0, 130.0, 170.0]
    fa_both = [100.0, 120.0]
    runs = (_runs("frame_attention", ("uniform", 20), "", fa_paper) + _runs("mlp", ("uniform", 20), "", ppo_paper)
            + _runs("frame_attention", ("uniform", 20), "normalize", fa_norm) + _runs("mlp", ("uniform", 20), "normalize", ppo_norm)
            + _runs("frame_attention", ("uniform", 20), "attention-both", fa_both))
    rows = {r.condition.variant: r for r in control_rows(summarize(runs), "eval_last25")}
    assert set(rows) == {"normalize", "attention-both"}  # PPO-MLP's own control is read beside the attention arch's

    normalize = rows["normalize"]
    assert normalize.ppo_ran_the_control
    for contrast, (a, b) in ((normalize.attention_over_ppo_paper, (fa_paper, ppo_paper)),
                             (normalize.attention_over_ppo_control, (fa_norm, ppo_norm)),
                             (normalize.control_on_attention, (fa_norm, fa_paper)),
                             (normalize.control_on_ppo, (ppo_norm, ppo_paper))):
        assert contrast is not None
        assert (contrast.effect, contrast.low, contrast.high) == pytest.approx(_welch(a, b))
        assert (contrast.n_a, contrast.n_b) == (len(a), len(b))

    # PPO-MLP has no critic extractor to move: the control's arch is set against the paper's PPO-MLP.
    both = rows["attention-both"]
    assert not both.ppo_ran_the_control and both.control_on_ppo is None
    assert both.attention_over_ppo_control is not None
    assert both.attention_over_ppo_control.effect == pytest.approx(np.mean(fa_both) - np.mean(ppo_paper))

    path = write_controls(summarize(runs), "eval_last25", tmp_path)
    assert path is not None
    text = path.read_text()
    assert "| `normalize` (input scale: VecNormalize on observations and rewards) | LunarLanderContinuous-v3 F4 uniform-20 " \
           "| frame_attention | 8,000 | +180.0 [" in text
    assert "(2 vs 3) †" in text  # marked: against the paper's PPO-MLP


def test_no_controls_no_table_and_every_tag_named(tmp_path: Path) -> None:
    runs = _runs("frame_attention", ("none", 0), "", [1.0, 2.0]) + _runs("mlp", ("none", 0), "", [3.0, 4.0])
    assert write_controls(summarize(runs), "eval_last25", tmp_path) is None
    assert not (tmp_path / "controls.md").exists()
    assert question_of("normalize+noise-x0.078").startswith("input scale: VecNormalize")
    assert "real features' scale" in question_of("noise-x0.45")
    assert question_of("something-new") == "something-new"


def test_a_control_is_a_setting_of_its_own_never_paired_or_ranked_with_the_papers() -> None:
    runs = (_runs("frame_attention", ("ramp", 100), "", [-140.0, -126.0, -156.0]) + _runs("mlp", ("ramp", 100), "", [221.0, 205.0, 271.0])
            + _runs("frame_attention", ("ramp", 100), "clip-per-module", [-138.0, 225.0, 293.0])
            + _runs("frame_attention", ("uniform", 20), "normalize", [180.0, 190.0, 200.0])
            + _runs("mlp", ("uniform", 20), "normalize", [150.0, 130.0, 170.0]))
    by_label = {c.condition.label: c for c in summarize(runs)}
    paper = by_label["LunarLanderContinuous-v3|frame_attention|F4|ramp-100"]
    clip = by_label["LunarLanderContinuous-v3|frame_attention|F4|ramp-100|clip-per-module"]
    normalize = by_label["LunarLanderContinuous-v3|frame_attention|F4|uniform-20|normalize"]
    assert paper.mlp is by_label["LunarLanderContinuous-v3|mlp|F4|ramp-100"]
    assert clip.mlp is None and clip.setting_key() != paper.setting_key()  # no PPO-MLP ran this control
    assert normalize.mlp is by_label["LunarLanderContinuous-v3|mlp|F4|uniform-20|normalize"]
    assert clip.setting_label == "LunarLanderContinuous-v3|F4|ramp-100|clip-per-module"
