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

from fa_cli import queue, records
from fa_cli.checkpoints import build_model, load_model, pack_checkpoint, resume_point, restore_rng
from fa_cli.config import DEFAULT_HEARTBEAT_SECONDS, DEFAULT_LEASE_SECONDS, JobConfig
from fa_cli.envs import build_vec_env, env_seed
from fa_cli.nets import actor_attention
from fa_cli.store import Store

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
        self.episodes: list[tuple[int, float, int]] = []  # (step at its end, return, length)
        self.updates: list[tuple[int, dict[str, float]]] = []  # (step, PPO's diagnostics of that update)
        self._last_update: float | None = None
        self._started: tuple[float, int] | None = None
        self.stop_reason: str | None = None
        self.boundary = 0  # num_timesteps at the start of the current rollout
        self.last_eval_return: float | None = None
        self._beat_at = self._shown_at = time.monotonic()
        self._rate_mark: tuple[float, int] | None = None  # (time, steps) at the last heartbeat
        self.steps_per_second: float | None = None

    def _on_rollout_start(self) -> None:
        self.take_diagnostics()  # the update that just ran trained on the rollout that ended here
        self.boundary = self.num_timesteps
        if self._rate_mark is None:  # steps/s counts from the first step this process trains
            self._rate_mark = (time.monotonic(), self.num_timesteps)
            self._started = (time.monotonic(), self.num_timesteps)

    def _on_training_end(self) -> None:
        self.take_diagnostics()  # learn() ends right after an update

    def take_diagnostics(self) -> None:
        """Keep what PPO's last ``train()`` recorded in SB3's logger (the ``train/*`` keys),
        with the ``rollout/*`` and ``time/*`` values SB3 would log beside them.

        ``learn(log_interval=None)`` never dumps the logger, so the values of the last
        update are still there; ``train/n_updates`` tells a new update from one taken already.
        """
        values = self.model.logger.name_to_value
        n_updates = values.get("train/n_updates")
        if n_updates is None or n_updates == self._last_update:
            return
        self._last_update = n_updates
        # SB3 records numpy scalars (np.float32 for approx_kl) as well as Python numbers.
        record = {k: float(v) for k, v in values.items() if k.startswith("train/") and np.ndim(v) == 0 and np.isreal(v)}
        buffer = self.model.ep_info_buffer
        if buffer:
            record["rollout/ep_rew_mean"] = float(np.mean([e["r"] for e in buffer]))
            record["rollout/ep_len_mean"] = float(np.mean([e["l"] for e in buffer]))
        if self._started is not None:
            start_time, start_steps = self._started
            elapsed = time.monotonic() - start_time
            record["time/time_elapsed"] = elapsed
            if elapsed > 0:
                record["time/fps"] = (self.num_timesteps - start_steps) / elapsed
        record["time/total_timesteps"] = float(self.num_timesteps)
        self.updates.append((self.num_timesteps, record))

    def _on_step(self) -> bool:
        for info in self.locals["infos"]:
            episode = info.get("episode")
            if episode is not None:
                self.episodes.append((self.num_timesteps, float(episode["r"]), int(episode["l"])))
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

    def take_records(self, up_to: int) -> list[dict[str, Any]]:
        """The ``episodes`` and ``ppo`` rows of everything since the last call that happened
        at or before ``up_to``; later ones are dropped (a stop mid-rollout resumes from the
        rollout's start, which replays them)."""
        episodes = [e for e in self.episodes if e[0] <= up_to]
        updates = [u for u in self.updates if u[0] <= up_to]
        self.episodes, self.updates = [], []
        rows = (records.episodes_row(episodes, up_to), records.ppo_row(updates, up_to))
        return [r for r in rows if r is not None]


