"""Scene occlusion against trimesh's own pure-python ray intersector.

The oracle concatenates every instance's mesh, transformed to world by trimesh
(``apply_transform``), and intersects rays with it by ``trimesh.ray.ray_triangle`` with
all hits: independent of embree, of ``MeshCaster`` and of the module's transforms. rtree
(trimesh's broad phase) is not a dependency, so every triangle is a candidate instead.
Points within ``GRAZE`` of a surface along their ray (where float32 embree and the float64
oracle may rightly differ) are skipped and counted.
"""
import functools

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings, strategies as st
from trimesh import transformations as tf
from trimesh.ray.ray_triangle import ray_triangle_id

from core.guidance.raycast import MeshCaster
from core.visibility.scene_occlusion import (CasterCache, FramedOccluder, Instance, SceneOccluder,
                                  segments_meet_box)

GRAZE = 1e-6


# -- the oracle ---------------------------------------------------------------------------

class _EveryTriangle:
    """Stands in for trimesh's r-tree: every triangle is a candidate of every ray."""

    def __init__(self, mesh):
        self.bounds = np.asarray(mesh.bounds).ravel()
        self._all = range(len(mesh.faces))

    def intersection(self, bounds):
        return self._all


def world_mesh(instances):
    return trimesh.util.concatenate([i.caster.mesh.copy().apply_transform(i.matrix)
                                     for i in instances])


def oracle(instances, eye, points, margin=0.0):
    """(occluded (N,), grazing (N,)) from all hits along each ray eye -> point."""
    eye, points = np.asarray(eye, float), np.asarray(points, float)
    occluded = np.zeros(len(points), bool)
    grazing = np.zeros(len(points), bool)
    if not instances:
        return occluded, grazing
    mesh = world_mesh(instances)
    length = np.linalg.norm(points - eye, axis=1)
    unit = (points - eye) / length[:, None]
    _, ray, loc = ray_triangle_id(mesh.triangles, np.broadcast_to(eye, points.shape), unit,
                                  tree=_EveryTriangle(mesh), multiple_hits=True)
    t = np.einsum("ij,ij->i", loc - eye, unit[ray])
    end = length[ray] - margin
    occluded[ray[(t > 0) & (t < end)]] = True
    grazing[ray[(np.abs(t - end) < GRAZE) | (np.abs(t) < GRAZE)]] = True
    return occluded, grazing


def assert_matches_oracle(occ, instances, eye, points, margin=0.0):
    """The verdicts equal the oracle's off grazing points; returns (occluded, skipped)."""
    got = occ.occluded(eye, points, margin)
    want, grazing = oracle(instances, eye, points, margin)
    bad = np.flatnonzero((got != want) & ~grazing)
    assert len(bad) == 0, f"{len(bad)} of {len(points)} disagree, e.g. {points[bad[:3]]}"
    return got, int(grazing.sum())


# -- the scene ----------------------------------------------------------------------------

def affine(angle=0.0, axis=(0, 0, 1), scale=(1, 1, 1), shear=None, translate=(0, 0, 0)):
    m = tf.rotation_matrix(angle, axis) @ np.diag([*scale, 1.0])
    if shear is not None:
        s = np.eye(4)
        s[:3, :3] += shear
        m = m @ s
    m[:3, 3] += translate
    return m


@functools.cache
def geometry():
    """Local-space meshes, off their local origin so the AABB corners matter."""
    box = trimesh.creation.box(extents=(1.0, 2.0, 0.5))
    box.apply_translation((0.3, -0.2, 0.1))
    cube = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    ball = trimesh.creation.icosphere(subdivisions=2, radius=0.7)
    ball.apply_translation((0.0, 0.4, 0.0))
    return {"box": box, "cube": cube, "ball": ball}


@functools.cache
def casters():
    return {k: MeshCaster(m) for k, m in geometry().items()}


