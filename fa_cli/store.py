"""The database: typed SQLAlchemy models, engine set-up and the schema version.

One database holds everything a run produces (jobs, metrics, checkpoints), so a
worker on any machine that reaches it can resume any job. Times that matter for
leases come from the database's clock (:func:`db_epoch`), never a worker's.

SQLite (the default, ``runs.sqlite``) runs in WAL mode with a busy timeout;
write transactions begin with ``BEGIN IMMEDIATE`` so that two writers queue on
the busy handler instead of failing with "database is locked" when a read
lock would have to be upgraded. PostgreSQL works through psycopg 3.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from sqlalchemy import (
    JSON,
    Boolean,
    Connection,
    Engine,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    String,
    Text,
    UniqueConstraint,
    create_engine,
    event,
    inspect,
    select,
)
from sqlalchemy.exc import ArgumentError, NoSuchModuleError, OperationalError, SQLAlchemyError
from sqlalchemy.ext.compiler import compiles
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column
from sqlalchemy.sql.expression import FunctionElement

from fa_cli.config import FaError

SCHEMA_VERSION = 1
DEFAULT_DB = "runs.sqlite"
JOB_STATES = ("queued", "running", "done", "failed", "cancelled")


class StoreError(FaError, RuntimeError):
    """The database cannot be used; the message says why and what to do."""


# --- the database's clock -------------------------------------------------------------


class db_epoch(FunctionElement):
    """Seconds since the Unix epoch by the database server's clock, as a float."""

    type = Float()
    inherit_cache = True


@compiles(db_epoch, "sqlite")
def _db_epoch_sqlite(element: Any, compiler: Any, **kw: Any) -> str:
    return "((julianday('now') - 2440587.5) * 86400.0)"


@compiles(db_epoch, "postgresql")
def _db_epoch_pg(element: Any, compiler: Any, **kw: Any) -> str:
    return "extract(epoch from clock_timestamp())::float8"


# --- models -----------------------------------------------------------------------------


class Base(DeclarativeBase):
    pass


class SchemaVersion(Base):
    __tablename__ = "schema_version"
    version: Mapped[int] = mapped_column(Integer, primary_key=True)
    applied_at: Mapped[float] = mapped_column(Float, server_default=db_epoch())


class Job(Base):
    """One training run. ``config`` is the :class:`~fa_cli.config.JobConfig` as JSON."""

    __tablename__ = "jobs"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    key: Mapped[str] = mapped_column(String(32), unique=True)
    phase: Mapped[str] = mapped_column(String(128))
    env_id: Mapped[str] = mapped_column(String(128))
    arch: Mapped[str] = mapped_column(String(64))
    condition: Mapped[str] = mapped_column(String(256))
    seed: Mapped[int] = mapped_column(Integer)
    config: Mapped[dict[str, Any]] = mapped_column(JSON)
    status: Mapped[str] = mapped_column(String(16), default="queued")
    priority: Mapped[int] = mapped_column(Integer, default=0)
    timesteps: Mapped[int] = mapped_column(Integer)
    steps_done: Mapped[int] = mapped_column(Integer, default=0)
    checkpoint_step: Mapped[int | None] = mapped_column(Integer)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    max_attempts: Mapped[int] = mapped_column(Integer, default=3)
    lease_owner: Mapped[str | None] = mapped_column(String(128))
    lease_expires_at: Mapped[float | None] = mapped_column(Float)
    heartbeat_at: Mapped[float | None] = mapped_column(Float)
    created_at: Mapped[float] = mapped_column(Float, server_default=db_epoch())
    started_at: Mapped[float | None] = mapped_column(Float)
    finished_at: Mapped[float | None] = mapped_column(Float)
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    error: Mapped[str | None] = mapped_column(Text)
    noisy_positions: Mapped[list[int] | None] = mapped_column(JSON)
    steps_per_second: Mapped[float | None] = mapped_column(Float)
    last_eval_return: Mapped[float | None] = mapped_column(Float)

    __table_args__ = (Index("ix_jobs_claim", "status", "priority", "id"),)


class Metric(Base):
    """A measured point. ``kind`` is ``eval`` (one row per evaluation: mean return in
    ``value``, episodes and behaviour in ``data``) or ``train`` (one row per training
    episode: return in ``value``, length in ``data``)."""

    __tablename__ = "metrics"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"))
    kind: Mapped[str] = mapped_column(String(16))
    timestep: Mapped[int] = mapped_column(Integer)
    value: Mapped[float] = mapped_column(Float)
    data: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    attempt: Mapped[int] = mapped_column(Integer)

    __table_args__ = (Index("ix_metrics_job_kind_step", "job_id", "kind", "timestep"),)


