"""Results in a real scene, end to end: one JSON line.

In bpy with the add-on enabled from this tree (issue 19's targets, on 2 cores):

- the scene: 5 results, each a sketch of 64 one-cubic strokes (no importance field: every
  stroke goes to the ray test) on its own ~20k-face guidance (an icosphere, a torus and a
  monkey with a live Subdivision modifier, a monkey with it applied, a UV sphere), set in a
  ring, among ~200k faces of other meshes (a floor, pillars with a live Simple subdivision,
  spheres, a "props" collection instanced twice); Occluders: Scene. The camera orbits the
  ring at ``MOVES`` positions, so the objects pass in front of each other.
- per camera change (``scene.camera.matrix_world = ...; view_layer.update()``: the
  depsgraph handler runs the driver, Blender re-evaluates what it wrote), after one warm-up
  move: ``strokes_ms`` with every result's contour layer off, ``with_contours_ms`` with
  every one on (medians; ``*_p90_ms`` the 90th percentile; ``*_cpu_ms`` the process CPU
  time of the same moves, all threads, which a busy machine inflates less than the wall).
- ``caster_builds`` / ``scene_builds``: BVHs built and scene occluders assembled during the
  timed orbits (0: a camera move rebuilds nothing); ``scene_gathers``: moves that walked
  the depsgraph's instances again (those whose update was more than the camera's, e.g. a
  contour layer appearing).
- ``armature_frame_ms``: ``scene.frame_set(f)`` over ``FRAMES`` frames of a 20k-face
  cylinder skinned to a two-bone armature that bends, its sketch bound with
  ``scene.deform.bind`` (Follow Deformation: re-pose, the guidance's BVH and the scene's
  occluder rebuilt, verdicts, contour layer), among the same other meshes (the five
  results removed, the camera still).
- ``lineart_ms``: a Grease Pencil Line Art modifier with source type Scene (result curves
  excluded from it; our driver off), the same camera moves timed the same way, and
  ``with_contours_over_lineart``. Line Art draws the lines of every mesh; our layer only
  the guidances' contours (the rest of the scene only hides them).

``load`` is os.getloadavg()[0] at start and end (the machine's load matters on 2 cores).
The scene is the same every run (strokes start on faces ranked by position: Blender's UV
sphere lists its faces in another order each run).
"""
import json
import math
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import bpy  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from mathutils import Matrix, Vector  # noqa: E402
from mathutils.bvhtree import BVHTree  # noqa: E402

from dev.lineart import add_lineart, lineart_strokes  # noqa: E402
from core.camera import Camera  # noqa: E402
from core.vector.paths import VectorArt  # noqa: E402

N_STROKES = 64
MOVES = 60          # camera positions round the orbit
FRAMES = 20         # armature frames timed
WIDTH, HEIGHT = 640, 480
TARGETS = {"strokes_ms": 20.0, "with_contours_ms": 60.0, "armature_frame_ms": 60.0}
RING = 3.2          # results stand on a circle of this radius
ORBIT_R, ORBIT_Z = 11.0, 2.5


def mods_of(addon):
    return {m: sys.modules.get(f"{addon.__name__}.scene.{m}") or
            __import__(f"{addon.__name__}.scene.{m}", fromlist=["x"])
            for m in ("curves", "driver", "occluders", "deform", "read")}


def active():
    return bpy.context.active_object


def triangles(obj) -> int:
    """Triangles of ``obj``'s evaluated mesh (modifiers applied)."""
    evaluated = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    mesh = evaluated.to_mesh()
    try:
        mesh.calc_loop_triangles()
        return len(mesh.loop_triangles)
    finally:
        evaluated.to_mesh_clear()


def subsurf(obj, levels, apply=False, simple=False):
    mod = obj.modifiers.new("subdivide", "SUBSURF")
    mod.levels = mod.render_levels = levels
    if simple:
        mod.subdivision_type = "SIMPLE"
    if apply:
        bpy.context.view_layer.objects.active = obj
        bpy.ops.object.modifier_apply(modifier=mod.name)
    return obj


def guidances() -> list:
    """Five ~20k-face guidance meshes on the ring, facing every way."""
    at = [(RING * math.cos(a), RING * math.sin(a), 0.9) for a in np.linspace(0, 2 * math.pi, 6)[:5]]
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=6, radius=0.9, location=at[0])
    ico = active()
    bpy.ops.mesh.primitive_torus_add(major_segments=80, minor_segments=32, major_radius=0.8,
                                     minor_radius=0.3, location=at[1], rotation=(1.2, 0.0, 0.4))
    torus = subsurf(active(), 1)                       # live modifier: 4 x 2,560 quads
    bpy.ops.mesh.primitive_monkey_add(size=1.6, location=at[2], rotation=(0.0, 0.0, 2.0))
    monkey = subsurf(active(), 2)                      # live modifier
    bpy.ops.mesh.primitive_monkey_add(size=1.6, location=at[3], rotation=(0.0, 0.0, -1.0))
    applied = subsurf(active(), 2, apply=True)
    bpy.ops.mesh.primitive_uv_sphere_add(segments=160, ring_count=64, radius=0.9, location=at[4])
    uv = active()
    return [ico, torus, monkey, applied, uv]


