"""`fa launch slurm`, `fa launch cancel` and `fa logs` against a real Slurm (tests/slurm_cluster.py).

The cluster is one node (this machine, 2 CPUs) with slurmctld and slurmd started
here as root; tests that need it are skipped, with the reason, only where it
cannot be installed or started. Workers are real PPO runs on the local PostgreSQL.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy import select, update

from fa_cli.workers.slurm import SlurmOptions, check_reachable, parse_slurm_time, render_script
from fa_cli.errors import LaunchError
from fa_cli.host import parse_owner
from fa_cli.db.engine import open_store
from fa_cli.db.models import Attempt, Job, Metric

from conftest import run_fa, wait_for, write_spec
from slurm_cluster import LocalSlurm, SlurmUnavailable

pytestmark = pytest.mark.slow  # a real single-node Slurm


# --- without Slurm ---------------------------------------------------------------------


def test_slurm_time_formats() -> None:
    assert parse_slurm_time("30") == 1800
    assert parse_slurm_time("30:15") == 1815
    assert parse_slurm_time("04:00:00") == 4 * 3600
    assert parse_slurm_time("1-12") == 36 * 3600
    assert parse_slurm_time("2-00:30:00") == 48 * 3600 + 1800
    with pytest.raises(LaunchError, match="not a Slurm time"):
        parse_slurm_time("4h")


def test_owner_string_round_trip(monkeypatch: pytest.MonkeyPatch) -> None:
    from fa_cli.host import worker_owner

    for name in ("SLURM_JOB_ID", "SLURM_ARRAY_JOB_ID", "SLURM_ARRAY_TASK_ID"):
        monkeypatch.delenv(name, raising=False)
    assert parse_owner(worker_owner())["slurm_job"] is None
    monkeypatch.setenv("SLURM_JOB_ID", "5008")
    monkeypatch.setenv("SLURM_ARRAY_JOB_ID", "5001")
    monkeypatch.setenv("SLURM_ARRAY_TASK_ID", "7")
    owner = parse_owner(worker_owner())
    assert (owner["slurm_job"], owner["array_task"], owner["pid"]) == ("5001", "7", os.getpid())


def test_script_asks_for_the_signal_requeue_and_appending_logs(tmp_path: Path) -> None:
    options = SlurmOptions(workers=64, partition="cpu", time="04:00:00", mem="4G", account="lab", qos="normal",
                           max_parallel=32)
    text = render_script(options, "postgresql+psycopg://fa@db.cluster/fa", directory=tmp_path, python="/venv/bin/python",
                         name="fa-x", secret_url=False)
    for line in ("#SBATCH --array=0-63%32", "#SBATCH --signal=B:USR2@180", "#SBATCH --requeue", "#SBATCH --open-mode=append",
                 "#SBATCH --partition=cpu", "#SBATCH --time=04:00:00", "#SBATCH --mem=4G", "#SBATCH --account=lab",
                 "#SBATCH --qos=normal", f"#SBATCH --output={tmp_path}/logs/fa-%A_%a.out"):
        assert line in text.splitlines()
    assert text.splitlines()[-1].startswith("exec /venv/bin/python -m fa_cli.cli slurm-task") and "--requeue" in text
    secret = render_script(options, "postgresql+psycopg://fa:hunter2@db/fa", directory=tmp_path, python="p", name="n",
                           secret_url=True)
    assert "hunter2" not in secret and "FA_DB:?" in secret


def test_hostile_values_never_run_from_the_script(tmp_path: Path) -> None:
    """A database path or directory holding shell syntax stays data; a newline in a value is refused."""
    hostile = tmp_path / "$(touch PWNED)`touch PWNED2`\"'x"
    url = f"sqlite:///{hostile}/runs.sqlite"
    text = render_script(SlurmOptions(workers=2), url, directory=tmp_path / "d", python=sys.executable,
                         name="fa-x", secret_url=False)
    script = tmp_path / "s.sbatch"
    script.write_text(text)
    assert subprocess.run(["bash", "-n", str(script)]).returncode == 0
    # Source every line but the exec, as the task's shell would, from an empty directory.
    env_lines = tmp_path / "env.sh"
    env_lines.write_text("\n".join(line for line in text.splitlines() if not line.startswith("exec ")) + "\n")
    work = tmp_path / "cwd"
    work.mkdir()
    shown = subprocess.run(["bash", "-c", f'. {env_lines} && printf "%s\\n%s" "$FA_DB" "$FA_SLURM_LOG"'], cwd=work,
                           env={"PATH": os.environ["PATH"], "SLURM_ARRAY_JOB_ID": "7", "SLURM_ARRAY_TASK_ID": "1"},
                           capture_output=True, text=True, check=True).stdout.splitlines()
    assert not list(work.iterdir()) and not list(tmp_path.glob("PWNED*"))
    assert shown == [url, f"{tmp_path}/d/logs/fa-7_1.out"]
    # A FA_DB in the submitting environment still wins over the written one.
    chosen = subprocess.run(["bash", "-c", f'. {env_lines} && printf %s "$FA_DB"'], cwd=work,
                            env={"PATH": os.environ["PATH"], "FA_DB": "sqlite:////elsewhere.sqlite",
                                 "SLURM_ARRAY_JOB_ID": "7", "SLURM_ARRAY_TASK_ID": "1"},
                            capture_output=True, text=True, check=True).stdout
    assert chosen == "sqlite:////elsewhere.sqlite"
    for field in ("partition", "account", "mem", "qos", "nodelist", "time"):
        with pytest.raises(LaunchError, match=f"--{field} .* is not a Slurm value"):
            render_script(SlurmOptions(workers=1, **{field: "cpu\ntouch PWNED"}), url, directory=tmp_path,
                          python="p", name="n", secret_url=False)
    for directory in ("a\nb", "d$(touch PWNED)"):
        with pytest.raises(LaunchError, match="--dir .* is not a Slurm value"):
            render_script(SlurmOptions(workers=1), url, directory=tmp_path / directory, python="p", name="n",
                          secret_url=False)
    with pytest.raises(LaunchError, match="newline or control character"):
        render_script(SlurmOptions(workers=1, extra=("--gres=gpu:1\ntouch PWNED",)), url, directory=tmp_path,
                      python="p", name="n", secret_url=False)


def test_databases_the_nodes_cannot_share_are_refused() -> None:
    with pytest.raises(LaunchError, match="SQLite cannot be shared by tasks on more than one node"):
        check_reachable("sqlite:////scratch/runs.sqlite", 2)
    with pytest.raises(LaunchError, match="cannot reach it"):
        check_reachable("postgresql+psycopg://postgres@127.0.0.1:5432/fa", 2)
    check_reachable("sqlite:////scratch/runs.sqlite", 1)
    check_reachable("postgresql+psycopg://fa@db.cluster:5432/fa", 8)


def test_fa_work_treats_sigusr2_like_sigterm(tmp_path: Path, sqlite_url: str) -> None:
    """Under someone's own sbatch script with --signal=USR2, `fa work` checkpoints and releases too."""
    from conftest import FA, REPO

    path = write_spec(tmp_path / "spec.toml", timesteps=65536)
    path.write_text(path.read_text().replace("eval_points = 2", "eval_points = 32"))  # a checkpoint every 2048 steps
    assert run_fa("plan", str(path), "--db", sqlite_url).returncode == 0
    worker = subprocess.Popen([*FA, "work", "--db", sqlite_url, "--workers", "1"], cwd=REPO, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        wait_for(lambda: (jobs(sqlite_url)[0].checkpoint_step or 0) >= 2048, what="the first checkpoint")
        os.kill(worker.pid, signal.SIGUSR2)
        out, _ = worker.communicate(timeout=120)
    finally:
        if worker.poll() is None:
            os.killpg(worker.pid, signal.SIGKILL)
            worker.wait()
    assert worker.returncode == 0, out
    job = jobs(sqlite_url)[0]
    assert job.status == "queued" and job.lease_owner is None and job.checkpoint_step >= 2048 and job.attempts == 0
    assert [a.outcome for a in attempts(sqlite_url, 1)] == ["released"]


# --- against the real Slurm -------------------------------------------------------------


@pytest.fixture(scope="module")
def slurm() -> Iterator[LocalSlurm]:
    cluster = LocalSlurm()
    try:
        cluster.start()
    except SlurmUnavailable as exc:
        pytest.skip(f"no Slurm here: {exc}")
    try:
        yield cluster
    finally:
        cluster.stop()


def fa(slurm: LocalSlurm, *args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return run_fa(*args, cwd=cwd, env={"SLURM_CONF": str(slurm.conf)})


def squeue(slurm: LocalSlurm, array: str) -> list[tuple[str, str]]:
    done = subprocess.run(["squeue", "-h", "--array", "-j", array, "-o", "%i|%T"], capture_output=True, text=True,
                          env=slurm.env)
    if done.returncode != 0 and "Invalid job id" not in done.stderr:  # no answer is not an empty queue
        return [("?", f"squeue failed: {done.stderr.strip()}")]
    return [tuple(line.split("|")) for line in done.stdout.split()]




def plan(tmp_path: Path, db: str, slurm: LocalSlurm, *, eval_points: int = 2, seeds: int = 1, **spec) -> None:
    path = write_spec(tmp_path / "spec.toml", **spec)
    path.write_text(path.read_text().replace("eval_points = 2", f"eval_points = {eval_points}")
                    .replace("seeds = [0]", f"seeds = {list(range(seeds))}"))
    result = fa(slurm, "plan", str(path), "--db", db)
    assert result.returncode == 0, result.stderr


def launch(slurm: LocalSlurm, tmp_path: Path, db: str, *args: str) -> str:
    result = fa(slurm, "launch", "slurm", "--db", db, "--dir", str(tmp_path / "slurm"), *args)
    assert result.returncode == 0, result.stdout + result.stderr
    first = result.stdout.split()
    return first[first.index("job") + 1].rstrip(":")


def jobs(db: str) -> list:
    with open_store(db, create=False).read() as conn:
        return conn.execute(select(Job).order_by(Job.id)).all()


def attempts(db: str, job_id: int | None = None) -> list:
    query = select(Attempt.__table__).order_by(Attempt.id)
    if job_id is not None:
        query = query.where(Attempt.job_id == job_id)
    with open_store(db, create=False).read() as conn:
        return conn.execute(query).all()


def test_launch_drains_the_queue_each_job_exactly_once(tmp_path: Path, pg_url: str, slurm: LocalSlurm) -> None:
    plan(tmp_path, pg_url, slurm, arch='["mlp", "frame_attention"]', stack=2, seeds=2)
    assert len(jobs(pg_url)) == 4
    submitted = time.time()
    array = launch(slurm, tmp_path, pg_url, "--workers", "2", "--time", "00:20:00")
    wait_for(lambda: not squeue(slurm, array), what="the array's tasks to finish")
    done = jobs(pg_url)
    assert [(j.status, j.steps_done, j.attempts) for j in done] == [("done", 512, 1)] * 4
    records = attempts(pg_url)
    assert sorted(r.job_id for r in records) == [1, 2, 3, 4]  # one attempt per job: none ran twice
    assert all(r.outcome == "done" for r in records)
    tasks = {parse_owner(r.owner)["array_task"] for r in records}
    assert {parse_owner(r.owner)["slurm_job"] for r in records} == {array} and tasks <= {"0", "1"}
    for r in records:
        info = r.provenance["slurm"]
        assert info["array_job_id"] == array and info["node"] == slurm.host
        assert Path(info["log"]).exists() and f"job {r.job_id} done" in Path(info["log"]).read_text()
    with open_store(pg_url, create=False).read() as conn:  # every eval point once per job
        evals = conn.execute(select(Metric.job_id, Metric.timestep).where(Metric.kind == "eval")).all()
    assert sorted(evals) == sorted((j, t) for j in range(1, 5) for t in (256, 512))
    first_claim = min(j.started_at for j in done)  # the claim's time, by the database's (this machine's) clock
    print(f"launch-to-first-claim latency on the local Slurm: {first_claim - submitted:.1f}s "
          f"(load {Path('/proc/loadavg').read_text().split()[:3]})")


def test_time_limit_signal_releases_with_a_checkpoint_and_another_task_finishes(
    tmp_path: Path, pg_url: str, slurm: LocalSlurm
) -> None:
    # Two jobs of the same speed (seeds 0 and 1), rollouts of 256 steps, eval points (checkpoints) every 2048
    # steps: the other task is still busy when job 1 is released, so it is there to take it over.
    plan(tmp_path, pg_url, slurm, eval_points=8, seeds=2, timesteps=16384)
    array = launch(slurm, tmp_path, pg_url, "--workers", "2")
    wait_for(lambda: (jobs(pg_url)[0].checkpoint_step or 0) >= 2048, what="job 1's first checkpoint")
    holder = parse_owner(jobs(pg_url)[0].lease_owner)
    task = f"{array}_{holder['array_task']}"
    # What Slurm does --signal seconds before the time limit: SIGUSR2 to the batch step.
    signalled = subprocess.run(["scancel", "--batch", "--signal=USR2", task], capture_output=True, text=True, env=slurm.env)
    assert signalled.returncode == 0, signalled.stderr
    # Meanwhile fa status names the other task and its node as job 2's holder.
    other = parse_owner(jobs(pg_url)[1].lease_owner)
    assert other["array_task"] != holder["array_task"]
    status = json.loads(fa(slurm, "status", "--db", pg_url, "--json").stdout)
    shown = {r["id"]: r["slurm"] for r in status["running"]}
    assert shown.get(2) == {"job": array, "array_task": other["array_task"], "node": slurm.host}, (
        status, [(j.id, j.status, j.steps_done, j.lease_owner) for j in jobs(pg_url)], attempts(pg_url))
    table = fa(slurm, "status", "--db", pg_url)
    assert f"{array}_{other['array_task']} @ {slurm.host}" in " ".join(table.stdout.split())
    wait_for(lambda: any(a.outcome == "released" for a in attempts(pg_url, 1)), what="job 1 to be released")
    released = [a for a in attempts(pg_url, 1) if a.outcome == "released"][0]
    assert released.end_step >= 2048 and released.end_step % 256 == 0  # a checkpoint at a whole rollout
    # The signalled task requeued itself (Slurm holds a requeued job back ~2 minutes) ...
    wait_for(lambda: dict(squeue(slurm, array)).get(task) == "PENDING", timeout=60, what="the task to be requeued")
    # ... and the other task, after its own job, takes job 1 over from the checkpoint and ends it at its budget.
    wait_for(lambda: jobs(pg_url)[0].status == "done", what="job 1 to finish")
    finished = attempts(pg_url, 1)
    assert [a.outcome for a in finished] == ["released", "done"]
    assert finished[1].start_step == released.end_step and finished[1].end_step == 16384
    assert parse_owner(finished[1].owner)["array_task"] == other["array_task"]
    job = jobs(pg_url)[0]
    assert job.steps_done == job.timesteps == 16384 and job.attempts == 1  # the released attempt is not counted
    with open_store(pg_url, create=False).read() as conn:
        steps = conn.execute(select(Metric.timestep).where(Metric.job_id == 1, Metric.kind == "eval")
                             .order_by(Metric.id)).scalars().all()
    assert steps == list(range(2048, 16384 + 1, 2048))
    log = Path(released.provenance["slurm"]["log"]).read_text()
    assert "stopped by SIGUSR2" in log and "requeueing Slurm job" in log
    # The requeued task would find nothing to do; fa launch cancel removes it while it waits.
    cancelled = fa(slurm, "launch", "cancel", "--db", pg_url)
    assert cancelled.returncode == 0 and "removed 1 pending task(s)" in cancelled.stdout, cancelled.stdout + cancelled.stderr
    wait_for(lambda: not squeue(slurm, array), timeout=60, what="the array to leave the queue")


def test_launch_cancel_checkpoints_and_releases_then_a_new_launch_finishes(
    tmp_path: Path, pg_url: str, slurm: LocalSlurm
) -> None:
    plan(tmp_path, pg_url, slurm, eval_points=8, timesteps=65536)  # checkpoints every 8192 steps
    array = launch(slurm, tmp_path, pg_url, "--workers", "2")  # one task idles: it exits, nothing to claim
    wait_for(lambda: (jobs(pg_url)[0].checkpoint_step or 0) >= 8192, what="the first checkpoint")
    cancelled = fa(slurm, "launch", "cancel", "--db", pg_url)
    assert cancelled.returncode == 0 and "1 running task(s) asked to checkpoint" in cancelled.stdout, cancelled.stdout
    wait_for(lambda: not squeue(slurm, array), timeout=120, what="the cancelled task to exit")
    job = jobs(pg_url)[0]
    assert job.status == "queued" and job.lease_owner is None and job.checkpoint_step >= 8192 and job.steps_done < 65536
    (record,) = attempts(pg_url, 1)
    log = Path(record.provenance["slurm"]["log"]).read_text()
    assert record.outcome == "released" and "stopped by SIGTERM" in log and "ending Slurm job" in log, log
    # Slurm's record of the cancelled task says so (not COMPLETED); the idle task that found nothing did complete.
    states = {}
    for task in (record.provenance["slurm"]["array_task_id"], "0" if record.provenance["slurm"]["array_task_id"] != "0" else "1"):
        shown = subprocess.run(["scontrol", "show", "job", "-o", f"{array}_{task}"], capture_output=True, text=True, env=slurm.env)
        states[task] = next((w.split("=", 1)[1] for w in shown.stdout.split() if w.startswith("JobState=")), shown.stderr)
    assert list(states.values()) == ["CANCELLED", "COMPLETED"], states
    again = launch(slurm, tmp_path, pg_url, "--workers", "1")
    wait_for(lambda: not squeue(slurm, again), what="the second launch to finish")
    job = jobs(pg_url)[0]
    assert job.status == "done" and job.steps_done == 65536
    assert [(a.outcome, a.start_step) for a in attempts(pg_url, 1)] == [("released", 0), ("done", record.end_step)]


def test_cancelling_a_job_that_just_left_the_queue_is_not_an_error(
    tmp_path: Path, slurm: LocalSlurm, monkeypatch: pytest.MonkeyPatch
) -> None:
    # A task can end between fa launch cancel's squeue and its scancel (CI saw it): the job is gone,
    # which is what was asked, so no error; any other scancel failure still is one.
    from fa_cli.workers.slurm import scancel

    monkeypatch.setenv("SLURM_CONF", str(slurm.conf))
    ended = subprocess.run(["sbatch", "--parsable", f"--output={tmp_path / 'job.out'}", "--wrap", "true"],
                           capture_output=True, text=True, env=slurm.env)
    assert ended.returncode == 0, ended.stderr
    job = ended.stdout.strip().split(";")[0]
    wait_for(lambda: not squeue(slurm, job), what="the job to leave the queue")
    scancel("--batch", "--signal=TERM", "--state=RUNNING", job)
    scancel("--state=PENDING", job)
    with pytest.raises(LaunchError, match="scancel --no-such-option"):
        scancel("--no-such-option")


def test_logs_show_a_failed_jobs_traceback_and_slurm_log(tmp_path: Path, pg_url: str, slurm: LocalSlurm) -> None:
    plan(tmp_path, pg_url, slurm)
    # fa plan refuses what SB3 would refuse, so break the stored config as a hand edit could:
    # SB3 refuses batch_size 1 when PPO is built, on every attempt.
    with open_store(pg_url, create=False).write() as conn:
        config = conn.execute(select(Job.config)).scalar_one()
        config["ppo"]["batch_size"] = 1
        conn.execute(update(Job).values(config=config))
    array = launch(slurm, tmp_path, pg_url, "--workers", "1")
    wait_for(lambda: not squeue(slurm, array), what="the task to finish")
    assert jobs(pg_url)[0].status == "failed"
    shown = fa(slurm, "logs", "1", "--db", pg_url)
    assert shown.returncode == 0, shown.stderr
    text = shown.stdout
    assert text.count("── attempt") == 3 and "failed" in text and "Traceback (most recent call last)" in text
    assert "batch_size" in text and f"Slurm job {array}_0" in text
    assert f"Slurm log: {tmp_path / 'slurm' / 'logs'}/fa-{array}_0.out" in text
    one = json.loads(fa(slurm, "logs", "1", "--attempt", "2", "--db", pg_url, "--json").stdout)
    assert [a["attempt"] for a in one["attempts"]] == [2] and one["attempts"][0]["slurm"]["array_task_id"] == "0"
    missing = fa(slurm, "logs", "9", "--db", pg_url)
    assert missing.returncode == 2 and "no job with id 9" in missing.stderr


def test_sqlite_across_nodes_is_refused_one_node_runs(tmp_path: Path, sqlite_url: str, slurm: LocalSlurm) -> None:
    plan(tmp_path, sqlite_url, slurm)
    # The `wide` partition has two nodes (the second is never up): tasks could land on both.
    for where in (["--partition", "wide"], ["--nodelist", f"{slurm.host},fa-ghost"]):
        refused = fa(slurm, "launch", "slurm", "--workers", "2", "--db", sqlite_url, "--dir", str(tmp_path / "s"), *where)
        assert refused.returncode == 2 and len(refused.stderr.strip().splitlines()) == 1
        assert "SQLite cannot be shared by tasks on more than one node" in refused.stderr and "PostgreSQL" in refused.stderr
    assert not (tmp_path / "s").exists()  # nothing written, nothing submitted
    local_pg = fa(slurm, "launch", "slurm", "--workers", "2", "--partition", "wide", "--dry-run",
                  "--db", "postgresql+psycopg://postgres@127.0.0.1:5432/postgres")
    assert local_pg.returncode == 2 and "cannot reach it" in local_pg.stderr
    # One node (the debug partition): SQLite is fine.
    array = launch(slurm, tmp_path, sqlite_url, "--workers", "2", "--partition", "debug")
    wait_for(lambda: not squeue(slurm, array), what="the SQLite launch to finish")
    assert [(j.status, j.steps_done) for j in jobs(sqlite_url)] == [("done", 512)]


def test_second_signal_exits_at_once_and_a_live_task_resumes_after_the_lease(
    tmp_path: Path, pg_url: str, slurm: LocalSlurm
) -> None:
    plan(tmp_path, pg_url, slurm, eval_points=4, seeds=2, timesteps=8192)  # two jobs of the same speed
    array = launch(slurm, tmp_path, pg_url, "--workers", "2", "--no-requeue", "--lease-seconds", "6",
                   "--heartbeat-seconds", "1")
    wait_for(lambda: (jobs(pg_url)[0].checkpoint_step or 0) >= 2048, what="job 1's first checkpoint")
    task = f"{array}_{parse_owner(jobs(pg_url)[0].lease_owner)['array_task']}"
    # The warning, then the time limit's SIGTERM before the checkpoint is written: out at once.
    for sig in ("USR2", "TERM"):
        subprocess.run(["scancel", "--batch", f"--signal={sig}", task], check=True, env=slurm.env)
        time.sleep(0.2)
    wait_for(lambda: task not in dict(squeue(slurm, array)), timeout=30, what="the signalled task to exit")
    # The other task, after its own job, waits for job 1's lease to expire and resumes it from its checkpoint.
    wait_for(lambda: jobs(pg_url)[0].status == "done", what="job 1 to be finished by the other task")
    job = jobs(pg_url)[0]
    assert job.steps_done == 8192
    records = attempts(pg_url, 1)
    assert records[-1].outcome == "done" and records[-1].start_step >= 2048 and records[-1].end_step == 8192
    assert records[0].outcome in ("lost", "released")  # released only if it got there before the second signal
    assert parse_owner(records[-1].owner)["array_task"] != task.split("_")[1]
    with open_store(pg_url, create=False).read() as conn:
        steps = conn.execute(select(Metric.timestep).where(Metric.job_id == 1, Metric.kind == "eval")
                             .order_by(Metric.id)).scalars().all()
    assert steps == [2048, 4096, 6144, 8192]
    wait_for(lambda: not squeue(slurm, array), timeout=60, what="the array to finish")


def test_an_exclusive_task_fills_its_node_and_every_worker_releases_on_the_warning(
    tmp_path: Path, pg_url: str, slurm: LocalSlurm
) -> None:
    plan(tmp_path, pg_url, slurm, eval_points=16, seeds=2, timesteps=16384)  # checkpoints every 1024 steps
    array = launch(slurm, tmp_path, pg_url, "--workers", "1", "--exclusive")  # the node's 2 CPUs: 2 workers
    task = f"{array}_0"
    wait_for(lambda: all((j.checkpoint_step or 0) >= 1024 for j in jobs(pg_url)), what="both jobs' first checkpoints")
    holders = [parse_owner(j.lease_owner) for j in jobs(pg_url)]
    assert {(h["slurm_job"], h["array_task"]) for h in holders} == {(array, "0")} and len({h["pid"] for h in holders}) == 2
    shown = fa(slurm, "launch", "status", "--db", pg_url)
    assert shown.returncode == 0 and f"{task} RUNNING {slurm.host} jobs 1, 2" in " ".join(shown.stdout.split()), shown.stdout
    subprocess.run(["scancel", "--batch", "--signal=USR2", task], check=True, env=slurm.env)  # the time limit is near
    wait_for(lambda: sorted(a.outcome or "" for a in attempts(pg_url)) == ["released", "released"], timeout=120,
             what="both workers to release their jobs")
    wait_for(lambda: dict(squeue(slurm, array)).get(task) == "PENDING", timeout=60, what="the task to requeue itself")
    assert [(j.status, j.attempts) for j in jobs(pg_url)] == [("queued", 0)] * 2
    log = Path(attempts(pg_url)[0].provenance["slurm"]["log"]).read_text()
    assert "2 worker(s) of 1 thread(s)" in log and "stopped by SIGUSR2" in log and "requeueing Slurm job" in log
    assert fa(slurm, "launch", "status", "--db", pg_url).stdout.split()[:2] == [task, "PENDING"]
    cancelled = fa(slurm, "launch", "cancel", "--db", pg_url)
    assert "removed 1 pending task(s)" in cancelled.stdout, cancelled.stdout + cancelled.stderr


def test_a_script_sbatch_refuses_is_not_left_behind(tmp_path: Path, sqlite_url: str, slurm: LocalSlurm) -> None:
    plan(tmp_path, sqlite_url, slurm)
    refused = fa(slurm, "launch", "slurm", "--workers", "2000", "--db", sqlite_url, "--dir", str(tmp_path / "s"))
    assert refused.returncode == 2 and "sbatch --parsable" in refused.stderr, refused.stderr
    assert not list((tmp_path / "s").glob("*.sbatch"))


def test_launch_status_names_a_job_held_by_a_task_that_left_slurms_queue(
    tmp_path: Path, sqlite_url: str, slurm: LocalSlurm
) -> None:
    plan(tmp_path, sqlite_url, slurm)
    store = open_store(sqlite_url)
    try:
        with store.write() as conn:  # as a task killed outright leaves its job: running, its holder gone from squeue
            conn.execute(update(Job).where(Job.id == 1).values(status="running", lease_owner="node9/4242:77 slurm=999999_3",
                                                               lease_expires_at=time.time() + 3600))
    finally:
        store.dispose()
    shown = fa(slurm, "launch", "status", "--db", sqlite_url)
    assert shown.returncode == 0, shown.stderr
    assert ("job 1 is held by Slurm task 999999_3, which is no longer in Slurm's queue: fa reclaims it at the next claim"
            in " ".join(shown.stdout.split())), shown.stdout
