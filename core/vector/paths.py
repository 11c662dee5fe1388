"""3D vector art: cubic Bézier paths for sketches (open) and icons (closed loops).

``points`` is ``(n_paths, 3*n_segments + 1, 3)`` for open paths and ``(n_paths,
3*n_segments, 3)`` for closed ones, where consecutive segments share end points and a closed
path's last segment ends at its first point.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

__all__ = ["VectorArt", "bezier", "sub_path", "STYLES", "MAX_SEGMENTS", "voxel_downsample", "remove_outliers",
           "farthest_point_seeds", "init_from_points", "random_init", "stroke_width_problem"]

# style -> (closed, segments per path). A sketch's 1 is the default, the paper's one cubic
# (``SketchConfig.segments`` may ask for more); an icon's loop is always 4.
STYLES = {"sketch": (False, 1), "icon": (True, 4)}
MAX_SEGMENTS = 8  # cubics per sketch stroke at most: 25 control points outlast any feature

# Bernstein basis of a cubic; rows are t-powers (1, t, t^2, t^3), columns control points.
_CUBIC = torch.tensor([[1.0, 0.0, 0.0, 0.0],
                       [-3.0, 3.0, 0.0, 0.0],
                       [3.0, -6.0, 3.0, 0.0],
                       [-1.0, 3.0, -3.0, 1.0]], dtype=torch.float64)


def bezier(segments: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Evaluate cubics ``segments (..., 4, D)`` at ``t`` (K,) or (..., K): returns (..., K, D)."""
    basis = _CUBIC.to(segments.dtype).to(segments.device)
    t = t.to(segments.dtype)
    powers = torch.stack([torch.ones_like(t), t, t * t, t * t * t], -1)  # (..., K, 4)
    weights = powers @ basis                                             # (..., K, 4)
    return weights @ segments


def _blossom(ctrl: np.ndarray, a: float, b: float, c: float) -> np.ndarray:
    p = ctrl
    for t in (a, b, c):
        p = (1.0 - t) * p[:-1] + t * p[1:]
    return p[0]


def sub_path(points: np.ndarray, u0: float, u1: float) -> np.ndarray:
    """Control points ``(3 m + 1, 3)`` of the open path ``points (3 s + 1, 3)`` restricted
    to the global parameters [u0, u1] (m = the segments it touches; each piece by
    blossoming, so it traces the same curve exactly)."""
    n_seg = (len(points) - 1) // 3
    out = []
    for j in range(int(np.floor(u0)), n_seg):
        if j >= u1:
            break
        t0, t1 = max(u0 - j, 0.0), min(u1 - j, 1.0)
        if t1 <= t0 and out:
            continue
        ctrl = points[3 * j:3 * j + 4]
        piece = [_blossom(ctrl, t0, t0, t0), _blossom(ctrl, t0, t0, t1),
                 _blossom(ctrl, t0, t1, t1), _blossom(ctrl, t1, t1, t1)]
        out.extend(piece if not out else piece[1:])
    return np.array(out)


def stroke_width_problem(style: str, width) -> str | None:
    """Why ``width`` (px) cannot be the stroke width of ``style`` art, or None. A sketch needs
    a positive width; an icon is a fill without a stroke, so 0 (fill only) is fine there."""
    try:
        width = float(width)
    except (TypeError, ValueError):
        return f"stroke width must be a number, got {width!r}"
    if STYLES[style][0]:
        return None if 0.0 <= width < math.inf else f"an icon's stroke width must be >= 0 (0: fill only), got {width}"
    return None if 0.0 < width < math.inf else f"a sketch's stroke width must be positive, got {width}"


