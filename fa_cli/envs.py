"""Env factory, observation-noise wrapper and behaviour probes.

One job's env stack, outermost last (README, Environments)::

    gym.make(env_id, render_mode=None) -> NoiseObservation -> BehaviourRecorder -> Monitor
        -> DummyVecEnv(n) -> VecNormalize (if the preset says so) -> VecFrameStack(F) (if F > 1)

Noise belongs to the world (the robot's sensors), so it sits inside every
agent-side transform: VecNormalize normalises noisy features like real ones and
VecFrameStack stacks them. The noise wrapper follows readings 1 and 2 (README):
``append`` inserts k noisy features at k positions drawn once from the job seed
(the agent sees d + k features), ``corrupt`` adds the noise onto k of the d real
features. Behaviour (reading 9) is read from the simulator, never from
the reward, and lands in ``info["behaviour"]`` at the step that ends an episode.

Seeding, all of it derived from the job seed so a resumed or repeated job sees
the same worlds:

- noisy positions: ``SeedSequence([seed, _POSITION_SALT])``, the same for every
  train and eval env of a job;
- noise values: one ``np.random.Generator`` per env, ``SeedSequence([noise_seed,
  _VALUE_SALT])``, created at construction and never reseeded (a seeded reset
  replays the world, not the sensor noise);
- env ``i`` of a training stack resets first with seed ``seed*1000 + i``, of an
  eval stack with ``seed*1000 + 500 + i``; its noise seed derives from
  ``(seed, i, "train" | "eval")``.
"""

from __future__ import annotations

import contextlib
import functools
import math
import os
import sys
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from fa_cli.config import JobConfig, NoiseConfig
from fa_cli.errors import ConfigError
from fa_cli.presets import ANT, LUNAR, OBS_DIMS

if TYPE_CHECKING:  # SB3 imports torch; planning reads this module (validate_env), training builds envs
    from stable_baselines3.common.vec_env import VecEnv, VecNormalize

# Fixed salts keep the position, value and per-env noise-seed streams apart even
# when they start from the same integer seed. Changing one changes every run's
# noise, so they are part of the experiment's definition: never edit them.
_POSITION_SALT = 0x6E6F6973  # "nois"
_VALUE_SALT = 0x76616C73  # "vals"
_ENV_NOISE_SALT = 0x656E7673  # "envs"
_PHASE_CODES = {"train": 0, "eval": 1}

# Env seeds: training env i gets seed*1000 + i, eval env i seed*1000 + 500 + i,
# so the two never share a world as long as a stack has fewer than 500 envs.
_SEED_STRIDE = 1000
_EVAL_SEED_OFFSET = 500


# Ramp noise: 0.001 per episode step, growing for 1000 steps (reading 2).
RAMP_SLOPE = 0.001
RAMP_STEPS = 1000
UNIFORM_BOUND = 10.0

# LunarLander counts as "at rest" when Box2D has put the lander to sleep or its
# speed is below these (m/s and rad/s): a truncated episode that sits on the pad
# still landed.
_REST_SPEED = 0.05
_REST_SPIN = 0.05

# A walker's step counts as moving when its torso advances towards the walk target at
# at least this speed (m/s): a tenth of the 2-3 m/s pybullet's locomotion envs call a
# typical walking speed, well above the torso's sway in place.
MOVING_SPEED = 0.25

# How an episode ended, by the env's own rules (BehaviourRecorder).
OUTCOMES = ("landed", "crashed", "fell", "terminated", "timed_out")


