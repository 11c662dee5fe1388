"""Baking visibility: per-path keyframes over a frame range, so renders and other tools see
the view-dependent visibility without the add-on running.

``Spline.material_index`` cannot carry it: Blender accepts keyframes on it but never
evaluates them for curves (checked on 4.5: the value stays put on frame change). What does
animate in every engine is a material's node values and viewport colour. So the bake gives
each path its own material (``<object> path 007``, the path's colour) and keyframes its
opacity: the ``Opacity`` node's factor (EEVEE, Cycles) and ``diffuse_color`` alpha
(Workbench), 1 where the path is visible and the hidden opacity where it is not, with
constant interpolation. Icons do the same on their fill faces. The driver leaves baked
objects alone; ``clear`` restores the two shared slots and hands the object back to it.

The contour layer differs per frame in shape, not only in opacity, so a bake writes one
contour child per frame (``<object> contours 0007``, role ``BAKED_CONTOURS``) whose
``hide_render`` and ``hide_viewport`` are keyed to show it on its frame only: a render of
the range draws each frame's own contours in every engine.

A result drawn as Grease Pencil (``scene.grease_pencil``) gets a keyframe per frame in its
layers instead (strokes, hidden strokes and contours of that frame): one object for any
range.

Strokes that follow a deforming guidance (``scene.deform``) are keyed too: every spline
point on every frame of the range, so the render shows the bent strokes without the add-on.
"""
from __future__ import annotations

import re

import bpy
import numpy as np

from ..core.bezier import bezier_arrays
from . import driver, driver_cache
from .contours import BAKED_ROLE, remove_contours
from .curves import ensure_materials_of, read_curves, write_points
from .grease_pencil import clear_frames, pencil_object
from .materials import stroke_material
from .objects import fill_object
from .store import load_art_meta

__all__ = ["bake_visibility", "clear_bake", "path_material_name", "contour_frame_name"]


def path_material_name(obj_name: str, index: int, fill: bool = False) -> str:
    return f"{obj_name} {'fill ' if fill else ''}path {index:03d}"


def contour_frame_name(obj_name: str, frame: int) -> str:
    return f"{obj_name} contours {frame:04d}"


def _verdicts(context, obj, frames) -> tuple[np.ndarray, np.ndarray]:
    """Per frame the verdicts (frames, n) and the control points (frames, n, m, 3) (the
    strokes follow a deforming guidance), and that frame's contour child (when on)."""
    scene = context.scene
    out, points = [], []
    pencil = pencil_object(obj)
    if pencil is not None:
        clear_frames(pencil)
    for frame in frames:
        scene.frame_set(frame)
        camera = driver.scene_camera(scene)
        if camera is None:
            raise ValueError("the scene needs a perspective camera to bake visibility")
        result = driver.evaluate(obj, camera)
        out.append(result.visible)
        points.append(read_curves(obj))
        if pencil is not None:  # one keyframe per frame in its layers, not an object per frame
            driver.write_pencil(obj, camera, frame=frame, result=result)
            continue
        child = driver.write_contour_layer(obj, camera, role=BAKED_ROLE,
                                           name=contour_frame_name(obj.name, frame))
        if child is not None:
            _show_on_frame_only(child, frame, frames[0], frames[-1])
    return np.array(out, dtype=bool), np.array(points)


def _show_on_frame_only(child, frame: int, first: int, last: int) -> None:
    """Key ``child`` visible on ``frame`` and hidden on its neighbours in the range (boolean
    keys hold until the next one)."""
    for key, hidden in ((frame - 1, True), (frame, False), (frame + 1, True)):
        if first <= key <= last:
            child.hide_render = child.hide_viewport = hidden
            child.keyframe_insert("hide_render", frame=key)
            child.keyframe_insert("hide_viewport", frame=key)


def _keyframe_opacity(mat, frames, values) -> None:
    """Keys where the value changes (and at the first frame): constant steps in between."""
    socket = mat.node_tree.nodes["Opacity"].inputs[1]
    rgba = list(mat.get("dream3dvg_rgba", mat.diffuse_color))
    last = None
    for frame, value in zip(frames, values):
        if value == last:
            continue
        socket.default_value = value
        mat.diffuse_color = (*rgba[:3], rgba[3] * value)
        socket.keyframe_insert("default_value", frame=frame)
        mat.keyframe_insert("diffuse_color", index=3, frame=frame)
        last = value
    for owner in (mat, mat.node_tree):
        for fcurve in _fcurves(owner):
            for key in fcurve.keyframe_points:
                key.interpolation = "CONSTANT"


def _channels(owner):
    """The F-curve collection animating ``owner`` (Blender 4.4+ slotted actions, or the
    older API), or None."""
    anim = owner.animation_data
    if anim is None or anim.action is None:
        return None
    slot = getattr(anim, "action_slot", None)
    if slot is not None:
        from bpy_extras.anim_utils import action_get_channelbag_for_slot

        bag = action_get_channelbag_for_slot(anim.action, slot)
        return bag.fcurves if bag is not None else None
    return anim.action.fcurves


def _fcurves(owner) -> list:
    """The F-curves animating ``owner``."""
    channels = _channels(owner)
    return list(channels) if channels is not None else []


