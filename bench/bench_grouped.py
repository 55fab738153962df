"""Per-seed training steps per CPU-second: the SB3 path against the grouped engine (issue 32's Targets).

Each condition (LunarLander mlp on clean observations, F = 1; Frame Attention with 20 appended
uniform-noise features, F = 4; the env's preset otherwise, the job's real env stack, torch on one
thread as a worker runs) is trained by these contenders, interleaved in rounds (each round starts
with a different one, so load from other work hits all alike):

- ``sb3``: one job's model trained by SB3's own ``PPO.learn``, as ``fa work`` trains today;
- ``grouped-K`` for each K of ``--ks`` (default 1 3 5): K seeds in one :class:`fa_cli.training.grouped.GroupedPPO`;
- ``sb3-compile`` with ``--compile``: the SB3 path with the policy's ``evaluate_actions`` (the
  update's forward) under ``torch.compile``;
- ``sbx`` with ``--sbx`` (mlp only): SBX's PPO (``sbx-rl``, SB3 in JAX) with the same preset, where it imports.

Every contender's models keep training from round to round (the first round also pays their
warm-up). Per round and contender: per-seed steps per CPU-second of this process (what a seed
costs), per-seed steps per wall second, and the ratio to ``sb3`` in the same round; the table
gives the medians over the rounds with the rounds' values.

    .venv/bin/python bench/bench_grouped.py                       # 3 rounds, 16384 steps a seed a round
    .venv/bin/python bench/bench_grouped.py --quick               # 2 rounds x 2048 steps (n_steps 128), a smoke run
    .venv/bin/python bench/bench_grouped.py --env AntBulletEnv-v0 --ks 3   # Ant's preset
    .venv/bin/python bench/bench_grouped.py --compile --sbx --json bench/results/grouped.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import common  # noqa: F401  (puts the checkout on sys.path)
from common import log, machine, median, spread

from fa_cli.config import JobConfig, NoiseConfig
from fa_cli.presets import LUNAR, preset_for

RESULTS = Path(__file__).resolve().parent / "results"


def condition(arch: str, seed: int, env_id: str, n_steps: int | None) -> JobConfig:
    """mlp on clean observations (F = 1); an attention arch on 20 uniform-noise features, F = 4."""
    preset = preset_for(env_id)
    ppo = preset["ppo"]
    if n_steps is not None:
        ppo["n_steps"] = n_steps
    attention = arch != "mlp"
    return JobConfig(
        env_id=env_id, arch=arch, frame_stack=4 if attention else 1,
        noise=NoiseConfig(type="uniform", dims=20) if attention else NoiseConfig(),
        seed=seed, timesteps=preset["timesteps"], n_envs=preset["n_envs"], normalize=preset["normalize"], ppo=ppo,
        phase="bench",
    )


def job_model(config: JobConfig) -> Any:
    """The job's PPO as run_job builds it: its env stack (render_mode None), seeded, the stack's own env seeds."""
    from fa_cli.training.agent import build_model
    from fa_cli.envs import build_vec_env, env_seed

    venv = build_vec_env(config, training=True, render_mode=None)
    model = build_model(config, venv)
    venv.seed(env_seed(config.seed, 0, "train"))
    return model


class Sb3Path:
    """One job trained by SB3's ``learn``, optionally with the update's forward compiled."""

    def __init__(self, config: JobConfig, compile_update: bool = False) -> None:
        self.model = job_model(config)
        if compile_update:
            import torch

            self.model.policy.evaluate_actions = torch.compile(self.model.policy.evaluate_actions)
        self.seeds = 1

    def train(self, steps: int) -> None:
        self.model.learn(steps, reset_num_timesteps=False, log_interval=None)


class Grouped:
    """K seeds of one condition in one GroupedPPO."""

    def __init__(self, config: JobConfig, k: int) -> None:
        from dataclasses import replace

        from fa_cli.training.grouped import GroupedPPO, Seed

        seeds = [Seed(job_model(replace(config, seed=config.seed + s))) for s in range(k)]
        self.engine, self.seeds = GroupedPPO(seeds), k

    def train(self, steps: int) -> None:
        self.engine.learn([s.model.num_timesteps + steps for s in self.engine.seeds])


class Sbx:
    """SBX's PPO on the same env stack and preset (mlp: ``net_arch`` and ``activation_fn`` as SB3's)."""

    def __init__(self, config: JobConfig) -> None:
        # JAX on one thread, as every other contender runs (set before jax is first imported).
        os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
        import sbx  # sbx-rl: not one of fa's dependencies (`.venv/bin/pip install sbx-rl` to measure it)
        from fa_cli.envs import build_vec_env

        ppo = dict(config.ppo)
        policy_kwargs = dict(ppo.pop("policy_kwargs", {}))
        if policy_kwargs.get("activation_fn") == "tanh":
            import flax.linen as nn

            policy_kwargs["activation_fn"] = nn.tanh
        venv = build_vec_env(config, training=True, render_mode=None)
        self.model = sbx.PPO("MlpPolicy", venv, policy_kwargs=policy_kwargs, seed=config.seed, verbose=0, **ppo)
        self.seeds = 1

    def train(self, steps: int) -> None:
        self.model.learn(steps, reset_num_timesteps=False, log_interval=None)


class Split:
    """CPU seconds spent in rollouts and in updates: wraps an object's two methods (the instance's
    attributes, so other contenders are untouched)."""

    def __init__(self, owner: Any, rollout: str, update: str) -> None:
        self.seconds = {"rollout": 0.0, "update": 0.0}
        for part, name in (("rollout", rollout), ("update", update)):
            setattr(owner, name, self._timed(part, getattr(owner, name)))

    def _timed(self, part: str, method: Any) -> Any:
        def timed(*args: Any, **kwargs: Any) -> Any:
            started = time.process_time()
            try:
                return method(*args, **kwargs)
            finally:
                self.seconds[part] += time.process_time() - started
        return timed

    def take(self) -> dict[str, float]:
        taken, self.seconds = self.seconds, {"rollout": 0.0, "update": 0.0}
        return taken


def split_of(contender: Any) -> Split | None:
    """Where a contender's time goes: SB3's collect_rollouts and train, or the group's."""
    if isinstance(contender, Grouped):
        return Split(contender.engine, "_collect", "train")
    if isinstance(contender, (Sb3Path, Sbx)):
        return Split(contender.model, "collect_rollouts", "train")
    return None


