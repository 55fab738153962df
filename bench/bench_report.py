"""Benchmark `fa report` on a real database and on a bigger one, with where the time goes.

Two databases, each a copy in a temporary folder (the originals are only read):

- ``results/lunarlander.sqlite`` (the LunarLander run: 126 jobs, with PPO diagnostics, attention
  and training episodes as the workers wrote them);
- the same grown to ``--jobs`` (default 258, the paper's curriculum): its jobs copied, rows and
  metrics alike, with new keys and new seeds, so that each condition has more seeds.

Each is reported with ``claims/lunarlander.toml`` in rounds, the code of this checkout and, with
``--before REV``, the code of git revision REV (``git archive`` into the temporary folder, first on
``PYTHONPATH``) side by side in each round, each in a fresh process:

- ``fa report`` wall time, as a user runs it (imports and the terminal summary included);
- in a second process, :func:`fa_cli.report.build_report` with each stage timed (loading, statistics,
  claims, compute, each figure, the tables): where the time goes.

With ``--before``, each round also checks that both wrote byte-identical files. The cores may be
shared: the load average is printed beside every round, the comparison is the ratio within rounds,
and each ``fa report`` also gives its CPU time (one process, one thread: about its wall time on
quiet cores).

    .venv/bin/python bench/bench_report.py [--rounds 3] [--jobs 258] [--before main] [--json FILE]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import resource
import shutil
import sqlite3
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import common  # noqa: F401  (puts the checkout on sys.path)
from common import REPO, load_average, median

DATABASE = REPO / "results" / "lunarlander.sqlite"
CLAIMS = REPO / "claims" / "lunarlander.toml"

# The stages of build_report, by the names it calls them under in fa_cli.report (and its helpers'),
# in this layout and in older revisions' (a module or name a revision lacks is skipped).
STAGES = {
    "fa_cli.report": ["load_claims", "load_runs", "summarize", "mark_collapsed", "choose_attention", "load_compute", "load_provenance",
                      "load_sittings", "write_tables", "write_versus", "write_ranking", "write_late_table",
                      "write_index"],
    "fa_cli.report.claims": ["load_claims", "evaluate", "write"],
    "fa_cli.report.figures": ["clean_figures", "noise_grid_figure", "stack_sweep_figure", "ablation_figure",
                              "robustness_figure", "attention_figure", "diagnostics_figures"],
    "fa_cli.diagnostics": ["diagnostics_figures"],
}


def grow(source: Path, target: Path, n_jobs: int) -> None:
    """Copy ``source`` to ``target`` and copy its jobs (rows, attempts and metrics; not checkpoints) until
    it holds ``n_jobs``: each copy a new key and seed (seed + 3 x the copy's round), its condition the same."""
    shutil.copy(source, target)
    db = sqlite3.connect(target)
    ids = [row[0] for row in db.execute("select id from jobs order by id")]
    columns = [row[1] for row in db.execute("pragma table_info(jobs)") if row[1] != "id"]
    made, generation = len(ids), 0
    while made < n_jobs:
        generation += 1
        for old in ids:
            if made >= n_jobs:
                break
            quoted = ", ".join(f'"{c}"' for c in columns)
            values = dict(zip(columns, db.execute(f"select {quoted} from jobs where id = ?", (old,)).fetchone()))
            config = json.loads(values["config"])
            config["seed"] = values["seed"] = values["seed"] + 3 * generation
            values["config"] = json.dumps(config)
            values["key"] = hashlib.sha256(f"{values['key']}/{generation}".encode()).hexdigest()[:32]
            new = db.execute(f"insert into jobs ({quoted}) values ({', '.join('?' * len(columns))})",
                             [values[c] for c in columns]).lastrowid
            for table in ("attempts", "metrics"):
                cols = [row[1] for row in db.execute(f"pragma table_info({table})") if row[1] not in ("id", "job_id")]
                db.execute(f"insert into {table} (job_id, {', '.join(cols)}) select ?, {', '.join(cols)} from {table} "
                           "where job_id = ? order by id", (new, old))
            made += 1
    db.commit()
    db.close()


def child(db: str, out: str) -> None:
    """In this process: build_report with every stage timed; print the timings as JSON."""
    import importlib

    timings: dict[str, float] = {}

    def timed(name: str, fn: Any) -> Any:
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            started = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                timings[name] = timings.get(name, 0.0) + time.perf_counter() - started
        return wrapper

    started = time.perf_counter()
    report = importlib.import_module("fa_cli.report")  # (the package fa_cli has a function report too)
    print(f"code: {Path(report.__file__).parent}", file=sys.stderr)

    imports = time.perf_counter() - started
    for module_name, names in STAGES.items():
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError:
            continue
        for name in names:
            if hasattr(module, name):
                setattr(module, name, timed(f"{module_name.split('.')[-1]}.{name}", getattr(module, name)))
    cpu, started = time.process_time(), time.perf_counter()
    report.build_report(db, out, claims_file=CLAIMS)
    total = time.perf_counter() - started
    print(json.dumps({"imports": imports, "build_report": total, "cpu": time.process_time() - cpu, "stages": timings}))


def hashes(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir()) if p.is_file()}


