"""3D Gaussian splats as .ply files in the layout of the original 3DGS code.

One ``vertex`` element, float32, binary little endian, with the properties
``x y z nx ny nz f_dc_0..2 f_rest_0..(3M-1) opacity scale_0..2 rot_0..3``:
normals are written as zeros (ignored on load), ``f_dc`` is the SH DC term per RGB channel,
``f_rest`` the higher SH coefficients channel-major (the M coefficients of R, then G, then B),
``opacity`` the logit of the opacity, ``scale_*`` log standard deviations, ``rot_*`` a
quaternion w x y z. Files from other 3DGS tools load (extra properties are ignored); anything
else raises ``PlyFormatError`` saying what is wrong.
"""
from __future__ import annotations

import os

import numpy as np
import torch
from plyfile import PlyData, PlyElement

from .gaussian_model import Gaussians

__all__ = ["save_ply", "load_ply", "PlyFormatError"]

_BASE = ["x", "y", "z"]
_GAUSSIAN = ["f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2",
             "rot_0", "rot_1", "rot_2", "rot_3"]
_REST_COUNTS = (0, 9, 24, 45)  # f_rest_* properties for SH degree 0..3


class PlyFormatError(ValueError):
    """A .ply file that is not a readable 3D Gaussian splat in the 3DGS layout."""


def save_ply(path, g) -> None:
    """Write Gaussians ``g`` to ``path`` (see the module doc for the layout)."""
    g.check_finite()
    d = g.to_numpy()
    n = g.n
    columns = [("x", d["means"][:, 0]), ("y", d["means"][:, 1]), ("z", d["means"][:, 2])]
    columns += [(name, np.zeros(n, np.float32)) for name in ("nx", "ny", "nz")]
    columns += [(f"f_dc_{i}", d["sh_dc"][:, i]) for i in range(3)]
    if "sh_rest" in d:
        rest = d["sh_rest"].transpose(0, 2, 1).reshape(n, -1)  # (N, 3, M): channel-major
        columns += [(f"f_rest_{i}", rest[:, i]) for i in range(rest.shape[1])]
    columns += [("opacity", d["opacity_logits"])]
    columns += [(f"scale_{i}", d["log_scales"][:, i]) for i in range(3)]
    columns += [(f"rot_{i}", d["quats"][:, i]) for i in range(4)]
    data = np.empty(n, dtype=[(name, "<f4") for name, _ in columns])
    for name, values in columns:
        data[name] = values
    PlyData([PlyElement.describe(data, "vertex")], text=False, byte_order="<").write(os.fspath(path))


def _check_elements(path: str) -> None:
    """Refuse headers plyfile cannot survive: an element with a negative count or without
    properties kills numpy's memory map with SIGFPE, or reads 10^12 empty rows for ever."""
    with open(path, "rb") as fh:
        header = fh.read(1 << 16).split(b"end_header", 1)[0].decode("ascii", "replace").splitlines()
    counts = {}
    for line in header:
        words = line.split()
        if words[:1] == ["element"] and len(words) == 3:
            name = words[1]
            if not words[2].isdigit():
                raise PlyFormatError(f"{path}: element {name!r} has count {words[2]!r}, not a count")
            counts[name] = 0
        elif words[:1] == ["property"] and counts:
            counts[list(counts)[-1]] += 1
    empty = [name for name, n in counts.items() if n == 0]
    if empty:
        raise PlyFormatError(f"{path}: element {empty[0]!r} has no properties")


def load_ply(path, dtype=torch.float32):
    """Read a 3DGS .ply into ``Gaussians`` (higher SH degrees kept in ``sh_rest``)."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise PlyFormatError(f"{path}: no such file")
    try:
        _check_elements(path)
        ply = PlyData.read(path)
    except Exception as exc:  # plyfile raises several types for a broken header or body
        raise PlyFormatError(f"{path}: not a readable PLY file ({exc})") from exc
    if "vertex" not in ply:
        raise PlyFormatError(f"{path}: no 'vertex' element, so no Gaussians "
                             f"(elements: {[e.name for e in ply.elements]})")
    vertex = ply["vertex"]
    names = [p.name for p in vertex.properties]
    if "packed_position" in names or "chunk" in ply:
        raise PlyFormatError(f"{path}: a compressed splat PLY (packed_* / chunk); "
                             "decompress it to the plain 3DGS layout first")
    missing = [k for k in _BASE + _GAUSSIAN if k not in names]
    if all(k in missing for k in _GAUSSIAN):
        raise PlyFormatError(f"{path}: a plain point/mesh PLY, not a 3D Gaussian splat "
                             "(no f_dc_*, opacity, scale_*, rot_* properties)")
    if missing:
        raise PlyFormatError(f"{path}: a Gaussian splat PLY must have {', '.join(missing)}")
    rest_names = sorted((k for k in names if k.startswith("f_rest_")), key=lambda k: k[7:].zfill(6))
    n_rest = len(rest_names)
    if n_rest not in _REST_COUNTS or rest_names != [f"f_rest_{i}" for i in range(n_rest)]:
        raise PlyFormatError(f"{path}: {n_rest} f_rest_* properties; SH degree 1..3 needs "
                             "f_rest_0.. up to 9, 24 or 45 of them")
    n = vertex.count
    if n == 0:
        raise PlyFormatError(f"{path}: the vertex element is empty (no Gaussians)")

    def columns(keys):
        try:
            arr = np.stack([np.asarray(vertex[k], dtype=np.float64) for k in keys], 1)
        except (TypeError, ValueError) as exc:
            raise PlyFormatError(f"{path}: properties {keys[0]}..{keys[-1]} are not numbers "
                                 f"({exc})") from exc
        bad = ~np.isfinite(arr)
        if bad.any():
            which = sorted({keys[j] for j in np.nonzero(bad)[1]})
            raise PlyFormatError(f"{path}: {int(bad.any(1).sum())} Gaussians have NaN or Inf "
                                 f"in {', '.join(which)}")
        return arr

    quats = columns(["rot_0", "rot_1", "rot_2", "rot_3"])
    zero = np.linalg.norm(quats, axis=1) == 0
    if zero.any():
        raise PlyFormatError(f"{path}: {int(zero.sum())} Gaussians have a zero rotation quaternion")
    d = {"means": columns(_BASE), "log_scales": columns(["scale_0", "scale_1", "scale_2"]),
         "quats": quats, "opacity_logits": columns(["opacity"])[:, 0],
         "sh_dc": columns(["f_dc_0", "f_dc_1", "f_dc_2"])}
    if n_rest:
        d["sh_rest"] = columns(rest_names).reshape(n, 3, n_rest // 3).transpose(0, 2, 1)
    # float32 on disk: convert through float32 so the round trip is exact.
    return Gaussians.from_numpy({k: v.astype(np.float32) for k, v in d.items()}, dtype=dtype)
