"""UNet module behaviour: shapes, presets, bad input, BatchNorm modes."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jpanocal.models.unet import PRESETS, UNet, create_model, init_variables, model_config


@pytest.fixture(scope="module")
def tiny():
    model = create_model("tiny")
    return model, init_variables(jax.random.key(0), model)


def test_presets():
    assert PRESETS["pano3d"] == ((32, 64, 128, 256, 512), 1024)
    assert PRESETS["small"] == ((8, 16, 32, 64, 128), 256)
    assert PRESETS["tiny"] == ((4, 8, 16, 32, 64), 64)
    assert model_config(create_model("small"))["preset"] == "small"
    with pytest.raises(ValueError, match="preset"):
        create_model("huge")
    with pytest.raises(ValueError, match="unknown UNet fields"):
        create_model("tiny", widht=3)


def test_output_is_nonnegative_depth(tiny, maybe_jit):
    model, variables = tiny
    x = jnp.asarray(np.random.default_rng(0).uniform(0, 1, (2, 32, 64, 3)), jnp.float32)
    y = maybe_jit(model.apply)(variables, x)
    assert y.shape == (2, 32, 64) and y.dtype == jnp.float32
    assert bool(jnp.all(y >= 0)) and bool(jnp.all(jnp.isfinite(y)))
    # Samples are independent in inference mode: a batch equals a loop over samples.
    apply = jax.jit(model.apply)
    loop = jnp.concatenate([apply(variables, x[i : i + 1]) for i in range(2)])
    # A batch of 2 vs 1 may change how XLA blocks each convolution (float32 summation order
    # over ≤ 9·128 terms per output). The outputs are ≤ 0.054 at init, most near 0 (hence
    # atol, 2e-6 of that scale): measured 1.3e-8 (was rtol 1e-5, atol 1e-6).
    np.testing.assert_allclose(y, loop, rtol=2e-6, atol=1e-7)


@pytest.mark.parametrize(
    "shape, dtype, match",
    [
        ((1, 64, 128, 4), jnp.float32, r"\(B, h, w, 3\)"),
        ((64, 128, 3), jnp.float32, r"\(B, h, w, 3\)"),
        ((1, 48, 128, 3), jnp.float32, "multiples of 32"),
        ((1, 64, 100, 3), jnp.float32, "multiples of 32"),
        ((1, 64, 128, 3), jnp.uint8, "floating dtype"),
    ],
)
def test_bad_input_raises(tiny, shape, dtype, match):
    model, variables = tiny
    with pytest.raises(ValueError, match=match):
        model.apply(variables, jnp.zeros(shape, dtype))


def test_unknown_conv_kind_raises(tiny):
    _, variables = tiny
    with pytest.raises(ValueError, match="conv"):
        create_model("tiny", conv="winograd").apply(variables, jnp.zeros((1, 32, 32, 3)))


def test_batchnorm_modes(tiny):
    model, variables = tiny
    x = jnp.asarray(np.random.default_rng(1).uniform(0, 1, (2, 32, 64, 3)), jnp.float32)
    # Inference mode: nothing is mutable, statistics stay as they are.
    y_eval = jax.jit(model.apply)(variables, x)
    train = jax.jit(lambda v, x: model.apply(v, x, train=True, mutable=["batch_stats"]))
    y_train, updates = train(variables, x)
    assert not np.allclose(y_eval, y_train)
    old = variables["batch_stats"]["enc4_0"]["bn"]["mean"]
    new = updates["batch_stats"]["enc4_0"]["bn"]["mean"]
    assert not np.allclose(old, new)
    # Gradients reach BN scale and bias in inference mode (they are trained there).
    loss = lambda p: model.apply({**variables, "params": p}, x).sum()
    g = jax.jit(jax.grad(loss))(variables["params"])
    assert float(jnp.abs(g["enc4_0"]["bn"]["scale"]).sum()) > 0


def test_the_removed_fast_conv_says_so(tiny, monkeypatch):
    from jpanocal.models import unet

    _, variables = tiny
    monkeypatch.setenv(unet.CONV_ENV, "fast")
    with pytest.raises(ValueError, match='conv="fast" was removed'):
        unet.resolve_conv("auto")
    monkeypatch.delenv(unet.CONV_ENV)
    x = jnp.zeros((1, 32, 64, 3), jnp.float32)
    with pytest.raises(ValueError, match='conv="fast" was removed'):
        create_model("tiny", conv="fast")
    with pytest.raises(ValueError, match='conv="fast" was removed'):
        UNet(*PRESETS["tiny"], conv="fast").apply(variables, x)


@pytest.mark.parametrize("shape", [(2, 8, 16, 3), (1, 32, 64, 5)])
def test_max_pool_derivatives_equal_xla_reduce_window(shape):
    """The custom JVP of the dense 3×3 max-pool routes like XLA's own derivative, ties
    included (inputs in {0, 1, 2}: most windows hold several maxima), in both modes."""
    import flax.linen as nn

    from jpanocal.models.unet import _max_pool3

    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.integers(0, 3, shape), jnp.float32)
    g = jnp.asarray(rng.normal(size=shape), jnp.float32)
    ref = lambda x: nn.max_pool(x, (3, 3), strides=(1, 1), padding=((1, 1), (1, 1)))
    np.testing.assert_array_equal(_max_pool3(x), ref(x))
    vjp = lambda f: jax.jit(lambda x, g: jax.vjp(f, x)[1](g)[0])(x, g)
    np.testing.assert_array_equal(vjp(_max_pool3), vjp(ref))
    jvp = lambda f: jax.jit(lambda x, g: jax.jvp(f, (x,), (g,))[1])(x, g)
    np.testing.assert_array_equal(jvp(_max_pool3), jvp(ref))
    # Each output's cotangent lands on exactly one input: the totals agree, up to float32
    # summation order over 10,240 N(0, 1) terms whose sum (121) is 1/67 of Σ|g| (8183):
    # measured 1.3e-7 relative.
    np.testing.assert_allclose(float(vjp(_max_pool3).sum()), float(g.sum()), rtol=1e-5)
