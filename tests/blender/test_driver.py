"""Scene writers and the view-dependent driver, in bpy, through the enabled add-on.

Oracles: the core's own control points and ``core.visibility.curve_visibility`` with a
RayOccluder built here from the Blender mesh's own triangles (independently of the driver's
cache), Blender's matrix math, and core.vector.paths.bezier for the fills and split pieces.
"""
from __future__ import annotations

import math

import bpy
import numpy as np
import pytest
import torch
import trimesh
from mathutils import Matrix

from dream3dvg_testing import addon_module

from core.camera import Camera
from core.vector.paths import VectorArt, bezier
from core.visibility import ImportanceField, RayOccluder, curve_visibility

SCALE, OFFSET = 1.5, np.array([0.4, -0.3, 0.2])


def transform() -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = SCALE * np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90 deg about z
    m[:3, 3] = OFFSET
    return m


def sphere_strokes(n=40, seed=0, style="sketch", length=0.5, segments=1) -> VectorArt:
    """Short strokes of ``segments`` cubics (or small loops) lying just outside the unit
    sphere, all around it."""
    g = torch.Generator().manual_seed(seed)
    centre = torch.randn((n, 3), generator=g, dtype=torch.float64)
    centre /= centre.norm(dim=1, keepdim=True)
    tangent = torch.linalg.cross(centre, torch.randn((n, 3), generator=g, dtype=torch.float64))
    tangent /= tangent.norm(dim=1, keepdim=True)
    other = torch.linalg.cross(centre, tangent)
    if style == "sketch":
        t = torch.linspace(-0.5 * length, 0.5 * length, 3 * segments + 1, dtype=torch.float64)[None, :, None]
        pts = centre[:, None] + t * tangent[:, None]
    else:
        ang = torch.arange(12, dtype=torch.float64)[None, :, None] / 12 * 2 * math.pi
        pts = centre[:, None] + 0.15 * (torch.cos(ang) * tangent[:, None] + torch.sin(ang) * other[:, None])
    pts = pts / pts.norm(dim=-1, keepdim=True) * 1.02
    colors = torch.rand((n, 4), generator=g) if style == "icon" else None
    return VectorArt(pts.float(), style, colors)


def occluder_sphere(radius=0.97):
    bpy.ops.mesh.primitive_uv_sphere_add(segments=48, ring_count=24, radius=radius * SCALE,
                                         location=tuple(OFFSET))
    return bpy.context.active_object


def oracle_occluder(mesh_obj, result_obj) -> RayOccluder:
    """The occluder mesh from Blender's own triangles, in the result's normalised space."""
    me = mesh_obj.data
    me.calc_loop_triangles()
    co = np.array([v.co[:] for v in me.vertices], dtype=np.float64)
    tris = np.array([t.vertices[:] for t in me.loop_triangles])
    rel = np.linalg.inv(np.array(result_obj.matrix_world)) @ np.array(mesh_obj.matrix_world)
    local = co @ rel[:3, :3].T + rel[:3, 3]
    return RayOccluder(trimesh.Trimesh(local, tris, process=False))


def place_camera(cam_obj, eye, target=OFFSET, lens=50.0):
    c2w = Camera.look_at(eye, target, (0, 0, 1), 0.5, 64, 64).c2w
    cam_obj.matrix_world = Matrix(c2w.tolist())
    cam_obj.data.lens = lens


def expected(result_obj, art, mesh_obj, field=None, tau=0.75):
    from core.camera import fov_from_lens

    scene = bpy.context.scene
    cam = scene.camera
    w = round(scene.render.resolution_x * scene.render.resolution_percentage / 100)
    h = round(scene.render.resolution_y * scene.render.resolution_percentage / 100)
    fov = fov_from_lens(cam.data.lens, cam.data.sensor_width, cam.data.sensor_height,
                        cam.data.sensor_fit, w, h)
    world = np.array(cam.matrix_world, dtype=np.float64)
    local = np.linalg.inv(np.array(result_obj.matrix_world)) @ world
    return curve_visibility(art, Camera(local, fov, w, h), field=field, tau_alpha=tau,
                            occluder=oracle_occluder(mesh_obj, result_obj))


def material_indices(obj) -> np.ndarray:
    return np.array([s.material_index for s in obj.data.splines])


@pytest.fixture
def mods(addon):
    return {name: addon_module(addon, f"scene.{name}") for name in ("curves", "points", "store", "driver")}


