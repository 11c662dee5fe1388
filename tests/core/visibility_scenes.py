"""Test scenes for visibility: a sphere, Suzanne (from Blender), and strokes on their surfaces.

Strokes are cubic Béziers whose samples lie on (or float up to a given height above) the
surface: on the sphere they are circular arcs (the standard 4/3 tan(theta/4) handles, which
stay within 3e-4 of the circle); on a mesh they follow a short walk over the surface and
are then lifted so that no sample dips beneath it.
"""
from __future__ import annotations

import math
import os
import subprocess
import sys

import numpy as np
import torch
import trimesh

from core.guidance.base import fit_unit_sphere
from core.vector.paths import VectorArt

_SUZANNE_SCRIPT = """
import sys, bpy, numpy as np
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.mesh.primitive_monkey_add()
me = bpy.context.active_object.data
me.calc_loop_triangles()
np.savez(sys.argv[1], vertices=np.array([v.co[:] for v in me.vertices]),
         faces=np.array([t.vertices[:] for t in me.loop_triangles]))
sys.path.insert(0, sys.argv[2])
from dev.bpy_exit import leave
leave(0)
"""


def suzanne(folder) -> trimesh.Trimesh:
    """Blender's Suzanne, triangulated by Blender, scaled into the unit sphere.

    bpy runs in a subprocess: importing it here would load Blender into the test process.
    """
    path = os.path.join(str(folder), "suzanne.npz")
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    subprocess.run([sys.executable, "-c", _SUZANNE_SCRIPT, path, root], check=True, capture_output=True,
                   timeout=120)
    data = np.load(path)
    centre, scale = fit_unit_sphere(data["vertices"])
    return trimesh.Trimesh((data["vertices"] - centre) / scale, data["faces"], process=True)


def sphere() -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=4, radius=1.0)


def arc_strokes(n: int, rng: np.random.Generator, float_max: float = 0.04, degrees=(20.0, 90.0),
                centres=None) -> VectorArt:
    """Arcs of great circles of the unit sphere, at radius 1 + U(0, float_max).

    ``centres (n, 3)`` fixes the arcs' mid points (else random on the sphere)."""
    ctrl = []
    for i in range(n):
        c = rng.normal(size=3) if centres is None else np.asarray(centres[i], float)
        c /= np.linalg.norm(c)
        t = rng.normal(size=3)
        t -= t.dot(c) * c
        t /= np.linalg.norm(t)
        theta = math.radians(rng.uniform(*degrees))
        radius = 1.0 + rng.uniform(0.0, float_max)
        ends = (-theta / 2, theta / 2)
        p = [radius * (math.cos(s) * c + math.sin(s) * t) for s in ends]
        tangent = [-math.sin(s) * c + math.cos(s) * t for s in ends]
        h = 4.0 / 3.0 * math.tan(theta / 4) * radius
        ctrl.append([p[0], p[0] + h * tangent[0], p[1] - h * tangent[1], p[1]])
    return VectorArt(torch.tensor(np.array(ctrl), dtype=torch.float32))


class _Surface:
    """Signed distance to a mesh: nearest of dense surface samples, then its face's plane."""

    def __init__(self, mesh: trimesh.Trimesh, n: int = 200_000, seed: int = 0):
        from scipy.spatial import cKDTree

        self.mesh = mesh
        self.points, self.face = trimesh.sample.sample_surface(mesh, n, seed=seed)
        self.tree = cKDTree(self.points)

    def project(self, pts: np.ndarray):
        _, i = self.tree.query(pts)
        face = self.face[i]
        normal = self.mesh.face_normals[face]
        signed = np.einsum("ij,ij->i", pts - self.mesh.triangles[face, 0], normal)
        return pts - signed[:, None] * normal, signed, normal


_T = np.array([0.0, 1 / 3, 2 / 3, 1.0])


def _bernstein(t: np.ndarray) -> np.ndarray:
    return np.stack([(1 - t) ** 3, 3 * (1 - t) ** 2 * t, 3 * (1 - t) * t ** 2, t ** 3], 1)


def surface_strokes(mesh: trimesh.Trimesh, n: int, rng: np.random.Generator, float_max: float = 0.04,
                    length=(0.15, 0.4), k: int = 32) -> VectorArt:
    """Cubics through 4 points of a walk over the surface, lifted along their mean normal so
    that the lowest of ``k`` samples sits U(0, float_max) above the surface (+1e-3)."""
    surface, ctrl_all = _Surface(mesh), []
    basis, dense = np.linalg.inv(_bernstein(_T)), _bernstein(np.linspace(0, 1, k))
    while len(ctrl_all) < n:
        start, face = trimesh.sample.sample_surface(mesh, 1, seed=int(rng.integers(1 << 31)))
        normal = mesh.face_normals[face[0]]
        step = rng.normal(size=3)
        step -= step.dot(normal) * normal
        step /= np.linalg.norm(step)
        size = rng.uniform(*length) / 3
        walk = [start[0]]
        for _ in range(3):
            nxt = surface.project(walk[-1][None] + size * step)[0][0]
            if np.linalg.norm(nxt - walk[-1]) > 1e-9:
                step = (nxt - walk[-1]) / np.linalg.norm(nxt - walk[-1])
            walk.append(nxt)
        ctrl = basis @ np.array(walk)
        _, signed, normals = surface.project(dense @ ctrl)
        lift = normals.mean(0)
        if np.linalg.norm(lift) < 0.5:  # folds over an edge: no common "up"
            continue
        lift /= np.linalg.norm(lift)
        height = rng.uniform(0.0, float_max)
        ctrl = ctrl + lift * (height - signed.min() + 1e-3)
        signed = surface.project(dense @ ctrl)[1]
        if signed.min() < 0.5 * height or signed.max() > height + 0.05:
            continue
        ctrl_all.append(ctrl)
    return VectorArt(torch.tensor(np.array(ctrl_all), dtype=torch.float32))
