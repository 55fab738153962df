"""The queue: planning, concurrent claims, and ``fa status`` / ``fa report`` on a full database.

- plan: ``expand_spec`` + ``add_jobs`` of a 10,000-job spec (2 envs x 5 archs x
  frame stacks 1-5 x uniform/gaussian noise at 10, 20, 40, 100 dims x 25 seeds)
  into a fresh SQLite file (target < 2 s), the same into a fresh PostgreSQL
  database, and the ``fa plan`` command (a new Python process: imports included);
- claims: 8 worker processes (spawned, each with its own engine) drain a queue
  with the test suite's payload (``claim`` + ``heartbeat`` + ``record_progress``
  final with a tiny checkpoint; tests/test_queue.py ``drain``); the clock starts
  when all 8 are connected and released together and stops at the last finish,
  so process start-up is left out. One process draining alone is the reference;
- status and report: on the database ``bench/bench_report.py`` builds (200
  finished jobs, 10 eval points each with behaviour and attention matrices,
  2,000 training episodes each), ``fa status`` and ``fa report`` as commands
  (subprocesses, imports included) and ``collect_status`` / ``build_report`` in
  this process (target: report < 10 s).

    .venv/bin/python bench/bench_queue.py [--quick] [--json out.json]
"""

from __future__ import annotations

import importlib
import multiprocessing as mp
import os
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402
from common import PG_ADMIN_URL, PYTHON, REPO, interleave, log, median, spread  # noqa: E402

PLAN_SPEC = """
[defaults]
seeds = 25

[[phase]]
name = "bench-plan"
env = ["LunarLanderContinuous-v3", "AntBulletEnv-v0"]
arch = ["mlp", "frame_attention", "feature_attention", "selective_attention", "hard_gated_attention"]
frame_stack = [1, 2, 3, 4, 5]
noise = { type = ["uniform", "gaussian"], dims = [10, 20, 40, 100] }
"""


# --- databases --------------------------------------------------------------------------


class PgDatabases:
    """Fresh PostgreSQL databases, dropped at exit; None when the server does not answer."""

    def __init__(self) -> None:
        self.names: list[str] = []
        self.engine = None
        try:
            from sqlalchemy import create_engine, text

            self.engine = create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT")
            with self.engine.connect() as conn:
                conn.execute(text("select 1"))
        except Exception as exc:  # no server, no driver: the PostgreSQL figures are skipped
            log(f"PostgreSQL at {PG_ADMIN_URL} not usable, skipping its figures: {exc}")
            self.engine = None

    @property
    def available(self) -> bool:
        return self.engine is not None

    def fresh(self) -> str:
        from sqlalchemy import text

        name = f"fa_bench_{uuid.uuid4().hex[:10]}"
        with self.engine.connect() as conn:
            conn.execute(text(f'CREATE DATABASE "{name}"'))
        self.names.append(name)
        base, _, _ = PG_ADMIN_URL.rpartition("/")
        return f"{base}/{name}"

    def drop_all(self) -> None:
        if self.engine is None:
            return
        from sqlalchemy import text

        with self.engine.connect() as conn:
            for name in self.names:
                conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        self.engine.dispose()


# --- planning ---------------------------------------------------------------------------


def plan_round(url: str, spec: Path) -> dict[str, Any]:
    from fa_cli.queue import add_jobs
    from fa_cli.planning.spec import expand_spec
    from fa_cli.db.engine import open_store

    store = open_store(url)
    started, cpu = time.perf_counter(), time.process_time()
    planned = expand_spec(spec)
    expanded = time.perf_counter()
    result = add_jobs(store, planned)
    finished, cpu = time.perf_counter(), time.process_time() - cpu
    store.dispose()
    added = sum(result.added.values())
    assert added == 10_000, added
    return {"jobs": added, "seconds": finished - started, "cpu_s": cpu, "expand_s": expanded - started, "add_s": finished - expanded}


def plan_cli_round(db: Path, spec: Path) -> dict[str, Any]:
    started = time.perf_counter()
    out = subprocess.run([PYTHON, "-m", "fa_cli.cli", "plan", str(spec), "--db", str(db)], cwd=REPO,
                         capture_output=True, text=True, env={**os.environ, "COLUMNS": "200"})
    assert out.returncode == 0, out.stderr
    return {"seconds": time.perf_counter() - started}


