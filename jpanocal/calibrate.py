"""Test-time calibration: the jitted optax step, online and offline modes, the method registry.

The paper's total loss (Eq. 1) for one panorama ``I`` with prediction ``D̂ = F(I)``::

    L = w_s · L_stretch + w_c · L_chamfer + w_n · L_normal

* ``L_stretch`` (Eq. 4–5): RMSE between ``D̂`` and the frozen reference network's
  predictions on the stretched images, un-stretched and range-corrected. It only
  fires on large or small scenes (``losses.stretch_factors``, per image).
* ``L_chamfer`` (Eq. 2): one-way Chamfer distance between ``transform(B(D̂), R, t)``
  and ``B(F(W(I, D̂; R, t)))``, gated at 0.5 m², with its own random pose.
* ``L_normal`` (Eq. 3): point-to-plane distance between the same kind of pair, with
  a second, independent random pose.

Weights: ``LossConfig(weights="code")`` gives the original code's effective
weights (1, 2, 2) — the parity default; ``weights="paper"`` gives (1, 1, 1).

One step (:func:`make_step`) runs the network on the whole batch (original and
augmented views alike), renders the warped views without gradient from the current
prediction, runs the network *with* gradient on them, evaluates the per-panorama loss
under ``jax.vmap``, averages it over the valid panoramas of the batch and applies one
optax update. A step whose loss or gradients are non-finite is not applied and is
counted in ``CalibState.skipped``.

BatchNorm stays in inference mode (running statistics frozen, scale and bias
trained), as in the original; only the ``bn-stats`` method runs it in train mode.

Baselines (supplement §B), as implemented here:

* ``flip``, ``mask``, ``pseudo-label`` use ``losses.flip_loss``/``mask_loss``/
  ``pseudo_label_loss``; in ``mask`` the un-masked prediction is the (stop-gradient)
  target, in ``flip`` both predictions carry gradient.
* ``photometric``: ``warp`` is not differentiable, so the image is reconstructed by
  *inverse* warping — each pixel of the synthetic view is back-projected with the
  network's depth of that view, moved into the source view and looks up I there —
  and compared with the synthetic view (``losses.photometric_loss``). Differentiable
  in ``D_warp``, as the paper's formula intends.
* ``t2net``, ``crdoco``, ``feature-consistency``: the style transfer is AdaIN on
  per-channel image statistics (:func:`adain`), not a VGG-feature AdaIN network;
  the source panoramas are labelled renders of the synthetic source domain; the
  "intermediate activations" are the network's deepest (bottleneck) activation.
* ``bn-stats``: one train-mode forward pass per batch updates the running
  statistics (the model's BN momentum); nothing else changes.

Data order and keys are a pure function of ``(seed, step)``: the permutation of an
epoch is drawn from ``fold_in(key, epoch)`` and the key of a step is
``fold_in(key, step)``, so a run resumed from a mid-epoch checkpoint ends with the
same parameters as an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jpanocal import equirect, poses

log = logging.getLogger("jpanocal.calibrate")

__all__ = [
    "AugConfig",
    "CalibConfig",
    "CalibResult",
    "CalibState",
    "LossConfig",
    "METHODS",
    "Method",
    "OptimConfig",
    "adain",
    "calibrate_offline",
    "calibrate_online",
    "evaluate",
    "init_state",
    "make_batch",
    "make_optimizer",
    "make_predict",
    "make_step",
    "panorama_loss",
    "predict_sharded",
    "resolve_stretch_thresholds",
    "split_rooms",
    "trainable_labels",
]

# ----------------------------------------------------------------------------
# Configuration: every default in one place
# ----------------------------------------------------------------------------

WEIGHT_PRESETS = {
    # The original adds 2·mean/B for Chamfer and normal and mean/B for stretch.
    "code": {"stretch": 1.0, "chamfer": 2.0, "normal": 2.0},
    "paper": {"stretch": 1.0, "chamfer": 1.0, "normal": 1.0},
}
LR_PRESETS = {"code": 1e-5, "paper": 1e-4}


@dataclass(frozen=True)
class LossConfig:
    """Loss weights and the geometry of each term.

    ``weights``: ``"code"`` (1, 2, 2 for stretch, Chamfer, normal: the original's
    effective weights, the parity default) or ``"paper"`` (1, 1, 1). Baseline losses
    have weight 1.
    """

    weights: str = "code"
    gate: float = 0.5  # m², squared-distance gate of Chamfer and normal losses
    normal_k: int = 15
    knn_method: str = "auto"
    # False (parity): Chamfer and normal terms each draw their own pose and warped
    # view, as the original does. True: they share one, which saves a network pass
    # on the warped view and one of the three neighbour searches per panorama.
    shared_pose: bool = False
    stretch_trigger: str = "log"
    stretch_thresholds: tuple[float, float] = (0.1, 0.9)
    stretch_sigma: float = 0.8
    stretch_delta: tuple[float, float] = (1.0, 2.5)  # m, for stretch_trigger="mean"
    mask_patches: tuple[int, int] = (4, 8)  # N_h × N_w patches of the mask baseline
    mask_drop: float = 0.1
    pseudo_rotations: int = 4  # K of the pseudo-label baseline

    def weight(self, term: str) -> float:
        if self.weights not in WEIGHT_PRESETS:
            raise ValueError(f"expected weights in {sorted(WEIGHT_PRESETS)}, got {self.weights!r}")
        return WEIGHT_PRESETS[self.weights].get(term, 1.0)


@dataclass(frozen=True)
class OptimConfig:
    """Adam with coupled L2 weight decay, as torch ``Adam(weight_decay=…)``.

    ``lr=None`` takes the preset: ``"code"`` 1e-5 (the original) or ``"paper"`` 1e-4.
    """

    lr_preset: str = "code"
    lr: float | None = None
    weight_decay: float = 1e-4
    batch_size: int = 4
    epochs: int = 1

    @property
    def learning_rate(self) -> float:
        if self.lr is not None:
            return float(self.lr)
        if self.lr_preset not in LR_PRESETS:
            raise ValueError(f"expected lr_preset in {sorted(LR_PRESETS)}, got {self.lr_preset!r}")
        return LR_PRESETS[self.lr_preset]


@dataclass(frozen=True)
class AugConfig:
    """Random poses of the Chamfer/normal terms and the offline augmentation A(I, D̂).

    ``n_aug``: augmented copies per training panorama (offline; the supplement uses
    20 for the 5% split and 10 for the 10% split). ``direction``: ``"code"`` (a large
    scene is stretched larger still, the original's parity default) or ``"paper"``.
    """

    n_aug: int = 10
    max_translation: tuple[float, float, float] = (0.5, 0.5, 0.5)
    yaw_range: tuple[float, float] = (0.0, 2 * math.pi)
    sigma: float = 0.8
    delta: tuple[float, float] = (1.0, 2.5)
    trigger: str = "log"
    thresholds: tuple[float, float] = (0.1, 0.9)
    direction: str = "code"
    warp_mode: str = "soft"


#: The original's trigger thresholds on ``mean(ln D̂)`` (e^0.1 ≈ 1.1 m, e^0.9 ≈ 2.5 m),
#: tuned to a Matterport-trained network's depth range.
CODE_THRESHOLDS = (0.1, 0.9)
#: Key of a model's ``meta.json`` holding its own source-domain thresholds.
SOURCE_THRESHOLDS_KEY = "stretch_thresholds_source"


def resolve_stretch_thresholds(spec, meta: dict | None = None) -> tuple[float, float]:
    """The stretch trigger's ``(low, high)`` thresholds on ``mean(ln D̂)`` from ``spec``.

    * ``"code"``: the original's (0.1, 0.9);
    * ``"source"``: the thresholds recorded in the model's ``meta`` under
      :data:`SOURCE_THRESHOLDS_KEY`: the 5th and 95th percentiles of ``mean(ln D̂)``
      of the model's own predictions on held-out *source* panoramas
      (``experiments/stretch_trigger.py --write-meta``). A scene is then "large" or
      "small" relative to what this network saw in training, not to Matterport rooms;
    * ``"LO,HI"`` or a pair of numbers: explicit thresholds, ``LO < HI``.
    """
    if isinstance(spec, str):
        if spec == "code":
            return CODE_THRESHOLDS
        if spec == "source":
            got = (meta or {}).get(SOURCE_THRESHOLDS_KEY)
            if got is None:
                raise ValueError(
                    "stretch thresholds 'source' need the model's meta key "
                    f"{SOURCE_THRESHOLDS_KEY!r} (experiments/stretch_trigger.py --write-meta); "
                    "this checkpoint has none"
                )
            spec = got
        else:
            try:
                spec = [float(x) for x in spec.split(",")]
            except ValueError:
                spec = None
            if spec is None or len(spec) != 2:
                raise ValueError(
                    "expected stretch thresholds 'code', 'source' or 'LO,HI' (two numbers)"
                ) from None
    lo, hi = (float(x) for x in spec)
    if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
        raise ValueError(f"expected stretch thresholds LO < HI (finite), got ({lo}, {hi})")
    return lo, hi


@dataclass(frozen=True)
class CalibConfig:
    """Everything a calibration run needs; ``method`` names an entry of :data:`METHODS`."""

    method: str = "ours"
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    aug: AugConfig = field(default_factory=AugConfig)
    split: float = 0.1  # offline: fraction of each room used for training
    skip_bad: bool = False
    source_domain: str = "source"  # synthetic domain of the UDA baselines' labelled data

    def replace(self, **kwargs) -> CalibConfig:
        return dataclasses.replace(self, **kwargs)


# ----------------------------------------------------------------------------
# Method registry
# ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Method:
    """A loss (a tuple of term names) plus which parameters train.

    ``trains``: ``"all"``, ``"bn-affine"`` (BatchNorm scale/bias only) or
    ``"bn-stats"`` (no loss; running statistics only). ``augment``: whether the
    offline mode adds the N_aug augmented views. ``source``: the method needs
    labelled source-domain panoramas.
    """

    name: str
    terms: tuple[str, ...]
    trains: str = "all"
    augment: bool = True
    source: bool = False
    supervised: bool = False
    description: str = ""


OURS = ("stretch", "chamfer", "normal")
METHODS: dict[str, Method] = {
    m.name: m
    for m in [
        Method("ours", OURS, description="stretch + Chamfer + normal (Eq. 1)"),
        Method("ours-no-stretch", ("chamfer", "normal")),
        Method("ours-no-chamfer", ("stretch", "normal")),
        Method("ours-no-normal", ("stretch", "chamfer")),
        Method("ours-no-aug", OURS, augment=False, description="ours without augmented views"),
        Method("tent", OURS, trains="bn-affine", description="ours' loss, BN affine only"),
        Method("bn-stats", (), trains="bn-stats", description="BN running statistics only"),
        Method("flip", ("flip",), description="flip consistency (Li et al.)"),
        Method("mask", ("mask",), description="mask consistency (MATE-style)"),
        Method("pseudo-label", ("pseudo-label",), description="pseudo labels from K rotations"),
        Method("photometric", ("photometric",), description="photometric consistency"),
        Method(
            "t2net",
            ("t2net",),
            source=True,
            description="vanilla T2Net with AdaIN on per-channel image statistics",
        ),
        Method(
            "crdoco",
            ("t2net", "crdoco"),
            source=True,
            description="CrDoCo with AdaIN on per-channel image statistics",
        ),
        Method(
            "feature-consistency",
            ("t2net", "crdoco", "feature"),
            source=True,
            description="CrDoCo + bottleneck-feature consistency, AdaIN on image statistics",
        ),
        Method("gt", ("gt",), supervised=True, description="supervised upper bound"),
        # Single terms, for the loss comparison of the supplement (Table B.3).
        Method("stretch-only", ("stretch",)),
        Method("chamfer-only", ("chamfer",)),
        Method("normal-only", ("normal",)),
    ]
}


def get_method(name: str) -> Method:
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; expected one of {', '.join(METHODS)}")
    return METHODS[name]


# ----------------------------------------------------------------------------
# Trainable parameters and the optimizer
# ----------------------------------------------------------------------------


def _is_norm_affine(module: Any) -> bool:
    # A normalisation layer's parameters are exactly {scale, bias}; a conv has a kernel.
    return isinstance(module, dict) and set(module) == {"scale", "bias"}


def trainable_labels(params: Any, trains: str) -> Any:
    """A pytree of ``"train"``/``"freeze"`` labels with the structure of ``params``."""
    if trains not in ("all", "bn-affine", "bn-stats"):
        raise ValueError(f"expected trains in ('all', 'bn-affine', 'bn-stats'), got {trains!r}")

    def label(tree, inside_bn=False):
        if isinstance(tree, dict):
            bn = inside_bn or _is_norm_affine(tree)
            return {k: label(v, bn) for k, v in tree.items()}
        if trains == "all" or (trains == "bn-affine" and inside_bn):
            return "train"
        return "freeze"

    return label(params)


def make_optimizer(config: CalibConfig) -> optax.GradientTransformation:
    """Adam with coupled L2 decay (torch ``Adam(weight_decay=wd)``), masked to the trainables."""
    method = get_method(config.method)
    o = config.optim
    base = optax.chain(optax.add_decayed_weights(o.weight_decay), optax.adam(o.learning_rate))
    return optax.multi_transform(
        {"train": base, "freeze": optax.set_to_zero()},
        lambda params: trainable_labels(_as_dict(params), method.trains),
    )


def _as_dict(tree):
    # flax may hand FrozenDicts around; the label function wants plain dicts.
    try:
        from flax.core import unfreeze

        return unfreeze(tree)
    except ImportError:  # pragma: no cover
        return tree


# ----------------------------------------------------------------------------
# State
# ----------------------------------------------------------------------------


class CalibState(NamedTuple):
    """Everything a step changes; a pytree of arrays so the step can donate it.

    ``ref_params``/``ref_batch_stats`` are the frozen reference network of the stretch
    loss (re-synced per epoch). ``step`` counts steps attempted, ``skipped`` those not
    applied because the loss or a gradient was non-finite.
    """

    params: Any
    batch_stats: Any
    ref_params: Any
    ref_batch_stats: Any
    opt_state: Any
    step: jax.Array
    skipped: jax.Array


def init_state(variables: dict, config: CalibConfig) -> CalibState:
    variables = _as_dict(variables)
    params = variables["params"]
    bs = variables.get("batch_stats", {})
    copy = lambda t: jax.tree_util.tree_map(lambda x: jnp.array(x, copy=True), t)
    params = copy(params)
    return CalibState(
        params=params,
        batch_stats=copy(bs),
        ref_params=copy(params),  # separate buffers: the step donates the state
        ref_batch_stats=copy(bs),
        opt_state=make_optimizer(config).init(params),
        step=jnp.zeros((), jnp.int32),
        skipped=jnp.zeros((), jnp.int32),
    )


def state_variables(state: CalibState) -> dict:
    """The flax variables ``{"params", "batch_stats"}`` of the calibrated network."""
    return {"params": state.params, "batch_stats": state.batch_stats}


def resync_reference(state: CalibState) -> CalibState:
    """Copy the current network into the frozen reference (once per epoch, as the original)."""
    copy = lambda t: jax.tree_util.tree_map(lambda x: jnp.array(x, copy=True), t)
    return state._replace(ref_params=copy(state.params), ref_batch_stats=copy(state.batch_stats))


# ----------------------------------------------------------------------------
# Network calls
# ----------------------------------------------------------------------------


def _apply(model, params, batch_stats, x, *, features=False):
    """Inference-mode forward pass ``(B, h, w, 3) -> (B, h, w)``; optionally the bottleneck."""
    variables = {"params": params, "batch_stats": batch_stats}
    if not features:
        return model.apply(variables, x, train=False)
    out, inter = model.apply(
        variables, x, train=False, capture_intermediates=True, mutable=["intermediates"]
    )
    return out, _deepest_feature(inter["intermediates"])


def _deepest_feature(intermediates) -> jax.Array:
    # F^inter of the feature-consistency baseline: the activation with the smallest
    # spatial size (the bottleneck of a UNet), the last one captured on ties.
    best = None
    for leaf in jax.tree_util.tree_leaves(intermediates):
        if getattr(leaf, "ndim", 0) == 4 and leaf.shape[-1] > 1:
            size = leaf.shape[1] * leaf.shape[2]
            if best is None or size <= best.shape[1] * best.shape[2]:
                best = leaf
    if best is None:
        raise ValueError("expected the model to capture a 4-D intermediate activation")
    return best


def make_predict(model) -> Callable:
    """Jitted inference ``predict(variables, images (B, h, w, 3)) -> (B, h, w)``."""

    def predict(variables, images):
        return model.apply(variables, images, train=False)

    return jax.jit(predict)


@functools.lru_cache(maxsize=32)
def _cached_predict(model) -> Callable:
    return make_predict(model)


@functools.lru_cache(maxsize=32)
def _sharded_apply(model, devices: tuple):
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    mesh = Mesh(np.asarray(devices, dtype=object), ("data",))
    data = NamedSharding(mesh, PartitionSpec("data"))
    repl = NamedSharding(mesh, PartitionSpec())
    fn = jax.jit(lambda v, x: model.apply(v, x, train=False), out_shardings=data)
    return fn, data, repl


# ----------------------------------------------------------------------------
# Losses of one panorama
# ----------------------------------------------------------------------------


def _points(depth):
    h, w = depth.shape
    pts = equirect.backproject(depth).reshape(h * w, 3)
    _, mask = equirect.valid_depth(depth)
    return pts, mask.reshape(h * w)


def _masked_rmse(a, b, mask):
    """``sqrt(mean((a − b)²))`` over ``mask``; 0 with 0 gradient over an empty mask."""
    mask = mask.astype(a.dtype)
    n = jnp.sum(mask)
    mse = jnp.sum(mask * jnp.square(a - b)) / jnp.maximum(n, 1.0)
    # sqrt'(0) is infinite: take the root of a safe value where the error is exactly 0.
    pos = mse > 0
    return jnp.where((n > 0) & pos, jnp.sqrt(jnp.where(pos, mse, 1.0)), 0.0)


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


def panorama_loss(terms: dict, config: LossConfig) -> tuple[jax.Array, dict]:
    """The weighted loss of ONE panorama from the per-term inputs in ``terms``.

    ``terms`` maps a term name to the arrays it needs (all of one panorama, the
    network already run). Keys and their entries:

    * ``"stretch"``: ``pred (h, w)``, ``ref (K, h, w)`` reference predictions on the
      stretched images, ``ks (K,)``, ``active ()`` bool;
    * ``"chamfer"``/``"normal"``: ``pred (h, w)``, ``warp_pred (h, w)`` the prediction
      on the warped view, ``warp_mask (h, w)``, ``R (3, 3)``, ``t (3,)``;
      ``"chamfer+normal"`` (``LossConfig.shared_pose``): the same entries, one pose for
      both terms, which then share one neighbour search;
    * ``"flip"``: ``pred``, ``other = F(flip I)`` (``losses.flip_loss``);
    * ``"mask"``: ``pred`` (stop-gradiented), ``other = F(M∘I)``, ``mask = M``;
    * ``"pseudo-label"``: ``pred``, ``other (K, h, w)`` predictions of the rolled
      panoramas, ``shifts (K,)``;
    * ``"photometric"``: ``image`` the warped view, ``recon`` its reconstruction from
      ``I`` by inverse warping with the network's depth of the warped view, ``mask``;
    * ``"t2net"``, ``"crdoco"``, ``"feature"``, ``"gt"``: ``a``, ``b``, ``mask`` — a
      masked RMSE ``‖a − b‖`` (the target ``b`` stop-gradiented where the baseline
      says so).

    Returns the weighted sum and the unweighted value of each term.
    """
    from jpanocal import losses

    values = {}
    if "chamfer+normal" in terms:
        # Both terms match the same transformed cloud against the same target: one
        # shared k-NN search serves both (losses.chamfer_and_normal_loss), two searches
        # per panorama instead of three. Equal up to the order of exactly tied neighbours.
        x = terms["chamfer+normal"]
        src, src_mask = _points(x["pred"])
        tgt, tgt_valid = _points(x["warp_pred"])
        values["chamfer"], values["normal"] = losses.chamfer_and_normal_loss(
            src,
            x["R"],
            x["t"],
            tgt,
            tgt_valid & x["warp_mask"].reshape(-1),
            src_mask=src_mask,
            k=config.normal_k,
            gate=config.gate,
            knn_method=config.knn_method,
        )
    for name, x in terms.items():
        if name == "chamfer+normal":
            continue
        if name == "stretch":
            values[name] = losses.stretch_loss(x["pred"], x["ref"], x["ks"], active=x["active"])
        elif name in ("chamfer", "normal"):
            src, src_mask = _points(x["pred"])
            tgt, tgt_valid = _points(x["warp_pred"])
            tgt_mask = tgt_valid & x["warp_mask"].reshape(-1)
            if name == "chamfer":
                values[name] = losses.chamfer_loss(
                    src,
                    x["R"],
                    x["t"],
                    tgt,
                    tgt_mask,
                    src_mask=src_mask,
                    gate=config.gate,
                    knn_method=config.knn_method,
                )
            else:
                values[name] = losses.normal_loss(
                    src,
                    x["R"],
                    x["t"],
                    tgt,
                    tgt_mask,
                    src_mask=src_mask,
                    k=config.normal_k,
                    gate=config.gate,
                    knn_method=config.knn_method,
                )
        elif name == "flip":
            values[name] = losses.flip_loss(x["pred"], x["other"])
        elif name == "mask":
            values[name] = losses.mask_loss(x["pred"], x["other"], x["mask"])
        elif name == "pseudo-label":
            values[name] = losses.pseudo_label_loss(x["pred"], x["other"], x["shifts"])
        elif name == "photometric":
            values[name] = losses.photometric_loss(x["image"], x["recon"], x["mask"])
        else:
            values[name] = _masked_rmse(x["a"], x["b"], x["mask"])
    total = sum(config.weight(n) * v for n, v in values.items())
    return jnp.asarray(total, jnp.float32), values


# ----------------------------------------------------------------------------
# The step
# ----------------------------------------------------------------------------


def _keys(key, n):
    return jax.random.split(key, n)


def _batch_terms(model, config: CalibConfig, params, state: CalibState, batch, key):
    """Run the network on the batch and build the per-panorama term inputs ``(B, …)``."""
    from jpanocal import augment, losses, stretch, warp

    method = get_method(config.method)
    lc, ac = config.loss, config.aug
    images = batch["image"]
    b, h, w, _ = images.shape
    bs = state.batch_stats
    sample_keys = _keys(key, b)
    sub = lambda i: jax.vmap(lambda k: jax.random.fold_in(k, i))(sample_keys)
    net = lambda x: _apply(model, params, bs, x)
    sg = jax.lax.stop_gradient

    if "aug" in batch:
        # Offline augmentation A(I, D̂), online with the current network (no gradient).
        # Under lax.cond a batch without augmented views (online mode, ours-no-aug)
        # skips the extra forward pass at run time while sharing the compiled step.
        def synthesize(images):
            d0 = sg(_apply(model, params, bs, images))
            synth = jax.vmap(
                lambda k, im, d: augment.synthesize(
                    k,
                    im,
                    d,
                    sigma=ac.sigma,
                    delta=ac.delta,
                    trigger=ac.trigger,
                    thresholds=ac.thresholds,
                    direction=ac.direction,
                    mode=ac.warp_mode,
                    max_translation=ac.max_translation,
                    yaw_range=ac.yaw_range,
                )
            )(sub(0), images, d0)
            return sg(jnp.where(batch["aug"][:, None, None, None], synth, images))

        images = jax.lax.cond(jnp.any(batch["aug"]), synthesize, lambda x: x, images)

    feats = "feature" in method.terms
    if feats:
        pred, feat = _apply(model, params, bs, images, features=True)
    else:
        pred = net(images)
    pred_sg = sg(pred)
    terms: dict[str, dict] = {}
    pose = lambda k: poses.sample_pose(
        k, max_translation=ac.max_translation, yaw_range=ac.yaw_range
    )

    if "stretch" in method.terms:
        ks, active = jax.vmap(
            lambda d: losses.stretch_factors(
                d,
                trigger=lc.stretch_trigger,
                thresholds=lc.stretch_thresholds,
                delta=lc.stretch_delta,
                sigma=lc.stretch_sigma,
            )
        )(pred_sg)
        n_k = ks.shape[1]
        st = jax.vmap(lambda im, kk: jax.vmap(lambda k: stretch.stretch_image(im, k))(kk))(
            images, ks
        )
        ref = _apply(model, state.ref_params, state.ref_batch_stats, st.reshape(b * n_k, h, w, 3))
        terms["stretch"] = {
            "pred": pred,
            "ref": sg(ref.reshape(b, n_k, h, w)),
            "ks": ks,
            "active": active,
        }
    for i, name in ((1, "chamfer"), (2, "normal")):
        if name not in method.terms:
            continue
        if name == "normal" and lc.shared_pose and "chamfer" in terms:
            # One pose, one warped view and one network pass for both terms, under one
            # key, so that panorama_loss shares the neighbour search too. (A key, not
            # two references to one dict: pytree flattening under vmap/jit would
            # silently turn those into two copies.)
            terms["chamfer+normal"] = terms.pop("chamfer")
            continue
        # Each geometric term draws its own pose, as in the original.
        R, t = jax.vmap(pose)(sub(i))
        res = jax.vmap(lambda im, d, R_, t_: warp.warp(im, d, R_, t_, mode=ac.warp_mode))(
            images, pred_sg, R, t
        )
        terms[name] = {
            "pred": pred,
            "warp_pred": net(sg(res.image)),
            "warp_mask": res.mask,
            "R": R,
            "t": t,
        }
    valid = jax.vmap(lambda d: equirect.valid_depth(d)[1])(pred_sg)
    if "flip" in method.terms:
        terms["flip"] = {"pred": pred, "other": net(images[:, :, ::-1])}
    if "mask" in method.terms:
        nh, nw = lc.mask_patches
        m = jax.vmap(
            lambda k: losses.random_patch_mask(k, h, w, n_h=nh, n_w=nw, drop=lc.mask_drop)
        )(sub(3))
        masked = net(images * m[..., None].astype(images.dtype))
        # The original prediction is the target (stop_gradient), the masked view learns.
        terms["mask"] = {"pred": pred_sg, "other": masked, "mask": m}
    if "pseudo-label" in method.terms:
        n_rot = lc.pseudo_rotations
        shifts = [(w * j) // n_rot for j in range(n_rot)]
        rolled = jnp.concatenate([jnp.roll(images, s, axis=2) for s in shifts], axis=0)
        out = net(rolled).reshape(n_rot, b, h, w)
        terms["pseudo-label"] = {
            "pred": pred,
            "other": jnp.moveaxis(out, 0, 1),
            "shifts": jnp.broadcast_to(jnp.asarray(shifts, jnp.int32), (b, n_rot)),
        }
    if "photometric" in method.terms:
        R, t = jax.vmap(pose)(sub(4))
        res = jax.vmap(lambda im, d, R_, t_: warp.warp(im, d, R_, t_, mode=ac.warp_mode))(
            images, pred_sg, R, t
        )
        d_warp = net(sg(res.image))
        # Inverse warping, differentiable in D_warp: each pixel of the warped view is
        # back-projected with D_warp, moved into the source view and looks up I there.
        recon = jax.vmap(_inverse_warp)(images, d_warp, R, t)
        m = res.mask & jax.vmap(lambda d: equirect.valid_depth(d)[1])(d_warp)
        terms["photometric"] = {"image": sg(res.image), "recon": recon, "mask": m}
    if method.source:
        src_img, src_depth = batch["src_image"], batch["src_depth"]
        src_styled = jax.vmap(adain)(src_img, images)  # source in the target's style
        src_valid = jax.vmap(lambda d: equirect.valid_depth(d)[1])(src_depth)
        if "feature" in method.terms:
            p_src_styled, f_src_styled = _apply(model, params, bs, src_styled, features=True)
        else:
            p_src_styled = net(src_styled)
        terms["t2net"] = {"a": p_src_styled, "b": src_depth, "mask": src_valid}
        if "crdoco" in method.terms:
            tgt_styled = jax.vmap(adain)(images, src_img)  # target in the source's style
            if feats:
                p_tgt_styled, f_tgt_styled = _apply(model, params, bs, tgt_styled, features=True)
            else:
                p_tgt_styled = net(tgt_styled)
            terms["crdoco"] = {"a": pred, "b": sg(p_tgt_styled), "mask": valid}
        if feats:
            _, f_src = _apply(model, params, bs, src_img, features=True)
            ones = jnp.ones(feat.shape, bool)
            terms["feature"] = {
                "a": jnp.concatenate([feat, f_src_styled], -1),
                "b": jnp.concatenate([sg(f_tgt_styled), sg(f_src)], -1),
                "mask": jnp.concatenate([ones, ones], -1),
            }
    if "gt" in method.terms:
        gt = batch["depth"]
        terms["gt"] = {
            "a": pred,
            "b": gt,
            "mask": jax.vmap(lambda d: equirect.valid_depth(d)[1])(gt),
        }
    return terms


def _inverse_warp(image, depth_warp, R, t):
    h, w = depth_warp.shape
    q = equirect.backproject(depth_warp)
    Ri, ti = poses.invert(R, t)
    p = poses.transform(q, Ri, ti)
    row, col, _ = equirect.project(p, h, w)
    return equirect.sample(image, row, col)


def batch_loss(model, config: CalibConfig, params, state: CalibState, batch, key):
    """Mean over the valid panoramas of :func:`panorama_loss`, vmapped over the batch."""
    terms = _batch_terms(model, config, params, state, batch, key)
    per, values = jax.vmap(lambda t: panorama_loss(t, config.loss))(terms)
    valid = batch["valid"].astype(jnp.float32)
    n = jnp.maximum(jnp.sum(valid), 1.0)
    # where, not multiply: a padded panorama must not leak a NaN into the mean.
    mean = lambda x: jnp.sum(jnp.where(batch["valid"], x, 0.0)) / n
    aux = {name: mean(v) for name, v in values.items()}
    pred = next((x["pred"] for x in terms.values() if "pred" in x), None)
    if pred is not None:
        # Diagnostic, no gradient: the fraction of pixels with a valid (> 0, finite)
        # prediction. The geometric losses vanish on an empty mask, so a network that
        # learns to predict 0 lowers its loss to 0 (see _collapse_warning).
        cov = jnp.mean((jnp.isfinite(pred) & (pred > 0)).astype(jnp.float32), axis=(1, 2))
        aux["coverage"] = jax.lax.stop_gradient(mean(cov))
    aux["per_panorama"] = per
    return mean(per), aux


# A step whose coverage (batch_loss) falls below this fraction of the first step's
# triggers the collapse warning.
COLLAPSE_RATIO = 0.5


def _collapse_warning(history: list[dict], ratio: float = COLLAPSE_RATIO) -> str | None:
    """A warning if the latest step's ``coverage`` fell below ``ratio`` × the first's.

    The geometric losses are means over valid points, and zero on an empty mask: a
    network driven to predict 0 depth (too high a learning rate, for example) reports
    a falling loss while it collapses. Returns None when there is nothing to report.
    Reads only the first and the latest entry, so calling it every step stays O(1).
    """
    if len(history) < 2:
        return None
    first, last = history[0].get("coverage"), history[-1].get("coverage")
    if first is None or last is None or not first > 0 or last >= ratio * first:
        return None
    return (
        f"step {history[-1].get('step', len(history) - 1)}: the network predicts valid "
        f"(> 0) depth on {last:.0%} of the pixels, {first:.0%} at the first step; "
        "calibration may be collapsing towards zero depth, where its losses vanish "
        "(try a lower learning rate)"
    )


def make_step(model, config: CalibConfig) -> Callable:
    """The jitted ``step(state, batch, key) -> (state, metrics)``; it donates ``state``.

    ``batch`` is a dict of arrays with a leading batch axis ``B``: ``image (B, h, w, 3)``,
    ``valid (B,)`` bool (False for padding), optionally ``depth (B, h, w)`` ground truth
    (``gt`` method), ``aug (B,)`` bool (offline augmented views, synthesised inside the
    step with the current network) and ``src_image``/``src_depth`` (UDA baselines).
    ``metrics`` holds ``loss``, each term, ``finite``, the running ``skipped`` count and
    ``coverage`` (the fraction of pixels with a valid prediction, for methods that
    predict on the batch; see :func:`_collapse_warning`).
    """
    method = get_method(config.method)
    tx = make_optimizer(config)

    def step(state: CalibState, batch, key):
        if method.trains == "bn-stats":
            # Schneider et al.: re-estimate the running statistics in train mode; no loss.
            variables = {"params": state.params, "batch_stats": state.batch_stats}
            valid = batch["valid"]
            _, upd = model.apply(variables, batch["image"], train=True, mutable=["batch_stats"])
            new_bs = upd["batch_stats"]
            finite = jnp.all(
                jnp.asarray([jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(new_bs)])
            )
            finite = finite & jnp.any(valid)
            bs = jax.tree_util.tree_map(
                lambda n, o: jnp.where(finite, n, o), new_bs, state.batch_stats
            )
            new = state._replace(
                batch_stats=bs,
                step=state.step + 1,
                skipped=state.skipped + (~finite).astype(jnp.int32),
            )
            return new, {
                "loss": jnp.zeros((), jnp.float32),
                "finite": finite,
                "skipped": new.skipped,
            }

        def loss_fn(params):
            return batch_loss(model, config, params, state, batch, key)

        (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        finite = jnp.isfinite(loss) & jnp.all(
            jnp.asarray([jnp.all(jnp.isfinite(g)) for g in jax.tree_util.tree_leaves(grads)])
        )
        keep = lambda n, o: jax.tree_util.tree_map(lambda a, b: jnp.where(finite, a, b), n, o)
        new = state._replace(
            params=keep(params, state.params),
            opt_state=keep(opt_state, state.opt_state),
            step=state.step + 1,
            skipped=state.skipped + (~finite).astype(jnp.int32),
        )
        metrics = {k: v for k, v in aux.items() if k != "per_panorama"}
        metrics.update(loss=loss, finite=finite, skipped=new.skipped)
        return new, metrics

    return jax.jit(step, donate_argnums=0)


def _cached_step(model, config: CalibConfig) -> Callable:
    # Fields that never enter the step (the split, n_aug, skip_bad) are normalised away
    # so that, e.g., the 5% and 10% offline runs and the online run share one compile.
    step_config = config.replace(
        split=0.1, skip_bad=False, aug=dataclasses.replace(config.aug, n_aug=0)
    )
    return _step_for(model, step_config)


@functools.lru_cache(maxsize=32)
def _step_for(model, config: CalibConfig) -> Callable:
    # Models and configs are hashable (frozen dataclasses), so repeated runs with the
    # same pair reuse one compiled step instead of tracing a fresh closure each time.
    return make_step(model, config)


# ----------------------------------------------------------------------------
# Host-side data handling
# ----------------------------------------------------------------------------


def _check_panorama(p, h: int | None = None, w: int | None = None) -> str | None:
    """Why a panorama cannot be used, or None if it can."""
    image = np.asarray(p.image)
    if image.ndim != 3 or image.shape[-1] != 3:
        return f"expected image of shape (h, w, 3), got {image.shape}"
    if h is not None and image.shape[:2] != (h, w):
        return f"expected image of shape ({h}, {w}, 3), got {image.shape}"
    if image.shape[0] % 32 or image.shape[1] % 32:
        return f"expected h and w divisible by 32, got {image.shape[:2]}"
    if not np.all(np.isfinite(image)):
        return "image holds NaN or Inf"
    return None


def filter_panoramas(panoramas: Sequence, *, skip_bad: bool) -> list:
    """Drop (and log) unusable panoramas under ``skip_bad``; otherwise raise ``ValueError``."""
    out, hw = [], None
    for i, p in enumerate(panoramas):
        why = _check_panorama(p, *(hw or (None, None)))
        if why is None:
            hw = hw or tuple(np.asarray(p.image).shape[:2])
            out.append(p)
        elif skip_bad:
            log.warning("skipping panorama %d (room %s): %s", i, getattr(p, "room", "?"), why)
        else:
            raise ValueError(f"panorama {i}: {why} (use skip_bad to skip it)")
    return out


def make_batch(
    panoramas: Sequence,
    indices: Sequence[int],
    batch_size: int,
    *,
    aug: Sequence[bool] | None = None,
    with_depth: bool = True,
    source: Sequence | None = None,
    source_indices: Sequence[int] | None = None,
) -> dict:
    """Stack ``panoramas[indices]`` into a batch dict, padded to ``batch_size``.

    Padding repeats the last panorama with ``valid=False`` so that every step has the
    same shape (one compilation) and no padded entry can produce a NaN.
    """
    idx = list(indices)
    n = len(idx)
    if n == 0 or n > batch_size:
        raise ValueError(f"expected 1..{batch_size} indices, got {n}")
    pad = idx + [idx[-1]] * (batch_size - n)
    batch = {
        "image": np.stack([np.asarray(panoramas[i].image, np.float32) for i in pad]),
        "valid": np.arange(batch_size) < n,
    }
    if with_depth:
        batch["depth"] = np.stack([_depth_or_zeros(panoramas[i]) for i in pad])
    # Always present (all False without augmentation): one batch structure, one compile.
    a = list(aug) if aug is not None else [False] * n
    batch["aug"] = np.asarray(a + [False] * (batch_size - n), bool)
    if source is not None:
        sidx = list(source_indices) + [source_indices[-1]] * (batch_size - n)
        batch["src_image"] = np.stack([np.asarray(source[i].image, np.float32) for i in sidx])
        batch["src_depth"] = np.stack([np.asarray(source[i].depth, np.float32) for i in sidx])
    return batch


def _depth_or_zeros(p):
    if p.depth is None:
        return np.zeros(np.asarray(p.image).shape[:2], np.float32)
    return np.asarray(p.depth, np.float32)


def split_rooms(
    panoramas: Sequence, fraction: float, *, seed: int = 0
) -> tuple[list[int], list[int]]:
    """Per-room split: ``ceil``-free ``max(1, round(fraction · n_room))`` training panoramas per room.

    Returns (train indices, held-out indices). A room with a single panorama
    contributes it to training only.
    """
    if not 0 < fraction < 1:
        raise ValueError(f"expected split fraction in (0, 1), got {fraction}")
    rooms: dict[Any, list[int]] = {}
    for i, p in enumerate(panoramas):
        # Keyed by (area, room): Stanford2D3D reuses room names across areas.
        area = (getattr(p, "meta", None) or {}).get("area", "")
        rooms.setdefault(f"{area}/{getattr(p, 'room', 0)}", []).append(i)
    rng = np.random.default_rng(seed)
    train, test = [], []
    for room in sorted(rooms, key=str):
        ids = list(rooms[room])
        rng.shuffle(ids)
        k = max(1, int(round(fraction * len(ids))))
        train += sorted(ids[:k])
        test += sorted(ids[k:])
    return train, test


# ----------------------------------------------------------------------------
# Evaluation
# ----------------------------------------------------------------------------


def predict_sharded(
    model,
    variables,
    images: np.ndarray,
    *,
    batch_size: int = 4,
    devices: Sequence | None = None,
    progress: bool = False,
) -> np.ndarray:
    """Inference over ``images (N, h, w, 3)``, data-parallel over ``devices``.

    The batch axis is sharded with a ``NamedSharding`` over a 1-D ``("data",)`` mesh;
    the variables are replicated. Each chunk is padded to a multiple of the device
    count (and to ``batch_size``) so that one compilation serves every chunk.
    """
    devices = tuple(devices) if devices is not None else tuple(jax.devices())
    nd = len(devices)
    fn, data, repl = _sharded_apply(model, devices)
    chunk = int(math.ceil(max(batch_size, nd) / nd) * nd)
    variables = jax.device_put(variables, repl)
    images = np.asarray(images, np.float32)
    outs = []
    starts = range(0, len(images), chunk)
    if progress:
        from tqdm import tqdm

        starts = tqdm(starts, desc="evaluate", unit="batch")
    for s in starts:
        x = images[s : s + chunk]
        n = len(x)
        if n < chunk:
            x = np.concatenate([x, np.repeat(x[-1:], chunk - n, 0)], 0)
        y = fn(variables, jax.device_put(x, data))
        outs.append(np.asarray(y)[:n])
    return np.concatenate(outs, 0) if outs else np.zeros((0,) + images.shape[1:3], np.float32)


def _metrics(pred, gt) -> dict[str, float]:
    from jpanocal import metrics

    m = metrics.depth_metrics(jnp.asarray(pred), jnp.asarray(gt))
    return {k: float(v) for k, v in m.items()}


def evaluate(
    model,
    variables,
    panoramas: Sequence,
    *,
    batch_size: int = 4,
    devices: Sequence | None = None,
    progress: bool = False,
) -> tuple[list[dict], np.ndarray]:
    """Per-image depth metrics of ``variables`` over ``panoramas`` (those with depth)."""
    if not panoramas:
        return [], np.zeros((0, 0, 0), np.float32)
    images = np.stack([np.asarray(p.image, np.float32) for p in panoramas])
    preds = predict_sharded(
        model, variables, images, batch_size=batch_size, devices=devices, progress=progress
    )
    rows = [
        _metrics(pred, p.depth) if p.depth is not None else {}
        for pred, p in zip(preds, panoramas, strict=True)
    ]
    return rows, preds


def summarize(rows: Sequence[dict]) -> dict[str, float]:
    """Mean of each metric over the images (the paper averages per image)."""
    rows = [r for r in rows if r]
    if not rows:
        return {}
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}


# ----------------------------------------------------------------------------
# Checkpoints (orbax)
# ----------------------------------------------------------------------------


def save_state(path: Path, model, state: CalibState) -> Path:
    """Write ``state`` mid-run through ``jpanocal.models.checkpoint`` (orbax).

    The network goes in as params/batch_stats; the optimiser state, the frozen
    reference network and the skipped count ride in the checkpoint's ``opt_state``
    tree, the step counter in its ``step``.
    """
    from jpanocal.models import checkpoint

    return checkpoint.save_checkpoint(
        Path(path).absolute(),
        model=model,
        params=state.params,
        batch_stats=state.batch_stats,
        opt_state=_resumable(state),
        step=int(state.step),
    )


def _resumable(state: CalibState) -> dict:
    return {
        "opt": state.opt_state,
        "ref_params": state.ref_params,
        "ref_batch_stats": state.ref_batch_stats,
        "skipped": state.skipped,
    }


def restore_state(path: Path, model, like: CalibState) -> CalibState:
    """Read a :func:`save_state` checkpoint into the structure of ``like``."""
    from jpanocal.models import checkpoint

    ck = checkpoint.restore_checkpoint(
        Path(path).absolute(), model, opt_state_like=_resumable(like)
    )
    extra = ck["opt_state"]
    # orbax hands back numpy leaves (and possibly plain dicts): re-type into ``like``.
    to = lambda tree, ref: jax.tree_util.tree_unflatten(
        jax.tree_util.tree_structure(ref),
        [
            jnp.asarray(x, jnp.asarray(r).dtype)
            for x, r in zip(
                jax.tree_util.tree_leaves(tree), jax.tree_util.tree_leaves(ref), strict=True
            )
        ],
    )
    return CalibState(
        params=to(ck["params"], like.params),
        batch_stats=to(ck["batch_stats"], like.batch_stats),
        ref_params=to(extra["ref_params"], like.ref_params),
        ref_batch_stats=to(extra["ref_batch_stats"], like.ref_batch_stats),
        opt_state=to(extra["opt"], like.opt_state),
        step=jnp.asarray(ck["step"], jnp.int32),
        skipped=jnp.asarray(extra["skipped"], jnp.int32),
    )


def latest_checkpoint(folder: Path) -> Path | None:
    folder = Path(folder)
    if not folder.exists():
        return None
    steps = sorted(
        (int(p.name.split("_")[1]), p)
        for p in folder.iterdir()
        if p.is_dir() and p.name.startswith("step_") and p.name.split("_")[1].isdigit()
    )
    return steps[-1][1] if steps else None


# ----------------------------------------------------------------------------
# Online and offline calibration
# ----------------------------------------------------------------------------


class CalibResult(NamedTuple):
    """What a run returns.

    ``variables``: the calibrated flax variables. ``online``: per-image metrics recorded
    while streaming (predict, then step), in stream order (online mode). ``after``:
    per-image metrics of the final network on the evaluation images. ``history``: one
    dict of floats per step. ``eval_indices``: which input panoramas were evaluated.
    """

    variables: dict
    online: list[dict]
    after: list[dict]
    history: list[dict]
    skipped: int
    steps: int
    timings: dict
    eval_indices: list[int]
    train_indices: list[int]


def _source_panoramas(config: CalibConfig, h: int, w: int, source, seed: int):
    if source is not None:
        return list(source)
    from jpanocal.data import synthetic

    return synthetic.make_panoramas(
        config.source_domain, n_rooms=2, cameras_per_room=4, h=h, w=w, seed=seed + 7919
    )


def _floats(metrics: dict) -> dict:
    return {k: float(v) for k, v in metrics.items()}


def _run_steps(
    model,
    state,
    config,
    schedule,
    panoramas,
    *,
    key,
    source,
    progress,
    desc,
    checkpoint_dir=None,
    checkpoint_every=0,
    resume=False,
    stop_after=None,
    before_step=None,
):
    """Drive ``step`` over ``schedule`` (a list of (indices, aug flags, epoch)).

    ``before_step(i, batch_indices, state)`` runs before each step (online metrics).
    Resuming restores the latest checkpoint and skips the steps it already covers.
    """
    method = get_method(config.method)
    step_fn = _cached_step(model, config)
    b = config.optim.batch_size
    src_rng_key = jax.random.fold_in(key, 2**20)
    start = 0
    if resume and checkpoint_dir is not None:
        ck = latest_checkpoint(checkpoint_dir)
        if ck is not None:
            state = restore_state(ck, model, state)
            start = int(state.step)
            log.info("resumed from %s at step %d", ck, start)
    history, t_compile, t_steps, warned_collapse = [], None, [], False
    it = range(start, len(schedule))
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=desc, unit="step", initial=start, total=len(schedule))
    epoch = schedule[start - 1][2] if start else 0
    for s in it:
        indices, aug, ep = schedule[s]
        if ep != epoch:
            state = resync_reference(state)  # the reference follows the network per epoch
            epoch = ep
        if before_step is not None:
            before_step(s, indices, state)
        src_idx = None
        if method.source:
            r = jax.random.randint(
                jax.random.fold_in(src_rng_key, s), (len(indices),), 0, len(source)
            )
            src_idx = [int(i) for i in np.asarray(r)]
        batch = make_batch(
            panoramas,
            indices,
            b,
            aug=aug if method.augment else None,
            with_depth=True,
            source=source if method.source else None,
            source_indices=src_idx,
        )
        t0 = time.perf_counter()
        state, metrics = step_fn(state, batch, jax.random.fold_in(key, s))
        metrics = _floats(jax.device_get(metrics))
        dt = time.perf_counter() - t0
        if t_compile is None:
            t_compile = dt
        else:
            t_steps.append(dt)
        metrics["step"] = s
        history.append(metrics)
        if not metrics.get("finite", 1.0):
            log.warning("step %d: non-finite loss or gradient, update skipped", s)
        if not warned_collapse and (why := _collapse_warning(history)):
            log.warning(why)  # once per run
            warned_collapse = True
        if checkpoint_dir is not None and checkpoint_every and (s + 1) % checkpoint_every == 0:
            save_state(Path(checkpoint_dir) / f"step_{s + 1}", model, state)
        if stop_after is not None and s + 1 >= stop_after:
            break
    timings = {
        "first_step_s (compile + run)": t_compile,
        "step_s_median": float(np.median(t_steps)) if t_steps else None,
        "steps_timed": len(t_steps),
    }
    return state, history, timings


def calibrate_online(
    model,
    variables,
    stream: Sequence,
    config: CalibConfig = CalibConfig(),
    *,
    key: jax.Array,
    progress: bool = True,
    source: Sequence | None = None,
    checkpoint_dir: Path | None = None,
    checkpoint_every: int = 0,
    resume: bool = False,
    stop_after: int | None = None,
) -> CalibResult:
    """Online calibration over ``stream`` (a sequence of panoramas, in order).

    For each batch of ``config.optim.batch_size`` panoramas: predict with the current
    network, record the metrics against ground truth (when present), then take one
    step — the original's protocol. No augmentation (``n_aug`` is an offline notion).
    ``after`` re-evaluates the final network on the whole stream.
    """
    t_start = time.perf_counter()
    stream = filter_panoramas(stream, skip_bad=config.skip_bad)
    if not stream:
        raise ValueError("expected at least one usable panorama in the stream")
    method = get_method(config.method)
    h, w = np.asarray(stream[0].image).shape[:2]
    src = _source_panoramas(config, h, w, source, 0) if method.source else None
    b = config.optim.batch_size
    schedule = [
        (list(range(s, min(s + b, len(stream)))), None, e)
        for e in range(config.optim.epochs)
        for s in range(0, len(stream), b)
    ]
    predict = _cached_predict(model)
    online: dict[int, dict] = {}

    def before_step(s, indices, state):
        if s >= len(stream) // b + (len(stream) % b > 0):
            return  # only the first pass over the stream is "online"
        x = np.stack([np.asarray(stream[i].image, np.float32) for i in indices])
        pred = np.asarray(predict(state_variables(state), x))
        for i, d in zip(indices, pred, strict=True):
            online[i] = _metrics(d, stream[i].depth) if stream[i].depth is not None else {}

    state = init_state(variables, config)
    state, history, timings = _run_steps(
        model,
        state,
        config,
        schedule,
        stream,
        key=key,
        source=src,
        progress=progress,
        desc=f"calibrate online ({config.method})",
        checkpoint_dir=checkpoint_dir,
        checkpoint_every=checkpoint_every,
        resume=resume,
        stop_after=stop_after,
        before_step=before_step,
    )
    final = state_variables(state)
    after, _ = evaluate(model, final, stream, batch_size=b, progress=progress)
    timings["total_s"] = time.perf_counter() - t_start
    return CalibResult(
        variables=final,
        online=[online.get(i, {}) for i in range(len(stream))],
        after=after,
        history=history,
        skipped=int(state.skipped),
        steps=int(state.step),
        timings=timings,
        eval_indices=list(range(len(stream))),
        train_indices=list(range(len(stream))),
    )


def offline_schedule(
    train: Sequence[int], n_aug: int, batch_size: int, epochs: int, *, key: jax.Array
) -> list[tuple[list[int], list[bool], int]]:
    """The step list of an offline run: originals plus ``n_aug`` augmented copies of each.

    Each epoch shuffles the ``len(train) · (1 + n_aug)`` entries with a permutation
    drawn from ``fold_in(key, epoch)``: a pure function of the seed.
    """
    entries = [(i, a > 0) for i in train for a in range(1 + n_aug)]
    out = []
    for e in range(epochs):
        perm = np.asarray(jax.random.permutation(jax.random.fold_in(key, e), len(entries)))
        order = [entries[j] for j in perm]
        for s in range(0, len(order), batch_size):
            chunk = order[s : s + batch_size]
            out.append(([i for i, _ in chunk], [a for _, a in chunk], e))
    return out


def calibrate_offline(
    model,
    variables,
    panoramas: Sequence,
    config: CalibConfig = CalibConfig(),
    *,
    key: jax.Array,
    progress: bool = True,
    source: Sequence | None = None,
    split_seed: int = 0,
    checkpoint_dir: Path | None = None,
    checkpoint_every: int = 0,
    resume: bool = False,
    stop_after: int | None = None,
) -> CalibResult:
    """Offline calibration (paper Sec. 5.1): train on a per-room split, evaluate on the rest.

    ``config.split`` (0.05 or 0.1) of each room's panoramas train, augmented
    ``config.aug.n_aug`` times with ``augment.synthesize`` (inside the step, with the
    current network, as the original); the held-out rest is evaluated afterwards
    (``after``). Methods with ``augment=False`` (``ours-no-aug``) train on the
    originals only.
    """
    t_start = time.perf_counter()
    panoramas = filter_panoramas(panoramas, skip_bad=config.skip_bad)
    if not panoramas:
        raise ValueError("expected at least one usable panorama")
    method = get_method(config.method)
    train, test = split_rooms(panoramas, config.split, seed=split_seed)
    h, w = np.asarray(panoramas[0].image).shape[:2]
    src = _source_panoramas(config, h, w, source, split_seed) if method.source else None
    n_aug = config.aug.n_aug if method.augment else 0
    schedule = offline_schedule(
        train,
        n_aug,
        config.optim.batch_size,
        config.optim.epochs,
        key=jax.random.fold_in(key, 2**21),
    )
    state = init_state(variables, config)
    state, history, timings = _run_steps(
        model,
        state,
        config,
        schedule,
        panoramas,
        key=key,
        source=src,
        progress=progress,
        desc=f"calibrate offline ({config.method})",
        checkpoint_dir=checkpoint_dir,
        checkpoint_every=checkpoint_every,
        resume=resume,
        stop_after=stop_after,
    )
    final = state_variables(state)
    held = [panoramas[i] for i in test]
    after, _ = evaluate(model, final, held, batch_size=config.optim.batch_size, progress=progress)
    timings["total_s"] = time.perf_counter() - t_start
    return CalibResult(
        variables=final,
        online=[],
        after=after,
        history=history,
        skipped=int(state.skipped),
        steps=int(state.step),
        timings=timings,
        eval_indices=test,
        train_indices=train,
    )
