"""The report's statistics: t intervals, IQM, probability of improvement, AUC, and the
per-condition summaries built from them (:func:`summarize`).

Nothing here reads the database or writes a file; every number a table or a figure shows
comes from here. The rules (see also the README):

- A condition's numbers come from its **finished** seeds. When none has
  finished, the latest eval of each unfinished seed is used and the condition is
  marked ``partial``. Running, queued, failed and cancelled jobs are always
  counted in the table, never dropped silently.
- **Intervals** for a mean over seeds are Student t 95% intervals
  (:func:`t_interval`: mean +/- t_{0.975, n-1} s / sqrt(n), ``scipy.stats.t``). A
  percentile bootstrap over 3 seeds is the seeds' min-max and covers the mean far
  less than 95% of the time; the t interval holds its level at any n for normal
  seeds (tests/test_report.py simulates it at n = 3, 5, 10). One seed has no interval.
- **IQM** is ``rliable.metrics.aggregate_iqm`` over the seeds' final returns
  (a 25% trimmed mean: with fewer than 4 seeds nothing is trimmed and it equals
  the mean), shown without an interval: no interval for it holds its level at a
  handful of seeds.
- **AUC** is the trapezoid area under a seed's eval curve divided by the span
  of its eval points, i.e. the mean eval return over training, averaged over
  seeds. The worker's first eval is at ``budget / eval_points``, not 0, so
  dividing by the span (not the whole budget) keeps it a true mean.
- **P(beats MLP)** is ``rliable.metrics.probability_of_improvement``: the
  probability that a random seed of the arch has a higher final return than a
  random seed of PPO (MLP) in the same env, stack, noise and budget (ties count
  half), with a score interval (:func:`fa_cli.report.estimators.probability_better`) that,
  unlike a percentile bootstrap, does not collapse to [1, 1] when every pair agrees.
- **Reward without locomotion**: an Ant condition whose mean final return is
  above :data:`ANT_HIGH_RETURN` while its mean forward distance is below
  :data:`ANT_STILL_DISTANCE` metres (the paper's "scores well and stands still").
"""

from __future__ import annotations

import math
from collections import Counter, defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fa_cli.report import behaviour
from fa_cli.report.estimators import curve_auc, iqm, mean_and_std, probability_of_improvement, t_interval, welch_interval
from fa_cli.report.data import Condition, Run

# The Ant "scores well and stands still" flag. PyBullet's Ant earns +1 per step for
# staying up (z > 0.26) plus progress, so an ant that only stands can approach ~1000
# over a 1000-step episode, while a walking PPO policy scores ~2000-2900. 500 is well
# above a falling or flailing policy. An episode lasts 1000 steps x 0.0165 s = 16.5 s;
# under 1 m in that time is under 6 cm/s, i.e. no locomotion.
ANT_HIGH_RETURN = 500.0
ANT_STILL_DISTANCE = 1.0
BEHAVIOUR_KEYS = ("forward_distance", "forward_speed", "landed", "fuel")


def reward_without_locomotion(env_id: str, mean_return: float, forward_distance: float | None) -> bool:
    """Ant scores well (> :data:`ANT_HIGH_RETURN`) but barely moves (< :data:`ANT_STILL_DISTANCE` m)."""
    if not env_id.startswith("Ant") or forward_distance is None or math.isnan(forward_distance):
        return False
    return mean_return > ANT_HIGH_RETURN and abs(forward_distance) < ANT_STILL_DISTANCE


# --- conditions -----------------------------------------------------------------------------


