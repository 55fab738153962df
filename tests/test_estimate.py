"""The cost model (fa_cli.planning.estimate): fixed costs, evaluations and the engine in the plan and
the ETA, refitted from a database with --rates-from, against what real runs measured."""

from __future__ import annotations

import hashlib
import resource
import shutil
from pathlib import Path
from types import SimpleNamespace

import pytest
from sqlalchemy import func, select

import fa_cli
from fa_cli.config import JobConfig
from fa_cli.db.engine import open_store
from fa_cli.db.models import Attempt
from fa_cli.planning.estimate import (
    CostFit,
    CostModel,
    fit_costs,
    fixed_costs,
    grouped_speedup,
    planned_cpu_hours,
    planned_steps_per_second,
)
from fa_cli.presets import ANT, LUNAR
from fa_cli.watch.progress import summarize

from conftest import REPO, run_fa, run_fa_process

LUNARLANDER_DB = REPO / "results" / "lunarlander.sqlite"
# The paper's conditions that results/lunarlander.sqlite ran (its 126 jobs; the controls came later).
LUNARLANDER_RUN = ["env=LunarLanderContinuous-v3", "phase=clean", "phase=stack-sweep", "phase=noise", "phase=ablation",
                   "phase=ramp-additive"]


def smoke_job(env_id: str, arch: str = "mlp") -> JobConfig:
    """A job shaped as jobs/smoke.toml's: 4096 steps, 4 envs, 2 evaluations of 2 episodes."""
    return JobConfig(env_id=env_id, arch=arch, frame_stack=2, timesteps=4096, n_envs=4, eval_points=2, eval_episodes=2,
                     ppo={"n_steps": 256}, phase="smoke")


def test_a_jobs_plan_time_cost_counts_start_up_envs_evaluations_and_checkpoints() -> None:
    config = smoke_job(ANT)
    costs = fixed_costs(ANT)
    cost = CostModel().job_cost(config)
    rate = planned_steps_per_second(ANT, "mlp", 28)
    assert cost.train == pytest.approx(4096 / rate)
    # 2 eval points of 2 episodes of (at plan time) 1000 steps, each eval step costing `eval_step` training steps
    assert cost.evaluation == pytest.approx(2 * 2 * costs.eval_episode_steps * costs.eval_step / rate)
    assert cost.fixed == pytest.approx(costs.start_up + costs.env_build * (4 + 2) + 2 * costs.checkpoint)
    assert planned_cpu_hours(config) == pytest.approx(cost.total / 3600)
    assert cost.total > 1.5 * cost.train  # a tiny Ant job is mostly not its training
    # A million-step job is its training: the fixed costs are a rounding error there.
    paper = JobConfig(env_id=LUNAR, timesteps=1_000_000, phase="p")
    big = CostModel().job_cost(paper)
    assert big.fixed + big.evaluation < 0.05 * big.total


def test_what_is_left_of_a_running_job_and_the_grouped_engine() -> None:
    config = JobConfig(env_id=LUNAR, timesteps=1_000_000, phase="p", engine="grouped")
    model = CostModel()
    fresh = model.job_cost(config, engine="sb3")
    half = model.job_cost(config, engine="sb3", steps_done=500_000, started=True)
    assert half.train == pytest.approx(fresh.train / 2)
    assert half.evaluation == pytest.approx(fresh.evaluation * len([s for s in config.eval_steps() if s > 500_000])
                                            / len(config.eval_steps()))
    assert half.fixed < fresh.fixed  # no start-up, no envs to build: they are paid
    grouped = model.job_cost(config, group_size=3)  # the config's own engine
    assert grouped.train == pytest.approx(fresh.train / grouped_speedup(LUNAR, "mlp"))
    assert grouped.evaluation == pytest.approx(fresh.evaluation)  # each job evaluates on its own
    costs = fixed_costs(LUNAR)
    assert fresh.fixed - grouped.fixed == pytest.approx(costs.start_up * 2 / 3)  # one start-up for 3 seeds


