"""From a job's config to SB3: the extractors by arch, and the policy and kwargs ``PPO`` takes.

:data:`EXTRACTORS` is read-only: :mod:`fa_cli.architectures` names each arch's class by import
path (torch-free), and importing this module checks that each is one of fa's extractors.
:func:`policy_for` turns a job's arch, ``policy_kwargs`` and ``arch_kwargs`` into what SB3's
``PPO`` takes.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

import torch as th
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import (
    BaseFeaturesExtractor,
)
from torch import nn

from fa_cli.architectures import ACTIVATIONS as ACTIVATION_PATHS
from fa_cli.architectures import (
    ARCHITECTURES,
    EXTRACTOR_POLICY_KWARGS,
    check_arch_kwargs,
    import_path,
)
from fa_cli.config import ATTENTION_IN
from fa_cli.errors import ConfigError
from fa_cli.nets import frame_attention, variants
from fa_cli.nets.policies import ActorOnlyAttentionPolicy


def _registered_extractors() -> dict[str, type[BaseFeaturesExtractor]]:
    """Arch name -> extractor class, for every arch of :mod:`fa_cli.architectures` that has one.

    The registry names the classes by import path (so that it needs no torch); each must be
    one of the extractors of :mod:`fa_cli.nets.frame_attention` or :mod:`fa_cli.nets.variants`,
    or importing this module fails at once.
    """
    extractors = {}
    for arch in ARCHITECTURES.values():
        if arch.extractor is None:
            continue
        module, _, name = arch.extractor.partition(":")
        cls = getattr(EXTRACTOR_MODULES.get(module), name, None)
        if not (isinstance(cls, type) and issubclass(cls, BaseFeaturesExtractor)):
            raise ImportError(
                f"fa_cli.architectures names {arch.extractor} for {arch.name!r}, not an extractor of "
                f"{' or '.join(EXTRACTOR_MODULES)}"
            )
        extractors[arch.name] = cls
    return extractors


# Where the extractors live; the registry's import paths must name one of these modules.
EXTRACTOR_MODULES = {module.__name__: module for module in (frame_attention, variants)}
# Read-only: a benchmark that builds an arch with another class passes it to SB3 itself.
EXTRACTORS: Mapping[str, type[BaseFeaturesExtractor]] = MappingProxyType(_registered_extractors())


# --------------------------------------------------------------------------- from a job's config to SB3

# Each arch's documented extractor kwargs (fa_cli.architectures); mlp has none.
ARCH_DEFAULTS: dict[str, dict[str, int]] = {name: dict(arch.defaults) for name, arch in ARCHITECTURES.items()}


ACTIVATIONS: dict[str, type[nn.Module]] = {name: import_path(path) for name, path in ACTIVATION_PATHS.items()}


def validate_arch_kwargs(arch: str, arch_kwargs: dict[str, Any]) -> dict[str, Any]:
    """Check an arch's hyperparameters; return them merged over :data:`ARCH_DEFAULTS`.

    :param arch: one of :data:`fa_cli.architectures.ARCHS`
    :param arch_kwargs: overrides of the arch's defaults
    :raises ConfigError: unknown arch or key, a size that is not a positive
        integer, or ``d_model`` not divisible by ``heads``
    """
    return check_arch_kwargs(arch, arch_kwargs)  # torch-free, so that fa plan checks the same


def resolve_activation(value: str | type[nn.Module]) -> type[nn.Module]:
    """The torch activation class for a name such as ``"relu"`` (a class passes through).

    :raises ConfigError: for an unknown name
    """
    if isinstance(value, type) and issubclass(value, nn.Module):
        return value
    if isinstance(value, str) and value.lower() in ACTIVATIONS:
        return ACTIVATIONS[value.lower()]
    raise ConfigError(f"unknown activation_fn {value!r}; allowed: {', '.join(ACTIVATIONS)}")


def _use_fused_adam(kwargs: dict[str, Any]) -> None:
    """Ask for torch's fused Adam in ``kwargs["optimizer_kwargs"]`` (in place), unless told otherwise.

    The same algorithm as SB3's default Adam (the same per-element update, SB3's
    ``eps=1e-5`` kept), in one kernel over all parameter tensors instead of a
    loop of several ops per tensor: measured ~10% off a PPO minibatch here for
    ``mlp`` and for the attention archs alike, so comparisons stay fair. SB3
    sets ``eps=1e-5`` only when no optimizer_kwargs are given, so that default
    is written out here; optimizer_kwargs from the spec are kept as they are
    (``fused`` added unless set), and a spec's own ``optimizer_class`` is left alone.
    """
    if "optimizer_class" in kwargs:
        return
    optimizer_kwargs = kwargs.setdefault("optimizer_kwargs", {"eps": 1e-5})
    optimizer_kwargs.setdefault("fused", True)


def policy_for(
    arch: str,
    policy_kwargs: dict[str, Any],
    arch_kwargs: dict[str, Any],
    attention_in: str,
    frame_stack: int,
) -> tuple[type[ActorCriticPolicy] | str, dict[str, Any]]:
    """The policy and ``policy_kwargs`` for SB3's ``PPO`` for one job.

    ``mlp`` gives ``"MlpPolicy"``. An attention arch gives its extractor with
    ``arch_kwargs`` merged over :data:`ARCH_DEFAULTS` and:
    ``attention_in="actor"`` -> :class:`ActorOnlyAttentionPolicy` (the critic reads
    the flat observation); ``"both"`` -> ``ActorCriticPolicy`` with an attention
    extractor of its own for the critic (``share_features_extractor=False``).
    ``net_arch`` and every other key of ``policy_kwargs`` pass through;
    ``activation_fn`` given by name becomes the torch class. Every arch, ``mlp``
    included, gets torch's fused Adam (see :func:`_use_fused_adam`).

    :param arch: one of :data:`fa_cli.architectures.ARCHS`
    :param policy_kwargs: the preset's (JSON-able) policy_kwargs; not modified
    :param arch_kwargs: overrides of the arch's hyperparameters
    :param attention_in: ``actor`` or ``both`` (ignored for ``mlp``)
    :param frame_stack: F, the VecFrameStack size
    :raises ConfigError: unknown arch, arch_kwargs key, activation or attention_in
    """
    merged = validate_arch_kwargs(arch, arch_kwargs)
    kwargs = copy.deepcopy(policy_kwargs)
    if "activation_fn" in kwargs:
        kwargs["activation_fn"] = resolve_activation(kwargs["activation_fn"])
    _use_fused_adam(kwargs)
    if arch == "mlp":
        return "MlpPolicy", kwargs
    if attention_in not in ATTENTION_IN:
        raise ConfigError(f"unknown attention_in {attention_in!r}; allowed: {', '.join(ATTENTION_IN)}")
    for key in EXTRACTOR_POLICY_KWARGS:
        if key in kwargs:
            raise ConfigError(f"policy_kwargs.{key} is set by arch {arch!r}; remove it from the spec")
    kwargs["features_extractor_class"] = EXTRACTORS[arch]
    kwargs["features_extractor_kwargs"] = {"frame_stack": frame_stack, **merged}
    if attention_in == "actor":
        return ActorOnlyAttentionPolicy, kwargs
    kwargs["share_features_extractor"] = False
    return ActorCriticPolicy, kwargs


# Which module of an SB3 actor-critic policy a parameter belongs to, by its name's first part.
GRADIENT_MODULES = {
    "features_extractor": "extractor", "pi_features_extractor": "extractor", "vf_features_extractor": "extractor",
    "mlp_extractor.value_net": "critic", "value_net": "critic",
}


def gradient_module(name: str) -> str:
    """``extractor``, ``actor`` or ``critic`` for a policy parameter's name."""
    for prefix, module in GRADIENT_MODULES.items():
        if name == prefix or name.startswith(prefix + "."):
            return module
    return "actor"  # mlp_extractor.policy_net, action_net, log_std


