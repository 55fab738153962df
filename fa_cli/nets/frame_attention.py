"""Frame Attention (section III of the paper; README, reading 4): tokens are the d feature histories.

:class:`FrameAttentionExtractor` is an SB3 ``BaseFeaturesExtractor`` that reads the flat
observation SB3's ``VecFrameStack`` produces: ``F * d`` values, oldest frame first, newest last
(README, reading 3). It keeps the attention weights of its last forward, detached, on
``last_attention`` (batch x heads x tokens x tokens) so evaluation can report what the agent
looked at. Its attention follows the paper's equations, which have no bias on the Q, K, V and
output projections (only the F -> d_model projection has one); the numerics are
:mod:`fa_cli.nets.kernels`'.
"""

from __future__ import annotations

import functools
from typing import Any

import gymnasium as gym
import torch as th
from stable_baselines3.common.torch_layers import (
    BaseFeaturesExtractor,
)
from torch import nn

from fa_cli.errors import ConfigError
from fa_cli.nets.kernels import (
    core,
    core_backward,
    fold_functions,
    inference_fold,
    native_core_backward,
    native_kernels,
)

# --------------------------------------------------------------------------- helpers


def stack_shape(observation_space: gym.Space, frame_stack: int) -> tuple[int, int]:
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


def check_sizes(d_model: int, heads: int, **others: int) -> None:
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
    (16 x 1792 by 1792 x 64) enough to take a few per cent off Frame Attention's and
    Feature-Attention's rollout call (bench/bench_minibatch.py). A rollout's weights stay fixed
    over all of its steps, so the copy is made once per change of the weights
    (:func:`inference_fold`). With autograd on, the weights change at every optimizer step
    and a copy per step would cost what it saves, so training's forwards are ``nn.Linear``'s own.
    """

    def __init__(self, in_features: int, out_features: int, bias: bool = True) -> None:
        super().__init__(in_features, out_features, bias=bias)
        self.inference_fold: tuple[Any, Any] | None = None

    def forward(self, x: th.Tensor) -> th.Tensor:
        if th.is_grad_enabled():
            self.inference_fold = None  # an optimizer step may follow; see inference_fold
            return super().forward(x)
        weight_t = inference_fold(self, (self.weight,), self._transposed_weight)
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
        kernels = native_kernels(h_tilde)
        fold, _ = fold_functions(kernels)
        proj, g_cat, value_out, value_bias = fold(embed_weight, embed_bias, qkv_weight, out_weight, frames, heads)
        y, queries, attention, attended = core(kernels, h_tilde, g_cat, value_out, value_bias, heads, scale)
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
        backward = core_backward if ctx.kernels is None else functools.partial(native_core_backward, ctx.kernels)
        grad_h_t, grad_g_cat, grad_value_out, grad_value_bias = backward(
            grad_y, h_tilde, queries, attention, attended, y, g_cat, value_out, heads, scale
        )
        _, fold_backward = fold_functions(ctx.kernels)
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
    while the weights do not change (:func:`inference_fold`). From H~ to ReLU(Z^)
    (the queries, the scores, their softmax, the value product and W^O's folded
    product) it runs, forward and backward, in the C kernel of :mod:`fa_cli.nets.native`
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
        frames, d = stack_shape(observation_space, frame_stack)
        check_sizes(d_model, heads, out_dim=out_dim, features_dim=features_dim)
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
        self.inference_fold: tuple[Any, Any] | None = None  # see inference_fold

    def _weights(self) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
        return self.position, self.embed.weight, self.embed.bias, self.qkv.weight, self.out_proj.weight

    def forward(self, observations: th.Tensor) -> th.Tensor:
        batch, d, heads = observations.shape[0], self.d, self.heads
        if th.is_grad_enabled():
            # Training: one autograd node (see _FrameAttentionFunction). An optimizer may change
            # the weights in place after this without a trace (fused Adam does not bump
            # tensors' versions), so the folded weights of inference are dropped here.
            self.inference_fold = None
            y, attention = _FrameAttentionFunction.apply(observations, *self._weights(), self.frames, heads)
        else:
            y, attention = self._infer(observations)
        self.last_attention = attention.view(batch, d, d, heads).permute(0, 3, 2, 1)  # (B, H, i, j)
        return self.mlp(y)

    def _infer(self, observations: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """The forward without autograd (rollouts, predict, evaluation), reusing the folded weights (:func:`inference_fold`)."""
        weights = self._weights()
        batch = observations.shape[0]
        h_tilde = (self.position + observations.view(batch, self.frames, self.d).transpose(1, 2)).contiguous()
        kernels = native_kernels(h_tilde)
        fold, _ = fold_functions(kernels)
        g_cat, value_out, value_bias = inference_fold(
            self, weights, lambda: fold(*weights[1:], self.frames, self.heads)[1:]
        )
        y, _, attention, _ = core(kernels, h_tilde, g_cat, value_out, value_bias, self.heads, self.d_k**-0.5)
        return y.view(batch, -1), attention
