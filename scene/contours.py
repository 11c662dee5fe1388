"""The view-dependent contour layer in Blender: a ``Contours`` curve object per result.

``core.visibility.contours`` gives the visible occluding contours of the guidance mesh for one camera
in that camera's pixels: the polylines of the mesh's contour generator (``.polylines``) and
the cubic Béziers fitted to them (``__call__``, what the SVG export writes). The layer is
placed here as flat 2D paths in a plane parallel to the image, ``NEAR_FACTOR`` x the
camera's near clip in front of the eye, rather than as 3D polylines on the surface, because:

- it is exact: a plane parallel to the image maps onto the pixels by a scale and a shift
  (an affine map), so every point placed there projects back onto its own pixel position;
- the core has already removed the occluded parts: a contour on the surface would be half
  buried in the mesh it outlines (it lies exactly where the surface turns away), while in
  front of the near plane nothing can hide what the core found visible;
- a stroke width in pixels is one bevel radius for the whole layer (depth / focal per px).

The paths are the polylines, as POLY splines, not the fitted cubics: a triangle mesh's
contour *is* a polyline (the cubics approximate it within 0.4 px for a compact SVG), and
Blender would cut the cubics back into line segments to draw them anyway, so the fit (three
quarters of the layer's time per camera move on a 20k-face mesh, bench/driver.py) buys the
viewport nothing. The exported SVG's cubics lie within the core's fit tolerance of them.

The price of the view plane: the layer belongs to one camera (seen from elsewhere it is a
tiny drawing just in front of that camera), which is what a per-camera layer is; the
driver rewrites it whenever the camera moves, and a bake keeps one per frame.

The object is a child of the result (role ``CONTOURS``); its splines hold result-local
points (the child's own matrix is the identity, as for the split copy), so it follows the
result's ``matrix_world`` like the strokes; a result scaled non-uniformly gives its child
the matrix that makes it a similarity of the world (``driver.contour_frame``), so the view
plane stays flat to the camera and the line as wide across as along. It renders like the strokes: a round bevel and a
flat emission material (``scene.materials.stroke_material``), so Workbench, EEVEE and Cycles
all draw it.
"""
from __future__ import annotations

import bpy
import numpy as np

from .materials import stroke_material
from .objects import attach_child, child, remove_curve_child

__all__ = ["contours_object", "write_contours", "remove_contours", "contour_points",
           "hex_color", "NEAR_FACTOR", "BAKED_ROLE"]

NEAR_FACTOR = 1.05   # the plane sits this far past the near clip: drawn, never clipped
BAKED_ROLE = "BAKED_CONTOURS"


def contours_object(obj, role: str = "CONTOURS"):
    """The live contour child of result ``obj`` (or None)."""
    return child(obj, role)


def hex_color(rgb) -> str:
    """``#rrggbb`` of a linear RGB colour in [0, 1] (the SVG ``contour_color``)."""
    return "#" + "".join(f"{round(255 * min(max(float(c), 0.0), 1.0)):02x}" for c in rgb[:3])


def _distinct(points: np.ndarray, closed: bool) -> np.ndarray:
    """``points`` without repeats (joined pieces share their end points; a loop may end on
    its start): a zero-length segment has no direction to bevel along."""
    keep = np.r_[True, np.abs(np.diff(points, axis=0)).max(1) > 1e-6]
    if closed and len(points) > 2 and np.abs(points[-1] - points[0]).max() <= 1e-6:
        keep[-1] = False
    return points[keep]


