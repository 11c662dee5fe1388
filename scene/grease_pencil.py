"""A result as a Grease Pencil object (Blender 4.3+, Grease Pencil v3): line work that
Blender's own Grease Pencil tools style, animate and export.

``Convert to Grease Pencil`` gives a sketch one Grease Pencil child (role ``PENCIL``) with
three layers: **Strokes** (the visible pieces), **Hidden** (the hidden ones, at the
result's *Hidden Opacity* as the layer's opacity) and **Contours** (the contour layer).
Each stroke piece is what Export SVG draws for the same camera, sampled by
``core.vector.pencil`` so that its projection stays within 0.5 px of the Bézier; its radius gives
the result's width in pixels of that camera (``0.5 * width * depth / focal``), so a
render, a Grease Pencil SVG export and our SVG agree. The contour layer lies on the surface it
outlines (a hair in front of it, each point on its own pixel's ray), as Line Art's strokes
do, so its width and its occlusion by other objects come out right in Grease Pencil's own
renders and exports.

The driver keeps the drawing current on every camera or frame change, in one keyframe
(live); Bake writes one keyframe per frame into the same layers (one object for any
range). Grease Pencil modifiers (Thickness, Noise, Tint, Build, Time Offset) then apply as
to any drawing. Icons (filled loops) are not converted.
"""
from __future__ import annotations

import bpy
import numpy as np

from .contours import contour_points
from .objects import attach_child, child

__all__ = ["supported", "pencil_object", "ensure_pencil", "write_frame", "clear_frames",
           "remove_pencil", "LAYERS", "ROLE", "TOLERANCE_PX"]

ROLE = "PENCIL"
LAYERS = ("Strokes", "Hidden", "Contours")
TOLERANCE_PX = 0.5   # a drawn point's largest distance from the projected Bézier
SURFACE_OFFSET = 0.01  # contours sit this share of their depth in front of the surface


def supported() -> bool:
    """Grease Pencil v3 (Blender 4.3+); 4.2 keeps results as curves only."""
    return hasattr(bpy.data, "grease_pencils_v3")


def pencil_object(obj):
    """The Grease Pencil child of result ``obj``, or None."""
    return child(obj, ROLE, "GREASEPENCIL")


def _material(name: str, rgba) -> bpy.types.Material:
    """A flat stroke material of Grease Pencil (created once per name, its colour kept)."""
    mat = bpy.data.materials.get(name)
    if mat is None or not mat.is_grease_pencil:
        mat = bpy.data.materials.new(name)
        bpy.data.materials.create_gpencil_data(mat)
    mat.grease_pencil.color = [float(c) for c in rgba[:4]]
    mat.grease_pencil.show_fill = False
    return mat


def ensure_pencil(obj):
    """The Grease Pencil child of sketch result ``obj``, created with its three layers when
    missing. Raises ValueError for an icon or a Blender without Grease Pencil v3."""
    if not supported():
        raise ValueError("Grease Pencil output needs Blender 4.3 or newer (Grease Pencil v3)")
    if obj.data.splines and obj.data.splines[0].use_cyclic_u:
        raise ValueError(f"{obj.name!r} is an icon: only sketches convert to Grease Pencil")
    pencil = pencil_object(obj)
    if pencil is None:
        data = bpy.data.grease_pencils_v3.new(f"{obj.name} pencil")
        pencil = attach_child(obj, f"{obj.name} pencil", data, ROLE)
        pencil.matrix_parent_inverse.identity()
        pencil.matrix_basis.identity()
        for name in LAYERS:
            data.layers.new(name)
    return pencil


def _frame_drawing(layer, frame: int):
    existing = next((f for f in layer.frames if f.frame_number == frame), None)
    return (existing or layer.frames.new(frame)).drawing


