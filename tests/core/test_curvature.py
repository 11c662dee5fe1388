"""Principal curvatures at a scale and the ridge/valley lines, against closed forms: a
sphere (1/r both ways), a cylinder (1/r around, 0 along, no ridge), a torus (1/r across
the tube, cos v / (R + r cos v) along it) and surfaces of revolution with a Gaussian bump
or groove (one ridge / valley ring at its crest, of radius r(0))."""
import numpy as np
import trimesh

from core.guidance.curvature import principal_curvatures
from core.guidance.ridges import ridge_polylines


def _grid(f, nu, nv, closed_v):
    """A quad grid (u around, v along or around) of ``f(u, v) -> (.., 3)``, triangulated."""
    u = np.linspace(0, 2 * np.pi, nu, endpoint=False)
    v = np.linspace(0, 2 * np.pi, nv, endpoint=False) if closed_v else np.linspace(-1.5, 1.5, nv)
    uu, vv = np.meshgrid(u, v, indexing="ij")
    i, j = np.meshgrid(np.arange(nu), np.arange(nv if closed_v else nv - 1), indexing="ij")
    a, b = i * nv + j, ((i + 1) % nu) * nv + j
    c, d = ((i + 1) % nu) * nv + (j + 1) % nv, i * nv + (j + 1) % nv
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    mesh = trimesh.Trimesh(f(uu, vv).reshape(-1, 3), faces, process=False)
    mesh.fix_normals()
    return mesh


def _revolution(radius, nu=128, nz=121):
    return _grid(lambda u, z: np.stack([radius(z) * np.cos(u), radius(z) * np.sin(u), z], -1), nu, nz, False)


def test_a_sphere_curves_by_one_over_its_radius_both_ways():
    c = principal_curvatures(trimesh.creation.icosphere(subdivisions=4, radius=2.0), 0.1)
    for k in (c.k_max, c.k_min):  # the icosphere's uneven vertices: a few percent at most
        assert abs(k.mean() - 0.5) < 0.005 and np.abs(k - 0.5).max() < 0.025


def test_a_cylinder_curves_around_and_not_along_and_has_no_ridge():
    cyl = _revolution(lambda z: np.ones_like(z))
    c = principal_curvatures(cyl, 0.1)
    side = np.abs(cyl.vertices[:, 2]) < 1.2  # away from the open ends
    assert np.allclose(c.k_max[side], 1.0, atol=0.01) and np.allclose(c.k_min[side], 0.0, atol=0.01)
    assert np.abs(c.d_max[side, 2]).max() < 0.01  # the curved direction goes around
    assert ridge_polylines(cyl, c, 0.5) == []


def test_a_torus_has_its_closed_form_curvatures_outside_and_inside():
    R, r = 2.0, 0.5
    torus = _grid(lambda u, v: np.stack([(R + r * np.cos(v)) * np.cos(u), (R + r * np.cos(v)) * np.sin(u),
                                         r * np.sin(v)], -1), 160, 48, True)
    c = principal_curvatures(torus, 0.05)
    rho = np.linalg.norm(torus.vertices[:, :2], axis=1)
    outer, inner = rho > R + 0.98 * r, rho < R - 0.98 * r
    assert np.allclose(c.k_max[outer | inner], 1 / r, rtol=0.03)
    assert np.allclose(c.k_min[outer], 1 / (R + r), rtol=0.05)
    assert np.allclose(c.k_min[inner], -1 / (R - r), rtol=0.05)  # saddle: curves the other way


def test_a_bump_is_a_ridge_ring_and_a_groove_a_valley_ring_at_the_crest():
    for sign, kind in ((1, "ridge"), (-1, "valley")):
        mesh = _revolution(lambda z: 1 + sign * 0.15 * np.exp(-z ** 2 / (2 * 0.1 ** 2)))
        lines = [(p, k) for p, k, what in ridge_polylines(mesh, principal_curvatures(mesh, 0.05), 8.0)
                 if what == kind]
        assert len(lines) == 1, kind
        points, k = lines[0]
        assert np.abs(points[:, 2]).max() < 0.02  # at the crest, z = 0
        assert np.allclose(np.linalg.norm(points[:, :2], axis=1), 1 + sign * 0.15, atol=0.01)
        length = np.linalg.norm(np.diff(points, axis=0), axis=1).sum()
        assert abs(length - 2 * np.pi * (1 + sign * 0.15)) < 0.05  # the whole ring, closed
        # The profile's curvature at the crest, 0.15 / 0.1^2, smoothed by the 0.05 fit.
        assert 8.0 < k < 15.0


