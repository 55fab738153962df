"""Schema migrations with Alembic: create a fresh schema, or upgrade an older one.

The scripts live in ``versions/`` (one file per revision, applied in order);
``env.py`` runs them on the connection fa hands over, inside fa's own write
transaction, so an upgrade either lands whole or not at all (PostgreSQL's DDL
is transactional; on SQLite the backup copy made first is the safety net).
Concurrent fa processes serialize on the write lock (SQLite) or an advisory
lock (PostgreSQL) and re-check the revision once they hold it.
"""

from __future__ import annotations

import sys
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Protocol

from alembic import command
from alembic.config import Config
from sqlalchemy import Connection, Engine, inspect

from fa_cli.db.models import SCHEMA_REVISION, Base


class Store(Protocol):
    """What a migration needs of :class:`fa_cli.db.engine.Store` (which opens the database and calls these)."""

    engine: Engine
    url: str
    is_sqlite: bool

    def write(self) -> AbstractContextManager[Connection]: ...

    def outside_transaction(self) -> AbstractContextManager[Connection]: ...

SCRIPTS = Path(__file__).parent
_LOCK_KEY = 0x6661  # "fa": the PostgreSQL advisory lock for schema changes


def _config(conn: Connection) -> Config:
    config = Config()
    config.set_main_option("script_location", str(SCRIPTS))
    config.attributes["connection"] = conn
    return config


def _serialize(conn: Connection) -> None:
    if conn.dialect.name == "postgresql":
        conn.exec_driver_sql(f"SELECT pg_advisory_xact_lock({_LOCK_KEY})")


def create_schema(store: Store) -> None:
    """Create every table of the current revision in an empty database (safe when racing)."""
    with store.write() as conn:
        _serialize(conn)
        if inspect(conn).get_table_names():
            return  # another process created it meanwhile
        Base.metadata.create_all(conn)
        command.stamp(_config(conn), SCHEMA_REVISION)


def backup_path(store: Store, revision: str) -> Path | None:
    """Where the copy made before upgrading a SQLite file from ``revision`` goes."""
    database = store.engine.url.database
    if not store.is_sqlite or not database or database == ":memory:":
        return None
    return Path(f"{database}.before-{SCHEMA_REVISION}-from-{revision}.bak")


def upgrade_schema(store: Store, revision: str) -> None:
    """Upgrade from ``revision`` to :data:`SCHEMA_REVISION`, after a backup copy (SQLite).

    The one line said on stderr names the database, both revisions and the copy.
    """
    copy = backup_path(store, revision)
    if copy is not None and not copy.exists():
        with store.outside_transaction() as conn:  # VACUUM INTO: a consistent copy, the WAL included
            conn.exec_driver_sql("VACUUM INTO ?", (str(copy),))
    where = f"backup at {copy}" if copy else "in one transaction; pg_dump first if you want a copy"
    print(f"fa: upgrading database {store.url} from schema {revision} to {SCHEMA_REVISION} ({where})", file=sys.stderr)
    with store.write() as conn:
        _serialize(conn)
        current = schema_revision_on(conn)
        if current == SCHEMA_REVISION:
            return
        config = _config(conn)
        if current == "0001" and "alembic_version" not in inspect(conn).get_table_names():
            command.stamp(config, "0001")  # a pre-Alembic version-1 database
        command.upgrade(config, SCHEMA_REVISION)
    if store.is_sqlite:  # migrations rewrite and delete rows: give the space back
        with store.outside_transaction() as conn:
            conn.exec_driver_sql("VACUUM")
            conn.exec_driver_sql("PRAGMA wal_checkpoint(TRUNCATE)")  # VACUUM's pages go to the WAL first


def schema_revision_on(conn: Connection) -> str | None:
    tables = set(inspect(conn).get_table_names())
    if "alembic_version" in tables:
        return conn.exec_driver_sql("SELECT version_num FROM alembic_version").scalar()
    return "0001" if "schema_version" in tables else None

