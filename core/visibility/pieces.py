"""Per-sample verdicts and the pieces they make: a path split where its visibility changes,
runs too short to read as occlusion merged into their neighbours."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch

from ..camera import NEAR
from ..vector.paths import VectorArt

__all__ = ["VisibilityResult", "sample_parameters", "merge_short_runs", "screen_weights", "split_by_verdict",
           "MIN_PIECE", "RELATIVE_PIECE", "HIDDEN_PIECE"]

# Shortest visible or hidden piece of a stroke, as a fraction of the image's larger side
# (5.1 px at 256 px): shorter runs of one verdict read as dashes, not as occlusion, and are
# merged into their neighbours (``merge_short_runs``). Relative, so a view keeps its look at
# any resolution. Measured on the demo's Suzanne (strokes lifted off the surface): 0.01
# leaves 5% of the visible pieces under 4 px, 0.02 none, at 0.983 of samples agreeing with
# exact ray casting (0.993 unmerged), 0.03 costs 0.974.
MIN_PIECE = 0.02
# ...but never more than this share of the curve's own screen length: on a short curve a
# run of a few pixels is real occlusion (spot: 0.958 -> 0.970 of samples agreeing).
RELATIVE_PIECE = 0.25
# A hidden run stands from this share of the limit: a short gap between two visible pieces
# leaves both whole (no dash), while a short visible piece is one (Spot: 0.969 -> 0.972 of
# samples agreeing with ray casts, dash share unchanged).
HIDDEN_PIECE = 0.5


def sample_parameters(k: int, n_segments: int, closed: bool) -> np.ndarray:
    """The global parameters in [0, n_segments] of ``VectorArt.sample(k)``."""
    if closed:
        return np.arange(k) / k * n_segments
    return np.linspace(0.0, float(n_segments), k)


@dataclass
class VisibilityResult:
    """Verdicts of one view. Arrays are numpy: ``importance (n,)`` float (0 without a field;
    NaN for curves whose verdict it cannot change: every sample passes the test, or the test
    is authoritative), ``important (n,)``, ``sample_front (n, k)`` (the depth test), ``in_frame (n, k)`` (inside
    the image, in front of the camera), ``sample_visible (n, k)`` (front, or of an important
    curve where the rule lets importance override the test; runs shorter on screen than the
    evaluator's ``min_piece`` merged into their neighbours), ``front_fraction (n,)`` (front
    share of the in-frame samples) and ``visible (n,)`` (at least ``vote_fraction`` of the
    in-frame samples visible)."""

    importance: np.ndarray
    important: np.ndarray
    sample_front: np.ndarray
    in_frame: np.ndarray
    sample_visible: np.ndarray
    front_fraction: np.ndarray
    visible: np.ndarray
    n_segments: int
    closed: bool

    @property
    def k(self) -> int:
        return self.sample_visible.shape[1]

    def all_drawn(self) -> "VisibilityResult":
        """These verdicts with every sample and curve visible: what an icon with opaque
        fills draws (its far-to-near order alone hides what lies behind)."""
        return dataclasses.replace(self, sample_visible=np.ones_like(self.sample_visible),
                                   visible=np.ones_like(self.visible))

    def smoothed(self, min_run: int = 2) -> np.ndarray:
        """``sample_visible`` with runs shorter than ``min_run`` samples flipped to their
        neighbours' verdict (one-sample flickers are noise, not a visibility change)."""
        return merge_short_runs(self.sample_visible, np.ones(self.sample_visible.shape), min_run,
                                self.closed)

    def intervals(self, min_run: int = 1) -> list[list[tuple[float, float, bool]]]:
        """Per curve, ``(u0, u1, visible)`` pieces covering its parameter range [0, n_segments]
        in order; a piece boundary lies halfway between two samples of different verdicts.
        Closed curves are cut at u = 0, so a run across the seam gives two pieces."""
        verdicts = self.smoothed(min_run)
        u = sample_parameters(self.k, self.n_segments, self.closed)
        end = float(self.n_segments)
        out = []
        for row in verdicts:
            cuts, values = [0.0], [bool(row[0])]
            for i in np.nonzero(row[1:] != row[:-1])[0]:
                cuts.append(0.5 * (u[i] + u[i + 1]))
                values.append(bool(row[i + 1]))
            if self.closed and row[-1] != row[0]:  # sample 0 also owns the end of the loop
                cuts.append(end - 0.5 * end / self.k)
                values.append(bool(row[0]))
            cuts.append(end)
            out.append([(cuts[i], cuts[i + 1], values[i]) for i in range(len(values))])
        return out


