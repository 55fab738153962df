"""Worker processes and signals of ``fa work``; their events as plain lines (:class:`WorkerEvents`).

``fa work --workers N`` starts N processes (spawned, so each has its own clean
torch with one thread). Each loops: claim a job, train it, record the outcome.
The parent only coordinates: it shows progress and forwards signals.

Signals: Ctrl-C reaches the whole process group, so the children ignore
SIGINT and the parent turns the first SIGINT or SIGTERM into one SIGTERM per
child; a child's running job then checkpoints at its last whole rollout and
goes back to ``queued``, and everything exits 0. A second signal kills the
children at once; their leases expire and another worker resumes the jobs from
their last checkpoints.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import queue as stdlib_queue
import signal
import sys
import threading
import time
from contextlib import nullcontext
from typing import Any

from fa_cli.db.engine import open_store
from fa_cli.watch.progress import duration, progress_line, queue_progress
from fa_cli.workers.loop import (  # torch-free: the workers import torch
    STOP_SIGNALS,
    WorkOptions,
    worker_main,
)

PROGRESS_SECONDS = 2.0  # how often the live display reads the whole queue's progress


def run_workers(options: WorkOptions, workers: int, *, display: WorkerEvents | None = None,
                stop_after: float | None = None, handle_signals: bool = True, received: list[int] | None = None) -> int:
    """Start ``workers`` processes, report their events, and wait for them.

    :param options: what every worker process gets
    :param workers: worker processes (one core each)
    :param display: where the events go (default: :class:`WorkerEvents`, one line each on stdout); one
        without a ``db_url`` reads the queue's progress from the workers' database
    :param stop_after: seconds after which to stop as the first Ctrl-C does (``fa work --stop-after``)
    :param handle_signals: turn SIGINT, SIGTERM and SIGUSR2 into a clean stop (a second one kills
        the workers); without, a KeyboardInterrupt (a notebook's interrupt) stops them as cleanly
    :param received: where to append each stop signal the pool gets (a Slurm task requeues after SIGUSR2)
    :returns: the exit status for ``fa work`` (0 unless a worker process crashed or stopped on a fault)
    """
    # The claims counter is held here until the workers are joined: Process.start() drops its
    # arguments, and a worker still unpickling them would find the counter's semaphore gone.
    processes, events, claims = _worker_processes(options, workers)
    signals_seen = {"count": 0}
    display = display if display is not None else WorkerEvents(workers)
    if display.db_url is None:  # where the queue's progress is read: the workers' database
        display.db_url = options.db_url

    stopper = _Stopper(processes, display)
    stop, terminate_ready = stopper.stop, stopper.terminate_ready

    def on_signal(signum: int, _frame: Any) -> None:
        if received is not None:
            received.append(signum)
        signals_seen["count"] += 1
        if signals_seen["count"] == 1:
            if not display.stopping:
                stop("")
        else:
            for process in processes:
                if process.is_alive():
                    process.kill()
            os._exit(130)

    stop_signals = (signal.SIGINT, *STOP_SIGNALS) if handle_signals else ()
    previous = {s: signal.signal(s, on_signal) for s in stop_signals}
    _start_ignoring_interrupts(processes)
    try:
        with display.live():
            _wait(processes, events, display, stop, terminate_ready, stop_after, handle_signals)
    finally:
        for process in processes:
            process.join()
        del claims  # every worker is gone: the counter may go
        display.close()  # its read-only connection closed first, so a writing one can close last
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return _exit_status(processes, display, signalled=signals_seen["count"] > 0)


class _Stopper:
    """Stops the pool's workers: SIGTERM to each, once, as soon as it can take it."""

    def __init__(self, processes: list[Any], display: WorkerEvents):
        self.processes, self.display = processes, display
        self.terminated: set[int] = set()

    def terminate_ready(self) -> None:
        """SIGTERM, once, each worker whose handlers are in place (its "ready" event came); one still
        starting gets it as soon as it says so, since before that a SIGTERM would kill it outright."""
        for i, process in enumerate(self.processes):
            if i in self.display.ready and i not in self.terminated and process.pid and process.is_alive():
                os.kill(process.pid, signal.SIGTERM)
                self.terminated.add(i)

    def stop(self, why: str) -> None:
        self.display.stopping = True  # the workers are leaving: the ETA counts none of them
        self.display.warn(f"stopping{why}: checkpointing running jobs (signal again to exit at once)")
        self.terminate_ready()


def _worker_processes(options: WorkOptions, workers: int) -> tuple[list[Any], Any, Any]:
    """The (unstarted) worker processes, spawned so each has its own clean interpreter, their
    events' queue and the pool's shared count of claims (against --max-jobs)."""
    context = mp.get_context("spawn")
    events = context.Queue()
    claims = context.Value("i", 0)
    processes = [
        context.Process(target=worker_main, args=(i, options, events, claims), name=f"fa-worker-{i}", daemon=False)
        for i in range(workers)
    ]
    return processes, events, claims


def _start_ignoring_interrupts(processes: list[Any]) -> None:
    """Start the workers with SIGINT ignored, which they inherit through exec: a terminal's Ctrl-C
    reaches the whole process group, and one during their imports would print a traceback. This
    process handles it and stops them with SIGTERM once they are ready for it."""
    if threading.current_thread() is not threading.main_thread():  # only the main thread may set handlers
        for process in processes:
            process.start()
        return
    interrupt = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        for process in processes:
            process.start()
    finally:
        signal.signal(signal.SIGINT, interrupt)


def _wait(processes: list[Any], events: Any, display: WorkerEvents, stop: Any, terminate_ready: Any,
          stop_after: float | None, handle_signals: bool) -> None:
    """Pass the workers' events to ``display`` until every worker has exited; once stopping, signal
    each worker as it becomes ready for it."""
    deadline = None if stop_after is None else time.monotonic() + stop_after
    while any(p.is_alive() for p in processes):
        try:
            display.drain(events, timeout=0.5)
        except KeyboardInterrupt:
            if handle_signals or display.stopping:
                raise
            stop("")
        if deadline is not None and time.monotonic() >= deadline and not display.stopping:
            stop(f" (--stop-after {duration(stop_after)} reached)")
        if display.stopping:
            terminate_ready()
    display.drain(events, timeout=0)


def _exit_status(processes: list[Any], display: WorkerEvents, *, signalled: bool) -> int:
    """0, or 1 with one line on stderr for each worker that stopped on a fault or crashed."""
    crashed = [p for p in processes if p.exitcode not in (0, None)]
    if display.fatal:  # a worker stopped on a fault (fa_cli.workers.faults): its one line, on stderr
        for message in dict.fromkeys(display.fatal):
            print(f"error: {message}", file=sys.stderr, flush=True)
        return 1
    if crashed and not signalled:  # died without its fatal line: say how, on stderr
        for index, process in enumerate(processes):
            if process in crashed:
                code = process.exitcode or 0
                how = f"exited with status {code}"
                if code < 0:
                    how = f"was killed by {signal.Signals(-code).name if -code in signal.valid_signals() else -code}"
                print(f"error: worker {index} {how} before saying why; a job it held is claimable again when its "
                      "lease expires (fa status shows it)", file=sys.stderr, flush=True)
        return 1
    return 0


class WorkerEvents:
    """What the worker processes of one :func:`run_workers` report: per-worker state, and one
    timestamped line per event on stdout (the queue's progress after each job). No rich: the
    CLI's live table (:class:`fa_cli.cli.display.LiveDisplay`) builds on this.

    :param workers: worker processes
    :param db_url: where the whole queue's progress is read (None: not read)
    """

    def __init__(self, workers: int, db_url: str | None = None):
        self.rows: dict[int, dict[str, Any]] = {i: {"state": "starting"} for i in range(workers)}
        self._live: Any = None  # a live view that shows the progress instead of lines (none here)
        self.db_url = db_url  # where the whole queue's progress is read (fa_cli.watch.progress)
        self._store: Any = None
        self._progress: Any = None
        self._progress_at = -math.inf
        self.fatal: list[str] = []  # the lines of workers that stopped on a database fault
        self.stopping = False  # set on the first stop signal: no worker will claim again
        self.ready: set[int] = set()  # workers whose stop handlers are installed

    def queue_progress(self, *, refresh: bool = False) -> Any:
        """The whole queue's progress (fa_cli.watch.progress), read at most every PROGRESS_SECONDS;
        running jobs' steps from the workers' events, fresher than their heartbeats."""
        if self.db_url is None:
            return None
        now = time.monotonic()
        if refresh or now - self._progress_at >= PROGRESS_SECONDS:
            self._progress_at = now
            try:
                if self._store is None:
                    self._store = open_store(self.db_url, create=False)
                alive = 0 if self.stopping else sum(1 for r in self.rows.values() if r.get("state") != "exited")
                live = {r["job"]: r["steps"] for r in self.rows.values() if r.get("state") == "running"}
                self._progress = queue_progress(self._store, workers=alive, live_steps=live)
            except Exception:  # the display must never stop the work; keep the last one
                pass
        return self._progress

    def close(self) -> None:
        """Close the connection the progress is read through (the pool calls it once the workers are done)."""
        if self._store is not None:
            self._store.dispose()
            self._store = None

    def live(self) -> Any:
        """A context manager the pool holds while the workers run (a live view's; none here)."""
        return nullcontext()

    def refresh(self) -> None:
        """Called after each batch of events (a live view redraws)."""

    def warn(self, line: str) -> None:
        """A line about the pool itself (stopping)."""
        self.say(line)

    def drain(self, events: Any, timeout: float) -> None:
        try:
            event = events.get(timeout=timeout) if timeout else events.get_nowait()
            while True:
                self.apply(event)
                event = events.get_nowait()
        except stdlib_queue.Empty:
            pass
        self.refresh()

    def apply(self, event: dict[str, Any]) -> None:
        row = self.rows[event["worker"]]
        kind = event["kind"]
        if kind == "claimed":
            row.update(state="running", job=event["job"], label=event["label"], steps=event["resume"] or 0,
                       budget=event["budget"], rate=None, last_eval=None, started=time.monotonic())
            resumed = f", resuming from step {event['resume']}" if event["resume"] else ""
            self.say(f"worker {event['worker']}: job {event['job']} ({event['label']}) attempt {event['attempt']}{resumed}")
        elif kind == "progress":
            row.update(steps=event["steps"], rate=event["rate"], last_eval=event["last_eval"])
        elif kind == "finished":
            row.update(state="between jobs")
            extra = f": {event['error']}" if event.get("error") else ""
            self.say(f"worker {event['worker']}: job {event['job']} {event['outcome']}{extra}")
            progress = self.queue_progress(refresh=True) if self._live is None else None
            if progress is not None:  # a log, not a terminal: the queue's progress after each job
                self.say(progress_line(progress))
        elif kind == "notice":  # e.g. the resume skipped an unreadable checkpoint: which one it used
            self.say(f"worker {event['worker']}: job {event['job']}: {event['message']}")
        elif kind in ("fault", "waiting"):  # a database fault being retried; a lease --exit-when-empty waits for
            self.say(f"worker {event['worker']}: {event['message']}")
        elif kind == "fatal":
            self.fatal.append(event["message"])
        elif kind == "idle":
            row.update(state="waiting for jobs")
        elif kind == "exit":
            row.update(state="exited")
        elif kind == "ready":
            self.ready.add(event["worker"])

    def say(self, line: str) -> None:
        """One event, one line, stamped with the local time (so a long run's log says when)."""
        print(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {line}", flush=True)
