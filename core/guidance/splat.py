"""Guidance from a Gaussian splat (a 3DGS capture): renders give targets and depth.

The splat is rendered with ``core.gaussians.render``, its round Gaussians flattened onto
the surface first (``core.gaussians.surface_gaussians``: their blur would otherwise widen every
occluding edge, in the targets and in the depth visibility reads; flat Gaussians, as in
most trained captures, are left as they are). Sketch targets are line drawings made from
the render: silhouettes from alpha (> ``alpha_threshold``) and from depth jumps,
creases from normals estimated from the front layer's rendered depth
(``SplatGuidance.front_depth``), and the boundaries between the colour render's coarse
regions (``SplatGuidance.region_lines``: the parts a two-colour object has and a bare depth
map lacks, but not the texture of a capture, which luminance edges would draw speck by
speck). Icon targets are
the colour render snapped to a small palette and shaded in a few flat bands by the
depth-derived normals (as mesh icons are), on white. Both go coarse to fine as in
``core.guidance.targets``.
"""
from __future__ import annotations

import itertools
import logging
import math
from dataclasses import dataclass

import numpy as np
import torch
from scipy import ndimage
from scipy.spatial import cKDTree

from ..camera import Camera
from ..gaussians import Gaussians, render
from ..gaussians.capture import MIN_OPACITY, object_and_ground
from ..gaussians.splat_lod import merge_small
from ..gaussians.splatting import project
from ..gaussians.surface_gaussians import flatten_round, surface_normals
from ..parallel_views import map_views
from ..vector.palette import palette, snap
from ..vector.paths import VectorArt
from ..vector.surface_lift import SurfaceSample, oriented_normals
from .base import fit_unit_sphere
from .chains import lift_chain, pixel_chains, settle_on_views
from .detail import DETAIL, OBJECT_SIZE, check_detail, detail_depth, detail_px
from .features import _runs_away_from, join_lines
from .lines import DEPTH_TOL, _densify, crease_map_central, hits_from_depth, silhouette_lines
from .registry import configure, register
from .targets import BufferedGuidance, CoarseToFine, ViewBuffers, check_count, flat_shade

__all__ = ["SplatGuidance", "SplatConfig", "normalise_gaussians", "GROUNDS", "ground_settings"]

log = logging.getLogger(__name__)

# Relative depth behind the rendered depth beyond which a Gaussian belongs to a farther
# layer (the splat is normalised into the unit sphere, seen from ~3.5: about 0.15 units).
LAYER_GAP = 0.05
# Views (px) that orient the Gaussians' normals for the surface sample (each normal need
# only know which side of its surface the object's outside is), and how far behind a
# view's front depth a centre still counts as seen (normalised units: ~2 footprints).
ORIENT_SIZE = 96
ORIENT_TOL = 0.02
# Colour regions (the detail lines): palette labels are pooled over a Gaussian window of
# REGION_SIGMA px (at 256 px wide), or GRAIN footprints of the splat's median Gaussian if
# wider (texture is never finer than a Gaussian: pooled over a few it is a mixture); a
# pixel takes the label that covers more than DOMINANT of its window, else it is texture
# (a speckled capture is one texture region, not thousands of specks). A region whose
# core -- what is left after eroding it by the window's sigma -- covers less than
# MIN_REGION of the object is merged into its nearest neighbour: specks, and the networks
# of them and thin bands along a boundary that erode away, are not parts. Measured on
# speckled spheres (random black/white per Gaussian, tests/core/test_splat_regions.py): a
# 1-grain window lets blobs of the texture through in most views, 2 grains in 1 of 3, 2.5
# in none of 32; 3 keeps a margin and still draws a two-colour sphere's boundary.
REGION_SIGMA = 3.0
GRAIN = 3.0
DOMINANT = 0.75
MIN_REGION = 0.02
# Regions are told apart by colour with the shading divided out (``shading_free``): a
# donut's dough, lit from one side, split into two palette colours and its icing edge was
# no boundary from above. SHADE_FLOOR keeps black apart from white (their chromaticity is one).
SHADE_FLOOR = 0.1
# Palette colours of the regions closer than this (shading-free units: tan and pink are
# 0.15 apart, one tan lit and in shadow 0.01) are one colour: k-means splits a shaded part
# into several when the splat has fewer colours than the palette has places.
SAME_COLOUR = 0.04
# The finest crease strokes draw. 55 cleans a capture's sprinkles and drips further, but
# the Detail's closing splits a cube's 90-degree edge into two 45-degree turns: 30 keeps them.
CREASE_ANGLE = 30.0
# A stroke sample farther than this share of the object's size from every opaque Gaussian
# (opacity >= OPAQUE) lies in empty space (``SplatGuidance.on_object``).
NEAR = 0.02
OPAQUE = 0.5
# A capture of more Gaussians than this is rendered with its small ones merged per cell of
# MERGE_CELL (normalised units: a pixel at the object's centre in a 256 px view is 0.0077;
# ``core.gaussians.splat_lod``): a render of 624k Gaussians took 4.8 s, of the 129k left 1.3 s.
MERGE_ABOVE = 250_000
MERGE_CELL = 0.0075
# Poses per phase of the training cameras (CameraSampler.pool), chosen by measurement
# (README: splat guidance).
CAMERA_POOL = 32
# Below one 8-bit level, no Gaussian (nor a few stacked) shows in a render.
VISIBLE_OPACITY = 1.0 / 255.0
# The cached views beside a camera pool: the trainer's 16 line views (strokes laid and
# judged from) and their antipodes (the visibility vote's), the 16 test views and theirs
# (the export). With 16 the line views' antipodes were rendered twice (a 45k donut: 16 views
# of ~0.6 s each), at about 1 MB a view at 256 px.
EXTRA_VIEWS = 64
# What a capture's ground plane becomes (the demo's and the batch's --ground, the Splat
# source's Ground): left out, kept as Gaussians, or left out and drawn as its horizon line.
GROUNDS = ("drop", "keep", "horizon")


