"""``fa backup DEST``: a consistent copy of a live SQLite database, its WAL included.

``cp runs.sqlite`` while workers write copies the main file without what is still in
``runs.sqlite-wal`` (and may catch a page mid-checkpoint). ``VACUUM INTO`` reads one
snapshot through SQLite itself, so the copy holds every committed transaction, the WAL's
included, and is compacted; the source is only read (it works on a read-only database).
The copy is written next to DEST under a temporary name, checked, then linked into
place: DEST either does not appear or is whole, and an existing file is never overwritten. PostgreSQL is backed up with ``pg_dump``.
"""

from __future__ import annotations

import os
import sqlite3
from dataclasses import dataclass
from pathlib import Path

from fa_cli.db.engine import Store, resolve_url
from fa_cli.errors import StoreError
from fa_cli.stages import ProgressCallback, tell
from fa_cli.untrusted import mask_password


@dataclass(frozen=True)
class BackupResult:
    dest: Path
    size: int
    jobs: int
    revision: str | None


def pg_dump_advice(url: str, dest: Path) -> str:
    """The one line that says how to back a PostgreSQL database up instead."""
    plain = mask_password(url.replace("+psycopg", ""))
    secret = " (give the password through PGPASSWORD or ~/.pgpass, not on the command line)" if plain != url.replace("+psycopg", "") else ""
    return (
        f"fa backup copies SQLite files; for PostgreSQL use pg_dump: pg_dump --format=custom --file {dest} '{plain}' "
        f"(restore with: pg_restore --dbname 'URL' {dest}){secret}"
    )


def check_target(db: str | None, dest: Path) -> str:
    """The database URL, once it is SQLite and DEST is a new file in an existing folder.

    :raises StoreError: PostgreSQL (with the pg_dump line), DEST exists, or its folder does not
    """
    url = resolve_url(db)
    if not url.startswith("sqlite"):
        raise StoreError(pg_dump_advice(url, dest))
    if dest.exists() or dest.is_symlink():
        raise StoreError(f"{dest} exists: fa backup never overwrites a file; remove it or name another (nothing was written)")
    if not dest.parent.is_dir():
        raise StoreError(f"cannot write {dest}: folder {dest.parent} does not exist (nothing was written)")
    return url


def backup_sqlite(store: Store, dest: Path, progress: ProgressCallback | None = None) -> BackupResult:
    """Copy ``store`` into the new file ``dest`` with ``VACUUM INTO`` and check the copy.

    :param progress: told each stage (:mod:`fa_cli.stages`): copying, checking the copy
    """
    tell(progress, "copying (VACUUM INTO)")
    partial = dest.with_name(f".{dest.name}.partial-{os.getpid()}")
    raw = store.engine.raw_connection()
    try:
        raw.cursor().execute("VACUUM INTO ?", (str(partial),))
    except sqlite3.OperationalError as exc:
        partial.unlink(missing_ok=True)
        raise StoreError(f"cannot write {dest}: {exc} (nothing was written)") from None
    finally:
        raw.close()
    tell(progress, "checking the copy (quick_check)")
    try:
        copy = sqlite3.connect(f"{partial.absolute().as_uri()}?mode=ro", uri=True)
        try:
            verdict = copy.execute("PRAGMA quick_check").fetchone()[0]
            jobs = copy.execute("SELECT count(*) FROM jobs").fetchone()[0]
            tables = {r[0] for r in copy.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
            revision = copy.execute("SELECT version_num FROM alembic_version").fetchone()[0] if "alembic_version" in tables else None
        finally:
            copy.close()
        if verdict != "ok":
            raise StoreError(f"the copy of {store.url} failed its check ({verdict}); nothing was written to {dest}")
        try:
            os.link(partial, dest)  # never over a file that appeared meanwhile
        except FileExistsError:
            raise StoreError(f"{dest} appeared while copying: fa backup never overwrites a file (nothing was written)") from None
    finally:
        partial.unlink(missing_ok=True)
    return BackupResult(dest, dest.stat().st_size, int(jobs), revision)