# --- claims -----------------------------------------------------------------------------


def plan_small_jobs(url: str, n: int) -> None:
    from fa_cli import queue
    from fa_cli.config import JobConfig
    from fa_cli.planning.spec import PlannedJob
    from fa_cli.db.engine import open_store

    store = open_store(url)
    queue.add_jobs(store, [PlannedJob.of(JobConfig(env_id="LunarLanderContinuous-v3", seed=i, timesteps=1024, phase="q"))
                           for i in range(n)])
    store.dispose()


def drain(url: str, index: int, ready: Any, go: Any, results: Any, async_commit: bool = False) -> None:
    """tests/test_queue.py's payload, timed: claim until empty; heartbeat; record final progress.

    :param async_commit: PostgreSQL only: ``SET synchronous_commit = off`` on every connection
        (not something fa does; it shows how much of the time is the server's WAL flush per commit)
    """
    from sqlalchemy import event

    from fa_cli import queue
    from fa_cli.db.engine import open_store

    store = open_store(url)
    if async_commit:
        def no_flush(dbapi_connection: Any, _record: Any) -> None:
            with dbapi_connection.cursor() as cursor:
                cursor.execute("SET synchronous_commit = off")
            dbapi_connection.commit()

        event.listen(store.engine, "connect", no_flush)
        store.engine.dispose()  # reconnect with the setting
    with store.read():  # connect (and warm the pool) before the clock starts
        pass
    owner = f"bench-{index}"
    ready.release()
    go.wait()
    started = time.time()
    ran = 0
    while (job := queue.claim(store, owner)) is not None:
        queue.heartbeat(store, job, steps_done=512)
        lease = queue.record_progress(
            store, job, step=job.config.timesteps, checkpoint=b"ckpt",
            metrics=[{"kind": "eval", "timestep": job.config.timesteps, "value": 1.0, "data": {}}], final=True,
        )
        assert lease.held
        ran += 1
    results.put((index, ran, started, time.time()))
    store.dispose()


def claims_round(url: str, processes: int, jobs: int, async_commit: bool = False) -> dict[str, Any]:
    from sqlalchemy import func, select

    from fa_cli.db.engine import open_store
    from fa_cli.db.models import Job

    plan_small_jobs(url, jobs)
    context = mp.get_context("spawn")
    ready, go, results = context.Semaphore(0), context.Event(), context.Queue()
    workers = [context.Process(target=drain, args=(url, i, ready, go, results, async_commit)) for i in range(processes)]
    for w in workers:
        w.start()
    for _ in workers:
        ready.acquire()
    released = time.time()
    go.set()
    rows = [results.get(timeout=600) for _ in workers]
    for w in workers:
        w.join(timeout=60)
    assert all(w.exitcode == 0 for w in workers), "a drain process failed"
    ran = sum(r[1] for r in rows)
    assert ran == jobs, f"{ran} claims for {jobs} jobs"
    store = open_store(url)
    with store.read() as conn:
        done = conn.execute(select(func.count()).where(Job.status == "done", Job.attempts == 1)).scalar_one()
    store.dispose()
    assert done == jobs, f"{done} of {jobs} jobs done exactly once"
    elapsed = max(r[3] for r in rows) - released
    return {"processes": processes, "jobs": jobs, "seconds": elapsed, "claims_per_s": jobs / elapsed}


# --- status and report ------------------------------------------------------------------


def command_round(*args: str) -> dict[str, Any]:
    started = time.perf_counter()
    out = subprocess.run([PYTHON, "-m", "fa_cli.cli", *args], cwd=REPO, capture_output=True, text=True,
                         env={**os.environ, "COLUMNS": "200"})
    assert out.returncode == 0, out.stderr[-2000:]
    return {"seconds": time.perf_counter() - started}


def library_status_round(db: Path) -> dict[str, Any]:
    from fa_cli.watch.status import collect_status
    from fa_cli.db.engine import open_store

    store = open_store(str(db), create=False)
    started = time.perf_counter()
    collect_status(store)
    seconds = time.perf_counter() - started
    store.dispose()
    return {"seconds": seconds}


def library_report_round(db: Path, out: Path, metric: str) -> dict[str, Any]:
    from fa_cli.report import build_report

    started, cpu = time.perf_counter(), time.process_time()
    build_report(str(db), out, metric=metric)
    return {"seconds": time.perf_counter() - started, "cpu_s": time.process_time() - cpu}


