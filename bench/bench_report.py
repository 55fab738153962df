"""Benchmark `fa report` (fa_cli.report.build_report) on a synthetic database of finished jobs.

Builds, in a temporary folder, a SQLite database shaped like a paper-scale
curriculum: 200 finished jobs by default (both envs; PPO at stacks 1-6 on clean
observations; PPO and Frame Attention under ramp, uniform and gaussian noise at
10, 20, 40, 100 dims; then Feature-Attention, seeds 0-3), each with 10 eval rows
(episode returns, behaviour and, for attention archs, the noise share and a full
d x d attention matrix, as the worker writes them) and 2000 training episodes.
The numbers are synthetic curves; only the time matters. Then it times
build_report for --metric eval and --metric train.

    .venv/bin/python bench/bench_report.py [--jobs 200] [--evals 10] [--episodes 2000]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from itertools import product
from pathlib import Path

import numpy as np
from sqlalchemy import insert

from fa_cli.config import JobConfig, NoiseConfig
from fa_cli.presets import ANT, LUNAR
from fa_cli.report import build_report
from fa_cli.db.engine import open_store
from fa_cli.db.models import Job, Metric

OBS_DIM = {ANT: 28, LUNAR: 8}
BUDGET = {ANT: 4_000_000, LUNAR: 1_000_000}


def curriculum() -> list[tuple[str, str, int, NoiseConfig]]:
    conditions = []
    for env in (ANT, LUNAR):
        conditions += [(env, "mlp", f, NoiseConfig()) for f in range(1, 7)]
        conditions.append((env, "frame_attention", 4, NoiseConfig()))
        for kind, dims, arch in product(("ramp", "uniform", "gaussian"), (10, 20, 40, 100), ("mlp", "frame_attention")):
            conditions.append((env, arch, 4, NoiseConfig(kind, dims)))
    for env, kind, dims in product((ANT, LUNAR), ("uniform", "gaussian"), (20, 40)):
        conditions.append((env, "feature_attention", 4, NoiseConfig(kind, dims)))
    return conditions


def build_database(path: Path, n_jobs: int, n_evals: int, n_episodes: int) -> None:
    rng = np.random.default_rng(0)
    store = open_store(str(path))
    jobs = [(c, seed) for seed in range(4) for c in curriculum()][:n_jobs]
    with store.write() as conn:
        for (env, arch, stack, noise), seed in jobs:
            cfg = JobConfig(env_id=env, arch=arch, frame_stack=stack, noise=noise, seed=seed,
                            timesteps=BUDGET[env], eval_points=n_evals, phase="bench")
            d = OBS_DIM[env] + noise.dims
            noisy = sorted(rng.choice(d, noise.dims, replace=False).tolist()) if noise.dims else []
            job_id = conn.execute(insert(Job).values(
                key=cfg.key, phase=cfg.phase, env_id=env, arch=arch, condition=cfg.condition, seed=seed,
                config=cfg.to_dict(), status="done", timesteps=cfg.timesteps, steps_done=cfg.timesteps,
                noisy_positions=noisy,
            )).inserted_primary_key[0]
            top = 2500.0 if env == ANT else 250.0
            rows = []
            for i in range(1, n_evals + 1):
                step = cfg.timesteps * i // n_evals  # evenly spaced, the last at the budget
                returns = (top * i / n_evals + rng.normal(0, top / 20, cfg.eval_episodes)).tolist()
                behaviour = ({"forward_distance": float(rng.uniform(0, 20)), "forward_speed": float(rng.uniform(0, 1))}
                             if env == ANT else {"landed": float(rng.uniform()), "fuel": float(rng.uniform(10, 60))})
                data = {"returns": returns, "lengths": [1000] * cfg.eval_episodes, "behaviour": behaviour}
                if arch != "mlp":
                    matrix = rng.dirichlet(np.ones(d), size=d)
                    data["attention"] = {"noise_share": float(matrix[:, noisy].sum(axis=1).mean()) if noisy else 0.0,
                                         "matrix": matrix.tolist()}
                rows.append({"job_id": job_id, "kind": "eval", "timestep": step, "value": float(np.mean(returns)),
                             "data": data, "attempt": 1})
            steps = np.linspace(cfg.timesteps / n_episodes, cfg.timesteps, n_episodes).astype(int)
            values = top * steps / cfg.timesteps + rng.normal(0, top / 10, n_episodes)
            lengths = rng.integers(100, 1001, n_episodes)
            rows += [{"job_id": job_id, "kind": "train", "timestep": int(t), "value": float(v),
                      "data": {"length": int(n)}, "attempt": 1} for t, v, n in zip(steps, values, lengths)]
            conn.execute(insert(Metric), rows)
    store.dispose()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=200)
    parser.add_argument("--evals", type=int, default=10)
    parser.add_argument("--episodes", type=int, default=2000)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        db = Path(tmp) / "bench.sqlite"
        started = time.perf_counter()
        build_database(db, args.jobs, args.evals, args.episodes)
        print(f"database: {args.jobs} done jobs x ({args.evals} evals + {args.episodes} train episodes), "
              f"{db.stat().st_size / 1e6:.0f} MB, built in {time.perf_counter() - started:.1f} s")
        for metric in ("eval", "train"):
            started, cpu = time.perf_counter(), time.process_time()
            result = build_report(str(db), Path(tmp) / f"report_{metric}", metric=metric)
            elapsed, cpu = time.perf_counter() - started, time.process_time() - cpu
            # CPU time alongside wall time: on a shared machine the wall time includes waiting.
            print(f"build_report --metric {metric}: {elapsed:.2f} s wall, {cpu:.2f} s CPU "
                  f"({len(result.conditions)} conditions, {len(result.figures)} figures, skipped: {result.skipped or 'none'})")


if __name__ == "__main__":
    main()
