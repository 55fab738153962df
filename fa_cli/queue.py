"""The job queue: plan, claim, lease, heartbeat, checkpoint, release, retry, cancel, prioritize.

Every state change is one short transaction. A claim is atomic on both
databases through one statement::

    UPDATE jobs SET status='running', attempts=attempts+1, lease_owner=..., ...
    WHERE id = (SELECT id FROM jobs WHERE claimable ORDER BY priority DESC, id
                LIMIT 1 FOR UPDATE SKIP LOCKED)          -- FOR UPDATE ... on PostgreSQL only
    RETURNING ...

On SQLite the transaction begins IMMEDIATE, so claimers queue on the write
lock; on PostgreSQL, SKIP LOCKED lets concurrent claimers pass each other.
Every write a worker makes for a job is conditional on still holding its lease
(``lease_owner = me AND status = 'running'``): a worker whose lease expired
and was taken over can never overwrite the new owner's progress.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from sqlalchemy import (
    Text,
    and_,
    case,
    delete,
    func,
    insert,
    or_,
    select,
    type_coerce,
    update,
)

from fa_cli.attempts import close_lost_attempts
from fa_cli.checkpoints import storage as checkpoints
from fa_cli.config import DEFAULT_LEASE_SECONDS, ENGINES, JobConfig
from fa_cli.db.engine import Store
from fa_cli.db.models import Attempt, Checkpoint, Job, Metric, db_epoch
from fa_cli.errors import FilterError, QueueError
from fa_cli.holders import dead_holders
from fa_cli.planning.estimate import CostFit, cpu_hours_by_phase
from fa_cli.planning.filters import parse_filters
from fa_cli.planning.spec import checked_row
from fa_cli.states import JobStatus, Outcome

if TYPE_CHECKING:
    from fa_cli.planning.spec import PlannedJob


PLAN_LOCK_KEY = 0x6670  # "fp": the PostgreSQL advisory lock planners insert jobs under

@dataclass
class PlanResult:
    """What :func:`add_jobs` did, per phase."""

    added: Counter[str] = field(default_factory=Counter)
    existing: Counter[str] = field(default_factory=Counter)
    cpu_hours: Counter[str] = field(default_factory=Counter)  # each job under its own engine
    measured: set[str] = field(default_factory=set)  # env|arch groups estimated from measured rates
    by_engine: dict[str, Counter[str]] = field(default_factory=dict)  # engine -> phase -> CPU-hours, every job under it


@dataclass(frozen=True)
class ClaimedJob:
    """A job this worker now holds the lease on."""

    id: int
    config: JobConfig
    attempt: int
    owner: str
    checkpoint_step: int | None
    noisy_positions: tuple[int, ...] = ()
    invalid: str | None = None  # why the row cannot be trained (then ``config`` is a placeholder)


@dataclass(frozen=True)
class Lease:
    """Result of a heartbeat: whether the lease is still ours and whether to stop."""

    held: bool
    cancel_requested: bool = False


def add_jobs(
    store: Store | None, planned: Sequence[PlannedJob], *, dry_run: bool = False, fit: CostFit | None = None
) -> PlanResult:
    """Insert planned jobs that are not in the database yet (by key). Idempotent.

    :param store: the database; None (with ``dry_run``) counts against an empty one
    :param dry_run: count only, write nothing
    :param fit: what a database measured (:func:`fa_cli.planning.estimate.fit_costs`): the CPU-hours of
        the groups it has rates for come from them, and the other groups' plan-time estimates are
        scaled by how fast the measured ones ran against theirs (:class:`fa_cli.planning.estimate.RateModel`)
    """
    result = PlanResult()
    # A key hashes the whole config (dataclasses.asdict + JSON, ~0.1 ms): once per job, not per use.
    by_key: dict[str, PlannedJob] = {}
    for job in planned:
        by_key.setdefault(job.config.key, job)  # a config planned twice is one job (the first)
    existing: set[str] = set()
    if store is not None:
        with store.read() as conn:
            keys = list(by_key)
            for start in range(0, len(keys), 500):
                chunk = keys[start : start + 500]
                existing.update(conn.execute(select(Job.key).where(Job.key.in_(chunk))).scalars())
    configs = [job.config for job in by_key.values()]
    result.cpu_hours, result.measured = cpu_hours_by_phase(configs, fit)
    result.by_engine = {engine: cpu_hours_by_phase(configs, fit, engine=engine)[0] for engine in ENGINES}
    rows = []
    for key, job in by_key.items():
        config = job.config
        if key in existing:
            result.existing[config.phase] += 1
            continue
        result.added[config.phase] += 1
        rows.append(_job_row(key, job))
    if rows and not dry_run:
        assert store is not None, "only a dry run may go without a database"
        with store.write() as conn:
            # Re-check inside the write lock: another planner may have inserted meanwhile. SQLite's
            # BEGIN IMMEDIATE is that lock; PostgreSQL's READ COMMITTED needs one, or two planners
            # both see a key missing and the second insert breaks the unique key.
            if conn.dialect.name == "postgresql":
                conn.exec_driver_sql(f"SELECT pg_advisory_xact_lock({PLAN_LOCK_KEY})")
            taken = set(conn.execute(select(Job.key).where(Job.key.in_([r["key"] for r in rows]))).scalars())
            fresh = [r for r in rows if r["key"] not in taken]
            for row in rows:
                if row["key"] in taken:  # planned by the other planner: say so, as if it had been there first
                    result.added[row["phase"]] -= 1
                    result.existing[row["phase"]] += 1
            for start in range(0, len(fresh), 1000):
                conn.execute(insert(Job), fresh[start : start + 1000])
    return result


def _job_row(key: str, job: PlannedJob) -> dict[str, Any]:
    """The ``jobs`` row of a planned job, queued."""
    config = job.config
    return {
        "key": key, "phase": config.phase, "env_id": config.env_id, "arch": config.arch, "condition": config.condition,
        "seed": config.seed, "frame_stack": config.frame_stack, "noise_type": config.noise.type,
        "noise_dims": config.noise.dims, "noise_mode": config.noise.mode, "config": config.to_dict(),
        "status": JobStatus.QUEUED, "priority": job.priority, "timesteps": config.timesteps,
        "max_attempts": job.max_attempts, "noisy_positions": list(job.noisy_positions),
    }


def _claimable(now: Any) -> Any:
    return or_(Job.status == JobStatus.QUEUED, and_(Job.status == JobStatus.RUNNING, Job.lease_expires_at < now))


def claim(store: Store, owner: str, *, lease_seconds: float = DEFAULT_LEASE_SECONDS) -> ClaimedJob | None:
    """Atomically take the next job (highest priority, then lowest id), or None if none is claimable.

    A running job whose lease has expired is claimable again (its worker died);
    one that has used up its attempts is failed instead.
    """
    now = db_epoch()
    _expire_dead_holders(store)
    with store.write() as conn:
        close_lost_attempts(conn, now)
        # A dead worker's job with no attempts left is failed, not retried forever.
        conn.execute(
            update(Job)
            .where(Job.status == JobStatus.RUNNING, Job.lease_expires_at < now, Job.attempts >= Job.max_attempts)
            .values(
                status=JobStatus.FAILED,
                finished_at=now,
                lease_owner=None,
                error=func.coalesce(Job.error, "") + "worker lost (lease expired) on the last attempt",
            )
        )
        next_id = (
            select(Job.id)
            .where(_claimable(now))
            .order_by(Job.priority.desc(), Job.id)
            .limit(1)
            .with_for_update(skip_locked=True)
            .scalar_subquery()
        )
        row = conn.execute(
            update(Job)
            .where(Job.id == next_id)
            .values(
                status=JobStatus.RUNNING,
                attempts=Job.attempts + 1,
                lease_owner=owner,
                lease_expires_at=now + lease_seconds,
                heartbeat_at=now,
                started_at=func.coalesce(Job.started_at, now),
            )
            # As text: a config that is not JSON must fail its job below, not every claim.
            .returning(Job.id, type_coerce(Job.config, Text).label("config"), Job.attempts,
                       type_coerce(Job.checkpoint_step, Text).label("checkpoint_step"),
                       type_coerce(Job.noisy_positions, Text).label("noisy_positions"))
        ).first()
    if row is None:
        return None
    try:
        config, checkpoint_step, positions = checked_row(row)
    except ValueError as exc:
        return ClaimedJob(id=row.id, config=JobConfig(env_id="?"), attempt=row.attempts, owner=owner,
                          checkpoint_step=None, invalid=f"job {row.id}: {exc}")
    return ClaimedJob(id=row.id, config=config, attempt=row.attempts, owner=owner,
                      checkpoint_step=checkpoint_step, noisy_positions=positions)


def fail_invalid(store: Store, job: ClaimedJob) -> None:
    """Fail a claimed job whose row cannot be trained, for good: another attempt would fail the same."""
    now = db_epoch()
    with store.write() as conn:
        conn.execute(
            update(Job)
            .where(_owned(job.id, job.owner))
            .values(status=JobStatus.FAILED, error=job.invalid, lease_owner=None, lease_expires_at=None,
                    steps_per_second=None, finished_at=now)
        )


def _expire_dead_holders(store: Store) -> dict[int, str]:
    """End the leases of running jobs whose holders are provably dead (:mod:`fa_cli.holders`), so
    that they are claimable at once instead of when their leases run out; job id -> why.

    The check runs outside the write lock; the update is conditional on the same holder
    still holding the lease, so a job claimed meanwhile is left alone.
    """
    with store.read() as conn:
        held = conn.execute(
            select(Job.id, Job.lease_owner).where(Job.status == JobStatus.RUNNING, Job.lease_owner.is_not(None),
                                                  Job.lease_expires_at >= db_epoch())
        ).all()
    if not held:
        return {}
    dead = dead_holders(owner for _, owner in held)
    expired = {job_id: dead[owner] for job_id, owner in held if owner in dead}
    if expired:
        with store.write() as conn:
            for job_id, owner in held:
                if owner in dead:
                    conn.execute(update(Job).where(_owned(job_id, owner)).values(lease_expires_at=db_epoch() - 1.0))
    return expired


def claim_siblings(store: Store, owner: str, job: ClaimedJob, limit: int, *,
                   lease_seconds: float = DEFAULT_LEASE_SECONDS) -> list[ClaimedJob]:
    """Also take up to ``limit`` claimable jobs whose configs equal ``job``'s but for the seed
    (the grouped engine trains them with it), in claim order; each is claimed as :func:`claim`
    claims one (its own lease and attempt)."""
    if limit < 1:
        return []
    mine = {k: v for k, v in job.config.to_dict().items() if k not in ("seed", "phase")}
    now = db_epoch()
    taken: list[ClaimedJob] = []
    with store.write() as conn:
        close_lost_attempts(conn, now)
        candidates = conn.execute(  # as text, and checked: a row fa cannot train is left for its own claim to fail
            select(Job.id, type_coerce(Job.config, Text).label("config"),
                   type_coerce(Job.checkpoint_step, Text).label("checkpoint_step"),
                   type_coerce(Job.noisy_positions, Text).label("noisy_positions"))
            .where(_claimable(now), Job.condition == job.config.condition, Job.id != job.id,
                   Job.attempts < Job.max_attempts)
            .order_by(Job.priority.desc(), Job.id)
        ).all()
        for candidate in candidates:
            if len(taken) == limit:
                break
            try:
                config, checkpoint_step, positions = checked_row(candidate)
            except ValueError:
                continue
            if {k: v for k, v in config.to_dict().items() if k not in ("seed", "phase")} != mine:
                continue
            row = conn.execute(
                update(Job)
                .where(Job.id == candidate.id, _claimable(now))
                .values(
                    status=JobStatus.RUNNING,
                    attempts=Job.attempts + 1,
                    lease_owner=owner,
                    lease_expires_at=now + lease_seconds,
                    heartbeat_at=now,
                    started_at=func.coalesce(Job.started_at, now),
                )
                .returning(Job.id, Job.attempts)
            ).first()
            if row is not None:
                taken.append(ClaimedJob(id=row.id, config=config, attempt=row.attempts, owner=owner,
                                        checkpoint_step=checkpoint_step, noisy_positions=positions))
    return taken


def _owned(job_id: int, owner: str) -> Any:
    return and_(Job.id == job_id, Job.lease_owner == owner, Job.status == JobStatus.RUNNING)


def heartbeat(
    store: Store,
    job: ClaimedJob,
    *,
    steps_done: int,
    steps_per_second: float | None = None,
    lease_seconds: float = DEFAULT_LEASE_SECONDS,
) -> Lease:
    """Renew the lease and report live progress (not durable progress: that is the checkpoint)."""
    now = db_epoch()
    with store.write() as conn:
        row = conn.execute(
            update(Job)
            .where(_owned(job.id, job.owner))
            .values(
                heartbeat_at=now,
                lease_expires_at=now + lease_seconds,
                steps_done=steps_done,
                steps_per_second=steps_per_second,
            )
            .returning(Job.cancel_requested)
        ).first()
    if row is None:
        return Lease(held=False)
    return Lease(held=True, cancel_requested=bool(row.cancel_requested))


def renew_lease(store: Store, job: ClaimedJob, *, lease_seconds: float = DEFAULT_LEASE_SECONDS) -> bool:
    """Extend the lease only (no progress): what keeps a job held while it builds, loads or evaluates.
    Returns whether the lease is still this worker's."""
    now = db_epoch()
    with store.write() as conn:
        row = conn.execute(
            update(Job)
            .where(_owned(job.id, job.owner))
            .values(heartbeat_at=now, lease_expires_at=now + lease_seconds)
            .returning(Job.id)
        ).first()
    return row is not None


