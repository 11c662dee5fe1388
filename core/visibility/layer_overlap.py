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
    """A view's layer as points along its paths (``points (N, 2)``, the paths one after the
    other, ``sizes`` points each, at most ``step`` px apart; ``closed`` per path), with each
    open path's two ends: where it stops and the direction it leaves in."""

    def __init__(self, points: np.ndarray, sizes: np.ndarray, closed: np.ndarray, step: float):
        self.step = float(step)
        self.points = points
        self.path = np.repeat(np.arange(len(sizes)), sizes)
        first = np.cumsum(sizes) - sizes
        # Arc length along each path, all paths at once (a path's first point at 0).
        step_len = np.r_[0.0, np.linalg.norm(np.diff(self.points, axis=0), axis=1)]
        step_len[first] = 0.0
        total = np.cumsum(step_len)
        self.arc = total - np.repeat(total[first], sizes) if len(sizes) else np.zeros(0)
        open_ = np.flatnonzero(~np.asarray(closed, dtype=bool))
        at = np.stack([first[open_], first[open_] + sizes[open_] - 1], 1).ravel()  # each open path's two ends
        inward = np.stack([first[open_] + 1, first[open_] + sizes[open_] - 2], 1).ravel()
        self.end_at = self.points[at]
        out = self.end_at - self.points[inward]
        self.end_out = out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)
        self.end_path, self.end_arc = self.path[at], self.arc[at]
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
        # Past an end: beyond it, out of its cap, and within the radius of it (where the layer
        # near a sample is that end's stretch; a sample farther from its nearest end is
        # near another part of the layer).
        past = (np.einsum("ij,ij->i", xy[near] - self.end_at[end], self.end_out[end]) > 0) & (
            dist > end_radius) & (dist <= bound)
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
    paths = [_cubic_points(path) for path in contours]
    layer = _Layer(np.concatenate(paths) if paths else np.zeros((0, 2)),
                   np.array([len(p) for p in paths], dtype=np.int64),
                   np.array([np.allclose(p[0], p[-1]) for p in paths], dtype=bool), _STEP_PX)
    return _off(art.sample(k).detach().double().cpu().numpy().reshape(-1, 3), camera, result, layer,
                radius, min_piece)


def off_the_lines(samples: np.ndarray, camera: Camera, result: VisibilityResult, polylines,
                  radius: float = LAYER_RADIUS, min_piece: float = MIN_PIECE) -> VisibilityResult:
    """``off_the_layer`` for the layer's pixel polylines ``[(points (n, 2+), closed), ...]``
    (what the layer is fitted to, within 0.4 px of it) and the verdicts' own ``samples``
    ``(n k, 3)`` (``VisibilityEvaluator.samples``): the Blender driver's form."""
    # A quarter of the radius apart: a sample's distance to the line is then off by at most
    # an eighth of it, and a large view's layer is not thousands of points (the driver's time).
    step = max(_STEP_PX, 0.25 * radius * max(camera.width, camera.height))
    polylines = [(np.asarray(p, dtype=np.float64)[:, :2], bool(closed)) for p, closed in polylines if len(p) > 1]
    points, sizes = _densify_all([np.vstack([p, p[:1]]) if closed else p for p, closed in polylines], step)
    return _off(samples, camera, result, _Layer(points, sizes, np.array([c for _, c in polylines], dtype=bool), step),
                radius, min_piece)


def _densify_all(paths: list[np.ndarray], step: float) -> tuple[np.ndarray, np.ndarray]:
    """``core.guidance.lines._densify`` of every polyline of ``paths`` at once (a view's layer
    is tens of them, the driver's time): their points one after the other and each one's
    count."""
    if not paths:
        return np.zeros((0, 2)), np.zeros(0, dtype=np.int64)
    sizes = np.array([len(p) for p in paths], dtype=np.int64)
    points = np.concatenate(paths)
    last = np.cumsum(sizes) - 1
    inside = np.ones(len(points) - 1, dtype=bool)
    inside[last[:-1]] = False  # no edge from one path's last point to the next one's first
    a, b = points[:-1][inside], points[1:][inside]
    count = np.maximum(1, np.ceil(np.linalg.norm(b - a, axis=1) / step)).astype(np.int64)
    t = (np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)) / np.repeat(count, count)
    along = np.repeat(a, count, axis=0) + t[:, None] * np.repeat(b - a, count, axis=0)
    per_path = np.bincount(np.repeat(np.arange(len(paths)), sizes - 1), weights=count, minlength=len(paths))
    out_sizes = per_path.astype(np.int64) + 1
    ends = np.cumsum(out_sizes) - 1
    out = np.empty((int(out_sizes.sum()), 2))
    mask = np.ones(len(out), dtype=bool)
    mask[ends] = False
    out[mask], out[ends] = along, points[last]
    return out, out_sizes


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
