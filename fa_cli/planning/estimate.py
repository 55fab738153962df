"""Every rate and CPU-hour rule of fa, once: how fast a job trains, and how long a plan takes.

A job trains at its **rate group**'s rate (:func:`rate_group`: env, arch and the noisy features
appended to a frame). Before anything ran, the rate is the plan-time estimate
(:func:`planned_steps_per_second`: the env's mlp rate in :data:`fa_cli.presets.TRAIN_STEPS_PER_SECOND`
over the arch's relative cost at the frame's tokens, :meth:`fa_cli.architectures.Architecture.relative_cost`).
Once attempts finished, their steps over their time are the group's measured rate
(:func:`measured_rates`), and :class:`RateModel` scales the other groups' estimates by how fast
the measured ones ran against theirs. ``fa plan``'s CPU-hours (:func:`cpu_hours_by_phase`),
``fa status``' ETA (:mod:`fa_cli.watch.progress`) and the report's compute table read them here.
"""

from __future__ import annotations

import statistics
from collections import Counter
from collections.abc import Iterable
from typing import TYPE_CHECKING

from sqlalchemy import func, select

from fa_cli.architectures import ARCHITECTURES
from fa_cli.config import JobConfig, appended_dims
from fa_cli.db.engine import Store
from fa_cli.db.models import Attempt, Job
from fa_cli.presets import (
    DEFAULT_STEPS_PER_SECOND,
    TRAIN_STEPS_PER_SECOND,
    frame_tokens,
)

if TYPE_CHECKING:
    from fa_cli.planning.spec import PlannedJob

# Where a rate came from (RateModel.rate).
MEASURED, RUNNING, ESTIMATED = "finished attempts", "running jobs", "plan-time estimate"
def rate_group(env_id: str, arch: str, noise_dims: int | None, noise_mode: str | None) -> str:
    """The group whose rate a job trains at: ``env|arch|k``, k the noisy features it appends to a frame.

    Appended noise widens every frame, and an attention arch's tokens are a frame's features: its
    time per step grows with them (4-5x from 28 to 108 tokens for Frame Attention), so each
    width has a rate of its own. Noise added onto real features (``corrupt``) appends nothing.
    """
    return f"{env_id}|{arch}|{appended_dims(noise_dims, noise_mode)}"


def group_text(group: str) -> str:
    """``LunarLanderContinuous-v3 frame_attention +20 noisy`` for ``LunarLanderContinuous-v3|frame_attention|20``."""
    env, arch, appended = group.split("|")
    return f"{env} {arch}" + (f" +{appended} noisy" if appended != "0" else "")


def planned_rate(group: str) -> float:
    """The plan-time rate of a rate group (:func:`planned_steps_per_second` at its tokens)."""
    env, arch, appended = group.split("|")
    return planned_steps_per_second(env, arch, frame_tokens(env, int(appended)))


def measured_rates(store: Store) -> dict[str, float]:
    """Rate group (:func:`rate_group`) -> steps/s of one worker over the finished attempts of its jobs
    (their steps over their time from claim to end: evaluation, checkpoints and start-up count)."""
    return {group: steps / seconds for group, (steps, seconds) in measured_totals(store).items()}


def measured_totals(store: Store) -> dict[str, tuple[float, float]]:
    """Rate group -> (steps, seconds) of the finished attempts of its jobs that trained (see :func:`measured_rates`)."""
    with store.read() as conn:
        measured = conn.execute(
            select(Job.env_id, Job.arch, Job.noise_dims, Job.noise_mode, func.sum(Attempt.end_step - Attempt.start_step),
                   func.sum(Attempt.ended_at - Attempt.started_at))
            .join(Job, Job.id == Attempt.job_id)
            .where(Attempt.ended_at.is_not(None), Attempt.end_step > Attempt.start_step, Attempt.ended_at > Attempt.started_at)
            .group_by(Job.env_id, Job.arch, Job.noise_dims, Job.noise_mode)
        ).all()
    steps: dict[str, float] = {}
    seconds: dict[str, float] = {}
    for env, arch, dims, mode, n, t in measured:  # corrupt noise of any width and clean runs share a group
        group = rate_group(env, arch, dims, mode)
        steps[group] = steps.get(group, 0.0) + float(n)
        seconds[group] = seconds.get(group, 0.0) + float(t)
    return {g: (steps[g], seconds[g]) for g in steps if seconds[g]}


