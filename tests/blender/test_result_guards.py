"""A result's odd transforms, odd settings and odd occluders (issue 22 items 1, 14, 15, 17):
the right result, or one message naming the object; never an exception out of a handler.

Oracles: the contour layer of a non-uniformly scaled result against ``layer_extractor``
built here from Blender's own world-space triangles and world camera, the child's points
projected by Blender (``world_to_camera_view``); settings read back from Blender's RNA; the
exported SVG parsed by ElementTree.
"""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import bpy
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dream3dvg_testing import addon_module
from test_contours_blender import child, distance_to_line, mods, projected_points, result, scene  # noqa: F401
from test_driver import sphere_strokes, transform

from core.camera import Camera, fov_from_lens
from core.visibility.contours import layer_extractor

HANDLER_ERROR = "Error in bpy.app.handlers"
CASES = settings(max_examples=15, deadline=None, derandomize=True, database=None,
                 suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


def world_oracle(mesh_obj):
    """The contours of ``mesh_obj`` in world space, seen by the scene camera (rigid)."""
    import trimesh

    scene = bpy.context.scene
    cam = scene.camera
    w, h = scene.render.resolution_x, scene.render.resolution_y
    fov = fov_from_lens(cam.data.lens, cam.data.sensor_width, cam.data.sensor_height, cam.data.sensor_fit, w, h)
    me = mesh_obj.data
    me.calc_loop_triangles()
    m = np.array(mesh_obj.matrix_world)
    co = np.array([v.co[:] for v in me.vertices]) @ m[:3, :3].T + m[:3, 3]
    tris = np.array([t.vertices[:] for t in me.loop_triangles])
    extractor = layer_extractor(trimesh.Trimesh(co, tris, process=False))
    return extractor.polylines(Camera(np.array(cam.matrix_world), fov, w, h))


@pytest.mark.parametrize("scale", [(1.0, 1.2, 1.0), (1.0, 3.0, 1.0), (1.0, 1.0, 0.5)])
def test_a_non_uniform_scale_keeps_the_contour_layer_right(addon, mods, scene, result, scale, tmp_path):
    monkey = bpy.data.objects["Suzanne"]
    monkey.scale = result.scale = scale  # the guidance scaled with its sketch
    bpy.context.view_layer.update()
    lines = world_oracle(monkey)
    layer = child(mods, result)
    got = projected_points(layer)
    assert len(lines) >= 2 and len(got) == len(lines)
    for g, (line, closed) in zip(got, lines):
        loop = np.vstack([line, line[:1]]) if closed else line
        assert distance_to_line(g, loop).max() < 0.05
    # Its own frame is a similarity of the world: the line as wide across as along.
    linear = np.array(layer.matrix_world)[:3, :3]
    gram = linear.T @ linear
    np.testing.assert_allclose(gram, gram[0, 0] * np.eye(3), atol=1e-6 * gram[0, 0])
    export = addon_module(addon, "operators.export")
    path = str(tmp_path / "scaled.svg")
    export.export_svg(bpy.context, result, path)
    group = [g for g in ET.parse(path).getroot().iter("{http://www.w3.org/2000/svg}g") if g.get("id") == "contours"]
    assert len(group) == 1 and len(list(group[0])) == len(lines)


def test_a_camera_scaled_to_zero_is_named_once(mods, scene, result, capfd):
    scene.camera.scale = (0.0, 0.0, 0.0)
    for frame in (1, 2, 3):
        bpy.context.view_layer.update()
        scene.frame_set(frame)
    out, err = capfd.readouterr()
    assert HANDLER_ERROR not in out + err
    assert (out + err).count("camera 'Camera' is not used") == 1


def test_a_result_scaled_to_zero_is_named(addon, mods, scene, result, capfd, tmp_path):
    result.scale = (1.0, 0.0, 1.0)
    bpy.context.view_layer.update()
    out, err = capfd.readouterr()
    assert HANDLER_ERROR not in out + err and "'result' is scaled to zero" in out
    assert child(mods, result) is None  # no outline of an earlier view left standing
    with pytest.raises(RuntimeError, match="'result' is scaled to zero"):
        bpy.ops.dream3dvg.export_svg(filepath=str(tmp_path / "zero.svg"), scope="RESULT", object_name="result")


def test_a_faceless_or_flat_occluder_is_named_and_leaves_no_stale_outline(mods, scene, result, capfd):
    monkey = bpy.data.objects["Suzanne"]
    monkey.data = bpy.data.meshes.new("empty")
    bpy.context.view_layer.update()
    assert child(mods, result) is None
    flat = bpy.data.meshes.new("flat")
    flat.from_pydata([(0, 0, 0), (1, 0, 0), (2, 0, 0)], [], [(0, 1, 2)])
    monkey.data = flat
    bpy.context.view_layer.update()
    out, err = capfd.readouterr()
    assert HANDLER_ERROR not in out + err
    assert child(mods, result) is None or len(child(mods, result).data.splines) == 0
    assert "mesh 'Suzanne' has no faces" in out and "mesh 'Suzanne' hides nothing" in out


def test_a_deleted_occluder_is_said_not_silently_dropped(mods, scene, result, capfd, tmp_path):
    bpy.data.objects.remove(bpy.data.objects["Suzanne"])
    bpy.context.view_layer.update()
    problem = mods["driver"].contour_problem(result)
    assert problem is not None and "'result' draws no contour layer" in problem
    assert bpy.ops.dream3dvg.export_svg(filepath=str(tmp_path / "x.svg"), scope="RESULT",
                                        object_name="result") == {"FINISHED"}
    assert capfd.readouterr().out.count(problem) >= 1


def test_a_new_result_prints_nothing_about_missing_splines(mods, scene, capfd):
    options = {"tau_alpha": 0.7, "a": 0.25, "hidden_opacity": 0.3, "split_segments": False,
               "driver_enabled": True, "source_name": "Suzanne"}
    mods["curves"].write_curves("new sketch", sphere_strokes(8), transform(), options=options)
    bpy.context.view_layer.update()
    out, err = capfd.readouterr()
    assert "no splines" not in out + err and HANDLER_ERROR not in out + err


FLOATS = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([math.nan, 1e9, -1e9, 0.0]))


