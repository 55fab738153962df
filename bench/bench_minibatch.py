"""One PPO minibatch, split into forward, backward and optimizer, against the arithmetic floor.

For each arch, the policy a job builds (``bench_arch.build``: the LunarLander
preset, 20 appended uniform-noise features, frame stack 4, fused Adam) runs
the work of one PPO minibatch on a fixed batch of observations from the env:

- forward: ``policy.evaluate_actions`` and PPO's clipped loss (as ``PPO.train``);
- backward: ``loss.backward()``;
- optimizer: ``clip_grad_norm_`` (max_grad_norm) and ``optimizer.step()``, and
  ``zero_grad`` (set to None);
- rollout: ``policy(obs)`` under ``torch.no_grad()`` on one vectorized step
  (n_envs observations), what ``collect_rollouts`` calls every step. The weights
  stay fixed over a rollout's n_steps calls, so what the extractors keep between
  no-grad calls (folded weights, transposed copies) is formed once per rollout:
  each timed call follows an untimed one on the same weights.

Archs (and, with ``--baseline``, the same attention archs built from another copy of
``fa_cli/nets.py``, e.g. the last commit's) alternate call by call, so load from other
processes hits all alike; each figure is the median of this process's CPU time per
call. The floor is the arithmetic of the attention extractor, counted from the
shapes: multiply-adds of every product (forward, and twice that backward) at the
rate this process measures for a (64 x 1792) by (1792 x 64) product, plus the
attention weights' elementwise passes (softmax forward and backward) at the measured
rate of an elementwise pass over the same number of values. The plain einsum
evaluation of the paper's equations (tests/test_nets.py) would cost more; the
extractors evaluate the folded form (fa_cli/nets.py), and the floor counts that.

    .venv/bin/python bench/bench_minibatch.py                     # all archs, 400 calls each
    .venv/bin/python bench/bench_minibatch.py --quick             # 150 calls each
    .venv/bin/python bench/bench_minibatch.py --baseline /tmp/nets_before.py --archs mlp frame_attention
    .venv/bin/python bench/bench_minibatch.py --json bench/results/minibatch.json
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
from common import load_nets_copy, log  # noqa: E402

PHASES = ("forward", "backward", "optimizer", "rollout")


def _gemm_rate(calls: int = 200) -> float:
    """Multiply-adds per CPU second of a (64 x 1792) @ (1792 x 64) product (g's first layer's shape)."""
    a, b = th.randn(64, 1792), th.randn(1792, 64)
    for _ in range(20):
        a @ b
    times = []
    for _ in range(calls):
        started = time.process_time()
        a @ b
        times.append(time.process_time() - started)
    return 64 * 1792 * 64 / statistics.median(times)


def _elementwise_rate(values: int, calls: int = 200) -> float:
    """Values per CPU second of one elementwise pass (``torch.mul`` into a buffer) over ``values`` floats."""
    x, y, out = th.randn(values), th.randn(values), th.empty(values)
    for _ in range(20):
        th.mul(x, y, out=out)
    times = []
    for _ in range(calls):
        started = time.process_time()
        th.mul(x, y, out=out)
        times.append(time.process_time() - started)
    return values / statistics.median(times)


def floor_counts(arch: str, batch: int, d: int, frames: int, kw: dict[str, int]) -> dict[str, float]:
    """Multiply-adds (forward) and attention-weight values of the attention extractor, from its shapes."""
    d_model, heads, out_dim, m = kw["d_model"], kw["heads"], kw["out_dim"], kw["features_dim"]
    weights = batch * heads * d * d
    if arch == "frame_attention":
        macs = (
            batch * d * frames * heads * frames  # effective queries, H~ [G_h; r_h]
            + 2 * batch * d * d * heads * frames  # scores and A_h H~ (inner size F)
            + batch * d * heads * frames * d_model  # (A_h H~) W W_h^V W_h^O
            + batch * d * d_model * out_dim + batch * out_dim * m  # g
        )
    else:
        d_k = d_model // heads
        macs = (
            batch * d * d_model  # the per-feature values (one multiply-add each, folded)
            + 3 * batch * heads * d * d  # scores from x_i, x_j and the folds' products (three multiply-adds each)
            + batch * heads * d * d * d_k  # A V
        )
        if arch != "hard_gated_attention":
            macs += batch * d * d_model * d_model  # W^O (Hard-Gated folds it into its read-out, once per batch)
        if arch == "selective_attention":
            macs += batch * d * d_model * kw.get("bottleneck", 8) + batch * kw.get("bottleneck", 8) * out_dim + batch * out_dim * m
        elif arch == "hard_gated_attention":
            macs += d * 2 * d_model * d_model + batch * d * d_model * 2 + batch * d * out_dim + batch * out_dim * m
        else:
            macs += batch * d * d_model * out_dim + batch * out_dim * m
    return {"forward_macs": float(macs), "attention_weights": float(weights)}


def _contenders(archs: list[str], baseline: Path | None) -> dict[str, Any]:
    """name -> (arch, PPO model); ``<arch> (baseline)`` ones use the baseline file's extractor class."""
    import bench_arch

    models: dict[str, Any] = {}
    old = load_nets_copy(baseline) if baseline else None
    for arch in archs:
        config = bench_arch.job_config(arch, "actor", 256, 0)
        models[arch] = (arch, bench_arch.build(config))
        if old is not None and arch != "mlp":
            from fa_cli.nets.registry import EXTRACTORS

            models[f"{arch} (baseline)"] = (arch, bench_arch.build(config, extractor=getattr(old, EXTRACTORS[arch].__name__)))
    return models


