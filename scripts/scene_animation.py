"""A rendered animation of a sketch in a scene, headless, for the README.

    .venv/bin/python scripts/scene_animation.py [--out docs/scene_animation.gif] [--frames 40]
        [--size 256] [--steps 200] [--paths 28] [--resolution 128] [--batch 2]

Builds a scene in bpy and renders it with Workbench (flat colour, white background):

- a ribbed "worm" (a surface of revolution with sawtooth rings, so the sketch has creases
  to draw besides its outline) skinned to a three-bone armature that bends it over the clip;
- a real sketch of it: the product's training (``core.training.trainer.generate`` on a
  ``MeshGuidance`` of the worm's evaluated mesh at rest, the entry ``scripts/demo.py`` and
  the Generate operator use), written with the add-on's scene writers and bound to that
  mesh (``scene.deform.bind``), as ``operators.generate.write_final`` does;
- a light grey slab (an ordinary mesh, not a result) that passes between the camera and
  the worm while the camera orbits 90 degrees round it.

The worm is hidden from render (the usual sketch look: only the strokes and the contour
layer render, plus the slab). Nothing is baked: every frame is ``scene.frame_set`` (the
add-on's frame handler re-poses the strokes from the deformed mesh and judges visibility
and the contour layer for that camera, the slab included) and a render. Writes the GIF
(looping, 12 fps) and a strip of 4 frames (``<out stem>_strip.png``) and prints one JSON
line: timings and per frame the share of stroke samples within 1% of the object's size of
the evaluated (bent) surface (Blender's ``closest_point_on_mesh``), the share whose
distance to it stays within that tolerance of its distance at rest, the share of strokes
whose visible/hidden verdict matches ray casts against the worm and the slab (the driver
also hides a stroke that lies wholly on the contour layer, which draws its line:
``hidden_on_layer`` counts the hidden strokes the rays see), the strokes the slab hides, and the contour-layer points drawn over the slab (should be none).
The object's size is its bounding-sphere diameter (the guidance's normalisation).

Each render holds the add-on's handlers off (``render_frame``): ``bpy.ops.render.render``
runs ``frame_change_post`` again with the render depsgraph, which re-poses the strokes onto
a render-hidden guidance's rest mesh (see ``render_frame``).
"""
from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import bpy  # noqa: E402
import numpy as np  # noqa: E402
from mathutils import Matrix, Vector  # noqa: E402

LENGTH = 2.4                 # the worm, along z, centred on the origin
R_LO, R_HI = 0.24, 0.32      # each ring is a cone from R_LO up to R_HI, then a step back in
RINGS, STEP = 6, 0.04
AROUND, ROWS_PER_RING = 40, 8
BONES = ((-1.2, -0.4), (-0.4, 0.4), (0.4, 1.2))
BLEND = 0.2                  # half-width of the weight blend at each joint
SAMPLES = 32                 # samples per stroke for the checks (the driver's default)


