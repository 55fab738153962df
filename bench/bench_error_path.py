"""How long a bad-input error takes from the commands with heavy imports, against ``fa status``.

``fa report``, ``fa render-policy`` and ``fa tensorboard`` check their input (the database, the
job, the output, the claims file) before importing matplotlib, scipy, torch or SB3, so a mistake
is one line in about the time ``fa status`` takes. Each command runs as a user runs it (the
venv's ``fa``, a fresh interpreter) on a copy of ``runs.sqlite.example``, once per round in
interleaved rounds; the figures are medians of wall time and of the child's CPU time, with the
1-minute load average beside them (on a shared machine wall time includes waiting for a core).

    .venv/bin/python bench/bench_error_path.py [--quick] [--json out.json]
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402
from bench_startup import fa_command  # noqa: E402
from common import REPO, interleave, log, median, spread  # noqa: E402


def timed_run(args: list[str], cwd: Path, expect: int) -> dict[str, Any]:
    """Wall and CPU seconds of one child process, which must exit with ``expect``."""
    before = os.times()
    started = time.perf_counter()
    done = subprocess.run(args, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    wall = time.perf_counter() - started
    after = os.times()
    if done.returncode != expect:
        raise RuntimeError(f"{' '.join(args)} exited {done.returncode}, not {expect}: {done.stderr.strip()[-300:]}")
    cpu = (after.children_user - before.children_user) + (after.children_system - before.children_system)
    return {"wall_s": wall, "cpu_s": cpu}


def run(quick: bool) -> dict[str, Any]:
    rounds = 5 if quick else 15
    fa = fa_command()
    out: dict[str, Any] = {"machine": common.machine(), "rounds": rounds, "commands": {}}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        shutil.copy(REPO / "runs.sqlite.example", folder / "runs.sqlite")
        contenders = {  # name -> (arguments, expected exit status)
            "fa status": ([*fa, "status", "--db", "runs.sqlite"], 0),
            "fa report --db missing.sqlite": ([*fa, "report", "--db", "missing.sqlite"], 2),
            "fa report --claims missing.toml": ([*fa, "report", "--db", "runs.sqlite", "--claims", "missing.toml"], 2),
            "fa render-policy 999": ([*fa, "render-policy", "999", "--db", "runs.sqlite"], 2),
            "fa render-policy 1 --out video.avi": ([*fa, "render-policy", "1", "--db", "runs.sqlite", "--out", "video.avi"], 2),
            "fa tensorboard --only nonsense": ([*fa, "tensorboard", "--db", "runs.sqlite", "--only", "nonsense"], 2),
        }
        timed_run(contenders["fa status"][0], folder, 0)  # warm the page cache once, for every contender alike
        runs = {name: (lambda r, a=a, e=e: timed_run(a, folder, e)) for name, (a, e) in contenders.items()}
        results = interleave(rounds, runs, label="error path")
    for name, rows in results.items():
        walls, cpus = [r["wall_s"] for r in rows], [r["cpu_s"] for r in rows]
        out["commands"][name] = {
            "wall_s_median": round(median(walls), 3), "cpu_s_median": round(median(cpus), 3),
            "wall_s": [round(w, 3) for w in walls], "load_1m": [r["load_1m"] for r in rows],
        }
        log(f"{name}: wall {median(walls):.3f} s ({spread(walls, '{:.2f}')}), CPU {median(cpus):.3f} s")
    return out


def markdown(result: dict[str, Any]) -> str:
    status = result["commands"]["fa status"]["wall_s_median"]
    lines = [
        f"| command (Python's start included) | wall, median of {result['rounds']} | CPU (user + sys), median "
        "| wall / `fa status` | load (1 min) |",
        "|---|---:|---:|---:|---|",
    ]
    for name, r in result["commands"].items():
        lines.append(f"| `{name}` | {r['wall_s_median']:.2f} s | {r['cpu_s_median']:.2f} s "
                     f"| {r['wall_s_median'] / status:.2f} | {min(r['load_1m']):.1f}-{max(r['load_1m']):.1f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    common.main_for(run, markdown)
