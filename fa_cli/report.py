"""The report: read the database, aggregate seeds, compute statistics, write figures and tables.

A report reads only the database (jobs and metrics as the worker writes them),
so it works on a database copied from any machine, finished or not. It groups
jobs by ``condition`` (env, arch, frame stack, noise) and budget, and writes:

- figures (PNG and SVG, through :mod:`fa_cli.plots`): ``clean_<env>`` (paper
  Figs 2-3), ``noise_grid`` (Fig 4), ``stack_sweep``, ``ablation`` and
  ``attention_<job>``;
- tables: ``summary.md``, ``summary.csv``, ``summary.json``;
- ``index.md``, linking all of them with a line on what each shows.

Statistics (all documented in the tables' headers and in README):

- A condition's numbers come from its **finished** seeds. When none has
  finished, the latest eval of each unfinished seed is used and the condition is
  marked ``partial``. Running, queued, failed and cancelled jobs are always
  counted in the table, never dropped silently.
- **Intervals** are 95% percentile bootstrap intervals with
  :data:`BOOTSTRAP_RESAMPLES` resamples from ``scipy.stats.bootstrap``, with a
  fixed seed so a report is reproducible. This is rliable's stratified
  bootstrap: within one condition (one task) stratifying by task is resampling
  runs, and for two conditions each is resampled independently, as rliable's
  ``StratifiedBootstrap`` does. (``rliable.library`` itself imports the
  ``arch`` package, whose 7.x release fails to import under pandas 3, so only
  ``rliable.metrics`` is used here, for the point estimates.)
- **IQM** is ``rliable.metrics.aggregate_iqm`` over the seeds' final returns
  (a 25% trimmed mean: with fewer than 4 seeds nothing is trimmed and it equals
  the mean).
- **AUC** is the trapezoid area under a seed's eval curve divided by the span
  of its eval points, i.e. the mean eval return over training, averaged over
  seeds. The worker's first eval is at ``budget / eval_points``, not 0, so
  dividing by the span (not the whole budget) keeps it a true mean.
- **P(beats MLP)** is ``rliable.metrics.probability_of_improvement``: the
  probability that a random seed of the arch has a higher final return than a
  random seed of PPO (MLP) in the same env, stack, noise and budget (ties count
  half), with a score interval (:func:`fa_cli.claims.probability_better`) that,
  unlike a percentile bootstrap, does not collapse to [1, 1] when every pair agrees.
- **Reward without locomotion**: an Ant condition whose mean final return is
  above :data:`ANT_HIGH_RETURN` while its mean forward distance is below
  :data:`ANT_STILL_DISTANCE` metres (the paper's "scores well and stands still").
"""

from __future__ import annotations

import csv
import json
import math
import time
from collections import Counter, defaultdict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.stats
from rich.console import Console
from rich.table import Table
from rich.text import Text
from rliable import metrics as rly
from sqlalchemy import func, select

from fa_cli import claims, plots, provenance, records
from fa_cli.config import FaError
from fa_cli.plots import ARCH_LABELS, CurveSeries, PointSeries
from fa_cli.store import Attempt, Job, Metric, Store, open_store

# --- settings a reader of a report needs to know --------------------------------------

BOOTSTRAP_RESAMPLES = 2000
CONFIDENCE = 0.95
BOOTSTRAP_SEED = 0
# The Ant "scores well and stands still" flag. PyBullet's Ant earns +1 per step for
# staying up (z > 0.26) plus progress, so an ant that only stands can approach ~1000
# over a 1000-step episode, while a walking PPO policy scores ~2000-2900. 500 is well
# above a falling or flailing policy. An episode lasts 1000 steps x 0.0165 s = 16.5 s;
# under 1 m in that time is under 6 cm/s, i.e. no locomotion.
ANT_HIGH_RETURN = 500.0
ANT_STILL_DISTANCE = 1.0
# Training episodes are binned per run into this many equal bins of the budget.
TRAIN_BINS = 50
PREFERRED_STACK = 4  # the paper's stack for every noise run

NOISE_ORDER = ("none", "ramp", "uniform", "gaussian")
ARCH_ORDER = ("mlp", "frame_attention", "feature_attention", "selective_attention", "hard_gated_attention")
ENV_ORDER = ("AntBulletEnv-v0", "LunarLanderContinuous-v3")  # Fig 4: Ant left, Lunar right
BEHAVIOUR_KEYS = ("forward_distance", "forward_speed", "landed", "fuel")
METRICS = ("eval", "train")


class ReportError(FaError, RuntimeError):
    """The report cannot be built; the message says why and what to do."""


# --- what the report reads --------------------------------------------------------------


@dataclass(frozen=True)
class AttentionPoint:
    """One eval point's attention summary (:func:`fa_cli.records.attention_summary`)."""

    timestep: int
    all_to_noisy: float | None  # every query together (the mix of the two groups below)
    real_to_noisy: float | None
    noisy_to_noisy: float | None
    entropy: float | None
    uniform_share: float | None


@dataclass
class Run:
    """One job as the report sees it: its identity and its measured points, sorted by timestep."""

    job_id: int
    env_id: str
    arch: str
    condition: str
    seed: int
    status: str
    frame_stack: int
    noise_type: str
    noise_dims: int
    noise_mode: str
    noise_label: str
    budget: int
    steps_done: int
    noisy_positions: list[int]
    error: str | None
    eval_t: np.ndarray = field(default_factory=lambda: np.empty(0))
    eval_y: np.ndarray = field(default_factory=lambda: np.empty(0))
    final_behaviour: dict[str, float] = field(default_factory=dict)
    attention: list[AttentionPoint] = field(default_factory=list)
    versions: set[tuple] = field(default_factory=set)  # provenance.result_versions of its attempts
    # Training episodes binned: bin centres and mean return per non-empty bin.
    train_t: np.ndarray = field(default_factory=lambda: np.empty(0))
    train_y: np.ndarray = field(default_factory=lambda: np.empty(0))

    @property
    def final_return(self) -> float:
        return float(self.eval_y[-1]) if len(self.eval_y) else math.nan


