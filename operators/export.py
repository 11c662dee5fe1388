"""Export SVG: the scene's results (or one) seen by the scene camera (or the 3D viewport),
one file per frame.

One result's file is exactly ``core.vector.svg.to_svg(art, camera, visible, hidden_opacity,
contours)`` with the art read back from the curves (edits count), the camera carried into
the result's normalised space, the driver's verdicts for that camera (per sample when the
object splits per segment, else per path; the rest of the scene hides what it covers) and,
when the result's contour layer is on, the driver's contours of that camera as the
``<g id="contours">`` group (and a capture's ground horizon as ``<g id="horizon">``). The
whole scene (the default) is one drawing with a
``<g id="<result>">`` of the same elements per result shown in renders, far results first
(``core.vector.svg.scene_svg``), so nearer icons cover farther ones.
"""
from __future__ import annotations

import os

import bpy
from bpy.props import BoolProperty, EnumProperty, IntProperty, StringProperty
from bpy_extras.io_utils import ExportHelper

from ..scene import curves, driver
from ..scene.contours import hex_color
from ..scene.objects import is_result, pick_result

__all__ = ["export_svg", "svg_for", "scene_svg_for", "drawn_results", "frame_path", "CLASSES"]


def _svg_arguments(obj, camera, depsgraph=None) -> tuple:
    """``(art, camera, options)`` for ``core.vector.svg.to_svg`` / ``svg_elements`` of result ``obj``
    seen by the world ``camera``: what the driver shows for it."""
    s = obj.dream3dvg
    result = driver.evaluate(obj, camera, depsgraph)
    visible = result.sample_visible if s.split_segments else result.visible
    options = dict(visible=visible, hidden_opacity=s.hidden_opacity,
                   contours=driver.contour_paths(obj, camera, depsgraph),
                   horizon=driver.horizon_paths(obj, camera, depsgraph),
                   contour_width=s.contour_width, contour_color=hex_color(s.contour_color))
    return curves.read_art(obj), driver.object_camera(camera, obj), options


def svg_for(obj, camera, depsgraph=None) -> str:
    """The SVG of result ``obj`` for the world ``camera`` (a core Camera)."""
    from ..core.vector.svg import to_svg

    art, local, options = _svg_arguments(obj, camera, depsgraph)
    return to_svg(art, local, **options)


def drawn_results(scene) -> list:
    """The results of ``scene`` a render draws (their own curves, or their split copy)."""
    out = []
    for obj in scene.objects:
        if not is_result(obj) or obj.hide_get():
            continue
        if not obj.hide_render or driver.split_object(obj) is not None:
            out.append(obj)
    return out


def scene_svg_for(scene, camera, depsgraph=None) -> str:
    """One SVG of every result ``scene`` draws, seen by the world ``camera``: a group per
    result, far to near (by the depth of its origin), each cut by the rest of the scene."""
    import numpy as np

    from ..core.vector.svg import group_id, scene_svg, svg_elements

    groups = []
    for obj in drawn_results(scene):
        art, local, options = _svg_arguments(obj, camera, depsgraph)
        depth = float(np.dot(np.array(obj.matrix_world.translation) - camera.eye, camera.forward))
        groups.append((depth, obj.name, svg_elements(art, local, prefix=group_id(obj.name) + "-", **options)))
    groups.sort(key=lambda g: -g[0])
    return scene_svg([(name, lines) for _, name, lines in groups], camera.width, camera.height)


def frame_path(filepath: str, frame: int, several: bool) -> str:
    """``name.svg`` for one frame, ``name_0001.svg`` ... for a range."""
    root, ext = os.path.splitext(filepath)
    return f"{root}_{frame:04d}{ext or '.svg'}" if several else (filepath if ext else filepath + ".svg")


