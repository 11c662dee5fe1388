"""The view-dependent contour layer per camera change: one JSON line.

Mesh: Blender's Suzanne (``dev.meshes.suzanne``, needs the bpy module) Loop-subdivided
twice (15,480 faces) with an icosphere (subdivisions 4, 5,120 faces) in front of its left
cheek as an occluder: 20,600 faces, normalised into the unit sphere as a guidance does.
Cameras: 50 moves of an orbit (radius 3.5, polar 60-100 deg), 256 x 256 px, fov 0.55.

Reports the one-off build time, the per-camera time of ``ContourExtractor(mesh)(camera)``
(wall median and p90 ms, and the process's CPU median, which waits for no other process
on a shared machine; the 1-minute load average says how shared it was), the fit error (largest distance of fitted curve points to their
polylines, px), and the agreement with the exact ray-cast contour pixels
(``silhouette_lines`` of a ray cast): the share of fitted points (inside the image)
within 1 px of those pixels' squares, the largest such distance, and the recall (share
of those pixels whose centre lies within 1.5 px of a fitted curve), over every 5th view.
``--threads N`` sets torch's threads, which the ray casts use (default 2).
Target: median <= 15 ms on 2 cores (Blender's Line Art ~20 ms).
"""
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402
import torch  # noqa: E402
import trimesh  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

from core.camera import orbit_camera  # noqa: E402
from core.guidance.base import fit_unit_sphere  # noqa: E402
from core.guidance.lines import silhouette_lines  # noqa: E402
from core.guidance.raycast import raycast  # noqa: E402
from core.visibility.contours import ContourExtractor, sample_cubics  # noqa: E402
from dev.meshes import suzanne  # noqa: E402


def scene_mesh() -> trimesh.Trimesh:
    monkey = suzanne().subdivide_loop(2)
    ball = trimesh.creation.icosphere(4, radius=0.35)
    ball.apply_translation([0.6, -1.2, -0.1])  # in front of Suzanne's cheek (she faces -Y)
    mesh = trimesh.util.concatenate([monkey, ball])
    centre, scale = fit_unit_sphere(mesh.vertices)
    mesh.apply_translation(-centre)
    mesh.apply_scale(1.0 / scale)
    return mesh


def distance_to_polyline(points, polyline, closed):
    """Distance of each of ``points (n, 2)`` to the polyline's segments."""
    line = np.vstack([polyline, polyline[:1]]) if closed else polyline
    a, ab = line[:-1], np.diff(line, axis=0)
    t = np.clip(np.einsum("nsk,sk->ns", points[:, None] - a, ab) / np.maximum((ab * ab).sum(1), 1e-18), 0, 1)
    return np.linalg.norm(points[:, None] - (a + t[..., None] * ab), axis=-1).min(1)


def distance_to_pixels(points, pixels):
    """Distance of each of ``points (n, 2)`` to the nearest of the pixel squares whose
    ``(row, col)`` are ``pixels`` (0 inside one)."""
    centres = pixels[:, ::-1] + 0.5
    near = cKDTree(centres).query(points, k=min(8, len(centres)))[1].reshape(len(points), -1)
    gap = np.maximum(np.abs(points[:, None] - centres[near]) - 0.5, 0.0)
    return np.linalg.norm(gap, axis=-1).min(1)


def quality(extractor, camera):
    """(fit error px, fitted points within 1 px of exact pixels, largest distance, recall)."""
    polylines = extractor.polylines(camera)
    curves = extractor.fit(polylines)
    fit_error = max((distance_to_polyline(sample_cubics(c, 32).reshape(-1, 2), p, closed).max()
                     for c, (p, closed) in zip(curves, polylines)), default=0.0)
    exact = silhouette_lines(raycast(extractor.caster, camera), camera.eye, caster=extractor.caster)
    pixels = np.argwhere(exact)
    pts = np.concatenate([sample_cubics(c, 32).reshape(-1, 2) for c in curves])
    inside = np.all((pts >= 0) & (pts <= [camera.width, camera.height]), axis=1)
    dist = distance_to_pixels(pts[inside], pixels)
    recall = float(np.mean(cKDTree(pts).query(pixels[:, ::-1] + 0.5)[0] <= 1.5))
    return fit_error, float(np.mean(dist <= 1.0)), float(dist.max()), recall


def main():
    threads = int(sys.argv[sys.argv.index("--threads") + 1]) if "--threads" in sys.argv else 2
    torch.set_num_threads(threads)
    mesh = scene_mesh()
    t = time.perf_counter()
    extractor = ContourExtractor(mesh)
    build_ms = 1000.0 * (time.perf_counter() - t)
    cameras = [orbit_camera(3.5, 7.2 * i, 80.0 + 20.0 * np.sin(0.4 * i), 0.55, 256, 256)
               for i in range(50)]
    extractor(cameras[0])  # warm-up
    load = os.getloadavg()[0]
    times, cpu, paths = [], [], []
    for cam in cameras:
        t, c = time.perf_counter(), time.process_time()
        paths.append(len(extractor(cam)))
        times.append(1000.0 * (time.perf_counter() - t))
        cpu.append(1000.0 * (time.process_time() - c))
    checks = [quality(extractor, cam) for cam in cameras[::5]]
    fit_error, within, farthest, recall = zip(*checks)
    print(json.dumps({
        "bench": "contours", "mesh": "suzanne_loop2+icosphere4", "faces": int(len(mesh.faces)),
        "resolution": 256, "cameras": len(cameras), "threads": torch.get_num_threads(),
        "build_ms": round(build_ms, 1), "median_ms": round(float(np.median(times)), 2),
        "p90_ms": round(float(np.percentile(times, 90)), 2),
        "cpu_median_ms": round(float(np.median(cpu)), 2), "load_avg_1min": round(load, 2),
        "paths_median": int(np.median(paths)),
        "fit_error_max_px": round(float(max(fit_error)), 3),
        "within_1px_min": round(float(min(within)), 4), "farthest_px_max": round(float(max(farthest)), 2),
        "recall_1p5px_min": round(float(min(recall)), 4), "quality_views": len(checks),
    }))


if __name__ == "__main__":
    main()
