"""Blender's Line Art as the benchmarks time it beside the driver (bench/driver.py, bench/scene.py)."""
from __future__ import annotations

import bpy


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
