"""render-policy on real trained jobs: videos that decode, side by side, headless, and clear errors.

The jobs are trained the real way, once for the module: a tiny spec, ``fa plan``
and ``fa work`` in subprocesses. Every render runs with no display (DISPLAY unset).
"""

from __future__ import annotations

import os
import subprocess
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import imageio.v2 as imageio
import imageio_ffmpeg
import pytest
import torch
from sqlalchemy import select, update

from conftest import run_fa
from fa_cli.errors import RenderError
from fa_cli.watch.render import RenderResult, render_policy
from fa_cli.db.engine import Store, open_store
from fa_cli.db.models import Checkpoint, Job

pytestmark = pytest.mark.slow  # trained jobs rendered to videos

torch.set_num_threads(1)

LUNAR = "LunarLanderContinuous-v3"
ANT = "AntBulletEnv-v0"

# Rollouts of 2 envs x 64 steps. LunarLander: noisy (3 appended Gaussian features),
# 2 stacked frames, two seeds, checkpoints at 256 and 512. Ant: VecNormalize (its
# preset), one checkpoint. One Frame Attention job (its policy class must load back).
# The last phase has the lowest priority and is never run (`fa work --max-jobs 4`),
# so it has no checkpoint.
SPEC = """
[defaults]
eval_episodes = 1
n_envs = 2
ppo = { n_steps = 64, batch_size = 64 }

[[phase]]
name = "lunar"
env = "LunarLanderContinuous-v3"
arch = "mlp"
frame_stack = 2
noise = { type = ["gaussian"], dims = [3], mode = "append" }
seeds = [0, 1]
timesteps = 512
eval_points = 2

[[phase]]
name = "lunar-attention"
env = "LunarLanderContinuous-v3"
arch = "frame_attention"
frame_stack = 2
noise = { type = ["ramp"], dims = [2], mode = "append" }
seeds = [0]
timesteps = 256
eval_points = 1

[[phase]]
name = "ant"
env = "AntBulletEnv-v0"
arch = "mlp"
seeds = [0]
timesteps = 256
eval_points = 1

[[phase]]
name = "partial"
env = "LunarLanderContinuous-v3"
arch = "mlp"
seeds = [6]
timesteps = 1024
eval_points = 4
priority = -1

[[phase]]
name = "never-run"
env = "LunarLanderContinuous-v3"
arch = "mlp"
seeds = [5]
timesteps = 256
eval_points = 1
priority = -2
"""


@dataclass
class Trained:
    url: str
    lunar: int  # seed 0
    lunar_other: int  # seed 1
    ant: int
    attention: int
    untrained: int


@pytest.fixture(scope="module", autouse=True)
def no_display() -> Iterator[None]:
    """Rendering must work on a headless machine: no X11 or Wayland display."""
    with pytest.MonkeyPatch.context() as patch:
        patch.delenv("DISPLAY", raising=False)
        patch.delenv("WAYLAND_DISPLAY", raising=False)
        yield


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Trained:
    root = tmp_path_factory.mktemp("render")
    spec = root / "spec.toml"
    spec.write_text(SPEC)
    url = f"sqlite:///{root / 'db.sqlite'}"
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    planned = run_fa("plan", str(spec), "--db", url, env=env)
    assert planned.returncode == 0, planned.stderr
    worked = run_fa("work", "--db", url, "--workers", "1", "--max-jobs", "4", "--exit-when-empty", env=env)
    assert worked.returncode == 0, worked.stdout + worked.stderr
    store = open_store(url)
    with store.read() as conn:
        rows = conn.execute(select(Job.id, Job.phase, Job.seed, Job.status)).all()
    store.dispose()
    ids = {(r.phase, r.seed): r for r in rows}
    done = [("lunar", 0), ("lunar", 1), ("lunar-attention", 0), ("ant", 0)]
    assert [ids[key].status for key in done] == ["done"] * 4
    assert ids[("never-run", 5)].status == "queued"
    return Trained(
        url,
        lunar=ids[("lunar", 0)].id,
        lunar_other=ids[("lunar", 1)].id,
        ant=ids[("ant", 0)].id,
        attention=ids[("lunar-attention", 0)].id,
        untrained=ids[("never-run", 5)].id,
    )


@pytest.fixture
def store(trained: Trained) -> Iterator[Store]:
    store = open_store(trained.url)
    yield store
    store.dispose()


def decode(path: Path) -> tuple[int, tuple[int, int], float]:
    """Decode every frame with ffmpeg: (frame count, (width, height), fps)."""
    reader = imageio.get_reader(path, format="FFMPEG")
    try:
        fps = float(reader.get_meta_data()["fps"])
        count, shape = 0, None
        for frame in reader:
            count += 1
            shape = frame.shape
    finally:
        reader.close()
    assert shape is not None
    return count, (shape[1], shape[0]), fps


def video_stream(path: Path) -> str:
    """ffmpeg's description of the file's video stream."""
    ffmpeg = imageio_ffmpeg.get_ffmpeg_exe()
    probe = subprocess.run([ffmpeg, "-hide_banner", "-i", str(path)], capture_output=True, text=True)
    return next(line for line in probe.stderr.splitlines() if "Video:" in line)


