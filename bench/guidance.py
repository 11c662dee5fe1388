"""Mesh guidance costs: exact ray casting (256^2, 512^2), point visibility, targets.

Prints one JSON line. Times are the best of ``REPEAT`` runs in milliseconds.
"""
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402
import torch  # noqa: E402
import trimesh  # noqa: E402

from core.camera import orbit_camera, test_views  # noqa: E402
from core.guidance import MeshCaster, MeshGuidance, point_visibility, raycast  # noqa: E402

REPEAT = 5


def best_ms(fn, repeat=REPEAT):
    fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return round(1e3 * min(times), 2)


def main():
    torch.set_num_threads(2)
    mesh = trimesh.creation.icosphere(subdivisions=5)  # 20480 faces
    caster = MeshCaster(mesh)
    out = {"bench": "guidance", "faces": len(mesh.faces), "threads": torch.get_num_threads()}
    for res in (256, 512):
        cam = orbit_camera(3.5, 30.0, 70.0, 0.55, res, res)
        out[f"raycast_{res}_ms"] = best_ms(lambda: raycast(caster, cam))
    points, _ = trimesh.sample.sample_surface(mesh, 100_000, seed=0)
    eye = orbit_camera(3.5, 30.0, 70.0).eye
    out["point_visibility_100k_ms"] = best_ms(lambda: point_visibility(caster, points, eye))
    views = test_views(256, 256)[:4]
    for style in ("sketch", "icon"):
        cold = MeshGuidance(mesh, style=style, cache_size=0)
        out[f"{style}_targets_4x256_ms"] = best_ms(lambda: cold.targets(views, 0.5), repeat=2)
        warm = MeshGuidance(mesh, style=style)
        out[f"{style}_targets_4x256_cached_ms"] = best_ms(lambda: warm.targets(views, 0.5),
                                                          repeat=2)
    big = orbit_camera(3.5, 30.0, 70.0, 0.55, 512, 512)
    out["hit_fraction_512"] = float(np.mean(raycast(caster, big).mask))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
