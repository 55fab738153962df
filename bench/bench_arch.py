"""Training throughput of the five archs, side by side.

PPO on LunarLanderContinuous-v3 with 20 appended uniform-noise features and a
frame stack of 4 (the paper's noise setting), the RL Zoo preset, the job's real
env stack (``fa_cli.envs.build_vec_env``, render_mode None), torch on one
thread. Archs are interleaved in rounds, so a burst of load from other work on
the machine hits every arch alike; each round trains every arch's own model
further by the same number of steps. Reported per arch, as medians over the
rounds: steps per wall-clock second, steps per CPU second of this process
(what a job costs; robust to other processes competing for the cores), the
split of wall time into rollout (env + policy forward) and update (PPO epochs),
and time per step relative to ``mlp``, from CPU time.

    python bench/bench_arch.py                 # 3 rounds x 5 archs x 16384 steps
    python bench/bench_arch.py --quick         # 2 rounds x 5 archs x 4096 steps
    python bench/bench_arch.py --out bench.json
    python bench/bench_arch.py --archs mlp frame_attention --arch-kwargs '{"d_model": 32}'

``--quick`` shortens PPO's rollout (n_steps 256 instead of 1024) but keeps the
batch size and epochs, so the update work per environment step is unchanged.
Jobs (and so this bench) use torch's fused Adam for every arch (``policy_for``);
``--adam-unfused`` is the experiment of SB3's default per-tensor Adam instead.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # run from a checkout without installing

from fa_cli.config import ARCHS, JobConfig, NoiseConfig  # noqa: E402
from fa_cli.envs import build_vec_env  # noqa: E402
from fa_cli.nets import policy_for  # noqa: E402
from fa_cli.presets import LUNAR, preset_for  # noqa: E402


class RolloutTimer(BaseCallback):
    """Accumulates the wall time PPO spends collecting rollouts (the rest of learn() is the update)."""

    def __init__(self) -> None:
        super().__init__()
        self.seconds = 0.0
        self._started = 0.0

    def _on_rollout_start(self) -> None:
        self._started = time.perf_counter()

    def _on_rollout_end(self) -> None:
        self.seconds += time.perf_counter() - self._started

    def _on_step(self) -> bool:
        return True


@dataclass
class ArchRuns:
    """One arch's model and its timed rounds."""

    arch: str
    model: PPO
    steps_per_s: list[float] = field(default_factory=list)
    steps_per_cpu_s: list[float] = field(default_factory=list)
    rollout_s: list[float] = field(default_factory=list)
    update_s: list[float] = field(default_factory=list)


def job_config(
    arch: str, attention_in: str, n_steps: int | None, seed: int, arch_kwargs: dict[str, Any] | None = None
) -> JobConfig:
    """The benchmark's job: LunarLander preset, uniform noise on 20 appended features, F = 4."""
    preset = preset_for(LUNAR)
    ppo = preset["ppo"]
    if n_steps is not None:
        ppo["n_steps"] = n_steps
    return JobConfig(
        env_id=LUNAR,
        arch=arch,
        frame_stack=4,
        noise=NoiseConfig(type="uniform", dims=20),
        seed=seed,
        timesteps=preset["timesteps"],
        n_envs=preset["n_envs"],
        normalize=preset["normalize"],
        ppo=ppo,
        arch_kwargs=(arch_kwargs or {}) if arch != "mlp" else {},
        attention_in=attention_in,
        phase="bench",
    )


def build(config: JobConfig, adam_unfused: bool = False) -> PPO:
    """PPO for the job, built the way a worker builds it (policy_for + the preset).

    :param adam_unfused: an experiment, not what jobs do: SB3's default Adam (a loop of
        ops per parameter tensor, whose cost grows with the tensors an extractor adds)
        instead of the fused one ``policy_for`` asks for; same algorithm, eps=1e-5
    """
    ppo_kwargs = dict(config.ppo)
    policy, policy_kwargs = policy_for(
        config.arch, ppo_kwargs.pop("policy_kwargs", {}), config.arch_kwargs, config.attention_in, config.frame_stack
    )
    if adam_unfused:
        policy_kwargs["optimizer_kwargs"] = {"eps": 1e-5}
    venv = build_vec_env(config, render_mode=None)
    return PPO(policy, venv, policy_kwargs=policy_kwargs, seed=config.seed, device="cpu", verbose=0, **ppo_kwargs)


