"""Guidance from a Gaussian splat (a 3DGS capture): renders give targets and depth.

The splat is rendered with ``core.gaussians.render``, its round Gaussians flattened onto
the surface first (``core.surface_gaussians``: their blur would otherwise widen every
occluding edge, in the targets and in the depth visibility reads; flat Gaussians, as in
most trained captures, are left as they are). Sketch targets are line drawings made from
the render: silhouettes from alpha (> ``alpha_threshold``) and from depth jumps,
creases from normals estimated from the front layer's rendered depth
(``SplatGuidance.front_depth``), and luminance edges of the colour
render (the detail a photo-like capture has and a bare depth map lacks). Icon targets are
the colour render snapped to a small palette and shaded in a few flat bands by the
depth-derived normals (as mesh icons are), on white. Both go coarse to fine as in
``core.guidance.targets``.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from scipy import ndimage

from ..camera import Camera
from .base import fit_unit_sphere
from .lines import (DEPTH_TOL, crease_map_central, hits_from_depth, luminance_lines,
                    silhouette_lines, smooth_depth)
from ..surface_gaussians import flatten_round
from .targets import (BufferedGuidance, CoarseToFine, ViewBuffers, check_count, flat_shade,
                      palette, snap)

__all__ = ["SplatGuidance", "normalise_gaussians"]

# Depth smoothing (px at 256 px wide) before normals are estimated, and the size (px at
# 256) under which crease/detail pieces count as noise: splat depth is bumpy at pixel scale.
DEPTH_SIGMA = 2.0
SPECK = 6
# Relative depth behind the rendered depth beyond which a Gaussian belongs to a farther
# layer (the splat is normalised into the unit sphere, seen from ~3.5: about 0.15 units).
LAYER_GAP = 0.05


def _fit_points(g, min_opacity: float, keep_fraction: float) -> np.ndarray:
    """Means that define the object's extent: opaque ones, without the farthest floaters."""
    means = g.means.detach().cpu().double().numpy()
    opaque = g.opacities().detach().cpu().numpy() >= min_opacity
    pts = means[opaque] if opaque.any() else means
    if len(pts) >= 100 and keep_fraction < 1.0:
        r = np.linalg.norm(pts - np.median(pts, axis=0), axis=1)
        pts = pts[r <= np.quantile(r, keep_fraction)]
    return pts


def normalise_gaussians(g, min_opacity: float = 0.05, keep_fraction: float = 0.99):
    """(normalised Gaussians, transform (4, 4) normalised -> original frame).

    The extent is fitted to the means of Gaussians with opacity >= ``min_opacity``, minus
    the ``1 - keep_fraction`` farthest from the median (captures carry stray floaters that
    would otherwise shrink the object). Means are translated and scaled, log-scales shifted
    by -log(scale); rotations, opacities and colours are unchanged.
    """
    from ..gaussians import Gaussians
    if not isinstance(g, Gaussians):
        raise ValueError(f"expected core.gaussians.Gaussians, got {type(g).__name__}")
    if g.n == 0:
        raise ValueError("the splat has no Gaussians")
    g.check_finite()
    centre, scale = fit_unit_sphere(_fit_points(g, min_opacity, keep_fraction))
    transform = np.eye(4)
    transform[:3, :3] *= scale
    transform[:3, 3] = centre
    g = g.detach()
    c = torch.as_tensor(centre, dtype=g.means.dtype, device=g.means.device)
    tensors = g.tensors()
    tensors["means"] = (g.means - c) / scale
    tensors["log_scales"] = g.log_scales - math.log(scale)
    return Gaussians(**tensors), transform