def record_progress(
    store: Store,
    job: ClaimedJob,
    *,
    step: int,
    metrics: Iterable[dict[str, Any]],
    checkpoint: bytes,
    last_eval_return: float | None = None,
    final: bool = False,
    lease_seconds: float = DEFAULT_LEASE_SECONDS,
) -> Lease:
    """Write metrics, a checkpoint and the job's durable progress in ONE transaction.

    So progress and checkpoint can never disagree: either all of it lands or none.
    With ``final`` the job is marked ``done`` in the same transaction.
    Older checkpoints are pruned (:func:`fa_cli.checkpoints.format.insert_checkpoint`).
    """
    now = db_epoch()
    rows = [{**m, "job_id": job.id, "attempt": job.attempt} for m in metrics]
    with store.write() as conn:
        values: dict[str, Any] = {
            "steps_done": step,
            "checkpoint_step": step,
            "heartbeat_at": now,
            "lease_expires_at": now + lease_seconds,
        }
        if last_eval_return is not None:
            values["last_eval_return"] = last_eval_return
        if final:
            values.update(status=JobStatus.DONE, finished_at=now, lease_owner=None, lease_expires_at=None, error=None)
        held = conn.execute(
            update(Job).where(_owned(job.id, job.owner)).values(**values).returning(Job.cancel_requested)
        ).first()
        if held is None:
            conn.rollback()
            return Lease(held=False)
        if rows:
            conn.execute(insert(Metric), rows)
        checkpoints.insert_checkpoint(conn, job_id=job.id, step=step, attempt=job.attempt, final=final, blob=checkpoint)
    return Lease(held=True, cancel_requested=bool(held.cancel_requested))


