"""scene.read against Blender's own answers: the evaluated mesh (modifiers, object transform)
in world space, and cameras built from camera objects."""
from __future__ import annotations

import math

import bpy
import numpy as np
import pytest
from bpy_extras.object_utils import world_to_camera_view
from mathutils import Matrix, Vector

from dream3dvg_testing import addon_module


@pytest.fixture
def read(addon):
    return addon_module(addon, "scene.read")


def _cube_with_modifiers():
    bpy.ops.mesh.primitive_cube_add(size=2.0)
    obj = bpy.context.active_object
    obj.modifiers.new("subd", "SUBSURF").levels = 1
    obj.matrix_world = (Matrix.Translation((1.0, -2.0, 0.5)) @ Matrix.Rotation(0.7, 4, "Z")
                        @ Matrix.Diagonal((1.5, 1.0, 0.5, 1.0)))
    return obj


def test_mesh_arrays_are_the_evaluated_mesh_in_world_space(read):
    obj = _cube_with_modifiers()
    depsgraph = bpy.context.evaluated_depsgraph_get()
    vertices, faces = read.mesh_arrays(obj, depsgraph)
    evaluated = obj.evaluated_get(depsgraph).to_mesh()
    try:
        expected = np.array([tuple(obj.matrix_world @ v.co) for v in evaluated.vertices])
        evaluated.transform(obj.matrix_world)  # Blender's own world-space triangles
        evaluated.calc_loop_triangles()
        area = sum(t.area for t in evaluated.loop_triangles)
        tri_expected = np.array([tuple(t.vertices) for t in evaluated.loop_triangles])
    finally:
        obj.evaluated_get(depsgraph).to_mesh_clear()
    assert len(vertices) == 26 and len(faces) == 48  # subdivided cube: 24 quads
    np.testing.assert_allclose(vertices, expected, atol=1e-5)
    np.testing.assert_array_equal(faces, tri_expected)
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    world_area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum()
    assert world_area == pytest.approx(area, rel=1e-5)


def test_mesh_flat_reads_what_blender_triangulates(read):
    """The attribute arrays (position, .corner_vert) give the vertices and the triangles of
    Blender's own per-item ``co`` and ``loop_triangles.vertices``: quads, n-gons (a cylinder's
    caps), under a shape key and a modifier, as evaluated."""
    bpy.ops.mesh.primitive_cylinder_add(vertices=24)      # two 24-gons
    obj = bpy.context.active_object
    obj.shape_key_add(name="basis")
    key = obj.shape_key_add(name="bend")
    for i, point in enumerate(key.data):
        point.co = point.co + Vector((0.1 * math.sin(i), 0.0, 0.05 * i))
    key.value = 0.7
    obj.modifiers.new("bevel", "BEVEL")
    depsgraph = bpy.context.evaluated_depsgraph_get()
    mesh = obj.evaluated_get(depsgraph).data
    co, tris = read.mesh_flat(mesh)
    assert len(mesh.polygons) > 24 and max(len(p.vertices) for p in mesh.polygons) == 24
    np.testing.assert_array_equal(co.reshape(-1, 3), np.array([tuple(v.co) for v in mesh.vertices], dtype=np.float32))
    np.testing.assert_array_equal(tris.reshape(-1, 3), np.array([tuple(t.vertices) for t in mesh.loop_triangles]))


def test_mesh_errors_name_the_problem(read):
    depsgraph = bpy.context.evaluated_depsgraph_get()
    empty = bpy.data.objects.new("Lonely", bpy.data.meshes.new("nothing"))
    bpy.context.scene.collection.objects.link(empty)
    with pytest.raises(read.MeshError, match="'Lonely' has no faces"):
        read.mesh_arrays(empty, bpy.context.evaluated_depsgraph_get())
    lamp = bpy.data.objects.new("Lamp", bpy.data.lights.new("l", "POINT"))
    with pytest.raises(read.MeshError, match="not a mesh"):
        read.mesh_arrays(lamp, depsgraph)
    with pytest.raises(read.MeshError, match="not a splat"):
        read.read_splat(empty)


