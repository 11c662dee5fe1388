"""Occluders for the ray-cast fast path: rays from the eye to each sample against one BVH,
built from the guidance mesh (exact) or from a splat's Gaussians (a proxy mesh of their cores)."""
from __future__ import annotations

import math

import numpy as np
import torch

from ..gaussians.surface_gaussians import (NEIGHBOURS, ROUND_RATIO, THINNESS, flattened_axes, is_round,
                                          surface_normals)

__all__ = ["RayOccluder"]


def _icosahedron() -> tuple[np.ndarray, np.ndarray]:
    g = (1.0 + 5.0 ** 0.5) / 2.0
    v = np.array([[-1, g, 0], [1, g, 0], [-1, -g, 0], [1, -g, 0], [0, -1, g], [0, 1, g],
                  [0, -1, -g], [0, 1, -g], [g, 0, -1], [g, 0, 1], [-g, 0, -1], [-g, 0, 1]], float)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
                  [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
                  [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]])
    # Unit circumradius scaled by 1.1: the faces (inradius 0.79) and vertices straddle the
    # ellipsoid, so the proxy is neither systematically inside nor outside it.
    return 1.1 * v / np.linalg.norm(v, axis=1, keepdims=True), f


def _gaussian_arrays(gaussians):
    """means, scales, rotation matrices and opacities of a ``Gaussians`` or its ``to_numpy`` dict."""
    def get(name):
        v = gaussians[name] if isinstance(gaussians, dict) else getattr(gaussians, name)
        return np.asarray(v.detach().cpu() if torch.is_tensor(v) else v, dtype=np.float64)

    means, log_scales, quats, logits = (get(k) for k in ("means", "log_scales", "quats", "opacity_logits"))
    n = len(means)
    if means.shape != (n, 3) or log_scales.shape != (n, 3) or quats.shape != (n, 4) or logits.shape != (n,):
        raise ValueError("gaussians need means (N,3), log_scales (N,3), quats (N,4), opacity_logits (N,)")
    from ..gaussians import quat_to_matrix

    rot = quat_to_matrix(torch.as_tensor(quats)).numpy()
    return means, np.exp(log_scales), rot, 1.0 / (1.0 + np.exp(-logits))


class RayOccluder:
    """Occlusion by rays from the eye to each sample against one embree BVH (built once).

    A sample is hidden when the first hit along the ray from the eye lies closer than the
    sample by more than ``tolerance`` (normalised units), which forgives strokes drawn a
    hair under the surface. Build it from the guidance mesh (exact) or, for a splat, from
    ``from_gaussians`` (a proxy mesh of the Gaussians' cores). Embree's
    occlusion query answers each ray (``MeshCaster.occluded``).

    ``exact`` says whether the mesh is the object itself (the guidance mesh: its verdict is
    authoritative, importance does not override it, as for mesh depth maps) or a proxy.
    """

    def __init__(self, mesh, tolerance: float = 0.004, exact: bool = True):
        from ..guidance.raycast import MeshCaster

        if not (tolerance >= 0.0 and np.isfinite(tolerance)):
            raise ValueError(f"tolerance must be >= 0, got {tolerance}")
        # a mesh is checked and its BVH built now, not on a move; a caster is taken as it is
        self.caster = mesh if isinstance(mesh, MeshCaster) else MeshCaster(mesh)
        self.tolerance = float(tolerance)
        self.exact = bool(exact)

    @classmethod
    def from_gaussians(cls, gaussians, level: float = 0.5, min_opacity: float = 0.25,
                       tolerance: float = 0.02, round_ratio: float = ROUND_RATIO,
                       neighbours: int = NEIGHBOURS, thinness: float = THINNESS) -> "RayOccluder":
        """Each Gaussian of opacity > ``min_opacity`` becomes a 20-face ellipsoid where its
        density falls to ``level`` x its peak (Mahalanobis radius sqrt(2 ln(1 / level)),
        1.18 sigma); all merged into one mesh. The union of the Gaussians' cores stands for
        the surface their overlapping footprints make opaque: sizing each by where its own
        alpha reaches 0.5 left gaps wherever captures mix opacities (README: how visibility
        is decided).

        Round Gaussians (smallest axis > ``round_ratio`` x largest) are flattened into
        discs on the surface their ``neighbours`` nearest means span, ``thinness`` x their
        radius thick (``core.gaussians.surface_gaussians``): as round ellipsoids they stand out of
        the surface, and rays to strokes just above it graze through them.
        """
        import trimesh

        means, scales, rot, opacity = _gaussian_arrays(gaussians)
        if not 0.0 < level < 1.0:
            raise ValueError(f"level must be in (0, 1), got {level}")
        keep = opacity > min_opacity
        if not keep.any():
            raise ValueError(f"no Gaussian has opacity above {min_opacity}: nothing can occlude")
        means, scales, rot = means[keep], scales[keep], rot[keep]
        axes = rot * (scales * math.sqrt(2.0 * math.log(1.0 / level)))[:, None, :]  # R diag(s r)
        round_ = is_round(scales, round_ratio)
        if round_.any() and len(means) >= 3:
            axes[round_] = flattened_axes(axes[round_], surface_normals(means, round_, neighbours),
                                          thinness)
        v, f = _icosahedron()
        verts = np.einsum("nij,vj->nvi", axes, v) + means[:, None]
        faces = f[None] + (np.arange(len(means)) * len(v))[:, None, None]
        mesh = trimesh.Trimesh(verts.reshape(-1, 3), faces.reshape(-1, 3), process=False)
        return cls(mesh, tolerance, exact=False)

    @property
    def mesh(self):
        return self.caster.mesh

    def visible(self, points, eye) -> np.ndarray:
        """``points (N, 3)``, ``eye (3,)`` (normalised space) -> ``(N,)`` bool: not occluded."""
        return ~self.caster.occluded(eye, points, self.tolerance)
