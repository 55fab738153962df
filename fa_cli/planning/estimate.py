"""Every rate and CPU-hour rule of fa, once: how fast a job trains, and how long a plan takes.

A job trains at its **rate group**'s rate (:func:`rate_group`: env, arch and the noisy features
appended to a frame). Before anything ran, the rate is the plan-time estimate
(:func:`planned_steps_per_second`: the env's mlp rate in :data:`fa_cli.presets.TRAIN_STEPS_PER_SECOND`
over the arch's relative cost at the frame's tokens, :meth:`fa_cli.architectures.Architecture.relative_cost`).
Once attempts finished, their steps over their time are the group's measured rate
(:func:`measured_rates`), and :class:`RateModel` scales the other groups' estimates by how fast
the measured ones ran against theirs. ``fa plan``'s CPU-hours (:func:`cpu_hours_by_phase`),
``fa status``' ETA (:mod:`fa_cli.watch.progress`) and the report's compute table read them here.

A job's time is more than its steps at that rate (:class:`CostModel`, :class:`JobCost`): each attempt
pays a start-up (claim, model build, SB3's set-up, the last writes) and builds its envs, each eval
point runs ``eval_episodes`` deterministic episodes and takes a checkpoint. Those fixed costs are
:data:`FIXED_COSTS` (``bench/bench_costs.py``), an eval step counted in training steps of the job's
own rate, so a slower machine or arch slows its evaluations too. Rates measured from a database
(:func:`fit_costs`) are training rates net of those costs, and its eval episodes' mean length
replaces the plan-time one. The grouped engine (``engine = "grouped"``) trains up to
:data:`fa_cli.config.MAX_GROUP_SIZE` seeds of a condition in one process: their training runs at
:data:`GROUPED_SPEEDUP` times the SB3 path's rate per seed, and they share one start-up.
"""

from __future__ import annotations

import dataclasses
import statistics
from collections import Counter, defaultdict
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from sqlalchemy import func, select

from fa_cli.architectures import ARCHITECTURES
from fa_cli.config import MAX_EVAL_ENVS, MAX_GROUP_SIZE, JobConfig, appended_dims
from fa_cli.db.engine import Store
from fa_cli.db.models import Attempt, Job, Metric
from fa_cli.presets import (
    ANT,
    DEFAULT_STEPS_PER_SECOND,
    LUNAR,
    TRAIN_STEPS_PER_SECOND,
    frame_tokens,
)


# Where a rate came from (RateModel.rate).
MEASURED, RUNNING, ESTIMATED = "finished attempts", "running jobs", "plan-time estimate"


@dataclass(frozen=True)
class FixedCosts:
    """What one job costs besides its training steps, on one quiet core (``bench/bench_costs.py``, its
    load-scaled figures: each measured beside the training rate in the same round, scaled by that
    rate against :data:`fa_cli.presets.TRAIN_STEPS_PER_SECOND`).

    :param start_up: seconds per attempt: claim, resume point, model build, SB3's set-up, the last writes
    :param env_build: seconds per env built (the train envs and the eval env's)
    :param checkpoint: seconds per checkpoint (pack and write)
    :param eval_step: one deterministic eval step, in training steps of the job's own rate (mlp; no update)
    :param eval_step_attention: the same for an attention arch (its forward per step is most of its cost)
    :param eval_episode_steps: the steps of one eval episode before a database says (:func:`fit_costs`)
    """

    start_up: float
    env_build: float
    checkpoint: float
    eval_step: float
    eval_step_attention: float
    eval_episode_steps: float


