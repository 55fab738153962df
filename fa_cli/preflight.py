"""Plan-time proof that a job will build: a spec that plans is a spec that trains.

:func:`check_ppo` checks a job's ``ppo`` table against SB3's own ``PPO.__init__``
signature and annotations (and those of ``ActorCriticPolicy`` for
``policy_kwargs`` and of torch's ``Adam`` for ``optimizer_kwargs``), plus the
ranges SB3 leaves to fail at training time. :func:`check_build` then builds each
distinct policy once, on an observation space of the job's width, with SB3's own
``PPO.__init__`` on a stand-in env (so SB3's own assertions run) and one forward
pass; the sizes that bound its cost (observation width, rollout buffer, weights)
are checked first, against the limits in :mod:`fa_cli.config`.

Every error is a :class:`~fa_cli.config.ConfigError` whose message starts with the
key (``key 'ppo.n_steps' ...``); :mod:`fa_cli.spec` adds the file and phase.
"""

from __future__ import annotations

import inspect
import json
import math
import types
import typing
import warnings
from collections.abc import Callable
from typing import Any

from fa_cli.config import (
    MAX_ATTENTION_VALUES,
    MAX_EPOCHS,
    MAX_PARAMETERS,
    MAX_ROLLOUT_STEPS,
    MAX_ROLLOUT_VALUES,
    ConfigError,
    JobConfig,
)

# Keys of PPO.__init__ that fa sets itself for every job, with what to do instead.
FA_SETS_PPO = {
    "policy": "fa picks it from 'arch'",
    "env": "fa builds it from 'env', 'noise' and 'frame_stack'",
    "seed": "fa seeds each job from 'seeds'",
    "device": "fa trains on the CPU",
    "verbose": "fa reports progress itself",
    "_init_setup_model": "fa builds the model itself",
    "rollout_buffer_kwargs": "fa uses SB3's own rollout buffer, which SB3 configures itself",
}
# Keys of ActorCriticPolicy.__init__ that come from elsewhere.
FA_SETS_POLICY = {
    "observation_space": "it comes from the env",
    "action_space": "it comes from the env",
    "lr_schedule": "set ppo.learning_rate",
    "use_sde": "set ppo.use_sde",
    "features_extractor_class": "fa sets it from 'arch'",
    "features_extractor_kwargs": "set 'arch_kwargs'",
}

# Ranges SB3 does not check when the model is built (these fail in learn(), or never
# learn): key -> (low, high, low is exclusive). None: unbounded on that side.
PPO_RANGES: dict[str, tuple[float | None, float | None, bool]] = {
    "learning_rate": (0.0, None, False),
    "n_steps": (1, MAX_ROLLOUT_STEPS, False),
    "batch_size": (1, MAX_ROLLOUT_STEPS, False),
    "n_epochs": (1, MAX_EPOCHS, False),
    "gamma": (0.0, 1.0, False),
    "gae_lambda": (0.0, 1.0, False),
    "clip_range": (0.0, None, True),
    "clip_range_vf": (0.0, None, True),
    "vf_coef": (0.0, None, False),
    "max_grad_norm": (0.0, None, True),
    "sde_sample_freq": (-1, MAX_ROLLOUT_STEPS, False),
    "target_kl": (0.0, None, True),
    "stats_window_size": (1, 1_000_000, False),
}
ADAM_RANGES: dict[str, tuple[float | None, float | None, bool]] = {
    "lr": (0.0, None, False),
    "eps": (0.0, None, False),
    "weight_decay": (0.0, None, False),
}


# --- values against annotations ------------------------------------------------------------


def _matches(annotation: Any, value: Any) -> bool:
    """Whether a TOML value fits a Python annotation (of the kinds SB3 and torch use)."""
    if annotation is inspect.Parameter.empty or annotation is Any:
        return True
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        return any(_matches(arg, value) for arg in typing.get_args(annotation))
    if annotation is bool:
        return isinstance(value, bool)
    if annotation is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if annotation is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if annotation is str:
        return isinstance(value, str)
    if annotation is dict or origin is dict:
        return isinstance(value, dict)
    if origin is list:
        (item,) = typing.get_args(annotation) or (Any,)
        return isinstance(value, list) and all(_matches(item, v) for v in value)
    if origin is tuple:
        items = typing.get_args(annotation)
        if len(items) == 2 and items[1] is Ellipsis:
            return isinstance(value, list) and all(_matches(items[0], v) for v in value)
        return isinstance(value, list) and len(value) == len(items) and all(map(_matches, items, value))
    return False  # None, a class, a callable, a tensor: nothing a spec can write


