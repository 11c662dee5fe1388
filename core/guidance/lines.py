"""Line drawings from G-buffers: silhouettes, creases, luminance edges, and soft ink.

Edges live between 4-neighbour pixel pairs; each edge is drawn on the nearer pixel of its
pair (a miss counts as infinitely far), so outlines sit on the object's side and every
line is 1 px wide. Kinds of edge:

- silhouette: hit next to miss, or a depth discontinuity (occluding contour). A pair is
  discontinuous when neither pixel's tangent plane predicts the other's depth within
  ``depth_tol`` (relative): this follows slanted surfaces exactly, so steep but continuous
  surfaces draw no lines, where a plain depth-difference threshold would.
- crease: both hits, normals (turned to face the viewer) more than ``crease_angle`` apart.
  Normals estimated from a depth map (splats) compare the neighbours on either side of a
  pixel instead, and small pieces of such lines are noise (``drop_specks``).
- luminance: Sobel edges of a shaded image after non-maximum suppression.

Images are numpy ``(H, W)`` arrays; pixels x right, y down (``core.camera``).
"""
from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from ..camera import Camera
from .raycast import Hits, camera_rays, caster_for, raycast

__all__ = [
    "silhouette_lines", "crease_map", "crease_map_central", "crease_lines", "mark_nearer",
    "luminance_lines", "reference_lines", "hits_from_depth", "smooth_depth", "drop_specks",
    "ink", "polyline_lines", "DEPTH_TOL",
]

# Relative depth error (of the tangent-plane prediction) that makes a depth discontinuity.
DEPTH_TOL = 0.02


def _pairs(a: np.ndarray):
    """(horizontal, vertical) neighbour views: left/right and top/bottom members of pairs."""
    return (a[:, :-1], a[:, 1:]), (a[:-1, :], a[1:, :])


def mark_nearer(edge_h: np.ndarray, edge_v: np.ndarray, depth: np.ndarray,
                mask: np.ndarray) -> np.ndarray:
    """(H, W) bool: each edge of a pair drawn on its nearer pixel (misses are farthest).

    ``edge_h`` (H, W-1) flags pairs (x, x+1); ``edge_v`` (H-1, W) flags pairs (y, y+1).
    """
    far = np.where(mask, depth, np.inf)
    out = np.zeros(depth.shape, dtype=bool)
    (l, r), (t, b) = _pairs(far)
    out[:, :-1] |= edge_h & (l <= r)
    out[:, 1:] |= edge_h & (r < l)
    out[:-1, :] |= edge_v & (t <= b)
    out[1:, :] |= edge_v & (b < t)
    return out


