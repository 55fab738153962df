"""torch.compile against eager for what the attention extractors run as torch ops around their kernel.

Feature-Attention's output projection, ReLU and g (the paper's shallow MLP on d x d_model
inputs) are plain torch ops, forward and backward, at the default sizes (28 tokens,
d_model 64, a minibatch of 64): the part of the extractor torch.compile could fuse. The
same module runs eager and compiled (``torch.compile``, default mode), with the same
weights, alternating call by call; each figure is the median of this process's CPU time
per forward and backward. The compile time is that of the first call.

    .venv/bin/python bench/bench_compile.py
    .venv/bin/python bench/bench_compile.py --calls 500 --json bench/results/compile.json
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path
from typing import Any

import torch as th
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402  (puts the repo on sys.path)
from common import log  # noqa: E402


class _AfterAttention(nn.Module):
    """Feature-Attention after its kernel: Z^ = U W^O, ReLU, g (fa_cli.nets.frame_attention.FeatureAttentionExtractor)."""

    def __init__(self, tokens: int, d_model: int, out_dim: int, features_dim: int) -> None:
        super().__init__()
        from fa_cli.nets.frame_attention import shallow_mlp

        self.out_proj = nn.Linear(d_model, d_model, bias=False)
        self.mlp = shallow_mlp(tokens * d_model, out_dim, features_dim)

    def forward(self, u: th.Tensor) -> th.Tensor:
        return self.mlp(th.relu(self.out_proj(u)).flatten(1))


def run(calls: int) -> dict[str, Any]:
    th.set_num_threads(1)
    th.manual_seed(0)
    tokens, d_model, batch = 28, 64, 64
    eager = _AfterAttention(tokens, d_model, 64, 64)
    twin = _AfterAttention(tokens, d_model, 64, 64)
    twin.load_state_dict(eager.state_dict())
    compiled = th.compile(twin)
    u = th.randn(batch, tokens, d_model, requires_grad=True)
    grad = th.randn(batch, 64)

    def step(module: nn.Module) -> None:
        module(u).backward(grad)

    started = time.perf_counter()
    step(compiled)
    compile_s = time.perf_counter() - started
    log(f"compiled in {compile_s:.1f} s")
    for _ in range(30):
        step(eager)
        step(compiled)
    times: dict[str, list[float]] = {"eager": [], "compiled": []}
    for i in range(calls):
        order = (("eager", eager), ("compiled", compiled)) if i % 2 else (("compiled", compiled), ("eager", eager))
        for name, module in order:
            begun = time.process_time()
            step(module)
            times[name].append(time.process_time() - begun)
    med = {name: statistics.median(values) * 1e3 for name, values in times.items()}
    return {"calls": calls, "batch": batch, "tokens": tokens, "d_model": d_model, "compile_s": compile_s,
            "eager_ms": med["eager"], "compiled_ms": med["compiled"], "compiled_vs_eager": med["compiled"] / med["eager"],
            "torch": th.__version__}


def markdown(result: dict[str, Any]) -> str:
    return (
        "| forward and backward | ms (median) |\n|---|---:|\n"
        f"| eager | {result['eager_ms']:.3f} |\n| torch.compile | {result['compiled_ms']:.3f} |\n\n"
        f"torch.compile takes {result['compiled_vs_eager']:.2f}x eager's time (compiling took "
        f"{result['compile_s']:.1f} s): Feature-Attention's output projection, ReLU and g at batch {result['batch']}, "
        f"{result['tokens']} tokens, d_model {result['d_model']}, medians of {result['calls']} calls each, alternating; "
        f"torch {result['torch']} on 1 thread."
    )


def main(argv: list[str] | None = None) -> int:
    parser = common.bench_parser()
    parser.add_argument("--calls", type=int, help="timed calls each, eager and compiled (default 1000, quick 200)")
    args = parser.parse_args(argv)
    calls = args.calls or (200 if args.quick else 1000)
    common.run_and_report(args, lambda: run(calls), markdown)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