def worm_mesh() -> bpy.types.Object:
    """The ribbed worm as one mesh object (quads, fan caps), z from -LENGTH/2 to LENGTH/2."""
    seg = LENGTH / RINGS
    zs, rs = [], []
    for i in range(RINGS):
        z0 = -0.5 * LENGTH + i * seg
        for j in range(ROWS_PER_RING + 1):
            t = j / ROWS_PER_RING
            zs.append(z0 + t * (seg - STEP))
            rs.append(R_LO + t * (R_HI - R_LO))
    zs.append(0.5 * LENGTH)
    rs.append(R_LO)
    angles = np.linspace(0.0, 2.0 * math.pi, AROUND, endpoint=False)
    verts = [(r * math.cos(a), r * math.sin(a), z) for z, r in zip(zs, rs) for a in angles]
    rows = len(zs)
    faces = []
    for i in range(rows - 1):
        for j in range(AROUND):
            k = (j + 1) % AROUND
            faces.append((i * AROUND + j, i * AROUND + k, (i + 1) * AROUND + k, (i + 1) * AROUND + j))
    bottom, top = len(verts), len(verts) + 1
    verts += [(0.0, 0.0, zs[0]), (0.0, 0.0, zs[-1])]
    last = (rows - 1) * AROUND
    for j in range(AROUND):
        k = (j + 1) % AROUND
        faces.append((bottom, k, j))
        faces.append((top, last + j, last + k))
    me = bpy.data.meshes.new("worm")
    me.from_pydata(verts, [], faces)
    me.update()
    obj = bpy.data.objects.new("worm", me)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def rig_worm(worm, frames: int, bend_deg: float):
    """A three-bone armature along the worm: straight on frame 1, the two upper joints
    bent ``bend_deg`` each (about X) at 60% of the clip, part of the way back at the end."""
    data = bpy.data.armatures.new("worm rig")
    rig = bpy.data.objects.new("worm rig", data)
    bpy.context.scene.collection.objects.link(rig)
    bpy.context.view_layer.objects.active = rig
    bpy.ops.object.mode_set(mode="EDIT")
    parent = None
    for i, (z0, z1) in enumerate(BONES):
        bone = data.edit_bones.new(f"bone{i}")
        bone.head, bone.tail = (0.0, 0.0, z0), (0.0, 0.0, z1)
        bone.parent = parent
        parent = bone
    bpy.ops.object.mode_set(mode="OBJECT")
    z = np.array([v.co.z for v in worm.data.vertices])
    joints = [b[1] for b in BONES[:-1]]
    for i in range(len(BONES)):
        lo = np.clip(0.5 + (z - joints[i - 1]) / (2 * BLEND), 0.0, 1.0) if i > 0 else np.ones_like(z)
        hi = np.clip(0.5 - (z - joints[i]) / (2 * BLEND), 0.0, 1.0) if i < len(joints) else np.ones_like(z)
        weight = np.minimum(lo, hi)
        group = worm.vertex_groups.new(name=f"bone{i}")
        for v, w in enumerate(weight):
            if w > 0:
                group.add([v], float(w), "REPLACE")
    mod = worm.modifiers.new("rig", "ARMATURE")
    mod.object = rig
    keys = ((1, 0.0), (max(2, round(0.6 * frames)), bend_deg), (frames, 0.35 * bend_deg))
    for name in ("bone1", "bone2"):
        bone = rig.pose.bones[name]
        bone.rotation_mode = "XYZ"
        for frame, angle in keys:
            bone.rotation_euler = (math.radians(angle), 0.0, 0.0)
            bone.keyframe_insert("rotation_euler", frame=frame)
    return rig


def grey_material(name: str, grey: float):
    mat = bpy.data.materials.new(name)
    mat.diffuse_color = (grey, grey, grey, 1.0)
    mat.use_nodes = True
    bsdf = mat.node_tree.nodes.get("Principled BSDF")
    if bsdf is not None:
        bsdf.inputs["Base Color"].default_value = (grey, grey, grey, 1.0)
    return mat


def animate(scene, camera, slab, orbit_camera, frames: int, target, radius: float, fov: float,
            azimuth0: float, polar: float):
    """Camera: 90 degrees of orbit from ``azimuth0``. Slab: at 45% of the way from the
    target to the eye, facing the camera, swept across the view from 20% to 80% of the clip."""
    camera.data.lens = 18.0 / math.tan(0.5 * fov)  # sensor 36 mm, fit AUTO
    camera.data.clip_end = 10.0 * radius
    target = np.asarray(target, dtype=np.float64)
    for i in range(frames):
        t = i / max(frames - 1, 1)
        az = azimuth0 + 90.0 * t
        cam = orbit_camera(radius, az, polar, fov, 64, 64, target=target)
        camera.matrix_world = Matrix(cam.c2w.tolist())
        camera.keyframe_insert("location", frame=i + 1)
        camera.keyframe_insert("rotation_euler", frame=i + 1)
        right = np.array([-math.sin(math.radians(az)), math.cos(math.radians(az)), 0.0])
        towards = np.asarray(cam.eye, dtype=np.float64) - target
        towards[2] = 0.0
        sweep = float(np.clip((t - 0.2) / 0.6, 0.0, 1.0))
        slab.location = Vector(target + 0.45 * towards + right * (1.3 - 2.6 * sweep))
        slab.rotation_euler = (0.0, 0.0, math.radians(az + 90.0))
        slab.keyframe_insert("location", frame=i + 1)
        slab.keyframe_insert("rotation_euler", frame=i + 1)
    for obj in (camera, slab):
        for fc in obj.animation_data.action.fcurves:
            for kp in fc.keyframe_points:
                kp.interpolation = "LINEAR"
    scene.frame_start, scene.frame_end = 1, frames