def _plane_error(depth_i, nr_i, step_i, depth_j) -> np.ndarray:
    """Relative error of predicting j's depth from i's tangent plane (inf where it fails).

    With P = eye + depth * ray, i's plane n.(P - P_i) = 0 meets j's ray at depth
    depth_i (n.r_i) / (n.r_j), and n.r_j = n.r_i + n.(r_j - r_i) = ``nr_i + step_i``.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        pred = depth_i * nr_i / (nr_i + step_i)
        err = np.abs(pred - depth_j) / np.maximum(depth_j, 1e-12)
    return np.where(np.isfinite(err) & (pred > 0), err, np.inf)


def silhouette_lines(hits: Hits, eye, depth_tol: float = DEPTH_TOL, caster=None) -> np.ndarray:
    """(H, W) bool: outlines against the background and occluding contours.

    ``hits.rays`` must be a pinhole camera's (``camera_rays``: linear in the pixel
    coordinates). With the ``MeshCaster`` of the hit mesh, pairs whose faces are joined on
    screen (``MeshCaster.connected``) are never a discontinuity, however steeply the
    surface turns away (a crease next to a face seen edge-on).
    """
    mask, depth, n, rays = hits.mask, hits.depth, hits.normal, hits.rays
    nr = np.einsum("...k,...k", n, rays)
    # Ray steps between neighbouring pixels are constant for a pinhole camera.
    step_x = n @ (rays[0, -1] - rays[0, 0]) / max(rays.shape[1] - 1, 1)
    step_y = n @ (rays[-1, 0] - rays[0, 0]) / max(rays.shape[0] - 1, 1)
    edges = []
    for (ma, mb), (da, db), (ra, rb), (sa, sb), (fa, fb) in zip(
            _pairs(mask), _pairs(depth), _pairs(nr), (_pairs(step_x)[0], _pairs(step_y)[1]),
            _pairs(hits.face)):
        # Forward (a -> b) the step is +step, backward (b -> a) it is -step.
        err = np.minimum(_plane_error(da, ra, sa, db), _plane_error(db, rb, -sb, da))
        jump = ma & mb & (err > depth_tol)
        if caster is not None and jump.any():
            jump[jump] = ~caster.connected(fa[jump], fb[jump], eye)
        edges.append((ma != mb) | jump)
    return mark_nearer(edges[0], edges[1], depth, mask)


def _facing(hits: Hits) -> np.ndarray:
    """Normals turned to face the viewer, so flipped faces of a badly wound mesh do not read
    as creases."""
    return np.where((np.einsum("...k,...k", hits.normal, hits.rays) > 0)[..., None],
                    -hits.normal, hits.normal)


def crease_map(hits: Hits) -> np.ndarray:
    """(H, W) cosine of the sharpest normal turn drawn on each pixel (1 = none).

    A pixel carries the turn to each 4-neighbour it is nearer than (the nearer-pixel rule),
    so ``crease_map(hits) < cos(angle)`` are the crease lines at any angle.
    """
    far = np.where(hits.mask, hits.depth, np.inf)
    out = np.ones(hits.mask.shape)
    for (ma, mb), (na, nb), (fa, fb), (oa, ob) in zip(
            _pairs(hits.mask), _pairs(_facing(hits)), _pairs(far), _pairs(out)):
        cos = np.where(ma & mb, np.einsum("...k,...k", na, nb), 1.0)
        np.minimum(oa, np.where(fa <= fb, cos, 1.0), out=oa)  # views: updates ``out``
        np.minimum(ob, np.where(fb < fa, cos, 1.0), out=ob)
    return out


def crease_map_central(hits: Hits) -> np.ndarray:
    """(H, W) like ``crease_map`` for normals estimated from depth: the turn between the two
    neighbours on either side of a pixel (x-1 vs x+1, y-1 vs y+1).

    Depth-derived normals change over two pixels at a crease, so adjacent pixels see only
    part of the turn; the neighbours on both sides see all of it, and the line stays 1 px.
    """
    facing = _facing(hits)
    out = np.ones(hits.mask.shape)
    for axis in (1, 0):
        c, a, b = [slice(None)] * 2, [slice(None)] * 2, [slice(None)] * 2
        c[axis], a[axis], b[axis] = slice(1, -1), slice(None, -2), slice(2, None)
        c, a, b = tuple(c), tuple(a), tuple(b)
        valid = hits.mask[c] & hits.mask[a] & hits.mask[b]
        cos = np.where(valid, np.einsum("...k,...k", facing[a], facing[b]), 1.0)
        out[c] = np.minimum(out[c], cos)
    return out


def crease_lines(hits: Hits, crease_angle: float = 30.0) -> np.ndarray:
    """(H, W) bool: pixels where the surface normal turns by more than ``crease_angle`` deg."""
    return crease_map(hits) < math.cos(math.radians(crease_angle))


def polyline_lines(polylines, camera: Camera, hits: Hits, spacing: float = 0.002,
                   depth_tol: float = 0.01) -> np.ndarray:
    """(H, W) bool: the visible pixels of 3D polylines on the surface (ridges, valleys):
    points every ``spacing`` along them whose camera depth is within ``depth_tol``
    (relative) of the ray-cast depth at their pixel."""
    out = np.zeros(hits.mask.shape, dtype=bool)
    samples = [_densify(p, spacing) for p in polylines if len(p) > 1]
    if not samples:
        return out
    xy, z = camera.project(np.concatenate(samples))
    col, row = np.floor(xy[:, 0]).astype(int), np.floor(xy[:, 1]).astype(int)
    inside = (z > 0) & (col >= 0) & (col < out.shape[1]) & (row >= 0) & (row < out.shape[0])
    col, row, z = col[inside], row[inside], z[inside]
    seen = hits.mask[row, col] & (z <= hits.depth[row, col] * (1.0 + depth_tol))
    out[row[seen], col[seen]] = True
    return out


def _densify(points: np.ndarray, spacing: float) -> np.ndarray:
    """Points along a polyline no farther than ``spacing`` apart."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    steps = np.maximum(1, np.ceil(seg / spacing)).astype(int)
    start = np.repeat(np.arange(len(seg)), steps)
    t = (np.arange(len(start)) - np.repeat(np.cumsum(steps) - steps, steps)) / steps[start]
    return np.vstack([points[start] + t[:, None] * (points[start + 1] - points[start]), points[-1:]])