def scene():
    c = casters()
    return [
        Instance("box", affine(0.6, (1, 1, 0), (1.5, 0.7, 2.0), translate=(-1.0, 0.5, 0.0)), c["box"]),
        Instance("cube", affine(-0.9, (0, 1, 1), (0.8, 1.6, 1.1), translate=(1.2, -0.8, 0.4)), c["cube"]),
        Instance("ball", affine(1.1, (1, 0, 1), (1.3, 0.6, 0.9),
                                shear=np.array([[0, 0.3, 0], [0, 0, -0.2], [0.1, 0, 0]]),
                                translate=(0.2, 0.3, -1.3)), c["ball"]),
    ]


def random_queries(seed, n_eyes=5, n_points=400):
    """(eye, points) pairs: eyes on a sphere of radius 6, points in the scene's box, plus
    points on the surfaces (the grazing cases the skip is for)."""
    rng = np.random.default_rng(seed)
    surface, _ = trimesh.sample.sample_surface(world_mesh(scene()), 20, seed=seed)
    for _ in range(n_eyes):
        d = rng.normal(size=3)
        eye = 6.0 * d / np.linalg.norm(d)
        yield eye, np.vstack([rng.uniform(-3, 3, (n_points, 3)), surface])


# -- tests --------------------------------------------------------------------------------

def test_verdicts_equal_the_oracle_with_rotation_scale_shear_and_translation():
    instances = scene()
    occ = SceneOccluder(instances)
    assert occ.names == ("box", "cube", "ball") and len(occ) == 3
    hidden = skipped = total = 0
    for eye, points in random_queries(0):
        got, skip = assert_matches_oracle(occ, instances, eye, points)
        hidden, skipped, total = hidden + got.sum(), skipped + skip, total + len(points)
    print(f"scene: {hidden}/{total} occluded, {skipped} grazing points skipped")
    assert 0.1 * total < hidden < 0.9 * total  # a scene where verdicts actually vary
    assert 0 < skipped < 0.1 * total  # the surface points, and few others


def test_instances_of_one_geometry_share_one_caster_and_a_move_builds_none():
    cache = CasterCache()
    calls = []

    def build():
        calls.append(1)
        mesh = geometry()["cube"]
        return mesh.vertices.copy(), mesh.faces.copy()

    a = Instance("a", affine(0.3, (0, 1, 0), (1, 2, 1), translate=(0, 0, 0)), cache.get("cube", build))
    b = Instance("b", affine(-0.5, (1, 0, 0), (2, 1, 1), translate=(0, 0, 2.5)), cache.get("cube", build))
    assert a.caster is b.caster and cache.builds == 1 and len(calls) == 1 and len(cache) == 1

    eye = np.array([0.3, -0.2, 8.0])
    points = np.random.default_rng(1).uniform(-2, 2, (600, 3)) * (1, 1, 1.5) + (0, 0, 0.5)
    before, _ = assert_matches_oracle(SceneOccluder([a, b]), [a, b], eye, points)

    moved = Instance("b", affine(-0.5, (1, 0, 0), (2, 1, 1), translate=(1.5, 0.5, 1.0)), b.caster)
    after, _ = assert_matches_oracle(SceneOccluder([a, moved]), [a, moved], eye, points)
    assert cache.builds == 1 and len(calls) == 1
    assert (before != after).sum() > 20  # the move changed what is hidden

    cache.get("ball", lambda: (geometry()["ball"].vertices, geometry()["ball"].faces))
    assert cache.builds == 2 and len(cache) == 2
    cache.retain(["ball"])
    assert len(cache) == 1 and "ball" in cache and "cube" not in cache
    cache.get("cube", build)
    assert cache.builds == 3  # forgotten geometry is rebuilt
    cache.clear()
    assert len(cache) == 0


