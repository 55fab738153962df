"""The variants of section III.D (README, reading 6): tokens are the d features of the newest frame.

:class:`FeatureAttentionExtractor`, :class:`SelectiveAttentionExtractor` and
:class:`HardGatedAttentionExtractor` are the project's readings of them; they use Frame
Attention's attention block (:mod:`fa_cli.nets.frame_attention`).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import torch as th
from stable_baselines3.common.torch_layers import (
    BaseFeaturesExtractor,
)
from torch import nn
from torch.nn import functional as F

from fa_cli.nets import native
from fa_cli.nets.frame_attention import (
    CachedTransposeLinear,
    check_sizes,
    shallow_mlp,
    stack_shape,
)
from fa_cli.nets.kernels import (
    FlushedSoftmax,
    NativeFeatureCore,
    NativeReadout,
    NativeVariantAttention,
    NativeVariantFold,
    inference_fold,
    native_kernels,
)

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
        frames, d = stack_shape(observation_space, frame_stack)
        check_sizes(d_model, heads, features_dim=features_dim)
        super().__init__(observation_space, features_dim)
        self.frames, self.d, self.d_model, self.heads = frames, d, d_model, heads
        self.d_k = d_model // heads
        self.newest = (frames - 1) * d  # offset of the newest frame in the stacked vector
        self.token_weight = nn.Parameter(th.randn(d, d_model))  # w_i, like nn.Embedding's N(0, 1)
        self.token_bias = nn.Parameter(th.randn(d, d_model))  # b_i: also tells tokens apart when x_i = 0
        self.qkv = nn.Linear(d_model, 3 * d_model, bias=False)
        self.out_proj = nn.Linear(d_model, d_model, bias=False)
        self.last_attention: th.Tensor | None = None
        self.inference_fold: tuple[Any, Any] | None = None  # see inference_fold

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
        """What the C kernel reads (:class:`NativeVariantAttention`), formed in the kernel too
        (:class:`NativeVariantFold`): ``pair`` (heads, 2d, 2d), the products of the query folds
        [W^Q w_i; W^Q b_i] with the key folds [W^K w_j; W^K b_j], scaled by 1/sqrt(d_k) (each
        score is ``x_i x_j (. , .) + x_i (. , .) + x_j (. , .) + (. , .)`` of them), and ``value``
        (heads, 2d, d_k), the value folds [W^V w_i; W^V b_i]."""
        return NativeVariantFold.apply(native.kernels(), self.token_weight, self.token_bias, self.qkv.weight, self.heads)

    def attend(self, x: th.Tensor) -> th.Tensor:
        """Attended tokens ``Z^ = [A_1 V_1 | ... | A_H V_H] W^O``, (B, d, d_model); stores the weights (:meth:`attend_heads`).

        :param x: (B, d) newest-frame features
        """
        return self.out_proj(self.attend_heads(x))

    def attend_relu(self, x: th.Tensor) -> th.Tensor:
        """``ReLU(Z^)``, (B, d, d_model), what Feature- and Selective-Attention read; stores the weights.

        Where the C kernel could be built, one kernel runs the attention, the output projection
        and the ReLU (:class:`NativeFeatureCore`); else ``relu(attend(x))``.

        :param x: (B, d) newest-frame features
        """
        kernels = native_kernels(x)
        if kernels is None:
            return F.relu(self.attend(x))
        y, weights = NativeFeatureCore.apply(kernels, x, *self._folded(self._kernel_fold), self.out_proj.weight)
        self.last_attention = weights.detach()
        return y

    def _folded(self, fold: Any) -> Any:
        """``fold()`` (:meth:`_fold` or :meth:`_kernel_fold`): formed anew with autograd on, else kept while the weights stay (:func:`inference_fold`)."""
        if th.is_grad_enabled():
            self.inference_fold = None  # training's optimizer steps follow; see inference_fold
            return fold()
        return inference_fold(self, (self.token_weight, self.token_bias, self.qkv.weight), fold)

    def attend_heads(self, x: th.Tensor) -> th.Tensor:
        """The heads' output ``U = [A_1 V_1 | ... | A_H V_H]``, (B, d, d_model), before the output projection; stores the weights.

        Embedding and QKV projection are both linear in x_i, so they are folded
        into per-feature vectors once per batch (``W^QKV w_i``, ``W^QKV b_i``; without
        autograd, once per change of the weights: :func:`inference_fold`) and each
        of Q, K and V comes from one multiply-add. Where the C kernel could be built
        (:class:`NativeVariantAttention`), the query and key folds are multiplied
        together once per batch instead, so each score is three multiply-adds of x_i,
        x_j and those products, and the kernel runs the scores, softmax and value
        product; else Q, K and V are torch tensors (B, heads, d, d_k), as batched
        matmul reads them, and the softmax runs with subnormals flushed
        (:class:`FlushedSoftmax`).

        :param x: (B, d) newest-frame features
        """
        batch = x.shape[0]
        kernels = native_kernels(x)
        if kernels is None:
            weight, bias = self._folded(self._fold)
            q, k, v = (th.addcmul(bias[part], x.reshape(batch, 1, self.d, 1), weight[part]) for part in range(3))
            weights = FlushedSoftmax.apply(th.matmul(q, k.transpose(-2, -1)), -1)
            u = th.matmul(weights, v).transpose(1, 2).reshape(batch, self.d, self.d_model)
        else:
            u, weights = NativeVariantAttention.apply(kernels, x, *self._folded(self._kernel_fold))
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
        check_sizes(d_model, heads, out_dim=out_dim)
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
        check_sizes(d_model, heads, out_dim=out_dim, bottleneck=bottleneck)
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
        check_sizes(d_model, heads, out_dim=out_dim)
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
        (:class:`NativeReadout`).
        """
        folded = th.matmul(self.readout_weight.transpose(1, 2), self.out_proj.weight)  # (d, 2, d_model): W^O^T [u_i, v_i]
        kernels = native_kernels(heads_out)
        if kernels is None:
            return th.einsum("bin,ikn->bik", heads_out, folded) + self.readout_bias
        return NativeReadout.apply(kernels, heads_out, folded, self.readout_bias)
