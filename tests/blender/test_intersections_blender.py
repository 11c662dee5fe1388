"""Intersection lines in a result's contour layer: a guidance sphere cut by a box.

Oracle: Blender's own ``Scene.ray_cast`` (each drawn point's ray, through the view plane
the layer lies in, to the surface it outlines) and ``Object.closest_point_on_mesh`` of both
evaluated meshes: an intersection line lies on both.
"""
from __future__ import annotations

import bpy
import numpy as np
from mathutils import Vector

from dream3dvg_testing import addon_module

from test_scene import _curves_hidden, _restore, add_box, make_result, mods, scene  # noqa: F401 (fixtures)

SIZE = 2.0  # the sphere's diameter


def layer_splines(mods, obj) -> list[np.ndarray]:
    """World points of each spline of ``obj``'s live contour layer."""
    layer = mods["contours"].contours_object(obj)
    if layer is None:
        return []
    m = np.array(layer.matrix_world)
    return [np.array([p.co[:3] for p in s.points]) @ m[:3, :3].T + m[:3, 3] for s in layer.data.splines]


def surface_distances(scene, points, meshes) -> np.ndarray:
    """(N, len(meshes)): how far from each evaluated mesh's surface the scene ray through
    each layer point first meets a mesh (inf where it meets none)."""
    eye = np.array(scene.camera.matrix_world.translation)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    shown = _curves_hidden(scene)
    out = np.full((len(points), len(meshes)), np.inf)
    try:
        for i, p in enumerate(points):
            direction = Vector((p - eye) / np.linalg.norm(p - eye))
            hit, location, *_ = scene.ray_cast(depsgraph, Vector(eye), direction)
            if not hit:
                continue
            for j, mesh in enumerate(meshes):
                evaluated = mesh.evaluated_get(depsgraph)
                local = evaluated.matrix_world.inverted() @ location
                ok, nearest, *_ = evaluated.closest_point_on_mesh(local)
                out[i, j] = (evaluated.matrix_world @ nearest - location).length if ok else np.inf
    finally:
        _restore(shown)
    return out


def sphere_cut_by_box(mods):
    """A unit sphere, a turned box cutting it, and a small sketch of the sphere."""
    bpy.ops.mesh.primitive_uv_sphere_add(radius=1.0)
    sphere = bpy.context.active_object
    box = add_box((0.7, -0.5, 0.35), (1.0, 1.0, 1.0))
    box.rotation_euler = (0.2, 0.3, 0.4)
    result = make_result(mods, "sphere sketch", sphere, n=8)
    bpy.context.view_layer.update()
    return sphere, box, result


def test_a_box_cutting_the_guidance_draws_its_intersection_line(addon, mods, scene):
    sphere, box, result = sphere_cut_by_box(mods)
    off = layer_splines(mods, result)
    assert off, "the sphere's own contours"
    result.dream3dvg.show_intersections = True
    on = layer_splines(mods, result)
    result.dream3dvg.show_intersections = False  # off again: the line goes
    assert len(layer_splines(mods, result)) == len(off)
    result.dream3dvg.show_intersections = True
    # The contours stay as they were; the intersection line comes after them.
    assert len(on) > len(off)
    for a, b in zip(off, on):
        np.testing.assert_allclose(a, b, atol=1e-6)
    extra = np.concatenate(on[len(off):])
    assert len(extra) >= 20
    near = surface_distances(scene, extra, (sphere, box))
    assert (near <= 0.01 * SIZE).all(1).mean() >= 0.99
    # Without the option no spline lies on both meshes.
    for spline in off:
        assert (surface_distances(scene, spline, (sphere, box)) <= 0.01 * SIZE).all(1).mean() < 0.5
    # Export SVG and Bake draw it as the layer's contours.
    camera = mods["driver"].scene_camera(scene)
    svg = mods["export"].svg_for(result, camera)
    group = svg[svg.index('<g id="contours">'):].split("</g>")[0]
    assert group.count("<path") == len(on)
    addon_module(addon, "scene.bake").bake_visibility(bpy.context, result, 1, 1)
    baked = [c for c in result.children if c.dream3dvg.role == "BAKED_CONTOURS"]
    assert len(baked) == 1 and len(baked[0].data.splines) == len(on)


def test_grease_pencil_draws_the_intersection_line_on_both_surfaces(addon, mods, scene):
    """Convert to Grease Pencil: its Contours layer gains the line where the box cuts the
    sphere, every point of it (taken back down its ray by the lift Grease Pencil's contours
    get, as Line Art's) within 1% of the size of both evaluated meshes."""
    from test_pencil import strokes

    sphere, box, result = sphere_cut_by_box(mods)
    pencils = addon_module(addon, "scene.grease_pencil")

    def contour_strokes():
        assert bpy.ops.dream3dvg.convert_grease_pencil(object_name=result.name) == {"FINISHED"}
        pencil = pencils.pencil_object(result)
        m = np.array(pencil.matrix_world)
        return [s @ m[:3, :3].T + m[:3, 3] for s in strokes(pencil, "Contours")]

    off = contour_strokes()
    result.dream3dvg.show_intersections = True
    on = contour_strokes()
    assert len(on) > len(off)
    depsgraph = bpy.context.evaluated_depsgraph_get()

    def gap(obj, p):
        evaluated = obj.evaluated_get(depsgraph)
        ok, nearest, *_ = evaluated.closest_point_on_mesh(evaluated.matrix_world.inverted() @ Vector(p))
        return (evaluated.matrix_world @ nearest - Vector(p)).length if ok else np.inf

    eye = np.array(scene.camera.matrix_world.translation)
    extra = eye + (np.concatenate(on[len(off):]) - eye) / (1.0 - pencils.SURFACE_OFFSET)
    assert len(extra) >= 20
    near = np.array([[gap(sphere, p), gap(box, p)] for p in extra])
    assert (near <= 0.01 * SIZE).all(1).mean() >= 0.99