def assert_only(folder: Path, *names: str) -> None:
    """The folder holds exactly these files: no temporary or half-written video left behind."""
    assert sorted(p.name for p in folder.iterdir()) == sorted(names)


def test_lunar_video_with_noise_and_frame_stack(store: Store, trained: Trained, tmp_path: Path) -> None:
    out = tmp_path / "lunar.mp4"
    told: list[tuple[str, int | None, int | None]] = []
    result = render_policy(store, trained.lunar, out, episodes=2, progress=lambda *stage: told.append(stage))
    # The progress callback: loading, then each episode's frames counted up to all of them, then the MP4.
    names = list(dict.fromkeys(stage for stage, _, _ in told))
    assert names == ["loading the policy and its env stack", "episode 1/2", "episode 2/2", "finishing the MP4"]
    assert told[-1][1] == told[-1][2]  # counted up to the whole (an episode that ends early skips its share)

    assert isinstance(result, RenderResult) and result.path == out
    assert len(result.episode_returns) == len(result.episode_lengths) == 2
    assert result.frames == sum(result.episode_lengths)
    assert result.checkpoint_step == 512 and result.notices == []
    assert (result.fps, result.size) == (50.0, (600, 400))  # LunarLander's render_fps and viewport
    assert result.duration_s == pytest.approx(result.frames / 50)
    frames, size, fps = decode(out)
    assert (frames, size, fps) == (result.frames, (600, 400), 50.0)
    stream = video_stream(out)
    assert "h264" in stream and "yuv420p" in stream
    assert_only(tmp_path, "lunar.mp4")
    assert str(out) in result.summary() and f"{result.episode_returns[1]:.1f}" in result.summary()


def test_ant_video_cut_at_max_steps(store: Store, trained: Trained, tmp_path: Path) -> None:
    out = tmp_path / "ant.mp4"
    result = render_policy(store, trained.ant, out, episodes=2, max_steps=60, progress=False)

    assert all(1 <= n <= 60 for n in result.episode_lengths)
    assert result.frames == sum(result.episode_lengths)
    assert (result.fps, result.size) == (60.0, (320, 240))  # pybullet's render_fps and TinyRenderer size
    assert decode(out) == (result.frames, (320, 240), 60.0)
    cut = sum(n == 60 for n in result.episode_lengths)
    assert any("cut at max_steps=60" in n for n in result.notices) == (cut > 0)


def test_same_seed_same_episode(store: Store, trained: Trained, tmp_path: Path) -> None:
    """Episode k plays world seed + k, so a deterministic policy repeats itself exactly."""
    first = render_policy(store, trained.lunar, tmp_path / "a.mp4", episodes=2, seed=11, progress=False)
    again = render_policy(store, trained.lunar, tmp_path / "b.mp4", episodes=2, seed=11, progress=False)
    other = render_policy(store, trained.lunar, tmp_path / "c.mp4", episodes=1, seed=12, progress=False)
    assert first.episode_returns == again.episode_returns
    assert first.episode_lengths == again.episode_lengths
    assert other.episode_returns[0] != first.episode_returns[0]  # another terrain, another start


def test_side_by_side_is_twice_as_wide_and_padded(store: Store, trained: Trained, tmp_path: Path) -> None:
    out = tmp_path / "both.mp4"
    result = render_policy(
        store, trained.lunar, out, side_by_side=trained.lunar_other, episodes=2, seed=3, progress=False
    )

    assert result.size == (1200, 400)
    assert result.other_returns is not None and result.other_lengths is not None
    # The shorter episode holds its last frame until the longer one ends.
    assert result.frames == sum(max(a, b) for a, b in zip(result.episode_lengths, result.other_lengths))
    assert decode(out) == (result.frames, (1200, 400), 50.0)
    # Same worlds on both sides: each job alone with the same seed plays the same episodes.
    alone = render_policy(store, trained.lunar_other, tmp_path / "alone.mp4", episodes=2, seed=3, progress=False)
    assert alone.episode_returns == result.other_returns


def test_side_by_side_ant_with_itself(store: Store, trained: Trained, tmp_path: Path) -> None:
    out = tmp_path / "ants.mp4"
    result = render_policy(store, trained.ant, out, side_by_side=trained.ant, max_steps=30, progress=False)
    assert result.size == (640, 240)
    assert result.episode_returns == result.other_returns  # same policy, same world
    assert decode(out) == (result.frames, (640, 240), 60.0)


def test_frame_attention_policy(store: Store, trained: Trained, tmp_path: Path) -> None:
    out = tmp_path / "attention.mp4"
    result = render_policy(store, trained.attention, out, max_steps=20, progress=False)
    assert decode(out) == (result.frames, (600, 400), 50.0)


