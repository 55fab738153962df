"""Behaviour from the env's own outcome, the endpoints a claim is judged on, and the collapse flag.

**Outcome.** Eval rows written by the current worker store each episode's ``outcome``, the env's own
verdict (:class:`fa_cli.envs.BehaviourRecorder`): LunarLander ``landed`` / ``crashed`` /
``timed_out``, Ant ``fell`` / ``timed_out``. Older rows store only each episode's return and length
(and a pose probe, ``landed``, that is not the env's verdict). For them the outcome is derived from
what is stored, and labelled so: an episode whose length reached the env's time limit was truncated
(``timed_out``: the env never paid LunarLander's +100 or -100); a shorter one was terminated by the env
(``ended``: landed or crashed; the stored rows cannot tell which).

**Endpoints** (:data:`ENDPOINTS`): the number a seed contributes to a claim. A claims file names its
primary endpoint and its sensitivity endpoints before the tally is read.

**Collapse** (:func:`collapse_reasons`): a seed whose policy degenerated, flagged beside the seed:
its deterministic eval actions barely vary (``action_std`` below :data:`ACTION_STD_FLOOR` at every eval
of the last half, where stored), it never fires an engine (LunarLander: ``fuel`` 0 at every eval of
the last half), or its critic explains no variance (``|explained variance|`` below :data:`EV_FLOOR` at
every PPO update of the last half of training).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from typing import Any

import numpy as np

from fa_cli.report.data import TRAIN_LAST_SHARE, Run
from fa_cli.report.estimators import curve_auc

LAST_SHARE = 0.25  # the primary endpoint's window: the last 25% of eval points
ENDPOINTS = {
    "eval_last25": "mean deterministic eval return over the last 25% of eval points",
    "eval_final": "the final eval alone",
    "train_last10": f"training-episode return over the last {TRAIN_LAST_SHARE:.0%} of steps",
    "eval_auc": "area under the eval curve over its span (the mean eval return over training)",
    "distance_last25": "Ant: mean forward distance of the eval episodes over the last 25% of eval points (metres)",
}
# ``eval_at_<step>``: the eval return at the last eval point at or before that step (a published
# score taken at its own budget, e.g. eval_at_2000000).
EVAL_AT = "eval_at_"


def known_endpoint(name: str) -> bool:
    """Whether ``name`` is an endpoint :func:`endpoint_value` computes."""
    return name in ENDPOINTS or (name.startswith(EVAL_AT) and name[len(EVAL_AT):].isdigit())


def endpoint_text(name: str) -> str:
    if name in ENDPOINTS:
        return ENDPOINTS[name]
    return f"the eval return at the last eval point at or before step {int(name[len(EVAL_AT):]):,}"
ACTION_STD_FLOOR = 1e-3
EV_FLOOR = 1e-3
DERIVED = "ended"  # an older row's terminated episode: landed or crashed, not told apart


def last_points(n: int, share: float = LAST_SHARE) -> int:
    """How many of ``n`` eval points form the last ``share`` of them (at least one): 20 -> 5."""
    return max(1, math.ceil(share * n - 1e-9)) if n else 0


def endpoint_value(run: Run, name: str) -> float:
    """One seed's value of endpoint ``name`` (:data:`ENDPOINTS`); NaN where the run has none."""

    y = run.eval_y
    if name == "train_last10":
        return run.train_last
    if not len(y):
        return math.nan
    if name == "eval_last25":
        return float(np.mean(y[-last_points(len(y)):]))
    if name == "eval_final":
        return float(y[-1])
    if name == "eval_auc":
        return curve_auc(run.eval_t, y)
    if name == "distance_last25":
        window = run.eval_behaviour[-last_points(len(y)):]
        values = [b["forward_distance"] for b in window if "forward_distance" in b]
        return float(np.mean(values)) if values else math.nan
    if known_endpoint(name) and name.startswith(EVAL_AT):
        at = int(name[len(EVAL_AT):])
        before = np.flatnonzero(run.eval_t <= at)
        return float(y[before[-1]]) if len(before) else math.nan
    raise ValueError(f"unknown endpoint {name!r}: use one of {', '.join(ENDPOINTS)}")


