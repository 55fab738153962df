"""Infrastructure faults: a database that is full, read-only, unreachable or replaced.

Such a fault is not the job's fault, so it never costs the job an attempt. A
worker that meets one gives the job back to the queue (its attempt not
counted), backs off (1, 2, 4 ... 30 s) and tries again; if the database stays
unusable for ``patience`` seconds it stops with one line. It never leaves a
job ``running`` behind it while the database accepts a write; when the
database accepts none (a PostgreSQL server that is down), the one line says so
and the job's lease expiring hands it to the next worker.

A SQLite file that is deleted or replaced under a running worker (``rm
runs.sqlite*``) is noticed by its device and inode: the worker stops with an
error instead of writing on into a file nobody can open any more. So is a
``-wal`` or ``-shm`` file deleted or replaced under it (:func:`check_wal`): its
commits would go on into the deleted WAL, which no other process reads.
"""

from __future__ import annotations

import errno
import os
import socket
import sqlite3
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from fa_cli.db.engine import read_only_reason
from fa_cli.errors import DatabaseReplaced, LegacyCheckpointError, WorkerStop

T = TypeVar("T")

# OS errors that say the disk or the mount, not the job, is at fault.
INFRA_ERRNOS = {errno.ENOSPC, errno.EROFS, errno.EDQUOT, errno.EIO}
# PostgreSQL's SQLSTATEs of the same kind: connection exceptions (08), insufficient resources such as
# a full disk (53), operator intervention such as a shutdown (57), system errors (58), and a server or
# database made read-only (25006, e.g. default_transaction_read_only or a hot standby).
INFRA_SQLSTATE_CLASSES = ("08", "53", "57", "58")
INFRA_SQLSTATES = {"25006"}
BACKOFF_SECONDS = (1.0, 2.0, 4.0, 8.0, 16.0, 30.0)


def _chain(exc: BaseException) -> list[BaseException]:
    seen: list[BaseException] = []
    while exc is not None and exc not in seen:
        seen.append(exc)
        exc = exc.__cause__ or exc.__context__  # type: ignore[assignment]
    return seen


def first_line(exc: BaseException) -> str:
    orig = getattr(exc, "orig", None)
    text = str(orig if orig is not None else exc).strip()
    return (text.splitlines() or [type(exc).__name__])[0]


def infrastructure_fault(exc: BaseException) -> str | None:
    """The fault in one line when ``exc`` comes from the database or the disk, not the job; else None."""
    from sqlalchemy.exc import (
        DBAPIError,
        DisconnectionError,
        InterfaceError,
        OperationalError,
    )

    for e in _chain(exc):
        if isinstance(e, DatabaseReplaced):
            return None  # not one to retry: the worker stops
        state = getattr(getattr(e, "orig", None), "sqlstate", None) or getattr(e, "sqlstate", None)
        if isinstance(state, str) and (state.startswith(INFRA_SQLSTATE_CLASSES) or state in INFRA_SQLSTATES):
            return first_line(e)
        if isinstance(e, (OperationalError, InterfaceError, DisconnectionError)):
            return first_line(e)
        if isinstance(e, DBAPIError) and e.connection_invalidated:
            return first_line(e)
        if isinstance(e, sqlite3.OperationalError):
            return first_line(e)
        if type(e).__name__ in ("OperationalError", "InterfaceError") and type(e).__module__.startswith("psycopg"):
            return first_line(e)
        if isinstance(e, OSError) and e.errno in INFRA_ERRNOS:
            return f"{os.strerror(e.errno)}" + (f" ({e.filename})" if e.filename else "")
    return None


def replaced(exc: BaseException) -> DatabaseReplaced | None:
    for e in _chain(exc):
        if isinstance(e, DatabaseReplaced):
            return e
    return None


# --- the SQLite file's identity --------------------------------------------------------------


def sqlite_path(url: str) -> Path | None:
    """The file of a ``sqlite:///`` URL (None for PostgreSQL or an in-memory database)."""
    if not url.startswith("sqlite:///"):
        return None
    path = url.removeprefix("sqlite:///").split("?", 1)[0]
    if not path or path == ":memory:":
        return None
    return Path(path)


