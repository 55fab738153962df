"""Checkpoint cost: time and size of one checkpoint, per env and arch, as a share of a run.

For each env (AntBulletEnv-v0, LunarLanderContinuous-v3) and arch
(``fa_cli.architectures.ARCHS``), the job is the preset with the paper's noise setting
(uniform noise on 20 appended features, frame stack 4), built as a worker
builds it (``build_vec_env`` + ``build_model``), with Adam's state allocated (as
after the first update, so the checkpoint holds the optimizer's moments). One
checkpoint is ``checkpoints.pack_checkpoint`` (weights and optimizer state as
tensors, VecNormalize statistics, RNG states) plus ``queue.record_progress`` (the blob,
an eval row with a d x d attention matrix for attention archs, and the training
episodes since the last checkpoint, in one transaction; older checkpoints
pruned), repeated at successive steps of one claimed job, on SQLite and on
PostgreSQL. Archs are interleaved in rounds.

The share is checkpoint time / time between checkpoints, where the time between
checkpoints is (the paper's budget / eval_points) / training steps/s. The
steps/s are those of ``mlp`` measured by bench_overhead.py when run_all passes
them (``--rates``), else the presets' estimates; attention archs train slower,
so for them the share shown is an upper bound.

    .venv/bin/python bench/bench_checkpoint.py [--quick] [--json out.json] [--rates rates.json]
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402
from common import interleave, log, median  # noqa: E402

EPISODES_PER_CHECKPOINT = {"AntBulletEnv-v0": 400, "LunarLanderContinuous-v3": 500}  # ~budget/10 / episode length


def job_config(env_id: str, arch: str) -> Any:
    from fa_cli.config import JobConfig, NoiseConfig
    from fa_cli.nets.registry import ARCH_DEFAULTS
    from fa_cli.presets import preset_for

    preset = preset_for(env_id)
    return JobConfig(env_id=env_id, arch=arch, frame_stack=4, noise=NoiseConfig("uniform", 20), seed=0,
                     timesteps=preset["timesteps"], n_envs=preset["n_envs"], normalize=preset["normalize"],
                     ppo=preset["ppo"], arch_kwargs=dict(ARCH_DEFAULTS[arch]), phase="bench")


class Subject:
    """One (env, arch): its model, env stack and a claimed job in each database."""

    def __init__(self, env_id: str, arch: str, urls: dict[str, str]):
        import numpy as np

        from fa_cli import queue
        from fa_cli.envs import build_vec_env
        from fa_cli.planning.spec import PlannedJob
        from fa_cli.db.engine import open_store
        from fa_cli.training.agent import build_model

        self.env_id, self.arch = env_id, arch
        config = job_config(env_id, arch)
        self.venv = build_vec_env(config, training=True)
        self.model = build_model(config, self.venv)
        for p in self.model.policy.parameters():  # allocate Adam's moments (a zero step leaves the weights alone)
            p.grad = p.detach().new_zeros(p.shape)
        self.model.policy.optimizer.step()
        self.model.policy.optimizer.zero_grad()
        d = self.venv.observation_space.shape[0] // config.frame_stack
        rng = np.random.default_rng(0)
        data: dict[str, Any] = {"returns": [1.0] * 5, "lengths": [1000] * 5, "behaviour": {"x": 1.0}}
        if arch != "mlp":
            data["attention"] = {"matrix": np.round(rng.dirichlet(np.ones(d), size=d), 5).tolist(), "noise_share": 0.1}
        self.eval_row = {"kind": "eval", "value": 1.0, "data": data}
        self.episodes = EPISODES_PER_CHECKPOINT[env_id]
        self.stores, self.jobs = {}, {}
        for name, url in urls.items():
            store = open_store(url)
            queue.add_jobs(store, [PlannedJob.of(config)])
            self.stores[name], self.jobs[name] = store, queue.claim(store, "bench")
        self.step = 0

    def checkpoint(self, db: str) -> dict[str, Any]:
        from fa_cli import queue
        from fa_cli.checkpoints.format import pack_checkpoint

        self.step += 100_000
        job = self.jobs[db]
        started = time.perf_counter()
        blob = pack_checkpoint(self.model, self.venv, step=self.step, job_id=job.id, attempt=job.attempt)
        packed = time.perf_counter()
        metrics = [{"kind": "train", "timestep": self.step - i, "value": 1.0, "data": {"length": 200}} for i in range(self.episodes)]
        lease = queue.record_progress(self.stores[db], job, step=self.step, metrics=[*metrics, {**self.eval_row, "timestep": self.step}],
                                      checkpoint=blob, last_eval_return=1.0)
        recorded = time.perf_counter()
        assert lease.held
        return {"bytes": len(blob), "pack_s": packed - started, "record_s": recorded - packed, "total_s": recorded - started}

    def close(self) -> None:
        self.venv.close()
        for store in self.stores.values():
            store.dispose()


def default_rates() -> dict[str, float]:
    from fa_cli.presets import TRAIN_STEPS_PER_SECOND

    return dict(TRAIN_STEPS_PER_SECOND)


def run(quick: bool, rates: dict[str, float] | None = None, rates_source: str | None = None) -> dict[str, Any]:
    import torch

    from fa_cli.config import ARCHS
    from fa_cli.presets import ANT, LUNAR, preset_for

    from bench_queue import PgDatabases

    torch.set_num_threads(1)
    rounds = 3 if quick else 5
    if rates is None:
        rates, rates_source = default_rates(), "the presets' estimates (fa_cli.presets.TRAIN_STEPS_PER_SECOND)"
    out: dict[str, Any] = {"rounds": rounds, "rates": rates, "rates_source": rates_source, "rows": []}
    pg = PgDatabases()
    try:
        with tempfile.TemporaryDirectory(prefix="fa-bench-ckpt-") as tmp:
            for env_id in (LUNAR, ANT):
                urls = {"sqlite": f"sqlite:///{Path(tmp) / f'{env_id}.sqlite'}"}
                if pg.available:
                    urls["postgresql"] = pg.fresh()
                subjects = {arch: Subject(env_id, arch, urls) for arch in ARCHS}
                contenders = {f"{arch}|{db}": (lambda r, s=subjects[arch], db=db: s.checkpoint(db))
                              for arch in ARCHS for db in urls}
                results = interleave(rounds, contenders, label=env_id)
                preset = preset_for(env_id)
                interval_steps = preset["timesteps"] / 10  # the paper's budget over eval_points (10)
                interval_s = interval_steps / rates[env_id]
                for arch in ARCHS:
                    row: dict[str, Any] = {"env": env_id, "arch": arch, "interval_s": interval_s}
                    for db in urls:
                        runs = results[f"{arch}|{db}"]
                        row[db] = {k: median([x[k] for x in runs]) for k in ("bytes", "pack_s", "record_s", "total_s")}
                        row[db]["share"] = row[db]["total_s"] / interval_s
                    out["rows"].append(row)
                    log(f"{env_id} {arch}: {row['sqlite']['bytes'] / 1e3:.0f} kB, {row['sqlite']['total_s'] * 1e3:.0f} ms")
                for s in subjects.values():
                    s.close()
    finally:
        pg.drop_all()
    return out


def markdown(r: dict[str, Any]) -> str:
    has_pg = any("postgresql" in row for row in r["rows"])
    head = "| env | arch | size | pack_checkpoint | record_progress (SQLite) | total (SQLite) | share of the time between checkpoints |"
    sep = "|---|---|---:|---:|---:|---:|---:|"
    if has_pg:
        head += " record_progress (PostgreSQL) | total (PostgreSQL) | share (PostgreSQL) |"
        sep += "---:|---:|---:|"
    lines = [head, sep]
    for row in r["rows"]:
        s = row["sqlite"]
        line = (f"| {row['env']} | {row['arch']} | {s['bytes'] / 1e3:,.0f} kB | {s['pack_s'] * 1e3:.0f} ms | {s['record_s'] * 1e3:.0f} ms | "
                f"{s['total_s'] * 1e3:.0f} ms | {s['share'] * 100:.3f}% |")
        if has_pg:
            p = row["postgresql"]
            line += f" {p['record_s'] * 1e3:.0f} ms | {p['total_s'] * 1e3:.0f} ms | {p['share'] * 100:.3f}% |"
        lines.append(line)
    envs = {row["env"]: row["interval_s"] for row in r["rows"]}
    rates = ", ".join(f"{env} {r['rates'][env]:,.0f} steps/s (a checkpoint every {envs[env]:,.0f} s)" for env in envs)
    lines += ["", f"Time between checkpoints: the paper's budget / 10 eval points at {rates}; training steps/s from "
              f"{r['rates_source']}. Medians over {r['rounds']} checkpoints per cell."]
    return "\n".join(lines)


if __name__ == "__main__":
    parser = common.bench_parser()
    parser.add_argument("--rates", type=Path, help="JSON {env_id: training steps/s, '_source': text}")
    args = parser.parse_args()
    rates, source = None, None
    if args.rates:
        loaded = json.loads(args.rates.read_text())
        source = loaded.pop("_source", str(args.rates))
        rates = {k: float(v) for k, v in loaded.items()}
    common.run_and_report(args, lambda: run(args.quick, rates, source), markdown)
