"""Round Gaussians flattened onto the surface their neighbours span.

A capture's round (near-isotropic) Gaussians stand out of the surface they sample by about
their radius, so near an occluding edge they blur it outwards, and a ray to a stroke just
above the surface grazes through the blobs of that surface itself. For occlusion (the
Blender driver's ray proxy, the depth maps that visibility reads) such Gaussians are
squashed into discs: the normal is the least-spread axis of the means of their nearest
neighbours, the in-plane extent is the Gaussian's covariance projected into that plane, the
thickness a small fraction of it. Flat Gaussians (smallest axis below ``round_ratio`` times
the largest) already are discs and stay as they are. Measured on Suzanne (README, splat
visibility): round Gaussians 0.910 -> 0.987 of samples with the ray proxy, 0.918 -> 0.978
with depth maps; flat discs unchanged.
"""
from __future__ import annotations

import numpy as np
import torch

from .gaussian_model import Gaussians, matrix_to_quat

__all__ = ["ROUND_RATIO", "NEIGHBOURS", "THINNESS", "is_round", "surface_normals",
           "flattened_axes", "flatten_round"]

ROUND_RATIO = 0.3
NEIGHBOURS = 16
THINNESS = 0.1


def is_round(scales: np.ndarray, round_ratio: float = ROUND_RATIO) -> np.ndarray:
    """(N,) bools: the smallest axis exceeds ``round_ratio`` x the largest."""
    return scales.min(1) > round_ratio * scales.max(1)


def surface_normals(means: np.ndarray, which: np.ndarray, neighbours: int = NEIGHBOURS) -> np.ndarray:
    """Unit normals (m, 3) at ``means[which]``: the least-spread axis of their nearest
    ``neighbours`` means (itself included)."""
    from scipy.spatial import cKDTree

    k = min(int(neighbours), len(means))
    _, idx = cKDTree(means).query(means[which], k=k)
    near = means[idx] - means[idx].mean(1, keepdims=True)
    _, vectors = np.linalg.eigh(np.einsum("mki,mkj->mij", near, near))
    return vectors[:, :, 0]  # eigh sorts ascending


def flattened_axes(axes: np.ndarray, normals: np.ndarray, thinness: float = THINNESS) -> np.ndarray:
    """Ellipsoid axes (m, 3, 3) (columns) squashed onto the planes with ``normals``: the
    covariance projected into the plane keeps its in-plane extent, the normal axis gets
    ``thinness`` x the largest one."""
    cov = axes @ axes.transpose(0, 2, 1)
    proj = np.eye(3)[None] - normals[:, :, None] * normals[:, None, :]
    extent, frame = np.linalg.eigh(proj @ cov @ proj)  # ascending: the normal comes first
    sd = np.sqrt(np.clip(extent, 0.0, None))
    sd[:, 0] = thinness * sd[:, 2]
    return frame * sd[:, None, :]


def flatten_round(g, round_ratio: float = ROUND_RATIO, neighbours: int = NEIGHBOURS,
                  thinness: float = THINNESS):
    """``Gaussians`` with the round ones flattened (see the module doc); ``g`` itself when
    none is round, else a detached copy. Means, opacities and colours are unchanged."""

    scales = g.scales().detach().double().cpu().numpy()
    which = is_round(scales, round_ratio)
    if not which.any() or g.n < 3:
        return g
    g = g.detach()
    means = g.means.double().cpu().numpy()
    axes = g.rotations().double().cpu().numpy()[which] * scales[which][:, None, :]
    new = flattened_axes(axes, surface_normals(means, which, neighbours), thinness)
    sigma = np.linalg.norm(new, axis=1)            # column norms
    frame = new / np.maximum(sigma, 1e-30)[:, None, :]
    frame[np.linalg.det(frame) < 0, :, 0] *= -1.0  # a proper rotation for the quaternion
    tensors = g.tensors()
    log_scales, quats = tensors["log_scales"].clone(), tensors["quats"].clone()
    rows = torch.as_tensor(np.flatnonzero(which), device=log_scales.device)
    log_scales[rows] = torch.as_tensor(np.log(np.maximum(sigma, 1e-30)), dtype=log_scales.dtype,
                                       device=log_scales.device)
    quats[rows] = torch.as_tensor(matrix_to_quat(frame), dtype=quats.dtype, device=quats.device)
    tensors.update(log_scales=log_scales, quats=quats)
    return Gaussians(**tensors)
