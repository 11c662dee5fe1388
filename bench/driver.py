"""The Blender driver end to end: one JSON line.

In bpy with the add-on enabled from this tree: a result of 128 sketch curves with an
importance field, occluded by a point cloud of 20k Gaussians (its ``RayOccluder`` proxy).
Per camera change: the camera's matrix_world is set, ``view_layer.update()`` runs the
depsgraph handler, which evaluates the visibility and sets the spline slots; the time of
that call is ``camera_change_ms`` (median and p90 over an orbit). ``followup_ms`` is the
next update, in which Blender re-evaluates the curve we wrote and our handler is a no-op.
``blender_only_ms`` is the same move with the driver off (Blender's own depsgraph work),
``handler_ms`` the driver's share. ``cache_build_ms`` is the one-off first update (BVH of the proxy, samples, field features).
``live_write_ms`` is the in-place rewrite of the 128 curves that each tick of a running
generation does (its main-thread cost). Target: camera_change_ms <= 15 on 2 cores.
"""
import json
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "scripts"))

import bpy  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from mathutils import Matrix  # noqa: E402

from core.camera import orbit_camera  # noqa: E402
from core.paths import VectorArt  # noqa: E402
from core.visibility import ImportanceField  # noqa: E402

N_CURVES, N_GAUSSIANS = 128, 20000


def sphere_gaussians(n: int, rng) -> dict:
    means = rng.normal(size=(n, 3))
    means = 0.9 * means / np.linalg.norm(means, axis=1, keepdims=True)
    return {"means": means.astype(np.float32),
            "log_scales": np.full((n, 3), np.log(0.03), np.float32),
            "quats": np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)).astype(np.float32),
            "opacity_logits": np.full(n, 2.0, np.float32),
            "sh_dc": np.zeros((n, 3), np.float32)}


def sphere_curves(n: int, rng) -> VectorArt:
    centre = rng.normal(size=(n, 3))
    centre /= np.linalg.norm(centre, axis=1, keepdims=True)
    tangent = np.cross(centre, rng.normal(size=(n, 3)))
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    pts = centre[:, None] + np.linspace(-0.2, 0.2, 4)[None, :, None] * tangent[:, None]
    pts = pts / np.linalg.norm(pts, axis=-1, keepdims=True)
    return VectorArt(torch.as_tensor(pts, dtype=torch.float32), "sketch")


def generate_ticks(addon) -> dict:
    """Main-thread ms per timer tick of a short Generate on Suzanne (128 paths), as the
    Generate operator records them; empty ticks included, so the p90 and max matter."""
    try:
        gen = sys.modules.get(f"{addon.__name__}.operators.generate") or \
            __import__(f"{addon.__name__}.operators.generate", fromlist=["x"])
        bpy.ops.mesh.primitive_monkey_add()
        settings = bpy.context.scene.dream3dvg
        settings.source, settings.mesh_object, settings.style = "MESH", bpy.context.active_object, "sketch"
        settings.n_paths, settings.steps, settings.resolution = N_CURVES, 30, 64
        job = gen.start_job(bpy.context)
        job.wait(poll_s=0.005)
        ticks = np.array(job.tick_ms)
        return {"tick_ms_p50": round(float(np.median(ticks)), 2),
                "tick_ms_p90": round(float(np.percentile(ticks, 90)), 2),
                "tick_ms_max": round(float(ticks.max()), 2), "ticks": int(len(ticks)),
                "generate_state": job.state}
    except Exception as exc:  # the driver numbers stand alone; say why the tick is missing
        return {"tick_error": f"{type(exc).__name__}: {exc}"}


def main():
    torch.set_num_threads(2)
    from extension_dev import DevExtension

    bpy.ops.wm.read_factory_settings(use_empty=True)
    ext = DevExtension()
    try:
        addon = ext.enable()
        mods = {m: sys.modules.get(f"{addon.__name__}.scene.{m}") or
                __import__(f"{addon.__name__}.scene.{m}", fromlist=["x"]) for m in ("curves", "points", "store", "driver")}
        rng = np.random.default_rng(0)
        scene = bpy.context.scene
        scene.render.resolution_x = scene.render.resolution_y = 512
        cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
        scene.collection.objects.link(cam)
        scene.camera = cam
        art = sphere_curves(N_CURVES, rng)
        obj = mods["curves"].write_curves("bench result", art, np.eye(4))
        mods["store"].store_field(obj, ImportanceField(seed=0).to_dict())
        obj.dream3dvg.tau_alpha = 0.95  # every curve goes to the ray test (the expensive path)
        pts = mods["points"].write_points("bench gaussians", sphere_gaussians(N_GAUSSIANS, rng), np.eye(4))
        cams = [orbit_camera(3.5, az, 75.0, 0.55, 512, 512) for az in range(0, 360, 10)]
        cam.matrix_world = Matrix(cams[0].c2w.tolist())
        bpy.context.view_layer.update()
        t = time.perf_counter()
        obj.dream3dvg.occluder = pts  # builds the proxy's BVH, the samples, the field features
        build = 1e3 * (time.perf_counter() - t)

        def move(c):
            cam.matrix_world = Matrix(c.c2w.tolist())
            t = time.perf_counter()
            bpy.context.view_layer.update()
            return 1e3 * (time.perf_counter() - t)

        move(cams[0])
        change, follow, handler = [], [], []
        writes0 = mods["driver"].stats["writes"]
        for c in cams[1:]:
            change.append(move(c))
            handler.append(mods["driver"].stats["last_ms"])
            t = time.perf_counter()
            bpy.context.view_layer.update()
            follow.append(1e3 * (time.perf_counter() - t))
        hidden = np.mean([s.material_index for s in obj.data.splines])
        obj.dream3dvg.driver_enabled = False  # Blender's own cost of the same camera moves
        baseline = [move(c) for c in cams[1:]]
        obj.dream3dvg.driver_enabled = True
        live = []
        for i in range(10):
            moved = VectorArt(art.points * (1.0 + 0.001 * i), "sketch")
            t = time.perf_counter()
            mods["curves"].write_curves("bench result", moved, np.eye(4))
            live.append(1e3 * (time.perf_counter() - t))
        tick = generate_ticks(addon)
        out = {"bench": "driver", "curves": N_CURVES, "gaussians": N_GAUSSIANS,
               "camera_change_ms": round(float(np.median(change)), 2),
               "camera_change_p90_ms": round(float(np.percentile(change, 90)), 2),
               "handler_ms": round(float(np.median(handler)), 2),
               "blender_only_ms": round(float(np.median(baseline)), 2),
               "followup_ms": round(float(np.median(follow)), 2),
               "cache_build_ms": round(build, 1),
               "live_write_ms": round(float(np.median(live)), 2),
               "moves": len(change), "moves_that_wrote": mods["driver"].stats["writes"] - writes0,
               "hidden_fraction_last": round(float(hidden), 3),
               "target_ms": 15.0, "threads": torch.get_num_threads(), **tick}
        print(json.dumps(out))
    finally:
        ext.close()


if __name__ == "__main__":
    main()
    from bpy_exit import leave  # scripts/ is on sys.path

    leave(0)