def _describe(annotation: Any) -> str:
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        kinds = [_describe(arg) for arg in typing.get_args(annotation)]
        return " or ".join(dict.fromkeys(k for k in kinds if k))
    if annotation is bool:
        return "true or false"
    if annotation is int:
        return "an integer"
    if annotation is float:
        return "a number"
    if annotation is str:
        return "a string"
    if annotation is dict or origin is dict:
        return "a table"
    if origin is list:
        (item,) = typing.get_args(annotation) or (Any,)
        return f"a list of {_describe(item).removeprefix('an ').removeprefix('a ')}s"
    if origin is tuple:
        return f"a list of {len(typing.get_args(annotation))} numbers"
    return ""


def _writable(annotation: Any) -> bool:
    """Whether a spec can give any value at all for this annotation."""
    return bool(_describe(annotation))


def _check_range(key: str, value: Any, bounds: tuple[float | None, float | None, bool]) -> None:
    low, high, exclusive = bounds
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"key {key!r} is {value}; give a finite number")
    if low is not None and (value < low or (exclusive and value == low)):
        sign = ">" if exclusive else ">="
        raise ConfigError(f"key {key!r} must be {sign} {low} (got {value!r})")
    if high is not None and value > high:
        raise ConfigError(f"key {key!r} must be <= {high:,} (got {value:,})")


def _check_kwargs(
    prefix: str,
    given: dict[str, Any],
    signature: inspect.Signature,
    fa_sets: dict[str, str],
    ranges: dict[str, tuple[float | None, float | None, bool]],
    special: dict[str, Callable[[str, Any], None]] | None = None,
) -> None:
    """Each key of ``given`` is a parameter of ``signature`` that a spec may set, of its type and range."""
    params = {name: p for name, p in signature.parameters.items() if name not in ("self", "params")}
    params = {name: p for name, p in params.items() if p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)}
    settable = [name for name in params if name not in fa_sets and _writable(params[name].annotation)]
    for name, value in given.items():
        key = f"{prefix}.{name}"
        if name in fa_sets:
            raise ConfigError(f"key {key!r} cannot be set in a spec: {fa_sets[name]}")
        if name not in params:
            raise ConfigError(f"unknown key {key!r}; allowed: {', '.join(settable)}")
        if special and name in special:
            special[name](key, value)
            continue
        annotation = params[name].annotation
        if not _writable(annotation):
            raise ConfigError(f"key {key!r} takes {annotation} (a Python object), which a spec cannot give")
        if not _matches(annotation, value):
            raise ConfigError(f"key {key!r} has {value!r}; expected {_describe(annotation)}")
        if name in ranges:
            _check_range(key, value, ranges[name])
        if isinstance(value, list):
            for item in value:
                if isinstance(item, float) and not math.isfinite(item):
                    raise ConfigError(f"key {key!r} has {item}; give finite numbers")


# --- the ppo table ------------------------------------------------------------------------------


def _check_net_arch(key: str, value: Any) -> None:
    expected = "a list of layer sizes, or a table {pi = [...], vf = [...]}"
    if isinstance(value, dict):
        unknown = set(value) - {"pi", "vf"}
        if unknown:
            raise ConfigError(f"unknown key '{key}.{sorted(unknown)[0]}'; allowed: pi, vf")
        layers = list(value.items())
    elif isinstance(value, list):
        layers = [("", value)]
    else:
        raise ConfigError(f"key {key!r} has {value!r}; expected {expected}")
    for name, sizes in layers:
        where = f"{key}.{name}" if name else key
        if not isinstance(sizes, list):
            raise ConfigError(f"key {where!r} has {sizes!r}; expected {expected}")
        for size in sizes:
            if not isinstance(size, int) or isinstance(size, bool) or size < 1:
                raise ConfigError(f"key {where!r} has {size!r}; layer sizes are integers >= 1")


