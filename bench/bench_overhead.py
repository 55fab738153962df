"""Orchestrator overhead: one PPO config trained by a plain SB3 script and as an fa job.

Per env, the RL Zoo preset (``fa_cli.presets``; clean observations, frame stack
1, arch ``mlp``) is trained, in interleaved rounds, by

- ``plain``: the script anyone would write: ``make_vec_env(env_id, n_envs,
  env_kwargs={"render_mode": None})`` (+ ``VecNormalize`` when the preset says so),
  ``PPO("MlpPolicy", ..., **preset)`` and ``model.learn(steps)``;
- ``fa``: the same budget planned as an fa job (``expand_spec`` + ``add_jobs`` on a
  fresh SQLite file) and trained through the worker's path in this process:
  ``queue.claim`` then ``train.run_job`` (learn in chunks, the job's callbacks with their
  heartbeats, deterministic evals, checkpoints and metrics in one transaction each).

Both run on one torch thread, with the same seed in a round (a new seed each
round). ``fa`` is timed from the claim to ``run_job``'s return, and the time
spent in ``evaluate``, ``pack_checkpoint``, ``record_progress`` and ``heartbeat``
is measured by wrapping those functions, so the figures are

- fa total: steps / (wall incl. env and model set-up, evals, checkpoints);
- fa training: steps / (that wall minus the eval time), the fair comparison with
  the plain script, which evaluates nothing (target: >= 0.95x plain);
- plain: steps / (wall incl. its env and model set-up).

Ratios are taken per round (side by side) and reported as medians.

    .venv/bin/python bench/bench_overhead.py [--quick] [--json out.json]
"""

from __future__ import annotations

import importlib
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402
from common import interleave, log, median, spread, timed  # noqa: E402

ACTIVATIONS = {"tanh": "Tanh", "relu": "ReLU"}
PLAIN_MODELS: dict[int, Any] = {}  # the last plain model of each seed, to compare with the fa job's
FA_MODELS: dict[int, Any] = {}


def same_weights(a: Any, b: Any) -> bool:
    """Whether two PPO models ended with identical policy weights (the same learning trajectory)."""
    import torch

    pa, pb = list(a.policy.state_dict().values()), list(b.policy.state_dict().values())
    return len(pa) == len(pb) and all(torch.equal(x, y) for x, y in zip(pa, pb))


def budgets(quick: bool) -> dict[str, dict[str, Any]]:
    """Per env: steps, PPO overrides (quick shortens the rollout, for both contenders alike), eval points."""
    from fa_cli.presets import ANT, LUNAR

    if quick:
        return {
            LUNAR: {"steps": 16_384, "ppo": {"n_steps": 256}, "eval_points": 4},
            ANT: {"steps": 4_096, "ppo": {"n_steps": 128}, "eval_points": 2},
        }
    # Full: the preset unchanged; eval_points 10 as planned (at these budgets: one eval per rollout, at most).
    return {
        LUNAR: {"steps": 65_536, "ppo": {}, "eval_points": 10},
        ANT: {"steps": 16_384, "ppo": {}, "eval_points": 10},
    }


def preset_ppo(env_id: str, overrides: dict[str, Any]) -> tuple[dict[str, Any], int, bool]:
    from fa_cli.presets import preset_for

    preset = preset_for(env_id)
    ppo = {**preset["ppo"], **overrides}
    return ppo, preset["n_envs"], preset["normalize"]


def job_optimizer_kwargs(env_id: str) -> dict[str, Any] | None:
    """The ``optimizer_kwargs`` an fa job of this env gives SB3 (``fa_cli.nets.frame_attention.policy_for``; fused Adam)."""
    from fa_cli.nets.registry import policy_for
    from fa_cli.presets import preset_for

    _, kwargs = policy_for("mlp", preset_for(env_id)["ppo"].get("policy_kwargs", {}), {}, "actor", 1)
    return kwargs.get("optimizer_kwargs")


