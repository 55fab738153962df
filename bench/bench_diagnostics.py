"""What storing PPO's diagnostics costs a job: an fa job with and without them, side by side.

Per env, the RL Zoo preset (clean observations, frame stack 1, mlp) is trained
as an fa job (``bench_overhead.fa_run``: plan on a fresh SQLite file, claim,
``train.run_job`` with its evals, heartbeats and checkpoints) in interleaved
rounds, twice per round with the same seed:

- ``with``: as every job runs: ``DiagnosticsRecorder.take_diagnostics`` reads SB3's
  logger after every update and ``record_progress`` stores the ``ppo`` rows;
- ``without``: the same job with ``take_diagnostics`` replaced by a no-op, so
  nothing is read or stored (the one difference between the two).

The figure is the per-round ratio of training steps per CPU-second (evals
excluded), with: without, reported as a median with its spread.

    .venv/bin/python bench/bench_diagnostics.py [--quick] [--json out.json]
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402
from bench_overhead import budgets, fa_run, warm_up  # noqa: E402
from common import interleave, log, median, spread  # noqa: E402


def run(quick: bool) -> dict[str, Any]:
    import torch

    from fa_cli.training.callbacks import DiagnosticsRecorder

    torch.set_num_threads(1)
    rounds = 3 if quick else 5
    out: dict[str, Any] = {"machine": common.machine(), "rounds": rounds, "envs": {}}
    keep = DiagnosticsRecorder.take_diagnostics
    for env_id, budget in budgets(quick).items():
        warm_up(env_id)
        with tempfile.TemporaryDirectory() as tmp:
            work = Path(tmp)

            def job(seed: int, diagnostics: bool) -> dict[str, Any]:
                DiagnosticsRecorder.take_diagnostics = keep if diagnostics else (lambda self: None)
                try:
                    return fa_run(env_id, budget["steps"], budget["ppo"], budget["eval_points"], 100 + seed, work)
                finally:
                    DiagnosticsRecorder.take_diagnostics = keep

            results = interleave(rounds, {"with": lambda r: job(r, True), "without": lambda r: job(r, False)}, label=env_id)
        ratios = [w["train_steps_per_cpu_s"] / wo["train_steps_per_cpu_s"] for w, wo in zip(results["with"], results["without"])]
        out["envs"][env_id] = {
            "steps": budget["steps"],
            "ratio_median": round(median(ratios), 4),
            "ratios": [round(r, 4) for r in ratios],
            "with_steps_per_cpu_s": round(median([r["train_steps_per_cpu_s"] for r in results["with"]]), 1),
            "without_steps_per_cpu_s": round(median([r["train_steps_per_cpu_s"] for r in results["without"]]), 1),
            "load_1m": [r["load_1m"] for r in results["with"] + results["without"]],
        }
        log(f"{env_id}: with/without diagnostics {median(ratios):.4f} ({spread(ratios, '{:.3f}')})")
    return out


def markdown(result: dict[str, Any]) -> str:
    lines = [
        "| env | steps per job | with diagnostics (train steps / CPU-s) | without | ratio with / without (median, per round) | load (1 min) |",
        "|---|---:|---:|---:|---|---|",
    ]
    for env_id, r in result["envs"].items():
        lines.append(
            f"| {env_id} | {r['steps']:,} | {r['with_steps_per_cpu_s']:,.0f} | {r['without_steps_per_cpu_s']:,.0f} "
            f"| **{r['ratio_median']:.3f}** ({', '.join(f'{x:.3f}' for x in r['ratios'])}) "
            f"| {min(r['load_1m']):.1f}-{max(r['load_1m']):.1f} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    common.main_for(run, markdown)
