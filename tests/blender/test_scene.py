"""Results in real scenes: other objects hide strokes and contours, deformed guidances carry
their strokes, one SVG of the whole scene.

Oracles: Blender's own ``Scene.ray_cast`` over the evaluated depsgraph (every mesh of the
scene, with result curves hidden so only meshes answer), ``Object.closest_point_on_mesh``
of the evaluated (deformed) mesh, resvg reading the exported SVG. The shapes (torus, a
bent cylinder, a box, a collection instance) are not the benchmarks' meshes.
"""
from __future__ import annotations

import math

import bpy
import numpy as np
import pytest
import torch
from mathutils import Matrix, Vector
from mathutils.bvhtree import BVHTree

from dream3dvg_testing import addon_module
from test_driver import place_camera

from core.vector.paths import VectorArt

EYE = np.array([0.0, -9.0, 1.5])


@pytest.fixture
def mods(addon):
    return {name: addon_module(addon, f"scene.{name}")
            for name in ("curves", "driver", "contours", "occluders", "deform")} | \
        {"export": addon_module(addon, "operators.export")}


@pytest.fixture
def scene():
    scene = bpy.context.scene
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 240, 180, 100
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    scene.collection.objects.link(cam)
    scene.camera = cam
    place_camera(cam, EYE, target=np.zeros(3), lens=35.0)
    return scene


def surface_strokes(mesh_obj, n=48, length=0.12, lift=0.01, seed=0) -> tuple[VectorArt, np.ndarray]:
    """Short one-cubic strokes on ``mesh_obj``'s surface (snapped by Blender's BVHTree, lifted
    ``lift`` along the normal), in a normalised space where the object fits the unit sphere;
    returns the art and the normalised -> world matrix."""
    depsgraph = bpy.context.evaluated_depsgraph_get()
    world = np.array(mesh_obj.matrix_world)
    corners = np.array([world[:3, :3] @ np.array(c) + world[:3, 3] for c in mesh_obj.bound_box])
    centre = 0.5 * (corners.min(0) + corners.max(0))
    radius = 0.5 * np.linalg.norm(corners.max(0) - corners.min(0))
    to_world = np.eye(4)
    to_world[:3, :3] *= radius
    to_world[:3, 3] = centre
    tree = BVHTree.FromObject(mesh_obj.evaluated_get(depsgraph), depsgraph)
    rng = np.random.default_rng(seed)
    me = mesh_obj.data
    points = []
    for face in rng.choice(len(me.polygons), n, replace=False):
        start = world[:3, :3] @ np.array(me.polygons[face].center) + world[:3, 3]
        direction = rng.normal(size=3)
        ctrl = []
        for t in np.linspace(-0.5, 0.5, 4):
            location, normal, _, _ = tree.find_nearest(Vector(start + t * length * radius * direction))
            ctrl.append(np.array(location) + lift * radius * np.array(normal))
        points.append((np.array(ctrl) - centre) / radius)
    return VectorArt(torch.tensor(np.array(points), dtype=torch.float32), "sketch"), to_world


def make_result(mods, name, mesh_obj, **kw):
    art, to_world = surface_strokes(mesh_obj, **kw)
    obj = mods["curves"].write_curves(name, art, to_world)
    obj.dream3dvg.occluder = mesh_obj
    return obj


def world_samples(obj, k=32) -> np.ndarray:
    """(n, k, 3) world points of each spline at the parameters the driver samples."""
    from core.visibility import sample_parameters  # noqa: F401 (documents where k comes from)

    ctrl = torch.as_tensor(np.asarray(obj_control(obj)), dtype=torch.float64)
    local = VectorArt(ctrl, "sketch").sample(k).numpy()
    m = np.array(obj.matrix_world)
    return local @ m[:3, :3].T + m[:3, 3]


def obj_control(obj):
    from test_driver import world_control_points

    m = np.linalg.inv(np.array(obj.matrix_world))
    pts = world_control_points(obj)
    return pts @ m[:3, :3].T + m[:3, 3]


def _ray_hidden(scene, eye, points, margin):
    """Bool per world point: does Blender's scene ray cast meet a mesh before it?"""
    depsgraph = bpy.context.evaluated_depsgraph_get()
    out = []
    for p in points:
        offset = p - eye
        dist = float(np.linalg.norm(offset))
        hit, *_ = scene.ray_cast(depsgraph, Vector(eye), Vector(offset / dist), distance=dist - margin)
        out.append(hit)
    return np.array(out)


