"""Checkpoints: an exact restore, nothing read that could run code, legacy conversion, fallback on bad blobs."""

from __future__ import annotations

import base64
import hashlib
import io
import json
import os
import pickle
import pickletools
import random
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from sqlalchemy import create_engine, select, text

from fa_cli import queue
from fa_cli.checkpoints import format as codec
from fa_cli.checkpoints import storage
from fa_cli.checkpoints.format import pack_checkpoint, unpack_checkpoint
from fa_cli.errors import CheckpointError, LegacyCheckpointError
from fa_cli.checkpoints.legacy import convert_legacy, convert_legacy_checkpoints
from fa_cli.training.agent import build_model, load_model, restore_rng
from fa_cli.config import JobConfig
from fa_cli.envs import build_vec_env, env_seed, find_vecnormalize
from fa_cli.planning.spec import PlannedJob
from fa_cli.db.engine import open_store
from fa_cli.db.models import Checkpoint, Job, Metric

from conftest import REPO

torch.set_num_threads(1)


def small(**overrides) -> JobConfig:
    """Rollouts of 2 envs x 64 steps; VecNormalize on, so its statistics are in the checkpoint."""
    fields = dict(env_id="LunarLanderContinuous-v3", n_envs=2, normalize=True, timesteps=512, eval_points=4,
                  eval_episodes=1, seed=3, ppo={"n_steps": 64, "batch_size": 64, "n_epochs": 2})
    return JobConfig(**{**fields, **overrides})


def trained(config: JobConfig, steps: int):
    venv = build_vec_env(config, training=True)
    model = build_model(config, venv)
    venv.seed(env_seed(config.seed, 0, "train"))
    model.learn(steps)
    return model, venv


def sha(blob: bytes) -> str:
    return hashlib.sha256(blob).hexdigest()


def pack_legacy(model, venv, *, step: int, job_id: int, attempt: int) -> bytes:
    """A checkpoint exactly as fa wrote them before format 2 (SB3's save plus two pickles)."""
    buffer, model_bytes = io.BytesIO(), io.BytesIO()
    saved_steps = model.num_timesteps
    model.num_timesteps = step
    try:
        model.save(model_bytes)
    finally:
        model.num_timesteps = saved_steps
    rng = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_STORED) as archive:
        archive.writestr("model.zip", model_bytes.getvalue())
        normalizer = find_vecnormalize(venv)
        if normalizer is not None:
            archive.writestr("vecnormalize.pkl", pickle.dumps(normalizer))
        archive.writestr("rng.pkl", pickle.dumps(rng))
        archive.writestr("state.json", json.dumps({"step": step, "job_id": job_id, "attempt": attempt}))
    return buffer.getvalue()


def replace_member(blob: bytes, name: str, data: bytes) -> bytes:
    out = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(blob)) as old, zipfile.ZipFile(out, "w") as new:
        for member in old.namelist():
            new.writestr(member, data if member == name else old.read(member))
    return out.getvalue()


