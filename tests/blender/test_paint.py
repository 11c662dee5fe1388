"""scene.paint (``mesh_paint``) against Blender's own answers: the material of each triangle Blender draws,
the colour attribute and the materials' colours in sRGB as Blender converts them, an image
texture's pixels under each triangle's UV centre."""
from __future__ import annotations

import bpy
import numpy as np
import pytest
from mathutils import Color

from dream3dvg_testing import addon_module


@pytest.fixture
def read(addon):
    return addon_module(addon, "scene.read")


@pytest.fixture
def paint(addon):
    return addon_module(addon, "scene.paint")


def test_material_groups_label_each_triangle_by_its_polygons_material(read, paint):
    """Per triangle of ``mesh_arrays`` the material Blender gives its polygon: slots that hold
    one material share a label, a mesh showing one material has no groups."""
    bpy.ops.mesh.primitive_cube_add(size=2.0)
    obj = bpy.context.active_object
    red, blue = bpy.data.materials.new("red"), bpy.data.materials.new("blue")
    for material in (red, blue, red):  # slot 2 holds slot 0's material again
        obj.data.materials.append(material)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    assert paint.mesh_paint(obj, depsgraph)[1] is None  # every face still in slot 0
    for polygon in obj.data.polygons:
        polygon.material_index = polygon.index % 3
    obj.modifiers.new("subd", "SUBSURF").levels = 1  # the evaluated mesh: 24 quads, 48 triangles
    depsgraph = bpy.context.evaluated_depsgraph_get()
    groups = paint.mesh_paint(obj, depsgraph)[1]
    evaluated = obj.evaluated_get(depsgraph).to_mesh()
    try:
        evaluated.calc_loop_triangles()
        names = [evaluated.materials[evaluated.polygons[t.polygon_index].material_index].name
                 for t in evaluated.loop_triangles]
    finally:
        obj.evaluated_get(depsgraph).to_mesh_clear()
    assert len(groups) == len(read.mesh_arrays(obj, depsgraph)[1]) == 48
    assert sorted(set(names)) == ["blue", "red"]
    for name in ("red", "blue"):  # one label per material, whichever slot it sits in
        assert len({int(g) for g, n in zip(groups, names) if n == name}) == 1
    assert len(set(groups.tolist())) == 2


def test_triangle_colors_are_blenders_paint_and_material_colours_in_srgb(read, paint):
    """Per triangle corner the active colour attribute (sRGB, as Blender converts it), else
    per triangle its material's Base Color; a mesh with neither has none."""
    bpy.ops.mesh.primitive_cube_add(size=2.0)
    obj = bpy.context.active_object
    depsgraph = bpy.context.evaluated_depsgraph_get()
    assert paint.mesh_paint(obj, depsgraph)[0] is None
    obj.data.materials.append(bpy.data.materials.new("untouched"))  # a new material's grey: no colour chosen
    assert paint.mesh_paint(obj, bpy.context.evaluated_depsgraph_get())[0] is None
    obj.data.materials.clear()
    red = bpy.data.materials.new("red")
    red.use_nodes = True
    red.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = (0.2, 0.0, 0.0, 1.0)
    obj.data.materials.append(red)
    colors = paint.mesh_paint(obj, bpy.context.evaluated_depsgraph_get())[0]
    srgb = Color((0.2, 0.0, 0.0)).from_scene_linear_to_srgb()
    assert colors.shape == (12, 3)
    np.testing.assert_allclose(colors, np.tile(tuple(srgb), (12, 1)), atol=1e-6)
    attribute = obj.data.color_attributes.new("paint", "BYTE_COLOR", "POINT")
    for i, value in enumerate(attribute.data):
        value.color_srgb = (i / 8, 1.0 - i / 8, 0.5, 1.0)
    obj.data.color_attributes.active_color = attribute
    depsgraph = bpy.context.evaluated_depsgraph_get()
    colors = paint.mesh_paint(obj, depsgraph)[0]
    _, faces = read.mesh_arrays(obj, depsgraph)
    expected = np.array([tuple(v.color_srgb)[:3] for v in attribute.data])[faces]
    assert colors.shape == (12, 3, 3)
    np.testing.assert_allclose(colors, expected, atol=1.5 / 255)  # bytes: within a step of 8 bits


def test_an_image_texture_on_the_base_color_is_sampled_under_each_triangle(read, paint):
    """A UV sphere whose Base Color is an image, red on its left half (u < 0.5) and white on
    the right: each triangle gets the pixel under its UV centre, as the render shows it."""
    bpy.ops.mesh.primitive_uv_sphere_add(segments=32, ring_count=16)
    obj = bpy.context.active_object
    image = bpy.data.images.new("paint", 64, 32)
    pixels = np.ones((32, 64, 4), dtype=np.float32)
    pixels[:, :32, 1:3] = 0.0  # red where u < 0.5
    image.pixels.foreach_set(pixels.ravel())
    material = bpy.data.materials.new("textured")
    material.use_nodes = True
    nodes, links = material.node_tree.nodes, material.node_tree.links
    texture = nodes.new("ShaderNodeTexImage")
    texture.image = image
    links.new(texture.outputs["Color"], nodes["Principled BSDF"].inputs["Base Color"])
    obj.data.materials.append(material)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    colors = paint.mesh_paint(obj, depsgraph)[0]
    mesh = obj.evaluated_get(depsgraph).to_mesh()
    try:
        mesh.calc_loop_triangles()
        uv = mesh.uv_layers.active.data
        u = np.array([np.mean([uv[i].uv[0] for i in t.loops]) for t in mesh.loop_triangles])
    finally:
        obj.evaluated_get(depsgraph).to_mesh_clear()
    assert colors.shape == (len(read.mesh_arrays(obj, depsgraph)[1]), 3)
    np.testing.assert_allclose(colors[u < 0.5], np.tile([1.0, 0.0, 0.0], ((u < 0.5).sum(), 1)))
    np.testing.assert_allclose(colors[u >= 0.5], 1.0)
    # A sketch of it draws where the paint changes: its faces fall in the texture's two halves.
    import trimesh

    from core.guidance.mesh import MeshGuidance

    vertices, faces = read.mesh_arrays(obj, depsgraph)
    groups = MeshGuidance(trimesh.Trimesh(vertices, faces, process=False), colors=colors).face_groups
    assert len(np.unique(groups)) == 2 and len(np.unique(groups[u < 0.5])) == 1
