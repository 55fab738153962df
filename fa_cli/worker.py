"""Worker processes, signals and the live display of ``fa work``.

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

import itertools
import math
import multiprocessing as mp
import os
import queue as stdlib_queue
import signal
import socket
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rich.console import Console
from rich.live import Live
from rich.table import Table

from fa_cli.config import DEFAULT_HEARTBEAT_SECONDS, DEFAULT_LEASE_SECONDS
from fa_cli.holders import holder_name, parse_holder, why_dead
from fa_cli.states import Outcome
from fa_cli.untrusted import shown

if TYPE_CHECKING:  # the parent process of fa work never imports torch
    from fa_cli.train import Progress

IDLE_POLL_SECONDS = 5.0
# SIGUSR2: Slurm's warning before a time limit (`fa launch slurm` asks for it; submitit's convention).
STOP_SIGNALS = (signal.SIGTERM, signal.SIGUSR2)
received_signals: list[int] = []  # in a worker process: the stop signals it got, in order (fa_cli.launch reads it)
PROGRESS_SECONDS = 2.0  # how often the live display reads the whole queue's progress


@dataclass(frozen=True)
class WorkOptions:
    """Options shared by every worker process of one ``fa work``."""

    db_url: str
    max_jobs: int | None = None
    exit_when_empty: bool = False
    lease_seconds: float = DEFAULT_LEASE_SECONDS
    heartbeat_seconds: float = DEFAULT_HEARTBEAT_SECONDS
    checkpoint_seconds: float | None = None
    # Infrastructure faults (fa_cli.faults): how long to retry an unusable database before stopping,
    # and the SQLite file's (device, inode) when fa work opened it, to notice it deleted or replaced.
    fault_patience: float = 600.0
    db_identity: tuple[int, int] | None = None
    wait_for_leases: bool = True  # --exit-when-empty waits for jobs whose leases may still expire


def worker_owner() -> str:
    """Lease holder name: host, pid and the process's start time, so ``fa status`` says where a
    job runs and a dead holder is recognised (:mod:`fa_cli.holders`); under Slurm also its job
    and array task (``node42/1234:98765 slurm=5001_7``)."""
    from fa_cli.launch import slurm_owner_suffix

    return holder_name(slurm_owner_suffix())


def _worker_main(index: int, options: WorkOptions, events: Any, claims: Any) -> None:
    """Body of one worker process."""
    stopping = {"count": 0}

    def on_term(signum: int, _frame: Any) -> None:
        received_signals.append(signum)
        stopping["count"] += 1
        if stopping["count"] > 1:
            os._exit(1)  # second signal: at once; the lease expires and the job is resumed elsewhere

    # The handlers come first: importing torch takes seconds, and a stop in them must checkpoint, not kill.
    for stop_signal in STOP_SIGNALS:
        signal.signal(stop_signal, on_term)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    events.put({"kind": "ready", "worker": index})  # fa work signals a worker only once it can take the signal
    import torch

    torch.set_num_threads(1)  # N workers on N cores must not fight over threads

    from fa_cli import faults, provenance, queue
    from fa_cli.store import open_store
    from fa_cli.train import run_job

    def send(kind: str, **fields: Any) -> None:
        events.put({"kind": kind, "worker": index, **fields})

    try:
        store = open_store(options.db_url)
    except Exception as exc:  # e.g. the database went away between fa work's check and this process
        send("fatal", message=f"cannot open the database: {faults.first_line(exc)}")
        send("exit")
        sys.exit(1)
    owner = worker_owner()
    guard = faults.FaultGuard(options.fault_patience, lambda m: send("fault", message=m), lambda: stopping["count"] > 0,
                              hint=lambda: faults.read_only_hint(options.db_url))
    reserve = faults.Reserve(options.db_url)  # room to give a job back on a full disk
    reserve.clean_stale()
    checked = {"at": -math.inf}

    def check_database(force: bool = False) -> None:
        """Stop if the SQLite file is no longer the one fa work opened (deleted or replaced)."""
        now = time.monotonic()
        if force or now - checked["at"] >= 1.0:
            checked["at"] = now
            faults.check_identity(options.db_url, options.db_identity)

    def progress(p: Progress) -> None:
        check_database()
        send("progress", **progress_fields(p))

    try:
        _work_loop(index, options, store, owner, guard, check_database, progress, send, stopping, claims,
                   faults=faults, provenance=provenance, queue=queue, run_job=run_job, reserve=reserve)
    except faults.StoreError as exc:  # WorkerStop, DatabaseReplaced: one line, exit 1
        send("fatal", message=str(exc))
        reserve.drop()
        if hasattr(events, "join_thread"):  # a multiprocessing queue: make sure the line reached fa work,
            events.close()  # then exit without closing SQLite on a file that may be gone or immutable
            events.join_thread()  # (closing it there has crashed the process before the line was sent)
            os._exit(1)
        store.dispose()
        send("exit")
        sys.exit(1)
    finally:
        reserve.drop()
    store.dispose()
    send("exit")


def progress_fields(p: Progress) -> dict[str, Any]:
    """A ``progress`` event's fields for :meth:`LiveDisplay.apply`: one job's steps, budget, steps/s
    and last eval return, as :class:`fa_cli.train.ProgressReporter` reports them."""
    return {"job": p.job_id, "steps": p.steps, "budget": p.budget, "rate": p.steps_per_second, "last_eval": p.last_eval_return}


def _work_loop(index: int, options: WorkOptions, store: Any, owner: str, guard: Any, check_database: Any,
               progress: Any, send: Any, stopping: dict[str, int], claims: Any, *, faults: Any, provenance: Any,
               queue: Any, run_job: Any, reserve: Any) -> None:
    """Claim, train and record jobs until stopped, out of jobs or out of ``max_jobs``.

    Infrastructure faults are retried (:class:`fa_cli.faults.FaultGuard`): a job they interrupt goes
    back to the queue without counting the attempt. :raises fa_cli.faults.WorkerStop: the database
    stayed unusable; :raises fa_cli.faults.DatabaseReplaced: its file was deleted or replaced.
    """
    said_waiting: set[tuple[int, str]] = set()
    while not stopping["count"]:
        with claims.get_lock():
            if options.max_jobs is not None and claims.value >= options.max_jobs:
                break
            claims.value += 1
        try:
            check_database(force=True)
            reserve.ensure()  # a full disk waits here, before a claim, not in the middle of a job
            job = queue.claim(store, owner, lease_seconds=options.lease_seconds)
        except Exception as exc:
            with claims.get_lock():
                claims.value -= 1
            reason = faults.infrastructure_fault(exc)
            if reason is None:
                raise
            if guard.exhausted():
                raise faults.WorkerStop(
                    f"database {store.url} stayed unusable for {guard.elapsed():.0f}s ({guard.explain(reason)}); stopping "
                    "(no job of this worker is left running): fix the database, then run fa work again"
                ) from None
            guard.wait(guard.note(reason, doing="claiming a job"))
            continue
        if job is None:
            with claims.get_lock():
                claims.value -= 1
            if options.exit_when_empty:
                held = guard.retry(lambda: queue.held_jobs(store), doing="looking for leased jobs")
                held = [h for h in held if not _sibling(h.owner)]
                for h in held:
                    if (h.id, h.owner) not in said_waiting:
                        said_waiting.add((h.id, h.owner))
                        send("waiting", message=_waiting_line(h, wait=options.wait_for_leases))
                if not held or not options.wait_for_leases:
                    break
                pause = max(0.5, min(IDLE_POLL_SECONDS, min(h.expires_in for h in held) + 0.5))
                deadline = time.monotonic() + pause
                while time.monotonic() < deadline and not stopping["count"]:
                    time.sleep(0.2)
                continue
            send("idle")
            deadline = time.monotonic() + IDLE_POLL_SECONDS
            while time.monotonic() < deadline and not stopping["count"]:
                time.sleep(0.2)
            continue
        if job.invalid is not None:  # a bad row fails its own job, and the worker goes on with the next
            guard.retry(faults.with_reserve(reserve, lambda: queue.fail_invalid(store, job)),
                        doing=f"failing job {job.id}")
            send("finished", job=job.id, outcome="failed (its row cannot be trained)", error=job.invalid)
            continue
        if job.config.engine == "grouped":  # with the other queued seeds of its condition (fa_cli.group_run)
            from fa_cli.group_run import work_group

            work_group(job, options, store, owner, guard, check_database, progress, send, stopping, claims,
                       faults=faults, provenance=provenance, queue=queue, reserve=reserve)
            continue
        config = job.config
        label = f"{config.env_id} {config.arch} F{config.frame_stack} {config.noise.label} s{config.seed}"
        send("claimed", job=job.id, label=label, attempt=job.attempt, budget=config.timesteps, resume=job.checkpoint_step)
        attempt_id: int | None = None
        log = [f"{time.strftime('%Y-%m-%d %H:%M:%S')} {owner}: attempt {job.attempt} of job {job.id} ({label})"
               + (f", resuming from step {job.checkpoint_step}" if job.checkpoint_step else "")]

        def notice(message: str, job_id: int = job.id, lines: list[str] = log) -> None:
            """A line about this attempt (e.g. the checkpoint a resume used instead): the log and the display."""
            lines.append(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {owner}: {message}")
            send("notice", job=job_id, message=message)

        backoff = 0.0
        lease = LeaseThread(store, job, lease_seconds=options.lease_seconds, heartbeat_seconds=options.heartbeat_seconds)
        try:
            lease.start()
            attempt_id = queue.start_attempt(store, job, {**provenance.collect(), "engine": "sb3"})
            outcome = run_job(
                store,
                job,
                should_stop=lambda: stopping["count"] > 0,
                lease_seconds=options.lease_seconds,
                heartbeat_seconds=options.heartbeat_seconds,
                checkpoint_seconds=options.checkpoint_seconds,
                on_progress=progress,
                on_notice=notice,
                on_checkpoint=lambda _step: guard.ok(),
            )
            lease.stop()  # the attempt is over: nothing may renew it now
            check_database(force=True)  # "done" only if it went into the database fa work opened
            send("finished", job=job.id, outcome=outcome)
        except Exception as exc:  # a failed job must not take the worker down
            lease.stop()
            kind, error = faults.describe(exc)
            if kind == "replaced":
                raise faults.replaced(exc) from None
            log.append(traceback.format_exc())
            if kind == "infra":  # not the job's fault: back in the queue, the attempt not counted
                backoff = guard.note(error, doing=f"running job {job.id}")
                try:
                    guard.retry(faults.with_reserve(reserve, lambda: queue.release(store, job)),
                                doing=f"giving job {job.id} back to the queue")
                except faults.WorkerStop as stop:
                    raise faults.WorkerStop(
                        f"database {store.url}: {stop}; job {job.id} stays `running` until its lease expires "
                        f"({options.lease_seconds:.0f}s after its last heartbeat), then a worker resumes it from its "
                        "last checkpoint (that attempt counts): fix the database, then run fa work again"
                    ) from None
                outcome = Outcome.RELEASED
                send("finished", job=job.id, outcome="back in the queue (database fault; attempt not counted)", error=error)
            else:
                detail = traceback.format_exc(limit=-3)
                status = guard.retry(faults.with_reserve(reserve, lambda: queue.fail(store, job, f"{error}\n{detail}")),
                                     doing=f"recording job {job.id}'s failure")
                send("finished", job=job.id, outcome=f"error ({status})", error=error)
                outcome = Outcome.FAILED
        log.append(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {owner}: {outcome}")
        if attempt_id is not None:
            guard.retry(faults.with_reserve(reserve, lambda: queue.end_attempt(store, attempt_id, outcome=outcome,
                                                                               log="\n".join(log))),
                        doing=f"closing job {job.id}'s attempt record")
        if backoff:
            if guard.exhausted():
                raise faults.WorkerStop(
                    f"database {store.url} stayed unusable for {guard.elapsed():.0f}s ({guard.explain(error)}); stopping: job {job.id} "
                    "is back in the queue (its attempt not counted): fix the database, then run fa work again"
                )
            guard.wait(backoff)
        elif outcome == Outcome.DONE:
            guard.ok()


class LeaseThread:
    """Renew a claimed job's lease every ``heartbeat_seconds`` from a thread, for the attempt's whole
    life: building the env and model, loading a checkpoint and evaluating send no heartbeats of
    their own (the training loop's :class:`fa_cli.train.LeaseKeeper` does, with progress).

    A renewal that fails (a database fault) is tried again at the next beat; a lost lease is left to
    the training loop to act on. :meth:`stop` ends it at once.

    :param store: the worker's database
    :param job: the claimed job
    :param lease_seconds: how long each renewal holds the lease
    :param heartbeat_seconds: the time between renewals
    """

    def __init__(self, store: Any, job: Any, *, lease_seconds: float, heartbeat_seconds: float):
        import threading

        self.store, self.job = store, job
        self.lease_seconds, self.heartbeat_seconds = lease_seconds, heartbeat_seconds
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"fa-lease-{job.id}", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        from fa_cli import queue

        while not self._stop.wait(self.heartbeat_seconds):
            try:
                if not queue.renew_lease(self.store, self.job, lease_seconds=self.lease_seconds):
                    return  # no longer ours (done, released, failed, or taken over): nothing left to keep
            except Exception:  # a fault: the worker's own path handles it; try again at the next beat
                continue

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=max(5.0, self.heartbeat_seconds))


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


def run_workers(options: WorkOptions, workers: int, console: Console, *, stop_after: float | None = None) -> int:
    """Start ``workers`` processes, show their progress, and wait for them.

    :param stop_after: seconds after which to stop as the first Ctrl-C does (``fa work --stop-after``)
    :returns: the exit status for ``fa work`` (0 unless a worker process crashed)
    """
    context = mp.get_context("spawn")
    events = context.Queue()
    claims = context.Value("i", 0)
    processes = [
        context.Process(target=_worker_main, args=(i, options, events, claims), name=f"fa-worker-{i}", daemon=False)
        for i in range(workers)
    ]
    signals_seen = {"count": 0}
    display = LiveDisplay(workers, console, db_url=options.db_url)

    def stop(why: str) -> None:
        display.stopping = True  # the workers are leaving: the ETA counts none of them
        display.say(f"[yellow]stopping{why}: checkpointing running jobs (signal again to exit at once)[/]")
        forward_stop()

    signalled: set[int] = set()

    def forward_stop() -> None:
        """SIGTERM to each worker that has its handlers; one still starting gets it once it says it is ready."""
        for index, process in enumerate(processes):
            if (index not in signalled and display.rows[index].get("ready") and process.pid
                    and process.is_alive()):
                signalled.add(index)
                os.kill(process.pid, signal.SIGTERM)

    def on_signal(signum: int, _frame: Any) -> None:
        signals_seen["count"] += 1
        if signals_seen["count"] == 1:
            if not display.stopping:
                stop("")
        else:
            for process in processes:
                if process.is_alive():
                    process.kill()
            os._exit(130)

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, *STOP_SIGNALS)}
    # A terminal's Ctrl-C goes to the whole process group: the workers start with SIGINT ignored
    # (inherited through exec) so one arriving during their start-up does not print a traceback;
    # this process handles it and stops them with SIGTERM.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        for process in processes:
            process.start()
    finally:
        signal.signal(signal.SIGINT, on_signal)
    deadline = None if stop_after is None else time.monotonic() + stop_after
    try:
        with display.live():
            while any(p.is_alive() for p in processes):
                display.drain(events, timeout=0.5)
                if display.stopping:
                    forward_stop()
                if deadline is not None and time.monotonic() >= deadline and not display.stopping:
                    from fa_cli.progress import duration

                    stop(f" (--stop-after {duration(stop_after)} reached)")
            display.drain(events, timeout=0)
    finally:
        for process in processes:
            process.join()
        display.close()  # the last connection closed cleanly: SQLite checkpoints and removes its WAL
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    crashed = [p for p in processes if p.exitcode not in (0, None)]
    if display.fatal:  # a worker stopped on a fault (fa_cli.faults): its one line, on stderr
        for message in dict.fromkeys(display.fatal):
            print(f"error: {message}", file=sys.stderr, flush=True)
        return 1
    if crashed and not signals_seen["count"]:  # died without its fatal line: say how, on stderr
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


class LiveDisplay:
    """Per-worker state rendered as a rich table when stdout is a terminal, as lines otherwise."""

    def __init__(self, workers: int, console: Console, db_url: str | None = None):
        self.console = console
        self.rows: dict[int, dict[str, Any]] = {i: {"state": "starting"} for i in range(workers)}
        self.interactive = console.is_terminal
        self._live: Live | None = None
        self.db_url = db_url  # where the whole queue's progress is read (fa_cli.progress)
        self._store: Any = None
        self._progress: Any = None
        self._progress_at = -math.inf
        self.fatal: list[str] = []  # the lines of workers that stopped on a database fault
        self.stopping = False  # set on the first stop signal: no worker will claim again

    def queue_progress(self, *, refresh: bool = False) -> Any:
        """The whole queue's progress (fa_cli.progress), read at most every PROGRESS_SECONDS;
        running jobs' steps from the workers' events, fresher than their heartbeats."""
        if self.db_url is None:
            return None
        now = time.monotonic()
        if refresh or now - self._progress_at >= PROGRESS_SECONDS:
            self._progress_at = now
            from fa_cli.progress import queue_progress
            from fa_cli.store import open_store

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
        """Close the display's own database connection."""
        if self._store is not None:
            self._store.dispose()
            self._store = None

    def renderable(self) -> Any:
        progress = self.queue_progress()
        if progress is None:
            return self.table()
        from rich.console import Group

        from fa_cli.progress import progress_renderable

        return Group(self.table(), progress_renderable(progress))

    def live(self) -> Any:
        if self.interactive:
            self._live = Live(self.renderable(), console=self.console, refresh_per_second=2)
            return self._live
        from contextlib import nullcontext

        return nullcontext()

    def drain(self, events: Any, timeout: float) -> None:
        try:
            event = events.get(timeout=timeout) if timeout else events.get_nowait()
            while True:
                self.apply(event)
                event = events.get_nowait()
        except stdlib_queue.Empty:
            pass
        if self._live is not None:
            self._live.update(self.renderable())

    def apply(self, event: dict[str, Any]) -> None:
        row = self.rows[event["worker"]]
        kind = event["kind"]
        if kind == "ready":  # its stop handlers are installed
            row["ready"] = True
            return
        if kind == "claimed":
            row.update(state="running", job=event["job"], label=event["label"], steps=event["resume"] or 0,
                       budget=event["budget"], rate=None, last_eval=None, started=time.monotonic())
            resumed = f", resuming from step {event['resume']}" if event["resume"] else ""
            self.say(f"worker {event['worker']}: job {event['job']} ({shown(event['label'])}) attempt {event['attempt']}{resumed}")
        elif kind == "progress":
            row.update(steps=event["steps"], rate=event["rate"], last_eval=event["last_eval"])
        elif kind == "finished":
            row.update(state="between jobs")
            extra = f": {shown(event['error'])}" if event.get("error") else ""
            self.say(f"worker {event['worker']}: job {event['job']} {event['outcome']}{extra}")
            progress = self.queue_progress(refresh=True) if self._live is None else None
            if progress is not None:  # a log, not a terminal: the queue's progress after each job
                from fa_cli.progress import progress_line

                self.say(progress_line(progress))
        elif kind == "notice":  # e.g. the resume skipped an unreadable checkpoint: which one it used
            self.say(f"worker {event['worker']}: job {event['job']}: {shown(event['message'])}")
        elif kind in ("fault", "waiting"):  # a database fault being retried; a lease --exit-when-empty waits for
            self.say(f"worker {event['worker']}: {shown(event['message'])}")
        elif kind == "fatal":
            self.fatal.append(event["message"])
        elif kind == "idle":
            row.update(state="waiting for jobs")
        elif kind == "exit":
            row.update(state="exited")

    def say(self, line: str) -> None:
        """One event, one line, stamped with the local time (so a long run's log says when)."""
        line = f"{time.strftime('%Y-%m-%d %H:%M:%S')} {line}"
        if self._live is not None:
            self._live.console.print(line, highlight=False)
        else:
            # soft_wrap: never wrapped, whatever the width (rich assumes 80 columns for a log file).
            self.console.print(line, highlight=False, soft_wrap=True)
            sys.stdout.flush()

    def table(self) -> Table:
        table = Table(title="fa work", expand=False)
        for column in ("worker", "job", "run", "steps", "steps/s", "ETA", "last eval"):
            table.add_column(column, justify="right" if column not in ("run",) else "left")
        for index, row in self.rows.items():
            if row.get("state") != "running":
                table.add_row(str(index), "-", row.get("state", ""), "", "", "", "")
                continue
            rate = row.get("rate")
            remaining = row["budget"] - row["steps"]
            eta = _duration(remaining / rate) if rate else "?"
            last = row.get("last_eval")
            table.add_row(
                str(index),
                str(row["job"]),
                shown(row["label"]),
                f"{row['steps']:,}/{row['budget']:,}",
                f"{rate:,.0f}" if rate else "?",
                eta,
                f"{last:.1f}" if last is not None else "-",
            )
        return table


def _duration(seconds: float) -> str:
    seconds = int(seconds)
    hours, rest = divmod(seconds, 3600)
    minutes, secs = divmod(rest, 60)
    return f"{hours}h{minutes:02d}m" if hours else f"{minutes}m{secs:02d}s"
