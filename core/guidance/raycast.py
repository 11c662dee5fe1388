"""Exact ray casting of a triangle mesh: per-pixel G-buffers and per-point visibility.

Rays go through embree (the ``embreex`` bindings trimesh uses), which only says which
triangle a ray hits first; the hit distance is then recomputed in float64 against that
triangle's plane, so depth is exact to double precision rather than embree's float32.

Conventions: one ray per pixel centre (x + 0.5, y + 0.5), pixels x right and y down, as in
``core.camera``. ``depth`` is the distance along the camera's viewing axis (not along the
ray), positive in front; misses have depth 0 and face index -1.

``MeshCaster`` holds one mesh's embree scene; ``raycast`` and ``point_visibility`` take it
or a ``trimesh.Trimesh`` (whose caster is cached by the mesh's content hash). Rays are
cast in chunks on ``torch.get_num_threads()`` threads (embreex releases the GIL).

Casters are rebuilt while the user watches (a guidance deformed every frame, an edited scene
mesh), so building one is kept cheap: embreex copies the index buffer into embree element by
element through Python indexing, where every ``faces[i]`` of an ndarray makes a view (~45 ms
for 20k faces) and the row of an object array of tuples does not (~5 ms); the tuples are
made once per topology (a deforming mesh keeps its faces) and kept for the last few seen.
"""
from __future__ import annotations

import hashlib
import os
import threading
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import torch
import trimesh
from scipy import sparse

from ..camera import Camera

try:  # embree through embreex is a requirement; without it trimesh's own caster still works
    from embreex import rtcore_scene
    from embreex.mesh_construction import TriangleMesh
except ImportError:  # pragma: no cover
    rtcore_scene = None

__all__ = ["Hits", "MeshCaster", "caster_for", "raycast", "camera_rays", "point_visibility",
           "check_mesh", "corner_normals"]


@dataclass(frozen=True)
class Hits:
    """G-buffers of one camera, all ``(H, W[, 3])`` numpy arrays in the mesh's frame.

    ``depth`` float64 viewing-axis depth (0 on a miss), ``points`` float64 hit points (0 on a
    miss), ``normal`` float64 unit normals as stored in the mesh (outward for a consistently
    wound mesh; face normals, or smoothed ones when cast with ``smooth_angle``;
    0 on a miss), ``face`` int64 triangle index (-1 on a miss), ``mask`` bool hits,
    ``rays`` float64 world ray directions scaled so that ``eye + depth * rays`` is the hit.
    """

    depth: np.ndarray
    points: np.ndarray
    normal: np.ndarray
    face: np.ndarray
    mask: np.ndarray
    rays: np.ndarray


def check_mesh(mesh) -> trimesh.Trimesh:
    """The mesh itself when it can be ray cast, else a ValueError naming what is wrong."""
    if not isinstance(mesh, trimesh.Trimesh):
        raise ValueError(f"expected a trimesh.Trimesh, got {type(mesh).__name__}")
    if len(mesh.vertices) == 0:
        raise ValueError("the mesh has no vertices")
    if len(mesh.faces) == 0:
        raise ValueError("the mesh has no faces")
    if not np.all(np.isfinite(mesh.vertices)):
        raise ValueError("the mesh has NaN or Inf vertex coordinates")
    # The first faces nearly always have area: summing every face's is then not needed.
    first = np.asarray(mesh.faces)[:_AREA_PROBE]
    if np.any(trimesh.triangles.area(triangles=np.asarray(mesh.vertices)[first]) > 0):
        return mesh
    if not np.any(mesh.area_faces > 0):
        raise ValueError("every face of the mesh has zero area")
    return mesh


_AREA_PROBE = 1024
_ROWS: "OrderedDict[tuple, np.ndarray]" = OrderedDict()  # faces digest -> tuples
_ROWS_LOCK = threading.Lock()  # the trainer's worker and Blender's main thread may both build


def _face_rows(faces: np.ndarray) -> np.ndarray:
    """``faces (F, 3)`` as an object array of F int tuples (what embreex copies fast),
    cached by content for the last 4 topologies."""
    flat = np.ascontiguousarray(faces, dtype=np.int32)
    key = (flat.shape, hashlib.blake2b(flat.tobytes(), digest_size=16).digest())
    with _ROWS_LOCK:
        rows = _ROWS.pop(key, None)
    if rows is None:
        rows = np.fromiter(map(tuple, flat.tolist()), dtype=object, count=len(flat))
    with _ROWS_LOCK:
        _ROWS[key] = rows
        while len(_ROWS) > 4:
            _ROWS.popitem(last=False)
    return rows


