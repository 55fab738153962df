"""The architectures a spec's ``arch`` can name: one registry, torch-free.

Each :class:`Architecture` holds what every layer needs to know about one arch
without building it: its name and order (``fa plan``, filters, the report's
rows), where its SB3 features extractor lives (a class of :mod:`fa_cli.nets`), the
documented defaults of that extractor's keyword arguments (a spec's
``arch_kwargs`` override them), its cost per step relative to vanilla PPO
(CPU-hour estimates), its number of weights (plan-time size limits), and its
label and colours in figures and tables.

This module imports nothing heavy, so that the commands that never train (``fa
plan`` but for its trial builds, ``fa status``, ``fa cancel``, ``fa retry``, ``fa
report``) never pay for torch. :mod:`fa_cli.nets` holds the classes (:mod:`fa_cli.nets.registry` builds its tables from here);
``tests/test_architectures.py`` checks that the two agree (signatures, defaults, weights).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from fa_cli.errors import ConfigError

# --- what an extractor's keyword arguments mean -------------------------------------------------
# Every one is a size, an integer >= 1; d_model must also be divisible by heads (d_k = d_model / heads).
ARCH_PARAMETERS: Mapping[str, str] = MappingProxyType({
    "d_model": "token width",
    "heads": "attention heads (d_model must be divisible by heads)",
    "out_dim": "hidden size of the shallow MLP g",
    "features_dim": "the latent m fed to the preset's policy and value MLPs",
    "bottleneck": "width of the linear bottleneck before g",
})

# The paper gives no values: these keep every extractor's latent at the width of the
# LunarLander preset's hidden layers (64), with d_k = 16.
_ATTENTION_DEFAULTS = {"d_model": 64, "heads": 4, "out_dim": 64, "features_dim": 64}

# policy_kwargs that fa_cli.nets.registry.policy_for sets for an attention arch: a spec setting them too
# would be silently overridden, so plan refuses them (torch-free, from here).
EXTRACTOR_POLICY_KWARGS = ("features_extractor_class", "features_extractor_kwargs", "share_features_extractor")

# policy_kwargs.activation_fn by name, as "module:Class" (fa_cli.nets.registry imports them).
ACTIVATIONS: Mapping[str, str] = MappingProxyType({
    "relu": "torch.nn:ReLU",
    "tanh": "torch.nn:Tanh",
    "elu": "torch.nn:ELU",
    "leaky_relu": "torch.nn:LeakyReLU",
})


# --- weights, counted without building anything --------------------------------------------------
# Exactly the parameters of fa_cli.nets' extractors (tests/test_architectures.py compares them
# with numel()), so a spec's sizes meet MAX_PARAMETERS at plan time without torch or a meta device.


def _shallow_mlp(in_dim: int, out_dim: int, features_dim: int) -> int:
    return in_dim * out_dim + out_dim + out_dim * features_dim + features_dim


def _frame_attention_weights(d: int, frames: int, k: Mapping[str, int]) -> int:
    m = k["d_model"]
    # position P (d x F), embed W and b (F -> d_model), fused QKV and W^O (no bias), then g.
    return d * frames + frames * m + m + 4 * m * m + _shallow_mlp(d * m, k["out_dim"], k["features_dim"])


def _newest_frame_weights(d: int, m: int) -> int:
    # per-feature token weight and bias (d x d_model each), fused QKV and W^O (no bias).
    return 2 * d * m + 4 * m * m


def _feature_attention_weights(d: int, frames: int, k: Mapping[str, int]) -> int:
    m = k["d_model"]
    return _newest_frame_weights(d, m) + _shallow_mlp(d * m, k["out_dim"], k["features_dim"])


def _selective_attention_weights(d: int, frames: int, k: Mapping[str, int]) -> int:
    m, b = k["d_model"], k["bottleneck"]
    return _newest_frame_weights(d, m) + d * m * b + b + _shallow_mlp(b, k["out_dim"], k["features_dim"])


def _hard_gated_attention_weights(d: int, frames: int, k: Mapping[str, int]) -> int:
    m = k["d_model"]
    # per-feature read-outs [u_i, v_i] (d x d_model x 2) and [c_i, e_i] (d x 2), then g on d values.
    return _newest_frame_weights(d, m) + 2 * d * m + 2 * d + _shallow_mlp(d, k["out_dim"], k["features_dim"])


# Tokens a frame holds where the costs were measured: LunarLander's 8 features and 20 appended noisy ones.
REFERENCE_TOKENS = 28


@dataclass(frozen=True)
class Architecture:
    """One architecture: vanilla PPO, or PPO with an attention features extractor.

    :param name: what a spec's ``arch`` says, e.g. ``"frame_attention"``
    :param label: its name in figures and tables
    :param colour: its matplotlib colour in every figure (clean and noisy observations alike)
    :param cost: time per training step relative to ``mlp``, for CPU-hour estimates
        (measured on LunarLander by bench/bench_arch.py)
    :param extractor: ``"module:Class"`` of its SB3 ``BaseFeaturesExtractor``; None for vanilla PPO
    :param defaults: the documented defaults of the extractor's keyword arguments (beside
        ``observation_space`` and ``frame_stack``); a spec's ``arch_kwargs`` override them
    :param weights: ``weights(d, frames, kwargs)``, the extractor's number of weights for ``d``
        features a frame, ``frames`` frames and its full keyword arguments; None for vanilla PPO
    :param short: its name in the terminal's compact tables (``fa`` for Frame Attention), at most 4 letters
    :param scaling: how its extra cost over ``mlp`` grows with the tokens d of a frame: the shares,
        at :data:`REFERENCE_TOKENS`, that stay constant, grow with d and grow with d^2 (see
        :meth:`relative_cost`)
    """

    name: str
    label: str
    colour: str
    cost: float
    extractor: str | None = None
    defaults: Mapping[str, int] = field(default_factory=dict)
    weights: Callable[[int, int, Mapping[str, int]], int] | None = None
    scaling: tuple[float, float, float] = (1.0, 0.0, 0.0)
    short: str = ""

    def __post_init__(self) -> None:
        # Frozen all the way down: a caller that edits the defaults would change every job planned after.
        object.__setattr__(self, "defaults", MappingProxyType(dict(self.defaults)))

    @property
    def has_extractor(self) -> bool:
        """Whether it has an attention extractor (and so ``arch_kwargs``)."""
        return self.extractor is not None

    def relative_cost(self, tokens: int | None = None) -> float:
        """Time per training step relative to ``mlp`` with ``tokens`` features a frame (None: at the reference).

        ``cost`` was measured at :data:`REFERENCE_TOKENS`; away from it the extra over ``mlp`` is
        scaled as ``c + l r + q r^2`` with ``r = tokens / REFERENCE_TOKENS`` and ``(c, l, q)`` =
        :attr:`scaling` (per-call overhead; per-token projections and g's first layer; the d x d
        attention weights), fitted by ``bench/bench_tokens.py``.
        """
        if tokens is None:
            return self.cost
        constant, linear, quadratic = self.scaling
        r = tokens / REFERENCE_TOKENS
        return 1.0 + (self.cost - 1.0) * (constant + linear * r + quadratic * r * r)

    def extractor_weights(self, d: int, frames: int, kwargs: Mapping[str, int]) -> int:
        """Weights of one extractor (0 for vanilla PPO); ``kwargs`` as :func:`check_arch_kwargs` returns them."""
        return 0 if self.weights is None else self.weights(d, frames, kwargs)


# In the order reports, tables and error messages list them: vanilla PPO, the paper's Frame
# Attention, then the variants of section III.D. Colours: one per arch in every figure (the
# paper's noise figures' orange and purple for PPO and Frame Attention).
# Costs: each arch's time per PPO step over vanilla PPO's on LunarLander at 28 tokens, measured side
# by side on quiet cores (bench/bench_arch.py; BENCHMARKS.md keeps the current table and its command).
# Scalings (constant, with d, with d^2): how that cost grows with the tokens of a frame, fitted over
# 8, 28, 48 and 108 tokens by bench/bench_tokens.py (rounded to sum to 1).
_REGISTRY = (
    Architecture("mlp", "PPO (MLP)", "tab:orange", 1.0, short="mlp"),
    Architecture(
        "frame_attention", "Frame Attention", "tab:purple", 1.98, "fa_cli.nets.frame_attention:FrameAttentionExtractor",
        _ATTENTION_DEFAULTS, weights=_frame_attention_weights, scaling=(0.33, 0.40, 0.27), short="fa",
    ),
    Architecture(
        "feature_attention", "Feature-Attention", "tab:green", 2.37, "fa_cli.nets.variants:FeatureAttentionExtractor",
        _ATTENTION_DEFAULTS, weights=_feature_attention_weights, scaling=(0.18, 0.70, 0.12), short="feat",
    ),
    Architecture(
        "selective_attention", "Selective-Attention", "tab:brown", 2.17, "fa_cli.nets.variants:SelectiveAttentionExtractor",
        {**_ATTENTION_DEFAULTS, "bottleneck": 8}, weights=_selective_attention_weights, scaling=(0.28, 0.51, 0.21), short="sel",
    ),
    Architecture(
        "hard_gated_attention", "Hard-Gated Attention", "tab:cyan", 1.92, "fa_cli.nets.variants:HardGatedAttentionExtractor",
        _ATTENTION_DEFAULTS, weights=_hard_gated_attention_weights, scaling=(0.57, 0.00, 0.43), short="hard",
    ),
)

ARCHITECTURES: Mapping[str, Architecture] = MappingProxyType({a.name: a for a in _REGISTRY})
ARCHS: tuple[str, ...] = tuple(ARCHITECTURES)

# The tables figures and reports read, derived; fa_cli.plots and fa_cli.report.data import these
# very objects (tests/test_architectures.py checks they are the registry's).
ARCH_ORDER = ARCHS
ARCH_LABELS: Mapping[str, str] = MappingProxyType({a.name: a.label for a in _REGISTRY})
ARCH_COLOURS: Mapping[str, str] = MappingProxyType({a.name: a.colour for a in _REGISTRY})
ARCH_SHORT: Mapping[str, str] = MappingProxyType({a.name: a.short or a.name for a in _REGISTRY})
ARCH_COST: Mapping[str, float] = MappingProxyType({a.name: a.cost for a in _REGISTRY})


def check_arch_kwargs(name: str, arch_kwargs: Mapping[str, Any]) -> dict[str, int]:
    """Check an arch's ``arch_kwargs``; return them merged over its defaults.

    Every key must be one of the arch's documented parameters and every value an
    integer >= 1, with ``d_model`` divisible by ``heads``: what the extractors in
    :mod:`fa_cli.nets.frame_attention` check when they are built, checked here without torch.

    :param name: an arch of :data:`ARCHS`
    :param arch_kwargs: overrides of its defaults
    :raises ~fa_cli.errors.ConfigError: unknown arch or key, a size that is not a positive
        integer, or ``d_model`` not divisible by ``heads``
    """

    if name not in ARCHITECTURES:
        raise ConfigError(f"unknown arch {name!r}; allowed: {', '.join(ARCHS)}")
    allowed = ARCHITECTURES[name].defaults
    for key in arch_kwargs:
        if key not in allowed:
            names = ", ".join(allowed) or "none (it has no attention hyperparameters)"
            raise ConfigError(f"unknown arch_kwargs key {key!r} for arch {name!r}; allowed: {names}")
    merged = {**allowed, **arch_kwargs}
    for key, value in merged.items():
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ConfigError(f"{key} must be an integer >= 1 (got {value!r})")
    if merged and merged["d_model"] % merged["heads"]:
        raise ConfigError(f"d_model ({merged['d_model']}) must be divisible by heads ({merged['heads']})")
    return merged


def import_path(path: str) -> Any:
    """The object at ``"module:attribute"`` (imports the module)."""
    import importlib

    module, _, attribute = path.partition(":")
    return getattr(importlib.import_module(module), attribute)