def prepare_resume(store: Store, job: ClaimedJob, step: int) -> None:
    """Discard what a dead attempt wrote past the checkpoint we resume from (``step``; 0 = scratch)."""
    with store.write() as conn:
        owned = conn.execute(select(Job.id).where(_owned(job.id, job.owner))).first()
        if owned is None:
            return
        conn.execute(delete(Metric).where(Metric.job_id == job.id, Metric.timestep > step))
        conn.execute(delete(Checkpoint).where(Checkpoint.job_id == job.id, Checkpoint.timestep > step))
        conn.execute(
            update(Job)
            .where(Job.id == job.id)
            .values(steps_done=step, checkpoint_step=step if step > 0 else None)
        )


def release(store: Store, job: ClaimedJob, *, cancelled: bool = False) -> None:
    """Give a job back after a clean stop (signal): ``queued`` again, and the attempt is not counted.

    With ``cancelled`` (the user asked) the job ends ``cancelled`` instead.
    """
    now = db_epoch()
    with store.write() as conn:
        if cancelled:
            values: dict[str, Any] = {"status": JobStatus.CANCELLED, "finished_at": now}
        else:
            # Live progress past the last checkpoint is lost with the stop: show the step it resumes from.
            values = {"status": JobStatus.QUEUED, "attempts": Job.attempts - 1,
                      "steps_done": func.coalesce(Job.checkpoint_step, 0)}
        conn.execute(
            update(Job)
            .where(_owned(job.id, job.owner))
            .values(lease_owner=None, lease_expires_at=None, steps_per_second=None, **values)
        )


