"""A claimed job's lease, renewed from a thread for the whole of an attempt.

The training loop renews the lease with its heartbeats (:class:`fa_cli.training.callbacks.LeaseKeeper`),
but only inside rollouts; building the envs and model, loading a checkpoint and evaluating send
none of their own. :class:`LeaseThread` renews it through all of them, for the SB3 path's job
(:class:`fa_cli.workers.loop.Worker`) and for every job of a group (:func:`fa_cli.training.group_run.work_group`).
"""

from __future__ import annotations

import threading
from typing import Any

from fa_cli import queue


class LeaseThread:
    """Renew a claimed job's lease every ``heartbeat_seconds`` from a thread, for the attempt's whole
    life: building the env and model, loading a checkpoint and evaluating send no heartbeats of
    their own (the training loop's :class:`fa_cli.training.callbacks.LeaseKeeper` does, with progress).

    A renewal that fails (a database fault) is tried again at the next beat; a lost lease is left to
    the training loop to act on. :meth:`stop` ends it at once.

    :param store: the worker's database
    :param job: the claimed job
    :param lease_seconds: how long each renewal holds the lease
    :param heartbeat_seconds: the time between renewals
    """

    def __init__(self, store: Any, job: Any, *, lease_seconds: float, heartbeat_seconds: float):
        self.store, self.job = store, job
        self.lease_seconds, self.heartbeat_seconds = lease_seconds, heartbeat_seconds
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"fa-lease-{job.id}", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.heartbeat_seconds):
            try:
                if not queue.renew_lease(self.store, self.job, lease_seconds=self.lease_seconds):
                    return  # no longer ours (done, released, failed, or taken over): nothing left to keep
            except Exception:  # a fault: the worker's own path handles it; try again at the next beat
                continue

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=max(5.0, self.heartbeat_seconds))
