"""A torch twin of one calibration step, written the way the PyTorch original runs it.

The original's step (method ``ours-original``: its objective exactly, no scale freeze,
no re-level) on a batch of panoramas, in torch, for two uses (issue 19, part 3):

* a **numerics reference**: :func:`batch_loss` takes the same weights, images, poses,
  warped views and stretch factors as jpanocal's step and returns the loss and each
  term per panorama; ``tests/test_torch_twin.py`` checks the terms and the parameter
  gradients against :func:`jpanocal.calibrate.step.batch_loss`;
* a **speed reference**: :class:`TwinStep` runs a whole step (the augmentation A(I, D̂)
  of the flagged panoramas with the current network, the forward pass, the warped views,
  the three losses with their neighbour searches, backward and the Adam update), timed
  by ``experiments/bench_calibrate.py --torch``.

What is the original's (DESIGN.md §4): per-panorama Python loops over the losses, each
panorama's loss added as ``weight · term / B`` (effective weights 1, 2, 2 for stretch,
Chamfer and normal, jpanocal's ``weights="code"``); the stretch loss on triggered
panoramas only (``mean ln D̂`` outside (0.1, 0.9)), its targets the predictions of a
frozen copy of the network on ``S_img^k(I)``, un-stretched with ``S_dpt^{1/k}``; the
one-way Chamfer distance gated at 0.5 m²; the point-to-plane loss with PCA normals of
the 15 nearest neighbours (``torch.linalg.eigh``, PyTorch3D's sign rule); each geometric
term with its own random pose and warped view; BatchNorm in inference mode; Adam with
coupled L2 decay.

What replaces PyTorch3D: its ``knn_points`` becomes a kd-tree (pykdtree when installed,
else SciPy's ``cKDTree``, with jpanocal's tree settings) queried on detached float64
NumPy copies of the clouds; the squared distances are then recomputed in torch from the
gathered points, so gradients flow to both clouds as through ``knn_points``.

Where jpanocal fixes the original's flaws the twin follows jpanocal, so that both compute
the same function: invalid (≤ 0) depths are dropped from the clouds, empty means are 0
(the original's are NaN), the warp skips invalid sources and sets holes to 0, the
stretch uses pixel-centre angles and clamped rows (``parity=False``), normals are
centred on their point rather than on the cloud's mean (the same covariance, less
float32 cancellation).

``tests/torch_reference.py`` holds the brute-force references of the geometric losses
(the whole ``n × m`` distance matrix, unmasked clouds: 131k² distances do not fit at
256×512); the twin's geometric losses are their kd-tree counterparts on masked clouds,
and the test checks the two against each other. The network is
``tests/torch_unet_reference.py``'s :class:`TorchUNet`. Never imports jpanocal.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import torch
from torch_unet_reference import TorchUNet

__all__ = [
    "WEIGHTS",
    "TwinStep",
    "backproject",
    "batch_loss",
    "chamfer_loss",
    "kdtree_backend",
    "knn_indices",
    "loss_from_prediction",
    "normal_loss",
    "pca_normals",
    "predict",
    "rotation_z",
    "scene_scale",
    "stretch_depth",
    "stretch_factors",
    "stretch_image",
    "stretch_loss",
    "synthesize",
    "warp_soft",
]

#: The original code's effective weights (jpanocal's ``LossConfig(weights="code")``).
WEIGHTS = {"stretch": 1.0, "chamfer": 2.0, "normal": 2.0}
LOG_THRESHOLDS = (0.1, 0.9)
SIGMA = 0.8
GATE = 0.5
NORMAL_K = 15
_LEAFSIZE = 16  # jpanocal.neighbors' tree settings, so both sides search alike


# ----------------------------------------------------------------------------- frame


def _rays(h: int, w: int, dtype=torch.float32) -> torch.Tensor:
    """Unit rays ``(h, w, 3)`` of the pixel centres (DESIGN.md §3's frame)."""
    rows = torch.arange(h, dtype=dtype)
    cols = torch.arange(w, dtype=dtype)
    e = math.pi / 2 - math.pi * (rows + 0.5) / h
    a = math.pi - 2 * math.pi * (cols + 0.5) / w
    ce, se = torch.cos(e)[:, None], torch.sin(e)[:, None]
    ca, sa = torch.cos(a)[None, :], torch.sin(a)[None, :]
    return torch.stack([ce * ca, ce * sa, se.expand(h, w)], dim=-1)


def _valid(depth: torch.Tensor):
    ok = torch.isfinite(depth) & (depth > 0)
    return torch.where(ok, depth, torch.zeros_like(depth)), ok


def backproject(depth: torch.Tensor):
    """``B(D)``: points ``(h·w, 3)`` and their validity ``(h·w,)``."""
    h, w = depth.shape
    d, ok = _valid(depth)
    return (d[..., None] * _rays(h, w, depth.dtype)).reshape(h * w, 3), ok.reshape(h * w)


def _project(p: torch.Tensor, h: int, w: int):
    """Points ``(n, 3)`` to continuous ``(row, col)`` (pixel centres at integers) and range."""
    horizontal = torch.sqrt(p[:, 0] ** 2 + p[:, 1] ** 2)
    elevation = torch.atan2(p[:, 2], horizontal)
    azimuth = torch.atan2(p[:, 1], p[:, 0])
    row = (math.pi / 2 - elevation) * h / math.pi - 0.5
    col = torch.remainder((math.pi - azimuth) * w / (2 * math.pi) - 0.5, w)
    return row, col, torch.sqrt((p * p).sum(-1))


def rotation_z(yaw: float, dtype=torch.float32) -> torch.Tensor:
    c, s = math.cos(yaw), math.sin(yaw)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=dtype)


