"""What ``fa render-policy`` films: a job's env stack and policy (one side of the video), and the
rollout of deterministic episodes as captioned frames (:mod:`fa_cli.watch.render` encodes them).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from fa_cli.checkpoints import format as codec
from fa_cli.checkpoints import storage
from fa_cli.config import JobConfig
from fa_cli.db.engine import Store
from fa_cli.envs import build_vec_env
from fa_cli.stages import ProgressCallback, tell
from fa_cli.watch.render_checks import JobInfo
from fa_cli.errors import (
    CheckpointError,
    CheckpointMissing,
    LegacyCheckpointError,
    RenderError,
)
from fa_cli.training import agent

DEFAULT_FPS = 30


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
class Side:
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


def load_side(store: Store, job: JobInfo, config: JobConfig, step: int) -> Side:
    """Build the job's eval env stack with rgb_array rendering and load its policy into it."""
    try:
        blob, sha = storage.load_checkpoint(store, job.id, step)
        loaded = codec.unpack_checkpoint(blob, sha, job_id=job.id, step=step)
    except CheckpointMissing:  # pruned by a running worker since we listed it
        raise RenderError(
            f"job {job.id}'s checkpoint at step {step} was just replaced by a newer one; run render-policy again"
        ) from None
    except LegacyCheckpointError as exc:
        others = [s for s in storage.checkpoint_steps(store, job.id) if s != step]
        hint = f"try --checkpoint {others[0]}, or render another job" if others else "render another job"
        raise RenderError(f"{exc}; {hint}") from None
    except CheckpointError as exc:
        others = [s for s in storage.checkpoint_steps(store, job.id) if s != step]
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
            model = agent.load_model(loaded, venv, config)  # restores the VecNormalize statistics, frozen
        except Exception as exc:  # weights that do not fit the arch the config builds, spaces that differ...
            msg = " ".join(str(exc).split())
            raise RenderError(
                f"cannot load the policy of job {job.id} at step {step}: {type(exc).__name__}: {msg}"
            ) from None
        metadata = venv.get_attr("metadata")[0] or {}
        spec = venv.get_attr("spec")[0]
        return Side(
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


class Rollout:
    """Plays the sides' episodes in lockstep and yields one composed frame per step.

    :param sides: one or two policies (two: left and right, same worlds)
    :param episodes: episodes to play
    :param first_seed: world seed of episode 0; episode k uses ``first_seed + k``
    :param max_steps: cut episodes after this many steps (None: play them out)
    """

    def __init__(self, sides: list[Side], episodes: int, first_seed: int, max_steps: int | None) -> None:
        self.sides = sides
        self.episodes = episodes
        self.first_seed = first_seed
        self.max_steps = max_steps
        # Steps the progress bar allots to one episode: the cut, else the env's time limit.
        self.cap = max_steps or sides[0].episode_limit
        self.cut = 0  # episodes (of any side) stopped by max_steps
        self.size: tuple[int, int] = (0, 0)  # (height, width) of the composed frame
        self._captions: list[_Captioner | None] = [None] * len(sides)

    def frames(self, bar: FrameCount) -> Iterator[np.ndarray]:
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

    def __init__(self, side: Side, episodes: int, width: int) -> None:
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


class FrameCount:
    """The frames rendered so far, told to ``progress`` under the current stage's name."""

    def __init__(self, progress: ProgressCallback | None, total: int | None) -> None:
        self._progress, self._total, self._done, self._stage = progress, total, 0, "rendering"

    def describe(self, text: str) -> None:
        self._stage = text
        tell(self._progress, text, self._done, self._total)

    def advance(self, frames: int) -> None:
        if frames > 0:
            self._done += frames
            tell(self._progress, self._stage, self._done, self._total)