def _runs(row: list, weights: list, closed: bool) -> list[list]:
    """``[start, count, value, weight]`` runs of equal values of ``row`` (plain lists: a row
    is 32 samples, where numpy's per-call cost is most of the work); on a closed curve the
    wrap joins the last run to the first."""
    runs, start = [], 0
    for i in range(1, len(row) + 1):
        if i == len(row) or row[i] != row[start]:
            runs.append([start, i - start, row[start], sum(weights[start:i])])
            start = i
    if closed and len(runs) > 1 and runs[0][2] == runs[-1][2]:
        last = runs.pop()
        runs[0] = [last[0], last[1] + runs[0][1], last[2], last[3] + runs[0][3]]
    return runs


def merge_short_runs(verdicts: np.ndarray, weights: np.ndarray, min_length,
                     closed: bool, hidden_scale: float = 1.0) -> np.ndarray:
    """``verdicts (n, k)`` with every run of equal verdicts whose length (the sum of its
    samples' ``weights``) is below ``min_length`` (one number, or one per row; for hidden
    runs ``hidden_scale`` times that) flipped to its neighbours' verdict, shortest (against
    its limit) first, until each row's runs are all long enough or the row is one run.

    Shortest first, so a flicker inside a long run is absorbed before it could tip the
    balance between two runs of real length."""
    out = np.array(verdicts, dtype=bool, copy=True)
    limits = np.broadcast_to(np.asarray(min_length, dtype=np.float64), (len(out),))
    weights = np.asarray(weights, dtype=np.float64)
    k = out.shape[1]
    # rows of one run (the common case) or no merging: nothing to do
    for i in np.flatnonzero(out.any(1) & ~out.all(1) & (limits > 0)).tolist():
        runs, limit = _runs(out[i].tolist(), weights[i].tolist(), closed), float(limits[i])
        flipped = False
        while len(runs) > 1:
            lengths = [r[3] if r[2] else r[3] / hidden_scale for r in runs]
            shortest = min(range(len(runs)), key=lengths.__getitem__)  # the first, as argmin
            if lengths[shortest] >= limit:
                break
            runs[shortest][2] = not runs[shortest][2]
            runs, flipped = _joined(runs, closed), True
        if flipped:
            row = []
            for start, count, value, _ in runs:
                row += [(start + j) % k for j in range(count)]
            out[i, row] = [value for _, count, value, _ in runs for _ in range(count)]
    return out


def _joined(runs: list, closed: bool) -> list:
    """``runs`` ([start, count, value, weight]) with neighbours of one value joined; on a
    closed curve the last joins the first across the wrap, as ``_runs`` joins them."""
    out = [runs[0]]
    for run in runs[1:]:
        if run[2] == out[-1][2]:
            out[-1] = [out[-1][0], out[-1][1] + run[1], run[2], out[-1][3] + run[3]]
        else:
            out.append(run)
    if closed and len(out) > 1 and out[0][2] == out[-1][2]:
        last = out.pop()
        out[0] = [last[0], last[1] + out[0][1], last[2], last[3] + out[0][3]]
    return out


def screen_weights(xy: np.ndarray, z: np.ndarray, closed: bool) -> np.ndarray:
    """``(n, k)`` screen length (px) each sample stands for: half the distance to each
    neighbour along its curve. Samples at or behind the near plane weigh infinitely, so
    what the camera cannot draw is never merged into what it can."""
    gaps = np.linalg.norm(np.diff(xy, axis=1), axis=-1)                    # (n, k-1)
    if closed:
        gaps = np.concatenate([gaps, np.linalg.norm(xy[:, :1] - xy[:, -1:], axis=-1)], axis=1)
        w = 0.5 * (gaps + np.roll(gaps, 1, axis=1))
    else:
        pad = np.zeros((len(xy), 1))
        w = 0.5 * (np.concatenate([pad, gaps], 1) + np.concatenate([gaps, pad], 1))
    return np.where(z > NEAR, w, np.inf)


def split_by_verdict(art: VectorArt, result: "VisibilityResult") -> tuple[VectorArt, np.ndarray]:
    """The pieces a view draws, as the Blender split and the SVG export draw them: every open
    curve cut where its samples' verdict changes (``result.intervals()``), one cubic per
    segment of a piece, colours and width carried over; and ``(m,)`` bools, which pieces are
    visible. Closed curves (fills) stay whole, with their curve verdict."""
    from ..vector.paths import sub_path

    if art.closed:
        return art.detach().to("cpu"), np.asarray(result.visible, dtype=bool)
    pts = art.points.detach().cpu().double().numpy()
    cubics, owner, shown = [], [], []
    for i, pieces in enumerate(result.intervals()):
        for u0, u1, visible in pieces:
            ctrl = sub_path(pts[i], u0, u1)
            count = (len(ctrl) - 1) // 3
            cubics += [ctrl[3 * j:3 * j + 4] for j in range(count)]
            owner += [i] * count
            shown += [visible] * count
    points = torch.as_tensor(np.array(cubics).reshape(-1, 4, 3), dtype=art.points.dtype)
    return (VectorArt(points, "sketch", art.colors.detach().cpu()[owner], art.stroke_width),
            np.array(shown, dtype=bool))