def camera_rays(camera: Camera) -> np.ndarray:
    """World directions ``(H, W, 3)`` through the pixel centres, with unit viewing-axis depth.

    ``eye + s * ray`` lies at camera depth ``s``, so a ray parameter is a depth directly.
    """
    f = camera.focal
    grid = np.ones((camera.height, camera.width, 3))
    grid[..., 0] = (np.arange(camera.width) + 0.5 - 0.5 * camera.width) / f
    grid[..., 1] = ((np.arange(camera.height) + 0.5 - 0.5 * camera.height) / f)[:, None]
    # OpenCV camera frame (x right, y down, z forward) to world: Blender's c2w with y, z flipped.
    rot = camera.c2w[:3, :3] * np.array([1.0, -1.0, -1.0])
    return grid @ rot.T


class MeshCaster:
    """An embree scene of one mesh, answering first-hit queries with float64 distances.

    Embree works in float32, so the scene holds the mesh centred on its bounding box and
    scaled to unit size; only the hit triangle's index is taken from embree.
    """

    def __init__(self, mesh: trimesh.Trimesh):
        check_mesh(mesh)
        self.mesh = mesh
        vertices = np.asarray(mesh.vertices, dtype=np.float64)
        faces = np.asarray(mesh.faces, dtype=np.int64)
        self._v0 = vertices[faces[:, 0]]
        self.face_normals = np.asarray(mesh.face_normals, dtype=np.float64)
        self._plane = np.einsum("ij,ij->i", self._v0, self.face_normals)  # n . v0 per face
        lo, hi = vertices.min(0), vertices.max(0)
        self._origin = 0.5 * (lo + hi)
        self._scale = 1.0 / max(float((hi - lo).max()), 1e-300)
        self._corners = {}
        self._scene = None
        if rtcore_scene is not None:
            self._scene = rtcore_scene.EmbreeScene()
            TriangleMesh(scene=self._scene,
                         vertices=((vertices - self._origin) * self._scale).astype(np.float32),
                         indices=_face_rows(faces))

    def connected(self, face_a: np.ndarray, face_b: np.ndarray, eye) -> np.ndarray:
        """Bool per pair of hit faces: is the surface between them continuous on screen?

        True for one face, for two faces sharing an edge (front-facing neighbours across an
        edge project to its two sides, so neither hides the other), and for two faces
        sharing a vertex whose faces all face the eye. A vertex with a back-facing face is
        where the surface can fold behind itself: there the pixels may straddle an
        occluding contour, so those pairs are left to the depth test.
        """
        faces = np.asarray(self.mesh.faces)
        va, vb = faces[face_a], faces[face_b]
        shared = (va[:, :, None] == vb[:, None, :]).any(2)  # (n, 3): corners of a in b
        away = (self._plane - self.face_normals @ np.asarray(eye, dtype=np.float64)) > 0
        folds = np.bincount(faces[away].ravel(), minlength=len(self.mesh.vertices)) > 0
        return ((face_a == face_b) | (shared.sum(1) >= 2)
                | (shared & ~folds[va]).any(1))

    def corner_normals(self, smooth_angle: float) -> np.ndarray:
        """``corner_normals`` of the mesh, computed once per angle."""
        key = float(smooth_angle)
        if key not in self._corners:
            self._corners[key] = corner_normals(self.mesh, key)
        return self._corners[key]

    def _first_faces(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """``origins`` (3,) or (N, 3), ``directions`` (N, 3) float64 -> first face (N,) int64."""
        if self._scene is None:  # no embreex: trimesh's (much slower) pure-numpy caster
            return np.asarray(self.mesh.ray.intersects_first(
                np.broadcast_to(origins, directions.shape), directions), dtype=np.int64)
        o = ((origins - self._origin) * self._scale).astype(np.float32)
        o = np.ascontiguousarray(np.broadcast_to(o, directions.shape))
        # Embree needs no unit directions: the first triangle hit does not depend on length.
        d = np.ascontiguousarray(directions, dtype=np.float32)
        n = len(d)
        # embreex releases the GIL, so chunks run in parallel on the threads torch may use.
        workers = min(max(1, torch.get_num_threads()), -(-n // _CHUNK))
        if workers <= 1:
            return self._scene.run(o, d).astype(np.int64)
        bounds = np.linspace(0, n, workers + 1).astype(int)
        parts = _pool().map(lambda i: self._scene.run(o[bounds[i]:bounds[i + 1]],
                                                      d[bounds[i]:bounds[i + 1]]), range(workers))
        return np.concatenate(list(parts)).astype(np.int64)

    def occluded(self, origin, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Bool ``(N,)``: does the surface cross the segment from ``origin (3,)`` to each of
        ``points (N, 3)`` closer than the point's distance minus ``margin``?

        Embree's occlusion query (any hit within the segment, which stops at the first one
        found) is ~2.5x faster than a first-hit query; its float32 error on the distance
        (~1e-7 of the mesh size) is far below the margins used here."""
        origin = np.asarray(origin, dtype=np.float64).reshape(3)
        offset = np.asarray(points, dtype=np.float64).reshape(-1, 3) - origin
        dist = np.linalg.norm(offset, axis=1)
        dirs = offset / np.maximum(dist, 1e-300)[:, None]
        if self._scene is None:
            face, t = self.first_hits(origin, dirs)
            return (face >= 0) & (t > 0) & (t < dist - margin)
        o = ((origin - self._origin) * self._scale).astype(np.float32)
        far = ((dist - margin) * self._scale).astype(np.float32)  # <= 0: nothing in between
        # The scene's unit-size frame keeps distances in scale; -1 means no hit in range.
        hit = self._scene.run(np.ascontiguousarray(np.broadcast_to(o, offset.shape)),
                              np.ascontiguousarray(dirs, dtype=np.float32), dists=far,
                              query="OCCLUDED")
        return (np.asarray(hit) != -1) & (far > 0)

    def first_hits(self, origins, directions: np.ndarray):
        """Face index ``(N,)`` (-1 = miss) and ray parameter ``t (N,)`` in units of ``directions``.

        ``origins`` is one point ``(3,)`` shared by all rays or ``(N, 3)``; ``t`` is 0 on a miss.
        """
        directions = np.asarray(directions, dtype=np.float64)
        origins = np.asarray(origins, dtype=np.float64)
        face = self._first_faces(origins, directions)
        safe = np.maximum(face, 0)
        normal = self.face_normals[safe]
        # Exact parameter on the hit triangle's plane, in float64: t = n.(v0 - o) / n.d.
        if origins.ndim == 1:  # one eye: the numerator is per face
            numer = (self._plane - self.face_normals @ origins)[safe]
        else:
            numer = np.einsum("ij,ij->i", self._v0[safe] - origins, normal)
        denom = np.einsum("ij,ij->i", directions, normal)
        # A ray parallel to its reported triangle (an embree edge case) counts as a miss.
        face[np.abs(denom) < 1e-300] = -1
        hit = face >= 0
        t = np.where(hit, numer / np.where(hit, denom, 1.0), 0.0)
        return face, t


_CHUNK = 16384
_POOL = None
_CASTERS: "OrderedDict[int, MeshCaster]" = OrderedDict()
_CASTERS_LOCK = threading.Lock()


def _pool() -> ThreadPoolExecutor:
    global _POOL
    if _POOL is None:
        _POOL = ThreadPoolExecutor(max_workers=max(2, os.cpu_count() or 1))
    return _POOL


def caster_for(mesh) -> MeshCaster:
    """A cached ``MeshCaster`` for ``mesh`` (keyed by trimesh's content hash, last 4 kept)."""
    if isinstance(mesh, MeshCaster):
        return mesh
    check_mesh(mesh)
    key = hash(mesh)
    with _CASTERS_LOCK:  # the trainer's worker and Blender's main thread may both ask
        caster = _CASTERS.pop(key, None)
    if caster is None:
        caster = MeshCaster(mesh)
    with _CASTERS_LOCK:
        _CASTERS[key] = caster
        while len(_CASTERS) > 4:
            _CASTERS.popitem(last=False)
    return caster


def corner_normals(mesh: trimesh.Trimesh, smooth_angle: float) -> np.ndarray:
    """(F, 3, 3) normal at each face corner, smoothed across edges flatter than an angle.

    A corner's normal is the area-weighted mean of the normals of the faces around its
    vertex that turn at most ``smooth_angle`` degrees from the face itself (Blender's auto
    smooth): curved surfaces shade smoothly while hard edges stay hard.
    """
    faces = np.asarray(mesh.faces, dtype=np.int64)
    normals = np.asarray(mesh.face_normals, dtype=np.float64)
    weighted = normals * np.asarray(mesh.area_faces)[:, None]
    n_faces, n_verts = len(faces), len(mesh.vertices)
    corner_face = np.repeat(np.arange(n_faces), 3)
    # (corner, face) pairs sharing the corner's vertex, as a sparse product: sum of degree^2.
    corners = np.arange(3 * n_faces)
    corner_vertex = sparse.csr_matrix((np.ones(3 * n_faces), (corners, faces.ravel())),
                                      shape=(3 * n_faces, n_verts))
    vertex_face = sparse.csr_matrix((np.ones(3 * n_faces), (faces.ravel(), corner_face)),
                                    shape=(n_verts, n_faces))
    pairs = (corner_vertex @ vertex_face).tocoo()
    corner, other = pairs.row, pairs.col
    cos = np.einsum("ik,ik->i", normals[corner_face[corner]], normals[other])
    keep = cos >= np.cos(np.radians(smooth_angle)) - 1e-9
    out = np.zeros((3 * n_faces, 3))
    np.add.at(out, corner[keep], weighted[other[keep]])
    out = out.reshape(n_faces, 3, 3)
    length = np.linalg.norm(out, axis=-1, keepdims=True)
    return np.where(length > 0, out / np.maximum(length, 1e-300), normals[:, None, :])


def _interpolate_corners(mesh: trimesh.Trimesh, corners: np.ndarray, face: np.ndarray,
                         points: np.ndarray) -> np.ndarray:
    bary = trimesh.triangles.points_to_barycentric(mesh.triangles[face], points)
    n = np.einsum("ij,ijk->ik", bary, corners[face])
    return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)


def raycast(mesh, camera: Camera, smooth_angle: float | None = None) -> Hits:
    """Cast one ray per pixel centre of ``camera`` into ``mesh`` (see ``Hits``).

    ``mesh`` is a ``trimesh.Trimesh`` or a ``MeshCaster`` (reuse one for many casts).
    ``smooth_angle`` (degrees) interpolates normals smoothed across edges flatter than it
    (see ``corner_normals``; 180 = plain vertex normals) instead of using face normals.
    """
    caster = caster_for(mesh)
    h, w = camera.height, camera.width
    rays = camera_rays(camera)
    flat = rays.reshape(-1, 3)
    face, depth = caster.first_hits(camera.eye, flat)
    # Embree reports no hits behind a ray's origin; the guard keeps rounding from doing so.
    face[depth <= 0] = -1
    mask = face >= 0
    depth = np.where(mask, depth, 0.0)
    points = (camera.eye + depth[:, None] * flat) * mask[:, None]
    if smooth_angle is not None:
        normal = np.zeros_like(flat)
        if mask.any():
            normal[mask] = _interpolate_corners(caster.mesh, caster.corner_normals(smooth_angle),
                                                face[mask], points[mask])
    else:
        normal = caster.face_normals[np.maximum(face, 0)] * mask[:, None]
    return Hits(depth=depth.reshape(h, w), points=points.reshape(h, w, 3),
                normal=normal.reshape(h, w, 3), face=face.reshape(h, w),
                mask=mask.reshape(h, w), rays=rays)


def point_visibility(mesh, points, eye, eps: float = 1e-3) -> np.ndarray:
    """Exact visibility ``(N,)`` bool of ``points (N, 3)`` from ``eye (3,)``.

    A ray goes from the eye towards each point; the point is visible when the ray meets no
    surface before it: first-hit distance >= (1 - eps) * point distance (or no hit at all).
    The relative tolerance ``eps`` makes points lying on the surface (whose first hit is
    themselves) visible despite rounding, and lets points float up to ``eps`` of their
    distance beneath the surface. Points at the eye are visible.
    """
    caster = caster_for(mesh)
    pts = np.asarray(points, dtype=np.float64)
    eye = np.asarray(eye, dtype=np.float64).reshape(-1)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
    if eye.shape != (3,):
        raise ValueError(f"eye must have shape (3,), got {eye.shape}")
    if not (np.all(np.isfinite(pts)) and np.all(np.isfinite(eye))):
        raise ValueError("points or eye contain NaN or Inf")
    if not (0.0 <= eps < 1.0):
        raise ValueError(f"eps must be in [0, 1), got {eps}")
    visible = np.ones(len(pts), dtype=bool)
    offset = pts - eye
    dist = np.linalg.norm(offset, axis=1)
    far = dist > 1e-12 * max(1.0, float(np.abs(eye).max()))
    if not far.any():
        return visible
    # Rays scaled to reach the point at t = 1, so the hit parameter is a fraction of dist.
    face, t = caster.first_hits(eye, offset[far])
    blocked = (face >= 0) & (t > 0) & (t < 1.0 - eps)
    visible[np.flatnonzero(far)[blocked]] = False
    return visible