def render_settings(scene, size: int) -> None:
    scene.render.engine = "BLENDER_WORKBENCH"
    scene.render.resolution_x = scene.render.resolution_y = size
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "PNG"
    scene.render.film_transparent = False
    scene.view_settings.view_transform = "Standard"
    world = bpy.data.worlds.new("white")
    world.color = (1.0, 1.0, 1.0)
    scene.world = world
    shading = scene.display.shading
    shading.light = "FLAT"
    shading.color_type = "MATERIAL"
    scene.display.render_aa = "8"


def stroke_samples(obj, curves, paths) -> np.ndarray:
    """(n, SAMPLES, 3) world points along each stroke of result ``obj`` as it is now."""
    import torch

    ctrl = torch.as_tensor(curves.read_curves(obj), dtype=torch.float64)
    local = paths.VectorArt(ctrl, "sketch").sample(SAMPLES).numpy()
    m = np.array(obj.matrix_world)
    return local @ m[:3, :3].T + m[:3, 3]


def _local(obj, p: np.ndarray) -> Vector:
    inv = np.array(obj.matrix_world.inverted())
    return Vector(inv[:3, :3] @ p + inv[:3, 3])


def hit_before(obj, depsgraph, eye: np.ndarray, point: np.ndarray, margin: float) -> bool:
    """Does the ray eye -> point meet ``obj``'s evaluated surface before ``point`` (less
    ``margin``, world units)? ``Object.ray_cast`` works in the object's space."""
    dist = float(np.linalg.norm(point - eye))
    if dist <= margin:
        return False
    a, b = _local(obj, eye), _local(obj, point - (point - eye) * (margin / dist))
    direction = b - a
    hit, *_ = obj.ray_cast(a, direction.normalized(), distance=direction.length, depsgraph=depsgraph)
    return bool(hit)


def surface_distance(evaluated, samples: np.ndarray) -> np.ndarray:
    """Per world point, its distance to the evaluated mesh (Blender's closest point query)."""
    scale = float(np.cbrt(abs(np.linalg.det(np.array(evaluated.matrix_world)[:3, :3]))))
    out = []
    for p in samples.reshape(-1, 3):
        local = _local(evaluated, p)
        ok, location, _, _ = evaluated.closest_point_on_mesh(local, distance=1e9)
        out.append((location - local).length * scale if ok else np.inf)
    return np.array(out)


def frame_checks(scene, obj, worm, slab, mods: dict, size: float, vote: float,
                 rest_distance: np.ndarray | None) -> tuple[dict, np.ndarray]:
    """The numbers behind one frame (see the module docstring) and the samples' distances."""
    depsgraph = bpy.context.evaluated_depsgraph_get()
    samples = stroke_samples(obj, mods["curves"], mods["paths"])
    tol = 0.01 * size
    distance = surface_distance(worm.evaluated_get(depsgraph), samples)
    eye = np.array(scene.camera.matrix_world.translation)
    by_worm = np.array([[hit_before(worm, depsgraph, eye, p, tol) for p in s] for s in samples])
    by_slab = np.array([[hit_before(slab, depsgraph, eye, p, tol) for p in s] for s in samples])
    want_hidden = (~(by_worm | by_slab)).mean(1) < vote - 1e-9
    slab_hides = want_hidden & ((~by_worm).mean(1) >= vote - 1e-9)
    slots = np.array([s.material_index for s in obj.data.splines])
    # Contour-layer points drawn over the slab: the ray through the point (the layer sits by
    # the camera, so look on through it) and the rays 1 px to each side all meet the slab.
    cam = scene.camera
    rot = np.array(cam.matrix_world)[:3, :3]
    right, up = rot[:, 0], rot[:, 1]
    px_angle = 2.0 * math.tan(0.5 * cam.data.angle) / scene.render.resolution_x
    layer = mods["contours"].contours_object(obj)
    over_slab, n_contour = 0, 0
    if layer is not None:
        m = np.array(layer.matrix_world)
        for spline in layer.data.splines:
            for q in spline.points:
                p = m[:3, :3] @ np.array(q.co[:3]) + m[:3, 3]
                d = p - eye
                step = px_angle * float(np.linalg.norm(d))
                rays = [d] + [d + sx * step * right + sy * step * up
                              for sx, sy in ((1, 0), (-1, 0), (0, 1), (0, -1))]
                over_slab += all(hit_before(slab, depsgraph, eye, eye + 100.0 * r, 0.0) for r in rays)
                n_contour += 1
    row = {"frame": scene.frame_current,
           "near_surface": round(float(np.mean(distance <= tol)), 4),
           "offset_kept": None if rest_distance is None else
           round(float(np.mean(np.abs(distance - rest_distance) <= tol)), 4),
           "verdicts_agree": round(float(np.mean((slots == 1) == want_hidden)), 4),
           "hidden_on_layer": int(((slots == 1) & ~want_hidden).sum()),
           "visible": int((slots == 0).sum()), "slab_hides": int(slab_hides.sum()),
           "slab_hides_marked": int((slab_hides & (slots == 1)).sum()),
           "contour_points": n_contour, "contour_over_slab": int(over_slab)}
    return row, distance


