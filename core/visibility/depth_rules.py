"""The depth rules: whether a path's sample lies in front of the surface a depth map shows
(``rule`` "default", "antipodal" or "plain"; tolerances chosen by measurement)."""
from __future__ import annotations

import numpy as np
import torch

from ..camera import Camera

__all__ = ["RULES", "DEFAULT_TOLERANCE", "PLAIN_TOLERANCE", "is_soft"]

RULES = ("default", "antipodal", "plain")
# The default rule (normalised units: object radius 1; pixels of the depth map). With
# mf = d_z - D(d_xy), how far a sample lies behind the front surface, and mb the same behind
# the antipodal camera's surface, a sample is in front when the pixel is empty (alpha < 0.5),
# or mf <= abs + slope * s (s: the depth change per pixel there, the one-sided smaller
# difference so occluding edges do not count), or -- for soft depth only -- it lies within
# ``edge_px`` of the coverage edge, or mf <= band + 2 slope s and mf < mb (the antipodal
# evidence as a tie-breaker). Exact depth (binary alpha: a mesh) needs none of the soft
# terms, which would only blur it; a splat's depth is the mean depth of the Gaussians over
# a pixel, biased towards the camera by about their footprint times the slope, and its
# coverage overshoots the silhouette. Chosen by measurement (README: visibility).
# With exact depth, ``plane`` > 0 reads the depth at the sample's sub-pixel position (the
# pixel's surface as a plane, from the one-sided gradient), so ``abs`` can be tight enough
# for trained strokes, which settle a few thousandths under the surface. ``override``: how
# far behind the front surface an important curve's sample may still be drawn; 0 for exact
# depth (the test is authoritative there), 2% of the diameter for soft depth (unbounded, as
# in the paper, the learned field draws strokes the splat hides). Each measured (README:
# how visibility is decided).
DEFAULT_TOLERANCE = {
    "exact": {"abs": 0.004, "slope": 0.0, "edge_px": 0.0, "band": 0.0, "plane": 1.0, "override": 0.0},
    "soft": {"abs": 0.02, "slope": 1.0, "edge_px": 2.0, "band": 0.1, "plane": 0.0,
             "override": 0.04},
}
PLAIN_TOLERANCE = 0.04  # the fixed tolerance of rule="plain" (2% of the object's diameter)


def _map(x, name: str) -> np.ndarray:
    arr = np.asarray(x.detach().cpu() if torch.is_tensor(x) else x, dtype=np.float64)
    arr = np.squeeze(arr)
    if arr.ndim != 2 or arr.size == 0:
        raise ValueError(f"{name} map must be (H, W), got shape {np.shape(x)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} map contains NaN or Inf")
    return arr


def _depth_maps(depth_fn, camera: Camera):
    out = depth_fn(camera)
    if not isinstance(out, (tuple, list)) or len(out) != 2:
        raise ValueError("depth_fn(camera) must return (depth, alpha)")
    depth, alpha = _map(out[0], "depth"), _map(out[1], "alpha")
    if depth.shape != alpha.shape:
        raise ValueError(f"depth {depth.shape} and alpha {alpha.shape} maps differ in shape")
    return depth, alpha


def _pixel_coords(camera: Camera, shape, xy: np.ndarray) -> np.ndarray:
    """Pixel coordinates in a map of ``shape`` (the camera's image, possibly resampled)."""
    h, w = shape
    return xy * np.array([w / camera.width, h / camera.height])


def _nearest(img: np.ndarray, xy: np.ndarray, fill: float):
    """Nearest-pixel lookup at continuous pixel coords ``xy (N, 2)``; ``fill`` outside."""
    h, w = img.shape
    col, row = np.floor(xy[:, 0]).astype(np.int64), np.floor(xy[:, 1]).astype(np.int64)
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    out = np.full(len(xy), fill, dtype=np.float64)
    out[inside] = img[row[inside], col[inside]]
    return out, inside


