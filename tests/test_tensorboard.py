"""`fa tensorboard` on real tiny runs (a killed, resumed and rewound one included), read back
with TensorBoard's own reader."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import select, update
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.plugins.hparams import plugin_data_pb2

from fa_cli.db.engine import open_store
from fa_cli.db.models import Checkpoint, Metric

from conftest import FA, REPO, job_row, run_fa, wait_for, write_spec

pytestmark = pytest.mark.slow  # fa work and the exporter following it

FAST_LEASE = ["--lease-seconds", "3", "--heartbeat-seconds", "0.5"]
LUNAR = "LunarLanderContinuous-v3"


# --- helpers -----------------------------------------------------------------------------


def plan(tmp_path: Path, db: str, *, eval_points: int = 2, seeds: str = "[0]", **spec) -> None:
    path = write_spec(tmp_path / "spec.toml", **spec)
    text = path.read_text().replace("eval_points = 2", f"eval_points = {eval_points}").replace("seeds = [0]", f"seeds = {seeds}")
    path.write_text(text)
    result = run_fa("plan", str(path), "--db", db)
    assert result.returncode == 0, result.stderr






def start_worker(db: str, *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [*FA, "work", "--db", db, "--workers", "1", *FAST_LEASE, *extra],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
    )


def kill_worker(worker: subprocess.Popen[str]) -> None:
    os.killpg(worker.pid, signal.SIGKILL)
    worker.wait()
    time.sleep(3.5)  # the dead worker's lease expires


def expected_points(db: str, job_id: int) -> dict[str, list[tuple[int, float]]]:
    """What the event files must hold, straight from the job's metrics rows: tag -> [(step, value)]."""
    with open_store(db, create=False).read() as conn:
        rows = conn.execute(select(Metric.kind, Metric.timestep, Metric.value, Metric.data)
                            .where(Metric.job_id == job_id)).all()
    points: dict[str, dict[int, float]] = defaultdict(dict)
    episodes: dict[int, list[tuple[float, int]]] = defaultdict(list)
    for kind, step, value, data in rows:
        if kind == "eval":
            points["eval/mean_return"][step] = value
            points["eval/min_return"][step] = min(data["returns"])
            points["eval/max_return"][step] = max(data["returns"])
            points["eval/mean_length"][step] = float(np.mean(data["lengths"]))
            for key, v in data["behaviour"].items():
                points[f"behaviour/{key}"][step] = v
            attention = data.get("attention", {})
            for key, v in attention.items():
                if key in ("tokens", "matrix") or v is None:
                    continue
                if key.endswith("_by_head"):
                    for head, h in enumerate(v):
                        points[f"attention/{key[:-len('_by_head')]}_head{head}"][step] = h
                else:
                    points[f"attention/{key}"][step] = v
        elif kind == "episodes":
            for t, r, n in zip(data["t"], data["r"], data["l"]):
                episodes[t].append((r, n))
        elif kind == "ppo":
            for key, column in data["keys"].items():
                for t, v in zip(data["t"], column):
                    if v is not None:
                        points[key][t] = v
    for t, eps in episodes.items():
        points["episode/return"][t] = float(np.mean([r for r, _ in eps]))
        points["episode/length"][t] = float(np.mean([n for _, n in eps]))
    return {tag: sorted(by_step.items()) for tag, by_step in points.items()}


def read_run(folder: Path) -> EventAccumulator:
    # No purging: a step going backwards must show up as such, not be tidied away by the reader.
    accumulator = EventAccumulator(str(folder), size_guidance={"scalars": 0, "tensors": 0}, purge_orphaned_data=False)
    accumulator.Reload()
    return accumulator


