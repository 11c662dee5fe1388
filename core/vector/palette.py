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


def paint_classes(colors: np.ndarray, weights: np.ndarray, k: int = 8, pairs: np.ndarray | None = None
                  ) -> np.ndarray | None:
    """(N,) int64: which of at most ``k`` flat colours each of ``colors (N, 3)`` is painted in,
    or None where they are not flat paint (a share over 5% of the ``weights`` farther than
    ``PAINT_TOLERANCE`` from its palette colour: a gradient, a texture, a scan's photograph)
    or one colour. With ``pairs`` (P, 2) of neighbouring items (a mesh's adjacent faces), a
    colour that is a blend of two others (within the tolerance of the line between them)
    where it lies between them (touching both, smaller than each: the faces a texture's
    antialiased edge blends across) joins the nearer of the two."""
    colors = np.asarray(colors, dtype=np.float64)
    centres = palette(colors, weights, k)
    distance = np.sqrt(((colors[:, None] - centres[None]) ** 2).sum(-1))
    nearest = np.argmin(distance, axis=1)
    off = distance[np.arange(len(colors)), nearest] > PAINT_TOLERANCE
    w = np.asarray(weights, dtype=np.float64)
    if len(centres) < 2 or (w * off).sum() > 0.05 * max(w.sum(), 1e-300):
        return None
    if pairs is not None:
        nearest = _blends_joined(nearest, centres, w, np.asarray(pairs))
    return nearest.astype(np.int64) if len(np.unique(nearest)) > 1 else None


def _blends_joined(labels: np.ndarray, centres: np.ndarray, weights: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """``labels`` with each blend class (``paint_classes``) merged into the nearer of the two
    it blends, the smallest blends first."""
    labels = labels.copy()
    area = np.bincount(labels, weights, minlength=len(centres))
    for c in np.argsort(area):
        touching = set(labels[pairs[labels[pairs[:, 0]] == c, 1]]) | set(labels[pairs[labels[pairs[:, 1]] == c, 0]])
        side = _blended_side(centres, c, [t for t in touching - {c} if area[t] > area[c]])
        if side is not None:
            labels[labels == c] = side
            area[side] += area[c]
            area[c] = 0.0
    return labels


def _blended_side(centres: np.ndarray, c: int, sides: list) -> int | None:
    """The nearer of the first two of ``sides`` whose colours ``centres[c]`` blends (lies
    within ``PAINT_TOLERANCE`` of the line between them), or None."""
    for i, a in enumerate(sides):
        for b in sides[i + 1:]:
            ab = centres[b] - centres[a]
            t = np.clip((centres[c] - centres[a]) @ ab / max(ab @ ab, 1e-12), 0.0, 1.0)
            if np.linalg.norm(centres[a] + t * ab - centres[c]) <= PAINT_TOLERANCE:
                return a if t < 0.5 else b
    return None
