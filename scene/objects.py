"""The objects of a result: the curve object itself and its children by role.

A result is a CURVE object with ``dream3dvg.is_result``; its children (the icon fill, the
per-segment split copy, the contour layers) carry a ``dream3dvg.role`` and point back to it
through ``parent``. Every layer asks here, so "is this a result?" has one answer.
"""
from __future__ import annotations

import bpy

__all__ = ["is_result", "result_of", "pick_result", "child", "fill_object", "attach_child",
           "remove_curve_child", "CHILD_ROLES"]

# Roles of the objects a result owns (``scene.result_settings``: ``role``).
CHILD_ROLES = frozenset({"FILL", "SPLIT", "CONTOURS", "BAKED_CONTOURS", "PENCIL"})


def is_result(obj) -> bool:
    """Is ``obj`` a generated result curve object (what the driver updates)?"""
    settings = getattr(obj, "dream3dvg", None) if obj is not None else None
    return settings is not None and obj.type == "CURVE" and settings.is_result


def result_of(obj):
    """The result ``obj`` is, or belongs to as a child (fill, split, contours); else None."""
    settings = getattr(obj, "dream3dvg", None) if obj is not None else None
    if settings is not None and settings.role in CHILD_ROLES:
        obj = obj.parent
    return obj if is_result(obj) else None


def pick_result(context, name: str = ""):
    """The result an operator acts on: the one named ``name``, else the active object's,
    else the scene's last result (``Scene.dream3dvg.result_name``); None if there is none."""
    named = bpy.data.objects.get(name) if name else None
    obj = result_of(named if named is not None else context.active_object)
    if obj is None:
        settings = getattr(context.scene, "dream3dvg", None)
        obj = result_of(bpy.data.objects.get(settings.result_name)) if settings and settings.result_name else None
    return obj


def child(obj, role: str, kind: str = "CURVE"):
    """The first child of ``obj`` of object type ``kind`` with ``role``, or None."""
    if obj is None:
        return None
    return next((c for c in obj.children if c.type == kind and c.dream3dvg.role == role), None)


def fill_object(obj):
    """The icon fill (Coons patches mesh) of result ``obj``, or None."""
    return child(obj, "FILL", "MESH")


def attach_child(obj, name: str, data, role: str):
    """A new object of ``data`` parented to the result ``obj``, in its collections, with
    its ``role``; not selectable, since the result object is what users edit."""
    new = bpy.data.objects.new(name, data)
    for coll in obj.users_collection:
        coll.objects.link(new)
    new.parent = obj
    new.dream3dvg.role = role
    new.hide_select = True
    return new


def remove_curve_child(obj) -> None:
    """Delete the child curve object ``obj`` (split copy, contours), and its curve data when
    nothing else uses it."""
    data = obj.data
    bpy.data.objects.remove(obj)
    if data.users == 0:
        bpy.data.curves.remove(data)
