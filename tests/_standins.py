"""Tiny stand-ins for layers that other branches are still landing.

``install()`` registers a stand-in ONLY for a module (or attribute) that the
installed package lacks, so once the real ``stretch``/``warp``/``losses``/
``metrics``/``augment.synthesize``/``data``/``models`` land on main the tests use
them unchanged. Each stand-in follows the interface of the common brief, and is
deliberately simple (nearest-pixel splat, brute-force neighbours).
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
import types
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jpanocal import equirect, poses

USED: list[str] = []


def _missing(name: str) -> bool:
    if name in sys.modules:
        return False
    try:
        return importlib.util.find_spec(name) is None
    except (ModuleNotFoundError, ValueError):
        return True


# --- stretch ------------------------------------------------------------------


def stretch_image(image, k):
    h, w = image.shape[:2]
    theta_out = jnp.pi * (jnp.arange(h, dtype=jnp.float32) + 0.5) / h
    theta_in = jnp.arctan2(jnp.sin(theta_out) / k, jnp.cos(theta_out))
    row = theta_in * h / jnp.pi - 0.5
    rows = jnp.broadcast_to(row[:, None], (h, w))
    cols = jnp.broadcast_to(jnp.arange(w, dtype=jnp.float32)[None, :], (h, w))
    return equirect.sample(image, rows, cols)


def stretch_depth(depth, k):
    h, _ = depth.shape
    theta_out = jnp.pi * (jnp.arange(h, dtype=jnp.float32) + 0.5) / h
    theta_in = jnp.arctan2(jnp.sin(theta_out) / k, jnp.cos(theta_out))
    d = stretch_image(depth, k)
    scale = jnp.sqrt(k**2 * jnp.sin(theta_in) ** 2 + jnp.cos(theta_in) ** 2)
    return d * scale[:, None]


# --- warp ---------------------------------------------------------------------


class WarpResult(NamedTuple):
    image: Any
    depth: Any
    mask: Any


def warp(image, depth, R, t, *, mode="soft"):
    image, depth = jax.lax.stop_gradient(image), jax.lax.stop_gradient(depth)
    h, w = depth.shape
    d, valid = equirect.valid_depth(depth)
    p = poses.transform(equirect.backproject(d), R, t)
    row, col, rng = equirect.project(p, h, w)
    r = jnp.clip(jnp.round(row).astype(jnp.int32), 0, h - 1).reshape(-1)
    c = jnp.mod(jnp.round(col).astype(jnp.int32), w).reshape(-1)
    wt = (jnp.exp(-2.0 * d / 20.0) * valid).reshape(-1)
    flat = r * w + c
    tot = jnp.zeros(h * w).at[flat].add(wt)
    img = (
        jnp.zeros((h * w, image.shape[-1]))
        .at[flat]
        .add(wt[:, None] * image.reshape(-1, image.shape[-1]))
    )
    dep = jnp.zeros(h * w).at[flat].add(wt * rng.reshape(-1))
    mask = tot > 1e-3
    safe = jnp.where(mask, tot, 1.0)
    img = jnp.where(mask[:, None], img / safe[:, None], 0.0).reshape(image.shape)
    dep = jnp.where(mask, dep / safe, 0.0).reshape(h, w)
    return WarpResult(img, dep, mask.reshape(h, w))


# --- losses -------------------------------------------------------------------


def _knn(q, ref, k, ref_mask):
    d2 = jnp.sum((q[:, None, :] - ref[None, :, :]) ** 2, -1)
    d2 = jnp.where(ref_mask[None, :], d2, jnp.inf)
    neg, idx = jax.lax.top_k(-jax.lax.stop_gradient(d2), k)
    return -neg, idx


def stretch_factors(depth, *, trigger="log", thresholds=(0.1, 0.9), sigma=0.8):
    d, valid = equirect.valid_depth(depth)
    n = jnp.maximum(jnp.sum(valid), 1)
    m = jnp.sum(jnp.where(valid, jnp.log(jnp.where(valid, d, 1.0)), 0.0)) / n
    large, small = m > thresholds[1], m < thresholds[0]
    ks = jnp.where(
        large,
        jnp.asarray([sigma**2, sigma]),
        jnp.where(small, jnp.asarray([1 / sigma, 1 / sigma**2]), jnp.ones(2)),
    ).astype(jnp.float32)
    return ks, (large | small) & (jnp.sum(valid) > 0)


def stretch_loss(depth, stretched_predictions, ks, *, active):
    def one(pred_k, k):
        target = stretch_depth(pred_k, 1.0 / k)
        mse = jnp.mean((depth - target) ** 2)
        return jnp.sqrt(jnp.maximum(mse, 1e-12))

    vals = jax.vmap(one)(stretched_predictions, ks)
    return jnp.where(active, jnp.mean(vals), 0.0)


def chamfer_loss(
    src_points,
    R,
    t,
    tgt_points,
    tgt_mask,
    *,
    src_mask=None,
    gate=0.5,
    direction="one-way",
    knn_method="auto",
):
    src = poses.transform(src_points, R, t)
    src_mask = jnp.ones(src.shape[0], bool) if src_mask is None else src_mask
    _, idx = _knn(src, tgt_points, 1, tgt_mask)
    d2 = jnp.sum((src - tgt_points[idx[:, 0]]) ** 2, -1)
    keep = src_mask & (d2 < gate) & jnp.any(tgt_mask)
    n = jnp.sum(keep)
    return jnp.where(n > 0, jnp.sum(jnp.where(keep, d2, 0.0)) / jnp.maximum(n, 1), 0.0)


def normal_loss(
    src_points, R, t, tgt_points, tgt_mask, *, src_mask=None, k=15, gate=0.5, knn_method="auto"
):
    src = poses.transform(src_points, R, t)
    src_mask = jnp.ones(src.shape[0], bool) if src_mask is None else src_mask
    _, sidx = _knn(src, src, k, src_mask)
    nb = jax.lax.stop_gradient(src)[sidx]
    cov = jnp.einsum("nki,nkj->nij", nb - nb.mean(1, keepdims=True), nb - nb.mean(1, keepdims=True))
    _, vecs = jnp.linalg.eigh(cov)
    normal = vecs[:, :, 0]
    d2, idx = _knn(src, tgt_points, k, tgt_mask)
    res = jnp.abs(jnp.einsum("nj,nkj->nk", normal, tgt_points[idx] - src[:, None, :]))
    keep = src_mask & (d2[:, 0] < gate) & jnp.any(tgt_mask)
    n = jnp.sum(keep)
    per = jnp.mean(res, -1)
    return jnp.where(n > 0, jnp.sum(jnp.where(keep, per, 0.0)) / jnp.maximum(n, 1), 0.0)


# --- metrics ------------------------------------------------------------------


def depth_metrics(pred, gt, *, mask=None):
    valid = gt > 0 if mask is None else mask & (gt > 0)
    p = jnp.maximum(pred, 0.1)
    g = jnp.clip(gt, 0.1, 10.0)
    n = jnp.maximum(jnp.sum(valid), 1)
    mean = lambda x: jnp.sum(jnp.where(valid, x, 0.0)) / n
    ratio = jnp.maximum(p / g, g / p)
    return {
        "mae": mean(jnp.abs(p - g)),
        "abs_rel": mean(jnp.abs(p - g) / g),
        "sq_rel": mean((p - g) ** 2 / g),
        "rmse": jnp.sqrt(mean((p - g) ** 2)),
        "rmse_log10": jnp.sqrt(mean((jnp.log10(p) - jnp.log10(g)) ** 2)),
        "rmse_log": jnp.sqrt(mean((jnp.log(p) - jnp.log(g)) ** 2)),
        "delta1": mean(ratio < 1.25),
        "delta2": mean(ratio < 1.25**2),
        "delta3": mean(ratio < 1.25**3),
    }


# --- augment.synthesize ----------------------------------------------------------


def synthesize(
    key, image, depth, *, sigma=0.8, delta=(1.0, 2.5), trigger="log", direction="code", mode="soft"
):
    R, t = poses.sample_pose(key)
    res = warp(image, depth, R, t, mode=mode)
    return jnp.where(res.mask[..., None], res.image, image)


# --- data -----------------------------------------------------------------------


class Panorama(NamedTuple):
    image: Any
    depth: Any
    room: Any
    camera_id: Any
    meta: Any


def _box_depth(h, w, lo, hi):
    d = np.asarray(equirect.ray_directions(h, w), np.float64)
    lo, hi = np.asarray(lo), np.asarray(hi)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d > 0, hi / d, np.where(d < 0, lo / d, np.inf))
    return t.min(-1).astype(np.float32)


def make_panoramas(domain, *, n_rooms=1, cameras_per_room=4, h=32, w=64, seed=0):
    from jpanocal import demo

    scale = {"large": 2.5, "small": 0.45}.get(domain, 1.0)
    rng = np.random.default_rng(seed)
    out = []
    for room in range(n_rooms):
        half = rng.uniform([1.5, 1.2, 1.0], [2.5, 2.0, 1.4]) * scale
        for cam in range(cameras_per_room):
            c = rng.uniform(-0.4, 0.4, 3) * half
            depth = _box_depth(h, w, -half - c, half - c)
            image = np.asarray(demo.box_room_image(jnp.asarray(depth)))
            if domain == "low_light":
                image = image * 0.3
            out.append(
                Panorama(
                    image.astype(np.float32), depth, f"{domain}-{room}", cam, {"domain": domain}
                )
            )
    return out


def mini_model():
    """A 2-conv network with BatchNorm and a ReLU head: cheap to compile, so every
    method's step can be checked; the real ``tiny`` UNet covers the rest."""
    import flax.linen as nn

    class Mini(nn.Module):
        @nn.compact
        def __call__(self, x, train: bool = False):
            y = nn.relu(nn.Conv(4, (3, 3))(x))
            y = nn.BatchNorm(use_running_average=not train, momentum=0.9)(y)
            z = nn.relu(nn.Conv(4, (3, 3), strides=(2, 2))(y))
            z = nn.BatchNorm(use_running_average=not train, momentum=0.9)(z)
            z = jnp.repeat(jnp.repeat(z, 2, axis=1), 2, axis=2)
            out = nn.Conv(1, (1, 1), bias_init=nn.initializers.constant(2.0))(
                jnp.concatenate([y, z], -1)
            )
            return nn.relu(out[..., 0])

    model = Mini()
    return model


