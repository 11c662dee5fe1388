"""Splat files as capture tools write them: ``.splat`` records packed with ``struct`` (the
antimatter15 layout, not our reader's dtype) and 3DGS .ply of every SH degree written by
plyfile; bad files are refused with a message that says what is wrong."""
from __future__ import annotations

import struct

import numpy as np
import pytest
from plyfile import PlyData, PlyElement

from core.gaussians.ply import PlyFormatError
from core.gaussians.splat_file import load_capture, load_splat


def _records(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    pos = rng.normal(size=(n, 3)).astype(np.float32)
    scale = rng.uniform(0.01, 0.2, (n, 3)).astype(np.float32)
    rgba = rng.integers(0, 256, (n, 4)).astype(np.uint8)
    rot = rng.integers(0, 256, (n, 4)).astype(np.uint8)
    rot[:, 0] = rng.integers(200, 256, n)  # never all 128 (a zero quaternion)
    return pos, scale, rgba, rot


def _write(path, pos, scale, rgba, rot) -> None:
    with open(path, "wb") as fh:
        for p, s, c, r in zip(pos, scale, rgba, rot):
            fh.write(struct.pack("<3f3f4B4B", *p, *s, *c, *r))


def test_a_splat_file_reads_as_its_bytes_say(tmp_path):
    pos, scale, rgba, rot = _records(300)
    path = tmp_path / "scene.splat"
    _write(path, pos, scale, rgba, rot)
    assert path.stat().st_size == 32 * 300
    g = load_capture(path)
    assert g.n == 300 and g.sh_degree == 0
    assert np.array_equal(g.means.numpy(), pos)
    assert np.allclose(g.scales().numpy(), scale, rtol=1e-5)
    inner = (rgba[:, 3] > 0) & (rgba[:, 3] < 255)
    assert np.allclose(g.opacities().numpy()[inner], rgba[inner, 3] / 255.0, atol=1e-5)
    assert np.all((g.opacities().numpy() > 0) & (g.opacities().numpy() < 1))
    assert np.allclose(g.colors().numpy(), rgba[:, :3] / 255.0, atol=1e-5)
    q = (rot.astype(np.float64) - 128.0) / 128.0
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    r = g.rotations().double().numpy()
    w, x, y, z = q.T
    assert np.allclose(r[:, 0, 0], 1 - 2 * (y ** 2 + z ** 2), atol=1e-5)
    assert np.allclose(r[:, 2, 1], 2 * (y * z + w * x), atol=1e-5)


def test_a_truncated_or_broken_splat_file_is_refused_by_name(tmp_path):
    pos, scale, rgba, rot = _records(10)
    path = tmp_path / "cut.splat"
    _write(path, pos, scale, rgba, rot)
    path.write_bytes(path.read_bytes()[:-7])
    with pytest.raises(PlyFormatError, match="truncated after 9 Gaussians"):
        load_splat(path)
    (tmp_path / "empty.splat").write_bytes(b"")
    with pytest.raises(PlyFormatError, match="empty"):
        load_capture(tmp_path / "empty.splat")
    scale[3] = 0.0
    rot[5] = 128
    _write(path, pos, scale, rgba, rot)
    with pytest.raises(PlyFormatError, match="scale <= 0"):
        load_splat(path)
    scale[3] = 0.1
    _write(path, pos, scale, rgba, rot)
    with pytest.raises(PlyFormatError, match="zero rotation"):
        load_splat(path)
    with pytest.raises(PlyFormatError, match=r"\.ply or \.splat"):
        load_capture(tmp_path / "scene.obj")


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_every_sh_degree_of_a_plyfile_splat_loads(tmp_path, degree):
    n, rest = 40, (0, 9, 24, 45)[degree]
    rng = np.random.default_rng(degree)
    names = ["x", "y", "z", *[f"f_dc_{i}" for i in range(3)], *[f"f_rest_{i}" for i in range(rest)],
             "opacity", *[f"scale_{i}" for i in range(3)], *[f"rot_{i}" for i in range(4)]]
    data = np.empty(n, dtype=[(k, "<f4") for k in names])
    for k in names:
        data[k] = rng.normal(size=n)
    data["rot_0"] = rng.uniform(2.0, 5.0, n)  # unnormalised, as raw trainers store them
    path = tmp_path / f"sh{degree}.ply"
    PlyData([PlyElement.describe(data, "vertex")]).write(str(path))
    g = load_capture(path)
    assert g.sh_degree == degree
    if degree:
        coefficients = rest // 3
        assert np.array_equal(g.sh_rest[:, :, 2].numpy(),
                              np.stack([data[f"f_rest_{2 * coefficients + i}"] for i in range(coefficients)], 1))
    r = g.rotations().double().numpy()
    assert np.allclose(r @ r.transpose(0, 2, 1), np.eye(3), atol=1e-5)
