"""Convert to Grease Pencil: a sketch result as a Grease Pencil object (``scene.grease_pencil``)
that the driver keeps current and Bake keys per frame; Remove takes it away again."""
from __future__ import annotations

import bpy
from bpy.props import BoolProperty, StringProperty

from ..scene import driver, grease_pencil
from ..scene.objects import pick_result

__all__ = ["convert", "CLASSES"]


def convert(context, obj):
    """The Grease Pencil child of result ``obj``, made (or refreshed) for the scene camera.
    Raises ValueError with the reason it cannot be."""
    camera = driver.scene_camera(context.scene)
    if camera is None:
        raise ValueError("the scene needs a perspective camera to draw the Grease Pencil strokes for")
    pencil = grease_pencil.ensure_pencil(obj)
    driver.write_pencil(obj, camera, frame=None)
    return pencil


class DREAM3DVG_OT_convert_grease_pencil(bpy.types.Operator):
    """Draw the result as a Grease Pencil object (Strokes, Hidden and Contours layers), kept current by the live visibility"""

    bl_idname = "dream3dvg.convert_grease_pencil"
    bl_label = "Convert to Grease Pencil"
    bl_options = {"REGISTER", "UNDO"}

    object_name: StringProperty(name="Object", description="Result to convert (empty: the active one)")
    remove: BoolProperty(name="Remove", default=False, description="Remove the Grease Pencil drawing instead")

    def execute(self, context):
        obj = pick_result(context, self.object_name)
        if obj is None:
            self.report({"ERROR"}, "No Dream3DVG result to convert: select one")
            return {"CANCELLED"}
        if self.remove:
            removed = grease_pencil.remove_pencil(obj)
            self.report({"INFO"}, f"Removed the Grease Pencil drawing of {obj.name!r}" if removed
                        else f"{obj.name!r} has no Grease Pencil drawing")
            return {"FINISHED"}
        try:
            pencil = convert(context, obj)
        except ValueError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report({"INFO"}, f"Grease Pencil drawing {pencil.name!r} made from {obj.name!r}")
        return {"FINISHED"}


CLASSES = (DREAM3DVG_OT_convert_grease_pencil,)