def drop_specks(lines: np.ndarray, min_size: int) -> np.ndarray:
    """``lines`` without 8-connected pieces of fewer than ``min_size`` pixels (noise)."""
    labels, count = ndimage.label(lines, structure=np.ones((3, 3)))
    if count == 0:
        return lines
    sizes = np.bincount(labels.ravel())
    keep = sizes >= min_size
    keep[0] = False
    return keep[labels]


def luminance_lines(rgb: np.ndarray, threshold: float = 0.1) -> np.ndarray:
    """(H, W) bool: thin edges of an image ``(3, H, W)`` or ``(H, W, 3)`` in [0, 1].

    ``threshold`` is the luminance step (in [0, 1]) an edge must have. Sobel gradients,
    then non-maximum suppression across the edge keeps a 1-px line.
    """
    img = np.asarray(rgb, dtype=np.float64)
    if img.ndim != 3 or 3 not in (img.shape[0], img.shape[-1]):
        raise ValueError(f"expected an rgb image (3, H, W) or (H, W, 3), got {img.shape}")
    if img.shape[0] == 3 and img.shape[-1] != 3:
        img = np.moveaxis(img, 0, -1)
    lum = img @ np.array([0.2126, 0.7152, 0.0722])
    # Sobel's response to a unit step is 4 (1 + 2 + 1), hence the scale.
    gx = ndimage.sobel(lum, axis=1, mode="nearest") / 4.0
    gy = ndimage.sobel(lum, axis=0, mode="nearest") / 4.0
    mag = np.hypot(gx, gy)
    # Quantise the gradient direction to 0/45/90/135 deg and keep local maxima along it.
    angle = (np.round(np.arctan2(gy, gx) / (np.pi / 4)).astype(int)) % 4
    pad = np.pad(mag, 1, mode="constant")
    h, w = mag.shape
    keep = np.zeros_like(mag, dtype=bool)
    for k, (dy, dx) in enumerate(((0, 1), (1, 1), (1, 0), (1, -1))):
        fwd = pad[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]
        bwd = pad[1 - dy:1 - dy + h, 1 - dx:1 - dx + w]
        keep |= (angle == k) & (mag >= fwd) & (mag > bwd)
    return keep & (mag > threshold)


def reference_lines(mesh, camera: Camera, crease_angle: float = 30.0,
                    depth_tol: float = DEPTH_TOL) -> np.ndarray:
    """(H, W) bool: the exact 1-px line drawing (silhouettes + creases) of a mesh by ray cast.

    ``mesh`` is a ``trimesh.Trimesh`` or its ``MeshCaster``.

    This is the reference line drawing the metrics compare against.
    """
    caster = caster_for(mesh)
    hits = raycast(caster, camera)
    return (silhouette_lines(hits, camera.eye, depth_tol, caster)
            | crease_lines(hits, crease_angle))


