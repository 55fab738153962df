"""How long the commands that never train take, Python's start included (target: under 1 s).

``fa plan jobs/paper.toml --dry-run`` (258 jobs: expansion, every torch-free check,
the CPU-hour estimate) and ``fa status`` (against a database with that
curriculum planned) run as a user runs them: the venv's ``fa`` script, a fresh
interpreter each time. Beside them, for scale, a bare ``python -c pass`` and
``python -c "import torch"`` (what the commands no longer pay). Each is run once
per round in interleaved rounds (a different one first each round), and the
figures are the medians of wall time and of the child's CPU time (user + system:
on a shared machine wall time includes waiting for a core).

    .venv/bin/python bench/bench_startup.py [--quick] [--json out.json]
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402
from common import PYTHON, REPO, interleave, log, median, spread  # noqa: E402

TARGET_S = 1.0


def fa_command() -> list[str]:
    """The venv's ``fa`` script if there is one (what a user runs), else ``python -m fa_cli.cli``."""
    script = Path(PYTHON).parent / "fa"
    return [str(script)] if script.exists() else [PYTHON, "-m", "fa_cli.cli"]


def timed_run(args: list[str]) -> dict[str, Any]:
    """Wall and CPU seconds of one child process; it must succeed."""
    before = os.times()
    started = time.perf_counter()
    done = subprocess.run(args, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    wall = time.perf_counter() - started
    after = os.times()
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(args)} exited {done.returncode}: {done.stderr.strip()[-300:]}")
    cpu = (after.children_user - before.children_user) + (after.children_system - before.children_system)
    return {"wall_s": wall, "cpu_s": cpu}


def run(quick: bool) -> dict[str, Any]:
    rounds = 5 if quick else 15
    fa = fa_command()
    out: dict[str, Any] = {"machine": common.machine(), "rounds": rounds, "target_s": TARGET_S, "commands": {}}
    with tempfile.TemporaryDirectory() as tmp:
        db = str(Path(tmp) / "paper.sqlite")
        subprocess.run([*fa, "plan", "jobs/paper.toml", "--db", db], cwd=REPO, check=True, stdout=subprocess.DEVNULL)
        nowhere = str(Path(tmp) / "none.sqlite")  # no database: the dry run counts against none
        contenders = {
            "fa plan jobs/paper.toml --dry-run": [*fa, "plan", "jobs/paper.toml", "--dry-run", "--db", nowhere],
            "fa status": [*fa, "status", "--db", db],
            "python -c pass": [PYTHON, "-c", "pass"],
            "python -c 'import torch'": [PYTHON, "-c", "import torch"],
        }
        timed_run(contenders["fa status"])  # warm the page cache once, for every contender alike
        runs = {name: (lambda r, args=args: timed_run(args)) for name, args in contenders.items()}
        results = interleave(rounds, runs, label="startup")
    for name, rows in results.items():
        walls, cpus = [r["wall_s"] for r in rows], [r["cpu_s"] for r in rows]
        out["commands"][name] = {
            "wall_s_median": round(median(walls), 3),
            "cpu_s_median": round(median(cpus), 3),
            "wall_s": [round(w, 3) for w in walls],
            "cpu_s": [round(c, 3) for c in cpus],
            "load_1m": [r["load_1m"] for r in rows],
        }
        log(f"{name}: wall {median(walls):.3f} s ({spread(walls, '{:.2f}')}), CPU {median(cpus):.3f} s")
    return out


def markdown(result: dict[str, Any]) -> str:
    lines = [
        f"| command (Python's start included) | wall, median of {result['rounds']} | CPU (user + sys), median "
        f"| under {result['target_s']:.0f} s | load (1 min) |",
        "|---|---:|---:|---|---|",
    ]
    for name, r in result["commands"].items():
        verdict = ("met" if r["wall_s_median"] < result["target_s"] else "missed") if name.startswith("fa ") else ""
        lines.append(f"| `{name}` | {r['wall_s_median']:.2f} s | {r['cpu_s_median']:.2f} s | {verdict} "
                     f"| {min(r['load_1m']):.1f}-{max(r['load_1m']):.1f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    common.main_for(run, markdown)
