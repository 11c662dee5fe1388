"""Cubic Bézier fitting of contour polylines (Schneider, Graphics Gems 1990), all polylines
at once: least squares with Newton reparameterisation, split at corners and worst points."""
from __future__ import annotations

import numpy as np

from .polylines import _norms, _unit

__all__ = ["fit_paths", "fit_cubics", "sample_cubics"]

_TANGENT_PX = 2.0       # arc length over which end tangents and corners are measured
_NEWTON_STEPS = 1      # reparameterisations of a span that nearly fits, before it splits
_DENSIFY_PX = 4.0       # longest polyline step given to the fit (bounds the curve between)


def sample_cubics(ctrl: np.ndarray, k: int = 16) -> np.ndarray:
    """Points ``(m, k, 2)`` at ``k`` uniform parameters of each cubic of ``ctrl (m, 4, 2)``."""
    return np.einsum("kj,mjd->mkd", _bernstein(np.linspace(0.0, 1.0, k)), ctrl)


def _bernstein(u):
    v = 1.0 - u
    vu = v * u
    return np.stack([v * v * v, 3.0 * v * vu, 3.0 * vu * u, u * u * u], -1)


def _dot(a, b):
    return np.einsum("ij,ij->i", a, b)


def _flat(lo, n):
    """Point indices of spans ``[lo, lo + n)`` laid end to end, and each one's span."""
    start = np.cumsum(n) - n
    span = np.repeat(np.arange(len(n)), n)
    return np.arange(n.sum()) - start[span] + lo[span], span, start


