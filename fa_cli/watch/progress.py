"""How far the whole queue is: jobs and steps of the total, and an ETA from measured rates.

``fa status`` and ``fa work``'s live display show it. The ETA is the work left
(each queued or running job's remaining steps at its rate group's rate: env,
arch and appended noise width, :func:`~fa_cli.planning.estimate.rate_group`; plus
its evaluations and checkpoints left, a queued job's start-up and envs, and the
grouped engine's speed where the job's engine is ``grouped``:
:class:`~fa_cli.planning.estimate.CostModel`), spread over the live
workers, but never shorter than the longest single job left (one job runs on
one worker). A rate, in steps per second of one worker, comes from the first of
(:class:`~fa_cli.planning.estimate.RateModel`):

1. finished attempts of the group's jobs: their steps over their time from
   claim to end less their fixed costs and evaluations
   (:func:`~fa_cli.planning.estimate.fit_costs`), scaled by the running workers'
   **pace** (below);
2. the group's running jobs: their open attempts' steps over their time so far
   (else the steps/s they report at their heartbeats);
3. the plan-time estimate at the group's tokens
   (:func:`fa_cli.planning.estimate.planned_steps_per_second`), scaled by how fast the
   arch's other groups (else the running groups, else all finished ones) ran
   against their own plan-time estimates (the median ratio; so a slower or
   busier machine slows the guess too), and marked as an estimate.

The pace: finished attempts may have run on other machines, or on these cores
under another load (a database moved between machines carries its rates). Where
running jobs have trained for :data:`PACE_MIN_SECONDS` in a group that also has
finished attempts, the median of their open attempts' rates over the group's
finished rate says how fast the workers run now against then; where they all
train groups that nothing finished in yet (a new arch), the same comparison is
made through the plan-time rates (their median rate over plan-time rate against
the finished groups' median). Every finished rate is scaled by it (the ETA is
about these workers); ``pace`` is None where no running job can say.

Live workers are the distinct lease holders of running jobs whose lease has not
expired and who are not provably dead (:mod:`fa_cli.holders`; ``fa status``), or the
worker processes of this ``fa work``.
"""

from __future__ import annotations

import re
import statistics
from dataclasses import asdict, dataclass, field, fields
from typing import Any

from sqlalchemy import select

from fa_cli.db.engine import Store, sound_job
from fa_cli.db.models import Attempt, Job, db_epoch
from fa_cli.errors import FaError
from fa_cli.holders import dead_holders
from fa_cli.config import JobConfig
from fa_cli.planning.estimate import ESTIMATED, CostFit, CostModel, fit_costs, group_sizes, planned_rate, rate_group
from fa_cli.states import JobStatus

# A running attempt's rate counts towards the pace once it has run this long: its start-up
# (imports, envs, the checkpoint read; 10-30 s) is then a small part of its time.
PACE_MIN_SECONDS = 300.0


@dataclass
class QueueProgress:
    """The queue as a whole. ``total`` counts every job but the cancelled ones.

    :param steps_done: steps trained of ``steps_total``, the budgets of those jobs
    :param workers: the workers the ETA spreads the work over
    :param work_seconds: the work left, in seconds of one worker
    :param eta_seconds: when the queue should be empty, or None (nothing left or no worker)
    :param rates: rate group (``env|arch|appended noisy dims``) -> steps/s of one worker, for the groups with work left
    :param rate_sources: rate group -> where its rate came from
    :param pace: the running jobs' rates against their groups' finished attempts (median), which
        scales the finished rates; None where no running job has trained long enough in such a group
    """

    total: int = 0
    done: int = 0
    running: int = 0
    queued: int = 0
    failed: int = 0
    cancelled: int = 0
    steps_done: int = 0
    steps_total: int = 0
    workers: int = 0
    work_seconds: float = 0.0
    eta_seconds: float | None = None
    estimated: bool = False
    rates: dict[str, float] = field(default_factory=dict)
    rate_sources: dict[str, str] = field(default_factory=dict)
    pace: float | None = None

    @property
    def fraction(self) -> float:
        return self.steps_done / self.steps_total if self.steps_total else 0.0

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> QueueProgress:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in names})

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["fraction"] = round(self.fraction, 6)
        data["work_seconds"] = round(self.work_seconds, 1)
        data["eta_seconds"] = None if self.eta_seconds is None else round(self.eta_seconds, 1)
        data["rates"] = {k: round(v, 2) for k, v in self.rates.items()}
        data["pace"] = None if self.pace is None else float(f"{self.pace:.4g}")
        return data


