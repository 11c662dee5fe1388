"""Cubic Bézier paths as Blender lays them out, and the fills of closed loops (numpy only).

Blender's BEZIER spline stores a path as points with a left and a right handle: point j of
a path has ``co = P[3j]``, ``handle_right = P[3j+1]``, ``handle_left = P[3j-1]``. An open
path (sketch) of s segments has s + 1 points whose two outer handles, which no segment
uses, mirror the first/last inner handle; a closed one (icon) has s points, indices mod 3s.

An icon's fill is one bilinearly blended Coons patch per loop of 4 segments. Only numpy
is imported, so the scene layer can use this while the add-on registers (no torch yet).
"""
from __future__ import annotations

import numpy as np

__all__ = ["bezier_arrays", "from_bezier", "coons_patches", "COONS_GRID"]

COONS_GRID = 8  # quads per side of an icon's fill patch


def bezier_arrays(points: np.ndarray, closed: bool):
    """(co, handle_left, handle_right), each (n, n_bezier_points, 3), of control points (n, m, 3)."""
    if closed:
        co = points[:, 0::3]
        right = points[:, 1::3]
        left = np.roll(points[:, 2::3], 1, axis=1)      # point j's left handle is P[3j - 1]
        return co, left, right
    co = points[:, 0::3]
    right = np.concatenate([points[:, 1::3], 2 * co[:, -1:] - points[:, -2:-1]], 1)
    left = np.concatenate([2 * co[:, :1] - points[:, 1:2], points[:, 2::3]], 1)
    return co, left, right


def from_bezier(co: np.ndarray, left: np.ndarray, right: np.ndarray, closed: bool) -> np.ndarray:
    """Control points (n, m, 3) of Blender's (co, handle_left, handle_right) arrays: the
    inverse of ``bezier_arrays`` (the outer handles of an open path are dropped)."""
    n, k = co.shape[:2]
    segs = k if closed else k - 1
    out = np.empty((n, 3 * segs + (0 if closed else 1), 3), dtype=co.dtype)
    out[:, 0::3] = co[:, :segs + (0 if closed else 1)]
    out[:, 1::3] = right[:, :segs]
    out[:, 2::3] = np.roll(left, -1, axis=1)[:, :segs] if closed else left[:, 1:]
    return out


def _cubic(ctrl: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Cubics ``ctrl (..., 4, 3)`` at ``t (K,)`` -> (..., K, 3)."""
    s = 1.0 - t
    w = np.stack([s ** 3, 3 * s * s * t, 3 * s * t * t, t ** 3], -1)  # (K, 4)
    return np.einsum("kj,...jd->...kd", w, ctrl)


def coons_patches(points: np.ndarray, grid: int = COONS_GRID) -> tuple[np.ndarray, np.ndarray]:
    """Bilinearly blended Coons patches of closed 4-segment paths ``(n, 12, 3)``.

    Boundaries: bottom = segment 0 (u), right = segment 1 (v), top = segment 2 reversed,
    left = segment 3 reversed. Returns vertices ``(n, (grid+1)^2, 3)`` and quads
    ``(n * grid^2, 4)`` (indices into the flattened vertices, counter-clockwise in (u, v)).
    """
    n, m, _ = points.shape
    if m != 12:
        raise ValueError(f"Coons fills need closed paths of 4 cubic segments (12 points), got {m}")
    loop = np.concatenate([points, points[:, :1]], 1)
    segs = np.stack([loop[:, 3 * j:3 * j + 4] for j in range(4)], 1)     # (n, 4, 4, 3)
    t = np.linspace(0.0, 1.0, grid + 1)
    bottom, right = _cubic(segs[:, 0], t), _cubic(segs[:, 1], t)
    top, left = _cubic(segs[:, 2], t)[:, ::-1], _cubic(segs[:, 3], t)[:, ::-1]
    u, v = t[None, :, None, None], t[None, None, :, None]                  # index [i=u, j=v]
    p00, p10 = bottom[:, None, None, 0], bottom[:, None, None, -1]
    p01, p11 = top[:, None, None, 0], top[:, None, None, -1]
    surface = ((1 - v) * bottom[:, :, None] + v * top[:, :, None]
               + (1 - u) * left[:, None, :] + u * right[:, None, :]
               - ((1 - u) * (1 - v) * p00 + u * (1 - v) * p10 + (1 - u) * v * p01 + u * v * p11))
    verts = surface.reshape(n, (grid + 1) ** 2, 3)                         # vertex i*(g+1)+j
    i, j = np.meshgrid(np.arange(grid), np.arange(grid), indexing="ij")
    a = (i * (grid + 1) + j).ravel()
    quad = np.stack([a, a + grid + 1, a + grid + 2, a + 1], 1)             # (u,v)->(u+1,v)->...
    quads = (quad[None] + (np.arange(n) * (grid + 1) ** 2)[:, None, None]).reshape(-1, 4)
    return verts, quads
