"""run_job in this process, on real tiny PPO runs and real SQLite files: the RNG state a resume goes on
with, how soon a signal stops it, what the live display is fed, and the guard that keeps heartbeats
inside the lease."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
import torch
from rich.console import Console
from sqlalchemy import select
from typer.testing import CliRunner

from fa_cli import queue, records
from fa_cli.checkpoints import format as codec
from fa_cli.checkpoints import storage
from fa_cli.cli import app
from fa_cli.config import JobConfig
from fa_cli.planning.spec import PlannedJob
from fa_cli.states import JobStatus, Outcome
from fa_cli.db.engine import open_store
from fa_cli.db.models import Metric
from fa_cli.training.run import run_job
from fa_cli.training.callbacks import Progress, TrailingRate
from fa_cli.workers.loop import progress_fields
from fa_cli.cli.display import LiveDisplay

from conftest import job_row

torch.set_num_threads(1)

NO_HEARTBEAT = {"lease_seconds": 600.0, "heartbeat_seconds": 599.0}  # no heartbeat within these short runs


def tiny(phase: str, **overrides) -> JobConfig:
    """Rollouts of 2 envs x 64 steps; evals and checkpoints at 256 and 512."""
    fields = dict(env_id="LunarLanderContinuous-v3", n_envs=2, normalize=True, timesteps=512, eval_points=2,
                  eval_episodes=1, seed=3, phase=phase, ppo={"n_steps": 64, "batch_size": 64, "n_epochs": 2})
    return JobConfig(**{**fields, **overrides})


def assert_same_rng(a: dict, b: dict) -> None:
    assert a["python"] == b["python"]
    assert a["numpy"][0] == b["numpy"][0] and a["numpy"][2:] == b["numpy"][2:]
    np.testing.assert_array_equal(a["numpy"][1], b["numpy"][1])
    assert torch.equal(a["torch"], b["torch"])


def stored_checkpoint(store, job_id: int, step: int) -> codec.LoadedCheckpoint:
    blob, sha256 = storage.load_checkpoint(store, job_id, step)
    return codec.unpack_checkpoint(blob, sha256, job_id=job_id, step=step)


def same_tensors(a, b) -> bool:
    """Whether two nested dicts of tensors (model.get_parameters(): weights and Adam's state) are equal."""
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and torch.equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same_tensors(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(same_tensors(x, y) for x, y in zip(a, b))
    return a == b


def rows(store, job_id: int, kind: str) -> list[tuple[int, float, dict]]:
    with store.read() as conn:
        return [tuple(r) for r in conn.execute(
            select(Metric.timestep, Metric.value, Metric.data).where(Metric.job_id == job_id, Metric.kind == kind)
            .order_by(Metric.timestep, Metric.id))]


def test_a_resumed_job_goes_on_with_the_rng_state_of_an_uninterrupted_one(tmp_path: Path) -> None:
    """The same job in two databases: straight through in one; in the other cancelled at its first
    checkpoint (256), retried and resumed there. The resume starts fresh episodes (the simulator cannot
    be checkpointed), so its observations differ from then on; but how many random numbers PPO draws
    (actions, minibatch order) does not depend on them, so the global RNGs at the end must be the
    uninterrupted job's: they are only if the resume restored the checkpoint's states."""
    straight_db, resumed_db = (f"sqlite:///{tmp_path / name}.sqlite" for name in ("straight", "resumed"))
    straight_store, store = open_store(straight_db), open_store(resumed_db)
    for each in (straight_store, store):
        queue.add_jobs(each, [PlannedJob.of(tiny("rng"))])

    straight = queue.claim(straight_store, "test")
    at_256: list[codec.LoadedCheckpoint] = []  # a done job keeps its final checkpoint only: read it on the way

    def keep(step: int) -> None:
        if step == 256:
            at_256.append(stored_checkpoint(straight_store, straight.id, step))

    assert run_job(straight_store, straight, on_checkpoint=keep, **NO_HEARTBEAT) is Outcome.DONE

    first = queue.claim(store, "test")
    assert queue.cancel(store, [first.id]) == (0, 1)  # running: seen at its first checkpoint
    assert run_job(store, first, **NO_HEARTBEAT) is Outcome.CANCELLED
    assert storage.checkpoint_steps(store, first.id) == [256]
    stopped = stored_checkpoint(store, first.id, 256)
    # Up to the checkpoint the two are the same run: weights, Adam's state, counters, RNG states.
    assert_same_rng(stopped.rng, at_256[0].rng)
    assert stopped.state["ppo"] == at_256[0].state["ppo"]
    assert same_tensors(stopped.parameters, at_256[0].parameters)

    assert queue.retry(store, [first.id]) == 1
    resumed = queue.claim(store, "test")
    assert resumed.id == first.id and resumed.checkpoint_step == 256
    assert run_job(store, resumed, **NO_HEARTBEAT) is Outcome.DONE

    end_straight = stored_checkpoint(straight_store, straight.id, 512)
    end_resumed = stored_checkpoint(store, resumed.id, 512)
    assert_same_rng(end_resumed.rng, end_straight.rng)
    assert end_resumed.state["ppo"] == end_straight.state["ppo"]  # steps, updates, progress: the same budget
    # The eval at 256 and the training episodes up to it are one run's in both;
    assert rows(store, first.id, records.EVAL)[0] == rows(straight_store, straight.id, records.EVAL)[0]
    assert rows(store, first.id, records.EPISODES)[0] == rows(straight_store, straight.id, records.EPISODES)[0]
    # after the resume, fresh episodes (the env reseeded) train other weights: the RNGs matched on their own.
    assert not same_tensors(end_resumed.parameters["policy"], end_straight.parameters["policy"])
    for db in (straight_db, resumed_db):
        row = job_row(db, 1)
        assert (row.status, row.steps_done, row.attempts) == (JobStatus.DONE, 512, 1)
    straight_store.dispose()
    store.dispose()


def test_a_signal_stops_at_the_step_it_is_seen_and_checkpoints_that_rollouts_start(sqlite_url: str) -> None:
    """should_stop is asked once per vectorized step; the 100th (steps 199-200, in the rollout that
    began at 128) stops training there and then: no further step, no heartbeat, checkpoint at 128."""
    store = open_store(sqlite_url)
    queue.add_jobs(store, [PlannedJob.of(tiny("signal"))])
    job = queue.claim(store, "test")
    asked: list[int] = []

    def should_stop() -> bool:
        asked.append(len(asked) + 1)
        return len(asked) >= 100

    assert run_job(store, job, should_stop=should_stop, **NO_HEARTBEAT) is Outcome.RELEASED
    assert len(asked) == 100
    assert storage.checkpoint_steps(store, job.id) == [128]
    row = job_row(sqlite_url, job.id)
    assert (row.status, row.steps_done, row.checkpoint_step, row.attempts, row.lease_owner) == (JobStatus.QUEUED, 128, 128, 0, None)
    # Only what happened by the checkpoint is stored: the first rollout's episodes and its update.
    assert all(t <= 128 for r in rows(store, job.id, records.EPISODES) for t in r[2]["t"])
    assert [r[2]["t"] for r in rows(store, job.id, records.PPO)] == [[128]]
    store.dispose()


def test_the_live_display_gets_each_jobs_progress_from_heartbeats_and_checkpoints(sqlite_url: str) -> None:
    store = open_store(sqlite_url)
    queue.add_jobs(store, [PlannedJob.of(tiny("display"))])
    job = queue.claim(store, "test")
    reports: list[Progress] = []
    # A heartbeat due at every step (1 ms): the first step's comes after the model's build, on any machine.
    assert run_job(store, job, on_progress=reports.append, lease_seconds=60.0, heartbeat_seconds=0.001) is Outcome.DONE

    evals = {t: v for t, v, _ in rows(store, job.id, records.EVAL)}
    assert sorted(evals) == [256, 512]
    assert len(reports) > 2 and {(p.job_id, p.budget) for p in reports} == {(job.id, 512)}
    steps = [p.steps for p in reports]
    assert steps == sorted(steps) and 0 < steps[0] and steps[-1] == 512
    assert any(p.steps < 256 for p in reports)  # heartbeats report between checkpoints
    # steps/s once a heartbeat measured it, from the steps trained over the time between heartbeats
    assert all(p.steps_per_second is None or p.steps_per_second > 0 for p in reports)
    assert any(p.steps_per_second for p in reports)
    # the last eval return: none before the first eval, then the latest one's; on an eval's own step a
    # heartbeat comes before the eval and the report after its checkpoint with it, so either is right
    for p in reports:
        before = [evals[t] for t in sorted(evals) if t < p.steps]
        allowed = {before[-1] if before else None} | ({evals[p.steps]} if p.steps in evals else set())
        assert p.last_eval_return in allowed, (p, evals)
    assert reports[-1].last_eval_return == evals[512] == job_row(sqlite_url, job.id).last_eval_return
    store.dispose()

    # fa work's table shows them as the worker forwards them (fa_cli.workers.pool.progress_fields).
    out = io.StringIO()
    display = LiveDisplay(1, Console(file=out, width=200))
    display.apply({"worker": 0, "kind": "claimed", "job": job.id, "label": "LunarLander mlp", "attempt": 1,
                   "budget": 512, "resume": None})
    for p in reports:
        display.apply({"worker": 0, "kind": "progress", **progress_fields(p)})
        shown = io.StringIO()
        Console(file=shown, width=200).print(display.table())
        assert f"{p.steps:,}/512" in shown.getvalue()
        if p.last_eval_return is not None:
            assert f"{p.last_eval_return:.1f}" in shown.getvalue()
    assert display.rows[0]["steps"] == 512 and display.rows[0]["last_eval"] == evals[512]
    assert "0m00s" in shown.getvalue()  # nothing left: the ETA says so


def test_a_jobs_steps_per_second_spans_its_updates_not_just_the_last_heartbeat() -> None:
    # A job that trains 1,000 steps in a 10 s rollout, then updates for 30 s without a step: 25 steps/s.
    # Heartbeats every 10 s saw 100 steps/s in rollouts and 0 across an update; the trailing window
    # of 120 s here (300 in jobs) holds three whole cycles and says 25 once it is full.
    rate = TrailingRate(window=120.0)
    assert rate.add(0.0, 0) is None  # the first rollout starts
    seen, steps = [], 0
    for cycle in range(8):
        start = 40.0 * cycle
        for t in (start + 10.0, start + 20.0, start + 30.0, start + 40.0):
            steps += 1000 if t == start + 10.0 else 0
            seen.append((t, rate.add(t, steps)))
    late = [r for t, r in seen if t >= 120.0]
    assert all(abs(r - 25.0) <= 25.0 * 40 / 120 for r in late)  # within one cycle's share of the window
    assert [r for t, r in seen if t % 40 == 0 and t >= 120.0] == [pytest.approx(25.0)] * 6  # at 120, 160 ... 320
    assert len(rate.marks) <= 120 / 10 + 2  # marks older than the window are dropped


def one_line_error(result, *expected: str) -> str:
    assert result.exit_code == 2, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    for text in expected:
        assert text in lines[0], result.output
    return lines[0]


def test_a_heartbeat_not_shorter_than_the_lease_is_refused_before_anything_starts(tmp_path: Path) -> None:
    """A worker that renews its lease only after it lapsed would lose every job it trains; fa work and
    fa launch slurm refuse it in one line, before opening (or creating) the database."""
    runner = CliRunner()
    db = tmp_path / "runs.sqlite"
    for heartbeat in ("5", "7.5"):
        result = runner.invoke(app, ["work", "--db", str(db), "--lease-seconds", "5", "--heartbeat-seconds", heartbeat])
        one_line_error(result, f"--heartbeat-seconds ({float(heartbeat)}) must be shorter than --lease-seconds (5.0)")
        launched = runner.invoke(app, ["launch", "slurm", "--workers", "1", "--db", str(db), "--lease-seconds", "5",
                                       "--heartbeat-seconds", heartbeat, "--dir", str(tmp_path / "slurm"), "--dry-run"])
        one_line_error(launched, f"--heartbeat-seconds ({float(heartbeat):g}) must be shorter than --lease-seconds (5)")
    assert not db.exists() and not (tmp_path / "slurm").exists()
    # Just shorter passes the guard: an empty queue, one worker, and fa work exits 0.
    open_store(str(db)).dispose()
    result = runner.invoke(app, ["work", "--db", str(db), "--workers", "1", "--exit-when-empty",
                                 "--lease-seconds", "5", "--heartbeat-seconds", "4.9"])
    assert result.exit_code == 0, result.output