def run(
    archs: list[str],
    rounds: int,
    steps: int,
    n_steps: int | None,
    attention_in: str,
    seed: int,
    adam_unfused: bool,
    arch_kwargs: dict[str, Any],
) -> list[ArchRuns]:
    """Interleave the archs: round r trains every arch's model by ``steps`` more steps."""
    runs = [
        ArchRuns(arch, build(job_config(arch, attention_in, n_steps, seed, arch_kwargs), adam_unfused)) for arch in archs
    ]
    for r in range(rounds):
        for entry in runs:
            timer = RolloutTimer()
            before = entry.model.num_timesteps
            started, cpu_started = time.perf_counter(), time.process_time()
            entry.model.learn(steps, callback=timer, reset_num_timesteps=False)
            elapsed, cpu = time.perf_counter() - started, time.process_time() - cpu_started
            done = entry.model.num_timesteps - before  # PPO rounds up to whole rollouts
            entry.steps_per_s.append(done / elapsed)
            entry.steps_per_cpu_s.append(done / cpu)
            entry.rollout_s.append(timer.seconds)
            entry.update_s.append(elapsed - timer.seconds)
            print(
                f"round {r + 1}/{rounds} {entry.arch:22s} {done / elapsed:8.0f} steps/s {done / cpu:8.0f} steps/cpu-s",
                file=sys.stderr,
                flush=True,
            )
    return runs


def summarize(runs: list[ArchRuns]) -> list[dict[str, Any]]:
    """Median per arch, and CPU time per step as a multiple of mlp's (when mlp ran)."""
    rows = [
        {
            "arch": e.arch,
            "median_steps_per_s": statistics.median(e.steps_per_s),
            "median_steps_per_cpu_s": statistics.median(e.steps_per_cpu_s),
            "rounds_steps_per_s": [round(v, 1) for v in e.steps_per_s],
            "median_rollout_s": statistics.median(e.rollout_s),
            "median_update_s": statistics.median(e.update_s),
        }
        for e in runs
    ]
    base = next((row["median_steps_per_cpu_s"] for row in rows if row["arch"] == "mlp"), None)
    for row in rows:
        row["time_per_step_vs_mlp"] = base / row["median_steps_per_cpu_s"] if base else None
    return rows


def markdown(rows: list[dict[str, Any]]) -> str:
    """The rows as a Markdown table; rollout and update seconds are per round (medians)."""
    lines = [
        "| arch | steps/s | steps/cpu-s | rollout s | update s | time/step vs mlp | rounds (steps/s) |",
        "|---|---:|---:|---:|---:|---:|---|",
    ]
    for row in rows:
        ratio = "" if row["time_per_step_vs_mlp"] is None else f"{row['time_per_step_vs_mlp']:.2f}x"
        rounds = ", ".join(f"{v:.0f}" for v in row["rounds_steps_per_s"])
        lines.append(
            f"| {row['arch']} | {row['median_steps_per_s']:.0f} | {row['median_steps_per_cpu_s']:.0f} | "
            f"{row['median_rollout_s']:.2f} | {row['median_update_s']:.2f} | {ratio} | {rounds} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="2 rounds of 4096 steps (n_steps 256)")
    parser.add_argument("--rounds", type=int, help="rounds (default 3, quick 2)")
    parser.add_argument("--steps", type=int, help="steps per arch per round (default 16384, quick 4096)")
    parser.add_argument("--archs", nargs="+", choices=ARCHS, default=list(ARCHS), help="archs to compare")
    parser.add_argument("--attention-in", choices=("actor", "both"), default="actor")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--arch-kwargs", type=json.loads, default={}, help='JSON overrides for the attention archs, e.g. \'{"d_model": 32}\''
    )
    parser.add_argument("--adam-unfused", action="store_true", help="experiment: SB3's default (unfused) Adam for every arch")
    parser.add_argument("--out", type=Path, help="also write the table as JSON")
    args = parser.parse_args(argv)

    th.set_num_threads(1)  # as a worker runs: one core per job
    rounds = args.rounds or (2 if args.quick else 3)
    steps = args.steps or (4096 if args.quick else 16384)
    n_steps = 256 if args.quick else None  # 16 envs x 256 = one 4096-step rollout

    started = time.perf_counter()
    runs = run(args.archs, rounds, steps, n_steps, args.attention_in, args.seed, args.adam_unfused, args.arch_kwargs)
    rows = summarize(runs)
    table = markdown(rows)
    print(
        f"LunarLanderContinuous-v3, uniform noise on 20 appended features, frame stack 4, Zoo preset"
        f"{' (n_steps 256)' if args.quick else ''}, attention_in={args.attention_in}, "
        f"{rounds} rounds x {steps} steps, torch {th.__version__} on 1 thread"
        f"{', Adam unfused (experiment)' if args.adam_unfused else ''}"
        f"{f', arch_kwargs {json.dumps(args.arch_kwargs)}' if args.arch_kwargs else ''}\n"
    )
    print(table)
    if args.out:
        args.out.write_text(
            json.dumps(
                {
                    "env_id": LUNAR,
                    "noise": "uniform-20",
                    "frame_stack": 4,
                    "attention_in": args.attention_in,
                    "rounds": rounds,
                    "steps_per_round": steps,
                    "quick": args.quick,
                    "adam_fused": not args.adam_unfused,
                    "arch_kwargs": args.arch_kwargs,
                    "torch": th.__version__,
                    "machine": platform.processor() or platform.machine(),
                    "wall_s": time.perf_counter() - started,
                    "rows": rows,
                },
                indent=2,
            )
            + "\n"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