# --- all of it --------------------------------------------------------------------------


def summarize(rows: list[dict[str, Any]], key: str = "seconds") -> dict[str, Any]:
    return {"median": median([r[key] for r in rows]), "rounds": [round(r[key], 3) for r in rows]}


def run(quick: bool) -> dict[str, Any]:
    from bench_report import build_database

    # Warm imports, so that no round pays for them: expand_spec's trial builds (fa_cli.planning.preflight)
    # import torch and SB3, and build_report the report's modules.
    for module in ("fa_cli.nets.frame_attention", "fa_cli.report"):
        importlib.import_module(module)

    rounds = 3
    claim_rounds = 2 if quick else 3  # each round spawns 8 + 1 processes per database
    claim_jobs = 300 if quick else 1000
    out: dict[str, Any] = {"rounds": rounds, "claim_rounds": claim_rounds, "claim_jobs": claim_jobs}
    pg = PgDatabases()
    out["postgresql"] = pg.available
    try:
        with tempfile.TemporaryDirectory(prefix="fa-bench-queue-") as tmp:
            work = Path(tmp)
            spec = work / "plan10k.toml"
            spec.write_text(PLAN_SPEC)
            contenders = {
                "sqlite": lambda r: plan_round(f"sqlite:///{work / f'plan-{r}.sqlite'}", spec),
                "cli": lambda r: plan_cli_round(work / f"plan-cli-{r}.sqlite", spec),
            }
            if pg.available:
                contenders["postgresql"] = lambda r: plan_round(pg.fresh(), spec)
            plan = interleave(rounds, contenders, label="plan 10k")
            out["plan"] = {name: {**summarize(rows), **({k: median([x[k] for x in rows]) for k in ("cpu_s", "expand_s", "add_s")}
                                                        if name != "cli" else {})}
                           for name, rows in plan.items()}

            contenders = {
                "sqlite_8": lambda r: claims_round(f"sqlite:///{work / f'claims8-{r}.sqlite'}", 8, claim_jobs),
                "sqlite_1": lambda r: claims_round(f"sqlite:///{work / f'claims1-{r}.sqlite'}", 1, claim_jobs),
            }
            if pg.available:
                contenders["postgresql_8"] = lambda r: claims_round(pg.fresh(), 8, claim_jobs)
                contenders["postgresql_1"] = lambda r: claims_round(pg.fresh(), 1, claim_jobs)
                contenders["postgresql_1_async"] = lambda r: claims_round(pg.fresh(), 1, claim_jobs, async_commit=True)
            claims = interleave(claim_rounds, contenders, label="claims")
            out["claims"] = {name: summarize(rows, "claims_per_s") for name, rows in claims.items()}

            db = work / "report.sqlite"
            started = time.perf_counter()
            build_database(db, 200, 10, 2000)
            out["report_db"] = {"jobs": 200, "evals": 10, "episodes": 2000, "mb": round(db.stat().st_size / 1e6, 1),
                                "build_s": round(time.perf_counter() - started, 1)}
            log(f"report database built: {out['report_db']}")
            contenders = {
                "fa status": lambda r: command_round("status", "--db", str(db)),
                "collect_status": lambda r: library_status_round(db),
                "fa report": lambda r: command_round("report", "--db", str(db), "--out", str(work / f"cli-report-{r}")),
                "build_report eval": lambda r: library_report_round(db, work / f"lib-report-eval-{r}", "eval"),
                "build_report train": lambda r: library_report_round(db, work / f"lib-report-train-{r}", "train"),
            }
            views = interleave(2 if quick else rounds, contenders, label="status/report")
            out["views"] = {name: summarize(rows) for name, rows in views.items()}
            out["load_1m"] = [x["load_1m"] for group in (plan, claims, views) for rows in group.values() for x in rows]
            for name in ("build_report eval", "build_report train"):
                out["views"][name]["cpu_s"] = median([x["cpu_s"] for x in views[name]])
    finally:
        pg.drop_all()
    return out


