"""Checkpoints in the database: their rows, and the step a job resumes from.

Torch-free: the queue stores, lists and prunes checkpoints through this module; a blob is
only decoded (:func:`fa_cli.checkpoints.format.unpack_checkpoint`, torch inside) when a
resume reads one.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

from sqlalchemy import (
    Connection,
    LargeBinary,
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
from fa_cli.db.models import Checkpoint
from fa_cli.errors import CheckpointError, CheckpointMissing, LegacyCheckpointError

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
    :raises LegacyCheckpointError: the checkpoint to resume from holds pickles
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
        except LegacyCheckpointError:
            raise
        except CheckpointMissing:
            continue
        except CheckpointError as exc:
            point.skipped.append(str(exc))
            drop_checkpoint(store, job_id, step)  # fall back to the previous one
    return point
