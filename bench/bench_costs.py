"""The fixed costs of one job attempt, per env and arch: what :mod:`fa_cli.planning.estimate` counts
besides the training rate (its ``FIXED_COSTS``).

For each env (the smoke curriculum's shape: 4 train envs, the eval env of ``eval_episodes``
envs) and arch, in rounds, in this process (torch on one thread, imports already paid, as a
worker runs after its first job):

- ``env_build_s``: building the train and eval vec envs, per env instance;
- ``start_up_s``: building the model (PPO and its policy) and a first ``learn`` of one rollout,
  less that rollout's steps at the rate measured by a second ``learn`` (SB3's set-up);
- ``eval_steps_per_s``: a deterministic evaluation (fa's :func:`~fa_cli.training.evaluation.evaluate`),
  its episodes' steps over its time;
- ``checkpoint_s``: packing a checkpoint (model, optimizer, VecNormalize, RNG), without the write.

    .venv/bin/python bench/bench_costs.py [--rounds 3] [--json bench/results/costs.json]

The cores may be shared: the JSON records the load average beside the numbers.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import common  # noqa: F401  (puts the checkout on sys.path)
from common import load_average, machine, median

RESULTS = Path(__file__).resolve().parent / "results"


def measure(env_id: str, arch: str) -> dict[str, float]:
    import torch

    from fa_cli.checkpoints.format import pack_checkpoint
    from fa_cli.config import MAX_EVAL_ENVS, JobConfig
    from fa_cli.envs import build_vec_env
    from fa_cli.training.agent import build_model
    from fa_cli.training.evaluation import evaluate

    torch.set_num_threads(1)
    config = JobConfig(env_id=env_id, arch=arch, frame_stack=2, timesteps=4096, n_envs=4, eval_points=2,
                       eval_episodes=2, ppo={"n_steps": 256}, phase="bench")
    t0 = time.perf_counter()
    train_env = build_vec_env(config, training=True)
    eval_env = build_vec_env(config, training=False, n_envs=min(config.eval_episodes, MAX_EVAL_ENVS))
    env_build = (time.perf_counter() - t0) / (config.n_envs + min(config.eval_episodes, MAX_EVAL_ENVS))
    rollout = config.rollout_steps
    t0 = time.perf_counter()
    model = build_model(config, train_env)
    model.learn(rollout, progress_bar=False)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    model.learn(rollout, reset_num_timesteps=False, progress_bar=False)
    second = time.perf_counter() - t0
    t0 = time.perf_counter()
    row = evaluate(model, train_env, eval_env, config, [])
    eval_seconds = time.perf_counter() - t0
    t0 = time.perf_counter()
    pack_checkpoint(model, train_env, step=2 * rollout, job_id=1, attempt=1)
    checkpoint = time.perf_counter() - t0
    train_env.close()
    eval_env.close()
    return {"env_build_s": env_build, "start_up_s": max(0.0, first - second),
            "eval_steps_per_s": sum(row["data"]["lengths"]) / eval_seconds, "checkpoint_s": checkpoint,
            "train_steps_per_s": rollout / second}


def run(rounds: int) -> dict[str, Any]:
    from fa_cli.presets import ANT, LUNAR

    result: dict[str, Any] = {"machine": machine(), "rounds": rounds, "rows": []}
    for env_id in (LUNAR, ANT):
        for arch in ("mlp", "frame_attention"):
            samples = [measure(env_id, arch) for _ in range(rounds)]
            row = {"env": env_id, "arch": arch, "load_1m": load_average()[0]}
            for key in samples[0]:
                row[key] = median([s[key] for s in samples])
                row[f"{key}_rounds"] = [round(s[key], 4) for s in samples]
            result["rows"].append(row)
            print(json.dumps({k: v for k, v in row.items() if not k.endswith("_rounds")}), flush=True)
    return result


def markdown(result: dict[str, Any]) -> str:
    lines = ["| env | arch | env build s/env | start-up s | eval steps/s | checkpoint s | load |", "|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        lines.append(f"| {r['env']} | {r['arch']} | {r['env_build_s']:.3f} | {r['start_up_s']:.2f} | "
                     f"{r['eval_steps_per_s']:.0f} | {r['checkpoint_s']:.3f} | {r['load_1m']:.1f} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--json", type=Path, default=RESULTS / "costs.json")
    args = parser.parse_args()
    result = run(args.rounds)
    args.json.write_text(json.dumps(result, indent=2) + "\n")
    print(markdown(result))


if __name__ == "__main__":
    main()
