"""The grouped engine against the SB3 path over a full budget: do they reach the same returns?

The third of the grouped engine's exactness proofs, the statistical one: the same jobs (LunarLander
PPO on clean observations and Frame Attention under 20 appended uniform-noise features, frame
stack 4, the paper's presets and budget, seeds 0 to N-1) trained once by each engine, each engine
in its own database (``engine`` is not part of a job's key: one database holds a run once). Per
condition it compares the claims' primary endpoint (a seed's mean eval return over the last 25% of
its eval points), seed by seed:

- the paired difference grouped - SB3 over the seeds, with its t 95% interval;
- the seed-to-seed spread: the range of the SB3 path's seeds.

The proof holds for a condition when the interval contains 0 and is narrower than that range.
Training is real and takes hours at the default budget (about 5 CPU-hours for 5 seeds on two
cores); ``--quick`` runs a tiny budget to show that it works, and proves nothing.

    .venv/bin/python bench/bench_engine_proof.py                 # 5 seeds at 1,015,808 steps, 2 workers
    .venv/bin/python bench/bench_engine_proof.py --quick         # 2 seeds, 16,384 steps
    .venv/bin/python bench/bench_engine_proof.py --dir DIR       # keep (and resume) the two databases in DIR
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from pathlib import Path
from typing import Any

import common  # noqa: F401  (puts the checkout on sys.path)
from common import log, machine

RESULTS = Path(__file__).resolve().parent / "results"
ENGINES = ("sb3", "grouped")
CONDITIONS = {
    "mlp clean": {"arch": "mlp", "noise": None},
    "frame_attention uniform-20": {"arch": "frame_attention", "noise": "uniform"},
}


def spec_text(engine: str, seeds: int, timesteps: int | None, quick: bool) -> str:
    """The spec both databases are planned from, but for its engine."""
    budget = f"timesteps = {timesteps}\n" if timesteps else ""
    small = "n_envs = 4\nppo = { n_steps = 256 }\n" if quick else ""
    lines = [f'[defaults]\nseeds = {list(range(seeds))}\nenv = "LunarLanderContinuous-v3"\nframe_stack = 4\n'
             f'engine = "{engine}"\neval_points = {2 if quick else 20}\neval_episodes = 5\n{budget}{small}']
    for name, c in CONDITIONS.items():
        noise = '\nnoise = { type = "uniform", dims = [20], mode = "append" }' if c["noise"] else ""
        lines.append(f'[[phase]]\nname = "{name.replace(" ", "-")}"\narch = "{c["arch"]}"{noise}\n')
    return "\n".join(lines)


def endpoints(db: Path) -> dict[str, dict[int, float]]:
    """Per condition, each finished seed's primary endpoint."""
    from fa_cli.db.engine import open_store
    from fa_cli.report.behaviour import endpoint_value
    from fa_cli.report.claims_file import DEFAULT_ENDPOINTS
    from fa_cli.report.data import load_runs

    store = open_store(str(db), create=False)
    try:
        runs = load_runs(store, "eval")
    finally:
        store.dispose()
    out: dict[str, dict[int, float]] = {name: {} for name in CONDITIONS}
    for run in runs:
        if run.status != "done":
            continue
        name = f"{run.condition.arch} {'clean' if run.condition.clean else run.condition.noise_label}"
        if name in out:
            out[name][run.seed] = float(endpoint_value(run, DEFAULT_ENDPOINTS[0]))
    return out


def compare(sb3: dict[int, float], grouped: dict[int, float]) -> dict[str, Any]:
    """The paired difference grouped - SB3 with its t interval, against the SB3 seeds' range."""
    import numpy as np
    import scipy.stats

    seeds = sorted(set(sb3) & set(grouped))
    diff = np.array([grouped[s] - sb3[s] for s in seeds])
    spread = float(max(sb3.values()) - min(sb3.values())) if len(sb3) > 1 else math.nan
    out: dict[str, Any] = {"seeds": seeds, "sb3": [sb3[s] for s in seeds], "grouped": [grouped[s] for s in seeds],
                           "spread_sb3": spread, "mean_difference": float(diff.mean()) if len(diff) else math.nan}
    if len(diff) < 2:
        return {**out, "low": math.nan, "high": math.nan, "holds": None}
    half = float(scipy.stats.t.ppf(0.975, len(diff) - 1) * diff.std(ddof=1) / math.sqrt(len(diff)))
    low, high = float(diff.mean() - half), float(diff.mean() + half)
    return {**out, "low": low, "high": high, "holds": bool(low <= 0 <= high and high - low < spread)}


def run(args: argparse.Namespace, folder: Path) -> dict[str, Any]:
    import fa_cli

    seeds = 2 if args.quick else args.seeds
    timesteps = 16384 if args.quick else args.timesteps
    found: dict[str, dict[str, dict[int, float]]] = {}
    seconds: dict[str, float] = {}
    for engine in ENGINES:
        spec, db = folder / f"proof-{engine}.toml", folder / f"proof-{engine}.sqlite"
        spec.write_text(spec_text(engine, seeds, timesteps, args.quick))
        fa_cli.plan(str(spec), db=str(db))  # idempotent: a rerun on the same folder resumes
        started = time.perf_counter()
        log(f"training the {engine} path's jobs into {db}")
        status = fa_cli.work(str(db), workers=args.workers, exit_when_empty=True)
        seconds[engine] = round(time.perf_counter() - started, 1)
        if status != 0:
            raise SystemExit(f"fa work on {db} exited {status}")
        found[engine] = endpoints(db)
    return {"machine": machine(), "seeds": seeds, "timesteps": timesteps, "quick": args.quick, "seconds": seconds,
            "conditions": {name: compare(found["sb3"][name], found["grouped"][name]) for name in CONDITIONS}}


def markdown(result: dict[str, Any]) -> str:
    lines = [f"The grouped engine against the SB3 path, {result['seeds']} seeds a condition"
             + (", quick (a tiny budget: proves nothing)" if result["quick"] else ""), "",
             "| condition | seeds | SB3 path (each seed) | grouped (each seed) | grouped - SB3, paired [95% CI] | SB3 seeds' range | holds |",
             "|---|---|---|---|---|---|---|"]
    for name, c in result["conditions"].items():
        interval = "" if math.isnan(c["low"]) else f" [{c['low']:.1f}, {c['high']:.1f}]"
        lines.append(f"| {name} | {len(c['seeds'])} | {', '.join(f'{v:.1f}' for v in c['sb3'])} | "
                     f"{', '.join(f'{v:.1f}' for v in c['grouped'])} | {c['mean_difference']:+.1f}{interval} | "
                     f"{c['spread_sb3']:.1f} | {'-' if c['holds'] is None else 'yes' if c['holds'] else 'no'} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2 seeds of 16,384 steps: shows it runs")
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--timesteps", type=int, default=None, help="default: the preset's (1,015,808)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--dir", type=Path, default=None, help="where the two databases go (default: a temporary folder)")
    parser.add_argument("--json", type=Path, default=RESULTS / "engine_proof.json")
    args = parser.parse_args()
    if args.dir is not None:
        args.dir.mkdir(parents=True, exist_ok=True)
        result = run(args, args.dir)
    else:
        with tempfile.TemporaryDirectory() as tmp:
            result = run(args, Path(tmp))
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2) + "\n")
    print(markdown(result))


if __name__ == "__main__":
    main()
