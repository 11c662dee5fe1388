"""The horizon of a ground plane: how a capture's ground, left out of the object, is drawn.

The ground under a capture reaches far past the object, so it is drawn as what an infinite
plane shows a camera above it: its horizon, the plane's vanishing line. The points at
infinity in the directions ``d`` with ``d . n = 0`` project to the pixels ``x`` whose rays
``K^-1 x`` run parallel to the ground, so the horizon is the straight 2D line
``l = K^-T R n`` (``R`` world to camera). It depends on the camera's orientation only;
the plane's point says on which side the camera stands: below the ground there is no
horizon to see. A camera looking straight down has its horizon at infinity in the image.

A horizon lies behind everything, so whatever covers its pixel hides it: the object (its
splat's coverage, or rays to the far end of the pixel's line of sight against the result's
occluders) cuts it where it stands in front, as the contour layer is cut.
"""
from __future__ import annotations

import numpy as np

from ..camera import Camera
from .contours.layer import LAYER_MIN_PX

__all__ = ["horizon_line", "horizon_pieces", "sight_hidden", "coverage_hidden", "horizon_layer", "FAR"]

# How far along a pixel's line of sight an occluder is looked for (normalised units: the
# object fills the unit sphere, seen from ~3.5): beyond any object a scene draws with it.
FAR = 1e4


def horizon_line(camera: Camera, point, normal) -> np.ndarray | None:
    """The horizon of the plane through ``point`` with ``normal`` (world) seen by
    ``camera``: its end points ``(2, 2)`` in pixels, clipped to the frame ``[0, W] x [0, H]``;
    None when the camera is not on the ``normal``'s side of the plane or the line misses
    the frame."""
    point, normal = np.asarray(point, dtype=np.float64), np.asarray(normal, dtype=np.float64)
    if float(np.dot(camera.eye - point, normal)) <= 0.0:
        return None
    a, b, c = camera.view_matrix_cv()[:3, :3] @ normal  # the normal in OpenCV camera axes
    f, cx, cy = camera.focal, 0.5 * camera.width, 0.5 * camera.height
    # a (x - cx) + b (y - cy) + f c = 0: the rays (x - cx, y - cy, f) that run along the plane.
    across = np.hypot(a, b)
    if across < 1e-12:
        return None
    along = np.array([-b, a]) / across
    foot = np.array([cx, cy]) - f * c / across * np.array([a, b]) / across  # nearest the principal point
    lo, hi = -np.inf, np.inf
    for axis, size in ((0, camera.width), (1, camera.height)):
        if abs(along[axis]) < 1e-12:
            if not 0.0 <= foot[axis] <= size:
                return None
            continue
        s0, s1 = sorted(((0.0 - foot[axis]) / along[axis], (size - foot[axis]) / along[axis]))
        lo, hi = max(lo, s0), min(hi, s1)
    if hi - lo <= 1e-9:
        return None
    return np.stack([foot + lo * along, foot + hi * along])


def horizon_pieces(camera: Camera, point, normal, hidden=None, step_px: float = 0.5,
                   min_length_px: float = 0.0) -> list[np.ndarray]:
    """The visible pieces ``(2, 2)`` of ``horizon_line``: ``hidden(xy (N, 2)) -> (N,) bool``
    (None: nothing hides it) is asked every ``step_px`` along the line and the line cut
    halfway between a seen and a hidden pixel; pieces under ``min_length_px`` are left out."""
    line = horizon_line(camera, point, normal)
    if line is None:
        return []
    length = float(np.linalg.norm(line[1] - line[0]))
    if hidden is None:
        return [line] if length >= min_length_px else []
    s = np.linspace(0.0, 1.0, max(2, int(np.ceil(length / step_px)) + 1))
    seen = ~np.asarray(hidden(line[0] + s[:, None] * (line[1] - line[0])), dtype=bool)
    change = np.flatnonzero(seen[1:] != seen[:-1])
    cuts = np.r_[0.0, 0.5 * (s[change] + s[change + 1]), 1.0]
    runs = [(cuts[i], cuts[i + 1]) for i, shown in enumerate(seen[np.r_[0, change + 1]]) if shown]
    return [line[0] + np.array([[u0], [u1]]) * (line[1] - line[0]) for u0, u1 in runs
            if (u1 - u0) * length >= min_length_px]


def sight_hidden(camera: Camera, occluded, far: float = FAR):
    """``hidden`` for ``horizon_pieces`` from a 3D test ``occluded(eye (3,), points (N, 3))
    -> (N,) bool`` (an occluder in the camera's space): each pixel's line of sight to
    ``far`` from the eye, a point of the horizon as near infinity as the test can go."""
    k_inv = np.linalg.inv(camera.intrinsics())
    to_world = camera.view_matrix_cv()[:3, :3].T

    def hidden(xy: np.ndarray) -> np.ndarray:
        rays = np.c_[xy, np.ones(len(xy))] @ k_inv.T @ to_world.T
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        return occluded(camera.eye, camera.eye + far * rays)
    return hidden


def coverage_hidden(mask: np.ndarray):
    """``hidden`` for ``horizon_pieces`` from a view's coverage ``mask (H, W)`` (the pixels
    an object covers, at the camera's size): a covered pixel hides the horizon behind it."""
    mask = np.asarray(mask, dtype=bool)
    height, width = mask.shape

    def hidden(xy: np.ndarray) -> np.ndarray:
        col = np.clip(np.floor(xy[:, 0]).astype(np.int64), 0, width - 1)
        row = np.clip(np.floor(xy[:, 1]).astype(np.int64), 0, height - 1)
        return mask[row, col]
    return hidden


def horizon_layer(plane, guidance):
    """The horizon of a result as a function of the camera giving its visible pieces, or
    None without a ``plane`` (``(2, 3)``: point and normal in the result's space, as an
    artifact's ``extra["horizon_plane"]``; older results have none): cut where the
    guidance's own view covers it (its ``buffers(camera).mask``), pieces under the contour
    layer's ``LAYER_MIN_PX`` left out as the layer leaves out its own."""
    if plane is None:
        return None
    point, normal = np.asarray(plane, dtype=np.float64)

    def pieces(camera: Camera) -> list[np.ndarray]:
        hidden = coverage_hidden(guidance.buffers(camera).mask)
        return horizon_pieces(camera, point, normal, hidden, min_length_px=LAYER_MIN_PX)
    return pieces
