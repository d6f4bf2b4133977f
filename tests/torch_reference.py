"""A compact torch re-implementation of the PyTorch original's geometric losses.

PyTorch3D has no wheel for this Python, so its operations that the original uses are
re-implemented here from their documented semantics:

* ``knn_points(p1, p2, K)``: exact squared distances, sorted ascending (brute force);
* ``estimate_pointcloud_normals(pcl, neighborhood_size, disambiguate_directions=True)``:
  neighbourhood covariance ``mean_j (x_j − μ)(x_j − μ)ᵀ``, ``torch.linalg.eigh``, the
  smallest eigenvector, flipped when fewer than K/2 of ``n · (x_j − p)`` are > 0;
* the original's one-way gated Chamfer and its point-to-plane normal loss.

Only torch is imported here, never jpanocal.
"""

from __future__ import annotations

import torch


def knn_points(p1: torch.Tensor, p2: torch.Tensor, K: int):
    """``(dists (n, K), idx (n, K))`` with ``dists = ‖p1_i − p2_j‖²``, nearest first."""
    d = ((p1[:, None, :] - p2[None, :, :]) ** 2).sum(-1)
    dists, idx = torch.topk(d, K, dim=1, largest=False, sorted=True)
    return dists, idx


def estimate_pointcloud_normals(pcl: torch.Tensor, neighborhood_size: int = 50) -> torch.Tensor:
    """Normals ``(n, 3)`` as PyTorch3D computes them (disambiguate_directions=True)."""
    centered = pcl - pcl.mean(0, keepdim=True)  # PyTorch3D undoes the global mean first
    _, idx = knn_points(centered, centered, neighborhood_size)
    knns = centered[idx]  # (n, K, 3)
    diff = knns - knns.mean(1, keepdim=True)
    cov = (diff[:, :, :, None] * diff[:, :, None, :]).mean(1)
    _, frames = torch.linalg.eigh(cov)
    n = frames[:, :, 0]
    proj = (n[:, None, :] * (knns - centered[:, None, :])).sum(-1)
    n_pos = (proj > 0).to(pcl.dtype).sum(1, keepdim=True)
    flip = (n_pos < 0.5 * neighborhood_size).to(pcl.dtype)
    return (1.0 - 2.0 * flip) * n


def chamfer_one_way(src, R, t, tgt, gate=0.5):
    """Every transformed source point to its nearest target; squared distances < gate, averaged."""
    moved = src @ R.T + t
    d, _ = knn_points(moved, tgt, 1)
    d = d[:, 0]
    return d[d < gate].mean()


def normal_loss(src, R, t, tgt, k=15, gate=0.5):
    """``|n_p · (q_j − p)|`` over the k nearest targets of the kept points, averaged."""
    moved = src @ R.T + t
    n = estimate_pointcloud_normals(moved, k)
    d, idx = knn_points(moved, tgt, k)
    q = tgt[idx]
    res = (n[:, None, :] * (q - moved[:, None, :])).sum(-1).abs()
    keep = d[:, 0] < gate
    return res[keep].mean()