def plain_run(env_id: str, steps: int, overrides: dict[str, Any], seed: int, *, job_optimizer: bool = True) -> dict[str, Any]:
    """The plain SB3 script.

    :param job_optimizer: give Adam the fa job's ``optimizer_kwargs`` (the same config, so the
        same learning trajectory); False: SB3's default Adam, as a stock script gets it
    """
    import torch.nn as nn
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    from fa_cli.envs import _ensure_registered, _quiet_c_output

    _ensure_registered(env_id)  # registers AntBulletEnv-v0 (import pybullet_envs_gymnasium)
    ppo, n_envs, normalize = preset_ppo(env_id, overrides)
    policy_kwargs = dict(ppo.pop("policy_kwargs", {}))
    if "activation_fn" in policy_kwargs:
        policy_kwargs["activation_fn"] = getattr(nn, ACTIVATIONS[policy_kwargs["activation_fn"]])
    optimizer_kwargs = job_optimizer_kwargs(env_id) if job_optimizer else None
    if optimizer_kwargs:
        policy_kwargs["optimizer_kwargs"] = optimizer_kwargs
    with timed() as total:
        with _quiet_c_output():  # pybullet prints on connect; silence it as fa does
            venv = make_vec_env(env_id, n_envs=n_envs, seed=seed, env_kwargs={"render_mode": None})
            if normalize:
                venv = VecNormalize(venv, gamma=ppo.get("gamma", 0.99))
        model = PPO("MlpPolicy", venv, policy_kwargs=policy_kwargs, seed=seed, device="cpu", verbose=0, **ppo)
        # The one line a plain script would not have: the env seeds an fa job uses (env i: seed*1000 + i),
        # so that both runs follow the same learning trajectory and do the same work.
        venv.seed(1000 * seed)
        with timed() as learn, _quiet_c_output():
            model.learn(steps)
    venv.close()
    done = model.num_timesteps
    if job_optimizer:
        PLAIN_MODELS[seed] = model
    return {
        "steps": done,
        "wall_s": total["wall"],
        "cpu_s": total["cpu"],
        "learn_s": learn["wall"],
        "steps_per_s": done / total["wall"],
        "steps_per_cpu_s": done / total["cpu"],
    }


SPEC = """
[[phase]]
name = "bench"
env = "{env}"
arch = "mlp"
frame_stack = 1
seeds = [{seed}]
timesteps = {steps}
eval_points = {eval_points}
{ppo}
"""


class Wrapped:
    """Accumulates wall time and calls of module functions while installed."""

    def __init__(self, targets: dict[str, tuple[Any, str]]):
        self.targets = targets
        self.seconds = {name: 0.0 for name in targets}
        self.cpu = {name: 0.0 for name in targets}
        self.calls = {name: 0 for name in targets}
        self._saved: dict[str, Any] = {}

    def __enter__(self) -> Wrapped:
        import time

        for name, (module, attr) in self.targets.items():
            original = getattr(module, attr)
            self._saved[name] = original

            def wrapper(*args: Any, _name: str = name, _original: Any = original, **kwargs: Any) -> Any:
                started, cpu = time.perf_counter(), time.process_time()
                try:
                    return _original(*args, **kwargs)
                finally:
                    self.seconds[_name] += time.perf_counter() - started
                    self.cpu[_name] += time.process_time() - cpu
                    self.calls[_name] += 1

            setattr(module, attr, wrapper)
        return self

    def __exit__(self, *exc: Any) -> None:
        for name, (module, attr) in self.targets.items():
            setattr(module, attr, self._saved[name])


def fa_run(env_id: str, steps: int, overrides: dict[str, Any], eval_points: int, seed: int, workdir: Path) -> dict[str, Any]:
    """The fa job: plan on a fresh SQLite file, then claim + run_job as a worker does."""
    from fa_cli import queue
    from fa_cli.training import run as train
    from fa_cli.planning.spec import expand_spec
    from fa_cli.db.engine import open_store
    from fa_cli.db.models import Job

    spec = workdir / f"{env_id}-{seed}.toml"
    ppo = "ppo = { " + ", ".join(f"{k} = {v}" for k, v in overrides.items()) + " }" if overrides else ""
    spec.write_text(SPEC.format(env=env_id, seed=seed, steps=steps, eval_points=eval_points, ppo=ppo))
    db = workdir / f"{env_id}-{seed}-{time.time_ns()}.sqlite"
    store = open_store(str(db))
    with timed() as plan:
        queue.add_jobs(store, expand_spec(spec))
    probes = Wrapped({
        "evaluate": (train, "evaluate"),
        "pack_checkpoint": (train, "pack_checkpoint"),
        "record_progress": (queue, "record_progress"),
        "heartbeat": (queue, "heartbeat"),
        "build_env": (train, "build_vec_env"),
        "build_model": (train, "build_model"),
    })
    built: list[Any] = []
    original_build = train.build_model

    def keep_model(*args: Any, **kwargs: Any) -> Any:
        built.append(original_build(*args, **kwargs))
        return built[-1]

    train.build_model = keep_model
    try:
        with probes, timed() as total:
            job = queue.claim(store, "bench")
            assert job is not None
            outcome = train.run_job(store, job, on_progress=lambda p: None)
    finally:
        train.build_model = original_build
    assert outcome == "done", outcome
    FA_MODELS[seed] = built[-1]
    with store.read() as conn:
        row = conn.execute(Job.__table__.select()).one()
    store.dispose()
    done = row.steps_done
    s = probes.seconds
    train_s = total["wall"] - s["evaluate"]
    return {
        "steps": done,
        "wall_s": total["wall"],
        "cpu_s": total["cpu"],
        "plan_s": plan["wall"],
        "eval_s": s["evaluate"],
        "eval_cpu_s": probes.cpu["evaluate"],
        "evals": probes.calls["evaluate"],
        "checkpoint_s": s["pack_checkpoint"] + s["record_progress"],
        "heartbeat_s": s["heartbeat"],
        "heartbeats": probes.calls["heartbeat"],
        "setup_s": s["build_env"] + s["build_model"],
        "steps_per_s": done / total["wall"],
        "train_steps_per_s": done / train_s,
        "steps_per_cpu_s": done / total["cpu"],
        "train_steps_per_cpu_s": done / (total["cpu"] - probes.cpu["evaluate"]),
    }


