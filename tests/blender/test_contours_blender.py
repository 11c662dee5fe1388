"""The contour layer in Blender: the ``Contours`` child the driver writes, bake, SVG, reload.

Oracles: ``core.visibility.contours.layer_extractor`` built here from the Blender mesh's own triangles
(not the driver's cache) for a camera made from the Blender camera, and Blender's own
projection (``bpy_extras.object_utils.world_to_camera_view``) of the child's points: they
lie on the core's polylines and within 1 px of its fitted cubics.
"""
from __future__ import annotations

import bpy
import numpy as np
import pytest
from bpy_extras.object_utils import world_to_camera_view

from dream3dvg_testing import addon_module
from test_driver import OFFSET, SCALE, oracle_occluder, place_camera, sphere_strokes, transform

from core.camera import Camera, fov_from_lens
from core.visibility.contours import layer_extractor, sample_cubics

EYES = ([6.0, 0.5, 1.0], [-4.0, 4.0, 2.5], [0.5, -6.0, -1.0])


@pytest.fixture
def mods(addon):
    return {name: addon_module(addon, f"scene.{name}")
            for name in ("curves", "store", "driver", "contours")}


@pytest.fixture
def scene():
    scene = bpy.context.scene
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 320, 240, 100
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    scene.collection.objects.link(cam)
    scene.camera = cam
    place_camera(cam, OFFSET + np.array(EYES[0]))
    return scene


@pytest.fixture
def result(mods, scene):
    """A sketch result over Suzanne (scaled and placed as the result is): contours with folds,
    ears in front of the head, parts hidden."""
    bpy.ops.mesh.primitive_monkey_add(size=2.0 * SCALE * 0.9, location=tuple(OFFSET))
    monkey = bpy.context.active_object
    obj = mods["curves"].write_curves("result", sphere_strokes(24), transform())
    obj.dream3dvg.occluder = monkey
    bpy.context.view_layer.update()
    return obj


def child(mods, obj):
    return mods["contours"].contours_object(obj)


def oracle(obj, mesh_obj):
    """The core's extractor and the scene camera, from Blender's triangles and camera."""
    scene = bpy.context.scene
    cam = scene.camera
    w, h = scene.render.resolution_x, scene.render.resolution_y
    fov = fov_from_lens(cam.data.lens, cam.data.sensor_width, cam.data.sensor_height,
                        cam.data.sensor_fit, w, h)
    local = np.linalg.inv(np.array(obj.matrix_world)) @ np.array(cam.matrix_world)
    local[:3, :3] /= np.linalg.norm(local[:3, :3], axis=0)
    return layer_extractor(oracle_occluder(mesh_obj, obj).caster.mesh), Camera(local, fov, w, h)


def projected_points(contour_obj) -> list[np.ndarray]:
    """Each spline's points as scene camera pixels, by Blender's own projection."""
    scene = bpy.context.scene
    w, h = scene.render.resolution_x, scene.render.resolution_y
    m = contour_obj.matrix_world
    out = []
    for s in contour_obj.data.splines:
        ndc = [world_to_camera_view(scene, scene.camera, m @ p.co.xyz) for p in s.points]
        out.append(np.array([[p.x * w, (1.0 - p.y) * h] for p in ndc]))
    return out


def distance_to_line(points, line) -> np.ndarray:
    """Distance of each of ``points (n, 2)`` to the segments of the polyline ``line (k, 2)``."""
    a, ab = line[:-1], np.diff(line, axis=0)
    t = np.clip(np.einsum("nsk,sk->ns", points[:, None] - a, ab) / np.maximum((ab * ab).sum(1), 1e-18), 0, 1)
    return np.linalg.norm(points[:, None] - (a + t[..., None] * ab), axis=-1).min(1)


def assert_matches_core(contour_obj, obj, mesh_obj) -> None:
    """The child's splines, projected by Blender, are the core's polylines (in order) and lie
    within 1 px of its fitted cubics."""
    from core.visibility.contours import fit_paths

    extractor, camera = oracle(obj, mesh_obj)
    lines = extractor.polylines(camera)
    cubics = fit_paths(lines, extractor.tolerance_px, extractor.corner_deg)
    got = projected_points(contour_obj)
    assert len(lines) >= 2 and len(got) == len(lines)
    for g, (line, closed), ctrl in zip(got, lines, cubics):
        loop = np.vstack([line, line[:1]]) if closed else line
        assert distance_to_line(g, loop).max() < 1e-2          # on the core's polyline
        assert distance_to_line(line, np.vstack([g, g[:1]]) if closed else g).max() < 1e-2
        assert distance_to_line(g, sample_cubics(ctrl, 32).reshape(-1, 2)).max() < 1.0