@dataclass
class VectorArt:
    """Control points, style, per-path RGBA colours and the stroke width in pixels.

    ``colors`` is ``(n_paths, 4)`` RGBA in [0, 1]: the stroke colour of a sketch, the fill
    of an icon. ``stroke_width`` is the full drawn width in pixels (diffvg's stroke_width is
    half of it: diffvg 1.5 draws the same 3 px line as ours at 3.0).
    """

    points: torch.Tensor
    style: str = "sketch"
    colors: torch.Tensor | None = None
    stroke_width: float = 3.0

    def __post_init__(self):
        if self.style not in STYLES:
            raise ValueError(f"style must be one of {sorted(STYLES)}, got {self.style!r}")
        if not torch.is_tensor(self.points):
            self.points = torch.as_tensor(np.asarray(self.points), dtype=torch.float32)
        closed, _ = STYLES[self.style]
        p = self.points
        if p.dim() != 3 or p.shape[-1] != 3:
            raise ValueError(f"points must be (n_paths, n_points, 3), got {tuple(p.shape)}")
        n_pts = p.shape[1]
        if (closed and (n_pts < 3 or n_pts % 3)) or (not closed and (n_pts < 4 or (n_pts - 1) % 3)):
            kind = "3*n_segments" if closed else "3*n_segments + 1"
            raise ValueError(f"a {self.style} path needs {kind} points, got {n_pts}")
        if not bool(torch.isfinite(p).all()):
            bad = (~torch.isfinite(p)).reshape(p.shape[0], -1).any(1).nonzero().flatten().tolist()
            raise ValueError(f"control points contain NaN or Inf (paths {bad[:10]})")
        if self.colors is None:
            base = [0.0, 0.0, 0.0, 1.0] if not closed else [0.5, 0.5, 0.5, 1.0]
            self.colors = torch.tensor(base, dtype=p.dtype, device=p.device).repeat(p.shape[0], 1)
        elif not torch.is_tensor(self.colors):
            self.colors = torch.as_tensor(np.asarray(self.colors), dtype=p.dtype, device=p.device)
        if tuple(self.colors.shape) != (p.shape[0], 4):
            raise ValueError(f"colors must be (n_paths, 4) RGBA, got {tuple(self.colors.shape)}")
        problem = stroke_width_problem(self.style, self.stroke_width)
        if problem:
            raise ValueError(problem)

    # -- shape --------------------------------------------------------------------------
    @property
    def closed(self) -> bool:
        return STYLES[self.style][0]

    @property
    def n_paths(self) -> int:
        return self.points.shape[0]

    @property
    def n_segments(self) -> int:
        n = self.points.shape[1]
        return n // 3 if self.closed else (n - 1) // 3

    def segments(self) -> torch.Tensor:
        """``(n_paths, n_segments, 4, 3)``: the control points of each cubic."""
        p = self.points
        if self.closed:
            p = torch.cat([p, p[:, :1]], 1)
        idx = torch.arange(self.n_segments, device=p.device)[:, None] * 3 + torch.arange(4, device=p.device)
        return p[:, idx]

    def sample(self, k: int) -> torch.Tensor:
        """``(n_paths, k, 3)`` points at k uniform parameter values along each whole path.

        Open paths include both end points; closed paths leave out the repeated end.
        """
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}")
        s = self.n_segments
        if self.closed:
            u = torch.arange(k, dtype=torch.float64) / k * s
        else:
            u = torch.linspace(0.0, float(s), k, dtype=torch.float64)
        return self._evaluate(u)

    def sample_arclength(self, k: int, dense: int = 64) -> torch.Tensor:
        """``(n_paths, k, 3)`` points spaced evenly by arc length (differentiable in points).

        The parameter values come from a dense polyline without gradient; the points are then
        evaluated on the curve itself, so gradients flow as for ``sample``.
        """
        s = self.n_segments
        with torch.no_grad():
            u_dense = torch.linspace(0.0, float(s), dense * s + 1, dtype=torch.float64)
            pts = self._evaluate(u_dense).to(torch.float64)
            seg_len = (pts[:, 1:] - pts[:, :-1]).norm(dim=-1)
            cum = torch.cat([torch.zeros_like(seg_len[:, :1]), seg_len.cumsum(1)], 1)
            total = cum[:, -1:].clamp_min(1e-12)
            frac = torch.arange(k, dtype=torch.float64) / k if self.closed \
                else torch.linspace(0.0, 1.0, k, dtype=torch.float64)
            want = frac[None] * total
            j = torch.searchsorted(cum, want.contiguous(), right=True).clamp(1, cum.shape[1] - 1)
            c0, c1 = cum.gather(1, j - 1), cum.gather(1, j)
            w = ((want - c0) / (c1 - c0).clamp_min(1e-12)).clamp(0, 1)
            u = (u_dense[j - 1] + w * (u_dense[1] - u_dense[0]))  # (n, k)
        return self._evaluate(u)

    def _evaluate(self, u: torch.Tensor) -> torch.Tensor:
        """Points at global parameters ``u`` in [0, n_segments], shared (K,) or per path (n, K)."""
        segs = self.segments()  # (n, s, 4, 3)
        s = self.n_segments
        u = u.to(segs.device)
        idx = u.floor().clamp(0, s - 1).long()
        t = u - idx.to(u.dtype)
        if u.dim() == 1:
            idx = idx.expand(self.n_paths, -1)
            t = t.expand(self.n_paths, -1)
        picked = segs.gather(1, idx[..., None, None].expand(-1, -1, 4, 3))  # (n, K, 4, 3)
        return bezier(picked, t[..., None]).squeeze(-2)

    # -- conversions --------------------------------------------------------------------
    def detach(self) -> "VectorArt":
        return VectorArt(self.points.detach().clone(), self.style, self.colors.detach().clone(),
                         self.stroke_width)

    def to(self, device=None, dtype=None) -> "VectorArt":
        return VectorArt(self.points.to(device=device, dtype=dtype), self.style,
                         self.colors.to(device=device, dtype=dtype), self.stroke_width)

    def to_numpy(self) -> dict:
        return {"points": self.points.detach().cpu().numpy().astype(np.float32),
                "colors": self.colors.detach().cpu().numpy().astype(np.float32),
                "style": self.style, "stroke_width": float(self.stroke_width)}

    @staticmethod
    def from_numpy(d: dict) -> "VectorArt":
        return VectorArt(torch.as_tensor(np.asarray(d["points"], dtype=np.float32)), str(d["style"]),
                         torch.as_tensor(np.asarray(d["colors"], dtype=np.float32)),
                         float(d["stroke_width"]))

    def subset(self, index) -> "VectorArt":
        return VectorArt(self.points[index], self.style, self.colors[index], self.stroke_width)