@CASES
@given(width=FLOATS, rgb=st.tuples(FLOATS, FLOATS, FLOATS), opacity=FLOATS, tau=FLOATS)
def test_settings_from_python_stay_finite_and_in_range(addon, mods, scene, result, tmp_path, width, rgb, opacity, tau):
    """Any float from Python: each setting reads back finite and within its RNA range; the
    layer's bevel is the width's; the exported SVG parses, its numbers finite."""
    s = result.dream3dvg
    s.contour_width, s.contour_color, s.hidden_opacity, s.tau_alpha = width, rgb, opacity, tau
    limits = addon_module(addon, "scene.result_settings")
    for name in ("contour_width", "hidden_opacity", "tau_alpha", "contour_color"):
        prop = s.bl_rna.properties[name]
        values = np.atleast_1d(np.asarray(getattr(s, name), dtype=np.float64))
        assert np.all(np.isfinite(values)) and np.all(values >= prop.hard_min) and np.all(values <= prop.hard_max)
    assert s.contour_width <= limits.MAX_CONTOUR_WIDTH_PX
    driver = mods["driver"]
    focal = driver.scene_camera(scene).focal
    assert child(mods, result).data.bevel_depth == pytest.approx(
        0.5 * s.contour_width * driver._near_depth(result) / focal, rel=1e-5)
    path = tmp_path / "settings.svg"
    addon_module(addon, "operators.export").export_svg(bpy.context, result, str(path))
    for element in ET.parse(path).getroot().iter():
        for key in ("stroke-width", "stroke-opacity", "opacity"):
            if key in element.attrib:
                assert math.isfinite(float(element.attrib[key]))
        assert "nan" not in " ".join(element.attrib.values()).lower()