@pytest.fixture
def scene_with_camera():
    scene = bpy.context.scene
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 320, 240, 50
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    scene.collection.objects.link(cam)
    scene.camera = cam
    place_camera(cam, OFFSET + np.array([6.0, 0.5, 1.0]))
    return scene


def world_control_points(obj) -> np.ndarray:
    """Each spline's (co, handles) after matrix_world, in the core's control point order."""
    m = np.array(obj.matrix_world)
    out = []
    for s in obj.data.splines:
        bp = s.bezier_points
        if s.use_cyclic_u:
            k = len(bp)
            seq = [p for j in range(k) for p in (bp[j].co, bp[j].handle_right, bp[(j + 1) % k].handle_left)]
        else:
            seq = [bp[0].co] + [p for j in range(1, len(bp)) for p in
                                (bp[j - 1].handle_right, bp[j].handle_left, bp[j].co)]
        out.append([(m @ np.r_[v[:], 1.0])[:3] for v in seq])
    return np.array(out)


@pytest.mark.parametrize("style, segments, knots", [("sketch", 1, 2), ("sketch", 2, 3), ("icon", 4, 4)])
def test_spline_points_are_the_control_points_after_matrix_world(mods, style, segments, knots):
    art = sphere_strokes(12, style=style, segments=segments)
    obj = mods["curves"].write_curves("result", art, transform())
    assert all(s.type == "BEZIER" for s in obj.data.splines)
    assert [len(s.bezier_points) for s in obj.data.splines] == [knots] * 12
    assert all(s.use_cyclic_u == (style == "icon") for s in obj.data.splines)
    want = art.points.double().numpy() @ transform()[:3, :3].T + transform()[:3, 3]
    np.testing.assert_allclose(world_control_points(obj), want, atol=1e-5)
    np.testing.assert_allclose(mods["curves"].read_curves(obj), art.points.numpy(), atol=1e-6)
    assert [m.name for m in obj.data.materials] == ["result visible", "result hidden"]


def test_live_update_writes_in_place_and_rebuilds_on_a_new_count(mods):
    curves = mods["curves"]
    art = sphere_strokes(10)
    obj = curves.write_curves("result", art, transform())
    first = [s.as_pointer() for s in obj.data.splines]
    moved = VectorArt(art.points * 0.5, "sketch")
    curves.write_curves("result", moved, transform())
    assert [s.as_pointer() for s in obj.data.splines] == first
    np.testing.assert_allclose(curves.read_curves(obj), moved.points.numpy(), atol=1e-6)
    curves.write_curves("result", sphere_strokes(7), transform())
    assert len(obj.data.splines) == 7
    obj.data.splines[3].bezier_points.add(1)  # a user's extra point: rebuilt, not half-written
    again = sphere_strokes(7, seed=9)
    curves.write_curves("result", again, transform())
    assert [len(s.bezier_points) for s in obj.data.splines] == [2] * 7
    np.testing.assert_allclose(curves.read_curves(obj), again.points.numpy(), atol=1e-6)
    with pytest.raises(ValueError, match="NaN"):
        curves.write_curves("result", {"points": np.full((2, 4, 3), np.nan), "style": "sketch"}, np.eye(4))


def test_icon_fill_is_a_coons_patch_with_the_boundary_cubics_and_colours(mods):
    curves = mods["curves"]
    art = sphere_strokes(5, style="icon")
    obj = curves.write_curves("icons", art, transform())
    fill = curves.fill_object(obj)
    assert fill is not None and fill.parent == obj
    g = curves.COONS_GRID
    co = np.array([v.co[:] for v in fill.data.vertices]).reshape(5, g + 1, g + 1, 3)
    t = torch.linspace(0, 1, g + 1, dtype=torch.float64)
    segs = art.segments().double()
    np.testing.assert_allclose(co[:, :, 0], bezier(segs[:, 0], t).numpy(), atol=1e-5)   # bottom
    np.testing.assert_allclose(co[:, -1, :], bezier(segs[:, 1], t).numpy(), atol=1e-5)  # right
    np.testing.assert_allclose(co[:, ::-1, -1], bezier(segs[:, 2], t).numpy(), atol=1e-5)  # top
    np.testing.assert_allclose(co[:, 0, ::-1], bezier(segs[:, 3], t).numpy(), atol=1e-5)  # left
    colors = np.array([c.color[:] for c in fill.data.color_attributes["Col"].data]).reshape(5, -1, 4)
    np.testing.assert_allclose(colors, np.repeat(art.colors.numpy()[:, None], (g + 1) ** 2, 1), atol=1e-6)
    bpy.context.view_layer.update()
    assert np.allclose(np.array(fill.matrix_world), np.array(obj.matrix_world))


