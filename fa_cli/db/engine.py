"""Opening the database: the URL, the engine's set-up, and the schema's revision check.

One database holds everything a run produces (jobs, metrics, checkpoints), so a
worker on any machine that reaches it can resume any job. Times that matter for
leases come from the database's clock (:func:`db_epoch`), never a worker's.

The tables are :mod:`fa_cli.db.models`'. The schema is versioned with Alembic (scripts in
``fa_cli/db/migrations``): a
writing command upgrades an older database in place after a backup copy, a
reading command names the command that upgrades it, and a database newer than
this fa is refused. The database is never changed by a reading command.

SQLite (the default, ``runs.sqlite``) runs in WAL mode with a busy timeout;
write transactions begin with ``BEGIN IMMEDIATE`` so that two writers queue on
the busy handler instead of failing with "database is locked" when a read
lock would have to be upgraded. PostgreSQL works through psycopg 3.
"""

from __future__ import annotations

import functools
import os
import sqlite3
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from sqlalchemy import (
    Connection,
    Engine,
    String,
    create_engine,
    event,
    inspect,
    make_url,
)
from sqlalchemy.exc import (
    ArgumentError,
    NoSuchModuleError,
    OperationalError,
    SQLAlchemyError,
)

from fa_cli.db.migrations import create_schema, upgrade_schema
from fa_cli.db.models import KNOWN_REVISIONS, SCHEMA_REVISION, Job
from fa_cli.errors import DatabaseUnavailable, NoDatabase, StoreError
from fa_cli.states import JOB_STATES
from fa_cli.untrusted import cut, mask_password, plain

DEFAULT_DB = "runs.sqlite"


# --- engine -----------------------------------------------------------------------------


def resolve_url(db: str | None) -> str:
    """``--db`` wins, then ``$FA_DB``, then ``runs.sqlite`` here. A bare path means SQLite.

    :raises StoreError: ``--db ''`` (an empty value is a mistake, not the default)
    """
    if db is not None and not db.strip():
        raise StoreError("--db is empty: give a SQLite path or a database URL, or leave --db out for $FA_DB or runs.sqlite")
    value = db or os.environ.get("FA_DB") or DEFAULT_DB
    if "://" in value:
        return value
    return f"sqlite:///{Path(value).expanduser()}"


def _sqlite_pragmas(dbapi_connection: Any, _record: Any, *, writable: bool = True) -> None:
    # Let SQLAlchemy's "begin" event emit BEGIN itself (pysqlite's implicit one is DEFERRED).
    dbapi_connection.isolation_level = None
    cursor = dbapi_connection.cursor()
    if writable:  # switching the journal mode writes the file: only commands that write may
        cursor.execute("PRAGMA journal_mode=WAL")
    cursor.execute("PRAGMA busy_timeout=60000")
    cursor.execute("PRAGMA synchronous=NORMAL")
    cursor.execute("PRAGMA foreign_keys=ON")
    cursor.close()


def _sqlite_begin(conn: Connection) -> None:
    options = conn.get_execution_options()
    if options.get("isolation_level") == "AUTOCOMMIT":
        return  # VACUUM and VACUUM INTO must run outside a transaction
    mode = "IMMEDIATE" if options.get("fa_write") else "DEFERRED"
    conn.exec_driver_sql(f"BEGIN {mode}")


class Store:
    """An open database. Create with :func:`open_store`.

    :param engine: the SQLAlchemy engine
    """

    def __init__(self, engine: Engine):
        self.engine = engine
        self.is_sqlite = engine.dialect.name == "sqlite"

    @property
    def url(self) -> str:
        """The URL to show: its password masked, a ``?password=`` in the query too."""
        return mask_password(self.engine.url.render_as_string(hide_password=True))

    @contextmanager
    def write(self) -> Iterator[Connection]:
        """A write transaction (``BEGIN IMMEDIATE`` on SQLite), committed on success."""
        with self.engine.connect() as conn:
            conn = conn.execution_options(fa_write=True)
            with conn.begin():
                yield conn

    @contextmanager
    def read(self) -> Iterator[Connection]:
        """A read transaction; never takes SQLite's write lock."""
        with self.engine.connect() as conn:
            with conn.begin():
                yield conn

    @contextmanager
    def outside_transaction(self) -> Iterator[Connection]:
        """A connection in autocommit mode, for statements that refuse a transaction (VACUUM)."""
        with self.engine.connect() as conn:
            yield conn.execution_options(isolation_level="AUTOCOMMIT")

    def dispose(self) -> None:
        self.engine.dispose()


# Integer columns a reading command formats and adds up; SQLite stores any text in them.
_COUNTED = ("timesteps", "steps_done", "attempts", "max_attempts", "seed")