_POINT_PATH = re.compile(r"splines\[(\d+)\]\.bezier_points\[(\d+)\]\.(co|handle_left|handle_right)$")


def _keyframe_points(obj, frames, points: np.ndarray) -> None:
    """Key every spline point of ``obj`` on each of ``frames`` to ``points`` (frames, n, m,
    3): the deformed strokes per frame, so a render without the add-on shows them. The
    first frame's keys make the F-curves; the others are written into them at once."""
    closed = bool(obj.data.splines[0].use_cyclic_u)
    arrays = [bezier_arrays(p, closed) for p in points]   # per frame (co, left, right)
    write_points(obj, points[0])
    for spline in obj.data.splines:
        for bp in spline.bezier_points:
            for prop in ("co", "handle_left", "handle_right"):
                bp.keyframe_insert(prop, frame=frames[0])
    which = {"co": 0, "handle_left": 1, "handle_right": 2}
    for fcurve in _fcurves(obj.data):
        match = _POINT_PATH.match(fcurve.data_path)
        if match is None:
            continue
        i, j, prop = int(match[1]), int(match[2]), which[match[3]]
        values = np.array([a[prop][i, j, fcurve.array_index] for a in arrays])
        fcurve.keyframe_points.add(len(frames) - 1)
        fcurve.keyframe_points.foreach_set("co", np.stack([frames, values], 1).astype(np.float32).ravel())
        fcurve.update()


def _clear_point_keys(obj) -> None:
    """Remove the baked point keys of ``obj``'s curve (other animation of it stays)."""
    channels = _channels(obj.data)
    if channels is None:
        return
    for fcurve in [f for f in channels if _POINT_PATH.match(f.data_path)]:
        channels.remove(fcurve)
    if not len(channels):
        obj.data.animation_data_clear()


def _bake_slots(target, names, rgbas, frames, opacity: np.ndarray, fill: bool) -> list:
    """One material per path on ``target``; returns the materials."""
    mats = []
    for i, name in enumerate(names):
        old = bpy.data.materials.get(name)
        if old is not None:  # a previous bake: start from fresh keyframes
            bpy.data.materials.remove(old)
        mat = stroke_material(name, rgbas[i], 1.0, "Col" if fill else None)
        _keyframe_opacity(mat, frames, opacity[:, i])
        mats.append(mat)
    target.data.materials.clear()
    for mat in mats:
        target.data.materials.append(mat)
    return mats


def bake_visibility(context, obj, frame_start: int, frame_end: int) -> np.ndarray:
    """Bake the verdicts of frames ``frame_start..frame_end`` into keyframes on ``obj``
    (and its fill); returns the verdicts ``(frames, n_paths)``."""
    if frame_end < frame_start:
        raise ValueError(f"frame range {frame_start}..{frame_end} is empty")
    scene = context.scene
    current = scene.frame_current
    s = obj.dream3dvg
    if s.baked:
        clear_bake(obj)
    frames = list(range(frame_start, frame_end + 1))
    with driver.paused(obj):
        try:
            verdicts, points = _verdicts(context, obj, frames)
        finally:
            scene.frame_set(current)
    if not np.allclose(points, points[:1]):
        _keyframe_points(obj, frames, points)
    opacity = np.where(verdicts, 1.0, float(s.hidden_opacity))
    meta = load_art_meta(obj)
    n = verdicts.shape[1]
    colors = np.resize(np.asarray(meta["colors"], dtype=np.float64), (n, 4))
    closed = bool(obj.data.splines[0].use_cyclic_u)
    strokes = colors if not closed else np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    _bake_slots(obj, [path_material_name(obj.name, i) for i in range(n)], strokes, frames, opacity, False)
    obj.data.splines.foreach_set("material_index", np.arange(n, dtype=np.int32))
    fill = fill_object(obj)
    if fill is not None:
        # Cycles/EEVEE read the colour from the fill's Col attribute; the per-path viewport
        # colour makes Workbench show it too.
        _bake_slots(fill, [path_material_name(obj.name, i, True) for i in range(n)],
                    colors, frames, opacity, True)
        per = len(fill.data.polygons) // n
        fill.data.polygons.foreach_set("material_index", np.repeat(np.arange(n, dtype=np.int32), per))
    remove_contours(obj)  # the live layer follows the driver, which leaves baked objects alone
    s.baked = True
    obj.data.update_tag()
    scene.frame_set(current)
    return verdicts


def clear_bake(obj) -> None:
    """Remove the baked per-path materials and give the object back to the driver."""
    remove_contours(obj, BAKED_ROLE)
    _clear_point_keys(obj)
    pencil = pencil_object(obj)
    if pencil is not None:  # the driver writes its live frame again
        clear_frames(pencil)
    for target in (obj, fill_object(obj)):
        if target is None:
            continue
        prefix = path_material_name(obj.name, 0, target is not obj)[:-3]
        baked = [m for m in target.data.materials if m is not None and m.name.startswith(prefix)]
        target.data.materials.clear()
        for mat in baked:
            if mat.users == 0:
                bpy.data.materials.remove(mat)
    obj.dream3dvg.baked = False
    ensure_materials_of(obj)
    driver_cache.curves_written(obj)
