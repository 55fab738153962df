"""The queue on SQLite and PostgreSQL: exactly-once claims, leases, attempts, retry and cancel."""

from __future__ import annotations

import json
import multiprocessing as mp
import time
from pathlib import Path

import pytest
from sqlalchemy import func, select, update

from fa_cli import attempts, queue
from fa_cli.checkpoints import storage
from fa_cli.config import JobConfig
from fa_cli.presets import LUNAR, TRAIN_STEPS_PER_SECOND
from fa_cli.planning.spec import PlannedJob
from fa_cli.db.engine import open_store
from fa_cli.db.models import Attempt, Checkpoint, Job

from conftest import run_fa, run_fa_process


def plan_jobs(url: str, n: int, *, max_attempts: int = 3) -> list[int]:
    store = open_store(url)
    planned = [
        PlannedJob.of(JobConfig(env_id="LunarLanderContinuous-v3", seed=i, timesteps=1024, phase="q"), max_attempts=max_attempts)
        for i in range(n)
    ]
    queue.add_jobs(store, planned)
    with store.read() as conn:
        return list(conn.execute(select(Job.id).order_by(Job.id)).scalars())


def drain(url: str, out: str) -> None:
    """A cheap test payload: claim until empty; 'train' by recording progress and a tiny checkpoint."""
    store = open_store(url)
    owner = f"drain-{out}"
    ran = []
    while (job := queue.claim(store, owner)) is not None:
        ran.append(job.id)
        queue.heartbeat(store, job, steps_done=512)
        lease = queue.record_progress(
            store, job, step=job.config.timesteps, checkpoint=b"ckpt",
            metrics=[{"kind": "eval", "timestep": job.config.timesteps, "value": 1.0, "data": {}}], final=True,
        )
        assert lease.held
    Path(out).write_text("\n".join(map(str, ran)))


@pytest.mark.slow  # 8 worker processes
def test_eight_workers_drain_100_jobs_exactly_once(db_url: str, tmp_path: Path) -> None:
    ids = plan_jobs(db_url, 100)
    context = mp.get_context("spawn")
    outs = [str(tmp_path / f"worker{i}.txt") for i in range(8)]
    processes = [context.Process(target=drain, args=(db_url, out)) for out in outs]
    started = time.perf_counter()
    for p in processes:
        p.start()
    for p in processes:
        p.join(timeout=300)
    elapsed = time.perf_counter() - started
    assert all(p.exitcode == 0 for p in processes), "a worker failed (e.g. 'database is locked')"
    ran = [int(x) for out in outs for x in Path(out).read_text().split()]
    assert sorted(ran) == ids  # every job exactly once
    store = open_store(db_url)
    with store.read() as conn:
        assert conn.execute(select(func.count()).where(Job.status == "done")).scalar() == 100
        assert conn.execute(select(func.max(Job.attempts))).scalar() == 1
        assert conn.execute(select(func.count()).select_from(Checkpoint)).scalar() == 100
    print(f"8 workers drained 100 jobs in {elapsed:.2f}s ({100 / elapsed:.0f} jobs/s incl. process start)")


def expire_leases(store) -> None:
    """Every running job's lease lapsed a second ago, by the database's clock."""
    from fa_cli.db.models import db_epoch

    with store.write() as conn:
        conn.execute(update(Job).where(Job.status == "running").values(lease_expires_at=db_epoch() - 1))


def test_stale_lease_is_reclaimed_and_the_old_owner_is_locked_out(db_url: str) -> None:
    plan_jobs(db_url, 1)
    store = open_store(db_url)
    first = queue.claim(store, "dead-worker", lease_seconds=60)
    assert first is not None and queue.claim(store, "other", lease_seconds=60) is None  # held
    expire_leases(store)  # the dead worker's lease runs out (moved by hand: no sleep a loaded machine stretches)
    second = queue.claim(store, "new-worker", lease_seconds=60)
    assert second is not None and second.id == first.id and second.attempt == 2
    assert not queue.heartbeat(store, first, steps_done=10).held
    assert not queue.record_progress(store, first, step=1024, metrics=[], checkpoint=b"x", final=True).held
    with store.read() as conn:
        job = conn.execute(select(Job)).one()
    assert job.status == "running" and job.lease_owner == "new-worker" and job.steps_done == 0