def _bilinear(img: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear lookup (pixel centres at +0.5), clamped at the border like grid_sample."""
    h, w = img.shape
    x = np.clip(xy[:, 0] - 0.5, 0.0, w - 1.0)
    y = np.clip(xy[:, 1] - 0.5, 0.0, h - 1.0)
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = x - x0, y - y0
    top = img[y0, x0] * (1 - fx) + img[y0, x1] * fx
    bottom = img[y1, x0] * (1 - fx) + img[y1, x1] * fx
    return top * (1 - fy) + bottom * fy


def _depth_gradient(depth: np.ndarray, covered: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed depth change per pixel along x and y: per axis the one-sided difference to a
    covered neighbour of the smaller magnitude, so a smooth slope counts fully and a step
    (an occluding edge) does not; 0 where no neighbour on that axis is covered."""
    def axis_gradient(d, c):
        diff = np.diff(d, axis=1)
        diff[~(c[:, 1:] & c[:, :-1])] = np.inf
        pad = np.full((d.shape[0], 1), np.inf)
        left, right = np.hstack([pad, diff]), np.hstack([diff, pad])
        one_sided = np.where(np.abs(left) <= np.abs(right), left, right)
        return np.where(np.isfinite(one_sided), one_sided, 0.0)

    return axis_gradient(depth, covered), axis_gradient(depth.T, covered.T).T


def _depth_slope(depth: np.ndarray, covered: np.ndarray) -> np.ndarray:
    """Depth change per pixel (the magnitude of ``_depth_gradient``)."""
    return np.hypot(*_depth_gradient(depth, covered))


def is_soft(alpha: np.ndarray) -> bool:
    """Whether a coverage map has soft (splat) edges rather than a binary (mesh) mask."""
    return bool(np.any((alpha > 0.02) & (alpha < 0.98)))


def _behind(camera, depth, alpha, xy, z):
    """Per sample: mf = z - D (-inf where the pixel is empty: nothing in front), its pixel
    coordinates in the map, the map's coverage (alpha >= 0.5) and whether it falls inside.

    Nearest pixel, not bilinear: at a silhouette a bilinear depth would mix the object's
    depth with the background's 0 and put a surface where there is none."""
    pix = _pixel_coords(camera, depth.shape, xy)
    covered = alpha >= 0.5  # alpha < 0.5: empty space, nothing occludes
    d, inside = _nearest(depth, pix, 0.0)
    cov, _ = _nearest(covered.astype(np.float64), pix, 0.0)
    behind = np.where(cov > 0.5, z - d, -np.inf)
    return behind, pix, covered, inside


def _front_default(camera, back_camera, maps, back_fn, xy, z, points, tol) -> tuple[np.ndarray, np.ndarray]:
    """Per sample: whether it passes the default rule's depth test, and whether an important
    curve may still draw it (it lies at most ``tol["override"]`` behind the front surface)."""
    from scipy.ndimage import distance_transform_edt

    depth, alpha = maps
    mf, pix, covered, inside = _behind(camera, depth, alpha, xy, z)
    if tol["plane"] > 0:
        # The pixel's surface as a plane through its centre: the depth at the sample's
        # sub-pixel position, so a tight tolerance holds on slopes too.
        gx, gy = _depth_gradient(depth, covered)
        offset = pix - (np.floor(pix) + 0.5)
        mf = mf - (_nearest(gx, pix, 0.0)[0] * offset[:, 0] + _nearest(gy, pix, 0.0)[0] * offset[:, 1])
    slope, _ = _nearest(_depth_slope(depth, covered), pix, 0.0)
    front = ~inside | (mf <= tol["abs"] + tol["slope"] * slope)
    if tol["edge_px"] > 0:
        edge, _ = _nearest(distance_transform_edt(covered), pix, 0.0)
        front |= edge <= tol["edge_px"]
    if tol["band"] > 0:
        undecided = ~front & (mf <= tol["band"] + 2.0 * tol["slope"] * slope)
        if undecided.any():
            bd, ba = back_fn(back_camera)
            xyb, zb = back_camera.project(points)
            mb, _, _, _ = _behind(back_camera, bd, ba, xyb, zb)
            mb = np.where(np.isfinite(mb), mb, np.inf)  # nothing behind, seen from the back
            front |= undecided & (mf < mb)
    return front, front | (mf <= tol["override"])


def _front_plain(camera, depth, alpha, xy, z, tol: float) -> np.ndarray:
    mf, _, _, inside = _behind(camera, depth, alpha, xy, z)
    return ~inside | (mf <= tol)


def _front_antipodal(camera, back_camera, maps, back_maps, points, xy, z, a: float) -> np.ndarray:
    """The paper's vote: |d_z - D(d_xy)| - tau_d < |d-_z - D-(d-_xy)|, tau_d = a |D - D-|."""
    xyb, zb = back_camera.project(points)
    d = _bilinear(maps[0], _pixel_coords(camera, maps[0].shape, xy))
    db = _bilinear(back_maps[0], _pixel_coords(back_camera, back_maps[0].shape, xyb))
    tau = a * np.abs(d - db)
    return np.abs(z - d) - tau < np.abs(zb - db)
