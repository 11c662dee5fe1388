"""Export SVG, Import/Export PLY and Bake visibility through their operators.

Oracles: ``core.vector.svg.to_svg`` with verdicts from ``core.visibility`` (occluder built here
from Blender's triangles), plyfile reading the exported file, the camera's keyframes.
"""
from __future__ import annotations

import bpy
import numpy as np
import pytest
from plyfile import PlyData

from dream3dvg_testing import addon_module
from test_driver import (OFFSET, expected, occluder_sphere, place_camera, random_gaussians,
                         sphere_strokes, transform)

from core.gaussians import Gaussians, load_ply, save_ply
from core.vector.svg import to_svg


@pytest.fixture
def result(addon):
    scene = bpy.context.scene
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 200, 160, 100
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    scene.collection.objects.link(cam)
    scene.camera = cam
    curves = addon_module(addon, "scene.curves")
    art = sphere_strokes(30, seed=7, length=1.2)
    obj = curves.write_curves("result", art, transform())
    sphere = occluder_sphere()
    obj.dream3dvg.occluder = sphere
    obj.dream3dvg.show_contours = False  # occlusion alone: test_layer_overlap_blender.py has the layer's part
    obj.dream3dvg.hidden_opacity = 0.3
    # An animated camera half way round the object over frames 1..5.
    for frame, angle in ((1, 0.0), (5, 0.5 * np.pi)):
        place_camera(cam, OFFSET + 6.0 * np.array([np.cos(angle), np.sin(angle), 0.2]))
        cam.keyframe_insert("location", frame=frame)
        cam.keyframe_insert("rotation_euler", frame=frame)
    scene.frame_set(1)
    return obj, art, sphere


def scene_camera_in(obj):
    from core.camera import Camera, fov_from_lens

    scene, cam = bpy.context.scene, bpy.context.scene.camera
    w, h = scene.render.resolution_x, scene.render.resolution_y
    fov = fov_from_lens(cam.data.lens, cam.data.sensor_width, cam.data.sensor_height, cam.data.sensor_fit, w, h)
    local = np.linalg.inv(np.array(obj.matrix_world)) @ np.array(cam.matrix_world, dtype=np.float64)
    return Camera(local, fov, w, h)


@pytest.mark.parametrize("split", [False, True])
def test_export_svg_is_core_to_svg_for_each_frame(result, tmp_path, split):
    obj, art, sphere = result
    obj.dream3dvg.split_segments = split
    path = tmp_path / "view.svg"
    assert bpy.ops.dream3dvg.export_svg(filepath=str(path), object_name="result", scope="RESULT", use_range=True,
                                        frame_start=1, frame_end=3) == {"FINISHED"}
    files = sorted(tmp_path.glob("view_*.svg"))
    assert [f.name for f in files] == ["view_0001.svg", "view_0002.svg", "view_0003.svg"]
    texts = set()
    for frame, file in zip((1, 2, 3), files):
        bpy.context.scene.frame_set(frame)
        want = expected(obj, art, sphere)
        visible = want.sample_visible if split else want.visible
        oracle = to_svg(art, scene_camera_in(obj), visible=visible, hidden_opacity=0.3)
        assert file.read_text() == oracle
        texts.add(oracle)
    assert len(texts) == 3 and 'opacity="0.3"' in "".join(texts)


def test_export_svg_without_a_result_is_a_message(addon, tmp_path):
    with pytest.raises(RuntimeError, match="No Dream3DVG result"):
        bpy.ops.dream3dvg.export_svg(filepath=str(tmp_path / "x.svg"), scope="RESULT")
    with pytest.raises(RuntimeError, match="draws no Dream3DVG result"):
        bpy.ops.dream3dvg.export_svg(filepath=str(tmp_path / "x.svg"))


def test_ply_round_trip_through_the_operators(addon, tmp_path):
    g = random_gaussians(40, seed=3)
    source = tmp_path / "in.ply"
    save_ply(source, Gaussians.from_numpy(g))
    assert bpy.ops.dream3dvg.import_ply(filepath=str(source)) == {"FINISHED"}
    obj = bpy.context.active_object
    assert obj.name == "in" and len(obj.data.vertices) == 40
    out = tmp_path / "out.ply"
    assert bpy.ops.dream3dvg.export_ply(filepath=str(out)) == {"FINISHED"}
    ply = PlyData.read(str(out))["vertex"]
    np.testing.assert_array_equal(np.stack([ply["x"], ply["y"], ply["z"]], 1), g["means"])
    np.testing.assert_array_equal(ply["opacity"], g["opacity_logits"])
    np.testing.assert_array_equal(np.stack([ply[f"rot_{i}"] for i in range(4)], 1), g["quats"])
    np.testing.assert_array_equal(np.stack([ply[f"f_rest_{i}"] for i in range(9)], 1),
                                  g["sh_rest"].transpose(0, 2, 1).reshape(40, -1))
    # Moving the object moves what is exported (world space).
    obj.location = (1.0, 2.0, 3.0)
    obj.scale = (2.0, 2.0, 2.0)
    bpy.context.view_layer.update()
    bpy.ops.dream3dvg.export_ply(filepath=str(out), object_name=obj.name)
    moved = load_ply(out)
    np.testing.assert_allclose(moved.means.numpy(), g["means"] * 2 + [1, 2, 3], atol=1e-5)
    np.testing.assert_allclose(moved.log_scales.numpy(), g["log_scales"] + np.log(2), atol=1e-5)


