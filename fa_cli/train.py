"""One job, start to finish: build, learn in chunks, evaluate, checkpoint, resume.

The run learns in chunks that end on the job's eval steps (whole rollouts, see
:meth:`JobConfig.eval_steps`). After each chunk it evaluates deterministically
and writes the eval row, the training episodes since the last checkpoint and a
new checkpoint in one transaction (:func:`fa_cli.queue.record_progress`).

Inside SB3's rollout loop, small callbacks with one concern each, chained as SB3
chains callbacks (:class:`JobCallbacks`, a ``CallbackList``), do the rest:
:class:`EpisodeRecorder` keeps the training episodes, :class:`DiagnosticsRecorder`
PPO's ``train/*`` values of each update, :class:`StopOnSignal` stops at the next step
after a signal, :class:`LeaseKeeper` renews the lease and stops on a cancel or a lost
lease, and :class:`ProgressReporter` feeds the live display. They share one
:class:`JobRun`: why training stopped, the step the current rollout began at (where
a stop checkpoints), the live figures.

What a checkpoint holds, how it is stored and which one a job resumes from is
:mod:`fa_cli.checkpoints`.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecEnv, sync_envs_normalization

from fa_cli import queue, records
from fa_cli.checkpoints import build_model, load_model, pack_checkpoint, resume_point, restore_rng
from fa_cli.config import DEFAULT_HEARTBEAT_SECONDS, DEFAULT_LEASE_SECONDS, JobConfig
from fa_cli.envs import build_vec_env, env_seed
from fa_cli.nets import actor_attention, gradient_module
from fa_cli.states import Outcome
from fa_cli.store import Store

DISPLAY_SECONDS = 2.0
MAX_EVAL_ENVS = 5
# A job's steps/s (heartbeats, the live display) is taken over at least this much of the latest
# training: a PPO update passes without a step, so a window shorter than a rollout and its update
# swings between the rollout's speed and a fraction of it (measured: 70 to 1,300 steps/s, ten
# seconds apart, for a job that trained at 470).
RATE_WINDOW_SECONDS = 300.0


@dataclass
class Progress:
    """What the live display shows for one running job."""

    job_id: int
    steps: int
    budget: int
    steps_per_second: float | None
    last_eval_return: float | None


ProgressHook = Callable[[Progress], None]


# --- the callbacks inside SB3's rollout loop, one concern each -------------------------------


@dataclass
class JobRun:
    """What one job's callbacks share with each other and with :func:`run_job`.

    :param job_id: the job's id (the live display names it)
    :param budget: the job's total steps
    """

    job_id: int
    budget: int
    boundary: int = 0  # num_timesteps at the start of the current rollout: where a stop checkpoints
    stop: Outcome | None = None  # set by the callback that stopped training: RELEASED, CANCELLED or LOST
    steps_per_second: float | None = None  # over the latest RATE_WINDOW_SECONDS of training (TrailingRate)
    heartbeat_at: float | None = None  # time.monotonic() of the last heartbeat sent
    last_eval_return: float | None = None  # set by run_job after each evaluation


class JobCallbacks(CallbackList):
    """The job's callbacks, chained (:class:`~stable_baselines3.common.callbacks.CallbackList`).

    Besides calling each in turn, it keeps :attr:`JobRun.boundary`: the step each rollout
    starts at, the last whole rollout a stop mid-rollout checkpoints at.

    :param run: the state the callbacks share
    :param callbacks: called in this order at every event
    """

    def __init__(self, run: JobRun, callbacks: list[BaseCallback]):
        super().__init__(callbacks)
        self.run = run

    def _on_rollout_start(self) -> None:
        super()._on_rollout_start()
        self.run.boundary = self.num_timesteps


class EpisodeRecorder(BaseCallback):
    """Keep every training episode Monitor reports (its step at the end, return and length),
    for the ``episodes`` rows (:func:`fa_cli.records.episodes_row`)."""

    def __init__(self) -> None:
        super().__init__()
        self.episodes: list[tuple[int, float, int]] = []  # (step at its end, return, length)

    def _on_step(self) -> bool:
        for info in self.locals["infos"]:
            episode = info.get("episode")
            if episode is not None:
                self.episodes.append((self.num_timesteps, float(episode["r"]), int(episode["l"])))
        return True

    def take(self, up_to: int) -> list[tuple[int, float, int]]:
        """The episodes since the last call that ended at or before ``up_to``; later ones are dropped."""
        episodes = [e for e in self.episodes if e[0] <= up_to]
        self.episodes = []
        return episodes


# Per-module gradient norms are measured on every GRADIENT_SAMPLE_EVERY-th minibatch: an update
# has hundreds (LunarLander 1,024, Ant 1,280), and a sample keeps the cost off the training step.
GRADIENT_SAMPLE_EVERY = 8


class GradientNorms:
    """Per-module gradient norms of PPO's minibatches, before and after the clip.

    SB3 clips the whole policy's gradient at ``max_grad_norm`` (``clip_grad_norm_``), so a
    module's clipped norm is its own norm times the one factor min(1, max / (total + 1e-6)):
    measuring the gradients as backward produces them gives both. Under the per-module clip
    (``grad_clip = "per_module"``, :func:`fa_cli.nets.clip_each_module`) each module has its
    own factor min(1, max / (norm + 1e-6)), and ``grad/clip_factor`` is left out. A hook on the parameters
    (``register_multi_grad_hook``) sees each backward's gradients once they are all computed.

    :param policy: the PPO policy whose gradients to measure
    :param max_grad_norm: PPO's ``max_grad_norm``
    :param per_module: whether each module is clipped on its own
    :param every: measure one minibatch in this many
    """

    def __init__(self, policy: torch.nn.Module, max_grad_norm: float, every: int = GRADIENT_SAMPLE_EVERY,
                 per_module: bool = False):
        named = [(n, p) for n, p in policy.named_parameters() if p.requires_grad]
        self.modules = sorted({gradient_module(n) for n, _ in named})
        self._module_of = [self.modules.index(gradient_module(n)) for n, _ in named]
        self.max_grad_norm, self.every, self.per_module = float(max_grad_norm), every, per_module
        self._calls = 0
        self._sums: list[float] = []  # per module: sum of norms before the clip; then the clipped ones; then the factor
        self._samples = 0
        self._handle = torch.autograd.graph.register_multi_grad_hook([p for _, p in named], self._on_gradients)

    def _on_gradients(self, grads: Any) -> None:
        self._calls += 1
        if (self._calls - 1) % self.every:
            return
        squares = [0.0] * len(self.modules)
        present = [(i, g) for i, g in enumerate(grads) if g is not None]
        if not present:
            return
        norms = torch._foreach_norm([g.detach() for _, g in present])
        for (i, _), norm in zip(present, torch.stack(norms).tolist(), strict=True):
            squares[self._module_of[i]] += norm * norm
        pre = [math.sqrt(x) for x in squares]
        if self.per_module:
            row = pre + [x * min(1.0, self.max_grad_norm / (x + 1e-6)) for x in pre] + [math.nan]
        else:
            factor = min(1.0, self.max_grad_norm / (math.sqrt(sum(squares)) + 1e-6))
            row = pre + [x * factor for x in pre] + [factor]
        self._sums = row if not self._sums else [a + b for a, b in zip(self._sums, row, strict=True)]
        self._samples += 1

    def take(self) -> dict[str, float]:
        """The means over the minibatches measured since the last call: ``grad/<module>_norm``
        (before the clip), ``grad/<module>_norm_clipped`` and ``grad/clip_factor``."""
        if not self._samples:
            return {}
        means = [x / self._samples for x in self._sums]
        k = len(self.modules)
        out = {f"grad/{m}_norm": means[i] for i, m in enumerate(self.modules)}
        out.update({f"grad/{m}_norm_clipped": means[k + i] for i, m in enumerate(self.modules)})
        if not self.per_module:
            out["grad/clip_factor"] = means[-1]
        self._sums, self._samples = [], 0
        return out

    def close(self) -> None:
        self._handle.remove()


class DiagnosticsRecorder(BaseCallback):
    """Keep what each PPO update recorded in SB3's logger (the ``train/*`` keys), with the
    ``rollout/*`` and ``time/*`` values SB3 would log beside them, for the ``ppo`` rows
    (:func:`fa_cli.records.ppo_row`).

    ``learn(log_interval=None)`` never dumps the logger, so the values of the last update
    are still there when the next rollout starts (and when ``learn()`` ends, right after an
    update); ``train/n_updates`` tells a new update from one taken already. Each update also
    gets its per-module gradient norms (:class:`GradientNorms`).
    """

    def __init__(self) -> None:
        super().__init__()
        self.updates: list[tuple[int, dict[str, float]]] = []  # (step, PPO's diagnostics of that update)
        self._last_update: float | None = None
        self._started: tuple[float, int] | None = None  # (time, steps) when this process began to train
        self._gradients: GradientNorms | None = None

    def _on_training_start(self) -> None:
        clip = getattr(self.model, "fa_per_module_clip", None)  # set by build_model for grad_clip = "per_module"
        self._gradients = GradientNorms(self.model.policy, clip if clip is not None else self.model.max_grad_norm,
                                        per_module=clip is not None)

    def _on_rollout_start(self) -> None:
        self.take_diagnostics()  # the update that just ran trained on the rollout that ended here
        if self._started is None:  # time/fps counts from the first step this process trains
            self._started = (time.monotonic(), self.num_timesteps)

    def _on_training_end(self) -> None:
        self.take_diagnostics()  # learn() ends right after an update
        if self._gradients is not None:
            self._gradients.close()
            self._gradients = None

    def _on_step(self) -> bool:
        return True

    def take_diagnostics(self) -> None:
        """Keep the last update's values, unless they were kept already."""
        values = self.model.logger.name_to_value
        n_updates = values.get("train/n_updates")
        if n_updates is None or n_updates == self._last_update:
            return
        self._last_update = n_updates
        # SB3 records numpy scalars (np.float32 for approx_kl) as well as Python numbers.
        record = {k: float(v) for k, v in values.items() if k.startswith("train/") and np.ndim(v) == 0 and np.isreal(v)}
        if self._gradients is not None:
            record.update(self._gradients.take())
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

    def take(self, up_to: int) -> list[tuple[int, dict[str, float]]]:
        """The updates since the last call taken at or before ``up_to``; later ones are dropped."""
        updates = [u for u in self.updates if u[0] <= up_to]
        self.updates = []
        return updates


class StopOnSignal(BaseCallback):
    """Stop training at the next step once the worker was asked to stop (SIGTERM, SIGUSR2, Ctrl-C);
    the job is then checkpointed at its last whole rollout and released (:attr:`Outcome.RELEASED`).

    :param run: the state the job's callbacks share
    :param should_stop: returns True once the worker was asked to stop
    """

    def __init__(self, run: JobRun, should_stop: Callable[[], bool]):
        super().__init__()
        self.run, self.should_stop = run, should_stop

    def _on_step(self) -> bool:
        if self.run.stop is None and self.should_stop():
            self.run.stop = Outcome.RELEASED
        return self.run.stop is None


class TrailingRate:
    """Steps/s over the latest stretch of at least ``window`` seconds (or all of it, while shorter).

    ``add(now, steps)`` at each heartbeat returns the rate from the newest mark that is at least
    ``window`` old (else the first) to now, updates included; None until two marks differ.
    """

    def __init__(self, window: float = RATE_WINDOW_SECONDS) -> None:
        self.window = window
        self.marks: deque[tuple[float, int]] = deque()

    def add(self, now: float, steps: int) -> float | None:
        while len(self.marks) > 1 and self.marks[1][0] <= now - self.window:
            self.marks.popleft()
        rate = None
        if self.marks:
            since, steps_then = self.marks[0]
            if now > since and steps > steps_then:
                rate = (steps - steps_then) / (now - since)
        self.marks.append((now, steps))
        return rate


class LeaseKeeper(BaseCallback):
    """Renew the job's lease every ``heartbeat_seconds``, reporting the steps done and the
    steps/s of the latest training (:class:`TrailingRate`); stop training when the lease was lost (another worker
    holds the job: :attr:`Outcome.LOST`) or the user cancelled the job (:attr:`Outcome.CANCELLED`).

    Nothing is sent once another callback stopped the run.

    :param store: the database
    :param job: the job this worker holds
    :param run: the state the job's callbacks share
    :param lease_seconds: how long each renewal holds the lease
    :param heartbeat_seconds: the time between renewals (shorter than ``lease_seconds``)
    """

    def __init__(self, store: Store, job: queue.ClaimedJob, run: JobRun, *, lease_seconds: float, heartbeat_seconds: float):
        super().__init__()
        self.store, self.job, self.run = store, job, run
        self.lease_seconds, self.heartbeat_seconds = lease_seconds, heartbeat_seconds
        self._beat_at = time.monotonic()
        self._rate = TrailingRate()

    def _on_rollout_start(self) -> None:
        if not self._rate.marks:  # steps/s counts from the first step this process trains
            self._rate.add(time.monotonic(), self.num_timesteps)

    def _on_step(self) -> bool:
        if self.run.stop is not None:
            return False
        now = time.monotonic()
        if now - self._beat_at >= self.heartbeat_seconds:
            self._beat_at = now
            return self.beat()
        return True

    def beat(self) -> bool:
        """Renew the lease; returns False (stop) when it was lost or the job was cancelled."""
        now = time.monotonic()
        if self._rate.marks:
            self.run.steps_per_second = self._rate.add(now, self.num_timesteps) or self.run.steps_per_second
        lease = queue.heartbeat(
            self.store,
            self.job,
            steps_done=self.num_timesteps,
            steps_per_second=self.run.steps_per_second,
            lease_seconds=self.lease_seconds,
        )
        self.run.heartbeat_at = now
        if not lease.held:
            self.run.stop = Outcome.LOST
        elif lease.cancel_requested:
            self.run.stop = Outcome.CANCELLED
        return self.run.stop is None


class ProgressReporter(BaseCallback):
    """Feed the live display (``fa work``'s table): a :class:`Progress` after every heartbeat
    and every ``DISPLAY_SECONDS`` between them, none once a signal stopped the run.

    :param run: the state the job's callbacks share
    :param on_progress: gets each :class:`Progress`; None shows nothing
    """

    def __init__(self, run: JobRun, on_progress: ProgressHook | None):
        super().__init__()
        self.run, self.on_progress = run, on_progress
        self._shown_at = time.monotonic()
        self._heartbeat_seen: float | None = None

    def _on_step(self) -> bool:
        now = time.monotonic()
        if self.run.heartbeat_at != self._heartbeat_seen:  # the lease keeper just sent one: show its figures
            self._heartbeat_seen = self.run.heartbeat_at
            self._shown_at = now
            self.report()
        elif self.run.stop is None and now - self._shown_at >= DISPLAY_SECONDS:  # moves between heartbeats
            self._shown_at = now
            self.report()
        return True

    def report(self) -> None:
        """Show where the job is now."""
        if self.on_progress is not None:
            run = self.run
            self.on_progress(Progress(run.job_id, self.num_timesteps, run.budget, run.steps_per_second, run.last_eval_return))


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


def behaviour_summary(behaviours: list[dict[str, Any]]) -> dict[str, Any]:
    """An eval row's behaviour from its episodes' ``info["behaviour"]`` (:class:`fa_cli.envs.BehaviourRecorder`):
    ``episodes`` (each episode's dict, in the order of ``returns``), ``outcomes`` (how many
    episodes ended each way) and ``behaviour`` (each numeric key's mean over the episodes)."""
    numbers = sorted({k for b in behaviours for k, v in b.items() if isinstance(v, (int, float))})
    outcomes: dict[str, int] = {}
    for b in behaviours:
        if "outcome" in b:
            outcomes[b["outcome"]] = outcomes.get(b["outcome"], 0) + 1
    return {
        "episodes": behaviours,
        "outcomes": outcomes,
        "behaviour": {k: float(np.mean([b[k] for b in behaviours if k in b])) for k in numbers},
    }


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
    behaviours: list[dict[str, Any]] = []
    actions: list[np.ndarray] = []
    meter = AttentionMeter(noisy)

    def collect(local: dict[str, Any], _globals: dict[str, Any]) -> None:
        info, done = local["info"], local["done"]
        actions.append(np.asarray(local["actions"][local["i"]], dtype=np.float64))  # envs still counting only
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
    data.update(behaviour_summary(behaviours))
    if actions:
        # How much the deterministic actions vary over the eval steps, averaged over action
        # dimensions: near 0 for a policy that has collapsed to one action.
        data["action_std"] = float(np.mean(np.std(np.stack(actions), axis=0)))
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
        run = JobRun(job.id, config.timesteps, boundary=model.num_timesteps)
        episodes, diagnostics = EpisodeRecorder(), DiagnosticsRecorder()
        reporter = ProgressReporter(run, on_progress)
        callback = JobCallbacks(run, [
            episodes,
            diagnostics,
            StopOnSignal(run, should_stop),
            LeaseKeeper(store, job, run, lease_seconds=lease_seconds, heartbeat_seconds=heartbeat_seconds),
            reporter,
        ])

        def take_records(up_to: int) -> list[dict[str, Any]]:
            """The ``episodes`` and ``ppo`` rows of everything since the last call that happened
            at or before ``up_to``; later ones are dropped (a stop mid-rollout resumes from the
            rollout's start, which replays them)."""
            rows = (records.episodes_row(episodes.take(up_to), up_to), records.ppo_row(diagnostics.take(up_to), up_to))
            return [r for r in rows if r is not None]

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
            if run.stop is not None:
                return _stop(store, job, model, train_env, run, take_records(run.boundary))
            is_eval = target in eval_steps
            if not is_eval and time.monotonic() - last_checkpoint < (checkpoint_seconds or 0.0):
                continue
            metrics = take_records(target)
            if is_eval:
                # The full matrix only at the end: it is d x d per eval, the summary a few numbers.
                row = evaluate(model, train_env, eval_env, config, noisy, keep_matrix=target == config.timesteps)
                row["timestep"] = target
                run.last_eval_return = row["value"]
                metrics.append(row)
            blob = pack_checkpoint(model, train_env, step=target, job_id=job.id, attempt=job.attempt)
            lease = queue.record_progress(
                store,
                job,
                step=target,
                metrics=metrics,
                checkpoint=blob,
                last_eval_return=run.last_eval_return if is_eval else None,
                final=target == config.timesteps,
                lease_seconds=lease_seconds,
            )
            last_checkpoint = time.monotonic()
            if lease.held and on_checkpoint is not None:
                on_checkpoint(target)
            reporter.report()
            if not lease.held:
                return Outcome.LOST
            if lease.cancel_requested and target < config.timesteps:
                queue.release(store, job, cancelled=True)
                return Outcome.CANCELLED
        return Outcome.DONE
    finally:
        train_env.close()
        eval_env.close()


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