def test_failing_job_ends_failed_after_max_attempts_and_others_go_on(db_url: str) -> None:
    bad, good = plan_jobs(db_url, 2)
    store = open_store(db_url)
    for attempt in (1, 2, 3):
        job = queue.claim(store, "w")
        assert job is not None and job.id == bad and job.attempt == attempt
        status = queue.fail(store, job, f"RuntimeError: boom {attempt}")
        assert status == ("failed" if attempt == 3 else "queued")
    job = queue.claim(store, "w")
    assert job is not None and job.id == good
    with store.read() as conn:
        failed = conn.execute(select(Job).where(Job.id == bad)).one()
    assert failed.status == "failed" and failed.error == "RuntimeError: boom 3" and failed.attempts == 3


def test_expired_lease_on_last_attempt_fails_the_job(db_url: str) -> None:
    (job_id,) = plan_jobs(db_url, 1, max_attempts=1)
    store = open_store(db_url)
    assert queue.claim(store, "dies", lease_seconds=60) is not None
    expire_leases(store)
    assert queue.claim(store, "next") is None
    with store.read() as conn:
        job = conn.execute(select(Job)).one()
    assert job.status == "failed" and "lease expired" in job.error


def test_priority_then_id_order(db_url: str) -> None:
    ids = plan_jobs(db_url, 3)
    store = open_store(db_url)
    with store.write() as conn:
        conn.execute(update(Job).where(Job.id == ids[2]).values(priority=5))
    assert [queue.claim(store, "w").id for _ in range(3)] == [ids[2], ids[0], ids[1]]


def test_progress_and_checkpoint_are_one_transaction_and_pruned(db_url: str) -> None:
    plan_jobs(db_url, 1)
    store = open_store(db_url)
    job = queue.claim(store, "w")
    for step in (256, 512, 768):
        queue.record_progress(store, job, step=step, metrics=[{"kind": "eval", "timestep": step, "value": 0.0, "data": {}}],
                              checkpoint=f"c{step}".encode())
    assert storage.checkpoint_steps(store, job.id) == [768, 512]  # the latest and one to fall back on
    queue.prepare_resume(store, job, 512)  # a resume from 512 discards what came after
    with store.read() as conn:
        row = conn.execute(select(Job)).one()
        from fa_cli.db.models import Metric

        steps = conn.execute(select(Metric.timestep).order_by(Metric.timestep)).scalars().all()
    assert row.checkpoint_step == 512 and steps == [256, 512] and storage.checkpoint_steps(store, job.id) == [512]


def test_cli_retry_cancel_and_their_errors(db_url: str) -> None:
    ids = plan_jobs(db_url, 3)
    store = open_store(db_url)
    job = queue.claim(store, "w")
    queue.fail(store, job, "x")
    with store.write() as conn:
        conn.execute(update(Job).where(Job.id == ids[0]).values(status="failed"))
    missing = run_fa("retry", "999", "--db", db_url)
    assert missing.returncode == 2 and "no job with id 999" in missing.stderr and "Traceback" not in missing.stderr
    assert run_fa("cancel", "998", "--db", db_url).returncode == 2
    assert run_fa("cancel", "--where", "colour=red", "--db", db_url).returncode == 2
    with store.read() as conn:
        assert conn.execute(select(Job.status).where(Job.id == ids[0])).scalar() == "failed"  # nothing changed
    retried = run_fa("retry", "--failed", "--db", db_url)
    assert retried.returncode == 0 and "queued 1" in retried.stdout
    running = queue.claim(store, "w")
    cancelled = run_fa("cancel", "--where", "env=LunarLanderContinuous-v3", "--db", db_url)
    assert cancelled.returncode == 0 and "cancelled 2 queued" in cancelled.stdout and "asked 1 running" in cancelled.stdout
    assert queue.heartbeat(store, running, steps_done=1).cancel_requested
    status = run_fa("status", "--db", db_url, "--json")
    assert status.returncode == 0, status.stderr
    shown = json.loads(status.stdout)
    assert shown["totals"] == {"queued": 0, "running": 1, "done": 0, "failed": 0, "cancelled": 2}
    assert [(r["id"], r["lease_owner"]) for r in shown["running"]] == [(running.id, running.owner)]


