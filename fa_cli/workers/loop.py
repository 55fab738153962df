"""One worker's loop: claim a job, run one attempt, record how it ended; and one attempt alone.

A worker process of ``fa work`` (:mod:`fa_cli.workers.pool`) or a Slurm task
(:mod:`fa_cli.workers.slurm`) runs :func:`worker_main`; :func:`run_attempt` is one attempt in
the caller's process (:func:`fa_cli.run_job`). Infrastructure faults are retried
(:class:`fa_cli.workers.faults.FaultGuard`): a job they interrupt goes back to the queue
without counting the attempt.

Importing this module is torch-free (``fa work``'s parent process imports it to spawn the
workers); the training (:mod:`fa_cli.training.run`) is imported in the worker itself.
"""

from __future__ import annotations

import itertools
import math
import os
import signal
import socket
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fa_cli import attempts, host, queue
from fa_cli.config import (
    DEFAULT_FAULT_PATIENCE_SECONDS,
    DEFAULT_HEARTBEAT_SECONDS,
    DEFAULT_LEASE_SECONDS,
)
from fa_cli.db.engine import Store, open_store
from fa_cli.errors import DatabaseReplaced, StoreError, WorkerStop
from fa_cli.holders import parse_holder, why_dead
from fa_cli.leases import LeaseThread
from fa_cli.nets import native
from fa_cli.states import Outcome
from fa_cli.workers import faults

if TYPE_CHECKING:
    from fa_cli.training.callbacks import Progress

IDLE_POLL_SECONDS = 5.0
# SIGUSR2: Slurm's warning before a time limit (`fa launch slurm` asks for it; submitit's convention).
STOP_SIGNALS = (signal.SIGTERM, signal.SIGUSR2)
# A stop signal this soon after the first is that same stop arriving twice, not a second one.
REPEATED_SIGNAL_SECONDS = 1.0
received_signals: list[int] = []  # in a worker process: the stop signals it got, in order (fa_cli.workers.slurm reads it)
Train = Callable[..., str]  # fa_cli.training.run.run_job


@dataclass(frozen=True)
class WorkOptions:
    """Options shared by every worker process of one ``fa work``.

    :param db_url: the database's URL, password included (each worker opens its own store)
    :param max_jobs: claims of all the workers together before they stop (None: no limit)
    :param exit_when_empty: stop when no job is claimable (else wait for new ones)
    :param lease_seconds: lease length; a dead worker's job is claimable again after it
    :param heartbeat_seconds: seconds between lease renewals
    :param checkpoint_seconds: also checkpoint after this long without one (None: at eval points only)
    :param fault_patience: how long to retry an unusable database before stopping
    :param db_identity: the SQLite file's (device, inode) when fa work opened it, to notice it
        deleted or replaced (:func:`fa_cli.workers.faults.file_identity`)
    :param wait_for_leases: with ``exit_when_empty``, wait for jobs whose leases may still expire
    :param wait_for_abandoned: with ``exit_when_empty``, wait instead only while a job is queued or a
        running job sent no heartbeat for this many seconds (its holder looks dead): a Slurm task's
        tail holds no idle allocation, and a killed task's job is still taken over
    :param threads: torch threads of each worker (``--cpus-per-worker``)
    """

    db_url: str
    max_jobs: int | None = None
    exit_when_empty: bool = False
    lease_seconds: float = DEFAULT_LEASE_SECONDS
    heartbeat_seconds: float = DEFAULT_HEARTBEAT_SECONDS
    checkpoint_seconds: float | None = None
    fault_patience: float = DEFAULT_FAULT_PATIENCE_SECONDS
    db_identity: tuple[int, int] | None = None
    wait_for_leases: bool = True
    wait_for_abandoned: float | None = None
    threads: int = 1


def _stamp(owner: str, message: str) -> str:
    return f"{time.strftime('%Y-%m-%d %H:%M:%S')} {owner}: {message}"


