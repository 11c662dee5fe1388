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
offset from the nearest sample along that sample's normal (exact on a flat face). A splat
has no faces: its Gaussians' centres are the sample and their normals (the least-spread
axis of their neighbours) are turned towards the views that see them
(``oriented_normals``).
"""
from __future__ import annotations

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree

from .paths import VectorArt

__all__ = ["SurfaceSample", "oriented_normals", "lift_off_surface", "LIFT", "BAND"]

# How far above the surface lifted samples lie and how far off it a sample still counts as
# lying on it (normalised units, object radius 1). LIFT is ~1.3 px in a 256 px test view:
# well under a stroke's width, and 2.5x the tolerance of exact ray visibility (0.004).
LIFT = 0.01
BAND = 0.05


class SurfaceSample:
    """Points of a surface and their outward unit normals, for nearest queries
    (``from_mesh``: an area-uniform sample of a mesh). ``signed_distance(points)`` ->
    ``(distance (N,), normal (N, 3))``, positive outside."""

    def __init__(self, points: np.ndarray, normals: np.ndarray):
        self.points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        self.normals = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
        if len(self.points) == 0 or self.normals.shape != self.points.shape:
            raise ValueError(f"need one normal per point, got {self.points.shape} and {self.normals.shape}")
        self.tree = cKDTree(self.points)

    @classmethod
    def from_mesh(cls, mesh: trimesh.Trimesh, n: int = 100_000, seed: int = 0) -> "SurfaceSample":
        """``n`` area-uniform points of ``mesh`` with the normals of the faces they lie on."""
        points, faces = trimesh.sample.sample_surface(mesh, n, seed=seed)
        return cls(points, mesh.face_normals[faces])

    def signed_distance(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        _, idx = self.tree.query(points)
        normal = self.normals[idx]
        return np.einsum("ij,ij->i", points - self.points[idx], normal), normal


def oriented_normals(points: np.ndarray, normals: np.ndarray, eyes: np.ndarray,
                     seen: np.ndarray, neighbours: int = 8) -> np.ndarray:
    """``normals (N, 3)`` of unknown sign, each turned towards the eyes ``(V, 3)`` that see
    its point (``seen (V, N)`` bool: a majority of those views). A point no view sees takes
    the side of its ``neighbours`` nearest seen points (inside folds and gaps); with none
    seen at all, every normal faces away from the points' bounding-box centre."""
    points, normals = np.asarray(points, dtype=np.float64), np.asarray(normals, dtype=np.float64)
    toward = np.einsum("nd,vnd->vn", normals, np.asarray(eyes, dtype=np.float64)[:, None] - points[None])
    votes = np.where(np.asarray(seen, dtype=bool), np.sign(toward), 0.0).sum(0)
    out = normals * np.where(votes < 0, -1.0, 1.0)[:, None]
    voted, unvoted = np.flatnonzero(votes != 0), np.flatnonzero(votes == 0)
    if len(unvoted) and len(voted):
        _, near = cKDTree(points[voted]).query(points[unvoted], k=min(neighbours, len(voted)))
        near = voted[np.asarray(near).reshape(len(unvoted), -1)]
        side = np.einsum("nd,nkd->n", normals[unvoted], out[near])
        out[unvoted] *= np.where(side < 0, -1.0, 1.0)[:, None]
    elif len(unvoted):
        centre = 0.5 * (points.min(0) + points.max(0))
        out *= np.where(np.einsum("nd,nd->n", normals, points - centre) < 0, -1.0, 1.0)[:, None]
    return out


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