def one_round(code: str, pythonpath: str | None, db: Path, tmp: Path, tag: str) -> dict[str, Any]:
    env = {**os.environ, "COLUMNS": "120"}
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    out = tmp / f"cli-{tag}"
    shutil.rmtree(out, ignore_errors=True)
    started, children = time.perf_counter(), resource.getrusage(resource.RUSAGE_CHILDREN)
    run = subprocess.run([sys.executable, "-c", "import sys; from fa_cli.cli import main; sys.argv[0] = 'fa'; main()", "report", "--db", str(db), "--out",
                          str(out), "--claims", str(CLAIMS)], env=env, capture_output=True, text=True, cwd=tmp)
    wall, after = time.perf_counter() - started, resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = after.ru_utime + after.ru_stime - children.ru_utime - children.ru_stime  # what quiet cores would take
    if run.returncode != 0:
        raise SystemExit(f"fa report ({code}) failed: {run.stderr[-2000:]}")
    staged = tmp / f"staged-{tag}"
    shutil.rmtree(staged, ignore_errors=True)
    # Run from the temporary folder: `python -c` puts the current folder first on sys.path, before PYTHONPATH.
    stages = subprocess.run([sys.executable, __file__, "--child", str(db), str(staged)], env=env, capture_output=True,
                            text=True, cwd=tmp)
    if stages.returncode != 0:
        raise SystemExit(f"build_report ({code}) failed: {stages.stderr[-2000:]}")
    return {"code": code, "cli_wall_s": wall, "cli_cpu_s": cpu, **json.loads(stages.stdout.splitlines()[-1]), "load_1m": load_average()[0],
            "hashes": hashes(out)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--jobs", type=int, default=258, help="jobs in the grown database")
    parser.add_argument("--before", help="a git revision to compare with, side by side in each round")
    parser.add_argument("--json", type=Path, help="write the rounds here")
    parser.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(*args.child)
        return
    with tempfile.TemporaryDirectory() as name:
        tmp = Path(name)
        codes = [("this checkout", None)]
        if args.before:
            export = tmp / "before"
            export.mkdir()
            archive = subprocess.run(["git", "-C", str(REPO), "archive", args.before], capture_output=True, check=True).stdout
            subprocess.run(["tar", "-x", "-C", str(export)], input=archive, check=True)
            codes.append((args.before, str(export)))
        databases = {"lunarlander (126 jobs)": tmp / "lunarlander.sqlite", f"grown ({args.jobs} jobs)": tmp / "grown.sqlite"}
        shutil.copy(DATABASE, databases["lunarlander (126 jobs)"])
        grow(DATABASE, databases[f"grown ({args.jobs} jobs)"], args.jobs)
        results: dict[str, list[dict[str, Any]]] = {}
        for r in range(args.rounds):
            for label, db in databases.items():
                order = codes if r % 2 == 0 else codes[::-1]  # each round starts with the other one
                got = [one_round(code, path, db, tmp, f"{i}") for i, (code, path) in enumerate(order)]
                if len(got) == 2 and got[0]["hashes"] != got[1]["hashes"]:
                    differ = sorted(k for k in got[0]["hashes"] if got[0]["hashes"].get(k) != got[1]["hashes"].get(k))
                    raise SystemExit(f"{label}: the two revisions wrote different files: {differ}")
                for g in got:
                    results.setdefault(f"{label}|{g['code']}", []).append({k: v for k, v in g.items() if k != "hashes"})
                    print(f"round {r + 1} {label} {g['code']}: fa report {g['cli_wall_s']:.1f} s wall ({g['cli_cpu_s']:.1f} s CPU), build_report "
                          f"{g['build_report']:.1f} s ({g['cpu']:.1f} s CPU), load {g['load_1m']:.1f}", flush=True)
                if len(got) == 2:
                    then, now = _by(got, codes[1][0]), _by(got, codes[0][0])
                    print(f"round {r + 1} {label}: identical files; {codes[1][0]} / this checkout: wall "
                          f"{then['cli_wall_s'] / now['cli_wall_s']:.2f}x, CPU {then['cli_cpu_s'] / now['cli_cpu_s']:.2f}x", flush=True)
        print()
        for key, rounds in results.items():
            stages: dict[str, list[float]] = {}
            for row in rounds:
                for stage, seconds in row["stages"].items():
                    stages.setdefault(stage, []).append(seconds)
            top = sorted(((median(v), k) for k, v in stages.items()), reverse=True)[:8]
            print(f"{key.replace('|', ', ')}: fa report {median([x['cli_wall_s'] for x in rounds]):.1f} s wall, "
                  f"{median([x['cli_cpu_s'] for x in rounds]):.1f} s CPU (medians of {len(rounds)}), build_report {median([x['build_report'] for x in rounds]):.1f} s; "
                  "where: " + ", ".join(f"{k} {s:.2f}" for s, k in top))
        if args.json:
            args.json.write_text(json.dumps(results, indent=2) + "\n")


def _by(rounds: list[dict[str, Any]], code: str) -> dict[str, Any]:
    return next(g for g in rounds if g["code"] == code)


if __name__ == "__main__":
    main()