def warm_up(env_id: str) -> None:
    """Pay the one-time costs (imports, pybullet's first connect, torch's first layers) before any round."""
    importlib.import_module("stable_baselines3.common.env_util")  # the plain script's make_vec_env

    from fa_cli.config import JobConfig
    from fa_cli.envs import build_vec_env
    from fa_cli.presets import preset_for
    from fa_cli.training.agent import build_model

    preset = preset_for(env_id)
    config = JobConfig(env_id=env_id, n_envs=2, normalize=preset["normalize"], ppo={**preset["ppo"], "n_steps": 64}, phase="warm-up")
    venv = build_vec_env(config)
    build_model(config, venv).learn(128)
    venv.close()


def run(quick: bool) -> dict[str, Any]:
    import torch

    from fa_cli.presets import preset_for

    torch.set_num_threads(1)  # as a worker does
    for env_id in budgets(quick):
        warm_up(env_id)
    rounds = 3
    out: dict[str, Any] = {"rounds": rounds, "envs": {}}
    with tempfile.TemporaryDirectory(prefix="fa-bench-overhead-") as tmp:
        for env_id, b in budgets(quick).items():
            results = interleave(rounds, {
                "plain": lambda r: plain_run(env_id, b["steps"], b["ppo"], r),
                "fa": lambda r: fa_run(env_id, b["steps"], b["ppo"], b["eval_points"], r, Path(tmp)),
                "plain_default": lambda r: plain_run(env_id, b["steps"], b["ppo"], r, job_optimizer=False),
            }, label=env_id)
            plain, fa, stock = results["plain"], results["fa"], results["plain_default"]
            same = [same_weights(PLAIN_MODELS[r], FA_MODELS[r]) for r in range(rounds)]
            PLAIN_MODELS.clear(), FA_MODELS.clear()
            ratios_train = [f["train_steps_per_s"] / p["steps_per_s"] for p, f in zip(plain, fa)]
            ratios_total = [f["steps_per_s"] / p["steps_per_s"] for p, f in zip(plain, fa)]
            ratios_cpu = [f["train_steps_per_cpu_s"] / p["steps_per_cpu_s"] for p, f in zip(plain, fa)]
            ratios_stock = [f["train_steps_per_s"] / p["steps_per_s"] for p, f in zip(stock, fa)]
            ratios_stock_cpu = [f["train_steps_per_cpu_s"] / p["steps_per_cpu_s"] for p, f in zip(stock, fa)]
            fa_summary = {k: median([x[k] for x in fa]) for k in (
                "steps_per_s", "train_steps_per_s", "steps_per_cpu_s", "train_steps_per_cpu_s", "wall_s", "eval_s", "evals",
                "checkpoint_s", "heartbeat_s", "heartbeats", "setup_s", "plan_s")}
            paper_budget = preset_for(env_id)["timesteps"]
            per_eval = median([x["eval_s"] / x["evals"] for x in fa])
            paper_train_s = paper_budget / fa_summary["train_steps_per_s"]
            summary = {
                "steps": b["steps"],
                "ppo_overrides": b["ppo"],
                "eval_points": b["eval_points"],
                "optimizer_kwargs": job_optimizer_kwargs(env_id),
                "plain": {k: median([x[k] for x in plain]) for k in ("steps_per_s", "steps_per_cpu_s", "wall_s", "learn_s")},
                "plain_default": {k: median([x[k] for x in stock]) for k in ("steps_per_s", "steps_per_cpu_s", "wall_s")},
                "fa": fa_summary,
                "rounds_plain_steps_per_s": [round(x["steps_per_s"], 1) for x in plain],
                "rounds_fa_train_steps_per_s": [round(x["train_steps_per_s"], 1) for x in fa],
                "rounds_fa_total_steps_per_s": [round(x["steps_per_s"], 1) for x in fa],
                "ratio_train": median(ratios_train),
                "ratio_total": median(ratios_total),
                "ratio_train_cpu": median(ratios_cpu),
                "ratio_vs_default": median(ratios_stock),
                "ratio_vs_default_cpu": median(ratios_stock_cpu),
                "rounds_ratio_train": [round(x, 3) for x in ratios_train],
                "same_trajectory": same,
                "seconds_per_eval": per_eval,
                "paper_budget": paper_budget,
                "paper_eval_share": 10 * per_eval / (paper_train_s + 10 * per_eval),
                "load_1m": [x["load_1m"] for x in plain + fa + stock],
                "raw": results,
            }
            out["envs"][env_id] = summary
            log(f"{env_id}: fa training {summary['ratio_train']:.3f}x plain, fa total {summary['ratio_total']:.3f}x, "
                f"same trajectory {same}")
    return out