class AttentionMeter:
    """Sums an attention arch's weights over the eval steps: the mass real-feature and
    noisy queries put on noisy keys, and the entropy of attention rows, per head.

    :param noisy: the noisy tokens' positions (empty on clean observations)
    """

    def __init__(self, noisy: list[int]):
        self.noisy = noisy
        self.samples = 0
        self.matrix: torch.Tensor | None = None  # head-averaged, summed over samples
        self.entropy: torch.Tensor | None = None  # per head, summed over samples (mean over rows)
        self.mass: torch.Tensor | None = None  # per head x [real queries, noisy queries], summed over samples

    def add(self, weights: torch.Tensor) -> None:
        """:param weights: one forward's attention, (batch, heads, d, d), rows summing to 1"""
        weights = weights.detach().double()
        tokens = weights.shape[-1]
        plogp = torch.where(weights > 0, weights * weights.clamp_min(1e-300).log(), torch.zeros_like(weights))
        entropy = -plogp.sum(-1).mean(-1).sum(0)
        matrix = weights.mean(1).sum(0)
        self.matrix = matrix if self.matrix is None else self.matrix + matrix
        self.entropy = entropy if self.entropy is None else self.entropy + entropy
        if self.noisy and max(self.noisy) < tokens:
            is_noisy = torch.zeros(tokens, dtype=torch.bool)
            is_noisy[self.noisy] = True
            on_noisy = weights[..., is_noisy].sum(-1)  # (batch, heads, queries)
            real = on_noisy[..., ~is_noisy].mean(-1).sum(0) if (~is_noisy).any() else torch.zeros(weights.shape[1])
            mass = torch.stack([real, on_noisy[..., is_noisy].mean(-1).sum(0)], dim=-1)
            self.mass = mass if self.mass is None else self.mass + mass
        self.samples += weights.shape[0]

    def summary(self, *, keep_matrix: bool) -> dict[str, Any] | None:
        if not self.samples or self.matrix is None or self.entropy is None:
            return None
        n = self.samples
        return records.attention_summary(
            (self.mass / n).tolist() if self.mass is not None else None,
            (self.entropy / n).tolist(),
            tokens=self.matrix.shape[0],
            noisy=self.noisy,
            matrix=(self.matrix / n).tolist() if keep_matrix else None,
        )


def evaluate(
    model: PPO, train_env: VecEnv, eval_env: VecEnv, config: JobConfig, noisy: list[int], *, keep_matrix: bool = True
) -> dict[str, Any]:
    """Deterministic evaluation on the eval env with the training statistics frozen.

    Returns the eval metric row (:mod:`fa_cli.records`): mean return in ``value``;
    per-episode returns, lengths, mean behaviour and, for attention archs, the
    attention summary (shares on noisy keys by query group, row entropy, per head)
    in ``data``; the mean attention matrix only with ``keep_matrix``.
    """
    sync_envs_normalization(train_env, eval_env)
    behaviours: list[dict[str, float]] = []
    meter = AttentionMeter(noisy)

    def collect(local: dict[str, Any], _globals: dict[str, Any]) -> None:
        info, done = local["info"], local["done"]
        if done and "episode" in info:
            behaviours.append(info.get("behaviour", {}))
        if local["i"] == 0:  # once per vectorized step: the batch's attention
            weights = actor_attention(model.policy)
            if weights is not None:
                meter.add(weights)

    returns, lengths = evaluate_policy(
        model, eval_env, n_eval_episodes=config.eval_episodes, deterministic=True, return_episode_rewards=True, callback=collect
    )
    data: dict[str, Any] = {"returns": [float(r) for r in returns], "lengths": [int(n) for n in lengths]}
    keys = sorted({k for b in behaviours for k in b})
    data["behaviour"] = {k: float(np.mean([b[k] for b in behaviours if k in b])) for k in keys}
    attention = meter.summary(keep_matrix=keep_matrix)
    if attention is not None:
        data["attention"] = attention
    return {"kind": records.EVAL, "value": float(np.mean(returns)), "data": data}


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
) -> str:
    """Train one claimed job until its budget, a stop or a lost lease.

    It checkpoints at every eval point and, with ``checkpoint_seconds``, also at the
    first rollout boundary after that much time without one (so a kill loses at most
    about that much work, however far apart the eval points are).

    :param on_notice: gets one line when the resume skipped an unreadable checkpoint,
        naming the checkpoint used instead
    :param on_checkpoint: gets the step of each checkpoint the database took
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
            model.learn(
                target - model.num_timesteps, reset_num_timesteps=False, callback=callback, log_interval=None, progress_bar=False
            )
            if callback.stop_reason is not None:
                return _stop(store, job, model, train_env, callback)
            is_eval = target in eval_steps
            if not is_eval and time.monotonic() - last_checkpoint < (checkpoint_seconds or 0.0):
                continue
            metrics = callback.take_records(target)
            if is_eval:
                # The full matrix only at the end: it is d x d per eval, the summary a few numbers.
                row = evaluate(model, train_env, eval_env, config, noisy, keep_matrix=target == config.timesteps)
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
            if lease.held and on_checkpoint is not None:
                on_checkpoint(target)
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
    lease = queue.record_progress(store, job, step=step, metrics=callback.take_records(step), checkpoint=blob)
    if not lease.held:
        return "lost"
    cancelled = callback.stop_reason == "cancel"
    queue.release(store, job, cancelled=cancelled)
    return "cancelled" if cancelled else "released"

