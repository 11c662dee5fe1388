"""Ridge and valley lines of a smooth surface at the drawing's scale (Ohtake et al. 2004).

A ridge is where the larger principal curvature ``k_max`` is at a maximum along its own
direction: its derivative ``e = grad(k_max) . d_max`` changes sign across the line, and
``k_max`` dominates (``k_max > |k_min|``). A valley is the same for ``-k_min``. The sign
changes are found on mesh edges (principal directions are unsigned, so the far end's is
turned to agree with the near end's), joined across each face that has two, and chained.
Only lines where the curvature is at least ``threshold`` are kept: the creases, folds and
bumps a person draws, not every gentle swell. The curvature comes from
``core.guidance.curvature.principal_curvatures`` at the drawing's scale.
"""
from __future__ import annotations

import numpy as np
import trimesh

from .curvature import Curvature
from .edge_chains import chain_edges

__all__ = ["ridge_polylines"]


def _crossings(mesh: trimesh.Trimesh, k: np.ndarray, t: np.ndarray, e: np.ndarray, other: np.ndarray,
               threshold: float, scale: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per unique edge: whether the line crosses it, where (points) and its curvature there."""
    i, j = mesh.edges_unique.T
    e_j = np.where((t[i] * t[j]).sum(1) < 0, -e[j], e[j])
    d = mesh.vertices[j] - mesh.vertices[i]
    # A maximum between i and j: k rises from i towards j along t, and e changes sign.
    crossing = (e[i] * e_j < 0) & (e[i] * (d * t[i]).sum(1) > 0)
    s = np.clip(e[i] / np.where(crossing, e[i] - e_j, 1.0), 0.0, 1.0)
    value = k[i] + s * (k[j] - k[i])
    dominant = value > np.abs(other[i] + s * (other[j] - other[i]))
    # The curvature must really peak (change by 1% of itself over the scale): on a cylinder
    # e is rounding noise whose sign changes everywhere.
    peaks = (np.abs(e[i]) + np.abs(e_j)) * scale > 0.01 * np.abs(value)
    return crossing & dominant & peaks & (value >= threshold), mesh.vertices[i] + s[:, None] * d, value


def _lines(mesh: trimesh.Trimesh, crossed: np.ndarray, points: np.ndarray, value: np.ndarray):
    """``[(points (m, 3), mean curvature), ...]``: crossings joined through the faces where
    the line crosses two edges, chained."""
    per_face = mesh.faces_unique_edges  # (F, 3) indices into edges_unique
    hit = crossed[per_face]
    two = per_face[hit.sum(1) == 2]
    links = np.stack([row[crossed[row]] for row in two]) if len(two) else np.zeros((0, 2), int)
    out = []
    for chain in chain_edges(links) if len(links) else []:
        out.append((points[chain], float(value[chain].mean())))
    return out


def ridge_polylines(mesh: trimesh.Trimesh, curvature: Curvature, threshold: float,
                    min_length: float = 0.0) -> list[tuple[np.ndarray, float, str]]:
    """``[(points (m, 3), mean |curvature|, "ridge" | "valley"), ...]``: the ridge and valley
    lines of ``mesh`` where the curvature is at least ``threshold`` (1 / length), those
    shorter than ``min_length`` left out."""
    c = curvature
    out = []
    for kind, k, t, other in (("ridge", c.k_max, c.d_max, c.k_min), ("valley", -c.k_min, c.d_min, -c.k_max)):
        e = (c.gradient(k) * t).sum(1)
        for points, value in _lines(mesh, *_crossings(mesh, k, t, e, other, threshold, c.scale)):
            if np.linalg.norm(np.diff(points, axis=0), axis=1).sum() >= min_length:
                out.append((points, value, kind))
    return out