class Payload:
    """What a hostile database would hold: unpickling it runs a shell command."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def assert_same_state(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        if isinstance(a[key], torch.Tensor):
            assert torch.equal(a[key], b[key]), key
        elif isinstance(a[key], dict):
            assert_same_state(a[key], b[key])
        else:
            assert a[key] == b[key], key


def assert_same_rng(a: dict, b: dict) -> None:
    assert a["python"] == b["python"]
    assert a["numpy"][0] == b["numpy"][0] and a["numpy"][2:] == b["numpy"][2:]
    np.testing.assert_array_equal(a["numpy"][1], b["numpy"][1])
    assert torch.equal(a["torch"], b["torch"])


def current_rng() -> dict:
    return {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}


# --- format 2: exact, and no pickle -------------------------------------------------------------


@pytest.mark.parametrize("arch, stack", [("mlp", 1), ("frame_attention", 2)])
def test_a_restored_model_trains_exactly_like_the_one_it_was_saved_from(arch: str, stack: int) -> None:
    config = small(arch=arch, frame_stack=stack)
    model, venv = trained(config, 128)
    model.ep_info_buffer.extend([{"r": -120.25, "l": 87, "t": 1.5}, {"r": 3.5, "l": 64, "t": 2.25}])
    saved_rng = current_rng()
    blob = pack_checkpoint(model, venv, step=128, job_id=7, attempt=2)

    loaded = unpack_checkpoint(blob, sha(blob), job_id=7, step=128)
    venv2 = build_vec_env(config, training=True)
    model2 = load_model(loaded, venv2, config)
    restore_rng(loaded)
    assert_same_rng(current_rng(), saved_rng)  # the resumed run's RNG state is the saved one
    # PPO's counters survive: steps, updates (n_epochs per rollout) and the rest of what SB3's load restores
    assert loaded.state["ppo"]["_n_updates"] == model._n_updates == 2
    for name in codec.PPO_COUNTERS:
        assert getattr(model2, name) == getattr(model, name), name
    assert loaded.state["step"] == 128 and loaded.state["job_id"] == 7 and loaded.state["attempt"] == 2
    assert list(model2.ep_info_buffer) == list(model.ep_info_buffer)  # SB3's rollout/ep_rew_mean window
    assert_same_state(model2.get_parameters(), model.get_parameters())  # weights and Adam's moments
    for stat in ("obs_rms", "ret_rms"):
        a, b = getattr(find_vecnormalize(venv2), stat), getattr(find_vecnormalize(venv), stat)
        np.testing.assert_array_equal(a.mean, b.mean) and np.testing.assert_array_equal(a.var, b.var)
        assert a.count == b.count

    # Both go on from the same env seeds and RNG states: the updates must agree bit for bit.
    venv2.seed(999)
    model2.learn(128, reset_num_timesteps=False)
    restore_rng(loaded)
    model._last_obs = None  # what a resume does: fresh episodes
    venv.seed(999)
    model.learn(128, reset_num_timesteps=False)
    assert model2.num_timesteps == model.num_timesteps == 256 and model2._n_updates == model._n_updates == 4
    assert_same_state(model2.get_parameters(), model.get_parameters())
    np.testing.assert_array_equal(find_vecnormalize(venv2).obs_rms.mean, find_vecnormalize(venv).obs_rms.mean)


def test_a_checkpoint_holds_tensors_and_json_only() -> None:
    model, venv = trained(small(), 128)
    blob = pack_checkpoint(model, venv, step=128, job_id=1, attempt=1)
    with zipfile.ZipFile(io.BytesIO(blob)) as archive:
        assert sorted(archive.namelist()) == ["policy.pt", "rng.pt", "state.json", "vecnormalize.pt"]
        state = json.loads(archive.read("state.json"))
        assert state["format"] == codec.FORMAT and state["ppo"]["num_timesteps"] == 128
        for name in ("policy.pt", "rng.pt", "vecnormalize.pt"):
            data = archive.read(name)
            torch.load(io.BytesIO(data), weights_only=True)
            with zipfile.ZipFile(io.BytesIO(data)) as tensors:  # torch's own format: the pickle names torch only
                (pkl,) = [n for n in tensors.namelist() if n.endswith("data.pkl")]
                opcodes = list(pickletools.genops(tensors.read(pkl)))
            assert not {op.name for op, _, _ in opcodes} & {"STACK_GLOBAL", "INST", "OBJ", "EXT1", "EXT2", "EXT4"}
            named = {arg.split()[0] for op, arg, _ in opcodes if op.name == "GLOBAL"}
            assert named <= {"torch._utils", "torch", "collections"}, (name, named)
    # Without VecNormalize there is no statistics file.
    model, venv = trained(small(normalize=False), 128)
    blob = pack_checkpoint(model, venv, step=128, job_id=1, attempt=1)
    loaded = unpack_checkpoint(blob, sha(blob), job_id=1, step=128)
    assert loaded.vecnormalize is None and "vecnormalize.pt" not in zipfile.ZipFile(io.BytesIO(blob)).namelist()


def test_unreadable_checkpoints_are_clear_errors() -> None:
    model, venv = trained(small(normalize=False), 128)
    blob = pack_checkpoint(model, venv, step=128, job_id=1, attempt=1)
    with pytest.raises(CheckpointError, match="at step 256 holds the state of step 128"):
        unpack_checkpoint(blob, sha(blob), job_id=1, step=256)
    truncated = replace_member(blob, "policy.pt", zipfile.ZipFile(io.BytesIO(blob)).read("policy.pt")[:5000])
    with pytest.raises(CheckpointError, match="unreadable"):
        unpack_checkpoint(truncated, sha(truncated), job_id=1, step=128)
    future = replace_member(blob, "state.json", json.dumps({"format": 99, "step": 128}).encode())
    with pytest.raises(CheckpointError, match="format 99; this fa reads format 2"):
        unpack_checkpoint(future, sha(future), job_id=1, step=128)


# --- format 1: converted without running code, refused when read ---------------------------------


def test_a_legacy_checkpoint_converts_to_what_format_2_would_have_saved() -> None:
    model, venv = trained(small(arch="frame_attention", frame_stack=2), 128)
    legacy = pack_legacy(model, venv, step=128, job_id=4, attempt=1)
    direct = pack_checkpoint(model, venv, step=128, job_id=4, attempt=1)
    converted = convert_legacy(legacy)
    assert len(converted) <= len(legacy)
    a = unpack_checkpoint(converted, sha(converted), job_id=4, step=128)
    b = unpack_checkpoint(direct, sha(direct), job_id=4, step=128)
    assert_same_state(a.parameters, b.parameters)
    assert_same_rng(a.rng, b.rng)
    for stat in ("obs_rms", "ret_rms"):
        x, y = getattr(a.vecnormalize, stat), getattr(b.vecnormalize, stat)
        np.testing.assert_array_equal(x.mean, y.mean) and np.testing.assert_array_equal(x.var, y.var)
        assert x.count == y.count
    assert a.state["ppo"] == b.state["ppo"] and a.state["attempt"] == 1 and a.state["converted_from"] == 1
    with pytest.raises(LegacyCheckpointError, match="old format that holds pickles.*fa upgrade"):
        unpack_checkpoint(legacy, sha(legacy), job_id=4, step=128)
    with pytest.raises(CheckpointError, match="not in the old format"):
        convert_legacy(direct)


@pytest.fixture(scope="module")
def legacy_blob() -> bytes:
    model, venv = trained(small(), 128)
    return pack_legacy(model, venv, step=128, job_id=1, attempt=1)


def hostile_variants(blob: bytes, marker: Path) -> dict[str, bytes]:
    payload = pickle.dumps(Payload(marker))
    rng = pickle.loads(zipfile.ZipFile(io.BytesIO(blob)).read("rng.pkl"))
    nested = pickle.dumps({**rng, "numpy": Payload(marker)})
    torch_payload = io.BytesIO()
    torch.save({"policy": Payload(marker)}, torch_payload)
    model_zip = zipfile.ZipFile(io.BytesIO(blob)).read("model.zip")
    return {
        "rng.pkl": replace_member(blob, "rng.pkl", payload),
        "vecnormalize.pkl": replace_member(blob, "vecnormalize.pkl", payload),
        "nested in rng.pkl": replace_member(blob, "rng.pkl", nested),
        "policy.pth": replace_member(blob, "model.zip", replace_member(model_zip, "policy.pth", torch_payload.getvalue())),
    }


def test_a_hostile_pickle_is_refused_by_convert_legacy_and_never_runs(legacy_blob: bytes, tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    for where, blob in hostile_variants(legacy_blob, marker).items():
        with pytest.raises(CheckpointError) as info:
            convert_legacy(blob)
        message = str(info.value)
        assert "\n" not in message and "job 1 at step 128" in message, where
        if where.endswith(".pkl"):
            assert "names posix.system" in message and "refused" in message, message
        assert not marker.exists(), where
    # SB3's data section carries cloudpickled entries: they are skipped, never decoded.
    model_zip = zipfile.ZipFile(io.BytesIO(legacy_blob)).read("model.zip")
    data = json.loads(zipfile.ZipFile(io.BytesIO(model_zip)).read("data"))
    data["policy_class"] = {":type:": "<class 'type'>", ":serialized:": base64.b64encode(pickle.dumps(Payload(marker))).decode()}
    hostile_data = replace_member(legacy_blob, "model.zip", replace_member(model_zip, "data", json.dumps(data).encode()))
    converted = convert_legacy(hostile_data)
    assert unpack_checkpoint(converted, sha(converted), job_id=1, step=128).step == 128
    assert not marker.exists()


def test_a_legacy_checkpoint_is_refused_at_resume_and_render(legacy_blob: bytes, tmp_path: Path, sqlite_url: str) -> None:
    from fa_cli.errors import RenderError
    from fa_cli.watch.render import render_policy

    marker = tmp_path / "pwned"
    store = open_store(sqlite_url)
    queue.add_jobs(store, [PlannedJob.of(small())])
    job = queue.claim(store, "test")
    hostile = hostile_variants(legacy_blob, marker)["rng.pkl"]
    assert queue.record_progress(store, job, step=128, metrics=[], checkpoint=hostile).held
    # A database at revision 0003 was upgraded already: the way out is a fresh start, not `fa upgrade`.
    with pytest.raises(LegacyCheckpointError, match="could not convert it: `fa retry 1 --from-scratch` trains job 1 "
                                                    "again from step 0") as info:
        storage.resume_point(store, job.id, 128)
    assert "\n" not in str(info.value)
    assert storage.checkpoint_steps(store, job.id) == [128]  # refused, not dropped: nothing is lost unasked
    with pytest.raises(RenderError, match="old format that holds pickles.*could not convert it; render another job"):
        render_policy(store, job.id, tmp_path / "v.mp4", progress=False)
    assert not marker.exists() and not (tmp_path / "v.mp4").exists()


def test_conversion_in_the_database_on_both_databases(legacy_blob: bytes, db_url: str) -> None:
    store = open_store(db_url)
    queue.add_jobs(store, [PlannedJob.of(small()), PlannedJob.of(small(seed=4))])
    first, second = queue.claim(store, "test"), queue.claim(store, "test")
    model, venv = trained(small(normalize=False), 128)
    fresh = pack_checkpoint(model, venv, step=128, job_id=second.id, attempt=1)
    queue.record_progress(store, first, step=128, metrics=[], checkpoint=legacy_blob)
    queue.record_progress(store, second, step=128, metrics=[], checkpoint=fresh)
    with store.write() as conn:
        result = convert_legacy_checkpoints(conn, batch=1)
    assert result.converted == 1 and not result.failed and result.bytes_after <= result.bytes_before
    with store.read() as conn:
        rows = {r.job_id: r for r in conn.execute(select(Checkpoint.job_id, Checkpoint.size, Checkpoint.sha256))}
    blob, digest = storage.load_checkpoint(store, first.id, 128)
    assert rows[first.id].size == len(blob) and digest == sha(blob)
    assert unpack_checkpoint(blob, digest, job_id=first.id, step=128).step == 128
    assert storage.load_checkpoint(store, second.id, 128)[0] == fresh  # format 2 is left alone
    store.dispose()


def legacy_database(tmp_path: Path, blobs: dict[int, bytes]) -> Path:
    """The shipped example as it was at revision 0002, its checkpoints of ``blobs``' jobs in the old format."""
    copy = tmp_path / "old.sqlite"
    shutil.copy(REPO / "runs.sqlite.example", copy)
    engine = create_engine(f"sqlite:///{copy}")
    with engine.begin() as conn:
        conn.execute(text("UPDATE alembic_version SET version_num = '0002'"))
        for job_id, blob in blobs.items():
            conn.execute(text("UPDATE checkpoints SET blob = :b, sha256 = :s, size = :n WHERE job_id = :j"),
                         {"b": blob, "s": sha(blob), "n": len(blob), "j": job_id})
    engine.dispose()
    return copy