def test_camera_from_object_projects_like_blender(read):
    scene = bpy.context.scene
    scene.render.resolution_x, scene.render.resolution_y = 800, 600
    scene.render.resolution_percentage = 50
    cam_data = bpy.data.cameras.new("cam")
    cam_data.lens, cam_data.sensor_fit = 35.0, "AUTO"
    cam = bpy.data.objects.new("cam", cam_data)
    scene.collection.objects.link(cam)
    cam.matrix_world = Matrix.Translation((4.0, -3.0, 2.0)) @ Matrix.Rotation(math.radians(60), 4, "X")
    bpy.context.view_layer.update()
    camera = read.camera_from_object(cam, scene)
    assert (camera.width, camera.height) == (400, 300)
    rng = np.random.default_rng(0)
    local = np.column_stack([rng.uniform(-0.4, 0.4, (20, 2)), -rng.uniform(1.0, 10.0, 20)])
    local[:, :2] *= -local[:, 2:3]
    world = np.array([tuple(cam.matrix_world @ Vector(tuple(p))) for p in local])
    xy, depth = camera.project(world)
    for p, (x, y), d in zip(world, xy, depth):
        ndc = world_to_camera_view(scene, cam, Vector(tuple(p)))
        assert x == pytest.approx(ndc.x * 400, abs=1e-3)
        assert y == pytest.approx((1.0 - ndc.y) * 300, abs=1e-3)
        assert d == pytest.approx(ndc.z, rel=1e-6)
    cam_data.type = "ORTHO"
    with pytest.raises(ValueError, match="only perspective"):
        read.camera_from_object(cam, scene)


def test_splat_source_gives_world_gaussians_to_the_guidance(addon, read):
    points = addon_module(addon, "scene.points")
    gen = addon_module(addon, "operators.generate")
    rng = np.random.default_rng(1)
    n = 200
    local = {"means": rng.normal(size=(n, 3)).astype(np.float32),
             "log_scales": np.full((n, 3), -3.0, np.float32),
             "quats": np.tile(np.float32([1, 0, 0, 0]), (n, 1)),
             "opacity_logits": np.full(n, 2.0, np.float32),
             "sh_dc": rng.normal(size=(n, 3)).astype(np.float32)}
    matrix = np.array(Matrix.Translation((2.0, 0.0, 1.0)) @ Matrix.Diagonal((2.0, 2.0, 2.0, 1.0)))
    obj = points.write_points("splat", local, matrix)
    settings = bpy.context.scene.dream3dvg
    settings.source, settings.splat_object = "SPLAT", obj
    inputs = gen.gather_inputs(bpy.context, settings)
    np.testing.assert_allclose(inputs.data["gaussians"]["means"], local["means"] * 2.0 + [2.0, 0.0, 1.0], atol=1e-5)
    np.testing.assert_allclose(inputs.data["gaussians"]["log_scales"], -3.0 + np.log(2.0), atol=1e-5)
    guidance = gen.build_guidance(inputs)
    assert type(guidance).__name__ == "SplatGuidance"
    # The guidance's normalised frame maps back onto the world-space splat (the Gaussians it
    # keeps: a capture's strays are left out, core.gaussians.capture).
    from scipy.spatial import cKDTree

    normalised = guidance.gaussians.means.detach().double().numpy()
    back = normalised @ guidance.transform[:3, :3].T + guidance.transform[:3, 3]
    gap, _ = cKDTree(inputs.data["gaussians"]["means"]).query(back)
    assert len(back) >= n // 2 and gap.max() < 1e-4
    settings.splat_object = bpy.data.objects.new("plain", bpy.data.meshes.new("plain"))
    with pytest.raises(gen.InputError, match="not a splat"):
        gen.gather_inputs(bpy.context, settings)


def _splat_scene(addon, n: int = 400):
    """A world-space splat of ``n`` Gaussians spread over [-2, 2]^3, picked as the source."""
    points = addon_module(addon, "scene.points")
    rng = np.random.default_rng(2)
    local = {"means": rng.uniform(-2.0, 2.0, (n, 3)).astype(np.float32),
             "log_scales": np.full((n, 3), -3.0, np.float32), "quats": np.tile(np.float32([1, 0, 0, 0]), (n, 1)),
             "opacity_logits": np.full(n, 2.0, np.float32), "sh_dc": rng.normal(size=(n, 3)).astype(np.float32)}
    settings = bpy.context.scene.dream3dvg
    settings.source, settings.splat_object = "SPLAT", points.write_points("splat", local, np.eye(4))
    return settings, local["means"].astype(np.float64)