def fail(store: Store, job: ClaimedJob, error: str, *, for_good: bool = False) -> str:
    """Record a failed attempt: ``queued`` again while attempts remain, else ``failed``. Returns the new status.

    :param for_good: ``failed`` now, whatever attempts remain: another attempt would fail the same way
    """
    now = db_epoch()
    with store.write() as conn:
        row = conn.execute(
            update(Job)
            .where(_owned(job.id, job.owner))
            .values(
                status=JobStatus.FAILED if for_good else case((Job.attempts >= Job.max_attempts, JobStatus.FAILED),
                                                              else_=JobStatus.QUEUED),
                error=error,
                lease_owner=None,
                lease_expires_at=None,
                steps_per_second=None,
                finished_at=now,
            )
            .returning(Job.status)
        ).first()
    return row.status if row else Outcome.LOST


def _select_ids(conn: Any, ids: Sequence[int]) -> list[int]:
    found = set(conn.execute(select(Job.id).where(Job.id.in_(list(ids)))).scalars())
    missing = [i for i in ids if i not in found]
    if missing:
        raise QueueError(f"no job with id {', '.join(map(str, missing))}; `fa status` lists the jobs (nothing changed)")
    return list(ids)


def retry(store: Store, ids: Sequence[int] = (), *, failed: bool = False, from_scratch: bool = False) -> int:
    """Queue failed or cancelled jobs again with fresh attempts. Returns how many were queued.

    :param from_scratch: also drop their checkpoints and metrics, so they train again from step 0
        (a checkpoint no fa can read, such as an old one `fa upgrade` could not convert)
    """
    if not ids and not failed:
        raise QueueError("name job ids or pass --failed")
    with store.write() as conn:
        target = Job.status.in_((JobStatus.FAILED, JobStatus.CANCELLED))
        if ids:
            target = and_(target, Job.id.in_(_select_ids(conn, ids)))
        else:
            target = Job.status == JobStatus.FAILED
        chosen = list(conn.execute(select(Job.id).where(target)).scalars())
        values: dict[str, Any] = {"status": JobStatus.QUEUED, "attempts": 0, "error": None, "cancel_requested": False,
                                  "finished_at": None}
        if from_scratch and chosen:
            conn.execute(delete(Checkpoint).where(Checkpoint.job_id.in_(chosen)))
            conn.execute(delete(Metric).where(Metric.job_id.in_(chosen)))
            values.update(steps_done=0, checkpoint_step=None, last_eval_return=None)
        result = conn.execute(update(Job).where(Job.id.in_(chosen)).values(**values)) if chosen else None
        return result.rowcount if result is not None else 0