def sample_pose(rng: np.random.Generator, dtype=torch.float32):
    """The paper's random pose: yaw ~ U[0, 2π), ``t ~ U[−0.5, 0.5]³`` m; ``p ↦ p Rᵀ + t``."""
    t = torch.tensor(rng.uniform(-0.5, 0.5, 3), dtype=dtype)
    return rotation_z(float(rng.uniform(0.0, 2 * math.pi)), dtype), t


# ----------------------------------------------------------------------------- warp


@torch.no_grad()
def warp_soft(image: torch.Tensor, depth: torch.Tensor, R: torch.Tensor, t: torch.Tensor):
    """The original's forward bilinear splat W(I, D; R, t): ``(image (h, w, C), mask (h, w))``.

    Each valid source pixel splats to the 4 pixels at floor/floor + 1 of its projection,
    weight bilinear (corners below 1e-3 dropped) × ``exp(−2 d / 20)``; no wrap at the
    seam, no z-buffer; pixels with total weight ≤ 1e-3 are holes (0, mask False).
    """
    h, w, c = image.shape
    d, ok = _valid(depth)
    pts = (d[..., None] * _rays(h, w, depth.dtype)).reshape(h * w, 3) @ R.T + t
    row, col, rng = _project(pts, h, w)
    col = torch.where(col >= w - 0.5, col - w, col)
    r0, c0 = torch.floor(row), torch.floor(col)
    fr, fc = row - r0, col - c0
    r0, c0 = r0.long(), c0.long()
    acc = torch.zeros(h * w + 1, c + 2, dtype=image.dtype)
    vals = torch.cat(
        [image.reshape(h * w, c), rng[:, None], torch.ones(h * w, 1, dtype=image.dtype)], dim=1
    )
    depth_weight = torch.exp(-2.0 * d.reshape(-1) / 20.0)
    for dr, dc in ((0, 0), (0, 1), (1, 0), (1, 1)):
        rr, cc = r0 + dr, c0 + dc
        bil = (fr if dr else 1 - fr) * (fc if dc else 1 - fc)
        inside = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
        keep = inside & ok.reshape(-1) & (bil >= 1e-3)
        weight = torch.where(keep, bil * depth_weight, torch.zeros_like(bil))
        idx = torch.where(inside, rr * w + cc, torch.full_like(rr, h * w))
        acc.index_add_(0, idx, weight[:, None] * vals)
    acc = acc[:-1]
    total = acc[:, -1]
    mask = total > 1e-3
    avg = acc[:, :c] / torch.where(mask, total, torch.ones_like(total))[:, None]
    avg = torch.where(mask[:, None], avg, torch.zeros_like(avg))
    return avg.reshape(h, w, c), mask.reshape(h, w)


