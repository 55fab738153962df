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
half-written video.
"""

from __future__ import annotations

import os
import secrets
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from sqlalchemy import select
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from fa_cli import checkpoints
from fa_cli.config import FaError, JobConfig
from fa_cli.store import Job, Store, unsound_jobs

DEFAULT_FPS = 30
# imageio-ffmpeg's 0-10 scale; 6 is libx264 CRF 20: crisp edges on flat-colour scenes.
VIDEO_QUALITY = 6


class RenderError(FaError, RuntimeError):
    """A video cannot be made; the message says why and what to do. Nothing was written."""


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
    progress: bool = True,
    console: Console | None = None,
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
    :param progress: show a rich progress bar
    :param console: where notices and the progress bar go (default: stderr)
    :raises RenderError: a missing job, no or an unknown checkpoint, an
        unreadable checkpoint, an output that cannot be written, jobs of
        different envs side by side
    """
    started = time.perf_counter()
    console = console or Console(stderr=True)
    out = Path(out)
    if episodes < 1:
        raise RenderError(f"episodes must be >= 1 (got {episodes})")
    if max_steps is not None and max_steps < 1:
        raise RenderError(f"max_steps must be >= 1 (got {max_steps})")
    if seed is not None and seed < 0:
        raise RenderError(f"seed must be >= 0 (got {seed})")
    _check_output(out)

    jobs = [_find_job(store, job_id)]
    if side_by_side is not None:
        jobs.append(_find_job(store, side_by_side))
        if jobs[1].env_id != jobs[0].env_id:
            raise RenderError(
                f"job {job_id} is {jobs[0].env_id} but job {side_by_side} is {jobs[1].env_id}; "
                "side by side needs two jobs of the same env"
            )
    steps = [_choose_step(store, jobs[0], checkpoint)] + [_choose_step(store, job, None) for job in jobs[1:]]
    notices = [_unfinished_notice(job, step) for job, step in zip(jobs, steps) if job.status != "done"]

    configs = [JobConfig.from_dict(job.config) for job in jobs]
    # Both sides play the same worlds: the first job's seed unless the caller chose one.
    first_seed = seed if seed is not None else _default_seed(configs[0])

    _headless()
    temp = _reserve_temp(out)
    sides: list[_Side] = []
    try:
        for job, config, step in zip(jobs, configs, steps):
            sides.append(_load_side(store, job, config, step))
        for notice in notices:
            console.print(f"[yellow]notice:[/] {notice}", highlight=False)
        fps = sides[0].fps
        rollout = _Rollout(sides, episodes, first_seed, max_steps)
        total = episodes * rollout.cap if rollout.cap else None
        with _progress(console, progress, total) as bar:
            frames = _encode(temp, rollout.frames(bar), fps, bar)
        os.replace(temp, out)
    except BaseException:
        temp.unlink(missing_ok=True)
        raise
    finally:
        for side in sides:
            side.venv.close()

    if rollout.cut:
        notices.append(f"{rollout.cut} episode(s) cut at max_steps={max_steps}: their returns are partial")
        console.print(f"[yellow]notice:[/] {notices[-1]}", highlight=False)
    height, width = rollout.size
    return RenderResult(
        path=out,
        frames=frames,
        duration_s=frames / fps,
        seconds=time.perf_counter() - started,
        episode_returns=sides[0].returns,
        notices=notices,
        fps=fps,
        size=(width, height),
        checkpoint_step=steps[0],
        episode_lengths=sides[0].lengths,
        other_returns=sides[1].returns if len(sides) > 1 else None,
        other_checkpoint_step=steps[1] if len(steps) > 1 else None,
        other_lengths=sides[1].lengths if len(sides) > 1 else None,
    )


# --- checks before anything is rendered ------------------------------------------------------


