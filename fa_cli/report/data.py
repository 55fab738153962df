"""What a report reads: jobs and metrics as typed records, rows read by column name.

Everything here is a bulk ``SELECT`` of only the columns a report needs; JSON
fields are extracted by the database (``json_extract`` on SQLite, ``->`` on
PostgreSQL), so attention matrices, the bulk of an eval row, are read only for
the one job the attention figure shows (:func:`load_attention_matrix`).

A job's condition is a :class:`Condition`, built from the ``jobs`` table's own
columns (env, arch, frame stack, noise type, dims and mode); its label
``env|arch|F<stack>|<noise label>`` is rendered from those fields, never parsed.
"""

from __future__ import annotations

import json
import math
from collections import Counter, defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from sqlalchemy import func, select

from fa_cli import records
from fa_cli import host as provenance
from fa_cli.architectures import ARCH_ORDER  # the registry's order: MLP first, then the attention variants
from fa_cli.config import NoiseConfig
from fa_cli.errors import FaError
from fa_cli.planning.estimate import ESTIMATED, RateModel, measured_totals, planned_rate, rate_group
from fa_cli.states import Outcome
from fa_cli.db.engine import Store, sound_job, unsound_jobs
from fa_cli.db.models import Attempt, Job, Metric

METRICS = ("eval", "train")
# Training episodes are binned per run into this many equal bins of the budget.
TRAIN_BINS = 50

# The order conditions are reported and drawn in.
NOISE_ORDER = ("none", "ramp", "uniform", "gaussian")
ENV_ORDER = ("AntBulletEnv-v0", "LunarLanderContinuous-v3")  # Fig 4: Ant left, Lunar right


class ReportError(FaError, RuntimeError):
    """The report cannot be built; the message says why and what to do."""


def order_index(value: str, order: tuple[str, ...]) -> int:
    """Position of ``value`` in ``order``; anything not listed comes after every listed value."""
    return order.index(value) if value in order else len(order)


@dataclass(frozen=True)
class Condition:
    """What a report groups seeds by: env, arch, frame stack and noise (not the seed, budget or phase).

    :param env_id: gymnasium id
    :param arch: architecture name
    :param frame_stack: frames stacked F
    :param noise_type: ``none``, ``ramp``, ``uniform`` or ``gaussian``
    :param noise_dims: noisy dimensions k (0 for ``none``)
    :param noise_mode: ``append`` or ``corrupt``
    :param variant: how the runs depart from the paper's setup (:attr:`fa_cli.config.JobConfig.variant`;
        ``""`` for none): a control is a condition of its own
    """

    env_id: str
    arch: str
    frame_stack: int
    noise_type: str = "none"
    noise_dims: int = 0
    noise_mode: str = "append"
    variant: str = ""

    @property
    def clean(self) -> bool:
        return self.noise_type == "none"

    @property
    def noise_label(self) -> str:
        """``clean``, ``uniform-20``, ``ramp-8-corrupt``: :attr:`fa_cli.config.NoiseConfig.label`."""
        return NoiseConfig(self.noise_type, self.noise_dims, self.noise_mode).label

    @property
    def label(self) -> str:
        """``env|arch|F<stack>|<noise label>[|<variant>]``, as :attr:`fa_cli.config.JobConfig.condition` writes it."""
        label = f"{self.env_id}|{self.arch}|F{self.frame_stack}|{self.noise_label}"
        return f"{label}|{self.variant}" if self.variant else label

    def __str__(self) -> str:
        return self.label

    def sort_key(self) -> tuple:
        """Report order: env (Ant first), noise type, dims, mode, stack, variant, then arch (MLP first)."""
        return (order_index(self.env_id, ENV_ORDER), self.env_id, order_index(self.noise_type, NOISE_ORDER),
                self.noise_dims, self.noise_mode, self.frame_stack, self.variant, order_index(self.arch, ARCH_ORDER), self.arch)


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
    condition: Condition
    phase: str
    seed: int
    status: str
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
    # Per eval point: each episode's return and length, the env's outcome counts (rows that store
    # them; {} for older rows), the spread of the deterministic actions (None where not stored)
    # and the behaviour means (LunarLander's ``fuel``, Ant's ``forward_distance``, ...).
    eval_returns: list[list[float]] = field(default_factory=list)
    eval_lengths: list[list[int]] = field(default_factory=list)
    eval_outcomes: list[dict[str, int]] = field(default_factory=list)
    eval_action_std: list[float | None] = field(default_factory=list)
    eval_behaviour: list[dict[str, float]] = field(default_factory=list)
    # The mean return of the training episodes that ended in the last 10% of the budget (the
    # paper's metric); NaN when none is stored there.
    train_last: float = math.nan
    # Its ended attempts' steps and worker seconds (claim to end): its measured steps/s.
    attempt_steps: int = 0
    attempt_seconds: float = 0.0

    @property
    def steps_per_second(self) -> float:
        return self.attempt_steps / self.attempt_seconds if self.attempt_seconds > 0 else math.nan

    @property
    def final_return(self) -> float:
        return float(self.eval_y[-1]) if len(self.eval_y) else math.nan