def _batch(model: Any, batch_size: int) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
    """A batch of real stacked observations (random actions), actions, old log-probs and advantages."""
    import numpy as np

    venv = model.get_env()
    obs = [venv.reset()]
    rng = np.random.default_rng(0)
    while sum(len(o) for o in obs) < batch_size + venv.num_envs:
        actions = rng.uniform(-1, 1, size=(venv.num_envs, *venv.action_space.shape)).astype(np.float32)
        obs.append(venv.step(actions)[0])
    flat = th.as_tensor(np.concatenate(obs)[-batch_size:], dtype=th.float32)
    actions = th.as_tensor(rng.uniform(-1, 1, size=(batch_size, *venv.action_space.shape)), dtype=th.float32)
    with th.no_grad():
        _, old_log_prob, _ = model.policy.evaluate_actions(flat, actions)
    advantages = th.as_tensor(rng.normal(size=batch_size), dtype=th.float32)
    return flat, actions, old_log_prob, advantages


def _steps(model: Any, batch_size: int) -> dict[str, Callable[[], None]]:
    """The four timed phases of one minibatch, as PPO.train runs them (clip range 0.2, the preset's coefficients)."""
    policy = model.policy
    obs, actions, old_log_prob, advantages = _batch(model, batch_size)
    rollout_obs = obs[: model.get_env().num_envs].clone()
    returns = th.randn(batch_size)
    state: dict[str, Any] = {}

    def forward() -> None:
        values, log_prob, entropy = policy.evaluate_actions(obs, actions)
        adv = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        ratio = th.exp(log_prob - old_log_prob)
        policy_loss = -th.min(adv * ratio, adv * th.clamp(ratio, 0.8, 1.2)).mean()
        value_loss = th.nn.functional.mse_loss(returns, values.flatten())
        entropy_loss = -th.mean(entropy) if entropy is not None else -th.mean(-log_prob)
        state["loss"] = policy_loss + model.ent_coef * entropy_loss + model.vf_coef * value_loss

    def backward() -> None:
        policy.optimizer.zero_grad()
        state.pop("loss").backward()

    def optimizer() -> None:
        th.nn.utils.clip_grad_norm_(policy.parameters(), model.max_grad_norm)
        policy.optimizer.step()

    def rollout() -> None:
        with th.no_grad():
            policy(rollout_obs)

    return {"forward": forward, "backward": backward, "optimizer": optimizer, "rollout": rollout}