# -- initialisation ------------------------------------------------------------------------

def voxel_downsample(points: np.ndarray, voxel: float = 0.02) -> np.ndarray:
    """One point (the centroid) per occupied voxel of edge ``voxel``."""
    pts = np.asarray(points, dtype=np.float64)
    keys = np.floor(pts / voxel).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    sums = np.zeros((counts.size, 3))
    np.add.at(sums, inverse, pts)
    return sums / counts[:, None]


def remove_outliers(points: np.ndarray, neighbours: int = 20, std_ratio: float = 2.0) -> np.ndarray:
    """Statistical outlier removal: drop points whose mean k-NN distance is unusually large."""
    from scipy.spatial import cKDTree

    pts = np.asarray(points, dtype=np.float64)
    if len(pts) <= neighbours:
        return pts
    dist, _ = cKDTree(pts).query(pts, k=neighbours + 1)
    mean = dist[:, 1:].mean(1)
    keep = mean <= mean.mean() + std_ratio * mean.std()
    return pts[keep]


def farthest_point_seeds(points: np.ndarray, n: int, generator: torch.Generator | None = None) -> np.ndarray:
    """``n`` seeds by farthest-point sampling (fpsample), starting from a seeded random point."""
    import fpsample

    pts = np.asarray(points, dtype=np.float32)
    if len(pts) == 0:
        raise ValueError("cannot seed paths from an empty point cloud")
    if len(pts) < n:  # fewer points than paths: reuse points, the jitter of the init separates them
        reps = int(np.ceil(n / len(pts)))
        pts = np.tile(pts, (reps, 1))
    start = int(torch.randint(len(pts), (1,), generator=generator).item()) if generator is not None else 0
    idx = fpsample.fps_sampling(pts, n, start_idx=start)
    return pts[np.asarray(idx, dtype=np.int64)].astype(np.float64)