def test_camera_moves_and_frames_set_the_slots_core_visibility_predicts(mods, scene_with_camera):
    scene = scene_with_camera
    art = sphere_strokes(40)
    obj = mods["curves"].write_curves("result", art, transform())
    field = ImportanceField(seed=3)
    mods["store"].store_field(obj, field.to_dict())
    obj.dream3dvg.tau_alpha = 0.9  # the fresh field scores about 0.9: some curves pass
    sphere = occluder_sphere()
    obj.dream3dvg.occluder = sphere
    obj.dream3dvg.show_contours = False  # occlusion alone: test_layer_overlap_blender.py has the layer's part
    seen_hidden = 0
    for eye in ([6.0, 0.5, 1.0], [-5.0, 3.0, 2.0], [0.5, 0.2, 7.0]):
        place_camera(scene.camera, OFFSET + np.array(eye))
        bpy.context.view_layer.update()
        want = expected(obj, art, sphere, field.eval(), tau=0.9)
        np.testing.assert_array_equal(material_indices(obj), np.where(want.visible, 0, 1))
        seen_hidden += int((~want.visible).sum())
    assert 0 < seen_hidden < 3 * 40  # the scene really mixes verdicts
    # An animated camera: keyframes, then frame_set.
    cam = scene.camera
    for frame, eye in ((1, [6.0, -1.0, 0.5]), (11, [-6.0, 1.0, 0.5])):
        place_camera(cam, OFFSET + np.array(eye))
        cam.keyframe_insert("location", frame=frame)
        cam.keyframe_insert("rotation_euler", frame=frame)
    for frame in (1, 6, 11):
        scene.frame_set(frame)
        want = expected(obj, art, sphere, field.eval(), tau=0.9)
        np.testing.assert_array_equal(material_indices(obj), np.where(want.visible, 0, 1))


