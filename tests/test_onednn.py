"""conv="onednn": the convolutions and the dense max-pool as oneDNN custom calls
(jpanocal/models/onednn.py).

Checked against a float64 NumPy oracle (forward, input gradient, weight gradient), XLA's
max-pool derivative (ties included) and, through the whole UNet, against
``conv="default"`` (``nn.Conv``, the XLA max-pool); plus the error paths:
no oneDNN, a compiler that fails, wrong dtype, rank and padding.
"""

from __future__ import annotations

import importlib.metadata
import os
import subprocess
import sys
import textwrap

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import oracles
from jpanocal.models import onednn
from jpanocal.models.unet import create_model, init_variables

needs_onednn = pytest.mark.skipif(not onednn.available(), reason=onednn.status())

# oneDNN and XLA sum the convolution in different orders in float32: ~1e-7 relative on the
# forward and input gradient and ~1e-6 on weight gradients over a few thousand pixels,
# against the float64 oracle. The bar for "the same numbers" is 1e-5. Measured at
# most 2.0e-6: the weight gradient summed over 4·64·128 = 32,768 pixels (√N·eps ≈ 1e-5
# would bound a sequential sum); the whole tiny UNet 7.6e-7.
RTOL = 1e-5

CASES = [
    ((3, 3), ((1, 1), (1, 1))),  # the UNet's call
    ((1, 1), "SAME"),  # the UNet's up/pred convolutions
    ((3, 3), "VALID"),
    ((5, 3), ((2, 1), (0, 3))),  # asymmetric kernel and padding
]


def _rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30))


def _pads(padding, ks):
    from jpanocal.models.convbase import normalise_padding

    return normalise_padding(padding, ks)


def _conv_oracle(x, w, pads):
    """float64 ``y[n, y, x, o] = Σ_{i,j,c} x_pad[n, y+i, x+j, c] w[i, j, c, o]``."""
    x, w = np.asarray(x, np.float64), np.asarray(w, np.float64)
    xp = np.pad(x, ((0, 0), tuple(pads[0]), tuple(pads[1]), (0, 0)))
    kh, kw = w.shape[:2]
    ho, wo = xp.shape[1] - kh + 1, xp.shape[2] - kw + 1
    y = np.zeros((x.shape[0], ho, wo, w.shape[3]))
    for i in range(kh):
        for j in range(kw):
            y += np.einsum("nyxc,co->nyxo", xp[:, i : i + ho, j : j + wo], w[i, j])
    return y


def _input_grad_oracle(g, w, x_shape, pads):
    """float64 adjoint of ``_conv_oracle`` in ``x``, by scattering each tap back."""
    g, w = np.asarray(g, np.float64), np.asarray(w, np.float64)
    (pt, pb), (pl, pr) = pads
    n, h, wd, _ = x_shape
    kh, kw = w.shape[:2]
    ho, wo = g.shape[1], g.shape[2]
    dxp = np.zeros((n, h + pt + pb, wd + pl + pr, x_shape[3]))
    for i in range(kh):
        for j in range(kw):
            dxp[:, i : i + ho, j : j + wo] += np.einsum("nyxo,co->nyxc", g, w[i, j])
    return dxp[:, pt : pt + h, pl : pl + wd]


def test_available_when_the_extra_is_installed():
    """With the ``onednn`` extra installed the extension must build: never a silent skip."""
    try:
        importlib.metadata.version("onednn-devel-cpu-gomp")
    except importlib.metadata.PackageNotFoundError:
        pytest.skip("the onednn extra is not installed")
    assert onednn.available(), onednn.status()
    assert onednn.version().startswith("oneDNN 3.")


@needs_onednn
@pytest.mark.parametrize("ks,padding", CASES)
def test_conv_and_both_gradients_match_float64_oracle(ks, padding, maybe_jit):
    k1, k2, k3 = jax.random.split(jax.random.key(0), 3)
    x = jax.random.normal(k1, (2, 12, 20, 5))
    w = 0.3 * jax.random.normal(k2, (*ks, 5, 7))
    pads = _pads(padding, ks)
    y_ref = _conv_oracle(x, w, pads)
    g = jax.random.normal(k3, y_ref.shape, jnp.float32)

    def f(x, w):
        y, vjp = jax.vjp(lambda x_, w_: onednn.conv2d(x_, w_, padding=padding), x, w)
        return (y, *vjp(g))

    y, dx, dw = maybe_jit(f)(x, w)
    assert y.shape == y_ref.shape and y.dtype == jnp.float32
    assert _rel(y, y_ref) < RTOL
    assert _rel(dx, _input_grad_oracle(g, w, x.shape, pads)) < RTOL
    assert _rel(dw, oracles.conv2d_weight_grad(x, g, *ks, pads)) < RTOL