def _check_output(out: Path) -> None:
    """The output must be an ``.mp4`` in an existing, writable folder."""
    if out.is_dir():
        raise RenderError(f"cannot write {out}: it is a folder; name a file such as {out / 'policy.mp4'}")
    if out.suffix.lower() != ".mp4":
        raise RenderError(f"output {out} must end in .mp4 (render-policy writes H.264 MP4 video)")
    parent = out.parent
    if not parent.exists():
        raise RenderError(f"cannot write {out}: folder {parent} does not exist (create it first)")
    if not parent.is_dir():
        raise RenderError(f"cannot write {out}: {parent} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise RenderError(f"cannot write {out}: folder {parent} is not writable")


@dataclass(frozen=True)
class _JobInfo:
    """The columns of a job row that rendering needs."""

    id: int
    env_id: str
    status: str
    steps_done: int
    timesteps: int
    config: dict[str, Any]


def _find_job(store: Store, job_id: int) -> _JobInfo:
    with store.read() as conn:
        row = conn.execute(
            select(Job.id, Job.env_id, Job.status, Job.steps_done, Job.timesteps, Job.config).where(Job.id == job_id)
        ).first()
    if row is None:
        raise RenderError(f"no job with id {job_id}; `fa status` lists the jobs")
    bad = [name for name in unsound_jobs(store) if name.startswith(f"job {job_id} (")]
    if bad:
        raise RenderError(f"{bad[0]}: the row is not one fa wrote (a hand edit?); fix it or render another job")
    return _JobInfo(row.id, row.env_id, row.status, int(row.steps_done or 0), row.timesteps, row.config)


def _choose_step(store: Store, job: _JobInfo, checkpoint: int | None) -> int:
    """The newest stored checkpoint step, or ``checkpoint`` if it was saved."""
    saved = checkpoints.checkpoint_steps(store, job.id)
    if not saved:
        raise RenderError(f"job {job.id} has no checkpoint yet: run fa work first")
    if checkpoint is None:
        return saved[0]
    if checkpoint not in saved:
        listed = ", ".join(str(s) for s in saved)
        raise RenderError(f"job {job.id} has no checkpoint at step {checkpoint}; saved steps: {listed}")
    return checkpoint


def _unfinished_notice(job: _JobInfo, step: int) -> str:
    return (
        f"job {job.id} is {job.status} ({job.steps_done:,} of {job.timesteps:,} steps): "
        f"showing its checkpoint at step {step:,}, not a final policy"
    )


def _default_seed(config: JobConfig) -> int:
    from fa_cli.envs import env_seed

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


# --- one side of the video: a job's env stack and policy ----------------------------------------


@dataclass(frozen=True)
class _Shot:
    """The frame after one step and the episode's totals at that moment."""

    frame: np.ndarray
    steps: int
    episode_return: float
    forward_distance: float | None  # torso x now minus at reset (m); None unless a pybullet walker
    ended: bool  # terminated or truncated by the env


class _Camera(gym.Wrapper):
    """Renders after every step and keeps the episode's running totals in :attr:`shot`.

    Sits outermost around the Monitor inside DummyVecEnv, so each shot is taken
    before DummyVecEnv resets a finished episode (a reset leaves :attr:`shot` as it
    was). It also decides each episode's world: SB3 seeds only the first reset
    (and loading the checkpoint reseeds with the bare job seed, as PPO.load
    does), so the render loop sets :attr:`next_seed` before every reset instead.

    :param env: the job's env (make_env's stack)
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.next_seed: int | None = None
        self.shot: _Shot | None = None
        self._steps = 0
        self._return = 0.0
        self._walker = False
        self._x0 = 0.0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        seed, self.next_seed = self.next_seed, None  # SB3's own seed is ignored on purpose
        obs, info = self.env.reset(seed=seed, options=options)
        self._steps, self._return = 0, 0.0
        # pybullet walkers (AntBulletEnv-v0): the torso is robot.body_real_xyz, as in
        # envs.BehaviourRecorder; the robot sets it in its first reset, so look only now.
        base = self.env.unwrapped
        self._walker = hasattr(base, "robot") and hasattr(base.robot, "body_real_xyz")
        if self._walker:
            self._x0 = float(self.env.unwrapped.robot.body_real_xyz[0])
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._steps += 1
        self._return += float(reward)  # the env's own reward: VecNormalize never touches it here
        distance = float(self.env.unwrapped.robot.body_real_xyz[0]) - self._x0 if self._walker else None
        ended = bool(terminated or truncated)
        self.shot = _Shot(np.asarray(self.env.render()), self._steps, self._return, distance, ended)
        return obs, reward, terminated, truncated, info


@dataclass
class _Side:
    """One policy in its env stack, and what it did."""

    job_id: int
    config: JobConfig
    step: int
    venv: VecEnv
    camera: _Camera
    model: Any
    fps: float
    episode_limit: int | None
    returns: list[float] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)


def _load_side(store: Store, job: _JobInfo, config: JobConfig, step: int) -> _Side:
    """Build the job's eval env stack with rgb_array rendering and load its policy into it."""
    from fa_cli.envs import build_vec_env

    try:
        blob, sha = checkpoints.load_checkpoint(store, job.id, step)
        loaded = checkpoints.unpack_checkpoint(blob, sha, job_id=job.id, step=step)
    except checkpoints.CheckpointMissing:  # pruned by a running worker since we listed it
        raise RenderError(
            f"job {job.id}'s checkpoint at step {step} was just replaced by a newer one; run render-policy again"
        ) from None
    except checkpoints.LegacyCheckpointError as exc:
        raise RenderError(str(exc)) from None
    except checkpoints.CheckpointError as exc:
        others = [s for s in checkpoints.checkpoint_steps(store, job.id) if s != step]
        hint = f"; try --checkpoint {others[0]}" if others else ""
        raise RenderError(f"{exc}{hint}") from None

    venv = build_vec_env(config, training=False, n_envs=1, render_mode="rgb_array")
    try:
        dummy = venv.unwrapped
        if not isinstance(dummy, DummyVecEnv):
            raise RenderError(f"job {job.id}'s env stack has no DummyVecEnv inside ({type(dummy).__name__})")
        camera = _Camera(dummy.envs[0])
        dummy.envs[0] = camera
        try:
            model = checkpoints.load_model(loaded, venv, config)  # restores the VecNormalize statistics, frozen
        except Exception as exc:  # weights that do not fit the arch the config builds, spaces that differ...
            msg = " ".join(str(exc).split())
            raise RenderError(
                f"cannot load the policy of job {job.id} at step {step}: {type(exc).__name__}: {msg}"
            ) from None
        metadata = venv.get_attr("metadata")[0] or {}
        spec = venv.get_attr("spec")[0]
        return _Side(
            job_id=job.id,
            config=config,
            step=step,
            venv=venv,
            camera=camera,
            model=model,
            fps=float(metadata.get("render_fps") or DEFAULT_FPS),
            episode_limit=spec.max_episode_steps if spec is not None else None,
        )
    except BaseException:
        venv.close()
        raise


# --- the rollout: deterministic episodes, captioned frames -------------------------------------


class _Rollout:
    """Plays the sides' episodes in lockstep and yields one composed frame per step.

    :param sides: one or two policies (two: left and right, same worlds)
    :param episodes: episodes to play
    :param first_seed: world seed of episode 0; episode k uses ``first_seed + k``
    :param max_steps: cut episodes after this many steps (None: play them out)
    """

    def __init__(self, sides: list[_Side], episodes: int, first_seed: int, max_steps: int | None) -> None:
        self.sides = sides
        self.episodes = episodes
        self.first_seed = first_seed
        self.max_steps = max_steps
        # Steps the progress bar allots to one episode: the cut, else the env's time limit.
        self.cap = max_steps or sides[0].episode_limit
        self.cut = 0  # episodes (of any side) stopped by max_steps
        self.size: tuple[int, int] = (0, 0)  # (height, width) of the composed frame
        self._captions: list[_Captioner | None] = [None] * len(sides)

    def frames(self, bar: _Bar) -> Iterator[np.ndarray]:
        for episode in range(self.episodes):
            bar.describe(f"episode {episode + 1}/{self.episodes}")
            observations = []
            for side in self.sides:
                side.camera.next_seed = self.first_seed + episode
                side.camera.shot = None
                observations.append(side.venv.reset())
            shown: list[np.ndarray | None] = [None] * len(self.sides)
            running = [True] * len(self.sides)
            steps = 0
            while any(running) and (self.max_steps is None or steps < self.max_steps):
                for i, side in enumerate(self.sides):
                    if not running[i]:
                        continue  # finished first: its last frame is held
                    action, _ = side.model.predict(observations[i], deterministic=True)
                    observations[i], _, dones, _ = side.venv.step(action)
                    shown[i] = self._caption(i, episode)
                    running[i] = not bool(dones[0])
                steps += 1
                yield self._compose(shown)
                bar.advance(1)
            for i, side in enumerate(self.sides):
                shot = side.camera.shot
                side.returns.append(shot.episode_return if shot else 0.0)
                side.lengths.append(shot.steps if shot else 0)
                self.cut += int(running[i])
            if self.cap:
                bar.advance(self.cap - steps)  # an episode that ended early: skip the rest of its share

    def _caption(self, i: int, episode: int) -> np.ndarray:
        side = self.sides[i]
        shot = side.camera.shot
        if shot is None or shot.frame.ndim != 3:
            raise RenderError(f"job {side.job_id}'s env returned no rgb_array frame from render()")
        if self._captions[i] is None:
            self._captions[i] = _Captioner(side, self.episodes, shot.frame.shape[1])
        line = f"episode {episode + 1}/{self.episodes}  ·  step {shot.steps}"
        detail = f"return {shot.episode_return:.1f}"
        if shot.forward_distance is not None:
            detail += f"  ·  forward {shot.forward_distance:+.2f} m"
        if shot.ended:
            detail += "  ·  end"
        return self._captions[i].draw(shot.frame[:, :, :3], [line, detail])

    def _compose(self, shown: list[np.ndarray | None]) -> np.ndarray:
        frames = [f for f in shown if f is not None]
        frame = frames[0] if len(frames) == 1 else np.concatenate(frames, axis=1)
        frame = _even(frame)
        if self.size == (0, 0):
            self.size = frame.shape[:2]
        return frame


def _even(frame: np.ndarray) -> np.ndarray:
    """Pad to even width and height (yuv420p stores colour at half resolution) by repeating the edge."""
    pad_h, pad_w = frame.shape[0] % 2, frame.shape[1] % 2
    if pad_h or pad_w:
        frame = np.pad(frame, ((0, pad_h), (0, pad_w), (0, 0)), mode="edge")
    return np.ascontiguousarray(frame)


class _Captioner:
    """Draws a side's caption (two fixed lines, two per step) in a darkened band at the top.

    The font shrinks until the longest line fits the frame's width (Ant frames are 320 px wide).

    :param side: the policy the caption describes
    :param episodes: episodes in the video (for "episode k/n")
    :param width: frame width in pixels
    """

    def __init__(self, side: _Side, episodes: int, width: int) -> None:
        from PIL import ImageFont  # pillow comes with matplotlib

        config = side.config
        self.fixed = [
            f"job {side.job_id}  ·  {config.env_id}",
            f"{config.arch}  ·  {config.noise.label}  ·  F{config.frame_stack}  ·  ckpt {side.step:,}",
        ]
        widest = [
            *self.fixed,
            f"episode {episodes}/{episodes}  ·  step 1000",
            "return -1234.5  ·  forward +12.34 m  ·  end",
        ]
        size = max(9, min(14, width // 28))  # 11 px on Ant's 320 px, 14 on LunarLander's 600
        while True:
            font = _font(ImageFont, size)
            if size <= 8 or max(font.getlength(text) for text in widest) <= width - 8:
                break
            size -= 1
        self.font = font
        self.line_height = size + 3
        self.band = 4 + self.line_height * 4

    def draw(self, frame: np.ndarray, lines: list[str]) -> np.ndarray:
        from PIL import Image, ImageDraw

        frame = frame.copy()
        # Darken rather than blank the band: the scene stays visible under white text that
        # reads on LunarLander's black sky and Ant's white-and-blue floor alike.
        frame[: self.band] = frame[: self.band] // 3
        image = Image.fromarray(frame)
        draw = ImageDraw.Draw(image)
        for row, text in enumerate([*self.fixed, *lines]):
            draw.text((4, 2 + row * self.line_height), text, fill=(255, 255, 255), font=self.font)
        return np.asarray(image)


def _font(image_font: Any, size: int) -> Any:
    """Pillow's own scalable font (FreeType builds), else its fixed bitmap font."""
    try:
        return image_font.load_default(size=size)
    except (TypeError, ImportError, OSError):
        return image_font.load_default()


# --- encoding and progress -----------------------------------------------------------------------


def _encode(path: Path, frames: Iterator[np.ndarray], fps: float, bar: _Bar) -> int:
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


class _Bar:
    """A rich progress bar, or nothing at all (``progress=False``)."""

    def __init__(self, progress: Progress | None, total: int | None) -> None:
        self._progress = progress
        self._task = progress.add_task("rendering", total=total) if progress is not None else None

    def describe(self, text: str) -> None:
        if self._progress is not None:
            self._progress.update(self._task, description=text)

    def advance(self, frames: int) -> None:
        if self._progress is not None and frames > 0:
            self._progress.advance(self._task, frames)


@contextmanager
def _progress(console: Console, enabled: bool, total: int | None) -> Iterator[_Bar]:
    if not enabled:
        yield _Bar(None, total)
        return
    columns = (
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("steps"),
        TimeElapsedColumn(),
    )
    with Progress(*columns, console=console, transient=True) as progress:
        yield _Bar(progress, total)
