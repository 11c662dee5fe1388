"""A rendered turntable of a generated result, headless, for the README.

    .venv/bin/python scripts/turntable.py ARTIFACT.npz [--mesh suzanne|FILE] [--frames 24]
        [--size 256] [--engine WORKBENCH|CYCLES] [--out out/turntable.gif]

Loads the artifact (``core.training.artifact.load_artifact``), writes its curves with the add-on's
scene writers (the add-on enabled from this tree, as in the tests), orbits a camera round
it, bakes the per-frame visibility (``dream3dvg.bake_visibility``: hidden strokes drawn at
the result's hidden opacity), renders every frame and writes an animated GIF plus a strip
PNG of a few frames next to it. The occluder: ``--mesh suzanne`` (Blender's monkey, what
``scripts/demo.py`` draws by default) or a mesh file in the artifact's world frame; without
``--mesh`` the artifact's Gaussians (their ellipsoid proxy). The occluder is not rendered:
the picture is the strokes alone, as an SVG export would be.
"""
from __future__ import annotations

import argparse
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
from mathutils import Matrix  # noqa: E402


def _occluder(mesh_arg: str | None, artifact, mods):
    if mesh_arg == "suzanne":
        bpy.ops.mesh.primitive_monkey_add()
        return bpy.context.active_object
    if mesh_arg:
        import trimesh

        tm = trimesh.load(mesh_arg, force="mesh")
        me = bpy.data.meshes.new(Path(mesh_arg).stem)
        me.from_pydata(np.asarray(tm.vertices).tolist(), [], np.asarray(tm.faces).tolist())
        obj = bpy.data.objects.new(me.name, me)
        bpy.context.scene.collection.objects.link(obj)
        return obj
    if artifact.gaussians is None:
        raise SystemExit("the artifact has no Gaussians: give --mesh suzanne or a mesh file")
    return mods["points"].write_points("turntable gaussians", artifact.gaussians, artifact.transform)


def _render_settings(scene, engine: str, size: int) -> None:
    scene.render.resolution_x = scene.render.resolution_y = size
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "PNG"
    scene.view_settings.view_transform = "Standard"
    world = bpy.data.worlds.new("white")
    world.color = (1.0, 1.0, 1.0)
    world.use_nodes = True
    background = world.node_tree.nodes.get("Background")
    if background is not None:
        background.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
    scene.world = world
    if engine == "CYCLES":
        scene.render.engine = "CYCLES"
        scene.cycles.device = "CPU"
        scene.cycles.samples = 8
        scene.cycles.use_denoising = False
        scene.cycles.transparent_max_bounces = 16
    else:
        scene.render.engine = "BLENDER_WORKBENCH"
        shading = scene.display.shading
        shading.light = "FLAT"
        shading.color_type = "MATERIAL"
        scene.display.render_aa = "8"


def _orbit(scene, camera, centre: np.ndarray, radius: float, frames: int, polar_deg: float, fov: float):
    from core.camera import orbit_camera

    camera.data.lens = 18.0 / math.tan(0.5 * fov)  # sensor 36 mm, fit AUTO
    camera.data.clip_end = 10.0 * radius
    for i in range(frames):
        az = 360.0 * i / frames
        c2w = orbit_camera(radius, az, polar_deg, fov, 64, 64, target=centre).c2w
        camera.matrix_world = Matrix(c2w.tolist())
        camera.keyframe_insert("location", frame=i + 1)
        camera.keyframe_insert("rotation_euler", frame=i + 1)
    scene.frame_start, scene.frame_end = 1, frames


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("artifact")
    parser.add_argument("--mesh", help="occluder: 'suzanne' or a mesh file (default: the artifact's Gaussians)")
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--engine", choices=("WORKBENCH", "CYCLES"), default="WORKBENCH")
    parser.add_argument("--hidden-opacity", type=float, default=0.15)
    parser.add_argument("--stroke-scale", type=float, default=1.5,
                        help="bevel multiplier (strokes are sized for a 512 px view)")
    parser.add_argument("--polar", type=float, default=70.0, help="camera polar angle from +Z (deg)")
    parser.add_argument("--out", default=str(ROOT / "out" / "turntable.gif"))
    args = parser.parse_args(argv)
    if not 4 <= args.frames <= 72:
        raise SystemExit("--frames must be within 4..72")

    from PIL import Image

    from core.training.artifact import load_artifact
    from dev.extension_dev import fresh_addon

    started = time.perf_counter()
    artifact = load_artifact(args.artifact)
    with fresh_addon() as addon:
        mods = {m: sys.modules[f"{addon.__name__}.scene.{m}"] for m in ("curves", "points")}
        scene = bpy.context.scene
        obj = mods["curves"].write_curves("turntable", artifact.art, artifact.transform)
        obj.data.bevel_depth *= args.stroke_scale
        mods = {**mods, "store": sys.modules[f"{addon.__name__}.scene.store"]}
        mods["store"].store_artifact(obj, artifact)
        occluder = _occluder(args.mesh, artifact, mods)
        occluder.hide_render = True
        obj.dream3dvg.occluder = occluder
        obj.dream3dvg.hidden_opacity = args.hidden_opacity
        camera = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
        scene.collection.objects.link(camera)
        scene.camera = camera
        m = np.asarray(artifact.transform, dtype=np.float64)
        scale = float(np.cbrt(abs(np.linalg.det(m[:3, :3]))))
        _orbit(scene, camera, m[:3, 3], 3.6 * scale, args.frames, args.polar, 0.55)
        _render_settings(scene, args.engine, args.size)
        baked_at = time.perf_counter()
        bpy.ops.dream3dvg.bake_visibility(object_name=obj.name, frame_start=1, frame_end=args.frames)
        bake_s = time.perf_counter() - baked_at
        frames = []
        with tempfile.TemporaryDirectory() as tmp:
            for f in range(1, args.frames + 1):
                scene.frame_set(f)
                scene.render.filepath = os.path.join(tmp, f"frame_{f:03d}.png")
                bpy.ops.render.render(write_still=True)
                frames.append(Image.open(scene.render.filepath).convert("RGB"))
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        frames[0].save(out, save_all=True, append_images=frames[1:], duration=120, loop=0)
        picks = frames[::max(1, len(frames) // 6)][:6]
        strip = Image.new("RGB", (args.size * len(picks), args.size), "white")
        for i, im in enumerate(picks):
            strip.paste(im, (i * args.size, 0))
        strip_path = out.with_suffix(".png")
        strip.save(strip_path)
        summary = {"gif": str(out), "strip": str(strip_path), "frames": args.frames, "size": args.size,
                   "engine": args.engine, "paths": artifact.art.n_paths, "bake_s": round(bake_s, 2),
                   "total_s": round(time.perf_counter() - started, 1)}
        print(json.dumps(summary))
        return summary


if __name__ == "__main__":
    main()
    from dev.bpy_exit import leave

    leave(0)