def _write_layer(layer, frame: int, lines: list[tuple[np.ndarray, np.ndarray, int]]) -> None:
    """Replace the strokes of ``layer`` on ``frame`` by ``lines`` = [(points (m, 3), radius
    (m,), material index)]."""
    drawing = _frame_drawing(layer, frame)
    if len(drawing.strokes):
        drawing.remove_strokes()
    lines = [ln for ln in lines if len(ln[0]) >= 2]
    if not lines:
        return
    drawing.add_strokes([len(p) for p, _, _ in lines])
    attrs = drawing.attributes
    attrs["position"].data.foreach_set(
        "vector", np.concatenate([p for p, _, _ in lines]).astype(np.float32).ravel())
    radius = attrs.get("radius") or attrs.new("radius", "FLOAT", "POINT")
    radius.data.foreach_set("value", np.concatenate([r for _, r, _ in lines]).astype(np.float32))
    material = attrs.get("material_index") or attrs.new("material_index", "INT", "CURVE")
    material.data.foreach_set("value", np.array([m for _, _, m in lines], dtype=np.int32))
    drawing.tag_positions_changed()


def _materials(pencil, obj_name: str, colors: np.ndarray, contour_rgb) -> np.ndarray:
    """Material slots of ``pencil``: one per distinct stroke colour, then the contours';
    returns each path's slot."""
    unique, slot = np.unique(np.round(np.asarray(colors, dtype=np.float64), 6), axis=0, return_inverse=True)
    wanted = [_material(f"{obj_name} pencil {i}", rgba) for i, rgba in enumerate(unique)]
    wanted.append(_material(f"{obj_name} pencil contour", [*contour_rgb[:3], 1.0]))
    mats = pencil.data.materials
    if [m for m in mats] != wanted:
        mats.clear()
        for mat in wanted:
            mats.append(mat)
    return np.asarray(slot).reshape(-1)


def write_frame(pencil, obj, lines, camera, width_px: float, contour_polylines,
                contour_width_px: float, contour_rgb, hidden_opacity: float, colors, frame: int) -> None:
    """Write one frame of the drawing: ``lines`` (``core.vector.pencil.PieceLine`` in the result's
    space, ``camera`` the result-space camera with unit axes they were sampled for) into
    Strokes / Hidden, ``contour_polylines`` (pixel polylines of ``camera`` with each point's
    depth on the surface, ``ContourExtractor.polylines(with_depth=True)``, or None) into
    Contours, each point moved ``SURFACE_OFFSET`` of its depth towards the eye along its
    own ray (the same pixel), as Line Art lifts its strokes off the surface."""
    slots = _materials(pencil, obj.name, colors, contour_rgb)
    scale = 0.5 * width_px / camera.focal
    shown = [(ln.points, scale * ln.depth, int(slots[ln.index])) for ln in lines if ln.shown]
    hidden = [(ln.points, scale * ln.depth, int(slots[ln.index])) for ln in lines if not ln.shown]
    layers = pencil.data.layers
    _write_layer(layers["Strokes"], frame, shown)
    _write_layer(layers["Hidden"], frame, hidden if hidden_opacity > 0 else [])
    layers["Hidden"].opacity = float(hidden_opacity)
    contour_lines = []
    if contour_polylines:
        contour_slot = len(pencil.data.materials) - 1
        lifted = [(np.column_stack([p[:, :2], (1.0 - SURFACE_OFFSET) * p[:, 2]]), c) for p, c in contour_polylines]
        for points, closed in contour_points(lifted, camera, None):
            if closed:
                points = np.vstack([points, points[:1]])
            depth = camera.project(points)[1]
            contour_lines.append((points, 0.5 * contour_width_px * depth / camera.focal, contour_slot))
    _write_layer(layers["Contours"], frame, contour_lines)
    pencil.data.update_tag()


def clear_frames(pencil, keep: int | None = None) -> None:
    """Remove every keyframe of the drawing's layers (but ``keep``)."""
    for layer in pencil.data.layers:
        for number in [f.frame_number for f in layer.frames if f.frame_number != keep]:
            layer.frames.remove(number)


def remove_pencil(obj) -> bool:
    """Delete ``obj``'s Grease Pencil child and its data; returns whether there was one."""
    pencil = pencil_object(obj)
    if pencil is None:
        return False
    data = pencil.data
    bpy.data.objects.remove(pencil)
    if data.users == 0:
        bpy.data.grease_pencils_v3.remove(data)
    return True
