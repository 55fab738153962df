"""Watch what a policy does: a job's checkpoint, the job's own env stack, an MP4.

``fa render-policy JOB`` loads the job's newest checkpoint (or the one at a
chosen step) with its normalization statistics, builds the same env stack the
job trained and evaluated on (noise, frame stacking, frozen VecNormalize; see
:func:`fa_cli.envs.build_vec_env`), runs deterministic episodes and writes an
H.264 MP4 with a caption on every frame: job, env, arch, noise, episode, step,
return so far and, for pybullet walkers such as AntBulletEnv-v0, the torso's
forward distance so far.

Frames are taken by a thin gym wrapper (:class:`_Camera`) put around the one env
of the stack's DummyVecEnv. It renders right after each ``step``, before
DummyVecEnv's automatic reset, so the last frame of an episode shows how it
ended (a crash, a landing), and it chooses each episode's world seed. One step
is one frame, so the video plays at the env's own ``render_fps`` in real time.

Everything runs headless on CPUs: LunarLander draws with pygame on an offscreen
surface (SDL's ``dummy`` video driver, so no display is needed), and pybullet,
connected in DIRECT mode, renders AntBulletEnv-v0's ``rgb_array`` frames with its
CPU TinyRenderer at the env's native 320 x 240 (about 20 ms a frame on one core).

The video is encoded while frames are produced (a 1000-step LunarLander episode
would be 720 MB of raw frames) into a hidden temporary file beside the output,
which is renamed onto it only when complete: an error or a Ctrl-C leaves no
half-written video."""

from __future__ import annotations

import os
import secrets
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from fa_cli.config import JobConfig
from fa_cli.db.engine import Store
from fa_cli.envs import env_seed
from fa_cli.errors import (
    RenderError,
)
from fa_cli.stages import ProgressCallback, tell
from fa_cli.watch.render_checks import JobInfo, check_render
from fa_cli.watch.scenes import FrameCount, Rollout, Side, load_side

# imageio-ffmpeg's 0-10 scale; 6 is libx264 CRF 20: crisp edges on flat-colour scenes.
VIDEO_QUALITY = 6


@dataclass
class RenderResult:
    """What :func:`render_policy` wrote.

    :param path: the MP4
    :param frames: frames in the video (one per env step; side by side, per step of the longer episode)
    :param duration_s: video length in seconds (frames / fps)
    :param seconds: wall-clock time the rendering took
    :param episode_returns: the job's undiscounted return per episode (cut at ``max_steps`` if given)
    :param notices: warnings worth a look (an unfinished job, cut episodes); also printed
    :param fps: frames per second of the video (the env's ``render_fps``)
    :param size: (width, height) of the video in pixels
    :param checkpoint_step: the training step of the checkpoint shown
    :param episode_lengths: steps per episode of the job
    :param other_returns: side by side: the other job's return per episode
    :param other_checkpoint_step: side by side: the other job's checkpoint step
    :param other_lengths: side by side: steps per episode of the other job
    """

    path: Path
    frames: int
    duration_s: float
    seconds: float
    episode_returns: list[float]
    notices: list[str]
    fps: float
    size: tuple[int, int]
    checkpoint_step: int
    episode_lengths: list[int] = field(default_factory=list)
    other_returns: list[float] | None = None
    other_checkpoint_step: int | None = None
    other_lengths: list[int] | None = None

    def summary(self) -> str:
        """The one line the CLI prints: path, video length and each episode's return."""
        returns = ", ".join(f"{r:.1f}" for r in self.episode_returns)
        line = f"{self.path}  {self.duration_s:.1f} s ({self.frames} frames)  returns: {returns}"
        if self.other_returns is not None:
            line += "  | other job: " + ", ".join(f"{r:.1f}" for r in self.other_returns)
        return line