def load_runs(store: Store, metric: str = "eval") -> list[Run]:
    """Read jobs and metrics with a few bulk SELECTs of only the needed columns.

    :param store: the database
    :param metric: ``eval`` reads eval rows only; ``train`` also reads training episodes,
        as the mean return per bin (:data:`TRAIN_BINS` equal bins of each run's budget)
    :raises ReportError: no jobs, or no metrics of the kind needed

    JSON fields are extracted by the database (``json_extract`` on SQLite, ``->``
    on PostgreSQL) so attention matrices, the bulk of an eval row, are not read.
    """
    url = store.url
    with store.read() as conn:
        job_rows = conn.execute(
            select(
                Job.id, Job.env_id, Job.arch, Job.condition, Job.seed, Job.status, Job.timesteps,
                Job.steps_done, Job.noisy_positions, Job.error,
                Job.frame_stack, Job.noise_type, Job.noise_dims, Job.noise_mode,
            ).order_by(Job.id)
        ).all()
        if not job_rows:
            raise ReportError(f"no jobs in {url}: run `fa plan SPEC` and then `fa work` first")
        eval_rows = conn.execute(
            select(
                Metric.job_id, Metric.timestep, Metric.value,
                Metric.data["behaviour"],
                Metric.data[("attention", "noise_share")].as_float(),
                Metric.data[("attention", "real_to_noisy")].as_float(),
                Metric.data[("attention", "noisy_to_noisy")].as_float(),
                Metric.data[("attention", "entropy")].as_float(),
                Metric.data[("attention", "uniform_share")].as_float(),
            )
            .where(Metric.kind == records.EVAL)
            .order_by(Metric.job_id, Metric.timestep)
        ).all()
        train_rows: list[Any] = []
        if metric == "train":
            # One row per stretch of training, its episodes as columns (fa_cli.records).
            train_rows = conn.execute(
                select(Metric.job_id, Metric.data)
                .where(Metric.kind == records.EPISODES)
                .order_by(Metric.job_id, Metric.timestep)
            ).all()
        wanted = eval_rows if metric == "eval" else train_rows
        if not wanted:
            kinds = dict(conn.execute(select(Metric.kind, func.count()).group_by(Metric.kind)).all())
            states = Counter(r.status for r in job_rows)
            jobs = f"{len(job_rows)} jobs: " + ", ".join(f"{n} {s}" for s, n in sorted(states.items()))
            if not kinds:
                raise ReportError(f"no metrics in {url} yet ({jobs}): run `fa work` first")
            if metric == "eval":
                raise ReportError(
                    f"no evaluations in {url} yet ({jobs}; only training episodes): "
                    "let `fa work` reach the first evaluation, or use --metric train"
                )
            raise ReportError(f"no training episodes in {url} ({jobs}): use --metric eval")

    runs: dict[int, Run] = {}
    for r in job_rows:
        runs[r[0]] = Run(
            job_id=r[0], env_id=r[1], arch=r[2], condition=r[3], seed=r[4], status=r[5], budget=int(r[6]),
            steps_done=int(r[7] or 0), noisy_positions=[int(p) for p in (r[8] or [])], error=r[9],
            frame_stack=int(r[10] or 1), noise_type=r[11] or "none", noise_dims=int(r[12] or 0),
            noise_mode=r[13] or "append",
            # The condition string's last part is the config's own noise label (JobConfig.condition).
            noise_label=r[3].rsplit("|", 1)[-1],
        )

    # Eval rows arrive sorted by job then timestep: split them into per-run arrays.
    by_job: dict[int, list[Any]] = defaultdict(list)
    for row in eval_rows:
        by_job[row[0]].append(row)
    for job_id, rows in by_job.items():
        run = runs.get(job_id)
        if run is None:
            continue
        run.eval_t = np.array([row[1] for row in rows], dtype=float)
        run.eval_y = np.array([row[2] for row in rows], dtype=float)
        behaviour = rows[-1][3] or {}
        run.final_behaviour = {k: float(v) for k, v in behaviour.items() if isinstance(v, (int, float))}
        run.attention = [AttentionPoint(int(row[1]), *row[4:9]) for row in rows if any(v is not None for v in row[4:9])]

    with store.read() as conn:
        for job_id, recorded in conn.execute(select(Attempt.job_id, Attempt.provenance)):
            if job_id in runs and recorded:
                runs[job_id].versions.add(provenance.result_versions(recorded))

    episodes: dict[int, list[tuple[int, float, int]]] = defaultdict(list)
    for job_id, data in train_rows:
        episodes[job_id].extend(records.expand_episodes(data))
    for job_id, triples in episodes.items():
        run = runs.get(job_id)
        if run is None or not triples:
            continue
        # Training episodes as the mean return per bin: TRAIN_BINS equal bins of the budget,
        # a bin's x at its centre (bin b covers [b, b + 1) * budget / TRAIN_BINS).
        steps = np.array([t for t, _, _ in triples], dtype=np.int64)
        returns = np.array([r for _, r, _ in triples], dtype=float)
        bins = np.minimum(steps * TRAIN_BINS // run.budget, TRAIN_BINS - 1)
        sums, counts = np.bincount(bins, returns, TRAIN_BINS), np.bincount(bins, minlength=TRAIN_BINS)
        filled = counts > 0
        run.train_t = (np.flatnonzero(filled) + 0.5) * run.budget / TRAIN_BINS
        run.train_y = sums[filled] / counts[filled]
    return list(runs.values())


# --- statistics -------------------------------------------------------------------------


def _mean_stat(x: np.ndarray, axis: int = -1) -> np.ndarray:
    return np.mean(x, axis=axis)


def _iqm_stat(x: np.ndarray, axis: int = -1) -> np.ndarray:
    # rliable.metrics.aggregate_iqm for a single task, vectorized over resamples.
    return scipy.stats.trim_mean(x, proportiontocut=0.25, axis=axis)


def bootstrap_interval(
    samples: Sequence[np.ndarray], statistic: Callable[..., np.ndarray], *, axis: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """95% percentile bootstrap interval of ``statistic`` (``scipy.stats.bootstrap``).

    Each sample is resampled independently along ``axis`` (runs), which is
    rliable's stratified bootstrap for one task.

    :param samples: one array per group; runs along ``axis``
    :param statistic: vectorized statistic taking one array per group and ``axis``
    :param axis: the runs axis
    :returns: (low, high); NaN when a group has fewer than 2 runs (no interval exists)
    """
    data = tuple(np.asarray(s, dtype=float) for s in samples)
    if any(s.shape[axis] < 2 for s in data):
        shape = np.delete(np.array(data[0].shape), axis) if data[0].ndim > 1 else ()
        nan = np.full(tuple(shape), np.nan)
        return nan, nan.copy()
    result = scipy.stats.bootstrap(
        data, statistic, n_resamples=BOOTSTRAP_RESAMPLES, confidence_level=CONFIDENCE,
        method="percentile", vectorized=True, axis=axis, rng=np.random.default_rng(BOOTSTRAP_SEED),
    )
    return np.asarray(result.confidence_interval.low), np.asarray(result.confidence_interval.high)


def iqm(values: Sequence[float]) -> float:
    """Interquartile mean of ``values`` (``rliable.metrics.aggregate_iqm``, runs x 1 task)."""
    return float(rly.aggregate_iqm(np.asarray(values, dtype=float)[:, None]))


def mean_and_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof=1) over seeds; std is NaN for one seed."""
    v = np.asarray(values, dtype=float)
    return float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else math.nan


def curve_auc(timesteps: np.ndarray, values: np.ndarray) -> float:
    """Area under an eval curve over the span of its points, divided by that span.

    That is the mean return over training (a single point is its own mean).

    :param timesteps: eval timesteps, increasing
    :param values: eval returns
    """
    t, y = np.asarray(timesteps, dtype=float), np.asarray(values, dtype=float)
    if len(t) == 0:
        return math.nan
    if len(t) == 1 or t[-1] == t[0]:
        return float(y.mean())
    return float(np.trapezoid(y, t) / (t[-1] - t[0]))


def probability_of_improvement(x: Sequence[float], y: Sequence[float]) -> tuple[float, float, float]:
    """P(a random run of X beats a random run of Y), rliable's estimator, with a 95% interval.

    The interval is the score interval of :func:`fa_cli.claims.probability_better`, not a
    percentile bootstrap: over 3 x 3 seed pairs a bootstrap collapses to [1, 1] whenever
    every pair agrees, while three seeds a side cannot rule out a coin flip.

    :param x: final returns of X's seeds
    :param y: final returns of Y's seeds
    :returns: (estimate, low, high)
    """
    xs, ys = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    estimate = float(rly.probability_of_improvement(xs[:, None], ys[:, None]))
    _, low, high = claims.probability_better(xs, ys)
    return estimate, float(low), float(high)


def reward_without_locomotion(env_id: str, mean_return: float, forward_distance: float | None) -> bool:
    """Ant scores well (> :data:`ANT_HIGH_RETURN`) but barely moves (< :data:`ANT_STILL_DISTANCE` m)."""
    if not env_id.startswith("Ant") or forward_distance is None or math.isnan(forward_distance):
        return False
    return mean_return > ANT_HIGH_RETURN and abs(forward_distance) < ANT_STILL_DISTANCE


def moving_average(values: np.ndarray, k: int) -> np.ndarray:
    """Trailing moving average over ``k`` points along the last axis (shorter windows at the start).

    Trailing, so a point never averages in evaluations that came after it.
    """
    y = np.asarray(values, dtype=float)
    if k <= 1 or y.shape[-1] == 0:
        return y
    csum = np.cumsum(y, axis=-1)
    shifted = np.zeros_like(csum)
    shifted[..., k:] = csum[..., :-k]
    counts = np.minimum(np.arange(1, y.shape[-1] + 1), k)
    return (csum - shifted) / counts


def align_curves(curves: Sequence[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray] | None:
    """Put seeds' curves on common timesteps: (grid, runs x grid matrix).

    Seeds of one config evaluate at the same steps, so this is normally exact.
    Otherwise (unfinished seeds, another eval cadence) the grid is every timestep
    inside the range all seeds cover, and each curve is interpolated onto it.
    """
    curves = [(t, y) for t, y in curves if len(t)]
    if not curves:
        return None
    first = curves[0][0]
    if all(len(t) == len(first) and np.array_equal(t, first) for t, _ in curves):
        return first, np.vstack([y for _, y in curves])
    lo, hi = max(t[0] for t, _ in curves), min(t[-1] for t, _ in curves)
    grid = np.unique(np.concatenate([t for t, _ in curves]))
    grid = grid[(grid >= lo) & (grid <= hi)]
    if len(grid) == 0:
        return None
    return grid, np.vstack([np.interp(grid, t, y) for t, y in curves])


# --- conditions -------------------------------------------------------------------------


@dataclass
class ConditionSummary:
    """The seeds of one condition and budget, and their statistics (NaN where undefined).

    :param condition: ``env|arch|F<stack>|<noise label>`` as the jobs table has it
    :param planned: jobs planned (all but cancelled), or ``seeds_required`` if larger
    :param n_used: seeds the statistics come from
    :param partial: statistics come from unfinished seeds' latest evals
    :param final_mean: mean over seeds of the final eval return
    :param auc_mean: mean over seeds of the normalized area under the eval curve
    :param p_beats_mlp: P(this arch beats PPO-MLP) in the same env, stack, noise and budget
    :param behaviour: mean over seeds of each behaviour metric at the final eval
    """

    condition: str
    env_id: str
    arch: str
    frame_stack: int
    noise_type: str
    noise_dims: int
    noise_mode: str
    noise_label: str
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
    iqm_low: float = math.nan
    iqm_high: float = math.nan
    auc_mean: float = math.nan
    p_beats_mlp: float = math.nan
    p_low: float = math.nan
    p_high: float = math.nan
    behaviour: dict[str, float] = field(default_factory=dict)
    reward_without_locomotion: bool = False
    # Attention at the final eval, mean over seeds with a 95% bootstrap CI (attention archs only).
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
    runs: list[Run] = field(default_factory=list, repr=False)
    used: list[Run] = field(default_factory=list, repr=False)

    @property
    def has_data(self) -> bool:
        return self.n_used > 0

    @property
    def finals(self) -> np.ndarray:
        return np.array([r.final_return for r in self.used])

    def row(self) -> dict[str, Any]:
        """A flat, JSON-able row (NaN becomes None)."""
        out: dict[str, Any] = {
            "condition": self.condition, "env_id": self.env_id, "arch": self.arch,
            "frame_stack": self.frame_stack, "noise": self.noise_label, "noise_type": self.noise_type,
            "noise_dims": self.noise_dims, "noise_mode": self.noise_mode, "budget": self.budget,
            "planned": self.planned, "done": self.done, "running": self.running, "queued": self.queued,
            "failed": self.failed, "cancelled": self.cancelled, "n_used": self.n_used, "partial": self.partial,
            "final_timestep": self.final_timestep,
            "final_mean": self.final_mean, "final_std": self.final_std,
            "final_ci_low": self.final_low, "final_ci_high": self.final_high,
            "iqm": self.iqm, "iqm_ci_low": self.iqm_low, "iqm_ci_high": self.iqm_high,
            "auc": self.auc_mean,
            "p_beats_mlp": self.p_beats_mlp, "p_ci_low": self.p_low, "p_ci_high": self.p_high,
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
        out["job_ids"] = " ".join(map(str, self.job_ids))
        return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in out.items()}


def _sort_key(c: ConditionSummary) -> tuple:
    env = ENV_ORDER.index(c.env_id) if c.env_id in ENV_ORDER else len(ENV_ORDER)
    noise = NOISE_ORDER.index(c.noise_type) if c.noise_type in NOISE_ORDER else len(NOISE_ORDER)
    arch = ARCH_ORDER.index(c.arch) if c.arch in ARCH_ORDER else len(ARCH_ORDER)
    return (env, c.env_id, noise, c.noise_dims, c.noise_mode, c.frame_stack, arch, c.arch, c.budget)


def summarize(runs: Iterable[Run], seeds_required: int | None = None) -> list[ConditionSummary]:
    """Group runs by condition and budget and compute each group's statistics.

    Budgets are kept apart because the condition string does not include the
    budget: a smoke phase and the paper phase of the same condition are two rows.

    :param runs: every job read from the database
    :param seeds_required: seeds each condition should have; None means as many as planned
    """
    groups: dict[tuple[str, int], list[Run]] = defaultdict(list)
    for run in runs:
        groups[(run.condition, run.budget)].append(run)

    summaries: list[ConditionSummary] = []
    for (condition, budget), members in groups.items():
        first = members[0]
        s = ConditionSummary(
            condition=condition, env_id=first.env_id, arch=first.arch, frame_stack=first.frame_stack,
            noise_type=first.noise_type, noise_dims=first.noise_dims, noise_mode=first.noise_mode,
            noise_label=first.noise_label, budget=budget, runs=sorted(members, key=lambda r: r.seed),
        )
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
    summaries.sort(key=_sort_key)
    _fill_improvement(summaries)
    return summaries


def _fill_statistics(s: ConditionSummary) -> None:
    s.n_used = len(s.used)
    if not s.used:
        return
    finals = s.finals
    s.final_timestep = int(min(r.eval_t[-1] for r in s.used))
    s.final_mean, s.final_std = mean_and_std(finals)
    low, high = bootstrap_interval((finals,), _mean_stat)
    s.final_low, s.final_high = float(low), float(high)
    s.iqm = iqm(finals)
    low, high = bootstrap_interval((finals,), _iqm_stat)
    s.iqm_low, s.iqm_high = float(low), float(high)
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
            low, high = bootstrap_interval((values,), _mean_stat)
            setattr(s, name, float(values.mean()))
            setattr(s, f"{name}_low", float(low))
            setattr(s, f"{name}_high", float(high))
    entropies = [a.entropy for a in finals_attention if a.entropy is not None]
    if entropies:
        s.attention_entropy = float(np.mean(entropies))
    shares = [a.uniform_share for a in finals_attention if a.uniform_share is not None]
    if shares:
        s.uniform_share = float(np.mean(shares))
    s.version_sets = len(set().union(*(r.versions for r in s.used)))


def load_provenance(store: Store) -> list[dict[str, Any]]:
    """What trained the jobs: one entry per distinct software and machine, with its attempt count."""
    groups: Counter[str] = Counter()
    with store.read() as conn:
        for (recorded,) in conn.execute(select(Attempt.provenance)):
            if recorded:
                entry = {k: recorded.get(k) for k in ("fa", "git_commit", "git_dirty", "python", "packages", "host", "cpu")}
                groups[json.dumps(entry, sort_keys=True)] += 1
    return [{**json.loads(key), "attempts": n} for key, n in sorted(groups.items(), key=lambda kv: -kv[1])]


def _fill_improvement(summaries: list[ConditionSummary]) -> None:
    baseline = {
        (s.env_id, s.frame_stack, s.noise_label, s.budget): s
        for s in summaries if s.arch == "mlp" and s.has_data
    }
    for s in summaries:
        mlp = baseline.get((s.env_id, s.frame_stack, s.noise_label, s.budget))
        if s.arch == "mlp" or mlp is None or not s.has_data:
            continue
        s.p_beats_mlp, s.p_low, s.p_high = probability_of_improvement(s.finals, mlp.finals)


# --- the report -------------------------------------------------------------------------


@dataclass
class ReportResult:
    """What :func:`build_report` wrote and computed.

    :param db: the database URL (password hidden)
    :param out_dir: the output folder
    :param metric: ``eval`` or ``train`` (what the learning curves show)
    :param conditions: one summary per condition and budget, in report order
    :param figures: figure name -> [PNG path, SVG path]
    :param skipped: figure name -> why it was not drawn
    :param tables: the summary tables (Markdown, CSV, JSON)
    :param index: ``index.md``
    :param status_counts: jobs per status over the whole database
    :param failed_jobs: id, condition, seed and first error line of each failed job
    :param attention_job: the job the attention figure shows, if any
    :param seconds: time taken
    :param provenance: the distinct software and machines that trained the jobs (:func:`load_provenance`)
    """

    db: str
    out_dir: Path
    metric: str
    conditions: list[ConditionSummary]
    figures: dict[str, list[Path]]
    skipped: dict[str, str]
    tables: list[Path]
    index: Path
    status_counts: dict[str, int]
    failed_jobs: list[dict[str, Any]]
    attention_job: int | None
    seconds: float
    provenance: list[dict[str, Any]] = field(default_factory=list)
    claims: list[claims.ClaimResult] = field(default_factory=list)


@dataclass
class _Attention:
    run: Run
    matrix: np.ndarray
    step: int


def build_report(
    store: Store | str | None,
    out_dir: Path | str,
    *,
    metric: str = "eval",
    smoothing: int = 0,
    attention_job: int | None = None,
    seeds_required: int | None = None,
    claims_file: Path | str | None = None,
) -> ReportResult:
    """Read the database and write figures, tables and ``index.md`` into ``out_dir``.

    Everything is read and checked before anything is written, so an unusable
    database or a bad ``attention_job`` leaves no output folder behind.

    :param store: an open :class:`~fa_cli.store.Store`, or a URL / path to open read-only
    :param out_dir: output folder (created)
    :param metric: ``eval`` (deterministic eval returns) or ``train`` (training episode
        returns, binned into :data:`TRAIN_BINS` bins per run) for the learning curves;
        tables always use eval returns
    :param smoothing: trailing moving average over this many curve points (0 or 1: none)
    :param attention_job: job for the attention figure; None picks the finished noisy
        frame_attention job with the most eval points
    :param seeds_required: seeds a condition should have (the "planned" count); None: as planned
    :param claims_file: a claims file (:mod:`fa_cli.claims`) to evaluate into ``claims.md``
    :raises ReportError: no jobs, no metrics yet, bad arguments or an unusable attention job
    :raises StoreError: the database cannot be opened
    """
    started = time.perf_counter()
    if metric not in METRICS:
        raise ReportError(f"unknown metric {metric!r}: use one of {', '.join(METRICS)}")
    if smoothing < 0:
        raise ReportError(f"smoothing must be >= 0 points (got {smoothing})")
    if seeds_required is not None and seeds_required < 1:
        raise ReportError(f"seeds_required must be >= 1 (got {seeds_required})")
    if not isinstance(store, Store):
        store = open_store(store, create=False)
    out_dir = Path(out_dir)

    claim_list = claims.load_claims(Path(claims_file)) if claims_file is not None else None
    runs = load_runs(store, metric)
    conditions = summarize(runs, seeds_required)
    attention = _choose_attention(store, runs, attention_job)
    claim_results = claims.evaluate(claim_list, conditions) if claim_list is not None else []

    try:  # find an unwritable --out now, as one line, not half-way through the figures
        out_dir.mkdir(parents=True, exist_ok=True)
        probe = out_dir / ".fa-write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise ReportError(f"cannot write the report to {out_dir}: {exc.strerror or exc}; pass another --out") from None
    figures: dict[str, list[Path]] = {}
    skipped: dict[str, str] = {}
    ylabel = _ylabel(metric, smoothing)
    curve = _CurveMaker(metric, smoothing)

    _clean_figures(conditions, curve, ylabel, out_dir, figures, skipped)
    _noise_grid(conditions, curve, ylabel, out_dir, figures, skipped)
    _stack_sweep(conditions, out_dir, figures, skipped)
    _ablation(conditions, out_dir, figures, skipped)
    from fa_cli.diagnostics import diagnostics_figures  # PPO's KL, clip fraction, entropy, explained variance

    diagnostics_figures(store, conditions, out_dir, figures, skipped)
    if attention is None:
        skipped["attention"] = "no finished frame_attention job with noise has attention data"
    else:
        run = attention.run
        name = f"attention_{run.job_id}"
        figures[name] = plots.plot_attention(
            title=f"job {run.job_id}: {run.condition}, seed {run.seed} ({run.status})",
            matrix=attention.matrix, matrix_step=attention.step, noisy_positions=run.noisy_positions,
            points=run.attention, out_dir=out_dir, name=name,
        )

    status_counts = dict(sorted(Counter(r.status for r in runs).items()))
    failed_jobs = [
        {"job_id": r.job_id, "condition": r.condition, "seed": r.seed,
         "error": (r.error or "").strip().splitlines()[-1][:200] if (r.error or "").strip() else ""}
        for r in runs if r.status == "failed"
    ]
    result = ReportResult(
        db=store.url, out_dir=out_dir, metric=metric, conditions=conditions, figures=figures,
        skipped=skipped, tables=[], index=out_dir / "index.md", status_counts=status_counts,
        failed_jobs=failed_jobs, attention_job=attention.run.job_id if attention else None, seconds=0.0,
        provenance=load_provenance(store), claims=claim_results,
    )
    result.tables = _write_tables(result, smoothing)
    if claim_list is not None:
        result.tables += claims.write(claim_results, Path(claims_file), out_dir)
    _write_index(result, smoothing)
    result.seconds = time.perf_counter() - started
    return result


def _ylabel(metric: str, smoothing: int) -> str:
    label = "eval return (deterministic)" if metric == "eval" else "training episode return"
    if smoothing > 1:
        label += f"\n(moving average of {smoothing})"
    return label


class _CurveMaker:
    """Aggregated learning curves of conditions, computed once each."""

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
        matrix = moving_average(matrix, self.smoothing)
        low, high = bootstrap_interval((matrix,), _mean_stat, axis=0)
        mean = matrix.mean(axis=0)
        # One seed has no interval: draw no band rather than a made-up one.
        low = np.where(np.isnan(low), mean, low)
        high = np.where(np.isnan(high), mean, high)
        return grid, mean, low, high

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


def _preferred_stack(stacks: Iterable[int]) -> int | None:
    counts = Counter(stacks)
    if not counts:
        return None
    if PREFERRED_STACK in counts:
        return PREFERRED_STACK
    return max(counts, key=lambda f: (counts[f], -f))


def _clean_figures(conditions, curve: _CurveMaker, ylabel: str, out_dir: Path, figures, skipped) -> None:
    drawn = False
    for env in _envs(conditions):
        clean = [c for c in conditions if c.env_id == env and c.noise_type == "none"
                 and c.arch in ("mlp", "frame_attention") and curve(c) is not None]
        if not clean:
            continue
        # Prefer a stack both archs share (F=4 first); else each arch's own preferred stack.
        by_arch = {a: {c.frame_stack for c in clean if c.arch == a} for a in ("mlp", "frame_attention")}
        shared = by_arch["mlp"] & by_arch["frame_attention"]
        series = []
        for arch in ("mlp", "frame_attention"):
            stack = _preferred_stack(shared) if shared else _preferred_stack(by_arch[arch])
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


def _noise_grid(conditions, curve: _CurveMaker, ylabel: str, out_dir: Path, figures, skipped) -> None:
    noisy = [c for c in conditions if c.noise_type in NOISE_ORDER[1:] and curve(c) is not None]
    if not noisy:
        skipped["noise_grid"] = "no runs with observation noise have data"
        return
    envs = _envs(noisy)
    stacks: dict[str, int] = {}
    panels: dict[tuple[str, str], list[CurveSeries]] = defaultdict(list)
    for env in envs:
        mine = [c for c in noisy if c.env_id == env]
        stacks[env] = _preferred_stack(c.frame_stack for c in mine)
        # Reading 1 (README) is `append`; a `corrupt` run is drawn only where no append run exists.
        modes = {c.noise_mode for c in mine if c.frame_stack == stacks[env]}
        mode = "append" if "append" in modes else sorted(modes)[0]
        mine = [c for c in mine if c.frame_stack == stacks[env] and c.noise_mode == mode]
        keys = sorted({(c.noise_type, c.noise_dims, c.arch) for c in mine},
                      key=lambda k: (k[1], ARCH_ORDER.index(k[2]) if k[2] in ARCH_ORDER else 99))
        for noise_type, dims, arch in keys:
            chosen = _best(c for c in mine if (c.noise_type, c.noise_dims, c.arch) == (noise_type, dims, arch))
            made = chosen and curve.series(chosen, f"{ARCH_LABELS.get(arch, arch)}, {dims} dims", dims=dims)
            if made:
                panels[(noise_type, env)].append(made)
    rows = [t for t in NOISE_ORDER[1:] if any((t, e) in panels for e in envs)]
    figures["noise_grid"] = plots.plot_noise_grid(panels, rows, envs, stacks=stacks, ylabel=ylabel, out_dir=out_dir)


def _points(groups: list[ConditionSummary], x: Callable[[ConditionSummary], Any]) -> PointSeries:
    return PointSeries(
        arch=groups[0].arch, x=[x(c) for c in groups],
        mean=np.array([c.final_mean for c in groups]), low=np.array([c.final_low for c in groups]),
        high=np.array([c.final_high for c in groups]), partial=[c.partial for c in groups],
    )


def _stack_sweep(conditions, out_dir: Path, figures, skipped) -> None:
    panels: dict[str, list[PointSeries]] = {}
    for env in _envs(conditions):
        clean = [c for c in conditions if c.env_id == env and c.noise_type == "none" and c.has_data]
        series = []
        for arch in sorted({c.arch for c in clean}, key=lambda a: ARCH_ORDER.index(a) if a in ARCH_ORDER else 99):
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


def _ablation(conditions, out_dir: Path, figures, skipped) -> None:
    panels: dict[str, tuple[list[str], list[PointSeries]]] = {}
    stacks: dict[str, int] = {}
    for env in _envs(conditions):
        mine = [c for c in conditions if c.env_id == env and c.has_data]
        noisy_stacks = [c.frame_stack for c in mine if c.noise_type != "none"]
        stack = _preferred_stack(noisy_stacks or [c.frame_stack for c in mine])
        mine = [c for c in mine if c.frame_stack == stack]
        if not mine:
            continue
        stacks[env] = stack
        labels = [c.noise_label for c in sorted(mine, key=_sort_key)]
        labels = list(dict.fromkeys(labels))
        series = []
        for arch in sorted({c.arch for c in mine}, key=lambda a: ARCH_ORDER.index(a) if a in ARCH_ORDER else 99):
            groups = [_best(c for c in mine if c.arch == arch and c.noise_label == label) for label in labels]
            groups = [g for g in groups if g is not None]
            series.append(_points(groups, lambda c: c.noise_label))
        panels[env] = (labels, series)
    if not panels:
        skipped["ablation"] = "no condition has a final eval return"
        return
    figures["ablation"] = plots.plot_ablation(panels, stacks=stacks, out_dir=out_dir)


def _choose_attention(store: Store, runs: list[Run], job_id: int | None) -> _Attention | None:
    """The job whose attention is drawn, and the matrix of its last eval that has one."""
    if job_id is not None:
        chosen = next((r for r in runs if r.job_id == job_id), None)
        if chosen is None:
            raise ReportError(f"no job {job_id} in {store.url}: see `fa status` for job ids")
    else:
        candidates = [r for r in runs if r.arch == "frame_attention" and r.status == "done"
                      and r.noise_type != "none" and r.attention]
        if not candidates:
            return None
        chosen = max(candidates, key=lambda r: (len(r.attention), -r.job_id))
    with store.read() as conn:
        rows = conn.execute(
            select(Metric.timestep, Metric.data[("attention", "matrix")])
            .where(Metric.job_id == chosen.job_id, Metric.kind == "eval")
            .order_by(Metric.timestep.desc())
        )
        # Rows stream newest first; only the first matrix found is parsed.
        found = next(((step, m) for step, m in rows if m), None)
    if found is None:
        if job_id is not None:
            raise ReportError(
                f"job {job_id} ({chosen.condition}, {chosen.status}) has no attention data: "
                "pick an attention-arch job that has been evaluated (see `fa status`)"
            )
        return None
    return _Attention(run=chosen, matrix=np.asarray(found[1], dtype=float), step=int(found[0]))


# --- tables -----------------------------------------------------------------------------


def _fmt(value: float | None, digits: int = 1) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    return f"{value:,.{digits}f}"


def _fmt_ci(low: float, high: float, digits: int = 1) -> str:
    if math.isnan(low) or math.isnan(high):
        return "[n/a]"
    return f"[{low:,.{digits}f}, {high:,.{digits}f}]"


def _seeds_text(c: ConditionSummary) -> str:
    extra = [f"{n} {name}" for name, n in
             (("running", c.running), ("queued", c.queued), ("failed", c.failed), ("cancelled", c.cancelled)) if n]
    return f"{c.done}/{c.planned}" + (f" ({', '.join(extra)})" if extra else "")


def _behaviour_text(c: ConditionSummary) -> str:
    parts = []
    if "forward_distance" in c.behaviour:
        parts.append(f"dist {c.behaviour['forward_distance']:.2f} m")
    if "landed" in c.behaviour:
        parts.append(f"landed {100 * c.behaviour['landed']:.0f}%")
    if "fuel" in c.behaviour:
        parts.append(f"fuel {c.behaviour['fuel']:.1f}")
    return ", ".join(parts)


def _flags_text(c: ConditionSummary) -> str:
    flags = []
    if c.partial:
        flags.append(f"partial (latest evals, step >= {c.final_timestep:,})")
    if not c.has_data:
        flags.append("no evals yet")
    if c.reward_without_locomotion:
        flags.append("reward without locomotion")
    if c.version_sets > 1:
        flags.append(f"mixed versions ({c.version_sets} sets)")
    return "; ".join(flags)


def _attention_text(c: ConditionSummary) -> str:
    parts = []
    if not math.isnan(c.real_to_noisy):
        parts.append(f"{c.real_to_noisy:.2f} {_fmt_ci(c.real_to_noisy_low, c.real_to_noisy_high, 2)}")
    if not math.isnan(c.noisy_to_noisy):
        parts.append(f"{c.noisy_to_noisy:.2f} {_fmt_ci(c.noisy_to_noisy_low, c.noisy_to_noisy_high, 2)}")
    text = " / ".join(parts)
    if text and not math.isnan(c.uniform_share):
        text += f" ({c.uniform_share:.2f})"
    if not math.isnan(c.attention_entropy):
        text += ("; " if text else "") + f"H {c.attention_entropy:.2f}"
    return text


def _p_text(c: ConditionSummary) -> str:
    if math.isnan(c.p_beats_mlp):
        return ""
    return f"{c.p_beats_mlp:.2f} {_fmt_ci(c.p_low, c.p_high, 2)}"


def _md_cell(text: str) -> str:
    # A pipe splits a Markdown table cell even inside a code span unless escaped.
    return text.replace("|", "\\|")


def _write_tables(result: ReportResult, smoothing: int) -> list[Path]:
    out = result.out_dir
    rows = [c.row() for c in result.conditions]
    csv_path, json_path, md_path = out / "summary.csv", out / "summary.json", out / "summary.md"

    columns = list(dict.fromkeys(k for row in rows for k in row))
    with csv_path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in columns})

    payload = {
        "database": result.db,
        "metric": result.metric,
        "smoothing": smoothing,
        "status_counts": result.status_counts,
        "settings": _settings(),
        "conditions": rows,
        "failed_jobs": result.failed_jobs,
        "figures": {name: [p.name for p in paths] for name, paths in result.figures.items()},
        "skipped_figures": result.skipped,
        "attention_job": result.attention_job,
        "provenance": result.provenance,
    }
    json_path.write_text(json.dumps(payload, indent=2) + "\n")

    lines = [
        "# Summary",
        "",
        f"Database `{result.db}`; jobs: " + ", ".join(f"{n} {s}" for s, n in result.status_counts.items()) + ".",
        "",
        "Final = eval return at each seed's last evaluation, mean ± sample std over the seeds used. "
        "IQM = rliable interquartile mean with a 95% stratified-bootstrap interval "
        f"({BOOTSTRAP_RESAMPLES} resamples). AUC = mean eval return over training (trapezoid area / span "
        "of eval points). P(>mlp) = rliable probability that a seed of this arch beats a PPO-MLP seed "
        "in the same env, stack, noise and budget. Seeds = finished / planned; statistics use finished "
        "seeds only, or, marked partial, the latest eval of unfinished ones when none has finished. "
        f"Reward without locomotion = Ant mean return > {ANT_HIGH_RETURN:g} with mean forward distance "
        f"< {ANT_STILL_DISTANCE:g} m. Attention (attention archs with noise, final eval, mean over seeds "
        "[95% CI]): the attention mass a real-feature query puts on noisy keys, and a noisy query puts on "
        "noisy keys, against k/d, the share a uniform row would give; H = mean entropy of an attention row "
        "in nats. Mixed versions = the seeds used ran on different Python/torch/SB3/gymnasium/pybullet/numpy "
        "versions (see index.md).",
        "",
        "| Condition | Budget | Seeds | Final (mean ± std) | IQM [95% CI] | AUC | P(>mlp) [95% CI] | Behaviour "
        "| Attention real→noisy / noisy→noisy (k/d) | Flags |",
        "|---|---:|---|---:|---|---:|---|---|---|---|",
    ]
    for c in result.conditions:
        final = f"{_fmt(c.final_mean)} ± {_fmt(c.final_std)}" if c.has_data else "n/a"
        iqm_text = f"{_fmt(c.iqm)} {_fmt_ci(c.iqm_low, c.iqm_high)}" if c.has_data else "n/a"
        lines.append(
            f"| `{_md_cell(c.condition)}` | {c.budget:,} | {_seeds_text(c)} | {final} | {iqm_text} | {_fmt(c.auc_mean)} "
            f"| {_p_text(c)} | {_behaviour_text(c)} | {_attention_text(c)} | {_flags_text(c)} |"
        )
    if result.failed_jobs:
        lines += ["", "## Failed jobs", "", "| Job | Condition | Seed | Last error line |", "|---:|---|---:|---|"]
        for f in result.failed_jobs:
            lines.append(f"| {f['job_id']} | `{_md_cell(f['condition'])}` | {f['seed']} | {_md_cell(f['error'])} |")
    md_path.write_text("\n".join(lines) + "\n")
    return [md_path, csv_path, json_path]


def _settings() -> dict[str, Any]:
    return {
        "bootstrap_resamples": BOOTSTRAP_RESAMPLES,
        "confidence": CONFIDENCE,
        "bootstrap": "scipy.stats.bootstrap, percentile, runs resampled within each group",
        "ant_high_return": ANT_HIGH_RETURN,
        "ant_still_distance_m": ANT_STILL_DISTANCE,
        "train_bins": TRAIN_BINS,
        "std": "sample (ddof=1)",
        "auc": "trapezoid over eval points / span of eval points",
    }


_FIGURE_NOTES = {
    "diagnostics": "PPO's approximate KL, clip fraction, entropy loss and explained variance at every update, "
                   "one line per condition, mean over seeds with a 95% bootstrap band (fa_cli/diagnostics.py)",
    "clean": "learning curves on clean observations, PPO-MLP (red) against Frame Attention (blue), "
             "mean over seeds with a 95% bootstrap band (paper Figs 2-3)",
    "noise_grid": "learning curves under observation noise: rows ramp / uniform / gaussian, columns env, "
                  "orange PPO-MLP, purple Frame Attention, line style = number of noisy dims (paper Fig 4)",
    "stack_sweep": "final eval return against frame stack on clean observations, mean with 95% bootstrap CI",
    "ablation": "final eval return per architecture and noise condition, mean with 95% bootstrap CI",
    "attention": "the job's mean attention matrix at its last eval (noisy features marked red on both axes), "
                 "the attention mass real-feature queries and noisy queries put on noisy keys over training "
                 "against the uniform share k/d, and the entropy of attention rows against its maximum ln d",
}


def _figure_note(name: str) -> str:
    return _FIGURE_NOTES.get(name.split("_")[0] if name.startswith(("clean_", "attention_", "diagnostics_")) else name, "")


def _write_index(result: ReportResult, smoothing: int) -> None:
    curves = "eval returns" if result.metric == "eval" else f"training episode returns ({TRAIN_BINS} bins per run)"
    if smoothing > 1:
        curves += f", moving average of {smoothing} points"
    lines = [
        "# fa report",
        "",
        f"Database `{result.db}`. Learning curves show {curves}. Jobs: "
        + ", ".join(f"{n} {s}" for s, n in result.status_counts.items()) + ".",
        "",
        "## Figures",
        "",
    ]
    for name, paths in result.figures.items():
        links = " · ".join(f"[{p.suffix[1:].upper()}]({p.name})" for p in paths)
        lines.append(f"- **{name}** ({links}): {_figure_note(name)}.")
    if result.skipped:
        lines += ["", "Not drawn:", ""]
        lines += [f"- **{name}**: {why}." for name, why in result.skipped.items()]
    lines += [
        "",
        "## Tables",
        "",
        "- [summary.md](summary.md): per condition, seeds finished / planned with running, queued, failed and "
        "cancelled counts, final return, IQM, AUC, P(beats PPO-MLP), behaviour and flags.",
        "- [summary.csv](summary.csv): the same, one row per condition and budget, for spreadsheets.",
        "- [summary.json](summary.json): the same plus settings, failed jobs' errors and the figure list.",
    ]
    if result.claims:
        counts = Counter(r.verdict for r in result.claims)
        lines.append("- [claims.md](claims.md): the paper's claims evaluated on this database ("
                     + ", ".join(f"{counts[v]} {v}" for v in claims.VERDICTS) + "); claims.json for programs.")
    if result.provenance:
        lines += ["", "## What trained these jobs", "",
                  "| Attempts | fa (commit) | Python | torch | SB3 | gymnasium | pybullet | numpy | Host | CPU |",
                  "|---:|---|---|---|---|---|---|---|---|---|"]
        for entry in result.provenance:
            packages = entry.get("packages") or {}
            commit = (entry.get("git_commit") or "")[:10] + ("+changes" if entry.get("git_dirty") else "")
            cells = [str(entry["attempts"]), f"{entry.get('fa')} ({commit or 'no checkout'})", entry.get("python")]
            cells += [packages.get(k) for k in ("torch", "stable-baselines3", "gymnasium", "pybullet", "numpy")]
            cells += [entry.get("host"), entry.get("cpu")]
            lines.append("| " + " | ".join(_md_cell(str(c or "?")) for c in cells) + " |")
    result.index.write_text("\n".join(lines) + "\n")


# --- terminal ---------------------------------------------------------------------------


def print_summary(result: ReportResult, console: Console | None = None) -> Table:
    """Print the per-condition summary as a rich Table (and what was written) and return the table.

    :param result: what :func:`build_report` returned
    :param console: where to print; None makes a new :class:`rich.console.Console`
    """
    console = console or Console()
    table = Table(title=f"fa report: {result.db}", caption=f"written to {result.out_dir}/ (index.md)")
    for name, justify in (("Condition", "left"), ("Seeds", "left"), ("Final mean ± std", "right"),
                          ("IQM [95% CI]", "right"), ("AUC", "right"), ("P(>mlp)", "right"),
                          ("Behaviour", "left"), ("Flags", "left")):
        table.add_column(name, justify=justify)
    # Show the budget next to a condition only where one condition has several budgets.
    several = Counter(c.condition for c in result.conditions)
    several = {k: n > 1 for k, n in several.items()}
    for c in result.conditions:
        style = "yellow" if c.partial else ("dim" if not c.has_data else None)
        cells = (
            f"{c.condition} @{c.budget:,}" if several[c.condition] else c.condition,
            _seeds_text(c),
            f"{_fmt(c.final_mean)} ± {_fmt(c.final_std)}" if c.has_data else "n/a",
            f"{_fmt(c.iqm)} {_fmt_ci(c.iqm_low, c.iqm_high)}" if c.has_data else "n/a",
            _fmt(c.auc_mean),
            _p_text(c),
            _behaviour_text(c),
            _flags_text(c),
        )
        # Text, not markup: "[n/a]" and "[1.0, 2.0]" must print as written.
        table.add_row(*(Text(cell) for cell in cells), style=style)
    console.print(table)
    if result.skipped:
        console.print(Text("not drawn: " + "; ".join(f"{k} ({v})" for k, v in result.skipped.items())))
    return table



def print_claims(result: ReportResult, console: Console) -> None:
    """The claims and their verdicts, one line each."""
    colours = {"supported": "green", "contradicted": "red", "inconclusive": "yellow"}
    table = Table(title="claims (rule: claims.md)")
    for name in ("claim", "effect [95% CI]", "P(a>b) [95% CI]", "verdict"):
        table.add_column(name)
    unplanned = [r for r in result.claims if r.why.startswith("not planned")]
    for r in result.claims:
        if r in unplanned:
            continue
        digits = 3 if r.claim.test == "attention_below_uniform" else 1
        effect = f"{_fmt(r.effect, digits)} {_fmt_ci(r.low, r.high, digits)}"
        p = "" if math.isnan(r.p_better) else f"{r.p_better:.2f} {_fmt_ci(r.p_low, r.p_high, 2)}"
        verdict = Text(r.verdict + (f" ({r.why})" if r.verdict == "inconclusive" else ""), style=colours[r.verdict])
        table.add_row(Text(r.claim.id), Text(effect), Text(p), verdict)
    console.print(table)
    if unplanned:
        console.print(Text(f"{len(unplanned)} claim(s) compare conditions this database does not plan (see claims.md)"))
