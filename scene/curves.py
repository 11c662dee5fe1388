"""VectorArt -> a Blender Curve object (and, for icons, its filled Coons patches), and back.

Transform: the object's ``matrix_world`` IS the normalised -> world transform, and the curve
data holds the raw normalised control points, so ``matrix_world @ point == transform @
control point`` exactly (up to float32 storage) and moving the object moves the art. The
driver and the exporters read the points back with ``read_curves`` (user edits count).

Handles: a path of s cubic segments is one BEZIER spline laid out as ``core.vector.bezier``
says; all handles are FREE, so Blender never moves them.

Rendering: strokes get a round bevel (uncapped) whose radius is half the stroke width at
the reference view (``PIXEL_SIZE``); icons have no stroke (bevel 0): their fill is a child
mesh object of Coons patches (``<name> fill``) with the colour in a ``Col`` attribute. Both
have the two material slots of ``scene.materials`` (visible, hidden).
"""
from __future__ import annotations

import math

import bpy
import numpy as np
from mathutils import Matrix

from ..core.vector.bezier import COONS_GRID, bezier_arrays, coons_patches, from_bezier
from . import driver_cache
from .materials import HIDDEN, VISIBLE, ensure_materials, material_names
from .objects import attach_child, fill_object, is_result
from .store import load_art_meta, store_art_meta

__all__ = ["CurveError", "write_curves", "write_points", "write_fill", "read_curves", "read_art",
           "ensure_materials_of", "set_path_visibility", "PIXEL_SIZE"]

# One pixel at the reference view (the 16 test views: radius 3.5, fov 0.55, 512 px) in
# normalised units at the object centre: stroke widths in pixels become bevel radii.
PIXEL_SIZE = 2.0 * 3.5 * math.tan(0.5 * 0.55) / 512.0


class CurveError(ValueError):
    """A curve object that does not hold Dream3DVG paths (wrong spline types or counts)."""


# -- art in -------------------------------------------------------------------------------

def _art_arrays(art) -> tuple[np.ndarray, str, np.ndarray, float]:
    """(points (n, m, 3) float64, style, colors (n, 4), stroke_width) of a VectorArt or its dict."""
    from ..core.vector.paths import STYLES

    if isinstance(art, dict):
        points, style = np.asarray(art["points"], dtype=np.float64), str(art["style"])
        colors, width = art.get("colors"), float(art.get("stroke_width", 3.0))
    else:
        points = art.points.detach().cpu().double().numpy()
        style, colors, width = art.style, art.colors.detach().cpu().numpy(), float(art.stroke_width)
    if style not in STYLES:
        raise CurveError(f"style must be one of {sorted(STYLES)}, got {style!r}")
    if points.ndim != 3 or points.shape[-1] != 3 or points.shape[0] == 0:
        raise CurveError(f"points must be (n_paths > 0, n_points, 3), got {points.shape}")
    closed = STYLES[style][0]
    m = points.shape[1]
    if (closed and (m < 3 or m % 3)) or (not closed and (m < 4 or (m - 1) % 3)):
        raise CurveError(f"a {style} path cannot have {m} control points")
    if not np.all(np.isfinite(points)):
        raise CurveError("control points contain NaN or Inf")
    if colors is None:
        colors = np.tile([0.5, 0.5, 0.5, 1.0] if closed else [0.0, 0.0, 0.0, 1.0], (len(points), 1))
    colors = np.asarray(colors, dtype=np.float32)
    if colors.shape != (len(points), 4):
        raise CurveError(f"colors must be ({len(points)}, 4), got {colors.shape}")
    return points, style, colors, width


def _closed(style: str) -> bool:
    from ..core.vector.paths import STYLES
    return STYLES[style][0]


# -- control points <-> bezier points ---------------------------------------------------------

