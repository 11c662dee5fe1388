"""The Blender driver end to end: one JSON line.

In bpy with the add-on enabled from this tree, two scenes of a result of 128 sketch curves
with an importance field, each measured over the same orbit of camera moves:

- strokes only (``camera_change_ms``): occluded by a point cloud of 20k Gaussians (its
  ``RayOccluder`` proxy), 512 x 512 px. Per camera change the camera's matrix_world is
  set and ``view_layer.update()`` runs the depsgraph handler, which evaluates the
  visibility and sets the spline slots (and Blender re-evaluates the curve we wrote, in the
  same call); the time of that call, median and p90. ``handler_ms`` is the driver's share,
  ``followup_ms`` the next update (our handler a no-op), ``blender_only_ms`` the same move
  with the driver off, ``cache_build_ms`` the one-off first update (BVH, samples, field).
- strokes + contours (``contours_camera_change_ms``): occluded by a 20k-face mesh (Suzanne
  subdivided twice and an icosphere in front of her cheek, as bench/contours.py), the
  contour layer on, 256 x 256 px; ``contour_update_ms`` is the layer's part of each handler
  call (extracting the contours and writing the ``Contours`` curve).
- Line Art (``lineart_ms``): a Grease Pencil Line Art object on the same mesh, the same
  camera moves measured the same way with our driver off, and our times over it as ratios.

``live_write_ms`` is the in-place rewrite of the 128 curves that each tick of a running
generation does (its main-thread cost); ``tick_*`` the timer ticks of a short Generate.
``load_avg`` is os.getloadavg() before and after the run (the machine's load matters on 2
cores); ``*_p10_ms`` the 10th percentile (the moves least disturbed by other work), and
``*_cpu_ms`` are the process CPU time of the same moves (all threads), which a busy
machine inflates less than the wall time. Targets: camera_change_ms <= 10, contours_camera_change_ms <= 20,
contour_update_ms <= 15.
"""
import json
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import bpy  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from mathutils import Matrix  # noqa: E402

from dev.lineart import add_lineart, lineart_strokes  # noqa: E402
from core.camera import orbit_camera  # noqa: E402
from core.vector.paths import VectorArt  # noqa: E402
from core.visibility import ImportanceField  # noqa: E402

N_CURVES, N_GAUSSIANS = 128, 20000
ROUNDS = 3  # trips round the orbit per measurement: a busy machine's noise needs samples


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


def contour_mesh():
    """Suzanne subdivided twice with an icosphere at her cheek, one object (~20.9k triangles)."""
    bpy.ops.mesh.primitive_monkey_add(size=1.4)
    monkey = bpy.context.active_object
    sub = monkey.modifiers.new("subdivide", "SUBSURF")
    sub.levels = 2
    bpy.ops.object.modifier_apply(modifier=sub.name)
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=5, radius=0.25, location=(0.42, -0.84, -0.07))
    ball = bpy.context.active_object
    for o in bpy.context.view_layer.objects:
        o.select_set(o in (monkey, ball))
    bpy.context.view_layer.objects.active = monkey
    bpy.ops.object.join()
    monkey.data.calc_loop_triangles()
    return monkey


class Orbit:
    """The scene camera and the moves of the orbit, timed as the driver sees them."""

    def __init__(self, scene, size: int):
        scene.render.resolution_x = scene.render.resolution_y = size
        self.cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
        scene.collection.objects.link(self.cam)
        scene.camera = self.cam
        self.cameras = [orbit_camera(3.5, az, 75.0, 0.55, size, size) for az in range(0, 360, 10)]
        self.move(self.cameras[0])

    def move(self, c, cpu: list | None = None) -> float:
        """Wall ms of one move; its process CPU ms (all threads) go to ``cpu``."""
        self.cam.matrix_world = Matrix(c.c2w.tolist())
        t, t_cpu = time.perf_counter(), time.process_time()
        bpy.context.view_layer.update()
        if cpu is not None:
            cpu.append(1e3 * (time.process_time() - t_cpu))
        return 1e3 * (time.perf_counter() - t)

    def moves(self, driver, *stats, rounds: int = ROUNDS) -> dict:
        """ms per move, wall and CPU (and the driver's ``stats`` after each), and of the
        follow-up update, over ``rounds`` trips round the orbit."""
        out = {"change": [], "cpu": [], "follow": [], **{k: [] for k in stats}}
        self.move(self.cameras[0])
        for c in self.cameras[1:] * rounds:
            out["change"].append(self.move(c, out["cpu"]))
            for k in stats:
                out[k].append(driver.stats[k])
            t = time.perf_counter()
            bpy.context.view_layer.update()
            out["follow"].append(1e3 * (time.perf_counter() - t))
        return out


def ms(values, q=50) -> float:
    return round(float(np.percentile(values, q)), 2)