class _Spans:
    """Spans ``[lo, hi]`` of the points ``p``, with end tangents (``t0`` leaving p[lo],
    ``t1`` leaving p[hi] backwards), as flat arrays: one numpy pass fits them all."""

    def __init__(self, p, lo, hi, t0, t1):
        self.p, self.lo, self.hi, self.t0, self.t1 = p, lo, hi, t0, t1
        self.idx, self.span, self.start = _flat(lo, hi - lo + 1)
        d = p[self.idx]
        step = np.r_[0.0, _norms(np.diff(d, axis=0))]
        step[self.start] = 0.0
        arc = np.cumsum(step)
        arc -= arc[self.start][self.span]
        total = arc[self.start + (hi - lo)]
        self.u = arc / np.maximum(total, 1e-12)[self.span]

    def least_squares(self):
        """(S, 4, 2) cubics through each span's ends along its tangents, handle lengths by
        least squares at the parameters ``u`` (the chord/3 heuristic where that fails)."""
        p, s, n_spans = self.p, self.span, len(self.lo)
        b = _bernstein(self.u)
        a, z = p[self.lo], p[self.hi]
        rest = p[self.idx] - (b[:, :1] + b[:, 1:2]) * a[s] - (b[:, 2:3] + b[:, 3:]) * z[s]
        c00 = np.bincount(s, b[:, 1] * b[:, 1], n_spans)
        c11 = np.bincount(s, b[:, 2] * b[:, 2], n_spans)
        c01 = np.bincount(s, b[:, 1] * b[:, 2], n_spans) * _dot(self.t0, self.t1)
        x0 = np.bincount(s, b[:, 1] * _dot(rest, self.t0[s]), n_spans)
        x1 = np.bincount(s, b[:, 2] * _dot(rest, self.t1[s]), n_spans)
        det = c00 * c11 - c01 * c01
        safe = np.where(np.abs(det) > 1e-12, det, 1.0)
        l0, l1 = (x0 * c11 - x1 * c01) / safe, (c00 * x1 - c01 * x0) / safe
        chord = _norms(z - a)
        good = (np.abs(det) > 1e-12) & (l0 > 1e-6 * chord) & (l1 > 1e-6 * chord)
        l0, l1 = np.where(good, l0, chord / 3.0), np.where(good, l1, chord / 3.0)
        return np.stack([a, a + l0[:, None] * self.t0, z + l1[:, None] * self.t1, z], 1)

    def error(self, ctrl):
        """Per span: the largest distance from its curve to its polyline (at the points and
        halfway between them), and where to split: the worst point, kept in the middle
        half of the span so that splits stay balanced."""
        d, s, u = self.p[self.idx], self.span, self.u
        at_points = _norms(np.einsum("nj,njd->nd", _bernstein(u), ctrl[s]) - d)
        # Halfway between points i and i + 1 of a span (pairs never straddle two spans).
        pair = np.flatnonzero(s[1:] == s[:-1])
        mid = np.einsum("nj,njd->nd", _bernstein(0.5 * (u[pair] + u[pair + 1])), ctrl[s[pair]])
        seg = d[pair + 1] - d[pair]
        t = np.clip(_dot(mid - d[pair], seg) / np.maximum(_dot(seg, seg), 1e-18), 0.0, 1.0)
        worst = at_points.copy()
        worst[pair + 1] = np.maximum(worst[pair + 1], _norms(mid - d[pair] - t[:, None] * seg))
        error = np.maximum.reduceat(worst, self.start)
        local = np.arange(len(s)) - self.start[s]
        n = self.hi - self.lo + 1
        at = np.minimum.reduceat(np.where(worst >= error[s], local, len(s)), self.start)
        return error, self.lo + np.clip(at, np.maximum(n // 4, 1), np.minimum((3 * n) // 4, n - 2))

    def newton(self, ctrl):
        """One Newton step of each point towards its closest parameter on its curve."""
        s, u = self.span, self.u
        c = ctrl[s]
        d1, d2 = 3.0 * np.diff(c, axis=1), 6.0 * np.diff(c, n=2, axis=1)
        v = 1.0 - u
        diff = np.einsum("nj,njd->nd", _bernstein(u), c) - self.p[self.idx]
        first = np.einsum("nj,njd->nd", np.stack([v * v, 2.0 * v * u, u * u], -1), d1)
        second = np.einsum("nj,njd->nd", np.stack([v, u], -1), d2)
        den = _dot(first, first) + _dot(diff, second)
        step = np.where(np.abs(den) > 1e-12, _dot(diff, first) / np.where(den == 0, 1.0, den), 0.0)
        self.u = np.clip(u - step, 0.0, 1.0)


def _fit_spans(p, lo, hi, t0, t1, tol):
    """Cubics ``(m, 4, 2)`` fitting the spans within ``tol``, with each one's span start
    (spans that fail split at their worst point with one shared tangent: G1)."""
    cubics, starts = [], []
    while len(lo):
        line = hi - lo == 1  # two points: a straight cubic
        if line.any():
            a, z = p[lo[line]], p[hi[line]]
            third = (_norms(z - a) / 3.0)[:, None]
            cubics.append(np.stack([a, a + third * t0[line], z + third * t1[line], z], 1))
            starts.append(lo[line])
            lo, hi, t0, t1 = lo[~line], hi[~line], t0[~line], t1[~line]
        if not len(lo):
            break
        spans = _Spans(p, lo, hi, t0, t1)
        ctrl = spans.least_squares()
        error, split = spans.error(ctrl)
        near = np.flatnonzero((error > tol) & (error < 4.0 * tol))
        if len(near):  # close: reparameterise rather than split (those spans only)
            close = _Spans(p, lo[near], hi[near], t0[near], t1[near])
            fitted = ctrl[near]
            for _ in range(_NEWTON_STEPS):
                close.newton(fitted)
                fitted = close.least_squares()
            ctrl[near] = fitted
            error[near], split[near] = close.error(fitted)
        done = error <= tol
        cubics.append(ctrl[done])
        starts.append(lo[done])
        lo, hi, t0, t1, split = lo[~done], hi[~done], t0[~done], t1[~done], split[~done]
        centre = _unit(p[split - 1] - p[split + 1])
        lo, hi = np.r_[lo, split], np.r_[split, hi]
        t0, t1 = np.vstack([t0, -centre]), np.vstack([centre, t1])
    order = np.argsort(np.concatenate(starts), kind="stable")
    return np.concatenate(cubics)[order], np.concatenate(starts)[order]


def _clean(points, closed):
    """``points`` without repeats; a closed loop ends with its first point again."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    p = p[np.r_[True, _norms(np.diff(p, axis=0)) > 1e-9]]
    if closed and len(p) > 2:
        p = np.vstack([p[:-1] if _norms(p[-1:] - p[:1])[0] <= 1e-9 else p, p[:1]])
    return p


def _densify(points: np.ndarray, step: float) -> np.ndarray:
    seg = np.diff(points, axis=0)
    n = np.maximum(np.ceil(_norms(seg) / step).astype(np.int64), 1)
    frac = (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)) / np.repeat(n, n)
    return np.vstack([points[:-1][np.repeat(np.arange(len(seg)), n)]
                      + frac[:, None] * np.repeat(seg, n, axis=0), points[-1:]])


def fit_paths(polylines, tolerance_px: float = 0.4, corner_deg: float = 30.0) -> list[np.ndarray]:
    """Cubic Béziers ``(m, 4, 2)`` within ``tolerance_px`` of each polyline of
    ``[(points (n, 2), closed), ...]``; a closed one's last segment ends at its start.

    Split at corners (turns sharper than ``corner_deg`` between the chords 2 px of arc
    before and after a point), then per span Schneider's fit: least-squares handle lengths
    for tangents taken 2 px along the polyline, a Newton reparameterisation of spans that
    nearly fit, and a split at the worst point with a shared tangent while the error
    exceeds the tolerance.
    All spans of all polylines are fitted together, one numpy pass per level of splits.
    """
    cleaned = [(_clean(p, c), bool(c)) for p, c in polylines]
    fits = [len(p) >= 2 for p, _ in cleaned]
    paths = [(_densify(p, _DENSIFY_PX), c) for (p, c), ok in zip(cleaned, fits) if ok]
    if not paths:
        return [np.zeros((0, 4, 2)) for _ in polylines]
    # One point array; each path's arc starts past the previous one's end by a gap that
    # keeps arc-length look-ups (corners, tangents) inside their own path.
    p = np.concatenate([q for q, _ in paths])
    n = np.array([len(q) for q, _ in paths])
    first = np.cumsum(n) - n
    last = first + n - 1
    closed = np.array([c for _, c in paths])
    step = np.r_[0.0, _norms(np.diff(p, axis=0))]
    step[first] = 4.0 * _TANGENT_PX
    arc = np.cumsum(step)
    path_of = np.repeat(np.arange(len(n)), n)

    def at(s, path):
        """Points at arc ``s`` of ``path``: clamped to an open path, wrapped on a loop."""
        a, z = arc[first][path], arc[last][path]
        s = np.where(closed[path], a + np.mod(s - a, np.maximum(z - a, 1e-12)), np.clip(s, a, z))
        return np.stack([np.interp(s, arc, p[:, 0]), np.interp(s, arc, p[:, 1])], -1)

    back = p - at(arc - _TANGENT_PX, path_of)
    fwd = at(arc + _TANGENT_PX, path_of) - p
    turn = np.degrees(np.arccos(np.clip(_dot(_unit(back), _unit(fwd)), -1.0, 1.0)))
    turn[last] = 0.0
    turn[first[~closed]] = 0.0
    # One corner per bend: the sharpest point of each run of points turning past the limit.
    sharp = np.flatnonzero(turn > corner_deg)
    bend = np.cumsum(np.diff(sharp, prepend=-2) > 1)
    by_turn = np.lexsort((-turn[sharp], bend))
    corners = sharp[by_turn[np.diff(bend[by_turn], prepend=-1) != 0]]
    cuts = np.unique(np.r_[first, last, corners])
    span_lo, span_hi = cuts[:-1], cuts[1:]
    keep = ~np.isin(span_lo, last)  # not the step from one path into the next
    span_lo, span_hi = span_lo[keep], span_hi[keep]
    sp = path_of[span_lo]
    t0 = _unit(at(arc[span_lo] + _TANGENT_PX, sp) - p[span_lo])
    t1 = _unit(at(arc[span_hi] - _TANGENT_PX, sp) - p[span_hi])
    # A loop's seam that is no corner joins smoothly: both sides take its central tangent.
    smooth = closed & np.isin(first, corners, invert=True)
    every = np.arange(len(n))
    seam = _unit(at(arc[first] + _TANGENT_PX, every) - at(arc[last] - _TANGENT_PX, every))
    t0 = np.where((smooth[sp] & (span_lo == first[sp]))[:, None], seam[sp], t0)
    t1 = np.where((smooth[sp] & (span_hi == last[sp]))[:, None], -seam[sp], t1)
    ctrl, starts = _fit_spans(p, span_lo, span_hi, t0, t1, tolerance_px)
    owner = path_of[starts]
    fitted = iter([ctrl[owner == k] for k in range(len(n))])
    return [next(fitted) if ok else np.zeros((0, 4, 2)) for ok in fits]


def fit_cubics(points, tolerance_px: float = 0.4, closed: bool = False,
               corner_deg: float = 30.0) -> np.ndarray:
    """Cubic Béziers ``(m, 4, 2)`` within ``tolerance_px`` of one polyline (``fit_paths``)."""
    return fit_paths([(points, closed)], tolerance_px, corner_deg)[0]
