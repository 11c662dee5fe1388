"""Bake Visibility: the view-dependent visibility of a result as keyframes over a frame
range (``scene.bake``), so renders and other tools see it without the add-on running.

From the panel it runs modal, a few frames per timer tick, with progress; Esc cancels and
rolls back. From a script (``execute``) it runs at once; Ctrl-C rolls back. A range that
would make over ``WARN_OBJECTS`` contour objects asks first (``allow_many`` from a script).
"""
from __future__ import annotations

import time

import bpy
from bpy.props import BoolProperty, IntProperty, StringProperty

from ..scene.bake import WARN_OBJECTS, Bake, bake_visibility, clear_bake, objects_made, report_progress
from ..scene.objects import pick_result

__all__ = ["CLASSES"]

_TICK_S = 0.05  # frames baked per timer tick take about this long: the UI stays responsive


class DREAM3DVG_OT_bake_visibility(bpy.types.Operator):
    """Keyframe each path's visibility over a frame range (renders without the add-on)"""

    bl_idname = "dream3dvg.bake_visibility"
    bl_label = "Bake Visibility"
    bl_options = {"REGISTER", "UNDO"}

    object_name: StringProperty(name="Object", description="Result to bake (empty: the active one)")
    frame_start: IntProperty(name="Start", default=1, description="First frame (unset: the scene's)")
    frame_end: IntProperty(name="End", default=250, description="Last frame (unset: the scene's)")
    clear: BoolProperty(name="Clear", default=False,
                        description="Remove a bake and let the live driver take over again")
    allow_many: BoolProperty(name="Allow Many Objects", default=False,
                             description=f"Bake more than {WARN_OBJECTS} frames of contours "
                             "(one object per frame)")

    def _range(self, context) -> tuple[int, int]:
        scene = context.scene
        start = self.frame_start if self.properties.is_property_set("frame_start") else scene.frame_start
        end = self.frame_end if self.properties.is_property_set("frame_end") else scene.frame_end
        return start, end

    def execute(self, context):
        obj = pick_result(context, self.object_name)
        if obj is None:
            self.report({"ERROR"}, "No Dream3DVG result to bake: select one")
            return {"CANCELLED"}
        if self.clear:
            clear_bake(obj)
            self.report({"INFO"}, f"Cleared the visibility bake of {obj.name!r}")
            return {"FINISHED"}
        start, end = self._range(context)
        try:
            verdicts = bake_visibility(context, obj, start, end, self.allow_many)
        except ValueError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        except KeyboardInterrupt:
            self.report({"WARNING"}, f"Bake of {obj.name!r} cancelled: nothing was kept")
            return {"CANCELLED"}
        self.report({"INFO"}, f"Baked {verdicts.shape[1]} paths over frames {start}..{end}")
        return {"FINISHED"}

    def invoke(self, context, event):
        obj = pick_result(context, self.object_name)
        if obj is None or self.clear:
            return self.execute(context)
        start, end = self._range(context)
        many = objects_made(obj, end - start + 1)
        if many > WARN_OBJECTS and not self.allow_many:
            self.allow_many = True  # what the confirmation runs with
            return context.window_manager.invoke_confirm(
                self, event, title="Bake many frames?",
                message=f"Contours make one object per frame: {many} objects")
        try:
            self._bake = Bake(context, obj, start, end, self.allow_many)
        except ValueError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        wm = context.window_manager
        wm.progress_begin(0, len(self._bake))
        self._timer = wm.event_timer_add(0.0, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        bake = self._bake
        if event.type == "ESC":
            bake.rollback()
            return self._end(context, {"WARNING"}, f"Bake of {bake.obj.name!r} cancelled: nothing was kept")
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        t0 = time.perf_counter()
        try:
            while bake.step():
                report_progress(bake)
                if time.perf_counter() - t0 > _TICK_S:
                    context.window_manager.progress_update(bake.index)
                    return {"RUNNING_MODAL"}
            verdicts = bake.finish()
        except ValueError as exc:
            return self._end(context, {"ERROR"}, str(exc))
        return self._end(context, {"INFO"}, f"Baked {verdicts.shape[1]} paths over frames "
                         f"{bake.frames[0]}..{bake.frames[-1]}", {"FINISHED"})

    def _end(self, context, level, message: str, status=frozenset({"CANCELLED"})):
        wm = context.window_manager
        wm.event_timer_remove(self._timer)
        wm.progress_end()
        self.report(level, message)
        return set(status)


CLASSES = (DREAM3DVG_OT_bake_visibility,)