@dataclass
class ConditionSummary:
    """The seeds of one condition and budget, and their statistics (NaN where undefined).

    :param condition: env, arch, stack and noise (:class:`~fa_cli.report.data.Condition`)
    :param planned: jobs planned (all but cancelled), or ``seeds_required`` if larger
    :param n_used: seeds the statistics come from
    :param partial: statistics come from unfinished seeds' latest evals
    :param final_mean: mean over seeds of the final eval return (``final_low``, ``final_high``: its t 95% interval)
    :param auc_mean: mean over seeds of the normalized area under the eval curve
    :param p_beats_mlp: P(this arch beats PPO-MLP) in the same env, stack, noise and budget
    :param behaviour: mean over seeds of each behaviour metric at the final eval
    """

    condition: Condition
    budget: int
    planned: int = 0
    done: int = 0
    running: int = 0
    queued: int = 0
    failed: int = 0
    cancelled: int = 0
    job_ids: list[int] = field(default_factory=list)
    n_used: int = 0
    partial: bool = False
    final_timestep: int | None = None
    final_mean: float = math.nan
    final_std: float = math.nan
    final_low: float = math.nan
    final_high: float = math.nan
    iqm: float = math.nan
    auc_mean: float = math.nan
    p_beats_mlp: float = math.nan
    p_low: float = math.nan
    p_high: float = math.nan
    # mean(final) - mean(PPO-MLP's final) in the same setting, with its Welch 95% interval.
    diff_mlp: float = math.nan
    diff_mlp_low: float = math.nan
    diff_mlp_high: float = math.nan
    mlp: ConditionSummary | None = field(default=None, repr=False)  # that PPO-MLP condition
    behaviour: dict[str, float] = field(default_factory=dict)
    reward_without_locomotion: bool = False
    # Attention at the final eval, mean over seeds with a t 95% interval (attention archs only).
    real_to_noisy: float = math.nan
    real_to_noisy_low: float = math.nan
    real_to_noisy_high: float = math.nan
    noisy_to_noisy: float = math.nan
    noisy_to_noisy_low: float = math.nan
    noisy_to_noisy_high: float = math.nan
    uniform_share: float = math.nan
    attention_entropy: float = math.nan
    # Software that trained the seeds used: distinct (python, torch, SB3, ...) version sets.
    version_sets: int = 0
    # Eval episodes' outcomes over the primary window (fa_cli.report.behaviour.episode_outcomes),
    # whether any were derived from stored lengths, and each collapsed seed's reasons.
    outcomes: dict[str, int] = field(default_factory=dict)
    outcomes_derived: bool = False
    collapsed: dict[int, list[str]] = field(default_factory=dict)
    runs: list[Run] = field(default_factory=list, repr=False)
    used: list[Run] = field(default_factory=list, repr=False)

    # The condition's fields, read through (figures and tables select on them).
    @property
    def env_id(self) -> str:
        return self.condition.env_id

    @property
    def arch(self) -> str:
        return self.condition.arch

    @property
    def frame_stack(self) -> int:
        return self.condition.frame_stack

    @property
    def noise_type(self) -> str:
        return self.condition.noise_type

    @property
    def noise_dims(self) -> int:
        return self.condition.noise_dims

    @property
    def noise_mode(self) -> str:
        return self.condition.noise_mode

    @property
    def noise_label(self) -> str:
        return self.condition.noise_label

    @property
    def has_data(self) -> bool:
        return self.n_used > 0

    @property
    def finals(self) -> np.ndarray:
        return np.array([r.final_return for r in self.used])

    def sort_key(self) -> tuple:
        return (*self.condition.sort_key(), self.budget)

    def setting_key(self) -> tuple:
        """What architectures are compared within: env, frame stack, noise, variant and budget (a
        control is a setting of its own: never ranked or paired with the paper's conditions)."""
        c = self.condition
        return (c.env_id, c.frame_stack, c.noise_type, c.noise_dims, c.noise_mode, c.variant, self.budget)

    @property
    def setting_label(self) -> str:
        """``env|F<stack>|<noise>[|<variant>]``: the condition's label without its arch."""
        c = self.condition
        label = f"{c.env_id}|F{c.frame_stack}|{c.noise_label}"
        return f"{label}|{c.variant}" if c.variant else label

    def endpoint(self, name: str) -> np.ndarray:
        """Each used seed's value of endpoint ``name`` (:data:`fa_cli.report.behaviour.ENDPOINTS`), NaNs dropped."""
        values = np.array([behaviour.endpoint_value(r, name) for r in self.used], dtype=float)
        return values[~np.isnan(values)]

    def finals_by_seed(self) -> str:
        """Each used seed's final eval return, ``seed:return`` in seed order (three seeds are best shown, not
        summarized), a collapsed seed marked ``(collapsed: why)``."""
        return " ".join(
            f"{r.seed}:{r.final_return:.1f}" + (f" (collapsed: {'; '.join(self.collapsed[r.seed])})" if r.seed in self.collapsed else "")
            for r in sorted(self.used, key=lambda r: r.seed)
        )

    def row(self) -> dict[str, Any]:
        """A flat, JSON-able row (NaN becomes None)."""
        c = self.condition
        out: dict[str, Any] = {
            "condition": c.label, "env_id": c.env_id, "arch": c.arch,
            "frame_stack": c.frame_stack, "noise": c.noise_label, "noise_type": c.noise_type,
            "noise_dims": c.noise_dims, "noise_mode": c.noise_mode, "budget": self.budget,
            "planned": self.planned, "done": self.done, "running": self.running, "queued": self.queued,
            "failed": self.failed, "cancelled": self.cancelled, "n_used": self.n_used, "partial": self.partial,
            "final_timestep": self.final_timestep,
            "final_mean": self.final_mean, "final_std": self.final_std,
            "final_ci_low": self.final_low, "final_ci_high": self.final_high,
            "iqm": self.iqm,
            "auc": self.auc_mean,
            "p_beats_mlp": self.p_beats_mlp, "p_ci_low": self.p_low, "p_ci_high": self.p_high,
            "minus_mlp": self.diff_mlp, "minus_mlp_ci_low": self.diff_mlp_low, "minus_mlp_ci_high": self.diff_mlp_high,
        }
        for key in BEHAVIOUR_KEYS:
            out[key] = self.behaviour.get(key, math.nan)
        for key in sorted(set(self.behaviour) - set(BEHAVIOUR_KEYS)):
            out[key] = self.behaviour[key]
        out["reward_without_locomotion"] = self.reward_without_locomotion
        out.update(
            attn_real_to_noisy=self.real_to_noisy, attn_real_to_noisy_ci_low=self.real_to_noisy_low,
            attn_real_to_noisy_ci_high=self.real_to_noisy_high, attn_noisy_to_noisy=self.noisy_to_noisy,
            attn_noisy_to_noisy_ci_low=self.noisy_to_noisy_low, attn_noisy_to_noisy_ci_high=self.noisy_to_noisy_high,
            attn_uniform_share=self.uniform_share, attn_entropy=self.attention_entropy,
            mixed_versions=self.version_sets > 1,
        )
        out["outcomes"] = dict(self.outcomes)
        out["outcomes_derived_from_lengths"] = self.outcomes_derived
        out["collapsed_seeds"] = {str(seed): why for seed, why in self.collapsed.items()}
        out["job_ids"] = " ".join(map(str, self.job_ids))
        out["finals_by_seed"] = self.finals_by_seed()
        return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in out.items()}


