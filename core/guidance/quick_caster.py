"""``MeshCaster``s built several times faster, for meshes rebuilt while the user watches
(a guidance deformed every frame, an edited scene mesh).

embreex's ``TriangleMesh`` copies the index buffer into embree element by element through
Python indexing: on an ndarray every ``faces[i]`` makes a view, ~45 ms for 20k faces on
this machine, while on an object array of tuples the same loop takes ~5 ms. So the faces
go in as tuples, made once per topology (a deforming mesh keeps its faces) and kept for
the last few topologies seen. The caster answers exactly as ``MeshCaster(mesh)`` does:
the same vertices and triangles reach embree, and every other field is computed the same.

``check_quickly`` is ``check_mesh`` with the area test stopping at the first faces that
have some (a mesh checked once per geometry need not sum every face's area).
"""
from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict

import numpy as np
import trimesh

from .raycast import MeshCaster, check_mesh, rtcore_scene

__all__ = ["quick_caster", "check_quickly"]

_ROWS: "OrderedDict[tuple, np.ndarray]" = OrderedDict()  # faces digest -> tuples
_KEEP = 4
_LOCK = threading.Lock()  # the trainer's worker and Blender's main thread may both build


def _rows(faces: np.ndarray) -> np.ndarray:
    """``faces (F, 3)`` as an object array of F int tuples, cached by content."""
    flat = np.ascontiguousarray(faces, dtype=np.int32)
    key = (flat.shape, hashlib.blake2b(flat.tobytes(), digest_size=16).digest())
    with _LOCK:
        rows = _ROWS.pop(key, None)
    if rows is None:
        rows = np.fromiter(map(tuple, flat.tolist()), dtype=object, count=len(flat))
    with _LOCK:
        _ROWS[key] = rows
        while len(_ROWS) > _KEEP:
            _ROWS.popitem(last=False)
    return rows


def check_quickly(mesh, chunk: int = 1024):
    """``check_mesh(mesh)`` (the same errors), its area test stopping at the first chunk
    of faces with some area (the rest is computed only when that chunk has none)."""
    if len(mesh.vertices) == 0 or len(mesh.faces) == 0 or not np.all(np.isfinite(mesh.vertices)):
        return check_mesh(mesh)
    vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    if np.any(trimesh.triangles.area(triangles=vertices[faces[:chunk]]) > 0):
        return mesh
    return check_mesh(mesh)


class _QuickCaster(MeshCaster):
    def __init__(self, mesh):  # MeshCaster.__init__ but for the index buffer's type
        check_quickly(mesh)
        vertices = np.asarray(mesh.vertices, dtype=np.float64)
        faces = np.asarray(mesh.faces, dtype=np.int64)
        self.mesh, self._corners = mesh, {}
        self.face_normals = np.asarray(mesh.face_normals, dtype=np.float64)
        self._v0 = vertices[faces[:, 0]]
        self._plane = np.einsum("ij,ij->i", self._v0, self.face_normals)
        lo, hi = vertices.min(0), vertices.max(0)
        self._origin, self._scale = 0.5 * (lo + hi), 1.0 / max(float((hi - lo).max()), 1e-300)
        from embreex.mesh_construction import TriangleMesh  # there: rtcore_scene imported

        self._scene = rtcore_scene.EmbreeScene()
        TriangleMesh(scene=self._scene, indices=_rows(faces),
                     vertices=((vertices - self._origin) * self._scale).astype(np.float32))


def quick_caster(mesh) -> MeshCaster:
    """A ``MeshCaster`` of the ``trimesh.Trimesh`` ``mesh`` (the same checks and answers),
    built in a fraction of the time when embree is there."""
    if rtcore_scene is None:  # trimesh's own caster: nothing to speed up
        return MeshCaster(mesh)
    return _QuickCaster(mesh)
