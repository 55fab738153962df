"""Checkpoints in the database: their rows, the step a job resumes from, and pruning done jobs' ones.

Torch-free: the queue stores, lists and prunes checkpoints through this module; a blob is
only decoded (:func:`fa_cli.checkpoints.format.unpack_checkpoint`, torch inside) when a
resume reads one.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass, field

from sqlalchemy import (
    Connection,
    LargeBinary,
    and_,
    cast,
    delete,
    func,
    insert,
    literal,
    select,
)

from fa_cli.checkpoints.format import (
    LoadedCheckpoint,
    checkpoint_name,
    unpack_checkpoint,
)
from fa_cli.db.engine import Store
from fa_cli.db.models import Checkpoint, Job
from fa_cli.errors import (
    CheckpointError,
    CheckpointMissing,
    FilterError,
    LegacyCheckpointError,
    QueueError,
)
from fa_cli.planning.filters import parse_filters
from fa_cli.stages import ProgressCallback, tell
from fa_cli.states import JobStatus

KEEP_CHECKPOINTS = 2  # while running: the latest, plus one to fall back on if the latest is unreadable


def insert_checkpoint(conn: Connection, *, job_id: int, step: int, attempt: int, final: bool, blob: bytes) -> None:
    """Store ``blob`` as the job's checkpoint at ``step`` (replacing one there) and prune
    older ones beyond :data:`KEEP_CHECKPOINTS`; a finished job keeps only its final one.

    Runs in the caller's transaction, so progress and checkpoint land together.
    """
    conn.execute(delete(Checkpoint).where(Checkpoint.job_id == job_id, Checkpoint.timestep == step))
    conn.execute(
        insert(Checkpoint).values(
            job_id=job_id,
            timestep=step,
            attempt=attempt,
            final=final,
            size=len(blob),
            sha256=hashlib.sha256(blob).hexdigest(),
            blob=blob,
        )
    )
    keep = (
        select(Checkpoint.id)
        .where(Checkpoint.job_id == job_id)
        .order_by(Checkpoint.timestep.desc())
        .limit(1 if final else KEEP_CHECKPOINTS)
    )
    conn.execute(delete(Checkpoint).where(Checkpoint.job_id == job_id, Checkpoint.id.not_in(keep.scalar_subquery())))


def checkpoint_steps(store: Store, job_id: int) -> list[int]:
    """Steps of the job's stored checkpoints, newest first."""
    with store.read() as conn:
        return list(
            conn.execute(
                select(Checkpoint.timestep).where(Checkpoint.job_id == job_id).order_by(Checkpoint.timestep.desc())
            ).scalars()
        )


def load_checkpoint(store: Store, job_id: int, step: int) -> tuple[bytes, str]:
    """The checkpoint blob at ``step`` and its recorded SHA-256.

    The blob is read as bytes whatever its stored type (a TEXT value in SQLite
    would otherwise fail to decode, or decode to a string).

    :raises CheckpointMissing: no checkpoint at ``step``
    :raises CheckpointError: the value is not a blob (changed by hand): treated as corrupt
    """
    kind = func.typeof(Checkpoint.blob) if store.is_sqlite else literal("blob")
    with store.read() as conn:
        row = conn.execute(
            select(cast(Checkpoint.blob, LargeBinary).label("blob"), Checkpoint.sha256, kind.label("kind"))
            .where(Checkpoint.job_id == job_id, Checkpoint.timestep == step)
        ).first()
    if row is None:
        raise CheckpointMissing(f"job {job_id} has no checkpoint at step {step}")
    if row.kind != "blob" or row.blob is None:
        raise CheckpointError(f"{checkpoint_name(job_id, step)} is corrupt (stored as {row.kind}, not as a blob)")
    return bytes(row.blob), str(row.sha256)


def drop_checkpoint(store: Store, job_id: int, step: int) -> None:
    """Remove an unreadable checkpoint so that nothing tries it again."""
    with store.write() as conn:
        conn.execute(delete(Checkpoint).where(Checkpoint.job_id == job_id, Checkpoint.timestep == step))


@dataclass
class ResumePoint:
    """The checkpoint a claimed job resumes from (None: from scratch) and what was skipped."""

    checkpoint: LoadedCheckpoint | None
    skipped: list[str] = field(default_factory=list)  # one line per unreadable checkpoint, dropped

    @property
    def step(self) -> int:
        return self.checkpoint.step if self.checkpoint is not None else 0

    def notice(self) -> str | None:
        """One line for the worker's log when a checkpoint was skipped, naming the one used."""
        if not self.skipped:
            return None
        used = (f"resuming from the checkpoint at step {self.step}" if self.checkpoint is not None
                else "no readable checkpoint left: starting from scratch")
        return f"{'; '.join(self.skipped)} (dropped); {used}"


