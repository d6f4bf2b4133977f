"""Forward-splat novel-view rendering: the paper's W(I, D; R, t).

Every valid source pixel is back-projected with its depth, moved into the new view
with ``transform(p, R, t) = p @ Rᵀ + t`` (DESIGN.md §3), projected with
:func:`jpanocal.equirect.project` and splatted onto the new panorama. Rendering is
not differentiated: the inputs pass through ``jax.lax.stop_gradient`` (the network
is run with gradient on the rendered image afterwards).

Two modes:

``mode="soft"`` (parity with the PyTorch original, DESIGN.md §4)
    Each source splats to the 4 target pixels at ``floor`` and ``floor + 1`` of its
    projected ``(row, col)``. The weight is the bilinear weight times
    ``exp(−2 d / 20)`` with ``d`` the *source* depth; corners whose bilinear weight
    is below ``1e-3`` are dropped; the output is the weighted average (segment sums
    with ``.at[].add``). Target pixels whose total weight is ``≤ 1e-3`` are holes:
    value 0, mask False. There is no occlusion test, so surfaces that overlap in the
    new view blend (the original's behaviour). Differences from the original, both
    flaws there: zero/invalid-depth sources are skipped, and holes are set to 0
    instead of dividing by a near-zero weight. ``wrap=False`` (the default here)
    drops corners beyond the seam as the original does; ``wrap=True`` wraps them.

``mode="zbuffer"`` (occlusion-correct)
    The nearest surface wins each target pixel, found with scatter-min, and no
    background bleeds through. ``footprint=4`` (default) splats each source to the
    same 4 floor/floor+1 pixels as ``soft`` (corners below ``1e-3`` dropped), which
    closes the pinholes that a one-pixel splat leaves where the new view is closer
    to a surface than the old one (magnification up to about 2×). Pass 1 takes the
    minimum new-view range per target pixel; candidates within
    ``zmin · (1 + surface_tol · π/h)`` form the front surface and are blended with
    their bilinear weights (no depth weight), so the range stays unbiased.
    ``footprint=1`` is the plain z-buffer: each source writes its nearest pixel, the
    minimum range wins, exact ties go to the smallest row-major source index (a
    second scatter-min on the index), and the winner's colour and range are copied.
    Both are deterministic on CPU (the blend's sums follow XLA's scatter order).
    Columns wrap at the seam by default.

In both modes the returned depth is the range from the new viewpoint, ``‖transform(p)‖``
(soft: its weighted average). Rows never wrap: corners above row 0 or below row
``h − 1`` are dropped.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

from jpanocal import _validate as v
from jpanocal import equirect, poses

__all__ = ["WarpResult", "warp", "fill_holes", "DEPTH_WEIGHT_SCALE", "WEIGHT_THRESHOLD"]

#: ``max_depth`` of the original's depth weight ``exp(−2 d / max_depth)``, metres.
DEPTH_WEIGHT_SCALE = 20.0
#: Corner weights below this, and total weights at or below it, count as nothing.
WEIGHT_THRESHOLD = 1e-3


class WarpResult(NamedTuple):
    """A rendered view: ``image (h, w, C)``, ``depth (h, w)`` range in metres from the
    new viewpoint (0 at holes), ``mask (h, w)`` bool, True where something landed."""

    image: Float[Array, "h w c"]
    depth: Float[Array, "h w"]
    mask: Bool[Array, "h w"]


def _corners(row, col, h: int, w: int, *, wrap: bool):
    """Flat target index ``(n, 4)`` (``h·w`` for dropped corners), bilinear weights and
    squared distances (pixels²) from the projected point to each corner's centre."""
    if not wrap:
        # The original's columns live in [-0.5, w - 0.5): a source just left of
        # column 0 splats only to column 0, one right of w - 1 only to w - 1.
        col = jnp.where(col >= w - 0.5, col - w, col)
    r0 = jnp.floor(row)
    c0 = jnp.floor(col)
    fr, fc = row - r0, col - c0
    r0 = r0.astype(jnp.int32)
    c0 = c0.astype(jnp.int32)
    rr = jnp.stack([r0, r0, r0 + 1, r0 + 1], axis=-1)
    cc = jnp.stack([c0, c0 + 1, c0, c0 + 1], axis=-1)
    wr = jnp.stack([1 - fr, 1 - fr, fr, fr], axis=-1)
    wc = jnp.stack([1 - fc, fc, 1 - fc, fc], axis=-1)
    inside = (rr >= 0) & (rr < h)
    if wrap:
        cc = jnp.mod(cc, w)
    else:
        inside &= (cc >= 0) & (cc < w)
    idx = jnp.where(inside, rr * w + cc, h * w)
    d2 = (1 - wr) ** 2 + (1 - wc) ** 2
    return idx, jnp.where(inside, wr * wc, 0.0), d2


