"""The calibration state, the optimizer and the jitted step factory.

One step (:func:`make_step`) runs the network on the whole batch (original and
augmented views alike), builds each term's inputs (``terms.TERMS``), evaluates the
per-panorama loss under ``jax.vmap``, averages it over the valid panoramas of the batch
and applies one optax update. A step whose loss or gradients are non-finite is not
applied and is counted in ``CalibState.skipped``.

**Divergence guard** (issue 18). After the update, the step checks the *updated*
network: if a parameter is non-finite, or if it predicts valid depth on fewer than
:data:`COLLAPSE_RATIO` × the first step's fraction of pixels (measured on the batch's
first panorama: one extra inference pass of one image), the update is reverted (the
parameters and the optimiser state stay as they were) and counted in
``CalibState.reverted``. The geometric losses vanish on an empty mask, so without this
a learning rate far too high drives the network to zero depth while its loss falls.

BatchNorm stays in inference mode (running statistics frozen, scale and bias trained),
as in the original; only the ``bn-stats`` method runs it in train mode.

:func:`make_step` is the library's jitted step factory (DESIGN.md §3 allows it): it
returns ``jax.jit(step, donate_argnums=0)``, compiled once per shape.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers
import os
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax.core import unfreeze

from jpanocal import augment, neighbors
from jpanocal.calibrate import level
from jpanocal.calibrate.config import CalibConfig
from jpanocal.calibrate.methods import get_method, resolve, step_twin, term_names
from jpanocal.calibrate.network import apply
from jpanocal.calibrate.terms import SYNTH_STREAM, TERMS, Context, panorama_loss

__all__ = [
    "COLLAPSE_RATIO",
    "SPLIT_ENV",
    "CalibState",
    "batch_loss",
    "batch_terms",
    "cached_step",
    "collapse_warning",
    "init_state",
    "make_optimizer",
    "make_step",
    "resync_reference",
    "with_batch_stats",
    "state_variables",
    "synthesized_batch",
    "trainable_labels",
]


#: What a method may train (``Method.trains``).
TRAINS = ("all", "bn-affine", "bn-stats", "none")


def _is_norm_affine(module: Any) -> bool:
    # A normalisation layer's parameters are exactly {scale, bias}; a conv has a kernel.
    return isinstance(module, dict) and set(module) == {"scale", "bias"}


def trainable_labels(params: Any, trains: str) -> Any:
    """A pytree of ``"train"``/``"freeze"`` labels with the structure of ``params``."""
    if trains not in TRAINS:
        raise ValueError(f"expected trains in {TRAINS}, got {trains!r}")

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
    return unfreeze(tree)


# ----------------------------------------------------------------------------
# State
# ----------------------------------------------------------------------------


def _copy(tree):
    # Separate buffers: the step donates the state, so no two leaves may alias.
    return jax.tree_util.tree_map(lambda x: jnp.array(x, copy=True), tree)


class CalibState(NamedTuple):
    """Everything a step changes; a pytree of arrays so the step can donate it.

    ``ref_params``/``ref_batch_stats`` are the frozen reference network of the stretch
    loss (re-synced per epoch). ``step`` counts steps attempted, ``skipped`` those not
    applied because the loss or a gradient was non-finite, ``reverted`` those undone by
    the divergence guard (non-finite parameters or a coverage collapse after the
    update). ``coverage0`` is the first step's coverage (the guard's reference; −1
    before the first step).
    """

    params: Any
    batch_stats: Any
    ref_params: Any
    ref_batch_stats: Any
    opt_state: Any
    step: jax.Array
    skipped: jax.Array
    reverted: jax.Array
    coverage0: jax.Array


def init_state(variables: dict, config: CalibConfig) -> CalibState:
    variables = _as_dict(variables)
    params = variables["params"]
    bs = variables.get("batch_stats", {})
    params = _copy(params)
    return CalibState(
        params=params,
        batch_stats=_copy(bs),
        ref_params=_copy(params),  # separate buffers: the step donates the state
        ref_batch_stats=_copy(bs),
        opt_state=make_optimizer(config).init(params),
        step=jnp.zeros((), jnp.int32),
        skipped=jnp.zeros((), jnp.int32),
        reverted=jnp.zeros((), jnp.int32),
        coverage0=jnp.full((), -1.0, jnp.float32),
    )


def state_variables(state: CalibState) -> dict:
    """The flax variables ``{"params", "batch_stats"}`` of the calibrated network."""
    return {"params": state.params, "batch_stats": state.batch_stats}


def resync_reference(state: CalibState) -> CalibState:
    """Copy the current network into the frozen reference (once per epoch, as the original)."""
    return state._replace(ref_params=_copy(state.params), ref_batch_stats=_copy(state.batch_stats))


def with_batch_stats(state: CalibState, batch_stats) -> CalibState:
    """``state`` whose calibrated network and frozen reference both hold ``batch_stats``
    (separate buffers: the step donates the state), with the divergence guard's reference
    coverage to be taken anew at the next step, since the network it compares with has
    changed (the online noise gate firing mid-stream, ``calibrate.loops``)."""
    return state._replace(
        batch_stats=_copy(batch_stats),
        ref_batch_stats=_copy(batch_stats),
        coverage0=jnp.full((), -1.0, jnp.float32),
    )


# ----------------------------------------------------------------------------
# The step
# ----------------------------------------------------------------------------


def _draw(config: CalibConfig) -> dict:
    """The keyword arguments of ``augment.synthesis_params`` for ``config``: the
    augmentation's own settings (``AugConfig``) and the stretch loss's trigger, thresholds,
    δ, σ and camera-height band (``LossConfig``; one setting read by both)."""
    ac, lc = config.aug, config.loss
    return {
        "sigma": lc.stretch_sigma,
        "delta": lc.stretch_delta,
        "trigger": lc.stretch_trigger or "log",
        "thresholds": lc.stretch_thresholds,
        "height_band": lc.stretch_height_band,
        "direction": ac.direction,
        "max_translation": ac.max_translation,
        "room_fraction": ac.translation_fraction,
        "yaw_range": ac.yaw_range,
    }


def synthesized_batch(model, config: CalibConfig, params, state: CalibState, batch, key) -> dict:
    """``batch`` with its offline augmented views synthesised (no gradient).

    ``batch["aug"]`` marks the views to re-render: ``A(I, D̂)`` with the current network
    (DESIGN.md §3). For a method that reads ground truth (``gt``), each view is
    synthesised from the true depth instead, and its ``depth`` becomes the depth of the
    view (``augment.synthesize_with_depth``), so that every entry is supervised by the
    depth of the image it sees. Without ``"aug"`` the batch is returned as it is.
    """
    config = resolve(config)
    if "aug" not in batch:
        return batch
    sg = jax.lax.stop_gradient
    keys = jax.vmap(lambda k: jax.random.fold_in(k, SYNTH_STREAM))(
        jax.random.split(key, batch["image"].shape[0])
    )
    draw = _draw(config)
    flag = lambda x: batch["aug"].reshape((-1,) + (1,) * (x.ndim - 1))
    supervised = get_method(config.method).supervised

    # Under lax.cond a batch without augmented views (online mode, ours-no-aug) skips
    # the extra forward pass at run time while sharing the compiled step.
    def synthesize(xs):
        images, depth = xs
        if supervised:
            im, d = jax.vmap(
                lambda k, i, d: augment.synthesize_with_depth(
                    k, i, d, hole_fill=config.aug.hole_fill, **draw
                )
            )(keys, images, depth)
        else:
            d0 = sg(apply(model, params, state.batch_stats, images))
            im = jax.vmap(
                lambda k, i, d: augment.synthesize(
                    k, i, d, mode=config.aug.warp_mode, hole_fill=config.aug.hole_fill, **draw
                )
            )(keys, images, d0)
            d = depth
        return sg(jnp.where(flag(im), im, images)), jnp.where(flag(d), d, depth)

    depth = batch.get("depth", jnp.zeros(batch["image"].shape[:3], jnp.float32))
    images, depth = jax.lax.cond(
        jnp.any(batch["aug"]), synthesize, lambda xs: xs, (batch["image"], depth)
    )
    out = {**batch, "image": images}
    if "depth" in batch:
        out["depth"] = depth
    return out


def batch_terms(
    model, config: CalibConfig, params, state: CalibState, batch, key, *, synthesized=None
) -> dict:
    """Run the network on the batch and build every term's inputs ``{name: {…(B, …)}}``.

    ``synthesized``: the batch with its augmented views already synthesised
    (:func:`synthesized_batch` with the same ``key``); computed here when None.
    """
    config = resolve(config)
    method = get_method(config.method)
    b = batch["image"].shape[0]
    sample_keys = jax.random.split(key, b)
    if synthesized is None:
        synthesized = synthesized_batch(model, config, params, state, batch, key)
    names = term_names(method, config.loss)
    ctx = Context(
        model,
        config,
        params,
        state,
        synthesized,
        sample_keys,
        synthesized["image"],
        features=method.features,
        terms=names,
    )
    terms = {name: TERMS[name].inputs(ctx) for name in names}
    return terms, ctx.pred


def _record_searches(config: CalibConfig, terms):
    """The batched, recorded k-NN searches of the loss on ``terms``, and their ``k``."""
    ks_seen: list[int] = []

    def one(t):
        _, searches, ks = neighbors.record_searches(panorama_loss, t, config.loss)
        ks_seen[:] = ks
        return searches

    searches = jax.vmap(one)(terms)
    return searches, list(ks_seen)


def batch_loss(model, config: CalibConfig, params, state: CalibState, batch, key):
    """Mean over the valid panoramas of :func:`panorama_loss`, vmapped over the batch."""
    config = resolve(config)
    terms, pred = batch_terms(model, config, params, state, batch, key)
    return _mean_loss(config, batch, terms, pred)


def _mean_loss(config: CalibConfig, batch, terms, pred, indices=None):
    """:func:`batch_loss` from the terms' inputs on: ``(mean loss, aux)``. ``indices``: the
    answers ``(B, n, k)`` to the loss's recorded k-NN searches (``_record_searches``, then
    :func:`jpanocal.neighbors.host_search`), in order; None runs the searches inside."""
    if indices is None:
        per, values = jax.vmap(lambda t: panorama_loss(t, config.loss))(terms)
    else:
        per, values = jax.vmap(
            lambda t, ix: neighbors.replay_searches(ix, panorama_loss, t, config.loss)
        )(terms, list(indices))
    valid = batch["valid"].astype(jnp.float32)
    n = jnp.maximum(jnp.sum(valid), 1.0)
    # where, not multiply: a padded panorama must not leak a NaN into the mean.
    mean = lambda x: jnp.sum(jnp.where(batch["valid"], x, 0.0)) / n
    aux = {name: mean(v) for name, v in values.items()}
    # Diagnostic, no gradient: the fraction of pixels with a valid (> 0, finite)
    # prediction. The geometric losses vanish on an empty mask, so a network that
    # learns to predict 0 lowers its loss to 0 (see collapse_warning).
    cov = jnp.mean((jnp.isfinite(pred) & (pred > 0)).astype(jnp.float32), axis=(1, 2))
    aux["coverage"] = jax.lax.stop_gradient(mean(cov))
    aux["per_panorama"] = per
    return mean(per), aux


#: The divergence guard reverts an update after which the network predicts valid
#: (> 0, finite) depth on fewer than this fraction × the first step's fraction of pixels;
#: the same ratio triggers the collapse warning on the recorded coverage, and marks a
#: finished run whose evaluation coverage fell below it (``calibrate.guard``).
COLLAPSE_RATIO = 0.5


def collapse_warning(history: list[dict], *, ratio: float = COLLAPSE_RATIO) -> str | None:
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


def _all_finite(tree) -> jax.Array:
    leaves = jax.tree_util.tree_leaves(tree)
    return jnp.all(jnp.asarray([jnp.all(jnp.isfinite(x)) for x in leaves]))


#: ``JPANOCAL_SPLIT_STEP=0`` compiles the step as one program with the k-NN searches
#: inside (a host callback), as before issue 19; read by :func:`make_step`.
SPLIT_ENV = "JPANOCAL_SPLIT_STEP"


def _searches_on_host(config: CalibConfig) -> bool:
    """Would this config's geometric losses search with the host kd-tree?"""
    method = get_method(config.method)
    geometric = {"chamfer", "normal", "chamfer+normal"} & set(term_names(method, config.loss))
    knn = config.loss.knn_method
    on_host = knn == "kdtree" or (knn == "auto" and jax.default_backend() == "cpu")
    return bool(geometric) and on_host


