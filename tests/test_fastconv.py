"""FastConv: same parameters and forward as ``nn.Conv``; gradients equal the default path.

The weight gradient is an im2col GEMM (``jpanocal.models.fastconv.weight_grad``), checked
against a float64 NumPy definition and against ``jax.grad`` through ``nn.Conv``.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import oracles
from jpanocal.models import fastconv
from jpanocal.models.convbase import normalise_padding
from jpanocal.models.fastconv import FastConv, conv2d, weight_grad

# float32 GEMM vs. float32 XLA convolution: different summation orders over up to 16k
# pixels give ~1e-7..1e-6 relative (√N·eps ≈ 8e-6 would bound a sequential sum over
# 16,384 terms); the bar is 1e-5. Measured at most 3.7e-7 (the vmap test).
RTOL = 1e-5

CASES = [
    ((3, 3), ((1, 1), (1, 1))),  # the UNet's call
    ((3, 3), "SAME"),
    ((1, 1), "SAME"),
    ((3, 3), "VALID"),
    ((5, 3), 2),
]


def _rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30))


def _data(shape=(2, 32, 64, 5), seed=0):
    return jax.random.normal(jax.random.key(seed), shape, jnp.float32)


def _weight_grad_case(ks, padding, h, seeds):
    """An input ``x`` (2×h×24×3), an output cotangent ``g`` (4 channels) for kernel ``ks``
    and ``padding``, the normalised padding and the float64 weight gradient."""
    x = _data((2, h, 24, 3), seed=seeds[0])
    pads = normalise_padding(padding, ks)
    ho = h + sum(pads[0]) - ks[0] + 1
    wo = 24 + sum(pads[1]) - ks[1] + 1
    g = _data((2, ho, wo, 4), seed=seeds[1])
    want = oracles.conv2d_weight_grad(np.asarray(x), np.asarray(g), *ks, pads)
    return x, g, pads, want


def _loss(module):
    # A nonlinear, well-conditioned readout so that the cotangent varies over the pixels.
    def loss(v, x):
        y = module.apply(v, x)
        return jnp.sum(jnp.sin(3.0 * y) + 0.5 * y**2)

    return loss


@pytest.mark.parametrize("use_bias", [True, False], ids=["bias", "nobias"])
@pytest.mark.parametrize("ks,padding", CASES)
def test_params_and_forward_match_nn_conv(ks, padding, use_bias):
    x = _data()
    ref = nn.Conv(7, ks, padding=padding, use_bias=use_bias)
    fast = FastConv(7, ks, padding=padding, use_bias=use_bias)
    v_ref = ref.init(jax.random.key(1), x)
    v_fast = fast.init(jax.random.key(1), x)
    assert jax.tree.structure(v_ref) == jax.tree.structure(v_fast)
    for a, b in zip(jax.tree.leaves(v_ref), jax.tree.leaves(v_fast), strict=True):
        assert a.shape == b.shape and a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(fast.apply(v_ref, x), ref.apply(v_ref, x), rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("use_bias", [True, False], ids=["bias", "nobias"])
@pytest.mark.parametrize("ks,padding", CASES)
def test_gradients_equal_default_path(ks, padding, use_bias, maybe_jit):
    x = _data()
    ref = nn.Conv(7, ks, padding=padding, use_bias=use_bias)
    fast = FastConv(7, ks, padding=padding, use_bias=use_bias)
    v = ref.init(jax.random.key(1), x)
    g_ref = maybe_jit(jax.grad(_loss(ref), argnums=(0, 1)))(v, x)
    g_fast = maybe_jit(jax.grad(_loss(fast), argnums=(0, 1)))(v, x)
    for a, b in zip(jax.tree.leaves(g_fast), jax.tree.leaves(g_ref), strict=True):
        assert a.shape == b.shape
        assert _rel(a, b) < RTOL


@pytest.mark.parametrize(
    "fn",
    [weight_grad, fastconv.weight_grad_flat, fastconv.weight_grad_banded],
    ids=["im2col", "flat", "banded"],
)
@pytest.mark.parametrize("ks,padding", CASES)
def test_weight_grad_matches_float64_definition(ks, padding, fn):
    x, g, pads, want = _weight_grad_case(ks, padding, 16, seeds=(2, 3))
    got = fn(x, g, ks, pads)
    assert got.shape == want.shape
    assert _rel(got, want) < 1e-6


def test_chunked_contraction_is_used_and_exact():
    # 2·64·128 = 16384 pixel rows: split into 4 chunks of 4096.
    assert fastconv._num_chunks(2 * 64 * 128) == 4
    assert fastconv._num_chunks(4095) == 1
    assert fastconv._num_chunks(4097) == 1  # odd: no power-of-two split
    assert fastconv._num_chunks(3 * 8192) == 4  # 8 chunks would be shorter than 4096 rows
    x = _data((2, 64, 128, 3), seed=4)
    g = _data((2, 64, 128, 8), seed=5)
    pads = ((1, 1), (1, 1))
    want = oracles.conv2d_weight_grad(np.asarray(x), np.asarray(g), 3, 3, pads)
    assert _rel(weight_grad(x, g, (3, 3), pads), want) < 1e-6


def test_vmap_over_samples_equals_loop(maybe_jit):
    fast = FastConv(6, (3, 3), padding=((1, 1), (1, 1)))
    xs = _data((3, 1, 8, 16, 4), seed=6)
    v = fast.init(jax.random.key(7), xs[0])
    grad = jax.grad(_loss(fast), argnums=(0, 1))
    batched = maybe_jit(jax.vmap(grad, in_axes=(None, 0)))(v, xs)
    for i in range(3):
        single = grad(v, xs[i])
        for a, b in zip(jax.tree.leaves(batched), jax.tree.leaves(single), strict=True):
            # Relative to the whole gradient: entries that cancel to ~0.5 among ~100s carry
            # absolute rounding of ~1e-5 from the different (batched) summation order.
            assert _rel(a[i], b) < RTOL


def test_grad_of_vmapped_loss_equals_default_path(maybe_jit):
    # Unbatched kernel, batched input: the per-sample weight cotangents must be summed.
    ref = nn.Conv(6, (3, 3), padding=((1, 1), (1, 1)))
    fast = FastConv(6, (3, 3), padding=((1, 1), (1, 1)))
    xs = _data((3, 1, 16, 32, 4), seed=8)
    v = ref.init(jax.random.key(9), xs[0])

    def total(module):
        per = jax.vmap(_loss(module), in_axes=(None, 0))
        return lambda v: per(v, xs).sum()

    g_ref = maybe_jit(jax.grad(total(ref)))(v)
    g_fast = maybe_jit(jax.grad(total(fast)))(v)
    for a, b in zip(jax.tree.leaves(g_fast), jax.tree.leaves(g_ref), strict=True):
        assert _rel(a, b) < RTOL


def test_unbatched_and_extra_leading_dims():
    fast = FastConv(3, (3, 3))
    x = _data((2, 2, 4, 8, 4), seed=10)
    v = fast.init(jax.random.key(0), x)
    y = fast.apply(v, x)
    assert y.shape == (2, 2, 4, 8, 3)
    np.testing.assert_allclose(fast.apply(v, x[1, 0]), y[1, 0], rtol=1e-6, atol=1e-6)


def test_unet_fast_conv_matches_default():
    from jpanocal.models.unet import create_model, init_variables

    # Two levels of the tiny preset keep the two UNet-gradient compilations short.
    default = create_model("tiny", features=(4, 8), bottleneck=8)
    fast = create_model("tiny", features=(4, 8), bottleneck=8, conv="fast")
    v = init_variables(jax.random.key(0), default, h=32, w=64)
    v_fast = init_variables(jax.random.key(0), fast, h=32, w=64)
    assert jax.tree.structure(v) == jax.tree.structure(v_fast)
    x = jax.random.uniform(jax.random.key(1), (2, 32, 64, 3))
    # The forward is lax.conv_general_dilated itself: measured bitwise equal; float32
    # rounding of outputs ≤ 0.05 allows another fusion (was rtol 1e-5, atol 1e-6).
    np.testing.assert_allclose(
        jax.jit(fast.apply)(v, x), jax.jit(default.apply)(v, x), rtol=1e-6, atol=1e-7
    )

    def loss(model):
        return lambda p: jnp.mean(
            model.apply({"params": p, "batch_stats": v["batch_stats"]}, x) ** 2
        )

    g_ref = jax.jit(jax.grad(loss(default)))(v["params"])
    g_fast = jax.jit(jax.grad(loss(fast)))(v["params"])
    for a, b in zip(jax.tree.leaves(g_fast), jax.tree.leaves(g_ref), strict=True):
        assert _rel(a, b) < RTOL


@pytest.mark.parametrize(
    "shape,match",
    [((16, 5), "expected x of shape"), ((2, 16, 16, 5, 1, 1, 1)[:1], "expected x of shape")],
)
def test_bad_input_raises(shape, match):
    fast = FastConv(3, (3, 3))
    with pytest.raises(ValueError, match=match):
        fast.init(jax.random.key(0), jnp.zeros(shape))


def test_bad_padding_and_kernel_raise():
    x = jnp.zeros((1, 8, 8, 2))
    with pytest.raises(ValueError, match="padding"):
        conv2d(x, jnp.zeros((3, 3, 2, 4)), padding="CIRCULAR")
    with pytest.raises(ValueError, match="non-negative"):
        conv2d(x, jnp.zeros((3, 3, 2, 4)), padding=-1)
    with pytest.raises(ValueError, match=r"expected kernel of shape \(kh, kw, 2, co\)"):
        conv2d(x, jnp.zeros((3, 3, 5, 4)))
    with pytest.raises(ValueError, match=r"expected x of shape \(n, h, w, ci\), got \(8, 8, 2\)"):
        conv2d(x[0], jnp.zeros((3, 3, 2, 4)))


def test_configure_cpu_refuses_after_backend_init():
    jnp.zeros(1).block_until_ready()
    with pytest.raises(RuntimeError, match="before the first JAX computation"):
        fastconv.configure_cpu()


@pytest.mark.parametrize("hw", [(64, 128), (96, 128)], ids=["gemm-branch", "banded-branch"])
def test_both_weight_grad_branches_equal_default_path(hw):
    # 64×128 = GEMM_MAX_PIXELS takes the flat-shift GEMM, 96×128 the banded weight gradient.
    assert 64 * 128 <= fastconv.GEMM_MAX_PIXELS < 96 * 128
    x = _data((1, *hw, 3), seed=11)
    ref = nn.Conv(4, (3, 3), padding=((1, 1), (1, 1)))
    fast = FastConv(4, (3, 3), padding=((1, 1), (1, 1)))
    v = ref.init(jax.random.key(12), x)
    g_ref = jax.jit(jax.grad(_loss(ref), argnums=(0, 1)))(v, x)
    g_fast = jax.jit(jax.grad(_loss(fast), argnums=(0, 1)))(v, x)
    for a, b in zip(jax.tree.leaves(g_fast), jax.tree.leaves(g_ref), strict=True):
        assert _rel(a, b) < RTOL


@pytest.mark.parametrize("rows", [1, 3, 5, 16, 100])
@pytest.mark.parametrize("ks,padding", CASES)
def test_banded_weight_grad_any_band_height(ks, padding, rows):
    """Bands that do not divide the output height (a short last band) and one-band cases."""
    x, g, pads, want = _weight_grad_case(ks, padding, 17, seeds=(4, 5))
    got = fastconv.weight_grad_banded(x, g, ks, pads, rows=rows)
    assert _rel(got, want) < 1e-6


def test_band_rows():
    # Powers of two with about BAND_PIXELS pixels per band, never more rows than the output.
    assert fastconv.band_rows(1, 256, 512, band_pixels=4096) == 8
    assert fastconv.band_rows(4, 256, 512, band_pixels=4096) == 2
    assert fastconv.band_rows(4, 256, 512, band_pixels=1024) == 1  # at least one row
    assert fastconv.band_rows(1, 4, 8, band_pixels=4096) == 4


def test_fast_conv_is_deprecated():
    # docs/decisions.md: slower than conv="default" at every measured size (BENCHMARKS.md,
    # "fastconv's fate"), so the option warns until it is removed.
    from jpanocal.models.unet import create_model

    model = create_model("tiny", conv="fast")
    with pytest.warns(DeprecationWarning, match='conv="fast" is deprecated'):
        model.init(jax.random.key(0), jnp.zeros((1, 32, 64, 3)))
