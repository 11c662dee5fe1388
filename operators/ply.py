"""Import / Export PLY: 3D Gaussian splats in the layout of the original 3DGS code
(``core.gaussians.load_ply`` / ``save_ply``) to and from a point-cloud object
(``scene.points``). Export writes world space: the object's transform is applied."""
from __future__ import annotations

import os

import bpy
from bpy.props import StringProperty
from bpy_extras.io_utils import ExportHelper, ImportHelper

from ..scene.objects import is_result
from ..scene.points import is_splat, read_points, write_points

__all__ = ["import_ply", "export_ply", "splat_object", "CLASSES"]


def import_ply(context, filepath: str, name: str = ""):
    """A new point-cloud object of the Gaussians in ``filepath`` (a 3DGS .ply or a .splat; world space)."""
    from ..core.gaussians.splat_file import load_capture

    gaussians = load_capture(filepath)
    name = name or os.path.splitext(os.path.basename(filepath))[0]
    if name in bpy.data.objects:  # never replace an unrelated object of the same name
        name = _free_name(name)
    obj = write_points(name, gaussians.to_numpy(), None, scene=context.scene)
    return obj


def _free_name(base: str) -> str:
    i = 1
    while f"{base}.{i:03d}" in bpy.data.objects:
        i += 1
    return f"{base}.{i:03d}"


def splat_object(context, name: str = ""):
    """The named point cloud, else the active one, else the active result's Gaussians."""
    obj = bpy.data.objects.get(name) if name else context.active_object
    if is_result(obj):
        obj = obj.dream3dvg.points_object
    return obj if is_splat(obj) else None


def export_ply(obj, filepath: str) -> str:
    from ..core.gaussians import Gaussians, save_ply

    save_ply(filepath, Gaussians.from_numpy(read_points(obj, world=True)))
    return filepath


class DREAM3DVG_OT_import_ply(bpy.types.Operator, ImportHelper):
    """Import a 3D Gaussian splat (.ply, 3DGS layout, or .splat) as a point cloud"""

    bl_idname = "dream3dvg.import_ply"
    bl_label = "Import PLY Splat"
    bl_options = {"REGISTER", "UNDO"}

    filename_ext = ".ply"
    filter_glob: StringProperty(default="*.ply;*.splat", options={"HIDDEN"})

    def execute(self, context):
        try:
            obj = import_ply(context, self.filepath)
        except (ValueError, OSError) as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        for other in context.selected_objects:
            other.select_set(False)
        obj.select_set(True)
        context.view_layer.objects.active = obj
        self.report({"INFO"}, f"Imported {len(obj.data.vertices)} Gaussians as {obj.name!r}")
        return {"FINISHED"}


class DREAM3DVG_OT_export_ply(bpy.types.Operator, ExportHelper):
    """Export a point cloud of Gaussians as a 3DGS .ply (world space)"""

    bl_idname = "dream3dvg.export_ply"
    bl_label = "Export PLY Splat"
    bl_options = {"REGISTER"}

    filename_ext = ".ply"
    filter_glob: StringProperty(default="*.ply", options={"HIDDEN"})
    object_name: StringProperty(name="Object", description="Point cloud to export (empty: the active one)")

    def execute(self, context):
        obj = splat_object(context, self.object_name)
        if obj is None:
            self.report({"ERROR"}, "Select a Gaussians point cloud (or a result that has one)")
            return {"CANCELLED"}
        try:
            export_ply(obj, self.filepath)
        except (ValueError, OSError) as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report({"INFO"}, f"Wrote {len(obj.data.vertices)} Gaussians to {self.filepath}")
        return {"FINISHED"}


CLASSES = (DREAM3DVG_OT_import_ply, DREAM3DVG_OT_export_ply)
