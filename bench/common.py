"""Helpers shared by the benchmarks that ``bench/run_all.py`` runs.

Every figure in BENCHMARKS.md is a median over rounds, and every comparison is a
ratio of two things measured side by side in the same rounds (A, B, A, B, ...),
so that load from other processes on a shared machine hits both alike. Each
benchmark module has ``run(quick: bool) -> dict`` (JSON-able) and
``markdown(result: dict) -> str``; run as a script it prints the JSON.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
PYTHON = sys.executable
PG_ADMIN_URL = os.environ.get("FA_BENCH_PG_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/postgres")

if str(REPO) not in sys.path:  # run from a checkout without installing; appended, so PYTHONPATH wins
    sys.path.append(str(REPO))  # (bench_fixes.py points it at the code before a fix)


def median(values: Sequence[float]) -> float:
    return float(statistics.median(values)) if values else float("nan")


def spread(values: Sequence[float], fmt: str = "{:.0f}") -> str:
    """The rounds' values, for the table's 'rounds' column."""
    return ", ".join(fmt.format(v) for v in values)


def load_average() -> tuple[float, float, float]:
    return os.getloadavg()


@contextmanager
def timed() -> Iterator[dict[str, float]]:
    """``with timed() as t: ...`` gives ``t['wall']`` and ``t['cpu']`` (this process) in seconds."""
    box: dict[str, float] = {}
    wall, cpu = time.perf_counter(), time.process_time()
    try:
        yield box
    finally:
        box["wall"] = time.perf_counter() - wall
        box["cpu"] = time.process_time() - cpu


def cpu_model() -> str:
    from fa_cli.host import cpu_model as model  # the one reader of /proc/cpuinfo

    return model()


def memory_gib() -> float:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                return int(line.split()[1]) / 1024 / 1024
    except OSError:
        pass
    return float("nan")


def machine() -> dict[str, Any]:
    """What the figures were measured on, including how loaded it was."""
    import gymnasium
    import sqlalchemy
    import stable_baselines3
    import torch

    try:
        pg = subprocess.run(
            ["psql", "-h", "127.0.0.1", "-U", "postgres", "-tAc", "show server_version"],
            capture_output=True, text=True, timeout=10,
        ).stdout.strip() or None
    except (OSError, subprocess.TimeoutExpired):
        pg = None
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
    except OSError:
        commit = ""
    return {
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "memory_gib": round(memory_gib(), 1),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "sb3": stable_baselines3.__version__,
        "gymnasium": gymnasium.__version__,
        "sqlalchemy": sqlalchemy.__version__,
        "postgresql": pg,
        "kernel": platform.release(),
        "load_average": [round(x, 2) for x in load_average()],
        "commit": commit,
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
    }


def busy_processes(limit: int = 6, sample_s: float = 2.0) -> list[str]:
    """The other processes using CPU now (sampled from /proc over ``sample_s``), to say what shared the machine."""
    tick = os.sysconf("SC_CLK_TCK")

    def cpu_ticks() -> dict[int, int]:
        ticks = {}
        for entry in Path("/proc").iterdir():
            if entry.name.isdigit():
                try:
                    fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
                    ticks[int(entry.name)] = int(fields[11]) + int(fields[12])  # utime + stime
                except (OSError, IndexError, ValueError):
                    pass
        return ticks

    mine = {os.getpid(), os.getppid()}
    try:
        before = cpu_ticks()
        time.sleep(sample_s)
        after = cpu_ticks()
    except OSError:
        return []
    busy = []
    for pid, t in after.items():
        share = (t - before.get(pid, t)) / tick / sample_s * 100
        if pid in mine or share < 5:
            continue
        try:
            args = (Path("/proc") / str(pid) / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
        except OSError:
            continue
        busy.append((share, args[:110] or f"pid {pid}"))
    return [f"{share:.0f}% {args}" for share, args in sorted(busy, reverse=True)[:limit]]


def describe(module: Any) -> str:
    """A benchmark's docstring as Markdown: without its title line and its usage lines."""
    paragraphs = (module.__doc__ or "").strip().split("\n\n")[1:]
    kept = [p for p in paragraphs if ".venv/bin/python" not in p]
    text = "\n\n".join(kept).replace("``", "`")
    for role in (":func:", ":class:", ":meth:", ":data:", ":mod:"):
        text = text.replace(role, "")
    return text


def interleave(rounds: int, contenders: dict[str, Callable[[int], dict[str, Any]]], *, label: str = "") -> dict[str, list[dict[str, Any]]]:
    """Run each contender once per round, in turn (round r starts with a different
    one each time, so neither always goes first); returns each one's list of results."""
    names = list(contenders)
    results: dict[str, list[dict[str, Any]]] = {n: [] for n in names}
    for r in range(rounds):
        order = names[r % len(names):] + names[: r % len(names)]
        for name in order:
            result = contenders[name](r)
            result["load_1m"] = round(load_average()[0], 2)
            results[name].append(result)
            shown = {k: (round(v, 3) if isinstance(v, float) else v) for k, v in result.items() if not isinstance(v, (list, dict))}
            log(f"{label} round {r + 1}/{rounds} {name}: {shown}")
    return results


def _load_module(path: Path, name: str) -> Any:
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    assert spec.loader is not None
    spec.loader.exec_module(module)
    return module


def load_nets_copy(path: Path) -> Any:
    """Another copy of fa_cli/nets.py (``--baseline``), loaded as its own module beside the current one.

    Where the copy sits in a copy of the whole package (``git archive REV fa_cli | tar -x -C
    /tmp/before``), its own ``native.py`` and C kernel source come with it, so the baseline runs
    the kernel of its revision, not the current one.
    """
    module = _load_module(path, "nets_baseline")
    if (path.parent / "native.py").exists() and hasattr(module, "native"):
        module.native = load_native_copy(path.parent)
    return module


def load_native_copy(package: Path) -> Any:
    """The ``native`` module of another copy of fa_cli: it builds and loads that copy's own C kernel source."""
    return _load_module(package / "native.py", "native_baseline")


def log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def bench_parser() -> argparse.ArgumentParser:
    """The options every benchmark takes: ``[--quick] [--json FILE]``; add your own."""
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--json", type=Path, help="write the result here")
    return parser


def run_and_report(args: Any, run: Callable[[], dict[str, Any]], markdown: Callable[[dict[str, Any]], str]) -> None:
    """Run one benchmark, stamp its duration and load, write its JSON (``--json``) and print its Markdown."""
    started, load_start = time.perf_counter(), load_average()[0]
    result = run()
    result["seconds"] = round(time.perf_counter() - started, 1)
    result["load_1m_start_end"] = [round(load_start, 2), round(load_average()[0], 2)]
    result["quick"] = args.quick
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    print(markdown(result))


def main_for(run: Callable[[bool], dict[str, Any]], markdown: Callable[[dict[str, Any]], str]) -> None:
    """Command line of a benchmark with no options of its own."""
    args = bench_parser().parse_args()
    run_and_report(args, lambda: run(args.quick), markdown)