def _unit_vectors(n: int, generator: torch.Generator) -> torch.Tensor:
    v = torch.randn((n, 3), generator=generator, dtype=torch.float64)
    return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def _paths_at_seeds(seeds: torch.Tensor, style: str, generator: torch.Generator,
                    scale: float, icon_radius: float, segments: int = 1) -> torch.Tensor:
    n = seeds.shape[0]
    if style == "sketch":
        # The authors' rule: each next control point steps 0.001 + U^3 * 0.01 per axis (over
        # all 3 * segments points, as their num_segments does). We draw a random sign per
        # axis so fresh strokes have no common orientation.
        step = 0.001 + torch.rand((n, 3 * segments, 3), generator=generator, dtype=torch.float64) ** 3 * 0.01
        sign = torch.randint(0, 2, (n, 1, 3), generator=generator).to(torch.float64) * 2 - 1
        offsets = torch.cat([torch.zeros((n, 1, 3), dtype=torch.float64), (step * sign * scale).cumsum(1)], 1)
        return seeds[:, None] + offsets
    # Icon: 12 points on a circle of radius `icon_radius` in a random plane through the seed
    # (a great circle of the authors' sphere, so the loop starts simple, not self-crossing).
    normal = _unit_vectors(n, generator)
    helper = torch.where(normal[:, :1].abs() < 0.9, torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64),
                         torch.tensor([[0.0, 1.0, 0.0]], dtype=torch.float64))
    e1 = torch.linalg.cross(normal, helper)
    e1 = e1 / e1.norm(dim=-1, keepdim=True)
    e2 = torch.linalg.cross(normal, e1)
    ang = torch.arange(12, dtype=torch.float64) / 12 * 2 * np.pi
    circle = torch.cos(ang)[None, :, None] * e1[:, None] + torch.sin(ang)[None, :, None] * e2[:, None]
    return seeds[:, None] + icon_radius * scale * circle


def init_from_points(cloud, n_paths: int, style: str = "sketch", generator: torch.Generator | None = None,
                     voxel: float = 0.02, scale: float = 1.0, icon_radius: float = 0.1,
                     colors=None, stroke_width: float = 3.0, segments: int = 1) -> VectorArt:
    """Paths seeded by farthest-point sampling of a point cloud (voxel down-sampling, outlier
    removal, then FPS), shaped by the init rules of the authors' public code (the paper's Sec. 3.1 gives the
    representation, not its init); ``scale``
    enlarges the fresh strokes/loops for renders of low resolution; ``segments``: cubics per
    sketch stroke (icons' loops are 4).
    """
    if n_paths < 1:
        raise ValueError(f"n_paths must be >= 1, got {n_paths}")
    if style not in STYLES:
        raise ValueError(f"style must be one of {sorted(STYLES)}, got {style!r}")
    pts = np.asarray(cloud, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) == 0:
        raise ValueError("the point cloud for initialisation is empty (or all NaN)")
    generator = generator if generator is not None else torch.Generator().manual_seed(0)
    down = voxel_downsample(pts, voxel) if voxel > 0 else pts
    down = remove_outliers(down)
    seeds = torch.as_tensor(farthest_point_seeds(down, n_paths, generator))
    points = _paths_at_seeds(seeds, style, generator, scale, icon_radius, segments).to(torch.float32)
    if colors is None and style == "icon":
        colors = torch.cat([torch.rand((n_paths, 3), generator=generator), torch.ones(n_paths, 1)], 1)
    return VectorArt(points, style, colors, stroke_width)


def random_init(n_paths: int, style: str = "sketch", generator: torch.Generator | None = None,
                radius: float = 1.0, scale: float = 1.0, icon_radius: float = 0.1,
                stroke_width: float = 3.0, segments: int = 1) -> VectorArt:
    """Paths seeded uniformly inside a sphere of ``radius`` around the origin (``segments``
    as for ``init_from_points``)."""
    generator = generator if generator is not None else torch.Generator().manual_seed(0)
    direction = _unit_vectors(n_paths, generator)
    r = radius * torch.rand((n_paths, 1), generator=generator, dtype=torch.float64) ** (1.0 / 3.0)
    seeds = direction * r
    points = _paths_at_seeds(seeds, style, generator, scale, icon_radius, segments).to(torch.float32)
    colors = None
    if style == "icon":
        colors = torch.cat([torch.rand((n_paths, 3), generator=generator), torch.ones(n_paths, 1)], 1)
    return VectorArt(points, style, colors, stroke_width)
