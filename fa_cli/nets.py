"""Frame Attention, the other attention variants, and the actor-only policy.

Every extractor here is an SB3 ``BaseFeaturesExtractor`` that reads the flat
observation SB3's ``VecFrameStack`` produces: ``F * d`` values, oldest frame
first, newest last (README, reading 3). Each one keeps the attention
weights of its last forward, detached, on ``last_attention`` (batch x heads x
tokens x tokens) so evaluation can report what the agent looked at.

- :class:`FrameAttentionExtractor` is section III of the paper (README,
  reading 4): tokens are the d feature histories.
- :class:`FeatureAttentionExtractor`, :class:`SelectiveAttentionExtractor` and
  :class:`HardGatedAttentionExtractor` are the project's readings of the
  variants of section III.D (README, reading 6): tokens are the d features of
  the newest frame.
- :class:`ActorOnlyAttentionPolicy` puts the extractor in the actor only; the
  critic reads the flat stacked observation through the preset's MLP (README,
  reading 5).

:func:`policy_for` turns a job's arch, ``policy_kwargs`` and ``arch_kwargs``
into what SB3's ``PPO`` takes.

All attention follows the paper's equations, which have no bias on the Q, K, V
and output projections (only the F -> d_model projection has one); the
variants use the same attention block.
"""

from __future__ import annotations

import copy
import functools
import math
from typing import Any

import gymnasium as gym
import torch as th
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, FlattenExtractor, MlpExtractor
from stable_baselines3.common.utils import get_device
from torch import nn
from torch.nn import functional as F
from torch.optim.optimizer import register_optimizer_step_post_hook

from fa_cli import native
from fa_cli.architectures import ACTIVATIONS as ACTIVATION_PATHS
from fa_cli.architectures import ARCHITECTURES, EXTRACTOR_POLICY_KWARGS, check_arch_kwargs, import_path
from fa_cli.config import ATTENTION_IN, ConfigError

# --------------------------------------------------------------------------- helpers


def _stack_shape(observation_space: gym.Space, frame_stack: int) -> tuple[int, int]:
    """``(F, d)`` of a flat frame-stacked observation space.

    :param observation_space: a 1-D ``Box`` of ``F * d`` values
    :param frame_stack: F
    :raises ConfigError: when the space is not 1-D or not divisible into F frames
    """
    shape = getattr(observation_space, "shape", None)
    if not isinstance(observation_space, gym.spaces.Box) or shape is None or len(shape) != 1:
        raise ConfigError(f"attention extractors need a flat 1-D Box observation space (got {observation_space})")
    if not isinstance(frame_stack, int) or isinstance(frame_stack, bool) or frame_stack < 1:
        raise ConfigError(f"frame_stack must be an integer >= 1 (got {frame_stack!r})")
    obs_dim = int(shape[0])
    if obs_dim % frame_stack:
        raise ConfigError(
            f"observation of {obs_dim} features cannot be split into {frame_stack} frames; "
            "pass the frame_stack the VecFrameStack wrapper uses"
        )
    return frame_stack, obs_dim // frame_stack


def _check_sizes(d_model: int, heads: int, **others: int) -> None:
    """Positive integer sizes, and ``d_model`` divisible by ``heads``."""
    for name, value in {"d_model": d_model, "heads": heads, **others}.items():
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ConfigError(f"{name} must be an integer >= 1 (got {value!r})")
    if d_model % heads:
        raise ConfigError(f"d_model ({d_model}) must be divisible by heads ({heads})")


class CachedTransposeLinear(nn.Linear):
    """``nn.Linear`` (the same parameters, initialisation and state-dict keys) whose forwards
    without autograd multiply by a kept copy of W^T laid out in rows.

    ``nn.Linear`` hands W^T to MKL as a transposed view, and MKL can run that product slower
    than the same product with W^T stored in rows: for g's first layer at a rollout step's shape
    (16 x 1792 by 1792 x 64) enough to take 6% off Frame Attention's and Feature-Attention's
    rollout call on the Intel VM of BENCHMARKS.md section 6b. A rollout's weights stay fixed
    over all of its steps, so the copy is made once per change of the weights
    (:func:`_inference_fold`). With autograd on, the weights change at every optimizer step
    and a copy per step would cost what it saves, so training's forwards are ``nn.Linear``'s own.
    """

    def __init__(self, in_features: int, out_features: int, bias: bool = True) -> None:
        super().__init__(in_features, out_features, bias=bias)
        self._inference_fold: tuple[Any, Any] | None = None

    def forward(self, x: th.Tensor) -> th.Tensor:
        if th.is_grad_enabled():
            self._inference_fold = None  # an optimizer step may follow; see _inference_fold
            return super().forward(x)
        weight_t = _inference_fold(self, (self.weight,), self._transposed_weight)
        rows = x.reshape(-1, self.in_features)
        y = rows @ weight_t if self.bias is None else th.addmm(self.bias, rows, weight_t)
        return y.view(*x.shape[:-1], self.out_features)

    def _transposed_weight(self) -> th.Tensor:
        return self.weight.t().contiguous()


def shallow_mlp(in_dim: int, out_dim: int, features_dim: int, first_layer: type[nn.Linear] = nn.Linear) -> nn.Sequential:
    """The paper's g: one hidden layer of size ``out_dim``, then the latent of size ``features_dim``.

    Both layers are followed by a ReLU: the latent is a feature vector that the
    preset's policy and value MLPs (``net_arch``) read, as SB3's own extractors
    end in an activation. Where g reads the d x d_model attended tokens, its first
    layer is a :class:`CachedTransposeLinear`.
    """
    return nn.Sequential(first_layer(in_dim, out_dim), nn.ReLU(), nn.Linear(out_dim, features_dim), nn.ReLU())


_TINY_DOUBLE = 2.2250738585072014e-308  # the smallest normal double; half of it is subnormal


class _FlushDenormals:
    """``with _FlushDenormals():`` runs torch's CPU ops with subnormal floats flushed to zero, then restores the mode.

    Softmax weights of logits far below their row's maximum are subnormal floats
    (exp(-88) and below), which x86 CPUs process many times slower (measured here:
    softmax and its backward 5-8x slower on logits spread over 30 or more, as
    noisy inputs give). Flushing them to zero changes no value above 1.2e-38, i.e.
    nothing float32 can tell apart next to the row's largest weight (exp(0) = 1).
    The mode is the calling thread's (MXCSR on x86), which is where torch runs its
    CPU ops with one thread; the previous mode is read from Python float arithmetic
    (the same register) and put back on exit, so nothing outside the block changes.
    """

    __slots__ = ("was_on",)

    def __enter__(self) -> None:
        self.was_on = _TINY_DOUBLE * 0.5 == 0.0
        if not self.was_on:
            th.set_flush_denormal(True)

    def __exit__(self, *exc: object) -> None:
        if not self.was_on:
            th.set_flush_denormal(False)


class _FlushedSoftmax(th.autograd.Function):
    """``softmax(scores, dim)``, forward and backward with subnormal floats flushed (:class:`_FlushDenormals`), in one autograd node.

    The backward runs in the autograd engine, outside the forward's ``with`` block, so
    it flushes again itself. The weights are torch's own softmax's; only values below
    1.2e-38 become 0, which float32 cannot tell apart next to the row's largest weight.
    """

    @staticmethod
    def forward(ctx: Any, scores: th.Tensor, dim: int) -> th.Tensor:  # type: ignore[override]
        with _FlushDenormals():
            weights = th.softmax(scores, dim)
        ctx.save_for_backward(weights)
        ctx.dim = dim
        return weights

    @staticmethod
    def backward(ctx: Any, grad: th.Tensor) -> tuple[th.Tensor, None]:  # type: ignore[override]
        (weights,) = ctx.saved_tensors
        with _FlushDenormals():
            return th._softmax_backward_data(grad, weights, ctx.dim, weights.dtype), None


