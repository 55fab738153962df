"""The actor-only policy (README, reading 5): the extractor in the actor only; the critic reads
the flat stacked observation through the preset's MLP.
"""

from __future__ import annotations

from typing import Any

import torch as th
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import (
    BaseFeaturesExtractor,
    FlattenExtractor,
    MlpExtractor,
)
from stable_baselines3.common.utils import get_device
from torch import nn

from fa_cli.errors import ConfigError

# --------------------------------------------------------------------------- actor-only policy


class SplitMlpExtractor(MlpExtractor):
    """SB3's MlpExtractor with separate input sizes for the policy and the value network.

    :param pi_feature_dim: the actor's features (the attention latent)
    :param vf_feature_dim: the critic's features (the flat observation)
    :param net_arch: as for :class:`MlpExtractor` (a list, or ``dict(pi=..., vf=...)``)
    :param activation_fn: activation class
    :param device: torch device
    """

    def __init__(
        self,
        pi_feature_dim: int,
        vf_feature_dim: int,
        net_arch: list[int] | dict[str, list[int]],
        activation_fn: type[nn.Module],
        device: th.device | str = "auto",
    ) -> None:
        pi_dims = net_arch.get("pi", []) if isinstance(net_arch, dict) else list(net_arch)
        vf_dims = net_arch.get("vf", []) if isinstance(net_arch, dict) else list(net_arch)
        # The parent builds the policy net (and an empty value net); the value net is
        # then built from the critic's own input size, in the same creation order as SB3.
        super().__init__(pi_feature_dim, dict(pi=pi_dims, vf=[]), activation_fn, device)
        layers: list[nn.Module] = []
        last = vf_feature_dim
        for size in vf_dims:
            layers += [nn.Linear(last, size), activation_fn()]
            last = size
        self.value_net = nn.Sequential(*layers).to(get_device(device))
        self.latent_dim_vf = last


class ActorOnlyAttentionPolicy(ActorCriticPolicy):
    """ActorCriticPolicy whose critic reads the flat stacked observation (README, reading 5).

    The actor's extractor is ``features_extractor_class``; the critic's
    (``vf_features_extractor``) is a :class:`FlattenExtractor`, and its MLP is the
    preset's ``net_arch["vf"]`` on the flat observation, exactly as in
    ``MlpPolicy``. The extractors are never shared. Takes every argument of
    :class:`ActorCriticPolicy`; saves and loads with ``PPO.save``/``PPO.load``.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        if kwargs.get("share_features_extractor", False):
            raise ConfigError("ActorOnlyAttentionPolicy never shares its extractor; drop share_features_extractor")
        kwargs["share_features_extractor"] = False
        super().__init__(*args, **kwargs)

    def make_features_extractor(self) -> BaseFeaturesExtractor:
        """The actor's extractor on the first call, the critic's FlattenExtractor on the second.

        ``ActorCriticPolicy.__init__`` (with share_features_extractor=False) calls
        this once for ``features_extractor`` (aliased as ``pi_features_extractor``)
        and then once for ``vf_features_extractor``; the actor's being in place
        marks the second call. ``_build_mlp_extractor`` checks the outcome.
        """
        if "pi_features_extractor" in self._modules:
            return FlattenExtractor(self.observation_space)
        return super().make_features_extractor()

    def _build_mlp_extractor(self) -> None:
        if not isinstance(self.vf_features_extractor, FlattenExtractor):
            raise RuntimeError(
                "ActorOnlyAttentionPolicy: the critic's extractor is not a FlattenExtractor; "
                "stable-baselines3 changed how ActorCriticPolicy builds extractors"
            )
        self.mlp_extractor = SplitMlpExtractor(
            self.pi_features_extractor.features_dim,
            self.vf_features_extractor.features_dim,
            net_arch=self.net_arch,
            activation_fn=self.activation_fn,
            device=self.device,
        )