def sound_job(store: Store) -> Any:
    """A WHERE clause for the job rows a reading command can show: a known status and, on SQLite
    (which stores any value in any column), whole numbers where numbers belong."""
    from sqlalchemy import and_, func, or_

    clauses = [Job.status.in_(JOB_STATES)]
    if store.is_sqlite:
        clauses += [func.typeof(getattr(Job, name)) == "integer" for name in _COUNTED]
        clauses.append(or_(Job.checkpoint_step.is_(None), func.typeof(Job.checkpoint_step) == "integer"))
    return and_(*clauses)


def unsound_jobs(store: Store) -> list[str]:
    """The rows :func:`sound_job` leaves out, each as ``job N: field 'value' is not ...``, for a reading
    command to name (``skipped job 7: steps_done 'abc' is not an integer``)."""
    from sqlalchemy import not_, select, type_coerce

    names = ("status", *_COUNTED, "checkpoint_step")
    with store.read() as conn:
        rows = conn.execute(
            select(Job.id, *(type_coerce(getattr(Job, n), String).label(n) for n in names)).where(not_(sound_job(store)))
            .order_by(Job.id)
        ).all()
    found = []
    for row in rows:
        for name in names:
            value = getattr(row, name)
            bad = value not in JOB_STATES if name == "status" else not (
                value is None and name == "checkpoint_step" or isinstance(value, int) and not isinstance(value, bool))
            if bad:
                shown = "NULL" if value is None else repr(cut(plain(value, one_line=True), 40))
                what = f"one of {', '.join(JOB_STATES)}" if name == "status" else "an integer"
                found.append(f"job {row.id}: {name} {shown} is not {what}")
                break
    return found


def read_only_reason(path: Path) -> str | None:
    """Why a SQLite file (or, when it does not exist, its folder) cannot be written; None if it can.

    It never opens the file: closing any descriptor of a file drops every POSIX lock this process
    holds on it, SQLite's included (another connection could then delete a WAL still in use).
    The immutable flag (``chattr +i``, which stops even root) is read by ``lsattr``, in its own process.
    """
    folder = path.parent
    try:
        if os.statvfs(path if path.exists() else folder).f_flag & os.ST_RDONLY:
            return "it is on a read-only mount"
    except OSError:
        pass
    if not path.exists():
        return None if os.access(folder, os.W_OK) else f"folder {folder} is not writable"
    import shutil
    import subprocess

    if shutil.which("lsattr"):
        try:
            listed = subprocess.run(["lsattr", "-d", "--", str(path)], capture_output=True, text=True, timeout=10)
            flags = listed.stdout.split(maxsplit=1)[0] if listed.stdout.strip() else ""
            if "i" in flags:
                return "the file is immutable (chattr +i)"
        except (OSError, subprocess.SubprocessError):
            pass
    if not os.access(path, os.W_OK):
        return "this user may not write it"
    return None


def _sqlite_reader(path: Path) -> Any:
    """Connections that only read (``mode=ro``): they can neither create nor alter the file.

    A WAL database needs its ``-shm`` file to be read; on a read-only mount where that file cannot
    be created the database is opened ``immutable=1`` instead (nothing can change it there), unless a
    WAL file holds data that only the ``-shm`` index could find.
    """
    uri = path.absolute().as_uri()

    def connect() -> sqlite3.Connection:
        try:
            conn = sqlite3.connect(f"{uri}?mode=ro", uri=True, timeout=60, check_same_thread=False)
            conn.execute("SELECT count(*) FROM sqlite_master").fetchone()  # opening is lazy: read now
            return conn
        except sqlite3.OperationalError:
            if read_only_reason(path) != "it is on a read-only mount":
                raise
        wal = Path(f"{path}-wal")
        if wal.exists() and wal.stat().st_size > 0:
            raise StoreError(
                f"database {path} is on a read-only mount with a WAL file ({wal.name}) but no -shm index: "
                "copy the folder somewhere writable and read it there, or run `fa backup` where it was written"
            )
        return sqlite3.connect(f"{uri}?mode=ro&immutable=1", uri=True, timeout=60, check_same_thread=False)

    return connect


def _check_writable(store: Store) -> None:
    """A writing command on a SQLite file: fail now, in one line, if the file takes no write.

    ``PRAGMA user_version`` rewritten to its own value inside a transaction that is rolled back
    needs the write lock and a writable file, and changes nothing.
    """
    raw = store.engine.raw_connection()
    try:
        cursor = raw.cursor()
        version = int(cursor.execute("PRAGMA user_version").fetchone()[0])
        cursor.execute("BEGIN IMMEDIATE")
        try:
            cursor.execute(f"PRAGMA user_version = {version}")
        finally:
            cursor.execute("ROLLBACK")
    except sqlite3.OperationalError as exc:
        if "readonly" not in str(exc) and "read-only" not in str(exc):
            raise
        reason = read_only_reason(Path(store.engine.url.database or "")) or str(exc)
        raise read_only_error(store.url, reason) from None
    finally:
        raw.close()