def ground_settings(choice: str) -> dict:
    """The ``SplatConfig`` settings (``ground``, ``horizon``) of a ``GROUNDS`` choice."""
    if choice not in GROUNDS:
        raise ValueError(f"ground must be one of {', '.join(GROUNDS)}, got {choice!r}")
    return {"ground": choice != "keep", "horizon": choice == "horizon"}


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
    if not isinstance(g, Gaussians):
        raise ValueError(f"expected core.gaussians.Gaussians, got {type(g).__name__}")
    if g.n == 0:
        raise ValueError("the splat has no Gaussians")
    g.check_finite()
    most = float(g.opacities().max())
    if most < VISIBLE_OPACITY:  # it renders as a blank image, and opacity-weighted sampling has no weight
        raise ValueError(f"every Gaussian of the splat is transparent (highest opacity {most:.3g}, "
                         f"below {VISIBLE_OPACITY:.3g}): there is nothing to draw")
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


def _normalised_plane(plane, transform: np.ndarray) -> np.ndarray:
    """``(2, 3)``: the plane ``(point, normal)`` of the splat's frame in the normalised space
    that ``transform`` maps to it (points by its inverse, normals by its transpose)."""
    point, normal = plane
    inverse = np.linalg.inv(transform)
    normal = transform[:3, :3].T @ normal
    return np.stack([inverse[:3, :3] @ point + inverse[:3, 3], normal / np.linalg.norm(normal)])


