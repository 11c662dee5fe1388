"""The Detail setting: the smallest feature worth a line, as a share of the object's size.

A capture's depth carries features at every scale: a donut's sprinkles are bumps of 1% of
its size, its icing a step of a few percent, its hole and outline the whole object. A line
drawing draws the large ones. At a detail of ``d`` (default ``DETAIL``) depth is smoothed
over ``d`` of the object's size before contours and creases are read from it, but only
among neighbours less than half ``d`` of the size apart in depth (an occluding contour's
far side never bleeds into its near side), the coverage mask is smoothed at the same scale
(the fuzz of a trained outline), and line pieces and contour paths smaller than ``d`` are
dropped. Sizes are in the guidances' normalised space (the object inside the unit sphere).
"""
from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from ..camera import Camera
from .lines import smooth_depth

__all__ = ["DETAIL", "OBJECT_SIZE", "check_detail", "detail_px", "detail_depth", "smooth_at_detail",
           "smooth_mask", "large_enough"]

DETAIL = 0.025
OBJECT_SIZE = 2.0  # the diameter of the unit sphere the guidances normalise into
# The smoothing keeps depth steps higher than this share of the Detail sharp (narrow bumps
# are the closing's to remove): at the whole Detail (5% of the size) the small occluding
# steps of a leg or a head over the body, 2% of the size, were smoothed away.
STEP_SHARE = 0.5


def check_detail(detail) -> float:
    if isinstance(detail, bool) or not isinstance(detail, (int, float)) or not 0.0 <= detail < 0.5:
        raise ValueError(f"detail must be a share of the object's size in [0, 0.5), got {detail!r}")
    return float(detail)


def detail_px(camera: Camera, detail: float) -> float:
    """Pixels that ``detail`` of the object's size spans at the object's centre (the origin)."""
    centre_depth = float(camera.view_matrix_cv()[2, 3])  # the origin's depth along the view axis
    return detail * OBJECT_SIZE * camera.focal / max(centre_depth, 1e-9)


def detail_depth(depth: np.ndarray, mask: np.ndarray, camera: Camera,
                 detail: float) -> tuple[np.ndarray, np.ndarray]:
    """``(depth, mask)`` of one view at ``detail`` (the module doc). Bumps and pits
    narrower than ``detail_px`` are removed by a grey closing and opening over a disc of
    that diameter, which keeps steps and slopes wider than it exactly (a sprinkle goes
    however high it stands; the hole's rim stays sharp); then pixel noise is smoothed over a
    quarter of it among neighbours within ``STEP_SHARE`` x ``detail`` of the size of the
    pixel's tangent plane (``smooth_at_detail``). The outline is smoothed over half of it (``smooth_mask``)."""
    size = detail_px(camera, detail)
    mask, depth = smooth_mask(mask, depth, 0.5 * size)
    r = int(round(0.5 * size))
    if r >= 1:
        disc = np.add.outer(np.arange(-r, r + 1) ** 2, np.arange(-r, r + 1) ** 2) <= r * r
        _, (rows, cols) = ndimage.distance_transform_edt(~mask, return_indices=True)
        filled = np.asarray(depth, dtype=np.float32)[rows, cols]  # the outline stays out of it
        depth = ndimage.grey_opening(ndimage.grey_closing(filled, footprint=disc), footprint=disc)
    return smooth_at_detail(depth, mask, 0.25 * size, STEP_SHARE * detail * OBJECT_SIZE), mask


def smooth_at_detail(depth: np.ndarray, mask: np.ndarray, sigma: float, step: float) -> np.ndarray:
    """(H, W) depth Gaussian-smoothed over ``sigma`` px among the pixels of ``mask`` that lie
    within ``step`` of the pixel's tangent plane (its slope from a plain smoothing), 0 off
    ``mask``: a bilateral filter that follows slanted surfaces. Each neighbour enters
    moved along that plane to the pixel, so a plane stays exact even beside the outline.
    Bumps lower than ``step`` flatten; steps higher than it stay sharp."""
    depth = np.asarray(depth, dtype=np.float32)
    mask = np.asarray(mask, dtype=bool)
    if sigma <= 0:
        return np.where(mask, depth, 0.0)
    gy, gx = (g.astype(np.float32) for g in np.gradient(smooth_depth(depth, mask, sigma)))
    r = int(math.ceil(2.0 * sigma))
    h, w = depth.shape
    pad = np.pad(np.where(mask, depth, np.nan), r, constant_values=np.nan)
    total, weight = np.zeros((h, w), np.float32), np.zeros((h, w), np.float32)
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            if dx * dx + dy * dy > r * r:
                continue
            moved = pad[r + dy:r + dy + h, r + dx:r + dx + w] - (dx * gx + dy * gy)
            with np.errstate(invalid="ignore"):
                ok = np.abs(moved - depth) < step  # False for NaN: off the mask
            g = np.float32(math.exp(-(dx * dx + dy * dy) / (2.0 * sigma * sigma)))
            total += np.where(ok, moved, 0.0) * g
            weight += ok * g
    return np.where(mask & (weight > 0), total / np.maximum(weight, 1e-12), 0.0)


def smooth_mask(mask: np.ndarray, depth: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """``(mask, depth)`` with the mask's outline smoothed over ``sigma`` px (a Gaussian of it
    thresholded at one half: spikes and notches narrower than ``sigma`` go) and the depth of
    the pixels it gains taken from their nearest pixel of the old mask."""
    mask = np.asarray(mask, dtype=bool)
    if sigma <= 0 or not mask.any():
        return mask, depth
    smooth = ndimage.gaussian_filter(mask.astype(np.float32), sigma) > 0.5
    _, (rows, cols) = ndimage.distance_transform_edt(~mask, return_indices=True)
    return smooth, np.where(smooth, np.asarray(depth)[rows, cols], 0.0)


def large_enough(points: np.ndarray, size_px: float) -> bool:
    """Whether a polyline ``(n, 2)`` spans at least ``size_px`` (its bounding box's diagonal)."""
    return bool(len(points)) and float(np.linalg.norm(np.ptp(points, axis=0))) >= size_px
