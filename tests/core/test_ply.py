"""PLY I/O in the 3DGS layout, checked against files written and read by plyfile itself."""
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from plyfile import PlyData, PlyElement

from core.gaussians import Gaussians, PlyFormatError, load_ply, save_ply

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

GAUSSIAN_FIELDS = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
                   + [f"f_rest_{i}" for i in range(45)]
                   + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])


def _reference_file(path, n=7, extra=(), drop=(), seed=0, dtype="f4"):
    """A 3DGS file written with plyfile alone, SH degree 3; returns the column values."""
    rng = np.random.default_rng(seed)
    names = [f for f in GAUSSIAN_FIELDS if f not in drop] + list(extra)
    values = {name: rng.normal(size=n).astype(np.float32) for name in names}
    data = np.empty(n, dtype=[(name, dtype) for name in names])
    for name in names:
        data[name] = values[name]
    PlyData([PlyElement.describe(data, "vertex")]).write(str(path))
    return values


def test_reads_a_3dgs_file_written_by_plyfile(tmp_path):
    path = tmp_path / "ref.ply"
    v = _reference_file(path, extra=["red", "filter_3d"])  # extra properties are ignored
    g = load_ply(path)
    assert g.n == 7 and g.sh_degree == 3 and g.sh_rest.shape == (7, 15, 3)
    col = lambda *names: np.stack([v[k] for k in names], 1)
    assert np.array_equal(g.means.numpy(), col("x", "y", "z"))
    assert np.array_equal(g.sh_dc.numpy(), col("f_dc_0", "f_dc_1", "f_dc_2"))
    assert np.array_equal(g.opacity_logits.numpy(), v["opacity"])
    assert np.array_equal(g.log_scales.numpy(), col("scale_0", "scale_1", "scale_2"))
    assert np.array_equal(g.quats.numpy(), col("rot_0", "rot_1", "rot_2", "rot_3"))
    # f_rest is channel-major: f_rest_{c*15 + k} is coefficient k of channel c.
    for c in range(3):
        for k in (0, 7, 14):
            assert g.sh_rest[3, k, c].item() == v[f"f_rest_{c * 15 + k}"][3]


def test_degree_zero_file_and_float64_properties(tmp_path):
    path = tmp_path / "dc.ply"
    v = _reference_file(path, drop=[f"f_rest_{i}" for i in range(45)], dtype="f8")
    g = load_ply(path)
    assert g.sh_rest is None and g.sh_degree == 0
    assert np.array_equal(g.means[:, 1].numpy(), v["y"])


def _random_gaussians(n=11, rest=8, seed=1):
    gen = torch.Generator().manual_seed(seed)
    r = lambda *shape: torch.randn(*shape, generator=gen)
    return Gaussians(r(n, 3), r(n, 3) - 3, r(n, 4), r(n), r(n, 3), r(n, rest, 3) if rest else None)


def test_our_file_in_plyfile(tmp_path):
    g = _random_gaussians()
    path = tmp_path / "ours.ply"
    save_ply(path, g)
    ply = PlyData.read(str(path))
    assert ply.byte_order == "<" and not ply.text
    el = ply["vertex"]
    expected = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
                + [f"f_rest_{i}" for i in range(24)]
                + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])
    assert [p.name for p in el.properties] == expected
    assert all(el[name].dtype == np.dtype("<f4") for name in expected)
    assert np.array_equal(el["z"], g.means[:, 2].numpy())
    assert np.array_equal(el["scale_1"], g.log_scales[:, 1].numpy())
    assert np.array_equal(el["rot_0"], g.quats[:, 0].numpy())  # w first
    assert np.array_equal(el["opacity"], g.opacity_logits.numpy())
    assert np.array_equal(el["f_rest_10"], g.sh_rest[:, 2, 1].numpy())  # green, coefficient 2
    assert np.all(el["nx"] == 0)


@pytest.mark.parametrize("rest", [0, 3, 15])
def test_round_trip_is_exact(tmp_path, rest):
    g = _random_gaussians(rest=rest)
    save_ply(tmp_path / "a.ply", g)
    back = load_ply(tmp_path / "a.ply")
    for name, value in g.tensors().items():
        assert torch.equal(getattr(back, name), value), name
    assert (back.sh_rest is None) == (rest == 0)


def test_plain_mesh_ply_is_rejected(tmp_path):
    import trimesh
    path = tmp_path / "mesh.ply"
    trimesh.creation.box().export(path)
    with pytest.raises(PlyFormatError, match="plain point/mesh PLY"):
        load_ply(path)


def test_missing_fields_are_named(tmp_path):
    path = tmp_path / "partial.ply"
    _reference_file(path, drop=["scale_2", "rot_3"])
    with pytest.raises(PlyFormatError, match="scale_2, rot_3"):
        load_ply(path)


def test_nan_and_bad_files(tmp_path):
    path = tmp_path / "nan.ply"
    n = 4
    data = np.zeros(n, dtype=[(k, "f4") for k in GAUSSIAN_FIELDS[:9] + GAUSSIAN_FIELDS[54:]])
    data["rot_0"] = 1
    data["opacity"][2] = np.nan
    PlyData([PlyElement.describe(data, "vertex")]).write(str(path))
    with pytest.raises(PlyFormatError, match="NaN or Inf in opacity"):
        load_ply(path)
    data["opacity"][2] = 0
    data["rot_0"][1] = 0
    PlyData([PlyElement.describe(data, "vertex")]).write(str(path))
    with pytest.raises(PlyFormatError, match="zero rotation"):
        load_ply(path)
    garbage = tmp_path / "garbage.ply"
    garbage.write_bytes(b"not a ply at all\n" * 4)
    with pytest.raises(PlyFormatError, match="not a readable PLY"):
        load_ply(garbage)
    truncated = tmp_path / "truncated.ply"
    save_ply(truncated, _random_gaussians())
    truncated.write_bytes(truncated.read_bytes()[:-40])
    with pytest.raises(PlyFormatError, match="not a readable PLY"):
        load_ply(truncated)
    with pytest.raises(PlyFormatError, match="no such file"):
        load_ply(tmp_path / "missing.ply")
    odd = tmp_path / "odd_rest.ply"
    _reference_file(odd, drop=[f"f_rest_{i}" for i in range(5, 45)])
    with pytest.raises(PlyFormatError, match="f_rest"):
        load_ply(odd)


def test_save_rejects_non_finite(tmp_path):
    g = _random_gaussians()
    g.means[0, 0] = math.inf
    with pytest.raises(ValueError, match="means"):
        save_ply(tmp_path / "x.ply", g)


def test_an_element_without_properties_is_refused_not_a_crash(tmp_path):
    """Found by tests/core/test_fuzz.py: a declared count of -1 without properties killed the
    process (SIGFPE in numpy's memory map; run in a subprocess, so a crash fails the test),
    and 10^12 rows without properties read for ever without one. Both are refused."""
    path = tmp_path / "empty_rows.ply"
    path.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex -1\nend_header\n")
    code = f"from core.gaussians.ply import load_ply, PlyFormatError\ntry:\n    load_ply({str(path)!r})\nexcept PlyFormatError as e:\n    print(e)"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert proc.returncode == 0 and "has count '-1'" in proc.stdout, proc.stderr
    path.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 1000000000000\nend_header\n")
    with pytest.raises(PlyFormatError, match="element 'vertex' has no properties"):
        load_ply(path)