# ----------------------------------------------------------------------------- stretch


def _colatitude(h: int, dtype) -> torch.Tensor:
    return math.pi * (torch.arange(h, dtype=dtype) + 0.5) / h


def _source_rows(h: int, k: float, dtype) -> torch.Tensor:
    out = _colatitude(h, dtype)
    inp = torch.atan2(torch.sin(out) / k, torch.cos(out))
    return (inp * h / math.pi - 0.5).clamp(0.0, h - 1.0)


def _lerp_rows(x: torch.Tensor, row: torch.Tensor) -> torch.Tensor:
    h = x.shape[0]
    r0f = torch.floor(row)
    f = (row - r0f).reshape((h,) + (1,) * (x.ndim - 1))
    r0 = r0f.long()
    r1 = torch.clamp(r0 + 1, max=h - 1)
    return x[r0] * (1.0 - f) + x[r1] * f


def stretch_image(image: torch.Tensor, k: float) -> torch.Tensor:
    """S_img^k (Eq. 2) of an ``(h, w, C)`` panorama: a per-column vertical resample."""
    return _lerp_rows(image, _source_rows(image.shape[0], k, image.dtype))


def stretch_depth(depth: torch.Tensor, k: float) -> torch.Tensor:
    """S_dpt^k (Eq. 3): resampled range × ``1/sqrt(sin²θ'/k² + cos²θ')``, invalid never blended."""
    h = depth.shape[0]
    d, ok = _valid(depth)
    rows = _source_rows(h, k, depth.dtype)
    num = _lerp_rows(d, rows)
    den = _lerp_rows(ok.to(depth.dtype), rows)
    good = den > 0.5
    colat = _colatitude(h, depth.dtype)
    factor = 1.0 / torch.sqrt(torch.sin(colat) ** 2 / (k * k) + torch.cos(colat) ** 2)
    value = num / torch.where(good, den, torch.ones_like(den)) * factor[:, None]
    return torch.where(good, value, torch.zeros_like(value))


def scene_scale(depth: torch.Tensor, thresholds=LOG_THRESHOLDS) -> tuple[bool, bool]:
    """``(large, small)``: ``mean ln D̂`` over the valid pixels above / below the thresholds."""
    d, ok = _valid(depth.detach())
    if not bool(ok.any()):
        return False, False
    m = float(torch.log(d[ok]).mean())
    return m > thresholds[1], m < thresholds[0]


def stretch_factors(depth: torch.Tensor, thresholds=LOG_THRESHOLDS, sigma=SIGMA):
    """The stretch loss's ``ks``: ``(σ, σ²)`` for a large scene, ``(1/σ, 1/σ²)`` for a small
    one, ``()`` (the loss is off) otherwise."""
    large, small = scene_scale(depth, thresholds)
    if large:
        return (sigma, sigma**2)
    if small:
        return (1 / sigma, 1 / sigma**2)
    return ()


@torch.no_grad()
def synthesize(image, depth, rng: np.random.Generator, thresholds=LOG_THRESHOLDS, sigma=SIGMA):
    """The original's augmentation A(I, D̂) (Eq. 7, code direction): a large scene stretched
    by k ~ U[σ⁻³, σ⁻⁴], a small one by k ~ U[σ⁴, σ³], a medium one warped to a random pose."""
    large, small = scene_scale(depth, thresholds)
    if large:
        return stretch_image(image, float(rng.uniform(sigma**-3, sigma**-4)))
    if small:
        return stretch_image(image, float(rng.uniform(sigma**4, sigma**3)))
    R, t = sample_pose(rng, image.dtype)
    return warp_soft(image, depth, R, t)[0]