def test_chosen_checkpoint(store: Store, trained: Trained, tmp_path: Path) -> None:
    # A done job keeps only its final checkpoint; a job stopped part-way keeps its latest two.
    # Train the "partial" job in-process and stop it in its third rollout (after 512 steps).
    from fa_cli import queue
    from fa_cli.checkpoints import storage
    from fa_cli.training.run import run_job

    job = queue.claim(store, "test")
    assert job is not None and job.config.phase == "partial"
    calls = iter(range(10**6))
    assert run_job(store, job, should_stop=lambda: next(calls) >= 300) == "released"
    assert storage.checkpoint_steps(store, job.id) == [512, 256]
    result = render_policy(store, job.id, tmp_path / "early.mp4", checkpoint=256, max_steps=20, progress=False)
    assert result.checkpoint_step == 256
    assert storage.checkpoint_steps(store, trained.lunar) == [512]


def test_unfinished_job_renders_with_a_notice(store: Store, trained: Trained, tmp_path: Path) -> None:
    # Mark a trained job as still running (as if a worker were mid-way), then put it back.
    with store.write() as conn:
        conn.execute(update(Job).where(Job.id == trained.lunar_other).values(status="running"))
    try:
        told: list[str] = []
        result = render_policy(store, trained.lunar_other, tmp_path / "wip.mp4", max_steps=10,
                               progress=lambda stage, done, total: told.append(stage))
    finally:
        with store.write() as conn:
            conn.execute(update(Job).where(Job.id == trained.lunar_other).values(status="done"))
    assert "is running" in result.notices[0] and "step 512" in result.notices[0]
    assert told[0].startswith("notice: ") and "not a final policy" in told[0]


def test_errors_write_nothing(store: Store, trained: Trained, tmp_path: Path) -> None:
    out = tmp_path / "video.mp4"
    out.write_bytes(b"an older video")  # a failed render must leave it as it was

    cases = [
        (dict(job_id=999), "no job with id 999"),
        (dict(job_id=trained.untrained), f"job {trained.untrained} has no checkpoint yet: run fa work first"),
        (dict(job_id=trained.lunar, checkpoint=300), "no checkpoint at step 300; saved steps: 512$"),
        (dict(job_id=trained.lunar, side_by_side=trained.ant), "side by side needs two jobs of the same env"),
        (dict(job_id=trained.lunar, side_by_side=998), "no job with id 998"),
    ]
    for kwargs, message in cases:
        with pytest.raises(RenderError, match=message):
            render_policy(store, out=out, progress=False, **kwargs)
    assert out.read_bytes() == b"an older video"
    assert_only(tmp_path, "video.mp4")


def test_unreadable_checkpoint(store: Store, trained: Trained, tmp_path: Path) -> None:
    where = (Checkpoint.job_id == trained.lunar_other, Checkpoint.timestep == 512)
    with store.read() as conn:
        sha = conn.execute(select(Checkpoint.sha256).where(*where)).scalar_one()
    with store.write() as conn:
        conn.execute(update(Checkpoint).where(*where).values(sha256="0" * 64))
    try:
        with pytest.raises(RenderError, match="corrupt"):
            render_policy(store, trained.lunar_other, tmp_path / "x.mp4", progress=False)
    finally:
        with store.write() as conn:
            conn.execute(update(Checkpoint).where(*where).values(sha256=sha))
    assert_only(tmp_path)


def test_unwritable_outputs(store: Store, trained: Trained, tmp_path: Path) -> None:
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    cases = [
        (tmp_path / "missing" / "v.mp4", "folder .*missing does not exist"),
        (a_file / "v.mp4", "is not a folder"),
        (tmp_path, "it is a folder"),
        (tmp_path / "v.gif", "must end in .mp4"),
    ]
    if os.geteuid() == 0:  # root writes anywhere os.access can see; /proc refuses even root
        cases.append((Path("/proc/fa-render-test.mp4"), "cannot write /proc/fa-render-test.mp4"))
    else:
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        cases.append((locked / "v.mp4", "not writable"))
    for out, message in cases:
        with pytest.raises(RenderError, match=message):
            render_policy(store, trained.lunar, out, progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["a_file"] + (["locked"] if os.geteuid() else []))
    assert not Path("/proc/fa-render-test.mp4").exists()


def test_replaces_an_existing_video_atomically(store: Store, trained: Trained, tmp_path: Path) -> None:
    out = tmp_path / "v.mp4"
    out.write_bytes(b"old")
    result = render_policy(store, trained.lunar, out, max_steps=5, progress=False)
    assert decode(out)[0] == result.frames
    assert_only(tmp_path, "v.mp4")


def test_a_failure_mid_video_leaves_nothing(
    store: Store, trained: Trained, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An error (or Ctrl-C) after frames were encoded removes the temporary file; the old video stays."""
    import fa_cli.watch.scenes as scenes

    out = tmp_path / "v.mp4"
    out.write_bytes(b"old")
    draw = scenes._Captioner.draw
    calls = {"n": 0}

    def draw_then_fail(self: scenes._Captioner, frame, lines):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        if calls["n"] > 15:
            raise KeyboardInterrupt
        return draw(self, frame, lines)

    monkeypatch.setattr(scenes._Captioner, "draw", draw_then_fail)
    with pytest.raises(KeyboardInterrupt):
        render_policy(store, trained.lunar, out, progress=False)
    assert calls["n"] == 16
    assert out.read_bytes() == b"old"
    assert_only(tmp_path, "v.mp4")
