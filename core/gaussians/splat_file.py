"""``.splat`` files (antimatter15's web viewer layout, also written by converters and some
capture apps) besides 3DGS ``.ply``: ``load_capture`` reads either by its extension.

A ``.splat`` file is a headerless array of 32-byte records, little endian: position
3 x float32, scale 3 x float32 (standard deviations, not their logs), colour RGBA 4 x uint8
(the rendered colour, SH degree 0; alpha the opacity) and rotation 4 x uint8 (a unit
quaternion w x y z mapped from [-1, 1] to [0, 255] as ``q * 128 + 128``). Bytes 0 and 255
of alpha are read as half a level inside (a logit needs an opacity strictly in (0, 1)).
"""
from __future__ import annotations

import os

import numpy as np
import torch

from .gaussian_model import SH_C0, Gaussians
from .ply import PlyFormatError, load_ply

__all__ = ["load_splat", "load_capture", "SPLAT_RECORD", "SPLAT_DTYPE", "SPLAT_EXTENSIONS"]

SPLAT_DTYPE = np.dtype([("position", "<f4", 3), ("scale", "<f4", 3), ("rgba", "u1", 4), ("rotation", "u1", 4)])
SPLAT_RECORD = SPLAT_DTYPE.itemsize  # 32
SPLAT_EXTENSIONS = (".ply", ".splat")


def load_splat(path, dtype=torch.float32) -> Gaussians:
    """Read a ``.splat`` file (the module doc) into ``Gaussians``; PlyFormatError says what
    is wrong with a file that is not one (truncated, empty, bad numbers)."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise PlyFormatError(f"{path}: no such file")
    size = os.path.getsize(path)
    if size == 0:
        raise PlyFormatError(f"{path}: the .splat file is empty (no Gaussians)")
    if size % SPLAT_RECORD:
        raise PlyFormatError(f"{path}: {size} bytes is not a whole number of {SPLAT_RECORD}-byte "
                             f".splat records (truncated after {size // SPLAT_RECORD} Gaussians?)")
    data = np.fromfile(path, dtype=SPLAT_DTYPE)
    position = data["position"].astype(np.float64)
    scale = data["scale"].astype(np.float64)
    bad = ~np.isfinite(position).all(1) | ~np.isfinite(scale).all(1)
    if bad.any():
        raise PlyFormatError(f"{path}: {int(bad.sum())} Gaussians have NaN or Inf in position or scale")
    flat = (scale <= 0).any(1)
    if flat.any():
        raise PlyFormatError(f"{path}: {int(flat.sum())} Gaussians have a scale <= 0 (a .splat stores "
                             "standard deviations, not their logs)")
    quats = (data["rotation"].astype(np.float64) - 128.0) / 128.0
    zero = np.linalg.norm(quats, axis=1) == 0
    if zero.any():
        raise PlyFormatError(f"{path}: {int(zero.sum())} Gaussians have a zero rotation quaternion")
    rgba = data["rgba"].astype(np.float64) / 255.0
    alpha = np.clip(rgba[:, 3], 0.5 / 255.0, 1.0 - 0.5 / 255.0)
    d = {"means": position, "log_scales": np.log(scale), "quats": quats / np.linalg.norm(quats, axis=1, keepdims=True),
         "opacity_logits": np.log(alpha / (1.0 - alpha)), "sh_dc": (rgba[:, :3] - 0.5) / SH_C0}
    return Gaussians.from_numpy({k: v.astype(np.float32) for k, v in d.items()}, dtype=dtype)


def load_capture(path, dtype=torch.float32) -> Gaussians:
    """A splat file as it comes: ``.splat`` (``load_splat``) or 3DGS ``.ply`` (``core.gaussians.ply.load_ply``)."""
    ext = os.path.splitext(os.fspath(path))[1].lower()
    if ext not in SPLAT_EXTENSIONS:
        raise PlyFormatError(f"{os.fspath(path)}: a splat file ends in {' or '.join(SPLAT_EXTENSIONS)}, not {ext or 'nothing'!r}")
    return load_splat(path, dtype) if ext == ".splat" else load_ply(path, dtype)