# ----------------------------------------------------------------------------- search


def kdtree_backend() -> str:
    """``"pykdtree"`` when it is installed, else ``"scipy"`` (jpanocal's default choice)."""
    try:
        import pykdtree.kdtree  # noqa: F401
    except ImportError:
        return "scipy"
    return "pykdtree"


def knn_indices(query: torch.Tensor, ref: torch.Tensor, k: int, tree: str | None = None):
    """Indices ``(n, k)`` (int64) of the ``k`` nearest ``ref`` points of each query point,
    nearest first, from a kd-tree on detached float64 copies (PyTorch3D's ``knn_points``
    without its distances); requires ``k ≤ len(ref)``."""
    q = query.detach().to(torch.float64).numpy()
    r = ref.detach().to(torch.float64).numpy()
    if (tree or kdtree_backend()) == "pykdtree":
        from pykdtree.kdtree import KDTree

        _, j = KDTree(r, leafsize=_LEAFSIZE).query(q, k=k, sqr_dists=True)
    else:
        from scipy.spatial import cKDTree

        tree_ = cKDTree(r, leafsize=_LEAFSIZE, balanced_tree=False, compact_nodes=False)
        _, j = tree_.query(q, k=k, workers=-1)
    return torch.from_numpy(np.asarray(j, np.int64).reshape(len(q), k))


# ----------------------------------------------------------------------------- losses


def _zero(x: torch.Tensor) -> torch.Tensor:
    # An empty gated mean: 0 with a zero gradient (the original's is NaN).
    return x.sum() * 0.0


def stretch_loss(pred: torch.Tensor, ref_preds: torch.Tensor, ks) -> torch.Tensor:
    """Eq. 4 for one panorama: per k the RMSE of ``D̂`` against ``S_dpt^{1/k}(ref_k)`` over
    the pixels valid in both, averaged over k. ``ref_preds (K, h, w)`` are the frozen
    network's predictions on ``S_img^k(I)`` (no gradient)."""
    d, ok = _valid(pred)
    rmses = []
    for r, k in zip(ref_preds, ks, strict=True):
        target, t_ok = _valid(stretch_depth(r.detach(), 1.0 / k))
        keep = ok & t_ok
        if not bool(keep.any()):
            rmses.append(_zero(pred))
            continue
        rmses.append(torch.sqrt(((d - target)[keep] ** 2).mean()))
    return torch.stack(rmses).mean()


def chamfer_loss(src, R, t, tgt, *, gate=GATE, tree=None) -> torch.Tensor:
    """One-way Chamfer (Eq. 5) of the valid clouds ``src (n, 3)``, ``tgt (m, 3)``: every
    ``src @ Rᵀ + t`` to its nearest target, squared distances ``< gate`` averaged."""
    if len(src) == 0 or len(tgt) == 0:
        return _zero(src) + _zero(tgt)
    moved = src @ R.T + t
    idx = knn_indices(moved, tgt, 1, tree)[:, 0]
    d = ((tgt[idx] - moved) ** 2).sum(-1)
    keep = d < gate
    if not bool(keep.any()):
        return _zero(d)
    return d[keep].mean()


def pca_normals(points: torch.Tensor, k: int = NORMAL_K, tree=None) -> torch.Tensor:
    """PyTorch3D's ``estimate_pointcloud_normals(points, k)`` with a kd-tree search: the
    smallest eigenvector of the covariance of the ``k`` nearest neighbours (the point
    included), flipped when fewer than k/2 neighbours lie on its positive side."""
    kk = min(k, len(points))
    idx = knn_indices(points, points, kk, tree)
    rel = points[idx] - points[:, None, :]  # centred on the point: same covariance
    diff = rel - rel.mean(1, keepdim=True)
    cov = diff.transpose(1, 2) @ diff / kk
    _, frames = torch.linalg.eigh(cov)
    n = frames[:, :, 0]
    n_pos = ((n.detach()[:, None, :] * rel).sum(-1) > 0).sum(1)
    return torch.where((n_pos < 0.5 * k)[:, None], -n, n)