def strokes_case(mods, rng, orbit) -> dict:
    art = sphere_curves(N_CURVES, rng)
    obj = mods["curves"].write_curves("bench result", art, np.eye(4))
    mods["store"].store_field(obj, ImportanceField(seed=0).to_dict())
    obj.dream3dvg.tau_alpha = 0.95  # every curve goes to the ray test (the expensive path)
    pts = mods["points"].write_points("bench gaussians", sphere_gaussians(N_GAUSSIANS, rng), np.eye(4))
    bpy.context.view_layer.update()
    t = time.perf_counter()
    obj.dream3dvg.occluder = pts  # builds the proxy's BVH, the samples, the field features
    build = 1e3 * (time.perf_counter() - t)
    writes0 = mods["driver"].stats["writes"]
    timed = orbit.moves(mods["driver"], "last_ms")
    hidden = np.mean([s.material_index for s in obj.data.splines])
    obj.dream3dvg.driver_enabled = False  # Blender's own cost of the same camera moves
    baseline = orbit.moves(mods["driver"], rounds=1)["change"]
    obj.dream3dvg.driver_enabled = True
    live = []
    for i in range(10):
        moved = VectorArt(art.points * (1.0 + 0.001 * i), "sketch")
        t = time.perf_counter()
        mods["curves"].write_curves("bench result", moved, np.eye(4))
        live.append(1e3 * (time.perf_counter() - t))
    out = {"camera_change_ms": ms(timed["change"]), "camera_change_p10_ms": ms(timed["change"], 10),
           "camera_change_p90_ms": ms(timed["change"], 90),
           "camera_change_cpu_ms": ms(timed["cpu"]),
           "handler_ms": ms(timed["last_ms"]), "blender_only_ms": ms(baseline),
           "followup_ms": ms(timed["follow"]), "cache_build_ms": round(build, 1),
           "live_write_ms": ms(live), "moves": len(timed["change"]),
           "moves_that_wrote": mods["driver"].stats["writes"] - writes0,
           "hidden_fraction_last": round(float(hidden), 3)}
    for o in (obj, pts):
        bpy.data.objects.remove(o)
    return out


def contours_case(mods, rng, orbit) -> dict:
    mesh = contour_mesh()
    obj = mods["curves"].write_curves("bench contours", sphere_curves(N_CURVES, rng), np.eye(4))
    mods["store"].store_field(obj, ImportanceField(seed=0).to_dict())
    obj.dream3dvg.tau_alpha = 0.95
    bpy.context.view_layer.update()
    t = time.perf_counter()
    obj.dream3dvg.occluder = mesh  # BVH, contour adjacency, samples, field features
    build = 1e3 * (time.perf_counter() - t)
    timed = orbit.moves(mods["driver"], "last_ms", "contour_ms")
    child = mods["contours"].contours_object(obj)
    paths = len(child.data.splines) if child is not None else 0
    obj.dream3dvg.driver_enabled = False
    lineart = add_lineart(bpy.context.scene, mesh)
    line_art_timed = orbit.moves(mods["driver"])
    line_art = line_art_timed["change"]
    ours = ms(timed["change"])
    contour = ms(timed["contour_ms"])
    return {"contours_camera_change_ms": ours, "contours_camera_change_p10_ms": ms(timed["change"], 10),
            "contours_camera_change_p90_ms": ms(timed["change"], 90),
            "contours_camera_change_cpu_ms": ms(timed["cpu"]), "contours_handler_ms": ms(timed["last_ms"]), "contour_update_ms": contour,
            "contour_update_p10_ms": ms(timed["contour_ms"], 10), "contour_update_p90_ms": ms(timed["contour_ms"], 90), "contour_paths_last": paths,
            "contour_cache_build_ms": round(build, 1), "contours_followup_ms": ms(timed["follow"]),
            "mesh_triangles": len(mesh.data.loop_triangles), "lineart_ms": ms(line_art),
            "lineart_p10_ms": ms(line_art, 10), "lineart_p90_ms": ms(line_art, 90), "lineart_cpu_ms": ms(line_art_timed["cpu"]), "lineart_strokes_last": lineart_strokes(lineart),
            "contour_update_over_lineart": round(contour / max(ms(line_art), 1e-9), 3),
            "contours_camera_change_over_lineart": round(ours / max(ms(line_art), 1e-9), 3)}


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
    from dev.extension_dev import fresh_addon

    load_before = os.getloadavg()
    with fresh_addon() as addon:
        mods = {m: sys.modules.get(f"{addon.__name__}.scene.{m}") or
                __import__(f"{addon.__name__}.scene.{m}", fromlist=["x"])
                for m in ("curves", "points", "store", "driver", "contours")}
        rng = np.random.default_rng(0)
        scene = bpy.context.scene
        orbit = Orbit(scene, 512)
        strokes = strokes_case(mods, rng, orbit)
        orbit = Orbit(scene, 256)
        contours = contours_case(mods, rng, orbit)
        tick = generate_ticks(addon)
        out = {"bench": "driver", "curves": N_CURVES, "gaussians": N_GAUSSIANS, **strokes,
               **contours, "target_ms": 10.0, "contours_target_ms": 20.0, "contour_target_ms": 15.0,
               "threads": torch.get_num_threads(), **tick,
               "load_avg": [round(x, 2) for x in load_before[:1] + os.getloadavg()[:1]]}
        print(json.dumps(out))


if __name__ == "__main__":
    main()
    from dev.bpy_exit import leave

    leave(0)