def smooth_depth(depth: np.ndarray, mask: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian-smoothed depth over the ``mask`` only (normalised convolution), 0 elsewhere.

    Splat depth carries pixel-scale bumps (each Gaussian adds its own mean's depth) that
    would otherwise read as creases. Depth jumps are blurred too, but by well under
    ``depth_tol`` of their size only next to the jump.
    """
    if sigma <= 0:
        return np.where(mask, depth, 0.0)
    weight = ndimage.gaussian_filter(mask.astype(np.float64), sigma, mode="constant")
    total = ndimage.gaussian_filter(np.where(mask, depth, 0.0), sigma, mode="constant")
    return np.where(mask, total / np.maximum(weight, 1e-12), 0.0)


def hits_from_depth(depth: np.ndarray, mask: np.ndarray, camera: Camera) -> Hits:
    """G-buffers rebuilt from a depth map (viewing-axis depth, ``mask`` = valid pixels).

    Normals come from one-sided differences of the back-projected points, choosing per axis
    the side whose depth is closer, so they do not smear across depth jumps. ``face`` is 0
    on every valid pixel (there are no triangles) and -1 elsewhere.
    """
    depth = np.asarray(depth, dtype=np.float64)
    mask = np.asarray(mask, dtype=bool)
    if depth.shape != (camera.height, camera.width) or mask.shape != depth.shape:
        raise ValueError(f"depth {depth.shape} and mask {mask.shape} must be the camera's "
                         f"(H, W) = {(camera.height, camera.width)}")
    rays = camera_rays(camera)
    depth = np.where(mask, depth, 0.0)
    points = camera.eye + depth[..., None] * rays
    far = np.where(mask, depth, np.inf)

    def tangent(axis):
        pad = [(1, 1) if k == axis else (0, 0) for k in range(2)]
        p = np.pad(points, pad + [(0, 0)], mode="edge")
        f = np.pad(far, pad, mode="constant", constant_values=np.inf)
        cut = [slice(None), slice(None)]
        prev, cur, nxt = ([*cut[:axis], slice(a, a + depth.shape[axis]), *cut[axis + 1:]]
                          for a in (0, 1, 2))
        with np.errstate(invalid="ignore"):  # inf - inf where both are misses
            gap_fwd = np.nan_to_num(np.abs(f[tuple(nxt)] - f[tuple(cur)]), nan=np.inf)
            gap_bwd = np.nan_to_num(np.abs(f[tuple(cur)] - f[tuple(prev)]), nan=np.inf)
        fwd = p[tuple(nxt)] - p[tuple(cur)]
        bwd = p[tuple(cur)] - p[tuple(prev)]
        return np.where((gap_fwd <= gap_bwd)[..., None], fwd, bwd)

    n = np.cross(tangent(1), tangent(0))
    length = np.linalg.norm(n, axis=-1, keepdims=True)
    normal = np.where(mask[..., None] & (length > 0), n / np.maximum(length, 1e-300), 0.0)
    # x right and y down make cross(dx, dy) point away from the viewer: turn it to face them.
    normal = np.where((np.einsum("...k,...k", normal, rays) > 0)[..., None], -normal, normal)
    return Hits(depth=depth, points=points * mask[..., None], normal=normal,
                face=np.where(mask, 0, -1), mask=mask, rays=rays)


def ink(lines: np.ndarray, width: float, sigma: float = 0.0) -> np.ndarray:
    """(H, W) ink coverage in [0, 1]: 1-px ``lines`` drawn ``width`` px wide, then blurred.

    Coverage falls off linearly over one pixel at the line's border (anti-aliasing). A blur
    of ``sigma`` px is renormalised by the peak it leaves on a straight line of that width,
    so coarse lines stay fully dark in their middle instead of fading.
    """
    lines = np.asarray(lines, dtype=bool)
    if width <= 0:
        raise ValueError(f"line width must be positive, got {width}")
    if not lines.any():
        return np.zeros(lines.shape)
    dist = ndimage.distance_transform_edt(~lines)
    out = np.clip(0.5 * width + 0.5 - dist, 0.0, 1.0)
    if sigma > 0:
        out = ndimage.gaussian_filter(out, sigma, mode="constant")
        out = np.clip(out / math.erf(max(width, 1.0) / (2.0 * math.sqrt(2.0) * sigma)), 0.0, 1.0)
    return out