def run(archs: list[str], calls: int, baseline: Path | None) -> dict[str, Any]:
    th.set_num_threads(1)
    from fa_cli.nets.registry import ARCH_DEFAULTS

    models = _contenders(archs, baseline)
    batch_size = models[archs[0]][1].batch_size
    steps = {name: _steps(model, batch_size) for name, (_, model) in models.items()}
    times: dict[str, dict[str, list[float]]] = {name: {p: [] for p in PHASES} for name in models}
    names = list(models)
    load_seen = [round(os.getloadavg()[0], 2)]
    warm = 30
    for i in range(warm + calls):
        for name in names[i % len(names):] + names[: i % len(names)]:
            for phase in PHASES:
                if phase == "rollout":
                    steps[name][phase]()  # the rollout's first call on these weights, untimed
                started = time.process_time()
                steps[name][phase]()
                if i >= warm:
                    times[name][phase].append(time.process_time() - started)
        if i % 50 == 0:
            load_seen.append(round(os.getloadavg()[0], 2))
            log(f"call {i}/{warm + calls} (load {load_seen[-1]})")
    gemm, elem = _gemm_rate(), None
    rows = []
    for name, (arch, model) in models.items():
        med = {p: statistics.median(times[name][p]) * 1e3 for p in PHASES}
        row: dict[str, Any] = {"name": name, "arch": arch, **{f"{p}_ms": med[p] for p in PHASES}}
        row["minibatch_ms"] = med["forward"] + med["backward"] + med["optimizer"]
        if arch != "mlp":
            obs_dim = model.observation_space.shape[0]
            counts = floor_counts(arch, batch_size, obs_dim // 4, 4, ARCH_DEFAULTS[arch])
            if elem is None:
                elem = _elementwise_rate(int(counts["attention_weights"]))
            # forward + backward products (x3), softmax forward (3 passes) and backward (3 passes).
            row["floor_ms"] = (3 * counts["forward_macs"] / gemm + 6 * counts["attention_weights"] / elem) * 1e3
            row.update(counts)
        rows.append(row)
    base = next((r for r in rows if r["arch"] == "mlp"), None)
    for row in rows:
        if base:
            row["minibatch_vs_mlp"] = row["minibatch_ms"] / base["minibatch_ms"]
            row["rollout_vs_mlp"] = row["rollout_ms"] / base["rollout_ms"]
            if "floor_ms" in row:
                row["extra_ms"] = row["minibatch_ms"] - base["minibatch_ms"]
    load_seen.append(round(os.getloadavg()[0], 2))
    return {
        "calls": calls,
        "batch_size": batch_size,
        "baseline": str(baseline) if baseline else None,
        "gemm_gmacs": gemm / 1e9,
        "elementwise_gvalues": (elem or 0) / 1e9,
        "rows": rows,
        "load_1m": load_seen,
        "torch": th.__version__,
    }


def markdown(result: dict[str, Any]) -> str:
    lines = [
        "| arch | forward ms | backward ms | optimizer ms | **minibatch ms** | vs mlp | extractor floor ms | "
        "extra over mlp ms | rollout call ms (n_envs obs) | vs mlp |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in result["rows"]:
        floor = f"{r['floor_ms']:.2f}" if "floor_ms" in r else ""
        extra = f"{r['extra_ms']:.2f}" if "extra_ms" in r else ""
        lines.append(
            f"| {r['name']} | {r['forward_ms']:.2f} | {r['backward_ms']:.2f} | {r['optimizer_ms']:.2f} | "
            f"**{r['minibatch_ms']:.2f}** | {r.get('minibatch_vs_mlp', 0):.2f}x | {floor} | {extra} | "
            f"{r['rollout_ms']:.3f} | {r.get('rollout_vs_mlp', 0):.2f}x |"
        )
    lines += [
        "",
        f"Batch {result['batch_size']}, medians of {result['calls']} calls per phase (CPU time of this process), archs "
        f"alternating call by call; torch {result['torch']} on 1 thread. Measured rates for the floor: "
        f"{result['gemm_gmacs']:.1f} G multiply-adds/s for a (64 x 1792) @ (1792 x 64) product, "
        f"{result['elementwise_gvalues']:.2f} G values/s for one elementwise pass over the attention weights. "
        f"1-minute load average during the run: {min(result['load_1m']):.2f} to {max(result['load_1m']):.2f}.",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from fa_cli.config import ARCHS

    parser = common.bench_parser()
    parser.add_argument("--archs", nargs="+", choices=ARCHS, default=list(ARCHS))
    parser.add_argument("--calls", type=int, help="timed calls per phase and arch (default 400, quick 150)")
    parser.add_argument("--baseline", type=Path, help="another fa_cli/nets.py whose attention extractors run alongside")
    args = parser.parse_args(argv)
    calls = args.calls or (150 if args.quick else 400)
    common.run_and_report(args, lambda: run(args.archs, calls, args.baseline), markdown)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
