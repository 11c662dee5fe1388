"""Bake Visibility over long ranges: one JSON line.

In bpy with the add-on enabled from this tree, a 48-stroke sketch over Suzanne (its
contour layer on) is baked over 50, 100, 400 and 1000 frames of a camera orbiting once
round it (keyed at the first and last frame of each range, so every frame has its own
view), each range on a fresh result. Per range: ``total_s`` (the whole bake, from the call
to the keys, materials and one contour object per frame written) and ``ms_per_frame``.
Issue 22 measured 1.2 / 2.2 / 21 / 90 s before (one contour object made and keyed during
the walk, so every later frame evaluated all of them); the target is a flat ms_per_frame.
``--pencil``: each result drawn as Grease Pencil first (Convert to Grease Pencil), so the
bake writes a keyframe per frame into its layers instead of an object per frame (issue 23:
1000 frames <= 60 s, one object); ``pencil_frames`` counts its Strokes layer's keyframes.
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

from core.camera import Camera  # noqa: E402
from core.vector.paths import VectorArt  # noqa: E402

RANGES = (50, 100, 400, 1000)


def strokes(n: int, rng) -> VectorArt:
    centre = rng.normal(size=(n, 3))
    centre /= np.linalg.norm(centre, axis=1, keepdims=True)
    tangent = np.cross(centre, rng.normal(size=(n, 3)))
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    pts = centre[:, None] + np.linspace(-0.2, 0.2, 4)[None, :, None] * tangent[:, None]
    return VectorArt(torch.as_tensor(1.02 * pts / np.linalg.norm(pts, axis=-1, keepdims=True),
                                     dtype=torch.float32), "sketch")


def keyed_orbit(cam, frames: int) -> None:
    """The camera round the origin once over ``frames`` (a key per frame: linear turns)."""
    cam.animation_data_clear()
    for frame in range(1, frames + 1):
        angle = 2 * np.pi * (frame - 1) / frames
        eye = 5.0 * np.array([np.cos(angle), np.sin(angle), 0.25])
        cam.matrix_world = Matrix(Camera.look_at(eye, (0, 0, 0), (0, 0, 1), 0.5, 64, 64).c2w.tolist())
        cam.keyframe_insert("location", frame=frame)
        cam.keyframe_insert("rotation_euler", frame=frame)


def main():
    pencil = "--pencil" in sys.argv[1:]
    torch.set_num_threads(2)
    from dev.extension_dev import fresh_addon

    load_before = os.getloadavg()
    with fresh_addon() as addon:
        curves = __import__(f"{addon.__name__}.scene.curves", fromlist=["x"])
        bake = __import__(f"{addon.__name__}.scene.bake", fromlist=["x"])
        convert = __import__(f"{addon.__name__}.operators.pencil", fromlist=["x"]).convert
        scene = bpy.context.scene
        scene.render.resolution_x = scene.render.resolution_y = 256
        cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
        scene.collection.objects.link(cam)
        scene.camera = cam
        bpy.ops.mesh.primitive_monkey_add(size=1.8)
        monkey = bpy.context.active_object
        rows = {}
        for frames in RANGES:
            obj = curves.write_curves(f"sketch {frames}", strokes(48, np.random.default_rng(0)), np.eye(4))
            obj.dream3dvg.occluder = monkey
            keyed_orbit(cam, frames)
            scene.frame_set(1)
            drawing = convert(bpy.context, obj) if pencil else None
            t0 = time.perf_counter()
            verdicts = bake.bake_visibility(bpy.context, obj, 1, frames, allow_many=True)
            total = time.perf_counter() - t0
            made = sum(1 for c in obj.children if c.dream3dvg.role == "BAKED_CONTOURS")
            rows[str(frames)] = {"total_s": round(total, 2), "ms_per_frame": round(1e3 * total / frames, 1),
                                 "contour_objects": made, "paths": int(verdicts.shape[1]),
                                 "objects": len(obj.children),
                                 **({"pencil_frames": len(drawing.data.layers["Strokes"].frames)} if pencil else {})}
            bake.clear_bake(obj)  # the next range is timed on a scene of its own
            for c in list(obj.children):
                bpy.data.objects.remove(c)
            bpy.data.objects.remove(obj)
        print(json.dumps({"bench": "bake", "pencil": pencil, "ranges": rows, "threads": torch.get_num_threads(),
                          "load_avg": [round(x, 2) for x in load_before[:1] + os.getloadavg()[:1]]}))


if __name__ == "__main__":
    main()
    from dev.bpy_exit import leave

    leave(0)
