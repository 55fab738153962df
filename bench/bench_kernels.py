"""The C kernels alone, forward and backward, against another revision's, call by call.

A kernel is a few percent of a PPO step, so a change to one is lost in a PPO
benchmark's round-to-round spread on these shared machines. Here each kernel of
``fa_cli/csrc/attention.c`` that the attention's forward and backward run
(``fa_core``, ``variant_attend``, ``feature_core`` and their backwards) is called on its own, at the
default sizes (LunarLander with 20 noisy features: d = 28 tokens, F = 4, d_model 64,
4 heads) and at a minibatch's 64 samples and a rollout step's 16, on the same inputs
for both revisions, the two alternating call by call. Reported: the median CPU time
of a call (this process's), and current / baseline.

The baseline is a copy of the package (``git archive REV fa_cli | tar -x -C DIR``) whose
``native.py`` builds and loads its own revision's ``csrc/attention.c``; its kernels must
take the same arguments as the current ones (true of every revision since the variants'
kernel reads x; what a kernel writes may be laid out differently, which does not change
what a call costs, and the buffers are as large as the largest layout). A kernel only one
of the two revisions has (``fa_core``, before which Frame Attention's kernel was
``fa_attend``, from the queries to A_h H~; ``feature_core``, before which Feature- and
Selective-Attention ran ``variant_attend`` and torch's output projection and ReLU) is left out of the comparison, with a line
saying so; ``bench_minibatch.py --baseline`` compares such revisions whole.

    .venv/bin/python bench/bench_kernels.py --baseline /tmp/b0/fa_cli
    .venv/bin/python bench/bench_kernels.py --baseline /tmp/b0/fa_cli --calls 2000 --json bench/results/kernels.json
"""

from __future__ import annotations

import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any, Callable

import torch as th

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402  (puts the repo on sys.path)
from common import load_native_copy, log  # noqa: E402

D, FRAMES, D_MODEL, HEADS = 28, 4, 64, 4
BATCHES = (64, 16)


