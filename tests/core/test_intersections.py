"""Intersection lines against closed forms and trimesh's own plane section.

Two unit spheres whose centres are d apart meet in the circle of radius sqrt(1 - d^2 / 4) in
the plane halfway between them; a plane through a cube meets it in the section trimesh's
``intersections.mesh_plane`` gives (its own triangle-plane code, no rays); what a camera
sees of a curve is judged by trimesh's pure-python ray intersector over both meshes (every
hit along each ray), independent of embree.
"""
import time

import numpy as np
import pytest
import trimesh
from trimesh import transformations as tf

from core.camera import Camera
from core.guidance.raycast import MeshCaster
from core.visibility.intersections import IntersectionCurves, intersection_curves, visible_lines
from core.visibility.scene_occlusion import CasterCache, Instance
from test_scene_occlusion import oracle

D = 0.8
RADIUS = np.sqrt(1.0 - D * D / 4.0)


def two_spheres(subdivisions=4, seed=0):
    """The unit icosphere and a copy turned at random (no vertex meets the other's edges)
    and moved by ``D`` along x; the copy's matrix."""
    turn = tf.random_rotation_matrix(np.random.default_rng(seed).random(3))
    return trimesh.creation.icosphere(subdivisions), tf.translation_matrix([D, 0.0, 0.0]) @ turn


def edge_length(mesh) -> float:
    return float(mesh.edges_unique_length.mean())


def assert_one_loop_on_circle(curves, mesh, centre_x=D / 2):
    assert len(curves) == 1
    loop = curves[0]
    assert np.allclose(loop[0], loop[-1]), "the circle closes"
    # Within 1% of the circle: in its plane and at its radius.
    assert np.abs(loop[:, 0] - centre_x).max() <= 0.01 * RADIUS
    assert np.abs(np.linalg.norm(loop[:, 1:], axis=1) - RADIUS).max() <= 0.01 * RADIUS
    # It covers the circle: 360 degrees, no gap between neighbours over 2 edge lengths.
    angle = np.sort(np.arctan2(loop[:, 2], loop[:, 1]))
    gaps = np.diff(np.r_[angle, angle[0] + 2 * np.pi])
    assert gaps.max() * RADIUS < 2.0 * edge_length(mesh)
    steps = np.linalg.norm(np.diff(loop, axis=0), axis=1)
    assert steps.max() < 2.0 * edge_length(mesh)


def test_two_spheres_meet_in_their_circle():
    sphere, placed = two_spheres()
    curves = intersection_curves(sphere, MeshCaster(sphere), np.linalg.inv(placed))
    assert_one_loop_on_circle(curves, sphere)
    # Every vertex is an edge of one sphere crossing a face of the other: both ways.
    other = (curves[0][:-1] - placed[:3, 3]) @ placed[:3, :3]  # the points in the copy's space
    on_a = np.abs(np.linalg.norm(curves[0][:-1], axis=1) - 1.0) < 0.01
    on_b = np.abs(np.linalg.norm(other, axis=1) - 1.0) < 0.01
    assert on_a.all() and on_b.all()


def test_placements_carry_through_instances_and_the_results_frame():
    """The guidance in a result's space (world: scaled 2x, moved) against an instance of a
    unit sphere scaled 2x and turned: the same circle, in the result's space."""
    sphere, placed = two_spheres(seed=3)
    to_world = tf.translation_matrix([1.0, -2.0, 0.5]) @ tf.scale_matrix(2.0)
    instance = Instance("other", to_world @ placed, MeshCaster(sphere))
    curves = IntersectionCurves(sphere)([instance], to_world)
    assert_one_loop_on_circle(curves, sphere)


