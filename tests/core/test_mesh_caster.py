"""``MeshCaster`` against a brute-force ray/triangle test.

The first face each ray hits comes from Moller-Trumbore against every face (no embree) of
a deformed mesh; the caster must name the same faces (off rays that graze an edge, where
float32 embree may rightly pick the neighbour), reuse its index tuples for a mesh of the
same faces, and ``check_mesh``'s quick area probe must accept and refuse as the full test.
"""
import numpy as np
import pytest
import trimesh

from core.guidance.raycast import MeshCaster, _face_rows, check_mesh


def bent_sphere(k):
    base = trimesh.creation.icosphere(subdivisions=3)
    v = base.vertices * [1.0, 0.7, 1.2] + 0.05 * np.sin(k * base.vertices[:, [1, 2, 0]])
    return trimesh.Trimesh(v, base.faces, process=False)


def test_first_hits_equal_a_brute_force_test_and_meshcaster_and_tuples_are_shared():
    rng = np.random.default_rng(3)
    built = []
    for k in (3.0, 5.0):
        mesh = bent_sphere(k)
        caster = MeshCaster(mesh)
        built.append(_face_rows(mesh.faces))
        eye = np.array([3.0, 0.4, -0.2])
        targets = rng.uniform(-1.0, 1.0, (2000, 3))
        rays = targets - eye
        face, t = caster.first_hits(eye, rays)
        want, grazing = _first_faces(mesh, eye, rays)
        assert (face >= 0).mean() > 0.3  # rays that hit and rays that miss
        assert not ((face != want) & ~grazing).any()
        assert grazing.mean() < 0.02
        hit = face >= 0  # the hit distance: exact on the named face's plane
        points = eye + t[hit, None] * rays[hit]
        assert np.allclose(np.einsum("ij,ij->i", points - mesh.triangles[face[hit], 0], mesh.face_normals[face[hit]]),
                           0.0, atol=1e-12)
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


@pytest.mark.parametrize("vertices, faces, message", [
    (np.zeros((0, 3)), np.zeros((0, 3), int), "no vertices"),
    (np.array([[0, 0, 0], [1, 0, 0], [np.nan, 1, 0]]), np.array([[0, 1, 2]]), "NaN"),
    (np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]]), np.array([[0, 1, 2]]), "zero area"),
])
def test_refuses_a_mesh_that_cannot_be_cast(vertices, faces, message):
    with pytest.raises(ValueError, match=message):
        MeshCaster(trimesh.Trimesh(vertices, faces, process=False))


def test_the_area_probe_looks_past_degenerate_first_faces():
    # 2000 zero-area faces, then one real triangle: the probe's first faces have no area.
    vertices = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0]], float)
    faces = np.vstack([np.tile([0, 1, 2], (2000, 1)), [[0, 1, 3]]])
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    assert check_mesh(mesh) is mesh
    face, _ = MeshCaster(mesh).first_hits(np.array([0.2, 0.2, 1.0]), np.array([[0.0, 0.0, -1.0]]))
    assert face.tolist() == [2000]