def test_the_eta_costs_each_job_under_its_engine() -> None:
    def row(i: int, engine: str) -> SimpleNamespace:
        config = JobConfig(env_id=LUNAR, seed=i, timesteps=1_000_000, phase="p", engine=engine)
        return SimpleNamespace(id=i, env_id=LUNAR, arch="mlp", status="queued", timesteps=1_000_000, steps_done=0,
                               steps_per_second=None, noise_dims=0, noise_mode="append", config=config.to_dict())

    rates = {f"{LUNAR}|mlp|0": 1000.0}
    sb3 = summarize([row(i, "sb3") for i in range(3)], rates, workers=1, live_steps={})
    grouped = summarize([row(i, "grouped") for i in range(3)], rates, workers=1, live_steps={})
    one = CostModel(CostFit(rates, {})).job_cost(JobConfig(env_id=LUNAR, timesteps=1_000_000, phase="p"))
    assert sb3.work_seconds == pytest.approx(3 * one.total)  # evaluations and fixed costs included
    assert sb3.work_seconds > 3 * 1_000_000 / 1000.0
    assert grouped.work_seconds < sb3.work_seconds - 3 * one.train * (1 - 1 / grouped_speedup(LUNAR, "mlp")) + 1.0


def test_plan_dry_run_shows_the_cpu_hours_under_each_engine(tmp_path: Path) -> None:
    result = run_fa("plan", str(REPO / "jobs" / "smoke.toml"), "--dry-run", "--db", str(tmp_path / "none.sqlite"))
    assert result.returncode == 0, result.stderr
    line = [x for x in result.stdout.splitlines() if x.startswith("CPU-hours with every job on engine")]
    assert line and "sb3: " in line[0] and "grouped: " in line[0], result.stdout
    total = [x for x in result.stdout.splitlines() if "total" in x][0]
    assert "0.00" not in total.split("│")[-2]  # a smoke plan is minutes, shown in hundredths of an hour, not 0.0


def test_rates_from_the_lunarlander_run_estimate_its_worker_hours_within_25_percent(tmp_path: Path) -> None:
    before = hashlib.sha256(LUNARLANDER_DB.read_bytes()).hexdigest()
    copy = tmp_path / "lunarlander.sqlite"
    shutil.copy(LUNARLANDER_DB, copy)
    plan = fa_cli.plan(REPO / "jobs" / "paper.toml", str(tmp_path / "none.sqlite"), dry_run=True,
                       only=LUNARLANDER_RUN, rates_from=str(copy))
    with open_store(str(copy), create=False).read() as conn:
        worker_seconds = conn.execute(select(func.sum(Attempt.ended_at - Attempt.started_at))
                                      .where(Attempt.ended_at.is_not(None))).scalar_one()
    estimate, measured = sum(plan.result.cpu_hours.values()), worker_seconds / 3600
    assert sum(plan.result.added.values()) == 126 and plan.result.measured
    assert abs(estimate / measured - 1) <= 0.25, (estimate, measured)
    fit = fit_costs(open_store(str(copy), create=False))
    assert 250 < fit.eval_episode_steps[LUNAR] < 400  # the stored eval episodes' mean length
    assert hashlib.sha256(LUNARLANDER_DB.read_bytes()).hexdigest() == before


@pytest.mark.slow  # trains the 16 smoke jobs (a few minutes on two busy cores)
def test_the_smoke_curriculums_estimate_is_within_2x_of_what_it_took(tmp_path: Path) -> None:
    """Measured by training the smoke curriculum for real. Each worker is one process on one core, so
    on quiet cores its worker-hours are its CPU-hours; on shared cores the attempts' wall time also counts
    the time other processes held the core, so the comparison is with the workers' CPU time."""
    spec, db = REPO / "jobs" / "smoke.toml", tmp_path / "runs.sqlite"
    estimate = sum(fa_cli.plan(spec, str(tmp_path / "none.sqlite"), dry_run=True).result.cpu_hours.values())
    assert run_fa("plan", str(spec), "--db", str(db)).returncode == 0
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    work = run_fa_process("work", "--db", str(db), "--exit-when-empty", "--workers", "2", cwd=tmp_path, timeout=1800)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    assert work.returncode == 0, work.stderr[-2000:]
    cpu_hours = (after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime) / 3600
    with open_store(str(db), create=False).read() as conn:
        worker_hours = conn.execute(select(func.sum(Attempt.ended_at - Attempt.started_at))).scalar_one() / 3600
    print(f"smoke: estimate {estimate:.4f} h, workers' CPU {cpu_hours:.4f} h, attempts' wall {worker_hours:.4f} h")
    assert 0.5 <= estimate / cpu_hours <= 2.0, (estimate, cpu_hours, worker_hours)