def clip_each_module(model: Any) -> None:
    """Clip the extractor's, the actor's and the critic's gradient each at ``max_grad_norm``
    on its own, instead of SB3's one clip of the whole policy (``grad_clip = "per_module"``).

    A control, not SB3's PPO: under the global clip a large critic gradient scales every
    module's step down together. SB3's own clip is disabled (``max_grad_norm`` = inf, where
    ``clip_grad_norm_`` changes nothing) and a step pre-hook of the policy's optimizer clips
    the modules just before each Adam step. ``model.fa_per_module_clip`` keeps the norm.

    :param model: a freshly built ``PPO``
    """
    max_norm = float(model.max_grad_norm)
    groups: dict[str, list[th.Tensor]] = {}
    for name, parameter in model.policy.named_parameters():
        if parameter.requires_grad:
            groups.setdefault(gradient_module(name), []).append(parameter)

    def clip(optimizer: th.optim.Optimizer, args: Any, kwargs: Any) -> None:
        for parameters in groups.values():
            th.nn.utils.clip_grad_norm_(parameters, max_norm)

    model.policy.optimizer.register_step_pre_hook(clip)
    model.max_grad_norm = math.inf
    model.fa_per_module_clip = max_norm


def actor_attention(policy: Any) -> th.Tensor | None:
    """The actor extractor's last attention weights (B x heads x T x T), or None.

    :param policy: an SB3 policy, or a model with a ``.policy`` (e.g. ``PPO``)
    """
    policy = getattr(policy, "policy", policy)
    extractor = getattr(policy, "pi_features_extractor", None)
    if extractor is None:
        extractor = getattr(policy, "features_extractor", None)
    return getattr(extractor, "last_attention", None)


__all__ = ["ACTIVATIONS", "ARCH_DEFAULTS", "EXTRACTORS", "GRADIENT_MODULES", "actor_attention", "clip_each_module", "gradient_module",
           "policy_for", "resolve_activation", "validate_arch_kwargs"]