def other_meshes() -> list:
    """~200k faces that are not guidances: a floor, pillars, spheres, a collection instanced
    twice (one BVH per geometry: the instances share theirs)."""
    made = []
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=120, y_subdivisions=120, size=14.0)
    made.append(active())
    for i in range(4):  # pillars between the results: the camera sees results pass behind
        a = 2 * math.pi * (i + 0.5) / 4
        bpy.ops.mesh.primitive_cube_add(size=1.0, location=(1.7 * math.cos(a), 1.7 * math.sin(a), 1.0),
                                        scale=(0.25, 0.25, 1.0))
        made.append(subsurf(active(), 5, simple=True))   # live Simple subdivision: 12,288 tris
    for i in range(3):  # spheres outside the ring
        a = 2 * math.pi * (i + 0.2) / 3
        bpy.ops.mesh.primitive_uv_sphere_add(segments=128, ring_count=64, radius=0.7,
                                             location=(5.2 * math.cos(a), 5.2 * math.sin(a), 0.7))
        made.append(active())
    props = bpy.data.collections.new("props")
    bpy.context.scene.collection.children.link(props)
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=6, radius=0.5, location=(0.0, 0.0, 0.5))
    ball = active()
    bpy.ops.mesh.primitive_torus_add(major_segments=128, minor_segments=48, major_radius=0.6,
                                     minor_radius=0.15, location=(0.0, 0.0, 1.3))
    ring = active()
    for o in (ball, ring):
        for c in list(o.users_collection):
            c.objects.unlink(o)
        props.objects.link(o)
    bpy.context.view_layer.layer_collection.children["props"].exclude = True
    for i, a in enumerate((0.9, 3.9)):
        inst = bpy.data.objects.new(f"props instance {i}", None)
        inst.instance_type, inst.instance_collection = "COLLECTION", props
        inst.location = (4.6 * math.cos(a), 4.6 * math.sin(a), 0.0)
        bpy.context.scene.collection.objects.link(inst)
        made.append(inst)
    return made, (ball, ring)


def surface_strokes(mesh_obj, n, seed, length=0.12, lift=0.01):
    """One-cubic strokes on ``mesh_obj``'s evaluated surface (Blender's BVHTree snaps each
    control point, lifted along the start face's normal), in the normalised space where it
    fits the unit sphere; returns the art and the normalised -> world matrix."""
    depsgraph = bpy.context.evaluated_depsgraph_get()
    evaluated = mesh_obj.evaluated_get(depsgraph)
    world = np.array(mesh_obj.matrix_world)
    corners = np.array([world[:3, :3] @ np.array(c) + world[:3, 3] for c in mesh_obj.bound_box])
    centre = 0.5 * (corners.min(0) + corners.max(0))
    radius = 0.5 * np.linalg.norm(corners.max(0) - corners.min(0))
    to_world = np.eye(4)
    to_world[:3, :3] *= radius
    to_world[:3, 3] = centre
    tree = BVHTree.FromObject(evaluated, depsgraph)   # local space of the object
    inv = np.linalg.inv(world)
    rng = np.random.default_rng(seed)
    me = evaluated.data
    points = []
    centres = np.empty(3 * len(me.polygons))
    me.polygons.foreach_get("center", centres)
    centres = centres.reshape(-1, 3)
    # faces ranked by position: Blender's UV sphere comes with its faces in another order
    # each run, so an index would pick other faces
    ranked = np.lexsort(centres.T[::-1])
    for face in ranked[rng.choice(len(ranked), n, replace=False)]:
        start = centres[face]
        direction = rng.normal(size=3)
        step = inv[:3, :3] @ (length * radius * direction / np.linalg.norm(direction))
        # lifted along the start face's normal: the nearest point is unique, the face that
        # holds it is not (a point on an edge), and Blender's threaded BVH breaks ties anew
        # each run, so per-point normals would make the scene differ from run to run
        n_world = np.linalg.inv(world[:3, :3]).T @ np.array(me.polygons[int(face)].normal)
        n_world /= np.linalg.norm(n_world)
        ctrl = []
        for t in np.linspace(-0.5, 0.5, 4):
            location, _, _, _ = tree.find_nearest(Vector(start + t * step))
            ctrl.append(world[:3, :3] @ np.array(location) + world[:3, 3] + lift * radius * n_world)
        points.append((np.array(ctrl) - centre) / radius)
    return VectorArt(torch.tensor(np.array(points), dtype=torch.float32), "sketch"), to_world


