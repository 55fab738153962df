"""Slurm: `fa launch slurm --workers N` against `fa work --workers N`, and the launch's start-up latency.

Each round plans, on a fresh PostgreSQL database, the same J LunarLanderContinuous-v3
jobs (seeds 0..J-1) and drains them once with ``fa work --workers N
--exit-when-empty`` and once with ``fa launch slurm --workers N`` on the local
one-node Slurm (tests/slurm_cluster.py; started here unless ``$SLURM_CONF`` names a
running one), in alternating order. Reported, by the database's clock:

- first claim: from the command's start (the ``fa work`` process, or the ``sbatch``
  submission) to the first job's claim: process start, imports and, for Slurm,
  scheduling;
- jobs wall: from the first claim to the last job's finish; per-job throughput is
  J / jobs wall, and the ratio Slurm / fa work says whether N tasks drain the queue as
  fast as N worker processes;
- total: from the command's start until the last job is done (Slurm: and the array
  has left the queue).

Only meaningful with N free cores: the load average is in the result.

    .venv/bin/python bench/bench_slurm.py [--quick] [--json out.json]
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
import uuid
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402
from common import PG_ADMIN_URL, PYTHON, REPO, interleave, median, spread  # noqa: E402

sys.path.insert(0, str(REPO / "tests"))

SPEC = """
[defaults]
seeds = {seeds}
eval_points = 2
eval_episodes = 2
n_envs = 2
ppo = {{ n_steps = 128, batch_size = 64 }}

[[phase]]
name = "bench"
env = "LunarLanderContinuous-v3"
arch = "mlp"
frame_stack = 1
noise = "none"
timesteps = {steps}
"""


def _database() -> str:
    from sqlalchemy import create_engine, text

    name = f"fa_bench_slurm_{uuid.uuid4().hex[:8]}"
    engine = create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT")
    with engine.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    engine.dispose()
    return f"{PG_ADMIN_URL.rpartition('/')[0]}/{name}"


def _drop(url: str) -> None:
    from sqlalchemy import create_engine, text

    engine = create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT")
    with engine.connect() as conn:
        conn.execute(text(f'DROP DATABASE IF EXISTS "{url.rpartition("/")[2]}" WITH (FORCE)'))
    engine.dispose()


def _times(url: str) -> tuple[float, float, int]:
    from sqlalchemy import func, select

    from fa_cli.db.engine import open_store
    from fa_cli.db.models import Job

    store = open_store(url, create=False)
    with store.read() as conn:
        first, last, done = conn.execute(
            select(func.min(Job.started_at), func.max(Job.finished_at), func.count()).where(Job.status == "done")
        ).one()
    store.dispose()
    return first, last, done


def _fa(env: dict[str, str], *args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([PYTHON, "-m", "fa_cli.cli", *args], cwd=cwd, capture_output=True, text=True, env=env, timeout=1800)


def run(quick: bool) -> dict[str, Any]:
    from slurm_cluster import LocalSlurm

    jobs, steps, workers = (2, 2048, 2) if quick else (6, 4096, 2)
    rounds = 1 if quick else 3
    cluster = None
    if "SLURM_CONF" not in os.environ:
        cluster = LocalSlurm().start()
        conf = str(cluster.conf)
    else:
        conf = os.environ["SLURM_CONF"]
    env = {**os.environ, "SLURM_CONF": conf}
    scratch = Path(f"/tmp/fa-bench-slurm-{uuid.uuid4().hex[:6]}")
    scratch.mkdir()
    spec = scratch / "spec.toml"
    spec.write_text(SPEC.format(seeds=list(range(jobs)), steps=steps))

    def one(kind: str, _round: int) -> dict[str, Any]:
        url = _database()
        try:
            assert _fa(env, "plan", str(spec), "--db", url, cwd=scratch).returncode == 0
            started = time.time()
            if kind == "fa work":
                done = _fa(env, "work", "--db", url, "--workers", str(workers), "--exit-when-empty", cwd=scratch)
                assert done.returncode == 0, done.stdout + done.stderr
            else:
                done = _fa(env, "launch", "slurm", "--db", url, "--workers", str(workers), "--dir", str(scratch / "slurm"),
                           cwd=scratch)
                assert done.returncode == 0, done.stdout + done.stderr
                array = done.stdout.split()[done.stdout.split().index("job") + 1].rstrip(":")
                while subprocess.run(["squeue", "-h", "-j", array], capture_output=True, text=True, env=env).stdout.strip():
                    time.sleep(0.2)
            total = time.time() - started
            first, last, count = _times(url)
            assert count == jobs, f"{kind}: {count} of {jobs} jobs done"
            return {"first_claim_s": first - started, "jobs_wall_s": last - first, "total_s": total,
                    "jobs_per_hour": jobs / (last - first) * 3600}
        finally:
            _drop(url)

    try:
        results = interleave(rounds, {"fa work": lambda r: one("fa work", r), "slurm": lambda r: one("slurm", r)},
                             label="slurm")
    finally:
        if cluster is not None:
            cluster.stop()
    summary = {name: {key: median([r[key] for r in rows]) for key in rows[0] if key != "load_1m"}
               for name, rows in results.items()}
    ratios = [s["jobs_per_hour"] / w["jobs_per_hour"] for s, w in zip(results["slurm"], results["fa work"])]
    return {
        "machine": common.machine(),
        "busy": common.busy_processes(),
        "jobs": jobs, "steps": steps, "workers": workers, "rounds": rounds,
        "results": results, "median": summary,
        "throughput_ratio_slurm_over_work": median(ratios), "ratios": ratios,
    }


def markdown(result: dict[str, Any]) -> str:
    m = result["median"]
    lines = [
        f"### Slurm launch vs fa work ({result['jobs']} jobs of {result['steps']:,} steps, {result['workers']} workers, "
        f"{result['rounds']} round(s))",
        "",
        common.describe(sys.modules[__name__]),
        "",
        "| | first claim (s) | jobs wall (s) | jobs/hour | total (s) |",
        "|---|---:|---:|---:|---:|",
    ]
    for name in ("fa work", "slurm"):
        lines.append(f"| {name} | {m[name]['first_claim_s']:.1f} | {m[name]['jobs_wall_s']:.1f} | "
                     f"{m[name]['jobs_per_hour']:.0f} | {m[name]['total_s']:.1f} |")
    lines += [
        "",
        f"Per-job throughput, Slurm / fa work: **{result['throughput_ratio_slurm_over_work']:.2f}** "
        f"(rounds: {spread(result['ratios'], '{:.2f}')}); load average {result['machine']['load_average']}, "
        f"start/end {result.get('load_1m_start_end')}.",
    ]
    if result["busy"]:
        lines.append("Sharing the machine: " + "; ".join(result["busy"]))
    return "\n".join(lines)


if __name__ == "__main__":
    args = common.bench_parser().parse_args()
    common.run_and_report(args, lambda: run(args.quick), markdown)
