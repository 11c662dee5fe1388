"""The few flat colours of an icon: a weighted k-means palette and snapping to it; the flat
paint of a mesh as classes of its faces."""
from __future__ import annotations

import numpy as np
from scipy.cluster.vq import kmeans2

__all__ = ["palette", "snap", "paint_classes", "PAINT_TOLERANCE"]

# A face is painted flat with its palette colour when it lies this close to it (RGB in [0, 1],
# about 10 of 255): a painted mesh's few colours, not a gradient or a photograph.
PAINT_TOLERANCE = 0.04


def palette(colors: np.ndarray, weights: np.ndarray, k: int) -> np.ndarray:
    """At most ``k`` colours (k, 3) that stand for ``colors (N, 3)``: weighted k-means.

    Flat vector icons fill with a few colours; textures and splats have many. Deterministic
    (fixed seed); the distinct colours themselves when there are no more than ``k``.
    """
    if k < 1:
        raise ValueError(f"a palette needs at least one colour, got {k}")
    colors = np.asarray(colors, dtype=np.float64)
    unique = np.unique(np.round(colors, 3), axis=0)
    if len(unique) <= k:
        return unique
    rng = np.random.default_rng(0)
    w = np.clip(np.asarray(weights, dtype=np.float64), 0.0, None)
    p = w / w.sum() if w.sum() > 0 else None
    sample = colors[rng.choice(len(colors), size=min(4096, 8 * len(colors)), p=p)]
    centres, _ = kmeans2(sample, k, minit="++", seed=rng)
    return centres


def snap(colors: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Each colour of ``colors (..., 3)`` replaced by its nearest palette centre."""
    flat = colors.reshape(-1, 3)
    nearest = np.argmin(((flat[:, None] - centres[None]) ** 2).sum(-1), axis=1)
    return centres[nearest].reshape(colors.shape)


def paint_classes(colors: np.ndarray, weights: np.ndarray, k: int = 8) -> np.ndarray | None:
    """(N,) int64: which of at most ``k`` flat colours each of ``colors (N, 3)`` is painted in,
    or None where they are not flat paint (a share over 5% of the ``weights`` farther than
    ``PAINT_TOLERANCE`` from its palette colour: a gradient, a texture, a scan's photograph)
    or one colour."""
    colors = np.asarray(colors, dtype=np.float64)
    centres = palette(colors, weights, k)
    distance = np.sqrt(((colors[:, None] - centres[None]) ** 2).sum(-1))
    nearest = np.argmin(distance, axis=1)
    off = distance[np.arange(len(colors)), nearest] > PAINT_TOLERANCE
    w = np.asarray(weights, dtype=np.float64)
    if len(centres) < 2 or (w * off).sum() > 0.05 * max(w.sum(), 1e-300):
        return None
    return nearest.astype(np.int64)
