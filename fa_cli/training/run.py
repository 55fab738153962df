"""One job, start to finish: build, learn in chunks, evaluate, checkpoint, resume.

The run learns in chunks that end on the job's eval steps (whole rollouts, see
:meth:`JobConfig.eval_steps`). After each chunk it evaluates deterministically
(:mod:`fa_cli.training.evaluation`) and writes the eval row, the training episodes since the
last checkpoint and a new checkpoint in one transaction (:func:`fa_cli.queue.record_progress`).
Inside SB3's rollout loop the job's callbacks (:mod:`fa_cli.training.callbacks`) do the rest.

What a checkpoint holds is :mod:`fa_cli.checkpoints.format`'s, which one a job resumes from
:mod:`fa_cli.checkpoints.storage`'s, and building the model :mod:`fa_cli.training.agent`'s.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecEnv

from fa_cli import queue, records
from fa_cli.checkpoints.format import pack_checkpoint
from fa_cli.checkpoints.storage import resume_point
from fa_cli.config import (
    DEFAULT_HEARTBEAT_SECONDS,
    DEFAULT_LEASE_SECONDS,
    MAX_EVAL_ENVS,
    RESUME_RESEED_STRIDE,
    JobConfig,
)
from fa_cli.db.engine import Store
from fa_cli.envs import build_vec_env, env_seed
from fa_cli.states import Outcome
from fa_cli.training.agent import build_model, load_model, restore_rng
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
from fa_cli.training.evaluation import evaluate


def run_job(
    store: Store,
    job: queue.ClaimedJob,
    *,
    should_stop: Callable[[], bool] = lambda: False,
    lease_seconds: float = DEFAULT_LEASE_SECONDS,
    heartbeat_seconds: float = DEFAULT_HEARTBEAT_SECONDS,
    checkpoint_seconds: float | None = None,
    on_progress: ProgressHook | None = None,
    on_notice: Callable[[str], None] | None = None,
    on_checkpoint: Callable[[int], None] | None = None,
) -> Outcome:
    """Train one claimed job until its budget, a stop or a lost lease.

    It checkpoints at every eval point and, with ``checkpoint_seconds``, also at the
    first rollout boundary after that much time without one (so a kill loses at most
    about that much work, however far apart the eval points are). Inside SB3's rollout
    loop the job's callbacks (:class:`JobCallbacks`) record training episodes and PPO's
    diagnostics, stop on a signal, keep the lease and feed the live display.

    :param on_notice: gets one line when the resume skipped an unreadable checkpoint,
        naming the checkpoint used instead
    :param on_checkpoint: gets the step of each checkpoint the database took
    :returns: :attr:`Outcome.DONE`, :attr:`Outcome.RELEASED` (stopped by a signal, back in
        the queue), :attr:`Outcome.CANCELLED` or :attr:`Outcome.LOST` (another worker holds
        the lease now)
    :raises Exception: whatever training raised (a checkpoint in the old pickle format
        included); the worker records it as a failed attempt
    """
    config = job.config
    train_env = build_vec_env(config, training=True)
    eval_env = build_vec_env(config, training=False, n_envs=min(config.eval_episodes, MAX_EVAL_ENVS))
    try:
        model, start = _start(store, job, train_env, on_notice)
        chunks = _Chunks(store, job, model, train_env, eval_env, lease_seconds, on_checkpoint)
        keeper = LeaseKeeper(store, job, chunks.run, lease_seconds=lease_seconds, heartbeat_seconds=heartbeat_seconds)
        callback = JobCallbacks(chunks.run, [chunks.episodes, chunks.diagnostics, StopOnSignal(chunks.run, should_stop),
                                             keeper, chunks.reporter(on_progress)])
        eval_steps = config.eval_steps()
        last_checkpoint = time.monotonic()
        for target in _targets(config, start, checkpoint_seconds):
            model.learn(
                target - model.num_timesteps, reset_num_timesteps=False, callback=callback, log_interval=None, progress_bar=False
            )
            if chunks.run.stop is not None:
                return _stop(store, job, model, train_env, chunks.run, chunks.take_records(chunks.run.boundary))
            is_eval = target in eval_steps
            if not is_eval and time.monotonic() - last_checkpoint < (checkpoint_seconds or 0.0):
                continue
            outcome = chunks.checkpoint(target, is_eval)
            last_checkpoint = time.monotonic()
            if outcome is not None:
                return outcome
        return Outcome.DONE
    finally:
        train_env.close()
        eval_env.close()


def _targets(config: JobConfig, start: int, checkpoint_seconds: float | None) -> list[int]:
    """The steps each chunk of learning ends at: the eval steps, or with ``checkpoint_seconds``
    every rollout boundary (where a checkpoint may be due)."""
    if checkpoint_seconds is None:  # learn straight from one eval point to the next
        return [s for s in config.eval_steps() if s > start]
    return list(range(start + config.rollout_steps, config.timesteps + 1, config.rollout_steps))


def _start(store: Store, job: queue.ClaimedJob, train_env: VecEnv, on_notice: Callable[[str], None] | None) -> tuple[PPO, int]:
    """The model to train, fresh or from the job's resume point, and the step it starts at."""
    config = job.config
    resume = resume_point(store, job.id, job.checkpoint_step)
    if resume.notice() is not None and on_notice is not None:
        on_notice(resume.notice())
    checkpoint, start = resume.checkpoint, resume.step
    queue.prepare_resume(store, job, start)
    if checkpoint is None:
        model = build_model(config, train_env)
        # PPO(seed=...) reseeds the env with the bare job seed; restore the stack's own seeds.
        train_env.seed(env_seed(config.seed, 0, "train"))
    else:
        model = load_model(checkpoint, train_env, config)
        # Fresh episodes after a resume (the simulator state itself cannot be checkpointed);
        # after the build, which reseeds the env with the job's seed.
        train_env.seed(env_seed(config.seed, 0, "train") + RESUME_RESEED_STRIDE * start)
        restore_rng(checkpoint)
    return model, start