def worm_bounds(scene, worm, frames: int) -> tuple[np.ndarray, np.ndarray]:
    """The world box the evaluated worm sweeps over the clip (every fourth frame)."""
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for f in list(range(1, frames + 1, 4)) + [frames]:
        scene.frame_set(f)
        evaluated = worm.evaluated_get(bpy.context.evaluated_depsgraph_get())
        co = np.array([v.co[:] for v in evaluated.data.vertices])
        lo, hi = np.minimum(lo, co.min(0)), np.maximum(hi, co.max(0))
    scene.frame_set(1)
    return lo, hi


def render_frame(driver) -> None:
    """One still render with the add-on's handlers held off (their re-entrancy guard).

    Workaround for a product fault: ``bpy.ops.render.render`` calls ``frame_change_post``
    again with the RENDER depsgraph, where a guidance hidden from render is not evaluated,
    so ``scene.deform.follow`` re-poses the strokes onto the guidance's rest mesh (and the
    verdicts and the contour layer are judged against it) just before the render: a bent
    guidance renders straight. The frame was already judged by ``scene.frame_set``."""
    driver._busy = True
    try:
        bpy.ops.render.render(write_still=True)
    finally:
        driver._busy = False


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default=str(ROOT / "docs" / "scene_animation.gif"))
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--paths", type=int, default=28)
    parser.add_argument("--resolution", type=int, default=128, help="training render size (px)")
    parser.add_argument("--batch", type=int, default=2, help="training views per step")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--bend", type=float, default=40.0, help="degrees at each of the two upper joints")
    parser.add_argument("--stroke-px", type=float, default=1.4,
                        help="stroke width in pixels of the render, at the worm's distance")
    parser.add_argument("--hidden-opacity", type=float, default=0.15)
    args = parser.parse_args(argv)
    if not 8 <= args.frames <= 96:
        raise SystemExit("--frames must be within 8..96")

    import torch
    from PIL import Image

    from dev.extension_dev import fresh_addon

    torch.set_num_threads(max(1, min(torch.get_num_threads(), 2)))
    started = time.perf_counter()
    with fresh_addon() as addon:
        mod = lambda name: importlib.import_module(f"{addon.__name__}.{name}")  # noqa: E731
        curves, store, deform, read, contours, driver = (
            mod(f"scene.{n}") for n in ("curves", "store", "deform", "read", "contours", "driver"))
        trainer, settings, mesh_guidance, camera_mod, paths = (
            mod(n) for n in ("core.training.trainer", "core.training.config", "core.guidance.mesh", "core.camera",
                             "core.vector.paths"))
        scene = bpy.context.scene
        worm = worm_mesh()
        rig_worm(worm, args.frames, args.bend)
        lo, hi = worm_bounds(scene, worm, args.frames)  # frame 1 (rest) again after

        # The sketch, trained on the worm at rest as Generate would read it (world space).
        vertices, faces = read.mesh_arrays(worm, bpy.context.evaluated_depsgraph_get())
        guidance = mesh_guidance.MeshGuidance.from_inputs({"vertices": vertices, "faces": faces}, style="sketch")
        config = settings.GenerateConfig(
            style="sketch", n_paths=args.paths, seed=args.seed,
            schedule=settings.ScheduleConfig(steps=args.steps, resolution=args.resolution, batch=args.batch),
            progress=settings.ProgressConfig(event_every=25))

        def progress(event):
            print(f"  step {event.step}/{event.total}  loss {event.losses['total']:.4f}", file=sys.stderr)
        t0 = time.perf_counter()
        artifact = trainer.generate(config, guidance, on_event=progress)
        train_s = time.perf_counter() - t0
        options = {"hidden_opacity": args.hidden_opacity, "source_name": worm.name}
        obj = curves.write_curves("worm sketch", artifact.art, guidance.transform, scene=scene, options=options)
        store.store_artifact(obj, artifact, options=options)
        deform.bind(obj, vertices, faces)
        worm.hide_render = True

        bpy.ops.mesh.primitive_cube_add(size=1.0)
        slab = bpy.context.active_object
        slab.name = "slab"
        slab.scale = (0.35, 0.1, 3.4)
        slab.data.materials.append(grey_material("light grey", 0.75))
        camera = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
        scene.collection.objects.link(camera)
        scene.camera = camera
        scale = float(guidance.transform[0, 0])  # the worm's bounding-sphere radius
        distance, fov = 3.6 * 0.5 * float(np.linalg.norm(hi - lo)), 0.55
        animate(scene, camera, slab, camera_mod.orbit_camera, args.frames, target=0.5 * (lo + hi),
                radius=distance, fov=fov, azimuth0=-45.0, polar=75.0)
        # Strokes --stroke-px wide at the worm's distance (a bevel radius in the result's units).
        obj.data.bevel_depth = 0.5 * args.stroke_px * 2.0 * distance * math.tan(0.5 * fov) / args.size / scale
        render_settings(scene, args.size)

        checked = {"curves": curves, "paths": paths, "contours": contours}
        frames, checks, render_s, rest = [], [], [], None
        with tempfile.TemporaryDirectory() as tmp:
            for f in range(1, args.frames + 1):
                scene.frame_set(f)  # the add-on's handler: re-pose, verdicts, contour layer
                row, distance = frame_checks(scene, obj, worm, slab, checked, 2.0 * scale,
                                             config.visibility.vote_fraction, rest)
                rest = distance if rest is None else rest
                checks.append(row)
                scene.render.filepath = os.path.join(tmp, f"frame_{f:03d}.png")
                t0 = time.perf_counter()
                render_frame(driver)
                render_s.append(time.perf_counter() - t0)
                frames.append(Image.open(scene.render.filepath).convert("RGB"))
                print(f"  frame {f}: {json.dumps(checks[-1])}", file=sys.stderr)
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        frames[0].save(out, save_all=True, append_images=frames[1:], duration=round(1000 / 12), loop=0,
                       optimize=True)
        picks = [round(t * (args.frames - 1)) for t in (0.0, 0.42, 0.58, 1.0)]
        strip = Image.new("RGB", (args.size * len(picks), args.size), "white")
        for i, k in enumerate(picks):
            strip.paste(frames[k], (i * args.size, 0))
        strip_path = out.with_name(out.stem + "_strip.png")
        strip.save(strip_path)
        near = [c["near_surface"] for c in checks]
        summary = {"gif": str(out), "strip": str(strip_path), "strip_frames": [k + 1 for k in picks],
                   "frames": args.frames, "size": args.size, "steps": args.steps, "paths": artifact.art.n_paths,
                   "train_s": round(train_s, 1), "render_s_per_frame": round(float(np.mean(render_s)), 3),
                   "total_s": round(time.perf_counter() - started, 1),
                   "near_surface_min": min(near),
                   "offset_kept_min": min(c["offset_kept"] for c in checks[1:]),
                   "rest_distance_share_of_size": {q: round(float(np.percentile(rest, int(q[1:]))) / (2.0 * scale), 4)
                                                   for q in ("p50", "p85", "p95", "p99")},
                   "verdicts_agree_min": min(c["verdicts_agree"] for c in checks),
                   "contour_over_slab_max": max(c["contour_over_slab"] for c in checks),
                   "per_frame": checks}
        print(json.dumps(summary))
        return summary


if __name__ == "__main__":
    main()
    from dev.bpy_exit import leave

    leave(0)
