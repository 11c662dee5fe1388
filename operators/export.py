"""Export SVG: the result seen by the scene camera (or the 3D viewport), one file per frame.

Each file is exactly ``core.svg.to_svg(art, camera, visible, hidden_opacity, contours)``
with the art read back from the curves (edits count), the camera carried into the result's
normalised space, the driver's verdicts for that camera (per sample when the object splits
per segment, else per path) and, when the result's contour layer is on, the driver's
contours of that camera as the ``<g id="contours">`` group.
"""
from __future__ import annotations

import os

import bpy
from bpy.props import BoolProperty, EnumProperty, IntProperty, StringProperty
from bpy_extras.io_utils import ExportHelper

from ..scene import curves, driver
from ..scene.contours import hex_color
from ..scene.objects import pick_result

__all__ = ["export_svg", "frame_path", "CLASSES"]


def svg_for(obj, camera, depsgraph=None) -> str:
    """The SVG of result ``obj`` for the world ``camera`` (a core Camera)."""
    from ..core.svg import to_svg

    s = obj.dream3dvg
    result = driver.evaluate(obj, camera, depsgraph)
    visible = result.sample_visible if s.split_segments else result.visible
    return to_svg(curves.read_art(obj), driver.object_camera(camera, obj), visible=visible,
                  hidden_opacity=s.hidden_opacity, contours=driver.contour_paths(obj, camera, depsgraph),
                  contour_width=s.contour_width, contour_color=hex_color(s.contour_color))


def frame_path(filepath: str, frame: int, several: bool) -> str:
    """``name.svg`` for one frame, ``name_0001.svg`` ... for a range."""
    root, ext = os.path.splitext(filepath)
    return f"{root}_{frame:04d}{ext or '.svg'}" if several else (filepath if ext else filepath + ".svg")


def export_svg(context, obj, filepath: str, frame_start: int | None = None,
               frame_end: int | None = None, source: str = "CAMERA") -> list[str]:
    """Write SVGs of ``obj`` for each frame (the current frame when no range is given).
    ``source``: CAMERA (the scene camera) or VIEWPORT (the active 3D view, current frame
    only). Returns the files written."""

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
        _write(path, svg_for(obj, camera))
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
            _write(path, svg_for(obj, camera))
            written.append(path)
    finally:
        if scene.frame_current != current:
            scene.frame_set(current)
    return written


def _write(path: str, text: str) -> None:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(text)


class DREAM3DVG_OT_export_svg(bpy.types.Operator, ExportHelper):
    """Export the result as SVG as the camera (or the viewport) sees it, one file per frame"""

    bl_idname = "dream3dvg.export_svg"
    bl_label = "Export SVG"
    bl_options = {"REGISTER"}

    filename_ext = ".svg"
    filter_glob: StringProperty(default="*.svg", options={"HIDDEN"})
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
        obj = pick_result(context, self.object_name)
        if obj is None:
            self.report({"ERROR"}, "No Dream3DVG result to export: select one")
            return {"CANCELLED"}
        try:
            rng = (self.frame_start, self.frame_end) if self.use_range else (None, None)
            written = export_svg(context, obj, self.filepath, *rng, source=self.source)
        except (ValueError, OSError) as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report({"INFO"}, f"Wrote {len(written)} SVG file(s): {written[0]}")
        return {"FINISHED"}


CLASSES = (DREAM3DVG_OT_export_svg,)