def normal_loss(src, R, t, tgt, *, k=NORMAL_K, gate=GATE, tree=None) -> torch.Tensor:
    """Point-to-plane loss (Eq. 6) of the valid clouds: ``|n_p · (q_j − p)|`` over the ``k``
    nearest targets ``q_j`` of each moved source point ``p`` whose nearest one is within
    the gate, averaged; ``n_p`` from :func:`pca_normals` of the moved cloud."""
    if len(src) == 0 or len(tgt) == 0:
        return _zero(src) + _zero(tgt)
    moved = src @ R.T + t
    nrm = pca_normals(moved, k, tree)
    idx = knn_indices(moved, tgt, min(k, len(tgt)), tree)
    diff = tgt[idx] - moved[:, None, :]
    keep = (diff[:, 0] ** 2).sum(-1) < gate
    if not bool(keep.any()):
        return _zero(diff)
    return (nrm[:, None, :] * diff).sum(-1).abs()[keep].mean()


# ----------------------------------------------------------------------------- the step


def predict(model: torch.nn.Module, images: torch.Tensor, channels_last: bool = False):
    """``(N, h, w, 3)`` NHWC images → ``(N, h, w)`` depth (inference-mode BN)."""
    x = images.permute(0, 3, 1, 2)  # NHWC memory: already channels_last
    return model(x if channels_last else x.contiguous())[:, 0]


def batch_loss(model, ref_model, images, *, warped, ks, channels_last=False, **kw):
    """The original's loss of a batch and each term per panorama.

    ``images (B, h, w, 3)``; ``warped = {"chamfer": (R, t, image, mask), "normal": ...}``
    with per-panorama stacks ``R (B, 3, 3)``, ``t (B, 3)``, the warped views
    ``image (B, h, w, 3)`` and their splat masks ``mask (B, h, w)``; ``ks``: per panorama
    the stretch factors (``()`` when the stretch loss is off). Returns ``(loss, terms)``
    with ``terms[name]`` a ``(B,)`` tensor; the loss is the mean over the valid panoramas
    (``valid``, default all) of ``Σ weights[name] · terms[name]``. Keywords as
    :func:`loss_from_prediction`.
    """
    pred = predict(model, images, channels_last)
    return loss_from_prediction(
        model, ref_model, images, pred, warped=warped, ks=ks, channels_last=channels_last, **kw
    )


def loss_from_prediction(
    model,
    ref_model,
    images,
    pred,
    *,
    warped,
    ks,
    valid=None,
    weights=WEIGHTS,
    gate=GATE,
    k=NORMAL_K,
    tree=None,
    channels_last=False,
):
    """:func:`batch_loss` given the network's prediction ``pred (B, h, w)`` on ``images``."""
    b = images.shape[0]
    valid = [True] * b if valid is None else [bool(v) for v in valid]
    # One batched pass per term on its warped views, gradient on (the network learns
    # from both clouds).
    warp_pred = {name: predict(model, w[2], channels_last) for name, w in warped.items()}
    # The frozen copy on the stretched views of the triggered panoramas, in one pass.
    jobs = [(i, kk) for i in range(b) if valid[i] for kk in ks[i]]
    ref = {}
    if jobs:
        with torch.no_grad():
            st = torch.stack([stretch_image(images[i], kk) for i, kk in jobs])
            out = predict(ref_model, st, channels_last)
        for (i, _), r in zip(jobs, out, strict=True):
            ref.setdefault(i, []).append(r)
    terms = {name: [] for name in WEIGHTS}
    total = _zero(pred)
    for i in range(b):  # the original's per-panorama loop
        if not valid[i]:
            for name in WEIGHTS:
                terms[name].append(_zero(pred))
            continue
        s = stretch_loss(pred[i], torch.stack(ref[i]), ks[i]) if ks[i] else _zero(pred)
        src, src_ok = backproject(pred[i])
        geo = {}
        for name, fn in (("chamfer", chamfer_loss), ("normal", normal_loss)):
            R, t, _, mask = (x[i] for x in warped[name])
            tgt, tgt_ok = backproject(warp_pred[name][i])
            kw = dict(gate=gate, tree=tree, **({"k": k} if name == "normal" else {}))
            geo[name] = fn(src[src_ok], R, t, tgt[tgt_ok & mask.reshape(-1)], **kw)
        vals = {"stretch": s, **geo}
        for name in WEIGHTS:
            terms[name].append(vals[name])
            total = total + weights[name] * vals[name]
    loss = total / max(sum(valid), 1)
    return loss, {name: torch.stack(v) for name, v in terms.items()}


