"""Soak: one bpy session of a long use, and whether it leaks or breaks. One JSON line.

With the add-on enabled from this tree, three meshes (Suzanne, a torus, a cone) each get
sketches with the contour layer on, in ``GENERATIONS`` tiny generations round robin: every
third is cancelled midway (its last good state kept), and every fifth finished one is undone
with ``bpy.ops.ed.undo`` where the bpy module allows it (counted: ``undo_ok``). Then
``MOVES`` camera moves round the scene, a frame change every fifth, the file saved and
opened again twice on the way. Measured:

- ``rss_growth``: resident memory at the end over its value after warm-up (the generations
  and the first ``WARMUP`` moves), minus 1; the target is <= 0.05;
- ``handler_errors``: tracebacks Blender printed from any handler (stdout and stderr of the
  whole run are read back; target 0);
- ``agreement_min``: the lowest share, over the results, of curves whose material slot
  agrees with Blender's own ``scene.ray_cast`` (tests/blender/test_scene.py's oracle), after
  the last reload (target >= 0.95);
- the times of the generations and of a move (median / p90, ms).
"""
import json
import os
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
for path in (ROOT, os.path.join(ROOT, "tests", "blender")):
    sys.path.insert(0, path)

import bpy  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from mathutils import Matrix  # noqa: E402

from core.camera import Camera  # noqa: E402

GENERATIONS, MOVES, WARMUP = 30, 5000, 500
RELOADS = (2000, 4000)   # moves after which the file is saved and opened again
TINY = {"n_paths": 6, "steps": 6, "resolution": 32}
MESHES = ("Suzanne", "Torus", "Cone")


def rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20


def meshes() -> None:
    bpy.ops.mesh.primitive_monkey_add(size=1.6, location=(0.0, 0.0, 0.0))
    bpy.context.active_object.name = "Suzanne"
    bpy.ops.mesh.primitive_torus_add(location=(2.4, 0.0, 0.0), major_radius=0.8, minor_radius=0.25)
    bpy.context.active_object.name = "Torus"
    bpy.ops.mesh.primitive_cone_add(location=(-2.4, 0.0, 0.0), radius1=0.7, depth=1.6)
    bpy.context.active_object.name = "Cone"


def generation(gen, i: int) -> dict:
    """One tiny generation on the next mesh; every third cancelled midway."""
    settings = bpy.context.scene.dream3dvg
    settings.source, settings.style = "MESH", "sketch"
    settings.mesh_object = bpy.data.objects[MESHES[i % len(MESHES)]]
    for key, value in dict(TINY, seed=i).items():
        setattr(settings, key, value)
    cancel = i % 3 == 2
    t0 = time.perf_counter()
    job = gen.start_job(bpy.context, settings)
    while job.running:
        if cancel and job.step >= TINY["steps"] // 2:
            job.cancel.set()
        job.tick()
        time.sleep(0.01)
    return {"s": time.perf_counter() - t0, "state": job.state, "cancel": cancel}


def try_undo() -> bool:
    try:
        bpy.ops.ed.undo_push(message="soak")
        return bpy.ops.ed.undo() == {"FINISHED"}
    except RuntimeError:  # the bpy module may have no undo stack without a window
        return False


def move(scene, k: int) -> float:
    """Move the camera to the ``k``-th pose of a slow orbit (a frame change every fifth)."""
    angle = 2 * np.pi * k / 97.0
    eye = np.array([7.0 * np.cos(angle), 7.0 * np.sin(angle), 1.5 + np.sin(0.3 * k)])
    t0 = time.perf_counter()
    scene.camera.matrix_world = Matrix(Camera.look_at(eye, (0, 0, 0), (0, 0, 1), 0.5, 64, 64).c2w.tolist())
    bpy.context.view_layer.update()
    if k % 5 == 0:
        scene.frame_set(1 + k % 50)
    return time.perf_counter() - t0


def reload(path: str) -> None:
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path)


def agreement(scene) -> dict:
    """Per result: the share of curves whose slot agrees with Blender's ray casts."""
    from test_scene import oracle_slots, slots

    out = {}
    for obj in [o for o in scene.objects if o.type == "CURVE" and o.dream3dvg.is_result]:
        out[obj.name] = float(np.mean(oracle_slots(scene, obj) == slots(obj)))
    return out


def soak(addon) -> dict:
    gen = __import__(f"{addon.__name__}.operators.generate", fromlist=["x"])
    scene = bpy.context.scene
    scene.render.resolution_x = scene.render.resolution_y = 128
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    scene.collection.objects.link(cam)
    scene.camera = cam
    move(scene, 1)
    meshes()
    runs, undone = [], []
    for i in range(GENERATIONS):
        runs.append(generation(gen, i))
        if i % 5 == 4 and not runs[-1]["cancel"]:
            undone.append(try_undo())
    scene = bpy.context.scene  # an undo gives the scene anew
    times = []
    path = os.path.join(tempfile.mkdtemp(), "soak.blend")
    for k in range(MOVES):
        if k == WARMUP:
            warm = rss_mb()
        if k in RELOADS:
            reload(path)
            scene = bpy.context.scene
        times.append(move(scene, k))
    end = rss_mb()
    agree = agreement(scene)
    ms = 1e3 * np.array(times)
    states = [r["state"] for r in runs]
    return {"bench": "soak", "generations": GENERATIONS, "done": states.count("done"),
            "cancelled": states.count("cancelled"), "failed": states.count("failed"),
            "undo_tried": len(undone), "undo_ok": int(sum(undone)),
            "generation_s_median": round(float(np.median([r["s"] for r in runs])), 2),
            "moves": MOVES, "reloads": len(RELOADS), "move_ms_median": round(float(np.median(ms)), 1),
            "move_ms_p90": round(float(np.percentile(ms, 90)), 1),
            "rss_warm_mb": round(warm, 1), "rss_end_mb": round(end, 1),
            "rss_growth": round(end / warm - 1.0, 4), "rss_target": 0.05,
            "results": len(agree), "agreement_min": round(min(agree.values()), 3) if agree else None,
            "agreement_target": 0.95}


def main():
    torch.set_num_threads(2)
    from dev.extension_dev import DevExtension

    load_before = os.getloadavg()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    ext = DevExtension()
    log = tempfile.NamedTemporaryFile("w+", suffix=".log", delete=False)
    saved = os.dup(1), os.dup(2)
    try:
        addon = ext.enable()
        sys.stdout.flush()
        os.dup2(log.fileno(), 1)  # Blender prints handler tracebacks itself: read them back
        os.dup2(log.fileno(), 2)
        try:
            out = soak(addon)
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
        text = open(log.name, encoding="utf-8", errors="replace").read()
        out["handler_errors"] = text.count("Error in bpy.app.handlers") + text.count("Traceback")
        out["load_avg"] = [round(x, 2) for x in load_before[:1] + os.getloadavg()[:1]]
        print(json.dumps(out))
    finally:
        ext.close()
        os.unlink(log.name)


if __name__ == "__main__":
    main()
    from dev.bpy_exit import leave

    leave(0)
