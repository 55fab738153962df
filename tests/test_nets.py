"""Frame Attention and the variants: the paper's equations, shapes, gradients, policies, save/load."""

from __future__ import annotations

import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import FlattenExtractor
from stable_baselines3.common.vec_env import DummyVecEnv, VecFrameStack
from torch import nn

from fa_cli.nets import native
from fa_cli.config import ARCHS
from fa_cli.errors import ConfigError
from fa_cli.nets.frame_attention import CachedTransposeLinear, FrameAttentionExtractor
from fa_cli.nets.variants import FeatureAttentionExtractor, HardGatedAttentionExtractor, SelectiveAttentionExtractor
from fa_cli.nets.policies import ActorOnlyAttentionPolicy
from fa_cli.nets.registry import ARCH_DEFAULTS, EXTRACTORS, actor_attention, policy_for, validate_arch_kwargs

th.set_num_threads(1)

FRAMES, D = 3, 5  # F != d, so a transposed reading cannot pass by accident
SMALL = dict(d_model=8, heads=2, out_dim=6, features_dim=4)
ATTENTION_CLASSES = tuple(EXTRACTORS.values())


@pytest.fixture(params=["c", "torch"])
def core(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """Frame Attention's core evaluated by the C kernel (fa_cli.nets.native) and by torch ops: each test runs with both."""
    if request.param == "c":
        monkeypatch.delenv("FA_NATIVE", raising=False)
        if native.kernels() is None:
            pytest.skip(f"the C kernel is not available here: {native.describe()}")
    else:
        monkeypatch.setenv("FA_NATIVE", "0")
    return request.param


def box(n: int) -> gym.spaces.Box:
    return gym.spaces.Box(-np.inf, np.inf, (n,), np.float32)


def stacked(batch: int, seed: int = 0, scale: float = 1.0, dtype: th.dtype = th.float32) -> th.Tensor:
    g = th.Generator().manual_seed(seed)
    return (th.randn(batch, FRAMES * D, generator=g) * scale).to(dtype)


def paper_frame_attention(m: FrameAttentionExtractor, x: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """Section III's equations, term by term, from the module's weights (plain einsum and softmax)."""
    batch, heads = x.shape[0], m.heads
    d_model = m.d_model
    d_k = d_model // heads
    H = x.view(batch, FRAMES, D).transpose(1, 2)  # (B, d, F): row i = feature i's history, oldest first
    H_tilde = H + m.position
    W, b = m.embed.weight.T, m.embed.bias  # W in R^{F x d_model}
    Z = th.einsum("bif,fm->bim", H_tilde, W) + b
    WQ, WK, WV = (w.T for w in m.qkv.weight.chunk(3, dim=0))  # each d_model x (heads * d_k)
    Q = th.einsum("bim,mk->bik", Z, WQ).view(batch, D, heads, d_k)
    K = th.einsum("bim,mk->bik", Z, WK).view(batch, D, heads, d_k)
    V = th.einsum("bim,mk->bik", Z, WV).view(batch, D, heads, d_k)
    A = th.softmax(th.einsum("bihk,bjhk->bhij", Q, K) / math.sqrt(d_k), dim=-1)  # (B, heads, d, d)
    U = th.einsum("bhij,bjhk->bihk", A, V).reshape(batch, D, heads * d_k)  # [U_1 | ... | U_H]
    Z_hat = th.einsum("bik,ko->bio", U, m.out_proj.weight.T)
    y = th.relu(Z_hat).reshape(batch, D * d_model)
    first, _, second, _ = m.mlp
    phi = th.relu(th.relu(y @ first.weight.T + first.bias) @ second.weight.T + second.bias)
    return phi, A


# --------------------------------------------------------------------------- Frame Attention


@pytest.mark.parametrize("scale", [1.0, 10.0])
def test_frame_attention_forward_is_the_papers_equations(scale: float, core: str) -> None:
    th.manual_seed(0)
    m = FrameAttentionExtractor(box(FRAMES * D), frame_stack=FRAMES, **SMALL)
    for p in m.parameters():  # away from init, so every term (P, biases) matters
        p.data.normal_(0, 0.5)
    x = stacked(7, scale=scale)
    out = m(x)
    ref, A = paper_frame_attention(m, x)
    assert th.allclose(out, ref, atol=1e-5, rtol=1e-5), (out - ref).abs().max()
    assert th.allclose(m.last_attention, A, atol=1e-5)
    # In float64 the two orders of evaluation agree far below the tolerance.
    m64, x64 = m.double(), x.double()
    ref64, A64 = paper_frame_attention(m64, x64)
    assert th.allclose(m64(x64), ref64, atol=1e-10)
    assert th.allclose(m64.last_attention, A64, atol=1e-10)


def test_frame_attention_gradients_match_the_papers_equations() -> None:
    th.manual_seed(1)
    m = FrameAttentionExtractor(box(FRAMES * D), frame_stack=FRAMES, **SMALL).double()
    for p in m.parameters():
        p.data.normal_(0, 0.5)
    x = stacked(6, seed=1, dtype=th.float64)
    weights = th.randn(6, SMALL["features_dim"], dtype=th.float64)
    (m(x) * weights).sum().backward()
    folded = {name: p.grad.clone() for name, p in m.named_parameters()}
    m.zero_grad()
    (paper_frame_attention(m, x)[0] * weights).sum().backward()
    for name, p in m.named_parameters():
        assert th.allclose(folded[name], p.grad, atol=1e-9), name


def test_frame_attention_weights_are_d_by_d_and_rows_sum_to_one(core: str) -> None:
    m = FrameAttentionExtractor(box(FRAMES * D), frame_stack=FRAMES, **SMALL)
    assert m.last_attention is None
    m(stacked(9))
    A = m.last_attention
    assert A.shape == (9, SMALL["heads"], D, D)  # d = features per frame, not F
    assert not A.requires_grad
    assert th.allclose(A.sum(dim=-1), th.ones(9, SMALL["heads"], D), atol=1e-6)
    assert (A >= 0).all()


def test_frame_order_matters_and_gradients_reach_p_projection_and_attention() -> None:
    th.manual_seed(2)
    m = FrameAttentionExtractor(box(FRAMES * D), frame_stack=FRAMES, **SMALL)
    x = stacked(8, seed=2)
    reversed_frames = x.view(8, FRAMES, D).flip(1).reshape(8, FRAMES * D)
    assert not th.allclose(m(x), m(reversed_frames), atol=1e-4)
    m.zero_grad()
    m(x).pow(2).sum().backward()
    for name in ("position", "embed.weight", "embed.bias", "qkv.weight", "out_proj.weight"):
        grad = m.get_parameter(name).grad
        assert grad is not None and grad.abs().sum() > 0, name


def test_frame_attention_rejects_a_stack_that_does_not_divide() -> None:
    with pytest.raises(ConfigError, match="cannot be split into 4 frames"):
        FrameAttentionExtractor(box(30), frame_stack=4)
    with pytest.raises(ConfigError, match="divisible by heads"):
        FrameAttentionExtractor(box(12), frame_stack=4, d_model=10, heads=4)


def test_large_logits_stay_exact_in_float32(core: str) -> None:
    # Noisy features spread the logits far: many attention weights are subnormal or 0 in float32,
    # which the flushed softmax sets to 0; nothing float32 can see changes.
    th.manual_seed(3)
    m = FrameAttentionExtractor(box(FRAMES * D), frame_stack=FRAMES, **SMALL)
    for p in m.parameters():
        p.data.normal_(0, 2.0)
    x = stacked(5, seed=3, scale=10.0)
    out, weights = m(x), m.last_attention
    ref, A = paper_frame_attention(m.double(), x.double())
    assert (A < 1e-13).any()  # some weights far below their row's largest
    assert th.allclose(out.double(), ref, atol=1e-4, rtol=1e-4)
    assert th.allclose(weights.double(), A, atol=1e-6)
    # The same for the variants' attention block (Feature-Attention's, which the others share).
    th.manual_seed(7)
    feature = FeatureAttentionExtractor(box(FRAMES * D), frame_stack=FRAMES, **SMALL)
    for p in feature.parameters():
        p.data.normal_(0, 2.0)
    z_hat = feature.attend(feature.newest_frame(x))
    assert (feature.last_attention < 1e-30).any()  # some weights in or below the subnormal range
    assert th.allclose(z_hat.double(), feature_attention_reference(feature.double(), x.double()), atol=1e-4, rtol=1e-4)
    # The softmax with subnormals flushed (every attention arch) leaves backward finite.
    for cls in ATTENTION_CLASSES:
        net = cls(box(FRAMES * D), frame_stack=FRAMES, **SMALL)
        for p in net.parameters():
            p.data.normal_(0, 2.0)
        net(x).sum().backward()
        assert all(th.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None)


@pytest.mark.parametrize(("core", "group"), [("c", None), ("torch", None), ("torch", (3, 1)), ("torch", (1, 1))],
                         indirect=["core"])
def test_frame_attention_float32_gradients_match_the_papers_equations_to_1e_5(core: str, group: tuple[int, int] | None,
                                                                             monkeypatch) -> None:
    # The C kernel runs sample by sample; the torch path runs the batch in groups of samples (cache-sized
    # attention weights): in one group, in groups of 3 of 16 samples (the last one short) and of 1. Either
    # way, outputs, weights and gradients are the plain equations'.
    from fa_cli.nets import kernels

    per_sample = D * D * SMALL["heads"]
    if group is not None:
        monkeypatch.setattr(kernels, "_ATTENTION_GROUP_VALUES", group[0] * per_sample)
        monkeypatch.setattr(kernels, "_ATTENTION_GROUP_SAMPLES", group[1])
    assert len(kernels._sample_groups(16, per_sample)) == {None: 1, (3, 1): 6, (1, 1): 16}[group]
    th.manual_seed(11)
    m = FrameAttentionExtractor(box(FRAMES * D), frame_stack=FRAMES, **SMALL)
    for p in m.parameters():
        p.data.normal_(0, 0.3)
    x = stacked(16, seed=11, scale=3.0).requires_grad_(True)
    weights = th.randn(16, SMALL["features_dim"])
    (m(x) * weights).sum().backward()
    ours = {name: p.grad.clone() for name, p in m.named_parameters()}
    ours_x, ours_attention = x.grad.clone(), m.last_attention.clone()
    with th.no_grad():
        no_grad_out = m(x)
    m.zero_grad()
    x.grad = None
    reference, A = paper_frame_attention(m, x)
    (reference * weights).sum().backward()
    assert th.allclose(no_grad_out, reference, atol=1e-6) and th.allclose(ours_attention, A, atol=1e-6)
    for name, p in m.named_parameters():
        assert th.allclose(ours[name], p.grad, atol=1e-5, rtol=1e-5), (name, (ours[name] - p.grad).abs().max())
    assert th.allclose(ours_x, x.grad, atol=1e-5, rtol=1e-5)


def test_sample_groups_cover_the_batch_in_equal_groups() -> None:
    from fa_cli.nets.kernels import _sample_groups

    def sizes(batch: int, tokens: int) -> list[int]:
        groups = _sample_groups(batch, tokens * tokens * 4)
        assert groups[0][0] == 0 and groups[-1][1] == batch
        assert all(b == c for (_, b), (c, _) in zip(groups, groups[1:]))  # contiguous, no overlap
        return [stop - start for start, stop in groups]

    assert sizes(64, 28) == [64]  # a LunarLander minibatch at 20 noisy dims: one group
    assert sizes(64, 48) == [32, 32] and sizes(64, 68) == [16] * 4
    assert sizes(64, 108) == [8] * 8  # at 100 noisy dims: 8 samples is the smallest group
    assert sizes(16, 28) == [16] and sizes(5, 108) == [5]  # a rollout and an evaluation step: one group
    assert sizes(100, 108) == [8] * 12 + [4]
    assert _sample_groups(0, 28 * 28 * 4) == [(0, 0)]  # an empty batch is one empty group


@pytest.mark.parametrize("cls", ATTENTION_CLASSES)
def test_forward_without_autograd_is_the_same_function(cls: type, core: str) -> None:
    th.manual_seed(9)
    m = cls(box(FRAMES * D), frame_stack=FRAMES, **SMALL)
    x = stacked(16, seed=9, scale=5.0)
    out = m(x)
    weights = m.last_attention.clone()
    with th.no_grad():
        assert th.allclose(m(x), out, atol=1e-6)
        assert th.allclose(m.last_attention, weights, atol=1e-7)
    with th.inference_mode():
        assert th.allclose(m(x), out, atol=1e-6)
    # The weights of the last no-grad forward: (B, heads, d, d), each head's rows summing to 1.
    with th.no_grad():
        m(x[:3])
    assert m.last_attention.shape == (3, SMALL["heads"], D, D) and not m.last_attention.requires_grad
    assert th.allclose(m.last_attention.sum(-1), th.ones(3, SMALL["heads"], D), atol=1e-6)


@pytest.mark.parametrize("cls", ATTENTION_CLASSES)
def test_forward_without_autograd_follows_the_weights(cls: type) -> None:
    """The folded weights kept for no-grad forwards are formed again after training steps and loads."""
    th.manual_seed(10)
    m = cls(box(FRAMES * D), frame_stack=FRAMES, **SMALL)
    x = stacked(8, seed=10)
    optimizer = th.optim.Adam(m.parameters(), lr=0.05, fused=True)  # fused Adam does not bump tensors' versions

    def fresh() -> th.Tensor:  # the same weights in a new module: nothing kept
        other = cls(box(FRAMES * D), frame_stack=FRAMES, **SMALL)
        other.load_state_dict(m.state_dict())
        with th.no_grad():
            return other(x)

    for _ in range(3):
        with th.no_grad():
            m(x)
        optimizer.zero_grad()
        m(x).pow(2).sum().backward()
        optimizer.step()
        with th.no_grad():
            assert th.equal(m(x), fresh())
    # A no-grad forward between backward and step (folds of the old weights) does not outlive the step.
    optimizer.zero_grad()
    m(x).pow(2).sum().backward()
    with th.no_grad():
        m(x)
    optimizer.step()
    with th.no_grad():
        assert th.equal(m(x), fresh())
    state = {k: v + 0.1 for k, v in m.state_dict().items()}
    m.load_state_dict(state)
    with th.no_grad():
        assert th.equal(m(x), fresh())
    with th.no_grad():
        for p in m.parameters():
            p.mul_(0.5)  # an in-place op bumps the version
        assert th.equal(m(x), fresh())


@pytest.mark.parametrize("bias", [True, False])
def test_cached_transpose_linear_is_nn_linear(bias: bool) -> None:
    """The same parameters and initialisation as nn.Linear, its forward with autograd, and without
    autograd the same products to rounding, from a copy of W^T that follows the weights."""
    th.manual_seed(11)
    ours = CachedTransposeLinear(40, 6, bias=bias)
    th.manual_seed(11)
    reference = nn.Linear(40, 6, bias=bias)
    assert ours.state_dict().keys() == reference.state_dict().keys()
    assert all(th.equal(ours.state_dict()[k], v) for k, v in reference.state_dict().items())
    x, tokens = th.randn(7, 40), th.randn(5, 3, 40).transpose(0, 1)  # rows, and a 3-D batch (not contiguous)
    assert th.equal(ours(x), reference(x))  # with autograd: nn.Linear's own forward
    optimizer = th.optim.Adam(ours.parameters(), lr=0.05, fused=True)  # in place, versions not bumped
    for _ in range(2):
        with th.no_grad():
            for batch in (x, tokens):
                assert th.allclose(ours(batch), th.nn.functional.linear(batch, ours.weight, ours.bias), atol=1e-6)
        optimizer.zero_grad()
        ours(x).pow(2).sum().backward()
        optimizer.step()
    ours.load_state_dict(reference.state_dict())
    with th.no_grad():
        assert th.allclose(ours(x), reference(x), atol=1e-6)


def test_g_reads_the_tokens_through_a_cached_transpose_linear() -> None:
    for cls in (FrameAttentionExtractor, FeatureAttentionExtractor):
        m = cls(box(FRAMES * D), frame_stack=FRAMES, **SMALL)
        assert type(m.mlp[0]) is CachedTransposeLinear and type(m.mlp[2]) is nn.Linear


@pytest.mark.parametrize("cls", ATTENTION_CLASSES)
def test_subnormal_flush_is_local_to_the_extractors(cls: type, core: str) -> None:
    tiny = 2.2250738585072014e-308  # a variable, so the product is computed at run time
    m = cls(box(FRAMES * D), frame_stack=FRAMES, **SMALL)
    m(stacked(4)).sum().backward()
    with th.no_grad():
        m(stacked(4))
    assert tiny * 0.5 != 0.0  # flushing is off again, after forward, backward and a no-grad forward
    if th.set_flush_denormal(True):  # on where supported: the extractors leave it on
        try:
            m(stacked(4)).sum().backward()
            assert tiny * 0.5 == 0.0
        finally:
            th.set_flush_denormal(False)


REFERENCE_STATE = {  # parameter names and shapes of the reference layout (checkpoints of long runs load)
    FrameAttentionExtractor: {
        "position": (D, FRAMES), "embed.weight": (8, FRAMES), "embed.bias": (8,), "qkv.weight": (24, 8),
        "out_proj.weight": (8, 8), "mlp.0.weight": (6, D * 8), "mlp.0.bias": (6,), "mlp.2.weight": (4, 6),
        "mlp.2.bias": (4,),
    },
    FeatureAttentionExtractor: {
        "token_weight": (D, 8), "token_bias": (D, 8), "qkv.weight": (24, 8), "out_proj.weight": (8, 8),
        "mlp.0.weight": (6, D * 8), "mlp.0.bias": (6,), "mlp.2.weight": (4, 6), "mlp.2.bias": (4,),
    },
}


@pytest.mark.parametrize("cls", list(REFERENCE_STATE))
def test_state_dict_layout_is_the_reference_one(cls: type) -> None:
    m = cls(box(FRAMES * D), frame_stack=FRAMES, **SMALL)
    assert {k: tuple(v.shape) for k, v in m.state_dict().items()} == REFERENCE_STATE[cls]
    with th.no_grad():
        m(stacked(2))  # what a forward keeps (folded weights, last attention) is not state
    reference = {k: th.randn(shape) for k, shape in REFERENCE_STATE[cls].items()}
    m.load_state_dict(reference, strict=True)
    assert all(th.equal(m.state_dict()[k], v) for k, v in reference.items())


# --------------------------------------------------------------------------- variants


@pytest.mark.parametrize("cls", [FeatureAttentionExtractor, SelectiveAttentionExtractor, HardGatedAttentionExtractor])
def test_variant_shapes_and_attention_over_the_newest_frame(cls: type) -> None:
    th.manual_seed(4)
    m = cls(box(FRAMES * D), frame_stack=FRAMES, **SMALL)
    x = stacked(6, seed=4)
    out = m(x)
    assert out.shape == (6, SMALL["features_dim"])
    assert m.last_attention.shape == (6, SMALL["heads"], D, D)
    assert th.allclose(m.last_attention.sum(-1), th.ones(6, SMALL["heads"], D), atol=1e-6)
    # Tokens are the newest frame's features: older frames do not change the output.
    older_changed = x.clone()
    older_changed[:, : (FRAMES - 1) * D] += 3.0
    assert th.allclose(m(older_changed), out)
    newest_changed = x.clone()
    newest_changed[:, -D:] += 3.0
    assert not th.allclose(m(newest_changed), out)


@pytest.mark.parametrize("cls", [FeatureAttentionExtractor, SelectiveAttentionExtractor])
def test_variant_gradients_are_exact(cls: type) -> None:
    th.manual_seed(5)
    m = cls(box(FRAMES * D), frame_stack=FRAMES, **SMALL).double()
    x = stacked(3, seed=5, dtype=th.float64).requires_grad_(True)
    assert th.autograd.gradcheck(m, (x,), eps=1e-6, atol=1e-5)
    m(x.detach()).sum().backward()
    for name, p in m.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def feature_attention_reference(m: FeatureAttentionExtractor, x: th.Tensor) -> th.Tensor:
    """token_i = x_i w_i + b_i, then the paper's attention block, written out."""
    batch, heads, d_model = x.shape[0], m.heads, m.d_model
    d_k = d_model // heads
    newest = x[:, -D:]
    tokens = newest[:, :, None] * m.token_weight + m.token_bias  # (B, d, d_model)
    q, k, v = (th.einsum("bim,km->bik", tokens, w).view(batch, D, heads, d_k) for w in m.qkv.weight.chunk(3))
    A = th.softmax(th.einsum("bihk,bjhk->bhij", q, k) / math.sqrt(d_k), dim=-1)
    U = th.einsum("bhij,bjhk->bihk", A, v).reshape(batch, D, d_model)
    return U @ m.out_proj.weight.T


def test_feature_attention_forward_is_its_equations() -> None:
    th.manual_seed(6)
    m = FeatureAttentionExtractor(box(FRAMES * D), frame_stack=FRAMES, **SMALL).double()
    x = stacked(4, seed=6, dtype=th.float64)
    z_hat = feature_attention_reference(m, x)
    assert th.allclose(m(x), m.mlp(th.relu(z_hat).flatten(1)), atol=1e-10)


def test_selective_attention_passes_a_narrow_bottleneck() -> None:
    m = SelectiveAttentionExtractor(box(FRAMES * D), frame_stack=FRAMES, bottleneck=3, **SMALL)
    assert m.bottleneck.out_features == 3 and m.mlp[0].in_features == 3
    assert m.bottleneck.in_features == D * SMALL["d_model"]


def test_hard_gate_is_zero_or_one_and_straight_through() -> None:
    th.manual_seed(7)
    m = HardGatedAttentionExtractor(box(FRAMES * D), frame_stack=FRAMES, **SMALL).double()
    x = stacked(64, seed=7, dtype=th.float64).requires_grad_(True)
    out = m(x)
    gates = m.last_gates
    assert gates.shape == (64, D)
    assert set(gates.unique().tolist()) == {0.0, 1.0}  # hard, and both choices occur
    # The forward is exactly the documented overwrite, with the hard gates.
    readout = th.einsum("bim,imk->bik", feature_attention_reference(m, x), m.readout_weight) + m.readout_bias
    attended, logit = readout.unbind(-1)
    assert th.equal(gates, (logit > 0).double())
    newest = x[:, -D:]
    assert th.allclose(out, m.mlp(gates * attended + (1 - gates) * newest), atol=1e-10)
    # Gradients pass the gate (straight-through): the gate logit's read-out gets some.
    out.sum().backward()
    gate_grad = m.readout_weight.grad[..., 1]
    assert gate_grad.abs().sum() > 0
    for name, p in m.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert x.grad[:, -D:].abs().sum() > 0 and x.grad[:, :-D].abs().sum() == 0


# --------------------------------------------------------------------------- policies, PPO, save/load


def lunar_env(frame_stack: int = 4) -> VecFrameStack:
    venv = DummyVecEnv([lambda: gym.make("LunarLanderContinuous-v3", render_mode=None)])
    venv.seed(0)
    return VecFrameStack(venv, frame_stack)


PRESET_POLICY_KWARGS = {"net_arch": {"pi": [64, 64], "vf": [64, 64]}, "activation_fn": "tanh"}


def tiny_ppo(arch: str, attention_in: str = "actor", arch_kwargs: dict | None = None) -> PPO:
    policy, policy_kwargs = policy_for(arch, PRESET_POLICY_KWARGS, arch_kwargs or {}, attention_in, frame_stack=4)
    return PPO(policy, lunar_env(), n_steps=64, batch_size=32, n_epochs=2, policy_kwargs=policy_kwargs, seed=0, device="cpu")


def attention_modules(module: nn.Module) -> list[nn.Module]:
    return [m for m in module.modules() if isinstance(m, (*ATTENTION_CLASSES, nn.MultiheadAttention))]


def test_actor_only_critic_reads_the_flat_observation() -> None:
    model = tiny_ppo("frame_attention", "actor")
    policy = model.policy
    assert isinstance(policy, ActorOnlyAttentionPolicy)
    assert isinstance(policy.pi_features_extractor, FrameAttentionExtractor)
    assert isinstance(policy.vf_features_extractor, FlattenExtractor)
    critic = [policy.vf_features_extractor, policy.mlp_extractor.value_net, policy.value_net]
    assert all(not attention_modules(part) for part in critic)
    # The critic is the preset's MLP on the F*d stacked values; the actor's MLP reads the latent.
    value_layers = [m for m in policy.mlp_extractor.value_net if isinstance(m, nn.Linear)]
    assert [(m.in_features, m.out_features) for m in value_layers] == [(32, 64), (64, 64)]
    assert policy.mlp_extractor.policy_net[0].in_features == ARCH_DEFAULTS["frame_attention"]["features_dim"]
    assert isinstance(policy.mlp_extractor.value_net[1], nn.Tanh)
    # Every parameter, the critic's included, is in the optimizer.
    optimized = {id(p) for group in policy.optimizer.param_groups for p in group["params"]}
    assert optimized == {id(p) for p in policy.parameters()}
    model.learn(64)
    assert actor_attention(policy).shape[1:] == (4, 8, 8)


def test_attention_in_both_gives_the_critic_its_own_attention() -> None:
    model = tiny_ppo("frame_attention", "both")
    policy = model.policy
    assert type(policy) is ActorCriticPolicy and not policy.share_features_extractor
    assert isinstance(policy.vf_features_extractor, FrameAttentionExtractor)
    assert policy.vf_features_extractor is not policy.pi_features_extractor
    optimized = {id(p) for group in policy.optimizer.param_groups for p in group["params"]}
    assert {id(p) for p in policy.vf_features_extractor.parameters()} <= optimized


@pytest.mark.parametrize(
    ("arch", "attention_in"),
    [(arch, "actor") for arch in ARCHS] + [("frame_attention", "both")],
)
def test_save_load_gives_identical_deterministic_actions(arch: str, attention_in: str, tmp_path: Path) -> None:
    model = tiny_ppo(arch, attention_in)
    model.learn(128)
    obs = model.env.reset()  # a real stacked observation, plus random ones
    probe = np.concatenate([obs, np.random.default_rng(0).normal(size=(15, obs.shape[1])).astype(np.float32)])
    actions, _ = model.predict(probe, deterministic=True)
    model.save(tmp_path / "model.zip")
    loaded = PPO.load(tmp_path / "model.zip", device="cpu")
    assert type(loaded.policy) is type(model.policy)
    again, _ = loaded.predict(probe, deterministic=True)
    np.testing.assert_array_equal(actions, again)
    with th.no_grad():
        values = model.policy.predict_values(th.as_tensor(probe))
        values_again = loaded.policy.predict_values(th.as_tensor(probe))
    assert th.equal(values, values_again)


def test_actor_attention_is_none_for_mlp() -> None:
    model = tiny_ppo("mlp")
    model.predict(model.env.reset(), deterministic=True)
    assert actor_attention(model.policy) is None
    assert actor_attention(model) is None


# --------------------------------------------------------------------------- policy_for and arch_kwargs


def test_policy_for_mlp_resolves_the_activation_and_keeps_net_arch() -> None:
    policy, kwargs = policy_for("mlp", PRESET_POLICY_KWARGS, {}, "actor", 4)
    assert policy == "MlpPolicy"
    assert kwargs == {
        "net_arch": {"pi": [64, 64], "vf": [64, 64]},
        "activation_fn": nn.Tanh,
        "optimizer_kwargs": {"eps": 1e-5, "fused": True},
    }
    assert PRESET_POLICY_KWARGS["activation_fn"] == "tanh"  # the caller's dict is untouched


@pytest.mark.parametrize("arch", ["mlp", "frame_attention"])
def test_every_arch_gets_fused_adam_with_sb3s_eps(arch: str) -> None:
    optimizer = tiny_ppo(arch).policy.optimizer
    assert type(optimizer) is th.optim.Adam
    assert optimizer.defaults["fused"] is True and optimizer.defaults["eps"] == 1e-5
    # A spec's own optimizer settings are kept; only fused is added.
    _, kwargs = policy_for(arch, {"optimizer_kwargs": {"eps": 1e-8}}, {}, "actor", 4)
    assert kwargs["optimizer_kwargs"] == {"eps": 1e-8, "fused": True}
    _, kwargs = policy_for(arch, {"optimizer_kwargs": {"fused": False}}, {}, "actor", 4)
    assert kwargs["optimizer_kwargs"] == {"fused": False}
    _, kwargs = policy_for(arch, {"optimizer_class": th.optim.SGD}, {}, "actor", 4)
    assert "optimizer_kwargs" not in kwargs


@pytest.mark.parametrize("name, cls", [("relu", nn.ReLU), ("tanh", nn.Tanh), ("elu", nn.ELU), ("leaky_relu", nn.LeakyReLU)])
def test_activation_names(name: str, cls: type) -> None:
    _, kwargs = policy_for("frame_attention", {"activation_fn": name}, {}, "actor", 4)
    assert kwargs["activation_fn"] is cls


def test_policy_for_attention_merges_arch_kwargs_over_defaults() -> None:
    policy, kwargs = policy_for("selective_attention", {"ortho_init": False}, {"bottleneck": 4}, "actor", 3)
    assert policy is ActorOnlyAttentionPolicy
    assert kwargs["features_extractor_class"] is SelectiveAttentionExtractor
    assert kwargs["features_extractor_kwargs"] == {**ARCH_DEFAULTS["selective_attention"], "bottleneck": 4, "frame_stack": 3}
    assert kwargs["ortho_init"] is False
    policy, kwargs = policy_for("hard_gated_attention", {}, {}, "both", 2)
    assert policy is ActorCriticPolicy and kwargs["share_features_extractor"] is False


def test_bad_arch_kwargs_are_config_errors() -> None:
    with pytest.raises(ConfigError, match=r"'bottleneck'.*allowed: d_model, heads, out_dim, features_dim"):
        validate_arch_kwargs("frame_attention", {"bottleneck": 8})
    with pytest.raises(ConfigError, match="'d_model'.*mlp"):
        policy_for("mlp", {}, {"d_model": 32}, "actor", 1)
    with pytest.raises(ConfigError, match=r"d_model \(30\) must be divisible by heads \(4\)"):
        validate_arch_kwargs("feature_attention", {"d_model": 30})
    with pytest.raises(ConfigError, match="heads must be an integer >= 1"):
        validate_arch_kwargs("frame_attention", {"heads": 0})
    with pytest.raises(ConfigError, match="unknown arch 'lstm'"):
        validate_arch_kwargs("lstm", {})
    with pytest.raises(ConfigError, match="unknown activation_fn 'swish'"):
        policy_for("mlp", {"activation_fn": "swish"}, {}, "actor", 1)
    with pytest.raises(ConfigError, match="unknown attention_in 'critic'"):
        policy_for("frame_attention", {}, {}, "critic", 4)
    with pytest.raises(ConfigError, match="features_extractor_class is set by arch"):
        policy_for("frame_attention", {"features_extractor_class": FlattenExtractor}, {}, "actor", 4)
    assert validate_arch_kwargs("frame_attention", {"d_model": 32, "heads": 8})["d_model"] == 32