def _chosen_jobs(conn: Any, ids: Sequence[int], where: Sequence[str], statuses: Sequence[str]) -> list[int]:
    """The ids of jobs in ``statuses`` named by ``ids`` (all must exist) or matching ``where``."""
    if ids:
        chosen = _select_ids(conn, ids)
        return list(conn.execute(select(Job.id).where(Job.id.in_(chosen), Job.status.in_(statuses))).scalars())
    try:
        filters = parse_filters(where, option="--where")
    except FilterError as exc:
        raise QueueError(str(exc)) from None
    return list(conn.execute(select(Job.id).where(Job.status.in_(statuses), filters.clause()).order_by(Job.id)).scalars())


def cancel(store: Store, ids: Sequence[int] = (), *, where: Sequence[str] = ()) -> tuple[int, int]:
    """Cancel jobs: queued ones at once, running ones at their next heartbeat or checkpoint.

    :param where: ``KEY=VALUE`` filters on job fields (:data:`fa_cli.planning.filters.FILTER_KEYS`)
    :returns: (cancelled now, running asked to stop)
    """
    if not ids and not where:
        raise QueueError("name job ids or pass --where KEY=VALUE")
    now = db_epoch()
    with store.write() as conn:
        chosen = _chosen_jobs(conn, ids, where, (JobStatus.QUEUED, JobStatus.RUNNING))
        now_cancelled = conn.execute(
            update(Job)
            .where(Job.id.in_(chosen), Job.status == JobStatus.QUEUED)
            .values(status=JobStatus.CANCELLED, finished_at=now)
        ).rowcount
        asked = conn.execute(
            update(Job).where(Job.id.in_(chosen), Job.status == JobStatus.RUNNING).values(cancel_requested=True)
        ).rowcount
    return now_cancelled, asked


