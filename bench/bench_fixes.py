"""Before and after the performance fix, side by side in one run.

"Before" is the working tree's ``fa_cli`` with the fix commit reverse-applied
(copied into a temporary folder and put first on ``PYTHONPATH``); "after" is the
working tree. Each measurement runs in a fresh subprocess, the two versions
alternating round by round, so machine load hits both alike:

- plan: ``expand_spec`` + ``add_jobs`` of bench_queue.py's 10,000-job spec into a fresh SQLite file;
- env: ``fa_cli.envs.make_env("LunarLanderContinuous-v3")`` with random actions (bench_floor.py);
- train: a LunarLanderContinuous-v3 fa job through ``claim`` + ``run_job`` (bench_overhead.py),
  training steps/s excluding eval time.

    .venv/bin/python bench/bench_fixes.py [--quick] [--json out.json] [--fix COMMIT]
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402
from common import PYTHON, REPO, interleave, log, median, spread  # noqa: E402

# The commit "Performance: ..." that this benchmark measures (see BENCHMARKS.md).
FIX_COMMIT = os.environ.get("FA_BENCH_FIX_COMMIT", "")
FIXED_FILES = ("fa_cli/config.py", "fa_cli/queue.py", "fa_cli/envs.py")


def find_fix_commit() -> str:
    if FIX_COMMIT:
        return FIX_COMMIT
    out = subprocess.run(["git", "log", "--format=%H", "-1", "--grep=^Performance: planning", "--", *FIXED_FILES],
                         cwd=REPO, capture_output=True, text=True).stdout.strip()
    if not out:
        raise SystemExit("cannot find the fix commit; pass --fix COMMIT")
    return out


def before_tree(fix: str, into: Path) -> Path:
    """Copy the working tree's fa_cli into ``into`` and reverse-apply the fix commit there."""
    shutil.copytree(REPO / "fa_cli", into / "fa_cli", ignore=shutil.ignore_patterns("__pycache__"))
    patch = subprocess.run(["git", "show", "--format=", fix, "--", *FIXED_FILES], cwd=REPO, capture_output=True, text=True, check=True).stdout
    (into / "fix.patch").write_text(patch)
    applied = subprocess.run(["git", "apply", "-R", "fix.patch"], cwd=into, capture_output=True, text=True)
    if applied.returncode != 0:  # the files moved on since: take them as they were before the fix
        log(f"reverse patch did not apply ({applied.stderr.strip()}); using {fix}^'s files")
        for path in FIXED_FILES:
            old = subprocess.run(["git", "show", f"{fix}^:{path}"], cwd=REPO, capture_output=True, text=True, check=True).stdout
            (into / path).write_text(old)
    return into


# --- what one subprocess measures -----------------------------------------------------------


def measure(kind: str, quick: bool) -> dict[str, Any]:
    import fa_cli

    if kind == "plan":
        import time

        import fa_cli.envs  # noqa: F401  (warm imports)
        import fa_cli.nets.frame_attention  # noqa: F401
        from bench_queue import PLAN_SPEC
        from fa_cli.queue import add_jobs
        from fa_cli.planning.spec import expand_spec
        from fa_cli.db.engine import open_store

        with tempfile.TemporaryDirectory() as tmp:
            spec = Path(tmp) / "plan.toml"
            spec.write_text(PLAN_SPEC)
            store = open_store(str(Path(tmp) / "plan.sqlite"))
            wall, cpu = time.perf_counter(), time.process_time()
            result = add_jobs(store, expand_spec(spec))
            out = {"seconds": time.perf_counter() - wall, "cpu_s": time.process_time() - cpu, "jobs": sum(result.added.values())}
            store.dispose()
    elif kind == "env":
        from bench_floor import random_steps
        from fa_cli.config import NoiseConfig
        from fa_cli.envs import make_env

        env = make_env("LunarLanderContinuous-v3", NoiseConfig(), 0, render_mode=None)
        random_steps(env, 2000, 1)  # warm up
        out = random_steps(env, 8000 if quick else 24000, 0)
    else:
        import torch

        from bench_overhead import fa_run, warm_up

        torch.set_num_threads(1)
        warm_up("LunarLanderContinuous-v3")
        with tempfile.TemporaryDirectory() as tmp:
            if quick:
                out = fa_run("LunarLanderContinuous-v3", 16_384, {"n_steps": 256}, 4, 0, Path(tmp))
            else:
                out = fa_run("LunarLanderContinuous-v3", 32_768, {}, 10, 0, Path(tmp))
    out["fa_cli"] = str(Path(fa_cli.__file__).parent)
    return out