def summarize(runs: Iterable[Run], seeds_required: int | None = None) -> list[ConditionSummary]:
    """Group runs by condition and budget and compute each group's statistics, in report order.

    Budgets are kept apart because a condition does not include the budget: a smoke
    phase and the paper phase of the same condition are two rows.

    :param runs: every job read from the database
    :param seeds_required: seeds each condition should have; None means as many as planned
    """
    groups: dict[tuple[Condition, int], list[Run]] = defaultdict(list)
    for run in runs:
        groups[(run.condition, run.budget)].append(run)

    summaries: list[ConditionSummary] = []
    for (condition, budget), members in groups.items():
        s = ConditionSummary(condition=condition, budget=budget, runs=sorted(members, key=lambda r: r.seed))
        states = Counter(r.status for r in members)
        s.done, s.running, s.queued = states["done"], states["running"], states["queued"]
        s.failed, s.cancelled = states["failed"], states["cancelled"]
        s.planned = max(len(members) - s.cancelled, seeds_required or 0)
        s.job_ids = sorted(r.job_id for r in members)
        finished = [r for r in s.runs if r.status == "done" and len(r.eval_y)]
        unfinished = [r for r in s.runs if r.status != "done" and len(r.eval_y)]
        s.used, s.partial = (finished, False) if finished else (unfinished, bool(unfinished))
        _fill_statistics(s)
        summaries.append(s)
    summaries.sort(key=ConditionSummary.sort_key)
    _fill_improvement(summaries)
    return summaries