def test_without_leaves_an_instance_out():
    instances = scene()
    occ = SceneOccluder(instances)
    eye, points = next(random_queries(2))
    full = occ.occluded(eye, points)
    rest = occ.without(["ball"])
    assert rest.names == ("box", "cube")
    assert rest._placed[0] is occ._placed[0]  # the precomputed placement is reused
    got, _ = assert_matches_oracle(rest, instances[:2], eye, points)
    assert (full & ~got).sum() > 3 and not (got & ~full).any()
    assert occ.only(["ball"]).names == ("ball",)
    assert len(occ.without(["box", "cube", "ball"])) == 0


def test_a_point_behind_a_surface_by_less_than_the_margin_is_not_occluded():
    """Points placed ``delta`` beyond the first surface along oblique rays, on an instance
    scaled non-uniformly, so that the margin must be converted per point to local units."""
    inst = Instance("cube", affine(0.4, (0, 1, 0), (4.0, 1.0, 0.5), translate=(0, 0, 0)),
                    casters()["cube"])
    occ, margin = SceneOccluder([inst]), 0.01
    eye = np.array([-9.0, 0.5, 2.0])
    rng = np.random.default_rng(3)
    targets = rng.uniform(-0.3, 0.3, (200, 3)) * (4, 1, 0.5)
    unit = (targets - eye) / np.linalg.norm(targets - eye, axis=1)[:, None]
    _, ray, loc = ray_triangle_id(world_mesh([inst]).triangles, np.broadcast_to(eye, unit.shape),
                                  unit, tree=_EveryTriangle(world_mesh([inst])))
    t = np.einsum("ij,ij->i", loc - eye, unit[ray])
    first = np.full(len(unit), np.inf)
    np.minimum.at(first, ray, t)
    assert np.isfinite(first).all()
    for factor, hidden in ((0.5, False), (0.9, False), (1.1, True), (2.0, True)):
        points = eye + (first + factor * margin)[:, None] * unit
        assert (occ.occluded(eye, points, margin) == hidden).all(), factor
    # A margin in a frame scaled by 2 is twice the world margin.
    framed = occ.in_frame(np.diag([2.0, 2.0, 2.0, 1.0]))
    points = eye + (first + 1.5 * margin)[:, None] * unit
    assert framed.occluded(eye / 2, points / 2, margin / 2).all()
    assert not framed.occluded(eye / 2, points / 2, margin).any()


def test_aabb_culling_never_changes_a_verdict():
    instances = scene()
    occ, uncut = SceneOccluder(instances), SceneOccluder(instances)
    uncut._cull = False
    rng = np.random.default_rng(4)
    for eye, points in random_queries(5, n_eyes=3):
        assert (occ.occluded(eye, points) == uncut.occluded(eye, points)).all()
    # Segments that end at, or pass by, the world box corners within a hair.
    culled = 0
    for placed in occ._placed:
        corners = np.array(np.meshgrid(*np.stack([placed.lo, placed.hi]).T, indexing="ij")).reshape(3, -1).T
        for eye in 6.0 * rng.normal(size=(4, 3)):
            ends = np.repeat(corners, 25, 0) + rng.normal(size=(200, 3)) * 10.0 ** rng.uniform(-9, -2, (200, 1))
            through = eye + 2.0 * (ends - eye)  # segments past the corner
            for pts in (ends, through):
                for margin in (0.0, 0.05):
                    assert (occ.occluded(eye, pts, margin) == uncut.occluded(eye, pts, margin)).all()
                culled += (~segments_meet_box(eye, pts, placed.lo, placed.hi)).sum()
    assert culled > 100  # the cull did reject segments there


def test_the_slab_test_is_conservative_and_culls():
    rng = np.random.default_rng(6)
    lo, hi = np.array([-1.0, -0.5, 0.0]), np.array([1.0, 0.5, 0.3])
    eye = rng.uniform(-3, 3, (3000, 3))
    points = rng.uniform(-3, 3, (3000, 3))
    points[:500, 0] = eye[:500, 0]  # axis-parallel segments
    points[500:800, 1:] = eye[500:800, 1:]
    meets = segments_meet_box(eye, points, lo, hi)  # one eye per segment broadcasts too
    t = np.linspace(0, 1, 2001)[None, :, None]
    samples = eye[:, None] + t * (points - eye)[:, None]
    touched = ((samples >= lo) & (samples <= hi)).all(-1).any(1)
    assert not (touched & ~meets).any()  # never culls a segment that touches the box
    assert (~meets).sum() > 500 and (meets & ~touched).sum() < 30
    assert segments_meet_box(np.zeros(3), np.zeros((1, 3)), lo, hi)[0]  # a point inside
    assert not segments_meet_box(np.full(3, 5.0), np.full((1, 3), 5.0), lo, hi)[0]