def test_a_plane_through_a_cube_gives_trimesh_s_section():
    cube = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    normal = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    origin = np.array([0.05, 0.1, -0.08])
    # A large square (two triangles) in that plane.
    u = np.cross(normal, [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    corners = origin + 3.0 * np.array([-u - v, u - v, u + v, -u + v])
    plane = trimesh.Trimesh(corners, [[0, 1, 2], [0, 2, 3]], process=False)
    curves = intersection_curves(cube, MeshCaster(plane), np.eye(4))
    assert len(curves) == 1 and np.allclose(curves[0][0], curves[0][-1])
    ours = curves[0]
    section = trimesh.intersections.mesh_plane(cube, normal, origin)  # (k, 2, 3) segments
    t = np.linspace(0, 1, 50)[None, :, None]
    dense = (section[:, :1] + t * (section[:, 1:] - section[:, :1])).reshape(-1, 3)
    # Each way, every point lies on the other's polygon (to rounding).
    assert _distance_to_segments(ours, section).max() < 1e-9
    mine = np.stack([ours[:-1], ours[1:]], 1)
    assert _distance_to_segments(dense, mine).max() < 1e-9


def _distance_to_segments(points, segments):
    a, b = segments[:, 0], segments[:, 1]
    ab = b - a
    t = np.clip(np.einsum("pkj,kj->pk", points[:, None] - a, ab) / np.einsum("kj,kj->k", ab, ab), 0, 1)
    nearest = a + t[..., None] * ab
    return np.linalg.norm(points[:, None] - nearest, axis=2).min(1)


def test_far_apart_meshes_cost_no_query(monkeypatch):
    """A scene of 200k faces (ten instances of a 20k-face mesh) none of which touches the
    guidance: no ray is cast, no BVH is built, and it takes a few milliseconds."""
    calls = []
    first_hits = MeshCaster.first_hits
    monkeypatch.setattr(MeshCaster, "first_hits", lambda self, *a: calls.append(1) or first_hits(self, *a))
    big = trimesh.creation.icosphere(subdivisions=5)  # 20,480 faces
    cache = CasterCache()
    caster = cache.lazy("big", lambda: (big.vertices, big.faces))
    instances = [Instance(f"far {k}", tf.translation_matrix([5.0 + 3.0 * k, 4.0, 0.0]), caster)
                 for k in range(10)]
    guidance = trimesh.creation.icosphere(3)
    lines = IntersectionCurves(guidance)
    t0 = time.perf_counter()
    assert lines(instances, np.eye(4)) == []
    took = time.perf_counter() - t0
    assert calls == [] and cache.builds == 0 and not caster.is_built
    assert took < 0.05
    # Boxes that overlap while the surfaces do not (a sphere inside a larger one): rays, no line.
    inner = Instance("inside", tf.scale_matrix(0.9), MeshCaster(big))
    assert lines([inner], np.eye(4)) == [] and calls


def test_curves_are_computed_once_per_instance(monkeypatch):
    sphere, placed = two_spheres(3)
    instance = Instance("other", placed, MeshCaster(sphere))
    lines = IntersectionCurves(sphere)
    first = lines([instance], np.eye(4))
    calls = []
    first_hits = MeshCaster.first_hits
    monkeypatch.setattr(MeshCaster, "first_hits", lambda self, *a: calls.append(1) or first_hits(self, *a))
    again = lines([instance], np.eye(4))
    assert calls == [] and len(again) == 1 and again[0] is first[0]
    moved = Instance("other", tf.translation_matrix([0.05, 0.0, 0.0]) @ placed, instance.caster)
    assert len(lines([moved], np.eye(4))) == 1 and calls


@pytest.mark.parametrize("eye", [(0.4, -3.0, 1.2), (3.5, 0.5, 0.3)])
def test_what_a_camera_sees_of_the_circle(eye):
    """Seen from the side, the near half of the waist between the spheres; seen from beyond
    the second sphere, nothing (the sphere covers it). Every drawn point is the projection
    of a circle point the oracle sees, and every seen point away from where the verdict
    flips is drawn."""
    sphere, placed = two_spheres(2)
    other = sphere.copy().apply_transform(placed)
    curves = intersection_curves(sphere, MeshCaster(other), np.eye(4))
    camera = Camera.look_at(np.array(eye), np.array([D / 2, 0.0, 0.0]), width=200, height=200, fov=0.9)
    occluders = (MeshCaster(sphere), MeshCaster(other))
    drawn = visible_lines(curves, camera, occluders)
    loop = curves[0]
    per = np.ceil(np.linalg.norm(np.diff(camera.project(loop)[0], axis=0), axis=1) / 0.5).astype(int)
    dense = np.concatenate([np.linspace(a, b, n, endpoint=False)
                            for a, b, n in zip(loop[:-1], loop[1:], per)])
    scene = [Instance("a", np.eye(4), occluders[0]), Instance("b", np.eye(4), occluders[1])]
    seen = ~oracle(scene, camera.eye, dense, margin=1e-4 * np.linalg.norm(eye))[0]
    xy = camera.project(dense)[0]
    if eye[0] > 3:
        assert not seen.any() and drawn == []
        return
    assert 0.2 < seen.mean() < 0.8 and drawn
    ours = np.concatenate([p for p, _ in drawn])
    # Drawn points lie on the projections of seen points (within a pixel) ...
    near = np.linalg.norm(ours[:, None] - xy[seen][None], axis=2).min(1)
    assert near.max() < 1.0
    # ... and a seen point a few samples away from any flip is drawn.
    steady = seen & (np.convolve(~seen, np.ones(9), "same") == 0)
    covered = np.linalg.norm(xy[steady][:, None] - ours[None], axis=2).min(1)
    assert covered.max() < 1.0