def export_svg(context, obj, filepath: str, frame_start: int | None = None,
               frame_end: int | None = None, source: str = "CAMERA") -> list[str]:
    """Write SVGs of result ``obj`` (None: the whole scene, ``scene_svg_for``) for each frame
    (the current frame when no range is given). ``source``: CAMERA (the scene camera) or
    VIEWPORT (the active 3D view, current frame only). Returns the files written."""

    name = os.path.basename(filepath or "")
    if not name or name.lower() == ".svg":  # "" or a folder would write a hidden ".svg"
        raise ValueError(f"Export SVG needs a file name, got {filepath!r}")
    scene = context.scene
    if source == "VIEWPORT":
        area = next((a for a in context.screen.areas if a.type == "VIEW_3D"), None) if context.screen else None
        if area is None:
            raise ValueError("no 3D viewport to export the view of")
        region = next(r for r in area.regions if r.type == "WINDOW")
        camera = driver.viewport_camera(region, area.spaces.active.region_3d)
        if camera is None:
            raise ValueError("the viewport is orthographic: only perspective views can be exported")
        path = frame_path(filepath, scene.frame_current, False)
        _write(path, _drawing(scene, obj, camera))
        return [path]
    if scene.camera is None:
        raise ValueError("the scene has no camera")
    current = scene.frame_current
    start = current if frame_start is None else frame_start
    end = start if frame_end is None else frame_end
    if end < start:
        raise ValueError(f"frame range {start}..{end} is empty")
    written = []
    try:
        for frame in range(start, end + 1):
            if frame != scene.frame_current:
                scene.frame_set(frame)
            camera = driver.scene_camera(scene)
            if camera is None:
                raise ValueError(f"camera {scene.camera.name!r} is not a perspective camera")
            path = frame_path(filepath, frame, end > start)
            _write(path, _drawing(scene, obj, camera))
            written.append(path)
    finally:
        if scene.frame_current != current:
            scene.frame_set(current)
    return written


def _drawing(scene, obj, camera) -> str:
    return scene_svg_for(scene, camera) if obj is None else svg_for(obj, camera)


def _write(path: str, text: str) -> None:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(text)


class DREAM3DVG_OT_export_svg(bpy.types.Operator, ExportHelper):
    """Export the scene's results (or the selected one) as SVG as the camera (or the viewport) sees them, one file per frame"""

    bl_idname = "dream3dvg.export_svg"
    bl_label = "Export SVG"
    bl_options = {"REGISTER"}

    filename_ext = ".svg"
    filter_glob: StringProperty(default="*.svg", options={"HIDDEN"})
    scope: EnumProperty(name="Export", default="SCENE", items=[
        ("SCENE", "Whole Scene", "Every result a render draws, in one drawing, each hidden where "
         "other objects cover it"),
        ("RESULT", "Selected Result", "Only the selected (or named) result")])
    object_name: StringProperty(name="Object", description="Result to export (empty: the active one)")
    source: EnumProperty(name="View", default="CAMERA", items=[
        ("CAMERA", "Scene Camera", "The scene camera, for each frame of the range"),
        ("VIEWPORT", "Viewport", "The 3D viewport's current view")])
    use_range: BoolProperty(name="Frame Range", default=False,
                            description="One SVG per frame (name_0001.svg, ...)")
    frame_start: IntProperty(name="Start", default=1)
    frame_end: IntProperty(name="End", default=250)

    def invoke(self, context, event):
        self.frame_start, self.frame_end = context.scene.frame_start, context.scene.frame_end
        return ExportHelper.invoke(self, context, event)

    def execute(self, context):
        obj = pick_result(context, self.object_name) if self.scope == "RESULT" else None
        if obj is None and (self.scope == "RESULT" or not drawn_results(context.scene)):
            self.report({"ERROR"}, "No Dream3DVG result to export: select one" if self.scope == "RESULT"
                        else "The scene draws no Dream3DVG result to export")
            return {"CANCELLED"}
        try:
            rng = (self.frame_start, self.frame_end) if self.use_range else (None, None)
            written = export_svg(context, obj, self.filepath, *rng, source=self.source)
        except (ValueError, OSError) as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        problems = [p for o in ([obj] if obj is not None else drawn_results(context.scene))
                    if (p := driver.contour_problem(o)) is not None]
        if problems:
            self.report({"WARNING"}, "; ".join(problems))
        self.report({"INFO"}, f"Wrote {len(written)} SVG file(s): {written[0]}")
        return {"FINISHED"}


CLASSES = (DREAM3DVG_OT_export_svg,)
