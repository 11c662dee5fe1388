"""The meshes the command-line tools and benchmarks share: Suzanne (made with Blender's own
operator through the bpy module), Spot, a torus knot and a chair."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import trimesh

from core.meshfile import load_mesh_file

ROOT = Path(__file__).resolve().parents[1]


def suzanne() -> trimesh.Trimesh:
    """Blender's monkey, triangulated, in Blender's frame (Z up, facing -Y)."""
    import bpy
    import bmesh  # importable only once bpy is

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.mesh.primitive_monkey_add()
    obj = bpy.context.active_object
    bm = bmesh.new()
    bm.from_mesh(obj.data)
    bmesh.ops.triangulate(bm, faces=bm.faces[:])
    verts = np.array([v.co[:] for v in bm.verts], dtype=np.float64)
    faces = np.array([[v.index for v in f.verts] for f in bm.faces], dtype=np.int64)
    bm.free()
    return trimesh.Trimesh(verts, faces, process=True)


def load_mesh(path: str | None, up: str = "Z") -> trimesh.Trimesh:
    return suzanne() if path is None else load_mesh_file(path, up)


SPOT = ROOT.parent / "shared" / "meshes" / "spot.obj"


def spot() -> trimesh.Trimesh:
    """Keenan Crane's Spot, turned from Y up to Z up (+90 degrees about X)."""
    mesh = trimesh.load(SPOT, force="mesh")
    mesh.apply_transform(trimesh.transformations.rotation_matrix(math.pi / 2, [1.0, 0.0, 0.0]))
    return mesh


def torus_knot(p: int = 2, q: int = 3, tube: float = 0.35, n_along: int = 384, n_around: int = 16) -> trimesh.Trimesh:
    """A tube of radius ``tube`` along the (p, q) torus knot on the torus of radii 2 and 1,
    the torus's axis along Y."""
    phi = np.linspace(0.0, 2 * np.pi, n_along, endpoint=False)
    centre = np.stack([(2 + np.cos(q * phi)) * np.cos(p * phi), (2 + np.cos(q * phi)) * np.sin(p * phi),
                       -np.sin(q * phi)], axis=1)
    tangent = np.roll(centre, -1, axis=0) - np.roll(centre, 1, axis=0)
    # Frames from the position (never along the tangent on this knot): periodic, no seam.
    binormal = np.cross(tangent, centre)
    binormal /= np.linalg.norm(binormal, axis=1, keepdims=True)
    normal = np.cross(binormal, tangent / np.linalg.norm(tangent, axis=1, keepdims=True))
    theta = np.linspace(0.0, 2 * np.pi, n_around, endpoint=False)
    ring = np.cos(theta)[None, :, None] * normal[:, None] + np.sin(theta)[None, :, None] * binormal[:, None]
    vertices = (centre[:, None] + tube * ring).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n_along), np.arange(n_around), indexing="ij")
    a, b = i * n_around + j, ((i + 1) % n_along) * n_around + j
    c, d = ((i + 1) % n_along) * n_around + (j + 1) % n_around, i * n_around + (j + 1) % n_around
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    mesh = trimesh.Trimesh(vertices, faces, process=True)
    mesh.fix_normals()
    # Its axis along Y: the ring of test views sees it face-on, edge-on and between.
    return mesh.apply_transform(trimesh.transformations.rotation_matrix(math.pi / 2, [1.0, 0.0, 0.0]))


def chair() -> trimesh.Trimesh:
    """A seat, a back (on +Y) and four legs: overlapping boxes, concatenated."""
    boxes = [((1.0, 1.0, 0.1), (0.0, 0.0, 0.0)), ((1.0, 0.1, 1.0), (0.0, 0.45, 0.55))]
    boxes += [((0.1, 0.1, 0.9), (x, y, -0.5)) for x in (-0.45, 0.45) for y in (-0.45, 0.45)]
    return trimesh.util.concatenate([
        trimesh.creation.box(extents=size, transform=trimesh.transformations.translation_matrix(at))
        for size, at in boxes])
