"""core.vector.surface_binding: strokes re-posed from a deformed mesh, against closed-form oracles."""
import time

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from core.vector.surface_binding import BindingError, StrokeBinding

LAYOUTS = [(False, 1), (False, 3), (True, 4)]  # (closed, segments)


def cubics(points, closed, per_segment=32):
    """Points of every cubic of the paths ``points (n, m, 3)`` at ``per_segment`` parameters."""
    p = np.concatenate([points, points[:, :1]], 1) if closed else points
    t = np.linspace(0.0, 1.0, per_segment)
    s = 1.0 - t
    w = np.stack([s ** 3, 3 * s * s * t, 3 * s * t * t, t ** 3], -1)
    segs = [p[:, 3 * j:3 * j + 4] for j in range((p.shape[1] - 1) // 3)]
    return np.concatenate([np.einsum("kj,njd->nkd", w, seg) for seg in segs], 1)


@pytest.fixture(scope="module")
def cylinder():
    """Capped cylinder, radius 0.3, height 2 along z, 20,480 faces."""
    mesh = trimesh.creation.cylinder(radius=0.3, height=2.0, sections=20)
    for _ in range(4):
        mesh = mesh.subdivide()
    assert len(mesh.faces) == 20480
    return mesh


def strokes_near(mesh, closed, segments, n=24, spread=0.04, seed=0):
    """Random paths of the layout around points of the surface (some inside, some outside)."""
    rng = np.random.default_rng(seed)
    m = 3 * segments + (0 if closed else 1)
    seeds = trimesh.sample.sample_surface(mesh, n, seed=seed)[0]
    return seeds[:, None] + rng.normal(0.0, spread, (n, m, 3))


def random_similarity(seed):
    rng = np.random.default_rng(seed)
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    rot = q * np.sign(np.diag(r))
    if np.linalg.det(rot) < 0:
        rot[:, 0] *= -1
    return rot, 1.7, rng.normal(0.0, 2.0, 3)


@pytest.mark.parametrize("closed,segments", LAYOUTS)
def test_the_rest_vertices_give_back_the_rest_points(cylinder, closed, segments):
    points = strokes_near(cylinder, closed, segments)
    binding = StrokeBinding.bind(points, closed, cylinder.vertices, cylinder.faces)
    posed = binding.pose(cylinder.vertices)
    assert posed.dtype == np.float64 and posed.shape == points.shape
    assert np.abs(posed - points).max() < 1e-9
    assert binding.closed is closed and binding.n_vertices == len(cylinder.vertices)
    assert binding.n_faces == len(cylinder.faces) and np.array_equal(binding.rest_points, points)


@pytest.mark.parametrize("closed,segments", LAYOUTS)
def test_a_similarity_of_the_mesh_moves_the_strokes_by_it_exactly(cylinder, closed, segments):
    points = strokes_near(cylinder, closed, segments, spread=0.08, seed=1)
    binding = StrokeBinding.bind(points, closed, cylinder.vertices, cylinder.faces)
    rot, scale, shift = random_similarity(segments)
    posed = binding.pose(scale * cylinder.vertices @ rot.T + shift)
    expect = scale * points @ rot.T + shift
    size = scale * 2.0
    assert np.abs(posed - expect).max() < 1e-9 * size


def test_a_shear_carries_the_in_plane_offsets_and_n_scales_as_an_edge():
    # A flat grid in z = 0; samples above, below and beyond its border (in-plane offsets).
    x, y = np.meshgrid(np.linspace(0, 1, 9), np.linspace(0, 1, 9), indexing="ij")
    grid = np.stack([x.ravel(), y.ravel(), np.zeros(81)], 1)
    i, j = np.meshgrid(np.arange(8), np.arange(8), indexing="ij")
    a = (i * 9 + j).ravel()
    faces = np.concatenate([np.stack([a, a + 9, a + 10], 1), np.stack([a, a + 10, a + 1], 1)])
    rng = np.random.default_rng(3)
    points = rng.uniform([-0.3, -0.3, -0.2], [1.3, 1.3, 0.2], (16, 4, 3))
    binding = StrokeBinding.bind(points, False, grid, faces)
    # Area-preserving shear in the plane: the frames' n is unchanged, so the map is exact.
    shear = np.array([[1.0, 0.6, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    assert np.abs(binding.pose(grid @ shear.T) - points @ shear.T).max() < 1e-12
    # Stretching x by 4 quadruples the area: n = cross / sqrt(|cross|) grows by 2, so do heights.
    posed = binding.pose(grid * [4.0, 1.0, 1.0])
    assert np.abs(posed - points * [4.0, 1.0, 2.0]).max() < 1e-12


def test_samples_bind_to_their_nearest_face_and_never_to_a_degenerate_one(cylinder):
    points = strokes_near(cylinder, False, 1, n=40, spread=0.1, seed=4)
    # zero-area faces right where the strokes are: a repeated corner, and three collinear corners
    verts = np.concatenate([cylinder.vertices, points[:, 0], points[:, 0] + [1e-3, 0, 0],
                            points[:, 0] + [2e-3, 0, 0]])
    v = len(cylinder.vertices) + np.arange(40)
    bad = np.concatenate([np.stack([v, v, v + 40], 1), np.stack([v, v + 40, v + 80], 1)])
    faces = np.concatenate([cylinder.faces, bad])
    binding = StrokeBinding.bind(points, False, verts, faces)
    assert binding.face_index.max() < len(cylinder.faces)
    assert np.abs(binding.pose(verts) - points).max() < 1e-9
    # Against brute force over every face for a few samples.
    samples = cubics(points, False, 8).reshape(-1, 3)[::23]
    tri = cylinder.triangles
    feet = np.einsum("ni,nid->nd", binding.barycentric, verts[binding.face_vertices])[::23]
    for sample, foot in zip(samples, feet):
        brute = np.linalg.norm(trimesh.triangles.closest_point(tri, np.repeat(sample[None], len(tri), 0))
                               - sample, axis=1).min()
        assert abs(np.linalg.norm(sample - foot) - brute) < 1e-12


def bend(points, angle=np.pi / 3, length=1.0):
    """A bend deformer: z in [0, length] onto a circular arc turning by ``angle`` towards +x
    (about the axis through (R, 0, 0) along y, R = length / angle), the part above rigidly after
    it, z <= 0 unmoved."""
    radius = length / angle
    x, y, z = points.T
    phi = np.clip(z, 0.0, length) / radius
    rest = np.maximum(z - length, 0.0)           # beyond the arc: carried along its end tangent
    bx = radius - (radius - x) * np.cos(phi) + rest * np.sin(phi)
    bz = (radius - x) * np.sin(phi) + rest * np.cos(phi)
    return np.where(z[:, None] > 0.0, np.stack([bx, y, bz], 1), points)


def cylinder_strokes(n_side=48, n_cap=16, lift=0.01, seed=5):
    """Short cubics ``lift`` off the cylinder: helix pieces at radius 0.3 + lift on the side,
    straight pieces at |z| = 1 + lift on the caps (fitted from 16 points each)."""
    rng = np.random.default_rng(seed)
    u = np.linspace(0.0, 1.0, 16)
    s = 1.0 - u
    basis = np.stack([s ** 3, 3 * s * s * u, 3 * s * u * u, u ** 3], -1)
    fit = np.linalg.pinv(basis)
    out = []
    for _ in range(n_side):
        theta0, z0 = rng.uniform(0, 2 * np.pi), rng.uniform(-0.85, 0.85)
        heading = rng.uniform(0, 2 * np.pi)
        theta = theta0 + 0.15 / 0.31 * np.cos(heading) * u
        z = z0 + 0.15 * np.sin(heading) * u
        out.append(fit @ np.stack([(0.3 + lift) * np.cos(theta), (0.3 + lift) * np.sin(theta), z], 1))
    for i in range(n_cap):
        start = rng.uniform(-0.12, 0.12, 2)
        end = start + rng.uniform(-0.1, 0.1, 2)
        xy = start + (end - start) * u[:, None]
        z = np.full(16, (1.0 + lift) * (1 if i % 2 else -1))
        out.append(fit @ np.concatenate([xy, z[:, None]], 1))
    return np.array(out)


def test_a_bent_cylinder_carries_its_strokes_onto_the_bent_surface(cylinder):
    points = cylinder_strokes()
    binding = StrokeBinding.bind(points, False, cylinder.vertices, cylinder.faces)
    bent_vertices = bend(cylinder.vertices)
    bent = trimesh.Trimesh(bent_vertices, cylinder.faces, process=False)
    posed = binding.pose(bent_vertices)

    # Independent oracle: a dense even sample of the bent surface; its coverage spacing is the
    # farthest any other surface point lies from it.
    dense, _ = trimesh.sample.sample_surface_even(bent, 100_000, seed=0)
    tree = cKDTree(dense)
    spacing = tree.query(trimesh.sample.sample_surface(bent, 20_000, seed=1)[0])[0].max()
    tol = 0.01 * 2.0                                    # 1% of the object's size
    near_posed = tree.query(cubics(posed, False).reshape(-1, 3))[0]
    near_rest = tree.query(cubics(points, False).reshape(-1, 3))[0]
    share_posed = np.mean(near_posed <= tol)            # kd distance >= true distance: sound
    share_rest = np.mean(near_rest - spacing <= tol)    # generous to the unposed strokes
    # And the analytic bend of the rest curves, point for point.
    moved = np.linalg.norm(cubics(posed, False) - bend(cubics(points, False).reshape(-1, 3))
                           .reshape(len(points), -1, 3), axis=-1)
    share_analytic = np.mean(moved <= tol)
    print(f"\nbend: within {tol} of the bent surface: posed {share_posed:.3f}, unposed {share_rest:.3f} "
          f"(oracle spacing {spacing:.4f}); within {tol} of the analytic bend: {share_analytic:.3f}, "
          f"worst {moved.max():.4f}")
    assert share_posed >= 0.95 and share_analytic >= 0.95
    assert share_rest < 0.95                            # the check can fail: unposed strokes do


def test_bind_and_pose_times(cylinder, capsys):
    points = strokes_near(cylinder, False, 1, n=286, spread=0.03, seed=6)   # 2,288 samples
    start = time.perf_counter()
    StrokeBinding.bind(points, False, cylinder.vertices, cylinder.faces)
    bind_s = time.perf_counter() - start
    binding = StrokeBinding.bind(points[:64], False, cylinder.vertices, cylinder.faces)
    binding.pose(cylinder.vertices)
    start = time.perf_counter()
    for _ in range(200):
        binding.pose(cylinder.vertices)
    pose_ms = (time.perf_counter() - start) / 200 * 1e3
    with capsys.disabled():
        print(f"\nbind 2,288 samples on {len(cylinder.faces)} faces: {bind_s:.3f} s; "
              f"pose 64 paths x 1 segment: {pose_ms:.3f} ms")


def test_arrays_round_trip_and_damage_is_named(cylinder):
    points = strokes_near(cylinder, True, 4, n=8, seed=7)
    binding = StrokeBinding.bind(points, True, cylinder.vertices, cylinder.faces)
    arrays = binding.to_arrays()
    assert all(a.dtype in (np.int64, np.float64) for a in arrays.values())
    again = StrokeBinding.from_arrays({k: v.copy() for k, v in arrays.items()})
    deformed = bend(cylinder.vertices)
    assert np.array_equal(again.pose(deformed), binding.pose(deformed))
    assert again.closed is True and again.n_faces == binding.n_faces

    def damaged(field, change):
        copy = {k: v.copy() for k, v in arrays.items()}
        copy[field] = change(copy[field])
        return copy

    cases = [("face_vertices", lambda a: a[:-1], "face_vertices must have shape"),
             ("offset", lambda a: np.where(np.arange(a.size).reshape(a.shape) == 5, np.nan, a), "offset"),
             ("face_index", lambda a: np.where(np.arange(a.size) == 2, binding.n_faces, a), "face_index"),
             ("face_vertices", lambda a: np.where(np.arange(a.size).reshape(a.shape) == 4, -1, a),
              "face_vertices must lie in"),
             ("barycentric", lambda a: a * 2.0, "barycentric"),
             ("rest_points", lambda a: a[:, :-1], "rest_points"),
             ("closed", lambda a: np.array(2), "closed"),
             ("samples_per_segment", lambda a: np.array(9), "face_index must have shape")]
    for field, change, message in cases:
        with pytest.raises(BindingError, match=message):
            StrokeBinding.from_arrays(damaged(field, change))
    with pytest.raises(BindingError, match="lacks offset"):
        StrokeBinding.from_arrays({k: v for k, v in arrays.items() if k != "offset"})


def test_pose_refuses_another_mesh_or_nan(cylinder):
    points = strokes_near(cylinder, False, 1, n=4, seed=8)
    binding = StrokeBinding.bind(points, False, cylinder.vertices, cylinder.faces)
    with pytest.raises(BindingError, match="vertices"):
        binding.pose(cylinder.vertices[:-1])
    bad = cylinder.vertices.copy()
    bad[3, 1] = np.nan
    with pytest.raises(BindingError, match="NaN"):
        binding.pose(bad)


def test_bind_refuses_bad_input(cylinder):
    v, f = cylinder.vertices, cylinder.faces
    good = strokes_near(cylinder, False, 1, n=2, seed=9)
    nan = good.copy()
    nan[0, 1, 2] = np.nan
    flat = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    for args, message in [((np.zeros((0, 4, 3)), False, v, f), "points is empty"),
                          ((nan, False, v, f), "points contains NaN"),
                          ((good[:, :3], False, v, f), "3\\*n_segments \\+ 1"),
                          ((good[:, :3], True, v, f), None),       # 3 points: a closed 1-segment loop
                          ((good, False, v, np.where(f == 7, len(v), f)), "faces must lie in"),
                          ((good, False, v, f.astype(float) + 0.5), "faces must hold integers"),
                          ((good, False, np.where(v == v[0], np.nan, v), f), "vertices contains NaN"),
                          ((good, False, flat, [[0, 1, 2], [0, 0, 1]]), "no face of non-zero area")]:
        if message is None:
            StrokeBinding.bind(*args)
            continue
        with pytest.raises(BindingError, match=message):
            StrokeBinding.bind(*args)
    with pytest.raises(BindingError, match="samples_per_segment"):
        StrokeBinding.bind(good, False, v, f, samples_per_segment=3)
