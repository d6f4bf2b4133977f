"""Pretrain the bundled `synthetic-small` UNet on the synthetic source domain.

The source domain (DESIGN.md §6) is rooms of Matterport-like variety (footprints
2.5–12 m, ceilings 2.3–4.5 m) with an upright camera at 1.0–1.7 m and normal light. The
model is trained with a depth loss (L1 + image-gradient L1) under augmentations that
keep a panorama a panorama: horizontal flips, yaw rolls and a mild colour jitter
(±5 %, narrower than every photometric target shift, so that those keep a real error).
With ``--multiscale N`` every N-th step trains on a batch at twice the native size
(``batch / 4`` panoramas, the same pixel count), so that the model also predicts
depth everywhere at 2× (its coverage there). Evaluation runs periodically on held-out
source rooms at both sizes. After training, the BatchNorm statistics are re-estimated
at the native size (``--bn-rooms``) and, separately, at twice it (``--bn-rooms-2x``);
the folder keeps both sets (``models.pretrained``, "BatchNorm statistics per input
size"), since no single set serves both sizes. ``--add-2x-stats DIR`` adds the 2× set
to an existing folder without training:

    python experiments/pretrain_source.py --add-2x-stats jpanocal/assets/synthetic-small --out jpanocal/assets/synthetic-small

    python experiments/pretrain_source.py --out jpanocal/assets/synthetic-small

writes the weights with :func:`jpanocal.models.save_pretrained` plus ``train_log.json``
(command, seed, duration, curve, held-out metrics). Rooms are rendered once up front
and kept in memory; every other step is a jitted optax update on a random batch.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from jpanocal import metrics
from jpanocal.calibrate.shallow_bn import batch_statistics
from jpanocal.data import synthetic
from jpanocal.models import save_pretrained
from jpanocal.models.unet import create_model


def render_split(domain: str, n_rooms: int, cameras: int, h: int, w: int, seed: int, desc: str):
    pans = synthetic.make_panoramas(
        domain, n_rooms=n_rooms, cameras_per_room=cameras, h=h, w=w, seed=seed
    )
    images = np.stack([np.asarray(p.image, np.float32) for p in tqdm(pans, desc=desc)])
    depths = np.stack([np.asarray(p.depth, np.float32) for p in pans])
    return images, depths


JITTER = 0.05  # the colour jitter's half-width (brightness, contrast, saturation)


def augment(key, image, depth):
    """Flip, yaw roll and colour jitter of one panorama; geometry stays consistent."""
    kf, kr, kb, kc, ks = jax.random.split(key, 5)
    w = image.shape[1]
    flip = jax.random.bernoulli(kf)
    image = jnp.where(flip, image[:, ::-1], image)
    depth = jnp.where(flip, depth[:, ::-1], depth)
    shift = jax.random.randint(kr, (), 0, w)
    image = jnp.roll(image, shift, axis=1)
    depth = jnp.roll(depth, shift, axis=1)
    # ±5 %: the photometric target domains (low light ×0.75, white balance, gamma 1.5)
    # lie outside it, so the source model meets them as a real shift (issue 14).
    brightness = jax.random.uniform(kb, (), minval=1 - JITTER, maxval=1 + JITTER)
    contrast = jax.random.uniform(kc, (), minval=1 - JITTER, maxval=1 + JITTER)
    sat = jax.random.uniform(ks, (), minval=1 - JITTER, maxval=1 + JITTER)
    grey = image.mean(axis=-1, keepdims=True)
    image = grey + (image - grey) * sat
    mean = image.mean()
    image = (image - mean) * contrast + mean
    image = jnp.clip(image * brightness, 0.0, 1.0)
    return image, depth


def depth_loss(pred, gt):
    """L1 plus L1 of horizontal and vertical differences, over valid pixels."""
    valid = gt > 0
    n = jnp.maximum(valid.sum(), 1)
    l1 = jnp.sum(jnp.where(valid, jnp.abs(pred - gt), 0.0)) / n

    def grad_term(axis):
        dp = jnp.diff(pred, axis=axis)
        dg = jnp.diff(gt, axis=axis)
        vm = jnp.logical_and(
            jax.lax.slice_in_dim(valid, 1, None, axis=axis),
            jax.lax.slice_in_dim(valid, 0, -1, axis=axis),
        )
        return jnp.sum(jnp.where(vm, jnp.abs(dp - dg), 0.0)) / jnp.maximum(vm.sum(), 1)

    return l1 + 0.5 * (grad_term(-1) + grad_term(-2))


def make_train_step(model, tx):
    def loss_fn(params, batch_stats, images, depths):
        pred, updates = model.apply(
            {"params": params, "batch_stats": batch_stats},
            images,
            train=True,
            mutable=["batch_stats"],
        )
        return depth_loss(pred, depths), updates["batch_stats"]

    def step(state, images, depths, key):
        params, batch_stats, opt_state = state
        keys = jax.random.split(key, images.shape[0])
        images, depths = jax.vmap(augment)(keys, images, depths)
        (loss, batch_stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            params, batch_stats, images, depths
        )
        updates, opt_state = tx.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        return (params, batch_stats, opt_state), loss

    return jax.jit(step, donate_argnums=0)


def evaluate(model, variables, images, depths, batch=16):
    """Aggregate depth metrics, plus ``coverage`` (fraction of pixels predicted > 0) and
    the mean ln D̂ / mean ln D over images (the stretch trigger's statistic)."""
    predict = jax.jit(lambda v, x: model.apply(v, x, train=False))
    per_image, cover, ln_pred, ln_gt = [], [], [], []
    for i in range(0, len(images), batch):
        pred = np.asarray(predict(variables, jnp.asarray(images[i : i + batch])))
        for p, g in zip(pred, depths[i : i + batch], strict=True):
            per_image.append(metrics.depth_metrics(p, g))
            cover.append(float(np.mean(np.isfinite(p) & (p > 0))))
            ln_pred.append(float(metrics.log_depth_level(p, g)))
            ln_gt.append(float(metrics.log_depth_level(g, g)))
    out = {k: float(v) for k, v in metrics.aggregate(per_image).items()}
    out["coverage"] = float(np.mean(cover))
    out["mean_ln_pred"], out["mean_ln_gt"] = float(np.mean(ln_pred)), float(np.mean(ln_gt))
    # The slope d ln D̂ / d ln D over images: 1 for a scale-aware model.
    out["ln_slope"] = float(np.polyfit(ln_gt, ln_pred, 1)[0]) if len(ln_gt) > 1 else float("nan")
    return out


def reestimate_batch_stats(model, variables, images, *, batch=12, momentum=0.9):
    """BatchNorm running statistics re-estimated at ``images``' size: the mean over
    batches of each layer's batch mean and (biased) variance, in train mode.

    Multiscale training mixes 1× and 2× batches into one exponential running average,
    which fits neither size: before this step the bundled model predicted 21 % too far
    on held-out source rooms (mean ln D̂ 0.79 against 0.60). A BN layer in train mode
    normalises with its batch's statistics, never the running ones, so each layer's
    batch statistics do not depend on the estimate: one pass suffices
    (:func:`batch_statistics`).
    """
    fwd = jax.jit(lambda v, x: batch_statistics(model, v, x, momentum=momentum))
    total, n = None, 0
    for i in range(0, len(images) - batch + 1, batch):
        stats = fwd(variables, jnp.asarray(images[i : i + batch]))
        total = stats if total is None else jax.tree.map(jnp.add, total, stats)
        n += 1
    if n == 0:
        raise ValueError(f"expected at least {batch} images to re-estimate BN, got {len(images)}")
    return {"params": variables["params"], "batch_stats": jax.tree.map(lambda t: t / n, total)}


def reestimate_2x(args, model, variables, val2_x, val2_y):
    """BatchNorm statistics at twice the native size from the first ``--bn-rooms-2x``
    training rooms, and their held-out metrics at that size (``*_2x`` keys):
    ``({(2h, 2w): batch_stats}, metrics)``."""
    h2, w2 = 2 * args.height, 2 * args.width
    x, _ = render_split("source", args.bn_rooms_2x, args.cameras, h2, w2, args.seed, "render bn 2x")
    v2 = reestimate_batch_stats(model, variables, x)
    m = evaluate(model, v2, val2_x, val2_y, batch=8)
    tqdm.write(f"BN re-estimated at {h2}×{w2} on {len(x)} panoramas: {m}")
    keys = ("mae", "abs_rel", "delta1", "coverage", "ln_slope", "mean_ln_pred", "mean_ln_gt")
    return {(h2, w2): v2["batch_stats"]}, {f"{k}_2x": m[k] for k in keys}


def add_2x_stats(args, argv) -> int:
    """``--add-2x-stats DIR``: the folder's network with statistics at 2× added."""
    from jpanocal.models import load_pretrained

    t0 = time.time()
    model, variables, meta = load_pretrained(args.add_2x_stats)
    args.height, args.width = meta["h"], meta["w"]
    h2, w2 = 2 * args.height, 2 * args.width
    val2_x, val2_y = render_split(
        "source", args.val_rooms // 2, 1, h2, w2, args.seed + 10_000, "render val 2x"
    )
    before = evaluate(model, variables, val2_x, val2_y, batch=8)
    stats_2x, m2 = reestimate_2x(args, model, variables, val2_x, val2_y)
    meta = {k: v for k, v in meta.items() if k != "batch_stats_size"}
    meta["source_val_metrics"] = {**meta.get("source_val_metrics", {}), **m2}
    meta["batch_stats_2x"] = {
        "command": "python " + " ".join([sys.argv[0], *(argv or sys.argv[1:])]),
        "bn_rooms_2x": args.bn_rooms_2x,
        "val_panoramas_2x": int(len(val2_x)),
        "seconds": round(time.time() - t0, 1),
        "native_stats_at_2x": {k: before[k] for k in ("mae", "delta1", "coverage")},
    }
    # The folder's recorded convolution stays (create_model's "auto" may resolve otherwise).
    model = model.clone(conv=meta["config"].get("conv", "default"))
    save_pretrained(args.out, model, variables, meta, batch_stats_at=stats_2x)
    print(json.dumps({"native_stats_at_2x": before, "2x_stats_at_2x": m2}, indent=2))
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="jpanocal/assets/synthetic-small")
    ap.add_argument("--preset", default="small")
    ap.add_argument("--height", type=int, default=128)
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--conv", default="onednn", help="training convolution (same weights)")
    ap.add_argument("--multiscale", type=int, default=4, help="every N-th step at 2×; 0: off")
    ap.add_argument("--rooms-2x", type=int, default=100, help="training rooms rendered at 2×")
    ap.add_argument("--rooms", type=int, default=300)
    ap.add_argument("--cameras", type=int, default=4)
    ap.add_argument("--val-rooms", type=int, default=40)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--eval-every", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--target-domains", action="store_true", help="also evaluate the ten target domains"
    )
    ap.add_argument(
        "--bn-rooms",
        type=int,
        default=60,
        help="training rooms (the first ones) whose panoramas re-estimate the BatchNorm "
        "statistics at the native size after training; 0: keep the running averages",
    )
    ap.add_argument(
        "--bn-rooms-2x",
        type=int,
        default=30,
        help="training rooms (the first ones) whose panoramas, rendered at twice the native "
        "size, give the BatchNorm statistics stored for that size "
        "(models.pretrained: 'BatchNorm statistics per input size'); 0: none",
    )
    ap.add_argument(
        "--from-variables",
        help="skip training: package and evaluate the variables.msgpack of an earlier run",
    )
    ap.add_argument(
        "--add-2x-stats",
        metavar="DIR",
        help="skip training: add BatchNorm statistics at twice the native size "
        "(--bn-rooms-2x rooms) to the pretrained folder DIR, evaluate them on the held-out "
        "rooms at that size and write the folder to --out (DIR itself is allowed)",
    )
    args = ap.parse_args(argv)
    if args.add_2x_stats:
        return add_2x_stats(args, argv)

    t0 = time.time()
    h, w = args.height, args.width
    if args.from_variables:
        args.rooms = 0
    train_x, train_y = (
        render_split("source", args.rooms, args.cameras, h, w, args.seed, "render train")
        if args.rooms
        else (np.zeros((0, h, w, 3), np.float32), np.zeros((0, h, w), np.float32))
    )
    val_x, val_y = render_split("source", args.val_rooms, 2, h, w, args.seed + 10_000, "render val")
    multiscale = args.multiscale > 0 and args.rooms > 0
    if multiscale:  # the first rooms again at 2× (same seed, so the same rooms)
        train2_x, train2_y = render_split(
            "source", args.rooms_2x, args.cameras, 2 * h, 2 * w, args.seed, "render train 2x"
        )
    val2_x, val2_y = render_split(
        "source", args.val_rooms // 2, 1, 2 * h, 2 * w, args.seed + 10_000, "render val 2x"
    )
    t_render = time.time() - t0

    model = create_model(args.preset, conv=args.conv)
    eval_model = create_model(args.preset)
    key = jax.random.key(args.seed)
    key, init_key = jax.random.split(key)
    variables = model.init(init_key, jnp.zeros((1, h, w, 3), jnp.float32), train=False)
    schedule = optax.warmup_cosine_decay_schedule(
        0.0, args.lr, min(100, args.steps // 10), args.steps, args.lr * 0.02
    )
    tx = optax.adamw(schedule, weight_decay=1e-4)
    state = (variables["params"], variables["batch_stats"], tx.init(variables["params"]))
    step = make_train_step(model, tx)

    rng = np.random.default_rng(args.seed)
    curve, evals = [], []
    t_train = time.time()
    if args.from_variables:
        state = flax.serialization.from_bytes(
            {"params": state[0], "batch_stats": state[1]},
            Path(args.from_variables).read_bytes(),
        )
        state = (state["params"], state["batch_stats"], None)
        args.steps = 0
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    raw = out / "variables.msgpack"

    def both_sizes(state):
        v = {"params": state[0], "batch_stats": state[1]}
        m = evaluate(eval_model, v, val_x, val_y)
        m2 = evaluate(eval_model, v, val2_x, val2_y)
        return {**m, **{f"{k}_2x": m2[k] for k in ("mae", "delta1", "coverage", "ln_slope")}}

    if args.from_variables:
        evals.append({"step": "restored", **both_sizes(state)})
    bar = tqdm(range(1, args.steps + 1), desc="pretrain")
    for i in bar:
        key, sub = jax.random.split(key)
        if multiscale and i % args.multiscale == 0:
            idx = rng.integers(0, len(train2_x), max(1, args.batch // 4))
            xs, ys = train2_x[idx], train2_y[idx]
        else:
            idx = rng.integers(0, len(train_x), args.batch)
            xs, ys = train_x[idx], train_y[idx]
        state, loss = step(state, jnp.asarray(xs), jnp.asarray(ys), sub)
        if i % 50 == 0:
            curve.append((i, float(loss)))
            bar.set_postfix(loss=f"{float(loss):.3f}")
        if i % args.eval_every == 0 or i == args.steps:
            m = both_sizes(state)
            evals.append({"step": i, **m})
            # A raw copy at every evaluation: a killed run loses at most eval_every steps.
            raw.write_bytes(
                flax.serialization.to_bytes({"params": state[0], "batch_stats": state[1]})
            )
            tqdm.write(
                f"step {i}: val mae {m['mae']:.3f} m, delta1 {m['delta1']:.3f}, "
                f"coverage {m['coverage']:.3f} / 2x {m['coverage_2x']:.3f}, "
                f"ln slope {m['ln_slope']:.2f}, {time.time() - t_train:.0f} s"
            )
    t_train = time.time() - t_train

    variables = {"params": state[0], "batch_stats": state[1]}
    stats_2x = {}
    if args.bn_rooms:
        # The first training rooms (same seed: room i is fold_in(seed, i)) at 1×.
        bn_x, _ = render_split("source", args.bn_rooms, args.cameras, h, w, args.seed, "render bn")
        variables = reestimate_batch_stats(eval_model, variables, bn_x)
        evals.append(
            {
                "step": "bn re-estimated",
                **both_sizes((variables["params"], variables["batch_stats"])),
            }
        )
        tqdm.write(f"BN re-estimated on {len(bn_x)} panoramas: {evals[-1]}")
    if args.bn_rooms_2x:
        stats_2x, m2 = reestimate_2x(args, eval_model, variables, val2_x, val2_y)
        evals.append({"step": "bn re-estimated at 2x", **m2})
    final = {**evals[-2], **evals[-1]} if stats_2x else evals[-1]
    targets = {}
    if args.target_domains:
        for domain in [d for d in synthetic.DOMAINS if d != synthetic.SOURCE]:
            x, y = render_split(domain, 20, 2, h, w, args.seed + 20_000, f"render {domain}")
            targets[domain] = evaluate(eval_model, variables, x, y)
            tqdm.write(
                f"{domain}: mae {targets[domain]['mae']:.3f}, "
                f"mean ln D̂ {targets[domain]['mean_ln_pred']:.2f} "
                f"(true {targets[domain]['mean_ln_gt']:.2f})"
            )
    meta = {
        "name": "synthetic-small",
        "preset": args.preset,
        "h": h,
        "w": w,
        "seed": args.seed,
        "command": "python " + " ".join([sys.argv[0], *(argv or sys.argv[1:])]),
        "restored_from": args.from_variables,
        "train_seconds": round(t_train, 1),
        "render_seconds": round(t_render, 1),
        "steps": args.steps,
        "batch": args.batch,
        "multiscale": args.multiscale,
        "bn_rooms": args.bn_rooms,
        "jitter": JITTER,
        "train_panoramas": int(len(train_x)),
        "val_panoramas": int(len(val_x)),
        "jax": jax.__version__,
        "cpu": platform.processor() or platform.machine(),
        "source_val_metrics": final,
    }
    # A raw copy first, so that a failure in the packaging step loses no training.
    raw.write_bytes(flax.serialization.to_bytes(variables))
    save_pretrained(out, eval_model, variables, meta, batch_stats_at=stats_2x)
    if not args.from_variables:
        raw.unlink()
    log = {**meta, "curve": curve, "evals": evals, "target_domains": targets}
    (out / "train_log.json").write_text(json.dumps(log, indent=2))
    print(json.dumps({"source_val": final, "targets": targets}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