def _own_colour(rgb: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """(H, W, 3) the object's colour un-composited from the white page (soft edges keep it)."""
    a = alpha[..., None]
    return np.clip((rgb - (1.0 - a)) / np.maximum(a, 1e-3), 0.0, 1.0)


def shading_free(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) colours with most of their shading divided out: ``rgb / (r + g + b + SHADE_FLOOR)``
    (a surface in light and in shadow gets nearly one value; black stays apart from white)."""
    rgb = np.asarray(rgb, dtype=np.float64)
    return rgb / (rgb.sum(-1, keepdims=True) + SHADE_FLOOR)


def region_palette(colors: np.ndarray, weights: np.ndarray, k: int) -> np.ndarray:
    """At most ``k`` shading-free colours (``shading_free``) that stand for ``colors (N, 3)``,
    none within ``SAME_COLOUR`` of a heavier one (``targets.palette``, then merged)."""
    free = shading_free(colors)
    centres = palette(free, weights, k)
    nearest = np.argmin(((free[:, None] - centres[None]) ** 2).sum(-1), axis=1)
    mass = np.bincount(nearest, weights=np.clip(weights, 0.0, None), minlength=len(centres))
    kept = []
    for i in np.argsort(-mass):
        if all(np.linalg.norm(centres[i] - centres[j]) >= SAME_COLOUR for j in kept):
            kept.append(i)
    return centres[kept]


def pooled_labels(colour: np.ndarray, mask: np.ndarray, centres: np.ndarray, sigma: float,
                  dominant: float = DOMINANT) -> tuple[np.ndarray, np.ndarray]:
    """``(labels (H, W) int, share (K, H, W))``: per pixel of ``mask`` the share of a Gaussian
    window of ``sigma`` px (the object's pixels only) each palette colour (``centres``, K)
    covers, and the label (index into ``centres``) covering more than ``dominant`` of it,
    ``len(centres)`` (texture) where none does, -1 off the object."""
    nearest = np.argmin(((colour[..., None, :] - centres) ** 2).sum(-1), axis=-1)
    onehot = (nearest[None] == np.arange(len(centres))[:, None, None]) & mask
    window = ndimage.gaussian_filter(mask.astype(np.float64), sigma)
    share = ndimage.gaussian_filter(onehot.astype(np.float64), (0, sigma, sigma))
    share /= np.maximum(window, 1e-9)
    labels = np.where(share.max(0) > dominant, share.argmax(0), len(centres))
    return np.where(mask, labels, -1), share


def _regions(labels: np.ndarray):
    """(H, W) int id of each connected region of equal ``labels`` (-1 off them), their count."""
    ids, count = np.full(labels.shape, -1), 0
    for value in np.unique(labels[labels >= 0]):
        regions, n = ndimage.label(labels == value)
        ids = np.where(regions > 0, regions - 1 + count, ids)
        count += n
    return ids, count


def merge_small_regions(labels: np.ndarray, core_px: int, min_pixels: float) -> np.ndarray:
    """``labels`` (-1 off the object) with every connected region whose core (the region
    eroded by ``core_px`` from its other regions, not from the object's outline) has fewer
    than ``min_pixels`` pixels relabelled as its nearest kept region; all one region when
    none is kept. A part seen edge-on (a donut's icing from below: a band under the
    outline) is thin but no fringe between two colours: the outline does not wear it away."""
    kept = np.zeros(labels.shape, dtype=bool)
    for value in np.unique(labels[labels >= 0]):
        regions, count = ndimage.label(labels == value)
        cores = regions > 0
        if core_px > 0:
            cores &= ndimage.binary_erosion(cores | (labels < 0), iterations=core_px)
        sizes = ndimage.sum(cores, regions, np.arange(1, count + 1))
        kept |= np.isin(regions, 1 + np.flatnonzero(sizes >= min_pixels))
    if not kept.any():
        return np.where(labels >= 0, 0, -1)
    _, (rows, cols) = ndimage.distance_transform_edt(~kept, return_indices=True)
    return np.where(labels >= 0, labels[rows, cols], -1)


def colour_parts(labels: np.ndarray, share: np.ndarray) -> np.ndarray:
    """(H, W) int: the part each pixel of the merged ``labels`` (-1 off the object) belongs
    to, as the palette colour the part is mostly made of. A region's part is the colour most
    of its pixels' windows hold most of (a sprinkled icing's is its pink, a speckled
    texture's one of its two colours); each other palette colour joins the part whose regions
    hold most of it (the sprinkles join the icing). Each pixel then takes the part whose
    colours cover most of its window: two parts meet where each covers half of it, so the
    line sits on the boundary however textured either side is."""
    ids, count = _regions(labels)
    inside = ids >= 0
    main = share.argmax(0)[inside]
    k = len(share)
    votes = np.zeros((count, k))
    np.add.at(votes, (ids[inside], main), 1.0)
    identity = votes.argmax(1)                                           # per region
    mass = np.stack([np.bincount(ids[inside], weights=share[c][inside], minlength=count) for c in range(k)], 1)
    owner = identity[mass.argmax(0)]                                     # per palette colour
    parts = np.unique(identity)
    cover = np.stack([share[owner == part].sum(0) for part in parts])
    return np.where(inside, parts[cover.argmax(0)], -1)


def region_boundaries(labels: np.ndarray, inner: np.ndarray) -> np.ndarray:
    """(H, W) bool 1-px lines where a pixel's label differs from its right or lower
    neighbour's, both pixels inside ``inner``."""
    lines = np.zeros(labels.shape, dtype=bool)
    for axis in (0, 1):
        a, b = [slice(None)] * 2, [slice(None)] * 2
        a[axis], b[axis] = slice(None, -1), slice(1, None)
        a, b = tuple(a), tuple(b)
        lines[a] |= (labels[a] != labels[b]) & inner[a] & inner[b]
    return lines


@dataclass
class SplatConfig:
    """The settings of a :class:`SplatGuidance` (its docstring says what each does)."""

    style: str = "sketch"
    crease_angle: float = CREASE_ANGLE
    schedule: CoarseToFine | None = None
    alpha_threshold: float = 0.5
    min_region: float | None = MIN_REGION
    palette_size: int = 6
    levels: int = 3
    depth_tol: float = DEPTH_TOL
    camera_pool: int = CAMERA_POOL
    cache_size: int | None = None
    detail: float = DETAIL
    crop: tuple | None = None
    floaters: bool = True
    ground: bool = True
    horizon: bool = False
    min_opacity: float = MIN_OPACITY

    def __post_init__(self):
        check_detail(self.detail)
        if self.horizon and not self.ground:
            raise ValueError("horizon draws the ground that is left out: it needs ground=True")
        if self.crop is not None and np.shape(self.crop) != (4, 4):
            raise ValueError(f"crop must be None or a 4x4 matrix (the box's), got shape {np.shape(self.crop)}")
        if not 0.0 <= self.min_opacity < 1.0:
            raise ValueError(f"min_opacity must be in [0, 1), got {self.min_opacity}")
        if not (0.0 < self.alpha_threshold < 1.0):
            raise ValueError(f"alpha_threshold must be in (0, 1), got {self.alpha_threshold}")
        if self.min_region is not None and not (0.0 <= self.min_region < 1.0):
            raise ValueError(f"min_region must be None or in [0, 1), got {self.min_region}")


@register("splat")
class SplatGuidance(BufferedGuidance):
    """Targets and depth from a Gaussian splat (``core.gaussians.Gaussians``).

    ``.gaussians`` are the normalised Gaussians (inside the unit sphere) and ``.transform``
    (4, 4) maps normalised coordinates back to the splat's frame. Settings come as a
    :class:`SplatConfig` (``config``), any field given by keyword replacing the config's.
    ``alpha_threshold`` is the
    coverage that counts as the object for lines; ``min_region`` the share of the object's
    area a colour region needs (``merge_small_regions``) for its boundaries to be drawn as
    detail lines (None: no detail lines); other options as in ``MeshGuidance``.
    ``detail`` is the smallest feature worth a line, a share of the object's size
    (``core.guidance.detail``): depth and outline are smoothed at that scale for the targets and the
    contour layer, and smaller line pieces and contours are dropped. A capture is cut to
    its object first (``core.gaussians.capture.object_mask``): ``crop`` (None or a 4x4 matrix mapping
    the cube [-1, 1]^3 onto a box, in the splat's frame), ``min_opacity``, ``floaters``
    (drop stray Gaussians and clusters apart from the object), ``ground`` (drop a
    ground plane the object stands on) and ``horizon`` (keep that plane, normalised, as
    ``horizon_plane``: ``(2, 3)``, a point and the unit normal towards the object, or None
    without a ground; the result draws it as a horizon line, ``core.visibility.horizon``).

    The Gaussians never change during a run, so each view is rendered once: ``camera_pool``
    is the number of poses per phase the trainer's sampler draws from
    (``core.camera.CameraSampler.pool``; 0: new cameras every step) and the view cache holds
    a pool and ``EXTRA_VIEWS`` more unless ``cache_size`` says otherwise.
    """

    Config = SplatConfig
    parallel_builds = True  # a view is a render and numpy maps of read-only state

    def __init__(self, gaussians, config: SplatConfig | None = None, progress=None, **settings):
        cfg = self.config = configure(SplatConfig, config, settings)
        # Preparation takes minutes for a capture of millions: each phase is reported.
        self.progress = progress or (lambda phase, done, total: None)
        self.camera_pool = int(cfg.camera_pool)
        self._setup(cfg.style, cfg.crease_angle, cfg.schedule,
                    self.camera_pool + EXTRA_VIEWS if cfg.cache_size is None else cfg.cache_size, cfg.levels)
        self.alpha_threshold = float(cfg.alpha_threshold)
        self.min_region = cfg.min_region
        self.depth_tol = float(cfg.depth_tol)
        self.detail = float(cfg.detail)
        self.progress("clean", 0, 1)
        kept, plane = self._object(gaussians, cfg)
        self.progress("normalise", 0, 1)
        self._gaussians, self.transform = normalise_gaussians(kept)
        self.horizon_plane = None if plane is None or not cfg.horizon else _normalised_plane(plane, self.transform)
        # Targets and depth come from the splat with its round Gaussians flattened onto
        # the surface (core.gaussians.surface_gaussians): their blur would widen every occluding edge.
        rendered = self._gaussians
        if rendered.n > MERGE_ABOVE:
            self.progress("merge", 0, 1)
            rendered = merge_small(rendered, MERGE_CELL)
            log.info("splat: %d Gaussians rendered as %d", self._gaussians.n, rendered.n)
        self.progress("flatten", 0, 1)
        self._surface = flatten_round(rendered)
        # One palette for all views (from the Gaussians' colours, weighted by how much each
        # covers: opacity x disc area), so a colour region keeps its colour across views.
        g = self._gaussians
        cover = (g.opacities() * g.scales().prod(1) ** (2.0 / 3.0)).detach().double().cpu().numpy()
        colors = g.colors().detach().double().cpu().numpy().clip(0.0, 1.0)
        self._palette = palette(colors, cover, int(cfg.palette_size))
        self._regions = region_palette(colors, cover, int(cfg.palette_size))
        self._opaque = None  # the KD-tree of on_object, built on first use
        # The median Gaussian's radius (normalised units): the finest grain a texture has.
        self._footprint = float(self._surface.scales().max(1).values.median())
        self._built = 0  # views rendered so far (progress of the targets)
        self.progress("flatten", 1, 1)

    @staticmethod
    def _object(g, cfg: SplatConfig):
        """The Gaussians of the object alone (``core.gaussians.capture.object_and_ground``: crop,
        opacity, ground, floaters), ``g`` itself when all are, and the ground's plane or None."""
        if not isinstance(g, Gaussians):
            raise ValueError(f"expected core.gaussians.Gaussians, got {type(g).__name__}")
        if g.n == 0:
            raise ValueError("the splat has no Gaussians")
        g.check_finite()
        keep, plane = object_and_ground(g.means.detach().cpu().numpy(), g.opacities().detach().cpu().numpy(),
                                        cfg.crop, cfg.min_opacity, cfg.floaters, cfg.ground)
        log.info("splat: %d of %d Gaussians are the object", int(keep.sum()), g.n)
        if keep.all():
            return g, plane
        rows = torch.as_tensor(np.flatnonzero(keep), device=g.means.device)
        return Gaussians(**{k: v.detach()[rows] for k, v in g.tensors().items()}), plane

    @classmethod
    def from_inputs(cls, inputs: dict, style: str, device: str = "cpu", progress=None) -> "SplatGuidance":
        """From ``{"gaussians": Gaussians.to_numpy() arrays}`` and optionally the ``"detail"``
        scale, the ``"crop"`` box (4x4, the splat's frame) and ``"ground"`` (one of ``GROUNDS``;
        rendered on the CPU); ``progress`` hears of each phase and view built."""
        return cls(Gaussians.from_numpy(inputs["gaussians"]), style=style, detail=inputs.get("detail", DETAIL),
                   crop=inputs.get("crop"), progress=progress, **ground_settings(inputs.get("ground", "drop")))

    @property
    def gaussians(self):
        return self._gaussians

    def surface_sample(self, seed: int = 0) -> SurfaceSample:
        """The flattened Gaussians' centres with their surface normals (the least-spread
        axis of their neighbours), each turned towards those of 14 views (a cube's faces
        and corners) that see it in their front layer (``core.vector.surface_lift.oriented_normals``).
        ``seed`` is unused: the sample is the Gaussians themselves."""
        means = self._surface.means.detach().double().cpu().numpy()
        normals = surface_normals(means, np.ones(len(means), dtype=bool))
        directions = np.array([d for d in itertools.product((-1.0, 0.0, 1.0), repeat=3)
                               if sum(map(abs, d)) in (1.0, 3.0)])  # the faces and corners of a cube
        eyes = [3.5 * d / np.linalg.norm(d) for d in directions]
        seen = map_views(self._seen_centres, eyes)
        return SurfaceSample(means, oriented_normals(means, normals, np.array(eyes), np.array(seen)))

    def _seen_centres(self, eye: np.ndarray) -> np.ndarray:
        """(N,) bool: the flattened Gaussians whose centres a view from ``eye`` (towards the
        origin) sees in its front layer."""
        up = (0.0, 1.0, 0.0) if abs(eye[2]) > 0 and not eye[:2].any() else (0.0, 0.0, 1.0)
        camera = Camera.look_at(eye, (0.0, 0.0, 0.0), up, 0.55, ORIENT_SIZE, ORIENT_SIZE)
        out = self.render(camera)
        mask = out["alpha"].double().cpu().numpy() > self.alpha_threshold
        depth = self.front_depth(camera, out["depth"].double().cpu().numpy(), mask)
        z, ahead = self._depth_at_centres(camera, depth, mask)
        return z <= ahead + ORIENT_TOL

    def on_object(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: ``points (N, 3)`` (normalised) within ``NEAR`` of the object's size of
        the centre of an opaque Gaussian (opacity >= ``OPAQUE``): not in empty space."""
        if self._opaque is None:
            g = self._gaussians
            self._opaque = cKDTree(g.means.detach().double().cpu().numpy()[
                g.opacities().detach().cpu().numpy() >= OPAQUE])
        return self._opaque.query(np.asarray(points, dtype=np.float64).reshape(-1, 3))[0] <= NEAR * OBJECT_SIZE

    def strokes_on_object(self, art: VectorArt, k: int = 32) -> VectorArt:
        """``art`` without the sketch strokes any of whose ``k`` samples lies in empty space
        (``on_object``): a stroke across a donut's hole draws nothing of the object from
        any view (the trainer's hook for finished strokes); at least one stroke stays."""
        samples = art.sample(k).detach().cpu().double().numpy()
        inside = self.on_object(samples.reshape(-1, 3)).reshape(art.n_paths, k).mean(1)
        keep = inside == 1.0
        if not keep.any():
            keep[int(np.argmax(inside))] = True
        return art if keep.all() else art.subset(torch.as_tensor(np.flatnonzero(keep)))

    def render(self, camera: Camera) -> dict:
        """``core.gaussians.render`` on white, without gradients, of the normalised splat
        with its round Gaussians flattened: the render targets and depth are made from."""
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
        g = self._surface
        z, ahead = self._depth_at_centres(camera, depth, mask)
        keep = torch.as_tensor(z <= ahead * (1.0 + LAYER_GAP), device=g.means.device)
        if bool(keep.all()):
            return depth
        front = Gaussians(**{k: v[keep] for k, v in g.tensors().items()})
        with torch.no_grad():
            out = render(front, camera, background=1.0)
        covered = out["alpha"].double().cpu().numpy() > self.alpha_threshold
        return np.where(covered & mask, out["depth"].double().cpu().numpy(), depth)

    def _depth_at_centres(self, camera: Camera, depth: np.ndarray, mask: np.ndarray):
        """Per flattened Gaussian, ``(N,)`` each: its centre's depth and ``depth`` at the
        pixel it falls on (inf off ``mask``)."""
        with torch.no_grad():
            z, xy, _, _ = project(self._surface, camera)
        z, xy = z.double().cpu().numpy(), xy.double().cpu().numpy()
        col, row = np.floor(xy[:, 0]).astype(int), np.floor(xy[:, 1]).astype(int)
        hit = (col >= 0) & (col < camera.width) & (row >= 0) & (row < camera.height)
        hit[hit] = mask[row[hit], col[hit]]
        ahead = np.full(len(z), np.inf)
        ahead[hit] = depth[row[hit], col[hit]]
        return z, ahead

    def _build(self, camera: Camera) -> ViewBuffers:
        self._built += 1
        # The pool and the extra views are what a run expects; the line and test views (and
        # their antipodes) can come on top: the total then grows with them, never "111/96".
        self.progress("views", self._built, max(self._built, self.camera_pool + EXTRA_VIEWS))
        out = self.render(camera)
        rgb = out["rgb"].permute(1, 2, 0).double().cpu().numpy().clip(0.0, 1.0)
        alpha = out["alpha"].double().cpu().numpy()
        mask = alpha > self.alpha_threshold
        depth = self.front_depth(camera, out["depth"].double().cpu().numpy(), mask)
        # Lines at the scale of the drawing: depth and outline smoothed at the Detail.
        hits = hits_from_depth(*detail_depth(depth, mask, camera, self.detail), camera)
        alpha32 = alpha.astype(np.float32)
        if self.style == "icon":
            # Un-composite from the white page first, so soft edges snap to the object colour.
            flat = snap(_own_colour(rgb, alpha), self._palette)
            shaded = flat_shade(hits, camera, flat, self.levels)
            # The soft edge of the coverage, in shaded palette colours, over the white page.
            a = alpha[..., None]
            color = np.where(mask[..., None], shaded, flat) * a + (1.0 - a)
            return ViewBuffers(depth=depth.astype(np.float32), mask=mask,
                               color=color.astype(np.float32), alpha=alpha32)
        detail = None if self.min_region is None else self.region_lines(camera, rgb, alpha, mask)
        return ViewBuffers(
            depth=depth.astype(np.float32), mask=mask,
            silhouette=silhouette_lines(hits, camera.eye, self.depth_tol),
            crease_cos=crease_map_central(hits).astype(np.float32),
            detail=detail, alpha=alpha32, speck=max(2, int(round(2.0 * detail_px(camera, self.detail)))))

    def region_lines(self, camera: Camera, rgb: np.ndarray, alpha: np.ndarray,
                     mask: np.ndarray) -> np.ndarray:
        """(H, W) bool: boundaries between the colour regions of ``camera``'s render
        (labels of a palette of shading-free colours, ``region_palette``, pooled over a
        window of ``REGION_SIGMA`` or ``GRAIN``, regions under ``min_region`` of the object
        merged away, the rest gathered into ``colour_parts``), inside the object only: at
        its border the outline is a silhouette already."""
        scale = camera.width / 256.0
        sigma = max(REGION_SIGMA * scale, GRAIN * self._footprint * camera.focal / np.linalg.norm(camera.eye))
        labels, share = pooled_labels(shading_free(_own_colour(rgb, alpha)), mask, self._regions, sigma)
        core, least = max(1, round(sigma)), self.min_region * mask.sum()
        parts = colour_parts(merge_small_regions(labels, core, least), share)
        return region_boundaries(merge_small_regions(parts, core, least), ndimage.binary_erosion(mask, iterations=2))

    def feature_lines(self, cameras) -> list[tuple[np.ndarray, float]]:
        """``[(points (m, 3), salience), ...]``: the colour-region boundaries (``region_lines``)
        of ``cameras`` as 3D polylines (``core.guidance.chains``: each piece's longest pixel
        path lifted with the front-layer depth, cut where the depth jumps by the Detail, moved
        along its rays within the Detail onto the other views' boundaries), the parts a view
        shares with an earlier one left out and the rest joined where one runs on into another
        (``core.guidance.features.join_lines``); salience 1 (length alone
        ranks them). The strokes a splat's sketch starts from (a donut's icing edge)."""
        size = self.detail * OBJECT_SIZE
        found = [(camera, buf) for camera in cameras if (buf := self.buffers(camera)).detail is not None]
        views = [(camera, ndimage.distance_transform_edt(~buf.detail), buf.depth, buf.mask) for camera, buf in found]
        lines, kept = [], []
        for camera, buf in found:
            tree = cKDTree(np.concatenate(kept)) if kept else None
            for chain in pixel_chains(buf.detail, max(2, buf.speck)):
                for run in lift_chain(chain, buf.depth, camera, size):
                    for piece in _runs_away_from(settle_on_views(run, camera.eye, views, size), tree, size):
                        if np.linalg.norm(np.diff(piece, axis=0), axis=1).sum() >= 2.0 * size:
                            # Points a tenth of the Detail apart: a stroke of several cubics fitted
                            # to a chain of a dozen pixels overshot it (a 0.2-long arc, a 2.5-long stroke).
                            lines.append((_densify(piece, 0.1 * size), 1.0))
                            kept.append(piece)
        # A view's piece stops a Detail short of an earlier view's piece of the same line: one
        # line again (the donut's icing edge: 17 arcs, 6 lines; at 3 Details some joined wrongly).
        return join_lines(lines, 1.5 * size)

    def initial_points(self, n: int, generator: torch.Generator) -> np.ndarray:
        """(n, 3) Gaussian means drawn with probability proportional to opacity."""
        n = check_count(n)
        if not isinstance(generator, torch.Generator):
            raise ValueError("initial_points needs a torch.Generator")
        weights = self._gaussians.opacities().detach().double().cpu()
        idx = torch.multinomial(weights, n, replacement=True, generator=generator)
        return self._gaussians.means.detach()[idx].double().cpu().numpy()
