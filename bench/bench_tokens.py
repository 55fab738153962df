"""How an architecture's time per PPO step grows with the tokens: the cost model behind the plan and the ETA.

Frame Attention's tokens are the d features of a frame (the env's own plus the
appended noisy ones), and the variants' are the newest frame's d features, so
their cost grows with the noise width: a part linear in d (per-token
projections, the value path, g's first layer on d x d_model values) and a part
quadratic in d (the d x d attention scores per head, their softmax, A V). PPO
on LunarLanderContinuous-v3 with uniform noise on 0, 20, 40 and 100 appended
features (d = 8, 28, 48, 108), frame stack 4, the Zoo preset with n_steps 256
(update work per env step as in a job), torch on one thread. Every (arch,
width) model is built first and then trained in interleaved rounds; reported:
CPU seconds per step (median over rounds), time per step relative to mlp at
the same width, and for each attention arch the fit of its extra cost over
mlp, ``extra(d) = c + l r + q r^2`` with ``r = d / 28`` (non-negative least
squares over the widths): ``(c, l, q) / (c + l + q)`` is the ``scaling``
:mod:`fa_cli.architectures` uses to carry an arch's cost away from d = 28.

    .venv/bin/python bench/bench_tokens.py                       # mlp and frame_attention, 2 rounds
    .venv/bin/python bench/bench_tokens.py --archs mlp frame_attention feature_attention --rounds 3
    .venv/bin/python bench/bench_tokens.py --json bench/results/tokens.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import scipy.optimize
import torch as th

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_arch import build, job_config  # noqa: E402  (puts the repo on sys.path)
from fa_cli.architectures import REFERENCE_TOKENS  # noqa: E402
from fa_cli.config import ARCHS  # noqa: E402
from fa_cli.presets import LUNAR  # noqa: E402

WIDTHS = (0, 20, 40, 100)
LUNAR_FEATURES = 8


def run(archs: list[str], widths: list[int], rounds: int, steps: int) -> dict[str, Any]:
    th.set_num_threads(1)
    models = {(arch, w): build(job_config(arch, "actor", 256, 0, noise_dims=w)) for arch in archs for w in widths}
    cpu: dict[tuple[str, int], list[float]] = {key: [] for key in models}
    loads = [round(os.getloadavg()[0], 2)]
    keys = list(models)
    for r in range(rounds):
        for key in keys[r % len(keys):] + keys[: r % len(keys)]:
            model = models[key]
            before, started = model.num_timesteps, time.process_time()
            model.learn(steps, reset_num_timesteps=False)
            cpu[key].append((time.process_time() - started) / (model.num_timesteps - before))
            loads.append(round(os.getloadavg()[0], 2))
            print(f"round {r + 1}/{rounds} {key[0]:22s} {key[1]:3d} noisy dims {1 / cpu[key][-1]:7.0f} steps/cpu-s "
                  f"(load {loads[-1]:.2f})", file=sys.stderr, flush=True)
    per_step = {key: statistics.median(v) for key, v in cpu.items()}
    rows = []
    for arch, w in keys:
        base = per_step.get(("mlp", w))
        rows.append({"arch": arch, "noise_dims": w, "tokens": LUNAR_FEATURES + w, "us_per_step": per_step[(arch, w)] * 1e6,
                     "vs_mlp": per_step[(arch, w)] / base if base else None})
    fits = fit_scaling(rows)
    return {"env_id": LUNAR, "rounds": rounds, "steps_per_round": steps, "rows": rows, "fits": fits,
            "load_1m": [min(loads), max(loads)], "torch": th.__version__}


def fit_scaling(rows: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per attention arch, ``extra(d) = c + l r + q r^2`` over its widths (non-negative least squares)."""
    fits = {}
    for arch in dict.fromkeys(row["arch"] for row in rows):
        points = [(row["tokens"] / REFERENCE_TOKENS, row["vs_mlp"] - 1.0) for row in rows if row["arch"] == arch and row["vs_mlp"]]
        if arch == "mlp" or len(points) < 3:
            continue
        r = np.array([p[0] for p in points])
        # Non-negative: no part of the cost shrinks as the tokens grow.
        (c, a, b), _ = scipy.optimize.nnls(np.stack([np.ones_like(r), r, r * r], axis=1), np.array([p[1] for p in points]))
        total = c + a + b
        fits[arch] = {"constant": float(c), "linear": float(a), "quadratic": float(b),
                      "scaling": [round(float(x / total), 3) for x in (c, a, b)], "cost_at_reference": float(1.0 + total)}
    return fits


def markdown(result: dict[str, Any]) -> str:
    widths = sorted({row["noise_dims"] for row in result["rows"]})
    archs = list(dict.fromkeys(row["arch"] for row in result["rows"]))
    cell = {(row["arch"], row["noise_dims"]): row for row in result["rows"]}
    lines = ["| arch | " + " | ".join(f"d = {LUNAR_FEATURES + w} ({w} noisy)" for w in widths) + " | fit: extra(d) = c + l r + q r² | scaling (c, l, q) |",
             "|---|" + "---:|" * len(widths) + "---|---|"]
    for arch in archs:
        cells = []
        for w in widths:
            row = cell[(arch, w)]
            ratio = f" ({row['vs_mlp']:.2f}x)" if row["vs_mlp"] and arch != "mlp" else ""
            cells.append(f"{row['us_per_step']:.0f} µs{ratio}")
        fit = result["fits"].get(arch)
        fit_text = f"c {fit['constant']:.2f}, l {fit['linear']:.2f}, q {fit['quadratic']:.2f}" if fit else ""
        share = ", ".join(f"{x:.2f}" for x in fit["scaling"]) if fit else ""
        lines.append(f"| {arch} | " + " | ".join(cells) + f" | {fit_text} | {share} |")
    lines += ["", f"CPU time per PPO step (median of {result['rounds']} rounds x {result['steps_per_round']} steps), "
              f"{result['env_id']}, uniform noise appended, frame stack 4, n_steps 256, torch {result['torch']} on 1 thread; "
              f"r = d / {REFERENCE_TOKENS}; 1-minute load average {result['load_1m'][0]}-{result['load_1m'][1]}."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--archs", nargs="+", choices=ARCHS, default=["mlp", "frame_attention"])
    parser.add_argument("--widths", nargs="+", type=int, default=list(WIDTHS), help="appended noisy dims")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--steps", type=int, default=4096, help="steps per model per round")
    parser.add_argument("--json", type=Path, help="also write the result as JSON")
    args = parser.parse_args(argv)
    archs = args.archs if "mlp" in args.archs else ["mlp", *args.archs]
    started = time.perf_counter()
    result = run(archs, args.widths, args.rounds, args.steps)
    result["seconds"] = time.perf_counter() - started
    print(markdown(result))
    print(f"\ntook {result['seconds']:.0f} s")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
