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
and time per step relative to ``mlp``, from CPU time (the ratio of the medians),
and the same ratio taken round by round: its median with a distribution-free 95%
confidence interval (order statistics; from 6 rounds on) and its range, which a
change in the machine's speed between rounds does not move; with ``--baseline``, a
line under the table gives each arch's time per step against its baseline the
same way. Each round starts with a different arch (the order rotating). The
targets: ``frame_attention`` at most 1.8x the time per step of ``mlp``, each variant
at most 2.0x (issue 15; an earlier target was 1.3x).

    .venv/bin/python bench/bench_arch.py                 # 3 rounds x 5 archs x 16384 steps
    .venv/bin/python bench/bench_arch.py --quick         # 2 rounds x 5 archs x 4096 steps
    .venv/bin/python bench/bench_arch.py --json bench/results/arch.json   # (--out is an alias)
    .venv/bin/python bench/bench_arch.py --archs mlp frame_attention --arch-kwargs '{"d_model": 32}'
    .venv/bin/python bench/bench_arch.py --env AntBulletEnv-v0 --rounds 2 --steps 8192   # Ant's preset instead
    .venv/bin/python bench/bench_arch.py --baseline /tmp/nets_before.py   # + each attention arch built from that nets.py
    .venv/bin/python bench/bench_arch.py --mirror --steps 32768   # each round A B C C B A, 16384 steps a run