def time_limit(env_id: str) -> int | None:
    """The env's registered time limit (``max_episode_steps``), or None."""
    import gymnasium as gym

    try:
        return gym.spec(env_id).max_episode_steps
    except Exception:  # an env this gymnasium does not register: no derivation by length
        return None


def episode_outcomes(run: Run, share: float = LAST_SHARE) -> tuple[Counter[str], bool]:
    """The outcomes of the eval episodes in the last ``share`` of the run's eval points.

    :returns: (episodes per outcome, derived): derived is True when some point's outcomes were
        derived from stored lengths (older rows: ``timed_out`` or :data:`DERIVED`)
    """
    n = len(run.eval_y)
    counts: Counter[str] = Counter()
    derived = False
    limit = None
    for i in range(n - last_points(n, share), n):
        stored = run.eval_outcomes[i] if i < len(run.eval_outcomes) else {}
        if stored:
            counts.update(stored)
            continue
        lengths = run.eval_lengths[i] if i < len(run.eval_lengths) else []
        if not lengths:
            continue
        if limit is None:
            limit = time_limit(run.condition.env_id) or -1
        derived = True
        for length in lengths:
            counts["timed_out" if limit > 0 and length >= limit else DERIVED] += 1
    return counts, derived


def collapse_reasons(run: Run, explained_variance: tuple[np.ndarray, np.ndarray] | None = None) -> list[str]:
    """Why a seed's policy looks collapsed (empty when it does not): see the module docstring.

    :param run: the seed, with its eval points
    :param explained_variance: (steps, values) of PPO's ``train/explained_variance`` at every update
    """
    reasons = []
    n = len(run.eval_t)
    half = run.budget / 2
    late = [i for i in range(n) if run.eval_t[i] > half]
    stds = [run.eval_action_std[i] for i in late if i < len(run.eval_action_std) and run.eval_action_std[i] is not None]
    if stds and max(stds) < ACTION_STD_FLOOR:
        reasons.append(f"eval actions barely vary (std < {ACTION_STD_FLOOR:g})")
    if run.condition.env_id.startswith("LunarLander"):
        fuel = [run.eval_behaviour[i].get("fuel") for i in late if i < len(run.eval_behaviour)]
        fuel = [f for f in fuel if f is not None]
        if fuel and max(fuel) == 0.0:
            reasons.append(f"never fires (fuel 0 at {len(fuel)} of {len(fuel)} late evals)")
    if explained_variance is not None:
        steps, values = explained_variance
        mask = steps > half
        if mask.sum() >= 2 and float(np.max(np.abs(values[mask]))) < EV_FLOOR:
            reasons.append(f"critic explains no variance (|EV| < {EV_FLOOR:g} at {int(mask.sum())} late updates)")
    return reasons


def outcome_text(counts: Counter[str] | dict[str, int], derived: bool) -> str:
    """``timed out 100%`` style text of outcome counts, ``(derived from lengths)`` where derived."""
    total = sum(counts.values())
    if not total:
        return ""
    order = ("landed", "crashed", DERIVED, "fell", "timed_out", "terminated")
    names = sorted(counts, key=lambda k: (order.index(k) if k in order else len(order), k))
    words = {DERIVED: "ended (landed or crashed)", "timed_out": "timed out"}
    text = ", ".join(f"{words.get(k, k)} {100 * counts[k] / total:.0f}%" for k in names if counts[k])
    return text + (" (derived from lengths)" if derived else "")


def attach(runs: Sequence[Run], explained: dict[int, dict[str, Any]]) -> dict[int, list[str]]:
    """Collapse reasons of every run that has any, by job id."""
    out = {}
    for run in runs:
        reasons = collapse_reasons(run, explained.get(run.job_id, {}).get("train/explained_variance"))
        if reasons:
            out[run.job_id] = reasons
    return out
