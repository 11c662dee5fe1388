"""3D Gaussians (the 3DGS model): the parameter set and its rotations.

Parameters are stored the way 3DGS optimises them (and writes them to .ply):

- ``means`` (N, 3) world positions,
- ``log_scales`` (N, 3) natural log of the per-axis standard deviations (world units),
- ``quats`` (N, 4) rotations as quaternions **wxyz** (normalised when used, so any non-zero
  quaternion is valid),
- ``opacity_logits`` (N,) logit of the opacity,
- ``sh_dc`` (N, 3) degree-0 spherical-harmonic coefficient per RGB channel,
- ``sh_rest`` (N, M, 3) or None: the higher SH degrees (M = 3, 8 or 15 for degree 1..3),
  coefficient-major with RGB last, as gsplat and the 3DGS code keep them in memory.

The renderer (``core.gaussians.splatting``), the .ply I/O (``core.gaussians.ply``), densification
(``core.gaussians.densify``) and mesh sampling (``core.gaussians.mesh_gaussians``) build on this module;
``core.gaussians`` gathers their entry points in one place.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import torch
from scipy.spatial.transform import Rotation

# Y_0^0 of the real spherical harmonics: colour = SH_C0 * dc + 0.5 (the 3DGS convention).
SH_C0 = 0.28209479177387814

_FIELDS = ("means", "log_scales", "quats", "opacity_logits", "sh_dc", "sh_rest")
_REST_SIZES = {0: 0, 3: 1, 8: 2, 15: 3}  # number of rest coefficients -> SH degree


@dataclass
class Gaussians:
    """A set of N 3D Gaussians; all tensors share one dtype and device (see module doc)."""

    means: torch.Tensor
    log_scales: torch.Tensor
    quats: torch.Tensor
    opacity_logits: torch.Tensor
    sh_dc: torch.Tensor
    sh_rest: torch.Tensor | None = None

    def __post_init__(self):
        n = self.means.shape[0] if self.means.ndim == 2 else -1
        expected = {"means": (n, 3), "log_scales": (n, 3), "quats": (n, 4),
                    "opacity_logits": (n,), "sh_dc": (n, 3)}
        for name, shape in expected.items():
            value = getattr(self, name)
            if not torch.is_tensor(value):
                raise TypeError(f"Gaussians.{name} must be a torch tensor, got {type(value).__name__}")
            if tuple(value.shape) != shape or n < 0:
                raise ValueError(f"Gaussians.{name} must have shape {shape} (N = len(means)), "
                                 f"got {tuple(value.shape)}")
        if self.sh_rest is not None:
            r = self.sh_rest
            if not torch.is_tensor(r) or r.ndim != 3 or r.shape[0] != n or r.shape[2] != 3:
                raise ValueError(f"Gaussians.sh_rest must be (N, M, 3), got {tuple(r.shape)}")
            if r.shape[1] not in _REST_SIZES:
                raise ValueError(f"Gaussians.sh_rest has {r.shape[1]} coefficients per channel; "
                                 "an SH degree 1..3 needs 3, 8 or 15")
            if r.shape[1] == 0:
                self.sh_rest = None

    # -- derived quantities -----------------------------------------------------------------
    @property
    def n(self) -> int:
        return int(self.means.shape[0])

    @property
    def sh_degree(self) -> int:
        return 0 if self.sh_rest is None else _REST_SIZES[self.sh_rest.shape[1]]

    def colors(self) -> torch.Tensor:
        """View-independent RGB (N, 3) from the SH DC term, clamped at 0 (as 3DGS does)."""
        return (SH_C0 * self.sh_dc + 0.5).clamp_min(0.0)

    def opacities(self) -> torch.Tensor:
        return torch.sigmoid(self.opacity_logits)

    def scales(self) -> torch.Tensor:
        return torch.exp(self.log_scales)

    def rotations(self) -> torch.Tensor:
        """Rotation matrices (N, 3, 3) of the normalised quaternions (columns = local axes)."""
        return quat_to_matrix(self.quats)

    def covariances(self) -> torch.Tensor:
        """World covariances (N, 3, 3) = R diag(s^2) R^T."""
        rs = self.rotations() * self.scales()[:, None, :]
        return rs @ rs.transpose(1, 2)

    # -- conversions ------------------------------------------------------------------------
    def tensors(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) is not None}

    def parameters(self) -> list[torch.Tensor]:
        """The tensors an optimiser steps, in field order (sh_rest only when present)."""
        return list(self.tensors().values())

    def to_numpy(self) -> dict:
        """float32 arrays by field name (sh_rest only when present); json/npz friendly."""
        return {k: v.detach().cpu().numpy().astype(np.float32) for k, v in self.tensors().items()}

    @staticmethod
    def from_numpy(d: dict, dtype=torch.float32, device=None) -> "Gaussians":
        missing = [k for k in _FIELDS[:-1] if k not in d]
        if missing:
            raise ValueError(f"Gaussians.from_numpy: missing {', '.join(missing)}")
        kw = {}
        for k in _FIELDS:
            if d.get(k) is None:
                continue
            arr = np.asarray(d[k])
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"Gaussians.from_numpy: {k} contains NaN or Inf")
            kw[k] = torch.as_tensor(arr, dtype=dtype, device=device).clone()
        return Gaussians(**kw)

    def map(self, fn) -> "Gaussians":
        """A new Gaussians with ``fn`` applied to every tensor."""
        return Gaussians(**{k: fn(v) for k, v in self.tensors().items()})

    def detach(self) -> "Gaussians":
        return self.map(lambda t: t.detach())

    def clone(self) -> "Gaussians":
        return self.map(lambda t: t.detach().clone())

    def to(self, *args, **kwargs) -> "Gaussians":
        return self.map(lambda t: t.to(*args, **kwargs))

    def requires_grad_(self, flag: bool = True) -> "Gaussians":
        """Makes every tensor a leaf that requires grad (detaching non-leaves); in place."""
        for k, v in self.tensors().items():
            if v.grad_fn is not None:
                v = v.detach()
            setattr(self, k, v.requires_grad_(flag))
        return self

    def subset(self, mask) -> "Gaussians":
        """The Gaussians selected by a boolean mask or an index tensor (a new object)."""
        index = torch.as_tensor(mask, device=self.means.device)
        if index.dtype == torch.bool and index.shape != (self.n,):
            raise ValueError(f"subset mask must have shape ({self.n},), got {tuple(index.shape)}")
        return self.map(lambda t: t[index])

    @staticmethod
    def cat(items: list["Gaussians"]) -> "Gaussians":
        items = list(items)
        if not items:
            raise ValueError("Gaussians.cat needs at least one set")
        degrees = {g.sh_degree for g in items}
        if len(degrees) != 1:
            raise ValueError(f"Gaussians.cat: sets have different SH degrees {sorted(degrees)}")
        keys = items[0].tensors().keys()
        return Gaussians(**{k: torch.cat([getattr(g, k) for g in items]) for k in keys})

    def check_finite(self) -> None:
        for k, v in self.tensors().items():
            if not bool(torch.isfinite(v).all()):
                raise ValueError(f"Gaussians.{k} contains NaN or Inf")


def quat_to_matrix(quats: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) of wxyz quaternions (..., 4), normalised first."""
    q = quats / quats.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    rows = [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]
    return torch.stack(rows, -1).reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(rot: np.ndarray) -> np.ndarray:
    """wxyz unit quaternions (N, 4) of proper rotation matrices (N, 3, 3) (numpy)."""
    xyzw = Rotation.from_matrix(np.asarray(rot, dtype=np.float64).reshape(-1, 3, 3)).as_quat()
    return xyzw[:, [3, 0, 1, 2]]
