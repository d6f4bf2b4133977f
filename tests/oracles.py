"""Independent float64 NumPy/SciPy references for the tests.

Nothing here imports jpanocal: each oracle re-derives the frame of DESIGN.md §3
from scratch, so a bug in ``jpanocal.equirect`` cannot hide in its own reference.
"""

from __future__ import annotations

import math

import numpy as np


def rays(h: int, w: int) -> np.ndarray:
    """Unit rays ``(h, w, 3)`` float64: e = π/2 − π(r+.5)/h, a = π − 2π(c+.5)/w."""
    r = np.arange(h, dtype=np.float64) + 0.5
    c = np.arange(w, dtype=np.float64) + 0.5
    e = np.pi / 2 - np.pi * r / h
    a = np.pi - 2 * np.pi * c / w
    e, a = np.meshgrid(e, a, indexing="ij")
    return np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1)


def box_depth(dirs: np.ndarray, lo, hi, origin=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Distance from ``origin`` (inside the box) to the walls of the box ``[lo, hi]`` along ``dirs``.

    Ray–box (slab) intersection from the inside: the exit distance is the smallest
    positive ``(bound − o) / d`` over the three axes.
    """
    lo = np.asarray(lo, np.float64)
    hi = np.asarray(hi, np.float64)
    o = np.asarray(origin, np.float64)
    d = np.asarray(dirs, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_hi = np.where(d > 0, (hi - o) / d, np.inf)
        t_lo = np.where(d < 0, (lo - o) / d, np.inf)
    return np.minimum(t_hi, t_lo).min(axis=-1)


# --- geometry helper (branch geometry): stretch, warp, metrics -------------------------


def pano_stretch_original(img: np.ndarray, k: float) -> np.ndarray:
    """The original's stretch (HorizonNet ``pano_stretch`` with kx = ky = k), float64.

    Output latitude ``v`` (pixel centres, negative at the top) reads the input latitude
    ``atan(k tan v)`` in the same column, bilinearly with SciPy's legacy
    ``mode='wrap'`` on both axes. ``img`` is ``(h, w)`` or ``(h, w, C)``.
    """
    from scipy.ndimage import map_coordinates

    img = np.asarray(img, np.float64)
    h, w = img.shape[:2]
    lat = ((np.arange(h) + 0.5) / h - 0.5) * np.pi
    src_lat = np.arctan(k * np.tan(lat))
    rows = (src_lat / np.pi + 0.5) * h - 0.5
    rr, cc = np.meshgrid(rows, np.arange(w, dtype=np.float64), indexing="ij")
    chans = img[..., None] if img.ndim == 2 else img
    out = np.stack(
        [
            map_coordinates(chans[..., i], [rr, cc], order=1, mode="wrap")
            for i in range(chans.shape[-1])
        ],
        axis=-1,
    )
    return out[..., 0] if img.ndim == 2 else out


def stretch_range_factor_original(h: int, k: float) -> np.ndarray:
    """The original's range correction for stretch factor k: ``1/‖(sinθ/k, sinθ/k, cosθ)‖``
    with end-point colatitudes ``θ = π r / (h − 1)`` (it divides the ``1/k``-unstretched
    map by the norm of the sphere point scaled by ``[1/k', 1/k', 1]``)."""
    th = np.pi * np.arange(h) / (h - 1)
    return 1.0 / np.sqrt(np.sin(th) ** 2 / k**2 + np.cos(th) ** 2)


def project(points: np.ndarray, h: int, w: int):
    """Float64 (row, col, range) of points ``(..., 3)`` in the DESIGN.md §3 frame."""
    p = np.asarray(points, np.float64)
    rng = np.linalg.norm(p, axis=-1)
    e = np.arctan2(p[..., 2], np.linalg.norm(p[..., :2], axis=-1))
    a = np.arctan2(p[..., 1], p[..., 0])
    row = (np.pi / 2 - e) * h / np.pi - 0.5
    col = np.mod((np.pi - a) * w / (2 * np.pi) - 0.5, w)
    return row, col, rng


def _splat_column(azimuth: float, w: int, wrap: bool) -> float:
    """Continuous column of an azimuth (pixel centres at integers).

    ``atan2`` returns azimuths in (−π, π], and ``a = π − 2π(c + 0.5)/w`` maps that
    interval onto columns [−0.5, w − 0.5) without any wrapping: the half column
    left of column 0 (a just below π) comes out in [−0.5, 0), not near w. That is
    the original's column range (no wrap at the seam). With ``wrap`` the column is
    reduced mod w into [0, w), the convention of DESIGN.md §3.
    """
    col = (math.pi - azimuth) * w / (2.0 * math.pi) - 0.5
    return col % w if wrap else col


def soft_splat(image, depth, R, t, *, wrap=False, max_depth=20.0, thresh=1e-3):
    """Float64 forward bilinear splat (the original's ``render``), one source at a time.

    Written from DESIGN.md §4, not from ``jpanocal.warp``: a plain Python loop over
    the source pixels. A source pixel is valid when its depth is finite and > 0. Its
    point ``p = depth · ray`` (frame of :func:`rays`) lands at ``q = R p + t`` (that
    is ``p @ Rᵀ + t``) and is projected to a continuous ``(row, col)``. Each of the
    four target pixels at floor/floor+1 of ``row`` and ``col`` gets the bilinear
    weight ``(1 − |row − r|)(1 − |col − c|)``; a corner whose bilinear weight is
    below ``thresh`` is dropped, the rest are multiplied by ``exp(−2 d / max_depth)``
    with ``d`` the source depth. Colour, the new-view range ``‖q‖`` and the weight
    accumulate per target; the output is the weighted average, and targets whose
    total weight is ≤ ``thresh`` are holes (0, False). Rows never wrap (corners
    outside [0, h) are dropped). Columns: see :func:`_splat_column`; without
    ``wrap`` corners outside [0, w) are dropped, with it their column is taken mod w.

    Returns ``(image (h, w, C), range (h, w), mask (h, w))``.
    """
    image = np.asarray(image, np.float64)
    depth = np.asarray(depth, np.float64)
    R = np.asarray(R, np.float64)
    t = np.asarray(t, np.float64)
    h, w, c = image.shape
    ray = rays(h, w)
    colour = np.zeros((h, w, c))
    rng_sum = np.zeros((h, w))
    total = np.zeros((h, w))
    for r in range(h):
        for cc in range(w):
            d = float(depth[r, cc])
            if not (math.isfinite(d) and d > 0):
                continue
            x, y, z = R @ (d * ray[r, cc]) + t
            dist = math.sqrt(x * x + y * y + z * z)
            row = (math.pi / 2 - math.atan2(z, math.hypot(x, y))) * h / math.pi - 0.5
            col = _splat_column(math.atan2(y, x), w, wrap)
            depth_weight = math.exp(-2.0 * d / max_depth)
            r0, c0 = math.floor(row), math.floor(col)
            for tr in (r0, r0 + 1):
                for tc in (c0, c0 + 1):
                    bil = (1.0 - abs(row - tr)) * (1.0 - abs(col - tc))
                    if bil < thresh or not 0 <= tr < h:
                        continue
                    if not wrap and not 0 <= tc < w:
                        continue
                    pix = (tr, tc % w)
                    wgt = bil * depth_weight
                    colour[pix] += wgt * image[r, cc]
                    rng_sum[pix] += wgt * dist
                    total[pix] += wgt
    mask = total > thresh
    safe = np.where(mask, total, 1.0)
    out = np.where(mask[..., None], colour / safe[..., None], 0.0)
    return out, np.where(mask, rng_sum / safe, 0.0), mask


def depth_metrics(pred, gt, mask=None, min_depth=0.1, max_depth=10.0, quirk=False) -> dict:
    """Float64 depth metrics of one image, a per-pixel loop over DESIGN.md §4's definition.

    Written from the definition, not from ``jpanocal.metrics``: a pixel is scored when
    its gt is finite and > 0, its prediction finite, and ``mask`` (if given) is True.
    Each scored pixel is handled on its own with Python floats: the prediction is
    floored at ``min_depth``; the gt is floored at ``min_depth`` and capped at
    ``max_depth`` (with ``quirk``, the original's: gt := ``max_depth`` where the
    floored prediction exceeds ``max_depth``). Every metric is then a plain mean over
    the scored pixels of its per-pixel term (RMSEs: the root of that mean). NaN
    metrics and ``count = 0`` when no pixel is scored.
    """
    import math

    pred = np.asarray(pred, np.float64)
    gt = np.asarray(gt, np.float64)
    keep = (
        np.ones(gt.shape, bool)
        if mask is None
        else np.broadcast_to(np.asarray(mask, bool), gt.shape)
    )
    terms: dict[str, list[float]] = {
        k: []
        for k in ("mae", "abs_rel", "sq_rel", "rmse", "rmse_log10", "rmse_log", "d1", "d2", "d3")
    }
    pixels = zip(gt.ravel().tolist(), pred.ravel().tolist(), keep.ravel().tolist(), strict=True)
    for g, p, m in pixels:
        if not (m and math.isfinite(g) and g > 0 and math.isfinite(p)):
            continue
        p = max(p, min_depth)
        g = min(max(g, min_depth), max_depth)
        if quirk and p > max_depth:
            g = max_depth
        ratio = max(g / p, p / g)
        terms["mae"].append(abs(g - p))
        terms["abs_rel"].append(abs(g - p) / g)
        terms["sq_rel"].append((g - p) ** 2 / g)
        terms["rmse"].append((g - p) ** 2)
        terms["rmse_log10"].append((math.log10(g) - math.log10(p)) ** 2)
        terms["rmse_log"].append((math.log(g) - math.log(p)) ** 2)
        terms["d1"].append(float(ratio < 1.25))
        terms["d2"].append(float(ratio < 1.25**2))
        terms["d3"].append(float(ratio < 1.25**3))
    n = len(terms["mae"])
    mean = {k: (math.fsum(v) / n if n else float("nan")) for k, v in terms.items()}
    return {
        "mae": mean["mae"],
        "abs_rel": mean["abs_rel"],
        "sq_rel": mean["sq_rel"],
        "rmse": math.sqrt(mean["rmse"]),
        "rmse_log10": math.sqrt(mean["rmse_log10"]),
        "rmse_log": math.sqrt(mean["rmse_log"]),
        "delta1": mean["d1"],
        "delta2": mean["d2"],
        "delta3": mean["d3"],
        "count": n,
    }


def box_entry_depth(dirs: np.ndarray, lo, hi, origin=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Entry distance into the box ``[lo, hi]`` (origin outside) along ``dirs``; ``inf`` if missed.

    Slab method: the ray is inside every slab for ``t`` in ``[max t_near, min t_far]``.
    """
    lo = np.asarray(lo, np.float64)
    hi = np.asarray(hi, np.float64)
    o = np.asarray(origin, np.float64)
    d = np.asarray(dirs, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - o) / d
        t2 = (hi - o) / d
    t_near = np.nanmax(np.minimum(t1, t2), axis=-1)
    t_far = np.nanmin(np.maximum(t1, t2), axis=-1)
    hit = (t_near <= t_far) & (t_near > 0)
    return np.where(hit, t_near, np.inf)


def zbuffer_depth(points: np.ndarray, h: int, w: int) -> np.ndarray:
    """Brute-force z-buffer of camera-frame ``points (n, 3)``: per pixel the nearest range.

    A loop over points, nearest pixel centre (e = π/2 − π(r+.5)/h, a = π − 2π(c+.5)/w),
    rows clamped, columns wrapped; 0 where no point lands.
    """
    depth = np.zeros((h, w))
    best = np.full((h, w), np.inf)
    for p in np.asarray(points, np.float64):
        rng = float(np.linalg.norm(p))
        if rng <= 0:
            continue
        e = np.arctan2(p[2], np.hypot(p[0], p[1]))
        a = np.arctan2(p[1], p[0])
        r = int(np.clip(np.rint((np.pi / 2 - e) * h / np.pi - 0.5), 0, h - 1))
        c = int(np.mod(np.rint((np.pi - a) * w / (2 * np.pi) - 0.5), w))
        if rng < best[r, c]:
            best[r, c] = rng
            depth[r, c] = rng
    return depth


def knn_brute(query: np.ndarray, ref: np.ndarray, k: int, ref_mask=None):
    """Float64 brute-force k-NN: ``(sq_dists (n, k), idx (n, k))``, padding ``inf / -1``.

    NaN rows of either cloud are never neighbours; NaN queries get only padding.
    """
    q = np.asarray(query, np.float64)
    r = np.asarray(ref, np.float64)
    ok = np.all(np.isfinite(r), -1)
    if ref_mask is not None:
        ok &= np.asarray(ref_mask, bool)
    d = ((q[:, None, :] - r[None, :, :]) ** 2).sum(-1)
    d = np.where(ok[None, :] & np.all(np.isfinite(q), -1)[:, None], d, np.inf)
    idx = np.argsort(d, axis=1, kind="stable")[:, :k]
    dist = np.take_along_axis(d, idx, 1)
    return dist, np.where(np.isfinite(dist), idx, -1)


def pca_normals(points: np.ndarray, k: int) -> np.ndarray:
    """Float64 PCA normals (smallest-eigenvalue eigenvector), sign unnormalised."""
    p = np.asarray(points, np.float64)
    _, idx = knn_brute(p, p, k)
    nb = p[idx]
    c = nb - nb.mean(1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", c, c) / k
    return np.linalg.eigh(cov)[1][..., 0]


def conv2d_weight_grad(x: np.ndarray, g: np.ndarray, kh: int, kw: int, pads) -> np.ndarray:
    """float64 weight gradient of a stride-1 NHWC/HWIO conv, by the definition.

    ``dW[i, j, c, o] = Σ_{n,y,x} x_pad[n, y+i, x+j, c] · g[n, y, x, o]``.
    """
    x = np.asarray(x, np.float64)
    g = np.asarray(g, np.float64)
    xp = np.pad(x, ((0, 0), tuple(pads[0]), tuple(pads[1]), (0, 0)))
    _, ho, wo, _ = g.shape
    dw = np.zeros((kh, kw, x.shape[-1], g.shape[-1]))
    for i in range(kh):
        for j in range(kw):
            dw[i, j] = np.einsum("nyxc,nyxo->co", xp[:, i : i + ho, j : j + wo], g)
    return dw
