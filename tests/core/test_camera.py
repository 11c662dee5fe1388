"""core.camera against closed-form pinhole geometry and the paper's camera ranges."""
import math

import numpy as np
import pytest
import torch

from core.camera import Camera, CameraSampler, orbit_camera, project_many, test_views as views16


def test_pinhole_projection_closed_form():
    cam = Camera.look_at((0.0, -5.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 0.6, 200, 100)
    f = 100.0 / math.tan(0.3)  # half the larger side over tan(fov/2)
    pts = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 2.0, 0.5], [-0.3, -1.0, -0.2]])
    xy, depth = cam.project(pts)
    depth_expect = pts[:, 1] + 5.0
    assert np.allclose(depth, depth_expect)
    assert np.allclose(xy[:, 0], 100.0 + f * pts[:, 0] / depth_expect)
    assert np.allclose(xy[:, 1], 50.0 - f * pts[:, 2] / depth_expect)  # +z world is up = smaller y
    txy, tdepth = cam.project(torch.tensor(pts, dtype=torch.float64))
    assert np.allclose(txy.numpy(), xy) and np.allclose(tdepth.numpy(), depth)


def test_look_at_centres_the_target_and_keeps_up_upwards():
    rng = np.random.default_rng(0)
    for _ in range(10):
        eye, target = rng.normal(size=3) * 3, rng.normal(size=3) * 0.3
        cam = Camera.look_at(eye, target, (0.0, 0.0, 1.0), 0.5, 64, 48)
        xy, depth = cam.project(target[None])
        assert np.allclose(xy[0], [32.0, 24.0]) and depth[0] == pytest.approx(np.linalg.norm(target - eye))
        above, _ = cam.project((target + [0.0, 0.0, 0.1])[None])
        assert above[0, 1] < 24.0
        assert np.allclose(cam.c2w[:3, :3] @ cam.c2w[:3, :3].T, np.eye(3), atol=1e-12)
    with pytest.raises(ValueError, match="distinct"):
        Camera.look_at((1.0, 1.0, 1.0), (1.0, 1.0, 1.0))


def test_orbit_convention_and_antipodal():
    cam = orbit_camera(4.0, 90.0, 60.0)
    p, a = math.radians(60.0), math.radians(90.0)
    assert np.allclose(cam.eye, 4.0 * np.array([math.sin(p) * math.cos(a), math.sin(p) * math.sin(a), math.cos(p)]))
    anti = cam.antipodal()
    assert np.allclose(anti.eye, -cam.eye) and np.allclose(anti.forward, -cam.forward)
    assert (anti.fov, anti.width, anti.height) == (cam.fov, cam.width, cam.height)
    c = np.array([0.2, -0.1, 0.3])
    anti_c = cam.antipodal(c)
    assert np.allclose(anti_c.eye, 2 * c - cam.eye)
    assert np.allclose(anti_c.project(c[None])[0][0], [128.0, 128.0])


def test_the_16_test_views():
    cams = views16(64, 32)
    assert len(cams) == 16
    for i, cam in enumerate(cams):
        polar = 90.0 if i < 8 else 60.0
        az = 45.0 * (i % 8)
        assert np.linalg.norm(cam.eye) == pytest.approx(3.5)
        assert math.degrees(math.acos(cam.eye[2] / 3.5)) == pytest.approx(polar)
        assert math.degrees(math.atan2(cam.eye[1], cam.eye[0])) % 360 == pytest.approx(az, abs=1e-9)
        assert (cam.fov, cam.width, cam.height) == (0.55, 64, 32)


def test_camera_sampler_ranges_shrink_and_are_seeded():
    s = CameraSampler()
    (r0, f0) = s.ranges(0)
    assert r0 == (5.2, 5.5) and f0 == (0.32, 0.60)
    (r1, f1) = s.ranges(500)
    assert r1 == pytest.approx((5.2 * 0.95, 5.5 * 0.95)) and f1[0] == pytest.approx(0.32 * 0.75)
    (rn, fn) = s.ranges(10 ** 6)
    assert rn == (3.5, 5.0) and fn[0] == 0.16
    cams = s.sample(64, 0, torch.Generator().manual_seed(1), 32, 32)
    again = s.sample(64, 0, torch.Generator().manual_seed(1), 32, 32)
    assert all(np.array_equal(a.c2w, b.c2w) and a.fov == b.fov for a, b in zip(cams, again))
    jitter = math.sqrt(3) * s.eye_jitter
    for cam in cams:
        r = np.linalg.norm(cam.eye)
        assert 5.2 - jitter <= r <= 5.5 + jitter
        assert 0.32 <= cam.fov <= 0.60
        polar = math.degrees(math.acos(cam.eye[2] / r))
        assert 45.0 - 1.0 <= polar <= 105.0 + 1.0
        # it looks at the object centre, up to the target jitter
        xy, _ = cam.project(np.zeros((1, 3)))
        assert np.abs(xy[0] - 16.0).max() < 0.5 * cam.focal
    late = s.sample(32, 10 ** 6, torch.Generator().manual_seed(2), 32, 32)
    assert all(3.5 - jitter <= np.linalg.norm(c.eye) <= 5.0 + jitter and c.fov >= 0.16 for c in late)


def test_project_many_matches_each_camera():
    cams = [orbit_camera(3.5, az, 70.0, 0.5, 40, 30) for az in (0, 100, 200)]
    pts = torch.randn((5, 7, 3), generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    xy, depth = project_many(cams, pts)
    assert xy.shape == (3, 5, 7, 2) and depth.shape == (3, 5, 7)
    for i, cam in enumerate(cams):
        one_xy, one_depth = cam.project(pts)
        assert torch.allclose(xy[i], one_xy) and torch.allclose(depth[i], one_depth)
    with pytest.raises(ValueError, match="image size"):
        project_many([cams[0], cams[0].with_size(10, 10)], pts)


def test_bad_cameras_are_refused():
    with pytest.raises(ValueError, match="image size"):
        Camera(np.eye(4), 0.5, 0, 10)
    with pytest.raises(ValueError, match="image size"):
        Camera(np.eye(4), 0.5, 10, -3)
    with pytest.raises(ValueError, match="fov"):
        Camera(np.eye(4), 3.5, 10, 10)
    with pytest.raises(ValueError, match="NaN"):
        Camera(np.full((4, 4), np.nan), 0.5, 10, 10)
    with pytest.raises(ValueError, match="4x4"):
        Camera(np.eye(3), 0.5, 10, 10)
    with pytest.raises(ValueError, match="shape"):
        orbit_camera(3.5, 0, 90).project(np.zeros((4, 2)))