def load_runs(store: Store, metric: str = "eval") -> list[Run]:
    """Read jobs and metrics with a few bulk SELECTs of only the needed columns.

    :param store: the database
    :param metric: ``eval`` reads eval rows only; ``train`` also reads training episodes,
        as the mean return per bin (:data:`TRAIN_BINS` equal bins of each run's budget)
    :raises ReportError: no jobs, or no metrics of the kind needed
    """
    url = store.url
    with store.read() as conn:
        job_rows = conn.execute(
            select(
                Job.id, Job.phase, Job.env_id, Job.arch, Job.seed, Job.status, Job.timesteps,
                Job.steps_done, Job.noisy_positions, Job.error,
                Job.frame_stack, Job.noise_type, Job.noise_dims, Job.noise_mode, Job.condition,
            ).where(sound_job(store)).order_by(Job.id)
        ).all()
        if not job_rows:
            raise _no_jobs_error(store, url)
        eval_rows = conn.execute(
            select(
                Metric.job_id, Metric.timestep, Metric.value,
                Metric.data["behaviour"].label("behaviour"),
                Metric.data["returns"].label("returns"),
                Metric.data["lengths"].label("lengths"),
                Metric.data["outcomes"].label("outcomes"),
                Metric.data["action_std"].as_float().label("action_std"),
                Metric.data[("attention", "noise_share")].as_float().label("all_to_noisy"),
                Metric.data[("attention", "real_to_noisy")].as_float().label("real_to_noisy"),
                Metric.data[("attention", "noisy_to_noisy")].as_float().label("noisy_to_noisy"),
                Metric.data[("attention", "entropy")].as_float().label("entropy"),
                Metric.data[("attention", "uniform_share")].as_float().label("uniform_share"),
            )
            .where(Metric.kind == records.EVAL)
            .order_by(Metric.job_id, Metric.timestep)
        ).all()
        # One row per stretch of training, its episodes as columns (fa_cli.records): the train
        # curves' data, and the training-return endpoint of every claim.
        train_rows = conn.execute(
            select(Metric.job_id, Metric.data)
            .where(Metric.kind == records.EPISODES)
            .order_by(Metric.job_id, Metric.timestep)
        ).all()
        wanted = eval_rows if metric == "eval" else train_rows
        if not wanted:
            raise _no_metrics_error(conn, url, job_rows, metric)
    runs = {r.id: _run_of(r) for r in job_rows}
    _attach_evals(runs, eval_rows)
    _attach_attempts(store, runs)
    _attach_episodes(runs, train_rows, metric)
    return list(runs.values())