def file_identity(url: str) -> tuple[int, int] | None:
    """(device, inode) of a SQLite database file; None when not SQLite or absent."""
    path = sqlite_path(url)
    if path is None:
        return None
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    return (st.st_dev, st.st_ino)


def check_identity(url: str, identity: tuple[int, int] | None) -> None:
    """:raises DatabaseReplaced: the file at ``url`` is gone or is not the one whose identity we took."""
    if identity is None:
        return
    path = sqlite_path(url)
    now = file_identity(url)
    if now == identity:
        return
    what = "was deleted" if now is None else "was replaced by another file"
    raise DatabaseReplaced(
        f"database {path} {what} while this worker ran; what it trained since went to the old file and is lost: "
        "stopping (restore the database from a backup, or plan again, then run fa work)"
    )


WAL_SUFFIXES = ("-wal", "-shm")
DELETED = " (deleted)"  # how Linux's /proc/PID/fd names a file that was unlinked while open


def lost_wal_files(url: str) -> list[str]:
    """The database's ``-wal`` and ``-shm`` files that this process has open but that are no longer
    at their path (deleted, or replaced by another file): what it commits there no one else reads.

    Read from ``/proc/self/fd`` (Linux); elsewhere nothing is found.
    """
    path = sqlite_path(url)
    fds = Path("/proc/self/fd")
    if path is None or not fds.is_dir():
        return []
    base = os.path.realpath(path)
    names = {base + suffix for suffix in WAL_SUFFIXES}
    lost: set[str] = set()
    for fd in os.listdir(fds):
        try:
            target = os.readlink(fds / fd)
            if target.endswith(DELETED) and target.removesuffix(DELETED) in names:
                lost.add(target.removesuffix(DELETED))
            elif target in names:
                held, there = os.fstat(int(fd)), os.stat(target)
                if (held.st_dev, held.st_ino) != (there.st_dev, there.st_ino):
                    lost.add(target)
        except FileNotFoundError:  # the fd closed, or the file went, since the listing: look again next time
            continue
        except (OSError, ValueError):
            continue
    return sorted(lost)


def check_wal(url: str) -> None:
    """:raises DatabaseReplaced: a ``-wal`` or ``-shm`` file this process writes through was deleted or replaced."""
    lost = lost_wal_files(url)
    if lost:
        raise DatabaseReplaced(
            f"database {sqlite_path(url)}: its {' and '.join(Path(name).name for name in lost)} "
            f"{'was' if len(lost) == 1 else 'were'} deleted or replaced while this worker ran; what it wrote since "
            "went to the deleted file, which no other process reads, and is lost: stopping (the job keeps what the "
            "database file holds, and the next fa work resumes it from there)"
        )


def read_only_hint(url: str) -> str | None:
    """Why a SQLite database cannot be written (a read-only mount, an immutable file), if it cannot."""
    path = sqlite_path(url)
    return read_only_reason(path) if path is not None else None


