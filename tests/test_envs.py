"""Tests for fa_cli.envs: noise wrapper, behaviour probes, env stacks (real envs, no mocks)."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from gymnasium.envs.box2d.lunar_lander import heuristic
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.vec_env import VecFrameStack, VecNormalize

from fa_cli.config import JobConfig, NoiseConfig
from fa_cli.errors import ConfigError
from fa_cli.envs import (
    BehaviourRecorder,
    NoiseObservation,
    build_vec_env,
    env_noise_seed,
    env_seed,
    find_vecnormalize,
    make_env,
    noisy_positions,
    validate_env,
)
from fa_cli.presets import ANT, LUNAR

torch.set_num_threads(1)


class Endless(gym.Env):
    """A 3-feature env that never ends and returns the same observation: isolates the noise."""

    observation_space = spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)
    action_space = spaces.Discrete(2)
    OBS = np.array([0.25, -0.5, 0.75], dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.OBS.copy(), {}

    def step(self, action):
        return self.OBS.copy(), 0.0, False, False, {}


def _rollout(env: gym.Env, steps: int, seed: int, action_seed: int = 0) -> np.ndarray:
    """Observations of ``steps`` random-action steps after ``reset(seed)``; resets at episode end."""
    env.action_space.seed(action_seed)
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for _ in range(steps):
        obs, _, term, trunc, _ = env.step(env.action_space.sample())
        out.append(obs)
        if term or trunc:
            obs, _ = env.reset()
            out.append(obs)
    return np.asarray(out)


# ---------------------------------------------------------------- noise values


def test_ramp_grows_by_0001_per_step_resets_and_caps_at_one() -> None:
    env = NoiseObservation(Endless(), NoiseConfig("ramp", 4), seed=0)
    pos = env.positions
    real = [i for i in range(7) if i not in pos]
    obs, _ = env.reset(seed=1)
    assert obs.shape == (7,) and obs.dtype == np.float32
    np.testing.assert_array_equal(obs[pos], 0.0)
    for t in range(1, 1201):
        obs, *_ = env.step(0)
        np.testing.assert_allclose(obs[pos], np.float32(0.001 * min(t, 1000)), rtol=0, atol=1e-6)
        np.testing.assert_array_equal(obs[real], Endless.OBS)
        if t == 500:
            mid = obs[pos].copy()
    np.testing.assert_allclose(mid, 0.5, atol=1e-6)
    np.testing.assert_array_equal(obs[pos], np.float32(1.0))  # stopped growing at step 1000
    obs, _ = env.reset()
    np.testing.assert_array_equal(obs[pos], 0.0)
    obs, *_ = env.step(0)
    np.testing.assert_allclose(obs[pos], 0.001, atol=1e-7)
    assert np.all(env.observation_space.low[pos] == 0.0) and np.all(env.observation_space.high[pos] == 1.0)


def test_uniform_and_gaussian_statistics() -> None:
    k, steps = 10, 3000
    for kind in ("uniform", "gaussian"):
        env = NoiseObservation(Endless(), NoiseConfig(kind, k), seed=3)
        obs = _rollout(env, steps, seed=0)[:, env.positions]
        assert obs.shape == (steps + 1, k)
        if kind == "uniform":
            assert obs.min() >= -10.0 and obs.max() <= 10.0
            assert abs(obs.mean()) < 0.25  # std of the mean is about 0.06
            assert obs.std() == pytest.approx(20 / np.sqrt(12), rel=0.05)
            assert obs.min() < -9.9 and obs.max() > 9.9
        else:
            assert abs(obs.mean()) < 0.05
            assert obs.std() == pytest.approx(1.0, abs=0.03)
        # iid per dimension and step: dims differ within a step, steps differ per dim
        assert np.all(obs[:, :-1] != obs[:, 1:]) and np.all(obs[:-1] != obs[1:])
        assert abs(np.corrcoef(obs[:-1, 0], obs[1:, 0])[0, 1]) < 0.1
    assert np.all(env.observation_space.low[env.positions] == -np.inf)


def test_noise_scale_multiplies_every_kind_and_the_space_says_so() -> None:
    for kind, scale in (("uniform", 0.05), ("gaussian", 0.5), ("ramp", 2.0)):
        plain = NoiseObservation(Endless(), NoiseConfig(kind, 4), seed=3)
        scaled = NoiseObservation(Endless(), NoiseConfig(kind, 4, scale=scale), seed=3)
        a = _rollout(plain, 200, seed=0)[:, plain.positions]
        b = _rollout(scaled, 200, seed=0)[:, scaled.positions]
        np.testing.assert_allclose(b, a * scale, rtol=1e-5, atol=1e-7)  # the same stream, scaled
        np.testing.assert_allclose(scaled.observation_space.high[scaled.positions],
                                   plain.observation_space.high[plain.positions] * scale, rtol=1e-6)
    with pytest.raises(ConfigError, match="noise scale"):
        NoiseConfig("uniform", 4, scale=0.0)


# ------------------------------------------------------------ positions, seeds


def test_noisy_positions_fixed_per_seed_and_different_across_seeds() -> None:
    append = NoiseConfig("uniform", 10)
    p0 = noisy_positions(28, append, 0)
    assert p0 == noisy_positions(28, append, 0)
    assert p0 == sorted(set(p0)) and len(p0) == 10 and all(0 <= i < 38 for i in p0)
    assert len({tuple(noisy_positions(28, append, s)) for s in range(6)}) == 6
    corrupt = NoiseConfig("gaussian", 5, "corrupt")
    c0 = noisy_positions(8, corrupt, 0)
    assert len(c0) == 5 and len(set(c0)) == 5 and all(0 <= i < 8 for i in c0)
    assert c0 != noisy_positions(8, corrupt, 1)
    assert noisy_positions(8, NoiseConfig(), 0) == []
    # Positions depend on the job seed only, not on the per-env noise seed.
    assert NoiseObservation(Endless(), append, 7, noise_seed=1).positions == noisy_positions(3, append, 7)
    assert NoiseObservation(Endless(), append, 7, noise_seed=2).positions == noisy_positions(3, append, 7)


def test_noise_stream_reproducible_and_independent_of_env_rng() -> None:
    noise = NoiseConfig("uniform", 6)

    def noisy_and_real(seed: int, noise_seed: int, env_seed_: int) -> tuple[np.ndarray, np.ndarray]:
        env = make_env(LUNAR, noise, seed, noise_seed=noise_seed)
        obs = _rollout(env, 40, seed=env_seed_)
        pos = env.get_wrapper_attr("positions")
        real = [i for i in range(8 + 6) if i not in pos]
        return obs[:, pos], obs[:, real]

    n_a, r_a = noisy_and_real(0, 11, env_seed_=5)
    n_b, r_b = noisy_and_real(0, 11, env_seed_=5)
    np.testing.assert_array_equal(n_a, n_b)  # same seeds: same noise sequence
    np.testing.assert_array_equal(r_a, r_b)
    n_c, r_c = noisy_and_real(0, 11, env_seed_=6)  # other world, same sensor noise
    np.testing.assert_array_equal(n_a, n_c[: len(n_a)])
    assert not np.array_equal(r_a[0], r_c[0])
    n_d, r_d = noisy_and_real(0, 12, env_seed_=5)  # same world, other sensor noise
    np.testing.assert_array_equal(r_a, r_d)
    assert not np.any(n_a == n_d)
    # A seeded reset replays the world but does not rewind the noise stream.
    env = make_env(LUNAR, noise, 0, noise_seed=11)
    first, _ = env.reset(seed=5)
    again, _ = env.reset(seed=5)
    pos = env.get_wrapper_attr("positions")
    real = [i for i in range(14) if i not in pos]
    np.testing.assert_array_equal(first[real], again[real])
    assert not np.array_equal(first[pos], again[pos])


def test_corrupt_adds_onto_real_features_and_append_keeps_them_in_order() -> None:
    steps = 30
    clean = _rollout(make_env(LUNAR, NoiseConfig(), 0), steps, seed=9)
    for kind in ("ramp", "uniform", "gaussian"):
        corrupt = make_env(LUNAR, NoiseConfig(kind, 3, "corrupt"), 0)
        pos = corrupt.get_wrapper_attr("positions")
        others = [i for i in range(8) if i not in pos]
        obs = _rollout(corrupt, steps, seed=9)
        assert obs.shape == clean.shape
        np.testing.assert_array_equal(obs[:, others], clean[:, others])
        added = obs[:, pos] - clean[:, pos]
        if kind == "ramp":
            expected = (0.001 * np.arange(steps + 1, dtype=np.float64))[:, None].repeat(3, 1)
            np.testing.assert_allclose(added, expected, atol=1e-5)
        else:
            assert np.all(np.abs(added) > 0)
        # Rebuilt with the same seeds, the corrupted run repeats exactly.
        np.testing.assert_array_equal(_rollout(make_env(LUNAR, NoiseConfig(kind, 3, "corrupt"), 0), steps, seed=9), obs)

        append = make_env(LUNAR, NoiseConfig(kind, 5), 0)
        apos = append.get_wrapper_attr("positions")
        real = [i for i in range(13) if i not in apos]
        aobs = _rollout(append, steps, seed=9)
        assert aobs.shape == (steps + 1, 13)
        np.testing.assert_array_equal(aobs[:, real], clean)
    low = corrupt.observation_space.low
    assert np.all(low[pos] == -np.inf)  # gaussian corrupt widens to unbounded


@pytest.mark.parametrize("env_id", [LUNAR, ANT])
def test_check_env_passes_for_wrapped_envs(env_id: str) -> None:
    noises = [NoiseConfig()] + [NoiseConfig(t, 5) for t in ("ramp", "uniform", "gaussian")]
    noises += [NoiseConfig(t, 3, "corrupt") for t in ("ramp", "uniform", "gaussian")]
    for noise in noises:
        env = make_env(env_id, noise, seed=0, monitor=False)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            # Rendering is not ours to check (and LunarLander's "human" mode needs a display).
            check_env(env, skip_render_check=True)
        assert env.observation_space.dtype == np.float32
        env.close()


# ------------------------------------------------------------------ env stacks


def test_frame_stack_layout_oldest_first_zero_padded() -> None:
    frames, steps = 3, 600
    noise = NoiseConfig("uniform", 2)
    cfg = JobConfig(env_id=LUNAR, frame_stack=frames, noise=noise, seed=4, n_envs=1)
    flat_cfg = JobConfig(env_id=LUNAR, frame_stack=1, noise=noise, seed=4, n_envs=1)
    stacked, flat = build_vec_env(cfg), build_vec_env(flat_cfg)
    assert isinstance(stacked, VecFrameStack) and not isinstance(flat, VecFrameStack)
    d = 10
    assert stacked.observation_space.shape == (frames * d,)

    rng = np.random.default_rng(0)
    s_obs, f_obs = stacked.reset(), flat.reset()
    history = [np.zeros(d, np.float32)] * (frames - 1) + [f_obs[0]]
    np.testing.assert_array_equal(s_obs[0], np.concatenate(history))  # zero-padded, newest last
    resets = 0
    for _ in range(steps):
        action = rng.uniform(-1, 1, size=(1, 2)).astype(np.float32)
        s_obs, _, s_done, s_info = stacked.step(action)
        f_obs, _, f_done, _ = flat.step(action)
        assert s_done[0] == f_done[0]
        if f_done[0]:
            resets += 1
            # after an auto-reset the stack restarts: zeros, then the first new frame
            history = [np.zeros(d, np.float32)] * (frames - 1) + [f_obs[0]]
            terminal = s_info[0]["terminal_observation"]
            assert terminal.shape == (frames * d,)
            assert set(s_info[0]["behaviour"]) == {"outcome", "at_rest_in_pad", "fuel"}  # survives the VecEnv
        else:
            history = history[1:] + [f_obs[0]]
        np.testing.assert_array_equal(s_obs[0], np.concatenate(history))
    assert resets >= 1  # random LunarLander episodes end within a few hundred steps


def test_build_vec_env_seeds_noise_streams_and_vecnormalize() -> None:
    noise = NoiseConfig("gaussian", 4)
    cfg = JobConfig(env_id=LUNAR, noise=noise, seed=2, n_envs=3, frame_stack=2, normalize=False)
    venv = build_vec_env(cfg)
    assert venv.num_envs == 3 and find_vecnormalize(venv) is None
    obs = venv.reset()[:, -12:]  # newest frame
    pos = noisy_positions(8, noise, 2)
    real = [i for i in range(12) if i not in pos]
    for i in range(3):
        ref = make_env(LUNAR, noise, 2, noise_seed=env_noise_seed(2, i, "train"))
        ref_obs, _ = ref.reset(seed=2 * 1000 + i)
        np.testing.assert_array_equal(obs[i], ref_obs)  # world seed and noise seed both as documented
    assert len({tuple(o) for o in obs[:, real]}) == 3  # three different worlds
    # Rebuilding the job replays it exactly; eval streams differ from training ones.
    np.testing.assert_array_equal(build_vec_env(cfg).reset()[:, -12:], obs)
    eval_obs = build_vec_env(cfg, training=False, n_envs=2).reset()[:, -12:]
    assert eval_obs.shape == (2, 12)
    assert not np.any(eval_obs[:, pos] == obs[:2, pos])
    assert env_seed(2, 0, "eval") == 2500 and env_noise_seed(2, 0, "eval") != env_noise_seed(2, 0, "train")

    ant = JobConfig(env_id=ANT, noise=NoiseConfig("uniform", 10), seed=0, n_envs=2, frame_stack=4, normalize=True,
                    ppo={"gamma": 0.95})
    train = build_vec_env(ant)
    vn = find_vecnormalize(train)
    assert isinstance(vn, VecNormalize) and vn.training and vn.norm_reward and vn.gamma == 0.95
    assert train.observation_space.shape == (4 * 38,)
    train.reset()
    train.step(np.zeros((2, 8), np.float32))
    evaluation = build_vec_env(ant, training=False, n_envs=1)
    evn = find_vecnormalize(evaluation)
    assert isinstance(evn, VecNormalize) and not evn.training and not evn.norm_reward
    assert evaluation.num_envs == 1
    train.close()
    evaluation.close()


# ------------------------------------------------------------------- behaviour


def test_ant_behaviour_forward_distance_and_speed() -> None:
    env = make_env(ANT, NoiseConfig("ramp", 10), seed=0)
    env.action_space.seed(0)
    env.reset(seed=0)
    x0 = float(env.unwrapped.robot.body_real_xyz[0])
    steps, info = 0, {}
    while True:
        _, _, term, trunc, info = env.step(env.action_space.sample())
        steps += 1
        if term or trunc:
            break
        assert "behaviour" not in info
    b = info["behaviour"]
    assert set(b) == {"outcome", "forward_distance", "forward_speed", "moving_share", "fell"}
    assert b["outcome"] == ("fell" if term else "timed_out") and b["fell"] == float(term)
    assert np.isfinite(b["forward_distance"]) and np.isfinite(b["forward_speed"])
    assert steps >= 200  # random actions keep the Ant alive for hundreds of steps
    # The walk target lies 1 km ahead along x, so "forward" is x to within a millimetre.
    assert b["forward_distance"] == pytest.approx(float(env.unwrapped.robot.body_real_xyz[0]) - x0, abs=1e-3)
    assert b["forward_speed"] == pytest.approx(b["forward_distance"] / (steps * 0.0165))
    assert abs(b["forward_distance"]) < 5.0  # a random policy does not walk far
    assert 0.0 <= b["moving_share"] < 0.5
    assert info["episode"]["l"] == steps  # Monitor still sits outermost


def _ant_episode(max_steps: int, action: float, shift: float = 0.0) -> tuple[dict, bool, int]:
    """One Ant episode of constant actions; after the first step its torso is moved ``shift`` m towards the target."""
    env = BehaviourRecorder(gym.make(ANT, render_mode=None, max_episode_steps=max_steps))
    env.reset(seed=0)
    robot = env.unwrapped.robot
    steps = 0
    while True:
        if steps == 1 and shift:
            x, y, z = robot.robot_body.get_position()
            robot.robot_body.reset_position([x + shift, y, z])
        _, _, term, trunc, info = env.step(np.full(8, action, np.float32))
        steps += 1
        if term or trunc:
            return info["behaviour"], term, steps


def test_ant_outcomes_fell_and_timed_out_from_the_env() -> None:
    # A limp Ant (no torque) sinks below its alive height (0.26 m): the env ends the episode early.
    b, terminated, steps = _ant_episode(1000, 0.0)
    assert terminated and steps < 1000 and b["outcome"] == "fell" and b["fell"] == 1.0
    assert abs(b["forward_distance"]) < 0.05 and b["moving_share"] == 0.0
    # The time limit ends an episode before that: timed out, not fallen.
    b, terminated, steps = _ant_episode(10, 0.0)
    assert not terminated and steps == 10 and b["outcome"] == "timed_out" and b["fell"] == 0.0
    # A torso carried 2 m towards the target: 2 m forward, and the step that carried it moved.
    b, _, steps = _ant_episode(5, 0.0, shift=2.0)
    assert b["forward_distance"] == pytest.approx(2.0, abs=0.05)
    assert 1 / steps <= b["moving_share"] <= 2 / steps


def _lunar_episode(env: gym.Env, policy, seed: int) -> tuple[dict, int]:
    obs, _ = env.reset(seed=seed)
    steps = 0
    while True:
        obs, _, term, trunc, info = env.step(policy(obs))
        steps += 1
        if term or trunc:
            return info["behaviour"], steps


def test_lunar_outcomes_from_the_env_and_fuel() -> None:
    env = make_env(LUNAR, NoiseConfig(), seed=0)
    # Gymnasium's own heuristic pilot lands between the flags: the env ends it at rest (+100).
    b, _ = _lunar_episode(env, lambda s: heuristic(env.unwrapped, s), seed=0)
    assert b["outcome"] == "landed" and b["at_rest_in_pad"] == 1.0 and b["fuel"] > 0
    assert env.unwrapped.lander.awake is False
    # Engines off: free fall, crash (-100), no fuel.
    b, _ = _lunar_episode(env, lambda s: np.zeros(2, np.float32), seed=0)
    assert b == {"outcome": "crashed", "at_rest_in_pad": 0.0, "fuel": 0.0}
    # Main engine at a0 = 0.6 burns (0.6 + 1) / 2 = 0.8 per step, side at |a1| = 0.7 burns 0.7.
    b, steps = _lunar_episode(env, lambda s: np.array([0.6, -0.7], np.float32), seed=1)
    assert b["outcome"] == "crashed" and b["fuel"] == pytest.approx(1.5 * steps)
    # Hovering until the time limit: timed out, whatever the pose (the env pays no landing bonus).
    hover = BehaviourRecorder(gym.make(LUNAR, render_mode=None, max_episode_steps=40))
    b, steps = _lunar_episode(hover, lambda s: np.array([0.3, 0.0], np.float32), seed=2)
    assert steps == 40 and b["outcome"] == "timed_out"
    # Random actions, through the noise wrapper: one of the env's outcomes, fuel positive.
    noisy = make_env(LUNAR, NoiseConfig("gaussian", 20), seed=0)
    noisy.action_space.seed(0)
    b, _ = _lunar_episode(noisy, lambda s: noisy.action_space.sample(), seed=3)
    assert b["outcome"] in ("landed", "crashed", "timed_out") and b["fuel"] > 0


def test_behaviour_of_other_envs_is_their_outcome() -> None:
    env = BehaviourRecorder(gym.make("CartPole-v1"))
    env.reset(seed=0)
    while True:
        _, _, term, trunc, info = env.step(0)
        if term or trunc:
            break
    assert info["behaviour"] == {"outcome": "terminated"}


# ------------------------------------------------------------------ validation


def test_validate_env_returns_d_and_rejects_bad_envs() -> None:
    assert validate_env(ANT, NoiseConfig("uniform", 100)) == 28
    assert validate_env(LUNAR, NoiseConfig("ramp", 8, "corrupt")) == 8
    assert validate_env("CartPole-v1", NoiseConfig()) == 4
    cases = [
        ("NoSuchEnv-v0", NoiseConfig(), "NoSuchEnv-v0"),
        ("FrozenLake-v1", NoiseConfig(), "Discrete"),
        ("CarRacing-v3", NoiseConfig(), "(96, 96, 3)"),  # an image observation
        (LUNAR, NoiseConfig("uniform", 9, "corrupt"), "k=9"),
        (ANT, NoiseConfig("gaussian", 29, "corrupt"), "d=28"),
    ]
    for env_id, noise, needle in cases:
        with pytest.raises(ConfigError) as err:
            validate_env(env_id, noise)
        msg = str(err.value)
        assert "\n" not in msg and needle in msg and env_id in msg, msg
    with pytest.raises(ConfigError, match="AntBulletEnv-v0"):
        validate_env("NoSuchEnv-v0", NoiseConfig())
    with pytest.raises(ConfigError, match="LunarLanderContinuous-v3"):
        validate_env("LunarLanderContinuous-v2", NoiseConfig())  # deprecated version
    with pytest.raises(ConfigError, match="k=9"):
        build_vec_env(JobConfig(env_id=LUNAR, noise=NoiseConfig("uniform", 9, "corrupt")))
