"""Captures as they come (issue 21): the object cut from floaters and ground, the Detail
setting, and files as raw trainers write them. Oracles: the construction of a capture-like
splat (which Gaussians are the object's), closed forms of depth maps, plyfile itself."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh
from plyfile import PlyData, PlyElement

from core.camera import Camera
from core.gaussians.capture import crop_box, object_mask
from core.gaussians.ply import load_ply
from core.gaussians.synthetic_capture import capture_like
from core.guidance.base import fit_unit_sphere
from core.guidance.detail import OBJECT_SIZE, detail_depth, detail_px
from core.guidance.splat import SplatGuidance
from core.visibility.contours import depth_contours, sample_cubics


def _parts(n, bumps, floaters):
    """Index ranges of a capture_like splat: surface, bumps, floaters, ground."""
    edges = np.cumsum([0, n, 8 * bumps, floaters])
    return [slice(a, b) for a, b in zip(edges[:-1], edges[1:])] + [slice(edges[-1], None)]


@pytest.fixture(scope="module")
def torus():
    return trimesh.creation.torus(major_radius=1.0, minor_radius=0.35)


def test_floaters_and_ground_are_dropped_and_the_object_kept(torus):
    n, bumps, floaters = 6000, 30, 150
    g = capture_like(torus, n=n, bumps=bumps, floaters=floaters)
    keep = object_mask(g.means.numpy(), g.opacities().numpy())
    surface, _, air, ground = _parts(n, bumps, floaters)
    assert keep[surface].mean() > 0.95
    assert keep[air].sum() == 0
    assert keep[ground].mean() < 0.01
    assert keep[ground].size == n // 2


def test_kept_ground_and_floaters_when_asked(torus):
    n, bumps, floaters = 4000, 0, 100
    g = capture_like(torus, n=n, bumps=bumps, floaters=floaters)
    keep = object_mask(g.means.numpy(), g.opacities().numpy(), floaters=False, ground=False)
    assert keep.all()  # every Gaussian is opaque enough and inside: nothing else drops them


def test_a_box_face_is_not_a_ground():
    box = trimesh.creation.box(extents=(1.0, 1.0, 0.6))
    g = capture_like(box, n=6000, bumps=0, floaters=0, ground=False)
    keep = object_mask(g.means.numpy(), g.opacities().numpy())
    assert keep.mean() > 0.99


def test_crop_keeps_exactly_the_box():
    rng = np.random.default_rng(0)
    means = rng.uniform(-2.0, 2.0, (5000, 3))
    keep = object_mask(means, np.ones(len(means)), crop=crop_box((-1.0, -0.5, 0.0), (1.0, 1.5, 2.0)),
                       floaters=False, ground=False)
    inside = np.all((means >= (-1.0, -0.5, 0.0)) & (means <= (1.0, 1.5, 2.0)), axis=1)
    assert np.array_equal(keep, inside)
    with pytest.raises(ValueError):
        crop_box((0, 0, 0), (1, -1, 1))


def test_the_guidance_frames_the_object_not_the_capture(torus):
    g = capture_like(torus, n=6000, bumps=30, floaters=150)
    guidance = SplatGuidance(g, style="sketch")
    centre, scale = fit_unit_sphere(torus.vertices)
    assert np.linalg.norm(guidance.transform[:3, 3] - centre) < 0.05 * scale
    assert abs(guidance.transform[0, 0] / scale - 1.0) < 0.06
    with pytest.raises(ValueError, match="detail"):
        SplatGuidance(g, style="sketch", detail=0.7)
    with pytest.raises(ValueError, match="crop"):
        SplatGuidance(g, style="sketch", crop=(1.0, 2.0))


def _plane_view(size=128):
    camera = Camera.look_at((0.0, 0.0, 3.5), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 0.55, size, size)
    return camera, np.full((size, size), 3.5), np.ones((size, size), dtype=bool)


def test_detail_removes_narrow_bumps_and_keeps_a_wide_step():
    camera, depth, mask = _plane_view()
    d = depth.copy()
    d[40:43, 30:38] -= 0.08     # a sprinkle: 3 px wide, nearer by 4% of the object's size
    d[70:, :] -= 0.5            # a wide terrace, a step far above the detail
    smooth, kept = detail_depth(d, mask, camera, 0.025)
    assert detail_px(camera, 0.025) > 3.0
    assert kept.all()
    assert np.abs(smooth[36:47, 26:42] - 3.5).max() < 1e-3
    assert np.abs(smooth[:66, :] - 3.5).max() < 1e-3 and np.abs(smooth[74:, :] - 3.0).max() < 1e-3


def _disc_with_sprinkles(size=160):
    """A disc of radius 50 px nearer than the background plane, with 16 sprinkles on it
    (3 x 8 px, 8 px apart; the default detail spans 4 px here)."""
    camera = Camera.look_at((0.0, 0.0, 3.5), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 0.55, size, size)
    yy, xx = np.mgrid[:size, :size] + 0.5
    disc = np.hypot(xx - 80, yy - 80) < 50
    depth = np.where(disc, 3.0, 3.6)
    for x in range(52, 100, 16):
        for y in range(52, 100, 11):
            depth[y:y + 3, x:x + 8] -= 0.1
    return camera, depth, np.ones((size, size), dtype=bool)


def test_sprinkles_are_no_contours_at_the_default_detail():
    camera, depth, mask = _disc_with_sprinkles()
    raw = depth_contours(depth, mask, camera)
    drawn = depth_contours(depth, mask, camera, detail=0.025)
    assert len(raw) > 10          # every sprinkle traced without the Detail
    assert len(drawn) == 1        # the disc's edge alone
    points = sample_cubics(drawn[0], 8).reshape(-1, 2)
    assert np.abs(np.hypot(points[:, 0] - 80, points[:, 1] - 80) - 50).max() < 1.5


def test_raw_trainer_files_load(tmp_path):
    """SH degree 3, unnormalised quaternions and extra properties, as gsplat writes them."""
    rng = np.random.default_rng(1)
    n = 50
    names = ["x", "y", "z", "nx", "ny", "nz", *[f"f_dc_{i}" for i in range(3)],
             *[f"f_rest_{i}" for i in range(45)], "opacity", *[f"scale_{i}" for i in range(3)],
             *[f"rot_{i}" for i in range(4)], "filter_3D", "semantic"]
    data = np.empty(n, dtype=[(k, "<f4") for k in names])
    for k in names:
        data[k] = rng.normal(size=n)
    data["rot_0"] = rng.uniform(0.5, 4.0, n)  # norms far from 1
    path = tmp_path / "raw.ply"
    PlyData([PlyElement.describe(data, "vertex")]).write(str(path))
    g = load_ply(path)
    stored = PlyData.read(str(path))["vertex"]
    assert np.array_equal(g.means.numpy(), np.stack([stored[k] for k in "xyz"], 1))
    assert g.sh_rest.shape == (n, 15, 3)
    assert np.array_equal(g.sh_rest[:, :, 1].numpy(), np.stack([stored[f"f_rest_{15 + i}"] for i in range(15)], 1))
    r = g.rotations().double().numpy()
    assert np.allclose(r @ r.transpose(0, 2, 1), np.eye(3), atol=1e-5)
    q = np.stack([stored[f"rot_{i}"] for i in range(4)], 1).astype(np.float64)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x = q[:, 0], q[:, 1]
    assert np.allclose(r[:, 0, 0], 1 - 2 * (q[:, 2] ** 2 + q[:, 3] ** 2), atol=1e-5)
    assert np.allclose(r[:, 2, 1], 2 * (q[:, 2] * q[:, 3] + w * x), atol=1e-5)


def test_detail_scale_follows_the_camera():
    near = Camera.look_at((0.0, 0.0, 2.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 0.55, 256, 256)
    far = Camera.look_at((0.0, 0.0, 4.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 0.55, 256, 256)
    assert detail_px(near, 0.05) == pytest.approx(2.0 * detail_px(far, 0.05))
    assert detail_px(far, 0.05) == pytest.approx(0.05 * OBJECT_SIZE * 128 / math.tan(0.275) / 4.0)


def test_strokes_through_empty_space_are_dropped(torus):
    from core.vector.paths import VectorArt

    guidance = SplatGuidance(capture_like(torus, n=6000, bumps=0, floaters=50), style="sketch")
    to_normalised = np.linalg.inv(guidance.transform)
    along = np.stack([np.full(4, 1.0), np.linspace(-0.1, 0.1, 4), np.full(4, 0.35)], 1)  # on the tube's top
    across = np.stack([np.linspace(-1.0, 1.0, 4), np.zeros(4), np.full(4, 0.35)], 1)   # over the hole
    points = np.stack([along, across]) @ to_normalised[:3, :3].T + to_normalised[:3, 3]
    art = VectorArt(torch.as_tensor(points, dtype=torch.float32), "sketch")
    kept = guidance.strokes_on_object(art)
    assert kept.n_paths == 1
    assert np.allclose(kept.points.numpy(), points[0], atol=1e-6)