def _check_activation(key: str, value: Any) -> None:
    from fa_cli.nets import ACTIVATIONS

    if not isinstance(value, str) or value.lower() not in ACTIVATIONS:
        raise ConfigError(f"key {key!r} has {value!r}; allowed: {', '.join(ACTIVATIONS)}")


def _check_betas(key: str, value: Any) -> None:
    ok = isinstance(value, list) and len(value) == 2
    ok = ok and all(isinstance(b, int | float) and not isinstance(b, bool) and 0.0 <= b < 1.0 for b in value)
    if not ok:
        raise ConfigError(f"key {key!r} has {value!r}; expected two numbers in [0, 1), e.g. [0.9, 0.999]")


def _check_optimizer_kwargs(key: str, value: Any) -> None:
    import torch

    if not isinstance(value, dict):
        raise ConfigError(f"key {key!r} has {value!r}; expected a table of torch.optim.Adam keywords")
    _check_kwargs(key, value, _signature(torch.optim.Adam.__init__), {}, ADAM_RANGES, {"betas": _check_betas})


def _check_policy_kwargs(key: str, value: Any) -> None:
    from stable_baselines3.common.policies import ActorCriticPolicy

    if not isinstance(value, dict):
        raise ConfigError(f"key {key!r} has {value!r}; expected a table of SB3 policy keywords")
    special = {"net_arch": _check_net_arch, "activation_fn": _check_activation, "optimizer_kwargs": _check_optimizer_kwargs}
    _check_kwargs(key, value, _signature(ActorCriticPolicy.__init__), FA_SETS_POLICY, {}, special)


_SIGNATURES: dict[Any, inspect.Signature] = {}


def _signature(func: Any) -> inspect.Signature:
    if func not in _SIGNATURES:
        _SIGNATURES[func] = inspect.signature(func)
    return _SIGNATURES[func]


def check_ppo(ppo: dict[str, Any], n_envs: int) -> None:
    """Check a job's resolved ``ppo`` table (preset plus overrides) before anything uses it.

    :param ppo: keyword arguments for SB3's ``PPO``
    :param n_envs: the job's parallel envs (a rollout is ``n_steps x n_envs`` steps)
    :raises ConfigError: an unknown key, one fa sets itself, a wrong type or a value out of range
    """
    from stable_baselines3 import PPO

    _check_kwargs("ppo", ppo, _signature(PPO.__init__), FA_SETS_PPO, PPO_RANGES, {"policy_kwargs": _check_policy_kwargs})
    rollout = ppo.get("n_steps", 2048) * n_envs
    if rollout > MAX_ROLLOUT_STEPS:
        raise ConfigError(
            f"key 'ppo.n_steps' gives rollouts of {ppo.get('n_steps', 2048):,} x {n_envs} envs = {rollout:,} steps; "
            f"fa's limit is {MAX_ROLLOUT_STEPS:,} (MAX_ROLLOUT_STEPS in fa_cli/config.py)"
        )


# --- building each distinct policy once -----------------------------------------------------


class _NoOptimizer:
    """Stands in for Adam in the trial build: creating a torch optimizer imports torch._dynamo
    (1.5 s); the spec's optimizer_kwargs, if any, are tried on the real Adam instead."""

    def __init__(self, params: Any, **kwargs: Any) -> None:
        self.param_groups: list[dict[str, Any]] = []


def _stand_in_env(n_envs: int, observation_space: Any, action_space: Any) -> Any:
    from stable_baselines3.common.vec_env import VecEnv

    class StandIn(VecEnv):
        """Has the job's spaces and env count; never steps."""

        def reset(self) -> Any:
            raise NotImplementedError

        def step_async(self, actions: Any) -> None:
            raise NotImplementedError

        def step_wait(self) -> Any:
            raise NotImplementedError

        def close(self) -> None:
            pass

        def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
            return [None] * self.num_envs

        def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
            pass

        def env_method(self, method_name: str, *args: Any, indices: Any = None, **kwargs: Any) -> list[Any]:
            return [None] * self.num_envs

        def env_is_wrapped(self, wrapper_class: Any, indices: Any = None) -> list[bool]:
            return [False] * self.num_envs

    return StandIn(n_envs, observation_space, action_space)


