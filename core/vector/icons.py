"""What makes icons flat-design: loops started from the guidance's colour regions, a small
palette, and a shape term against slivers.

Regions (``regions_init``): each view's target, posterised to the palette, splits into
connected regions of one colour (``scipy.ndimage.label``); the paths are shared among the
regions of all views by area, a region with several paths is cut into pieces of about equal
area (k-means of its pixels), and each piece becomes a loop on the ellipse of its second
moments, lifted onto the object with the view's depth, filled with the region's colour. So
a fresh loop already covers a part of one colour where the target has it, instead of a
random small disc.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from scipy import ndimage
from scipy.cluster.vq import kmeans2

from ..camera import Camera, project_many
from .palette import palette, snap
from .paths import VectorArt

__all__ = ["target_palette", "regions_init", "sliver_penalty", "PALETTE_SIZE", "SLIVER_QUOTIENT"]

PALETTE_SIZE = 8         # flat-design icons use a few colours (issue 12: <= 8)
SLIVER_QUOTIENT = 0.15   # loops whose projection is thinner than this (4 pi A / P^2) are pushed fatter
_MIN_REGION = 0.002      # regions under this share of the image are specks, not parts
_ELLIPSE = 1.6           # semi-axes in standard deviations (2: the ellipse of a uniform ellipse)


def _views(guidance, cameras) -> list[tuple[Camera, np.ndarray, np.ndarray, np.ndarray]]:
    """Per camera: (camera, target (H, W, 3) at progress 1, depth (H, W), object mask). The
    target is the unblurred flat image where the guidance keeps one (``buffers``): the
    anti-aliasing blur of its edges would add mixed colours to the palette."""
    out = []
    for cam in cameras:
        if hasattr(guidance, "buffers"):
            target = np.asarray(guidance.buffers(cam).color, dtype=np.float64)
        else:
            target = guidance.targets([cam], 1.0)[0].permute(1, 2, 0).double().numpy()
        depth, alpha = (np.asarray(t, dtype=np.float64) for t in guidance.depth(cam))
        out.append((cam, target, depth, (alpha > 0.5) & (depth > 0)))
    return out


def target_palette(guidance, cameras, k: int = PALETTE_SIZE) -> np.ndarray:
    """``(<= k, 3)`` colours of the object's pixels in the guidance's targets (progress 1)
    seen from ``cameras``: ``palette.palette`` of them, weighted by pixel count."""
    return _pixel_palette(_views(guidance, cameras), k)


def _pixel_palette(views, k: int) -> np.ndarray:
    pixels = np.concatenate([t[m] for _, t, _, m in views])
    return palette(pixels, np.ones(len(pixels)), k)


def _unproject(cam: Camera, uv: np.ndarray, z: np.ndarray) -> np.ndarray:
    """World points ``(N, 3)`` at pixel positions ``uv (N, 2)`` and viewing depths ``z``."""
    k = cam.intrinsics()
    cv = np.stack([(uv[:, 0] - k[0, 2]) / k[0, 0] * z, (uv[:, 1] - k[1, 2]) / k[1, 1] * z, z], 1)
    to_world = np.linalg.inv(cam.view_matrix_cv())
    return cv @ to_world[:3, :3].T + to_world[:3, 3]


def _regions(target: np.ndarray, mask: np.ndarray, centres: np.ndarray):
    """(colour index, pixel coordinates (N, 2) as x, y) of each connected one-colour region."""
    flat = snap(target[mask], centres)
    index = np.full(mask.shape, -1)
    index[mask] = np.argmin(((flat[:, None] - centres[None]) ** 2).sum(-1), axis=1)
    min_px = _MIN_REGION * mask.size
    for c in range(len(centres)):
        labels, n = ndimage.label(index == c)
        for lab in range(1, n + 1):
            y, x = np.nonzero(labels == lab)
            if len(x) >= min_px:
                yield c, np.stack([x + 0.5, y + 0.5], 1)


def _shares(areas: np.ndarray, n: int) -> np.ndarray:
    """``n`` paths shared by area (largest remainders; every path goes to some region)."""
    quota = areas / areas.sum() * n
    count = np.floor(quota).astype(int)
    count[np.argsort(-(quota - count), kind="stable")[:n - count.sum()]] += 1
    return count


def _ellipse_loop(xy: np.ndarray, depth: np.ndarray, region: np.ndarray, cam: Camera) -> np.ndarray:
    """(12, 3) control points: 12 points on the moment ellipse of pixels ``xy``, each lifted
    with the depth of the nearest pixel of ``region`` (H, W) bool."""
    mean = xy.mean(0)
    evals, evecs = np.linalg.eigh(np.cov(xy.T) + 0.25 * np.eye(2))
    angle = np.arange(12) / 12 * 2 * math.pi
    uv = mean + (_ELLIPSE * np.sqrt(evals) * np.stack([np.cos(angle), np.sin(angle)], 1)) @ evecs.T
    near = ndimage.distance_transform_edt(~region, return_distances=False, return_indices=True)
    col = np.clip(np.floor(uv[:, 0]).astype(int), 0, region.shape[1] - 1)
    row = np.clip(np.floor(uv[:, 1]).astype(int), 0, region.shape[0] - 1)
    z = depth[near[0][row, col], near[1][row, col]]
    return _unproject(cam, uv, z)


def regions_init(guidance, cameras, n_paths: int, generator: torch.Generator,
                 k: int = PALETTE_SIZE, stroke_width: float = 0.0) -> VectorArt | None:
    """``n_paths`` loops from the guidance's colour regions seen from ``cameras`` (see the
    module docstring), or None when the targets show no region."""
    views = _views(guidance, cameras)
    centres = _pixel_palette(views, k)
    regions = [(v, c, xy) for v, (_, t, _, m) in enumerate(views) for c, xy in _regions(t, m, centres)]
    if not regions:
        return None
    counts = _shares(np.array([len(xy) for *_, xy in regions], dtype=np.float64), n_paths)
    seed = int(torch.randint(0, 2 ** 31 - 1, (1,), generator=generator))
    loops, colours = [], []
    for (v, c, xy), count in zip(regions, counts):
        if count == 0:
            continue
        cam, _, depth, _ = views[v]
        region = np.zeros(depth.shape, dtype=bool)
        region[(xy[:, 1] - 0.5).astype(int), (xy[:, 0] - 0.5).astype(int)] = True
        piece = np.zeros(len(xy), dtype=int) if count == 1 else \
            kmeans2(xy, min(count, len(xy)), minit="++", seed=seed)[1]
        for p in range(count):
            part = xy[piece == p] if np.any(piece == p) else xy
            loops.append(_ellipse_loop(part, depth, region, cam))
            colours.append([*centres[c], 1.0])
    return VectorArt(torch.as_tensor(np.stack(loops), dtype=torch.float32), "icon",
                     torch.as_tensor(np.array(colours), dtype=torch.float32), stroke_width)


# An outline that turns sharper than this (degrees) between samples doubles back: a spike
# poking out of a loop that is fat overall, which the quotient alone does not see.
SPIKE_TURN = 120.0


def sliver_penalty(art: VectorArt, cameras, k: int = 48, quotient: float = SLIVER_QUOTIENT) -> torch.Tensor:
    """Mean over views and loops of ``max(0, quotient - 4 pi |A| / P^2)`` of each loop's
    projection (``k`` samples, shoelace area, polygon length), plus the mean over its
    samples of how far the outline's turn there exceeds ``SPIKE_TURN`` (in cosine): it
    pushes needles, self-crossing loops (whose lobes cancel in the signed area) and
    spikes on fat loops towards clean shapes."""
    xy, _ = project_many(cameras, art.sample(k))                  # (B, n, k, 2)
    step = xy.roll(-1, dims=-2) - xy
    area = 0.5 * (xy[..., 0] * step[..., 1] - xy[..., 1] * step[..., 0]).sum(-1).abs()
    length = step.norm(dim=-1)
    q = 4.0 * math.pi * area / (length.sum(-1) ** 2 + 1e-6)
    ahead = step.roll(-1, dims=-2)
    turn = (step * ahead).sum(-1) / (length * length.roll(-1, dims=-1) + 1e-9)   # cosine
    return torch.relu(quotient - q).mean() + torch.relu(math.cos(math.radians(SPIKE_TURN)) - turn).mean()
