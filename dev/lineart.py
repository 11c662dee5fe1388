"""Blender's Line Art set up for comparison: timed beside the driver (bench/driver.py,
bench/scene.py), rendered beside our sketches (scripts/lineart_compare.py) and scored by
the same legibility measure (bench/quality.py --lineart)."""
from __future__ import annotations

import math
import tempfile
from pathlib import Path

import bpy
import numpy as np

from core.camera import fov_from_lens

INK_GREY = 0.8  # a rendered pixel darker than this is Line Art's ink


def add_lineart(scene, mesh=None):
    """A Grease Pencil v3 object whose Line Art modifier draws ``mesh`` (None: the whole
    scene) for the scene camera."""
    gp = bpy.data.grease_pencils_v3.new("Line Art")
    obj = bpy.data.objects.new("Line Art", gp)
    scene.collection.objects.link(obj)
    gp.layers.new("Lines").frames.new(scene.frame_current)
    ink = bpy.data.materials.new("Line Art ink")
    bpy.data.materials.create_gpencil_data(ink)
    gp.materials.append(ink)
    mod = obj.modifiers.new("Line Art", "LINEART")
    if mesh is None:
        mod.source_type = "SCENE"
    else:
        mod.source_type, mod.source_object = "OBJECT", mesh
    mod.target_layer, mod.target_material = "Lines", ink
    return obj


def lineart_strokes(obj) -> int:
    """Strokes Line Art drew on the current frame."""
    evaluated = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    return sum(len(layer.current_frame().drawing.strokes) for layer in evaluated.data.layers
               if layer.current_frame() is not None)


def _mesh_object(scene, mesh, groups):
    """``mesh`` (a trimesh) as a flat-shaded Blender object, with ``groups`` one material
    per label on its polygons (from_pydata keeps the faces' order)."""
    data = bpy.data.meshes.new("guidance mesh")
    data.from_pydata(np.asarray(mesh.vertices).tolist(), [], np.asarray(mesh.faces).tolist())
    if groups is not None:
        labels, index = np.unique(np.asarray(groups), return_inverse=True)
        for label in labels:
            data.materials.append(bpy.data.materials.new(f"group {label}"))
        data.polygons.foreach_set("material_index", index.astype(np.int32))
    obj = bpy.data.objects.new("guidance mesh", data)
    scene.collection.objects.link(obj)
    return obj


def _camera_object(scene, camera):
    """The scene camera at ``camera.c2w`` with its FoV (sensor fit AUTO, as core.camera)."""
    from mathutils import Matrix

    data = bpy.data.cameras.new("Camera")
    data.sensor_fit = "AUTO"
    data.angle = camera.fov  # AUTO fit: the angle along the larger side, as core.camera
    obj = bpy.data.objects.new("Camera", data)
    scene.collection.objects.link(obj)
    obj.matrix_world = Matrix(camera.c2w.tolist())
    scene.camera = obj
    scene.render.resolution_x, scene.render.resolution_y = camera.width, camera.height
    scene.render.resolution_percentage = 100
    fov = fov_from_lens(data.lens, data.sensor_width, data.sensor_height, data.sensor_fit,
                        camera.width, camera.height)
    if abs(fov - camera.fov) > 1e-5:
        raise RuntimeError(f"Blender camera FoV {fov} differs from the view's {camera.fov}")


def render_lineart(mesh, camera, stroke_px: float, crease_deg: float | None = None, groups=None):
    """Workbench render (a PIL RGB image on white, the camera's size) of Line Art's contour
    and crease lines of ``mesh`` (a trimesh, in the camera's space) seen by ``camera``.

    The scene is reset to factory settings (empty) first. A Grease Pencil object's LINEART
    modifier (``add_lineart``) draws contour and crease lines only (loose, edge-mark and
    intersection lines, which Line Art also draws by default, off); with ``groups`` (a label
    per face) each label becomes a material of the mesh and Line Art also draws their
    borders (``use_material``). ``crease_deg``: faces whose normals differ by more than this
    make a crease (Line Art's ``crease_threshold`` is the angle between the faces, 180 -
    ``crease_deg``); None keeps Line Art's default, 140 degrees between faces (40 here).
    Everything else at Line Art's defaults: visible lines only (occlusion level 0), stroke
    depth offset 0.05. The line radius makes the lines ``stroke_px`` wide at the object's
    distance. The mesh renders flat white, invisible on the white background."""
    from PIL import Image

    bpy.ops.wm.read_factory_settings(use_empty=True)  # dev.meshes.suzanne() leaves its monkey behind
    scene = bpy.context.scene
    source = _mesh_object(scene, mesh, groups)
    _camera_object(scene, camera)

    lineart = add_lineart(scene, source)
    mod = lineart.modifiers["Line Art"]
    mod.use_loose = mod.use_edge_mark = mod.use_intersection = False
    mod.use_material = groups is not None
    if crease_deg is not None:
        mod.crease_threshold = math.radians(180.0 - crease_deg)
    # Lines as wide as our strokes at the object's distance (Line Art's default 0.0025 is
    # under a pixel here and reads as dotted): a fair comparison of the drawings.
    mod.radius = 0.5 * stroke_px * float(np.linalg.norm(camera.eye)) / float(camera.intrinsics()[0, 0])
    lineart.show_in_front = True  # Line Art did the occlusion itself: no depth test against the mesh

    scene.render.engine = "BLENDER_WORKBENCH"
    # The mesh stays renderable (Line Art skips objects hidden from render) but is drawn flat
    # white on white, so the lines are all that shows.
    scene.display.shading.light = "FLAT"
    scene.display.shading.color_type = "SINGLE"
    scene.display.shading.single_color = (1.0, 1.0, 1.0)
    scene.display.render_aa = "8"
    scene.view_settings.view_transform = "Standard"
    scene.render.film_transparent = True  # composited on white below: no world colour to tune
    scene.render.image_settings.file_format = "PNG"
    scene.render.image_settings.color_mode = "RGBA"
    with tempfile.TemporaryDirectory() as tmp:
        scene.render.filepath = str(Path(tmp) / "lineart.png")
        bpy.ops.render.render()
        # Not write_still: it prints its own lines to stdout, where a bench writes JSON.
        bpy.data.images["Render Result"].save_render(scene.render.filepath)
        rgba = Image.open(scene.render.filepath).convert("RGBA")
    tile = Image.new("RGBA", rgba.size, "white")
    tile.alpha_composite(rgba)
    return tile.convert("RGB")


def lineart_ink(mesh, camera, stroke_px: float, crease_deg: float | None = None, groups=None) -> np.ndarray:
    """(H, W) bool: the pixels of ``render_lineart`` darker than ``INK_GREY``."""
    grey = np.asarray(render_lineart(mesh, camera, stroke_px, crease_deg, groups).convert("L"), dtype=np.float64)
    return grey / 255.0 < INK_GREY