def measure(contender: Any, steps: int, split: Split | None = None) -> dict[str, float]:
    """Train ``steps`` more a seed; per-seed steps per CPU-second and per wall second, and per seed
    the CPU seconds of its rollouts and of its updates."""
    if split is not None:
        split.take()
    wall, cpu = time.perf_counter(), time.process_time()
    contender.train(steps)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    # K seeds share the process's time: each seed costs cpu / K.
    result = {"wall_s": wall, "cpu_s": cpu, "seed_steps_per_cpu_s": steps * contender.seeds / cpu,
              "seed_steps_per_wall_s": steps * contender.seeds / wall}
    if split is not None:
        result.update({f"seed_{part}_cpu_s": seconds / contender.seeds for part, seconds in split.take().items()})
    return result


def run(args: argparse.Namespace) -> dict[str, Any]:
    import torch

    torch.set_num_threads(1)  # as a worker runs: one core per job
    n_steps = 128 if args.quick else None
    steps = 2048 if args.quick else args.steps
    rounds = 2 if args.quick else args.rounds
    out: dict[str, Any] = {"machine": machine(), "env": args.env, "steps_per_round": steps, "rounds": rounds, "conditions": {}}
    for arch in args.archs:
        config = condition(arch, args.seed, args.env, n_steps)
        contenders: dict[str, Any] = {"sb3": Sb3Path(config)}
        for k in args.ks:
            contenders[f"grouped-{k}"] = Grouped(config, k)
        if args.compile:
            contenders["sb3-compile"] = Sb3Path(config, compile_update=True)
        if args.sbx and arch == "mlp":
            try:
                contenders["sbx"] = Sbx(config)
            except ImportError as exc:
                log(f"sbx left out: {exc}")
        names = list(contenders)
        splits = {name: split_of(c) for name, c in contenders.items()}
        per: dict[str, list[dict[str, float]]] = {n: [] for n in names}
        for r in range(rounds):
            order = names[r % len(names):] + names[: r % len(names)]
            for name in order:
                result = measure(contenders[name], steps, splits[name])
                per[name].append(result)
                log(f"{arch} round {r + 1}/{rounds} {name}: {result['seed_steps_per_cpu_s']:.0f} seed steps/CPU-s")
        table = {}
        for name in names:
            rates = [x["seed_steps_per_cpu_s"] for x in per[name]]
            ratios = [x["seed_steps_per_cpu_s"] / b["seed_steps_per_cpu_s"] for x, b in zip(per[name], per["sb3"], strict=True)]
            table[name] = {"seed_steps_per_cpu_s": median(rates), "rounds": rates, "ratio_to_sb3": median(ratios),
                           "ratio_rounds": ratios, "seed_steps_per_wall_s": median([x["seed_steps_per_wall_s"] for x in per[name]])}
            for part in ("rollout", "update"):
                if all(f"seed_{part}_cpu_s" in x for x in per[name]):
                    table[name][f"seed_{part}_cpu_s"] = median([x[f"seed_{part}_cpu_s"] for x in per[name]])
        out["conditions"][arch] = table
    return out