def test_a_mesh_guidance_draws_the_ridge_ring_of_a_bump_and_nothing_on_a_cylinder():
    """Sketch targets carry the ridges: seen from the side, the bump's crest (z = 0, the
    image's middle rows) is a line inside the outline, and so are the valleys at its feet
    (z = +-0.2, 2.5 px away); a plain cylinder has no inner line."""
    from core.camera import orbit_camera
    from core.guidance.mesh import MeshGuidance

    cam = orbit_camera(6.0, 0.0, 90.0, 0.55, 64, 64)
    bump = MeshGuidance(_revolution(lambda z: 1 + 0.15 * np.exp(-z ** 2 / (2 * 0.1 ** 2))))
    inner = bump.lines(cam, silhouettes=False)
    rows = np.nonzero(inner)[0]
    assert (np.isin(rows, (31, 32)).sum() >= 20 and np.isin(rows, (29, 34)).sum() >= 20
            and np.abs(rows - 31.5).max() <= 3)
    cylinder = MeshGuidance(_revolution(lambda z: np.ones_like(z)))
    assert not cylinder.lines(cam, silhouettes=False).any()


def test_a_bump_as_wide_as_the_drawings_scale_has_its_crest_and_the_valleys_at_its_feet():
    """``core.guidance.features.ridge_lines`` at scale 0.05 on a Gaussian bump of width w = 0.05 (an
    eyeball, a lip): the crest ring (z = 0) and the two valley rings at its feet, where the
    profile's concave curvature r'' = h / w^2 (z^2 / w^2 - 1) exp(-z^2 / 2 w^2) peaks
    (|z| = sqrt(3) w; there r'' = 2 e^-1.5 h / w^2 = 5.4, over the 20 degrees per two
    scales, 3.5). A fit over the whole scale flattens the bump and misses both feet."""
    from core.guidance.features import ridge_lines

    w, h = 0.05, 0.03
    mesh = _revolution(lambda z: 1 + h * np.exp(-z ** 2 / (2 * w ** 2)), nu=160, nz=241)
    rings = ridge_lines(mesh, [], 0.05)
    height = sorted(float(np.abs(p[:, 2]).mean()) for p, _ in rings)
    assert len(rings) == 3
    assert height[0] < 0.005 and all(abs(z - np.sqrt(3) * w) < 0.015 for z in height[1:])
    for points, _ in rings:  # whole rings
        assert np.linalg.norm(np.diff(points, axis=0), axis=1).sum() > 0.95 * 2 * np.pi


def _ridge_sheet(seed: int, step: float = 0.03, w: float = 0.05, h: float = 0.03) -> trimesh.Trimesh:
    """A sheet z = h exp(-x^2 / 2 w^2) (a straight ridge along y, crest x = 0) on a grid of
    ``step`` whose vertices are jittered by up to 0.4 ``step`` and whose quads are split
    along a random diagonal: a scan's or a sculpt's irregular triangles."""
    rng = np.random.default_rng(seed)
    x, y = np.meshgrid(np.arange(-0.4, 0.4 + 1e-9, step), np.arange(-1.0, 1.0 + 1e-9, step), indexing="ij")
    x, y = (v + rng.uniform(-0.4, 0.4, v.shape) * step for v in (x, y))
    ny = x.shape[1]
    i, j = np.meshgrid(np.arange(x.shape[0] - 1), np.arange(ny - 1), indexing="ij")
    a, b, c, d = i * ny + j, (i + 1) * ny + j, (i + 1) * ny + j + 1, i * ny + j + 1
    flip = (rng.random(a.shape) < 0.5)[..., None]
    faces = np.concatenate([np.where(flip, np.stack([a, b, c], -1), np.stack([a, b, d], -1)).reshape(-1, 3),
                            np.where(flip, np.stack([a, c, d], -1), np.stack([b, c, d], -1)).reshape(-1, 3)])
    mesh = trimesh.Trimesh(np.stack([x, y, h * np.exp(-x ** 2 / (2 * w ** 2))], -1).reshape(-1, 3), faces,
                           process=False)
    mesh.fix_normals()
    return mesh


def test_a_ridge_on_irregular_triangles_runs_straight_along_its_crest():
    """The crest of a straight ridge on jittered, randomly split triangles: its lines lie on
    x = 0 (within the jitter) and are longer than the stretch of crest they span by under
    1% each run and 0.6% on average (the crossings' zig-zag across the triangles; without
    the smoothing along the line, 1.7% and 1.1%)."""
    from core.guidance.features import ridge_lines

    excess = []
    for seed in range(4):
        crest = [p for p, _ in ridge_lines(_ridge_sheet(seed), [], 0.05) if np.abs(p[:, 0]).mean() < 0.02]
        assert crest and max(np.abs(p[:, 0]).max() for p in crest) < 0.035
        length = sum(np.linalg.norm(np.diff(p, axis=0), axis=1).sum() for p in crest)
        spanned = sum(np.ptp(p[:, 1]) for p in crest)
        assert spanned > 1.7  # most of the 2-unit crest
        excess.append(length / spanned - 1.0)
    assert max(excess) < 0.01 and np.mean(excess) < 0.006
