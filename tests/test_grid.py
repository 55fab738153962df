"""The paper's whole grid of env stacks builds and steps: both envs x every noise type and width x stacks 1..6."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from fa_cli.config import JobConfig, NoiseConfig
from fa_cli.envs import build_vec_env
from fa_cli.planning.spec import expand_spec

from conftest import REPO

ENVS = {"LunarLanderContinuous-v3": 8, "AntBulletEnv-v0": 28}
NOISES = [NoiseConfig()] + [NoiseConfig(t, k) for t, k in itertools.product(("ramp", "uniform", "gaussian"), (10, 20, 40, 100))]


@pytest.mark.parametrize("env_id", ENVS)
def test_every_noise_width_and_stack_size_builds_and_steps(env_id: str) -> None:
    d = ENVS[env_id]
    for noise, stack in itertools.product(NOISES, range(1, 7)):
        config = JobConfig(env_id=env_id, noise=noise, frame_stack=stack, n_envs=1, normalize=env_id.startswith("Ant"))
        venv = build_vec_env(config)
        obs = venv.reset()
        for _ in range(3):
            obs, _, _, _ = venv.step(np.array([venv.action_space.sample()]))
        assert obs.shape == (1, stack * (d + noise.dims)), (noise, stack)
        assert np.all(np.isfinite(obs))
        venv.close()


def test_paper_spec_covers_the_whole_curriculum() -> None:
    planned = [j.config for j in expand_spec(REPO / "jobs" / "paper.toml")]
    controls = [j for j in planned if j.phase.startswith("control-")]
    assert {j.env_id for j in controls} == {"LunarLanderContinuous-v3"} and all(j.variant for j in controls)
    assert len({j.key for j in controls}) == 54
    jobs = [j for j in planned if not j.phase.startswith("control-")]
    keys = {j.key for j in jobs}
    assert len(keys) == 240 + 6 + 12  # plus ramp as additive noise: 8 of 8 Lunar features, 10 and 20 of Ant's 28
    assert all(not j.variant for j in jobs)
    additive = {(j.env_id, j.arch, j.noise.dims) for j in jobs if j.noise.mode == "corrupt"}
    assert additive == {(e, a, k) for a in ("mlp", "frame_attention")
                        for e, k in (("LunarLanderContinuous-v3", 8), ("AntBulletEnv-v0", 10), ("AntBulletEnv-v0", 20))}
    assert all(j.noise.type == "ramp" and j.noise.label.endswith("-corrupt") for j in jobs if j.noise.mode == "corrupt")
    for env_id in ENVS:
        mine = [j for j in jobs if j.env_id == env_id]
        assert {j.seed for j in mine} == {0, 1, 2}
        assert {j.frame_stack for j in mine if j.noise.type == "none" and j.arch == "mlp"} == set(range(1, 7))
        noisy = {(j.arch, j.noise.type, j.noise.dims) for j in mine if j.noise.type != "none" and j.noise.mode == "append"}
        for arch in ("mlp", "frame_attention"):
            assert {(t, k) for a, t, k in noisy if a == arch} == {(t, k) for t in ("ramp", "uniform", "gaussian") for k in (10, 20, 40, 100)}
        assert {a for a, _, k in noisy if k == 20} == {"mlp", "frame_attention", "feature_attention", "selective_attention", "hard_gated_attention"}
        assert all(j.frame_stack == 4 for j in mine if j.noise.type != "none")
        budget = 4_000_000 if env_id.startswith("Ant") else 1_000_000
        assert all(budget <= j.timesteps < budget + j.rollout_steps for j in mine)