def _action_dim(actions: Any) -> int:
    import gymnasium as gym

    if isinstance(actions, gym.spaces.Discrete):
        return int(actions.n)
    if isinstance(actions, gym.spaces.MultiDiscrete):
        return int(actions.nvec.sum())
    return int(math.prod(actions.shape or (1,)))


def _mlp_weights(in_dim: int, sizes: list[int]) -> tuple[int, int]:
    weights, last = 0, in_dim
    for size in sizes:
        weights += (last + 1) * size
        last = size
    return weights, last


def _estimated_weights(config: JobConfig, width: int, policy_kwargs: dict[str, Any], arch_kwargs: dict[str, Any],
                       action_dim: int) -> int:
    """Weights of the job's policy, counted before anything is allocated.

    The actor and critic MLPs are counted exactly. An attention extractor is counted
    exactly on torch's meta device (no memory) only when a loose bound (ten tensors,
    each at most the product of the three largest sizes) could exceed the limit: meta
    tensors import torch._dynamo (1.5 s), which an ordinary spec should not pay.
    Otherwise the extractor is left to the trial build, which counts it.
    """
    net_arch = policy_kwargs.get("net_arch", {"pi": [64, 64], "vf": [64, 64]})
    pi = net_arch.get("pi", []) if isinstance(net_arch, dict) else net_arch
    vf = net_arch.get("vf", []) if isinstance(net_arch, dict) else net_arch
    pi_in = vf_in = width
    extractor = 0
    if config.arch != "mlp":
        pi_in = arch_kwargs["features_dim"]
        if config.attention_in == "both":
            vf_in = pi_in
        top = sorted([config.frame_stack, width // config.frame_stack, *arch_kwargs.values()])[-3:]
        if 10 * math.prod(top) > MAX_PARAMETERS:
            extractor = _meta_weights(config, width, arch_kwargs) * (2 if config.attention_in == "both" else 1)
    pi_weights, pi_last = _mlp_weights(pi_in, pi)
    vf_weights, vf_last = _mlp_weights(vf_in, vf)
    return extractor + pi_weights + vf_weights + (pi_last + 1) * action_dim + (vf_last + 1) + action_dim


def _meta_weights(config: JobConfig, width: int, arch_kwargs: dict[str, Any]) -> int:
    import gymnasium as gym
    import numpy as np
    import torch

    from fa_cli.nets import EXTRACTORS

    space = gym.spaces.Box(-np.inf, np.inf, (width,), np.float32)
    try:
        with torch.device("meta"):
            module = EXTRACTORS[config.arch](space, frame_stack=config.frame_stack, **arch_kwargs)
    except RuntimeError:  # "Storage size calculation overflowed": more than any memory holds
        raise ConfigError(
            f"the policy's attention extractor would be too large to exist; fa's limit is {MAX_PARAMETERS:,} "
            "weights (MAX_PARAMETERS in fa_cli/config.py): use smaller arch_kwargs"
        ) from None
    return sum(p.numel() for p in module.parameters())


def _too_many_weights(weights: int) -> ConfigError:
    return ConfigError(
        f"the policy would have about {weights:,} weights; fa's limit is {MAX_PARAMETERS:,} "
        "(MAX_PARAMETERS in fa_cli/config.py): use smaller ppo.policy_kwargs.net_arch or arch_kwargs"
    )


# The trial forward pass (one observation) is skipped above this many attention scores
# (64 MiB), which only a run near MAX_ATTENTION_VALUES reaches.
_TRIAL_SCORES = 2**24
_BUILT: dict[str, None] = {}  # what has been built in this process (a spec's jobs share a few)


def check_build(config: JobConfig, width: int) -> None:
    """Build the job's policy once per distinct architecture, on an observation of ``width`` values.

    :param config: the job (its ppo table already passed :func:`check_ppo`)
    :param width: values in one stacked observation, ``frame_stack x (d + appended noise)``
    :raises ConfigError: the rollout buffer or the policy over fa's limits, or anything SB3,
        torch or fa's extractors raise while building the model and running one forward pass
    """
    from fa_cli.envs import action_space
    from fa_cli.nets import validate_arch_kwargs

    rollout_values = config.rollout_steps * width
    if rollout_values > MAX_ROLLOUT_VALUES:
        raise ConfigError(
            f"the rollout buffer would hold {config.rollout_steps:,} steps x {width:,} observation values "
            f"= {rollout_values:,}; fa's limit is {MAX_ROLLOUT_VALUES:,} (MAX_ROLLOUT_VALUES in "
            "fa_cli/config.py): use fewer ppo.n_steps, n_envs, frame_stack or noise dims"
        )
    arch_kwargs = {key: value for key, value in config.arch_kwargs.items()}
    for key, value in arch_kwargs.items():
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ConfigError(f"key 'arch_kwargs.{key}' must be an integer >= 1 (got {value!r})")
    merged = validate_arch_kwargs(config.arch, arch_kwargs)
    actions = action_space(config.env_id)
    ppo = dict(config.ppo)
    policy_kwargs = ppo.pop("policy_kwargs", {})
    identity = json.dumps(
        [config.env_id, config.arch, config.frame_stack, width, merged, config.attention_in, config.n_envs, config.ppo],
        sort_keys=True,
    )
    if identity in _BUILT:
        return
    if config.arch != "mlp":
        tokens = width // config.frame_stack
        batch = max(ppo.get("batch_size", 64), config.n_envs)
        scores = batch * merged["heads"] * tokens**2
        if scores > MAX_ATTENTION_VALUES:
            raise ConfigError(
                f"attention over {tokens:,} tokens would hold {batch:,} x {merged['heads']} heads x {tokens:,}^2 "
                f"= {scores:,} scores a minibatch; fa's limit is {MAX_ATTENTION_VALUES:,} (MAX_ATTENTION_VALUES "
                "in fa_cli/config.py): use fewer noise dims, heads or a smaller ppo.batch_size"
            )
    action_dim = _action_dim(actions)
    weights = _estimated_weights(config, width, policy_kwargs, merged, action_dim)
    if weights > MAX_PARAMETERS:
        raise _too_many_weights(weights)
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny tensors: a second thread only spins (10x slower on a busy machine)
    try:
        weights = _build(config, width, actions, ppo, policy_kwargs, merged)
    except ConfigError:
        raise
    except (AssertionError, TypeError, ValueError, RuntimeError, KeyError, IndexError, AttributeError) as exc:
        msg = " ".join(str(exc).split()) or type(exc).__name__
        raise ConfigError(f"SB3 cannot build this job's model ({type(exc).__name__}: {msg})") from None
    finally:
        torch.set_num_threads(threads)
    if weights > MAX_PARAMETERS:
        raise _too_many_weights(weights)
    _BUILT[identity] = None


def _build(config: JobConfig, width: int, actions: Any, ppo: dict[str, Any], policy_kwargs: dict[str, Any],
           arch_kwargs: dict[str, Any]) -> int:
    """Build the model as train.build_model does (trial stand-ins: no optimizer, no orthogonal init)
    and run one observation through it; return its number of weights."""
    import gymnasium as gym
    import numpy as np
    import torch
    from stable_baselines3 import PPO

    from fa_cli.nets import policy_for

    policy, kwargs = policy_for(config.arch, policy_kwargs, arch_kwargs, config.attention_in, config.frame_stack)
    optimizer_kwargs = kwargs.pop("optimizer_kwargs", {})
    trial_kwargs = {**kwargs, "optimizer_class": _NoOptimizer, "ortho_init": False}  # ortho init: QR, 0.1 s a layer
    observations = gym.spaces.Box(-np.inf, np.inf, (width,), np.float32)
    env = _stand_in_env(config.n_envs, observations, actions)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # e.g. SB3's "batch_size does not divide the rollout"
        model = PPO(policy, env, policy_kwargs=trial_kwargs, seed=config.seed, device="cpu", verbose=0,
                    _init_setup_model=False, **ppo)
    model._setup_lr_schedule()
    net = model.policy_class(
        model.observation_space, model.action_space, model.lr_schedule, use_sde=model.use_sde, **model.policy_kwargs
    )
    if config.arch == "mlp" or arch_kwargs["heads"] * (width // config.frame_stack) ** 2 <= _TRIAL_SCORES:
        with torch.no_grad():
            net(torch.zeros((1, width)))
    if "optimizer_kwargs" in policy_kwargs:  # the spec's own: try them on torch's Adam
        torch.optim.Adam(net.parameters(), lr=model.lr_schedule(1), **optimizer_kwargs)
    return sum(p.numel() for p in net.parameters())