def snapshot(contour_obj) -> list:
    return [[tuple(p.co) for p in s.points] for s in contour_obj.data.splines]


def test_contours_follow_the_camera_and_match_the_core(mods, scene, result):
    monkey = bpy.data.objects["Suzanne"]
    shapes = []
    for eye in EYES:
        place_camera(scene.camera, OFFSET + np.array(eye))
        bpy.context.view_layer.update()
        c = child(mods, result)
        assert c is not None and c.parent == result and c.dream3dvg.role == "CONTOURS"
        assert_matches_core(c, result, monkey)
        shapes.append(snapshot(c))
    assert shapes[0] != shapes[1] != shapes[2]
    # Rendered like the strokes: a bevel and the flat emission material.
    data = child(mods, result).data
    assert data.bevel_depth > 0 and data.materials[0].node_tree.nodes.get("Emission") is not None


def test_nothing_changed_writes_nothing(mods, scene, result):
    driver = mods["driver"]
    before, writes = snapshot(child(mods, result)), driver.stats["contour_writes"]
    for _ in range(3):
        bpy.context.view_layer.update()
        scene.frame_set(scene.frame_current)
    assert driver.stats["contour_writes"] == writes
    assert snapshot(child(mods, result)) == before
    place_camera(scene.camera, OFFSET + np.array(EYES[1]))
    bpy.context.view_layer.update()
    assert driver.stats["contour_writes"] == writes + 1


def test_toggle_off_removes_and_on_restores(mods, scene, result):
    assert child(mods, result) is not None
    result.dream3dvg.show_contours = False
    assert child(mods, result) is None
    assert not [o for o in bpy.data.objects if o.dream3dvg.role == "CONTOURS"]
    place_camera(scene.camera, OFFSET + np.array(EYES[1]))
    bpy.context.view_layer.update()
    assert child(mods, result) is None
    result.dream3dvg.show_contours = True
    assert child(mods, result) is not None


def test_no_mesh_occluder_no_layer(mods, scene):
    obj = mods["curves"].write_curves("bare", sphere_strokes(8), transform())
    bpy.context.view_layer.update()
    assert obj.dream3dvg.show_contours and child(mods, obj) is None


def test_width_and_colour_settings(mods, scene, result):
    depth = mods["driver"]._near_depth(result)
    focal = 0.5 * 320 / np.tan(0.5 * mods["driver"].scene_camera(scene).fov)
    result.dream3dvg.contour_width = 3.0
    result.dream3dvg.contour_color = (1.0, 0.0, 0.0)
    data = child(mods, result).data
    assert data.bevel_depth == pytest.approx(0.5 * 3.0 * depth / focal, rel=1e-5)
    assert tuple(data.materials[0].diffuse_color)[:3] == pytest.approx((1.0, 0.0, 0.0))


def test_survives_save_and_reload(mods, scene, result, tmp_path):
    path = str(tmp_path / "contours.blend")
    before = snapshot(child(mods, result))
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path)
    obj, scene = bpy.data.objects["result"], bpy.context.scene
    assert snapshot(child(mods, obj)) == before
    place_camera(scene.camera, OFFSET + np.array(EYES[2]))
    bpy.context.view_layer.update()
    assert len([o for o in obj.children if o.dream3dvg.role == "CONTOURS"]) == 1
    assert_matches_core(child(mods, obj), obj, bpy.data.objects["Suzanne"])


def test_bake_writes_one_contour_object_per_frame(addon, mods, scene, result):
    bake = addon_module(addon, "scene.bake")
    cam = scene.camera
    for frame, eye in ((1, EYES[0]), (4, [2.0, 6.0, 1.5])):  # an arc around the head
        place_camera(cam, OFFSET + np.array(eye))
        cam.keyframe_insert("location", frame=frame)
        cam.keyframe_insert("rotation_euler", frame=frame)
    bake.bake_visibility(bpy.context, result, 1, 4)
    baked = {o.name: o for o in result.children if o.dream3dvg.role == "BAKED_CONTOURS"}
    assert len(baked) == 4 and child(mods, result) is None
    for frame in (1, 2, 4):
        scene.frame_set(frame)
        shown = [o for o in baked.values() if not o.hide_render]
        assert [o.name for o in shown] == [f"result contours {frame:04d}"]
        assert not shown[0].hide_viewport
        assert_matches_core(shown[0], result, bpy.data.objects["Suzanne"])
    bake.clear_bake(result)
    assert not [o for o in result.children if o.dream3dvg.role == "BAKED_CONTOURS"]
    bpy.context.view_layer.update()
    scene.frame_set(2)
    assert child(mods, result) is not None