def queue_progress(store: Store, *, workers: int | None = None, live_steps: dict[int, int] | None = None) -> QueueProgress:
    """Read the queue's progress from the database.

    :param workers: the workers to spread the work over; None counts live lease holders
    :param live_steps: job id -> steps, fresher than the heartbeats' (the live display's)
    """
    with store.read() as conn:
        now = conn.execute(select(db_epoch())).scalar_one()
        jobs = conn.execute(
            select(Job.id, Job.env_id, Job.arch, Job.noise_dims, Job.noise_mode, Job.status, Job.timesteps,
                   Job.steps_done, Job.steps_per_second, Job.lease_owner, Job.lease_expires_at, Job.config)
            .where(sound_job(store))
        ).all()
        open_attempts = conn.execute(
            select(Attempt.job_id, Attempt.started_at, Attempt.start_step).where(Attempt.ended_at.is_(None))
        ).all()
    fit = fit_costs(store)
    attempt_rates = fit.rates
    live_steps = live_steps or {}
    if workers is None:  # live holders: leases not expired, holders not provably dead
        holders = {j.lease_owner for j in jobs if j.status == JobStatus.RUNNING and j.lease_owner
                   and j.lease_expires_at is not None and j.lease_expires_at >= now}
        workers = len(holders - set(dead_holders(holders)))
    steps_now = {j.id: max(int(j.steps_done or 0), live_steps.get(j.id, 0)) for j in jobs if j.status == JobStatus.RUNNING}
    attempt_paces = {
        a.job_id: (steps_now[a.job_id] - a.start_step) / (now - a.started_at)
        for a in open_attempts
        if a.job_id in steps_now and now - a.started_at >= PACE_MIN_SECONDS and steps_now[a.job_id] > a.start_step
    }
    return summarize(jobs, attempt_rates, workers, live_steps, attempt_paces, fit.eval_episode_steps)


def summarize(
    jobs: list[Any], attempt_rates: dict[str, float], workers: int, live_steps: dict[int, int],
    attempt_paces: dict[int, float] | None = None, eval_episode_steps: dict[str, float] | None = None,
) -> QueueProgress:
    """The progress of ``jobs`` (rows with id, env_id, arch, noise_dims, noise_mode, status, timesteps,
    steps_done, steps_per_second, and optionally config) given the measured training rates per rate group
    (:func:`fa_cli.planning.estimate.measured_rates`).

    A job left whose row has its config costs what :class:`~fa_cli.planning.estimate.CostModel` says
    (its evaluations and checkpoints left, a queued job's start-up and envs, its engine); one without,
    its steps left at its rate.

    :param attempt_paces: running job id -> steps/s of its open attempt so far, for those that have
        trained :data:`PACE_MIN_SECONDS` (the others' rates are their heartbeats')
    :param eval_episode_steps: env -> the mean length of its eval episodes, where measured
    """
    p = QueueProgress(workers=workers)
    running_rates, p.pace = _running_rates(jobs, attempt_rates, attempt_paces or {})
    model = CostModel(CostFit(attempt_rates, eval_episode_steps or {}),
                      {g: sum(r) / len(r) for g, r in running_rates.items()}, p.pace or 1.0)
    configs = _configs(j for j in jobs if j.status in (JobStatus.QUEUED, JobStatus.RUNNING))
    sizes = group_sizes(configs.values())
    longest = 0.0
    for j in jobs:
        if j.status == JobStatus.CANCELLED:
            p.cancelled += 1
            continue
        p.total += 1
        setattr(p, j.status, getattr(p, j.status) + 1)
        budget = int(j.timesteps)
        steps = budget if j.status == JobStatus.DONE else min(budget, max(int(j.steps_done or 0), live_steps.get(j.id, 0)))
        p.steps_total += budget
        p.steps_done += steps
        if j.status not in (JobStatus.QUEUED, JobStatus.RUNNING):
            continue  # failed jobs wait for `fa retry`; they are not in the ETA
        group = rate_group(j.env_id, j.arch, j.noise_dims, j.noise_mode)
        if group not in p.rates:
            p.rates[group], p.rate_sources[group] = model.rate(group)
            p.estimated |= p.rate_sources[group] == ESTIMATED
        config = configs.get(j.id)
        seconds = ((budget - steps) / p.rates[group] if config is None else
                   model.job_cost(config, steps_done=steps, started=j.status == JobStatus.RUNNING,
                                  group_size=sizes.get(config.key, 1)).total)
        p.work_seconds += seconds
        longest = max(longest, seconds)
    if p.work_seconds > 0 and workers > 0:
        p.eta_seconds = max(p.work_seconds / workers, longest)
    return p


