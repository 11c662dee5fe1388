"""Principal curvatures of a mesh at a chosen scale, and the gradient of a vertex field.

At each vertex the shape operator S (2 x 2, in the tangent plane of the vertex normal) is
the weighted least-squares map from neighbour offsets d to normal changes dn (S d ~ dn),
over the neighbours within two ``scale`` (Gaussian weights of that sigma) plus the 1-ring,
so a coarse mesh still has neighbours. Fitting over a ball is what makes it a curvature at
the drawing's scale: bumps much smaller than ``scale`` average out, where the 1-ring
estimate of a dense scan sees every one. Sign: convex is positive (a sphere of radius r
with outward normals has S = I / r).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.spatial import cKDTree

__all__ = ["Curvature", "principal_curvatures"]


@dataclass
class Curvature:
    """Per vertex: ``k_max >= k_min`` (V,), their unit directions ``d_max``, ``d_min`` (V, 3)
    and the ``normal`` (V, 3) they are measured against; ``gradient`` maps a vertex field to
    its (V, 3) gradient in the tangent planes, with the same neighbourhoods; ``scale`` the
    length it was measured at."""

    k_max: np.ndarray
    k_min: np.ndarray
    d_max: np.ndarray
    d_min: np.ndarray
    normal: np.ndarray
    scale: float
    _pairs: tuple
    _basis: np.ndarray
    _inverse: np.ndarray

    def gradient(self, values: np.ndarray) -> np.ndarray:
        i, j, w, a = self._pairs
        rhs = np.zeros((len(values), 2))
        np.add.at(rhs, i, (w * (values[j] - values[i]))[:, None] * a)
        g = np.einsum("vab,vb->va", self._inverse, rhs)
        return np.einsum("va,vak->vk", g, self._basis)


def _neighbour_pairs(mesh: trimesh.Trimesh, normal: np.ndarray, scale: float):
    """(i, j) both ways: vertices within 2 ``scale`` of each other, and mesh edges, whose
    normals do not face apart (the two sides of a thin part are not neighbours)."""
    near = cKDTree(mesh.vertices).query_pairs(2.0 * scale, output_type="ndarray")
    pairs = np.unique(np.sort(np.concatenate([near.reshape(-1, 2), mesh.edges_unique]), axis=1), axis=0)
    pairs = pairs[(normal[pairs[:, 0]] * normal[pairs[:, 1]]).sum(1) > 0.0]
    return np.concatenate([pairs[:, 0], pairs[:, 1]]), np.concatenate([pairs[:, 1], pairs[:, 0]])


def principal_curvatures(mesh: trimesh.Trimesh, scale: float) -> Curvature:
    """The principal curvatures of ``mesh`` at ``scale`` (a length in the mesh's units)."""
    if not scale > 0:
        raise ValueError(f"curvature scale must be positive, got {scale}")
    normal = np.asarray(mesh.vertex_normals, dtype=np.float64)
    i, j = _neighbour_pairs(mesh, normal, scale)
    # A tangent basis (u, v) per vertex.
    helper = np.where(np.abs(normal[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    u = np.cross(normal, helper)
    u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-12)  # unused vertices: no normal
    basis = np.stack([u, np.cross(normal, u)], 1)  # (V, 2, 3)
    d = mesh.vertices[j] - mesh.vertices[i]
    w = np.exp(-0.5 * (d * d).sum(1) / scale ** 2)
    a = np.einsum("pk,pak->pa", d, basis[i])
    b = np.einsum("pk,pak->pa", normal[j] - normal[i], basis[i])
    gram, cross = np.zeros((len(normal), 2, 2)), np.zeros((len(normal), 2, 2))
    np.add.at(gram, i, w[:, None, None] * a[:, :, None] * a[:, None, :])
    np.add.at(cross, i, w[:, None, None] * b[:, :, None] * a[:, None, :])
    # A vertex with too few neighbours for a fit (isolated) gets a tiny ridge, not a NaN.
    inverse = np.linalg.inv(gram + 1e-12 * np.eye(2) + 1e-9 * np.trace(gram, axis1=1, axis2=2)[:, None, None]
                            * np.eye(2))
    shape = cross @ inverse
    shape = 0.5 * (shape + np.swapaxes(shape, 1, 2))
    k, vec = np.linalg.eigh(shape)  # ascending
    directions = np.einsum("vac,vak->vck", vec, basis)  # columns of vec as world vectors
    return Curvature(k_max=k[:, 1], k_min=k[:, 0], d_max=directions[:, 1], d_min=directions[:, 0],
                     normal=normal, scale=float(scale), _pairs=(i, j, w, a), _basis=basis, _inverse=inverse)