@contextlib.contextmanager
def _quiet_c_output() -> Iterator[None]:
    """Silence what C code writes to fds 1 and 2 (pybullet's "argv[0]=" and build time),
    which would otherwise break through ``fa work``'s live display."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    try:
        with open(os.devnull, "wb") as devnull:
            os.dup2(devnull.fileno(), 1)
            os.dup2(devnull.fileno(), 2)
        yield
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        for fd, copy in zip((1, 2), saved):
            os.dup2(copy, fd)
            os.close(copy)


def _register_bullet() -> None:
    """Register the pybullet envs (AntBulletEnv-v0) with gymnasium, on first need.

    Imported lazily: the import loads pybullet's C module and prints its build
    time, which commands that never touch an env should not pay for.
    """
    with _quiet_c_output():
        import pybullet_envs_gymnasium  # noqa: F401  (registers on import)


def _ensure_registered(env_id: str) -> None:
    if env_id not in gym.registry:
        _register_bullet()


@functools.lru_cache(maxsize=None)
def _observation_dim(env_id: str) -> int:
    """The env's own observation size; builds the env once for ids not hard-coded."""
    if env_id in OBS_DIMS:  # the paper envs: no pybullet world built to validate a spec
        return OBS_DIMS[env_id]
    _ensure_registered(env_id)
    try:
        gym.spec(env_id)
    except gym.error.Error as exc:
        hint = " ".join(str(exc).split())
        raise ConfigError(
            f"unknown env id {env_id!r} ({hint}); use a gymnasium id such as "
            f"{ANT} or {LUNAR}"
        ) from None
    try:
        env = gym.make(env_id, render_mode=None)
    except Exception as exc:  # a missing optional dependency, a broken entry point...
        msg = " ".join(str(exc).split())
        raise ConfigError(f"cannot create env {env_id!r}: {type(exc).__name__}: {msg}") from None
    try:
        space = env.observation_space
    finally:
        env.close()
    if not isinstance(space, spaces.Box) or len(space.shape) != 1:
        raise ConfigError(
            f"env {env_id!r} has observation space {space}; fa needs a flat 1-D Box "
            f"observation (a vector of features), e.g. {ANT} or {LUNAR}"
        )
    return int(space.shape[0])


# Action spaces of the two paper envs, for the same reason.
_KNOWN_ACTION_DIMS = {ANT: 8, LUNAR: 2}


@functools.lru_cache(maxsize=None)
def action_space(env_id: str) -> gym.Space:
    """The env's action space (plan-time checks build the policy on it); call after :func:`validate_env`."""
    if env_id in _KNOWN_ACTION_DIMS:
        return spaces.Box(-1.0, 1.0, (_KNOWN_ACTION_DIMS[env_id],), np.float32)
    _ensure_registered(env_id)
    env = gym.make(env_id, render_mode=None)
    try:
        return env.action_space
    finally:
        env.close()


def validate_env(env_id: str, noise: NoiseConfig) -> int:
    """Check that ``env_id`` can carry ``noise`` and return its observation size d.

    :param env_id: a gymnasium id
    :param noise: the job's observation noise
    :return: d, the env's own observation size (before any noisy features)
    :raises ConfigError: unknown id, an observation that is not a 1-D Box, or
        ``corrupt`` noise on more dimensions than the env has
    """
    d = _observation_dim(env_id)
    if noise.type != "none" and noise.mode == "corrupt" and noise.dims > d:
        raise ConfigError(
            f"corrupt noise on k={noise.dims} dimensions needs k <= d, but {env_id} has "
            f"d={d} features; use mode 'append' or at most {d} dims"
        )
    return d


def noisy_positions(d: int, noise: NoiseConfig, seed: int) -> list[int]:
    """The indices, in one frame of the agent's observation, that carry noise.

    ``append``: k of the d + k positions; ``corrupt``: k of the d real ones.
    Drawn once from the job seed, so training and evaluation agree.

    :param d: the env's own observation size
    :param noise: the job's observation noise
    :param seed: the job seed
    :return: sorted indices, ``[]`` for noise type ``none``
    """
    if noise.type == "none":
        return []
    k = noise.dims
    if noise.mode == "corrupt" and k > d:
        raise ConfigError(f"corrupt noise on k={k} dimensions needs k <= d (d={d})")
    size = d + k if noise.mode == "append" else d
    rng = np.random.default_rng(np.random.SeedSequence([seed, _POSITION_SALT]))
    return sorted(int(i) for i in rng.choice(size, size=k, replace=False))