def test_missing_driver_names_the_pip_command() -> None:
    result = run_fa("status", "--db", "mysql+mysqldb://root@127.0.0.1/test")
    assert result.returncode == 2 and "pip install" in result.stderr and "Traceback" not in result.stderr


def test_plan_estimates_from_measured_rates_where_attempts_finished(db_url: str) -> None:
    from fa_cli.config import MAX_EVAL_ENVS
    from fa_cli.planning.estimate import CostModel, fit_costs, fixed_costs, measured_rates

    store = open_store(db_url)
    plan_jobs(db_url, 2)
    job = queue.claim(store, "w")
    attempt = attempts.start_attempt(store, job, {"host": "h"})
    queue.record_progress(store, job, step=1024, checkpoint=b"c", metrics=[], final=True)
    attempts.end_attempt(store, attempt, outcome="done")
    with store.write() as conn:  # the attempt took 4 s, of which its start-up and envs are fixed costs
        conn.execute(update(Attempt).values(started_at=Attempt.ended_at - 4.0))
    costs, config = fixed_costs(LUNAR), job.config
    fixed = costs.start_up + costs.env_build * (config.n_envs + min(config.eval_episodes, MAX_EVAL_ENVS))
    rates = measured_rates(store)
    assert rates == {"LunarLanderContinuous-v3|mlp|0": pytest.approx(1024 / (4.0 - fixed))}  # env, arch, appended noisy dims
    mlp = PlannedJob.of(JobConfig(env_id="LunarLanderContinuous-v3", seed=7, timesteps=921_600, phase="p"))
    fa = PlannedJob.of(JobConfig(env_id="LunarLanderContinuous-v3", arch="frame_attention", seed=7, timesteps=921_600, phase="p"))
    result = queue.add_jobs(store, [mlp, fa], dry_run=True, fit=fit_costs(store))
    assert result.measured == {"LunarLanderContinuous-v3|mlp|0"}
    # mlp from the measured rate; frame_attention from its plan-time estimate, slowed as much as the
    # measured group ran slower than its own (about 290 against 6,000 steps/s): training and evaluations
    # at that rate, the fixed costs too.
    model = CostModel(fit_costs(store))
    assert model.job_cost(mlp.config).train == pytest.approx(921_600 / rates["LunarLanderContinuous-v3|mlp|0"])
    slow = rates["LunarLanderContinuous-v3|mlp|0"] / TRAIN_STEPS_PER_SECOND[LUNAR]
    assert model.job_cost(fa.config).total == pytest.approx(fa.cpu_hours * 3600 / slow)
    assert result.cpu_hours["p"] == pytest.approx((model.job_cost(mlp.config).total + model.job_cost(fa.config).total) / 3600)
    # Without measurements, the plan-time estimates as they are.
    assert queue.add_jobs(store, [mlp, fa], dry_run=True).cpu_hours["p"] == pytest.approx(mlp.cpu_hours + fa.cpu_hours)


