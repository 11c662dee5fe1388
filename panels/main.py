"""The N-panel (3D viewport sidebar, tab "Dream3DVG"): settings, Generate / Cancel, progress.

Drawing never imports torch: problems (missing packages, no mesh, missing weights) are
shown as messages, never as a traceback.
"""
from __future__ import annotations

import textwrap
import time

import bpy

from ..operators import dependencies, generate
from .preferences import get_preferences

_WRAP = 52
_WEIGHTS_TTL_S = 5.0
_weights_cache: dict = {"key": None, "at": 0.0, "problem": None}


def draw_message(layout, text: str, icon: str = "ERROR") -> None:
    """A long message as wrapped lines, the icon on the first."""
    col = layout.column(align=True)
    for i, line in enumerate(textwrap.wrap(text, _WRAP) or [""]):
        col.label(text=line, icon=icon if i == 0 else "BLANK1")


def _weights_problem(prefs) -> str | None:
    """The text model's WeightsMissing message, re-checked at most every few seconds."""
    key = (prefs.weights_source, prefs.weights_folder, prefs.hf_cache) if prefs else None
    now = time.monotonic()
    if _weights_cache["key"] != key or now - _weights_cache["at"] > _WEIGHTS_TTL_S:
        _weights_cache.update(key=key, at=now, problem=generate.text_weights_problem(prefs))
    return _weights_cache["problem"]


def _format_duration(seconds) -> str:
    if seconds is None:
        return "?"
    seconds = int(round(seconds))
    return f"{seconds // 60}m {seconds % 60:02d}s" if seconds >= 60 else f"{seconds}s"


def _source_problem(context, settings, prefs) -> str | None:
    if settings.source == "MESH":
        obj = settings.mesh_object or context.active_object
        if obj is None or obj.type != "MESH":
            return "Select a mesh object, or pick one above"
    elif settings.source == "SPLAT":
        if (settings.splat_object or context.active_object) is None:
            return "Select a splat point cloud (File > Import > Gaussian Splat PLY)"
    else:
        if not settings.prompt.strip():
            return "Type a prompt"
        missing = dependencies.missing(dependencies.TEXT)
        if missing:
            return dependencies.missing_message(missing)
        return _weights_problem(prefs)
    return None


class VIEW3D_PT_dream3dvg(bpy.types.Panel):
    bl_idname = "VIEW3D_PT_dream3dvg"
    bl_label = "Dream3DVG"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Dream3DVG"

    def draw(self, context):
        layout = self.layout
        settings = context.scene.dream3dvg
        prefs = get_preferences(context)
        job = generate.current_job()
        running = job is not None and job.running

        col = layout.column()
        col.enabled = not running
        col.row().prop(settings, "style", expand=True)
        col.row().prop(settings, "source", expand=True)
        if settings.source == "MESH":
            col.prop(settings, "mesh_object")
        elif settings.source == "SPLAT":
            col.prop(settings, "splat_object")
        else:
            col.prop(settings, "prompt")
            col.prop(settings, "negative_prompt")

        sub = col.column(align=True)
        sub.prop(settings, "n_paths")
        sub.prop(settings, "steps")
        sub.prop(settings, "resolution")
        sub.prop(settings, "seed")

        missing = dependencies.missing(dependencies.REQUIRED)
        problem = dependencies.missing_message(missing) if missing else \
            _source_problem(context, settings, prefs)
        if problem and not running:
            draw_message(layout.box(), problem)

        if running:
            self._draw_progress(layout, job)
            layout.operator("dream3dvg.cancel", icon="CANCEL")
        else:
            row = layout.row()
            row.scale_y = 1.4
            row.enabled = problem is None
            row.operator("dream3dvg.generate", icon="PLAY")
            if settings.status:
                draw_message(layout, settings.status, icon="INFO")

    @staticmethod
    def _draw_progress(layout, job) -> None:
        text = f"Step {job.step}/{job.total}" if job.state == "running" else "Preparing guidance"
        if hasattr(layout, "progress"):  # Blender 4.0+
            layout.progress(factor=job.progress, type="BAR", text=text)
        else:
            layout.label(text=f"{text} ({100 * job.progress:.0f}%)")
        if job.losses:
            losses = "  ".join(f"{k} {v:.4g}" for k, v in list(job.losses.items())[:3])
            layout.label(text=losses, icon="GRAPH")
        layout.label(text=f"Elapsed {_format_duration(job.elapsed_s)}, ETA {_format_duration(job.eta_s)}",
                     icon="TIME")


class VIEW3D_PT_dream3dvg_visibility(bpy.types.Panel):
    bl_idname = "VIEW3D_PT_dream3dvg_visibility"
    bl_label = "Visibility"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Dream3DVG"
    bl_parent_id = "VIEW3D_PT_dream3dvg"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        settings = context.scene.dream3dvg
        col = self.layout.column()
        col.use_property_split = True
        col.prop(settings, "tau_alpha")
        col.prop(settings, "vote_a")
        col.prop(settings, "hidden_opacity")
        col.prop(settings, "split_segments")
        col.prop(settings, "driver_enabled")


CLASSES = (VIEW3D_PT_dream3dvg, VIEW3D_PT_dream3dvg_visibility)
