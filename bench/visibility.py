"""Fast-path visibility for the Blender driver: one JSON line.

128 curves x 32 samples with an importance field, occluded by a proxy of 20k Gaussians made
from a sphere (``RayOccluder.from_gaussians``), and by the sphere mesh itself. Reports the
one-off build times and the per-camera-change time (median over an orbit of cameras).
Target: <= 15 ms per camera change on 2 cores. ``--threads N`` sets torch's threads (2).
"""
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402
import torch  # noqa: E402
import trimesh  # noqa: E402

from core.camera import orbit_camera  # noqa: E402
from core.gaussians import from_mesh  # noqa: E402
from core.vector.paths import random_init  # noqa: E402
from core.visibility import ImportanceField, RayOccluder, VisibilityEvaluator  # noqa: E402


def per_camera_ms(evaluator, cameras) -> float:
    evaluator(cameras[0])  # warm-up
    times = []
    for cam in cameras:
        t = time.perf_counter()
        evaluator(cam)
        times.append(time.perf_counter() - t)
    return 1000.0 * float(np.median(times))


def main():
    threads = int(sys.argv[sys.argv.index("--threads") + 1]) if "--threads" in sys.argv else 2
    torch.set_num_threads(threads)
    mesh = trimesh.creation.icosphere(subdivisions=4)
    art = random_init(128, generator=torch.Generator().manual_seed(0))
    field = ImportanceField(seed=0)
    cameras = [orbit_camera(3.5, az, 70.0, 0.55, 512, 512) for az in range(0, 360, 12)]

    t = time.perf_counter()
    gaussians = from_mesh(mesh, n=20000, generator=torch.Generator().manual_seed(0))
    t_gauss = time.perf_counter() - t
    t = time.perf_counter()
    proxy = RayOccluder.from_gaussians(gaussians)
    t_proxy = time.perf_counter() - t
    t = time.perf_counter()
    exact = RayOccluder(mesh)
    t_mesh = time.perf_counter() - t

    t = time.perf_counter()
    ev_proxy = VisibilityEvaluator(art, field, occluder=proxy)
    t_cache = time.perf_counter() - t
    ev_mesh = VisibilityEvaluator(art, field, occluder=exact)
    print(json.dumps({
        "bench": "visibility_fast_path", "curves": art.n_paths, "samples_per_curve": ev_proxy.k,
        "gaussians": gaussians.n, "proxy_triangles": int(len(proxy.mesh.faces)),
        "threads": torch.get_num_threads(),
        "per_camera_ms_gaussian_proxy": round(per_camera_ms(ev_proxy, cameras), 2),
        "per_camera_ms_mesh": round(per_camera_ms(ev_mesh, cameras), 2),
        "build_proxy_s": round(t_proxy, 3), "build_mesh_occluder_s": round(t_mesh, 3),
        "cache_samples_s": round(t_cache, 4), "from_mesh_s": round(t_gauss, 3),
        "target_ms": 15.0,
    }))


if __name__ == "__main__":
    main()