def test_driver_survives_save_and_open_and_can_be_switched_off(mods, scene_with_camera, tmp_path):
    art = sphere_strokes(30, seed=4)
    obj = mods["curves"].write_curves("result", art, transform())
    field = ImportanceField(seed=1)
    mods["store"].store_field(obj, field.to_dict())
    obj.dream3dvg.tau_alpha = 0.9
    obj.dream3dvg.occluder = occluder_sphere()
    obj.dream3dvg.show_contours = False  # occlusion alone: test_layer_overlap_blender.py has the layer's part
    path = str(tmp_path / "scene.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path)
    obj, sphere, scene = bpy.data.objects["result"], bpy.data.objects["Sphere"], bpy.context.scene
    stored = mods["store"].load_field(obj)
    for name, value in field.state_dict().items():
        np.testing.assert_array_equal(stored["state"][name], value.numpy())
    assert obj.dream3dvg.tau_alpha == pytest.approx(0.9)
    reloaded = ImportanceField.from_dict(stored).eval()
    for eye in ([-6.0, 0.0, 1.0], [0.0, 6.0, -2.0]):
        place_camera(scene.camera, OFFSET + np.array(eye))
        bpy.context.view_layer.update()
        want = expected(obj, art, sphere, reloaded, tau=0.9)
        assert not want.visible.all()
        np.testing.assert_array_equal(material_indices(obj), np.where(want.visible, 0, 1))
    before = material_indices(obj)
    obj.dream3dvg.driver_enabled = False
    place_camera(scene.camera, OFFSET + np.array([6.0, 0.0, 1.0]))
    bpy.context.view_layer.update()
    want = expected(obj, art, sphere, reloaded, tau=0.9)
    assert not np.array_equal(np.where(want.visible, 0, 1), before)  # the test can fail
    np.testing.assert_array_equal(material_indices(obj), before)
    obj.dream3dvg.driver_enabled = True
    np.testing.assert_array_equal(material_indices(obj), np.where(want.visible, 0, 1))


def test_user_edits_to_the_splines_are_honoured(mods, scene_with_camera):
    art = sphere_strokes(20, seed=2)
    obj = mods["curves"].write_curves("result", art, transform())
    sphere = occluder_sphere()
    obj.dream3dvg.occluder = sphere
    obj.dream3dvg.show_contours = False  # occlusion alone: test_layer_overlap_blender.py has the layer's part
    bpy.context.view_layer.update()
    # Drag every curve to the far side of the sphere (a user edit), then look again.
    for s in obj.data.splines:
        for p in s.bezier_points:
            for name in ("co", "handle_left", "handle_right"):
                v = np.array(getattr(p, name)[:])
                setattr(p, name, tuple(-v))
    bpy.context.view_layer.update()
    edited = VectorArt(torch.as_tensor(-art.points.numpy()), "sketch")
    want = expected(obj, edited, sphere)
    np.testing.assert_array_equal(material_indices(obj), np.where(want.visible, 0, 1))


def test_split_per_segment_pieces_follow_the_sample_verdicts(mods, scene_with_camera):
    driver = mods["driver"]
    art = sphere_strokes(30, seed=5, length=1.5)  # long strokes: many cross the silhouette
    obj = mods["curves"].write_curves("result", art, transform())
    sphere = occluder_sphere()
    obj.dream3dvg.occluder = sphere
    obj.dream3dvg.show_contours = False  # occlusion alone: test_layer_overlap_blender.py has the layer's part
    obj.dream3dvg.split_segments = True
    place_camera(bpy.context.scene.camera, OFFSET + np.array([0.0, 6.0, 0.5]))
    bpy.context.view_layer.update()
    want = expected(obj, art, sphere)
    split = driver.split_object(obj)
    assert split is not None and obj.hide_render and not split.hide_render
    intervals = want.intervals()
    pieces = [(i, u0, u1, v) for i, path in enumerate(intervals) for (u0, u1, v) in path]
    assert len(split.data.splines) == len(pieces)
    assert sum(len(p) > 1 for p in intervals) >= 3
    segs = art.segments().double()[:, 0]
    for spline, (i, u0, u1, shown) in zip(split.data.splines, pieces):
        bp = spline.bezier_points
        ends = bezier(segs[i], torch.tensor([u0, u1], dtype=torch.float64)).numpy()
        np.testing.assert_allclose([bp[0].co[:], bp[-1].co[:]], ends, atol=1e-5)
        assert spline.material_index == (0 if shown else 1)
    obj.dream3dvg.split_segments = False
    assert driver.split_object(obj) is None and not obj.hide_render


def test_viewport_camera_from_the_view_and_projection_matrices(mods):
    from types import SimpleNamespace

    driver = mods["driver"]
    truth = Camera.look_at([3.0, -2.0, 1.5], [0.0, 0.2, 0.1], (0, 0, 1), 0.7, 400, 300)
    t = math.tan(0.35)
    near, far = 0.1, 100.0
    proj = np.zeros((4, 4))
    proj[0, 0], proj[1, 1] = 1.0 / t, 400 / 300 / t
    proj[2, 2], proj[2, 3], proj[3, 2] = -(far + near) / (far - near), -2 * far * near / (far - near), -1.0
    r3d = SimpleNamespace(is_perspective=True, window_matrix=Matrix(proj.tolist()),
                          view_matrix=Matrix(np.linalg.inv(truth.c2w).tolist()))
    got = driver.viewport_camera(SimpleNamespace(width=400, height=300), r3d)
    np.testing.assert_allclose(got.c2w, truth.c2w, atol=1e-6)
    assert got.fov == pytest.approx(0.7, abs=1e-6) and (got.width, got.height) == (400, 300)
    r3d.is_perspective = False
    assert driver.viewport_camera(SimpleNamespace(width=400, height=300), r3d) is None


def random_gaussians(n=50, rest=True, seed=0) -> dict:
    rng = np.random.default_rng(seed)
    d = {"means": rng.normal(size=(n, 3)), "log_scales": rng.normal(-3, 0.3, size=(n, 3)),
         "quats": rng.normal(size=(n, 4)), "opacity_logits": rng.normal(size=n),
         "sh_dc": rng.normal(size=(n, 3))}
    if rest:
        d["sh_rest"] = rng.normal(size=(n, 3, 3))
    return {k: v.astype(np.float32) for k, v in d.items()}


def test_point_cloud_has_the_gaussian_attributes_and_round_trips(mods):
    points = mods["points"]
    g = random_gaussians()
    obj = points.write_points("splat", g, transform())
    attrs = obj.data.attributes
    for name in ["opacity"] + [f"scale_{i}" for i in range(3)] + [f"rot_{i}" for i in range(4)] + \
            [f"f_dc_{i}" for i in range(3)] + [f"f_rest_{i}" for i in range(9)]:
        assert attrs[name].data_type == "FLOAT" and attrs[name].domain == "POINT", name
    np.testing.assert_array_equal([a.value for a in attrs["opacity"].data], g["opacity_logits"])
    np.testing.assert_array_equal([a.value for a in attrs["rot_2"].data], g["quats"][:, 2])
    np.testing.assert_array_equal([a.value for a in attrs["f_rest_4"].data],
                                  g["sh_rest"].transpose(0, 2, 1).reshape(50, -1)[:, 4])
    col = np.array([c.color[:] for c in obj.data.color_attributes["Col"].data])
    np.testing.assert_allclose(col[:, :3], np.clip(0.28209479177387814 * g["sh_dc"] + 0.5, 0, 1), atol=1e-6)
    np.testing.assert_allclose(col[:, 3], 1 / (1 + np.exp(-g["opacity_logits"])), atol=1e-6)
    back = points.read_points(obj)
    assert set(back) == set(g)
    for k in g:
        np.testing.assert_array_equal(back[k], g[k])
    # World space: Blender's matrix applied to the means, scales by the uniform scale.
    world = points.read_points(obj, world=True)
    m = np.array(obj.matrix_world)
    np.testing.assert_allclose(world["means"], g["means"] @ m[:3, :3].T + m[:3, 3], atol=1e-5)
    np.testing.assert_allclose(world["log_scales"], g["log_scales"] + np.log(SCALE), atol=1e-5)
    from core.gaussians import quat_to_matrix
    r_world = quat_to_matrix(torch.as_tensor(world["quats"], dtype=torch.float64)).numpy()
    r_local = quat_to_matrix(torch.as_tensor(g["quats"], dtype=torch.float64)).numpy()
    np.testing.assert_allclose(r_world, (m[:3, :3] / SCALE) @ r_local, atol=1e-5)
    assert obj.modifiers["Splat Display"].node_group is not None
    bpy.context.view_layer.update()
    clouds = [i.object for i in bpy.context.evaluated_depsgraph_get().object_instances
              if i.object.type == "POINTCLOUD" and i.object.original == obj]
    assert clouds and len(clouds[0].data.points) == 50
    radius = np.array([p.radius for p in clouds[0].data.points])
    np.testing.assert_allclose(radius, np.exp(g["log_scales"]).mean(1), rtol=1e-5)
    assert clouds[0].data.materials[0].name == "Dream3DVG splat"
    with pytest.raises(ValueError, match="attribute"):
        bpy.ops.mesh.primitive_cube_add()
        points.read_points(bpy.context.active_object)


def test_icon_fill_faces_follow_the_verdicts(addon, mods, scene_with_camera):
    curves = mods["curves"]
    art = sphere_strokes(16, seed=6, style="icon")
    obj = curves.write_curves("icons", art, transform())
    sphere = occluder_sphere()
    obj.dream3dvg.occluder = sphere
    place_camera(bpy.context.scene.camera, OFFSET + np.array([0.0, -6.0, 1.0]))
    bpy.context.view_layer.update()
    want = expected(obj, art, sphere)
    assert want.visible.any() and not want.visible.all()
    faces = np.array([p.material_index for p in curves.fill_object(obj).data.polygons])
    np.testing.assert_array_equal(faces, np.repeat(np.where(want.visible, 0, 1), curves.COONS_GRID ** 2))
    np.testing.assert_array_equal(material_indices(obj), np.where(want.visible, 0, 1))
    # An icon with opaque fills draws every loop (as trained: far to near, nearer covering),
    # in the slots, the fill faces and the SVG export alike; off again, the verdicts return.
    export = addon_module(addon, "operators.export")
    obj.dream3dvg.opaque_fills = True
    bpy.context.view_layer.update()
    faces = np.array([p.material_index for p in curves.fill_object(obj).data.polygons])
    assert not faces.any() and not material_indices(obj).any()
    assert 'data-visible="false"' not in export.svg_for(obj, mods["driver"].scene_camera(bpy.context.scene))
    obj.dream3dvg.opaque_fills = False
    bpy.context.view_layer.update()
    np.testing.assert_array_equal(material_indices(obj), np.where(want.visible, 0, 1))