class TwinStep:
    """One calibration step of the original in torch: ``step(images, aug)`` → metrics.

    ``model`` is trained (all parameters, BN in inference mode) by Adam with coupled L2
    decay (``lr``, ``weight_decay``); a deep copy, frozen, is the stretch loss's reference
    network. ``images`` is an ``(B, h, w, 3)`` float32 NHWC tensor; ``aug (B,)`` flags the
    panoramas replaced by A(I, D̂) with the current network before the step (offline
    mode's augmented copies). Random poses and stretch factors come from ``seed``.
    """

    def __init__(
        self,
        model: TorchUNet,
        *,
        lr=1e-5,
        weight_decay=1e-4,
        thresholds=LOG_THRESHOLDS,
        tree=None,
        channels_last=True,
        seed=0,
    ):
        self.channels_last = channels_last
        fmt = torch.channels_last if channels_last else torch.contiguous_format
        self.model = model.eval().to(memory_format=fmt)
        self.ref_model = copy.deepcopy(self.model).eval()
        for p in self.ref_model.parameters():
            p.requires_grad_(False)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=lr, weight_decay=weight_decay)
        self.thresholds = thresholds
        self.tree = tree or kdtree_backend()
        self.rng = np.random.default_rng(seed)

    def _warped(self, images, pred):
        out = {}
        for name in ("chamfer", "normal"):  # each term draws its own pose
            poses = [sample_pose(self.rng) for _ in range(len(images))]
            views = [
                warp_soft(im, d, R, t) for im, d, (R, t) in zip(images, pred, poses, strict=True)
            ]
            out[name] = (
                torch.stack([R for R, _ in poses]),
                torch.stack([t for _, t in poses]),
                torch.stack([v[0] for v in views]),
                torch.stack([v[1] for v in views]),
            )
        return out

    def step(self, images: torch.Tensor, aug=None) -> dict:
        b = images.shape[0]
        aug = [False] * b if aug is None else [bool(a) for a in aug]
        if any(aug):
            with torch.no_grad():
                which = [i for i in range(b) if aug[i]]
                d0 = predict(self.model, images[which], self.channels_last)
                synth = [
                    synthesize(images[i], d, self.rng, self.thresholds)
                    for i, d in zip(which, d0, strict=True)
                ]
            images = images.clone()
            images[which] = torch.stack(synth)
        self.opt.zero_grad(set_to_none=True)
        pred = predict(self.model, images, self.channels_last)  # D̂, with gradient
        ks = [stretch_factors(d, self.thresholds) for d in pred.detach()]
        warped = self._warped(images, pred.detach())  # rendering is not differentiated
        loss, terms = loss_from_prediction(
            self.model,
            self.ref_model,
            images,
            pred,
            warped=warped,
            ks=ks,
            tree=self.tree,
            channels_last=self.channels_last,
        )
        loss.backward()
        self.opt.step()
        out = {name: float(v.detach().mean()) for name, v in terms.items()}
        out["loss"] = float(loss.detach())
        out["stretch_on"] = sum(bool(kk) for kk in ks)
        return out