def read_only_error(url: str, reason: str) -> DatabaseUnavailable:
    database = make_url(url).database
    if database and not Path(database).exists():
        return DatabaseUnavailable(f"cannot create database {url}: {reason}; pass --db a path in a writable folder")
    return DatabaseUnavailable(
        f"database {url} is read-only ({reason}) and this command writes to it (nothing was changed); "
        "reading commands (status, report, tensorboard, render-policy) work on it as it is; "
        "to write, make it writable or `fa backup` it to a writable place and use the copy"
    )


def _make_engine(url: str, *, writable: bool = True) -> Engine:
    shown = mask_password(url)
    try:
        if url.startswith("sqlite"):
            database = make_url(url).database
            args: dict[str, Any] = {}
            if not writable and database and database != ":memory:" and not database.startswith("file:"):
                args["creator"] = _sqlite_reader(Path(database))
            engine = create_engine(url, connect_args={"timeout": 60}, **args)
            event.listen(engine, "connect", functools.partial(_sqlite_pragmas, writable=writable))
            event.listen(engine, "begin", _sqlite_begin)
            return engine
        return create_engine(url, pool_pre_ping=True)
    except NoSuchModuleError as exc:
        raise StoreError(f"database URL {shown!r} names a dialect or driver that is not available "
                         f"({mask_password(str(exc))})") from None
    except ModuleNotFoundError as exc:
        hint = "pip install 'fa-cli[postgres]'  (psycopg 3)" if "psycopg" in str(exc) else f"pip install {exc.name}"
        raise StoreError(f"the driver for {shown!r} is not installed: {hint}") from None
    except (ArgumentError, ValueError) as exc:  # ValueError: e.g. a port that is not a number
        raise StoreError(f"cannot parse database URL {shown!r}: {mask_password(str(exc))}") from None


