"""Guidance from a mesh the user already has: exact depth, line drawings and flat icons.

Everything comes from an exact ray cast (embree) of the mesh after normalising it into the
unit sphere. Sketch targets are black line drawings on white (silhouettes + creases + the
borders of materials and flat paint + the ridges and valleys at the drawing's scale,
``core.guidance.features.ridge_lines``, coarse to fine,
see ``core.guidance.targets``); icon targets are flat-shaded colour images with a
few posterised shade levels, as a flat vector icon would be filled.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import trimesh

from ..camera import Camera
from ..gaussians.mesh_gaussians import surface_colors
from ..vector.palette import paint_classes, palette, snap
from .base import fit_unit_sphere, object_diameter
from .detail import DETAIL
from .features import feature_pieces, feature_polylines, join_features
from .lines import DEPTH_TOL, crease_map, luminance_lines, polyline_lines, silhouette_lines
from .raycast import Hits, MeshCaster, check_mesh, raycast
from .registry import configure, register
from .targets import BufferedGuidance, CoarseToFine, ViewBuffers, check_count, flat_shade, sample_seed

__all__ = ["MeshGuidance", "MeshConfig", "DEFAULT_COLOR"]

# Fill colour of a mesh without colours (a mid blue that keeps its shade levels apart).
DEFAULT_COLOR = (0.30, 0.55, 0.85)
ICON_POOL = 32  # training poses per phase of an icon (the splat guidance's pool)


def _face_colors(mesh: trimesh.Trimesh, colors=None) -> tuple[np.ndarray | None, np.ndarray | None]:
    """``(face (F, 3), corner (F, 3, 3) or None)`` colours in [0, 1]: from ``colors``, one RGB per
    face (F, 3) or per face corner (F, 3, 3), else the mesh's vertex colours (per corner),
    face colours or texture (at face centres, read as ``core.gaussians.from_mesh`` reads
    them); ``(None, None)`` for a mesh without any."""
    n = len(mesh.faces)
    corner = None
    if colors is not None:
        colors = np.asarray(colors, dtype=np.float64)
        if colors.shape not in ((n, 3), (n, 3, 3)) or not np.isfinite(colors).all():
            raise ValueError(f"colors must be finite RGB per face ({n}, 3) or per corner ({n}, 3, 3), "
                             f"got {colors.shape}")
        colors = np.clip(colors, 0.0, 1.0)
        corner = colors if colors.ndim == 3 else None
        return (colors.mean(1) if corner is not None else colors), corner
    kind = getattr(mesh.visual, "kind", None)
    if kind == "vertex":
        corner = np.asarray(mesh.visual.vertex_colors, dtype=np.float64)[:, :3][mesh.faces] / 255.0
        return corner.mean(1), corner
    if kind not in ("face", "texture"):
        return None, None
    return surface_colors(mesh, np.arange(n), np.full((n, 3), 1.0 / 3.0)), None


def _with_paint(groups: np.ndarray | None, face: np.ndarray | None, corner: np.ndarray | None,
                areas: np.ndarray, pairs: np.ndarray) -> np.ndarray | None:
    """The face ``groups`` (materials) split further by the flat paint of the colours
    (``paint_classes``; a gradient or a photograph splits nothing). Per-corner colours are
    classed per corner and a face takes its corners' majority: the faces a vertex-painted
    border blends across go to one side, not to a class of their own; per-face colours
    blended across a border (a texture's antialiased edge) join a side the same way
    (``pairs``: the mesh's adjacent faces)."""
    if corner is not None:
        classes = paint_classes(corner.reshape(-1, 3), np.repeat(areas / 3.0, 3))
        if classes is not None:
            c = classes.reshape(-1, 3)
            classes = np.where(c[:, 1] == c[:, 2], c[:, 1], c[:, 0])  # two of three agree, else the first
    else:
        classes = None if face is None else paint_classes(face, areas, pairs=pairs)
    if classes is None:
        return groups
    if groups is None:
        return classes
    return np.unique(np.stack([groups, classes], 1), axis=0, return_inverse=True)[1].reshape(-1).astype(np.int64)


def _check_groups(groups, n_faces: int) -> np.ndarray | None:
    """``groups`` as (n_faces,) int64 labels, None when absent or all one label."""
    if groups is None:
        return None
    labels = np.asarray(groups)
    if labels.shape != (n_faces,) or not np.issubdtype(labels.dtype, np.integer):
        raise ValueError(f"groups must be one integer label per face ({n_faces}), got {labels.dtype} {labels.shape}")
    return labels.astype(np.int64) if len(np.unique(labels)) > 1 else None


@dataclass
class MeshConfig:
    """The settings of a :class:`MeshGuidance` (its docstring says what each does)."""

    style: str = "sketch"
    crease_angle: float = 40.0
    schedule: CoarseToFine | None = None
    luminance: bool = False
    levels: int = 3
    palette_size: int = 6
    depth_tol: float = DEPTH_TOL
    cache_size: int = 16
    camera_pool: int | None = None
    detail: float = DETAIL


@register("mesh")
class MeshGuidance(BufferedGuidance):
    """Targets and exact depth from a ``trimesh.Trimesh``.

    The mesh is normalised into the unit sphere (bounding-box centre, farthest vertex at
    radius 1): ``.mesh`` is the normalised copy and ``.transform`` (4, 4) maps normalised
    coordinates back to the mesh's original frame. Cameras are in normalised space.

    Settings come as a :class:`MeshConfig` (``config``), any field given by keyword
    replacing the config's. ``style`` 'sketch' or 'icon'; ``crease_angle`` (deg) the finest crease threshold;
    ``schedule`` the coarse-to-fine ``CoarseToFine``; ``luminance`` adds colour-boundary
    lines to sketches; ``levels`` shade levels and ``palette_size`` colours of icons;
    ``depth_tol`` the relative depth error that makes an occluding contour
    (``lines.silhouette_lines``); ``cache_size`` views whose buffers are kept.

    ``camera_pool`` (None: ``ICON_POOL`` for icons, 0 for sketches) is the number of poses
    per phase the trainer's sampler draws from (``core.camera.CameraSampler.pool``): an
    icon's ray cast and shading cost more than its step's render, so each pose is cast
    once and served from the cache, which then holds a pool and ``cache_size`` more.

    ``detail``: the drawing's scale (share of the object's diameter) at which the ridges and
    valleys of sketch targets are found (0: none); the trainer's ``SketchConfig.detail``
    should be the same, as its strokes start on those lines.

    ``groups``: one integer label per face of ``mesh`` (its material slots, as Blender's
    reader passes them), or None. ``colors``: RGB in [0, 1] per face (F, 3) or per face
    corner (F, 3, 3) (Blender's colour attribute or materials' colours), None: the mesh's
    own vertex colours, face colours or texture. Icons fill with those colours
    (``DEFAULT_COLOR`` without any). A sketch draws where the label changes and where flat
    paint changes colour (``.face_groups``; ``paint_classes``: a gradient or a photographic
    texture is no paint; ``boundary_polylines``): a painted iris or a lip's edge is a line
    from every view, though the shape has none there.
    """

    Config = MeshConfig

    def __init__(self, mesh: trimesh.Trimesh, config: MeshConfig | None = None, groups=None, colors=None,
                 **settings):
        cfg = self.config = configure(MeshConfig, config, settings)
        check_mesh(mesh)
        self.face_groups = _check_groups(groups, len(mesh.faces))
        pool = cfg.camera_pool
        self._camera_pool = int((ICON_POOL if cfg.style == "icon" else 0) if pool is None else pool)
        self._setup(cfg.style, cfg.crease_angle, cfg.schedule, cfg.cache_size + self._camera_pool, cfg.levels)
        self.luminance = bool(cfg.luminance)
        self.depth_tol = float(cfg.depth_tol)
        # Only vertices that faces use: stray unreferenced ones must not shrink the object.
        centre, scale = fit_unit_sphere(mesh.vertices[np.unique(mesh.faces)])
        self.transform = np.eye(4)
        self.transform[:3, :3] *= scale
        self.transform[:3, 3] = centre
        self.mesh = mesh.copy()
        self.mesh.apply_transform(np.linalg.inv(self.transform))
        self._caster = MeshCaster(self.mesh)
        painted, corners = _face_colors(mesh, colors)
        shades = np.tile(np.asarray(DEFAULT_COLOR), (len(mesh.faces), 1)) if painted is None else painted
        self._face_color = snap(shades, palette(shades, self.mesh.area_faces, cfg.palette_size))
        self.detail = float(cfg.detail)
        # Lines the sketch targets draw besides silhouettes and creases (the crease map's):
        # the borders of the materials and of the flat paint, ridges and valleys.
        self.ridges, self._features = [], None
        if cfg.style != "icon":
            self.face_groups = _check_groups(_with_paint(self.face_groups, painted, corners, self.mesh.area_faces,
                                                         self.mesh.face_adjacency),
                                             len(mesh.faces))
            scale = self.detail * object_diameter(self.mesh)
            creases, others = feature_pieces(self.mesh, self.crease_angle, scale, self.face_groups)
            self.ridges = [p for p, _ in others]
            self._features = (scale, creases + others)  # the strokes start on them (``feature_lines_at``)

    @classmethod
    def from_inputs(cls, inputs: dict, style: str, device: str = "cpu", progress=None) -> "MeshGuidance":
        """From world-space ``{"vertices" (V, 3), "faces" (F, 3)}`` and optionally the
        ``"detail"`` scale, ``"crease_angle"`` (degrees), ``"groups"`` (F,) and ``"colors"`` (F, 3)
        or (F, 3, 3) (ray casting: on the CPU; quick to prepare, so no ``progress``)."""
        return cls(trimesh.Trimesh(vertices=inputs["vertices"], faces=inputs["faces"], process=False),
                   style=style, detail=inputs.get("detail", DETAIL), groups=inputs.get("groups"),
                   colors=inputs.get("colors"), crease_angle=float(inputs.get("crease_angle", MeshConfig.crease_angle)))

    @property
    def camera_pool(self) -> int:
        """Training poses per camera phase (``core.camera.CameraSampler.pool``)."""
        return self._camera_pool

    @property
    def surface_mesh(self) -> trimesh.Trimesh:
        return self.mesh

    def feature_lines_at(self, scale: float) -> list[tuple[np.ndarray, float]]:
        """``core.guidance.features.feature_polylines`` of ``.mesh`` at ``scale`` (a length)
        with this guidance's crease angle and face groups; at the targets' own scale, from
        the pieces the targets were drawn from (found once)."""
        if self._features is not None and scale == self._features[0]:
            return join_features(self._features[1], scale)
        return feature_polylines(self.mesh, self.crease_angle, scale, self.face_groups)

    @property
    def caster(self) -> MeshCaster:
        """The embree scene of ``.mesh``: reuse it for ``raycast`` / ``point_visibility``."""
        return self._caster

    def hits(self, camera: Camera) -> Hits:
        """The full ray-cast G-buffers of ``camera`` (not cached).

        Icons shade with normals smoothed across edges flatter than ``crease_angle``, so
        curved parts get smooth shade bands rather than the tessellation's facets.
        """
        smooth = self.crease_angle if self.style == "icon" else None
        return raycast(self._caster, camera, smooth_angle=smooth)

    def _build(self, camera: Camera) -> ViewBuffers:
        hits = self.hits(camera)
        depth = hits.depth.astype(np.float32)
        base = self._face_color[np.maximum(hits.face, 0)]
        if self.style == "icon":
            color = np.where(hits.mask[..., None], flat_shade(hits, camera, base, self.levels), 1.0)
            return ViewBuffers(depth=depth, mask=hits.mask, color=color.astype(np.float32))
        detail = polyline_lines(self.ridges, camera, hits)
        if self.luminance:
            detail |= luminance_lines(np.where(hits.mask[..., None], base, 1.0)) & hits.mask
        return ViewBuffers(
            depth=depth, mask=hits.mask,
            silhouette=silhouette_lines(hits, camera.eye, self.depth_tol, self._caster),
            crease_cos=crease_map(hits).astype(np.float32), detail=detail)

    def initial_points(self, n: int, generator: torch.Generator) -> np.ndarray:
        """(n, 3) area-uniform samples of the normalised mesh's surface."""
        points, _ = trimesh.sample.sample_surface(self.mesh, check_count(n),
                                                  seed=sample_seed(generator))
        return np.asarray(points, dtype=np.float64)