def test_export_svg_has_the_contour_group_when_on(addon, mods, scene, result, tmp_path):
    export, to_svg = addon_module(addon, "operators.export"), addon_module(addon, "core.vector.svg").to_svg
    driver = mods["driver"]
    path = str(tmp_path / "view.svg")
    export.export_svg(bpy.context, result, path)
    text = open(path, encoding="utf-8").read()
    assert '<g id="contours">' in text
    camera = driver.scene_camera(scene)
    paths = driver.contour_paths(result, camera)
    assert text == to_svg(mods["curves"].read_art(result), driver.object_camera(camera, result),
                          visible=driver.evaluate(result, camera).visible, hidden_opacity=0.2,
                          contours=paths, contour_width=result.dream3dvg.contour_width,
                          contour_color="#000000")
    result.dream3dvg.show_contours = False
    export.export_svg(bpy.context, result, path)
    assert '<g id="contours">' not in open(path, encoding="utf-8").read()


def test_cycles_renders_the_contours_where_the_core_puts_them(mods, scene, result, tmp_path):
    """Cycles (CPU, headless) draws the layer alone (mesh and strokes hidden) on white: the
    dark pixels are the core's curves, give or take the line's width."""
    scene.render.resolution_x, scene.render.resolution_y = 96, 72
    bpy.context.view_layer.update()
    monkey = bpy.data.objects["Suzanne"]
    monkey.hide_render = result.hide_render = True
    result.dream3dvg.contour_width = 2.0
    scene.world = bpy.data.worlds.new("white")
    scene.world.color = (1.0, 1.0, 1.0)
    scene.render.engine = "CYCLES"
    scene.cycles.samples, scene.cycles.device = 4, "CPU"
    scene.render.filepath = str(tmp_path / "frame.png")
    bpy.ops.render.render(write_still=True)
    pixels = np.array(bpy.data.images.load(scene.render.filepath).pixels[:]).reshape(72, 96, 4)
    dark = np.argwhere(pixels[::-1, :, :3].mean(-1) < 0.5)[:, ::-1] + 0.5  # (x, y) centres, y down
    extractor, camera = oracle(result, monkey)
    curve = np.concatenate([sample_cubics(c, 8).reshape(-1, 2) for c in extractor(camera)])
    curve = curve[(curve[:, 0] > 2) & (curve[:, 0] < 94) & (curve[:, 1] > 2) & (curve[:, 1] < 70)]
    assert len(dark) > 50 and len(curve) > 50
    gap = np.linalg.norm(dark[:, None] - curve[None], axis=-1)
    assert gap.min(1).max() < 2.5   # nothing drawn away from the curves
    assert np.mean(gap.min(0) < 1.5) > 0.95  # and the curves are drawn


@pytest.mark.parametrize("config, shown", [({"style": "sketch", "contour_layer": True}, True),
                                           ({"style": "sketch", "contour_layer": False}, False),
                                           ({"style": "icon", "contour_layer": True}, False)])
def test_a_stored_generation_keeps_its_layer_choice(mods, scene, result, config, shown):
    from types import SimpleNamespace

    artifact = SimpleNamespace(field=None, config=config, step=1, transform=transform(), extra={})
    mods["store"].store_artifact(result, artifact, {"source_name": "Suzanne"})
    assert result.dream3dvg.show_contours is shown
    assert (child(mods, result) is not None) is shown


@pytest.mark.parametrize("config, opaque", [({"style": "icon", "opaque_fills": True}, True),
                                            ({"style": "icon"}, False),  # made before opaque fills
                                            ({"style": "sketch", "opaque_fills": True}, False)])
def test_a_stored_icon_keeps_its_opaque_fills(mods, result, config, opaque):
    from types import SimpleNamespace

    artifact = SimpleNamespace(field=None, config=config, step=1, transform=transform(), extra={})
    mods["store"].store_artifact(result, artifact, {"source_name": "Suzanne"})
    assert result.dream3dvg.opaque_fills is opaque