def render_policy(
    store: Store,
    job_id: int,
    out: Path,
    *,
    episodes: int = 1,
    checkpoint: int | None = None,
    seed: int | None = None,
    side_by_side: int | None = None,
    max_steps: int | None = None,
    progress: ProgressCallback | None = None,
) -> RenderResult:
    """Render deterministic episodes of a job's policy to an H.264 MP4.

    Everything that can be checked is checked before a frame is produced: the
    jobs exist, the checkpoints exist and load, the output can be written.

    :param store: the open database
    :param job_id: the job whose policy to show
    :param out: the ``.mp4`` to write (replaced atomically if it exists)
    :param episodes: episodes to play, one after another
    :param checkpoint: the training step of the checkpoint to load (default: the newest)
    :param seed: world seed of the first episode; episode k uses ``seed + k``
        (default: the job's first eval-env seed, see :func:`fa_cli.envs.env_seed`)
    :param side_by_side: another job of the same env, shown on the right, in the
        same worlds (its newest checkpoint); the shorter episode holds its last frame
    :param max_steps: cut every episode after this many steps (Ant episodes are 1000)
    :param progress: told the stages (:mod:`fa_cli.stages`): loading, then the frames rendered of all the
        episodes' (``"rendering"``, ``"episode 2/3"``), then ``"finishing the MP4"``; each notice as
        ``"notice: ..."`` when it is known
    :raises RenderError: a missing job, no or an unknown checkpoint, an
        unreadable checkpoint, an output that cannot be written, jobs of
        different envs side by side
    """
    started = time.perf_counter()
    out = Path(out)
    jobs, steps, notices = check_render(store, out, job_id, episodes=episodes, checkpoint=checkpoint, seed=seed,
                                 side_by_side=side_by_side, max_steps=max_steps)
    configs = [JobConfig.from_dict(job.config) for job in jobs]
    # Both sides play the same worlds: the first job's seed unless the caller chose one.
    first_seed = seed if seed is not None else _default_seed(configs[0])

    frames, sides, rollout = _film(store, out, jobs, configs, steps, notices, episodes=episodes, first_seed=first_seed,
                                   max_steps=max_steps, progress=progress)
    fps = sides[0].fps
    if rollout.cut:
        notices.append(f"{rollout.cut} episode(s) cut at max_steps={max_steps}: their returns are partial")
        tell(progress, f"notice: {notices[-1]}")
    height, width = rollout.size
    other = sides[1] if len(sides) > 1 else None
    return RenderResult(
        path=out, frames=frames, duration_s=frames / fps, seconds=time.perf_counter() - started,
        episode_returns=sides[0].returns, notices=notices, fps=fps, size=(width, height), checkpoint_step=steps[0],
        episode_lengths=sides[0].lengths, other_returns=other.returns if other else None,
        other_checkpoint_step=steps[1] if other else None, other_lengths=other.lengths if other else None,
    )


def _film(store: Store, out: Path, jobs: list[JobInfo], configs: list[JobConfig], steps: list[int], notices: list[str], *,
          episodes: int, first_seed: int, max_steps: int | None, progress: ProgressCallback | None) -> tuple[int, list[Side], Rollout]:
    """Play the episodes and encode their frames into ``out`` (atomically): (frames, sides, rollout)."""
    _headless()
    temp = _reserve_temp(out)
    sides: list[Side] = []
    try:
        for notice in notices:
            tell(progress, f"notice: {notice}")
        tell(progress, "loading the policy and its env stack")
        for job, config, step in zip(jobs, configs, steps):
            sides.append(load_side(store, job, config, step))
        rollout = Rollout(sides, episodes, first_seed, max_steps)
        bar = FrameCount(progress, episodes * rollout.cap if rollout.cap else None)
        frames = _encode(temp, rollout.frames(bar), sides[0].fps, bar)
        os.replace(temp, out)
    except BaseException:
        temp.unlink(missing_ok=True)
        raise
    finally:
        for side in sides:
            side.venv.close()
    return frames, sides, rollout


def _default_seed(config: JobConfig) -> int:
    return env_seed(config.seed, 0, "eval")


def _headless() -> None:
    """No display, no sound card: SDL reads these when pygame initialises (LunarLander's first render).

    ``setdefault``, so a user who wants another driver can still set one.
    """
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")


def _reserve_temp(out: Path) -> Path:
    """Create the hidden temporary file the encoder writes, beside ``out`` (so the rename is atomic).

    Creating it is also the one sure test that the folder can be written (as root,
    ``os.access`` says yes to everything). Mode 0o666 under the umask, like any new file.
    """
    temp = out.with_name(f".{out.stem}.{os.getpid()}.{secrets.token_hex(3)}.tmp.mp4")
    try:
        os.close(os.open(temp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))
    except OSError as exc:
        raise RenderError(f"cannot write {out}: {exc.strerror or exc}") from None
    return temp


# --- encoding and progress -----------------------------------------------------------------------


def _encode(path: Path, frames: Iterator[np.ndarray], fps: float, bar: FrameCount) -> int:
    """Stream frames into an H.264/yuv420p MP4 at ``fps``; returns the number of frames."""
    import imageio.v2 as imageio

    count = 0
    writer = imageio.get_writer(
        path,
        format="FFMPEG",
        mode="I",
        fps=fps,
        codec="libx264",
        pixelformat="yuv420p",
        quality=VIDEO_QUALITY,
        macro_block_size=1,  # never rescale: frames are already even-sized
        output_params=["-movflags", "+faststart"],  # index first: browsers play before the download ends
        ffmpeg_log_level="error",
    )
    try:
        for frame in frames:
            try:
                writer.append_data(frame)
            except OSError as exc:  # a full disk, an ffmpeg that died
                raise RenderError(f"cannot write the video: {exc}") from None
            count += 1
        bar.describe("finishing the MP4")
    except BaseException:
        try:
            writer.close()
        except Exception:
            pass  # the first error is the one worth reporting; the caller removes the file
        raise
    try:
        writer.close()  # ffmpeg flushes the encoder and moves the index to the front
    except (OSError, RuntimeError) as exc:
        raise RenderError(f"ffmpeg could not finish the video: {exc}") from None
    if count == 0:
        raise RenderError("no frames were produced")
    return count