@needs_onednn
def test_gradient_is_the_adjoint_at_the_unet_resolution():
    """The 256-channel 8×16 and 8-channel 64×128 levels of the small preset, one batch of 4:
    the shapes whose primitives (blocked weight layouts, several threads) differ from the
    toy cases above. ⟨g, conv(x, w)⟩ is bilinear: its gradients are the conv's adjoints."""
    pads = ((1, 1), (1, 1))
    grad = jax.jit(jax.grad(lambda x, w, g: jnp.vdot(g, onednn.conv2d(x, w, padding=pads)), (0, 1)))
    for shape, co in (((4, 8, 16, 256), 128), ((4, 64, 128, 8), 8)):
        k1, k2, k3 = jax.random.split(jax.random.key(shape[-1]), 3)
        x = jax.random.normal(k1, shape)
        w = 0.1 * jax.random.normal(k2, (3, 3, shape[-1], co))
        g = jax.random.normal(k3, (*shape[:3], co))
        dx, dw = grad(x, w, g)
        assert _rel(dw, oracles.conv2d_weight_grad(x, g, 3, 3, pads)) < RTOL
        assert _rel(dx, _input_grad_oracle(g, w, x.shape, pads)) < RTOL


@needs_onednn
@pytest.mark.parametrize("shape", [(2, 9, 13, 3), (2, 32, 64, 16)])
def test_max_pool_routes_like_xla_ties_included(shape):
    """oneDNN's dense 3×3 max-pool: XLA's values, and its derivative sends each output's
    cotangent to the same input as XLA's (first maximum in row-major order). Inputs in
    {0, 1, 2}, so most windows tie; integer cotangents, so the sums are exact in any order
    and the comparison can be bitwise."""
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.integers(0, 3, shape), jnp.float32)
    g = jnp.asarray(rng.integers(-4, 5, shape), jnp.float32)

    def ref(x):
        return nn.max_pool(x, (3, 3), strides=(1, 1), padding=((1, 1), (1, 1)))

    def vjp(f):
        return jax.jit(lambda x, g: jax.vjp(f, x)[1](g)[0])(x, g)

    np.testing.assert_array_equal(onednn.max_pool3(x), ref(x))
    np.testing.assert_array_equal(vjp(onednn.max_pool3), vjp(ref))


@needs_onednn
def test_module_has_nn_conv_parameters_and_values():
    x = jax.random.normal(jax.random.key(0), (2, 3, 16, 24, 5))  # two leading batch axes
    ref = nn.Conv(7, (3, 3), padding=((1, 1), (1, 1)))
    mod = onednn.OneDNNConv(7, (3, 3), padding=((1, 1), (1, 1)))
    v = ref.init(jax.random.key(1), x)
    assert jax.tree.structure(mod.init(jax.random.key(1), x)) == jax.tree.structure(v)
    v = jax.tree.map(lambda a: a + 0.1, v)  # a non-zero bias
    assert _rel(mod.apply(v, x), ref.apply(v, x)) < RTOL


@needs_onednn
def test_unet_onednn_equals_default_forward_and_gradients():
    """The whole UNet (tiny preset: the same layers as pano3d, fewer channels): predictions,
    parameter gradients (3×3 and 1×1 kernels, biases, BN scale/bias) and the input gradient
    agree with nn.Conv's and XLA's max-pool."""
    x = jax.random.uniform(jax.random.key(1), (2, 32, 64, 3))
    models = {c: create_model("tiny", conv=c) for c in ("default", "onednn")}
    v = init_variables(jax.random.key(0), models["default"], h=32, w=64)
    # Randomised running statistics, so that BN is not the identity.
    v = {
        "params": v["params"],
        "batch_stats": jax.tree.map(lambda a: a * 0.5 + 0.2, v["batch_stats"]),
    }

    def loss(model):
        def f(p, x):
            d = model.apply({"params": p, "batch_stats": v["batch_stats"]}, x)
            return jnp.mean(jnp.sin(3.0 * d) + d**2), d

        return jax.jit(jax.grad(f, (0, 1), has_aux=True))

    (gp_ref, gx_ref), d_ref = loss(models["default"])(v["params"], x)
    (gp, gx), d = loss(models["onednn"])(v["params"], x)
    assert _rel(d, d_ref) < RTOL
    assert _rel(gx, gx_ref) < RTOL
    flat_ref = jax.tree_util.tree_leaves_with_path(gp_ref)
    for (path, a), b in zip(flat_ref, jax.tree.leaves(gp), strict=True):
        assert np.all(np.isfinite(b))
        assert _rel(b, a) < RTOL, jax.tree_util.keystr(path)


@needs_onednn
def test_vmap_runs_each_element():
    x = jax.random.normal(jax.random.key(0), (3, 2, 8, 12, 4))
    w = jax.random.normal(jax.random.key(1), (3, 3, 4, 6))
    y = jax.jit(jax.vmap(lambda xi: onednn.conv2d(xi, w)))(x)
    ref = jnp.stack([onednn.conv2d(xi, w) for xi in x])
    np.testing.assert_array_equal(np.asarray(y), np.asarray(ref))


