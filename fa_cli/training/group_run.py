"""Claimed jobs that differ only in their seed, trained together by the grouped engine.

:func:`run_group` is :func:`fa_cli.training.run.run_job` for K jobs at once: each job keeps what it
has there (its resume point, lease and heartbeats through its own :class:`~fa_cli.training.run.LeaseKeeper`,
its callbacks, episodes and PPO rows, its eval points, evaluations and checkpoints, its exact
budget, its outcome), and only the training between its eval points runs in one
:class:`~fa_cli.training.grouped.GroupedPPO` with the others. Each job's RNG streams are its own
(:class:`~fa_cli.training.grouped.SeedStreams`): its checkpoints store them, and a resume restores them,
so a job may resume alone or in another group.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from fa_cli import attempts, queue, records
from fa_cli.checkpoints.format import pack_checkpoint
from fa_cli.checkpoints.storage import resume_point
from fa_cli.training.agent import build_model, load_model, restore_rng
from fa_cli.config import DEFAULT_HEARTBEAT_SECONDS, DEFAULT_LEASE_SECONDS, MAX_EVAL_ENVS, MAX_GROUP_SIZE
from fa_cli.envs import build_vec_env, env_seed
from fa_cli.errors import LegacyCheckpointError
from fa_cli.leases import LeaseThread
from fa_cli.nets import native
from fa_cli.training.grouped import GroupedPPO, Seed
from fa_cli.states import Outcome
from fa_cli.db.engine import Store
from fa_cli.training.run import _stop
from fa_cli.training.evaluation import evaluate
from fa_cli.training.callbacks import (
    DiagnosticsRecorder,
    EpisodeRecorder,
    JobCallbacks,
    JobRun,
    LeaseKeeper,
    ProgressHook,
    ProgressReporter,
    StopOnSignal,
)


@dataclass
class _Member:
    """One job of a group and what its run holds."""

    job: queue.ClaimedJob
    train_env: Any
    eval_env: Any
    seed: Seed | None = None
    run: JobRun | None = None
    episodes: EpisodeRecorder | None = None
    diagnostics: DiagnosticsRecorder | None = None
    reporter: ProgressReporter | None = None
    targets: list[int] | None = None
    eval_steps: frozenset[int] = frozenset()
    last_checkpoint: float = 0.0  # time.monotonic() of its last checkpoint
    outcome: Outcome | None = None

    def take_records(self, up_to: int) -> list[dict[str, Any]]:
        """The ``episodes`` and ``ppo`` rows up to ``up_to`` (as run_job's)."""
        assert self.episodes is not None and self.diagnostics is not None
        rows = (records.episodes_row(self.episodes.take(up_to), up_to), records.ppo_row(self.diagnostics.take(up_to), up_to))
        return [r for r in rows if r is not None]


def run_group(
    store: Store,
    jobs: Sequence[queue.ClaimedJob],
    *,
    should_stop: Callable[[], bool] = lambda: False,
    lease_seconds: float = DEFAULT_LEASE_SECONDS,
    heartbeat_seconds: float = DEFAULT_HEARTBEAT_SECONDS,
    checkpoint_seconds: float | None = None,
    on_progress: ProgressHook | None = None,
    on_notice: Callable[[str, int], None] | None = None,
    on_checkpoint: Callable[[int], None] | None = None,
    on_end: Callable[[int], None] | None = None,
) -> list[Outcome]:
    """Train claimed jobs whose configs differ only in the seed together, each until its budget, a stop or a lost lease.

    Each job checkpoints at each of its eval points and, with ``checkpoint_seconds``, also at the
    first rollout boundary after that much time without one, as :func:`~fa_cli.training.run.run_job` does. A job that stops (cancelled, lease lost, a signal) leaves the group and
    the others go on.

    :param jobs: the claimed jobs (their configs equal but for the seed)
    :param on_notice: gets one line and the job's id when a resume skipped an unreadable checkpoint
    :param on_checkpoint: gets the step of each checkpoint the database took
    :param on_end: gets a job's id the moment its outcome is set (its attempt in the group is over)
    :returns: each job's outcome, in the order of ``jobs``; a job whose checkpoint no fa reads (an old
        one `fa upgrade` could not convert) is failed for good, with its line, and the others train on
    :raises Exception: whatever setting up or training raised; every job of the group is then
        the caller's to record as a failed attempt
    """
    members = [_Member(job, build_vec_env(job.config, training=True),
                       build_vec_env(job.config, training=False, n_envs=min(job.config.eval_episodes, MAX_EVAL_ENVS)))
               for job in jobs]
    try:
        for member in members:
            try:
                _set_up(store, member, should_stop, lease_seconds, heartbeat_seconds, checkpoint_seconds, on_progress, on_notice)
            except LegacyCheckpointError as exc:  # this job's alone, and another attempt would meet it again
                _fail_for_good(store, member, str(exc), on_notice, on_end)
        ended = on_end or (lambda _job_id: None)
        while True:
            for member in [m for m in members if m.outcome is None]:
                assert member.targets is not None and member.seed is not None
                while member.targets and member.targets[0] <= member.seed.model.num_timesteps:
                    member.targets.pop(0)
                if not member.targets:
                    member.outcome = Outcome.DONE
                    ended(member.job.id)
            running = [m for m in members if m.outcome is None]
            if not running:
                break
            GroupedPPO([m.seed for m in running]).learn([m.targets[0] for m in running])
            for member in running:
                member.outcome = _after_chunk(store, member, lease_seconds, checkpoint_seconds, on_checkpoint)
                if member.outcome is not None:
                    ended(member.job.id)
        return [m.outcome for m in members]
    finally:
        for member in members:
            member.train_env.close()
            member.eval_env.close()


def _fail_for_good(store: Store, member: _Member, error: str, on_notice: Callable[[str, int], None] | None,
                   on_end: Callable[[int], None] | None) -> None:
    queue.fail(store, member.job, error, for_good=True)
    member.outcome = Outcome.FAILED
    if on_notice is not None:
        on_notice(error, member.job.id)
    if on_end is not None:
        on_end(member.job.id)


def _set_up(store: Store, member: _Member, should_stop: Callable[[], bool], lease_seconds: float, heartbeat_seconds: float,
            checkpoint_seconds: float | None, on_progress: ProgressHook | None,
            on_notice: Callable[[str, int], None] | None) -> None:
    """The job's model (fresh or resumed), callbacks and RNG streams, as run_job sets them up."""
    job, config = member.job, member.job.config
    resume = resume_point(store, job.id, job.checkpoint_step)
    if resume.notice() is not None and on_notice is not None:
        on_notice(resume.notice(), job.id)
    checkpoint, start = resume.checkpoint, resume.step
    queue.prepare_resume(store, job, start)
    if checkpoint is None:
        model = build_model(config, member.train_env)
        member.train_env.seed(env_seed(config.seed, 0, "train"))
    else:
        model = load_model(checkpoint, member.train_env, config)
        member.train_env.seed(env_seed(config.seed, 0, "train") + 7919 * start)
        restore_rng(checkpoint)
    run = JobRun(job.id, config.timesteps, boundary=model.num_timesteps)
    member.run, member.episodes, member.diagnostics = run, EpisodeRecorder(), DiagnosticsRecorder()
    member.reporter = ProgressReporter(run, on_progress)
    callback = JobCallbacks(run, [
        member.episodes,
        member.diagnostics,
        StopOnSignal(run, should_stop),
        LeaseKeeper(store, job, run, lease_seconds=lease_seconds, heartbeat_seconds=heartbeat_seconds),
        member.reporter,
    ])
    diagnostics = member.diagnostics

    def gradients(grads: list[Any]) -> None:
        # The per-module gradient norms of the ppo rows: DiagnosticsRecorder's GradientNorms hooks the
        # policy's own parameters, which a grouped update leaves untouched, so it is fed here.
        if diagnostics._gradients is not None:
            diagnostics._gradients._on_gradients(grads)

    # The RNG states the build (or the restore) left: this job's own.
    member.seed = Seed(model, callback, on_gradients=gradients)
    member.eval_steps = frozenset(config.eval_steps())
    if checkpoint_seconds is None:  # learn straight from one eval point to the next
        member.targets = [s for s in config.eval_steps() if s > start]
    else:  # stop at every rollout boundary to see whether a checkpoint is due
        member.targets = list(range(start + config.rollout_steps, config.timesteps + 1, config.rollout_steps))
    member.last_checkpoint = time.monotonic()


def _after_chunk(store: Store, member: _Member, lease_seconds: float, checkpoint_seconds: float | None,
                 on_checkpoint: Callable[[int], None] | None) -> Outcome | None:
    """At the step a job trained to: evaluate at an eval point, checkpoint there or where one is
    due (or where a stop left it); its outcome once it has one, else None."""
    assert member.seed is not None and member.run is not None and member.targets and member.reporter is not None
    job, config, run, model = member.job, member.job.config, member.run, member.seed.model
    with member.seed.streams.active():  # the checkpoint stores the global RNG states: this job's
        if run.stop is not None:
            return _stop(store, job, model, member.train_env, run, member.take_records(run.boundary))
        target = member.targets.pop(0)
        is_eval = target in member.eval_steps
        if not is_eval and time.monotonic() - member.last_checkpoint < (checkpoint_seconds or 0.0):
            return None
        metrics = member.take_records(target)
        if is_eval:
            row = evaluate(model, member.train_env, member.eval_env, config, list(job.noisy_positions),
                           keep_matrix=target == config.timesteps)
            row["timestep"] = target
            run.last_eval_return = row["value"]
            metrics.append(row)
        blob = pack_checkpoint(model, member.train_env, step=target, job_id=job.id, attempt=job.attempt)
    lease = queue.record_progress(store, job, step=target, metrics=metrics, checkpoint=blob,
                                  last_eval_return=run.last_eval_return if is_eval else None,
                                  final=target == config.timesteps, lease_seconds=lease_seconds)
    member.last_checkpoint = time.monotonic()
    if lease.held and on_checkpoint is not None:
        on_checkpoint(target)
    member.reporter.report()
    if not lease.held:
        return Outcome.LOST
    if lease.cancel_requested and target < config.timesteps:
        queue.release(store, job, cancelled=True)
        return Outcome.CANCELLED
    return Outcome.DONE if target == config.timesteps else None


MAX_GROUP = MAX_GROUP_SIZE  # most jobs one grouped worker trains at once (fa_cli.config)


def work_group(job: queue.ClaimedJob, options: Any, store: Store, owner: str, guard: Any, check_database: Any,
               progress: Any, send: Any, stopping: dict[str, int], claims: Any, *, faults: Any, provenance: Any,
               queue: Any, reserve: Any) -> None:
    """A worker's turn with a claimed job whose engine is ``grouped``: claim up to :data:`MAX_GROUP`
    - 1 more jobs that differ from it only in the seed, train them together (:func:`run_group`)
    and record each job's attempt and outcome, as :class:`fa_cli.workers.loop.Worker` does for one.

    Each job has its own attempt row, whose provenance names the engine and the group's job ids,
    and its own :class:`~fa_cli.leases.LeaseThread`, renewing its lease from its claim until its
    outcome is set. An exception while training fails (or, for an infrastructure fault, gives
    back) every job of the group: they were one process.
    """
    leases = {job.id: _lease(store, job, options)}  # held while its siblings are claimed, too
    try:
        jobs = _claim_group(job, options, store, owner, guard, claims, queue)
    except BaseException:
        leases[job.id].stop()
        raise
    for sibling in jobs[1:]:
        leases[sibling.id] = _lease(store, sibling, options)
    ids = [j.id for j in jobs]
    logs: dict[int, list[str]] = {}
    attempt_ids: dict[int, int] = {}
    for member in jobs:
        config = member.config
        label = f"{config.env_id} {config.arch} F{config.frame_stack} {config.noise.label} s{config.seed}"
        send("claimed", job=member.id, label=label, attempt=member.attempt, budget=config.timesteps,
             resume=member.checkpoint_step)
        logs[member.id] = [f"{time.strftime('%Y-%m-%d %H:%M:%S')} {owner}: attempt {member.attempt} of job {member.id} "
                           f"({label}) in a group of {len(jobs)} (jobs {', '.join(map(str, ids))})"
                           + (f", resuming from step {member.checkpoint_step}" if member.checkpoint_step else "")]

    def notice(message: str, job_id: int) -> None:
        logs[job_id].append(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {owner}: {message}")
        send("notice", job=job_id, message=message)

    outcomes: dict[int, Any] = {}
    try:
        for member in jobs:
            attempt_ids[member.id] = attempts.start_attempt(store, member, {**provenance.collect(native.describe()), "engine": "grouped", "group": ids})
        results = run_group(store, jobs, should_stop=lambda: stopping["count"] > 0, lease_seconds=options.lease_seconds,
                            heartbeat_seconds=options.heartbeat_seconds, checkpoint_seconds=options.checkpoint_seconds,
                            on_progress=progress, on_notice=notice, on_checkpoint=lambda _step: guard.ok(),
                            on_end=lambda job_id: leases[job_id].stop())
        _stop_all(leases)
        check_database(force=True)
        for member, outcome in zip(jobs, results, strict=True):
            outcomes[member.id] = outcome
            send("finished", job=member.id, outcome=outcome)
    except Exception as exc:  # a failed group must not take the worker down
        _stop_all(leases)
        outcomes = _group_failed(exc, jobs, logs, store, guard, send, faults=faults, queue=queue, reserve=reserve)
    for member in jobs:
        outcome = outcomes.get(member.id, Outcome.FAILED)
        logs[member.id].append(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {owner}: {outcome}")
        if member.id in attempt_ids:
            guard.retry(faults.with_reserve(reserve, lambda m=member, o=outcome: attempts.end_attempt(
                store, attempt_ids[m.id], outcome=o, log="\n".join(logs[m.id]))), doing=f"closing job {member.id}'s attempt record")
    if all(o == Outcome.DONE for o in outcomes.values()):
        guard.ok()


def _lease(store: Store, job: queue.ClaimedJob, options: Any) -> LeaseThread:
    lease = LeaseThread(store, job, lease_seconds=options.lease_seconds, heartbeat_seconds=options.heartbeat_seconds)
    lease.start()
    return lease


def _stop_all(leases: dict[int, LeaseThread]) -> None:
    for lease in leases.values():
        lease.stop()  # a lease already stopped (its job ended earlier) returns at once


def _claim_group(job: queue.ClaimedJob, options: Any, store: Store, owner: str, guard: Any, claims: Any,
                 queue: Any) -> list[queue.ClaimedJob]:
    """``job`` and up to :data:`MAX_GROUP` - 1 queued jobs that differ from it only in the seed, claimed."""
    with claims.get_lock():  # the siblings count against --max-jobs: room for them is taken first
        room = MAX_GROUP - 1 if options.max_jobs is None else min(MAX_GROUP - 1, max(0, options.max_jobs - claims.value))
        claims.value += room
    siblings = guard.retry(lambda: queue.claim_siblings(store, owner, job, room, lease_seconds=options.lease_seconds),
                           doing="claiming a group")
    with claims.get_lock():
        claims.value -= room - len(siblings)
    return [job, *siblings]


def _group_failed(exc: Exception, jobs: list[queue.ClaimedJob], logs: dict[int, list[str]], store: Store, guard: Any,
                  send: Any, *, faults: Any, queue: Any, reserve: Any) -> dict[int, Any]:
    """Record every job of a group that raised: failed, or given back for an infrastructure fault."""
    import traceback

    kind, error = faults.describe(exc)
    if kind == "replaced":
        raise faults.replaced(exc) from None
    detail = traceback.format_exc(limit=-3)
    outcomes: dict[int, Any] = {}
    for member in jobs:
        logs[member.id].append(traceback.format_exc())
        if kind == "infra":
            guard.retry(faults.with_reserve(reserve, lambda m=member: queue.release(store, m)),
                        doing=f"giving job {member.id} back to the queue")
            outcomes[member.id] = Outcome.RELEASED
            send("finished", job=member.id, outcome="back in the queue (database fault; attempt not counted)", error=error)
        else:
            status = guard.retry(faults.with_reserve(reserve, lambda m=member: queue.fail(store, m, f"{error}\n{detail}")),
                                 doing=f"recording job {member.id}'s failure")
            outcomes[member.id] = Outcome.FAILED
            send("finished", job=member.id, outcome=f"error ({status})", error=error)
    return outcomes
