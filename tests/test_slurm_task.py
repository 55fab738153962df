"""`fa launch slurm`'s script and task without a Slurm: sizing, setup lines, options, the python check,
dry runs and the loopback check; and one task's worker pool (`fa slurm-task`) run as a plain process.

What needs a real Slurm (sbatch, requeue, squeue states) is in tests/test_launch.py (slow tier).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from sqlalchemy import select

from fa_cli.db.engine import open_store
from fa_cli.db.models import Attempt, Job
from fa_cli.errors import LaunchError
from fa_cli.holders import parse_holder
from fa_cli.workers.slurm import check_reachable
from fa_cli.workers.slurm_script import SlurmOptions, render_script, setup_lines, task_workers

from conftest import FA, REPO, run_fa, wait_for, write_spec

URL = "postgresql+psycopg://fa@db.cluster/fa"


def script(tmp_path: Path, python: str = sys.executable, **options) -> str:
    return render_script(SlurmOptions(**{"workers": 4, **options}), URL, directory=tmp_path, python=python,
                         name="fa-x", secret_url=False)


def test_a_task_holds_several_workers_of_several_threads(tmp_path: Path) -> None:
    lines = script(tmp_path, workers_per_task=4, cpus_per_worker=2).splitlines()
    assert "#SBATCH --cpus-per-task=8" in lines and "#SBATCH --ntasks=1" in lines
    assert "export OMP_NUM_THREADS=2 MKL_NUM_THREADS=2" in " ".join(lines)
    assert "--workers-per-task 4" in lines[-1] and "--threads 2" in lines[-1]
    # --exclusive: the whole node, no CPU count asked; the task counts its CPUs itself.
    filled = script(tmp_path, workers_per_task=None, exclusive=True).splitlines()
    assert "#SBATCH --exclusive" in filled and not any(line.startswith("#SBATCH --cpus-per-task") for line in filled)
    assert "--workers-per-task" not in filled[-1] and "--threads 1" in filled[-1]


def test_an_exclusive_task_fills_its_cpus() -> None:
    assert task_workers({"SLURM_CPUS_ON_NODE": "128"}, 1) == 128
    assert task_workers({"SLURM_CPUS_ON_NODE": "128"}, 4) == 32
    assert task_workers({"SLURM_CPUS_PER_TASK": "16", "SLURM_CPUS_ON_NODE": "128"}, 2) == 8
    assert task_workers({"SLURM_CPUS_ON_NODE": "3"}, 4) == 1  # never none
    assert task_workers({}, 1) == 1


def test_setup_lines_run_before_the_workers_and_stay_lines(tmp_path: Path) -> None:
    setup_file = tmp_path / "site.sh"
    setup_file.write_text("source /opt/conda/etc/profile.d/conda.sh\nconda activate fa\n")
    setup = setup_lines(("module load python/3.11",), setup_file)
    text = script(tmp_path, setup=setup, extra=("--constraint=avx2", "--mail-type=END"))
    lines = text.splitlines()
    at = lines.index("module load python/3.11")
    assert lines[at + 1:at + 3] == ["source /opt/conda/etc/profile.d/conda.sh", "conda activate fa"]
    assert at < lines.index("set -u") < len(lines) - 1  # before set -u (site scripts read unset variables)
    assert max(i for i, line in enumerate(lines) if line.startswith("#SBATCH")) < at  # sbatch reads every option
    assert "#SBATCH --constraint=avx2" in lines and "#SBATCH --mail-type=END" in lines
    with pytest.raises(LaunchError, match="--setup .* newline or control character"):
        setup_lines(("module load x\ntouch PWNED",), None)
    with pytest.raises(LaunchError, match="bash says .*check --setup"):
        script(tmp_path, setup=("if true; then",))
    with pytest.raises(LaunchError, match="--setup-file .*cannot read it"):
        setup_lines((), tmp_path / "absent.sh")


@pytest.mark.parametrize("option, instead", [
    ("--array=0-3", "--workers"), ("--output=/tmp/x", "--dir"), ("--signal=B:USR1@60", "--signal-seconds"),
    ("--requeue", "--requeue/--no-requeue"), ("--cpus-per-task=4", "--workers-per-task"), ("--time=1:00:00", "--time"),
    ("-t 60", "--time"), ("-c4", "--workers-per-task"), ("--arr=0-3", "--workers"), ("--exclusive", "--exclusive"),
    ("--export=NONE", "FA_DB"),
])
def test_sbatch_options_fa_sets_itself_are_refused(tmp_path: Path, option: str, instead: str) -> None:
    with pytest.raises(LaunchError, match="fa sets --") as refused:
        script(tmp_path, extra=(option,))
    assert instead in str(refused.value)


def test_sbatch_option_refusals_are_one_line_and_write_nothing(tmp_path: Path) -> None:
    for option, why in (("--time=1:00:00", "fa sets --time itself; use --time"),
                        ("constraint=avx2", "is not an sbatch option")):
        refused = run_fa("launch", "slurm", "--workers", "2", "--nodelist", "n1", "--dir", str(tmp_path / "s"),
                         "--db", f"sqlite:///{tmp_path / 'runs.sqlite'}", f"--sbatch-option={option}")
        assert refused.returncode == 2 and len(refused.stderr.strip().splitlines()) == 1, refused.stderr
        assert why in refused.stderr, refused.stderr
    assert not (tmp_path / "s").exists() and not (tmp_path / "runs.sqlite").exists()


def test_a_missing_python_on_the_node_fails_in_one_line_naming_it(tmp_path: Path) -> None:
    absent = tmp_path / "gone venv" / "bin" / "python"
    path = tmp_path / "task.sbatch"
    path.write_text(script(tmp_path, python=str(absent)))
    done = subprocess.run(["bash", str(path)], capture_output=True, text=True, cwd=tmp_path,
                          env={"PATH": os.environ["PATH"], "SLURM_ARRAY_JOB_ID": "7", "SLURM_ARRAY_TASK_ID": "0"})
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert str(absent) in done.stderr and socket.gethostname() in done.stderr


def test_dry_run_needs_no_database_and_no_queued_job(tmp_path: Path) -> None:
    db = tmp_path / "never" / "runs.sqlite"
    shown = run_fa("launch", "slurm", "--workers", "8", "--nodelist", "n1", "--dry-run", "--db", f"sqlite:///{db}",
                   "--dir", str(tmp_path / "s"))
    assert shown.returncode == 0, shown.stderr
    assert shown.stdout.startswith("#!/bin/bash") and "#SBATCH --array=0-7" in shown.stdout
    assert "nothing submitted" in shown.stdout
    assert not db.parent.exists() and not (tmp_path / "s").exists()


def test_a_name_that_resolves_to_loopback_is_refused_across_nodes() -> None:
    name = socket.gethostname()
    try:
        addresses = {info[4][0] for info in socket.getaddrinfo(name, None)}
    except OSError:
        pytest.skip(f"this machine's name {name} does not resolve here")
    if not any(a.startswith("127.") or a == "::1" for a in addresses):
        pytest.skip(f"this machine's name {name} resolves to {addresses}, not to a loopback address")
    with pytest.raises(LaunchError, match=f"{name} \\(it resolves to .* here\\).*cannot reach it"):
        check_reachable(f"postgresql+psycopg://fa@{name}:5432/fa", 2)
    check_reachable(f"postgresql+psycopg://fa@{name}:5432/fa", 1)
    check_reachable("postgresql+psycopg://fa@no-such-host.invalid:5432/fa", 2)  # resolves only on the nodes


def test_one_task_runs_a_pool_and_every_worker_stops_cleanly(tmp_path: Path, sqlite_url: str) -> None:
    """`fa slurm-task` as Slurm starts it: two workers of two threads; SIGTERM to every process of the
    task (what preemption does) checkpoints and releases both jobs, each attempt not counted."""
    spec = write_spec(tmp_path / "spec.toml", timesteps=16384)
    spec.write_text(spec.read_text().replace("eval_points = 2", "eval_points = 16").replace("seeds = [0]", "seeds = [0, 1]"))
    assert run_fa("plan", str(spec), "--db", sqlite_url).returncode == 0
    log = tmp_path / "task.out"
    with log.open("w") as out:
        task = subprocess.Popen([*FA, "slurm-task", "--db", sqlite_url, "--workers-per-task", "2", "--threads", "2",
                                 "--heartbeat-seconds", "1"], cwd=REPO, stdout=out, stderr=subprocess.STDOUT,
                                start_new_session=True)
    try:
        wait_for(lambda: all((j.checkpoint_step or 0) >= 1024 for j in rows(sqlite_url, Job)), timeout=240,
                 what="both jobs' first checkpoints")
        os.killpg(task.pid, signal.SIGTERM)  # the task and both its workers, at once
        task.wait(timeout=120)
        assert task.returncode == 0, log.read_text()
    finally:
        if task.poll() is None:
            os.killpg(task.pid, signal.SIGKILL)
            task.wait()
    jobs = rows(sqlite_url, Job)
    assert [(j.status, j.attempts, j.lease_owner) for j in jobs] == [("queued", 0, None)] * 2
    assert all(j.checkpoint_step >= 1024 for j in jobs)
    attempts = rows(sqlite_url, Attempt)
    assert sorted(a.outcome for a in attempts) == ["released", "released"]
    holders = [parse_holder(a.owner) for a in attempts]
    assert len({h.pid for h in holders}) == 2 and task.pid not in {h.pid for h in holders}
    assert [a.provenance["torch_threads"] for a in attempts] == [2, 2]
    text = log.read_text()
    assert "2 worker(s) of 2 thread(s)" in text and "stopped by SIGTERM" in text


def rows(url: str, table) -> list:
    with open_store(url, create=False).read() as conn:
        return conn.execute(select(table.__table__).order_by(table.id)).all()