def _running_rates(jobs: list[Any], attempt_rates: dict[str, float],
                   attempt_paces: dict[int, float]) -> tuple[dict[str, list[float]], float | None]:
    """The running jobs' rates by rate group, and the pace (module docstring; None where none can say)."""
    running_rates: dict[str, list[float]] = {}
    now_vs_then: list[float] = []
    paced_groups: dict[int, str] = {}  # running job id -> its rate group, for the jobs with an attempt pace
    for j in jobs:
        if j.status != JobStatus.RUNNING:
            continue
        group = rate_group(j.env_id, j.arch, j.noise_dims, j.noise_mode)
        rate = attempt_paces.get(j.id) or (float(j.steps_per_second) if j.steps_per_second else None)
        if rate:
            running_rates.setdefault(group, []).append(rate)
        if j.id in attempt_paces:
            paced_groups[j.id] = group
            if group in attempt_rates:
                now_vs_then.append(attempt_paces[j.id] / attempt_rates[group])
    if now_vs_then:
        return running_rates, statistics.median(now_vs_then)
    if paced_groups and attempt_rates:  # only new groups run: compare both with their plan-time rates
        now = statistics.median(attempt_paces[i] / planned_rate(g) for i, g in paced_groups.items())
        then = statistics.median(rate / planned_rate(g) for g, rate in attempt_rates.items())
        return running_rates, now / then
    return running_rates, None


def _configs(jobs: Any) -> dict[int, JobConfig]:
    """Job id -> its config, for the rows that carry a readable one (a bad row is costed by its steps alone)."""
    configs: dict[int, JobConfig] = {}
    for j in jobs:
        data = getattr(j, "config", None)
        if not isinstance(data, dict):
            continue
        try:
            configs[j.id] = JobConfig.from_dict(data)
        except (FaError, TypeError, ValueError):
            continue
    return configs


def duration(seconds: float) -> str:
    """``3h12m``, ``4m05s``; days past 48 hours (``3d04h``)."""
    seconds = int(round(seconds))
    days, rest = divmod(seconds, 86400)
    hours, rest = divmod(rest, 3600)
    minutes, secs = divmod(rest, 60)
    if days and seconds >= 48 * 3600:
        return f"{days}d{hours:02d}h"
    hours += 24 * days
    return f"{hours}h{minutes:02d}m" if hours else f"{minutes}m{secs:02d}s"


_DURATION = re.compile(r"(?:([0-9]+(?:\.[0-9]+)?)h)?(?:([0-9]+(?:\.[0-9]+)?)m)?(?:([0-9]+(?:\.[0-9]+)?)s)?", re.ASCII)


def parse_duration(text: str) -> float:
    """Seconds in ``2h30m``, ``90m``, ``45s``, ``1.5h`` or ``1h05m30s`` (what :func:`duration` writes, read back).

    :raises FaError: anything else, or no time at all
    """
    match = _DURATION.fullmatch(text.strip().lower())
    if not text.strip() or match is None:
        raise FaError(f"{text!r} is not a duration: write hours, minutes and seconds such as 2h30m, 90m or 45s")
    hours, minutes, seconds = (float(part or 0.0) for part in match.groups())
    total = 3600.0 * hours + 60.0 * minutes + seconds
    if total <= 0:
        raise FaError(f"{text!r} is no time at all: give a duration above zero, such as 2h30m")
    return total


def steps_text(n: int) -> str:
    """``1234567`` -> ``1.2M``: a step count, short."""
    for unit, size in (("M", 1_000_000), ("k", 1_000)):
        if n >= size:
            return f"{n / size:.1f}{unit}"
    return str(n)


def eta_text(p: QueueProgress) -> str:
    if p.queued + p.running == 0:
        return "queue empty" if not p.failed else f"nothing queued ({p.failed} failed: fa retry --failed)"
    guess = ", some rates estimated" if p.estimated else ""
    if p.eta_seconds is None:
        return f"ETA: no live worker ({duration(p.work_seconds)} of one worker's time left{guess})"
    workers = f"{p.workers} worker{'s' if p.workers != 1 else ''}"
    pace = f", at {p.pace:.2f}x the finished jobs' pace" if p.pace is not None and abs(p.pace - 1.0) >= 0.05 else ""
    return f"ETA {duration(p.eta_seconds)} ({workers}{pace}{guess})"


def progress_line(p: QueueProgress) -> str:
    """One line for logs: ``queue: 12/120 done, 2 running, 105 queued, 1 failed; steps 1.2M/48.0M (2.5%); ETA ...``."""
    cancelled = f", {p.cancelled} cancelled not counted" if p.cancelled else ""
    return (
        f"queue: {p.done}/{p.total} done, {p.running} running, {p.queued} queued, {p.failed} failed{cancelled}; "
        f"steps {steps_text(p.steps_done)}/{steps_text(p.steps_total)} ({100 * p.fraction:.1f}%); {eta_text(p)}"
    )
