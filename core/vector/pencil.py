"""Strokes as polylines for line-art tools (Grease Pencil): the pieces the SVG draws, sampled
densely enough that their projection stays within a pixel tolerance of the curve.

Grease Pencil strokes are polylines of points, where our strokes are cubic Béziers; a
polyline drawn from evenly spaced parameters either wastes points on straight spans or cuts
corners on tight bends. Each piece (``core.vector.svg.visibility_pieces``: the same split as the
SVG export) is therefore subdivided where it needs it: a span is halved while the
projected midpoint of the curve lies farther than ``tolerance_px`` from the projected
chord. The points are 3D (the result's space), so the drawing stays a 3D object.
"""
from __future__ import annotations

import numpy as np

from ..camera import Camera
from .paths import VectorArt
from .svg import visibility_pieces

__all__ = ["path_points", "piece_polylines", "PieceLine"]

_START = 4        # spans per cubic segment to begin with
_MAX_LEVELS = 10  # halvings of one span, at most (a 4096th of a segment)


def _points_at(ctrl: np.ndarray, closed: bool, path: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Points ``(N, 3)`` of paths ``ctrl[path]`` (``core.vector.paths`` layout, ``(n, m, 3)``) at global
    parameters ``u`` in [0, n_segments] (segment j covers [j, j + 1])."""
    n_seg = ctrl.shape[1] // 3 if closed else (ctrl.shape[1] - 1) // 3
    ring = np.concatenate([ctrl, ctrl[:, :1]], 1) if closed else ctrl
    j = np.clip(np.floor(u).astype(np.int64), 0, n_seg - 1)
    t = (u - j)[:, None]
    p = [ring[path, 3 * j + i] for i in range(4)]
    s = 1.0 - t
    return s ** 3 * p[0] + 3 * s * s * t * p[1] + 3 * s * t * t * p[2] + t ** 3 * p[3]


def path_points(ctrl: np.ndarray, closed: bool, u: np.ndarray) -> np.ndarray:
    """Points ``(len(u), 3)`` of one path ``ctrl (m, 3)`` at global parameters ``u``."""
    u = np.asarray(u, dtype=np.float64)
    return _points_at(np.asarray(ctrl)[None], closed, np.zeros(len(u), dtype=np.int64), u)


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


def _sample_pieces(ctrl, closed, path, u0, u1, camera: Camera, tolerance_px: float):
    """For all pieces at once (piece k: path ``path[k]`` over [u0[k], u1[k]]): the piece of
    each sample and its parameter, so that each piece's projected polyline follows its
    projected curve (spans halved where the curve's midpoint strays from the chord)."""
    counts = np.maximum(2, np.ceil((u1 - u0) * _START).astype(np.int64) + 1)
    piece = np.repeat(np.arange(len(path)), counts)
    rank = np.arange(len(piece)) - np.repeat(np.cumsum(counts) - counts, counts)
    u = u0[piece] + (u1 - u0)[piece] * rank / (counts[piece] - 1)
    for _ in range(_MAX_LEVELS):
        span = np.flatnonzero(piece[1:] == piece[:-1])  # sample i to i + 1 of one piece
        mid = 0.5 * (u[span] + u[span + 1])
        xy = camera.project(_points_at(ctrl, closed, path[piece], u))[0]
        xm = camera.project(_points_at(ctrl, closed, path[piece[span]], mid))[0]
        bad = _chord_error(xy[span], xy[span + 1], xm) > tolerance_px
        if not bad.any():
            break
        piece = np.concatenate([piece, piece[span[bad]]])
        u = np.concatenate([u, mid[bad]])
        order = np.lexsort((u, piece))
        piece, u = piece[order], u[order]
    return piece, u


def piece_polylines(art: VectorArt, camera: Camera, visible=None,
                    tolerance_px: float = 0.5) -> list[PieceLine]:
    """The pieces of ``art`` the SVG export draws for ``visible`` (None, per path or per
    sample), as 3D polylines whose projection by ``camera`` stays within ``tolerance_px``
    of the projected curve."""
    if not (tolerance_px > 0 and np.isfinite(tolerance_px)):
        raise ValueError(f"tolerance_px must be positive, got {tolerance_px}")
    ctrl = art.points.detach().cpu().double().numpy()
    drawn = [(i, u0, u1, bool(shown)) for i, pieces in enumerate(visibility_pieces(visible, art))
             for u0, u1, shown in pieces if u1 > u0]
    if not drawn:
        return []
    path, u0, u1, shown = (np.array(c) for c in zip(*drawn))
    piece, u = _sample_pieces(ctrl, art.closed, path, u0.astype(np.float64), u1.astype(np.float64),
                              camera, tolerance_px)
    points = _points_at(ctrl, art.closed, path[piece], u)
    depth = camera.project(points)[1]
    bounds = np.cumsum(np.bincount(piece, minlength=len(path)))[:-1]
    return [PieceLine(int(i), bool(v), p, d) for i, v, p, d in
            zip(path, shown, np.split(points, bounds), np.split(depth, bounds))]