def markdown(r: dict[str, Any]) -> str:
    p = r["plan"]
    lines = [
        "| planning 10,000 jobs | seconds (wall) | CPU s | expand_spec | add_jobs | rounds (s) | target |",
        "|---|---:|---:|---:|---:|---|---|",
        f"| expand_spec + add_jobs, fresh SQLite | **{p['sqlite']['median']:.2f}** | {p['sqlite']['cpu_s']:.2f} | {p['sqlite']['expand_s']:.2f} | "
        f"{p['sqlite']['add_s']:.2f} | {spread(p['sqlite']['rounds'], '{:.2f}')} | < 2 s: "
        f"{'met' if p['sqlite']['median'] < 2 else 'missed'} |",
    ]
    if "postgresql" in p:
        lines.append(f"| expand_spec + add_jobs, fresh PostgreSQL | {p['postgresql']['median']:.2f} | {p['postgresql']['cpu_s']:.2f} | "
                     f"{p['postgresql']['expand_s']:.2f} | {p['postgresql']['add_s']:.2f} | {spread(p['postgresql']['rounds'], '{:.2f}')} | |")
    lines.append(f"| `fa plan` command, fresh SQLite (new process: imports included) | {p['cli']['median']:.2f} | | | | "
                 f"{spread(p['cli']['rounds'], '{:.2f}')} | |")
    c = r["claims"]
    lines += ["", f"| claims ({r['claim_jobs']:,} jobs: claim + heartbeat + final record_progress) | claims/s | rounds |", "|---|---:|---|"]
    names = {"sqlite_8": "SQLite, 8 processes", "sqlite_1": "SQLite, 1 process",
             "postgresql_8": "PostgreSQL, 8 processes", "postgresql_1": "PostgreSQL, 1 process",
             "postgresql_1_async": "PostgreSQL, 1 process, `synchronous_commit = off` (to locate the bound; fa does not set it)"}
    for key, label in names.items():
        if key in c:
            bold = "" if key.endswith("async") else "**"
            lines.append(f"| {label} | {bold}{c[key]['median']:,.0f}{bold} | {spread(c[key]['rounds'])} |")
    if "postgresql_1_async" in c:
        flush = c['postgresql_1_async']['median'] / c['postgresql_1']['median']
        lines += ["", f"Each job is 3 transactions (claim, heartbeat, final progress). On PostgreSQL every commit waits for "
                  f"the server's WAL flush (`synchronous_commit = on`, fdatasync); without that wait the same process makes "
                  f"{flush:.1f}x the claims in this run, so the flush is {'most' if flush >= 1.5 else 'part'} of a "
                  f"single process's time (the rest: SQLAlchemy and psycopg on a shared CPU, and round trips). Concurrent "
                  f"processes share flushes (group commit): 8 processes make "
                  f"{c['postgresql_8']['median'] / c['postgresql_1']['median']:.1f}x the claims of 1. On SQLite (WAL, "
                  f"`synchronous=NORMAL`: no flush per commit) writers take turns on one write lock (`BEGIN IMMEDIATE`): "
                  f"8 processes make {c['sqlite_8']['median'] / c['sqlite_1']['median']:.2f}x the claims of 1, the rest is "
                  f"waiting for the lock and for the 2 cores. A real job makes a transaction every 10 s (heartbeat) at most; "
                  f"these rates are the queue's ceiling, far above what training needs."]
    v, db = r["views"], r["report_db"]
    lines += ["", f"| on {db['jobs']} finished jobs ({db['evals']} evals + {db['episodes']:,} training episodes each, "
              f"{db['mb']} MB SQLite) | seconds | rounds (s) |", "|---|---:|---|"]
    for name, label in (("fa status", "`fa status` command"), ("collect_status", "`collect_status` (library)"),
                        ("fa report", "`fa report` command (eval curves)"),
                        ("build_report eval", "`build_report --metric eval` (library)"),
                        ("build_report train", "`build_report --metric train` (library)")):
        extra = f" (CPU {v[name]['cpu_s']:.2f} s)" if "cpu_s" in v[name] else ""
        bold = "**" if name == "fa report" else ""
        lines.append(f"| {label} | {bold}{v[name]['median']:.2f}{bold}{extra} | {spread(v[name]['rounds'], '{:.2f}')} |")
    met = "met" if v["fa report"]["median"] < 10 else "missed"
    lines += ["", f"Target `fa report` < 10 s: **{met}**. Building that database took {db['build_s']:.0f} s (not counted)."]
    return "\n".join(lines)


if __name__ == "__main__":
    common.main_for(run, markdown)