def _curves_hidden(scene):
    """Hide every curve object from the depsgraph so ray casts meet meshes only."""
    shown = [o for o in scene.objects if o.type == "CURVE" and not o.hide_viewport]
    for o in shown:
        o.hide_viewport = True
    bpy.context.view_layer.update()
    return shown


def _restore(shown):
    for o in shown:
        o.hide_viewport = False
    bpy.context.view_layer.update()


def oracle_slots(scene, obj, mods, margin=0.02, vote=0.75, layer_px=4.0 / 256):
    """Per spline: 0 when >= ``vote`` of its in-frame samples are seen by scene ray casts and
    not all of those lie on the drawn contour layer (within ``layer_px`` of the image side of
    its child's lines, both projected by Blender's ``world_to_camera_view``: the layer
    draws that line, core.visibility.layer_overlap)."""
    from bpy_extras.object_utils import world_to_camera_view
    from scipy.spatial import cKDTree

    samples = world_samples(obj)
    eye = np.array(scene.camera.matrix_world.translation)
    shown = _curves_hidden(scene)
    try:
        hidden = _ray_hidden(scene, eye, samples.reshape(-1, 3), margin).reshape(samples.shape[:2])
    finally:
        _restore(shown)
    out = np.where((~hidden).mean(1) >= vote - 1e-9, 0, 1)
    layer = contour_world_points(mods, obj)
    if len(layer):
        size = np.array([scene.render.resolution_x, scene.render.resolution_y]) * scene.render.resolution_percentage / 100

        def pixels(points):
            return np.array([tuple(world_to_camera_view(scene, scene.camera, Vector(p)))[:2] for p in points]) * size

        near = (cKDTree(pixels(layer)).query(pixels(samples.reshape(-1, 3)))[0] <= layer_px * size.max())
        on_layer = (near.reshape(hidden.shape) | hidden).all(1)
        out[on_layer] = 1
    return out


def slots(obj):
    return np.array([s.material_index for s in obj.data.splines])


def contour_world_points(mods, obj):
    layer = mods["contours"].contours_object(obj)
    if layer is None:
        return np.zeros((0, 3))
    m = np.array(layer.matrix_world)
    pieces = []
    for spline in layer.data.splines:  # each polyline at 4 points per segment, ends included
        co = np.array([p.co[:3] for p in spline.points])
        t = np.linspace(0.0, 1.0, 4, endpoint=False)[:, None, None]
        pieces += [(co[:-1] + t * (co[1:] - co[:-1])).reshape(-1, 3), co[-1:]]
    pts = np.concatenate(pieces) if pieces else np.zeros((0, 3))
    return pts @ m[:3, :3].T + m[:3, 3]


def _depth_along(guidance, eye, direction, steps=400) -> float:
    """Where the ray ``eye + t direction`` comes closest to the evaluated ``guidance`` (its
    own contour lies there: the ray grazes the surface), by Blender's closest point query."""
    evaluated = guidance.evaluated_get(bpy.context.evaluated_depsgraph_get())
    inv = np.array(evaluated.matrix_world.inverted())
    world = np.array(evaluated.matrix_world)
    corners = np.array([world[:3, :3] @ np.array(c) + world[:3, 3] for c in evaluated.bound_box])
    centre, radius = corners.mean(0), 0.5 * np.linalg.norm(np.ptp(corners, 0))
    along = float(np.dot(centre - eye, direction))
    best, best_t = np.inf, along
    for t in np.linspace(along - radius, along + radius, steps):
        local = inv[:3, :3] @ (eye + t * direction) + inv[:3, 3]
        ok, location, _, _ = evaluated.closest_point_on_mesh(Vector(local), distance=1e9)
        d = np.linalg.norm(np.array(location) - local) if ok else np.inf
        if d < best:
            best, best_t = d, t
    return best_t


def contours_behind_others(mods, scene, obj, guidance, tol=0.02):
    """Share of ``obj``'s contour points whose scene ray meets another object than the
    guidance before the guidance's own contour (the layer lies in a plane by the camera:
    the ray goes on through it to the surface it outlines)."""
    pts = contour_world_points(mods, obj)
    eye = np.array(scene.camera.matrix_world.translation)
    shown = _curves_hidden(scene)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    wrong = 0
    try:
        for p in pts:
            d = (p - eye) / np.linalg.norm(p - eye)
            hit, location, _, _, hit_obj, _ = scene.ray_cast(depsgraph, Vector(eye), Vector(d))
            if hit and hit_obj.original != guidance:
                wrong += float(np.dot(np.array(location) - eye, d)) < _depth_along(guidance, eye, d) - tol
    finally:
        _restore(shown)
    return wrong / max(len(pts), 1), len(pts)


