"""The callbacks of one job's training, each with one concern, chained as SB3 chains callbacks.

:class:`JobCallbacks` (a ``CallbackList``) runs them inside SB3's rollout loop:
:class:`EpisodeRecorder` keeps the training episodes, :class:`DiagnosticsRecorder`
PPO's ``train/*`` values of each update, :class:`StopOnSignal` stops at the next step
after a signal, :class:`LeaseKeeper` renews the lease and stops on a cancel or a lost
lease, and :class:`ProgressReporter` feeds the live display. They share one
:class:`JobRun`: why training stopped, the step the current rollout began at (where
a stop checkpoints), the live figures.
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
from stable_baselines3.common.callbacks import BaseCallback, CallbackList

from fa_cli import queue
from fa_cli.db.engine import Store
from fa_cli.nets.registry import gradient_module
from fa_cli.states import Outcome

DISPLAY_SECONDS = 2.0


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
    (``grad_clip = "per_module"``, :func:`fa_cli.nets.registry.clip_each_module`) each module has its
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