FIXED_COSTS: dict[str, FixedCosts] = {
    # LunarLander's eval episodes: the mean length over results/lunarlander.sqlite's 11,400 (1,000 at most).
    LUNAR: FixedCosts(start_up=0.5, env_build=0.003, checkpoint=0.03, eval_step=0.55, eval_step_attention=1.1,
                      eval_episode_steps=330.0),
    # Ant's: its time limit (an untrained Ant seldom falls), so an upper bound.
    ANT: FixedCosts(start_up=0.5, env_build=0.04, checkpoint=0.03, eval_step=0.67, eval_step_attention=0.7,
                    eval_episode_steps=1000.0),
}
DEFAULT_FIXED_COSTS = FixedCosts(start_up=0.5, env_build=0.04, checkpoint=0.03, eval_step=0.67, eval_step_attention=1.1,
                                 eval_episode_steps=1000.0)

# Per-seed training speed of the grouped engine against the SB3 path at K = 3 (the paper's seeds),
# (env, "mlp" | "attention") -> the median ratio of steps per CPU-second over rounds side by side
# on quiet cores (bench/bench_grouped.py; bench/results/grouped.json and grouped_ant.json).
GROUPED_SPEEDUP: dict[tuple[str, str], float] = {
    (LUNAR, "mlp"): 1.17, (LUNAR, "attention"): 0.96, (ANT, "mlp"): 1.00, (ANT, "attention"): 0.94,
}


def fixed_costs(env_id: str) -> FixedCosts:
    return FIXED_COSTS.get(env_id, DEFAULT_FIXED_COSTS)


def grouped_speedup(env_id: str, arch: str) -> float:
    """The grouped engine's per-seed training speed over the SB3 path's (:data:`GROUPED_SPEEDUP`; 1 where unmeasured)."""
    return GROUPED_SPEEDUP.get((env_id, "mlp" if arch == "mlp" else "attention"), 1.0)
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
    """Rate group (:func:`rate_group`) -> training steps/s of one worker on the SB3 path, over the finished
    attempts of its jobs, net of their fixed costs and evaluations (:func:`fit_costs`)."""
    return fit_costs(store).rates


def measured_totals(store: Store) -> dict[str, tuple[float, float]]:
    """Rate group -> (steps, seconds) of the finished attempts of its jobs that trained, all in: their steps over
    their time from claim to end (evaluation, checkpoints and start-up count; the report's measured rate)."""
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

    def speed_of(self, arch: str) -> float:
        """How fast this machine trains ``arch`` against the plan-time rates (1 without measurements)."""
        return self.arch_speed.get(arch, self.speed)

    def rate(self, group: str) -> tuple[float, str]:
        """(steps/s, where it came from: MEASURED, RUNNING or ESTIMATED)."""
        if group in self.measured:
            return self.measured[group], MEASURED
        if group in self.running:
            return self.running[group], RUNNING
        return planned_rate(group) * self.arch_speed.get(group.split("|")[1], self.speed), ESTIMATED


@dataclass(frozen=True)
class CostFit:
    """What a database's finished attempts say about costs (:func:`fit_costs`).

    :param rates: rate group -> training steps/s of one worker on the SB3 path, net of fixed costs and evaluations
    :param eval_episode_steps: env -> the mean length of its stored eval episodes
    """

    rates: dict[str, float]
    eval_episode_steps: dict[str, float]


