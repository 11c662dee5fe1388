"""A capture of millions rendered at the drawing's resolution: small Gaussians merged per cell.

A phone capture holds 1-6 M Gaussians, most far smaller than a pixel of the 224-256 px views
a sketch is trained and judged on; rendering each view costs time in proportion to their
number. ``merge_small`` replaces the Gaussians of each cell of a grid (a side of ``cell``)
whose largest axis is under the cell by one Gaussian with their moments: the
opacity-weighted mean and covariance (each one's own plus its spread about the mean), the
weighted colour, and the opacity of their stack, ``1 - prod(1 - a_i)``. A cell holding one
such Gaussian keeps it unchanged, and larger Gaussians are never merged. The depth and
coverage of a view then change by well under a pixel, far below the Detail (2.5% of the
object), so no line changes. numpy only, on the normalised splat.
"""
from __future__ import annotations

import numpy as np
import torch

from .gaussian_model import Gaussians, matrix_to_quat

__all__ = ["merge_small"]

# Opacity of a merged stack stays a finite logit.
_MAX_OPACITY = 1.0 - 1e-4


def merge_small(g: Gaussians, cell: float) -> Gaussians:
    """``g`` with its Gaussians smaller than ``cell`` merged per grid cell (the module doc);
    ``g`` itself when no cell holds two of them."""
    if not cell > 0:
        raise ValueError(f"the merge cell must be a positive size, got {cell!r}")
    scales = g.scales().detach().double().cpu().numpy()
    small = scales.max(1) < cell
    means = g.means.detach().double().cpu().numpy()
    key = np.unique(np.floor(means[small] / cell).astype(np.int64), axis=0, return_inverse=True)[1].ravel()
    count = np.bincount(key)
    if not small.any() or count.max() < 2:
        return g
    merged = count[key] >= 2
    rows = np.flatnonzero(small)[merged]        # the Gaussians that are merged
    key = np.unique(key[merged], return_inverse=True)[1].ravel()
    cells = key.max() + 1
    alpha = g.opacities().detach().double().cpu().numpy()[rows]
    w = np.maximum(alpha, 1e-9)
    total = np.bincount(key, weights=w, minlength=cells)

    def mean_of(values: np.ndarray) -> np.ndarray:  # (n, ...) -> (cells, ...), weighted by opacity
        flat = values.reshape(len(values), -1)
        sums = np.stack([np.bincount(key, weights=w * flat[:, j], minlength=cells) for j in range(flat.shape[1])], 1)
        return (sums / total[:, None]).reshape((cells,) + values.shape[1:])

    mu = mean_of(means[rows])
    cov = g.covariances().detach().double().cpu().numpy()[rows]
    second = mean_of(cov + np.einsum("ni,nj->nij", means[rows], means[rows]))
    sigma = second - np.einsum("ci,cj->cij", mu, mu)
    values, vectors = np.linalg.eigh(0.5 * (sigma + sigma.transpose(0, 2, 1)))
    vectors[np.linalg.det(vectors) < 0, :, 0] *= -1.0  # a proper rotation for the quaternion
    stack = 1.0 - np.exp(np.bincount(key, weights=np.log1p(-np.minimum(alpha, _MAX_OPACITY)), minlength=cells))
    opacity = np.clip(stack, 1e-6, _MAX_OPACITY)
    new = {"means": mu, "log_scales": 0.5 * np.log(np.maximum(values, 1e-24)), "quats": matrix_to_quat(vectors),
           "opacity_logits": np.log(opacity / (1.0 - opacity)),
           "sh_dc": mean_of(g.sh_dc.detach().double().cpu().numpy()[rows])}
    if g.sh_rest is not None:
        new["sh_rest"] = mean_of(g.sh_rest.detach().double().cpu().numpy()[rows])
    keep = torch.as_tensor(np.setdiff1d(np.arange(g.n), rows), device=g.means.device)
    tensors = {}
    for name, value in g.tensors().items():
        extra = torch.as_tensor(new[name], dtype=value.dtype, device=value.device)
        tensors[name] = torch.cat([value.detach()[keep], extra])
    return Gaussians(**tensors)