def _noise_bounds(noise: NoiseConfig) -> tuple[float, float]:
    """The range of one noise value, for an honest observation space."""
    if noise.type == "ramp":
        return 0.0, RAMP_SLOPE * RAMP_STEPS * noise.scale
    if noise.type == "uniform":
        return -UNIFORM_BOUND * noise.scale, UNIFORM_BOUND * noise.scale
    return -math.inf, math.inf


class NoiseObservation(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """Injects ramp, uniform or Gaussian noise into a 1-D Box observation.

    :param env: the env to wrap (its observation must be a 1-D Box)
    :param noise: the job's observation noise (type ``none`` passes observations through)
    :param seed: the job seed; it fixes the noisy positions
    :param noise_seed: seeds this wrapper's own noise generator (default: ``seed``);
        give each env of a stack its own so their noise streams differ
    """

    def __init__(self, env: gym.Env, noise: NoiseConfig, seed: int, noise_seed: int | None = None) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, noise=noise, seed=seed, noise_seed=noise_seed)
        gym.ObservationWrapper.__init__(self, env)
        base = env.observation_space
        if not isinstance(base, spaces.Box) or len(base.shape) != 1:
            raise ConfigError(f"noise needs a 1-D Box observation, got {base}")
        self.noise = noise
        self.d = int(base.shape[0])
        self.positions: list[int] = noisy_positions(self.d, noise, seed)
        self.noise_seed = seed if noise_seed is None else noise_seed
        # The noise stream is the sensor's, not the world's: its own generator,
        # seeded here only, so env.reset(seed=...) replays the world but not the noise.
        self._rng = np.random.default_rng(np.random.SeedSequence([self.noise_seed, _VALUE_SALT]))
        self._t = 0
        self._k = len(self.positions)
        self._pos = np.asarray(self.positions, dtype=np.intp)

        lo_n, hi_n = _noise_bounds(noise)
        low = base.low.astype(np.float64)
        high = base.high.astype(np.float64)
        if noise.type == "none":
            pass
        elif noise.mode == "append":
            mask = np.zeros(self.d + self._k, dtype=bool)
            mask[self._pos] = True
            self._real = np.flatnonzero(~mask)  # real features keep their order
            new_low = np.empty(self.d + self._k)
            new_high = np.empty(self.d + self._k)
            new_low[self._real], new_high[self._real] = low, high
            new_low[self._pos], new_high[self._pos] = lo_n, hi_n
            low, high = new_low, new_high
        else:  # corrupt: the feature's range widens by the noise's range
            low[self._pos] += lo_n
            high[self._pos] += hi_n
        self.observation_space = spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)

    @property
    def spec(self) -> gym.envs.registration.EnvSpec | None:
        """The wrapped spec; marked nondeterministic for uniform and Gaussian noise.

        Their observations after ``reset(seed=s)`` are by design not a function of
        ``s`` (the noise stream is not reseeded at reset), and the spec says so.
        """
        spec = super().spec
        if spec is not None and self.noise.type in ("uniform", "gaussian"):
            spec.nondeterministic = True  # `spec` is the wrapper's own cached copy
        return spec

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        self._t = 0
        return super().reset(seed=seed, options=options)

    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict]:
        self._t += 1  # the ramp at the observation after step t is 0.001 * t
        return super().step(action)

    def _values(self) -> np.ndarray:
        scale = self.noise.scale
        if self.noise.type == "ramp":
            return np.full(self._k, RAMP_SLOPE * min(self._t, RAMP_STEPS) * scale)
        if self.noise.type == "uniform":
            return self._rng.uniform(-UNIFORM_BOUND * scale, UNIFORM_BOUND * scale, size=self._k)
        values = self._rng.standard_normal(self._k)
        return values * scale if scale != 1.0 else values

    def observation(self, observation: np.ndarray) -> np.ndarray:
        obs = np.asarray(observation, dtype=np.float32)
        if self.noise.type == "none":
            return obs.copy()
        values = self._values()
        if self.noise.mode == "append":
            out = np.empty(self.d + self._k, dtype=np.float32)
            out[self._real] = obs
            out[self._pos] = values
            return out
        out = obs.copy()
        out[self._pos] += values.astype(np.float32)
        return out


