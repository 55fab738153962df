"""Deterministic evaluation of a job's policy: returns, behaviour and what its attention looked at.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecEnv, sync_envs_normalization

from fa_cli import records
from fa_cli.config import JobConfig
from fa_cli.nets.registry import actor_attention


class AttentionMeter:
    """Sums an attention arch's weights over the eval steps: the mass real-feature and
    noisy queries put on noisy keys, and the entropy of attention rows, per head.

    :param noisy: the noisy tokens' positions (empty on clean observations)
    """

    def __init__(self, noisy: list[int]):
        self.noisy = noisy
        self.samples = 0
        self.matrix: torch.Tensor | None = None  # head-averaged, summed over samples
        self.entropy: torch.Tensor | None = None  # per head, summed over samples (mean over rows)
        self.mass: torch.Tensor | None = None  # per head x [real queries, noisy queries], summed over samples

    def add(self, weights: torch.Tensor) -> None:
        """:param weights: one forward's attention, (batch, heads, d, d), rows summing to 1"""
        weights = weights.detach().double()
        tokens = weights.shape[-1]
        plogp = torch.where(weights > 0, weights * weights.clamp_min(1e-300).log(), torch.zeros_like(weights))
        entropy = -plogp.sum(-1).mean(-1).sum(0)
        matrix = weights.mean(1).sum(0)
        self.matrix = matrix if self.matrix is None else self.matrix + matrix
        self.entropy = entropy if self.entropy is None else self.entropy + entropy
        if self.noisy and max(self.noisy) < tokens:
            is_noisy = torch.zeros(tokens, dtype=torch.bool)
            is_noisy[self.noisy] = True
            on_noisy = weights[..., is_noisy].sum(-1)  # (batch, heads, queries)
            real = on_noisy[..., ~is_noisy].mean(-1).sum(0) if (~is_noisy).any() else torch.zeros(weights.shape[1])
            mass = torch.stack([real, on_noisy[..., is_noisy].mean(-1).sum(0)], dim=-1)
            self.mass = mass if self.mass is None else self.mass + mass
        self.samples += weights.shape[0]

    def summary(self, *, keep_matrix: bool) -> dict[str, Any] | None:
        if not self.samples or self.matrix is None or self.entropy is None:
            return None
        n = self.samples
        return records.attention_summary(
            (self.mass / n).tolist() if self.mass is not None else None,
            (self.entropy / n).tolist(),
            tokens=self.matrix.shape[0],
            noisy=self.noisy,
            matrix=(self.matrix / n).tolist() if keep_matrix else None,
        )


def behaviour_summary(behaviours: list[dict[str, Any]]) -> dict[str, Any]:
    """An eval row's behaviour from its episodes' ``info["behaviour"]`` (:class:`fa_cli.envs.BehaviourRecorder`):
    ``episodes`` (each episode's dict, in the order of ``returns``), ``outcomes`` (how many
    episodes ended each way) and ``behaviour`` (each numeric key's mean over the episodes)."""
    numbers = sorted({k for b in behaviours for k, v in b.items() if isinstance(v, (int, float))})
    outcomes: dict[str, int] = {}
    for b in behaviours:
        if "outcome" in b:
            outcomes[b["outcome"]] = outcomes.get(b["outcome"], 0) + 1
    return {
        "episodes": behaviours,
        "outcomes": outcomes,
        "behaviour": {k: float(np.mean([b[k] for b in behaviours if k in b])) for k in numbers},
    }


def evaluate(
    model: PPO, train_env: VecEnv, eval_env: VecEnv, config: JobConfig, noisy: list[int], *, keep_matrix: bool = True
) -> dict[str, Any]:
    """Deterministic evaluation on the eval env with the training statistics frozen.

    Returns the eval metric row (:mod:`fa_cli.records`): mean return in ``value``;
    per-episode returns, lengths, mean behaviour and, for attention archs, the
    attention summary (shares on noisy keys by query group, row entropy, per head)
    in ``data``; the mean attention matrix only with ``keep_matrix``.
    """
    sync_envs_normalization(train_env, eval_env)
    behaviours: list[dict[str, Any]] = []
    actions: list[np.ndarray] = []
    meter = AttentionMeter(noisy)

    def collect(local: dict[str, Any], _globals: dict[str, Any]) -> None:
        info, done = local["info"], local["done"]
        actions.append(np.asarray(local["actions"][local["i"]], dtype=np.float64))  # envs still counting only
        if done and "episode" in info:
            behaviours.append(info.get("behaviour", {}))
        if local["i"] == 0:  # once per vectorized step: the batch's attention
            weights = actor_attention(model.policy)
            if weights is not None:
                meter.add(weights)

    returns, lengths = evaluate_policy(
        model, eval_env, n_eval_episodes=config.eval_episodes, deterministic=True, return_episode_rewards=True, callback=collect
    )
    data: dict[str, Any] = {"returns": [float(r) for r in returns], "lengths": [int(n) for n in lengths]}
    data.update(behaviour_summary(behaviours))
    if actions:
        # How much the deterministic actions vary over the eval steps, averaged over action
        # dimensions: near 0 for a policy that has collapsed to one action.
        data["action_std"] = float(np.mean(np.std(np.stack(actions), axis=0)))
    attention = meter.summary(keep_matrix=keep_matrix)
    if attention is not None:
        data["attention"] = attention
    return {"kind": records.EVAL, "value": float(np.mean(returns)), "data": data}
