"""Stroke pieces that lie on the contour layer, hidden in that view.

A view-independent stroke on a fold or an eye ring is an inner line from most views and
the outline from a few: there the contour layer already draws it, heavier, and the stroke
would draw it twice. Per view, the samples of a visible stroke within ``radius_px`` of the
layer's paths are hidden like occluded ones, and runs too short to stand are merged into
their neighbours as the visibility verdicts are (``core.visibility``); a hidden run as
short as a crossing too, so a stroke that only crosses an outline keeps its piece whole.
Past the open end of a layer's path (where a fold's outline fades into the surface and the
stroke on that fold goes on as its inner line) a sample is hidden only where its line
touches the layer's round cap (``END_RADIUS``): hidden to the full radius, the stroke left a
white gap beside every such end (Suzanne's eye rings were a C where the eyeball's outline
ends).
"""
from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

from ..camera import Camera
from ..guidance.lines import _densify
from ..vector.paths import VectorArt
from .pieces import MIN_PIECE, VisibilityResult, merge_short_runs, screen_weights

__all__ = ["off_the_layer", "off_the_lines", "LAYER_RADIUS", "END_RADIUS"]

# Of the image side: a stroke whose centre lies within 3 px of the layer's ink reads as the
# same line; the layer's ink reaches about 1 px from its centre at 256 px (2.25 px wide).
# At 3 px from the centre (the ink's edge ignored) 17% of Suzanne's visible stroke ink
# still lay within 3 px of the layer's ink, at 4 px 12%.
LAYER_RADIUS = 4.0 / 256
# Of the image side: past a path's open end a stroke is hidden only this near its end point,
# where the stroke's ink (1.5 px wide at 256 px) meets the layer's round cap (2.25 px).
END_RADIUS = 2.0 / 256
_STEP_PX = 0.5  # spacing of the points taken along the layer's cubics


def _cubic_points(path) -> np.ndarray:
    """(N, 2) pixel points at most ``_STEP_PX`` apart along one layer path's cubics
    ``(m, 4, 2)``."""
    cubics = np.asarray(path, dtype=np.float64).reshape(-1, 4, 2)
    # The control polygon bounds the cubic's length: its steps are at most that long.
    counts = np.ceil(np.linalg.norm(np.diff(cubics, axis=1), axis=-1).sum(1) / _STEP_PX).astype(int) + 1
    points = []
    for cubic, count in zip(cubics, counts):
        t = np.linspace(0.0, 1.0, count)[:, None]
        points.append(np.hstack([(1 - t) ** 3, 3 * t * (1 - t) ** 2, 3 * t ** 2 * (1 - t), t ** 3]) @ cubic)
    return np.concatenate(points)


class _Layer:
    """A view's layer as points along its paths (``[(points (m, 2), closed), ...]``, at most
    ``step`` px apart), with each open path's two ends: where it stops and the direction it
    leaves in."""

    def __init__(self, paths, step: float):
        self.step = float(step)
        paths = [(np.asarray(p, dtype=np.float64), closed) for p, closed in paths if len(p) > 1]
        self.points = np.concatenate([p for p, _ in paths]) if paths else np.zeros((0, 2))
        arcs = [np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))] for p, _ in paths]
        self.path = np.repeat(np.arange(len(paths)), [len(p) for p, _ in paths])
        self.arc = np.concatenate(arcs) if arcs else np.zeros(0)
        ends = [(p[i], p[i] - p[j], k, arc[i]) for k, ((p, closed), arc) in enumerate(zip(paths, arcs))
                if not closed for i, j in ((0, 1), (-1, -2))]
        self.end_at = np.array([e[0] for e in ends]).reshape(-1, 2)
        out = np.array([e[1] for e in ends]).reshape(-1, 2)
        self.end_out = out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)
        self.end_path = np.array([e[2] for e in ends], dtype=np.int64)
        self.end_arc = np.array([e[3] for e in ends])
        self.tree = cKDTree(self.points) if len(self.points) else None

    def near(self, xy: np.ndarray, radius: float, end_radius: float) -> np.ndarray:
        """Bool per point of ``xy (n, 2)``: within ``radius`` of the layer, except past an
        open end (beyond it along the path's direction there, nearest that end) farther
        than ``end_radius`` from it where no other part of the layer (another path, or this
        one more than two radii along from the end) lies within ``radius``."""
        if self.tree is None:
            return np.zeros(len(xy), dtype=bool)
        bound = radius * (1 + 1e-9)
        near = np.isfinite(self.tree.query(xy, distance_upper_bound=bound)[0])
        if not len(self.end_at) or not near.any():
            return near
        dist, end = cKDTree(self.end_at).query(xy[near])
        past = (np.einsum("ij,ij->i", xy[near] - self.end_at[end], self.end_out[end]) > 0) & (dist > end_radius)
        if past.any():
            which, end = np.flatnonzero(near)[past], end[past]
            # The layer's points round each: more than a path's own within the radius
            # (two radii of it at ``step``) and then some of another's.
            most = min(int(np.ceil(4 * radius / self.step)) + 16, len(self.points))
            d, around = self.tree.query(xy[which], k=most, distance_upper_bound=bound)
            d, around = d.reshape(len(which), -1), np.minimum(around.reshape(len(which), -1), len(self.points) - 1)
            other = (self.path[around] != self.end_path[end][:, None]) | (
                np.abs(self.arc[around] - self.end_arc[end][:, None]) > 2 * radius)
            near[which] = (np.isfinite(d) & other).any(1)
        return near