@pytest.fixture
def torus_and_sphere(mods, scene):
    bpy.ops.mesh.primitive_torus_add(major_radius=1.0, minor_radius=0.35, location=(-0.6, 0.0, 0.0),
                                     rotation=(math.radians(70), 0.0, 0.0))
    torus = bpy.context.active_object
    bpy.ops.mesh.primitive_uv_sphere_add(radius=0.8, location=(1.6, 1.5, 0.2))
    sphere = bpy.context.active_object
    results = (make_result(mods, "torus sketch", torus, seed=1), make_result(mods, "sphere sketch", sphere, seed=2))
    bpy.context.view_layer.update()
    return torus, sphere, results


def add_box(location, scale):
    bpy.ops.mesh.primitive_cube_add(size=1.0, location=location, scale=scale)
    return bpy.context.active_object


def test_another_object_hides_strokes_and_contours(mods, scene, torus_and_sphere):
    torus, sphere, (torus_result, sphere_result) = torus_and_sphere
    for obj in (torus_result, sphere_result):  # alone: the slots already agree
        assert (slots(obj) == oracle_slots(scene, obj, mods)).mean() >= 0.95
    before = slots(torus_result).copy()
    box = add_box((-0.6, -3.0, 0.2), (0.9, 0.1, 1.6))  # between the camera and the left of the torus
    bpy.context.view_layer.update()
    want = oracle_slots(scene, torus_result, mods)
    assert (want != before).sum() >= 5, "the box must really hide strokes that were visible"
    assert (slots(torus_result) == want).mean() >= 0.95
    assert (slots(sphere_result) == oracle_slots(scene, sphere_result, mods)).mean() >= 0.95
    share, count = contours_behind_others(mods, scene, torus_result, torus)
    assert count > 20 and share <= 0.01
    # The sphere sketch's guidance stands in front of part of the torus too: the torus's
    # outline is cut by it, the sphere keeps its own.
    share, count = contours_behind_others(mods, scene, sphere_result, sphere)
    assert count > 20 and share <= 0.01
    # Moving the box away gives the strokes back, and costs no BVH rebuild.
    builds = mods["occluders"]._cache().builds
    box.location.z += 10.0
    bpy.context.view_layer.update()
    np.testing.assert_array_equal(slots(torus_result), before)
    assert mods["occluders"]._cache().builds == builds


def test_occluder_modes_and_a_collection_instance(mods, scene, torus_and_sphere):
    torus, sphere, (torus_result, _) = torus_and_sphere
    props = bpy.data.collections.new("props")
    box = bpy.data.objects.new("wall", bpy.data.meshes.new("wall"))
    bpy.ops.mesh.primitive_cube_add(size=1.0)
    cube = bpy.context.active_object
    box.data = cube.data
    bpy.data.objects.remove(cube)
    props.objects.link(box)
    box.scale = (0.9, 0.1, 1.6)
    instance = bpy.data.objects.new("props instance", None)
    instance.instance_type = "COLLECTION"
    instance.instance_collection = props
    instance.location = (-0.6, -3.0, 0.2)
    scene.collection.objects.link(instance)
    bpy.context.view_layer.update()
    want = oracle_slots(scene, torus_result, mods)
    alone = slots(torus_result).copy()
    torus_result.dream3dvg.occluders = "GUIDANCE"
    guidance_only = slots(torus_result).copy()
    torus_result.dream3dvg.occluders = "SCENE"
    assert (slots(torus_result) == want).mean() >= 0.95
    assert (guidance_only != want).sum() >= 5  # the instance really hides strokes
    np.testing.assert_array_equal(alone, slots(torus_result))
    # Collection: the props collection's wall hides through its instance; an empty
    # collection hides nothing but the guidance.
    torus_result.dream3dvg.occluders = "COLLECTION"
    torus_result.dream3dvg.occluder_collection = bpy.data.collections.new("empty")
    np.testing.assert_array_equal(slots(torus_result), guidance_only)
    torus_result.dream3dvg.occluder_collection = None
    scene.collection.children.link(bpy.data.collections["empty"])
    bpy.data.collections["empty"].objects.link(instance)
    scene.collection.objects.unlink(instance)
    torus_result.dream3dvg.occluder_collection = bpy.data.collections["empty"]
    bpy.context.view_layer.update()
    assert (slots(torus_result) == want).mean() >= 0.95