def prioritize(store: Store, priority: int, ids: Sequence[int] = (), *, where: Sequence[str] = ()) -> int:
    """Give unfinished jobs a new priority (higher is claimed first; equal ones by id).

    Reorders the queue without planning again: a running job keeps running and
    the priority counts if it is released. Done, failed and cancelled jobs are
    left as they are.

    :param where: ``KEY=VALUE`` filters on job fields (:data:`fa_cli.planning.filters.FILTER_KEYS`)
    :returns: how many jobs got the priority
    """
    if not ids and not where:
        raise QueueError("name job ids or pass --where KEY=VALUE")
    with store.write() as conn:
        chosen = _chosen_jobs(conn, ids, where, (JobStatus.QUEUED, JobStatus.RUNNING))
        return conn.execute(update(Job).where(Job.id.in_(chosen)).values(priority=priority)).rowcount


@dataclass(frozen=True)
class HeldJob:
    """A running job under a lease: who holds it and in how many seconds (database clock) it lapses."""

    id: int
    owner: str | None
    expires_in: float


def held_jobs(store: Store) -> list[HeldJob]:
    """The running jobs whose leases have not expired yet (a job whose lease has expired is claimable)."""
    now = db_epoch()
    with store.read() as conn:
        rows = conn.execute(
            select(Job.id, Job.lease_owner, (Job.lease_expires_at - now).label("left"))
            .where(Job.status == JobStatus.RUNNING, Job.lease_expires_at >= now)
            .order_by(Job.id)
        ).all()
    return [HeldJob(r.id, r.lease_owner, float(r.left)) for r in rows]


def waiting_reason(store: Store, stale_seconds: float) -> str | None:
    """Why a worker with nothing to claim should stay (a Slurm task's tail): a queued job, or a
    running job with no heartbeat for ``stale_seconds`` (its holder looks dead); None: nothing."""
    now = db_epoch()
    with store.read() as conn:
        queued = conn.execute(select(func.count()).where(Job.status == JobStatus.QUEUED)).scalar_one()
        left = conn.execute(select(func.min(Job.lease_expires_at - now)).where(
            Job.status == JobStatus.RUNNING, Job.heartbeat_at < now - stale_seconds)).scalar_one()
    if queued:
        return f"{queued} job(s) queued"
    if left is not None:
        return f"a running job's worker stopped sending heartbeats; its lease expires in {max(0.0, float(left)):.0f}s"
    return None


def queue_counts(store: Store) -> dict[str, int]:
    """Number of jobs per status."""
    with store.read() as conn:
        return dict(conn.execute(select(Job.status, func.count()).group_by(Job.status)).all())
