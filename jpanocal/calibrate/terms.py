"""Loss terms of the calibration methods: what each runs on the batch and what it computes.

A **term** (:class:`Term`) is two functions and a few flags:

* ``inputs(ctx) -> dict``: run the network on the batch as the term needs (through the
  :class:`Context`) and return the arrays its loss reads, each with a leading batch
  axis ``B``;
* ``loss(x, config) -> dict[str, scalar]``: the unweighted value of ONE panorama
  (vmapped over the batch by :func:`jpanocal.calibrate.step.batch_loss`).

:data:`TERMS` is the only place that maps a term's name to behaviour; the methods built
from terms are in :mod:`jpanocal.calibrate.methods`.

The paper's total loss (Eq. 1) for one panorama ``I`` with prediction ``D̂ = F(I)``::

    L = λ_s · L_stretch + λ_c · L_chamfer + λ_n · L_normal

* ``L_stretch`` (Eq. 4, with S_img and S_dpt of Eq. 2–3): RMSE between ``D̂`` and the
  frozen reference network's predictions on the stretched images, un-stretched and
  range-corrected; it only fires on large or small scenes (``losses.stretch_factors``,
  per image).
* ``L_chamfer`` (Eq. 5): one-way Chamfer distance between ``transform(B(D̂), R, t)`` and
  ``B(F(W(I, D̂; R, t)))``, gated at 0.5 m², with its own random pose.
* ``L_normal`` (Eq. 6): point-to-plane distance between the same kind of pair, with a
  second, independent random pose.

Weights: ``LossConfig(weights="code")`` gives the original code's effective weights
(1, 2, 2), the parity default; ``weights="paper"`` gives (1, 1, 1).

Baselines (supplement §B), as implemented here:

* ``flip``, ``mask``, ``pseudo-label`` use ``losses.flip_loss``/``mask_loss``/
  ``pseudo_label_loss``; in ``mask`` the un-masked prediction is the (stop-gradient)
  target, in ``flip`` both predictions carry gradient.
* ``photometric``: ``warp`` is not differentiable, so the image is reconstructed by
  *inverse* warping (each pixel of the synthetic view is back-projected with the
  network's depth of that view, moved into the source view and looks up I there) and
  compared with the synthetic view (``losses.photometric_loss``). Differentiable in
  ``D_warp``, as the paper's formula intends.
* ``t2net``, ``crdoco``, ``feature-consistency``: the style transfer is AdaIN on
  per-channel image statistics (:func:`adain`), not a VGG-feature AdaIN network; the
  source panoramas are labelled renders of the synthetic source domain; the
  "intermediate activations" are the network's deepest (bottleneck) activation.
* ``bn-stats``: one train-mode forward pass per batch updates the running statistics
  (the model's BN momentum); nothing else changes. It has no terms.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from jpanocal import augment, equirect, losses, poses, stretch, warp
from jpanocal.calibrate.config import LossConfig
from jpanocal.calibrate.network import apply

__all__ = [
    "CHAMFER_STREAM",
    "MASK_STREAM",
    "NORMAL_STREAM",
    "PHOTOMETRIC_STREAM",
    "SYNTH_STREAM",
    "TERMS",
    "Context",
    "Term",
    "adain",
    "freeze_scale",
    "panorama_loss",
]

_sg = jax.lax.stop_gradient

# Key streams: each random draw of a step folds its own constant into the per-sample
# keys, so adding a term never changes another term's randomness.
SYNTH_STREAM, CHAMFER_STREAM, NORMAL_STREAM, MASK_STREAM, PHOTOMETRIC_STREAM = range(5)


# ----------------------------------------------------------------------------
# What a term's inputs function sees
# ----------------------------------------------------------------------------


class Context:
    """The batch, the network and the prediction ``D̂``, for the terms' ``inputs``.

    Built once per step while tracing. ``images (B, h, w, 3)`` are the batch's
    panoramas (offline: augmented views already synthesised), ``pred (B, h, w)`` the
    network's prediction on them (with gradient), ``feat`` its bottleneck activation
    when a term of the method asks for features (else None). :meth:`once` memoises a
    network pass that several terms share (one pass, one gradient path).
    """

    def __init__(
        self, model, config, params, state, batch, sample_keys, images, *, features, terms=()
    ):
        self.model, self.config, self.params, self.state = model, config, params, state
        self.terms = tuple(terms)  # the names of the terms this step evaluates
        self.batch, self.images, self.features = batch, images, features
        self._sample_keys = sample_keys
        self._memo: dict[str, object] = {}
        if features:
            self.pred, self.feat = self.net_features(images)
        else:
            self.pred, self.feat = self.net(images), None
        self.pred_sg = _sg(self.pred)

    @property
    def shape(self) -> tuple[int, int, int]:
        b, h, w, _ = self.images.shape
        return b, h, w

    def keys(self, stream: int) -> jax.Array:
        """Per-sample keys ``(B,)`` of one random stream."""
        return jax.vmap(lambda k: jax.random.fold_in(k, stream))(self._sample_keys)

    def net(self, x):
        """The network being calibrated, inference mode: ``(N, h, w, 3) -> (N, h, w)``."""
        return apply(self.model, self.params, self.state.batch_stats, x)

    def net_features(self, x):
        """Like :meth:`net`, plus the bottleneck activation."""
        return apply(self.model, self.params, self.state.batch_stats, x, features=True)

    def forward(self, x):
        """``(prediction, features or None)``: with features iff the method needs them."""
        return self.net_features(x) if self.features else (self.net(x), None)

    def reference(self, x):
        """The frozen reference network of the stretch loss (re-synced per epoch)."""
        return apply(self.model, self.state.ref_params, self.state.ref_batch_stats, x)

    def once(self, name: str, fn: Callable):
        """``fn()``, evaluated once per step under ``name``."""
        if name not in self._memo:
            self._memo[name] = fn()
        return self._memo[name]

    def valid(self, depth) -> jax.Array:
        """``(B, h, w)`` bool: valid (> 0, finite) pixels of a batch of depth maps."""
        return jax.vmap(lambda d: equirect.valid_depth(d)[1])(depth)

    def pose(self, stream: int):
        """A random pose per sample, ``R (B, 3, 3)``, ``t (B, 3)`` (DESIGN.md §4); with
        ``AugConfig.translation="room"`` its range is scaled to the room ``D̂`` shows."""
        ac = self.config.aug
        fraction = ac.translation_fraction
        if fraction is not None:
            scale = jax.vmap(
                lambda d: augment.room_translation(d, ac.max_translation, fraction)
            )(self.pred_sg)
        else:
            scale = jnp.broadcast_to(
                jnp.asarray(ac.max_translation, jnp.float32), (self.shape[0], 3)
            )
        return jax.vmap(
            lambda k, m: poses.sample_pose(k, max_translation=m, yaw_range=ac.yaw_range)
        )(self.keys(stream), scale)

    def warped(self, stream: int):
        """The batch re-rendered from a random pose with ``D̂`` (no gradient): ``(R, t, res)``;
        with ``AugConfig.hole_fill``, ``res.image`` has its holes filled (``res.mask`` still
        marks what the splat covered)."""
        R, t = self.pose(stream)
        mode, rounds = self.config.aug.warp_mode, self.config.aug.hole_fill

        def one(im, d, R_, t_):
            res = warp.warp(im, d, R_, t_, mode=mode)
            if rounds:  # AugConfig.hole_fill: the network sees the view with its holes filled
                res = res._replace(image=warp.fill_holes(res.image, res.mask, iterations=rounds))
            return res

        res = jax.vmap(one)(self.images, self.pred_sg, R, t)
        return R, t, res


# ----------------------------------------------------------------------------
# Terms
# ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Term:
    """A named loss term: ``inputs(ctx) -> dict`` (batched) and ``loss(x, config) -> dict``
    (one panorama; usually ``{name: value}``). ``features``: the term reads the
    bottleneck activation; ``source``: it needs labelled source panoramas
    (``batch["src_image"]``, ``batch["src_depth"]``); ``depth``: it needs ground truth."""

    name: str
    inputs: Callable[[Context], dict]
    loss: Callable[[dict, LossConfig], dict]
    features: bool = False
    source: bool = False
    depth: bool = False


def _points(depth):
    h, w = depth.shape
    pts = equirect.backproject(depth).reshape(h * w, 3)
    _, mask = equirect.valid_depth(depth)
    return pts, mask.reshape(h * w)


def batch_stretch_factors(depth, config):
    """``losses.stretch_factors`` of every map of ``depth (B, h, w)`` with the trigger,
    thresholds, σ and height band of ``config`` (a ``LossConfig``; an unresolved trigger
    is the original's ``"log"``): ``ks (B, 2)`` and whether the stretch loss fires. The
    stretch term, the anchor and the re-level (``level.py``) all read it."""
    return jax.vmap(
        lambda d: losses.stretch_factors(
            d,
            trigger=config.stretch_trigger or "log",
            thresholds=config.stretch_thresholds,
            delta=config.stretch_delta,
            sigma=config.stretch_sigma,
            height_band=config.stretch_height_band,
        )
    )(depth)


def _stretch_factors(ctx: Context):
    """Per panorama, the stretch factors and whether the stretch loss fires
    (:func:`batch_stretch_factors` on ``D̂``), shared by the stretch term and the anchor."""
    return ctx.once("stretch factors", lambda: batch_stretch_factors(ctx.pred_sg, ctx.config.loss))


def _stretch_inputs(ctx: Context) -> dict:
    b, h, w = ctx.shape
    ks, active = _stretch_factors(ctx)
    n_k = ks.shape[1]
    st = jax.vmap(lambda im, kk: jax.vmap(lambda k: stretch.stretch_image(im, k))(kk))(
        ctx.images, ks
    )
    # The frozen network's 2B passes only when some panorama of the batch triggers: a
    # silent batch (most batches of a source-like domain) skips them at run time; where
    # the loss is off its targets are never read (stretch_loss returns 0 there).
    ref = jax.lax.cond(
        jnp.any(active),
        lambda x: ctx.reference(x),
        lambda x: jnp.zeros(x.shape[:3], jnp.float32),
        st.reshape(b * n_k, h, w, 3),
    )
    return {"pred": ctx.pred, "ref": _sg(ref.reshape(b, n_k, h, w)), "ks": ks, "active": active}


def _stretch_loss(x, config):
    return {"stretch": losses.stretch_loss(x["pred"], x["ref"], x["ks"], active=x["active"])}


GEOMETRY_GRADS = ("both", "warped", "original")


def _geometric_inputs(stream: int) -> Callable[[Context], dict]:
    # Each geometric term draws its own pose and warped view, as in the original.
    def inputs(ctx: Context) -> dict:
        R, t, res = ctx.warped(stream)
        grad = ctx.config.loss.geometry_grad
        if grad not in GEOMETRY_GRADS:
            raise ValueError(f"expected geometry_grad in {GEOMETRY_GRADS}, got {grad!r}")
        warp_pred = ctx.net(_sg(res.image))
        return {
            # LossConfig.geometry_grad: which of the two clouds the terms may move.
            "pred": ctx.pred_sg if grad == "warped" else ctx.pred,
            "warp_pred": _sg(warp_pred) if grad == "original" else warp_pred,
            "warp_mask": res.mask,
            "R": R,
            "t": t,
        }

    return inputs


def _anchor_inputs(ctx: Context) -> dict:
    ref = _sg(ctx.reference(ctx.images))
    # Silent where the stretch loss speaks: there the scale is the stretch loss's to set.
    _, stretch_on = _stretch_factors(ctx)
    has_stretch = "stretch" in ctx.terms
    active = ~stretch_on if has_stretch else jnp.ones_like(stretch_on)
    return {"pred": ctx.pred, "ref": ref, "active": active}


def _anchor_loss(x, config):
    """``(mean ln D̂ − mean ln D̂_ref)²`` over the pixels valid in both, 0 when inactive."""
    d, ok = equirect.valid_depth(x["pred"])
    r, ok_r = equirect.valid_depth(x["ref"])
    both = ok & ok_r
    level, ref_level = losses.masked_log_mean(d, both), losses.masked_log_mean(r, both)
    return {"anchor": jnp.where(x["active"], jnp.square(level - ref_level), 0.0)}


GEOMETRY_SCALES = ("learned", "frozen")


def freeze_scale(depth, *, mask=None):
    """``depth`` with the same value and no gradient along its global scale.

    ``D · exp(sg(ℓ) − ℓ)`` with ``ℓ`` the mean of ``ln D`` over the valid pixels (and
    ``mask``, when given): numerically ``D`` itself (``exp(0) = 1``), but the gradient of
    any loss of the result is projected onto the directions that keep ``ℓ`` fixed, so
    ``Σ_i D_i ∂L/∂D_i = 0`` over the valid pixels. A geometric loss of frozen-scale
    clouds can change the shape of a prediction, never its level
    (``LossConfig.geometry_scale="frozen"``).
    """
    d, ok = equirect.valid_depth(depth)
    if mask is not None:
        ok = ok & mask
    level = losses.masked_log_mean(d, ok)
    return depth * jnp.exp(_sg(level) - level)


def _clouds(x, config):
    pred, warp_pred = x["pred"], x["warp_pred"]
    scale = config.geometry_scale or "learned"  # None: unresolved, the original's
    if scale not in GEOMETRY_SCALES:
        raise ValueError(f"expected geometry_scale in {GEOMETRY_SCALES}, got {scale!r}")
    if scale == "frozen":
        pred = freeze_scale(pred)
        warp_pred = freeze_scale(warp_pred, mask=x["warp_mask"])
    src, src_mask = _points(pred)
    tgt, tgt_valid = _points(warp_pred)
    return src, src_mask, tgt, tgt_valid & x["warp_mask"].reshape(-1)


GEOMETRY_RESIDUALS = ("metric", "relative")


def _geometric(fn, x, config, **kw):
    # One panorama's clouds through a geometric loss, with the config's residual, gate
    # and search.
    if config.geometry_residual not in GEOMETRY_RESIDUALS:
        raise ValueError(
            f"expected geometry_residual in {GEOMETRY_RESIDUALS}, got {config.geometry_residual!r}"
        )
    relative = config.geometry_residual == "relative"
    src, src_mask, tgt, tgt_mask = _clouds(x, config)
    return fn(
        src,
        x["R"],
        x["t"],
        tgt,
        tgt_mask,
        src_mask=src_mask,
        gate=config.relative_gate if relative else config.gate,
        knn_method=config.knn_method,
        relative=relative,
        **kw,
    )


def _chamfer_loss(x, config):
    return {"chamfer": _geometric(losses.chamfer_loss, x, config)}


def _normal_loss(x, config):
    return {"normal": _geometric(losses.normal_loss, x, config, k=config.normal_k)}


def _chamfer_and_normal_loss(x, config):
    # Both terms match the same transformed cloud against the same target: one shared
    # k-NN search serves both (losses.chamfer_and_normal_loss), two searches per
    # panorama instead of three. Equal up to the order of exactly tied neighbours.
    chamfer, normal = _geometric(losses.chamfer_and_normal_loss, x, config, k=config.normal_k)
    return {"chamfer": chamfer, "normal": normal}


def _flip_inputs(ctx: Context) -> dict:
    return {"pred": ctx.pred, "other": ctx.net(ctx.images[:, :, ::-1])}


def _mask_inputs(ctx: Context) -> dict:
    lc = ctx.config.loss
    _, h, w = ctx.shape
    nh, nw = lc.mask_patches
    m = jax.vmap(lambda k: losses.random_patch_mask(k, h, w, n_h=nh, n_w=nw, drop=lc.mask_drop))(
        ctx.keys(MASK_STREAM)
    )
    masked = ctx.net(ctx.images * m[..., None].astype(ctx.images.dtype))
    # The original prediction is the target (stop_gradient), the masked view learns.
    return {"pred": ctx.pred_sg, "other": masked, "mask": m}


def _pseudo_label_inputs(ctx: Context) -> dict:
    b, h, w = ctx.shape
    n_rot = ctx.config.loss.pseudo_rotations
    shifts = [(w * j) // n_rot for j in range(n_rot)]
    rolled = jnp.concatenate([jnp.roll(ctx.images, s, axis=2) for s in shifts], axis=0)
    out = ctx.net(rolled).reshape(n_rot, b, h, w)
    return {
        "pred": ctx.pred,
        "other": jnp.moveaxis(out, 0, 1),
        "shifts": jnp.broadcast_to(jnp.asarray(shifts, jnp.int32), (b, n_rot)),
    }


def _inverse_warp(image, depth_warp, R, t):
    h, w = depth_warp.shape
    q = equirect.backproject(depth_warp)
    Ri, ti = poses.invert(R, t)
    p = poses.transform(q, Ri, ti)
    row, col, _ = equirect.project(p, h, w)
    return equirect.sample(image, row, col)


def _photometric_inputs(ctx: Context) -> dict:
    R, t, res = ctx.warped(PHOTOMETRIC_STREAM)
    d_warp = ctx.net(_sg(res.image))
    # Inverse warping, differentiable in D_warp: each pixel of the warped view is
    # back-projected with D_warp, moved into the source view and looks up I there.
    recon = jax.vmap(_inverse_warp)(ctx.images, d_warp, R, t)
    m = res.mask & ctx.valid(d_warp)
    return {"image": _sg(res.image), "recon": recon, "mask": m}


def adain(content, style, *, eps: float = 1e-5):
    """AdaIN on per-channel image statistics: ``content`` re-coloured to ``style``'s mean/std.

    ``(h, w, 3)`` images in [0, 1]. This is AdaIN (Huang & Belongie) applied to the
    raw RGB channels rather than to VGG features: a small, honest stand-in for the
    style transfer network of the UDA baselines.
    """
    mc = jnp.mean(content, axis=(0, 1), keepdims=True)
    sc = jnp.std(content, axis=(0, 1), keepdims=True)
    ms = jnp.mean(style, axis=(0, 1), keepdims=True)
    ss = jnp.std(style, axis=(0, 1), keepdims=True)
    return jnp.clip((content - mc) / (sc + eps) * ss + ms, 0.0, 1.0)


def _styled_source(ctx: Context):
    """The source panoramas in the target's style, through the network (shared)."""

    def run():
        styled = jax.vmap(adain)(ctx.batch["src_image"], ctx.images)
        return ctx.forward(styled)

    return ctx.once("source in target style", run)


def _styled_target(ctx: Context):
    """The target panoramas in the source's style, through the network (shared)."""

    def run():
        styled = jax.vmap(adain)(ctx.images, ctx.batch["src_image"])
        return ctx.forward(styled)

    return ctx.once("target in source style", run)


def _t2net_inputs(ctx: Context) -> dict:
    src_depth = ctx.batch["src_depth"]
    pred, _ = _styled_source(ctx)
    return {"a": pred, "b": src_depth, "mask": ctx.valid(src_depth)}


def _crdoco_inputs(ctx: Context) -> dict:
    pred, _ = _styled_target(ctx)
    return {"a": ctx.pred, "b": _sg(pred), "mask": ctx.valid(ctx.pred_sg)}


def _feature_inputs(ctx: Context) -> dict:
    _, f_src_styled = _styled_source(ctx)
    _, f_tgt_styled = _styled_target(ctx)
    _, f_src = ctx.net_features(ctx.batch["src_image"])
    ones = jnp.ones(ctx.feat.shape, bool)
    return {
        "a": jnp.concatenate([ctx.feat, f_src_styled], -1),
        "b": jnp.concatenate([_sg(f_tgt_styled), _sg(f_src)], -1),
        "mask": jnp.concatenate([ones, ones], -1),
    }


def _gt_inputs(ctx: Context) -> dict:
    gt = ctx.batch["depth"]
    return {"a": ctx.pred, "b": gt, "mask": ctx.valid(gt)}


def _rmse_loss(name: str) -> Callable:
    """``‖a − b‖`` RMSE over ``mask`` (the target ``b`` stop-gradiented where the
    term's inputs say so); 0 with 0 gradient on an empty mask."""

    def loss(x, config):
        return {name: losses.safe_rmse(jnp.square(x["a"] - x["b"]), x["mask"])}

    return loss


def _pair_loss(name: str, fn: Callable, *keys: str) -> Callable:
    def loss(x, config):
        return {name: fn(*(x[k] for k in keys))}

    return loss


#: Every loss term, by name, in the order their values are summed.
TERMS: dict[str, Term] = {
    t.name: t
    for t in [
        Term("stretch", _stretch_inputs, _stretch_loss),
        Term("chamfer", _geometric_inputs(CHAMFER_STREAM), _chamfer_loss),
        Term("normal", _geometric_inputs(NORMAL_STREAM), _normal_loss),
        # LossConfig.shared_pose: one pose, one warped view and one network pass for
        # both geometric terms, which then share one neighbour search (term_names).
        Term("chamfer+normal", _geometric_inputs(CHAMFER_STREAM), _chamfer_and_normal_loss),
        Term("flip", _flip_inputs, _pair_loss("flip", losses.flip_loss, "pred", "other")),
        Term(
            "mask",
            _mask_inputs,
            _pair_loss("mask", losses.mask_loss, "pred", "other", "mask"),
        ),
        Term(
            "pseudo-label",
            _pseudo_label_inputs,
            _pair_loss("pseudo-label", losses.pseudo_label_loss, "pred", "other", "shifts"),
        ),
        Term(
            "photometric",
            _photometric_inputs,
            _pair_loss("photometric", losses.photometric_loss, "image", "recon", "mask"),
        ),
        Term("t2net", _t2net_inputs, _rmse_loss("t2net"), source=True),
        Term("crdoco", _crdoco_inputs, _rmse_loss("crdoco"), source=True),
        Term("feature", _feature_inputs, _rmse_loss("feature"), features=True, source=True),
        Term("gt", _gt_inputs, _rmse_loss("gt"), depth=True),
        # Weighted by LossConfig.scale_anchor.
        Term("anchor", _anchor_inputs, _anchor_loss),
    ]
}


def panorama_loss(terms: dict, config: LossConfig) -> tuple[jax.Array, dict]:
    """The weighted loss of ONE panorama from the per-term inputs in ``terms``.

    ``terms`` maps a term name of :data:`TERMS` to the arrays its ``inputs`` returned
    (sliced to one panorama). Returns the weighted sum and the unweighted value of
    each loss (``"chamfer+normal"`` reports ``chamfer`` and ``normal``).
    """
    values: dict[str, jax.Array] = {}
    for name, x in terms.items():
        if name not in TERMS:
            raise ValueError(f"unknown loss term {name!r}; expected one of {', '.join(TERMS)}")
        values.update(TERMS[name].loss(x, config))
    total = sum(config.weight(n) * v for n, v in values.items())
    return jnp.asarray(total, jnp.float32), values
