"""The attention's C kernels: the same functions as the torch path at the paper's sizes and off them, built once, and a fallback."""

from __future__ import annotations

import copy
import shutil
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from fa_cli.nets import native
from fa_cli.nets import kernels
from fa_cli.nets.frame_attention import FrameAttentionExtractor
from fa_cli.nets.registry import EXTRACTORS

th.set_num_threads(1)

needs_compiler = pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler (cc) on this machine")


@pytest.fixture
def fresh_native(monkeypatch: pytest.MonkeyPatch, tmp_path: Path):
    """:mod:`fa_cli.nets.native` building into an empty cache of its own, loaded anew (and again after the test)."""
    monkeypatch.setenv("FA_NATIVE_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("FA_NATIVE", raising=False)
    monkeypatch.delenv("CC", raising=False)
    native._loaded.cache_clear()
    yield tmp_path / "cache"
    native._loaded.cache_clear()


def _paper_sized(seed: int, cls: type = FrameAttentionExtractor) -> tuple[th.nn.Module, th.Tensor]:
    """The default sizes on LunarLander with 20 noisy dims: 28 tokens, F = 4, 4 heads, d_model 64; a minibatch of 64."""
    th.manual_seed(seed)
    frames, tokens = 4, 28
    m = cls(gym.spaces.Box(-np.inf, np.inf, (frames * tokens,), np.float32), frame_stack=frames)
    for p in m.parameters():  # away from init, so the scores spread as trained ones do
        p.data.normal_(0, 0.3)
    x = th.randn(64, frames * tokens) * 3.0
    return m, x


# The attention weights are exp(logit - max) of logits in the tens, so a float32 rounding of a logit
# moves a weight by up to |logit| x 6e-8; the kernel is compiled with -march=native, so how it
# rounds depends on the CPU. Measured: within 1e-5 on AVX2 machines, 1.04e-5 on an AVX-512 one.
ATTENTION_TOLERANCE = 2e-5


def _tolerance(name: str) -> float:
    return ATTENTION_TOLERANCE if name == "attention" else 1e-5


def _evaluate(m: th.nn.Module, x: th.Tensor) -> tuple[th.Tensor, ...]:
    """Output, attention, no-grad output, and the gradients of every parameter and of x."""
    x = x.clone().requires_grad_(True)
    m.zero_grad()
    out = m(x)
    attention = m.last_attention.clone()
    (out * th.linspace(-1.0, 1.0, out.numel()).view_as(out)).sum().backward()
    with th.no_grad():
        no_grad = m(x)
    return (out.detach(), attention, no_grad, x.grad, *(p.grad.clone() for p in m.parameters()))


def _assert_the_kernel_within_1e_5_of_float64(m: th.nn.Module, x: th.Tensor, monkeypatch) -> None:
    """Every tensor of :func:`_evaluate` with the C kernel within 1e-5 of its scale of a float64
    evaluation (the torch path, which gradcheck and tests/test_nets.py check)."""
    with_c = _evaluate(m, x)
    monkeypatch.setenv("FA_NATIVE", "0")
    exact = _evaluate(copy.deepcopy(m).double(), x.double())
    names = ["output", "attention", "no-grad output", "x", *(name for name, _ in m.named_parameters())]
    for name, c, e in zip(names, with_c, exact):
        assert (c.double() - e).abs().max() <= _tolerance(name) * e.abs().max(), (name, (c.double() - e).abs().max(), e.abs().max())


@needs_compiler
@pytest.mark.parametrize("arch", list(EXTRACTORS))
def test_the_c_kernel_is_the_torch_paths_function_at_the_papers_sizes(arch: str, fresh_native, monkeypatch) -> None:
    # Both paths are checked against the plain equations in tests/test_nets.py (at small sizes, where the
    # einsum reference is cheap); here the C kernel meets the torch path at the sizes the runs use.
    assert native.describe().startswith("C kernel attention-")
    m, x = _paper_sized(0, EXTRACTORS[arch])
    with_c = _evaluate(m, x)
    monkeypatch.setenv("FA_NATIVE", "0")
    assert native.kernels() is None and native.describe() == "torch ops (FA_NATIVE=0)"
    with_torch = _evaluate(m, x)
    names = ["output", "attention", "no-grad output", "x", *(name for name, _ in m.named_parameters())]
    for name, c, t in zip(names, with_c, with_torch):
        # To 1e-5 of each tensor's scale: outputs reach the hundreds, and a ReLU's input that cancels to
        # about 0 keeps the absolute rounding of its terms.
        assert (c - t).abs().max() <= _tolerance(name) * t.abs().max(), (name, (c - t).abs().max(), t.abs().max())
    assert (with_c[1] == 0).any()  # spread scores: some weights are flushed to 0, on both paths alike


@needs_compiler
@pytest.mark.parametrize("arch", ["feature_attention", "selective_attention"])
def test_the_variants_kernel_is_within_1e_5_of_a_float64_evaluation(arch: str, fresh_native, monkeypatch) -> None:
    # The kernel sums a score's four terms (x_i x_j M1 + x_i M2 + x_j M3 + M4) where the torch path sums
    # q . k, so the two round differently; each must stay as close to the exact function. (Hard-Gated
    # Attention's 0/1 gate can flip on a rounding, so its float64 evaluation is not a reference.)
    m, x = _paper_sized(0, EXTRACTORS[arch])
    _assert_the_kernel_within_1e_5_of_float64(m, x, monkeypatch)


@needs_compiler
@pytest.mark.parametrize("arch", [arch for arch in EXTRACTORS if arch != "frame_attention"])
@pytest.mark.parametrize(("tokens", "d_model", "heads"), [(5, 12, 3), (9, 48, 2), (16, 32, 1)])
def test_the_variants_kernel_at_sizes_off_its_vector_width(arch, tokens, d_model, heads, fresh_native, monkeypatch) -> None:
    # Tokens not a multiple of 8 (the keys' padding), heads of 4, 24 and 32 values (the products'
    # plain loops, 8 columns at a time, and 16), and a frame stack of 3 (the newest frame a strided view).
    th.manual_seed(tokens)
    m = EXTRACTORS[arch](gym.spaces.Box(-np.inf, np.inf, (3 * tokens,), np.float32), frame_stack=3, d_model=d_model,
                         heads=heads)
    for p in m.parameters():
        p.data.normal_(0, 0.3)
    x = th.randn(13, 3 * tokens) * 3.0  # 13 samples: one group of feature_core's 8 and a part of one
    with_c = _evaluate(m, x)
    m.zero_grad()
    (m(x) * th.linspace(-1.0, 1.0, with_c[0].numel()).view_as(with_c[0])).sum().backward()  # x without a gradient
    assert all(th.equal(p.grad, g) for p, g in zip(m.parameters(), with_c[4:]))
    monkeypatch.setenv("FA_NATIVE", "0")
    with_torch = _evaluate(m, x)
    names = ["output", "attention", "no-grad output", "x", *(name for name, _ in m.named_parameters())]
    for name, c, t in zip(names, with_c, with_torch):
        assert (c - t).abs().max() <= 1e-5 * t.abs().max(), (name, (c - t).abs().max(), t.abs().max())


@needs_compiler
@pytest.mark.parametrize("frames", [1, 2, 3, 5, 6])
@pytest.mark.parametrize(("tokens", "d_model", "heads"), [(28, 64, 4), (9, 12, 3)])
def test_frame_attentions_kernel_at_every_frame_stack(frames, tokens, d_model, heads, fresh_native, monkeypatch) -> None:
    # The paper's stack sweep (F = 1 to 6) at the runs' sizes and at odd ones: the queries' and the
    # output projection's products at K = heads * F of 3 to 24 columns (the plain loops, 8 at a time
    # and 16), the 4 x 4 transposes and the scalar ones, and 9 tokens (rows left over from blocks of 4).
    # Against a float64 evaluation (the torch path, which tests/test_nets.py checks against the plain
    # equations): the torch path's own float32 rounding reaches 1e-5 of a gradient's scale at F = 5.
    th.manual_seed(frames)
    m = FrameAttentionExtractor(gym.spaces.Box(-np.inf, np.inf, (frames * tokens,), np.float32), frame_stack=frames,
                                d_model=d_model, heads=heads)
    for p in m.parameters():
        p.data.normal_(0, 0.3)
    _assert_the_kernel_within_1e_5_of_float64(m, th.randn(7, frames * tokens) * 3.0, monkeypatch)


def _close(got: th.Tensor, want: th.Tensor) -> bool:
    return bool((got - want).abs().max() <= 1e-5 * want.abs().max())


@needs_compiler
@pytest.mark.parametrize(("d_model", "heads", "frames"), [(64, 4, 4), (12, 3, 3)])
def test_frame_attentions_fold_in_c_is_the_torch_fold(d_model, heads, frames) -> None:
    # The products of the weights (fa_fold) and their backward, at the paper's sizes and off the vector widths.
    th.manual_seed(d_model)
    weights = (th.randn(d_model, frames), th.randn(d_model), th.randn(3 * d_model, d_model), th.randn(d_model, d_model))
    with_c = kernels._native_fold(native.kernels(), *weights, frames, heads)
    with_torch = kernels._frame_attention_fold(*weights, frames, heads)
    assert all(_close(c, t) for c, t in zip(with_c, with_torch))
    grads = (th.randn(frames + 1, heads * frames), th.randn(heads * frames, d_model), th.randn(d_model))
    back_c = kernels._native_fold_backward(native.kernels(), *grads, with_c[0], *weights, frames, heads)
    back_torch = kernels._frame_attention_fold_backward(*grads, with_torch[0], *weights, frames, heads)
    assert all(_close(c, t) for c, t in zip(back_c, back_torch))


@needs_compiler
@pytest.mark.parametrize(("tokens", "d_model", "heads"), [(28, 64, 4), (5, 12, 3), (9, 48, 2)])
def test_the_variants_fold_and_hard_gated_read_out_in_c_are_the_torch_ops(tokens, d_model, heads) -> None:
    th.manual_seed(tokens)
    d_k = d_model // heads
    token_weight, token_bias = th.randn(tokens, d_model, requires_grad=True), th.randn(tokens, d_model, requires_grad=True)
    qkv_weight = th.randn(3 * d_model, d_model, requires_grad=True)
    weights = (token_weight, token_bias, qkv_weight)

    def torch_fold() -> tuple[th.Tensor, th.Tensor]:
        qkv = (th.cat((token_weight, token_bias)) @ qkv_weight.T).view(2 * tokens, 3, heads, d_k).permute(1, 2, 0, 3)
        return qkv[0] @ qkv[1].transpose(1, 2) * d_k**-0.5, qkv[2]

    grad_pair, grad_value = th.randn(heads, 2 * tokens, 2 * tokens), th.randn(heads, 2 * tokens, d_k)
    results = []
    for fold in (lambda: kernels.NativeVariantFold.apply(native.kernels(), *weights, heads), torch_fold):
        pair, value = fold()
        grads = th.autograd.grad((pair, value), weights, (grad_pair, grad_value))
        results.append((pair, value, *grads))
    assert all(_close(c, t) for c, t in zip(*results))
    # Hard-Gated Attention's read-out, two dot products per feature.
    u = th.randn(7, tokens, d_model, requires_grad=True)
    readout_weight, readout_bias = th.randn(tokens, 2, d_model, requires_grad=True), th.randn(tokens, 2, requires_grad=True)
    grad_out = th.randn(7, tokens, 2)
    results = []
    for readout in (lambda: kernels.NativeReadout.apply(native.kernels(), u, readout_weight, readout_bias),
                    lambda: th.einsum("bin,ikn->bik", u, readout_weight) + readout_bias):
        out = readout()
        results.append((out, *th.autograd.grad(out, (u, readout_weight, readout_bias), grad_out)))
    assert all(_close(c, t) for c, t in zip(*results))


@needs_compiler
def test_the_library_is_built_once_per_source_and_reused(fresh_native, monkeypatch, tmp_path) -> None:
    assert native.kernels() is not None
    (library,) = fresh_native.glob("attention-*.so")
    built = library.stat().st_mtime_ns
    native._loaded.cache_clear()
    assert native.kernels() is not None  # a second process finds it built
    assert list(fresh_native.glob("*.so")) == [library] and library.stat().st_mtime_ns == built
    # A changed source is another library, built next to the first.
    changed = tmp_path / "attention.c"
    changed.write_text(native.SOURCE.read_text() + "\n/* changed */\n")
    monkeypatch.setattr(native, "SOURCE", changed)
    native._loaded.cache_clear()
    assert native.kernels() is not None and len(list(fresh_native.glob("*.so"))) == 2
    assert not list(fresh_native.rglob("tmp*"))  # nothing half-built left behind


@pytest.mark.parametrize(("compiler", "reason"), [
    ("no-such-cc", "torch ops (no C compiler: no-such-cc not found)"),
    ("false", "torch ops (building attention.c failed"),
])
def test_without_a_working_compiler_the_torch_path_runs(fresh_native, monkeypatch, compiler, reason) -> None:
    monkeypatch.setenv("CC", compiler)
    assert native.kernels() is None and native.describe().startswith(reason)
    m, x = _paper_sized(1)
    out = m(x)
    monkeypatch.setenv("FA_NATIVE", "0")
    assert th.equal(out, m(x))  # the same torch ops as with the kernel turned off
    assert not list(fresh_native.glob("*.so"))


def test_every_attempt_says_which_attention_ran_it_and_fa_logs_shows_it(tmp_path: Path, sqlite_url: str) -> None:
    from conftest import run_fa
    from test_tensorboard import plan

    from fa_cli import host as provenance
    from fa_cli.attempts import start_attempt
    from fa_cli.queue import claim
    from fa_cli.db.engine import open_store

    plan(tmp_path, sqlite_url, arch='"frame_attention"')
    store = open_store(sqlite_url)
    start_attempt(store, claim(store, "here/1"), provenance=provenance.collect(native.describe()))
    store.dispose()
    assert provenance.collect(native.describe())["attention_core"] == native.describe()
    shown = run_fa("logs", "1", "--db", sqlite_url)
    assert shown.returncode == 0, shown.stderr
    assert f"worker here/1; attention: {native.describe()}" in shown.stdout
