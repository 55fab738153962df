"""One job, start to finish: build, learn in chunks, evaluate, checkpoint, resume.

The run learns in chunks that end on the job's eval steps (whole rollouts, see
:meth:`JobConfig.eval_steps`). After each chunk it evaluates deterministically
and writes the eval row, the training episodes since the last checkpoint and a
new checkpoint in one transaction (:func:`fa_cli.queue.record_progress`). A
callback inside SB3's rollout loop renews the lease, records training episodes
and stops promptly on a signal, a cancel or a lost lease.

What a checkpoint holds, how it is stored and which one a job resumes from is
:mod:`fa_cli.checkpoints`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecEnv, sync_envs_normalization

from fa_cli import queue
from fa_cli.checkpoints import CheckpointError, build_model, load_model, pack_checkpoint, resume_point, restore_rng
from fa_cli.config import JobConfig
from fa_cli.envs import build_vec_env, env_seed
from fa_cli.nets import actor_attention
from fa_cli.store import Store

HEARTBEAT_SECONDS = 10.0
DISPLAY_SECONDS = 2.0
MAX_EVAL_ENVS = 5


@dataclass
class Progress:
    """What the live display shows for one running job."""

    job_id: int
    steps: int
    budget: int
    steps_per_second: float | None
    last_eval_return: float | None


ProgressHook = Callable[[Progress], None]


# --- the training loop --------------------------------------------------------------------


class JobCallback(BaseCallback):
    """Inside SB3's rollout loop: training episodes, heartbeats and prompt stops.

    :param should_stop: returns True when the worker was asked to stop (signal)
    """

    def __init__(
        self,
        store: Store,
        job: queue.ClaimedJob,
        should_stop: Callable[[], bool],
        lease_seconds: float,
        heartbeat_seconds: float,
        on_progress: ProgressHook | None,
    ):
        super().__init__()
        self.store, self.job = store, job
        self.should_stop = should_stop
        self.lease_seconds, self.heartbeat_seconds = lease_seconds, heartbeat_seconds
        self.on_progress = on_progress
        self.episodes: list[dict[str, Any]] = []
        self.stop_reason: str | None = None
        self.boundary = 0  # num_timesteps at the start of the current rollout
        self.last_eval_return: float | None = None
        self._beat_at = self._shown_at = time.monotonic()
        self._rate_mark: tuple[float, int] | None = None  # (time, steps) at the last heartbeat
        self.steps_per_second: float | None = None

    def _on_rollout_start(self) -> None:
        self.boundary = self.num_timesteps
        if self._rate_mark is None:  # steps/s counts from the first step this process trains
            self._rate_mark = (time.monotonic(), self.num_timesteps)

    def _on_step(self) -> bool:
        for info in self.locals["infos"]:
            episode = info.get("episode")
            if episode is not None:
                self.episodes.append(
                    {"kind": "train", "timestep": self.num_timesteps, "value": float(episode["r"]), "data": {"length": int(episode["l"])}}
                )
        if self.should_stop():
            self.stop_reason = "signal"
            return False
        now = time.monotonic()
        if now - self._beat_at >= self.heartbeat_seconds:
            self._beat_at = self._shown_at = now
            return self.beat()
        if now - self._shown_at >= DISPLAY_SECONDS:  # the live display moves between heartbeats
            self._shown_at = now
            self.report()
        return True

    def beat(self) -> bool:
        """Renew the lease; returns False (stop) when it was lost or the job was cancelled."""
        now = time.monotonic()
        if self._rate_mark is not None:  # steps/s over the last heartbeat interval, updates included
            mark_time, mark_steps = self._rate_mark
            if now > mark_time and self.num_timesteps > mark_steps:
                self.steps_per_second = (self.num_timesteps - mark_steps) / (now - mark_time)
        self._rate_mark = (now, self.num_timesteps)
        lease = queue.heartbeat(
            self.store,
            self.job,
            steps_done=self.num_timesteps,
            steps_per_second=self.steps_per_second,
            lease_seconds=self.lease_seconds,
        )
        self.report()
        if not lease.held:
            self.stop_reason = "lost"
        elif lease.cancel_requested:
            self.stop_reason = "cancel"
        return self.stop_reason is None

    def report(self) -> None:
        if self.on_progress is not None:
            self.on_progress(
                Progress(self.job.id, self.num_timesteps, self.job.config.timesteps, self.steps_per_second, self.last_eval_return)
            )

    def take_episodes(self, up_to: int) -> list[dict[str, Any]]:
        """Training episodes that ended at or before ``up_to``; later ones are dropped
        (a stop mid-rollout resumes from the rollout's start, which replays them)."""
        kept = [e for e in self.episodes if e["timestep"] <= up_to]
        self.episodes = []
        return kept


def evaluate(model: PPO, train_env: VecEnv, eval_env: VecEnv, config: JobConfig, noisy: list[int]) -> dict[str, Any]:
    """Deterministic evaluation on the eval env with the training statistics frozen.

    Returns the eval metric row: mean return in ``value``; per-episode returns,
    lengths, mean behaviour and, for attention archs, the mean attention matrix
    and the share of attention that lands on noisy feature tokens in ``data``.
    """
    sync_envs_normalization(train_env, eval_env)
    behaviours: list[dict[str, float]] = []
    attention_sum: torch.Tensor | None = None
    attention_count = 0

    def collect(local: dict[str, Any], _globals: dict[str, Any]) -> None:
        nonlocal attention_sum, attention_count
        info, done = local["info"], local["done"]
        if done and "episode" in info:
            behaviours.append(info.get("behaviour", {}))
        if local["i"] == 0:  # once per vectorized step: the batch's attention
            weights = actor_attention(model.policy)
            if weights is not None:
                batch_mean = weights.mean(dim=1).sum(dim=0)  # heads averaged, batch summed
                attention_sum = batch_mean if attention_sum is None else attention_sum + batch_mean
                attention_count += weights.shape[0]

    returns, lengths = evaluate_policy(
        model, eval_env, n_eval_episodes=config.eval_episodes, deterministic=True, return_episode_rewards=True, callback=collect
    )
    data: dict[str, Any] = {"returns": [float(r) for r in returns], "lengths": [int(n) for n in lengths]}
    keys = sorted({k for b in behaviours for k in b})
    data["behaviour"] = {k: float(np.mean([b[k] for b in behaviours if k in b])) for k in keys}
    if attention_sum is not None and attention_count:
        matrix = (attention_sum / attention_count).cpu().numpy()
        entry: dict[str, Any] = {"matrix": np.round(matrix, 5).tolist()}
        if noisy and matrix.shape[0] == matrix.shape[1] and max(noisy) < matrix.shape[1]:
            entry["noise_share"] = float(matrix[:, noisy].sum(axis=1).mean())
            entry["uniform_share"] = len(noisy) / matrix.shape[1]
        data["attention"] = entry
    return {"kind": "eval", "value": float(np.mean(returns)), "data": data}


def run_job(
    store: Store,
    job: queue.ClaimedJob,
    *,
    should_stop: Callable[[], bool] = lambda: False,
    lease_seconds: float = queue.DEFAULT_LEASE_SECONDS,
    heartbeat_seconds: float = HEARTBEAT_SECONDS,
    checkpoint_seconds: float | None = None,
    on_progress: ProgressHook | None = None,
    on_notice: Callable[[str], None] | None = None,
) -> str:
    """Train one claimed job until its budget, a stop or a lost lease.

    It checkpoints at every eval point and, with ``checkpoint_seconds``, also at the
    first rollout boundary after that much time without one (so a kill loses at most
    about that much work, however far apart the eval points are).

    :param on_notice: gets one line when the resume skipped an unreadable checkpoint,
        naming the checkpoint used instead
    :returns: ``done``, ``released`` (stopped by a signal, back in the queue),
        ``cancelled`` or ``lost`` (another worker holds the lease now)
    :raises Exception: whatever training raised (a checkpoint in the old pickle format
        included); the worker records it as a failed attempt
    """
    config = job.config
    noisy = list(job.noisy_positions)
    train_env = build_vec_env(config, training=True)
    eval_env = build_vec_env(config, training=False, n_envs=min(config.eval_episodes, MAX_EVAL_ENVS))
    try:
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
            train_env.seed(env_seed(config.seed, 0, "train") + 7919 * start)
            restore_rng(checkpoint)
        callback = JobCallback(store, job, should_stop, lease_seconds, heartbeat_seconds, on_progress)
        callback.boundary = model.num_timesteps
        eval_steps = config.eval_steps()
        if checkpoint_seconds is None:  # learn straight from one eval point to the next
            targets = [s for s in eval_steps if s > start]
        else:  # stop at every rollout boundary to see whether a checkpoint is due
            targets = list(range(start + config.rollout_steps, config.timesteps + 1, config.rollout_steps))
        last_checkpoint = time.monotonic()
        for target in targets:
            model.learn(target - model.num_timesteps, reset_num_timesteps=False, callback=callback, progress_bar=False)
            if callback.stop_reason is not None:
                return _stop(store, job, model, train_env, callback)
            is_eval = target in eval_steps
            if not is_eval and time.monotonic() - last_checkpoint < (checkpoint_seconds or 0.0):
                continue
            metrics = callback.take_episodes(target)
            if is_eval:
                row = evaluate(model, train_env, eval_env, config, noisy)
                row["timestep"] = target
                callback.last_eval_return = row["value"]
                metrics.append(row)
            blob = pack_checkpoint(model, train_env, step=target, job_id=job.id, attempt=job.attempt)
            lease = queue.record_progress(
                store,
                job,
                step=target,
                metrics=metrics,
                checkpoint=blob,
                last_eval_return=callback.last_eval_return if is_eval else None,
                final=target == config.timesteps,
                lease_seconds=lease_seconds,
            )
            last_checkpoint = time.monotonic()
            callback.report()
            if not lease.held:
                return "lost"
            if lease.cancel_requested and target < config.timesteps:
                queue.release(store, job, cancelled=True)
                return "cancelled"
        return "done"
    finally:
        train_env.close()
        eval_env.close()


def _stop(store: Store, job: queue.ClaimedJob, model: PPO, venv: VecEnv, callback: JobCallback) -> str:
    """Checkpoint at the last whole rollout and hand the job back (signal or cancel)."""
    if callback.stop_reason == "lost":
        return "lost"
    step = callback.boundary
    blob = pack_checkpoint(model, venv, step=step, job_id=job.id, attempt=job.attempt)
    lease = queue.record_progress(store, job, step=step, metrics=callback.take_episodes(step), checkpoint=blob)
    if not lease.held:
        return "lost"
    cancelled = callback.stop_reason == "cancel"
    queue.release(store, job, cancelled=cancelled)
    return "cancelled" if cancelled else "released"