def _spline_shape(points: np.ndarray, closed: bool) -> tuple[int, int]:
    m = points.shape[1]
    return points.shape[0], (m // 3 if closed else (m - 1) // 3 + 1)


def _cyclic_flags_match(cu, n: int, closed: bool) -> bool:
    if len(cu.splines) != n:
        return False
    flags = np.empty(n, dtype=bool)
    cu.splines.foreach_get("use_cyclic_u", flags)
    return bool(np.all(flags == closed))


def _rebuild_splines(cu, n: int, k: int, closed: bool) -> None:
    cu.splines.clear()
    for _ in range(n):
        spline = cu.splines.new("BEZIER")
        spline.bezier_points.add(k - 1)
        spline.use_cyclic_u = closed
        spline.resolution_u = 12
        for p in spline.bezier_points:
            p.handle_left_type = p.handle_right_type = "FREE"


def _set_points(cu, points: np.ndarray, closed: bool) -> None:
    # One flat float32 row per spline: the cheapest thing foreach_set takes (the live preview
    # rewrites every spline each tick).
    n = len(points)
    co, left, right = (np.ascontiguousarray(a, dtype=np.float32).reshape(n, -1)
                       for a in bezier_arrays(points, closed))
    for spline, c, hl, hr in zip(cu.splines, co, left, right):
        bp = spline.bezier_points
        bp.foreach_set("co", c)
        bp.foreach_set("handle_left", hl)
        bp.foreach_set("handle_right", hr)
    cu.update_tag()


def write_points(obj, points: np.ndarray) -> None:
    """Move the splines of result ``obj`` to the control points ``(n, m, 3)`` (normalised
    space) in place; the spline count and shape must match (``CurveError`` otherwise)."""
    cu = obj.data
    closed = bool(cu.splines[0].use_cyclic_u) if len(cu.splines) else False
    n, k = _spline_shape(points, closed)
    if not _cyclic_flags_match(cu, n, closed) or any(len(s.bezier_points) != k for s in cu.splines):
        raise CurveError(f"{obj.name!r}: {n} paths of {k} points do not fit its splines")
    _set_points(cu, points, closed)


def read_curves(obj) -> np.ndarray:
    """Control points ``(n, m, 3)`` float64 in normalised (object-local) space: the inverse
    of ``write_curves``, so edits made to the splines are honoured."""
    if obj is None or obj.type != "CURVE":
        raise CurveError(f"{getattr(obj, 'name', obj)!r} is not a curve object")
    splines = obj.data.splines
    if len(splines) == 0:
        raise CurveError(f"curve {obj.name!r} has no splines")
    k = len(splines[0].bezier_points)
    closed = bool(splines[0].use_cyclic_u)
    for j, s in enumerate(splines):
        if s.type != "BEZIER" or len(s.bezier_points) != k or bool(s.use_cyclic_u) != closed:
            raise CurveError(f"curve {obj.name!r}: spline {j} differs from spline 0 (all paths "
                             f"must be BEZIER splines of {k} points, cyclic={closed})")
    if k < (1 if closed else 2):
        raise CurveError(f"curve {obj.name!r}: splines have too few points ({k})")
    n = len(splines)
    arrays = {name: np.empty((n, k * 3), dtype=np.float32) for name in ("co", "handle_left", "handle_right")}
    for i, s in enumerate(splines):
        for name, arr in arrays.items():
            s.bezier_points.foreach_get(name, arr[i])
    co, left, right = (arrays[x].reshape(n, k, 3).astype(np.float64)
                       for x in ("co", "handle_left", "handle_right"))
    return from_bezier(co, left, right, closed)


def read_art(obj):
    """The ``VectorArt`` of a result object: its splines plus the stored style and colours
    (paths the user added take the first path's colour)."""
    import torch

    from ..core.vector.paths import VectorArt

    meta = load_art_meta(obj)
    points = read_curves(obj)
    colors = np.asarray(meta["colors"], dtype=np.float32)
    if len(colors) != len(points):
        colors = np.resize(colors if len(colors) else np.array([[0, 0, 0, 1]], np.float32),
                           (len(points), 4))
    if _closed(meta["style"]) != bool(obj.data.splines[0].use_cyclic_u):
        raise CurveError(f"curve {obj.name!r}: splines do not fit the stored style {meta['style']!r}")
    return VectorArt(torch.as_tensor(points, dtype=torch.float32), meta["style"],
                     torch.as_tensor(colors), meta["stroke_width"])


def ensure_materials_of(obj) -> None:
    """The two standard slots on a result and its fill (e.g. again after a bake)."""
    fill = fill_object(obj)
    ok = [m.name if m else None for m in obj.data.materials] == list(material_names(obj.name, False))
    if ok and (fill is None or [m.name if m else None for m in fill.data.materials]
               == list(material_names(obj.name, True))):
        return
    meta = load_art_meta(obj)
    closed = _closed(meta["style"])
    hidden = obj.dream3dvg.hidden_opacity
    ensure_materials(obj, (0.0, 0.0, 0.0, 1.0) if closed else meta["colors"][0], hidden)
    if fill is not None:
        ensure_materials(fill, (1.0, 1.0, 1.0, 1.0), hidden, fill=True)



# -- icon fills: Coons patches -----------------------------------------------------------------

def _write_fill(obj, points: np.ndarray, colors: np.ndarray, hidden_opacity: float):
    verts, quads = coons_patches(points)
    n, per = verts.shape[:2]
    child = fill_object(obj)
    me = child.data if child is not None else None
    if me is None or len(me.vertices) != n * per:
        new = bpy.data.meshes.new(f"{obj.name} fill")
        new.from_pydata(verts.reshape(-1, 3).tolist(), [], quads.tolist())
        new.update()
        if child is None:
            child = attach_child(obj, f"{obj.name} fill", new, "FILL")
        else:
            old, child.data = child.data, new
            bpy.data.meshes.remove(old)
        me = new
    else:
        me.vertices.foreach_set("co", verts.reshape(-1).astype(np.float32))
        me.update()
    attr = me.color_attributes.get("Col") or me.color_attributes.new("Col", "FLOAT_COLOR", "POINT")
    attr.data.foreach_set("color", np.repeat(colors, per, axis=0).astype(np.float32).ravel())
    child.matrix_parent_inverse.identity()
    child.matrix_basis.identity()
    ensure_materials(child, (1.0, 1.0, 1.0, 1.0), hidden_opacity, fill=True)
    return child


def write_fill(obj, art) -> None:
    """The fill mesh of an icon result from ``art``, on its own (see ``write_curves``)."""
    points, style, colors, _ = _art_arrays(art)
    if _closed(style) and points.shape[1] == 12:
        _write_fill(obj, points, colors, obj.dream3dvg.hidden_opacity)


# -- the writer -------------------------------------------------------------------------------------

def _collection(scene, collection):
    if collection is not None:
        return collection
    return (scene or bpy.context.scene).collection


def _apply_options(obj, options: dict) -> None:
    s = obj.dream3dvg
    for key, attr in (("tau_alpha", "tau_alpha"), ("a", "vote_a"), ("hidden_opacity", "hidden_opacity"),
                      ("split_segments", "split_segments"), ("driver_enabled", "driver_enabled"),
                      ("samples", "samples")):
        if key in options:
            setattr(s, attr, options[key])
    source = bpy.data.objects.get(options.get("source_name") or "")
    if source is not None:
        s.occluder = source


def write_curves(name: str, art, transform, scene=None, options: dict | None = None,
                 collection=None, fill: bool = True):
    """Create or update the result curve object ``name`` from ``art`` (a ``VectorArt`` or
    ``VectorArt.to_numpy()``); ``transform`` (4, 4) normalised -> world becomes its
    ``matrix_world`` when the object is new or the transform changed. Updating keeps the
    splines and writes their points in place when the path count and shape match (cheap:
    what the live preview does); otherwise the splines are rebuilt. ``options`` (tau_alpha,
    a, hidden_opacity, split_segments, driver_enabled, source_name) set the object's
    visibility settings when it is created. ``fill=False`` leaves an icon's fill mesh for a
    later ``write_fill`` (the live preview spreads the two over timer ticks). Returns the
    object."""
    points, style, colors, width = _art_arrays(art)
    closed = _closed(style)
    matrix = np.asarray(transform if transform is not None else np.eye(4), dtype=np.float64)
    if matrix.shape != (4, 4) or not np.all(np.isfinite(matrix)):
        raise CurveError(f"transform must be a finite 4x4 matrix, got shape {matrix.shape}")
    obj = bpy.data.objects.get(name)
    if obj is not None and not is_result(obj):
        raise CurveError(f"an object named {name!r} exists and is not a Dream3DVG result")
    created = obj is None
    if created:
        cu = bpy.data.curves.new(name, "CURVE")
        cu.dimensions = "3D"
        obj = bpy.data.objects.new(name, cu)
        _collection(scene, collection).objects.link(obj)
        obj.dream3dvg.is_result = True
        obj.dream3dvg.role = "CURVES"
        _apply_options(obj, options or {})
    cu = obj.data
    if created or not np.allclose(obj.dream3dvg.transform, matrix.ravel(), rtol=1e-6, atol=1e-7):
        obj.matrix_world = Matrix(matrix.tolist())  # rows, as numpy
        obj.dream3dvg.transform = tuple(matrix.ravel())
    n, k = _spline_shape(points, closed)
    try:  # in place; a spline of another type or point count makes foreach_set refuse
        if not _cyclic_flags_match(cu, n, closed):
            raise RuntimeError("spline count or cyclic flags differ")
        _set_points(cu, points, closed)
    except RuntimeError:
        _rebuild_splines(cu, n, k, closed)
        _set_points(cu, points, closed)
    cu.bevel_depth = 0.0 if closed else 0.5 * width * PIXEL_SIZE
    cu.bevel_resolution = 2
    # No caps: the tube is one flat colour seen from both sides, so open ends look the same,
    # and Blender rebuilds a third less geometry each time the driver changes a slot.
    cu.use_fill_caps = False
    store_art_meta(obj, style, colors, width)
    hidden = obj.dream3dvg.hidden_opacity
    ensure_materials(obj, colors[0] if not closed else (0.0, 0.0, 0.0, 1.0), hidden)
    if fill and closed and points.shape[1] == 12:
        _write_fill(obj, points, colors, hidden)
    driver_cache.curves_written(obj)
    return obj


def set_path_visibility(obj, visible: np.ndarray) -> bool:
    """Material slot per path (0 visible, 1 hidden) on the splines and the fill faces;
    writes only what changed. Returns whether the splines were written (the curve data is
    then tagged for an update)."""
    visible = np.asarray(visible, dtype=bool)
    cu = obj.data
    if len(visible) != len(cu.splines):
        raise CurveError(f"{len(visible)} verdicts for {len(cu.splines)} splines of {obj.name!r}")
    want = np.where(visible, VISIBLE, HIDDEN).astype(np.int32)
    have = np.empty(len(want), dtype=np.int32)
    cu.splines.foreach_get("material_index", have)
    wrote = False
    if not np.array_equal(have, want):
        cu.splines.foreach_set("material_index", want)
        cu.update_tag()
        wrote = True
    fill = fill_object(obj)
    if fill is not None:
        me = fill.data
        faces = np.repeat(want, COONS_GRID * COONS_GRID)
        if len(faces) == len(me.polygons):
            have_f = np.empty(len(faces), dtype=np.int32)
            me.polygons.foreach_get("material_index", have_f)
            if not np.array_equal(have_f, faces):
                me.polygons.foreach_set("material_index", faces)
                me.update_tag()
    return wrote