class Reserve:
    """A small file a worker keeps beside its SQLite database, given up when the disk is full.

    On a full disk SQLite may not find even the few pages that giving a job back takes (a WAL
    frame per page): deleting this file frees them, so the job goes back to the queue instead of
    staying ``running`` until its lease expires. It is made again before the next claim (which
    waits while the disk is still full) and deleted when the worker exits; one a killed worker
    left behind is deleted by the next worker on the same host.
    """

    SIZE = 256 * 1024

    def __init__(self, url: str):
        path = sqlite_path(url)
        self.host = socket.gethostname()
        self.path = None if path is None else path.with_name(f".{path.name}.fa-reserve-{self.host}-{os.getpid()}")

    def ensure(self) -> None:
        """Make the file if it is missing. :raises OSError: ENOSPC/EDQUOT (a full disk: the caller backs off)"""
        if self.path is None or self.path.exists():
            return
        partial = self.path.with_name(self.path.name + ".partial")
        try:
            with open(partial, "wb") as f:
                for _ in range(self.SIZE // 65536):
                    f.write(b"\0" * 65536)
                f.flush()
                os.fsync(f.fileno())
            os.replace(partial, self.path)
        except OSError as exc:
            partial.unlink(missing_ok=True)
            if exc.errno in (errno.ENOSPC, errno.EDQUOT):
                raise
            self.path = None  # cannot keep one here (permissions): go without

    def free(self) -> bool:
        """Delete the file to give its space to the database; True if there was one."""
        if self.path is None or not self.path.exists():
            return False
        self.path.unlink(missing_ok=True)
        return True

    def drop(self) -> None:
        if self.path is not None:
            self.path.unlink(missing_ok=True)

    def clean_stale(self) -> None:
        """Delete the reserves of workers on this host that are gone (killed)."""
        if self.path is None:
            return
        prefix = self.path.name.rsplit("-", 1)[0] + "-"
        for other in self.path.parent.glob(prefix + "*"):
            pid = other.name.removeprefix(prefix).removesuffix(".partial")
            if pid.isdigit() and int(pid) != os.getpid() and not _alive(int(pid)):
                other.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True
    return True


def with_reserve(reserve: Reserve, op: Callable[[], T]) -> Callable[[], T]:
    """``op``, tried once more after freeing the reserve when a full disk refused it."""

    def attempt() -> T:
        try:
            return op()
        except Exception as exc:
            if infrastructure_fault(exc) is None or not reserve.free():
                raise
            return op()

    return attempt


# --- backing off -------------------------------------------------------------------------------


class FaultGuard:
    """Retries database work through infrastructure faults, within ``patience`` seconds.

    :param say: gets one line per fault and retry (the worker's display and the attempt log)
    :param stopping: True once the worker was asked to stop (the waits end early)
    """

    def __init__(self, patience: float, say: Callable[[str], None], stopping: Callable[[], bool],
                 hint: Callable[[], str | None] | None = None):
        self.patience = patience
        self.say = say
        self.stopping = stopping
        self.hint = hint  # e.g. why a SQLite file is read-only, when SQLite only says "disk I/O error"
        self.since: float | None = None  # the first fault since the database last worked
        self.failures = 0

    def ok(self) -> None:
        """The database took a real write (a checkpoint, a finished job): the fault is over."""
        self.since, self.failures = None, 0

    def exhausted(self) -> bool:
        return self.since is not None and time.monotonic() - self.since >= self.patience

    def elapsed(self) -> float:
        return 0.0 if self.since is None else time.monotonic() - self.since

    def explain(self, reason: str) -> str:
        extra = self.hint() if self.hint is not None else None
        return f"{reason}: {extra}" if extra and extra not in reason else reason

    def note(self, reason: str, *, doing: str) -> float:
        """Count one fault (the clock starts at the first); says a line; returns how long to back off."""
        reason = self.explain(reason)
        if self.since is None:
            self.since = time.monotonic()
        self.failures += 1
        delay = BACKOFF_SECONDS[min(self.failures, len(BACKOFF_SECONDS)) - 1]
        delay = max(0.1, min(delay, self.patience - self.elapsed()))
        self.say(f"database fault while {doing} ({reason}); retrying in {delay:.0f}s")
        return delay

    def wait(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline and not self.stopping():
            time.sleep(min(0.2, max(deadline - time.monotonic(), 0)))

    def retry(self, op: Callable[[], T], *, doing: str) -> T:
        """Run ``op`` until it gets past infrastructure faults.

        :raises WorkerStop: still failing after ``patience`` seconds of faults (or once asked to stop)
        """
        while True:
            try:
                return op()
            except Exception as exc:
                reason = infrastructure_fault(exc)
                if reason is None:
                    raise
                if self.exhausted() or self.stopping():
                    raise WorkerStop(
                        f"the database stayed unusable for {self.elapsed():.0f}s ({self.explain(reason)}) while {doing}"
                    ) from None
                self.wait(self.note(reason, doing=doing))


def for_good(exc: BaseException) -> bool:
    """Whether another attempt would fail the same way (a checkpoint no fa reads): fail the job now,
    with its one line, instead of spending its attempts on every run."""
    return any(isinstance(e, LegacyCheckpointError) for e in _chain(exc))


def describe(exc: BaseException) -> Any:
    """(kind, one line) of an exception a job's attempt ended with: infra, replaced or the job's own."""
    gone = replaced(exc)
    if gone is not None:
        return "replaced", str(gone)
    reason = infrastructure_fault(exc)
    if reason is not None:
        return "infra", reason
    return "job", f"{type(exc).__name__}: {exc}"