def _fill_statistics(s: ConditionSummary) -> None:
    s.n_used = len(s.used)
    if not s.used:
        return
    finals = s.finals
    s.final_timestep = int(min(r.eval_t[-1] for r in s.used))
    s.final_mean, s.final_std = mean_and_std(finals)
    _, s.final_low, s.final_high = t_interval(finals)
    s.iqm = iqm(finals)
    s.auc_mean = float(np.mean([curve_auc(r.eval_t, r.eval_y) for r in s.used]))
    keys = sorted({k for r in s.used for k in r.final_behaviour})
    for key in keys:
        values = [r.final_behaviour[key] for r in s.used if key in r.final_behaviour]
        s.behaviour[key] = float(np.mean(values))
    s.reward_without_locomotion = reward_without_locomotion(
        s.env_id, s.final_mean, s.behaviour.get("forward_distance")
    )
    finals_attention = [r.attention[-1] for r in s.used if r.attention]
    for name in ("real_to_noisy", "noisy_to_noisy"):
        values = np.array([getattr(a, name) for a in finals_attention if getattr(a, name) is not None], dtype=float)
        if len(values):
            mean, low, high = t_interval(values)
            setattr(s, name, mean)
            setattr(s, f"{name}_low", low)
            setattr(s, f"{name}_high", high)
    entropies = [a.entropy for a in finals_attention if a.entropy is not None]
    if entropies:
        s.attention_entropy = float(np.mean(entropies))
    shares = [a.uniform_share for a in finals_attention if a.uniform_share is not None]
    if shares:
        s.uniform_share = float(np.mean(shares))
    s.version_sets = len(set().union(*(r.versions for r in s.used)))
    counts: Counter[str] = Counter()
    for r in s.used:
        seed_counts, derived = behaviour.episode_outcomes(r)
        counts.update(seed_counts)
        s.outcomes_derived |= derived
    s.outcomes = dict(counts)


def mark_collapsed(summaries: Sequence[ConditionSummary], explained: dict[int, dict[str, Any]]) -> None:
    """Flag each summary's collapsed seeds (:func:`fa_cli.report.behaviour.collapse_reasons`).

    :param explained: per job id, PPO diagnostics as :func:`fa_cli.report.diagnostics.load_diagnostics` gives them
    """
    for s in summaries:
        by_job = behaviour.attach(s.used, explained)
        s.collapsed = {r.seed: by_job[r.job_id] for r in s.used if r.job_id in by_job}


def _fill_improvement(summaries: list[ConditionSummary]) -> None:
    """P(beats MLP) and the difference of mean finals against the MLP condition of the same env, stack,
    noise and budget."""
    baseline = {s.setting_key(): s for s in summaries if s.arch == "mlp" and s.has_data}
    for s in summaries:
        mlp = baseline.get(s.setting_key())
        if s.arch == "mlp" or mlp is None or not s.has_data:
            continue
        s.mlp = mlp
        s.p_beats_mlp, s.p_low, s.p_high = probability_of_improvement(s.finals, mlp.finals)
        s.diff_mlp, s.diff_mlp_low, s.diff_mlp_high = welch_interval(s.finals, mlp.finals)
