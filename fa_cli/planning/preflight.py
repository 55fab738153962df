"""Plan-time proof that a job will build: a spec that plans is a spec that trains.

:func:`check_ppo` checks a job's ``ppo`` table against SB3's own ``PPO.__init__``
signature and annotations (and those of ``ActorCriticPolicy`` for
``policy_kwargs`` and of torch's ``Adam`` for ``optimizer_kwargs``), plus the
ranges SB3 leaves to fail at training time. :func:`check_sizes` checks a job's
``arch_kwargs`` against the registry's documented parameters
(:mod:`fa_cli.architectures`) and the sizes that bound its cost (observation
width, rollout buffer, attention scores, weights) against the limits in
:mod:`fa_cli.config`. Both are torch-free: the signatures are read from SB3's
and torch's source files, not imported, so ``fa plan --dry-run`` starts in well
under a second. :func:`check_build` then builds each distinct policy once, on
an observation space of the job's width, with SB3's own ``PPO.__init__`` on a
stand-in env (so SB3's own assertions run) and one forward pass: that needs
torch, and runs when ``fa plan`` writes.

Every error is a :class:`~fa_cli.errors.ConfigError` whose message starts with the
key (``key 'ppo.n_steps' ...``); :mod:`fa_cli.planning.spec` adds the file and phase.
"""

from __future__ import annotations

import ast
import functools
import importlib.util
import inspect
import json
import math
import types
import typing
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

from fa_cli.architectures import (
    ACTIVATIONS,
    ARCHITECTURES,
    EXTRACTOR_POLICY_KWARGS,
    check_arch_kwargs,
    import_path,
)
from fa_cli.config import (
    MAX_ATTENTION_VALUES,
    MAX_EPOCHS,
    MAX_PARAMETERS,
    MAX_ROLLOUT_STEPS,
    MAX_ROLLOUT_VALUES,
    SB3_N_STEPS,
    JobConfig,
)
from fa_cli.errors import ConfigError