#: The seed of :func:`restored`'s masks (folded with the step count, then the leaf).
RESTORE_SEED = 20221


def check_restore(p) -> float:
    """``OptimConfig.restore`` as a float in [0, 1], or a ``ValueError``."""
    if not (isinstance(p, numbers.Real) and math.isfinite(p) and 0 <= p <= 1):
        raise ValueError(f"expected OptimConfig.restore in [0, 1], got {p!r}")
    return float(p)


def restored(params, ref_params, p: float, step, *, apply_if=True):
    """``params`` with each element reset to ``ref_params``' with probability ``p``
    (stochastic restoration, ``OptimConfig.restore``), where ``apply_if``. The masks are
    Bernoulli draws from ``RESTORE_SEED`` folded with ``step`` (the state's step count, so
    the fused and the split step draw the same masks) and the leaf's position. Pure."""
    base = jax.random.fold_in(jax.random.key(RESTORE_SEED), step)
    leaves, tree = jax.tree_util.tree_flatten(params)
    refs = jax.tree_util.tree_leaves(ref_params)
    out = []
    for i, (x, r) in enumerate(zip(leaves, refs, strict=True)):
        mask = jax.random.bernoulli(jax.random.fold_in(base, i), p, jnp.shape(x)) & apply_if
        out.append(jnp.where(mask, r, x))
    return jax.tree_util.tree_unflatten(tree, out)