class RateModel:
    """Steps/s of one worker for any rate group (:func:`rate_group`), from the first of: finished
    attempts of its jobs (times ``pace``); the rates of its running jobs; its plan-time rate, scaled by how
    fast the groups of the same arch that have a rate ran against their own plan-time rates (the median
    ratio, running groups first), else by how fast all running groups do, else all finished ones: the
    machine as it runs now says more about a new arch than finished attempts that may have run elsewhere.

    :param measured: group -> steps/s over finished attempts (:func:`measured_rates`)
    :param running: group -> steps/s of the running jobs
    :param pace: the running workers' speed against the finished attempts' (module docstring)
    """

    def __init__(self, measured: dict[str, float], running: dict[str, float] | None = None, pace: float = 1.0) -> None:
        self.measured = {group: rate * pace for group, rate in measured.items()}
        self.running = running or {}

        def ratios(rates: dict[str, float]) -> dict[str, list[float]]:
            by_arch: dict[str, list[float]] = {}
            for group, rate in rates.items():
                by_arch.setdefault(group.split("|")[1], []).append(rate / planned_rate(group))
            return by_arch

        now, then = ratios(self.running), ratios(self.measured)
        self.arch_speed = {arch: statistics.median(r) for arch, r in {**then, **now}.items()}
        pooled = [x for r in now.values() for x in r] or [x for r in then.values() for x in r]
        self.speed = statistics.median(pooled) if pooled else 1.0  # this machine against the plan-time rates

    def rate(self, group: str) -> tuple[float, str]:
        """(steps/s, where it came from: MEASURED, RUNNING or ESTIMATED)."""
        if group in self.measured:
            return self.measured[group], MEASURED
        if group in self.running:
            return self.running[group], RUNNING
        return planned_rate(group) * self.arch_speed.get(group.split("|")[1], self.speed), ESTIMATED


def planned_steps_per_second(env_id: str, arch: str, tokens: int | None = None) -> float:
    """The plan-time estimate of one worker's training rate: the env's mlp rate over the arch's relative
    cost with ``tokens`` features a frame (:meth:`fa_cli.architectures.Architecture.relative_cost`;
    None: the cost as measured, at 28 tokens)."""
    arch_ = ARCHITECTURES.get(arch)
    cost = arch_.relative_cost(tokens) if arch_ is not None else 1.0
    return TRAIN_STEPS_PER_SECOND.get(env_id, DEFAULT_STEPS_PER_SECOND) / cost


def planned_cpu_hours(config: JobConfig) -> float:
    """Estimated single-core hours of one job at the plan-time rate for its env, arch and tokens a frame
    (attention costs measured on LunarLander: an upper bound for Ant, whose simulator dominates its step time)."""
    tokens = frame_tokens(config.env_id, config.noise.appended)
    return config.timesteps / planned_steps_per_second(config.env_id, config.arch, tokens) / 3600.0


def cpu_hours_by_phase(jobs: Iterable[PlannedJob], rates: dict[str, float] | None = None) -> tuple[Counter[str], set[str]]:
    """Single-core hours of each phase's jobs, and the rate groups estimated from measured rates.

    :param jobs: the planned jobs (each config once)
    :param rates: rate group -> measured steps/s of one worker (:func:`measured_rates`); the CPU-hours
        of those groups come from them, and the other groups' plan-time estimates are scaled by how
        fast the measured ones ran against theirs (:class:`RateModel`). None or empty: plan-time only.
    """
    model = RateModel(rates) if rates else None
    hours: Counter[str] = Counter()
    measured: set[str] = set()
    for job in jobs:
        config = job.config
        if model is None:
            hours[config.phase] += planned_cpu_hours(config)
            continue
        group = rate_group(config.env_id, config.arch, config.noise.dims, config.noise.mode)
        rate, source = model.rate(group)
        hours[config.phase] += config.timesteps / rate / 3600.0
        if source == MEASURED:
            measured.add(group)
    return hours, measured
