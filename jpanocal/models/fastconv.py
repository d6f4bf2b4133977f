"""A drop-in for ``flax.linen.Conv`` (stride 1) with a faster weight gradient on XLA:CPU.

Why: on XLA:CPU the forward convolution and the input gradient run at GEMM speed, but the
weight gradient of a 3×3 convolution at high resolution is lowered to a "huge-kernel"
convolution (the kernel is the ``H×W`` output cotangent) that runs several times slower
(DESIGN.md §5; issue 5 measured ~24 GFLOP/s against ~180 GFLOP/s forward). For the Pano3D
UNet at 256×512 the Adam step measured 1.5× (B=1) to 2.35× (B=4) torch's (BENCHMARKS.md).

What: ``conv2d`` is a ``jax.custom_vjp`` convolution (NHWC input, HWIO kernel, stride 1,
explicit zero padding). Its backward pass computes

* the input gradient with XLA's own transposed convolution (already fast), and
* the weight gradient, for layers of at most ``GEMM_MAX_PIXELS`` (64×128) output pixels
  per sample, as ``kh·kw`` GEMMs on contiguous slices of the width-padded, flattened input
  (:func:`weight_grad_flat`, no im2col copy); above that, as XLA's own weight gradient
  summed over bands of a few output rows (:func:`weight_grad_banded`, about
  ``BAND_PIXELS`` pixels per band). XLA lowers a weight gradient to one convolution whose
  "kernel" is the whole ``ho × wo`` cotangent; cutting it into bands of a few rows made
  the high-resolution layers 2–2.6× faster (``experiments/bench_conv_wgrad.py``: B=1
  256×512 32→32 100 → 42 ms; B=4 475 → 181 ms; B=4 128×256 64→64 370 → 185 ms), while
  bands of 16 rows at B=4 (32 k pixels) are no faster than XLA's single convolution.
  :func:`weight_grad` (a chunked im2col GEMM) is kept as a reference implementation.

The numbers are those of ``jax.grad`` through ``lax.conv_general_dilated`` up to float32
summation order (``tests/test_fastconv.py`` checks 1e-5 relative, both branches).

``FastConv`` has the same parameters as ``nn.Conv`` (``kernel`` HWIO, ``bias``), the same
initialisers and the same call convention, so checkpoints and the torch weight bridge are
unaffected by the choice.

**Status (measured, BENCHMARKS.md "UNet training on CPU" and docs/bench-history.md,
2-core Xeon, jax 0.10.2).** In the banded-weight-gradient run, ``conv="fast"`` made the
pano3d Adam step 1.2–1.26× faster than ``conv="default"`` *in the same process*. The
latest runs do not confirm it at pano3d B = 4: 2.66× torch channels_last for ``fast``
(12:36 UTC run) against 2.11× for ``default`` (07:39 UTC run, another process), so which
of the two is faster there is open until both run in one process again. ``conv="onednn"``
(``jpanocal.models.onednn``) reaches torch's step time (0.96×) and is the fast path on
x86-64 Linux; ``fast`` stays as the pure-XLA option where oneDNN's wheels do not exist
(docs/decisions.md). ``conv="default"`` remains the default (the bundled model and the
parity tests use it; the forward pass is identical).

``configure_cpu()`` is an explicit opt-in for XLA:CPU flags; nothing is set at import, and
the default flag list is empty: ``--xla_cpu_use_xnnpack=true`` did not help (whole-network
profile, B=1: YNNPACK fusion time 2.68 s with it vs 2.31 s without; one layer, 64→32 at
256×512: dW 218 ms with it vs 174 ms without, different load).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Float

from jpanocal.models.convbase import Conv2D, Pads, normalise_padding

__all__ = [
    "CPU_XLA_FLAGS",
    "GEMM_MAX_PIXELS",
    "FastConv",
    "configure_cpu",
    "conv2d",
    "BAND_PIXELS",
    "band_rows",
    "weight_grad",
    "weight_grad_banded",
    "weight_grad_flat",
]

_DIMS = ("NHWC", "HWIO", "NHWC")
# Rows per chunk of the weight-gradient contraction: long enough for GEMM efficiency, short
# enough that the chunked GEMMs parallelise over both cores (GEMM shape sweeps on the
# shared 2-core Xeon, noisy: 4096-row chunks were the fastest of 2..32 chunks at 64 channels).
_CHUNK_ROWS = 4096
_MAX_CHUNKS = 64


#: Output pixels per sample (``ho·wo``) up to which the backward pass uses the flat-shift
#: GEMM weight gradient (:func:`weight_grad_flat`); above it, XLA's own. Layer timings on the
#: 2-core Xeon, B=1 (BENCHMARKS.md): 64×128 128→256: GEMM 75 ms vs XLA 216 ms; 256×512
#: 32→32: 85 vs 95 ms, 64→32: 168–308 vs 174–218 ms (noisy, no gain).
GEMM_MAX_PIXELS = 64 * 128


def _conv(x: Array, kernel: Array, pads: Pads) -> Array:
    return lax.conv_general_dilated(x, kernel, (1, 1), pads, dimension_numbers=_DIMS)


def _num_chunks(rows: int) -> int:
    """Largest power of two ``P ≤ _MAX_CHUNKS`` dividing ``rows`` with ``rows/P ≥ _CHUNK_ROWS``."""
    p = 1
    while p * 2 <= _MAX_CHUNKS and rows % (p * 2) == 0 and rows // (p * 2) >= _CHUNK_ROWS:
        p *= 2
    return p


def weight_grad(
    x: Float[Array, "n h w ci"],
    g: Float[Array, "n ho wo co"],
    kernel_size: tuple[int, int],
    pads: Pads,
) -> Float[Array, "kh kw ci co"]:
    """Weight gradient of a stride-1 NHWC/HWIO convolution as a chunked im2col GEMM.

    ``dW[i, j, c, o] = Σ_{n,y,x} x_pad[n, y+i, x+j, c] · g[n, y, x, o]``.
    """
    kh, kw = kernel_size
    n, ho, wo, co = g.shape
    ci = x.shape[-1]
    xp = jnp.pad(x, ((0, 0), pads[0], pads[1], (0, 0)))
    if (kh, kw) == (1, 1):
        cols = xp
    else:
        # Channel order (i, j, c) matches the HWIO kernel flattened over (kh, kw, ci).
        cols = jnp.concatenate(
            [xp[:, i : i + ho, j : j + wo, :] for i in range(kh) for j in range(kw)], axis=-1
        )
    rows = n * ho * wo
    p = _num_chunks(rows)
    cols = cols.reshape(p, rows // p, kh * kw * ci)
    gm = g.reshape(p, rows // p, co)
    per_chunk = lax.dot_general(cols, gm, (((1,), (1,)), ((0,), (0,))))  # (p, kh·kw·ci, co)
    return per_chunk.sum(axis=0).reshape(kh, kw, ci, co)


def weight_grad_flat(
    x: Float[Array, "n h w ci"],
    g: Float[Array, "n ho wo co"],
    kernel_size: tuple[int, int],
    pads: Pads,
    *,
    chunked: bool = False,
) -> Float[Array, "kh kw ci co"]:
    """Weight gradient of a stride-1 NHWC/HWIO convolution as ``kh·kw`` flat-shift GEMMs.

    Same value as :func:`weight_grad` (``dW[i, j] = Σ x_pad[n, y+i, x+j] g[n, y, x]``) without
    the ``kh·kw``-fold im2col copy: the padded input is flattened per sample to
    ``(Hp·Wp, ci)`` and the cotangent is zero-padded to width ``Wp`` and flattened to
    ``(ho·Wp, co)``; tap ``(i, j)`` is then the contiguous slice starting at ``i·Wp + j``
    (the ``Wp − wo`` padded columns of ``g`` are zero, so the wrap-around rows contribute 0).
    """
    kh, kw = kernel_size
    n, ho, wo, co = g.shape
    ci = x.shape[-1]
    xp = jnp.pad(x, ((0, 0), pads[0], pads[1], (0, 0)))
    hp, wp = xp.shape[1], xp.shape[2]
    length = ho * wp
    # kw − 1 extra zeros so that the last tap's slice stays in bounds.
    xf = jnp.pad(xp.reshape(n, hp * wp, ci), ((0, 0), (0, kw - 1), (0, 0)))
    gf = jnp.pad(g, ((0, 0), (0, 0), (0, wp - wo), (0, 0))).reshape(n * length, co)
    rows = n * length
    p = _num_chunks(rows) if chunked else 1
    gc = gf.reshape(p, rows // p, co)

    def tap(i: int, j: int) -> Array:
        xs = lax.slice_in_dim(xf, i * wp + j, i * wp + j + length, axis=1)
        xs = xs.reshape(p, rows // p, ci)
        # Chunks as a batch dimension: see _CHUNK_ROWS (long single contractions parallelise
        # poorly on XLA:CPU).
        return lax.dot_general(xs, gc, (((1,), (1,)), ((0,), (0,)))).sum(axis=0)

    taps = [tap(i, j) for i in range(kh) for j in range(kw)]
    return jnp.stack(taps).reshape(kh, kw, ci, co)


#: Pixels (batch × rows × width) per band of :func:`weight_grad_banded`. Layer sweeps on
#: the 2-core Xeon (jax 0.10.2, docs/bench-history.md "Banded weight gradient"): 1–4 k pixels per
#: band were the fastest at every level of the Pano3D UNet; 16 k and more fall back towards
#: XLA's single huge-kernel convolution.
#: ``$JPANOCAL_BAND_PIXELS`` overrides it for experiments, read at trace time.
BAND_PIXELS = 4096


def band_rows(n: int, ho: int, wo: int, *, band_pixels: int | None = None) -> int:
    """Output rows per band: the largest power of two ``≤ band_pixels / (n·wo)``, at least 1.

    ``band_pixels`` defaults to ``$JPANOCAL_BAND_PIXELS`` or :data:`BAND_PIXELS`."""
    if band_pixels is None:
        band_pixels = int(os.environ.get("JPANOCAL_BAND_PIXELS", BAND_PIXELS))
    rows = 1
    while rows * 2 * n * wo <= band_pixels and rows * 2 <= ho:
        rows *= 2
    return rows


def weight_grad_banded(
    x: Float[Array, "n h w ci"],
    g: Float[Array, "n ho wo co"],
    kernel_size: tuple[int, int],
    pads: Pads,
    *,
    rows: int | None = None,
) -> Float[Array, "kh kw ci co"]:
    """Weight gradient of a stride-1 NHWC/HWIO convolution, summed over bands of output rows.

    XLA:CPU computes a weight gradient as one convolution whose "kernel" is the whole
    ``ho × wo`` cotangent; that is the slow operation. Here the output rows are cut into
    bands of ``rows`` rows (default :func:`band_rows`) and each band's weight gradient is
    XLA's own, on the band of ``rows + kh − 1`` padded input rows it reads:
    ``dW = Σ_b dW(x_pad[:, b·r : b·r + r + kh − 1], g[:, b·r : (b + 1)·r])``. The bands
    are independent operations, so XLA:CPU also runs them on both cores at once. Same
    value as :func:`weight_grad` up to float32 summation order.
    """
    kh, kw = kernel_size
    n, ho, wo, co = g.shape
    ci = x.shape[-1]
    r = rows or band_rows(n, ho, wo)
    xp = jnp.pad(x, ((0, 0), pads[0], pads[1], (0, 0)))
    zero = jnp.zeros((kh, kw, ci, co), x.dtype)
    valid = ((0, 0), (0, 0))
    parts = []
    for start in range(0, ho, r):
        stop = min(start + r, ho)
        xs = lax.slice_in_dim(xp, start, stop + kh - 1, axis=1)
        gs = lax.slice_in_dim(g, start, stop, axis=1)
        _, vjp = jax.vjp(lambda k_, xs=xs: _conv(xs, k_, valid), zero)
        parts.append(vjp(gs)[0])
    # One reduction over the stacked bands rather than a chain of adds (fewer thunks).
    return parts[0] if len(parts) == 1 else jnp.sum(jnp.stack(parts), axis=0)


@partial(jax.custom_vjp, nondiff_argnums=(2,))
def _conv2d(x: Array, kernel: Array, pads: Pads) -> Array:
    return _conv(x, kernel, pads)


def _conv2d_fwd(x, kernel, pads):
    return _conv(x, kernel, pads), (x, kernel)


def _conv2d_bwd(pads, res, g):
    x, kernel = res
    # Input gradient: XLA's transposed convolution (fast on CPU); the forward that jax.vjp
    # traces here is dead code and is removed by XLA.
    _, vjp_x = jax.vjp(lambda x_: _conv(x_, kernel, pads), x)
    (dx,) = vjp_x(g)
    ho, wo = g.shape[1], g.shape[2]
    mode = _wgrad_mode()
    if mode == "flat" or (mode == "auto" and ho * wo <= GEMM_MAX_PIXELS):
        dw = weight_grad_flat(x, g, kernel.shape[:2], pads)
    elif mode == "xla":
        _, vjp_k = jax.vjp(lambda k_: _conv(x, k_, pads), kernel)
        (dw,) = vjp_k(g)
    else:
        dw = weight_grad_banded(x, g, kernel.shape[:2], pads)
    return dx, dw.astype(kernel.dtype)


def _wgrad_mode() -> str:
    # Which weight gradient the backward pass uses: "auto" (flat-shift GEMMs up to
    # GEMM_MAX_PIXELS output pixels, bands above), or one of "banded", "flat", "xla" for
    # experiments (experiments/bench_unet.py --wgrad). Read at trace time, never at import.
    return os.environ.get("JPANOCAL_WGRAD", "auto")


_conv2d.defvjp(_conv2d_fwd, _conv2d_bwd)


def conv2d(
    x: Float[Array, "n h w ci"],
    kernel: Float[Array, "kh kw ci co"],
    *,
    padding: Any = "SAME",
) -> Float[Array, "n ho wo co"]:
    """Stride-1 convolution, NHWC input and HWIO kernel, with the fast weight gradient.

    Args:
      x: (n, h, w, ci) input.
      kernel: (kh, kw, ci, co) kernel (flax/HWIO layout).
      padding: ``"SAME"``, ``"VALID"``, an int, or ``((top, bottom), (left, right))``
        zero padding, as in ``flax.linen.Conv``.

    Returns:
      (n, ho, wo, co); forward values are exactly those of ``lax.conv_general_dilated``.
    """
    if x.ndim != 4:
        raise ValueError(f"expected x of shape (n, h, w, ci), got {tuple(x.shape)}")
    if kernel.ndim != 4 or kernel.shape[2] != x.shape[-1]:
        raise ValueError(
            f"expected kernel of shape (kh, kw, {x.shape[-1]}, co), got {tuple(kernel.shape)}"
        )
    pads = normalise_padding(padding, tuple(kernel.shape[:2]))
    return _conv2d(x, kernel, pads)


class FastConv(Conv2D):
    """``nn.Conv`` (stride 1, no dilation, no groups) with the fast weight gradient.

    Same parameters (``kernel`` (kh, kw, ci, features) HWIO, ``bias`` (features,)), same
    default initialisers, same call: ``x (..., h, w, ci) -> (..., ho, wo, features)``.
    """

    def _conv2d(self, x, kernel, padding):
        return conv2d(x, kernel, padding=padding)


# XLA:CPU flags that configure_cpu() adds. Empty: none measured helped (module docstring).
CPU_XLA_FLAGS: tuple[str, ...] = ()


def configure_cpu(*, flags: Sequence[str] | None = None) -> str:
    """Opt-in: append XLA:CPU flags to ``XLA_FLAGS`` before JAX initialises its backend.

    Must be called before the first JAX computation (XLA reads ``XLA_FLAGS`` once); raises
    ``RuntimeError`` otherwise. Returns the resulting ``XLA_FLAGS``. Never called at import.
    """
    flags = CPU_XLA_FLAGS if flags is None else tuple(flags)
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        raise RuntimeError(
            "configure_cpu() must run before the first JAX computation (XLA_FLAGS is read once)"
        )
    current = os.environ.get("XLA_FLAGS", "").split()
    names = {f.split("=")[0] for f in current}
    current += [f for f in flags if f.split("=")[0] not in names]
    os.environ["XLA_FLAGS"] = " ".join(current)
    return os.environ["XLA_FLAGS"]