def make_step(model, config: CalibConfig, *, split: bool | None = None) -> Callable:
    """The compiled ``step(state, batch, key) -> (state, metrics)``; it donates ``state``.

    **Split step** (issue 19). Where the geometric losses search with the host kd-tree
    (``knn_method`` ``"kdtree"``, or ``"auto"`` on the CPU backend), the step is two
    compiled programs with the searches between them: ``prepare`` synthesises the
    augmented views, runs every forward pass of the loss under ``jax.vjp`` and records
    the searches' inputs; :func:`jpanocal.neighbors.host_search` answers them on
    concrete arrays; ``update`` evaluates the loss with those indices as inputs (the same
    indices the fused program's callback would find), its gradient with respect to the
    forward passes' outputs, and the parameters' gradient through ``prepare``'s pullback
    (its residuals cross between the programs, so no forward pass runs twice), then the
    update, the guard and the re-level. Neither program holds a host callback, so both
    can be stored in JAX's persistent compilation cache (``jpanocal.compile_cache``).
    ``split=False`` (or ``$JPANOCAL_SPLIT_STEP=0``) compiles one program with the
    searches as a host callback; ``None`` splits exactly when the searches run on the host.

    ``batch`` is a dict of arrays with a leading batch axis ``B``: ``image (B, h, w, 3)``,
    ``valid (B,)`` bool (False for padding), optionally ``depth (B, h, w)`` ground truth
    (``gt`` method), ``aug (B,)`` bool (offline augmented views, synthesised inside the
    step with the current network) and ``src_image``/``src_depth`` (UDA baselines).
    ``metrics`` holds ``loss``, each term, ``finite``, the running ``skipped`` and
    ``reverted`` counts, ``accepted`` (the update was applied) and, for methods that
    predict on the batch, ``coverage`` (the fraction of pixels with a valid prediction
    before the update; see :func:`collapse_warning`), ``coverage_after`` (the updated
    network's on the batch's first panorama) and ``params_finite`` (the divergence
    guard's two tests, module docstring).
    """
    method = get_method(config.method)
    tx = make_optimizer(config)
    loss_config = resolve(config).loss
    level.check_level(loss_config.level)
    restore = check_restore(config.optim.restore)

    def lossless(new: CalibState, finite):
        # The metrics of a step without a loss (bn-stats, none).
        return new, {
            "loss": jnp.zeros((), jnp.float32),
            "finite": finite,
            "accepted": finite,
            "skipped": new.skipped,
            "reverted": new.reverted,
        }

    def step(state: CalibState, batch, key):
        if method.trains == "none":  # no adaptation: the state as it was, one step counted
            return lossless(state._replace(step=state.step + 1), jnp.ones((), bool))
        if method.trains == "bn-stats":
            # Schneider et al.: re-estimate the running statistics in train mode; no loss.
            variables = {"params": state.params, "batch_stats": state.batch_stats}
            valid = batch["valid"]
            _, upd = model.apply(variables, batch["image"], train=True, mutable=["batch_stats"])
            new_bs = upd["batch_stats"]
            finite = _all_finite(new_bs) & jnp.any(valid)
            bs = jax.tree_util.tree_map(
                lambda n, o: jnp.where(finite, n, o), new_bs, state.batch_stats
            )
            new = state._replace(
                batch_stats=bs,
                step=state.step + 1,
                skipped=state.skipped + (~finite).astype(jnp.int32),
            )
            return lossless(new, finite)

        def loss_fn(params):
            return batch_loss(model, config, params, state, batch, key)

        (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        return _apply(state, batch, loss, aux, grads)

    def _apply(state: CalibState, batch, loss, aux, grads):
        # The update, the divergence guard and the re-level, from the loss's gradient.
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        finite = jnp.isfinite(loss) & _all_finite(grads)
        # The divergence guard: the updated network itself, not only its loss.
        params_finite = _all_finite(params)
        coverage0 = jnp.where(state.coverage0 >= 0, state.coverage0, aux["coverage"])
        probe = apply(model, params, state.batch_stats, batch["image"][:1])
        coverage_after = jnp.mean((jnp.isfinite(probe) & (probe > 0)).astype(jnp.float32))
        healthy = params_finite & (coverage_after >= COLLAPSE_RATIO * coverage0)
        accepted = finite & healthy
        keep = lambda n, o: jax.tree_util.tree_map(lambda a, b: jnp.where(accepted, a, b), n, o)
        new = state._replace(
            params=keep(params, state.params),
            opt_state=keep(opt_state, state.opt_state),
            step=state.step + 1,
            skipped=state.skipped + (~finite).astype(jnp.int32),
            reverted=state.reverted + (finite & ~healthy).astype(jnp.int32),
            coverage0=coverage0,
        )
        if restore > 0:
            new = new._replace(
                params=restored(
                    new.params, state.ref_params, restore, state.step, apply_if=accepted
                )
            )
        metrics = {k: v for k, v in aux.items() if k != "per_panorama"}
        if loss_config.level == "source":
            # After the update (a rejected one left the network as it was, and the
            # level with it): calibrate/level.py.
            new, metrics["level_shift"] = level.relevel(
                model, loss_config, new, batch, apply_if=accepted
            )
        metrics.update(
            loss=loss,
            finite=finite,
            params_finite=params_finite,
            coverage_after=coverage_after,
            accepted=accepted,
            skipped=new.skipped,
            reverted=new.reverted,
        )
        return new, metrics

    if split is None:
        split = os.environ.get(SPLIT_ENV, "1").strip() != "0" and _searches_on_host(config)
    if not split or method.trains in ("bn-stats", "none"):
        return jax.jit(step, donate_argnums=0)

    # Trace-time constants of the split, set whenever prepare is traced: the searches'
    # k, and the structure of the forward pass's pullback (its leaves are the residuals).
    ks: list[int] = []
    pullback_tree: list = []
    resolved = resolve(config)

    def prepare(state: CalibState, batch, key):
        # Every forward pass of the step's loss, with its VJP: update() runs only the
        # loss (indices given) and the backward pass, no forward pass twice.
        synthesized = synthesized_batch(model, config, state.params, state, batch, key)

        def forward(params):
            return batch_terms(model, config, params, state, batch, key, synthesized=synthesized)

        (terms, pred), pullback = jax.vjp(forward, state.params)
        searches, found = _record_searches(resolved, terms)
        ks[:] = found
        leaves, tree = jax.tree_util.tree_flatten(pullback)
        pullback_tree[:] = [tree]
        return terms, pred, searches, leaves

    def update(state: CalibState, batch, terms, pred, leaves, indices):
        pullback = jax.tree_util.tree_unflatten(pullback_tree[0], leaves)
        floats, rebuild = _split_floats((terms, pred))

        def loss_fn(floats):
            t, p = rebuild(floats)
            return _mean_loss(resolved, batch, t, p, indices)

        (loss, aux), g = jax.value_and_grad(loss_fn, has_aux=True)(floats)
        (grads,) = pullback(_cotangents((terms, pred), g))
        return _apply(state, batch, loss, aux, grads)

    prepare = jax.jit(prepare)
    update = jax.jit(update, donate_argnums=0)

    def split_step(state: CalibState, batch, key):
        terms, pred, searches, leaves = prepare(state, batch, key)
        indices = neighbors.host_search(searches, ks)
        return update(state, batch, terms, pred, leaves, indices)

    # For benchmarks and tests: the two programs, and the searches' k (set on tracing).
    split_step.prepare, split_step.update, split_step.ks = prepare, update, ks
    return split_step


def _split_floats(tree):
    """The float leaves of ``tree`` (what a gradient can flow through) and a function that
    puts them back among the others (masks, counts: closed over as constants)."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    is_float = [jnp.issubdtype(jnp.result_type(x), jnp.floating) for x in leaves]
    floats = [x for x, f in zip(leaves, is_float, strict=True) if f]

    def rebuild(new_floats):
        it = iter(new_floats)
        return jax.tree_util.tree_unflatten(
            treedef, [next(it) if f else x for x, f in zip(leaves, is_float, strict=True)]
        )

    return floats, rebuild


def _cotangents(tree, float_grads):
    """The cotangent of ``tree`` for a pullback: ``float_grads`` in the float leaves'
    places, ``float0`` zeros in the others'."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    it = iter(float_grads)
    out = [
        next(it)
        if jnp.issubdtype(jnp.result_type(x), jnp.floating)
        else np.zeros(np.shape(x), jax.dtypes.float0)
        for x in leaves
    ]
    return jax.tree_util.tree_unflatten(treedef, out)


def cached_step(model, config: CalibConfig) -> Callable:
    """The compiled :func:`make_step` of ``(model, config)``, shared across runs."""
    # Fields that never enter the step (the split, rooms, n_aug, epochs, skip_bad) are
    # normalised away so that, e.g., the 5% and 10% offline runs and the online run share
    # one compile. So are the pre-passes and their settings (on or off, thresholds,
    # statistics per image): they act before the first step or on what the loops predict,
    # never inside the step. Methods whose steps are the same share one (methods.step_twin).
    base = CalibConfig()
    step_config = config.replace(
        method=step_twin(config.method),
        prepasses=base.prepasses,
        noise_threshold=base.noise_threshold,
        impulse_threshold=base.impulse_threshold,
        noise_per_image=base.noise_per_image,
        noise_blend=base.noise_blend,
        upright_iterations=base.upright_iterations,
        upright_threshold=base.upright_threshold,
        shallow_levels=base.shallow_levels,
        split=base.split,
        rooms=base.rooms,
        skip_bad=base.skip_bad,
        aug=dataclasses.replace(config.aug, n_aug=0),
        optim=dataclasses.replace(config.optim, epochs=base.optim.epochs),
    )
    return _step_for(model, step_config)


@functools.lru_cache(maxsize=32)
def _step_for(model, config: CalibConfig) -> Callable:
    # Models and configs are hashable (frozen dataclasses), so repeated runs with the
    # same pair reuse one compiled step instead of tracing a fresh closure each time.
    return make_step(model, config)