def worker_main(index: int, options: WorkOptions, events: Any, claims: Any) -> None:
    """Body of one worker process: train jobs until stopped, out of jobs or out of ``max_jobs``.

    :param index: the worker's number in its pool
    :param events: where its events go (``put(dict)``: a multiprocessing queue, or a Slurm task's printer)
    :param claims: a shared counter of the pool's claims (``multiprocessing.Value``)
    """
    stopping = {"count": 0}
    first_at = {"time": -math.inf}

    def on_term(signum: int, _frame: Any) -> None:
        received_signals.append(signum)
        now = time.monotonic()
        if stopping["count"] == 1 and now - first_at["time"] < REPEATED_SIGNAL_SECONDS:
            return  # the same stop twice: Slurm signals every process of a task, and the task's pool passes it on
        first_at["time"] = now
        stopping["count"] += 1
        if stopping["count"] > 1:
            os._exit(1)  # second signal: at once; the lease expires and the job is resumed elsewhere

    for stop_signal in STOP_SIGNALS:
        signal.signal(stop_signal, on_term)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # The handlers come first: importing torch takes seconds, and a stop in them must checkpoint, not kill.
    events.put({"kind": "ready", "worker": index})  # fa work signals a worker only once it can take the signal
    import torch

    from fa_cli.training.run import run_job  # the worker trains: torch here, never in fa work's parent

    torch.set_num_threads(options.threads)  # N workers on N cores must not fight over threads

    def send(kind: str, **fields: Any) -> None:
        events.put({"kind": kind, "worker": index, **fields})

    try:
        store = open_store(options.db_url)
    except Exception as exc:  # e.g. the database went away between fa work's check and this process
        send("fatal", message=f"cannot open the database: {faults.first_line(exc)}")
        send("exit")
        sys.exit(1)
    worker = Worker(options, store, send, stopping, claims, run_job)
    worker.torch_threads = torch.get_num_threads()  # recorded with each attempt: what --cpus-per-worker gave
    try:
        worker.run()
    except StoreError as exc:  # WorkerStop, DatabaseReplaced: one line, exit 1
        send("fatal", message=str(exc))
        worker.reserve.drop()
        if hasattr(events, "join_thread"):  # a multiprocessing queue: make sure the line reached fa work,
            events.close()  # then exit without closing SQLite on a file that may be gone or immutable
            events.join_thread()  # (closing it there has crashed the process before the line was sent)
            os._exit(1)
        if isinstance(exc, DatabaseReplaced):  # a Slurm task: its lines are flushed; closing SQLite on a lost
            os._exit(1)  # WAL would copy it over the file and delete the WAL other processes use now
        store.dispose()
        send("exit")
        sys.exit(1)
    finally:
        worker.reserve.drop()
    store.dispose()
    send("exit")


def progress_fields(p: Progress) -> dict[str, Any]:
    """A ``progress`` event's fields for :meth:`WorkerEvents.apply`: one job's steps, budget, steps/s
    and last eval return, as :class:`fa_cli.training.callbacks.ProgressReporter` reports them."""
    return {"job": p.job_id, "steps": p.steps, "budget": p.budget, "rate": p.steps_per_second, "last_eval": p.last_eval_return}