def _nearest(row, col, h: int, w: int, *, wrap: bool):
    rf, cf = jnp.round(row), jnp.round(col)
    d2 = (row - rf) ** 2 + (col - cf) ** 2
    r = rf.astype(jnp.int32)
    c = cf.astype(jnp.int32)
    inside = (r >= 0) & (r < h)
    if wrap:
        c = jnp.mod(c, w)
    else:
        inside &= (c >= 0) & (c < w)
    return jnp.where(inside, r * w + c, h * w)[:, None], d2[:, None]


def _soft(img, src_depth, valid, rng, row, col, h, w, *, wrap):
    idx, bil, _ = _corners(row, col, h, w, wrap=wrap)
    weight = jnp.where(bil >= WEIGHT_THRESHOLD, bil, 0.0)
    weight = weight * jnp.exp(-2.0 * src_depth / DEPTH_WEIGHT_SCALE)[:, None]
    weight = jnp.where(valid[:, None], weight, 0.0)
    n, c = img.shape
    # One segment sum for colour, range and weight together: (n·4, C + 2).
    vals = jnp.concatenate([img, rng[:, None], jnp.ones((n, 1), img.dtype)], axis=1)
    contrib = (weight[..., None] * vals[:, None, :]).reshape(n * 4, c + 2)
    acc = jnp.zeros((h * w + 1, c + 2), jnp.float32).at[idx.reshape(-1)].add(contrib)[:-1]
    total = acc[:, -1]
    mask = total > WEIGHT_THRESHOLD
    avg = acc[:, :-1] / jnp.where(mask, total, 1.0)[:, None]
    avg = jnp.where(mask[:, None], avg, 0.0)
    return avg[:, :c], avg[:, c], mask


def _zbuffer_nearest(img, valid, rng, row, col, h, w, *, wrap):
    """One pixel per source; nearest range wins, ties to the smallest source index."""
    idx, _ = _nearest(row, col, h, w, wrap=wrap)
    n = img.shape[0]
    idx = jnp.where(valid, idx[:, 0], h * w)
    src = jnp.arange(n, dtype=jnp.int32)
    zmin = jnp.full((h * w + 1,), jnp.inf, jnp.float32).at[idx].min(rng)
    winner = jnp.where(rng == zmin[idx], src, n)
    best = jnp.full((h * w + 1,), n, jnp.int32).at[idx].min(winner)[:-1]
    mask = best < n
    safe = jnp.where(mask, best, 0)
    image = jnp.where(mask[:, None], img[safe], 0.0)
    depth = jnp.where(mask, rng[safe], 0.0)
    return image, depth, mask


def _zbuffer_blend(img, valid, rng, row, col, h, w, *, wrap, surface_tol):
    """4-corner footprint; the nearest surface wins, its samples blend bilinearly."""
    idx, bil, _ = _corners(row, col, h, w, wrap=wrap)
    n, c = img.shape
    cand = valid[:, None] & (bil >= WEIGHT_THRESHOLD)
    idx = jnp.where(cand, idx, h * w).reshape(-1)
    z = jnp.broadcast_to(rng[:, None], (n, 4)).reshape(-1)
    zmin = jnp.full((h * w + 1,), jnp.inf, jnp.float32).at[idx].min(z)
    # Candidates within a band of the nearest range belong to the front surface;
    # blending them with their bilinear weights keeps the range unbiased (copying
    # the nearest of 4 corners would pull it towards the camera). Across a 2-pixel
    # footprint the range of one surface seen at incidence α changes by about
    # 2·tan α·(π/h) relative, so the band is measured in units of the pixel angle π/h.
    front = z <= zmin[idx] * (1.0 + surface_tol * jnp.pi / h)
    weight = jnp.where(front, bil.reshape(-1), 0.0)
    vals = jnp.concatenate([img, rng[:, None], jnp.ones((n, 1), img.dtype)], axis=1)
    contrib = weight[:, None] * jnp.repeat(vals, 4, axis=0)
    acc = jnp.zeros((h * w + 1, c + 2), jnp.float32).at[idx].add(contrib)[:-1]
    total = acc[:, -1]
    mask = total > 0
    avg = jnp.where(mask[:, None], acc[:, :-1] / jnp.where(mask, total, 1.0)[:, None], 0.0)
    return avg[:, :c], avg[:, c], mask


