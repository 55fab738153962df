"""The controls: runs that depart from the paper's setup on purpose, each beside the paper's condition.

A control is a condition with a variant (:attr:`fa_cli.config.JobConfig.variant`: ``normalize``,
``noise-x0.078``, ``attention-both``, ``clip-per-module``). It tests another explanation of a
result, so it is read against the paper's condition it departs from (same env, stack, noise and
budget, no variant), never pooled with it. For each control, attention arch and setting,
``controls.md`` gives, on one endpoint:

- the attention arch's effect over PPO-MLP in the paper's setup;
- the same under the control where PPO-MLP ran the control too, else the control's attention arch
  against the paper's PPO-MLP (marked);
- what the control changed for each arch: control minus paper.

Each difference comes with its Welch 95% interval (two or more finished seeds a side). No verdicts:
the table says what the numbers are; what they mean for a claim is the reader's to state.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fa_cli.report.data import Condition
from fa_cli.report.estimators import CONFIDENCE, welch_interval
from fa_cli.report.stats import ConditionSummary

# What each variant tag tests (the phases of jobs/paper.toml labelled as controls).
CONTROL_QUESTIONS = {
    "normalize": "input scale: VecNormalize on observations and rewards",
    "noise-x": "input scale: the same noise at the real features' scale",
    "attention-both": "where attention sits: the extractor before the critic too (the paper's Fig. 1)",
    "clip-per-module": "the clip: extractor, actor and critic each clipped on its own",
}


@dataclass(frozen=True)
class Contrast:
    """mean(a) - mean(b) on one endpoint, with its Welch interval (NaN below two seeds a side)."""

    effect: float
    low: float
    high: float
    n_a: int
    n_b: int

    @classmethod
    def of(cls, a: np.ndarray, b: np.ndarray) -> Contrast | None:
        if len(a) == 0 or len(b) == 0:
            return None
        if len(a) < 2 or len(b) < 2:
            return cls(float(np.mean(a) - np.mean(b)), math.nan, math.nan, len(a), len(b))
        return cls(*welch_interval(a, b), len(a), len(b))

    def text(self) -> str:
        interval = "" if math.isnan(self.low) else f" [{self.low:.1f}, {self.high:.1f}]"
        return f"{self.effect:+.1f}{interval} ({self.n_a} vs {self.n_b})"


@dataclass(frozen=True)
class ControlRow:
    """One control of one attention arch in one setting (its ``condition`` is the control's)."""

    condition: Condition
    budget: int
    question: str
    attention_over_ppo_paper: Contrast | None
    attention_over_ppo_control: Contrast | None
    ppo_ran_the_control: bool
    control_on_attention: Contrast | None
    control_on_ppo: Contrast | None


def question_of(variant: str) -> str:
    """What a variant's tags test, ``; ``-joined (an unknown tag is named as it is)."""
    return "; ".join(next((q for tag, q in CONTROL_QUESTIONS.items() if part.startswith(tag)), part)
                     for part in variant.split("+"))


def control_rows(conditions: Sequence[ConditionSummary], endpoint: str) -> list[ControlRow]:
    """The controls among ``conditions``, each against its paper condition, on ``endpoint``."""
    values = {(c.condition, c.budget): (np.empty(0) if c.partial else c.endpoint(endpoint)) for c in conditions}
    rows = []
    for c in conditions:
        control = c.condition
        if not control.variant or control.arch == "mlp":
            continue
        paper = dataclasses.replace(control, variant="")
        ppo_paper, ppo_control = dataclasses.replace(paper, arch="mlp"), dataclasses.replace(control, arch="mlp")
        ppo_ran = (ppo_control, c.budget) in values

        def seeds(condition: Condition, budget: int = c.budget) -> np.ndarray:
            return values.get((condition, budget), np.empty(0))

        rows.append(ControlRow(
            condition=control, budget=c.budget, question=question_of(control.variant),
            attention_over_ppo_paper=Contrast.of(seeds(paper), seeds(ppo_paper)),
            attention_over_ppo_control=Contrast.of(seeds(control), seeds(ppo_control if ppo_ran else ppo_paper)),
            ppo_ran_the_control=ppo_ran,
            control_on_attention=Contrast.of(seeds(control), seeds(paper)),
            control_on_ppo=Contrast.of(seeds(ppo_control), seeds(ppo_paper)) if ppo_ran else None,
        ))
    return rows


def _cell(contrast: Contrast | None) -> str:
    return contrast.text() if contrast is not None else "-"


def write_controls(conditions: Sequence[ConditionSummary], endpoint: str, out_dir: Path) -> Path | None:
    """Write ``controls.md`` (see the module's docstring); None where no condition is a control."""
    rows = control_rows(conditions, endpoint)
    if not rows:
        return None
    lines = [
        "# Controls: each against the paper's condition it departs from",
        "",
        f"Endpoint `{endpoint}` (the claims file's primary endpoint), finished seeds only. Each cell: mean "
        f"difference [Welch {CONFIDENCE:.0%} interval] (seeds a vs b); no interval below two seeds a side. "
        "\"Under the control\" compares both archs under it where PPO-MLP ran it; where it did not (the "
        "control changes only what an attention arch has), the control's attention arch is compared with the "
        "paper's PPO-MLP, marked †. Controls are labelled departures from the paper's setup, not its results.",
        "",
        "| Control (what it tests) | Setting | Arch | Budget | Arch − PPO, paper's setup | Arch − PPO, under the control "
        "| Control − paper, the arch | Control − paper, PPO |",
        "|---|---|---|---:|---|---|---|---|",
    ]
    for row in rows:
        c = row.condition
        setting = f"{c.env_id} F{c.frame_stack} {c.noise_label}"
        under = _cell(row.attention_over_ppo_control) + ("" if row.ppo_ran_the_control or row.attention_over_ppo_control is None else " †")
        lines.append(f"| `{c.variant}` ({row.question}) | {setting} | {c.arch} | {row.budget:,} "
                     f"| {_cell(row.attention_over_ppo_paper)} | {under} | {_cell(row.control_on_attention)} "
                     f"| {_cell(row.control_on_ppo)} |")
    path = out_dir / "controls.md"
    path.write_text("\n".join(lines) + "\n")
    return path
