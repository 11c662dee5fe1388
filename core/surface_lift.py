"""Strokes lifted just off the surface they lie on, so each view sees them whole or not at all.

The image losses see only projections, so a trained stroke that follows a feature of the
surface lies *on* it, a little above here and a little under there. Ray casting then hides
the parts under the surface from every view, and the stroke is drawn as dashes. Lifting
each sample that lies within ``band`` of the surface to ``lift`` above it (along the
surface normal) leaves only real occlusion: a lifted stroke is hidden exactly where some
other part of the object stands between it and the eye.

The samples are linear in the control points (``S = B P``, B the Bernstein basis at the
sample parameters), so the control points move by the least-squares solution of the wanted
sample displacements; a few rounds settle the curve. The surface is a dense area-uniform
sample of it with the normals of the faces sampled; the signed distance of a point is its
offset from the nearest sample along that sample's normal (exact on a flat face).
"""
from __future__ import annotations

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree

from .paths import VectorArt

__all__ = ["SurfaceSample", "lift_off_surface", "LIFT", "BAND"]

# How far above the surface lifted samples lie and how far off it a sample still counts as
# lying on it (normalised units, object radius 1). LIFT is ~1.3 px in a 256 px test view:
# well under a stroke's width, and 2.5x the tolerance of exact ray visibility (0.004).
LIFT = 0.01
BAND = 0.05


class SurfaceSample:
    """``n`` area-uniform points of a mesh and the normals of their faces, for nearest
    queries. ``signed_distance(points)`` -> ``(distance (N,), normal (N, 3))``."""

    def __init__(self, mesh: trimesh.Trimesh, n: int = 100_000, seed: int = 0):
        points, faces = trimesh.sample.sample_surface(mesh, n, seed=seed)
        self.points = np.asarray(points, dtype=np.float64)
        self.normals = np.asarray(mesh.face_normals[faces], dtype=np.float64)
        self.tree = cKDTree(self.points)

    def signed_distance(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        _, idx = self.tree.query(points)
        normal = self.normals[idx]
        return np.einsum("ij,ij->i", points - self.points[idx], normal), normal


def _basis(art: VectorArt, k: int) -> np.ndarray:
    """``(k, m)`` matrix mapping a path's ``m`` control points to ``art.sample(k)``."""
    m = art.points.shape[1]
    unit = torch.zeros((m, m, 3), dtype=torch.float64)
    unit[torch.arange(m), torch.arange(m), 0] = 1.0
    return VectorArt(unit, art.style, stroke_width=art.stroke_width).sample(k)[..., 0].T.numpy()


def lift_off_surface(art: VectorArt, surface: SurfaceSample, lift: float = LIFT, band: float = BAND,
                     k: int = 64, rounds: int = 3) -> VectorArt:
    """``art`` with every sample lying within ``band`` of ``surface`` (either side) moved to
    ``lift`` above it; samples farther off (floating strokes, and those genuinely inside)
    stay where they are. Colours and width are kept."""
    if not (0.0 <= lift <= band):
        raise ValueError(f"need 0 <= lift <= band, got lift={lift}, band={band}")
    points = art.points.detach().cpu().double().numpy().copy()
    basis = _basis(art, k)
    solve = np.linalg.pinv(basis)
    for _ in range(rounds):
        samples = np.einsum("km,nmd->nkd", basis, points).reshape(-1, 3)
        distance, normal = surface.signed_distance(samples)
        push = np.where((distance > -band) & (distance < lift), lift - distance, 0.0)
        if not push.any():
            break
        wanted = (push[:, None] * normal).reshape(len(points), k, 3)
        points += np.einsum("mk,nkd->nmd", solve, wanted)
    lifted = torch.as_tensor(points, dtype=art.points.dtype)
    return VectorArt(lifted, art.style, art.colors.detach().cpu(), art.stroke_width)