def assert_run_matches_database(out: Path, db: str, job_id: int) -> EventAccumulator:
    runs = [p for p in out.rglob(f"*_job{job_id}") if p.is_dir()]
    assert len(runs) == 1, runs
    accumulator = read_run(runs[0])
    expected = expected_points(db, job_id)
    assert set(accumulator.Tags()["scalars"]) == set(expected)
    for tag, points in expected.items():
        events = accumulator.Scalars(tag)
        steps = [e.step for e in events]
        assert steps == sorted(set(steps)), f"{tag}: duplicate or out-of-order steps {steps}"
        # TensorBoard keeps scalars as float32: the database's value, rounded to float32.
        assert [(e.step, e.value) for e in events] == [(s, float(np.float32(v))) for s, v in points], tag
    return accumulator


def hparams(accumulator: EventAccumulator) -> dict:
    content = accumulator.SummaryMetadata("_hparams_/session_start_info").plugin_data.content
    start = plugin_data_pb2.HParamsPluginData.FromString(content).session_start_info
    return {k: v.WhichOneof("kind") and getattr(v, v.WhichOneof("kind")) for k, v in start.hparams.items()}


# --- fa tensorboard -------------------------------------------------------------------------


def test_event_files_hold_the_database_values_hparams_and_filters(tmp_path: Path, db_url: str) -> None:
    db = db_url
    plan(tmp_path, db, arch='["mlp", "frame_attention"]', stack=2, noise='{ type = "uniform", dims = [4] }')
    result = run_fa("work", "--db", db, "--workers", "2", "--exit-when-empty")
    assert result.returncode == 0, result.stdout + result.stderr
    out = tmp_path / "tb"
    exported = run_fa("tensorboard", "--db", db, "--out", str(out))
    assert exported.returncode == 0, exported.stdout + exported.stderr
    assert "in 2 of 2 job run(s)" in exported.stdout
    names = sorted(str(p.relative_to(out)) for p in out.glob("*/*") if p.is_dir())
    assert names == ["tiny/LunarLander_frame_attention_F2_uniform-4_s0_job2", "tiny/LunarLander_mlp_F2_uniform-4_s0_job1"]
    for job_id, arch in ((1, "mlp"), (2, "frame_attention")):
        accumulator = assert_run_matches_database(out, db, job_id)
        tags = accumulator.Tags()["scalars"]
        assert {"eval/mean_return", "episode/return", "train/approx_kl", "train/clip_fraction", "train/entropy_loss",
                "train/explained_variance", "rollout/ep_rew_mean", "time/fps", "behaviour/at_rest_in_pad", "behaviour/fuel"} <= set(tags)
        assert [e.step for e in accumulator.Scalars("eval/mean_return")] == [256, 512]
        assert [e.step for e in accumulator.Scalars("train/approx_kl")] == [256, 512]  # one per update
        attention = {t for t in tags if t.startswith("attention/")}
        if arch == "mlp":
            assert not attention
        else:
            assert {"attention/real_to_noisy", "attention/noisy_to_noisy", "attention/uniform_share",
                    "attention/entropy", "attention/entropy_head0", "attention/noisy_to_noisy_head3"} <= attention
        settings = hparams(accumulator)
        assert settings["arch"] == arch and settings["env"] == LUNAR and settings["seed"] == 0
        assert settings["frame_stack"] == 2 and settings["noise"] == "uniform-4" and settings["ppo.n_steps"] == 128
        assert settings["job"] == job_id

    # Nothing new: a second export writes nothing and the runs read the same.
    again = run_fa("tensorboard", "--db", db, "--out", str(out))
    assert again.returncode == 0 and again.stdout.startswith("0 new point(s) in 0 of 2"), again.stdout
    for job_id in (1, 2):
        assert_run_matches_database(out, db, job_id)

    only = tmp_path / "only"
    filtered = run_fa("tensorboard", "--db", db, "--out", str(only), "--only", "arch=frame_attention")
    assert filtered.returncode == 0, filtered.stderr
    assert [p.name for p in only.glob("*/*")] == ["LunarLander_frame_attention_F2_uniform-4_s0_job2"]
    bad = run_fa("tensorboard", "--db", db, "--out", str(only), "--only", "colour=red")
    assert bad.returncode == 2 and "unknown key 'colour'" in bad.stderr


