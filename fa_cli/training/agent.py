"""A job's agent: the PPO built from its config, and one loaded from a checkpoint.

A fresh start and a restore build the same model (:func:`build_model`); a restore then
loads the checkpoint's weights, optimizer state, counters, normalization statistics and RNG
states (:func:`load_model`, :func:`restore_rng`).
"""

from __future__ import annotations

import random
from collections import deque
from typing import Any

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecEnv

from fa_cli.checkpoints.format import PPO_COUNTERS, LoadedCheckpoint
from fa_cli.config import JobConfig
from fa_cli.envs import find_vecnormalize
from fa_cli.nets.registry import clip_each_module, policy_for


def build_model(config: JobConfig, venv: VecEnv) -> PPO:
    """A fresh PPO for the job: preset hyperparameters, the arch's policy, seeded.

    A fresh start and a restore build the same model; a restore then loads the state.
    """
    ppo_kwargs = dict(config.ppo)
    policy, policy_kwargs = policy_for(
        config.arch, ppo_kwargs.pop("policy_kwargs", {}), config.arch_kwargs, config.attention_in, config.frame_stack
    )
    model = PPO(policy, venv, policy_kwargs=policy_kwargs, seed=config.seed, device="cpu", verbose=0, **ppo_kwargs)
    if config.grad_clip == "per_module":
        clip_each_module(model)
    return model


def restore_normalization(venv: VecEnv, saved: Any | None) -> None:
    """Put saved VecNormalize statistics into the matching wrapper of ``venv``."""
    normalizer = find_vecnormalize(venv)
    if normalizer is not None and saved is not None:
        normalizer.obs_rms = saved.obs_rms
        normalizer.ret_rms = saved.ret_rms


def load_model(checkpoint: LoadedCheckpoint, venv: VecEnv, config: JobConfig) -> PPO:
    """The job's PPO rebuilt from its config, bound to ``venv``, with the checkpoint's
    weights, optimizer state and counters (and the normalization statistics restored).

    Like SB3's ``PPO.load``, building reseeds the global RNGs and the env with the
    job's seed; :func:`restore_rng` puts the saved RNG states back afterwards.
    """
    restore_normalization(venv, checkpoint.vecnormalize)
    model = build_model(config, venv)
    model.set_parameters(checkpoint.parameters, exact_match=True, device="cpu")
    for name, value in checkpoint.state.get("ppo", {}).items():
        if name in PPO_COUNTERS:
            setattr(model, name, value)
    model.num_timesteps = checkpoint.step
    episodes = checkpoint.state.get("ep_info_buffer")
    if isinstance(episodes, dict):  # learn(reset_num_timesteps=False) keeps a buffer that is there
        r, lengths, t = (list(episodes.get(k, [])) for k in ("r", "l", "t"))
        window = [{"r": float(a), "l": int(b), "t": float(c)} for a, b, c in zip(r, lengths, t, strict=False)]
        model.ep_info_buffer = deque(window, maxlen=model._stats_window_size)
        model.ep_success_buffer = deque(maxlen=model._stats_window_size)
    return model


def restore_rng(checkpoint: LoadedCheckpoint) -> None:
    """Set Python's, NumPy's and torch's global RNGs to the checkpoint's states."""
    random.setstate(checkpoint.rng["python"])
    np.random.set_state(checkpoint.rng["numpy"])
    torch.set_rng_state(checkpoint.rng["torch"])
