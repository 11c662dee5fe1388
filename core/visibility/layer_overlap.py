"""Stroke pieces that lie on the contour layer, hidden in that view.

A view-independent stroke on a fold or an eye ring is an inner line from most views and
the outline from a few: there the contour layer already draws it, heavier, and the stroke
would draw it twice. Per view, the samples of a visible stroke within ``radius_px`` of the
layer's paths are hidden like occluded ones, and runs too short to stand are merged into
their neighbours as the visibility verdicts are (``core.visibility``); a hidden run as
short as a crossing too, so a stroke that only crosses an outline keeps its piece whole.
"""
from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

from ..camera import Camera
from ..guidance.lines import _densify
from ..vector.paths import VectorArt
from .pieces import MIN_PIECE, VisibilityResult, merge_short_runs, screen_weights

__all__ = ["off_the_layer", "off_the_lines", "LAYER_RADIUS"]

# Of the image side: a stroke whose centre lies within 3 px of the layer's ink reads as the
# same line; the layer's ink reaches about 1 px from its centre at 256 px (2.25 px wide).
# At 3 px from the centre (the ink's edge ignored) 17% of Suzanne's visible stroke ink
# still lay within 3 px of the layer's ink, at 4 px 12%.
LAYER_RADIUS = 4.0 / 256
_STEP_PX = 0.5  # spacing of the points taken along the layer's cubics


def _contour_points(contours) -> np.ndarray:
    """(N, 2) pixel points at most ``_STEP_PX`` apart along the layer's cubics (``(m, 4, 2)``
    per path)."""
    cubics = [np.asarray(c, dtype=np.float64).reshape(-1, 4, 2) for c in contours]
    if not cubics:
        return np.zeros((0, 2))
    cubics = np.concatenate(cubics)
    # The control polygon bounds the cubic's length: its steps are at most that long.
    counts = np.ceil(np.linalg.norm(np.diff(cubics, axis=1), axis=-1).sum(1) / _STEP_PX).astype(int) + 1
    points = []
    for cubic, count in zip(cubics, counts):
        t = np.linspace(0.0, 1.0, count)[:, None]
        points.append(np.hstack([(1 - t) ** 3, 3 * t * (1 - t) ** 2, 3 * t ** 2 * (1 - t), t ** 3]) @ cubic)
    return np.concatenate(points)


def off_the_layer(art: VectorArt, camera: Camera, result: VisibilityResult, contours,
                  radius: float = LAYER_RADIUS, min_piece: float = MIN_PIECE) -> VisibilityResult:
    """``result`` (the verdicts of ``art`` from ``camera``) with the samples within
    ``radius`` x the image side of the ``contours`` (that view's layer: pixel cubics
    ``(m, 4, 2)`` per path) hidden."""
    k = result.sample_visible.shape[1]
    return _off(art.sample(k).detach().double().cpu().numpy().reshape(-1, 3), camera, result,
                _contour_points(contours), radius, min_piece)


def off_the_lines(samples: np.ndarray, camera: Camera, result: VisibilityResult, polylines,
                  radius: float = LAYER_RADIUS, min_piece: float = MIN_PIECE) -> VisibilityResult:
    """``off_the_layer`` for the layer's pixel polylines ``[(points (n, 2+), closed), ...]``
    (what the layer is fitted to, within 0.4 px of it) and the verdicts' own ``samples``
    ``(n k, 3)`` (``VisibilityEvaluator.samples``): the Blender driver's form."""
    # A quarter of the radius apart: a sample's distance to the line is then off by at most
    # an eighth of it, and a large view's layer is not thousands of points (the driver's time).
    step = max(_STEP_PX, 0.25 * radius * max(camera.width, camera.height))
    points = [_densify(_closed(np.asarray(p, dtype=np.float64)[:, :2], closed), step) for p, closed in polylines
              if len(p) > 1]
    return _off(samples, camera, result, np.concatenate(points) if points else np.zeros((0, 2)), radius, min_piece)


def _closed(points: np.ndarray, closed: bool) -> np.ndarray:
    return np.vstack([points, points[:1]]) if closed else points


def _off(samples: np.ndarray, camera: Camera, result: VisibilityResult, points: np.ndarray, radius: float,
         min_piece: float) -> VisibilityResult:
    if len(points) == 0:
        return result
    n, k = result.sample_visible.shape
    xy, z = camera.project(samples)
    side = max(camera.width, camera.height)
    seen = np.flatnonzero(result.sample_visible)  # only what is drawn can lie on the layer (a view hides half)
    near = np.isfinite(cKDTree(points).query(xy[seen], distance_upper_bound=radius * side * (1 + 1e-9))[0])
    shown = result.sample_visible.copy()
    shown.reshape(-1)[seen[near]] = False
    weights = screen_weights(xy.reshape(n, k, 2), z.reshape(n, k), result.closed)
    # A hidden run as short as where a stroke crosses the layer square (two radii) merges back:
    # the crossing does not cut the stroke in two.
    shown = merge_short_runs(shown, weights, min_piece * side, result.closed, 2 * radius / max(min_piece, 1e-9))
    return dataclasses.replace(result, sample_visible=shown, visible=result.visible & shown.any(1))