def _no_jobs_error(store: Store, url: str) -> ReportError:
    bad = unsound_jobs(store)
    if bad:
        return ReportError(f"no job row in {url} that fa can read: skipped {bad[0]}"
                           + (f" and {len(bad) - 1} more (`fa status` names them)" if len(bad) > 1 else ""))
    return ReportError(f"no jobs in {url}: run `fa plan SPEC` and then `fa work` first")


def _no_metrics_error(conn: Any, url: str, job_rows: Sequence[Any], metric: str) -> ReportError:
    kinds = dict(conn.execute(select(Metric.kind, func.count()).group_by(Metric.kind)).all())
    states = Counter(r.status for r in job_rows)
    jobs = f"{len(job_rows)} jobs: " + ", ".join(f"{n} {s}" for s, n in sorted(states.items()))
    if not kinds:
        return ReportError(f"no metrics in {url} yet ({jobs}): run `fa work` first")
    if metric == "eval":
        return ReportError(
            f"no evaluations in {url} yet ({jobs}; only training episodes): "
            "let `fa work` reach the first evaluation, or use --metric train"
        )
    return ReportError(f"no training episodes in {url} ({jobs}): use --metric eval")


def _run_of(r: Any) -> Run:
    """A job row as a :class:`Run` without its metrics."""
    condition = Condition(
        env_id=r.env_id, arch=r.arch, frame_stack=int(r.frame_stack or 1), noise_type=r.noise_type or "none",
        noise_dims=int(r.noise_dims or 0), noise_mode=r.noise_mode or "append",
        variant=(r.condition or "").split("|", 4)[4] if (r.condition or "").count("|") >= 4 else "",
    )
    return Run(
        job_id=r.id, condition=condition, phase=r.phase, seed=r.seed, status=r.status, budget=int(r.timesteps),
        steps_done=int(r.steps_done or 0), noisy_positions=[int(p) for p in (r.noisy_positions or [])],
        error=r.error,
    )


def _attach_evals(runs: dict[int, Run], eval_rows: Sequence[Any]) -> None:
    """Eval rows arrive sorted by job then timestep: split them into per-run arrays."""
    by_job: dict[int, list[Any]] = defaultdict(list)
    for row in eval_rows:
        by_job[row.job_id].append(row)
    for job_id, rows in by_job.items():
        run = runs.get(job_id)
        if run is None:
            continue
        run.eval_t = np.array([row.timestep for row in rows], dtype=float)
        run.eval_y = np.array([row.value for row in rows], dtype=float)
        behaviour = rows[-1].behaviour or {}
        run.final_behaviour = {k: float(v) for k, v in behaviour.items() if isinstance(v, (int, float))}
        run.attention = [point for point in map(_attention_point, rows) if point is not None]
        run.eval_returns = [[float(v) for v in _json(row.returns) or []] for row in rows]
        run.eval_lengths = [[int(v) for v in _json(row.lengths) or []] for row in rows]
        run.eval_outcomes = [{str(k): int(v) for k, v in (_json(row.outcomes) or {}).items()} for row in rows]
        run.eval_action_std = [None if row.action_std is None else float(row.action_std) for row in rows]
        run.eval_behaviour = [
            {k: float(v) for k, v in (_json(row.behaviour) or {}).items() if isinstance(v, (int, float))} for row in rows
        ]


def _attach_attempts(store: Store, runs: dict[int, Run]) -> None:
    """Each run's result versions and its ended attempts' seconds and steps."""
    with store.read() as conn:
        for row in conn.execute(select(Attempt.job_id, Attempt.provenance)):
            if row.job_id in runs and row.provenance:
                runs[row.job_id].versions.add(provenance.result_versions(row.provenance))
        for job_id, seconds, steps in conn.execute(
            select(Attempt.job_id, func.sum(Attempt.ended_at - Attempt.started_at), func.sum(Attempt.end_step - Attempt.start_step))
            .where(Attempt.ended_at.is_not(None)).group_by(Attempt.job_id)
        ):
            if job_id in runs:
                runs[job_id].attempt_seconds, runs[job_id].attempt_steps = float(seconds or 0.0), int(steps or 0)