def make_result(mods, name, mesh_obj, seed):
    art, to_world = surface_strokes(mesh_obj, N_STROKES, seed)
    obj = mods["curves"].write_curves(name, art, to_world)
    obj.dream3dvg.occluder = mesh_obj
    obj.lineart.usage = "EXCLUDE"   # Line Art draws meshes; our strokes are not its business
    return obj


class Orbit:
    def __init__(self, scene):
        scene.render.resolution_x, scene.render.resolution_y = WIDTH, HEIGHT
        scene.render.resolution_percentage = 100
        self.cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
        self.cam.data.lens = 35.0
        scene.collection.objects.link(self.cam)
        scene.camera = self.cam
        self.matrices = []
        for i in range(MOVES):
            a = 2 * math.pi * i / MOVES
            eye = (ORBIT_R * math.cos(a), ORBIT_R * math.sin(a), ORBIT_Z)
            c2w = Camera.look_at(eye, (0.0, 0.0, 0.6), (0, 0, 1), 0.5, 64, 64).c2w
            self.matrices.append(Matrix(c2w.tolist()))
        self.cam.matrix_world = self.matrices[0]
        bpy.context.view_layer.update()

    def moves(self, cpu: list | None = None) -> list[float]:
        """Wall ms of each move of the orbit, after one warm-up move; the process CPU ms
        of each (all threads: less inflated by a busy machine) go to ``cpu``."""
        self.cam.matrix_world = self.matrices[-1]
        bpy.context.view_layer.update()
        out = []
        for m in self.matrices:
            self.cam.matrix_world = m
            t, t_cpu = time.perf_counter(), time.process_time()
            bpy.context.view_layer.update()
            out.append(1e3 * (time.perf_counter() - t))
            if cpu is not None:
                cpu.append(1e3 * (time.process_time() - t_cpu))
        return out


def ms(values, q=50) -> float:
    return round(float(np.percentile(values, q)), 2)


def set_all(objs, **values):
    for o in objs:
        for k, v in values.items():
            setattr(o.dream3dvg, k, v)
    bpy.context.view_layer.update()


def cylinder(n_around=100, n_rows=100, radius=0.3, depth=2.0):
    """An open cylinder (z from -depth/2 to depth/2) of (n_rows - 1) x n_around quads."""
    a = np.linspace(0, 2 * np.pi, n_around, endpoint=False)
    z = np.linspace(-depth / 2, depth / 2, n_rows)
    verts = np.stack([np.tile(radius * np.cos(a), n_rows), np.tile(radius * np.sin(a), n_rows),
                      np.repeat(z, n_around)], 1)
    i = np.arange(n_around)
    faces = []
    for r in range(n_rows - 1):
        b0, b1 = r * n_around, (r + 1) * n_around
        faces += np.stack([b0 + i, b0 + (i + 1) % n_around, b1 + (i + 1) % n_around, b1 + i], 1).tolist()
    me = bpy.data.meshes.new("cylinder")
    me.from_pydata(verts.tolist(), [], faces)
    me.update()
    obj = bpy.data.objects.new("Cylinder", me)
    bpy.context.scene.collection.objects.link(obj)
    return obj, verts[:, 2]


def bent_cylinder(frames):
    """The cylinder skinned to a two-bone armature, straight on frame 1 and bent 60 degrees
    at its middle on ``frames`` (keyframed: every frame in between differs)."""
    cyl, z = cylinder()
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
    for name, weight in (("upper", np.clip(0.5 + z / 0.4, 0, 1)), ("lower", np.clip(0.5 - z / 0.4, 0, 1))):
        group = cyl.vertex_groups.new(name=name)
        for w in np.unique(weight[weight > 0]):
            group.add(np.flatnonzero(weight == w).tolist(), float(w), "REPLACE")
    mod = cyl.modifiers.new("rig", "ARMATURE")
    mod.object = rig
    bone = rig.pose.bones["upper"]
    bone.rotation_mode = "XYZ"
    bone.rotation_euler = (0.0, 0.0, 0.0)
    bone.keyframe_insert("rotation_euler", frame=1)
    bone.rotation_euler = (math.radians(60.0), 0.0, 0.0)
    bone.keyframe_insert("rotation_euler", frame=frames)
    bpy.context.scene.frame_set(1)
    return cyl, rig