def fit_costs(store: Store) -> CostFit:
    """Refit the cost model from a database (read only): each finished attempt's worker time (a grouped
    attempt's wall time over its group's size) less its fixed costs (:class:`FixedCosts`: start-up, envs,
    one checkpoint per evaluation) is its training steps (on the SB3 path: a grouped attempt's over
    :func:`grouped_speedup`) plus its eval steps (``eval_step`` training steps each) at the group's rate."""
    with store.read() as conn:
        attempts = conn.execute(
            select(Attempt.job_id, Attempt.attempt, Attempt.ended_at - Attempt.started_at, Attempt.end_step - Attempt.start_step,
                   Attempt.provenance, Job.env_id, Job.arch, Job.noise_dims, Job.noise_mode, Job.config)
            .join(Job, Job.id == Attempt.job_id)
            .where(Attempt.ended_at.is_not(None), Attempt.end_step > Attempt.start_step, Attempt.ended_at > Attempt.started_at)
        ).all()
        evals = conn.execute(  # the episode lengths only: eval rows also hold attention matrices
            select(Metric.job_id, Metric.attempt, Job.env_id, Metric.data["lengths"])
            .join(Job, Job.id == Metric.job_id).where(Metric.kind == "eval")
        ).all()
    eval_steps: Counter[tuple[int, int]] = Counter()
    eval_count: Counter[tuple[int, int]] = Counter()
    lengths: dict[str, list[float]] = defaultdict(list)
    for job_id, attempt, env, episode_lengths in evals:
        episode_lengths = [float(n) for n in (episode_lengths or [])]
        eval_steps[(job_id, attempt)] += sum(episode_lengths)
        eval_count[(job_id, attempt)] += 1
        lengths[env] += episode_lengths
    work: Counter[str] = Counter()  # training-step equivalents on the SB3 path
    seconds: Counter[str] = Counter()
    for job_id, attempt, wall, steps, provenance, env, arch, dims, mode, config in attempts:
        costs = fixed_costs(env)
        provenance = provenance if isinstance(provenance, dict) else {}  # a hand-edited row is costed as SB3's
        members = provenance.get("group") if provenance.get("engine") == "grouped" else None
        group_size = len(members) if isinstance(members, list) and members else 1
        worker = float(wall) / group_size
        envs = _envs_built(config)
        n_evals = eval_count[(job_id, attempt)]
        fixed = costs.start_up / group_size + costs.env_build * envs + costs.checkpoint * n_evals
        per_eval_step = costs.eval_step if arch == "mlp" else costs.eval_step_attention
        group = rate_group(env, arch, dims, mode)
        speedup = grouped_speedup(env, arch) if group_size > 1 else 1.0
        work[group] += float(steps) / speedup + eval_steps[(job_id, attempt)] * per_eval_step
        seconds[group] += max(worker - fixed, 0.1 * worker)  # the fixed costs are estimates: never all of it
    rates = {g: work[g] / seconds[g] for g in work if seconds[g] > 0}
    return CostFit(rates, {env: sum(v) / len(v) for env, v in lengths.items() if v})


def _envs_built(config: Any) -> int:
    """The envs an attempt of a stored config builds (train and eval); 1 + 1 for a row that does not say."""
    try:
        return int(config.get("n_envs", 1)) + min(int(config.get("eval_episodes", 1)), MAX_EVAL_ENVS)
    except (AttributeError, TypeError, ValueError):
        return 2


@dataclass(frozen=True)
class JobCost:
    """Seconds of one worker a job takes (or has left): training, evaluations, and the fixed rest
    (start-up, envs, checkpoints)."""

    train: float
    evaluation: float
    fixed: float

    @property
    def total(self) -> float:
        return self.train + self.evaluation + self.fixed


class CostModel:
    """Seconds of one worker a job takes, fixed costs and evaluations included (module docstring).

    :param fit: what a database measured (:func:`fit_costs`); None: plan-time figures only
    :param running: rate group -> training steps/s of the running jobs (:class:`RateModel`)
    :param pace: the running workers' speed against the finished attempts' (:class:`RateModel`)
    """

    def __init__(self, fit: CostFit | None = None, running: dict[str, float] | None = None, pace: float = 1.0) -> None:
        self.rates = RateModel(fit.rates if fit else {}, running, pace)
        self.episode_steps = dict(fit.eval_episode_steps) if fit else {}

    def rate(self, group: str) -> tuple[float, str]:
        """(training steps/s on the SB3 path, where it came from), as :meth:`RateModel.rate`."""
        return self.rates.rate(group)

    def job_cost(self, config: JobConfig, *, engine: str | None = None, steps_done: int = 0, started: bool = False,
                 group_size: int = MAX_GROUP_SIZE) -> JobCost:
        """What ``config``'s job takes from ``steps_done`` on.

        :param engine: the engine to cost it under (default: the config's)
        :param started: its start-up and envs are paid already (a running job)
        :param group_size: the seeds its group trains together under the grouped engine
        """
        costs = fixed_costs(config.env_id)
        rate, _ = self.rate(rate_group(config.env_id, config.arch, config.noise.dims, config.noise.mode))
        grouped = (engine or config.engine) == "grouped"
        train_rate = rate * (grouped_speedup(config.env_id, config.arch) if grouped else 1.0)
        speed = self.rates.speed_of(config.arch)  # this machine against the plan-time figures
        evals_left = sum(1 for s in config.eval_steps() if s > steps_done)
        episode = self.episode_steps.get(config.env_id, costs.eval_episode_steps)
        per_eval_step = costs.eval_step if config.arch == "mlp" else costs.eval_step_attention
        fixed = costs.checkpoint * evals_left
        if not started:
            envs = config.n_envs + min(config.eval_episodes, MAX_EVAL_ENVS)
            fixed += costs.start_up / (max(1, group_size) if grouped else 1) + costs.env_build * envs
        return JobCost(train=max(0, config.timesteps - steps_done) / train_rate,
                       evaluation=evals_left * config.eval_episodes * episode * per_eval_step / rate,
                       fixed=fixed / speed)