def _check_sqlite_file(url: str, *, create: bool) -> None:
    """Look at a SQLite database file before any connection can change it (a connection that
    writes first switches the file to WAL mode, which rewrites its header).

    :raises StoreError: not a regular file, a path the system refuses, not SQLite, another
        application's SQLite file, or (``create`` False) an empty file
    """
    import errno
    import stat


    try:
        parsed = make_url(url)
    except ArgumentError:
        return  # the engine's own message names what is wrong
    if parsed.query:
        raise StoreError(f"database URL {url!r} has options ({'&'.join(parsed.query)}): fa sets SQLite's "
                         "options itself (reading commands never write); give the bare path")
    database = parsed.database
    if not database or database == ":memory:" or database.startswith("file:"):
        return
    path = Path(database)
    try:
        info = path.stat()
    except FileNotFoundError:
        if path.is_symlink():
            raise StoreError(f"database {database} is a symlink to nothing: pass --db the real file") from None
        return
    except OSError as exc:
        why = {errno.ELOOP: "a loop of symlinks", errno.ENAMETOOLONG: "a path too long for this system",
               errno.ENOTDIR: "a path through something that is not a folder"}.get(exc.errno, exc.strerror or str(exc))
        raise StoreError(f"database {database} cannot be opened: {why}; pass --db a SQLite file") from None
    if not stat.S_ISREG(info.st_mode):
        kind = ("a folder" if stat.S_ISDIR(info.st_mode) else "a FIFO" if stat.S_ISFIFO(info.st_mode)
                else "a device" if stat.S_ISCHR(info.st_mode) or stat.S_ISBLK(info.st_mode) else "not a regular file")
        raise StoreError(f"database {database} is {kind}, not a SQLite file: pass --db a file (nothing was changed)")
    if info.st_size == 0:
        if not create:
            raise NoDatabase(f"database {url} is empty: run `fa plan SPEC` first")
        return
    # Read through SQLite, never with open(): this process may hold connections on the file already
    # (a library caller's store), and closing any descriptor of a file drops every POSIX lock the
    # process holds on it; another process's close would then delete the WAL those connections use.
    try:
        conn = sqlite3.connect(f"{path.absolute().as_uri()}?mode=ro", uri=True, timeout=60)
        try:
            tables = {name for (name,) in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        finally:
            conn.close()
    except sqlite3.DatabaseError as exc:
        if getattr(exc, "sqlite_errorcode", None) == sqlite3.SQLITE_NOTADB or "file is not a database" in str(exc):
            raise StoreError(f"cannot use database {database}: file is not a database (its first bytes are not SQLite's); "
                             "pass another --db (nothing was changed)") from None
        return  # the engine says what is wrong, with the same care for read-only mounts
    if tables and not tables & {"alembic_version", "schema_version"}:
        raise StoreError(
            f"database sqlite:///{database} holds tables {sorted(tables)[:5]} but no fa schema revision: "
            "it is not an fa database; pass another --db (nothing was changed)"
        )


def open_store(db: str | None = None, *, create: bool = True, upgrade: bool | None = None) -> Store:
    """Open (and on first use create) the database; check its schema revision.

    :param db: a URL or a SQLite path; ``None`` uses ``$FA_DB`` or ``runs.sqlite``
    :param create: create the tables in an empty database; if False, an empty
        or missing database is an error
    :param upgrade: upgrade an older schema in place (writing commands); default: ``create``.
        Without it an older schema is an error that names ``fa upgrade``.
    :raises StoreError: unreachable, unknown schema revision, or no database where one is required
    """
    url = resolve_url(db)
    if url.startswith("sqlite"):
        _check_sqlite_file(url, create=create)
    if url.startswith("sqlite:///") and not create:
        path = Path(url.removeprefix("sqlite:///"))
        if not path.exists():
            raise NoDatabase(f"no database at {path}: run `fa plan SPEC` first, or pass --db / set FA_DB")
    if url.startswith("sqlite:///"):
        parent = Path(url.removeprefix("sqlite:///")).parent
        if not parent.exists():
            raise StoreError(f"cannot create database {url!r}: folder {parent} does not exist")
    upgrade = create if upgrade is None else upgrade
    writable = create or upgrade
    engine = _make_engine(url, writable=writable)
    store = Store(engine)
    try:
        _check_schema(store, create=create, upgrade=upgrade)
        if writable and store.is_sqlite and engine.url.database not in (None, "", ":memory:"):
            _check_writable(store)
    except OperationalError as exc:
        engine.dispose()
        reason = str(exc.orig).strip().splitlines()[0] if exc.orig else str(exc)
        if writable and store.is_sqlite and engine.url.database:
            why = read_only_reason(Path(engine.url.database))
            if why is not None:
                raise read_only_error(store.url, why) from None
        raise DatabaseUnavailable(f"cannot open database {store.url}: {reason}") from None
    except SQLAlchemyError as exc:
        engine.dispose()
        reason = str(getattr(exc, "orig", None) or exc).strip().splitlines()[0]
        raise StoreError(f"cannot use database {store.url}: {reason}") from None
    except StoreError:
        engine.dispose()
        raise
    return store


def schema_revision(store: Store) -> str | None:
    """The database's schema revision; ``0001`` for a pre-Alembic version-1 database,
    ``None`` for an empty one. :raises StoreError: not an fa database, or an unknown old version."""
    tables = set(inspect(store.engine).get_table_names())
    with store.read() as conn:
        if "alembic_version" in tables:
            revision = conn.exec_driver_sql("SELECT version_num FROM alembic_version").scalar()
            if revision in KNOWN_REVISIONS and "jobs" not in tables:
                raise StoreError(
                    f"database {store.url} is stamped schema revision {revision} but has no jobs table: it is not a "
                    "complete fa database (an interrupted copy or a hand edit); restore it from a backup or pass "
                    "another --db (nothing was changed)"
                )
            return revision
        if "schema_version" in tables:
            versions = [v for (v,) in conn.exec_driver_sql("SELECT version FROM schema_version")]
            if versions == [1]:
                return "0001"
            raise StoreError(
                f"database {store.url} has schema version {versions or 'none'}, which this fa does not know; "
                "use the fa release that wrote it (nothing was changed)"
            )
    if tables:
        raise StoreError(
            f"database {store.url} holds tables {sorted(tables)} but no fa schema revision: "
            "it is not an fa database; pass another --db"
        )
    return None


def _check_schema(store: Store, *, create: bool, upgrade: bool) -> None:
    revision = schema_revision(store)
    if revision == SCHEMA_REVISION:
        return
    if revision is None:
        if not create:
            raise NoDatabase(f"database {store.url} is empty: run `fa plan SPEC` first")
        create_schema(store)
        return
    if revision not in KNOWN_REVISIONS:
        raise StoreError(
            f"database {store.url} has schema revision {revision}, newer than this fa understands "
            f"({SCHEMA_REVISION}); upgrade fa (pip install -U fa-cli) to use it (nothing was changed)"
        )
    if not upgrade:
        raise StoreError(
            f"database {store.url} has the older schema revision {revision} (this fa writes {SCHEMA_REVISION}); "
            f"upgrade it with `fa upgrade --db {store.url}` (a backup copy is made first)"
        )
    upgrade_schema(store, revision)