class _Chunks:
    """What a run keeps between its chunks of learning: the recorders, and a checkpoint at each chunk's end."""

    def __init__(self, store: Store, job: queue.ClaimedJob, model: PPO, train_env: VecEnv, eval_env: VecEnv,
                 lease_seconds: float, on_checkpoint: Callable[[int], None] | None) -> None:
        self.store, self.job, self.model, self.train_env, self.eval_env = store, job, model, train_env, eval_env
        self.lease_seconds, self.on_checkpoint = lease_seconds, on_checkpoint
        self.run = JobRun(job.id, job.config.timesteps, boundary=model.num_timesteps)
        self.episodes, self.diagnostics = EpisodeRecorder(), DiagnosticsRecorder()
        self._reporter: ProgressReporter | None = None

    def reporter(self, on_progress: ProgressHook | None) -> ProgressReporter:
        self._reporter = ProgressReporter(self.run, on_progress)
        return self._reporter

    def take_records(self, up_to: int) -> list[dict[str, Any]]:
        """The ``episodes`` and ``ppo`` rows of everything since the last call that happened
        at or before ``up_to``; later ones are dropped (a stop mid-rollout resumes from the
        rollout's start, which replays them)."""
        rows = (records.episodes_row(self.episodes.take(up_to), up_to), records.ppo_row(self.diagnostics.take(up_to), up_to))
        return [r for r in rows if r is not None]

    def checkpoint(self, target: int, is_eval: bool) -> Outcome | None:
        """Evaluate (at an eval step), then store the rows and a checkpoint at ``target`` in one transaction.

        :returns: :attr:`Outcome.LOST` or :attr:`Outcome.CANCELLED` when the run ends here, else None
        """
        config, job = self.job.config, self.job
        metrics = self.take_records(target)
        if is_eval:
            # The full matrix only at the end: it is d x d per eval, the summary a few numbers.
            row = evaluate(self.model, self.train_env, self.eval_env, config, list(job.noisy_positions),
                           keep_matrix=target == config.timesteps)
            row["timestep"] = target
            self.run.last_eval_return = row["value"]
            metrics.append(row)
        blob = pack_checkpoint(self.model, self.train_env, step=target, job_id=job.id, attempt=job.attempt)
        lease = queue.record_progress(
            self.store, job, step=target, metrics=metrics, checkpoint=blob,
            last_eval_return=self.run.last_eval_return if is_eval else None,
            final=target == config.timesteps, lease_seconds=self.lease_seconds,
        )
        if lease.held and self.on_checkpoint is not None:
            self.on_checkpoint(target)
        assert self._reporter is not None
        self._reporter.report()
        if not lease.held:
            return Outcome.LOST
        if lease.cancel_requested and target < config.timesteps:
            queue.release(self.store, job, cancelled=True)
            return Outcome.CANCELLED
        return None


def _stop(store: Store, job: queue.ClaimedJob, model: PPO, venv: VecEnv, run: JobRun, metrics: list[dict[str, Any]]) -> Outcome:
    """Checkpoint at the last whole rollout and hand the job back (signal or cancel).

    :param metrics: the rows of what happened up to that rollout's start
    """
    if run.stop is Outcome.LOST:
        return Outcome.LOST
    step = run.boundary
    blob = pack_checkpoint(model, venv, step=step, job_id=job.id, attempt=job.attempt)
    lease = queue.record_progress(store, job, step=step, metrics=metrics, checkpoint=blob)
    if not lease.held:
        return Outcome.LOST
    cancelled = run.stop is Outcome.CANCELLED
    queue.release(store, job, cancelled=cancelled)
    return Outcome.CANCELLED if cancelled else Outcome.RELEASED