class SplatGuidance(BufferedGuidance):
    """Targets and depth from a Gaussian splat (``core.gaussians.Gaussians``).

    ``.gaussians`` are the normalised Gaussians (inside the unit sphere) and ``.transform``
    (4, 4) maps normalised coordinates back to the splat's frame. ``alpha_threshold`` is the
    coverage that counts as the object for lines; ``luminance_threshold`` the luminance step
    of colour edges (None: no colour edges); other options as in ``MeshGuidance``.
    """

    def __init__(self, gaussians, style: str = "sketch", crease_angle: float = 30.0,
                 schedule: CoarseToFine | None = None, alpha_threshold: float = 0.5,
                 luminance_threshold: float | None = 0.1, palette_size: int = 6, levels: int = 3,
                 depth_tol: float = DEPTH_TOL, cache_size: int = 16):
        if not (0.0 < alpha_threshold < 1.0):
            raise ValueError(f"alpha_threshold must be in (0, 1), got {alpha_threshold}")
        self._setup(style, crease_angle, schedule, cache_size, levels)
        self.alpha_threshold = float(alpha_threshold)
        self.luminance_threshold = luminance_threshold
        self.depth_tol = float(depth_tol)
        self._gaussians, self.transform = normalise_gaussians(gaussians)
        # Targets and depth come from the splat with its round Gaussians flattened onto
        # the surface (core.surface_gaussians): their blur would widen every occluding edge.
        self._surface = flatten_round(self._gaussians)
        # One palette for all views (from the Gaussians' colours, weighted by how much each
        # covers: opacity x disc area), so a colour region keeps its colour across views.
        g = self._gaussians
        cover = (g.opacities() * g.scales().prod(1) ** (2.0 / 3.0)).detach().double().cpu().numpy()
        self._palette = palette(g.colors().detach().double().cpu().numpy().clip(0.0, 1.0),
                                cover, int(palette_size))

    @property
    def gaussians(self):
        return self._gaussians

    def render(self, camera: Camera) -> dict:
        """``core.gaussians.render`` on white, without gradients, of the normalised splat
        with its round Gaussians flattened: the render targets and depth are made from."""
        from ..gaussians import render
        with torch.no_grad():
            return render(self._surface, camera, background=1.0)

    def front_depth(self, camera: Camera, depth: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """(H, W) depth of the front layer only, given the full render's ``depth`` and
        ``mask`` (numpy, camera-axis depth in normalised units).

        Where the front layer has small holes between its Gaussians (coverage ~0.9 there)
        the far side fills them, so alpha stays ~1 but the alpha-weighted depth is pulled
        towards the far side in blotches that read as creases. Gaussians whose centre lies
        more than ``LAYER_GAP`` (relative) behind the full depth at their own pixel are the
        far side: rendering without them gives the front layer's depth, used wherever that
        layer alone covers the pixel more than ``alpha_threshold`` (elsewhere, e.g. just
        beside an occluding contour, the full depth stays).
        """
        from ..gaussians import Gaussians, render
        from ..splatting import project
        g = self._surface
        with torch.no_grad():
            z, xy, _, _ = project(g, camera)
        z, xy = z.double().cpu().numpy(), xy.double().cpu().numpy()
        col, row = np.floor(xy[:, 0]).astype(int), np.floor(xy[:, 1]).astype(int)
        on = (col >= 0) & (col < camera.width) & (row >= 0) & (row < camera.height)
        ahead = np.full(g.n, np.inf)
        hit = on.copy()
        hit[on] = mask[row[on], col[on]]
        ahead[hit] = depth[row[hit], col[hit]]
        keep = torch.as_tensor(z <= ahead * (1.0 + LAYER_GAP), device=g.means.device)
        if bool(keep.all()):
            return depth
        front = Gaussians(**{k: v[keep] for k, v in g.tensors().items()})
        with torch.no_grad():
            out = render(front, camera, background=1.0)
        covered = out["alpha"].double().cpu().numpy() > self.alpha_threshold
        return np.where(covered & mask, out["depth"].double().cpu().numpy(), depth)

    def _build(self, camera: Camera) -> ViewBuffers:
        out = self.render(camera)
        rgb = out["rgb"].permute(1, 2, 0).double().cpu().numpy().clip(0.0, 1.0)
        alpha = out["alpha"].double().cpu().numpy()
        mask = alpha > self.alpha_threshold
        depth = self.front_depth(camera, out["depth"].double().cpu().numpy(), mask)
        scale = camera.width / 256.0
        hits = hits_from_depth(smooth_depth(depth, mask, DEPTH_SIGMA * scale), mask, camera)
        alpha32 = alpha.astype(np.float32)
        if self.style == "icon":
            # Un-composite from the white page first, so soft edges snap to the object colour.
            a = alpha[..., None]
            own = np.clip((rgb - (1.0 - a)) / np.maximum(a, 1e-3), 0.0, 1.0)
            flat = snap(own, self._palette)
            shaded = flat_shade(hits, camera, flat, self.levels)
            # The soft edge of the coverage, in shaded palette colours, over the white page.
            color = np.where(mask[..., None], shaded, flat) * a + (1.0 - a)
            return ViewBuffers(depth=depth.astype(np.float32), mask=mask,
                               color=color.astype(np.float32), alpha=alpha32)
        detail = None
        if self.luminance_threshold is not None:
            # Only inside the object: at its border the outline is a silhouette already.
            inner = ndimage.binary_erosion(mask, iterations=2)
            detail = luminance_lines(rgb, self.luminance_threshold) & inner
        return ViewBuffers(
            depth=depth.astype(np.float32), mask=mask,
            silhouette=silhouette_lines(hits, camera.eye, self.depth_tol),
            crease_cos=crease_map_central(hits).astype(np.float32),
            detail=detail, alpha=alpha32, speck=max(2, int(round(SPECK * scale))))

    def initial_points(self, n: int, generator: torch.Generator) -> np.ndarray:
        """(n, 3) Gaussian means drawn with probability proportional to opacity."""
        n = check_count(n)
        if not isinstance(generator, torch.Generator):
            raise ValueError("initial_points needs a torch.Generator")
        weights = self._gaussians.opacities().detach().double().cpu()
        idx = torch.multinomial(weights, n, replacement=True, generator=generator)
        return self._gaussians.means.detach()[idx].double().cpu().numpy()