def contour_points(polylines, camera, depth: float | None) -> list[tuple[np.ndarray, bool]]:
    """Each pixel polyline ``(points (n, 2), closed)`` as ``(points (n', 3), closed)`` in the
    space of ``camera`` (a ``core.camera.Camera`` with an orthonormal ``c2w``), on the plane
    ``depth`` in front of its eye (None: each point at its own depth, a third column);
    repeated points dropped, lone points too."""
    paths = [(p, c) for p, c in ((_distinct(np.asarray(p, dtype=np.float64), bool(c)), c)
                                 for p, c in polylines) if len(p) >= 2]
    if not paths:
        return []
    flat = np.concatenate([p for p, _ in paths])
    d = flat[:, 2] if depth is None else np.full(len(flat), float(depth))
    # Pixels (x right, y down) -> camera space (x right, y up, looking along -z), all at once.
    scale = d / camera.focal
    cam = np.stack([(flat[:, 0] - 0.5 * camera.width) * scale, (0.5 * camera.height - flat[:, 1]) * scale,
                    -d], 1)
    points = cam @ camera.c2w[:3, :3].T + camera.c2w[:3, 3]
    pieces = np.split(points, np.cumsum([len(p) for p, _ in paths])[:-1])
    return [(q, bool(c) and len(q) > 2) for q, (_, c) in zip(pieces, paths)]


def _shape(cu) -> list[tuple[int, bool]]:
    return [(len(s.points), bool(s.use_cyclic_u)) for s in cu.splines]


def _rebuild(cu, shape) -> None:
    cu.splines.clear()
    for count, closed in shape:
        spline = cu.splines.new("POLY")
        spline.points.add(count - 1)
        spline.use_cyclic_u = closed


def _new_child(obj, name: str, role: str):
    cu = bpy.data.curves.new(name, "CURVE")
    cu.dimensions = "3D"
    layer = attach_child(obj, name, cu, role)
    layer.matrix_parent_inverse.identity()
    layer.matrix_basis.identity()
    return layer


def write_contours(obj, polylines, camera, depth: float, width_px: float, rgb, frame=None,
                   role: str = "CONTOURS", name: str | None = None):
    """Write the pixel ``polylines`` of ``camera`` (orthonormal, see ``contour_points``, in
    the result's space mapped by ``frame``: the child's own matrix, None the identity) into
    the live contour child of ``obj`` (created when missing), or with another ``role`` (a
    bake's frame) into a new child ``name``: children are found by role, never by name.
    Splines are rebuilt only when their count or lengths change. Returns the child."""
    name = name or f"{obj.name} contours"
    layer = contours_object(obj, role) if role == "CONTOURS" else None
    if layer is None:
        layer = _new_child(obj, name, role)
    if frame is not None and not np.allclose(np.array(layer.matrix_basis), frame, rtol=0.0, atol=1e-9):
        layer.matrix_basis = [list(row) for row in frame]
    cu = layer.data
    pieces = contour_points(polylines, camera, depth)
    shape = [(len(p), closed) for p, closed in pieces]
    if _shape(cu) != shape:
        _rebuild(cu, shape)
    for spline, (points, _) in zip(cu.splines, pieces):
        co = np.ones((len(points), 4), dtype=np.float32)  # POLY points are (x, y, z, w)
        co[:, :3] = points
        spline.points.foreach_set("co", co.ravel())
    # as the strokes: one flat colour, open ends look the same (set only when they differ:
    # each assignment runs its update, and the layer is rewritten on every camera move)
    bevel = float(np.float32(0.5 * width_px * depth / camera.focal))  # as Blender stores it
    for key, value in (("bevel_depth", bevel), ("bevel_resolution", 2),
                       ("use_fill_caps", False)):
        if getattr(cu, key) != value:
            setattr(cu, key, value)
    rgba = [*[float(c) for c in rgb[:3]], 1.0]
    mat = bpy.data.materials.get(f"{obj.name} contour")
    if mat is None or list(mat.get("dream3dvg_rgba", ())) != rgba:  # unchanged: no shading update
        mat = stroke_material(f"{obj.name} contour", rgba, 1.0)
    if [m for m in cu.materials] != [mat]:
        cu.materials.clear()
        cu.materials.append(mat)
    cu.update_tag()
    return layer


def remove_contours(obj, role: str = "CONTOURS") -> int:
    """Delete the contour children of ``obj`` with ``role`` (and their data); returns how many."""
    layers = [c for c in obj.children if c.type == "CURVE" and c.dream3dvg.role == role]
    mats = {m for layer in layers for m in layer.data.materials if m is not None}
    for layer in layers:
        remove_curve_child(layer)
    for mat in mats:  # its name follows the result's: a rename would leave it behind
        if mat.users == 0:
            bpy.data.materials.remove(mat)
    return len(layers)
