"""``quick_caster`` against trimesh's own pure-python ray intersector and ``MeshCaster``.

The first face each ray hits comes from ``trimesh.ray.ray_triangle`` (no embree) on a
deformed mesh; the quick caster must name the same faces (off rays that graze an edge,
where float32 embree may rightly pick the neighbour), give exactly ``MeshCaster``'s answers
(the same triangles reach embree), reuse its tuples for a mesh of the same faces, and
refuse what ``check_mesh`` refuses with the same message.
"""
import numpy as np
import pytest
import trimesh
from trimesh.ray.ray_triangle import ray_triangle_id

from core import quick_caster as qc
from core.guidance.raycast import MeshCaster, check_mesh


def bent_sphere(k):
    base = trimesh.creation.icosphere(subdivisions=3)
    v = base.vertices * [1.0, 0.7, 1.2] + 0.05 * np.sin(k * base.vertices[:, [1, 2, 0]])
    return trimesh.Trimesh(v, base.faces, process=False)


def test_first_hits_equal_trimesh_and_meshcaster_and_tuples_are_shared():
    rng = np.random.default_rng(3)
    built = []
    for k in (3.0, 5.0):
        mesh = bent_sphere(k)
        quick, plain = qc.quick_caster(mesh), MeshCaster(mesh)
        built.append(qc._rows(mesh.faces))
        eye = np.array([3.0, 0.4, -0.2])
        targets = rng.uniform(-1.0, 1.0, (2000, 3))
        rays = targets - eye
        face, t = quick.first_hits(eye, rays)
        want = _first_faces(mesh, eye, rays)
        grazing = _near_edge(mesh, eye, rays, want)
        assert (face >= 0).mean() > 0.3  # rays that hit and rays that miss
        assert not ((face != want) & ~grazing).any()
        assert grazing.mean() < 0.02
        f2, t2 = plain.first_hits(eye, rays)
        assert np.array_equal(face, f2) and np.array_equal(t, t2)
        for margin in (0.0, 0.05):
            assert np.array_equal(quick.occluded(eye, targets, margin), plain.occluded(eye, targets, margin))
    assert built[0] is built[1]  # one topology: its tuples made once


class _EveryTriangle:
    """Stands in for trimesh's r-tree (not a dependency): every triangle is a candidate."""

    def __init__(self, mesh):
        self.bounds = np.asarray(mesh.bounds).ravel()
        self._all = range(len(mesh.faces))

    def intersection(self, bounds):
        return self._all


def _first_faces(mesh, eye, rays):
    """The nearest face each ray hits (-1: none), from all of trimesh's hits."""
    unit = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    tri, ray, loc = ray_triangle_id(mesh.triangles, np.broadcast_to(eye, rays.shape), unit,
                                    tree=_EveryTriangle(mesh), multiple_hits=True)
    t = np.einsum("ij,ij->i", loc - eye, unit[ray])
    out, best = np.full(len(rays), -1), np.full(len(rays), np.inf)
    for f, r, d in zip(tri, ray, t):
        if 0 < d < best[r]:
            out[r], best[r] = f, d
    return out


def _near_edge(mesh, eye, rays, faces, tol=1e-5):
    """Rays whose hit on their oracle face lies within ``tol`` (barycentric) of its edges."""
    out = np.zeros(len(rays), bool)
    hit = faces >= 0
    tri = mesh.triangles[faces[hit]]
    d = rays[hit] / np.linalg.norm(rays[hit], axis=1, keepdims=True)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    p = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, p)
    s = eye - tri[:, 0]
    u = np.einsum("ij,ij->i", s, p) / det
    v = np.einsum("ij,ij->i", d, np.cross(s, e1)) / det
    out[hit] = np.minimum.reduce([u, v, 1 - u - v]) < tol
    return out


@pytest.mark.parametrize("vertices, faces", [
    (np.zeros((0, 3)), np.zeros((0, 3), int)),
    (np.array([[0, 0, 0], [1, 0, 0], [np.nan, 1, 0]]), np.array([[0, 1, 2]])),
    (np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]]), np.array([[0, 1, 2]])),  # no area
])
def test_refuses_what_check_mesh_refuses(vertices, faces):
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    with pytest.raises(ValueError) as want:
        check_mesh(mesh)
    with pytest.raises(ValueError) as got:
        qc.quick_caster(trimesh.Trimesh(vertices, faces, process=False))
    assert str(got.value) == str(want.value)
