"""Outcomes from the env's own verdict (and honestly derived for older rows), endpoints and the collapse flag."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from fa_cli.report.behaviour import (
    DERIVED, collapse_reasons, endpoint_value, episode_outcomes, last_points, outcome_text, time_limit,
)
from fa_cli.report.data import Condition, Run, train_last_share

LUNAR = "LunarLanderContinuous-v3"


def _run(points: int = 8, env: str = LUNAR) -> Run:
    return Run(1, Condition(env, "mlp", 4, "none", 0, "append"), "p", 0, "done", 1000 * points, 1000 * points, [], None,
               eval_t=np.arange(1, points + 1) * 1000.0, eval_y=np.arange(points, dtype=float) * 10)


def test_endpoints_of_one_seed() -> None:
    run = _run(20)
    assert last_points(20) == 5 and last_points(8) == 2 and last_points(1) == 1
    assert endpoint_value(run, "eval_last25") == pytest.approx(np.mean([150, 160, 170, 180, 190]))
    assert endpoint_value(run, "eval_final") == 190.0
    assert endpoint_value(run, "eval_auc") == pytest.approx(95.0)  # a straight line: its mean
    assert np.isnan(endpoint_value(run, "train_last10"))
    run.train_last = train_last_share([(100, 5.0, 10), (18_500, 1.0, 10), (19_900, 3.0, 10)], 20_000)
    assert endpoint_value(run, "train_last10") == pytest.approx(2.0)
    with pytest.raises(ValueError, match="unknown endpoint"):
        endpoint_value(run, "best")


def test_older_rows_outcome_is_derived_from_the_time_limit_and_labelled() -> None:
    assert time_limit(LUNAR) == 1000
    run = _run(4)
    # Older rows: lengths only. 1000 = truncated by the time limit; shorter = terminated by the env.
    run.eval_lengths = [[1000] * 5, [1000] * 5, [1000, 1000, 1000, 300, 1000], [1000] * 5]
    run.eval_outcomes = [{}, {}, {}, {}]
    counts, derived = episode_outcomes(run)  # the last 25% of 4 points: the last one
    assert counts == Counter(timed_out=5) and derived
    counts, derived = episode_outcomes(run, share=0.5)
    assert counts == Counter(timed_out=9, **{DERIVED: 1}) and derived
    assert outcome_text(counts, derived) == "ended (landed or crashed) 10%, timed out 90% (derived from lengths)"
    # New rows carry the env's verdict: used as stored, not derived.
    run.eval_outcomes = [{}, {}, {}, {"landed": 3, "crashed": 1, "timed_out": 1}]
    counts, derived = episode_outcomes(run)
    assert counts == Counter(landed=3, crashed=1, timed_out=1) and not derived
    assert outcome_text(counts, derived) == "landed 60%, crashed 20%, timed out 20%"


def test_collapse_flag() -> None:
    run = _run(8)
    run.eval_behaviour = [{"fuel": 30.0}] * 4 + [{"fuel": 0.0}] * 4
    run.eval_action_std = [0.5] * 8
    assert collapse_reasons(run) == ["never fires (fuel 0 at 4 of 4 late evals)"]
    run.eval_behaviour = [{"fuel": 30.0}] * 8
    assert collapse_reasons(run) == []
    run.eval_action_std = [0.5] * 4 + [0.0] * 4
    assert collapse_reasons(run) == ["eval actions barely vary (std < 0.001)"]
    run.eval_action_std = [None] * 8  # older rows: not stored, no flag
    steps = np.arange(0, 8000, 500, dtype=float)
    ev = np.where(steps >= 4000, 0.0, 0.6)
    assert collapse_reasons(run, (steps, ev)) == ["critic explains no variance (|EV| < 0.001 at 7 late updates)"]
    assert collapse_reasons(run, (steps, np.where(steps >= 4000, 0.3, 0.6))) == []
    # An Ant seed has no fuel; only the actions and the critic can flag it.
    ant = _run(8, "AntBulletEnv-v0")
    ant.eval_behaviour = [{"forward_distance": 0.0}] * 8
    assert collapse_reasons(ant) == []