def planned_steps_per_second(env_id: str, arch: str, tokens: int | None = None) -> float:
    """The plan-time estimate of one worker's training rate: the env's mlp rate over the arch's relative
    cost with ``tokens`` features a frame (:meth:`fa_cli.architectures.Architecture.relative_cost`;
    None: the cost as measured, at 28 tokens)."""
    arch_ = ARCHITECTURES.get(arch)
    cost = arch_.relative_cost(tokens) if arch_ is not None else 1.0
    return TRAIN_STEPS_PER_SECOND.get(env_id, DEFAULT_STEPS_PER_SECOND) / cost


def planned_cpu_hours(config: JobConfig) -> float:
    """Estimated single-core hours of one job at the plan-time figures (:class:`CostModel` without measurements:
    its env, arch and tokens a frame, fixed costs and evaluations included; attention costs measured on
    LunarLander: an upper bound for Ant, whose simulator dominates its step time)."""
    return CostModel().job_cost(config).total / 3600.0


def group_sizes(configs: Iterable[JobConfig]) -> dict[str, int]:
    """Config key -> the size of the group the grouped engine would train it in: its condition's planned
    seeds (configs equal but for the seed), at most :data:`fa_cli.config.MAX_GROUP_SIZE`."""
    configs = list(configs)
    siblings = Counter(_sibling_key(c) for c in configs)
    return {c.key: min(MAX_GROUP_SIZE, siblings[_sibling_key(c)]) for c in configs}


def _sibling_key(config: JobConfig) -> str:
    return dataclasses.replace(config, seed=0).key


def cpu_hours_by_phase(
    configs: Iterable[JobConfig], fit: CostFit | None = None, *, engine: str | None = None
) -> tuple[Counter[str], set[str]]:
    """Single-core hours of each phase's jobs (:class:`CostModel`), and the rate groups estimated from measured rates.

    :param configs: the planned jobs' configs (each once)
    :param fit: what a database measured (:func:`fit_costs`): the CPU-hours of the groups it has rates for come
        from them, and the other groups' plan-time estimates are scaled by how fast the measured ones ran
        against theirs (:class:`RateModel`). None: plan-time only.
    :param engine: cost every job under this engine (default: each job's own)
    """
    configs = list(configs)
    model = CostModel(fit)
    sizes = group_sizes(configs) if engine == "grouped" or any(c.engine == "grouped" for c in configs) else {}
    hours: Counter[str] = Counter()
    measured: set[str] = set()
    for config in configs:
        cost = model.job_cost(config, engine=engine, group_size=sizes.get(config.key, 1))
        hours[config.phase] += cost.total / 3600.0
        group = rate_group(config.env_id, config.arch, config.noise.dims, config.noise.mode)
        if model.rate(group)[1] == MEASURED:
            measured.add(group)
    return hours, measured