``--quick`` shortens PPO's rollout (n_steps 256 instead of 1024) but keeps the
batch size and epochs, so the update work per environment step is unchanged.
Jobs (and so this bench) use torch's fused Adam for every arch (``policy_for``);
``--adam-unfused`` is the experiment of SB3's default per-tensor Adam instead.
``--baseline FILE`` adds, for each attention arch, a model whose extractor class
comes from another copy of ``fa_cli/nets.py`` (e.g. the previous commit's), trained
in the same rounds: a before/after ratio measured side by side. Where that copy
sits in a copy of the whole package (``git archive REV fa_cli | tar -x -C DIR``), the
baseline also runs its own revision's C kernel. ``--mirror`` runs each round's archs
twice, half the steps each time (PPO rounds each run up to whole rollouts), in the
round's order and then in its reverse (A B C C B A), so that a change in the
machine's speed that runs through a round reaches every arch alike.
"""

from __future__ import annotations

import argparse
import json
import math
import os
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
sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import load_nets_copy  # noqa: E402
from fa_cli.config import ARCHS, JobConfig, NoiseConfig  # noqa: E402
from fa_cli.envs import build_vec_env  # noqa: E402
from fa_cli.nets.registry import policy_for  # noqa: E402
from fa_cli.presets import ANT, LUNAR, preset_for  # noqa: E402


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
    label: str = ""  # the row's name: the arch, or "<arch> (baseline)"
    steps_per_s: list[float] = field(default_factory=list)
    steps_per_cpu_s: list[float] = field(default_factory=list)
    rollout_s: list[float] = field(default_factory=list)
    update_s: list[float] = field(default_factory=list)
    load_1m: list[float] = field(default_factory=list)  # the 1-minute load average after each round


def job_config(
    arch: str,
    attention_in: str,
    n_steps: int | None,
    seed: int,
    arch_kwargs: dict[str, Any] | None = None,
    env_id: str = LUNAR,
    noise_dims: int = 20,
) -> JobConfig:
    """The benchmark's job: the env's preset (LunarLander by default), uniform noise on ``noise_dims`` (20)
    appended features (none for 0), F = 4."""
    preset = preset_for(env_id)
    ppo = preset["ppo"]
    if n_steps is not None:
        ppo["n_steps"] = n_steps
    return JobConfig(
        env_id=env_id,
        arch=arch,
        frame_stack=4,
        noise=NoiseConfig(type="uniform", dims=noise_dims) if noise_dims else NoiseConfig(),
        seed=seed,
        timesteps=preset["timesteps"],
        n_envs=preset["n_envs"],
        normalize=preset["normalize"],
        ppo=ppo,
        arch_kwargs=(arch_kwargs or {}) if arch != "mlp" else {},
        attention_in=attention_in,
        phase="bench",
    )


def build(config: JobConfig, adam_unfused: bool = False, extractor: type | None = None) -> PPO:
    """PPO for the job, built the way a worker builds it (policy_for + the preset).

    :param extractor: build the arch with this class instead of fa's (a side-by-side run)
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
    if extractor is not None:
        policy_kwargs["features_extractor_class"] = extractor
    venv = build_vec_env(config, render_mode=None)
    return PPO(policy, venv, policy_kwargs=policy_kwargs, seed=config.seed, device="cpu", verbose=0, **ppo_kwargs)


def build_with(nets_module: Any, config: JobConfig, adam_unfused: bool = False) -> PPO:
    """``build``, with the job's extractor class taken from ``nets_module`` (same class name)."""
    from fa_cli.nets.registry import EXTRACTORS

    return build(config, adam_unfused, extractor=getattr(nets_module, EXTRACTORS[config.arch].__name__))


@dataclass
class _RoundSums:
    """One arch's runs in one round, summed (two runs with ``--mirror``)."""

    steps: int = 0
    wall_s: float = 0.0
    cpu_s: float = 0.0
    rollout_s: float = 0.0


def run(
    archs: list[str],
    rounds: int,
    steps: int,
    n_steps: int | None,
    attention_in: str,
    seed: int,
    adam_unfused: bool,
    arch_kwargs: dict[str, Any],
    env_id: str = LUNAR,
    baseline: Path | None = None,
    noise_dims: int = 20,
    mirror: bool = False,
) -> list[ArchRuns]:
    """Interleave the archs: round r trains every arch's model by ``steps`` more steps,
    starting with a different arch each round (so none always goes first).

    With ``mirror``, each arch trains twice a round, ``steps / 2`` each time (PPO rounds
    each up to whole rollouts), in the round's order and then in its reverse (A B C C B A):
    a change in the machine's speed that runs steadily through a round then reaches every
    arch's half-rounds alike, which in the plain order it does not (the last arch of a round
    runs minutes after the first). The round's figures are its two runs' sums."""
    runs = []
    old = load_nets_copy(baseline) if baseline else None
    for arch in archs:
        config = job_config(arch, attention_in, n_steps, seed, arch_kwargs, env_id, noise_dims)
        runs.append(ArchRuns(arch, build(config, adam_unfused), arch))
        if old is not None and arch != "mlp":
            runs.append(ArchRuns(arch, build_with(old, config, adam_unfused), f"{arch} (baseline)"))
    for r in range(rounds):
        order = runs[r % len(runs):] + runs[: r % len(runs)]
        sums = {id(entry): _RoundSums() for entry in runs}
        for entry in order + order[::-1] if mirror else order:
            timer = RolloutTimer()
            before = entry.model.num_timesteps
            started, cpu_started = time.perf_counter(), time.process_time()
            entry.model.learn(steps // 2 if mirror else steps, callback=timer, reset_num_timesteps=False)
            total = sums[id(entry)]
            total.wall_s += time.perf_counter() - started
            total.cpu_s += time.process_time() - cpu_started
            total.steps += entry.model.num_timesteps - before  # PPO rounds up to whole rollouts
            total.rollout_s += timer.seconds
        for entry in order:
            total = sums[id(entry)]
            entry.steps_per_s.append(total.steps / total.wall_s)
            entry.steps_per_cpu_s.append(total.steps / total.cpu_s)
            entry.rollout_s.append(total.rollout_s)
            entry.update_s.append(total.wall_s - total.rollout_s)
            entry.load_1m.append(round(os.getloadavg()[0], 2))
            print(
                f"round {r + 1}/{rounds} {entry.label:33s} {entry.steps_per_s[-1]:8.0f} steps/s {entry.steps_per_cpu_s[-1]:8.0f} steps/cpu-s"
                f" (load {entry.load_1m[-1]:.2f})",
                file=sys.stderr,
                flush=True,
            )
    return runs


def summarize(runs: list[ArchRuns]) -> list[dict[str, Any]]:
    """Median per arch, and CPU time per step as a multiple of mlp's (when mlp ran)."""
    rows = [
        {
            "arch": e.label or e.arch,
            "median_steps_per_s": statistics.median(e.steps_per_s),
            "median_steps_per_cpu_s": statistics.median(e.steps_per_cpu_s),
            "rounds_steps_per_s": [round(v, 1) for v in e.steps_per_s],
            "rounds_steps_per_cpu_s": [round(v, 1) for v in e.steps_per_cpu_s],
            "median_rollout_s": statistics.median(e.rollout_s),
            "median_update_s": statistics.median(e.update_s),
            "load_1m": e.load_1m,
        }
        for e in runs
    ]
    base = next((row for row in rows if row["arch"] == "mlp"), None)
    for row in rows:
        row["time_per_step_vs_mlp"] = base["median_steps_per_cpu_s"] / row["median_steps_per_cpu_s"] if base else None
        # The same ratio round by round: mlp's and this arch's runs of one round are minutes apart, so a
        # change in the machine's speed between rounds (these VMs' moves by 10-30%) cancels out here.
        row["rounds_vs_mlp"] = (
            [round(m / v, 3) for m, v in zip(base["rounds_steps_per_cpu_s"], row["rounds_steps_per_cpu_s"])] if base else None
        )
    return rows


def median_interval(values: list[float], level: float = 0.95) -> tuple[float, float] | None:
    """A distribution-free confidence interval for the median of ``values``: the order statistics
    k and n + 1 - k with k the largest for which a Binomial(n, 1/2) falls below k with probability
    at most (1 - level) / 2 (so it holds at least ``level``; 95.9% for 20 rounds: the 6th and 15th
    of them). None for fewer values than any such interval needs (6 at 95%)."""
    n, tail = len(values), (1 - level) / 2
    k, below = 0, 0.0
    while k < n and below + math.comb(n, k) / 2**n <= tail:
        below += math.comb(n, k) / 2**n
        k += 1
    if k == 0:
        return None
    ordered = sorted(values)
    return ordered[k - 1], ordered[n - k]


def frame_attention_kwargs(arch_kwargs: dict[str, Any]) -> dict[str, Any]:
    """Frame Attention's d_model and heads as run: the extractor's defaults under the overrides."""
    import inspect

    from fa_cli.nets.frame_attention import FrameAttentionExtractor

    params = inspect.signature(FrameAttentionExtractor.__init__).parameters
    return {k: arch_kwargs.get(k, params[k].default) for k in ("d_model", "heads") if k in params}


TARGET = 1.8  # frame_attention's time per step, at most this multiple of mlp's
VARIANT_TARGET = 2.0  # each variant's (feature, selective, hard-gated attention)
VARIANTS = ("feature_attention", "selective_attention", "hard_gated_attention")


def table(rows: list[dict[str, Any]]) -> str:
    """The rows as a Markdown table; rollout and update seconds are per round (medians)."""
    lines = [
        "| arch | steps/s | steps/cpu-s | rollout s | update s | time/step vs mlp | per round vs mlp: median [95% CI] (range) |"
        " rounds (steps/s) |",
        "|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    for row in rows:
        ratio = "" if row["time_per_step_vs_mlp"] is None else f"{row['time_per_step_vs_mlp']:.2f}x"
        per_round = row.get("rounds_vs_mlp")
        interval = median_interval(per_round) if per_round else None
        paired = (f"{statistics.median(per_round):.2f}x{f' [{interval[0]:.2f}-{interval[1]:.2f}]' if interval else ''}"
                  f" ({min(per_round):.2f}-{max(per_round):.2f})" if per_round and row["arch"] != "mlp" else "")
        rounds = ", ".join(f"{v:.0f}" for v in row["rounds_steps_per_s"])
        lines.append(
            f"| {row['arch']} | {row['median_steps_per_s']:.0f} | {row['median_steps_per_cpu_s']:.0f} | "
            f"{row['median_rollout_s']:.2f} | {row['median_update_s']:.2f} | {ratio} | {paired} | {rounds} |"
        )
    return "\n".join(lines)


def against_baselines(rows: list[dict[str, Any]]) -> str:
    """Each arch's time per step against its ``(baseline)`` row, round by round (CPU time): median [95% interval]
    (range), the interval from 6 rounds on (:func:`median_interval`); '' without baselines."""
    by_name = {row["arch"]: row for row in rows}
    parts = []
    for row in rows:
        base = by_name.get(f"{row['arch']} (baseline)")
        if base and "rounds_steps_per_cpu_s" in row:  # results from before 2026-12-17 lack the rounds' CPU times
            ratios = [b / n for n, b in zip(row["rounds_steps_per_cpu_s"], base["rounds_steps_per_cpu_s"])]
            interval = median_interval(ratios)
            shown = f" [{interval[0]:.3f}-{interval[1]:.3f}]" if interval else ""
            parts.append(f"{row['arch']} {statistics.median(ratios):.3f}{shown} ({min(ratios):.2f}-{max(ratios):.2f})")
    return f"Time per step against the baseline, round by round: {'; '.join(parts)}." if parts else ""


def target_met(result: dict[str, Any]) -> tuple[float | None, bool | None]:
    """frame_attention's time per step vs mlp's, and whether it is within the target (None: not measured)."""
    ratio = next((row["time_per_step_vs_mlp"] for row in result["rows"] if row["arch"] == "frame_attention"), None)
    return ratio, (None if ratio is None else ratio <= result.get("target", TARGET))


def variants_met(result: dict[str, Any]) -> tuple[float | None, bool | None]:
    """The slowest variant's time per step vs mlp's, and whether every variant is within its target."""
    ratios = [row["time_per_step_vs_mlp"] for row in result["rows"] if row["arch"] in VARIANTS and row["time_per_step_vs_mlp"]]
    worst = max(ratios) if ratios else None
    return worst, (None if worst is None else worst <= VARIANT_TARGET)


def frame_attention_sizes(result: dict[str, Any]) -> str:
    """Frame Attention's d_model and heads in this run, e.g. 'd_model 64, heads 4' ('' if not recorded)."""
    sizes = result.get("frame_attention_kwargs") or {}
    return ", ".join(f"{k} {sizes[k]}" for k in ("d_model", "heads") if k in sizes)


def settings(result: dict[str, Any]) -> str:
    """One line: what was trained, and how long."""
    kwargs = result.get("arch_kwargs") or {}
    return (
        f"{result['env_id']}, uniform noise on {result.get('noise', 'uniform-20').split('-')[1]} appended features, "
        f"frame stack {result['frame_stack']}, Zoo preset"
        f"{' (n_steps 256)' if result.get('quick') else ''}, attention_in={result['attention_in']}, "
        f"{result['rounds']} rounds x {result['steps_per_round']} steps per arch"
        f"{' (in two halves, the order mirrored: A B C C B A)' if result.get('mirror') else ''}, torch {result['torch']} on 1 thread, "
        f"{'fused' if result.get('adam_fused', True) else 'unfused (experiment)'} Adam"
        f"{f', arch_kwargs {json.dumps(kwargs)}' if kwargs else ', default arch_kwargs'}"
        f"{f' (Frame Attention: {sizes})' if (sizes := frame_attention_sizes(result)) else ''}."
    )


def markdown(result: dict[str, Any]) -> str:
    """The table, the settings it was measured with, and the target's verdict."""
    ratio, met = target_met(result)
    if met is None:
        verdict = "not measured (needs both `mlp` and `frame_attention` in the run)."
    else:
        verdict = f"measured **{ratio:.2f}x**: {'**met**' if met else '**missed**'}."
    worst, variants_ok = variants_met(result)
    if variants_ok is not None:
        verdict += (f" Variants at most {VARIANT_TARGET}x: slowest measured **{worst:.2f}x**: "
                    f"{'**met**' if variants_ok else '**missed**'}.")
    paired = against_baselines(result["rows"])
    return "\n".join([
        table(result["rows"]),
        "",
        *([paired, ""] if paired else []),
        settings(result),
        "",
        f"Target: `frame_attention` at most {result.get('target', TARGET)}x the time per step of `mlp` (CPU time per "
        f"step); {verdict}",
    ])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="2 rounds of 4096 steps (n_steps 256)")
    parser.add_argument("--rounds", type=int, help="rounds (default 3, quick 2)")
    parser.add_argument("--steps", type=int, help="steps per arch per round (default 16384, quick 4096)")
    parser.add_argument("--archs", nargs="+", choices=ARCHS, default=list(ARCHS), help="archs to compare")
    parser.add_argument("--env", choices=(LUNAR, ANT), default=LUNAR, help="the env and its preset (default LunarLander)")
    parser.add_argument("--baseline", type=Path, help="another fa_cli/nets.py: its attention extractors train alongside")
    parser.add_argument("--attention-in", choices=("actor", "both"), default="actor")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--noise-dims", type=int, default=20, help="uniform noise on this many appended features (default 20)")
    parser.add_argument(
        "--arch-kwargs", type=json.loads, default={}, help='JSON overrides for the attention archs, e.g. \'{"d_model": 32}\''
    )
    parser.add_argument("--adam-unfused", action="store_true", help="experiment: SB3's default (unfused) Adam for every arch")
    parser.add_argument("--mirror", action="store_true",
                        help="each round runs the archs twice, half the steps each time, in its order and then in reverse")
    parser.add_argument("--json", "--out", dest="json", type=Path, help="also write the result as JSON (--out: the old name)")
    args = parser.parse_args(argv)

    th.set_num_threads(1)  # as a worker runs: one core per job
    rounds = args.rounds or (2 if args.quick else 3)
    steps = args.steps or (4096 if args.quick else 16384)
    n_steps = 256 if args.quick else None  # 16 envs x 256 = one 4096-step rollout

    started, load_start = time.perf_counter(), os.getloadavg()[0]
    runs = run(
        args.archs, rounds, steps, n_steps, args.attention_in, args.seed, args.adam_unfused, args.arch_kwargs,
        args.env, args.baseline, args.noise_dims, args.mirror,
    )
    result = {
        "env_id": args.env,
        "baseline": str(args.baseline) if args.baseline else None,
        "noise": f"uniform-{args.noise_dims}",
        "frame_stack": 4,
        "attention_in": args.attention_in,
        "rounds": rounds,
        "steps_per_round": steps,
        "mirror": args.mirror,
        "quick": args.quick,
        "adam_fused": not args.adam_unfused,
        "arch_kwargs": args.arch_kwargs,
        "frame_attention_kwargs": frame_attention_kwargs(args.arch_kwargs),
        "torch": th.__version__,
        "machine": platform.processor() or platform.machine(),
        "target": TARGET,
        "rows": summarize(runs),
        "seconds": round(time.perf_counter() - started, 1),
        "load_1m_start_end": [round(load_start, 2), round(os.getloadavg()[0], 2)],
    }
    ratio, met = target_met(result)
    result["frame_attention_vs_mlp"], result["target_met"] = ratio, met
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    print(markdown(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