# Keys of PPO.__init__ that fa sets itself for every job, with what to do instead.
FA_SETS_PPO = {
    "policy": "fa picks it from 'arch'",
    "env": "fa builds it from 'env', 'noise' and 'frame_stack'",
    "seed": "fa seeds each job from 'seeds'",
    "device": "fa trains on the CPU",
    "verbose": "fa reports progress itself",
    # A job writes nothing but its database rows: a path here would let a spec or database write anywhere.
    "tensorboard_log": "fa writes no files while training; `fa tensorboard` exports the metrics",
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
    if not isinstance(value, str) or value.lower() not in ACTIVATIONS:
        raise ConfigError(f"key {key!r} has {value!r}; allowed: {', '.join(ACTIVATIONS)}")


def _check_betas(key: str, value: Any) -> None:
    ok = isinstance(value, list) and len(value) == 2
    ok = ok and all(isinstance(b, int | float) and not isinstance(b, bool) and 0.0 <= b < 1.0 for b in value)
    if not ok:
        raise ConfigError(f"key {key!r} has {value!r}; expected two numbers in [0, 1), e.g. [0.9, 0.999]")


def _check_optimizer_kwargs(key: str, value: Any) -> None:
    if not isinstance(value, dict):
        raise ConfigError(f"key {key!r} has {value!r}; expected a table of torch.optim.Adam keywords")
    _check_kwargs(key, value, signature("Adam"), {}, ADAM_RANGES, {"betas": _check_betas})


def _check_policy_kwargs(key: str, value: Any) -> None:
    if not isinstance(value, dict):
        raise ConfigError(f"key {key!r} has {value!r}; expected a table of SB3 policy keywords")
    special = {"net_arch": _check_net_arch, "activation_fn": _check_activation, "optimizer_kwargs": _check_optimizer_kwargs}
    _check_kwargs(key, value, signature("ActorCriticPolicy"), FA_SETS_POLICY, {}, special)


# --- SB3's and torch's signatures, without importing them ----------------------------------------
# Importing SB3 imports torch (1.7 s, most of what fa plan --dry-run took). What the checks need of
# a parameter is its name, its kind and its annotation, and all three are in the source file: read
# them with ast. A name that only the import defines (Schedule, Tensor, th.device) stands in as
# _Opaque, which, like the real class, no value from a spec matches (_matches ends in False).
# tests/test_bad_input.py compares the result with inspect.signature of the imported classes.

# class -> (its "module:Class" import path, its source file in the installed package)
_SIGNATURE_SOURCES = {
    "PPO": ("stable_baselines3:PPO", "stable_baselines3/ppo/ppo.py"),
    "ActorCriticPolicy": ("stable_baselines3.common.policies:ActorCriticPolicy", "stable_baselines3/common/policies.py"),
    "Adam": ("torch.optim:Adam", "torch/optim/adam.py"),
}


class _Opaque:
    """A class an annotation names that only importing its package defines."""

    def __class_getitem__(cls, item: Any) -> type[_Opaque]:
        return cls


_ANNOTATION_NAMES: dict[str, Any] = {
    "int": int, "float": float, "bool": bool, "str": str, "dict": dict, "list": list, "tuple": tuple, "type": type,
    "Any": Any, "Optional": typing.Optional, "Union": typing.Union,
}


def _annotation(node: ast.expr | None) -> Any:
    """The value an annotation's expression has, with :class:`_Opaque` for what only an import defines."""
    if node is None:
        return inspect.Parameter.empty
    if isinstance(node, ast.Constant):
        return node.value  # None, Ellipsis, or a string forward reference (as inspect would leave it)
    if isinstance(node, ast.Name):
        return _ANNOTATION_NAMES.get(node.id, _Opaque)
    if isinstance(node, ast.BinOp) and isinstance(node.op, ast.BitOr):
        left, right = _annotation(node.left), _annotation(node.right)
        return typing.Union[left, right]  # what "X | Y" gives, for typing's aliases too
    if isinstance(node, ast.Subscript):
        origin = _annotation(node.value)
        item = node.slice
        args = tuple(_annotation(e) for e in item.elts) if isinstance(item, ast.Tuple) else _annotation(item)
        return _Opaque if origin is _Opaque else origin[args]
    if isinstance(node, ast.List):
        return [_annotation(e) for e in node.elts]  # Callable[[float], float]'s argument list
    return _Opaque  # an attribute (th.device) or anything else


def _read_signature(package_file: str, class_name: str) -> inspect.Signature:
    """``class_name.__init__``'s signature, from the installed package's source file (no import)."""
    top = package_file.split("/", 1)[0]
    spec = importlib.util.find_spec(top)  # a top-level package: found, not imported
    if spec is None or not spec.submodule_search_locations:
        raise LookupError(f"{top} is not installed as a package")
    path = Path(next(iter(spec.submodule_search_locations))).parent / package_file
    tree = ast.parse(path.read_text(encoding="utf-8"))
    for node in tree.body:
        if isinstance(node, ast.ClassDef) and node.name == class_name:
            for item in node.body:
                if isinstance(item, ast.FunctionDef) and item.name == "__init__":
                    return _signature_of(item.args)
    raise LookupError(f"no {class_name}.__init__ in {path}")


def _signature_of(args: ast.arguments) -> inspect.Signature:
    kinds = inspect.Parameter
    params = [kinds(a.arg, kinds.POSITIONAL_ONLY, annotation=_annotation(a.annotation)) for a in args.posonlyargs]
    params += [kinds(a.arg, kinds.POSITIONAL_OR_KEYWORD, annotation=_annotation(a.annotation)) for a in args.args]
    if args.vararg:
        params.append(kinds(args.vararg.arg, kinds.VAR_POSITIONAL, annotation=_annotation(args.vararg.annotation)))
    params += [kinds(a.arg, kinds.KEYWORD_ONLY, annotation=_annotation(a.annotation)) for a in args.kwonlyargs]
    if args.kwarg:
        params.append(kinds(args.kwarg.arg, kinds.VAR_KEYWORD, annotation=_annotation(args.kwarg.annotation)))
    return inspect.Signature(params)


@functools.cache
def signature(name: str, *, imported: bool = False) -> inspect.Signature:
    """The ``__init__`` signature of ``PPO``, ``ActorCriticPolicy`` or ``Adam``.

    :param name: a key of :data:`_SIGNATURE_SOURCES`
    :param imported: import the class and ask :func:`inspect.signature` (the reference the
        source reading is tested against), instead of reading its source without importing it
    """
    path, source = _SIGNATURE_SOURCES[name]
    if not imported:
        try:
            return _read_signature(source, name)
        except (OSError, SyntaxError, LookupError, TypeError, ValueError):
            pass  # a layout this reader does not know: the import is slow, not wrong
    return inspect.signature(import_path(path).__init__)


def check_ppo(ppo: dict[str, Any], n_envs: int) -> None:
    """Check a job's resolved ``ppo`` table (preset plus overrides) before anything uses it.

    :param ppo: keyword arguments for SB3's ``PPO``
    :param n_envs: the job's parallel envs (a rollout is ``n_steps x n_envs`` steps)
    :raises ConfigError: an unknown key, one fa sets itself, a wrong type or a value out of range
    """
    _check_kwargs("ppo", ppo, signature("PPO"), FA_SETS_PPO, PPO_RANGES, {"policy_kwargs": _check_policy_kwargs})
    rollout = ppo.get("n_steps", SB3_N_STEPS) * n_envs
    if rollout > MAX_ROLLOUT_STEPS:
        raise ConfigError(
            f"key 'ppo.n_steps' gives rollouts of {ppo.get('n_steps', SB3_N_STEPS):,} x {n_envs} envs = {rollout:,} steps; "
            f"fa's limit is {MAX_ROLLOUT_STEPS:,} (MAX_ROLLOUT_STEPS in fa_cli/config.py)"
        )


# --- sizes, against the limits, without building anything -----------------------------------------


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


def _weights(config: JobConfig, width: int, policy_kwargs: dict[str, Any], arch_kwargs: dict[str, Any],
             action_dim: int) -> int:
    """Weights of the job's policy, counted before anything is allocated: the actor and critic
    MLPs and their heads, and the extractor(s) by the registry's count (:mod:`fa_cli.architectures`)."""
    net_arch = policy_kwargs.get("net_arch", {"pi": [64, 64], "vf": [64, 64]})
    pi = net_arch.get("pi", []) if isinstance(net_arch, dict) else net_arch
    vf = net_arch.get("vf", []) if isinstance(net_arch, dict) else net_arch
    pi_in = vf_in = width
    arch = ARCHITECTURES[config.arch]
    extractor = arch.extractor_weights(width // config.frame_stack, config.frame_stack, arch_kwargs)
    if arch.has_extractor:
        pi_in = arch_kwargs["features_dim"]
        if config.attention_in == "both":  # the critic gets its own extractor; else it reads the flat observation
            vf_in = pi_in
            extractor *= 2
    pi_weights, pi_last = _mlp_weights(pi_in, pi)
    vf_weights, vf_last = _mlp_weights(vf_in, vf)
    return extractor + pi_weights + vf_weights + (pi_last + 1) * action_dim + (vf_last + 1) + action_dim


def _too_many_weights(weights: int) -> ConfigError:
    return ConfigError(
        f"the policy would have about {weights:,} weights; fa's limit is {MAX_PARAMETERS:,} "
        "(MAX_PARAMETERS in fa_cli/config.py): use smaller ppo.policy_kwargs.net_arch or arch_kwargs"
    )


def check_sizes(config: JobConfig, width: int) -> dict[str, Any]:
    """Check a job's ``arch_kwargs`` and every size that bounds its cost; torch-free.

    :param config: the job (its ppo table already passed :func:`check_ppo`)
    :param width: values in one stacked observation, ``frame_stack x (d + appended noise)``
    :return: the job's ``arch_kwargs`` merged over its arch's defaults
    :raises ConfigError: an ``arch_kwargs`` key the arch does not document, a size that is not
        an integer >= 1, ``d_model`` not divisible by ``heads``, a ``policy_kwargs`` key the arch
        sets itself, or the rollout buffer, the attention scores or the policy's weights over
        fa's limits
    """
    from fa_cli.envs import action_space

    rollout_values = config.rollout_steps * width
    if rollout_values > MAX_ROLLOUT_VALUES:
        raise ConfigError(
            f"the rollout buffer would hold {config.rollout_steps:,} steps x {width:,} observation values "
            f"= {rollout_values:,}; fa's limit is {MAX_ROLLOUT_VALUES:,} (MAX_ROLLOUT_VALUES in "
            "fa_cli/config.py): use fewer ppo.n_steps, n_envs, frame_stack or noise dims"
        )
    for key, value in config.arch_kwargs.items():
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ConfigError(f"key 'arch_kwargs.{key}' must be an integer >= 1 (got {value!r})")
    merged = check_arch_kwargs(config.arch, config.arch_kwargs)
    policy_kwargs = config.ppo.get("policy_kwargs", {})
    if ARCHITECTURES[config.arch].has_extractor:
        for key in EXTRACTOR_POLICY_KWARGS:
            if key in policy_kwargs:
                raise ConfigError(f"policy_kwargs.{key} is set by arch {config.arch!r}; remove it from the spec")
        tokens = width // config.frame_stack
        batch = max(config.ppo.get("batch_size", 64), config.n_envs)
        scores = batch * merged["heads"] * tokens**2
        if scores > MAX_ATTENTION_VALUES:
            raise ConfigError(
                f"attention over {tokens:,} tokens would hold {batch:,} x {merged['heads']} heads x {tokens:,}^2 "
                f"= {scores:,} scores a minibatch; fa's limit is {MAX_ATTENTION_VALUES:,} (MAX_ATTENTION_VALUES "
                "in fa_cli/config.py): use fewer noise dims, heads or a smaller ppo.batch_size"
            )
    weights = _weights(config, width, policy_kwargs, merged, _action_dim(action_space(config.env_id)))
    if weights > MAX_PARAMETERS:
        raise _too_many_weights(weights)
    return merged


# --- building each distinct policy once (torch) --------------------------------------------------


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


# The trial forward pass (one observation) is skipped above this many attention scores
# (64 MiB), which only a run near MAX_ATTENTION_VALUES reaches.
_TRIAL_SCORES = 2**24
_BUILT: dict[str, None] = {}  # what has been built in this process (a spec's jobs share a few)


def check_build(config: JobConfig, width: int) -> None:
    """Build the job's policy once per distinct architecture, on an observation of ``width`` values.

    Imports torch and SB3 (about 2 s), so ``fa plan`` runs it only when it writes: a dry
    run stops at :func:`check_sizes`, which catches everything but SB3's own assertions
    in ``PPO.__init__`` and what the forward pass itself would raise.

    :param config: the job (it already passed :func:`check_ppo` and :func:`check_sizes`)
    :param width: values in one stacked observation, ``frame_stack x (d + appended noise)``
    :raises ConfigError: anything SB3, torch or fa's extractors raise while building the
        model and running one forward pass, or the built policy over fa's weight limit
    """
    from fa_cli.envs import action_space

    merged = check_arch_kwargs(config.arch, config.arch_kwargs)
    ppo = dict(config.ppo)
    policy_kwargs = ppo.pop("policy_kwargs", {})
    identity = json.dumps(
        [config.env_id, config.arch, config.frame_stack, width, merged, config.attention_in, config.n_envs, config.ppo],
        sort_keys=True,
    )
    if identity in _BUILT:
        return
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny tensors: a second thread only spins (10x slower on a busy machine)
    try:
        weights = _build(config, width, action_space(config.env_id), ppo, policy_kwargs, merged)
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

    from fa_cli.nets.registry import policy_for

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