class BehaviourRecorder(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Puts ``info["behaviour"]`` (a dict) on the step that ends an episode.

    Read from the simulator (``env.unwrapped``) and from how the env itself ended the
    episode, so noise wrappers inside it do not matter. Every episode gets ``outcome``,
    the env's own verdict (:data:`OUTCOMES`):

    - pybullet walkers (AntBulletEnv-v0): ``fell`` when the env terminated it (the torso
      dropped below the robot's alive height, 0.26 m for the Ant), else ``timed_out``;
      ``forward_distance`` (the torso's displacement from its start along the direction to
      the walk target the env rewards progress towards, metres), ``forward_speed`` (that
      over the elapsed simulated time, m/s), ``moving_share`` (the share of steps whose
      forward speed was at least :data:`MOVING_SPEED`) and ``fell`` (1.0 or 0.0);
    - LunarLander: ``landed`` when the env terminated it with the lander at rest (the env's
      +100), ``crashed`` when it terminated it otherwise (body contact or off the screen:
      the env's -100), ``timed_out`` when the time limit truncated it; ``at_rest_in_pad``
      (1.0 if at the end both legs touch, the body has not crashed, the lander is at rest
      and between the flags: a probe of the pose, not the env's verdict) and ``fuel`` (the
      sum over steps of main plus side engine power as the env applies it).

    Any other env: ``{"outcome": "terminated" | "timed_out"}``.

    :param env: the env to wrap
    """

    def __init__(self, env: gym.Env) -> None:
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.Wrapper.__init__(self, env)
        self._base = env.unwrapped
        self._probe = _probe_kind(self._base)
        self._steps = 0
        self._start = (0.0, 0.0)
        self._direction = (1.0, 0.0)
        self._last_progress = 0.0
        self._moving_steps = 0
        self._fuel = 0.0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._steps = 0
        self._moving_steps = 0
        self._last_progress = 0.0
        self._fuel = 0.0
        if self._probe == "walker":
            robot = self.env.unwrapped.robot
            x, y = (float(v) for v in robot.body_real_xyz[:2])
            dx, dy = float(robot.walk_target_x) - x, float(robot.walk_target_y) - y
            norm = math.hypot(dx, dy) or 1.0
            self._start, self._direction = (x, y), (dx / norm, dy / norm)
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict]:
        if self._probe == "lander":
            self._fuel += _lander_engine_power(self._base, action)
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._steps += 1
        if self._probe == "walker":
            progress = self._walker_progress()
            if (progress - self._last_progress) / float(self._base.scene.dt) >= MOVING_SPEED:
                self._moving_steps += 1
            self._last_progress = progress
        if terminated or truncated:
            info = dict(info)
            info["behaviour"] = self._behaviour(terminated=bool(terminated))
        return obs, reward, terminated, truncated, info

    def _walker_progress(self) -> float:
        """The torso's displacement since reset along the direction to the walk target (m)."""
        x, y = (float(v) for v in self._base.robot.body_real_xyz[:2])
        return (x - self._start[0]) * self._direction[0] + (y - self._start[1]) * self._direction[1]

    def _behaviour(self, *, terminated: bool) -> dict[str, Any]:
        base = self.env.unwrapped
        if self._probe == "walker":
            # body_real_xyz is the torso; robot.body_xyz[0] is the mean x of all parts.
            distance = self._walker_progress()
            elapsed = self._steps * float(base.scene.dt)  # dt = timestep * frame_skip
            return {
                "outcome": "fell" if terminated else "timed_out",
                "forward_distance": distance,
                "forward_speed": distance / elapsed if elapsed > 0 else 0.0,
                "moving_share": self._moving_steps / self._steps if self._steps else 0.0,
                "fell": float(terminated),
            }
        if self._probe == "lander":
            if terminated:
                # LunarLander.step pays +100 when Box2D put the lander to sleep, and that
                # overrides the -100 of a crash in the same step: follow the env.
                outcome = "crashed" if base.lander.awake else "landed"
            else:
                outcome = "timed_out"
            return {"outcome": outcome, "at_rest_in_pad": _lander_landed(base), "fuel": float(self._fuel)}
        return {"outcome": "terminated" if terminated else "timed_out"}


def _probe_kind(base: gym.Env) -> str | None:
    """Which behaviour probe fits the unwrapped env: ``walker``, ``lander`` or None."""
    from gymnasium.envs.box2d.lunar_lander import LunarLander

    if isinstance(base, LunarLander):
        return "lander"
    if type(base).__module__.startswith("pybullet_envs_gymnasium"):
        from pybullet_envs_gymnasium.gym_locomotion_envs import WalkerBaseBulletEnv

        if isinstance(base, WalkerBaseBulletEnv):
            return "walker"
    return None


def _lander_engine_power(base: Any, action: Any) -> float:
    """Main plus side engine power that ``LunarLander.step`` applies for ``action``.

    Mirrors gymnasium's lunar_lander.py: continuous actions are clipped to
    [-1, 1]; the main engine fires only for action[0] > 0, at (clip(a0, 0, 1) + 1) / 2;
    a side engine fires only for |action[1]| > 0.5, at clip(|a1|, 0.5, 1). The
    discrete env fires at power 1.0 (action 2 main, 1 or 3 side).
    """
    if base.continuous:
        # Plain floats, not np.clip: this runs on every training step, and four
        # NumPy calls on two scalars cost ~5% of LunarLander's PPO throughput.
        a0 = min(max(float(action[0]), -1.0), 1.0)
        a1 = abs(min(max(float(action[1]), -1.0), 1.0))
        m_power = (a0 + 1.0) * 0.5 if a0 > 0.0 else 0.0
        s_power = a1 if a1 > 0.5 else 0.0
        return m_power + s_power
    a = int(action)
    return 1.0 if a in (1, 2, 3) else 0.0


def _lander_landed(base: Any) -> float:
    """1.0 if the lander rests on both legs between the flags and has not crashed."""
    lander = base.lander
    if lander is None:
        return 0.0
    both_legs = all(bool(leg.ground_contact) for leg in base.legs)
    at_rest = (not lander.awake) or (
        float(lander.linearVelocity.length) < _REST_SPEED and abs(float(lander.angularVelocity)) < _REST_SPIN
    )
    in_pad = base.helipad_x1 <= float(lander.position.x) <= base.helipad_x2
    return float(both_legs and at_rest and in_pad and not base.game_over)


def make_env(
    env_id: str,
    noise: NoiseConfig,
    seed: int,
    *,
    noise_seed: int | None = None,
    render_mode: str | None = None,
    monitor: bool = True,
) -> gym.Env:
    """One env: ``gym.make`` -> NoiseObservation (unless type ``none``) -> BehaviourRecorder -> Monitor.

    The env's own RNG is seeded by the caller's first ``reset(seed=...)``.

    :param env_id: a gymnasium id
    :param noise: the job's observation noise
    :param seed: the job seed (fixes the noisy positions)
    :param noise_seed: seeds the noise values (default: ``seed``)
    :param render_mode: keep ``None`` for training and evaluation: LunarLander with
        ``rgb_array`` simulates exhaust particles and gets about 5x slower
        (README, Environments: exhaust particles); only render-policy asks for ``rgb_array``
    :param monitor: wrap in SB3's Monitor (episode return and length in ``info["episode"]``)
    """
    _ensure_registered(env_id)
    # render_mode is passed even when None: SB3's make_vec_env would default it to rgb_array.
    with _quiet_c_output():
        env = gym.make(env_id, render_mode=render_mode)
        if type(env.unwrapped).__module__.startswith("pybullet_envs"):
            env.reset()  # pybullet connects (and prints) on the first reset; the caller reseeds later
    if noise.type != "none":
        env = NoiseObservation(env, noise, seed, noise_seed=noise_seed)
    env = BehaviourRecorder(env)
    if monitor:
        from stable_baselines3.common.monitor import Monitor  # SB3 imports torch: only where an env is built

        env = Monitor(env)
    return env


def env_noise_seed(seed: int, index: int, phase: str) -> int:
    """The noise seed of env ``index`` of a ``train`` or ``eval`` stack of job ``seed``.

    :param seed: the job seed
    :param index: the env's index in its stack
    :param phase: ``train`` or ``eval`` (their noise streams differ)
    """
    ss = np.random.SeedSequence([seed, index, _PHASE_CODES[phase], _ENV_NOISE_SALT])
    return int(ss.generate_state(1, dtype=np.uint32)[0])


def env_seed(seed: int, index: int, phase: str) -> int:
    """The first-reset seed of env ``index``: ``seed*1000 + index`` (+500 for eval)."""
    return seed * _SEED_STRIDE + (_EVAL_SEED_OFFSET if phase == "eval" else 0) + index


def build_vec_env(
    cfg: JobConfig,
    *,
    training: bool = True,
    n_envs: int | None = None,
    render_mode: str | None = None,
) -> VecEnv:
    """The job's vectorised env stack: make_env x n -> DummyVecEnv -> VecNormalize -> VecFrameStack.

    VecNormalize wraps only when ``cfg.normalize``; for evaluation it is created
    frozen (``training=False, norm_reward=False``) and the caller copies the
    training statistics into it (``find_vecnormalize(eval).obs_rms = ...``).
    VecFrameStack wraps only when ``cfg.frame_stack > 1`` (F = 1 would be an
    identity copy on every step). The stack's envs are seeded with
    ``venv.seed(...)``, which SB3 applies at the first ``reset()``.

    :param cfg: the job
    :param training: a training stack (``cfg.n_envs`` envs, VecNormalize learning)
        or an eval stack (frozen VecNormalize, its own seeds and noise streams)
    :param n_envs: number of envs (default: ``cfg.n_envs`` for training, 1 for eval)
    :param render_mode: ``None`` except for render-policy
    """
    from stable_baselines3.common.vec_env import DummyVecEnv, VecFrameStack, VecNormalize

    validate_env(cfg.env_id, cfg.noise)
    phase = "train" if training else "eval"
    n = n_envs if n_envs is not None else (cfg.n_envs if training else 1)
    if n < 1:
        raise ConfigError(f"n_envs must be >= 1 (got {n})")

    def factory(i: int):
        def _make() -> gym.Env:
            env = make_env(
                cfg.env_id,
                cfg.noise,
                cfg.seed,
                noise_seed=env_noise_seed(cfg.seed, i, phase),
                render_mode=render_mode,
            )
            env.action_space.seed(env_seed(cfg.seed, i, phase))
            return env

        return _make

    venv: VecEnv = DummyVecEnv([factory(i) for i in range(n)])
    venv.seed(env_seed(cfg.seed, 0, phase))  # env i gets this + i at its first reset
    if cfg.normalize:
        if training:
            venv = VecNormalize(venv, gamma=float(cfg.ppo.get("gamma", 0.99)))
        else:
            venv = VecNormalize(venv, training=False, norm_reward=False)
    if cfg.frame_stack > 1:
        venv = VecFrameStack(venv, cfg.frame_stack)
    return venv


def find_vecnormalize(venv: VecEnv) -> VecNormalize | None:
    """The VecNormalize in ``venv``'s wrapper chain, or None.

    :param venv: a vectorised env, possibly wrapped (e.g. by VecFrameStack)
    """
    from stable_baselines3.common.vec_env import unwrap_vec_normalize

    return unwrap_vec_normalize(venv)