def legacy_checkpoint_of(job_id: int) -> bytes:
    """An old-format checkpoint of an example job, as fa wrote them at its final step."""
    with open_store(str(REPO / "runs.sqlite.example"), create=False, upgrade=False).read() as conn:
        config, step = conn.execute(select(Job.config, Job.timesteps).where(Job.id == job_id)).one()
    config = JobConfig.from_dict(config)
    venv = build_vec_env(config, training=True)
    try:
        return pack_legacy(build_model(config, venv), venv, step=step, job_id=job_id, attempt=1)
    finally:
        venv.close()


def test_the_shipped_example_holds_checkpoints_without_pickle() -> None:
    store = open_store(str(REPO / "runs.sqlite.example"), create=False, upgrade=False)
    with store.read() as conn:
        rows = conn.execute(select(Checkpoint.job_id, Checkpoint.timestep, Checkpoint.size)).all()
    assert len(rows) == 12
    for job_id, step, size in rows:
        blob, digest = storage.load_checkpoint(store, job_id, step)
        assert size == len(blob) and unpack_checkpoint(blob, digest, job_id=job_id, step=step).step == step
    store.dispose()


def test_fa_upgrade_converts_old_checkpoints_and_render_policy_works(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from fa_cli.cli import app

    legacy = {job_id: legacy_checkpoint_of(job_id) for job_id in (1, 10)}  # an mlp job and a Frame Attention one
    old = legacy_database(tmp_path, legacy)
    runner = CliRunner()
    refused = runner.invoke(app, ["render-policy", "1", "--db", str(old), "--out", str(tmp_path / "x.mp4")])
    assert refused.exit_code == 2 and "fa upgrade" in refused.output  # a reading command changes nothing
    upgraded = runner.invoke(app, ["upgrade", "--db", str(old)])
    assert upgraded.exit_code == 0, upgraded.output
    assert "converted 2 checkpoint(s) to the format without pickle" in upgraded.output
    store = open_store(str(old), create=False, upgrade=False)
    for job_id, blob in legacy.items():
        new, digest = storage.load_checkpoint(store, job_id, 262144)
        assert not codec.is_legacy(new) and len(new) <= len(blob)
        with store.read() as conn:
            assert conn.execute(select(Checkpoint.size).where(Checkpoint.job_id == job_id)).scalar_one() == len(new)
        unpack_checkpoint(new, digest, job_id=job_id, step=262144)
    store.dispose()
    for job_id in legacy:
        out = tmp_path / f"job{job_id}.mp4"
        rendered = runner.invoke(app, ["render-policy", str(job_id), "--db", str(old), "--out", str(out), "--max-steps", "10"])
        assert rendered.exit_code == 0, rendered.output
        assert out.stat().st_size > 0


def test_fa_upgrade_leaves_a_hostile_checkpoint_unconverted_and_never_runs_it(legacy_blob: bytes, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from fa_cli.cli import app

    marker = tmp_path / "pwned"
    hostile = replace_member(
        hostile_variants(legacy_blob, marker)["vecnormalize.pkl"], "state.json",
        json.dumps({"step": 262144, "job_id": 2, "attempt": 1}).encode(),
    )
    old = legacy_database(tmp_path, {2: hostile})
    runner = CliRunner()
    upgraded = runner.invoke(app, ["upgrade", "--db", str(old)])
    assert upgraded.exit_code == 0, upgraded.output
    assert ("left unconverted, and refused when read: checkpoint of job 2 at step 262144: vecnormalize.pkl names "
            "posix.system") in " ".join(upgraded.output.split())
    rendered = runner.invoke(app, ["render-policy", "2", "--db", str(old), "--out", str(tmp_path / "v.mp4")])
    assert rendered.exit_code == 2 and "old format that holds pickles" in rendered.output
    assert "Traceback" not in rendered.output and len(rendered.output.strip().splitlines()) == 1
    assert not marker.exists() and not (tmp_path / "v.mp4").exists()


@pytest.mark.slow  # real fa work processes
def test_an_unconvertible_checkpoint_fails_its_job_once_and_retry_from_scratch_trains_it(
        legacy_blob: bytes, tmp_path: Path, db_url: str) -> None:
    """A job whose checkpoint is an old one `fa upgrade` could not convert: the first fa work fails
    it for good in one line (not queued again to spend an attempt on every run), naming the
    checkpoint and `fa retry --from-scratch`, which drops its checkpoints and metrics; then it
    trains from step 0 to exactly its budget."""
    from conftest import job_row, run_fa, write_spec

    marker = tmp_path / "pwned"
    assert run_fa("plan", str(write_spec(tmp_path / "spec.toml", timesteps=512)), "--db", db_url).returncode == 0
    store = open_store(db_url)
    try:
        job = queue.claim(store, "test")
        queue.record_progress(store, job, step=256, metrics=[{"kind": "eval", "timestep": 256, "value": 1.0}],
                              checkpoint=hostile_variants(legacy_blob, marker)["rng.pkl"])
        queue.release(store, job)
    finally:
        store.dispose()
    for _ in range(2):  # the second fa work finds nothing to claim: no attempt is spent again
        work = run_fa("work", "--workers", "1", "--exit-when-empty", "--db", db_url)
        assert work.returncode == 0 and "Traceback" not in work.stdout + work.stderr, work.stdout + work.stderr
    row = job_row(db_url)
    assert (row.status, row.attempts, row.checkpoint_step) == ("failed", 1, 256)
    assert row.error == ("checkpoint of job 1 at step 256 is in the old format that holds pickles, which fa no longer "
                         "reads (a pickle can run code), and `fa upgrade` could not convert it: `fa retry 1 "
                         "--from-scratch` trains job 1 again from step 0 (its checkpoints and metrics dropped)")
    again = run_fa("retry", "1", "--from-scratch", "--db", db_url)
    assert again.returncode == 0 and "queued 1 job(s) again, from step 0" in again.stdout, again.stdout + again.stderr
    row = job_row(db_url)
    assert (row.status, row.attempts, row.steps_done, row.checkpoint_step) == ("queued", 0, 0, None)
    store = open_store(db_url, create=False)
    try:
        assert storage.checkpoint_steps(store, 1) == []
    finally:
        store.dispose()
    done = run_fa("work", "--workers", "1", "--exit-when-empty", "--db", db_url)
    assert done.returncode == 0, done.stdout + done.stderr
    row = job_row(db_url)
    assert (row.status, row.attempts, row.steps_done) == ("done", 1, 512)
    store = open_store(db_url, create=False)
    try:
        with store.read() as conn:
            evals = conn.execute(select(Metric.timestep, Metric.value).where(Metric.kind == "eval")
                                 .order_by(Metric.timestep)).all()
    finally:
        store.dispose()
    assert [e.timestep for e in evals] == [256, 512] and evals[0].value != 1.0  # the old eval row went with it
    assert not marker.exists()


# --- a bad blob is corrupt: the resume falls back and says which checkpoint it used --------------


def test_a_blob_stored_as_text_is_corrupt_and_the_resume_falls_back(sqlite_url: str) -> None:
    from fa_cli.training.run import run_job

    config = small(normalize=False)  # evals and checkpoints at 128, 256, 384, 512
    store = open_store(sqlite_url)
    queue.add_jobs(store, [PlannedJob.of(config)])
    job = queue.claim(store, "test")
    model, venv = trained(config, 128)
    queue.record_progress(store, job, step=128, metrics=[], checkpoint=pack_checkpoint(model, venv, step=128, job_id=job.id, attempt=1))
    model.learn(128, reset_num_timesteps=False)
    queue.record_progress(store, job, step=256, metrics=[], checkpoint=pack_checkpoint(model, venv, step=256, job_id=job.id, attempt=1))
    queue.release(store, job)
    with store.write() as conn:  # a manual update turned the newest blob into TEXT
        conn.execute(text("UPDATE checkpoints SET blob = CAST(blob AS TEXT) WHERE timestep = 256"))
    with pytest.raises(CheckpointError, match="at step 256 is corrupt \\(stored as text, not as a blob\\)"):
        storage.load_checkpoint(store, job.id, 256)

    again = queue.claim(store, "test")
    assert again.checkpoint_step == 256
    notices: list[str] = []
    assert run_job(store, again, on_notice=notices.append) == "done"
    assert len(notices) == 1 and "step 256 is corrupt (stored as text" in notices[0]
    assert notices[0].endswith("resuming from the checkpoint at step 128")
    with store.read() as conn:
        done = conn.execute(select(Job.status, Job.steps_done)).one()
        evals = list(conn.execute(select(Metric.timestep).where(Metric.kind == "eval").order_by(Metric.timestep)).scalars())
    assert tuple(done) == ("done", 512) and evals == [256, 384, 512]
    store.dispose()


def test_a_resume_with_every_checkpoint_unreadable_starts_over(sqlite_url: str) -> None:
    store = open_store(sqlite_url)
    queue.add_jobs(store, [PlannedJob.of(small())])
    job = queue.claim(store, "test")
    queue.record_progress(store, job, step=128, metrics=[], checkpoint=b"not a zip")
    point = storage.resume_point(store, job.id, 128)
    assert point.checkpoint is None and point.step == 0
    notice = point.notice()
    assert notice.startswith(f"checkpoint of job {job.id} at step 128 is unreadable: BadZipFile")
    assert notice.endswith("(dropped); no readable checkpoint left: starting from scratch") and "\n" not in notice
    assert storage.checkpoint_steps(store, job.id) == []
    store.dispose()
