"""Bake Visibility: the view-dependent visibility of a result as keyframes over a frame
range (``scene.bake``), so renders and other tools see it without the add-on running."""
from __future__ import annotations

import bpy
from bpy.props import BoolProperty, IntProperty, StringProperty

from ..scene.bake import bake_visibility, clear_bake
from ..scene.objects import pick_result

__all__ = ["CLASSES"]


class DREAM3DVG_OT_bake_visibility(bpy.types.Operator):
    """Keyframe each path's visibility over a frame range (renders without the add-on)"""

    bl_idname = "dream3dvg.bake_visibility"
    bl_label = "Bake Visibility"
    bl_options = {"REGISTER", "UNDO"}

    object_name: StringProperty(name="Object", description="Result to bake (empty: the active one)")
    frame_start: IntProperty(name="Start", default=-1, description="First frame (-1: the scene's)")
    frame_end: IntProperty(name="End", default=-1, description="Last frame (-1: the scene's)")
    clear: BoolProperty(name="Clear", default=False,
                        description="Remove a bake and let the live driver take over again")

    def execute(self, context):
        obj = pick_result(context, self.object_name)
        if obj is None:
            self.report({"ERROR"}, "No Dream3DVG result to bake: select one")
            return {"CANCELLED"}
        if self.clear:
            clear_bake(obj)
            self.report({"INFO"}, f"Cleared the visibility bake of {obj.name!r}")
            return {"FINISHED"}
        start = context.scene.frame_start if self.frame_start < 0 else self.frame_start
        end = context.scene.frame_end if self.frame_end < 0 else self.frame_end
        try:
            verdicts = bake_visibility(context, obj, start, end)
        except ValueError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report({"INFO"}, f"Baked {verdicts.shape[1]} paths over frames {start}..{end}")
        return {"FINISHED"}


CLASSES = (DREAM3DVG_OT_bake_visibility,)