def _attach_episodes(runs: dict[int, Run], train_rows: Sequence[Any], metric: str) -> None:
    """The training episodes: the train curve (``metric="train"``) and the training-return endpoint."""
    episodes: dict[int, list[tuple[int, float, int]]] = defaultdict(list)
    for row in train_rows:
        episodes[row.job_id].extend(records.expand_episodes(row.data))
    for job_id, triples in episodes.items():
        run = runs.get(job_id)
        if run is None or not triples:
            continue
        if metric == "train":
            run.train_t, run.train_y = _bin_episodes(triples, run.budget)
        run.train_last = train_last_share(triples, run.budget)


TRAIN_LAST_SHARE = 0.10  # the training-return endpoint: episodes ending in the last 10% of the budget


def train_last_share(triples: list[tuple[int, float, int]], budget: int, share: float = TRAIN_LAST_SHARE) -> float:
    """Mean return of the training episodes ``(step, return, length)`` that ended after ``(1 - share) * budget``."""
    start = (1.0 - share) * budget
    returns = [r for t, r, _ in triples if t > start]
    return float(np.mean(returns)) if returns else math.nan


def _json(value: Any) -> Any:
    """A JSON field as extracted: already decoded (PostgreSQL, SQLite's JSON type) or a string."""
    if isinstance(value, str):
        try:
            return json.loads(value)
        except ValueError:
            return None
    return value


def _attention_point(row: Any) -> AttentionPoint | None:
    values = (row.all_to_noisy, row.real_to_noisy, row.noisy_to_noisy, row.entropy, row.uniform_share)
    if all(v is None for v in values):
        return None
    return AttentionPoint(int(row.timestep), *values)