class Worker:
    """One worker's loop over the queue (:meth:`run`), with what it keeps between jobs.

    :param options: the pool's options
    :param store: this worker's store
    :param send: ``send(kind, **fields)`` reports an event (``claimed``, ``progress``, ``finished``, ...)
    :param stopping: ``{"count": n}``, the stop signals this worker got
    :param claims: the pool's shared claim counter
    :param train: trains one claimed job (:func:`fa_cli.training.run.run_job`)
    """

    def __init__(self, options: WorkOptions, store: Store, send: Callable[..., None], stopping: dict[str, int],
                 claims: Any, train: Train) -> None:
        self.options, self.store, self.send, self.signals, self.claims, self.train = (
            options, store, send, stopping, claims, train)
        self.owner = host.worker_owner()
        self.guard = faults.FaultGuard(options.fault_patience, lambda m: send("fault", message=m), self.stopping,
                                       hint=lambda: faults.read_only_hint(options.db_url))
        self.reserve = faults.Reserve(options.db_url)  # room to give a job back on a full disk
        self.reserve.clean_stale()
        self._checked_at = -math.inf
        self._said_waiting: set[tuple[int, str]] = set()
        self._said_waiting_for: set[str] = set()
        self.torch_threads: int | None = None

    def stopping(self) -> bool:
        """Whether a stop signal came."""
        return self.signals["count"] > 0

    def check_database(self, force: bool = False) -> None:
        """Stop if the SQLite file is no longer the one fa work opened, or its WAL not the one this
        worker writes through (deleted or replaced)."""
        now = time.monotonic()
        if force or now - self._checked_at >= 1.0:
            self._checked_at = now
            faults.check_identity(self.options.db_url, self.options.db_identity)
            faults.check_wal(self.options.db_url)

    def progress(self, p: Progress) -> None:
        self.check_database()
        self.send("progress", **progress_fields(p))

    def run(self) -> None:
        """Claim, train and record jobs until stopped, out of jobs or out of ``max_jobs``.

        :raises fa_cli.errors.WorkerStop: the database stayed unusable
        :raises fa_cli.errors.DatabaseReplaced: its file was deleted or replaced
        """
        while not self.stopping():
            if not self._count_claim(+1):
                break
            try:
                self.check_database(force=True)
                self.reserve.ensure()  # a full disk waits here, before a claim, not in the middle of a job
                job = queue.claim(self.store, self.owner, lease_seconds=self.options.lease_seconds)
            except Exception as exc:
                self._count_claim(-1)
                self._claim_failed(exc)
                continue
            if job is None:
                self._count_claim(-1)
                if self._nothing_to_claim():
                    continue
                break
            if job.invalid is not None:  # a bad row fails its own job, and the worker goes on with the next
                self.guard.retry(faults.with_reserve(self.reserve, lambda: queue.fail_invalid(self.store, job)),
                                 doing=f"failing job {job.id}")
                self.send("finished", job=job.id, outcome="failed (its row cannot be trained)", error=job.invalid)
            elif job.config.engine == "grouped":  # with the other queued seeds of its condition
                from fa_cli.training.group_run import work_group  # torch: in the worker process only

                work_group(job, self.options, self.store, self.owner, self.guard, self.check_database, self.progress,
                           self.send, self.signals, self.claims, faults=faults, provenance=host, queue=queue,
                           reserve=self.reserve)
            else:
                self._attempt(job)

    def _count_claim(self, step: int) -> bool:
        """Count a claim (+1: False when ``max_jobs`` are claimed already) or take one back (-1)."""
        with self.claims.get_lock():
            if step > 0 and self.options.max_jobs is not None and self.claims.value >= self.options.max_jobs:
                return False
            self.claims.value += step
        return True

    def _claim_failed(self, exc: Exception) -> None:
        reason = faults.infrastructure_fault(exc)
        if reason is None:
            raise exc
        if self.guard.exhausted():
            raise WorkerStop(
                f"database {self.store.url} stayed unusable for {self.guard.elapsed():.0f}s ({self.guard.explain(reason)}); "
                "stopping (no job of this worker is left running): fix the database, then run fa work again"
            ) from None
        self.guard.wait(self.guard.note(reason, doing="claiming a job"))

    def _nothing_to_claim(self) -> bool:
        """Wait a while when no job is claimable; False: stop (``--exit-when-empty`` and nothing to wait for)."""
        if not self.options.exit_when_empty:
            self.send("idle")
            self._pause(IDLE_POLL_SECONDS)
            return True
        if self.options.wait_for_abandoned is not None:
            return self._wait_for_abandoned(self.options.wait_for_abandoned)
        held = self.guard.retry(lambda: queue.held_jobs(self.store), doing="looking for leased jobs")
        held = [h for h in held if not _sibling(h.owner)]
        for h in held:
            if (h.id, h.owner) not in self._said_waiting:
                self._said_waiting.add((h.id, h.owner))
                self.send("waiting", message=_waiting_line(h, wait=self.options.wait_for_leases))
        if not held or not self.options.wait_for_leases:
            return False
        self._pause(max(0.5, min(IDLE_POLL_SECONDS, min(h.expires_in for h in held) + 0.5)))
        return True

    def _wait_for_abandoned(self, stale_seconds: float) -> bool:
        """Wait while a job is queued or a running one looks abandoned; False: nothing left here."""
        reason = self.guard.retry(lambda: queue.waiting_reason(self.store, stale_seconds),
                                  doing="looking for abandoned jobs")
        if reason is None:
            self.send("waiting", message="nothing left to claim: exiting")
            return False
        if reason not in self._said_waiting_for:
            self._said_waiting_for.add(reason)
            self.send("waiting", message=f"nothing to claim yet ({reason}): waiting")
        self._pause(IDLE_POLL_SECONDS)
        return True

    def _pause(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline and not self.stopping():
            time.sleep(0.2)

    def _attempt(self, job: queue.ClaimedJob) -> None:
        """Train one claimed job and record its attempt, whatever happens to it."""
        config = job.config
        label = f"{config.env_id} {config.arch} F{config.frame_stack} {config.noise.label} s{config.seed}"
        self.send("claimed", job=job.id, label=label, attempt=job.attempt, budget=config.timesteps, resume=job.checkpoint_step)
        log = [_stamp(self.owner, f"attempt {job.attempt} of job {job.id} ({label})"
                      + (f", resuming from step {job.checkpoint_step}" if job.checkpoint_step else ""))]

        def notice(message: str) -> None:
            """A line about this attempt (e.g. the checkpoint a resume used instead): the log and the display."""
            log.append(_stamp(self.owner, message))
            self.send("notice", job=job.id, message=message)

        attempt_id: int | None = None
        backoff, error = 0.0, None
        lease = LeaseThread(self.store, job, lease_seconds=self.options.lease_seconds,
                            heartbeat_seconds=self.options.heartbeat_seconds)
        try:
            lease.start()
            attempt_id = attempts.start_attempt(self.store, job, {**host.collect(native.describe()), "engine": "sb3",
                                                               "torch_threads": self.torch_threads})
            outcome = self.train(
                self.store, job, should_stop=self.stopping, lease_seconds=self.options.lease_seconds,
                heartbeat_seconds=self.options.heartbeat_seconds, checkpoint_seconds=self.options.checkpoint_seconds,
                on_progress=self.progress, on_notice=notice, on_checkpoint=lambda _step: self.guard.ok(),
            )
            lease.stop()  # the attempt is over: nothing may renew it now
            self.check_database(force=True)  # "done" only if it went into the database fa work opened
            self.send("finished", job=job.id, outcome=outcome)
        except Exception as exc:  # a failed job must not take the worker down
            lease.stop()
            log.append(traceback.format_exc())
            outcome, backoff, error = self._failed(job, exc)
        log.append(_stamp(self.owner, outcome))
        if attempt_id is not None:
            self.guard.retry(faults.with_reserve(self.reserve, lambda: attempts.end_attempt(
                self.store, attempt_id, outcome=outcome, log="\n".join(log))), doing=f"closing job {job.id}'s attempt record")
        if backoff:
            if self.guard.exhausted():
                raise WorkerStop(
                    f"database {self.store.url} stayed unusable for {self.guard.elapsed():.0f}s ({self.guard.explain(error)}); "
                    f"stopping: job {job.id} is back in the queue (its attempt not counted): fix the database, then run fa work again"
                )
            self.guard.wait(backoff)
        elif outcome == Outcome.DONE:
            self.guard.ok()

    def _failed(self, job: queue.ClaimedJob, exc: Exception) -> tuple[str, float, str]:
        """Record a failed attempt: (outcome, backoff before the next claim, the error's line).

        An infrastructure fault is not the job's: it goes back to the queue, the attempt not counted.
        """
        kind, error = faults.describe(exc)
        if kind == "replaced":
            raise faults.replaced(exc) from None
        if kind != "infra":
            final = faults.for_good(exc)  # then its one line says it all, and no attempt is spent again
            error = str(exc) if final else error
            stored = error if final else f"{error}\n{traceback.format_exc(limit=-3)}"
            status = self.guard.retry(faults.with_reserve(self.reserve, lambda: queue.fail(
                self.store, job, stored, for_good=final)), doing=f"recording job {job.id}'s failure")
            self.send("finished", job=job.id, outcome=f"error ({status})", error=error)
            return Outcome.FAILED, 0.0, error
        backoff = self.guard.note(error, doing=f"running job {job.id}")
        try:
            self.guard.retry(faults.with_reserve(self.reserve, lambda: queue.release(self.store, job)),
                             doing=f"giving job {job.id} back to the queue")
        except WorkerStop as stop:
            raise WorkerStop(
                f"database {self.store.url}: {stop}; job {job.id} stays `running` until its lease expires "
                f"({self.options.lease_seconds:.0f}s after its last heartbeat), then a worker resumes it from its "
                "last checkpoint (that attempt counts): fix the database, then run fa work again"
            ) from None
        self.send("finished", job=job.id, outcome="back in the queue (database fault; attempt not counted)", error=error)
        return Outcome.RELEASED, backoff, error


def run_attempt(store: Store, *, lease_seconds: float, heartbeat_seconds: float, checkpoint_seconds: float | None,
                on_progress: Callable[[Any], None] | None, result: Callable[..., Any]) -> Any:
    """Claim the next job and run one attempt of it in this process, recorded as a worker's is.

    :param result: builds the return value from ``job_id``, ``outcome`` and ``error``
    :returns: ``result(...)``, or None when no job was claimable
    """
    from fa_cli.training.run import run_job  # torch: only when a job trains

    owner = host.worker_owner()
    job = queue.claim(store, owner, lease_seconds=lease_seconds)
    if job is None:
        return None
    attempt_id = attempts.start_attempt(store, job, host.collect(native.describe()))
    log = [_stamp(owner, f"attempt {job.attempt} of job {job.id}")]
    try:
        outcome = run_job(store, job, lease_seconds=lease_seconds, heartbeat_seconds=heartbeat_seconds,
                          checkpoint_seconds=checkpoint_seconds, on_progress=on_progress,
                          on_notice=lambda m: log.append(_stamp(owner, m)))
        faults.check_wal(str(store.engine.url))  # "done" only if it went where other processes read
        error = None
    except Exception as exc:  # recorded as a worker records it: the job fails this attempt
        if faults.replaced(exc) is not None:
            raise  # what it would record would go to the lost file too
        error = faults.first_line(exc)
        log.append(traceback.format_exc())
        final = faults.for_good(exc)
        queue.fail(store, job, error if final else f"{error}\n{traceback.format_exc(limit=-3)}", for_good=final)
        outcome = Outcome.FAILED
    log.append(_stamp(owner, outcome))
    attempts.end_attempt(store, attempt_id, outcome=outcome, log="\n".join(log))
    return result(job_id=job.id, outcome=str(outcome), error=error)


def _sibling(owner: str | None) -> bool:
    """Whether a lease holder is another worker process of this same fa work (same host and parent)."""
    host, _, rest = (owner or "").partition("/")
    pid = "".join(itertools.takewhile(str.isdigit, rest))
    if host != socket.gethostname() or not pid:
        return False
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return int(fields[1]) == os.getppid()
    except (OSError, IndexError, ValueError):
        return False


def _waiting_line(held: Any, *, wait: bool = True) -> str:
    """What ``--exit-when-empty`` waits for: a job under another worker's lease, and when it can be claimed."""
    at = time.strftime("%H:%M:%S", time.localtime(time.time() + max(held.expires_in, 0)))
    holder = parse_holder(held.owner)
    dead = why_dead(holder) if holder else None  # a dead holder on another host without Slurm: fa cannot tell
    who = f"{held.owner} ({dead})" if dead else f"{held.owner}"
    when = (f"claimable in {max(held.expires_in, 0):.0f}s (at {at}) if its lease is not renewed"
            if not dead else f"claimable in {max(held.expires_in, 0):.0f}s (at {at}), when its lease expires")
    if not wait:
        return f"not waiting (--no-wait): job {held.id} is held by {who}; {when}"
    return f"waiting: job {held.id} is held by {who}; {when} (--no-wait exits instead)"