def _calls(kernels: Any, batch: int) -> dict[str, Callable[[], int]]:
    """Each timed kernel as a call with its own output buffers; the inputs are seeded, so both revisions get the same."""
    g = th.Generator().manual_seed(0)
    e, columns = D_MODEL // HEADS, D * HEADS

    def randn(*shape: int, scale: float = 1.0) -> th.Tensor:
        return th.randn(*shape, generator=g) * scale

    h, g_cat = randn(batch, D, FRAMES), randn(FRAMES + 1, HEADS * FRAMES, scale=0.5)
    value_out, value_bias = randn(HEADS * FRAMES, D_MODEL, scale=0.3), randn(D_MODEL, scale=0.1)
    fa_weights = th.empty(batch, D, columns)
    q_eff, fa_att, fa_y = th.empty(batch, D, HEADS * FRAMES), th.empty(batch, D, HEADS * FRAMES), th.empty(batch, D, D_MODEL)
    grad_y, grad_h = randn(batch, D, D_MODEL), th.empty(batch, FRAMES, D)
    grad_g_cat, grad_value_out, grad_value_bias = th.empty_like(g_cat), th.empty_like(value_out), th.empty(D_MODEL)
    x, pair, value = randn(batch, D), randn(HEADS, 2 * D, 2 * D, scale=0.3), randn(HEADS, 2 * D, e)
    # The variants' weights at the kernel's padded size (queries to a multiple of 8), which holds
    # the layout of every revision (d x d before the padding).
    weights, u, grad_u = th.zeros(batch, HEADS, D, (D + 7) // 8 * 8), th.empty(batch, D, D_MODEL), randn(batch, D, D_MODEL)
    grad_x, grad_pair, grad_value = th.empty(batch, D), th.empty_like(pair), th.empty_like(value)
    p = th.Tensor.data_ptr
    calls: dict[str, Callable[[], int]] = {}
    if hasattr(kernels, "fa_core"):
        fa_inputs = (p(h), p(g_cat), p(value_out), p(value_bias))
        kernels.fa_core(batch, D, FRAMES, HEADS, D_MODEL, e**-0.5, *fa_inputs, p(q_eff), p(fa_weights), p(fa_att), p(fa_y))
        calls["fa_core"] = lambda: kernels.fa_core(batch, D, FRAMES, HEADS, D_MODEL, e**-0.5, *fa_inputs, p(q_eff),
                                                   p(fa_weights), p(fa_att), p(fa_y))
        calls["fa_core_backward"] = lambda: kernels.fa_core_backward(
            batch, D, FRAMES, HEADS, D_MODEL, e**-0.5, p(h), p(q_eff), p(fa_weights), p(fa_att), p(fa_y), p(g_cat),
            p(value_out), p(grad_y), p(grad_h), p(grad_g_cat), p(grad_value_out), p(grad_value_bias))
    kernels.variant_attend(batch, D, HEADS, e, p(x), D, p(pair), p(value), p(weights), p(u))
    calls["variant_attend"] = lambda: kernels.variant_attend(batch, D, HEADS, e, p(x), D, p(pair), p(value), p(weights), p(u))
    calls["variant_attend_backward"] = lambda: kernels.variant_attend_backward(
        batch, D, HEADS, e, p(x), D, p(pair), p(value), p(weights), p(grad_u), p(grad_x), p(grad_pair), p(grad_value))
    if hasattr(kernels, "feature_core"):
        out_weight, f_weights, f_u, f_y = randn(D_MODEL, D_MODEL, scale=0.1), th.zeros_like(weights), th.empty_like(u), th.empty_like(u)
        grad_out_weight = th.empty_like(out_weight)
        f_inputs = (p(x), D, p(pair), p(value), p(out_weight))
        kernels.feature_core(batch, D, HEADS, e, *f_inputs, p(f_weights), p(f_u), p(f_y))
        calls["feature_core"] = lambda: kernels.feature_core(batch, D, HEADS, e, *f_inputs, p(f_weights), p(f_u), p(f_y))
        calls["feature_core_backward"] = lambda: kernels.feature_core_backward(
            batch, D, HEADS, e, *f_inputs, p(f_weights), p(f_u), p(f_y), p(grad_u), p(grad_x), p(grad_pair), p(grad_value),
            p(grad_out_weight))
    return calls


def run(baseline: Path, calls: int) -> dict[str, Any]:
    from fa_cli.nets import native

    th.set_num_threads(1)
    revisions = {"current": native.kernels(), "baseline": load_native_copy(baseline).kernels()}
    for name, kernels in revisions.items():
        if kernels is None:
            raise SystemExit(f"the {name} C kernels could not be built; nothing to compare")
    loads = [round(os.getloadavg()[0], 2)]
    rows = []
    for batch in BATCHES:
        contenders = {name: _calls(kernels, batch) for name, kernels in revisions.items()}
        for kernel in contenders["current"]:
            if kernel not in contenders["baseline"]:
                log(f"{kernel}: the baseline has no such kernel; left out")
                continue
            times: dict[str, list[float]] = {name: [] for name in contenders}
            for i in range(20 + calls):
                for name in (list(contenders) if i % 2 else list(contenders)[::-1]):
                    started = time.process_time()
                    contenders[name][kernel]()
                    if i >= 20:
                        times[name].append(time.process_time() - started)
            ms = {name: statistics.median(t) * 1e3 for name, t in times.items()}
            rows.append({"kernel": kernel, "batch": batch, "current_ms": ms["current"], "baseline_ms": ms["baseline"],
                         "ratio": ms["current"] / ms["baseline"]})
            loads.append(round(os.getloadavg()[0], 2))
            log(f"{kernel} batch {batch}: {ms['current']:.3f} ms against {ms['baseline']:.3f} (load {loads[-1]})")
    return {"baseline": str(baseline), "calls": calls, "rows": rows, "load_1m": loads, "torch": th.__version__,
            "sizes": {"d": D, "frames": FRAMES, "d_model": D_MODEL, "heads": HEADS}}


def markdown(result: dict[str, Any]) -> str:
    lines = ["| kernel | samples | current ms | baseline ms | current / baseline |", "|---|---:|---:|---:|---:|"]
    for r in result["rows"]:
        lines.append(f"| {r['kernel']} | {r['batch']} | {r['current_ms']:.3f} | {r['baseline_ms']:.3f} | {r['ratio']:.3f} |")
    lines += ["", f"Medians of {result['calls']} calls each, the two revisions alternating call by call (CPU time of this "
              f"process), d = {D} tokens, F = {FRAMES}, d_model {D_MODEL}, {HEADS} heads; baseline {result['baseline']}. "
              f"1-minute load average during the run: {min(result['load_1m']):.2f} to {max(result['load_1m']):.2f}."]
    return "\n".join(lines)


def main() -> None:
    parser = common.bench_parser()
    parser.add_argument("--baseline", type=Path, required=True, help="a copy of fa_cli (git archive REV fa_cli | tar -x -C DIR)")
    parser.add_argument("--calls", type=int, help="timed calls per kernel, size and revision (default 1000, quick 200)")
    args = parser.parse_args()
    calls = args.calls or (200 if args.quick else 1000)
    common.run_and_report(args, lambda: run(args.baseline, calls), markdown)


if __name__ == "__main__":
    main()
