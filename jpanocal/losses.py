"""The test-time calibration losses (paper §3.1) and the baselines' losses (supplement §B).

Each loss comes in two forms (optax style): ``*_terms`` returns per-element values and
a bool mask, and ``*_loss`` is their masked mean (or the RMSE built from it). Weighting
across losses happens in ``calibrate.py``. All functions take one sample; callers batch
with ``jax.vmap``. The network is run by the caller: these functions take its outputs.

Empty masks: every loss is 0 with a zero gradient, never NaN (the original divides by
zero there, DESIGN.md §4).

Norms: the paper writes ``‖·‖₂`` for the stretch loss and the baselines. Like the
original's ``sqrt(mean((D̂ − T)²))``, every such loss here is an RMSE, a mean over the
valid elements, not a sum.

Parity defaults (DESIGN.md §4): Chamfer is one-way, squared distances kept where
``< gate = 0.5 m²`` and averaged; the normal loss averages ``|n_p · (q_j − p)|`` over
the 15 nearest target points of every kept source point; the stretch loss triggers on
``mean(ln D̂)`` with thresholds :data:`jpanocal.stretch.LOG_THRESHOLDS` (0.1, 0.9).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from jpanocal import _validate as v
from jpanocal import neighbors, normals, poses, stretch
from jpanocal._signature import bind, forwards_to

__all__ = [
    "chamfer_and_normal_loss",
    "chamfer_loss",
    "chamfer_terms",
    "flip_loss",
    "mask_loss",
    "masked_log_mean",
    "masked_mean",
    "normal_loss",
    "normal_terms",
    "photometric_loss",
    "pseudo_label_loss",
    "random_patch_mask",
    "safe_rmse",
    "stretch_factors",
    "stretch_loss",
    "stretch_terms",
]


# ---------------------------------------------------------------- reductions


def masked_mean(values: Float[ArrayLike, "*s"], mask: Bool[ArrayLike, "*s"]) -> Float[Array, ""]:
    """Mean of ``values`` where ``mask``; 0 (with zero gradient) for an empty mask."""
    values = jnp.asarray(values)
    mask = jnp.asarray(mask)
    if values.shape != mask.shape:
        raise ValueError(f"expected mask of shape {values.shape}, got {mask.shape}")
    total = jnp.sum(jnp.where(mask, values, 0.0))
    return total / jnp.maximum(jnp.sum(mask), 1).astype(values.dtype)


def masked_log_mean(depth: Float[ArrayLike, "*s"], mask: Bool[ArrayLike, "*s"]) -> Float[Array, ""]:
    """Mean of ``ln depth`` where ``mask`` (the level of a depth map); 0 for an empty
    mask. Pixels outside ``mask`` never reach the log, so their values (0, NaN) give no
    NaN in the value or the gradient."""
    depth, mask = jnp.asarray(depth), jnp.asarray(mask)
    return masked_mean(jnp.log(jnp.where(mask, depth, 1.0)), mask)


def _safe_sqrt(x):
    # sqrt'(0) = inf: a perfect match (or an empty mask) must give a 0 gradient, not NaN.
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def safe_rmse(sq_err: Float[ArrayLike, "*s"], mask: Bool[ArrayLike, "*s"]) -> Float[Array, ""]:
    """``sqrt(masked_mean(sq_err, mask))``; 0 with zero gradient when empty or exact."""
    return _safe_sqrt(masked_mean(sq_err, mask))


# ---------------------------------------------------------------- input checks


def _points(name, x, layout):
    n = neighbors.check_points(name, x, layout)
    return jnp.asarray(x, jnp.float32), n


def _mask(name, mask, n, layout):
    if mask is None:
        return jnp.ones((n,), bool)
    neighbors.check_mask(name, mask, n, layout)
    return jnp.asarray(mask)


def _check_gate(gate):
    v.check_positive("gate", gate)


def _check_k(k):
    # The neighbour count: a Python or NumPy int ≥ 1, never a bool (True is an int).
    if not isinstance(k, int | np.integer) or isinstance(k, bool) or k < 1:
        raise ValueError(f"expected k to be an int ≥ 1, got {k!r}")


def _ok(points, mask):
    return mask & jnp.all(jnp.isfinite(points), axis=-1)


def _same_shape(name, x, ref_name, ref):
    if np.shape(x) != np.shape(ref):
        raise ValueError(
            f"expected {name} of the shape of {ref_name} {np.shape(ref)}, got {np.shape(x)}"
        )


def _bool(name, x):
    if jnp.result_type(x) != jnp.bool_:
        raise ValueError(f"expected {name} to have dtype bool, got {jnp.result_type(x)}")


def _depth_mask(mask, name, depth, h, w):
    """The optional ``(h, w)`` bool ``mask`` of the depth map ``name``; all True for None."""
    if mask is None:
        return jnp.ones((h, w), bool)
    _same_shape("mask", mask, name, depth)
    _bool("mask", mask)
    return jnp.asarray(mask)


def _stacked(name, x, h, w):
    """``x`` as float32 ``(K, h, w)``: K depth predictions of one ``(h, w)`` panorama."""
    x = jnp.asarray(x, jnp.float32)
    if x.ndim != 3 or x.shape[1:] != (h, w):
        raise ValueError(f"expected {name} of shape (K, {h}, {w}), got {x.shape}")
    return x


#: The arguments of :func:`_moved_pair` before the gate, by name.
_PAIR = ("src_points", "R", "t", "tgt_points", "tgt_mask", "src_mask")


def _moved_pair(src_points, R, t, tgt_points, tgt_mask, src_mask, gate):
    """The checked inputs of a geometric loss: ``(T(src), src_ok, tgt, tgt_ok)``.

    Validates shapes, dtypes, masks and the gate; invalid source points are moved as the
    origin (their rows are masked out by ``src_ok``)."""
    src, n = _points("src_points", src_points, "(n, 3)")
    tgt, m = _points("tgt_points", tgt_points, "(m, 3)")
    tgt_ok = _ok(tgt, _mask("tgt_mask", tgt_mask, m, "(m,)"))
    src_ok = _ok(src, _mask("src_mask", src_mask, n, "(n,)"))
    _check_gate(gate)
    moved = poses.transform(jnp.where(src_ok[:, None], src, 0.0), R, t)
    return moved, src_ok, tgt, tgt_ok


# ---------------------------------------------------------------- Chamfer (Eq. 5)


def chamfer_terms(
    src_points: Float[ArrayLike, "n 3"],
    R: Float[ArrayLike, "3 3"],
    t: Float[ArrayLike, "3"],
    tgt_points: Float[ArrayLike, "m 3"],
    tgt_mask: Bool[ArrayLike, " m"],
    *,
    src_mask: Bool[ArrayLike, " n"] | None = None,
    gate: float = 0.5,
    knn_method: str = "auto",
    block_size: int | None = None,
    relative: bool = False,
) -> tuple[Float[Array, " n"], Bool[Array, " n"]]:
    """One-way Chamfer residuals: ``‖T(p) − NN(T(p))‖²`` per source point (m²).

    ``T(p) = p @ Rᵀ + t`` maps the source cloud ``B(D̂)`` into the synthetic view, where
    ``tgt_points = B(F(warp(I)))`` live; ``tgt_mask`` is the splat mask (and depth
    validity). The mask is True where the source point is valid, a valid target
    exists, and the squared distance is ``< gate`` (the original's 0.5 m² gate).

    ``relative=True`` (not the original's): each residual is divided by ``‖T(p)‖²``, the
    squared range of the point from the synthetic camera (with its gradient), and ``gate``
    bounds that ratio. Scaling both clouds and ``t`` together leaves it unchanged, so,
    unlike the metric residual, a noisy prediction does not lower it by shrinking
    (``_relative``).
    """
    moved, src_ok, tgt, tgt_ok = _moved_pair(src_points, R, t, tgt_points, tgt_mask, src_mask, gate)
    d, _ = neighbors.knn(moved, tgt, 1, ref_mask=tgt_ok, method=knn_method, block_size=block_size)
    d = d[:, 0] / _range2(moved) if relative else d[:, 0]
    keep = src_ok & (d < gate)
    return jnp.where(keep, d, 0.0), keep


def _range2(points):
    """``‖p‖²`` per point, floored at 1 mm² (a point at the camera has no scale to divide by)."""
    return jnp.maximum(jnp.sum(jnp.square(points), axis=-1), 1e-6)


def _relative(moved, d2, plane):
    """The relative forms of the geometric residuals at the points ``moved (n, 3)``:
    ``d2 / ‖p‖²`` (squared distances ``(n,)``) and ``plane / ‖p‖`` (point-to-plane
    distances ``(n, k)``). Dimensionless, and invariant when the clouds and ``t`` scale
    together."""
    r2 = _range2(moved)
    return d2 / r2, plane / jnp.sqrt(r2)[:, None]


@forwards_to(chamfer_terms)
def chamfer_loss(*args, direction: str = "one-way", **kwargs) -> Float[Array, ""]:
    """The Chamfer loss (Eq. 5): gated mean of :func:`chamfer_terms`.

    ``direction="one-way"`` (parity default) matches every transformed source point to
    the target cloud. ``"symmetric"`` adds the target-to-source term (the sum of the
    two gated means, as PyTorch3D's ``chamfer_distance``). The other arguments are
    :func:`chamfer_terms`'s.
    """
    if direction not in ("one-way", "symmetric"):
        raise ValueError(f"expected direction in ('one-way', 'symmetric'), got {direction!r}")
    loss = masked_mean(*chamfer_terms(*args, **kwargs))
    if direction == "symmetric":
        a = bind(chamfer_terms, args, kwargs)
        src, n = _points("src_points", a["src_points"], "(n, 3)")
        moved = poses.transform(src, a["R"], a["t"])
        src_mask = _mask("src_mask", a["src_mask"], n, "(n,)")
        eye, zero = jnp.eye(3, dtype=jnp.float32), jnp.zeros((3,), jnp.float32)
        kw = {k: a[k] for k in ("gate", "knn_method", "block_size", "relative")}
        loss = loss + masked_mean(
            *chamfer_terms(
                a["tgt_points"], eye, zero, moved, src_mask, src_mask=a["tgt_mask"], **kw
            )
        )
    return loss


# ---------------------------------------------------------------- point-to-plane (Eq. 6)


@forwards_to(chamfer_terms)
def normal_terms(*args, k: int = 15, **kwargs) -> tuple[Float[Array, "n k"], Bool[Array, "n k"]]:
    """Point-to-plane residuals ``|n_p · (q_j − p)|`` (m), ``(n, k)``, and their mask.

    ``p`` runs over the transformed source cloud ``T(src)``, ``n_p`` is its PCA normal
    from its own ``k`` nearest neighbours (itself included, :func:`normals.estimate_normals`),
    and ``q_j`` are the ``k`` nearest valid target points. A row is kept where ``p`` is
    valid and the first neighbour's squared distance is ``< gate``; padded neighbours
    (fewer than ``k`` valid targets) are masked out. Gradients flow through ``p``,
    ``q_j`` and the normals. The other arguments are :func:`chamfer_terms`'s.
    """
    a = bind(chamfer_terms, args, kwargs)
    gate, knn_method = a["gate"], a["knn_method"]
    moved, src_ok, tgt, tgt_ok = _moved_pair(*(a[n] for n in _PAIR), gate)
    _check_k(k)
    d, idx = neighbors.knn(
        moved, tgt, k, ref_mask=tgt_ok, method=knn_method, block_size=a["block_size"]
    )
    return _normal_terms(moved, src_ok, tgt, tgt_ok, d, idx, gate, knn_method, a["relative"])


def _normal_terms(moved, src_ok, tgt, tgt_ok, d, idx, gate, knn_method, relative):
    """Point-to-plane residuals from the ``k``-NN ``(d, idx)`` of ``moved`` in ``tgt``."""
    nrm = normals.estimate_normals(moved, k=idx.shape[1], mask=src_ok, knn_method=knn_method)
    valid = idx >= 0
    diff = neighbors.offsets_xyz(moved, jnp.where(tgt_ok[:, None], tgt, 0.0), idx)
    res = jnp.abs(_dot_xyz(nrm, diff))
    first = d[:, 0]
    if relative:
        first, res = _relative(moved, first, res)
    keep = (src_ok & (first < gate))[:, None] & valid
    return jnp.where(keep, res, 0.0), keep


def _dot_xyz(vec, xyz):
    """``vec (n, 3)`` · each of the ``(n, k)`` offsets ``xyz``: ``(n, k)``."""
    return vec[:, 0, None] * xyz[0] + vec[:, 1, None] * xyz[1] + vec[:, 2, None] * xyz[2]


@forwards_to(normal_terms)
def normal_loss(*args, **kwargs) -> Float[Array, ""]:
    """The point-to-plane loss (Eq. 6): mean of :func:`normal_terms` over all kept ``(p, j)``.

    Takes exactly :func:`normal_terms`'s arguments.
    """
    return masked_mean(*normal_terms(*args, **kwargs))


@forwards_to(normal_terms)
def chamfer_and_normal_loss(*args, **kwargs) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """``(chamfer_loss, normal_loss)`` (Eq. 5 and 6, one-way) from one shared search.

    Takes exactly :func:`normal_terms`'s arguments. Equal to ``(chamfer_loss(...), normal_loss(...))`` with the same arguments (up to
    the order of exactly tied neighbours), but cheaper: both losses match the same
    transformed source cloud against the same target cloud, so one ``k``-NN search
    serves both, its first column being the Chamfer 1-NN. Two searches remain (that
    one and the source cloud's own ``k``-NN for its normals) instead of three; with
    the kdtree back end both run in one host callback
    (:func:`jpanocal.neighbors.knn_indices_many`), and the target neighbours are
    gathered once for both losses.
    """
    a = bind(normal_terms, args, kwargs)
    k, gate, knn_method, block_size = a["k"], a["gate"], a["knn_method"], a["block_size"]
    moved, src_ok, tgt, tgt_ok = _moved_pair(*(a[n] for n in _PAIR), gate)
    n, m = moved.shape[0], tgt.shape[0]
    _check_k(k)
    if k > m:
        raise ValueError(f"expected k ≤ m = {m} reference points, got k = {k}")
    if k > n:
        raise ValueError(f"expected k ≤ n = {n} source points (their normals), got k = {k}")
    self_idx, idx = neighbors.knn_indices_many(
        [(moved, moved, src_ok, k), (moved, tgt, tgt_ok, k)],
        method=knn_method,
        block_size=block_size,
    )
    nrm = normals.normals_from_neighbors(moved, self_idx, src_ok)
    valid = idx >= 0
    diff = neighbors.offsets_xyz(moved, jnp.where(tgt_ok[:, None], tgt, 0.0), idx)  # one gather
    d1 = sum(jnp.square(c[:, 0]) for c in diff)
    res = jnp.abs(_dot_xyz(nrm, diff))
    if a["relative"]:
        d1, res = _relative(moved, d1, res)
    keep1 = src_ok & valid[:, 0] & (d1 < gate)
    chamfer = masked_mean(jnp.where(keep1, d1, 0.0), keep1)
    keep = keep1[:, None] & valid
    normal = masked_mean(jnp.where(keep, res, 0.0), keep)
    return chamfer, normal


# ---------------------------------------------------------------- stretch (Eq. 4)


def stretch_factors(
    depth: Float[ArrayLike, "h w"],
    *,
    trigger: str = "log",
    thresholds: tuple[float, float] = stretch.LOG_THRESHOLDS,
    delta: tuple[float, float] = stretch.MEAN_THRESHOLDS,
    sigma: float = 0.8,
    height_band: tuple[float, float] = stretch.HEIGHT_BAND,
) -> tuple[Float[Array, "2"], Bool[Array, ""]]:
    """The stretch factors ``ks (2,)`` for a prediction ``depth`` and whether the loss is on.

    The trigger is :func:`jpanocal.stretch.scene_scale` (shared with the augmentation):
    ``trigger="log"`` (parity: the original) compares ``mean(ln D̂)`` over valid pixels
    with ``thresholds``; ``"mean"`` (the paper) compares ``mean(D̂)`` with ``delta`` (m);
    ``"floor"`` reads the camera height the prediction implies against ``height_band``
    (m) first (:func:`jpanocal.stretch.scene_scale`).
    Above the upper threshold the scene is large and ``ks = (σ, σ²)`` (shrink it,
    0.8 and 0.64); below the lower one it is small and ``ks = (1/σ, 1/σ²)`` (1.25 and
    1.5625); in between (or with no valid pixel) ``active`` is False and ``ks = (1, 1)``.
    """
    v.check_depth("depth", depth)
    if not 0 < sigma < 1:
        raise ValueError(f"expected 0 < sigma < 1, got {sigma!r}")
    d = lax.stop_gradient(jnp.asarray(depth))  # a trigger, not a loss term
    # scene_scale checks the trigger name.
    large, small = stretch.scene_scale(
        d, trigger=trigger, thresholds=thresholds, delta=delta, height_band=height_band
    )
    ks = jnp.where(
        large,
        jnp.asarray([sigma, sigma**2], jnp.float32),
        jnp.where(small, jnp.asarray([1 / sigma, 1 / sigma**2], jnp.float32), jnp.ones(2)),
    )
    return ks, large | small


def _default_unstretch(pred, k):
    return stretch.stretch_depth(pred, 1.0 / k)


def stretch_terms(
    depth: Float[ArrayLike, "h w"],
    stretched_predictions: Float[ArrayLike, "K h w"],
    ks: Float[ArrayLike, " K"],
    *,
    mask: Bool[ArrayLike, "h w"] | None = None,
    unstretch: Callable | None = None,
) -> tuple[Float[Array, "K h w"], Bool[Array, "K h w"]]:
    """Squared residuals ``(D̂ − T_k)²`` (m²) of the stretch loss and their mask, ``(K, h, w)``.

    ``stretched_predictions[k]`` is the frozen reference network's prediction on
    ``stretch_image(I, ks[k])``; the target is ``T_k = stretch_depth(pred_k, 1/ks[k])``
    (un-stretched, range-corrected). Targets are treated as constants
    (``stop_gradient``, as the original's frozen copy); only ``depth`` (the current
    network's ``D̂`` of the unstretched image) carries gradient. ``unstretch(pred, k)``
    overrides the default un-stretch. Valid: ``D̂`` and ``T_k`` valid and ``mask``.
    """
    from jpanocal import equirect

    h, w = v.check_depth("depth", depth)
    preds = _stacked("stretched_predictions", stretched_predictions, h, w)
    ks = jnp.asarray(ks, jnp.float32)
    if ks.shape != (preds.shape[0],):
        raise ValueError(f"expected ks of shape ({preds.shape[0]},), got {ks.shape}")
    mask = _depth_mask(mask, "depth", depth, h, w)
    fn = unstretch or _default_unstretch
    targets = lax.stop_gradient(jnp.stack([fn(preds[i], ks[i]) for i in range(preds.shape[0])]))
    d, d_ok = equirect.valid_depth(depth)
    tg, t_ok = jax.vmap(equirect.valid_depth)(targets)
    keep = d_ok[None] & t_ok & mask[None]
    return jnp.where(keep, jnp.square(d[None] - tg), 0.0), keep


def stretch_loss(
    depth: Float[ArrayLike, "h w"],
    stretched_predictions: Float[ArrayLike, "K h w"],
    ks: Float[ArrayLike, " K"],
    *,
    active: Bool[ArrayLike, ""] | bool = True,
    mask: Bool[ArrayLike, "h w"] | None = None,
    unstretch: Callable | None = None,
) -> Float[Array, ""]:
    """The stretch loss (Eq. 4): per ``k`` the RMSE ``sqrt(mean((D̂ − T_k)²))``, averaged over ``k``.

    Multiplied out by ``active`` with ``jnp.where`` (from :func:`stretch_factors`), so a
    vmapped batch may mix triggered and untriggered images; inactive gives 0, zero gradient.
    """
    sq, keep = stretch_terms(depth, stretched_predictions, ks, mask=mask, unstretch=unstretch)
    rmse = jax.vmap(safe_rmse)(sq, keep)
    return jnp.where(jnp.asarray(active), jnp.mean(rmse), 0.0)


# ---------------------------------------------------------------- baselines (supplement §B)


def _depth_pair(name_a, a, name_b, b, mask):
    h, w = v.check_depth(name_a, a)
    v.check_depth(name_b, b)
    _same_shape(name_b, b, name_a, a)
    return h, w, _depth_mask(mask, name_a, a, h, w)


def _depth_rmse(pred, target, mask):
    from jpanocal import equirect

    p, p_ok = equirect.valid_depth(pred)
    q, q_ok = equirect.valid_depth(target)
    keep = p_ok & q_ok & mask
    return safe_rmse(jnp.square(p - q), keep)


def flip_loss(
    pred: Float[ArrayLike, "h w"],
    pred_of_flipped: Float[ArrayLike, "h w"],
    *,
    mask: Bool[ArrayLike, "h w"] | None = None,
) -> Float[Array, ""]:
    """Flip consistency ``‖F(T_flip I) − T_flip F(I)‖₂`` as an RMSE over valid pixels (m).

    ``pred = F(I)``, ``pred_of_flipped = F(T_flip I)`` with ``T_flip`` the horizontal
    flip (columns reversed, a mirror of the panorama). Both carry gradient.
    """
    _, _, mask = _depth_pair("pred", pred, "pred_of_flipped", pred_of_flipped, mask)
    return _depth_rmse(pred_of_flipped, jnp.flip(jnp.asarray(pred), axis=1), mask)


def random_patch_mask(
    key: Array, h: int, w: int, *, n_h: int = 4, n_w: int = 8, drop: float = 0.1
) -> Bool[Array, "h w"]:
    """The mask-consistency mask ``M̃ (h, w)``: True = kept, ``round(drop · n_h · n_w)`` patches dropped.

    The panorama is split into ``n_h × n_w`` patches (square at 2:1 with 4 × 8); the
    dropped patches are drawn without replacement (3 of 32 by default).
    """
    v.check_size(h, w)
    if not 0 <= drop < 1:
        raise ValueError(f"expected 0 ≤ drop < 1, got {drop!r}")
    n_drop = int(round(drop * n_h * n_w))
    order = jax.random.permutation(key, n_h * n_w)
    dropped = jnp.zeros((n_h * n_w,), bool).at[order[:n_drop]].set(True)
    rows = (jnp.arange(h) * n_h) // h
    cols = (jnp.arange(w) * n_w) // w
    patch = rows[:, None] * n_w + cols[None, :]
    return ~dropped[patch]


def mask_loss(
    pred: Float[ArrayLike, "h w"],
    pred_of_masked: Float[ArrayLike, "h w"],
    patch_mask: Bool[ArrayLike, "h w"],
) -> Float[Array, ""]:
    """Mask consistency ``‖M̃∘F(I) − M̃∘F(M̃∘I)‖₂`` as an RMSE over the kept, valid pixels (m).

    ``pred = F(I)``, ``pred_of_masked = F(M̃∘I)``, ``patch_mask = M̃`` from
    :func:`random_patch_mask`. Dropped pixels are excluded from the mean rather than
    counted as zeros.
    """
    _, _, patch_mask = _depth_pair("pred", pred, "pred_of_masked", pred_of_masked, patch_mask)
    return _depth_rmse(pred, pred_of_masked, patch_mask)


def pseudo_label_loss(
    pred: Float[ArrayLike, "h w"],
    preds_of_rolled: Float[ArrayLike, "K h w"],
    shifts: Int[ArrayLike, " K"],
    *,
    mask: Bool[ArrayLike, "h w"] | None = None,
) -> Float[Array, ""]:
    """Pseudo labelling ``‖F(I) − (1/K) Σ_k T_rot(F(T_rot(I, s_k)), −s_k)‖₂`` as an RMSE (m).

    ``preds_of_rolled[k] = F(jnp.roll(I, shifts[k], axis=1))`` (a yaw rotation is a
    column roll; the supplement uses K = 4, shifts ``k·w/4``). Each is rolled back by
    ``−shifts[k]`` and averaged over the valid predictions into the pseudo label, which
    is a constant (``stop_gradient``).
    """
    from jpanocal import equirect

    h, w = v.check_depth("pred", pred)
    preds = _stacked("preds_of_rolled", preds_of_rolled, h, w)
    shifts = jnp.asarray(shifts)
    if shifts.shape != (preds.shape[0],) or not jnp.issubdtype(shifts.dtype, jnp.integer):
        raise ValueError(
            f"expected integer shifts of shape ({preds.shape[0]},), got {shifts.shape} {shifts.dtype}"
        )
    mask = _depth_mask(mask, "pred", pred, h, w)
    unrolled = jax.vmap(lambda p, s: jnp.roll(p, -s, axis=1))(preds, shifts)
    vals, oks = jax.vmap(equirect.valid_depth)(unrolled)
    count = jnp.sum(oks, axis=0)
    label = lax.stop_gradient(jnp.sum(vals, axis=0) / jnp.maximum(count, 1))
    return _depth_rmse(pred, jnp.where(count > 0, label, 0.0), mask)


def photometric_loss(
    image: Float[ArrayLike, "h w 3"],
    reconstructed: Float[ArrayLike, "h w 3"],
    mask: Bool[ArrayLike, "h w"],
) -> Float[Array, ""]:
    """Photometric consistency ``‖I − W(I_warp, D_warp; R̃⁻¹, t̃⁻¹)‖₂`` as an RMSE over masked pixels.

    ``reconstructed`` is the image warped back from the synthetic view with the
    network's depth of it, ``mask`` its splat coverage. Mean over pixels and channels.
    """
    h, w, c = v.check_image("image", image)
    v.check_image("reconstructed", reconstructed)
    _same_shape("reconstructed", reconstructed, "image", image)
    if np.shape(mask) != (h, w):
        raise ValueError(f"expected mask of shape ({h}, {w}), got {np.shape(mask)}")
    _bool("mask", mask)
    a = jnp.asarray(image, jnp.float32)
    b = jnp.asarray(reconstructed, jnp.float32)
    keep = jnp.broadcast_to(jnp.asarray(mask)[..., None], (h, w, c))
    ok = keep & jnp.isfinite(a) & jnp.isfinite(b)
    # Zero non-finite entries before the difference so no NaN reaches the backward pass.
    diff = jnp.where(ok, a, 0.0) - jnp.where(ok, b, 0.0)
    return safe_rmse(jnp.square(diff), ok)