def armature_case(mods, scene, orbit) -> dict:
    cyl, rig = bent_cylinder(FRAMES + 1)
    cyl.location = rig.location = (0.0, 0.0, 1.2)
    bpy.context.view_layer.update()
    obj = make_result(mods, "cylinder sketch", cyl, seed=11)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    mods["deform"].bind(obj, *mods["read"].mesh_arrays(cyl, depsgraph))
    orbit.cam.matrix_world = orbit.matrices[MOVES // 8]
    bpy.context.view_layer.update()
    scene.frame_set(FRAMES + 1)  # warm-up
    scene.frame_set(1)
    casters = mods["occluders"]._cache()
    builds0 = casters.builds
    times, cpu = [], []
    for f in range(2, FRAMES + 2):
        t, t_cpu = time.perf_counter(), time.process_time()
        scene.frame_set(f)
        times.append(1e3 * (time.perf_counter() - t))
        cpu.append(1e3 * (time.process_time() - t_cpu))
    layer = [c for c in obj.children if c.dream3dvg.role == "CONTOURS"]
    return {"armature_frame_ms": ms(times), "armature_frame_p90_ms": ms(times, 90),
            "armature_frame_cpu_ms": ms(cpu),
            "armature_faces": triangles(cyl), "armature_frames": len(times),
            "armature_caster_builds": casters.builds - builds0,
            "armature_contour_paths_last": len(layer[0].data.splines) if layer else 0}


def main():
    torch.set_num_threads(2)
    from dev.extension_dev import fresh_addon

    load_start = os.getloadavg()[0]
    t_start = time.perf_counter()
    with fresh_addon() as addon:
        mods = mods_of(addon)
        scene = bpy.context.scene
        orbit = Orbit(scene)
        shapes = guidances()
        others, props = other_meshes()
        bpy.context.view_layer.update()
        t = time.perf_counter()
        results = [make_result(mods, f"sketch {i}", g, seed=i) for i, g in enumerate(shapes)]
        bpy.context.view_layer.update()
        setup_ms = 1e3 * (time.perf_counter() - t)
        casters, occ = mods["occluders"]._cache(), mods["occluders"].stats
        guidance_faces = [triangles(g) for g in shapes]
        instances = 2
        other_faces = sum(triangles(o) for o in others if o.type == "MESH") + \
            instances * sum(triangles(o) for o in props)

        set_all(results, show_contours=False)
        builds0, scene0, gathers0 = casters.builds, occ["scene_builds"], occ["scene_gathers"]
        strokes_cpu, contours_cpu, lineart_cpu = [], [], []
        strokes = orbit.moves(strokes_cpu)
        hidden = [float(np.mean([s.material_index for s in r.data.splines])) for r in results]
        set_all(results, show_contours=True)
        with_contours = orbit.moves(contours_cpu)
        builds, scene_builds = casters.builds - builds0, occ["scene_builds"] - scene0
        gathers = occ["scene_gathers"] - gathers0
        paths = [len(c.data.splines) for r in results for c in r.children if c.dream3dvg.role == "CONTOURS"]

        set_all(results, driver_enabled=False)
        lineart = add_lineart(scene)
        lineart_times = orbit.moves(lineart_cpu)
        n_lineart = lineart_strokes(lineart)
        bpy.data.objects.remove(lineart)
        for r in results:
            bpy.data.objects.remove(r)
        for g in shapes:
            bpy.data.objects.remove(g)
        bpy.context.view_layer.update()
        arm = armature_case(mods, scene, orbit)

        out = {"bench": "scene", "results": len(results), "strokes_per_result": N_STROKES,
               "resolution": [WIDTH, HEIGHT], "moves": len(strokes),
               "guidance_faces": guidance_faces, "other_faces": other_faces,
               "strokes_ms": ms(strokes), "strokes_p90_ms": ms(strokes, 90), "strokes_cpu_ms": ms(strokes_cpu),
               "with_contours_ms": ms(with_contours), "with_contours_p90_ms": ms(with_contours, 90),
               "with_contours_cpu_ms": ms(contours_cpu),
               "lineart_ms": ms(lineart_times), "lineart_p90_ms": ms(lineart_times, 90),
               "lineart_cpu_ms": ms(lineart_cpu),
               "with_contours_over_lineart": round(ms(with_contours) / max(ms(lineart_times), 1e-9), 3),
               **arm, "caster_builds": builds, "scene_builds": scene_builds, "scene_gathers": gathers,
               "contour_paths_last": paths, "lineart_strokes_last": n_lineart,
               "hidden_fraction_last": [round(h, 3) for h in hidden],
               "setup_ms": round(setup_ms, 1), "threads": torch.get_num_threads()}
        for k, target in TARGETS.items():
            out[f"{k}_ok"] = bool(out[k] <= target)
        out["no_rebuild_ok"] = builds == 0
        out["targets_ms"] = TARGETS
        out["total_s"] = round(time.perf_counter() - t_start, 1)
        out["load"] = [round(load_start, 2), round(os.getloadavg()[0], 2)]
        print(json.dumps(out))


if __name__ == "__main__":
    main()
    from dev.bpy_exit import leave

    leave(0)