def in_subprocess(kind: str, quick: bool, pythonpath: Path | None) -> dict[str, Any]:
    env = {**os.environ}
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath)
    else:
        env.pop("PYTHONPATH", None)
    args = [PYTHON, __file__, "--measure", kind] + (["--quick"] if quick else [])
    result = subprocess.run(args, cwd=REPO, capture_output=True, text=True, env=env, timeout=1800)
    if result.returncode != 0:
        raise RuntimeError(f"{kind} measurement failed: {result.stderr[-3000:]}")
    return json.loads(result.stdout.strip().splitlines()[-1])


METRIC = {"plan": ("cpu_s", "seconds"), "env": ("steps_per_cpu_s", "steps/s"), "train": ("train_steps_per_cpu_s", "steps/s")}


def run(quick: bool, fix: str | None = None) -> dict[str, Any]:
    fix = fix or find_fix_commit()
    out: dict[str, Any] = {"fix_commit": fix, "measures": {}}
    with tempfile.TemporaryDirectory(prefix="fa-bench-before-") as tmp:
        before = before_tree(fix, Path(tmp))
        # quick leaves out the training A/B (minutes); bench_overhead.py gives fa's training speed either way.
        measures = (("plan", 3), ("env", 3)) if quick else (("plan", 5), ("env", 5), ("train", 3))
        for kind, rounds in measures:
            results = interleave(rounds, {
                "before": lambda r: in_subprocess(kind, quick, before),
                "after": lambda r: in_subprocess(kind, quick, None),
            }, label=f"fixes {kind}")
            assert all(x["fa_cli"].startswith(str(before)) for x in results["before"]), "the 'before' run imported the wrong fa_cli"
            assert all(x["fa_cli"] == str(REPO / "fa_cli") for x in results["after"]), "the 'after' run imported the wrong fa_cli"
            cpu_key, _ = METRIC[kind]
            wall_key = "seconds" if kind == "plan" else ("train_steps_per_s" if kind == "train" else "steps_per_s")
            b, a = results["before"], results["after"]
            if kind == "plan":  # lower is better: speed-up = before / after
                speedup_wall = [x["seconds"] / y["seconds"] for x, y in zip(b, a)]
                speedup_cpu = [x["cpu_s"] / y["cpu_s"] for x, y in zip(b, a)]
            else:
                speedup_wall = [y[wall_key] / x[wall_key] for x, y in zip(b, a)]
                speedup_cpu = [y[cpu_key] / x[cpu_key] for x, y in zip(b, a)]
            out["measures"][kind] = {
                "rounds": rounds,
                "before_wall": median([x[wall_key] for x in b]), "after_wall": median([x[wall_key] for x in a]),
                "before_cpu": median([x[cpu_key] for x in b]), "after_cpu": median([x[cpu_key] for x in a]),
                "speedup_wall": median(speedup_wall), "speedup_cpu": median(speedup_cpu),
                "rounds_speedup_wall": [round(x, 3) for x in speedup_wall],
                "load_1m": [x["load_1m"] for x in b + a],
            }
            log(f"fixes {kind}: {out['measures'][kind]['speedup_wall']:.2f}x wall, {out['measures'][kind]['speedup_cpu']:.2f}x CPU")
    return out


def markdown(r: dict[str, Any]) -> str:
    m = r["measures"]
    lines = [
        "| measure | before (wall) | after (wall) | speed-up (wall) | before (CPU) | after (CPU) | speed-up (CPU) | rounds (speed-up, wall) |",
        "|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    if "plan" in m:
        p = m["plan"]
        lines.append(f"| planning 10,000 jobs on SQLite (s) | {p['before_wall']:.2f} | {p['after_wall']:.2f} | **{p['speedup_wall']:.2f}x** | "
                     f"{p['before_cpu']:.2f} | {p['after_cpu']:.2f} | {p['speedup_cpu']:.2f}x | {spread(p['rounds_speedup_wall'], '{:.2f}')} |")
    for kind, label in (("env", "LunarLander `make_env`, random actions (steps/s)"),
                        ("train", "LunarLander fa job, training steps/s excl. eval")):
        if kind in m:
            e = m[kind]
            lines.append(f"| {label} | {e['before_wall']:,.0f} | {e['after_wall']:,.0f} | **{e['speedup_wall']:.3f}x** | "
                         f"{e['before_cpu']:,.0f} | {e['after_cpu']:,.0f} | {e['speedup_cpu']:.3f}x | {spread(e['rounds_speedup_wall'], '{:.3f}')} |")
    lines += ["", f"Before = the working tree with commit {r['fix_commit'][:10]} reverse-applied; each cell a median over rounds, "
              "each measurement a fresh process, before and after alternating."]
    return "\n".join(lines)


if __name__ == "__main__":
    import argparse

    parser = common.bench_parser()
    parser.add_argument("--fix", help="the fix commit (default: found by its message)")
    parser.add_argument("--measure", choices=("plan", "env", "train"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.measure:
        print(json.dumps(measure(args.measure, args.quick)))
    else:
        common.run_and_report(args, lambda: run(args.quick, args.fix), markdown)
