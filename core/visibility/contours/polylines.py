"""Polylines of contour edges: chains at shared vertices, smoothing, and runs joined end to
end where their ends meet on screen."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def _smooth3(points: np.ndarray) -> np.ndarray:
    """A polyline averaged over three points (its ends kept; a closed loop wraps)."""
    if len(points) < 3:
        return points
    loop = np.allclose(points[0], points[-1])
    p = points[:-1] if loop else points
    mid = (np.roll(p, 1, 0) + 2.0 * p + np.roll(p, -1, 0)) / 4.0
    if loop:
        return np.vstack([mid, mid[:1]])
    mid[[0, -1]] = p[[0, -1]]
    return mid


def _unit(v):
    n = np.linalg.norm(v, axis=1, keepdims=True)
    return np.where(n > 1e-300, v / np.maximum(n, 1e-300), 0.0)


def _chains(edges: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Contour edges ``(k, 2)`` (vertex pairs) as chains: ``(vertices, slots)`` per chain.

    Slot ``s`` is end ``s % 2`` of edge ``s // 2``: a chain enters its i-th edge through
    ``slots[i]``. Chains run between junctions (vertices of degree other than 2); what is
    left is closed loops (first vertex == last vertex).
    """
    ends = edges.ravel()
    degree = np.bincount(ends)
    order = np.argsort(ends, kind="stable")
    # At a vertex of degree 2 the two slots are adjacent in ``order``: link them.
    partner = np.full(len(ends), -1)
    pair = degree[ends[order[:-1]]] == 2
    same = pair & (ends[order[:-1]] == ends[order[1:]])
    partner[order[:-1][same]] = order[1:][same]
    partner[order[1:][same]] = order[:-1][same]
    ends_l, partner_l, junction = ends.tolist(), partner.tolist(), (degree != 2).tolist()
    used = [False] * len(edges)
    chains = []

    def walk(slot):
        slots = []
        while slot >= 0 and not used[slot >> 1]:
            used[slot >> 1] = True
            slots.append(slot)
            out = slot ^ 1
            slot = -1 if junction[ends_l[out]] else partner_l[out]
        verts = [ends_l[s] for s in slots] + [ends_l[slots[-1] ^ 1]]
        chains.append((np.array(verts), np.array(slots)))

    for slot in np.flatnonzero((degree != 2)[ends]).tolist():  # chains leave junctions
        if not used[slot >> 1]:
            walk(slot)
    for e in range(len(edges)):
        if not used[e]:
            walk(2 * e)
    return chains


def _lengths(paths: list[tuple[np.ndarray, bool]]) -> np.ndarray:
    """Arc length of each ``(points, closed)`` path (a closed one back to its start)."""
    if not paths:
        return np.zeros(0)
    loops = [np.vstack([p[:, :2], p[:1, :2]]) if closed else p[:, :2] for p, closed in paths]
    n = np.array([len(p) for p in loops])
    step = np.r_[0.0, _norms(np.diff(np.concatenate(loops), axis=0))]
    step[np.cumsum(n)[:-1]] = 0.0  # no step from one path into the next
    return np.add.reduceat(step, np.cumsum(n) - n)


def _end_directions(pieces: list[np.ndarray]) -> np.ndarray:
    """Unit directions (2 k, 2) leaving each piece at its start and at its end (chords to
    the third point in, which spans a pixel or two)."""
    chords = [[p[0, :2] - p[min(2, len(p) - 1), :2], p[-1, :2] - p[max(len(p) - 3, 0), :2]] for p in pieces]
    return _unit(np.array(chords).reshape(-1, 2))


# Ends farther apart than the join distance are joined only when each leaves towards the
# other within about 45 degrees: a line broken into dashes, not two lines meeting.
CONTINUE_COS = 0.7


def _join(pieces: list[np.ndarray], join_px: float, reach_px: float = 0.0) -> list[tuple[np.ndarray, bool]]:
    """Pieces whose ends meet within ``join_px`` joined into paths: ``[(points, closed)]``;
    ends up to ``reach_px`` apart too where they continue each other (``CONTINUE_COS``).

    Pairs of ends are taken closest first, ties broken towards straight continuation (at a
    junction several ends meet); a piece whose two ends meet closes into a loop. Only the
    first two columns (pixels) count; more (a depth) ride along.
    """
    if not pieces:
        return []
    ends = np.array([[p[0, :2], p[-1, :2]] for p in pieces]).reshape(-1, 2)
    directions = _end_directions(pieces)
    long_enough = _lengths([(p, False) for p in pieces]) > 3.0 * join_px
    pairs = np.array(sorted(cKDTree(ends).query_pairs(max(join_px, reach_px))), dtype=np.int64).reshape(-1, 2)
    i, j = pairs[:, 0], pairs[:, 1]
    keep = (i >> 1 != j >> 1) | long_enough[i >> 1]
    if reach_px > join_px:  # the far pairs: two pieces, each end leaving towards the other
        chord = _unit(ends[j] - ends[i])
        continues = (np.einsum("ij,ij->i", directions[i], chord) > CONTINUE_COS) & \
            (np.einsum("ij,ij->i", directions[j], -chord) > CONTINUE_COS) & (i >> 1 != j >> 1)
        keep &= (_norms(ends[j] - ends[i]) <= join_px) | continues
    i, j = i[keep], j[keep]
    # Two ends continue each other straight when their leaving directions are opposite.
    cost = np.linalg.norm(ends[i] - ends[j], axis=1) + 0.5 * (1.0 + np.einsum(
        "ij,ij->i", directions[i], directions[j]))
    link = np.full(len(ends), -1)
    by_cost = np.argsort(cost, kind="stable")
    for s, t in zip(i[by_cost].tolist(), j[by_cost].tolist()):
        if link[s] < 0 and link[t] < 0:
            link[s], link[t] = t, s
    done = np.zeros(len(pieces), dtype=bool)
    paths = []

    def follow(slot):
        """Walk from end ``slot`` into its piece and on through the links."""
        parts, closed = [], False
        while True:
            k = slot >> 1
            done[k] = True
            parts.append(pieces[k] if slot % 2 == 0 else pieces[k][::-1])
            nxt = link[slot ^ 1]
            if nxt < 0:
                break
            if done[nxt >> 1]:
                closed = True
                break
            slot = nxt
        return np.concatenate(parts), closed

    for slot in range(len(ends)):  # open paths start at a free end
        if link[slot] < 0 and not done[slot >> 1]:
            paths.append(follow(slot))
    for k in range(len(pieces)):   # what is left is loops
        if not done[k]:
            paths.append(follow(2 * k))
    return paths


def _norms(v):
    return np.sqrt(np.einsum("ij,ij->i", v, v))