def install() -> list[str]:
    """Register stand-ins for whatever is missing; returns the names that were stubbed."""
    table = {
        "jpanocal.stretch": {"stretch_image": stretch_image, "stretch_depth": stretch_depth},
        "jpanocal.warp": {"warp": warp, "WarpResult": WarpResult},
        "jpanocal.losses": {
            "stretch_factors": stretch_factors,
            "stretch_loss": stretch_loss,
            "chamfer_loss": chamfer_loss,
            "normal_loss": normal_loss,
        },
        "jpanocal.metrics": {"depth_metrics": depth_metrics},
    }
    import jpanocal

    for name, attrs in table.items():
        if _missing(name):
            mod = types.ModuleType(name)
            mod.__dict__.update(attrs)
            sys.modules[name] = mod
            setattr(jpanocal, name.rsplit(".", 1)[1], mod)
            USED.append(name)
    aug = importlib.import_module("jpanocal.augment")
    if not hasattr(aug, "synthesize"):
        aug.synthesize = synthesize
        USED.append("jpanocal.augment.synthesize")
    if _missing("jpanocal.data.synthetic"):
        data = types.ModuleType("jpanocal.data")
        syn = types.ModuleType("jpanocal.data.synthetic")
        syn.make_panoramas = make_panoramas
        syn.DOMAINS = (
            "source",
            "dataset",
            "low_light",
            "white_balance",
            "gamma",
            "gaussian",
            "speckle",
            "salt_pepper",
            "large",
            "small",
            "rotation",
        )
        io = types.ModuleType("jpanocal.data.io")
        io.Panorama = Panorama
        data.synthetic, data.io = syn, io
        sys.modules.update(
            {"jpanocal.data": data, "jpanocal.data.synthetic": syn, "jpanocal.data.io": io}
        )
        jpanocal.data = data
        USED.append("jpanocal.data")
    return USED