@needs_onednn
def test_bad_input_is_rejected():
    w = jnp.zeros((3, 3, 4, 6))
    with pytest.raises(ValueError, match="float32 only"):
        onednn.conv2d(jnp.zeros((1, 8, 8, 4), jnp.bfloat16), w.astype(jnp.bfloat16))
    with pytest.raises(ValueError, match=r"\(n, h, w, ci\)"):
        onednn.conv2d(jnp.zeros((8, 8, 4)), w)
    with pytest.raises(ValueError, match="kernel of shape"):
        onednn.conv2d(jnp.zeros((1, 8, 8, 5)), w)
    with pytest.raises(ValueError, match="leaves no output"):
        onednn.conv2d(jnp.zeros((1, 2, 2, 4)), w, padding="VALID")
    with pytest.raises(ValueError, match="float32 only"):
        onednn.max_pool3(jnp.zeros((1, 8, 8, 4), jnp.bfloat16))
    with pytest.raises(ValueError, match=r"\(n, h, w, c\)"):
        onednn.max_pool3(jnp.zeros((8, 8, 4)))


def test_missing_onednn_is_reported_with_the_extra_to_install(tmp_path, monkeypatch):
    monkeypatch.setenv("JPANOCAL_ONEDNN_ROOT", str(tmp_path))
    with pytest.raises(onednn.OneDNNUnavailable, match=r"jpanocal\[onednn\]"):
        onednn._find_onednn()


@needs_onednn
def test_failed_build_is_reported_and_leaves_no_library(tmp_path, monkeypatch):
    inc, lib = onednn._find_onednn()
    monkeypatch.setenv("JPANOCAL_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("CXX", "false")  # a "compiler" that exits 1
    with pytest.raises(onednn.OneDNNUnavailable, match="building the oneDNN extension failed"):
        onednn._build(inc, lib, onednn._dnnl_version(lib))
    assert list((tmp_path / "onednn").iterdir()) == []


@needs_onednn
def test_build_is_cached(tmp_path, monkeypatch):
    inc, lib = onednn._find_onednn()
    monkeypatch.setenv("JPANOCAL_CACHE_DIR", str(tmp_path))
    first = onednn._build(inc, lib, onednn._dnnl_version(lib))
    mtime = first.stat().st_mtime_ns
    assert (
        onednn._build(inc, lib, onednn._dnnl_version(lib)) == first
        and first.stat().st_mtime_ns == mtime
    )


def _python(code: str, env: dict[str, str]) -> subprocess.CompletedProcess:
    """Run ``code`` in a fresh interpreter (nothing loaded yet) with ``env``; must exit 0."""
    out = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        capture_output=True,
        text=True,
        env={**env, "JAX_PLATFORMS": "cpu"},
        timeout=120,
        check=False,
    )
    assert out.returncode == 0, out.stderr
    return out


def test_unet_onednn_without_onednn_raises_a_clear_error(tmp_path):
    """In a fresh process with no oneDNN to be found, using the backend says why."""
    code = """
        import jax, jax.numpy as jnp
        from jpanocal.models import onednn
        from jpanocal.models.unet import create_model
        assert not onednn.available()
        try:
            create_model("tiny", conv="onednn").init(jax.random.key(0), jnp.zeros((1, 32, 64, 3)))
        except onednn.OneDNNUnavailable as err:
            print("RAISED", err)
        """
    out = _python(code, {**os.environ, "JPANOCAL_ONEDNN_ROOT": str(tmp_path)})
    assert "RAISED" in out.stdout and "JPANOCAL_ONEDNN_ROOT" in out.stdout


@needs_onednn
def test_libgomp_starts_with_a_passive_wait_policy():
    """libdnnl's OpenMP runtime initialises with OMP_WAIT_POLICY=PASSIVE when the user set
    none (jpanocal._openmp), and the variable does not leak into the environment."""
    code = """
        import os
        from jpanocal.models import onednn
        assert onednn.available(), onednn.status()
        print("LEAKED" if "OMP_WAIT_POLICY" in os.environ else "CLEAN")
        """
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    out = _python(code, {**env, "OMP_DISPLAY_ENV": "VERBOSE"})
    assert "CLEAN" in out.stdout
    # libgomp prints its settings when it initialises; the first block is libdnnl's. It
    # shows "OMP_WAIT_POLICY = 'PASSIVE'" also when the policy is unset; the spin count
    # tells them apart (300000 unset, 0 passive).
    first = out.stderr.split("OPENMP DISPLAY ENVIRONMENT END")[0]
    assert "GOMP_SPINCOUNT = '0'" in first, first
