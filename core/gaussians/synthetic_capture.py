"""Capture-like splats made from a mesh, so that a sketch of a "capture" can be scored
against the exact lines of the mesh it came from (benchmarks and tests).

``capture_like`` covers the mesh with Gaussians (``core.gaussians.mesh_gaussians.from_mesh``) and adds
what trained captures carry: a texture (random grey per Gaussian, which a sketch must not
draw), Gaussians at several scales, small bumps on the surface (clusters of tiny
Gaussians standing off it, a sprinkle's size), floaters in the air around it, a ground
plane it stands on reaching well past it, and quaternions stored unnormalised.
"""
from __future__ import annotations

import math

import numpy as np
import torch
import trimesh

from .gaussian_model import SH_C0, Gaussians
from .mesh_gaussians import from_mesh

__all__ = ["capture_like"]


def _logit(p: np.ndarray) -> np.ndarray:
    return np.log(p / (1.0 - p))


def capture_like(mesh: trimesh.Trimesh, n: int = 20_000, seed: int = 0, bumps: int = 100,
                 floaters: int = 200, ground: bool = True) -> Gaussians:
    """Gaussians of ``mesh`` (its frame, Z up) as a capture holds them (the module doc):
    ``n`` on the surface, ``bumps`` bumps of 8 Gaussians, ``floaters`` floaters at least a
    fifth of the object's size from its surface, and with ``ground`` ``n // 2`` Gaussians on
    the plane under it, three times its footprint wide."""
    rng = np.random.default_rng(seed)
    d = from_mesh(mesh, n, generator=torch.Generator().manual_seed(seed)).to_numpy()
    d = {k: v.astype(np.float64) for k, v in d.items()}
    lo, hi = mesh.bounds
    size = float(np.linalg.norm(hi - lo))
    d["log_scales"][:, :2] += np.log(rng.uniform(0.6, 1.8, (n, 1)))  # several scales, flat as before
    d["sh_dc"] = (np.repeat(rng.uniform(0.1, 0.9, (n, 1)), 3, 1) - 0.5) / SH_C0
    parts = [d]

    def blobs(means, sigma, grey, opacity):
        m = len(means)
        return {"means": means, "log_scales": np.log(np.repeat(np.asarray(sigma, float).reshape(-1, 1), 3, 1)),
                "quats": rng.normal(size=(m, 4)), "opacity_logits": _logit(np.asarray(opacity, float)),
                "sh_dc": (np.repeat(np.asarray(grey, float).reshape(-1, 1), 3, 1) - 0.5) / SH_C0}

    if bumps:
        points, faces = trimesh.sample.sample_surface(mesh, bumps, seed=seed + 1)
        normals = mesh.face_normals[faces]
        offsets = rng.normal(scale=0.003 * size, size=(bumps, 8, 3)) + 0.004 * size * normals[:, None]
        parts.append(blobs((points[:, None] + offsets).reshape(-1, 3), np.full(8 * bumps, 0.003 * size),
                           rng.uniform(0.1, 0.9, 8 * bumps), np.full(8 * bumps, 0.9)))
    if floaters:
        from scipy.spatial import cKDTree

        surface = cKDTree(trimesh.sample.sample_surface(mesh, 20_000, seed=seed + 2)[0])
        centre, half = 0.5 * (lo + hi), 1.5 * (hi - lo)
        far = np.zeros((0, 3))
        while len(far) < floaters:
            trial = rng.uniform(centre - half, centre + half, (4 * floaters, 3))
            far = np.vstack([far, trial[surface.query(trial)[0] > 0.2 * size]])
        parts.append(blobs(far[:floaters], rng.uniform(0.005, 0.03, floaters) * size,
                           rng.uniform(0.0, 1.0, floaters), rng.uniform(0.3, 0.95, floaters)))
    if ground:
        m = n // 2
        span = 3.0 * (hi[:2] - lo[:2])
        mid = 0.5 * (lo[:2] + hi[:2])
        xy = mid + (rng.uniform(size=(m, 2)) - 0.5) * span
        sigma = 1.5 * math.sqrt(span.prod() / m)
        plane = blobs(np.c_[xy, np.full(m, lo[2])], np.full(m, sigma), rng.uniform(0.4, 0.6, m), np.full(m, 0.95))
        plane["log_scales"][:, 2] = math.log(0.05 * sigma)
        plane["quats"] = np.tile([1.0, 0.0, 0.0, 0.0], (m, 1))
        parts.append(plane)
    out = {k: np.concatenate([p[k] for p in parts]) for k in ("means", "log_scales", "quats",
                                                             "opacity_logits", "sh_dc")}
    out["quats"] *= rng.uniform(0.3, 3.0, (len(out["quats"]), 1))  # as raw trainers store them
    return Gaussians.from_numpy({k: v.astype(np.float32) for k, v in out.items()})
