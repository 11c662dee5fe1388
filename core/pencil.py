"""Strokes as polylines for line-art tools (Grease Pencil): the pieces the SVG draws, sampled
densely enough that their projection stays within a pixel tolerance of the curve.

Grease Pencil strokes are polylines of points, where our strokes are cubic Béziers; a
polyline drawn from evenly spaced parameters either wastes points on straight spans or cuts
corners on tight bends. Each piece (``core.svg.visibility_pieces``: the same split as the
SVG export) is therefore subdivided where it needs it: a span is halved while the
projected midpoint of the curve lies farther than ``tolerance_px`` from the projected
chord. The points are 3D (the result's space), so the drawing stays a 3D object.
"""
from __future__ import annotations

import numpy as np

from .camera import Camera
from .paths import VectorArt
from .svg import visibility_pieces

__all__ = ["path_points", "piece_polylines", "PieceLine"]

_START = 4        # spans per cubic segment to begin with
_MAX_LEVELS = 10  # halvings of one span, at most (a 4096th of a segment)


def path_points(ctrl: np.ndarray, closed: bool, u: np.ndarray) -> np.ndarray:
    """Points ``(len(u), 3)`` of one path ``ctrl`` (``core.paths`` layout) at global
    parameters ``u`` in [0, n_segments] (segment j covers [j, j + 1])."""
    n_seg = len(ctrl) // 3 if closed else (len(ctrl) - 1) // 3
    ring = np.vstack([ctrl, ctrl[:1]]) if closed else ctrl
    j = np.clip(np.floor(u).astype(np.int64), 0, n_seg - 1)
    t = (u - j)[:, None]
    p = [ring[3 * j + i] for i in range(4)]
    s = 1.0 - t
    return s ** 3 * p[0] + 3 * s * s * t * p[1] + 3 * s * t * t * p[2] + t ** 3 * p[3]


def _chord_error(a: np.ndarray, b: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Distance of each point ``m`` from the segment ``a b`` (pixels, rows)."""
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", m - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300), 0, 1)
    return np.linalg.norm(m - (a + t[:, None] * ab), axis=1)


class PieceLine:
    """One drawn piece: path ``index``, whether it is ``shown`` (else hidden), its 3D
    ``points (m, 3)`` and their ``depth (m,)`` along the camera's viewing axis."""

    __slots__ = ("index", "shown", "points", "depth")

    def __init__(self, index: int, shown: bool, points: np.ndarray, depth: np.ndarray):
        self.index, self.shown, self.points, self.depth = index, shown, points, depth


def _sample_piece(ctrl, closed, u0, u1, camera: Camera, tolerance_px: float) -> np.ndarray:
    """Parameters in [u0, u1] whose projected polyline follows the projected curve."""
    u = np.linspace(u0, u1, max(2, int(np.ceil((u1 - u0) * _START)) + 1))
    for _ in range(_MAX_LEVELS):
        mid = 0.5 * (u[:-1] + u[1:])
        xy = camera.project(path_points(ctrl, closed, u))[0]
        xm = camera.project(path_points(ctrl, closed, mid))[0]
        bad = _chord_error(xy[:-1], xy[1:], xm) > tolerance_px
        if not bad.any():
            break
        u = np.sort(np.concatenate([u, mid[bad]]))
    return u


def piece_polylines(art: VectorArt, camera: Camera, visible=None,
                    tolerance_px: float = 0.5) -> list[PieceLine]:
    """The pieces of ``art`` the SVG export draws for ``visible`` (None, per path or per
    sample), as 3D polylines whose projection by ``camera`` stays within ``tolerance_px``
    of the projected curve."""
    if not (tolerance_px > 0 and np.isfinite(tolerance_px)):
        raise ValueError(f"tolerance_px must be positive, got {tolerance_px}")
    ctrl = art.points.detach().cpu().double().numpy()
    out = []
    for i, pieces in enumerate(visibility_pieces(visible, art)):
        for u0, u1, shown in pieces:
            if u1 <= u0:
                continue
            u = _sample_piece(ctrl[i], art.closed, u0, u1, camera, tolerance_px)
            pts = path_points(ctrl[i], art.closed, u)
            out.append(PieceLine(i, bool(shown), pts, camera.project(pts)[1]))
    return out
