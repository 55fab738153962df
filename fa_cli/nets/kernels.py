"""The attention's numerics: torch ops and the C kernels' autograd Functions.

Every product of Frame Attention and its variants runs here, either as torch ops or through the
C kernels of :mod:`fa_cli.nets.native` (ctypes) wrapped in ``torch.autograd.Function`` subclasses, with
the same results: the shapes, the softmax with subnormals flushed, the folds of the weights
that a rollout reuses, and the grouping of a batch's samples that keeps the tensors in cache.

Importing this module registers one process-wide optimizer-step hook (a counter): a fold kept
for a rollout is thrown away after every optimizer step.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import torch as th
from torch import nn
from torch.optim.optimizer import register_optimizer_step_post_hook

from fa_cli.nets import native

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


class FlushedSoftmax(th.autograd.Function):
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


class NativeVariantAttention(th.autograd.Function):
    """The variants' attention from the newest frame's features to ``[A_1 V_1 | ... | A_H V_H]``, and its weights, in the C kernel (:mod:`fa_cli.nets.native`).

    For x (B, d) (rows may be a view's, any stride; values contiguous) and the folds of
    :meth:`_NewestFrameAttention._kernel_fold`, ``pair`` (heads, 2d, 2d) and ``value``
    (heads, 2d, d_k), float32: the kernel forms each sample's and head's scores from x and
    ``pair`` (three multiply-adds a score), their softmax, and the values ``x_j w_j + t_j``
    in the core's cache, and writes u as (B, d, d_model), the layout the output projection
    reads. The weights (B, heads, d, d) are those of :class:`FlushedSoftmax` (values below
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


class NativeFeatureCore(th.autograd.Function):
    """Feature- and Selective-Attention's ``ReLU(Z^)`` from the newest frame's features, and the attention weights, in the C kernel (``feature_core``).

    For x, ``pair`` and ``value`` as :class:`NativeVariantAttention` reads them and the output
    projection's weight W^O (d_model, d_model), float32: the kernel runs the heads' attention
    eight samples at a time and multiplies the group's heads' output U (8 d, d_model) by W^O^T
    while it is in the core's cache, then applies the ReLU, so y = ReLU(U W^O^T) (B, d,
    d_model): the output projection, the ReLU and their backwards are no torch ops of their own,
    and Z^ is never stored. U is kept for the backward (W^O's gradient) and y gives the ReLU's
    mask. The weights come out as those of :class:`NativeVariantAttention`.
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
        keys_first = weights.transpose(-1, -2)  # the kernel's layout again (see NativeVariantAttention.backward)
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


class NativeReadout(th.autograd.Function):
    """Per-feature read-out ``out[b, i, k] = u[b, i] . weight[i, k] + bias[i, k]`` in the C kernel (:mod:`fa_cli.nets.native`).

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


class NativeVariantFold(th.autograd.Function):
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


def native_kernels(tensor: th.Tensor) -> Any:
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


def inference_fold(module: nn.Module, weights: tuple[th.Tensor, ...], fold: Any) -> Any:
    """``fold()`` of the module's weights, reused by forwards without autograd while the weights stay as they were.

    The folds are formed again when a weight is not the tensor, or not at the version,
    it was formed from (``load_state_dict``, ``.to()``, in-place ops), after any
    optimizer step in the process (fused Adam does not bump versions), and after every
    forward with autograd on (the extractors drop them there). Weights edited through
    ``.data`` bypass these checks: set ``inference_fold = None`` after such an edit.
    """
    key = (_optimizer_steps[0], fold.__name__, *((w.data_ptr(), w._version, w.dtype) for w in weights))
    cached = module.inference_fold
    if cached is None or cached[0] != key:
        cached = module.inference_fold = (key, fold())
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


def fold_functions(kernels: Any) -> tuple[Any, Any]:
    """Frame Attention's fold and its backward: the C kernel's where it is given, else torch ops'."""
    if kernels is None:
        return _frame_attention_fold, _frame_attention_fold_backward
    return functools.partial(_native_fold, kernels), functools.partial(_native_fold_backward, kernels)


# The batch's samples are attended in groups of at most about this many attention weights, and at
# least _ATTENTION_GROUP_SAMPLES samples a group: the softmax and the products around it then run
# on tensors that stay in the core's cache between them instead of passing through memory each
# time, and groups are not so small that each op's fixed cost dominates. Frame Attention's weights
# are B*d*d*heads values: a minibatch of 64 at 28 tokens holds 200,704, one group (two groups of 32
# are slower); at 108 tokens 3.0 M, 12 MB, in groups of 8, which is faster per PPO step than one
# group (bench/bench_minibatch.py measures it).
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
    """:func:`_frame_attention_core` as one call of the C kernel (``fa_core``, :mod:`fa_cli.nets.native`).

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


def core(
    kernels: Any, h_tilde: th.Tensor, g_cat: th.Tensor, value_out: th.Tensor, value_bias: th.Tensor, heads: int, scale: float
) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
    """:func:`_native_core` where the C kernels are given, else :func:`_frame_attention_core` (torch ops)."""
    if kernels is None:
        return _frame_attention_core(h_tilde, g_cat, value_out, value_bias, heads, scale)
    return _native_core(kernels, h_tilde, g_cat, value_out, value_bias, heads, scale)


def core_backward(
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


def native_core_backward(
    kernels: Any, grad_y: th.Tensor, h_tilde: th.Tensor, q_eff: th.Tensor, attention: th.Tensor, attended: th.Tensor,
    y: th.Tensor, g_cat: th.Tensor, value_out: th.Tensor, heads: int, scale: float,
) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
    """The backward of :func:`_native_core`: :func:`core_backward`'s gradients, in one call of the C kernel (``fa_core_backward``)."""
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