def warp(
    image: Float[ArrayLike, "h w c"],
    depth: Float[ArrayLike, "h w"],
    R: Float[ArrayLike, "3 3"],
    t: Float[ArrayLike, "3"],
    *,
    mode: str = "soft",
    wrap: bool | None = None,
    footprint: int = 4,
    surface_tol: float = 4.0,
) -> WarpResult:
    """Render ``image`` with ``depth`` seen from the pose ``(R, t)``: W(I, D; R, t).

    Args:
      image: ``(h, w, C)`` float, the source panorama.
      depth: ``(h, w)`` metres, Euclidean range of the source view; pixels with depth
        ≤ 0, NaN or ±Inf are skipped.
      R, t: ``(3, 3)`` rotation and ``(3,)`` translation (metres); a source point ``p``
        lands at ``p @ Rᵀ + t`` in the new view (``poses.transform``).
      mode: ``"soft"`` (the original's bilinear splat) or ``"zbuffer"`` (nearest wins).
      wrap: wrap splats across the seam; default False for ``soft`` (parity), True
        for ``zbuffer``.
      footprint: ``zbuffer`` only: 4 (floor/floor+1 corners, default) or 1 (nearest pixel).
      surface_tol: ``zbuffer`` with ``footprint=4`` only: candidates whose range is
        within ``zmin · (1 + surface_tol · π / h)`` of the nearest one form the front
        surface and are blended; the default 4 covers surfaces up to about 63° from
        face-on (0.2 relative at h = 64, 0.05 at h = 256).

    Returns:
      :class:`WarpResult` with ``image (h, w, C)``, ``depth (h, w)`` (range from the
      new viewpoint, 0 at holes) and ``mask (h, w)``. No gradient flows through it.
    """
    h, w, c = v.check_image("image", image)
    dh, dw = v.check_depth("depth", depth)
    if (dh, dw) != (h, w):
        raise ValueError(f"expected depth of shape {(h, w)} to match image, got {(dh, dw)}")
    v.check_rotation("R", R)
    v.check_translation("t", t)
    if mode not in ("soft", "zbuffer"):
        raise ValueError(f"expected mode 'soft' or 'zbuffer', got {mode!r}")
    if footprint not in (1, 4):
        raise ValueError(f"expected footprint 1 or 4, got {footprint!r}")
    if wrap is None:
        wrap = mode == "zbuffer"

    sg = jax.lax.stop_gradient
    img = sg(jnp.asarray(image, jnp.float32)).reshape(h * w, c)
    d, valid = equirect.valid_depth(sg(jnp.asarray(depth, jnp.float32)))
    R = sg(jnp.asarray(R, jnp.float32))
    t = sg(jnp.asarray(t, jnp.float32))
    pts = poses.transform(equirect.backproject(d), R, t).reshape(h * w, 3)
    row, col, rng = equirect.project(pts, h, w)
    valid = valid.reshape(-1)
    if mode == "soft":
        out_img, out_depth, mask = _soft(img, d.reshape(-1), valid, rng, row, col, h, w, wrap=wrap)
    elif footprint == 1:
        out_img, out_depth, mask = _zbuffer_nearest(img, valid, rng, row, col, h, w, wrap=wrap)
    else:
        out_img, out_depth, mask = _zbuffer_blend(
            img, valid, rng, row, col, h, w, wrap=wrap, surface_tol=surface_tol
        )
    return WarpResult(out_img.reshape(h, w, c), out_depth.reshape(h, w), mask.reshape(h, w))


def fill_holes(
    image: Float[ArrayLike, "h w c"], mask: Bool[ArrayLike, "h w"], *, iterations: int = 16
) -> Float[Array, "h w c"]:
    """A rendered view with its holes (``~mask``) filled from the pixels around them.

    ``iterations`` rounds of a masked 3 × 3 mean: each round, every uncovered pixel with a
    covered neighbour takes the mean of its covered neighbours and becomes covered, so a
    hole up to ``2 · iterations`` pixels across is closed; covered pixels never change,
    and what is still uncovered after the last round stays 0. Columns wrap at the seam,
    rows clamp at the poles.

    Why (issue 40): a network shown a forward-splatted view with black holes predicts
    everything nearer, not only the holes: on the synthetic world 15–26 % nearer over the
    covered pixels than on the real photograph of the same pose, and 2–4 % once the holes
    are filled (``experiments/synth_view_bias.py``, BENCHMARKS.md). The geometric terms
    and the augmentation then train the network towards that bias.
    """
    h, w, _ = v.check_image("image", image)
    m = jnp.asarray(mask, bool)
    if m.shape != (h, w):
        raise ValueError(f"expected mask of shape {(h, w)} to match image, got {m.shape}")
    if not (isinstance(iterations, int) and iterations >= 0):
        raise ValueError(f"expected iterations an integer >= 0, got {iterations!r}")
    x = jnp.where(m[..., None], jnp.asarray(image, jnp.float32), 0.0)
    cov = m.astype(jnp.float32)[..., None]

    def box(a):  # 3 × 3 sum, columns wrapped, rows clamped (edge-padded)
        a = jnp.concatenate([a[:, -1:], a, a[:, :1]], axis=1)
        a = jnp.concatenate([a[:1], a, a[-1:]], axis=0)
        return sum(a[i : i + h, j : j + w] for i in range(3) for j in range(3))

    def round_(_, carry):
        x, cov = carry
        sx, sc = box(x * cov), box(cov)
        grown = sx / jnp.maximum(sc, 1.0)
        new = (cov == 0) & (sc > 0)
        return jnp.where(new, grown, x), jnp.where(new, 1.0, cov)

    x, _ = jax.lax.fori_loop(0, iterations, round_, (x, cov))
    return x
