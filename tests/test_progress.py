"""The whole queue's progress where a person watches: `fa status` (and --json), `fa work`'s
live display and log lines, and the ETA from measured rates."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import pytest
from rich.console import Console
from sqlalchemy import select, update

from fa_cli.architectures import ARCHITECTURES
from fa_cli.presets import TRAIN_STEPS_PER_SECOND
from fa_cli.watch.progress import eta_text, summarize
from fa_cli.config import JobConfig
from fa_cli.planning.estimate import ESTIMATED, MEASURED, RUNNING, CostModel, fit_costs, planned_rate
from fa_cli.attempts import start_attempt
from fa_cli.queue import claim, heartbeat
from fa_cli.db.engine import open_store
from fa_cli.db.models import Attempt, Job
from fa_cli.cli.display import LiveDisplay

from conftest import run_fa
from test_tensorboard import LUNAR, plan


# --- the queue's progress ---------------------------------------------------------------------


@pytest.mark.slow  # a real fa work process trains a job
def test_status_and_work_show_the_whole_queue_with_an_eta_from_measured_rates(tmp_path: Path, sqlite_url: str) -> None:
    db = sqlite_url
    plan(tmp_path, db, seeds="[0, 1, 2]")  # three 512-step jobs
    assert run_fa("cancel", "--where", "seed=2", "--db", db).returncode == 0
    worked = run_fa("work", "--db", db, "--workers", "1", "--max-jobs", "1")
    assert worked.returncode == 0, worked.stdout + worked.stderr
    # Not a terminal: after each job, one line on the whole queue.
    assert "queue: 1/2 done, 0 running, 1 queued, 0 failed, 1 cancelled not counted; steps 512/1.0k (50.0%)" in worked.stdout

    status = run_fa("status", "--db", db, "--json")
    assert status.returncode == 0, status.stderr
    progress = json.loads(status.stdout)["progress"]
    rate = progress["rates"][f"{LUNAR}|mlp|0"]  # env, arch, appended noisy dims
    assert progress["rate_sources"] == {f"{LUNAR}|mlp|0": MEASURED} and rate > 0
    assert {k: progress[k] for k in ("total", "done", "running", "queued", "failed", "cancelled", "steps_done",
                                     "steps_total", "workers", "eta_seconds", "fraction")} == {
        "total": 2, "done": 1, "running": 0, "queued": 1, "failed": 0, "cancelled": 1, "steps_done": 512,
        "steps_total": 1024, "workers": 0, "eta_seconds": None, "fraction": 0.5}
    # The queued job's cost under the model fitted to this database (fa_cli/planning/estimate.py):
    # its 512 steps at the measured rate, plus its start-up, envs, evaluations and checkpoints.
    store = open_store(db, create=False)
    with store.read() as conn:
        queued = JobConfig.from_dict(conn.execute(select(Job.config).where(Job.status == "queued")).scalar_one())
    expected = CostModel(fit_costs(store)).job_cost(queued)
    store.dispose()
    assert expected.train == pytest.approx(512 / rate, rel=1e-3) and expected.fixed > 0  # the JSON rounds the rate
    assert progress["work_seconds"] == pytest.approx(expected.total, abs=0.1)
    # The rate is the finished attempt's training rate, net of its fixed costs and evaluations
    # (fit_costs): above its steps over its whole time, claim to end.
    with open_store(db, create=False).read() as conn:
        attempt = conn.execute(select(Attempt)).one()
    assert rate > 512 / (attempt.ended_at - attempt.started_at)
    shown = run_fa("status", "--db", db)
    # Piped: plain text, the queue in one line.
    assert ("queue: 1/2 done, 0 running, 1 queued, 0 failed, 1 cancelled not counted; steps 512/1.0k (50.0%); "
            "ETA: no live worker") in shown.stdout

    # fa work's live display: the same numbers, running jobs' steps from the workers' events.
    console = Console(width=160, record=True, force_terminal=False)
    display = LiveDisplay(2, console, db_url=db)
    display.apply({"kind": "claimed", "worker": 0, "job": 2, "label": "Lunar mlp s1", "attempt": 1, "resume": None,
                   "budget": 512})
    display.apply({"kind": "progress", "worker": 0, "job": 2, "steps": 256, "rate": 1000.0, "last_eval": None})
    console.print(display.renderable())
    text = console.export_text()
    assert "75.0% of 1.0k steps" in text and "(2 workers)" in text
    live = display.queue_progress(refresh=True)
    assert live.steps_done == 768 and live.workers == 2
    # One job left, no faster with two workers: its 256 steps, its last evaluation and checkpoint.
    assert 256 / rate < live.eta_seconds < 256 / rate + 10

    # A worker that trains slower than the finished attempt did (another machine, more load): once its
    # attempt has run PACE_MIN_SECONDS, its pace scales the finished rate, and the ETA gives the rest of
    # the job at that pace.
    store = open_store(db)
    job = claim(store, "slow-host/1")
    start_attempt(store, job, provenance={})
    heartbeat(store, job, steps_done=256, steps_per_second=1000.0)  # a heartbeat's 10 s window can flatter
    with store.write() as conn:
        conn.execute(update(Attempt).where(Attempt.ended_at.is_(None)).values(started_at=Attempt.started_at - 600))
    progress = json.loads(run_fa("status", "--db", db, "--json").stdout)["progress"]
    pace = (256 / 600) / rate
    assert progress["pace"] == pytest.approx(pace, rel=0.02) and progress["workers"] == 1
    assert progress["rates"][f"{LUNAR}|mlp|0"] == pytest.approx(256 / 600, rel=0.02)
    # The rest of the job: its 256 steps as long as the first 256 took, and its last evaluation at that pace too.
    assert 600 * 0.98 < progress["eta_seconds"] < 600 * 3
    assert f"(1 worker, at {pace:.2f}x the finished jobs' pace)" in run_fa("status", "--db", db).stdout


def test_eta_spreads_work_over_workers_and_falls_back_to_running_rates_then_estimates() -> None:
    def job(i, env, arch, status, budget, steps=0, rate=None, dims=0):
        return SimpleNamespace(id=i, env_id=env, arch=arch, status=status, timesteps=budget, steps_done=steps,
                               steps_per_second=rate, noise_dims=dims, noise_mode="append")

    jobs = [
        job(1, LUNAR, "mlp", "done", 1000, 1000),
        job(2, LUNAR, "mlp", "queued", 1000),
        job(3, LUNAR, "mlp", "queued", 1000),
        job(4, LUNAR, "frame_attention", "running", 1000, 500, rate=50.0, dims=20),
        job(5, "AntBulletEnv-v0", "mlp", "queued", 930),
        job(6, LUNAR, "mlp", "failed", 1000, 100),
        job(7, LUNAR, "mlp", "cancelled", 1000),
        job(8, LUNAR, "frame_attention", "queued", 1000, dims=100),
    ]
    p = summarize(jobs, {f"{LUNAR}|mlp|0": 100.0}, workers=2, live_steps={4: 600})
    assert (p.total, p.done, p.running, p.queued, p.failed, p.cancelled) == (7, 1, 1, 4, 1, 1)
    assert (p.steps_done, p.steps_total) == (1000 + 600 + 100, 6930)
    assert p.rate_sources == {f"{LUNAR}|mlp|0": MEASURED, f"{LUNAR}|frame_attention|20": RUNNING,
                              "AntBulletEnv-v0|mlp|0": ESTIMATED, f"{LUNAR}|frame_attention|100": ESTIMATED}
    # Ant mlp has no measurement: its plan-time rate, slowed as much as mlp's measured group ran slower
    # than its own plan-time rate.
    lunar, ant = TRAIN_STEPS_PER_SECOND[LUNAR], TRAIN_STEPS_PER_SECOND["AntBulletEnv-v0"]
    ant_rate = ant * 100 / lunar
    assert p.rates["AntBulletEnv-v0|mlp|0"] == pytest.approx(ant_rate) and p.estimated
    # Frame Attention at 100 noisy dims (108 tokens): its plan-time rate at those tokens, slowed as the
    # arch's running group at 20 (28 tokens) ran against its own.
    fa = ARCHITECTURES["frame_attention"]
    wide_rate = lunar / fa.relative_cost(108) * 50.0 / (lunar / fa.relative_cost(28))
    assert p.rates[f"{LUNAR}|frame_attention|100"] == pytest.approx(wide_rate) and wide_rate < 50.0 / 3
    # 2 x 10 s of mlp + 400 / 50 = 8 s of attention + the Ant job + the wide one, over 2 workers
    work = 20 + 8 + 930 / ant_rate + 1000 / wide_rate
    assert p.work_seconds == pytest.approx(work)
    assert p.eta_seconds == pytest.approx(max(work / 2, 1000 / wide_rate))
    # A running job's open attempt rate (given once it has trained long enough) replaces its heartbeat's,
    # and where its group has finished attempts too, the ratio scales every finished rate.
    paced = summarize(jobs + [job(9, LUNAR, "mlp", "running", 1000, 500, rate=80.0)], {f"{LUNAR}|mlp|0": 100.0},
                      workers=2, live_steps={}, attempt_paces={4: 40.0, 9: 50.0})
    assert paced.pace == pytest.approx(0.5)  # job 9: 50 against mlp's finished 100; job 4's group has none
    assert paced.rates[f"{LUNAR}|mlp|0"] == pytest.approx(50.0) and paced.rates[f"{LUNAR}|frame_attention|20"] == 40.0
    assert p.pace is None and "pace" not in eta_text(p)
    # Only a group that nothing finished in runs: the pace through the plan-time rates (job 4 at 40 where
    # frame_attention|20 plans some rate, against mlp's 100 over its own plan-time rate).
    fa20, mlp0 = planned_rate(f"{LUNAR}|frame_attention|20"), planned_rate(f"{LUNAR}|mlp|0")
    new_arch = summarize(jobs, {f"{LUNAR}|mlp|0": 100.0}, workers=2, live_steps={}, attempt_paces={4: 40.0})
    assert new_arch.pace == pytest.approx((40.0 / fa20) / (100.0 / mlp0))
    assert new_arch.rates[f"{LUNAR}|mlp|0"] == pytest.approx(100.0 * new_arch.pace)
    # A third arch, never run: its plan-time rate at the running group's speed (this machine now), not
    # at the median over the finished groups too (which may have run elsewhere).
    hard = f"{LUNAR}|hard_gated_attention|20"
    with_new = summarize(jobs + [job(10, LUNAR, "hard_gated_attention", "queued", 1000, dims=20)],
                         {f"{LUNAR}|mlp|0": 100.0}, workers=2, live_steps={}, attempt_paces={4: 40.0})
    assert with_new.rate_sources[hard] == ESTIMATED
    assert with_new.rates[hard] == pytest.approx(planned_rate(hard) * 40.0 / fa20)
    assert "(2 workers, at 0.50x the finished jobs' pace, some rates estimated)" in eta_text(paced)
    # Never shorter than the longest job left.
    assert summarize(jobs[:3], {f"{LUNAR}|mlp|0": 100.0}, workers=8, live_steps={}).eta_seconds == 10
    assert summarize(jobs, {}, workers=0, live_steps={}).eta_seconds is None