def _bin_episodes(triples: list[tuple[int, float, int]], budget: int) -> tuple[np.ndarray, np.ndarray]:
    """Training episodes as the mean return per bin: :data:`TRAIN_BINS` equal bins of the budget,
    a bin's x at its centre (bin b covers [b, b + 1) * budget / TRAIN_BINS)."""
    steps = np.array([t for t, _, _ in triples], dtype=np.int64)
    returns = np.array([r for _, r, _ in triples], dtype=float)
    bins = np.minimum(steps * TRAIN_BINS // budget, TRAIN_BINS - 1)
    sums, counts = np.bincount(bins, returns, TRAIN_BINS), np.bincount(bins, minlength=TRAIN_BINS)
    filled = counts > 0
    return (np.flatnonzero(filled) + 0.5) * budget / TRAIN_BINS, sums[filled] / counts[filled]


def load_attention_matrix(store: Store, job_id: int) -> tuple[int, np.ndarray] | None:
    """The mean attention matrix of ``job_id``'s latest eval that has one: (timestep, matrix), or None."""
    with store.read() as conn:
        rows = conn.execute(
            select(Metric.timestep, Metric.data[("attention", "matrix")].label("matrix"))
            .where(Metric.job_id == job_id, Metric.kind == records.EVAL)
            .order_by(Metric.timestep.desc())
        )
        # Rows stream newest first; only the first matrix found is parsed.
        found = next((row for row in rows if row.matrix), None)
    if found is None:
        return None
    return int(found.timestep), np.asarray(found.matrix, dtype=float)


def load_provenance(store: Store) -> list[dict[str, Any]]:
    """What trained the jobs: one entry per distinct software and machine, with its attempt count."""
    groups: Counter[str] = Counter()
    with store.read() as conn:
        for row in conn.execute(select(Attempt.provenance)):
            recorded = row.provenance
            if recorded:
                entry = {k: recorded.get(k) for k in ("fa", "git_commit", "git_dirty", "python", "packages", "host", "cpu")}
                groups[json.dumps(entry, sort_keys=True)] += 1
    return [{**json.loads(key), "attempts": n} for key, n in sorted(groups.items(), key=lambda kv: -kv[1])]


@dataclass(frozen=True)
class ComputeGroup:
    """What one env and arch's jobs cost: their attempts' worker time against the plan-time estimate.

    :param jobs: jobs planned (cancelled ones not counted); ``done`` of them finished
    :param attempts: attempts by outcome (``running`` for an open one)
    :param worker_seconds: the ended attempts' time from claim to end, summed (one worker each)
    :param steps_trained: the ended attempts' steps, summed (released ones included)
    :param budget_steps: the jobs' budgets, summed
    :param steps_left: the unfinished jobs' budgets less their steps done (failed ones included)
    :param planned_seconds: the jobs' budgets at the plan-time rates ``fa plan`` assumes, each at its
        frame's tokens (:func:`fa_cli.planning.estimate.planned_rate`), in seconds of one worker
    :param left_seconds: the steps left, each job's at its rate group's rate as the ETA takes it
        (:class:`fa_cli.planning.estimate.RateModel`), in seconds of one worker
    :param measured_rate: steps/s of one worker over the group's finished attempts, all widths together
        (:func:`fa_cli.planning.estimate.measured_totals`); None before any attempt of the group ended
    :param estimated: some job left has no rate measured for its rate group: a scaled plan-time rate
    """

    env_id: str
    arch: str
    jobs: int
    done: int
    attempts: dict[str, int]
    worker_seconds: float
    steps_trained: int
    budget_steps: int
    steps_left: int
    planned_seconds: float
    left_seconds: float
    measured_rate: float | None
    estimated: bool

    @property
    def planned_hours(self) -> float:
        """The whole group's worker-hours at the plan-time rates."""
        return self.planned_seconds / 3600.0

    @property
    def planned_rate(self) -> float:
        """The plan's steps/s over the whole group: its jobs' budgets over their planned time."""
        return self.budget_steps / self.planned_seconds if self.planned_seconds else 0.0

    @property
    def projected_hours(self) -> float:
        """Worker-hours spent plus the steps left at the ETA's rates."""
        return (self.worker_seconds + self.left_seconds) / 3600.0

    def row(self) -> dict[str, Any]:
        rate = self.measured_rate
        return {
            "env_id": self.env_id, "arch": self.arch, "jobs": self.jobs, "done": self.done, "attempts": self.attempts,
            "worker_hours": round(self.worker_seconds / 3600.0, 4), "steps_trained": self.steps_trained,
            "budget_steps": self.budget_steps, "steps_left": self.steps_left,
            "measured_steps_per_second": None if rate is None else round(rate, 2),
            "planned_steps_per_second": round(self.planned_rate, 2), "planned_hours": round(self.planned_hours, 4),
            "projected_hours": round(self.projected_hours, 4), "projection_measured": not self.estimated,
        }


def load_compute(store: Store) -> tuple[list[ComputeGroup], float]:
    """Per env and arch, what the jobs cost (:class:`ComputeGroup`), in report order; and the busy wall time.

    The busy wall time is the union of the ended attempts' intervals: the seconds during which at least
    one attempt was running, so stops between sittings do not count.
    """
    with store.read() as conn:
        jobs = conn.execute(
            select(Job.env_id, Job.arch, Job.noise_dims, Job.noise_mode, Job.status, Job.timesteps, Job.steps_done)
            .where(Job.status != "cancelled", sound_job(store))
        ).all()
        attempts = conn.execute(
            select(Job.env_id, Job.arch, Attempt.outcome, func.count(),
                   func.sum(Attempt.ended_at - Attempt.started_at), func.sum(Attempt.end_step - Attempt.start_step))
            .join(Job, Job.id == Attempt.job_id)
            .group_by(Job.env_id, Job.arch, Attempt.outcome)
        ).all()
        intervals = conn.execute(
            select(Attempt.started_at, Attempt.ended_at).where(Attempt.ended_at.is_not(None)).order_by(Attempt.started_at)
        ).all()
    outcomes: dict[tuple[str, str], Counter[str]] = defaultdict(Counter)
    seconds_spent: Counter[tuple[str, str]] = Counter()
    steps_trained: Counter[tuple[str, str]] = Counter()
    for env, arch, outcome, count, seconds, steps in attempts:
        outcomes[(env, arch)][outcome or "running"] += count  # an open attempt has no outcome yet
        seconds_spent[(env, arch)] += float(seconds or 0.0)
        steps_trained[(env, arch)] += int(steps or 0)
    totals = measured_totals(store)
    model = RateModel({g: steps / seconds for g, (steps, seconds) in totals.items()})
    measured_steps: Counter[tuple[str, str]] = Counter()  # all widths of an env and arch together
    measured_seconds: Counter[tuple[str, str]] = Counter()
    for group, (steps, seconds) in totals.items():
        env, arch, _ = group.split("|")
        measured_steps[(env, arch)] += steps
        measured_seconds[(env, arch)] += seconds
    sums: dict[tuple[str, str], dict[str, Any]] = {}
    for env, arch, dims, mode, status, budget, steps_done in jobs:
        s = sums.setdefault((env, arch), dict(jobs=0, done=0, budget=0, left=0, planned=0.0, left_seconds=0.0,
                                              estimated=False))
        group = rate_group(env, arch, dims, mode)
        left = 0 if status == "done" else max(0, int(budget) - int(steps_done or 0))
        s["jobs"] += 1
        s["done"] += int(status == "done")
        s["budget"] += int(budget)
        s["left"] += left
        s["planned"] += int(budget) / planned_rate(group)
        if left:
            rate, source = model.rate(group)
            s["left_seconds"] += left / rate
            s["estimated"] |= source == ESTIMATED
    groups = [
        ComputeGroup(env, arch, s["jobs"], s["done"], dict(outcomes[(env, arch)]), seconds_spent[(env, arch)],
                     steps_trained[(env, arch)], s["budget"], s["left"], s["planned"], s["left_seconds"],
                     measured_steps[(env, arch)] / measured_seconds[(env, arch)] if measured_seconds[(env, arch)] else None,
                     s["estimated"])
        for (env, arch), s in sums.items()
    ]
    groups.sort(key=lambda g: (order_index(g.env_id, ENV_ORDER), order_index(g.arch, ARCH_ORDER)))
    return groups, union_seconds(intervals)


def union_seconds(intervals: Any) -> float:
    """The length of the union of (start, end) intervals given in order of their start."""
    busy, end = 0.0, -math.inf
    for started, ended in intervals:
        if ended > end:
            busy += ended - max(started, end)
            end = ended
    return busy


# A new sitting begins with an attempt claimed while nothing ran, after a gap of this long or after
# a stop: while fa work runs, a worker claims its next job as soon as one ends (well under a
# second); a stop ends its attempts released (or lost, found when their leases expired), and a
# quick restart can follow it within seconds.
SITTING_GAP_SECONDS = 20.0
STOPPED = (Outcome.RELEASED, Outcome.LOST)


@dataclass(frozen=True)
class Sitting:
    """One stretch of a run, from a start of ``fa work`` to its stop (see :data:`SITTING_GAP_SECONDS`).

    A sitting is what a start of ``fa work`` (or of several, side by side) to its stop trained;
    the attempts that the stop ended were released with a checkpoint, and the next sitting's
    attempts of those jobs resumed from it.

    :param number: 1 for the first sitting, in order of time
    :param started_at: the first claim (epoch seconds)
    :param ended_at: the last attempt's end; None while an attempt is still running
    :param busy_seconds: wall time with at least one ended attempt of the sitting running
    :param worker_seconds: the ended attempts' time from claim to end, summed
    :param pace: how fast the sitting trained against the whole run: the time its ended attempts
        would have taken at the run's rates (each attempt's steps at its rate group's steps/s over all
        finished attempts, all in: :func:`fa_cli.planning.estimate.measured_totals`) over the time they took; above 1 is
        faster. None where none of them trained. Machines, and their load, differ between sittings.
    :param outcomes: attempts by outcome (``running`` for an open one)
    :param resumed: (job id, step) of each attempt that began from a checkpoint
    :param released: (job id, checkpoint step) of each attempt that ended released
    :param commits: fa's git commits the attempts ran (short), in order of first use
    :param hosts: the hosts they ran on, each with its CPU model where recorded, in order of first use
    """

    number: int
    started_at: float
    ended_at: float | None
    busy_seconds: float
    worker_seconds: float
    pace: float | None
    outcomes: dict[str, int]
    resumed: list[tuple[int, int]]
    released: list[tuple[int, int]]
    commits: list[str]
    hosts: list[str]

    def row(self) -> dict[str, Any]:
        return {
            "sitting": self.number, "started_at": self.started_at, "ended_at": self.ended_at,
            "busy_hours": round(self.busy_seconds / 3600.0, 4), "worker_hours": round(self.worker_seconds / 3600.0, 4),
            "pace": None if self.pace is None else round(self.pace, 3), "attempts": self.outcomes,
            "resumed": [list(r) for r in self.resumed],
            "released": [list(r) for r in self.released], "commits": self.commits, "hosts": self.hosts,
        }


def load_sittings(store: Store) -> list[Sitting]:
    """The run's sittings (:class:`Sitting`), in order of time, from the attempts alone."""
    with store.read() as conn:
        attempts = conn.execute(
            select(Attempt.job_id, Attempt.started_at, Attempt.ended_at, Attempt.start_step, Attempt.end_step,
                   Attempt.outcome, Attempt.provenance, Job.env_id, Job.arch, Job.noise_dims, Job.noise_mode)
            .join(Job, Job.id == Attempt.job_id)
            .order_by(Attempt.started_at, Attempt.id)
        ).all()
    run_rates = {group: steps / seconds for group, (steps, seconds) in measured_totals(store).items()}
    stretches: list[list[Any]] = []
    end, last_outcome = -math.inf, None  # the latest end so far, and how that attempt ended
    for attempt in attempts:
        idle = attempt.started_at >= end  # nothing was running when this attempt was claimed
        if not stretches or (idle and (attempt.started_at - end >= SITTING_GAP_SECONDS or last_outcome in STOPPED)):
            stretches.append([])
        stretches[-1].append(attempt)
        ended = math.inf if attempt.ended_at is None else attempt.ended_at
        if ended >= end:
            end, last_outcome = ended, attempt.outcome
    sittings = []
    for number, stretch in enumerate(stretches, start=1):
        ended = [a for a in stretch if a.ended_at is not None]
        recorded = [a.provenance or {} for a in stretch]
        trained = [a for a in ended if (a.end_step or 0) > a.start_step and a.ended_at > a.started_at]
        at_run_rates = sum((a.end_step - a.start_step) / run_rates[rate_group(a.env_id, a.arch, a.noise_dims, a.noise_mode)]
                           for a in trained)
        sittings.append(Sitting(
            number=number,
            started_at=stretch[0].started_at,
            ended_at=None if len(ended) < len(stretch) else max(a.ended_at for a in ended),
            busy_seconds=union_seconds((a.started_at, a.ended_at) for a in ended),
            worker_seconds=sum(a.ended_at - a.started_at for a in ended),
            pace=at_run_rates / sum(a.ended_at - a.started_at for a in trained) if trained else None,
            outcomes=dict(Counter(a.outcome or "running" for a in stretch).most_common()),
            resumed=[(a.job_id, a.start_step) for a in stretch if a.start_step],
            released=[(a.job_id, a.end_step or 0) for a in stretch if a.outcome == Outcome.RELEASED],
            commits=list(dict.fromkeys((r.get("git_commit") or "no checkout")[:7] for r in recorded)),
            hosts=list(dict.fromkeys(f"{r.get('host') or '?'}" + (f" ({r['cpu']})" if r.get("cpu") else "") for r in recorded)),
        ))
    return sittings
