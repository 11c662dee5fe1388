"""The N-panel (3D viewport sidebar, tab "Dream3DVG"): settings, Generate / Cancel, progress.

Drawing never imports torch: problems (missing packages, no mesh, missing weights) are
shown as messages, never as a traceback.
"""
from __future__ import annotations

import textwrap

import bpy

from ..operators import generate
from ..scene import sources
from ..scene.driver import contours_enabled
from ..scene.objects import result_of

_WRAP = 52


def draw_message(layout, text: str, icon: str = "ERROR") -> None:
    """A long message as wrapped lines, the icon on the first."""
    col = layout.column(align=True)
    for i, line in enumerate(textwrap.wrap(text, _WRAP) or [""]):
        col.label(text=line, icon=icon if i == 0 else "BLANK1")


def _format_duration(seconds) -> str:
    if seconds is None:
        return "?"
    seconds = int(round(seconds))
    return f"{seconds // 60}m {seconds % 60:02d}s" if seconds >= 60 else f"{seconds}s"


def draw_progress(layout, job) -> None:
    text = f"Step {job.step}/{job.total}" if job.state == "running" else "Preparing guidance"
    if job.state == "starting" and job.preparing:
        text += f": {job.preparing}"
    if job.state == "running" and job.phase:
        text += f", {job.phase}"
    if hasattr(layout, "progress"):  # Blender 4.0+
        layout.progress(factor=job.progress, type="BAR", text=text)
    else:
        layout.label(text=f"{text} ({100 * job.progress:.0f}%)")
    if job.losses:
        losses = "  ".join(f"{k} {v:.4g}" for k, v in list(job.losses.items())[:3])
        layout.label(text=losses, icon="GRAPH")
    layout.label(text=f"Elapsed {_format_duration(job.elapsed_s)}, ETA {_format_duration(job.eta_s)}",
                 icon="TIME")
    if job.message:  # e.g. the live preview stopped; the run goes on
        draw_message(layout, job.message, icon="ERROR")


class _Sidebar:
    """The sidebar tab every panel of the add-on lives in."""

    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Dream3DVG"


class _SubPanel(_Sidebar):
    bl_parent_id = "VIEW3D_PT_dream3dvg"


def draw_props(layout, data, names):
    """One property per row, label left of the value."""
    col = layout.column()
    col.use_property_split = True
    for name in names:
        col.prop(data, name)
    return col


class VIEW3D_PT_dream3dvg(_Sidebar, bpy.types.Panel):
    bl_idname = "VIEW3D_PT_dream3dvg"
    bl_label = "Dream3DVG"

    def draw(self, context):
        layout = self.layout
        settings = context.scene.dream3dvg
        job = generate.current_job()
        running = job is not None and job.running

        col = layout.column()
        col.enabled = not running
        col.row().prop(settings, "style", expand=True)
        col.row().prop(settings, "source", expand=True)
        source = sources.find(settings.source)
        for name in source.properties if source else ():
            col.prop(settings, name)

        sub = col.column(align=True)
        sub.prop(settings, "n_paths")
        sub.prop(settings, "steps")
        sub.prop(settings, "resolution")
        sub.prop(settings, "seed")
        if settings.style == "sketch":
            col.prop(settings, "contour_layer")
            col.prop(settings, "segments")
            col.prop(settings, "detail")

        problem = sources.problem(context, settings)
        if problem and not running:
            draw_message(layout.box(), problem)

        if running:
            draw_progress(layout, job)
            layout.operator("dream3dvg.cancel", icon="CANCEL")
        else:
            row = layout.row()
            row.scale_y = 1.4
            row.enabled = problem is None
            row.operator("dream3dvg.generate", icon="PLAY")
            if settings.status:
                failed = settings.status.startswith(("Failed", "Interrupted"))
                draw_message(layout, settings.status, icon="ERROR" if failed else "INFO")


class VIEW3D_PT_dream3dvg_visibility(_SubPanel, bpy.types.Panel):
    """Defaults a new result starts with (each result keeps its own copy)."""

    bl_idname = "VIEW3D_PT_dream3dvg_visibility"
    bl_label = "Visibility"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        # No Depth Tolerance (vote_a): it acts only in the paper's antipodal rule, which
        # neither training nor the driver uses; a setting that changes nothing misleads.
        draw_props(self.layout, context.scene.dream3dvg,
                   ("tau_alpha", "hidden_opacity", "split_segments", "driver_enabled"))


class VIEW3D_PT_dream3dvg_result(_SubPanel, bpy.types.Panel):
    """The selected result's own visibility settings (kept with the object in the .blend)."""

    bl_idname = "VIEW3D_PT_dream3dvg_result"
    bl_label = "Selected Result"

    @classmethod
    def poll(cls, context):
        return result_of(context.active_object) is not None

    def draw(self, context):
        obj = result_of(context.active_object)
        settings = obj.dream3dvg
        self.layout.label(text=obj.name, icon="CURVE_DATA")
        col = draw_props(self.layout, settings, ("driver_enabled", "follow_viewport", "hidden_opacity",
                                                 "split_segments", "tau_alpha", "samples", "occluder"))
        if settings.style == "icon":
            col.prop(settings, "opaque_fills")
        scene_box = self.layout.box()
        row = scene_box.row()
        row.prop(settings, "occluders")
        row.prop(settings, "show_intersections")
        if settings.occluders == "COLLECTION":
            scene_box.prop(settings, "occluder_collection")
        if settings.binding_data:
            scene_box.prop(settings, "follow_deformation")
        box = self.layout.box()
        box.prop(settings, "show_contours")
        sub = draw_props(box, settings, ("contour_width", "contour_color"))
        sub.active = settings.show_contours
        if settings.show_contours and not contours_enabled(obj):
            draw_message(box, "Contours need a mesh occluder", icon="INFO")
        if settings.style == "sketch":
            self.layout.operator("dream3dvg.convert_grease_pencil", icon="OUTLINER_OB_GREASEPENCIL")
        if settings.baked:
            col.label(text="Visibility is baked to keyframes", icon="KEYFRAME")


class VIEW3D_PT_dream3dvg_export(_SubPanel, bpy.types.Panel):
    bl_idname = "VIEW3D_PT_dream3dvg_export"
    bl_label = "Export"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        col = self.layout.column(align=True)
        col.operator("dream3dvg.export_svg", icon="EXPORT")
        col.operator("dream3dvg.bake_visibility", icon="KEYFRAME")
        col.separator()
        col.operator("dream3dvg.import_ply", icon="IMPORT")
        col.operator("dream3dvg.export_ply", icon="EXPORT")


CLASSES = (VIEW3D_PT_dream3dvg, VIEW3D_PT_dream3dvg_visibility, VIEW3D_PT_dream3dvg_result,
           VIEW3D_PT_dream3dvg_export)