def test_in_frame_equals_world_queries_of_the_mapped_points():
    occ = SceneOccluder(scene())
    to_world = affine(0.8, (1, 2, 3), (2, 2, 2), translate=(0.5, -1.0, 0.25))
    framed = occ.in_frame(to_world)
    assert isinstance(framed, FramedOccluder) and abs(framed.scale - 2.0) < 1e-12
    to_frame = np.linalg.inv(to_world)
    for eye, points in random_queries(7, n_eyes=2):
        eye_f = eye @ to_frame[:3, :3].T + to_frame[:3, 3]
        pts_f = points @ to_frame[:3, :3].T + to_frame[:3, 3]
        for margin in (0.0, 0.1):
            world = occ.occluded(eye, points, 2.0 * margin)
            assert (framed.occluded(eye_f, pts_f, margin) == world).all()
        assert (framed.visible(pts_f, eye_f) == ~occ.occluded(eye, points)).all()


def test_empty_occluder_empty_points_and_validation():
    eye, points = np.zeros(3), np.ones((4, 3))
    assert not SceneOccluder([]).occluded(eye, points).any()
    assert SceneOccluder([]).occluded(eye, points).shape == (4,)
    out = SceneOccluder(scene()).occluded(eye, np.zeros((0, 3)))
    assert out.shape == (0,) and out.dtype == bool
    with pytest.raises(ValueError, match="points"):
        SceneOccluder(scene()).occluded(eye, np.ones((4, 2)))
    cube = casters()["cube"]
    nan = np.eye(4)
    nan[0, 1] = np.nan
    with pytest.raises(ValueError, match="'lamp'.*NaN"):
        SceneOccluder([Instance("lamp", nan, cube)])
    with pytest.raises(ValueError, match="'flat'.*singular"):
        SceneOccluder([Instance("flat", np.diag([1.0, 0.0, 1.0, 1.0]), cube)])
    with pytest.raises(ValueError, match="frame.*singular"):
        SceneOccluder([]).in_frame(np.diag([1.0, 1.0, 0.0, 1.0]))


_angle = st.floats(-np.pi, np.pi)
_matrix = st.builds(
    lambda a, axis, s, sh, t: affine(a, axis, s, shear=np.array(sh).reshape(3, 3), translate=t),
    _angle, st.tuples(*[st.floats(0.1, 1.0)] * 3), st.tuples(*[st.floats(0.3, 3.0)] * 3),
    st.lists(st.floats(-0.4, 0.4), min_size=9, max_size=9), st.tuples(*[st.floats(-2, 2)] * 3))


@settings(max_examples=60, deadline=None, derandomize=True)
@given(box=_matrix, ball=_matrix, seed=st.integers(0, 2**32 - 1))
def test_random_affine_instances_match_the_oracle(box, ball, seed):
    if min(np.linalg.svd(box[:3, :3])[1].min(), np.linalg.svd(ball[:3, :3])[1].min()) < 0.05:
        return  # nearly flat: far from the objects a scene holds
    c = casters()
    instances = [Instance("box", box, c["box"]), Instance("ball", ball, c["ball"])]
    rng = np.random.default_rng(seed)
    eye = rng.normal(size=3) * 5.0
    points = rng.uniform(-3, 3, (80, 3))
    assert_matches_oracle(SceneOccluder(instances), instances, eye, points, margin=rng.choice([0.0, 0.02]))