class Checkpoint(Base):
    """A resumable snapshot (model, optimizer, normalization, RNG, progress) as a zip blob."""

    __tablename__ = "checkpoints"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"))
    timestep: Mapped[int] = mapped_column(Integer)
    attempt: Mapped[int] = mapped_column(Integer)
    final: Mapped[bool] = mapped_column(Boolean, default=False)
    size: Mapped[int] = mapped_column(Integer)
    sha256: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[float] = mapped_column(Float, server_default=db_epoch())
    blob: Mapped[bytes] = mapped_column(LargeBinary)

    __table_args__ = (UniqueConstraint("job_id", "timestep", name="uq_checkpoint_job_step"),)


# --- engine -----------------------------------------------------------------------------


def resolve_url(db: str | None) -> str:
    """``--db`` wins, then ``$FA_DB``, then ``runs.sqlite`` here. A bare path means SQLite."""
    value = db or os.environ.get("FA_DB") or DEFAULT_DB
    if "://" in value:
        return value
    return f"sqlite:///{Path(value).expanduser()}"


def _sqlite_pragmas(dbapi_connection: Any, _record: Any) -> None:
    # Let SQLAlchemy's "begin" event emit BEGIN itself (pysqlite's implicit one is DEFERRED).
    dbapi_connection.isolation_level = None
    cursor = dbapi_connection.cursor()
    cursor.execute("PRAGMA journal_mode=WAL")
    cursor.execute("PRAGMA busy_timeout=60000")
    cursor.execute("PRAGMA synchronous=NORMAL")
    cursor.execute("PRAGMA foreign_keys=ON")
    cursor.close()


def _sqlite_begin(conn: Connection) -> None:
    mode = "IMMEDIATE" if conn.get_execution_options().get("fa_write") else "DEFERRED"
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
        return self.engine.url.render_as_string(hide_password=True)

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

    def dispose(self) -> None:
        self.engine.dispose()


def _make_engine(url: str) -> Engine:
    try:
        if url.startswith("sqlite"):
            engine = create_engine(url, connect_args={"timeout": 60})
            event.listen(engine, "connect", _sqlite_pragmas)
            event.listen(engine, "begin", _sqlite_begin)
            return engine
        return create_engine(url, pool_pre_ping=True)
    except NoSuchModuleError as exc:
        raise StoreError(f"database URL {url!r} names a dialect or driver that is not available ({exc})") from None
    except ModuleNotFoundError as exc:
        hint = "pip install 'fa-cli[postgres]'  (psycopg 3)" if "psycopg" in str(exc) else f"pip install {exc.name}"
        raise StoreError(f"the driver for {url!r} is not installed: {hint}") from None
    except (ArgumentError, ValueError) as exc:  # ValueError: e.g. a port that is not a number
        raise StoreError(f"cannot parse database URL {url!r}: {exc}") from None


def open_store(db: str | None = None, *, create: bool = True) -> Store:
    """Open (and on first use create) the database; check its schema version.

    :param db: a URL or a SQLite path; ``None`` uses ``$FA_DB`` or ``runs.sqlite``
    :param create: create the tables in an empty database; if False, an empty
        or missing database is an error (for read-only commands)
    :raises StoreError: unreachable, unknown schema version, or no database where one is required
    """
    url = resolve_url(db)
    if url.startswith("sqlite:///") and not create:
        path = Path(url.removeprefix("sqlite:///"))
        if not path.exists():
            raise StoreError(f"no database at {path}: run `fa plan SPEC` first, or pass --db / set FA_DB")
    if url.startswith("sqlite:///"):
        parent = Path(url.removeprefix("sqlite:///")).parent
        if not parent.exists():
            raise StoreError(f"cannot create database {url!r}: folder {parent} does not exist")
    engine = _make_engine(url)
    store = Store(engine)
    try:
        _check_schema(store, create=create)
    except OperationalError as exc:
        engine.dispose()
        reason = str(exc.orig).strip().splitlines()[0] if exc.orig else str(exc)
        raise StoreError(f"cannot open database {store.url}: {reason}") from None
    except SQLAlchemyError as exc:
        engine.dispose()
        reason = str(getattr(exc, "orig", None) or exc).strip().splitlines()[0]
        raise StoreError(f"cannot use database {store.url}: {reason}") from None
    return store


def _check_schema(store: Store, *, create: bool) -> None:
    tables = set(inspect(store.engine).get_table_names())
    if "schema_version" not in tables:
        foreign = tables - {t for t in Base.metadata.tables}
        if tables and (foreign or tables & set(Base.metadata.tables)):
            raise StoreError(
                f"database {store.url} holds tables {sorted(tables)} but no fa schema_version: "
                "it is not an fa database; pass another --db"
            )
        if not create:
            raise StoreError(f"database {store.url} is empty: run `fa plan SPEC` first")
        with store.write() as conn:
            Base.metadata.create_all(conn)
            conn.execute(SchemaVersion.__table__.insert().values(version=SCHEMA_VERSION))
        return
    with store.read() as conn:
        versions = conn.execute(select(SchemaVersion.version)).scalars().all()
    if versions != [SCHEMA_VERSION]:
        raise StoreError(
            f"database {store.url} has schema version {versions or 'none'}, this fa understands "
            f"{SCHEMA_VERSION}; use a matching fa release (nothing was changed)"
        )
