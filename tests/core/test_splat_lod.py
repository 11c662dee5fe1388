"""Small Gaussians merged per cell for a capture of millions (``core.gaussians.splat_lod``): the merged
Gaussian has the moments of those it replaces (closed form), larger and lone ones stay as
they were, and a render of the merged splat matches the original's."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from core.camera import Camera
from core.gaussians import Gaussians, matrix_to_quat, render
from core.guidance import splat as splat_module
from core.guidance.splat import SplatGuidance
from core.gaussians.splat_lod import merge_small

torch.set_num_threads(2)


def _gaussians(means, sigmas, opacities, colours):
    n = len(means)
    return Gaussians.from_numpy({
        "means": np.asarray(means, float), "log_scales": np.log(np.asarray(sigmas, float)),
        "quats": np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)),
        "opacity_logits": np.log(np.asarray(opacities) / (1 - np.asarray(opacities))),
        "sh_dc": np.asarray(colours, float)}, dtype=torch.float64)


def test_two_small_gaussians_in_a_cell_become_one_with_their_moments():
    a, b = np.array([0.1, 0.2, 0.3]), np.array([0.14, 0.2, 0.3])
    g = _gaussians([a, b, [0.9, 0.9, 0.9], [0.5, 0.5, 0.5]],
                   [[0.01, 0.01, 0.002], [0.01, 0.01, 0.002], [0.01] * 3, [0.3, 0.3, 0.3]],
                   [0.6, 0.3, 0.8, 0.9], [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]])
    m = merge_small(g, 0.1)
    assert m.n == 3
    # The lone small one (0.9, 0.9, 0.9) and the large one are kept exactly.
    for i in (2, 3):
        j = int(np.argmin(np.linalg.norm(m.means.numpy() - g.means[i].numpy(), axis=1)))
        for name, value in g.tensors().items():
            assert torch.equal(m.tensors()[name][j], value[i])
    j = int(np.argmin(np.linalg.norm(m.means.numpy() - 0.5 * (a + b), axis=1)))
    w = np.array([0.6, 0.3]) / 0.9
    mu = w[0] * a + w[1] * b
    spread = w[0] * np.outer(a - mu, a - mu) + w[1] * np.outer(b - mu, b - mu)
    cov = np.diag([1e-4, 1e-4, 4e-6]) + spread
    assert np.allclose(m.means[j].numpy(), mu, atol=1e-12)
    assert np.allclose(m.covariances()[j].numpy(), cov, atol=1e-12)
    assert m.opacities()[j].item() == pytest.approx(1 - 0.4 * 0.7, abs=1e-9)
    assert np.allclose(m.sh_dc[j].numpy(), [w[0], w[1], 0.0], atol=1e-12)
    with pytest.raises(ValueError, match="positive"):
        merge_small(g, 0.0)


def test_a_merged_dense_surface_renders_as_the_original():
    """120k tiny discs on a wavy sheet (a capture's density), seen at 128 px."""
    rng = np.random.default_rng(0)
    n = 120_000
    xy = rng.uniform(-0.8, 0.8, (n, 2))
    z = 0.1 * np.sin(3 * xy[:, 0])
    normal = np.stack([-0.3 * np.cos(3 * xy[:, 0]), np.zeros(n), np.ones(n)], 1)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    t1 = np.cross(normal, [0.0, 1.0, 0.0])
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    frames = np.stack([t1, np.cross(normal, t1), normal], 2)
    g = Gaussians.from_numpy({"means": np.c_[xy, z], "log_scales": np.log(np.tile([0.004, 0.004, 0.0004], (n, 1))),
                              "quats": matrix_to_quat(frames), "opacity_logits": np.full(n, 2.0),
                              "sh_dc": rng.normal(0.0, 0.3, (n, 3))})
    m = merge_small(g, 0.0075)
    assert m.n < 0.4 * g.n
    camera = Camera.look_at((0.4, -1.5, 3.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 0.55, 128, 128)
    with torch.no_grad():
        before, after = render(g, camera), render(m, camera)
    mask, merged_mask = before["alpha"].numpy() > 0.5, after["alpha"].numpy() > 0.5
    assert (mask ^ merged_mask).sum() <= 0.01 * mask.sum()
    both = mask & merged_mask
    pixel = 3.3 * 2 * np.tan(0.275) / 128  # a pixel's footprint at the sheet
    assert np.percentile(np.abs(before["depth"].numpy() - after["depth"].numpy())[both], 99) < 0.5 * pixel


def test_a_large_capture_is_rendered_merged_and_kept_whole(monkeypatch):
    from test_guidance import sphere_gaussians

    g = sphere_gaussians(30_000)
    monkeypatch.setattr(splat_module, "MERGE_ABOVE", 10_000)
    monkeypatch.setattr(splat_module, "MERGE_CELL", 0.05)
    phases = []
    guidance = SplatGuidance(g, progress=lambda phase, done, total: phases.append(phase))
    assert "merge" in phases and phases.index("merge") < phases.index("flatten")
    assert guidance.gaussians.n == g.n            # the result keeps every Gaussian
    assert guidance.render(Camera.look_at((0, 0, 3.5), (0, 0, 0), (0, 1, 0), 0.55, 32, 32))["alpha"].max() > 0.9
    assert guidance._surface.n < 0.5 * g.n        # what is rendered is merged


def test_view_progress_never_counts_past_its_total(monkeypatch):
    """Views built beyond the pool and the extra ones (line and test views) grow the total:
    the panel never shows '5/4'."""
    from test_guidance import sphere_gaussians

    monkeypatch.setattr(splat_module, "EXTRA_VIEWS", 1)
    reports = []
    guidance = SplatGuidance(sphere_gaussians(2_000), camera_pool=3,
                             progress=lambda phase, done, total: reports.append((phase, done, total)))
    for azimuth in range(0, 360, 60):  # 6 views: 2 more than the pool and the extra one
        guidance.buffers(Camera.look_at((3.5 * np.cos(np.radians(azimuth)), 3.5 * np.sin(np.radians(azimuth)), 1.0),
                                        (0, 0, 0), (0, 0, 1), 0.55, 32, 32))
    views = [(done, total) for phase, done, total in reports if phase == "views"]
    assert max(done for done, _ in views) >= 6
    assert all(done <= total for done, total in views) and views[0][1] == 4