def test_a_bounds_box_crops_the_splat_to_what_blender_says_is_inside(addon, read):
    """Bounds: a rotated, scaled cube and a cube empty; inside = Blender's own inverse matrix
    puts the point within the cube's local bounds."""
    gen = addon_module(addon, "operators.generate")
    settings, means = _splat_scene(addon)
    bpy.ops.mesh.primitive_cube_add(size=1.0, location=(0.3, -0.2, 0.1))
    cube = bpy.context.active_object
    cube.rotation_euler = (0.3, 0.0, 0.8)
    cube.scale = (2.0, 1.5, 1.0)
    bpy.ops.object.empty_add(type="CUBE", location=(-0.5, 0.5, 0.0))
    empty = bpy.context.active_object
    empty.empty_display_size = 0.8
    bpy.context.view_layer.update()
    for bounds, half in ((cube, 0.5), (empty, 0.8)):
        settings.splat_bounds = bounds
        inputs = gen.gather_inputs(bpy.context, settings)
        inverse = bounds.matrix_world.inverted()
        inside = np.array([max(abs(c) for c in inverse @ Vector(p)) <= half for p in means])
        from core.gaussians.capture import object_mask

        keep = object_mask(means, np.full(len(means), 0.9), inputs.data["crop"], floaters=False, ground=False)
        assert inside.sum() > 10 and np.array_equal(keep, inside)
        assert gen.build_guidance(inputs).gaussians.n <= inside.sum()
    bpy.ops.mesh.primitive_uv_sphere_add()
    settings.splat_bounds = bpy.context.active_object
    assert "not a box" in addon_module(addon, "scene.sources").problem(bpy.context, settings)
    with pytest.raises(gen.InputError, match="not a box"):
        gen.gather_inputs(bpy.context, settings)
    bpy.ops.object.empty_add(type="CUBE", location=(40.0, 0.0, 0.0))  # far from every Gaussian
    settings.splat_bounds = bpy.context.active_object
    with pytest.raises(ValueError, match="crop box holds none"):
        gen.build_guidance(gen.gather_inputs(bpy.context, settings))
    settings.splat_bounds = None


def test_the_ground_setting_reaches_the_guidance(addon):
    gen = addon_module(addon, "operators.generate")
    settings, _ = _splat_scene(addon)
    assert settings.splat_ground == "DROP"
    assert gen.build_guidance(gen.gather_inputs(bpy.context, settings)).config.ground is True
    settings.splat_ground = "KEEP"
    assert gen.build_guidance(gen.gather_inputs(bpy.context, settings)).config.ground is False
    settings.splat_ground = "HORIZON"
    config = gen.build_guidance(gen.gather_inputs(bpy.context, settings)).config
    assert config.ground is True and config.horizon is True
    settings.splat_ground = "DROP"


def test_a_splat_file_imports_as_a_point_cloud(addon, tmp_path):
    """A .splat written record by record with struct (antimatter15's layout) imports with
    its positions; a truncated one is a message."""
    import struct

    rng = np.random.default_rng(4)
    pos = rng.normal(size=(30, 3)).astype(np.float32)
    path = tmp_path / "scan.splat"
    path.write_bytes(b"".join(struct.pack("<3f3f4B4B", *p, 0.05, 0.05, 0.05, 200, 120, 90, 230, 255, 128, 128, 128)
                              for p in pos))
    assert bpy.ops.dream3dvg.import_ply(filepath=str(path)) == {"FINISHED"}
    obj = bpy.context.active_object
    assert obj.name == "scan" and len(obj.data.vertices) == 30
    np.testing.assert_allclose([tuple(v.co) for v in obj.data.vertices], pos, atol=1e-6)
    path.write_bytes(path.read_bytes()[:-5])
    with pytest.raises(RuntimeError, match="truncated"):
        bpy.ops.dream3dvg.import_ply(filepath=str(path))


def test_a_splat_jobs_preparation_reaches_the_panel(addon, read):
    settings, _ = _splat_scene(addon)
    gen = addon_module(addon, "operators.generate")
    inputs = gen.gather_inputs(bpy.context, settings)
    heard = []
    gen.build_guidance(inputs, "cpu", lambda *report: heard.append(report))
    assert [phase for phase, *_ in heard][:4] == ["clean", "normalise", "flatten", "flatten"]
    # The job turns each report into the progress text the panel draws while it prepares.
    job = gen.Job(inputs, {"steps": 40}, "Scene", "r")
    for report in heard:
        job.events.put(("preparing", report))
    job.events.put(("preparing", ("views", 3, 80)))
    job.tick()
    layout = type("Layout", (), {"progress": lambda self, factor, type, text: calls.append(text),
                                 "label": lambda self, text, icon="NONE": None})()
    calls = []
    addon_module(addon, "panels.main").draw_progress(layout, job)
    assert calls == ["Preparing guidance: views 3/80"]
