"""Keyframes a bake writes (``scene.bake``): per-path opacity, per-frame visibility of a
contour child, and the deformed strokes' spline points; and removing the last. Blender
4.4+ slotted actions and the older API alike."""
from __future__ import annotations

import re

import numpy as np

from ..core.vector.bezier import bezier_arrays
from .curves import write_points

__all__ = ["show_on_frame_only", "keyframe_opacity", "keyframe_points", "clear_point_keys"]


def show_on_frame_only(child, frame: int, first: int, last: int) -> None:
    """Key ``child`` visible on ``frame`` and hidden on its neighbours in the range (boolean
    keys hold until the next one)."""
    for key, hidden in ((frame - 1, True), (frame, False), (frame + 1, True)):
        if first <= key <= last:
            child.hide_render = child.hide_viewport = hidden
            child.keyframe_insert("hide_render", frame=key)
            child.keyframe_insert("hide_viewport", frame=key)


def keyframe_opacity(mat, frames, values) -> None:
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


def keyframe_points(obj, frames, points: np.ndarray) -> None:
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


def clear_point_keys(obj) -> None:
    """Remove the baked point keys of ``obj``'s curve (other animation of it stays)."""
    channels = _channels(obj.data)
    if channels is None:
        return
    for fcurve in [f for f in channels if _POINT_PATH.match(f.data_path)]:
        channels.remove(fcurve)
    if not len(channels):
        obj.data.animation_data_clear()
