"""``quick_caster`` against a brute-force ray/triangle test and ``MeshCaster``.

The first face each ray hits comes from Moller-Trumbore against every face (no embree) of
a deformed mesh; the quick caster must name the same faces (off rays that graze an edge,
where float32 embree may rightly pick the neighbour), give exactly ``MeshCaster``'s answers
(the same triangles reach embree), reuse its tuples for a mesh of the same faces, and
refuse what ``check_mesh`` refuses with the same message.
"""
import numpy as np
import pytest
import trimesh

from core.guidance import quick_caster as qc
from core.guidance.raycast import MeshCaster, check_mesh


def bent_sphere(k):
    base = trimesh.creation.icosphere(subdivisions=3)
    v = base.vertices * [1.0, 0.7, 1.2] + 0.05 * np.sin(k * base.vertices[:, [1, 2, 0]])
    return trimesh.Trimesh(v, base.faces, process=False)


def test_first_hits_equal_a_brute_force_test_and_meshcaster_and_tuples_are_shared():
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
        want, grazing = _first_faces(mesh, eye, rays)
        assert (face >= 0).mean() > 0.3  # rays that hit and rays that miss
        assert not ((face != want) & ~grazing).any()
        assert grazing.mean() < 0.02
        f2, t2 = plain.first_hits(eye, rays)
        assert np.array_equal(face, f2) and np.array_equal(t, t2)
        for margin in (0.0, 0.05):
            assert np.array_equal(quick.occluded(eye, targets, margin), plain.occluded(eye, targets, margin))
    assert built[0] is built[1]  # one topology: its tuples made once


def _first_faces(mesh, eye, rays, tol=1e-5):
    """The nearest face each ray hits (-1: none) by Moller-Trumbore against every face, and
    whether the ray passes within ``tol`` (barycentric) of some face's edge in front of the
    eye (where float32 embree may rightly pick the neighbour or miss)."""
    tri = mesh.triangles
    e1, e2, s = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], eye - tri[:, 0]
    q = np.cross(s, e1)
    faces, grazing = np.full(len(rays), -1), np.zeros(len(rays), bool)
    for c in range(0, len(rays), 200):
        d = rays[c:c + 200]
        p = np.cross(d[:, None, :], e2[None])
        det = np.einsum("nfk,fk->nf", p, e1)
        u = np.einsum("fk,nfk->nf", s, p) / det
        v = np.einsum("nk,fk->nf", d, q) / det
        t = np.einsum("fk,fk->f", e2, q)[None] / det
        inner = np.minimum(np.minimum(u, v), 1.0 - u - v)
        t_hit = np.where((inner >= 0) & (t > 0), t, np.inf)
        first = t_hit.argmin(1)
        faces[c:c + 200] = np.where(np.isfinite(t_hit.min(1)), first, -1)
        grazing[c:c + 200] = ((np.abs(inner) < tol) & (t > 0)).any(1)
    return faces, grazing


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