def test_import_ply_of_a_plain_point_cloud_is_a_message(addon, tmp_path):
    from plyfile import PlyElement

    data = np.zeros(3, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    path = tmp_path / "plain.ply"
    PlyData([PlyElement.describe(data, "vertex")]).write(str(path))
    with pytest.raises(RuntimeError, match="not a 3D Gaussian splat"):
        bpy.ops.dream3dvg.import_ply(filepath=str(path))


def test_bake_keyframes_the_verdict_of_every_frame(result):
    obj, art, sphere = result
    assert bpy.ops.dream3dvg.bake_visibility(object_name="result", frame_start=1, frame_end=5) == {"FINISHED"}
    assert obj.dream3dvg.baked
    mats = [m.name for m in obj.data.materials]
    assert mats == [f"result path {i:03d}" for i in range(30)]
    assert [s.material_index for s in obj.data.splines] == list(range(30))
    changed = False
    previous = None
    for frame in range(1, 6):
        bpy.context.scene.frame_set(frame)
        want = expected(obj, art, sphere).visible
        opacity = np.array([bpy.data.materials[f"result path {i:03d}"].node_tree.nodes["Opacity"]
                            .inputs[1].default_value for i in range(30)])
        np.testing.assert_allclose(opacity, np.where(want, 1.0, 0.3), atol=1e-6)
        alpha = np.array([bpy.data.materials[f"result path {i:03d}"].diffuse_color[3] for i in range(30)])
        np.testing.assert_allclose(alpha, np.where(want, 1.0, 0.3), atol=1e-6)
        assert [s.material_index for s in obj.data.splines] == list(range(30))  # driver is off
        changed |= previous is not None and not np.array_equal(previous, want)
        previous = want
    assert changed  # the camera path really changes verdicts
    assert bpy.ops.dream3dvg.bake_visibility(object_name="result", clear=True) == {"FINISHED"}
    assert [m.name for m in obj.data.materials] == ["result visible", "result hidden"]
    assert "result path 000" not in bpy.data.materials
    bpy.context.scene.frame_set(2)
    want = expected(obj, art, sphere).visible
    assert [s.material_index for s in obj.data.splines] == list(np.where(want, 0, 1))


def test_bake_of_icons_keyframes_the_fill_faces(addon):
    scene = bpy.context.scene
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    scene.collection.objects.link(cam)
    scene.camera = cam
    place_camera(cam, OFFSET + np.array([6.0, 0.0, 0.5]))
    curves = addon_module(addon, "scene.curves")
    art = sphere_strokes(10, style="icon")
    obj = curves.write_curves("icons", art, transform())
    sphere = occluder_sphere()
    obj.dream3dvg.occluder = sphere
    bpy.ops.dream3dvg.bake_visibility(object_name="icons", frame_start=1, frame_end=2)
    fill = curves.fill_object(obj)
    faces = np.array([p.material_index for p in fill.data.polygons])
    np.testing.assert_array_equal(faces, np.repeat(np.arange(10), curves.COONS_GRID ** 2))
    want = expected(obj, art, sphere).visible
    opacity = [bpy.data.materials[f"icons fill path {i:03d}"].node_tree.nodes["Opacity"].inputs[1].default_value
               for i in range(10)]
    np.testing.assert_allclose(opacity, np.where(want, 1.0, obj.dream3dvg.hidden_opacity), atol=1e-6)
    assert not want.all() and want.any()


@pytest.mark.parametrize("name", ["", "folder/", ".svg"])
def test_export_svg_without_a_file_name_is_refused(result, tmp_path, monkeypatch, name):
    """Issue 14 item 9: an empty path wrote a hidden ./.svg."""
    monkeypatch.chdir(tmp_path)
    with pytest.raises(RuntimeError, match="needs a file name"):
        bpy.ops.dream3dvg.export_svg(filepath=name, object_name="result", scope="RESULT")
    assert list(tmp_path.rglob("*.svg")) == []