def markdown(result: dict[str, Any]) -> str:
    lines = [
        "| env | steps per run | plain SB3 steps/s | fa training steps/s (excl. eval) | **fa / plain** | fa / plain by CPU time "
        "| fa total steps/s (incl. evals) | fa total / plain | rounds: fa / plain | same learning trajectory |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---|---|",
    ]
    for env_id, s in result["envs"].items():
        same = "yes (identical final weights)" if all(s["same_trajectory"]) else (
            "no" if not any(s["same_trajectory"]) else f"{sum(s['same_trajectory'])} of {len(s['same_trajectory'])} rounds")
        lines.append(
            f"| {env_id} | {s['steps']:,} | {s['plain']['steps_per_s']:,.0f} | {s['fa']['train_steps_per_s']:,.0f} | "
            f"**{s['ratio_train']:.3f}x** | {s['ratio_train_cpu']:.3f}x | {s['fa']['steps_per_s']:,.0f} | {s['ratio_total']:.3f}x | "
            f"{spread(s['rounds_ratio_train'], '{:.3f}')} | {same} |"
        )
    lines += ["", "Against a stock SB3 script (SB3's default Adam instead of the job's optimizer settings, "
              "in the same rounds):", "",
              "| env | stock SB3 steps/s | fa training steps/s | fa / stock SB3 | by CPU time |", "|---|---:|---:|---:|---:|"]
    for env_id, s in result["envs"].items():
        lines.append(f"| {env_id} | {s['plain_default']['steps_per_s']:,.0f} | {s['fa']['train_steps_per_s']:,.0f} | "
                     f"{s['ratio_vs_default']:.3f}x | {s['ratio_vs_default_cpu']:.3f}x |")
    lines += ["", "Where an fa job's time goes (medians over the rounds, seconds per run):", "",
              "| env | fa wall | evals (count) | checkpoint: pack + record_progress | heartbeats (count) | env + model set-up "
              "| plain wall | plain learn() | evals' share at the paper budget |",
              "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for env_id, s in result["envs"].items():
        f, p = s["fa"], s["plain"]
        lines.append(
            f"| {env_id} | {f['wall_s']:.1f} | {f['eval_s']:.1f} ({f['evals']:.0f}) | {f['checkpoint_s']:.2f} | "
            f"{f['heartbeat_s']:.3f} ({f['heartbeats']:.0f}) | {f['setup_s']:.2f} | {p['wall_s']:.1f} | {p['learn_s']:.1f} | "
            f"{s['paper_eval_share'] * 100:.2f}% |"
        )
    first = next(iter(result["envs"].values()))
    lines += ["", f"\"plain\" gets the job's exact configuration, the optimizer included: fa's `policy_for` gives Adam "
              f"`{first['optimizer_kwargs']}` (torch's fused Adam), so the plain script passes the same `optimizer_kwargs`, "
              "and seeds its envs as the job does; then the only difference is fa itself. The evals' share at the paper "
              "budget is 10 evals at the measured seconds per eval over the paper's budget at the measured training "
              "steps/s (an early policy's LunarLander episodes are short, so for LunarLander it is a lower bound)."]
    return "\n".join(lines)


if __name__ == "__main__":
    common.main_for(run, markdown)
