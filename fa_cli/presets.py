"""Per-env training presets, as data.

Sources: the SB3 RL Zoo's ``hyperparams/ppo.yml`` for the PPO hyperparameters,
``n_envs`` and normalization; the paper (section IV.C) for the budgets. A spec
can override any of these per phase. Any other gymnasium id gets SB3's PPO
defaults with one env and no normalization.
"""

from __future__ import annotations

import copy
from typing import Any

from fa_cli.architectures import ARCH_COST  # ARCH_COST re-exported: the tests read it here

ANT = "AntBulletEnv-v0"
LUNAR = "LunarLanderContinuous-v3"

PRESETS: dict[str, dict[str, Any]] = {
    LUNAR: {
        "source": "rl-baselines3-zoo hyperparams/ppo.yml (LunarLanderContinuous); budget from the paper",
        "timesteps": 1_000_000,
        "n_envs": 16,
        "normalize": False,
        "ppo": {
            "n_steps": 1024,
            "batch_size": 64,
            "gae_lambda": 0.98,
            "gamma": 0.999,
            "n_epochs": 4,
            "ent_coef": 0.01,
            # MlpPolicy's own default, written out so attention archs share it.
            "policy_kwargs": {"net_arch": {"pi": [64, 64], "vf": [64, 64]}, "activation_fn": "tanh"},
        },
    },
    ANT: {
        "source": "rl-baselines3-zoo hyperparams/ppo.yml (AntBulletEnv-v0); budget from the paper",
        "timesteps": 4_000_000,
        "n_envs": 16,
        "normalize": True,
        "ppo": {
            "batch_size": 128,
            "n_steps": 512,
            "gamma": 0.99,
            "gae_lambda": 0.9,
            "n_epochs": 20,
            "ent_coef": 0.0,
            "use_sde": True,
            "sde_sample_freq": 4,
            "max_grad_norm": 0.5,
            "vf_coef": 0.5,
            "learning_rate": 3e-5,
            "clip_range": 0.4,
            "policy_kwargs": {
                "log_std_init": -1,
                "ortho_init": False,
                "activation_fn": "relu",
                "net_arch": {"pi": [256, 256], "vf": [256, 256]},
            },
        },
    },
}

DEFAULT_PRESET: dict[str, Any] = {
    "source": "SB3 PPO defaults (env without a preset)",
    "timesteps": 1_000_000,
    "n_envs": 1,
    "normalize": False,
    "ppo": {},
}

# Single-core training throughput of vanilla PPO (mlp) with the preset, steps/s, measured on
# this project's 2-core machine (BENCHMARKS.md, section 2). Used only for CPU-hour estimates,
# with each arch's time per step relative to mlp (its cost, fa_cli.architectures).
TRAIN_STEPS_PER_SECOND: dict[str, float] = {ANT: 930.0, LUNAR: 6000.0}
DEFAULT_STEPS_PER_SECOND = 1000.0


# Observation sizes of the two paper envs, so that planning and validation need not build a
# pybullet world (and the cost model knows a frame's tokens).
OBS_DIMS: dict[str, int] = {ANT: 28, LUNAR: 8}


def frame_tokens(env_id: str, appended: int) -> int | None:
    """Features one frame holds: the env's own and ``appended`` noisy ones; None for an env of unknown size."""
    own = OBS_DIMS.get(env_id)
    return None if own is None else own + appended


def preset_for(env_id: str) -> dict[str, Any]:
    """A deep copy of the env's preset (so callers may modify it)."""
    return copy.deepcopy(PRESETS.get(env_id, DEFAULT_PRESET))


__all__ = ["ANT", "ARCH_COST", "DEFAULT_PRESET", "DEFAULT_STEPS_PER_SECOND", "LUNAR", "OBS_DIMS", "PRESETS",
           "TRAIN_STEPS_PER_SECOND", "frame_tokens", "preset_for"]