def resume_point(store: Store, job_id: int, durable_step: int | None) -> ResumePoint:
    """The newest readable checkpoint at or before the job's durable progress.

    An unreadable one (checksum, truncation, wrong stored type) is dropped and the
    previous one tried. A format-1 one is refused, not dropped.

    :param durable_step: the job's ``checkpoint_step`` when claimed (None: none)
    :raises LegacyCheckpointError: the checkpoint to resume from holds pickles (the message says what to do)
    """
    point = ResumePoint(None)
    if durable_step is None:
        return point
    for step in checkpoint_steps(store, job_id):
        if step > durable_step:
            continue
        try:
            blob, sha = load_checkpoint(store, job_id, step)
            point.checkpoint = unpack_checkpoint(blob, sha, job_id=job_id, step=step)
            return point
        except LegacyCheckpointError as exc:  # another attempt would meet it again: the job is failed for good
            raise LegacyCheckpointError(
                f"{exc}: `fa retry {job_id} --from-scratch` trains job {job_id} again from step 0 "
                "(its checkpoints and metrics dropped)"
            ) from None
        except CheckpointMissing:
            continue
        except CheckpointError as exc:
            point.skipped.append(str(exc))
            drop_checkpoint(store, job_id, step)  # fall back to the previous one
    return point


@dataclass(frozen=True)
class PruneResult:
    """What :func:`prune_checkpoints` dropped (or would drop) and kept."""

    dropped: int
    dropped_bytes: int
    kept: int
    keep_seeds: tuple[int, ...]
    size_before: int | None = None
    size_after: int | None = None


def prune_checkpoints(
    store: Store, *, keep_seeds: Sequence[int] = (0,), keep_where: Sequence[str] = (), dry_run: bool = False,
    progress: ProgressCallback | None = None,
) -> PruneResult:
    """Drop the checkpoints of ``done`` jobs whose seed is not kept; unfinished jobs keep theirs.

    A done job's checkpoint only serves ``fa render-policy``: keeping one seed per
    condition is enough for videos and shrinks a database to what git can carry.
    On SQLite the file is then compacted (VACUUM), so the space is really returned.

    :param keep_where: ``KEY=VALUE`` filters (:data:`fa_cli.planning.filters.FILTER_KEYS`): if given, a kept seed's
        checkpoint stays only where its job also matches them (e.g. the conditions a video shows)
    :param progress: told each stage (:mod:`fa_cli.stages`): finding, deleting, compacting
    """
    keep = tuple(sorted(set(keep_seeds)))
    try:
        wanted = parse_filters(keep_where, option="--keep-where")
    except FilterError as exc:
        raise QueueError(str(exc)) from None
    tell(progress, "finding the done jobs' checkpoints")
    kept_here = and_(Job.seed.in_(keep), wanted.clause())
    done_checkpoints = select(Checkpoint.id, Checkpoint.size).join(Job, Job.id == Checkpoint.job_id)
    with store.read() as conn:
        rows = conn.execute(done_checkpoints.where(Job.status == JobStatus.DONE, ~kept_here)).all()
        kept = conn.execute(
            select(func.count()).select_from(done_checkpoints.where(Job.status == JobStatus.DONE, kept_here).subquery())
        ).scalar_one()
    result = PruneResult(len(rows), sum(r.size for r in rows), kept, keep)
    if dry_run or not rows:
        return result
    size_before = _sqlite_size(store)
    tell(progress, f"deleting {len(rows)} checkpoint(s)")
    with store.write() as conn:
        conn.execute(delete(Checkpoint).where(Checkpoint.id.in_([r.id for r in rows])))
    if store.is_sqlite:
        tell(progress, "compacting the file (VACUUM)")
        with store.outside_transaction() as conn:
            conn.exec_driver_sql("VACUUM")
            conn.exec_driver_sql("PRAGMA wal_checkpoint(TRUNCATE)")  # VACUUM's pages go to the WAL first
    return PruneResult(result.dropped, result.dropped_bytes, kept, keep, size_before, _sqlite_size(store))


def _sqlite_size(store: Store) -> int | None:
    from pathlib import Path

    database = store.engine.url.database
    if not store.is_sqlite or not database or not Path(database).exists():
        return None
    return sum(Path(database + suffix).stat().st_size for suffix in ("", "-wal") if Path(database + suffix).exists())