def test_a_guidance_hidden_from_render_still_hides(mods, scene, torus_and_sphere):
    torus, sphere, (torus_result, sphere_result) = torus_and_sphere
    # Put the sphere between the camera and the torus: its sketch hides the torus's strokes
    # although the sphere itself is hidden from render (the usual sketch look).
    sphere.location = (-0.6, -3.0, 0.3)
    sphere.hide_render = torus.hide_render = True
    bpy.context.view_layer.update()
    want = oracle_slots(scene, torus_result, mods)
    assert (want == 1).sum() >= 10
    assert (slots(torus_result) == want).mean() >= 0.95
    assert (slots(sphere_result) == oracle_slots(scene, sphere_result, mods)).mean() >= 0.95


def test_scene_svg_has_a_group_per_result_cut_by_the_scene(mods, scene, torus_and_sphere, tmp_path):
    import re

    import resvg_py

    torus, sphere, (torus_result, sphere_result) = torus_and_sphere
    path = tmp_path / "scene.svg"
    assert bpy.ops.dream3dvg.export_svg(filepath=str(path)) == {"FINISHED"}
    text = path.read_text()
    assert 'id="torus_sketch"' in text and 'id="sphere_sketch"' in text
    assert 'id="torus_sketch-contours"' in text
    visible_before = len(re.findall(r'id="torus_sketch-path-\d+"[^>]*data-visible="true"', text))
    add_box((-0.6, -3.0, 0.2), (0.9, 0.1, 1.6))
    bpy.context.view_layer.update()
    assert bpy.ops.dream3dvg.export_svg(filepath=str(path)) == {"FINISHED"}
    text = path.read_text()
    visible_after = len(re.findall(r'id="torus_sketch-path-\d+"[^>]*data-visible="true"', text))
    want = oracle_slots(scene, torus_result, mods)
    assert visible_after < visible_before and abs(visible_after - (want == 0).sum()) <= 0.05 * len(want)
    png = bytes(resvg_py.svg_to_bytes(svg_string=text))
    assert png[:8] == b"\x89PNG\r\n\x1a\n"  # resvg reads the one drawing


def bent_cylinder(frame_bent=10, angle=60.0):
    """A cylinder (z from -1 to 1, radius 0.3) skinned to a two-bone armature, straight on
    frame 1 and bent ``angle`` degrees at its middle on ``frame_bent``."""
    bpy.ops.mesh.primitive_cylinder_add(vertices=48, radius=0.3, depth=2.0)
    cyl = bpy.context.active_object
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.mesh.subdivide(number_cuts=24)
    bpy.ops.object.mode_set(mode="OBJECT")
    arm_data = bpy.data.armatures.new("rig")
    rig = bpy.data.objects.new("rig", arm_data)
    bpy.context.scene.collection.objects.link(rig)
    bpy.context.view_layer.objects.active = rig
    bpy.ops.object.mode_set(mode="EDIT")
    lower = arm_data.edit_bones.new("lower")
    lower.head, lower.tail = (0, 0, -1), (0, 0, 0)
    upper = arm_data.edit_bones.new("upper")
    upper.head, upper.tail = (0, 0, 0), (0, 0, 1)
    upper.parent = lower
    bpy.ops.object.mode_set(mode="OBJECT")
    for name in ("lower", "upper"):
        group = cyl.vertex_groups.new(name=name)
        z = np.array([v.co.z for v in cyl.data.vertices])
        weight = np.clip(0.5 + z / 0.4, 0.0, 1.0) if name == "upper" else np.clip(0.5 - z / 0.4, 0.0, 1.0)
        for i, w in enumerate(weight):
            if w > 0:
                group.add([i], float(w), "REPLACE")
    mod = cyl.modifiers.new("rig", "ARMATURE")
    mod.object = rig
    bone = rig.pose.bones["upper"]
    bone.rotation_mode = "XYZ"
    bone.rotation_euler = (0.0, 0.0, 0.0)
    bone.keyframe_insert("rotation_euler", frame=1)
    bone.rotation_euler = (math.radians(angle), 0.0, 0.0)
    bone.keyframe_insert("rotation_euler", frame=frame_bent)
    bpy.context.scene.frame_set(1)
    return cyl, rig


def near_surface_share(obj, mesh_obj, tol) -> float:
    """Share of the strokes' samples within ``tol`` of the evaluated mesh (Blender's own
    closest point query on the evaluated object)."""
    depsgraph = bpy.context.evaluated_depsgraph_get()
    evaluated = mesh_obj.evaluated_get(depsgraph)
    inv = np.array(evaluated.matrix_world.inverted())
    near = []
    for p in world_samples(obj).reshape(-1, 3):
        local = inv[:3, :3] @ p + inv[:3, 3]
        ok, location, _, _ = evaluated.closest_point_on_mesh(Vector(local), distance=1e9)
        near.append(ok and np.linalg.norm(np.array(location) - local) <= tol)
    return float(np.mean(near))