def test_killed_resumed_and_rewound_job_never_gets_duplicate_or_backward_steps(tmp_path: Path, sqlite_url: str) -> None:
    db = sqlite_url
    plan(tmp_path, db, eval_points=4, timesteps=8192)  # rollouts of 256 steps; evals at 2048, 4096, 6144, 8192
    out = tmp_path / "tb"

    def export() -> str:
        result = run_fa("tensorboard", "--db", db, "--out", str(out))
        assert result.returncode == 0, result.stdout + result.stderr
        assert_run_matches_database(out, db, 1)
        return result.stdout

    # Killed after its first checkpoint; exported while it lies dead.
    worker = start_worker(db)
    wait_for(lambda: (job_row(db).checkpoint_step or 0) >= 2048, what="the first checkpoint")
    kill_worker(worker)
    first = job_row(db).checkpoint_step
    export()
    # Resumed, killed again one checkpoint later: the export appends after what it wrote.
    worker = start_worker(db)
    wait_for(lambda: (job_row(db).checkpoint_step or 0) > first, what="a checkpoint after the resume")
    kill_worker(worker)
    assert job_row(db).status == "running" and job_row(db).steps_done < 8192
    assert "written again" not in export()
    # The newest checkpoint is unreadable: the resume falls back to the one before and deletes
    # (then writes anew) the rows past it, on SQLite reusing their ids.
    with open_store(db).write() as conn:
        newest = conn.execute(select(Checkpoint.id, Checkpoint.blob).order_by(Checkpoint.timestep.desc())).first()
        conn.execute(update(Checkpoint).where(Checkpoint.id == newest.id).values(blob=newest.blob[:100]))
    finished = run_fa("work", "--db", db, "--workers", "1", "--exit-when-empty", *FAST_LEASE)
    assert finished.returncode == 0, finished.stdout + finished.stderr
    assert "is corrupt" in finished.stdout
    done = job_row(db)
    assert done.status == "done" and done.attempts == 3
    assert "1 written again after a resume rewrote their rows" in " ".join(export().split())
    accumulator = read_run(next(out.glob("*/*_job1")))
    assert [e.step for e in accumulator.Scalars("eval/mean_return")] == [2048, 4096, 6144, 8192]
    assert [e.step for e in accumulator.Scalars("train/approx_kl")] == list(range(256, 8192 + 1, 256))


def test_follow_appends_eval_points_written_after_it_started(tmp_path: Path, sqlite_url: str) -> None:
    db = sqlite_url
    plan(tmp_path, db, eval_points=4, timesteps=4096)
    out = tmp_path / "tb"
    follower = subprocess.Popen(
        [*FA, "tensorboard", "--db", db, "--out", str(out), "--follow", "--interval", "0.3"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    try:
        wait_for(lambda: (out / ".fa-tensorboard.json").exists(), timeout=120, what="the first pass")
        assert json.loads((out / ".fa-tensorboard.json").read_text())["jobs"] == {}  # nothing trained yet
        trained = run_fa("work", "--db", db, "--workers", "1", "--exit-when-empty")
        assert trained.returncode == 0, trained.stdout + trained.stderr

        def all_evals() -> bool:
            runs = list(out.glob("*/*_job1"))
            return bool(runs) and "eval/mean_return" in read_run(runs[0]).Tags()["scalars"] and \
                len(read_run(runs[0]).Scalars("eval/mean_return")) == 4

        wait_for(all_evals, timeout=60, what="the follower to write the four eval points")
        time.sleep(1.0)  # a pass or two more: nothing may be appended twice
        assert_run_matches_database(out, db, 1)
    finally:
        follower.send_signal(signal.SIGTERM)
        output, _ = follower.communicate(timeout=30)
    assert follower.returncode == 0, output
    passes = [line for line in output.splitlines() if "new point(s)" in line]
    assert len(passes) >= 2, output  # appended while the worker wrote, not once at the end
    assert "stopped" in output
    assert len(list(next(out.glob("*/*_job1")).glob("events.out.tfevents.*"))) == 1  # one writer for the whole follow
