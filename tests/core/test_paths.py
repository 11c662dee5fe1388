"""core.vector.paths: layout, sampling (closed forms) and initialisation."""
import numpy as np
import pytest
import torch

from core.vector.paths import VectorArt, bezier, init_from_points, random_init


def test_segments_share_end_points_and_close_loops():
    gen = torch.Generator().manual_seed(0)
    sketch = VectorArt(torch.randn((3, 7, 3), generator=gen), "sketch")  # two cubics per path
    seg = sketch.segments()
    assert seg.shape == (3, 2, 4, 3) and sketch.n_segments == 2
    assert torch.equal(seg[:, 0, 3], seg[:, 1, 0])
    icon = VectorArt(torch.randn((2, 12, 3), generator=gen), "icon")
    seg = icon.segments()
    assert seg.shape == (2, 4, 4, 3)
    assert torch.equal(seg[:, 3, 3], icon.points[:, 0])  # the loop returns to its start
    assert all(torch.equal(seg[:, i, 3], seg[:, i + 1, 0]) for i in range(3))


def test_sample_hits_the_ends_and_the_bernstein_form():
    gen = torch.Generator().manual_seed(1)
    pts = torch.randn((4, 4, 3), generator=gen, dtype=torch.float64)
    art = VectorArt(pts, "sketch")
    s = art.sample(5)
    assert torch.allclose(s[:, 0], pts[:, 0]) and torch.allclose(s[:, -1], pts[:, 3])
    t = 0.25
    expect = ((1 - t) ** 3 * pts[:, 0] + 3 * (1 - t) ** 2 * t * pts[:, 1]
              + 3 * (1 - t) * t ** 2 * pts[:, 2] + t ** 3 * pts[:, 3])
    assert torch.allclose(s[:, 1], expect)
    assert torch.allclose(bezier(pts, torch.tensor([t], dtype=torch.float64))[:, 0], expect)
    icon = VectorArt(torch.randn((2, 12, 3), generator=gen, dtype=torch.float64), "icon")
    s = icon.sample(8)  # closed: k points, the repeated end left out, 2 per segment
    assert s.shape == (2, 8, 3) and torch.allclose(s[:, 0], icon.points[:, 0])
    assert torch.allclose(s[:, 2], icon.points[:, 3])
    with pytest.raises(ValueError, match="k must be"):
        art.sample(0)


def test_arclength_sampling_is_even_on_a_straight_cubic():
    # a straight cubic with bunched control points: uniform t gives uneven spacing
    x = torch.tensor([0.0, 0.05, 0.1, 2.0], dtype=torch.float64)
    pts = torch.stack([x, 0.5 * x, torch.zeros(4, dtype=torch.float64)], -1)[None]
    art = VectorArt(pts, "sketch")
    length = float(np.hypot(2.0, 1.0))  # closed form: the chord of a straight curve
    even = art.sample_arclength(11, dense=256)[0]
    gaps = (even[1:] - even[:-1]).norm(dim=-1)
    assert torch.allclose(gaps, torch.full_like(gaps, length / 10), rtol=1e-3)
    uniform_gaps = (art.sample(11)[0][1:] - art.sample(11)[0][:-1]).norm(dim=-1)
    assert uniform_gaps.max() / uniform_gaps.min() > 3
    pts.requires_grad_(True)
    VectorArt(pts, "sketch").sample_arclength(8).sum().backward()
    assert pts.grad is not None and torch.isfinite(pts.grad).all()


def test_init_from_points_shapes_determinism_and_rules():
    gen = torch.Generator().manual_seed(0)
    cloud = torch.randn((3000, 3), generator=gen).numpy()
    cloud /= np.linalg.norm(cloud, axis=1, keepdims=True)  # points on the unit sphere
    a = init_from_points(cloud, 40, "sketch", torch.Generator().manual_seed(5))
    b = init_from_points(cloud, 40, "sketch", torch.Generator().manual_seed(5))
    c = init_from_points(cloud, 40, "sketch", torch.Generator().manual_seed(6))
    assert a.points.shape == (40, 4, 3) and torch.equal(a.points, b.points) and not torch.equal(a.points, c.points)
    # fresh strokes start at a seed near the cloud and are tiny (steps of at most 0.011 per axis)
    assert np.all(np.abs(np.linalg.norm(a.points[:, 0].numpy(), axis=1) - 1.0) < 0.05)
    assert (a.points[:, 1:] - a.points[:, :-1]).abs().max() <= 0.011 + 1e-6
    icons = init_from_points(cloud, 16, "icon", torch.Generator().manual_seed(5))
    assert icons.points.shape == (16, 12, 3) and icons.colors.shape == (16, 4)
    radius = (icons.points - icons.points.mean(1, keepdim=True)).norm(dim=-1)
    assert torch.allclose(radius, torch.full_like(radius, 0.1), atol=1e-5)
    # seeds spread out: farthest-point sampling keeps them apart
    seeds = a.points[:, 0].numpy()
    d = np.linalg.norm(seeds[:, None] - seeds[None], axis=-1) + np.eye(40) * 9
    assert d.min() > 0.2
    with pytest.raises(ValueError, match="empty"):
        init_from_points(np.full((10, 3), np.nan), 4)
    with pytest.raises(ValueError, match="n_paths"):
        init_from_points(cloud, 0)
    with pytest.raises(ValueError, match="style"):
        init_from_points(cloud, 3, "comic")


def test_random_init_inside_the_sphere_and_seeded():
    a = random_init(50, "sketch", torch.Generator().manual_seed(2), radius=0.5)
    b = random_init(50, "sketch", torch.Generator().manual_seed(2), radius=0.5)
    assert a.points.shape == (50, 4, 3) and torch.equal(a.points, b.points)
    assert a.points[:, 0].norm(dim=-1).max() <= 0.5 + 1e-6
    icon = random_init(7, "icon", torch.Generator().manual_seed(2))
    assert icon.points.shape == (7, 12, 3) and icon.closed


def test_bad_paths_are_refused():
    with pytest.raises(ValueError, match="style"):
        VectorArt(torch.zeros((1, 4, 3)), "cartoon")
    with pytest.raises(ValueError, match="3\\*n_segments"):
        VectorArt(torch.zeros((1, 5, 3)), "sketch")
    with pytest.raises(ValueError, match="3\\*n_segments"):
        VectorArt(torch.zeros((1, 13, 3)), "icon")
    with pytest.raises(ValueError, match="NaN"):
        VectorArt(torch.tensor([[[0.0, 0, 0], [1, 1, float("nan")], [0, 0, 0], [1, 1, 1]]]))
    with pytest.raises(ValueError, match="colors"):
        VectorArt(torch.zeros((2, 4, 3)), colors=torch.zeros((2, 3)))
    with pytest.raises(ValueError, match="stroke width"):
        VectorArt(torch.zeros((2, 4, 3)), stroke_width=0.0)
    with pytest.raises(ValueError, match="points must be"):
        VectorArt(torch.zeros((4, 3)))
