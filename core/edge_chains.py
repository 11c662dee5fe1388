"""Chains of an edge graph: the polylines a set of mesh edges (or edge crossings) forms."""
from __future__ import annotations

import numpy as np

__all__ = ["chain_edges"]


def chain_edges(edges: np.ndarray) -> list[np.ndarray]:
    """Vertex index sequences of the edge graph, split at vertices of degree != 2; a cycle
    comes back closed (first index repeated at the end)."""
    degree = np.bincount(edges.ravel())
    neighbours: dict[int, list[int]] = {}
    for a, b in edges:
        neighbours.setdefault(int(a), []).append(int(b))
        neighbours.setdefault(int(b), []).append(int(a))
    used: set[tuple[int, int]] = set()

    def walk(start: int, nxt: int) -> list[int]:
        chain = [start]
        prev, cur = start, nxt
        while True:
            used.add((min(prev, cur), max(prev, cur)))
            chain.append(cur)
            if degree[cur] != 2 or cur == start:
                return chain
            step = [v for v in neighbours[cur] if (min(cur, v), max(cur, v)) not in used]
            if not step:
                return chain
            prev, cur = cur, step[0]

    out = []
    ends = [v for v in neighbours if degree[v] != 2]
    for start in ends + list(neighbours):  # open chains first, then what is left: cycles
        for nxt in neighbours[start]:
            if (min(start, nxt), max(start, nxt)) not in used:
                out.append(np.array(walk(start, nxt)))
    return out