def test_prune_keeps_the_kept_seeds_and_unfinished_jobs_checkpoints(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from fa_cli.cli import app

    url = f"sqlite:///{tmp_path / 'runs.sqlite'}"
    plan_jobs(url, 4)  # seeds 0..3
    store = open_store(url)
    blob = bytes(range(256)) * 4096  # 1 MB each
    for _ in range(3):  # seeds 0, 1, 2 finish
        job = queue.claim(store, "w")
        queue.record_progress(store, job, step=1024, checkpoint=blob, metrics=[], final=True)
    running = queue.claim(store, "w")  # seed 3 stays unfinished, with a checkpoint
    queue.record_progress(store, running, step=512, checkpoint=blob, metrics=[])

    def kept() -> list[tuple[int, bool]]:
        with store.read() as conn:
            return sorted(conn.execute(select(Job.seed, Checkpoint.final).join(Job, Job.id == Checkpoint.job_id)).all())

    runner = CliRunner()
    dry = runner.invoke(app, ["prune", "--db", url, "--dry-run"])
    assert dry.exit_code == 0 and "would drop 2 final checkpoint(s)" in dry.output
    assert kept() == [(0, True), (1, True), (2, True), (3, False)]  # a dry run changes nothing
    result = runner.invoke(app, ["prune", "--db", url, "--keep-seed", "0", "--keep-seed", "2"])
    assert result.exit_code == 0 and "dropped 1 final checkpoint(s)" in result.output, result.output
    assert kept() == [(0, True), (2, True), (3, False)]
    pruned = storage.prune_checkpoints(store, keep_seeds=[0])
    assert pruned.dropped == 1 and kept() == [(0, True), (3, False)]
    assert pruned.size_after < pruned.size_before  # VACUUM gave the space back to the file system
    store.dispose()


def test_prune_keep_where_keeps_only_the_conditions_named(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from fa_cli.cli import app

    url = f"sqlite:///{tmp_path / 'runs.sqlite'}"
    store = open_store(url)
    configs = [JobConfig(env_id="LunarLanderContinuous-v3", arch=arch, seed=0, timesteps=1024, phase="q")
               for arch in ("mlp", "frame_attention")]
    queue.add_jobs(store, [PlannedJob.of(c) for c in configs])
    for _ in configs:
        queue.record_progress(store, queue.claim(store, "w"), step=1024, checkpoint=b"c" * 1000, metrics=[], final=True)

    def kept_archs() -> list[str]:
        with store.read() as conn:
            return sorted(conn.execute(select(Job.arch).join(Checkpoint, Checkpoint.job_id == Job.id)).scalars())

    runner = CliRunner()
    bad = runner.invoke(app, ["prune", "--db", url, "--keep-where", "colour=red"])
    assert bad.exit_code == 2 and "--keep-where 'colour=red': unknown key" in bad.output and kept_archs() == ["frame_attention", "mlp"]
    # A real process at a narrow width (rich reads COLUMNS once, when the console is made): one line all the same.
    result = run_fa_process("prune", "--db", url, "--keep-where", "arch=frame_attention", env={"COLUMNS": "40"})
    assert result.returncode == 0 and "dropped 1 final" in result.stdout and "kept 1 (seeds 0 where arch=frame_attention)" in result.stdout
    assert len(result.stdout.strip().splitlines()) == 1, result.stdout
    assert kept_archs() == ["frame_attention"]
    store.dispose()


def test_a_planner_that_loses_a_race_inserts_nothing_twice_and_says_so(db_url: str) -> None:
    """add_jobs reads which keys exist, then writes; another planner commits the same keys in between."""
    import threading

    from sqlalchemy import create_engine

    planned = [PlannedJob.of(JobConfig(env_id="LunarLanderContinuous-v3", seed=i, timesteps=1024, phase="q")) for i in range(3)]
    store = open_store(db_url)
    rival = create_engine(db_url)
    with rival.connect() as conn:
        # The rival holds what a planner's write holds (SQLite's write lock, PostgreSQL's plan lock)
        # and has inserted two of the three jobs, not yet committed: our read cannot see them.
        if conn.dialect.name == "sqlite":
            conn.exec_driver_sql("BEGIN IMMEDIATE")
        else:
            conn.exec_driver_sql(f"SELECT pg_advisory_xact_lock({queue.PLAN_LOCK_KEY})")
        rows = [{**_row_for(job), "status": "queued"} for job in planned[:2]]
        conn.execute(Job.__table__.insert(), rows)
        outcome: list = []
        planner = threading.Thread(target=lambda: outcome.append(queue.add_jobs(store, planned)))
        planner.start()
        time.sleep(1.0)  # the planner reads (and misses the rival's rows) then waits for the lock; any order works
        conn.commit()
    planner.join(timeout=120)
    rival.dispose()
    result = outcome[0]
    assert (result.added["q"], result.existing["q"]) == (1, 2)
    with store.read() as conn:
        assert sorted(conn.execute(select(Job.seed)).scalars()) == [0, 1, 2]  # each once, no unique-key error


def _row_for(job: PlannedJob) -> dict:
    c = job.config
    return {"key": c.key, "phase": "rival", "env_id": c.env_id, "arch": c.arch, "condition": c.condition, "seed": c.seed,
            "frame_stack": c.frame_stack, "noise_type": c.noise.type, "noise_dims": c.noise.dims,
            "noise_mode": c.noise.mode, "config": c.to_dict(), "priority": 0, "timesteps": c.timesteps,
            "max_attempts": 3, "noisy_positions": []}