def _variant_kernel_inputs(x: th.Tensor, pair: th.Tensor, value: th.Tensor) -> tuple[th.Tensor, ...]:
    """x (rows of unit stride), ``pair`` and ``value`` as the variants' kernels read them, and the
    kernel's buffer for the weights: (B, heads, d, dp), keys first, the queries padded to dp, a
    multiple of 8."""
    if x.stride(1) != 1:
        x = x.contiguous()
    d = x.shape[1]
    keys_first = x.new_empty(x.shape[0], value.shape[0], d, (d + 7) // 8 * 8)
    return x, pair.contiguous(), value.contiguous(), keys_first


def _save_for_variant_backward(ctx: Any, kernels: Any, keys_first: th.Tensor, *tensors: th.Tensor) -> th.Tensor:
    """Saves ``tensors`` and the weights for the backward, and hands out the weights (B, heads,
    queries, keys): a view, transposed, of the kernel's ``keys_first`` layout."""
    weights = keys_first[..., : keys_first.shape[2]].transpose(-1, -2)
    ctx.save_for_backward(*tensors, weights)
    ctx.kernels = kernels
    ctx.mark_non_differentiable(weights)
    ctx.set_materialize_grads(False)
    return weights


class _NativeVariantAttention(th.autograd.Function):
    """The variants' attention from the newest frame's features to ``[A_1 V_1 | ... | A_H V_H]``, and its weights, in the C kernel (:mod:`fa_cli.native`).

    For x (B, d) (rows may be a view's, any stride; values contiguous) and the folds of
    :meth:`_NewestFrameAttention._kernel_fold`, ``pair`` (heads, 2d, 2d) and ``value``
    (heads, 2d, d_k), float32: the kernel forms each sample's and head's scores from x and
    ``pair`` (three multiply-adds a score), their softmax, and the values ``x_j w_j + t_j``
    in the core's cache, and writes u as (B, d, d_model), the layout the output projection
    reads. The weights (B, heads, d, d) are those of :class:`_FlushedSoftmax` (values below
    1.2e-38 are 0) up to float32 rounding; the kernel writes them keys first with the queries
    padded to a multiple of 8, so they come out as a view, transposed, of a (B, heads, keys,
    padded queries) tensor. The backward forms the values again (nothing but the inputs and
    the weights is saved) and sums the folds' gradients over the batch in the kernel.
    """

    @staticmethod
    def forward(ctx: Any, kernels: Any, x: th.Tensor, pair: th.Tensor, value: th.Tensor) -> tuple[th.Tensor, th.Tensor]:  # type: ignore[override]
        x, pair, value, keys_first = _variant_kernel_inputs(x, pair, value)
        (batch, d), (heads, _, d_k) = x.shape, value.shape
        u = x.new_empty(batch, d, heads * d_k)
        with _FlushDenormals():
            failed = kernels.variant_attend(batch, d, heads, d_k, _ptr(x), x.stride(0), _ptr(pair), _ptr(value),
                                            _ptr(keys_first), _ptr(u))
        _check_kernel(failed)
        return u, _save_for_variant_backward(ctx, kernels, keys_first, x, pair, value)

    @staticmethod
    def backward(ctx: Any, grad_u: th.Tensor, _: th.Tensor) -> tuple[th.Tensor | None, ...]:  # type: ignore[override]
        x, pair, value, weights = ctx.saved_tensors
        keys_first = weights.transpose(-1, -2)  # the kernel's layout again; it reads the padded rows from its start
        heads, d, d_k = value.shape[0], value.shape[1] // 2, value.shape[2]
        grad_u = grad_u.contiguous()
        grad_x = x.new_empty(x.shape[0], d) if ctx.needs_input_grad[1] else None
        grad_pair, grad_value = th.empty_like(pair), th.empty_like(value)
        with _FlushDenormals():
            failed = ctx.kernels.variant_attend_backward(
                x.shape[0], d, heads, d_k, _ptr(x), x.stride(0), _ptr(pair), _ptr(value), _ptr(keys_first), _ptr(grad_u),
                None if grad_x is None else _ptr(grad_x), _ptr(grad_pair), _ptr(grad_value),
            )
        _check_kernel(failed)
        return None, grad_x, grad_pair, grad_value


class _NativeFeatureCore(th.autograd.Function):
    """Feature- and Selective-Attention's ``ReLU(Z^)`` from the newest frame's features, and the attention weights, in the C kernel (``feature_core``).

    For x, ``pair`` and ``value`` as :class:`_NativeVariantAttention` reads them and the output
    projection's weight W^O (d_model, d_model), float32: the kernel runs the heads' attention
    eight samples at a time and multiplies the group's heads' output U (8 d, d_model) by W^O^T
    while it is in the core's cache, then applies the ReLU, so y = ReLU(U W^O^T) (B, d,
    d_model): the output projection, the ReLU and their backwards are no torch ops of their own,
    and Z^ is never stored. U is kept for the backward (W^O's gradient) and y gives the ReLU's
    mask. The weights come out as those of :class:`_NativeVariantAttention`.
    """

    @staticmethod
    def forward(ctx: Any, kernels: Any, x: th.Tensor, pair: th.Tensor, value: th.Tensor,  # type: ignore[override]
                out_weight: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        x, pair, value, keys_first = _variant_kernel_inputs(x, pair, value)
        (batch, d), (heads, _, d_k) = x.shape, value.shape
        out_weight = out_weight.contiguous()
        u, y = x.new_empty(batch, d, heads * d_k), x.new_empty(batch, d, heads * d_k)
        with _FlushDenormals():
            failed = kernels.feature_core(batch, d, heads, d_k, _ptr(x), x.stride(0), _ptr(pair), _ptr(value),
                                          _ptr(out_weight), _ptr(keys_first), _ptr(u), _ptr(y))
        _check_kernel(failed)
        return y, _save_for_variant_backward(ctx, kernels, keys_first, x, pair, value, out_weight, u, y)

    @staticmethod
    def backward(ctx: Any, grad_y: th.Tensor, _: th.Tensor) -> tuple[th.Tensor | None, ...]:  # type: ignore[override]
        x, pair, value, out_weight, u, y, weights = ctx.saved_tensors
        keys_first = weights.transpose(-1, -2)  # the kernel's layout again (see _NativeVariantAttention.backward)
        heads, d, d_k = value.shape[0], value.shape[1] // 2, value.shape[2]
        grad_y = grad_y.contiguous()
        grad_x = x.new_empty(x.shape[0], d) if ctx.needs_input_grad[1] else None
        grad_pair, grad_value, grad_out_weight = th.empty_like(pair), th.empty_like(value), th.empty_like(out_weight)
        with _FlushDenormals():
            failed = ctx.kernels.feature_core_backward(
                x.shape[0], d, heads, d_k, _ptr(x), x.stride(0), _ptr(pair), _ptr(value), _ptr(out_weight),
                _ptr(keys_first), _ptr(u), _ptr(y), _ptr(grad_y),
                None if grad_x is None else _ptr(grad_x), _ptr(grad_pair), _ptr(grad_value), _ptr(grad_out_weight),
            )
        _check_kernel(failed)
        return None, grad_x, grad_pair, grad_value, grad_out_weight


class _NativeReadout(th.autograd.Function):
    """Per-feature read-out ``out[b, i, k] = u[b, i] . weight[i, k] + bias[i, k]`` in the C kernel (:mod:`fa_cli.native`).

    For u (B, d, width), weight (d, K, width) and bias (d, K), float32; out is (B, d, K).
    Hard-Gated Attention's two outputs per feature make this a batched product of d
    matrices two columns wide, where torch's ``einsum`` runs far below its speed on wide
    shapes (BENCHMARKS.md, section 6b). The backward sums the weight's and the bias's
    gradients over the batch in the kernel.
    """

    @staticmethod
    def forward(ctx: Any, kernels: Any, u: th.Tensor, weight: th.Tensor, bias: th.Tensor) -> th.Tensor:  # type: ignore[override]
        u, weight, bias = u.contiguous(), weight.contiguous(), bias.contiguous()
        (batch, d, width), outputs = u.shape, weight.shape[1]
        out = u.new_empty(batch, d, outputs)
        kernels.feature_readout(batch, d, outputs, width, _ptr(u), _ptr(weight), _ptr(bias), _ptr(out))
        ctx.save_for_backward(u, weight)
        ctx.kernels = kernels
        return out

    @staticmethod
    def backward(ctx: Any, grad_out: th.Tensor) -> tuple[th.Tensor | None, ...]:  # type: ignore[override]
        u, weight = ctx.saved_tensors
        (batch, d, width), outputs = u.shape, weight.shape[1]
        grad_out = grad_out.contiguous()
        grad_u, grad_weight, grad_bias = th.empty_like(u), th.empty_like(weight), u.new_empty(d, outputs)
        ctx.kernels.feature_readout_backward(batch, d, outputs, width, _ptr(u), _ptr(weight), _ptr(grad_out), _ptr(grad_u),
                                             _ptr(grad_weight), _ptr(grad_bias))
        return None, grad_u, grad_weight, grad_bias


class _NativeVariantFold(th.autograd.Function):
    """The variants' folds for their kernel, ``pair`` and ``value`` of :meth:`_NewestFrameAttention._kernel_fold`, in the C kernel (``variant_fold``).

    From token_weight and token_bias (d, d_model) and W^QKV (3 d_model, d_model), float32.
    The torch ops for it are a handful of small products forward and some ten autograd
    nodes backward, whose fixed costs are most of their time; the kernel does the
    products in one call each way and keeps the tokens' projection for the backward.
    """

    @staticmethod
    def forward(ctx: Any, kernels: Any, token_weight: th.Tensor, token_bias: th.Tensor, qkv_weight: th.Tensor,  # type: ignore[override]
                heads: int) -> tuple[th.Tensor, th.Tensor]:
        (d, d_model), d_k = token_weight.shape, token_weight.shape[1] // heads
        token_weight, token_bias, qkv_weight = token_weight.contiguous(), token_bias.contiguous(), qkv_weight.contiguous()
        proj = token_weight.new_empty(2 * d, 3 * d_model)
        pair, value = token_weight.new_empty(heads, 2 * d, 2 * d), token_weight.new_empty(heads, 2 * d, d_k)
        _check_kernel(kernels.variant_fold(d, d_model, heads, d_k**-0.5, _ptr(token_weight), _ptr(token_bias),
                                           _ptr(qkv_weight), _ptr(proj), _ptr(pair), _ptr(value)))
        ctx.save_for_backward(token_weight, token_bias, qkv_weight, proj)
        ctx.kernels, ctx.heads = kernels, heads
        return pair, value

    @staticmethod
    def backward(ctx: Any, grad_pair: th.Tensor, grad_value: th.Tensor) -> tuple[th.Tensor | None, ...]:  # type: ignore[override]
        token_weight, token_bias, qkv_weight, proj = ctx.saved_tensors
        (d, d_model), heads = token_weight.shape, ctx.heads
        grads = th.empty_like(token_weight), th.empty_like(token_bias), th.empty_like(qkv_weight)
        grad_pair, grad_value = grad_pair.contiguous(), grad_value.contiguous()
        _check_kernel(ctx.kernels.variant_fold_backward(
            d, d_model, heads, (d_model // heads) ** -0.5, _ptr(token_weight), _ptr(token_bias), _ptr(qkv_weight),
            _ptr(proj), _ptr(grad_pair), _ptr(grad_value), *(_ptr(g) for g in grads),
        ))
        return None, *grads, None


def _ptr(tensor: th.Tensor) -> int:
    """The address of a tensor's values, for the C kernels. The tensor must stay referenced until the
    kernel returns: ``_ptr(x.contiguous())`` would hand over a copy that is freed before the call."""
    return tensor.data_ptr()


def _check_kernel(failed: int) -> None:
    if failed:
        raise MemoryError("the attention's C kernel could not allocate its scratch memory")


def _native_kernels(tensor: th.Tensor) -> Any:
    """The C kernels where they apply (float32 on the CPU, built and not disabled), else None."""
    if tensor.dtype != th.float32 or tensor.device.type != "cpu":
        return None
    return native.kernels()


# --------------------------------------------------------------------------- Frame Attention

# Optimizer steps taken in this process (any optimizer): fused Adam changes weights in place
# without bumping their versions, so the folds kept for no-grad forwards also key on this.
_optimizer_steps = [0]


def _count_optimizer_step(optimizer: th.optim.Optimizer, args: Any, kwargs: Any) -> None:
    _optimizer_steps[0] += 1


register_optimizer_step_post_hook(_count_optimizer_step)


def _inference_fold(module: nn.Module, weights: tuple[th.Tensor, ...], fold: Any) -> Any:
    """``fold()`` of the module's weights, reused by forwards without autograd while the weights stay as they were.

    The folds are formed again when a weight is not the tensor, or not at the version,
    it was formed from (``load_state_dict``, ``.to()``, in-place ops), after any
    optimizer step in the process (fused Adam does not bump versions), and after every
    forward with autograd on (the extractors drop them there). Weights edited through
    ``.data`` bypass these checks: set ``_inference_fold = None`` after such an edit.
    """
    key = (_optimizer_steps[0], fold.__name__, *((w.data_ptr(), w._version, w.dtype) for w in weights))
    cached = module._inference_fold
    if cached is None or cached[0] != key:
        cached = module._inference_fold = (key, fold())
    return cached[1]


def _frame_attention_fold(
    embed_weight: th.Tensor, embed_bias: th.Tensor, qkv_weight: th.Tensor, out_weight: th.Tensor, frames: int, heads: int
) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
    """Products of Frame Attention's weights, formed once per batch (see :class:`FrameAttentionExtractor`).

    :return: ``proj`` = W^{QKV} [W^T | b] (3 d_model, F+1), whose rows are, per Q/K/V and head,
        the rows of (W W_h^{Q,K,V})^T and, in column F, b^T W_h^{Q,K,V}; ``g_cat`` (F+1, heads*F),
        column block h = [G_h; r_h] (before the 1/sqrt(d_k) scale); ``value_out`` (heads*F, d_model),
        stacked W W_h^V W_h^O; and ``value_bias`` (d_model), sum over heads of b^T W_h^V W_h^O
    """
    d_model = embed_weight.shape[0]
    d_k = d_model // heads
    embed = th.cat((embed_weight, embed_bias.unsqueeze(1)), dim=1)
    proj = qkv_weight @ embed
    q_proj, k_proj, v_proj = proj.view(3, heads, d_k, frames + 1).unbind(0)
    g_cat = th.bmm(q_proj.transpose(1, 2), k_proj[..., :frames]).transpose(0, 1).reshape(frames + 1, heads * frames)
    # W_h^O is columns h*d_k.. of out_proj.weight: (heads, d_k, d_model) as a view of its transpose.
    value = th.bmm(v_proj.transpose(1, 2), out_weight.t().view(heads, d_k, d_model))  # (heads, F+1, d_model)
    return proj, g_cat, value[:, :frames].reshape(heads * frames, d_model), value[:, frames].sum(0)


def _frame_attention_fold_backward(
    grad_g_cat: th.Tensor, grad_value_out: th.Tensor, grad_value_bias: th.Tensor, proj: th.Tensor,
    embed_weight: th.Tensor, embed_bias: th.Tensor, qkv_weight: th.Tensor, out_weight: th.Tensor, frames: int, heads: int,
) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
    """The backward of :func:`_frame_attention_fold`: from the gradients of ``g_cat`` (scaled as it is
    used), ``value_out`` and ``value_bias`` to those of the embedding's weight and bias, W^{QKV} and W^O."""
    d_model = embed_weight.shape[0]
    d_k = d_model // heads
    grad_g = grad_g_cat.view(frames + 1, heads, frames).transpose(0, 1)  # (heads, F+1, F)
    # The folds: g_h = Pq_h^T Pk_h[:, :F]; value_h = Pv_h^T W_h^O^T; proj = W^{QKV} embed.
    q_proj, k_proj, v_proj = proj.view(3, heads, d_k, frames + 1).unbind(0)
    grad_proj = th.empty_like(proj)
    grad_q_proj, grad_k_proj, grad_v_proj = grad_proj.view(3, heads, d_k, frames + 1).unbind(0)
    th.bmm(k_proj[..., :frames], grad_g.transpose(1, 2), out=grad_q_proj)
    grad_k_proj[..., :frames] = th.bmm(q_proj, grad_g)
    grad_k_proj[..., frames] = 0.0
    grad_value = th.cat((grad_value_out.view(heads, frames, d_model), grad_value_bias.expand(heads, 1, d_model)), dim=1)
    th.bmm(out_weight.t().view(heads, d_k, d_model), grad_value.transpose(1, 2), out=grad_v_proj)
    grad_out_weight = th.bmm(v_proj, grad_value).view(d_model, d_model).t()  # rows of W^O^T are (head, d_k)
    grad_embed = qkv_weight.t() @ grad_proj
    embed = th.cat((embed_weight, embed_bias.unsqueeze(1)), dim=1)
    return grad_embed[:, :frames], grad_embed[:, frames], grad_proj @ embed.t(), grad_out_weight


def _native_fold(
    kernels: Any, embed_weight: th.Tensor, embed_bias: th.Tensor, qkv_weight: th.Tensor, out_weight: th.Tensor,
    frames: int, heads: int,
) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
    """:func:`_frame_attention_fold` in the C kernel (``fa_fold``): one call where the torch ops are a
    dozen on matrices of a few hundred values, whose fixed costs are most of their time."""
    d_model = embed_weight.shape[0]
    embed_weight, embed_bias = embed_weight.contiguous(), embed_bias.contiguous()
    qkv_weight, out_weight = qkv_weight.contiguous(), out_weight.contiguous()
    proj = embed_weight.new_empty(3 * d_model, frames + 1)
    g_cat = embed_weight.new_empty(frames + 1, heads * frames)
    value_out, value_bias = embed_weight.new_empty(heads * frames, d_model), embed_weight.new_empty(d_model)
    _check_kernel(kernels.fa_fold(d_model, heads, frames, _ptr(embed_weight), _ptr(embed_bias), _ptr(qkv_weight),
                                  _ptr(out_weight), _ptr(proj), _ptr(g_cat), _ptr(value_out), _ptr(value_bias)))
    return proj, g_cat, value_out, value_bias


def _native_fold_backward(
    kernels: Any, grad_g_cat: th.Tensor, grad_value_out: th.Tensor, grad_value_bias: th.Tensor, proj: th.Tensor,
    embed_weight: th.Tensor, embed_bias: th.Tensor, qkv_weight: th.Tensor, out_weight: th.Tensor, frames: int, heads: int,
) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
    """:func:`_frame_attention_fold_backward` in the C kernel (``fa_fold_backward``)."""
    d_model = embed_weight.shape[0]
    grads = (th.empty_like(embed_weight), th.empty_like(embed_bias), th.empty_like(qkv_weight), th.empty_like(out_weight))
    grad_g_cat, grad_value_out = grad_g_cat.contiguous(), grad_value_out.contiguous()
    grad_value_bias = grad_value_bias.contiguous()
    _check_kernel(kernels.fa_fold_backward(
        d_model, heads, frames, _ptr(embed_weight), _ptr(embed_bias), _ptr(qkv_weight), _ptr(out_weight), _ptr(proj),
        _ptr(grad_g_cat), _ptr(grad_value_out), _ptr(grad_value_bias),
        *(_ptr(g) for g in grads),
    ))
    return grads


def _fold_functions(kernels: Any) -> tuple[Any, Any]:
    """Frame Attention's fold and its backward: the C kernel's where it is given, else torch ops'."""
    if kernels is None:
        return _frame_attention_fold, _frame_attention_fold_backward
    return functools.partial(_native_fold, kernels), functools.partial(_native_fold_backward, kernels)


# The batch's samples are attended in groups of at most about this many attention weights, and at
# least _ATTENTION_GROUP_SAMPLES samples a group: the softmax and the products around it then run
# on tensors that stay in the core's cache between them instead of passing through memory each
# time, and groups are not so small that each op's fixed cost dominates. Frame Attention's weights
# are B*d*d*heads values: a minibatch of 64 at 28 tokens holds 200,704, one group (two groups of 32
# measured 3-6% slower per minibatch on quiet cores); at 108 tokens 3.0 M, 12 MB, in groups of 8
# (12% less time per PPO step, BENCHMARKS.md section 6).
_ATTENTION_GROUP_VALUES = 400_000
_ATTENTION_GROUP_SAMPLES = 8


def _sample_groups(batch: int, per_sample: int) -> list[tuple[int, int]]:
    """[start, stop) ranges that split ``batch`` samples into equal groups (the last one may be shorter)
    of about :data:`_ATTENTION_GROUP_VALUES` attention weights and at least :data:`_ATTENTION_GROUP_SAMPLES`
    samples, or the whole batch when it is that small."""
    size = max(_ATTENTION_GROUP_SAMPLES, _ATTENTION_GROUP_VALUES // per_sample)
    if batch <= size:
        return [(0, batch)]
    size = math.ceil(batch / math.ceil(batch / size))  # equal groups
    return [(start, min(start + size, batch)) for start in range(0, batch, size)]


def _attend_group(
    h_part: th.Tensor, g_cat: th.Tensor, value_out: th.Tensor, value_bias: th.Tensor, heads: int, scale: float,
    out: tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor] | None = None,
) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
    """:func:`_frame_attention_core` for one group of samples: into new tensors, or into ``out``'s (its rows)."""
    n, d, frames = h_part.shape
    q_eff = th.addmm(g_cat[frames], h_part.view(n * d, frames), g_cat[:frames], beta=scale, alpha=scale)
    q_layout = q_eff.view(n, d, heads, frames).permute(0, 3, 1, 2)  # (n, F, d, heads)
    if out is None:
        queries = q_layout.reshape(n, frames, d * heads)
    else:
        queries = out[1]
        queries.view(n, frames, d, heads).copy_(q_layout)
    # Scores laid out (B, key j, query i * head): the softmax runs over dim 1, whose inner
    # stride is d*heads contiguous values (measured faster than over a last dimension of d).
    scores = th.bmm(h_part, queries)
    with _FlushDenormals():
        attention = th.softmax(scores, dim=1) if out is None else th._softmax(scores, 1, False, out=out[2])
    del scores
    attended_t = th.bmm(h_part.transpose(1, 2), attention)  # (n, F, d*heads): [A_h H~]^T for all heads
    a_layout = attended_t.view(n, frames, d, heads).permute(0, 2, 3, 1)  # (n, d, heads, F)
    if out is None:
        attended = a_layout.reshape(n * d, heads * frames)
    else:
        attended = out[3]
        attended.view(n, d, heads, frames).copy_(a_layout)
    y = th.addmm(value_bias, attended, value_out, out=None if out is None else out[0]).relu_()
    return y, queries, attention, attended


def _frame_attention_core(
    h_tilde: th.Tensor, g_cat: th.Tensor, value_out: th.Tensor, value_bias: th.Tensor, heads: int, scale: float
) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
    """From H~ and the folded weights to ReLU(Z^), with what the backward reuses.

    Batched products over the attention weights are laid out with the F (= 4) side as
    rows, (B, F, d*heads): measured 2-3x faster here than with F as columns. A batch of
    several groups of samples (:func:`_sample_groups`) is attended group by group, each
    written into its rows of the outputs.

    :param h_tilde: H + P, (B, d, F) contiguous
    :return: ``y`` = ReLU(Z^) (B*d, d_model); ``queries`` (B, F, d*heads), column i*heads + h is
        (h~_i G_h + r_h)/sqrt(d_k); ``attention`` (B, key j, query i * heads + head);
        ``attended`` (B*d, heads*F), row i = [A_h H~]_i
    """
    batch, d, frames = h_tilde.shape
    groups = _sample_groups(batch, d * d * heads)
    if len(groups) == 1:
        return _attend_group(h_tilde, g_cat, value_out, value_bias, heads, scale)
    outputs = (
        h_tilde.new_empty(batch * d, value_out.shape[1]), h_tilde.new_empty(batch, frames, d * heads),
        h_tilde.new_empty(batch, d, d * heads), h_tilde.new_empty(batch * d, heads * frames),
    )
    y, queries, attention, attended = outputs
    for start, stop in groups:
        rows = slice(start * d, stop * d)
        _attend_group(h_tilde[start:stop], g_cat, value_out, value_bias, heads, scale,
                      out=(y[rows], queries[start:stop], attention[start:stop], attended[rows]))
    return outputs


def _native_core(
    kernels: Any, h_tilde: th.Tensor, g_cat: th.Tensor, value_out: th.Tensor, value_bias: th.Tensor, heads: int, scale: float
) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
    """:func:`_frame_attention_core` as one call of the C kernel (``fa_core``, :mod:`fa_cli.native`).

    The kernel goes sample by sample from H~ to ReLU(Z^) (the effective queries, the scores,
    their softmax, the value product and the output projection), so each sample's
    intermediates stay in the core's cache, and writes them in the layout the backward reads.

    :return: ``y`` = ReLU(Z^) (B*d, d_model); ``q_eff`` (B*d, heads*F), row i, column h*F + f is
        [(h~_i G_h + r_h)/sqrt(d_k)]_f; ``attention`` and ``attended`` as :func:`_frame_attention_core`'s
    """
    batch, d, frames = h_tilde.shape
    d_model = value_out.shape[1]
    q_eff = h_tilde.new_empty(batch * d, heads * frames)
    attention = h_tilde.new_empty(batch, d, d * heads)
    attended = h_tilde.new_empty(batch * d, heads * frames)
    y = h_tilde.new_empty(batch * d, d_model)
    with _FlushDenormals():
        failed = kernels.fa_core(batch, d, frames, heads, d_model, scale, _ptr(h_tilde), _ptr(g_cat),
                                 _ptr(value_out), _ptr(value_bias), _ptr(q_eff), _ptr(attention), _ptr(attended), _ptr(y))
    _check_kernel(failed)
    return y, q_eff, attention, attended


def _core(
    kernels: Any, h_tilde: th.Tensor, g_cat: th.Tensor, value_out: th.Tensor, value_bias: th.Tensor, heads: int, scale: float
) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
    """:func:`_native_core` where the C kernels are given, else :func:`_frame_attention_core` (torch ops)."""
    if kernels is None:
        return _frame_attention_core(h_tilde, g_cat, value_out, value_bias, heads, scale)
    return _native_core(kernels, h_tilde, g_cat, value_out, value_bias, heads, scale)


def _core_backward(
    grad_y: th.Tensor, h_tilde: th.Tensor, queries: th.Tensor, attention: th.Tensor, attended: th.Tensor, y: th.Tensor,
    g_cat: th.Tensor, value_out: th.Tensor, heads: int, scale: float,
) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
    """The backward of :func:`_frame_attention_core`, in its groups of samples.

    :return: the gradients of H~ as (B, F, d), of ``g_cat`` before the 1/sqrt(d_k) scale,
        of ``value_out`` and of ``value_bias``
    """
    batch, d, frames = h_tilde.shape
    d_model = value_out.shape[1]
    grad_value_out = value_out.new_zeros(value_out.shape)
    grad_value_bias = value_out.new_zeros(d_model)
    grad_g_cat = g_cat.new_zeros(g_cat.shape)
    grad_h_t = h_tilde.new_empty(batch, frames, d)  # all H~ gradients are kept as (B, F, d)
    for start, stop in _sample_groups(batch, d * d * heads):
        h_part, n, rows = h_tilde[start:stop], stop - start, slice(start * d, stop * d)
        attention_part, grad_h_part = attention[start:stop], grad_h_t[start:stop]
        # Z^ = attended value_out + value_bias, then ReLU.
        grad_z = th.ops.aten.threshold_backward(grad_y[rows], y[rows], 0)
        grad_value_out.addmm_(attended[rows].t(), grad_z)
        grad_value_bias += grad_z.sum(0)
        grad_attended = grad_z @ value_out.t()  # (n*d, heads*F)
        grad_attended_t = grad_attended.view(n, d, heads, frames).permute(0, 3, 1, 2).reshape(n, frames, d * heads)
        # attended_t = H~^T A: into A, and into H~.
        grad_attention = th.bmm(h_part, grad_attended_t)  # (n, d, d*heads)
        th.bmm(grad_attended_t, attention_part.transpose(1, 2), out=grad_h_part)
        with _FlushDenormals():
            grad_scores = th._softmax_backward_data(grad_attention, attention_part, 1, attention.dtype)
        del grad_attention
        # scores = H~ queries (per sample): into H~ (the keys) and into the queries.
        grad_h_part.baddbmm_(queries[start:stop], grad_scores.transpose(1, 2))
        grad_queries = th.bmm(h_part.transpose(1, 2), grad_scores)  # (n, F, d*heads)
        del grad_scores
        grad_q = grad_queries.view(n, frames, d, heads).permute(0, 2, 3, 1).reshape(n * d, heads * frames)
        # q_eff = scale (H~ G + 1 r): into H~ and into g_cat = [G; r].
        grad_h_part.baddbmm_(
            g_cat[:frames].expand(n, frames, heads * frames), grad_q.view(n, d, -1).transpose(1, 2), alpha=scale
        )
        grad_g_cat[:frames].addmm_(h_part.reshape(n * d, frames).t(), grad_q)
        grad_g_cat[frames] += grad_q.sum(0)
    return grad_h_t, grad_g_cat, grad_value_out, grad_value_bias


def _native_core_backward(
    kernels: Any, grad_y: th.Tensor, h_tilde: th.Tensor, q_eff: th.Tensor, attention: th.Tensor, attended: th.Tensor,
    y: th.Tensor, g_cat: th.Tensor, value_out: th.Tensor, heads: int, scale: float,
) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
    """The backward of :func:`_native_core`: :func:`_core_backward`'s gradients, in one call of the C kernel (``fa_core_backward``)."""
    batch, d, frames = h_tilde.shape
    grad_h_t = h_tilde.new_empty(batch, frames, d)
    grad_g_cat, grad_value_out = th.empty_like(g_cat), th.empty_like(value_out)
    grad_value_bias = value_out.new_empty(value_out.shape[1])
    grad_y = grad_y.contiguous()
    with _FlushDenormals():
        failed = kernels.fa_core_backward(
            batch, d, frames, heads, value_out.shape[1], scale, _ptr(h_tilde), _ptr(q_eff), _ptr(attention),
            _ptr(attended), _ptr(y), _ptr(g_cat), _ptr(value_out), _ptr(grad_y),
            _ptr(grad_h_t), _ptr(grad_g_cat), _ptr(grad_value_out), _ptr(grad_value_bias),
        )
    _check_kernel(failed)
    return grad_h_t, grad_g_cat, grad_value_out, grad_value_bias


class _FrameAttentionFunction(th.autograd.Function):
    """Frame Attention from the observations to ReLU(Z^), as one autograd node with a hand-written backward.

    The backward reuses the folded weights and what the forward made anyway (H~, the
    effective queries, the attention weights, A_h H~, the output) and saves nothing
    else; it keeps every product over the attention weights in the rows-of-F layout
    (see :func:`_frame_attention_core`), runs in the forward's groups of samples,
    accumulates the three paths into H~ (values, keys, queries) in place and in the
    observations' own layout (B, F, d), and takes the folds' gradients by hand. With the
    C kernel (:func:`_native_core`) both passes of the core, from H~ to ReLU(Z^), are one kernel call each.
    tests/test_nets.py checks the gradients against autograd through the plain equations.
    """

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any,
        observations: th.Tensor,
        position: th.Tensor,
        embed_weight: th.Tensor,
        embed_bias: th.Tensor,
        qkv_weight: th.Tensor,
        out_weight: th.Tensor,
        frames: int,
        heads: int,
    ) -> tuple[th.Tensor, th.Tensor]:
        batch, d = observations.shape[0], position.shape[0]
        scale = (embed_weight.shape[0] // heads) ** -0.5
        # P first: the sum takes P's contiguous layout, so H~ is (B, d, F) contiguous.
        h_tilde = (position + observations.view(batch, frames, d).transpose(1, 2)).contiguous()
        kernels = _native_kernels(h_tilde)
        fold, _ = _fold_functions(kernels)
        proj, g_cat, value_out, value_bias = fold(embed_weight, embed_bias, qkv_weight, out_weight, frames, heads)
        y, queries, attention, attended = _core(kernels, h_tilde, g_cat, value_out, value_bias, heads, scale)
        ctx.save_for_backward(h_tilde, queries, attention, attended, y, proj, g_cat, value_out, embed_weight, embed_bias,
                              qkv_weight, out_weight)
        ctx.sizes = (frames, heads, scale)
        ctx.kernels = kernels
        ctx.mark_non_differentiable(attention)
        ctx.set_materialize_grads(False)  # no zero gradient for the weights output (B*d*d*heads values)
        return y.view(batch, -1), attention

    @staticmethod
    def backward(ctx: Any, grad_y: th.Tensor, _: th.Tensor) -> tuple[th.Tensor | None, ...]:  # type: ignore[override]
        h_tilde, queries, attention, attended, y, proj, g_cat, value_out, *weights = ctx.saved_tensors
        frames, heads, scale = ctx.sizes
        batch, d, _f = h_tilde.shape
        grad_y = grad_y.reshape(batch * d, value_out.shape[1])
        core_backward = _core_backward if ctx.kernels is None else functools.partial(_native_core_backward, ctx.kernels)
        grad_h_t, grad_g_cat, grad_value_out, grad_value_bias = core_backward(
            grad_y, h_tilde, queries, attention, attended, y, g_cat, value_out, heads, scale
        )
        _, fold_backward = _fold_functions(ctx.kernels)
        grad_weights = fold_backward(grad_g_cat.mul_(scale), grad_value_out, grad_value_bias, proj, *weights, frames, heads)
        grad_obs = grad_h_t.reshape(batch, frames * d) if ctx.needs_input_grad[0] else None
        return grad_obs, grad_h_t.sum(0).t(), *grad_weights, None, None


class FrameAttentionExtractor(BaseFeaturesExtractor):
    """Frame Attention (paper, section III): self-attention across feature histories.

    With ``x`` the stacked observation (F frames of d features)::

        H  = x.view(B, F, d).transpose(1, 2)              (B, d, F)  row i: feature i's history
        H~ = H + P                                        P in R^{d x F}, learned
        Z  = H~ W + 1 b^T                                 W in R^{F x d_model}, shared by all d tokens
        Q_h, K_h, V_h = Z W_h^Q, Z W_h^K, Z W_h^V         d_k = d_model / heads, no bias
        A_h = softmax(Q_h K_h^T / sqrt(d_k))              (d x d): attention across features
        Z^  = [A_1 V_1 | ... | A_H V_H] W^O               no bias
        y   = vec(ReLU(Z^))                               d * d_model, token by token
        phi = g(y)                                        g = :func:`shallow_mlp`

    The parameters are exactly these: ``position`` (P), ``embed`` (W, b), one
    fused ``qkv`` Linear (W^Q, W^K, W^V) and ``out_proj`` (W^O). The forward
    evaluates the same function in a cheaper order. Nothing nonlinear stands
    between H~ and the scores, or between H~ and Z^, so the products of weight
    matrices are formed once per batch instead of once per token:

    - ``Q_h K_h^T = H~ G_h H~^T + 1 (r_h H~^T) + (terms constant along each row)``
      with ``G_h = (W W_h^Q)(W W_h^K)^T`` (F x F) and ``r_h = b^T W_h^Q (W W_h^K)^T``.
      Softmax is invariant to a constant added to a row, so those terms are dropped:
      the scores cost d*d*F per head instead of d*d*d_k plus d*d_model*3*d_model.
    - ``A_h V_h W_h^O = (A_h H~)(W W_h^V W_h^O) + 1 (b^T W_h^V W_h^O)`` because the
      rows of ``A_h`` sum to 1: the value path costs d*d*F per head plus
      d*(heads*F)*d_model instead of d*d*d_k per head plus d*d_model*d_model.

    With autograd on, the whole of it up to ReLU(Z^) is one autograd node with a
    hand-written backward (:class:`_FrameAttentionFunction`); without autograd
    (rollouts, ``predict``, evaluation) the folded weights are kept between calls
    while the weights do not change (:func:`_inference_fold`). From H~ to ReLU(Z^)
    (the queries, the scores, their softmax, the value product and W^O's folded
    product) it runs, forward and backward, in the C kernel of :mod:`fa_cli.native`
    where it could be built, else as torch ops; either way the
    softmax runs with subnormal floats flushed (:class:`_FlushDenormals`). The result, its gradients
    and the attention weights are those of the plain evaluation up to float rounding
    (tests/test_nets.py computes the plain equations independently and compares).
    ``last_attention`` holds the weights of the last forward, with autograd or without.

    :param observation_space: the stacked observation space, ``F * d`` features
    :param frame_stack: F, the VecFrameStack size
    :param d_model: token width
    :param heads: attention heads H (``d_model % heads == 0``)
    :param out_dim: hidden size of g
    :param features_dim: m, the latent size fed to PPO's policy and value MLPs
    """

    def __init__(
        self,
        observation_space: gym.Space,
        frame_stack: int,
        d_model: int = 64,
        heads: int = 4,
        out_dim: int = 64,
        features_dim: int = 64,
    ) -> None:
        frames, d = _stack_shape(observation_space, frame_stack)
        _check_sizes(d_model, heads, out_dim=out_dim, features_dim=features_dim)
        super().__init__(observation_space, features_dim)
        self.frames, self.d, self.d_model, self.heads = frames, d, d_model, heads
        self.d_k = d_model // heads
        # Learned positional encoding; small like ViT's so it starts as a gentle offset.
        self.position = nn.Parameter(th.randn(d, frames) * 0.02)
        self.embed = nn.Linear(frames, d_model)
        self.qkv = nn.Linear(d_model, 3 * d_model, bias=False)
        self.out_proj = nn.Linear(d_model, d_model, bias=False)
        self.mlp = shallow_mlp(d * d_model, out_dim, features_dim, CachedTransposeLinear)
        self.last_attention: th.Tensor | None = None
        self._inference_fold: tuple[Any, Any] | None = None  # see _inference_fold

    def _weights(self) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
        return self.position, self.embed.weight, self.embed.bias, self.qkv.weight, self.out_proj.weight

    def forward(self, observations: th.Tensor) -> th.Tensor:
        batch, d, heads = observations.shape[0], self.d, self.heads
        if th.is_grad_enabled():
            # Training: one autograd node (see _FrameAttentionFunction). An optimizer may change
            # the weights in place after this without a trace (fused Adam does not bump
            # tensors' versions), so the folded weights of inference are dropped here.
            self._inference_fold = None
            y, attention = _FrameAttentionFunction.apply(observations, *self._weights(), self.frames, heads)
        else:
            y, attention = self._infer(observations)
        self.last_attention = attention.view(batch, d, d, heads).permute(0, 3, 2, 1)  # (B, H, i, j)
        return self.mlp(y)

    def _infer(self, observations: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """The forward without autograd (rollouts, predict, evaluation), reusing the folded weights (:func:`_inference_fold`)."""
        weights = self._weights()
        batch = observations.shape[0]
        h_tilde = (self.position + observations.view(batch, self.frames, self.d).transpose(1, 2)).contiguous()
        kernels = _native_kernels(h_tilde)
        fold, _ = _fold_functions(kernels)
        g_cat, value_out, value_bias = _inference_fold(
            self, weights, lambda: fold(*weights[1:], self.frames, self.heads)[1:]
        )
        y, _, attention, _ = _core(kernels, h_tilde, g_cat, value_out, value_bias, self.heads, self.d_k**-0.5)
        return y.view(batch, -1), attention


# --------------------------------------------------------------------------- variants (section III.D)


class _NewestFrameAttention(BaseFeaturesExtractor):
    """Self-attention across the d scalar features of the newest frame (shared by the variants).

    The paper: "Self-attention applied within each observation, learning
    correlations among raw features." An observation o_t has d features, so
    the tokens are the d features of the newest frame of the stack, not the
    F * d values of the whole stacked vector. That keeps the token index equal
    to the feature index (so attention maps and noisy positions line up as they
    do for Frame Attention), and the attention d x d instead of (F*d)^2. Both
    LunarLander's and Ant's observations include velocities, so the newest frame
    is a Markov state on its own; the older frames are what Frame Attention adds.

    Each scalar gets its own learned embedding, ``token_i = x_i * w_i + b_i``
    (w_i, b_i in R^{d_model}); then the attention block of the paper (fused QKV,
    heads, softmax(QK^T/sqrt(d_k)), W^O, no bias).

    :param observation_space: the stacked observation space, ``F * d`` features
    :param frame_stack: F, the VecFrameStack size (to find the newest frame)
    :param d_model: token width
    :param heads: attention heads (``d_model % heads == 0``)
    :param features_dim: the latent size the subclass produces
    """

    def __init__(self, observation_space: gym.Space, frame_stack: int, d_model: int, heads: int, features_dim: int) -> None:
        frames, d = _stack_shape(observation_space, frame_stack)
        _check_sizes(d_model, heads, features_dim=features_dim)
        super().__init__(observation_space, features_dim)
        self.frames, self.d, self.d_model, self.heads = frames, d, d_model, heads
        self.d_k = d_model // heads
        self.newest = (frames - 1) * d  # offset of the newest frame in the stacked vector
        self.token_weight = nn.Parameter(th.randn(d, d_model))  # w_i, like nn.Embedding's N(0, 1)
        self.token_bias = nn.Parameter(th.randn(d, d_model))  # b_i: also tells tokens apart when x_i = 0
        self.qkv = nn.Linear(d_model, 3 * d_model, bias=False)
        self.out_proj = nn.Linear(d_model, d_model, bias=False)
        self.last_attention: th.Tensor | None = None
        self._inference_fold: tuple[Any, Any] | None = None  # see _inference_fold

    def newest_frame(self, observations: th.Tensor) -> th.Tensor:
        """The last d values of each stacked observation (a view, no copy)."""
        return observations[:, self.newest :]

    def _fold(self) -> tuple[th.Tensor, th.Tensor]:
        """Per-feature Q, K, V weights and biases, ``W^QKV w_i`` and ``W^QKV b_i``, each (3, heads, d, d_k).

        One product of the tokens' embedding [w; b] (2d, d_model) with W^QKV; the Q rows
        carry the scores' 1/sqrt(d_k), so the scores need no scaling pass of their own.
        """
        embedding = th.cat((self.token_weight, self.token_bias))
        qkv = (embedding @ self.qkv.weight.T).view(2 * self.d, 3, self.heads, self.d_k).permute(1, 2, 0, 3)
        qkv = th.cat((qkv[:1] * self.d_k**-0.5, qkv[1:]))
        return qkv[:, :, : self.d].contiguous(), qkv[:, :, self.d :].contiguous()  # so Q, K, V come contiguous

    def _kernel_fold(self) -> tuple[th.Tensor, th.Tensor]:
        """What the C kernel reads (:class:`_NativeVariantAttention`), formed in the kernel too
        (:class:`_NativeVariantFold`): ``pair`` (heads, 2d, 2d), the products of the query folds
        [W^Q w_i; W^Q b_i] with the key folds [W^K w_j; W^K b_j], scaled by 1/sqrt(d_k) (each
        score is ``x_i x_j (. , .) + x_i (. , .) + x_j (. , .) + (. , .)`` of them), and ``value``
        (heads, 2d, d_k), the value folds [W^V w_i; W^V b_i]."""
        return _NativeVariantFold.apply(native.kernels(), self.token_weight, self.token_bias, self.qkv.weight, self.heads)

    def attend(self, x: th.Tensor) -> th.Tensor:
        """Attended tokens ``Z^ = [A_1 V_1 | ... | A_H V_H] W^O``, (B, d, d_model); stores the weights (:meth:`attend_heads`).

        :param x: (B, d) newest-frame features
        """
        return self.out_proj(self.attend_heads(x))

    def attend_relu(self, x: th.Tensor) -> th.Tensor:
        """``ReLU(Z^)``, (B, d, d_model), what Feature- and Selective-Attention read; stores the weights.

        Where the C kernel could be built, one kernel runs the attention, the output projection
        and the ReLU (:class:`_NativeFeatureCore`); else ``relu(attend(x))``.

        :param x: (B, d) newest-frame features
        """
        kernels = _native_kernels(x)
        if kernels is None:
            return F.relu(self.attend(x))
        y, weights = _NativeFeatureCore.apply(kernels, x, *self._folded(self._kernel_fold), self.out_proj.weight)
        self.last_attention = weights.detach()
        return y

    def _folded(self, fold: Any) -> Any:
        """``fold()`` (:meth:`_fold` or :meth:`_kernel_fold`): formed anew with autograd on, else kept while the weights stay (:func:`_inference_fold`)."""
        if th.is_grad_enabled():
            self._inference_fold = None  # training's optimizer steps follow; see _inference_fold
            return fold()
        return _inference_fold(self, (self.token_weight, self.token_bias, self.qkv.weight), fold)

    def attend_heads(self, x: th.Tensor) -> th.Tensor:
        """The heads' output ``U = [A_1 V_1 | ... | A_H V_H]``, (B, d, d_model), before the output projection; stores the weights.

        Embedding and QKV projection are both linear in x_i, so they are folded
        into per-feature vectors once per batch (``W^QKV w_i``, ``W^QKV b_i``; without
        autograd, once per change of the weights: :func:`_inference_fold`) and each
        of Q, K and V comes from one multiply-add. Where the C kernel could be built
        (:class:`_NativeVariantAttention`), the query and key folds are multiplied
        together once per batch instead, so each score is three multiply-adds of x_i,
        x_j and those products, and the kernel runs the scores, softmax and value
        product; else Q, K and V are torch tensors (B, heads, d, d_k), as batched
        matmul reads them, and the softmax runs with subnormals flushed
        (:class:`_FlushedSoftmax`).

        :param x: (B, d) newest-frame features
        """
        batch = x.shape[0]
        kernels = _native_kernels(x)
        if kernels is None:
            weight, bias = self._folded(self._fold)
            q, k, v = (th.addcmul(bias[part], x.reshape(batch, 1, self.d, 1), weight[part]) for part in range(3))
            weights = _FlushedSoftmax.apply(th.matmul(q, k.transpose(-2, -1)), -1)
            u = th.matmul(weights, v).transpose(1, 2).reshape(batch, self.d, self.d_model)
        else:
            u, weights = _NativeVariantAttention.apply(kernels, x, *self._folded(self._kernel_fold))
        self.last_attention = weights.detach()
        return u


class FeatureAttentionExtractor(_NewestFrameAttention):
    """Feature-Attention: self-attention across the newest frame's features.

    ``token_i = x_i w_i + b_i``; ``Z^ = MHSA(tokens)``; ``phi = g(vec(ReLU(Z^)))``
    with g the paper's shallow MLP. Tokens: see :class:`_NewestFrameAttention`.

    :param observation_space: the stacked observation space, ``F * d`` features
    :param frame_stack: F
    :param d_model: token width
    :param heads: attention heads
    :param out_dim: hidden size of g
    :param features_dim: latent size m
    """

    def __init__(
        self,
        observation_space: gym.Space,
        frame_stack: int,
        d_model: int = 64,
        heads: int = 4,
        out_dim: int = 64,
        features_dim: int = 64,
    ) -> None:
        super().__init__(observation_space, frame_stack, d_model, heads, features_dim)
        _check_sizes(d_model, heads, out_dim=out_dim)
        self.mlp = shallow_mlp(self.d * d_model, out_dim, features_dim, CachedTransposeLinear)

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return self.mlp(self.attend_relu(self.newest_frame(observations)).flatten(1))


class SelectiveAttentionExtractor(_NewestFrameAttention):
    """Selective-Attention: Feature-Attention squeezed through a narrow linear bottleneck.

    ``phi = g(B vec(ReLU(Z^)) + c)`` with ``B in R^{bottleneck x d*d_model}``: a
    linear map without activation, so the attended features reach g only
    through a rank-``bottleneck`` projection and the network must choose which
    few directions to keep.

    :param observation_space: the stacked observation space, ``F * d`` features
    :param frame_stack: F
    :param d_model: token width
    :param heads: attention heads
    :param out_dim: hidden size of g
    :param features_dim: latent size m
    :param bottleneck: width of the bottleneck
    """

    def __init__(
        self,
        observation_space: gym.Space,
        frame_stack: int,
        d_model: int = 64,
        heads: int = 4,
        out_dim: int = 64,
        features_dim: int = 64,
        bottleneck: int = 8,
    ) -> None:
        super().__init__(observation_space, frame_stack, d_model, heads, features_dim)
        _check_sizes(d_model, heads, out_dim=out_dim, bottleneck=bottleneck)
        self.bottleneck = nn.Linear(self.d * d_model, bottleneck)
        self.mlp = shallow_mlp(bottleneck, out_dim, features_dim)

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return self.mlp(self.bottleneck(self.attend_relu(self.newest_frame(observations)).flatten(1)))


class HardGatedAttentionExtractor(_NewestFrameAttention):
    """Hard-Gated Attention: a 0/1 gate per feature replaces it by its attended value.

    With ``z^_i`` feature i's attended token (row i of Z^, before any ReLU)::

        a_i  = z^_i . u_i + c_i                    attended value, a per-feature linear read-out
        l_i  = z^_i . v_i + e_i                    gate logit, read out the same way
        g_i  = 1[sigmoid(l_i) > 0.5]               hard gate in {0, 1}
        x'_i = g_i a_i + (1 - g_i) x_i             the attended value overwrites the feature
        phi  = g(x')                               g = the paper's shallow MLP on d values

    The gate depends on the input (through its token), so a feature can be
    replaced where it is unreliable and kept elsewhere. Gradient: straight-through,
    ``g_i`` is used as ``hard + s - s.detach()`` with ``s = sigmoid(l_i)``, so the
    forward value is exactly 0 or 1 and the backward pass is sigmoid's. The read-
    out biases start at 0, so about half the gates start open and both the
    read-out and the gate receive gradient from the start. The last gates are kept
    on ``last_gates`` (B x d), detached.

    :param observation_space: the stacked observation space, ``F * d`` features
    :param frame_stack: F
    :param d_model: token width
    :param heads: attention heads
    :param out_dim: hidden size of g
    :param features_dim: latent size m
    """

    def __init__(
        self,
        observation_space: gym.Space,
        frame_stack: int,
        d_model: int = 64,
        heads: int = 4,
        out_dim: int = 64,
        features_dim: int = 64,
    ) -> None:
        super().__init__(observation_space, frame_stack, d_model, heads, features_dim)
        _check_sizes(d_model, heads, out_dim=out_dim)
        # Per feature i: [u_i, v_i] (d_model x 2) and [c_i, e_i], scaled like a Linear's default init.
        self.readout_weight = nn.Parameter(th.randn(self.d, d_model, 2) * d_model**-0.5)
        self.readout_bias = nn.Parameter(th.zeros(self.d, 2))
        self.mlp = shallow_mlp(self.d, out_dim, features_dim)
        self.last_gates: th.Tensor | None = None

    def forward(self, observations: th.Tensor) -> th.Tensor:
        x = self.newest_frame(observations)
        attended, logit = self.readout(self.attend_heads(x)).unbind(-1)
        soft = th.sigmoid(logit)
        hard = (soft > 0.5).to(soft.dtype)
        gate = hard + soft - soft.detach()  # value: hard; gradient: sigmoid's
        self.last_gates = hard.detach()
        return self.mlp(gate * attended + (1.0 - gate) * x)

    def readout(self, heads_out: th.Tensor) -> th.Tensor:
        """``[a_i, l_i]`` for every feature, (B, d, 2), from the heads' output (:meth:`attend_heads`).

        Z^ is read only here, and linearly: with r_i row i of the heads' output,
        ``z^_i . u_i = (W^O r_i) . u_i = r_i . (W^O^T u_i)``, and the same for v_i. So the
        output projection is folded into the read-out's weights (d x 2 x d_model, once per
        batch) and Z^ is never formed: two dot products per feature instead of a
        d_model x d_model product. Where the C kernel could be built, it runs them
        (:class:`_NativeReadout`).
        """
        folded = th.matmul(self.readout_weight.transpose(1, 2), self.out_proj.weight)  # (d, 2, d_model): W^O^T [u_i, v_i]
        kernels = _native_kernels(heads_out)
        if kernels is None:
            return th.einsum("bin,ikn->bik", heads_out, folded) + self.readout_bias
        return _NativeReadout.apply(kernels, heads_out, folded, self.readout_bias)


def _registered_extractors() -> dict[str, type[BaseFeaturesExtractor]]:
    """Arch name -> extractor class, for every arch of :mod:`fa_cli.architectures` that has one.

    The registry names the classes by import path (so that it needs no torch); each must be
    one of this module's extractors, or importing this module fails at once.
    """
    extractors = {}
    for arch in ARCHITECTURES.values():
        if arch.extractor is None:
            continue
        module, _, name = arch.extractor.partition(":")
        cls = globals().get(name)
        if module != "fa_cli.nets" or not (isinstance(cls, type) and issubclass(cls, BaseFeaturesExtractor)):
            raise ImportError(
                f"fa_cli.architectures names {arch.extractor} for {arch.name!r}, not an extractor of fa_cli.nets"
            )
        extractors[arch.name] = cls
    return extractors


# A dict, not the registry itself: benchmarks swap a class in for a side-by-side run (bench/bench_arch.py).
EXTRACTORS: dict[str, type[BaseFeaturesExtractor]] = _registered_extractors()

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


__all__ = [
    "ACTIVATIONS",
    "ARCH_DEFAULTS",
    "EXTRACTORS",
    "ActorOnlyAttentionPolicy",
    "FeatureAttentionExtractor",
    "FrameAttentionExtractor",
    "HardGatedAttentionExtractor",
    "SelectiveAttentionExtractor",
    "SplitMlpExtractor",
    "actor_attention",
    "clip_each_module",
    "gradient_module",
    "policy_for",
    "resolve_activation",
    "shallow_mlp",
    "validate_arch_kwargs",
]
