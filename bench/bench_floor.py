"""The floor: how fast each env steps on one core, before any learning.

Per env (AntBulletEnv-v0, LunarLanderContinuous-v3), interleaved in rounds:

- ``raw``: ``gym.make(env_id, render_mode=None)`` with random actions (the simulator alone);
- ``make_env``: :func:`fa_cli.envs.make_env` (noise wrapper off, behaviour probe,
  Monitor) with random actions: what fa's wrappers add per step;
- ``inference``: the job's training stack (:func:`fa_cli.envs.build_vec_env`:
  DummyVecEnv of the preset's n_envs, VecNormalize for Ant) stepped with
  ``PPO.predict`` of the preset's fresh policy, no learning: the rollout floor.

torch runs on one thread (as a worker does). Figures are steps per wall second
and per CPU second of this process, medians over the rounds.

    .venv/bin/python bench/bench_floor.py [--quick] [--json out.json]
"""

from __future__ import annotations

from typing import Any

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402  (bench/common.py; puts the repo on sys.path too)
from common import interleave, log, median, spread, timed  # noqa: E402


def _config(env_id: str) -> Any:
    from fa_cli.config import JobConfig
    from fa_cli.presets import preset_for

    preset = preset_for(env_id)
    return JobConfig(env_id=env_id, timesteps=preset["timesteps"], n_envs=preset["n_envs"],
                     normalize=preset["normalize"], ppo=preset["ppo"], phase="bench")


def random_steps(env: Any, steps: int, seed: int) -> dict[str, Any]:
    env.reset(seed=seed)
    env.action_space.seed(seed)
    with timed() as t:
        for _ in range(steps):
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            if terminated or truncated:
                env.reset()
    return {"steps": steps, "steps_per_s": steps / t["wall"], "steps_per_cpu_s": steps / t["cpu"]}


def inference_steps(model: Any, venv: Any, steps: int) -> dict[str, Any]:
    n = venv.num_envs
    obs = venv.reset()
    vec_steps = max(1, steps // n)
    with timed() as t:
        for _ in range(vec_steps):
            actions, _ = model.predict(obs, deterministic=False)
            obs, _, _, _ = venv.step(actions)
    done = vec_steps * n
    return {"steps": done, "steps_per_s": done / t["wall"], "steps_per_cpu_s": done / t["cpu"]}


def run(quick: bool) -> dict[str, Any]:
    import gymnasium as gym
    import torch

    from fa_cli.config import NoiseConfig
    from fa_cli.envs import _ensure_registered, _quiet_c_output, build_vec_env, make_env
    from fa_cli.presets import ANT, LUNAR
    from fa_cli.training.agent import build_model

    torch.set_num_threads(1)
    rounds = 3 if quick else 5
    budget = {ANT: 1000 if quick else 3000, LUNAR: 8000 if quick else 24000}
    out: dict[str, Any] = {"rounds": rounds, "envs": {}}
    for env_id in (LUNAR, ANT):
        _ensure_registered(env_id)
        with _quiet_c_output():
            raw = gym.make(env_id, render_mode=None)
            raw.reset(seed=0)
        wrapped = make_env(env_id, NoiseConfig(), 0, render_mode=None)
        config = _config(env_id)
        venv = build_vec_env(config, training=True)
        model = build_model(config, venv)
        steps = budget[env_id]
        results = interleave(rounds, {
            "raw": lambda r: random_steps(raw, steps, r),
            "make_env": lambda r: random_steps(wrapped, steps, r),
            "inference": lambda r: inference_steps(model, venv, steps),
        }, label=env_id)
        raw.close(), wrapped.close(), venv.close()
        summary: dict[str, Any] = {"n_envs": config.n_envs, "steps_per_round": steps}
        for name, rows in results.items():
            summary[name] = {
                "median_steps_per_s": median([x["steps_per_s"] for x in rows]),
                "median_steps_per_cpu_s": median([x["steps_per_cpu_s"] for x in rows]),
                "rounds_steps_per_s": [round(x["steps_per_s"], 1) for x in rows],
                "load_1m": [x["load_1m"] for x in rows],
            }
        # Ratios per round (side by side), then the median of the ratios.
        summary["make_env_vs_raw"] = median([m["steps_per_cpu_s"] / r["steps_per_cpu_s"]
                                             for m, r in zip(results["make_env"], results["raw"])])
        summary["inference_vs_make_env"] = median([i["steps_per_cpu_s"] / m["steps_per_cpu_s"]
                                                   for i, m in zip(results["inference"], results["make_env"])])
        out["envs"][env_id] = summary
        log(f"{env_id}: {summary['raw']['median_steps_per_s']:.0f} raw, {summary['make_env']['median_steps_per_s']:.0f} make_env, "
            f"{summary['inference']['median_steps_per_s']:.0f} inference steps/s")
    return out


def markdown(result: dict[str, Any]) -> str:
    lines = [
        "| env | stepping | steps/s (wall) | steps/s (CPU) | µs/step (CPU) | rounds (steps/s, wall) |",
        "|---|---|---:|---:|---:|---|",
    ]
    labels = {"raw": "random actions, bare `gym.make`", "make_env": "random actions, `fa_cli.envs.make_env`",
              "inference": "`PPO.predict` over the job's vec env (n_envs {n})"}
    for env_id, s in result["envs"].items():
        for name in ("raw", "make_env", "inference"):
            row = s[name]
            lines.append(
                f"| {env_id} | {labels[name].format(n=s['n_envs'])} | {row['median_steps_per_s']:,.0f} | "
                f"{row['median_steps_per_cpu_s']:,.0f} | {1e6 / row['median_steps_per_cpu_s']:.0f} | {spread(row['rounds_steps_per_s'])} |"
            )
    lines.append("")
    for env_id, s in result["envs"].items():
        lines.append(
            f"- {env_id}: fa's env wrappers run at **{s['make_env_vs_raw']:.2f}x** the bare env's speed (CPU time, "
            f"median of per-round ratios); policy inference over {s['n_envs']} envs runs at "
            f"**{s['inference_vs_make_env']:.2f}x** the random-action speed."
        )
    return "\n".join(lines)


if __name__ == "__main__":
    common.main_for(run, markdown)