def test_strokes_follow_an_armature_bend(mods, scene):
    cyl, rig = bent_cylinder()
    scene.frame_set(1)
    obj = make_result(mods, "cylinder sketch", cyl, n=40, length=0.1, seed=3)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    vertices, faces = addon_module_read(mods).mesh_arrays(cyl, depsgraph)
    mods["deform"].bind(obj, vertices, faces)
    size = 2.0  # the cylinder's length
    assert near_surface_share(obj, cyl, 0.01 * size) >= 0.99
    rest = world_samples(obj)
    scene.frame_set(10)
    moved = np.linalg.norm(world_samples(obj) - rest, axis=-1).max()
    assert moved > 0.3  # the upper half really swung round
    assert near_surface_share(obj, cyl, 0.01 * size) >= 0.95
    assert (slots(obj) == oracle_slots(scene, obj, mods)).mean() >= 0.95
    # Off: the strokes stay where they were; back on: they follow again.
    obj.dream3dvg.follow_deformation = False
    scene.frame_set(1)
    assert near_surface_share(obj, cyl, 0.01 * size) < 0.8
    obj.dream3dvg.follow_deformation = True
    scene.frame_set(5)
    assert near_surface_share(obj, cyl, 0.01 * size) >= 0.95


def addon_module_read(mods):
    import sys

    return sys.modules[mods["curves"].__name__.rsplit(".", 1)[0] + ".read"]


def test_binding_survives_save_and_reload(mods, scene, tmp_path):
    cyl, rig = bent_cylinder()
    obj = make_result(mods, "cylinder sketch", cyl, n=20, seed=4)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    mods["deform"].bind(obj, *addon_module_read(mods).mesh_arrays(cyl, depsgraph))
    path = str(tmp_path / "bent.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path)
    obj, cyl = bpy.data.objects["cylinder sketch"], bpy.data.objects["Cylinder"]
    bpy.context.scene.frame_set(10)
    assert near_surface_share(obj, cyl, 0.02) >= 0.95


def test_bake_keys_the_deformed_strokes(mods, scene):
    """After a bake the add-on is not needed: with its handlers gone, each frame's strokes
    still lie on the bent surface and the visibility keys hold the ray casts' verdicts."""
    cyl, rig = bent_cylinder()
    obj = make_result(mods, "cylinder sketch", cyl, n=24, seed=5)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    mods["deform"].bind(obj, *addon_module_read(mods).mesh_arrays(cyl, depsgraph))
    assert bpy.ops.dream3dvg.bake_visibility(object_name=obj.name, frame_start=1, frame_end=10) == {"FINISHED"}
    driver = mods["driver"]
    handlers = [h for h in bpy.app.handlers.frame_change_post if h.__module__ == driver.__name__]
    for h in handlers:
        bpy.app.handlers.frame_change_post.remove(h)
    try:
        for frame in (3, 10):
            scene.frame_set(frame)
            assert near_surface_share(obj, cyl, 0.02) >= 0.95
    finally:
        bpy.app.handlers.frame_change_post.extend(handlers)
    assert bpy.ops.dream3dvg.bake_visibility(object_name=obj.name, clear=True) == {"FINISHED"}
    assert obj.data.animation_data is None


def test_export_scene_script_writes_one_drawing_per_frame(mods, scene, torus_and_sphere, tmp_path):
    import subprocess
    import sys

    from dream3dvg_testing import ROOT

    import resvg_py

    blend = tmp_path / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    script = [sys.executable, f"{ROOT}/scripts/export_scene.py"]
    out = tmp_path / "svgs"
    done = subprocess.run(script + [str(blend), "--out", str(out), "--frames", "1-2"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    files = sorted(out.glob("*.svg"))
    assert [f.name for f in files] == ["Scene_0001.svg", "Scene_0002.svg"]
    for f in files:
        text = f.read_text()
        assert 'id="torus_sketch"' in text and 'id="sphere_sketch"' in text
        assert bytes(resvg_py.svg_to_bytes(svg_string=text))[:4] == b"\x89PNG"
    bad = subprocess.run(script + [str(tmp_path / "missing.blend"), "--out", str(out)],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "is not a file" in bad.stderr
    bad = subprocess.run(script + [str(blend), "--out", str(out), "--frames", "5-2"],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "empty" in bad.stderr

