"""core.vector.pencil: the SVG's pieces as polylines within a pixel tolerance of the projected
curves. Oracles: ``VectorArt.sample`` (torch's own Bézier evaluation) densely along each
path, and ``core.vector.svg.visibility_pieces`` for the split."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from core.camera import Camera
from core.vector.paths import VectorArt
from core.vector.pencil import path_points, piece_polylines
from core.vector.svg import visibility_pieces


def camera(width=256):
    return Camera.look_at((0.0, -3.0, 0.4), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 0.8, width, width)


def art(segments=2, n=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    pts = torch.rand((n, 3 * segments + 1, 3), generator=g, dtype=torch.float64) * 1.6 - 0.8
    return VectorArt(pts, "sketch")


def _distance_to_polyline(q: np.ndarray, line: np.ndarray) -> np.ndarray:
    a, b = line[:-1], line[1:]
    ab = b - a
    t = np.clip(((q[:, None] - a[None]) * ab[None]).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-300), 0, 1)
    near = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(q[:, None] - near, axis=-1).min(1)


def test_path_points_are_the_curves():
    a = art(segments=3)
    u = np.linspace(0.0, 3.0, 50)
    want = a.sample(50).numpy()
    for i in range(a.n_paths):
        np.testing.assert_allclose(path_points(a.points[i].numpy(), False, u), want[i], atol=1e-12)


@pytest.mark.parametrize("tolerance", [0.5, 0.1])
def test_polylines_stay_within_the_tolerance_of_the_projected_curves(tolerance):
    a, cam = art(), camera()
    lines = piece_polylines(a, cam, tolerance_px=tolerance)
    dense = a.sample(4000).numpy()
    worst = 0.0
    for line in lines:
        xy = cam.project(line.points)[0]
        truth = cam.project(dense[line.index])[0]
        worst = max(worst, float(_distance_to_polyline(truth, xy).max()))
    assert worst <= tolerance * 1.05
    # Adaptive: a tighter tolerance takes more points, a straight stroke few.
    assert sum(len(l.points) for l in lines) > 6 * 8
    straight = VectorArt(torch.tensor([[[0.0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [0.3, 0, 0]]]), "sketch")
    assert len(piece_polylines(straight, cam, tolerance_px=tolerance)[0].points) == 5


def test_pieces_are_the_svgs():
    a, cam = art(), camera()
    rng = np.random.default_rng(1)
    visible = rng.random((a.n_paths, 32)) < 0.6
    lines = piece_polylines(a, cam, visible)
    want = [(i, u0, u1, shown) for i, p in enumerate(visibility_pieces(visible, a)) for u0, u1, shown in p]
    assert [(l.index, l.shown) for l in lines] == [(i, s) for i, _, _, s in want]
    ctrl = a.points.numpy()
    for line, (i, u0, u1, _) in zip(lines, want):
        np.testing.assert_allclose(line.points[[0, -1]], path_points(ctrl[i], False, np.array([u0, u1])))
        np.testing.assert_allclose(line.depth, cam.project(line.points)[1])


def test_a_bad_tolerance_is_refused():
    with pytest.raises(ValueError, match="tolerance_px"):
        piece_polylines(art(), camera(), tolerance_px=0.0)
