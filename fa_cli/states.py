"""The states a job goes through and the ways an attempt at one ends.

Both are stored as their string values (``jobs.status``, ``attempts.outcome``),
so each member *is* that string: a :class:`~enum.StrEnum` compares, hashes,
formats and binds as its value, and rows read back as plain strings compare
equal to the members. This module imports nothing of fa's, so the store, the
queue and the training loop can all use it.
"""

from __future__ import annotations

from enum import StrEnum


class JobStatus(StrEnum):
    """``jobs.status``: queued -> running -> done, or failed (out of attempts), or cancelled.

    A running job goes back to ``queued`` when its worker stops cleanly (signal) or a
    failed attempt leaves attempts to spare; ``fa retry`` queues failed and cancelled ones again.
    """

    QUEUED = "queued"
    RUNNING = "running"
    DONE = "done"
    FAILED = "failed"
    CANCELLED = "cancelled"


class Outcome(StrEnum):
    """How one attempt ended (``attempts.outcome``); :func:`fa_cli.training.run.run_job` returns all but ``FAILED``."""

    DONE = "done"  # trained to its budget; the job is done
    RELEASED = "released"  # stopped by a signal (or a database fault): checkpointed, back in the queue
    CANCELLED = "cancelled"  # the user cancelled it: checkpointed, the job is cancelled
    LOST = "lost"  # the lease went to another worker (this one was too slow or presumed dead)
    FAILED = "failed"  # training raised; the worker recorded the error


JOB_STATES: tuple[JobStatus, ...] = tuple(JobStatus)  # in the order fa status shows them