def off_the_layer(art: VectorArt, camera: Camera, result: VisibilityResult, contours,
                  radius: float = LAYER_RADIUS, min_piece: float = MIN_PIECE) -> VisibilityResult:
    """``result`` (the verdicts of ``art`` from ``camera``) with the samples within
    ``radius`` x the image side of the ``contours`` (that view's layer: pixel cubics
    ``(m, 4, 2)`` per path) hidden."""
    k = result.sample_visible.shape[1]
    paths = []
    for path in contours:
        points = _cubic_points(path)
        paths.append((points, bool(np.allclose(points[0], points[-1]))))
    return _off(art.sample(k).detach().double().cpu().numpy().reshape(-1, 3), camera, result,
                _Layer(paths, _STEP_PX), radius, min_piece)


def off_the_lines(samples: np.ndarray, camera: Camera, result: VisibilityResult, polylines,
                  radius: float = LAYER_RADIUS, min_piece: float = MIN_PIECE) -> VisibilityResult:
    """``off_the_layer`` for the layer's pixel polylines ``[(points (n, 2+), closed), ...]``
    (what the layer is fitted to, within 0.4 px of it) and the verdicts' own ``samples``
    ``(n k, 3)`` (``VisibilityEvaluator.samples``): the Blender driver's form."""
    # A quarter of the radius apart: a sample's distance to the line is then off by at most
    # an eighth of it, and a large view's layer is not thousands of points (the driver's time).
    step = max(_STEP_PX, 0.25 * radius * max(camera.width, camera.height))
    paths = [(_densify(_closed(np.asarray(p, dtype=np.float64)[:, :2], closed), step), closed)
             for p, closed in polylines if len(p) > 1]
    return _off(samples, camera, result, _Layer(paths, step), radius, min_piece)


def _closed(points: np.ndarray, closed: bool) -> np.ndarray:
    return np.vstack([points, points[:1]]) if closed else points


def _off(samples: np.ndarray, camera: Camera, result: VisibilityResult, layer: _Layer, radius: float,
         min_piece: float) -> VisibilityResult:
    if len(layer.points) == 0:
        return result
    n, k = result.sample_visible.shape
    xy, z = camera.project(samples)
    side = max(camera.width, camera.height)
    seen = np.flatnonzero(result.sample_visible)  # only what is drawn can lie on the layer (a view hides half)
    near = layer.near(xy[seen], radius * side, END_RADIUS * side)
    shown = result.sample_visible.copy()
    shown.reshape(-1)[seen[near]] = False
    weights = screen_weights(xy.reshape(n, k, 2), z.reshape(n, k), result.closed)
    # A hidden run as short as where a stroke crosses the layer square (two radii) merges back:
    # the crossing does not cut the stroke in two.
    shown = merge_short_runs(shown, weights, min_piece * side, result.closed, 2 * radius / max(min_piece, 1e-9))
    return dataclasses.replace(result, sample_visible=shown, visible=result.visible & shown.any(1))
