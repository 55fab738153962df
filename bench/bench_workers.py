"""Workers: total training throughput of ``fa work --workers 2`` against ``--workers 1``.

Each round plans, on fresh SQLite files, one LunarLanderContinuous-v3 job (for
one worker) and two jobs of the same budget (for two workers; seeds 0 and 1),
then times the real command, ``fa work --workers N --exit-when-empty``, in a
subprocess. Throughput is total steps / wall. Two walls are reported:

- command: the whole ``fa work`` process (spawning workers, imports, env and
  model set-up, training, evals, checkpoints);
- jobs: from the first job's claim to the last job's finish, by the
  database's clock (``started_at``/``finished_at``), which leaves out the
  process start-up.

A control runs in the same rounds: a CPU-bound pure-Python loop in one process,
then in two at once. Its speed-up is what the machine could give two processes
at that moment (2.0 on two idle cores); on a machine shared with other work it
is lower, and it bounds the workers' speed-up the same way.

    .venv/bin/python bench/bench_workers.py [--quick] [--json out.json]
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402
from common import PYTHON, REPO, interleave, log, median, spread  # noqa: E402

SPEC = """
[[phase]]
name = "bench"
env = "LunarLanderContinuous-v3"
arch = "mlp"
frame_stack = 1
seeds = {seeds}
timesteps = {steps}
eval_points = {eval_points}
{ppo}
"""

CONTROL = "import sys\nn = int(sys.argv[1])\nx = 0\nfor i in range(n):\n    x += i * i % 7\n"


def fa(*args: str, timeout: float = 1800) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "COLUMNS": "200"}
    result = subprocess.run([PYTHON, "-m", "fa_cli.cli", *args], cwd=REPO, capture_output=True, text=True, timeout=timeout, env=env)
    if result.returncode != 0:
        raise RuntimeError(f"fa {' '.join(args)} failed ({result.returncode}): {result.stderr[-2000:]}")
    return result


def work_round(workers: int, steps: int, ppo: str, eval_points: int, workdir: Path, tag: str) -> dict[str, Any]:
    from sqlalchemy import func, select

    from fa_cli.db.engine import open_store
    from fa_cli.db.models import Job

    spec = workdir / f"{tag}.toml"
    spec.write_text(SPEC.format(seeds=list(range(workers)), steps=steps, eval_points=eval_points, ppo=ppo))
    db = workdir / f"{tag}.sqlite"
    fa("plan", str(spec), "--db", str(db))
    cpu_before = resource.getrusage(resource.RUSAGE_CHILDREN)
    started = time.perf_counter()
    fa("work", "--db", str(db), "--workers", str(workers), "--exit-when-empty")
    wall = time.perf_counter() - started
    cpu_after = resource.getrusage(resource.RUSAGE_CHILDREN)  # fa work and its (joined) worker processes
    cpu = (cpu_after.ru_utime - cpu_before.ru_utime) + (cpu_after.ru_stime - cpu_before.ru_stime)
    store = open_store(str(db))
    with store.read() as conn:
        done = conn.execute(select(func.count()).where(Job.status == "done")).scalar_one()
        total = conn.execute(select(func.sum(Job.steps_done))).scalar_one()
        first, last = conn.execute(select(func.min(Job.started_at), func.max(Job.finished_at))).one()
    store.dispose()
    assert done == workers, f"{done} of {workers} jobs done"
    span = last - first
    return {"jobs": workers, "steps": total, "command_s": wall, "jobs_s": span, "cpu_s": cpu, "cores_used": cpu / wall,
            "steps_per_s": total / wall, "jobs_steps_per_s": total / span, "steps_per_cpu_s": total / cpu}


def control_round(processes: int, iterations: int) -> dict[str, Any]:
    cpu_before = resource.getrusage(resource.RUSAGE_CHILDREN)
    started = time.perf_counter()
    running = [subprocess.Popen([PYTHON, "-c", CONTROL, str(iterations)]) for _ in range(processes)]
    for p in running:
        p.wait()
    wall = time.perf_counter() - started
    cpu_after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (cpu_after.ru_utime - cpu_before.ru_utime) + (cpu_after.ru_stime - cpu_before.ru_stime)
    return {"processes": processes, "wall_s": wall, "work_per_s": processes * iterations / wall, "cores_used": cpu / wall}


def run(quick: bool) -> dict[str, Any]:
    rounds = 2 if quick else 3
    if quick:
        steps, ppo, eval_points, iterations = 16_384, "ppo = { n_steps = 256 }", 4, 8_000_000
    else:
        steps, ppo, eval_points, iterations = 65_536, "", 10, 15_000_000
    load_before = common.load_average()
    with tempfile.TemporaryDirectory(prefix="fa-bench-workers-") as tmp:
        work = Path(tmp)
        results = interleave(rounds, {
            "workers_1": lambda r: work_round(1, steps, ppo, eval_points, work, f"w1-{r}"),
            "workers_2": lambda r: work_round(2, steps, ppo, eval_points, work, f"w2-{r}"),
            "control_1": lambda r: control_round(1, iterations),
            "control_2": lambda r: control_round(2, iterations),
        }, label="workers")
    w1, w2, c1, c2 = (results[k] for k in ("workers_1", "workers_2", "control_1", "control_2"))
    speedup_cmd = [b["steps_per_s"] / a["steps_per_s"] for a, b in zip(w1, w2)]
    speedup_jobs = [b["jobs_steps_per_s"] / a["jobs_steps_per_s"] for a, b in zip(w1, w2)]
    speedup_ctl = [b["work_per_s"] / a["work_per_s"] for a, b in zip(c1, c2)]
    out = {
        "rounds": rounds,
        "steps_per_job": steps,
        "ppo": ppo,
        "load_average_before": [round(x, 2) for x in load_before],
        "load_average_after": [round(x, 2) for x in common.load_average()],
        "workers_1": {k: median([x[k] for x in w1]) for k in ("steps_per_s", "jobs_steps_per_s", "command_s", "jobs_s",
                                                                "cores_used", "steps_per_cpu_s")},
        "workers_2": {k: median([x[k] for x in w2]) for k in ("steps_per_s", "jobs_steps_per_s", "command_s", "jobs_s",
                                                                "cores_used", "steps_per_cpu_s")},
        "control_cores_used": {"1": median([x["cores_used"] for x in c1]), "2": median([x["cores_used"] for x in c2])},
        "efficiency_cpu": median([b["steps_per_cpu_s"] / a["steps_per_cpu_s"] for a, b in zip(w1, w2)]),
        "speedup_command": median(speedup_cmd),
        "speedup_jobs": median(speedup_jobs),
        "speedup_control": median(speedup_ctl),
        "rounds_speedup_command": [round(x, 3) for x in speedup_cmd],
        "rounds_speedup_jobs": [round(x, 3) for x in speedup_jobs],
        "rounds_speedup_control": [round(x, 3) for x in speedup_ctl],
        "load_1m": [x["load_1m"] for x in w1 + w2],
        "raw": results,
    }
    log(f"workers: 2 vs 1 = {out['speedup_command']:.2f}x (command), {out['speedup_jobs']:.2f}x (jobs); "
        f"control {out['speedup_control']:.2f}x")
    return out


def markdown(r: dict[str, Any]) -> str:
    w1, w2 = r["workers_1"], r["workers_2"]
    lines = [
        "| measured over | 1 worker, 1 job: steps/s | 2 workers, 2 jobs: steps/s | **2 vs 1** | rounds (2 vs 1) |",
        "|---|---:|---:|---:|---|",
        f"| the `fa work` command (incl. process start) | {w1['steps_per_s']:,.0f} | {w2['steps_per_s']:,.0f} | "
        f"**{r['speedup_command']:.2f}x** | {spread(r['rounds_speedup_command'], '{:.2f}')} |",
        f"| first claim to last finish (database clock) | {w1['jobs_steps_per_s']:,.0f} | {w2['jobs_steps_per_s']:,.0f} | "
        f"**{r['speedup_jobs']:.2f}x** | {spread(r['rounds_speedup_jobs'], '{:.2f}')} |",
        f"| control: CPU-bound Python loop, 1 vs 2 processes | | | {r['speedup_control']:.2f}x | "
        f"{spread(r['rounds_speedup_control'], '{:.2f}')} |",
    ]
    if "cores_used" in w1:
        lines += [
            "",
            "| CPU the command got (its processes' CPU seconds / wall) | 1 worker | 2 workers |",
            "|---|---:|---:|",
            f"| cores used by `fa work` | {w1['cores_used']:.2f} | {w2['cores_used']:.2f} |",
            f"| cores used by the control | {r['control_cores_used']['1']:.2f} | {r['control_cores_used']['2']:.2f} |",
            f"| training steps per CPU second | {w1['steps_per_cpu_s']:,.0f} | {w2['steps_per_cpu_s']:,.0f} "
            f"({r['efficiency_cpu']:.2f}x of 1 worker's) |",
        ]
    lines += [
        "",
        f"Jobs of {r['steps_per_job']:,} steps each{' (' + r['ppo'] + ')' if r['ppo'] else ''}; medians of per-round ratios "
        f"over {r['rounds']} rounds; 1-minute load average during the rounds: {min(r['load_1m']):.2f} to {max(r['load_1m']):.2f} "
        f"(before: {r['load_average_before'][0]:.2f}).",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    common.main_for(run, markdown)