def model_and_variables(h=32, w=64, seed=0):
    """The real ``tiny`` UNet preset and its initial variables."""
    from jpanocal.models import unet

    model = unet.create_model("tiny")
    variables = model.init(jax.random.key(seed), jnp.zeros((1, h, w, 3)), train=False)
    return model, jax.tree_util.tree_map(jnp.asarray, dict(variables))


# --- models.checkpoint (the unet branch's API, simplified) ------------------------


def _save_checkpoint(path, *, model, params, batch_stats, opt_state=None, step=0, extra=None):
    import json
    import shutil
    from pathlib import Path

    import orbax.checkpoint as ocp

    from jpanocal.models import unet

    path = Path(path).absolute()
    if path.exists():
        shutil.rmtree(path)
    path.mkdir(parents=True)
    leaves = jax.tree_util.tree_leaves(opt_state) if opt_state is not None else []
    tree = {
        "params": params,
        "batch_stats": batch_stats,
        "opt": {f"leaf{i:05d}": np.asarray(x) for i, x in enumerate(leaves)},
    }
    tree = jax.tree_util.tree_map(np.asarray, tree)
    with ocp.StandardCheckpointer() as ck:
        ck.save(path / "state", tree)
    manifest = {
        "config": unet.model_config(model),
        "step": int(step),
        "extra": extra or {},
        "n_opt": len(leaves) if opt_state is not None else None,
    }
    (path / "manifest.json").write_text(json.dumps(manifest, default=str))
    return path


def _restore_checkpoint(path, model=None, *, opt_state_like=None):
    import json
    from pathlib import Path

    import orbax.checkpoint as ocp

    path = Path(path).absolute()
    if not (path / "manifest.json").exists():
        raise ValueError(f"{path} is not a jpanocal checkpoint (no manifest.json)")
    manifest = json.loads((path / "manifest.json").read_text())
    with ocp.StandardCheckpointer() as ck:
        tree = ck.restore(path / "state")
    opt = None
    if manifest["n_opt"] is not None and opt_state_like is not None:
        leaves = [tree["opt"][f"leaf{i:05d}"] for i in range(manifest["n_opt"])]
        opt = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(opt_state_like), leaves)
    return {
        "params": tree["params"],
        "batch_stats": tree.get("batch_stats", {}),
        "opt_state": opt,
        "step": manifest["step"],
        "config": manifest["config"],
        "extra": manifest["extra"],
    }


def install_models() -> list[str]:
    """A stand-in for ``jpanocal.models.checkpoint`` if it has not landed yet."""
    if _missing("jpanocal.models.checkpoint"):
        import jpanocal.models as models

        ck = types.ModuleType("jpanocal.models.checkpoint")
        ck.save_checkpoint, ck.restore_checkpoint = _save_checkpoint, _restore_checkpoint
        sys.modules["jpanocal.models.checkpoint"] = ck
        models.checkpoint = ck
        USED.append("jpanocal.models.checkpoint")
    return USED