def markdown(result: dict[str, Any]) -> str:
    lines = [f"Per-seed training steps per CPU-second, {result['env']}, {result['rounds']} rounds of "
             f"{result['steps_per_round']} steps a seed", "",
             "| condition | contender | seed steps / CPU-s | x SB3 path (median of rounds) | rounds | a seed's rollouts, CPU-s | its updates, CPU-s |",
             "|---|---|---|---|---|---|---|"]
    for arch, table in result["conditions"].items():
        for name, row in table.items():
            parts = " | ".join(f"{row[f'seed_{p}_cpu_s']:.2f}" if f"seed_{p}_cpu_s" in row else "" for p in ("rollout", "update"))
            lines.append(f"| {arch} | {name} | {row['seed_steps_per_cpu_s']:.0f} | {row['ratio_to_sb3']:.2f}x | "
                         f"{spread(row['ratio_rounds'], '{:.2f}')} | {parts} |")
    return "\n".join(lines)


def load_note(result: dict[str, Any]) -> str:
    """``; 1-minute load average ...`` for a run that recorded it at its start and end."""
    seen = result.get("load_1m_start_end")
    return f"; 1-minute load average at its start and end: {seen[0]:.2f} and {seen[1]:.2f}" if seen else ""


def target_rows(result: dict[str, Any], verdict: Any) -> list[str]:
    """The Targets rows this bench measures (K = 5 on LunarLander; fa grouped against SBX)."""
    rows = []
    for arch, wanted, label in (("mlp", 2.5, "LunarLander mlp"), ("frame_attention", 2.0, "LunarLander Frame Attention (uniform-20, F=4)")):
        row = result["conditions"].get(arch, {}).get("grouped-5")
        if row:
            rows.append(f"| grouped engine, K = 5, per-seed training steps per CPU-s vs the SB3 path, {label} | >= {wanted}x | "
                        f"{row['ratio_to_sb3']:.2f}x (section 9) | {verdict(row['ratio_to_sb3'] >= wanted)} |")
    mlp = result["conditions"].get("mlp", {})
    if "sbx" in mlp and "grouped-5" in mlp:
        best = max((v["ratio_to_sb3"], k) for k, v in mlp.items() if k.startswith("grouped-"))
        rows.append(f"| fa grouped vs SBX's PPO, LunarLander mlp, per-seed steps per CPU-s | >= 1x | {best[1]} "
                    f"{best[0]:.2f}x the SB3 path, SBX {mlp['sbx']['ratio_to_sb3']:.2f}x (section 9) | "
                    f"{verdict(best[0] >= mlp['sbx']['ratio_to_sb3'])} |")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2 rounds of 2048 steps, n_steps 128: shows it runs")
    parser.add_argument("--env", default=LUNAR)
    parser.add_argument("--archs", nargs="+", default=["mlp", "frame_attention"])
    parser.add_argument("--ks", nargs="+", type=int, default=[1, 3, 5])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=16384, help="steps a seed trains per round")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--compile", action="store_true", help="also the SB3 path with the update's forward compiled")
    parser.add_argument("--sbx", action="store_true", help="also SBX's PPO (sbx-rl), mlp only")
    parser.add_argument("--json", type=Path, default=RESULTS / "grouped.json")
    args = parser.parse_args()
    started, load_start = time.perf_counter(), os.getloadavg()[0]
    result = run(args)
    result["seconds"] = round(time.perf_counter() - started, 1)
    result["quick"] = args.quick
    result["ks"] = [str(k) for k in args.ks]
    result["load_1m_start_end"] = [round(load_start, 2), round(os.getloadavg()[0], 2)]
    result["command"] = ".venv/bin/python bench/bench_grouped.py " + " ".join(sys.argv[1:])
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2) + "\n")
    print(markdown(result))


if __name__ == "__main__":
    main()
