"""core.vector.bezier: Blender's handle layout round-trips the control points; an icon's Coons
fill is bounded by its loop's own cubics (evaluated by core.vector.paths.bezier, the trainer's)."""
import numpy as np
import pytest
import torch

from core.vector.bezier import COONS_GRID, bezier_arrays, coons_patches, from_bezier
from core.vector.paths import bezier


@pytest.mark.parametrize("closed, m", [(False, 4), (False, 10), (True, 12), (True, 6)])
def test_handles_round_trip(closed, m):
    points = np.random.default_rng(m).normal(size=(5, m, 3))
    co, left, right = bezier_arrays(points, closed)
    assert co.shape == left.shape == right.shape == (5, m // 3 if closed else (m - 1) // 3 + 1, 3)
    np.testing.assert_array_equal(from_bezier(co, left, right, closed), points)
    if not closed:  # the unused outer handles mirror the inner ones
        np.testing.assert_allclose(left[:, 0], 2 * points[:, 0] - points[:, 1])


def test_coons_patch_boundaries_are_the_loop():
    points = np.random.default_rng(0).normal(size=(3, 12, 3))
    verts, quads = coons_patches(points)
    g = COONS_GRID
    grid = verts.reshape(3, g + 1, g + 1, 3)                  # [path, u, v]
    loop = np.concatenate([points, points[:, :1]], 1)
    t = torch.linspace(0.0, 1.0, g + 1, dtype=torch.float64)
    seg = [bezier(torch.as_tensor(loop[:, 3 * j:3 * j + 4]), t).numpy() for j in range(4)]
    np.testing.assert_allclose(grid[:, :, 0], seg[0], atol=1e-12)          # bottom: segment 0
    np.testing.assert_allclose(grid[:, -1, :], seg[1], atol=1e-12)         # right: segment 1
    np.testing.assert_allclose(grid[:, ::-1, -1], seg[2], atol=1e-12)      # top: segment 2 reversed
    np.testing.assert_allclose(grid[:, 0, ::-1], seg[3], atol=1e-12)       # left: segment 3 reversed
    assert quads.shape == (3 * g * g, 4) and quads.max() == verts.reshape(-1, 3).shape[0] - 1


def test_a_flat_loop_fills_flat_and_other_loops_are_refused():
    square = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [3, 1, 0], [3, 2, 0],
                       [3, 3, 0], [2, 3, 0], [1, 3, 0], [0, 3, 0], [0, 2, 0], [0, 1, 0]], float)
    verts, _ = coons_patches(square[None])
    assert np.abs(verts[..., 2]).max() == 0.0
    assert verts[..., :2].min() == 0.0 and verts[..., :2].max() == 3.0
    with pytest.raises(ValueError, match="4 cubic segments"):
        coons_patches(square[None, :9])
