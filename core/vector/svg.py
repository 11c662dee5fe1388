"""SVG export of the exact perspective projection of a result's paths (and contour layer).

The projection of a 3D cubic is a rational curve, which SVG cannot hold. Each cubic is
split (in its parameter) until the polynomial 2D cubic through the projected end points,
with the exact projected tangents (a Hermite fit), stays within ``tolerance_px`` of the
exactly projected curve at 32 checks per piece. Pixels: x right, y down, ``viewBox="0 0 W
H"`` with the camera's image size, the conventions of ``core.camera``.
"""
from __future__ import annotations

import re
from html import escape
from pathlib import Path

import numpy as np
import torch

from ..camera import Camera
from .paths import VectorArt
from .raster import NEAR_CLIP, path_depths

__all__ = ["to_svg", "svg_elements", "scene_svg", "group_id", "visibility_pieces", "to_svg_sequence"]

_CHECKS = np.linspace(0.0, 1.0, 34)[1:-1]   # interior parameters where a fitted piece is checked
_MAX_DEPTH = 24                              # bisections of one cubic, at most


# -- exact projection of one 3D cubic ---------------------------------------------------------

class _ProjectedCubic:
    """One 3D cubic in OpenCV camera space; exact pixel position and derivative at t."""

    def __init__(self, ctrl_cam: np.ndarray, focal: float, cx: float, cy: float):
        c0, c1, c2, c3 = ctrl_cam
        # power basis: C(t) = a + b t + c t^2 + d t^3
        self.coef = np.stack([c0, 3 * (c1 - c0), 3 * (c2 - 2 * c1 + c0), c3 - 3 * c2 + 3 * c1 - c0])
        self.f, self.cx, self.cy = focal, cx, cy

    def _eval(self, t):
        t = np.asarray(t, dtype=np.float64)[..., None]
        a, b, c, d = self.coef
        p = a + t * (b + t * (c + t * d))
        dp = b + t * (2 * c + 3 * t * d)
        return p, dp

    def xy(self, t):
        p, _ = self._eval(t)
        return np.stack([self.f * p[..., 0] / p[..., 2] + self.cx, self.f * p[..., 1] / p[..., 2] + self.cy], -1)

    def xy_and_tangent(self, t):
        p, dp = self._eval(t)
        z, dz = p[..., 2], dp[..., 2]
        xy = np.stack([self.f * p[..., 0] / z + self.cx, self.f * p[..., 1] / z + self.cy], -1)
        d = np.stack([self.f * (dp[..., 0] * z - p[..., 0] * dz) / z ** 2,
                      self.f * (dp[..., 1] * z - p[..., 1] * dz) / z ** 2], -1)
        return xy, d

    def front_intervals(self, t0: float, t1: float, near: float):
        """Sub-intervals of [t0, t1] where the depth is >= near."""
        a, b, c, d = self.coef[:, 2]
        roots = np.roots([d, c, b, a - near]) if np.any(np.abs([b, c, d]) > 0) else np.array([])
        cuts = sorted(float(r.real) for r in roots if abs(r.imag) < 1e-12 and t0 < r.real < t1)
        knots = [t0] + cuts + [t1]
        out = []
        for lo, hi in zip(knots[:-1], knots[1:]):
            mid = 0.5 * (lo + hi)
            if hi > lo and a + mid * (b + mid * (c + mid * d)) >= near:
                out.append((lo, hi))
        return out

    def fit(self, t0: float, t1: float, tol: float, depth: int = 0) -> list[np.ndarray]:
        """2D cubic control points ``(3, 2)`` (start point omitted) within ``tol`` px."""
        (p0, p3), (d0, d3) = self.xy_and_tangent(np.array([t0, t1]))
        h = (t1 - t0) / 3.0
        q = np.stack([p0, p0 + h * d0, p3 - h * d3, p3])
        s = _CHECKS[:, None]
        bez = ((1 - s) ** 3 * q[0] + 3 * (1 - s) ** 2 * s * q[1] + 3 * (1 - s) * s ** 2 * q[2] + s ** 3 * q[3])
        exact = self.xy(t0 + (t1 - t0) * _CHECKS)
        err = np.max(np.linalg.norm(bez - exact, axis=-1))
        if (err <= tol and np.all(np.isfinite(q))) or depth >= _MAX_DEPTH:
            return [q[1:]]
        mid = 0.5 * (t0 + t1)
        return self.fit(t0, mid, tol, depth + 1) + self.fit(mid, t1, tol, depth + 1)


# -- SVG -------------------------------------------------------------------------------------

def _num(v: float) -> str:
    s = f"{v:.3f}".rstrip("0").rstrip(".")
    return "0" if s in ("-0", "") else s


def _hex(rgb) -> str:
    c = np.clip(np.round(np.asarray(rgb, dtype=np.float64) * 255.0), 0, 255).astype(int)
    return "#{:02x}{:02x}{:02x}".format(*c)


def _runs(cubics, u0: float, u1: float, near: float, closed: bool):
    """Continuous front-of-camera runs of the global parameter range [u0, u1]: lists of
    (segment, t0, t1). For a closed loop a run through the end joins the one at the start."""
    runs, current, last_end = [], [], None
    for i, cubic in enumerate(cubics):
        lo, hi = max(u0, i), min(u1, i + 1)
        if hi <= lo:
            continue
        for a, b in cubic.front_intervals(lo - i, hi - i, near):
            if current and last_end is not None and abs(i + a - last_end) < 1e-12:
                current.append((i, a, b))
            else:
                if current:
                    runs.append(current)
                current = [(i, a, b)]
            last_end = i + b
    if current:
        runs.append(current)
    n = len(cubics)
    if closed and len(runs) > 1 and runs[0][0][0] == 0 and runs[0][0][1] == 0.0 \
            and runs[-1][-1][0] == n - 1 and runs[-1][-1][2] == 1.0:
        runs[0] = runs.pop() + runs[0]
    return runs


def _path_data(cubics, runs, tol: float, closed: bool) -> str:
    parts = []
    for k, run in enumerate(runs):
        seg, t0, _ = run[0]
        start = cubics[seg].xy(np.array([t0]))[0]
        parts.append(("L" if closed and k else "M") + f"{_num(start[0])} {_num(start[1])}")
        for seg, a, b in run:
            for q in cubics[seg].fit(a, b, tol):
                parts.append("C" + " ".join(f"{_num(x)} {_num(y)}" for x, y in q))
    if closed and parts:
        parts.append("Z")
    return "".join(parts)


def _pieces(verdict: np.ndarray, u: np.ndarray, n_segments: int):
    """Split [0, n_segments] where per-sample verdicts change (at the midpoint between the
    two samples): list of (u0, u1, visible)."""
    cuts = [0.0]
    flags = [bool(verdict[0])]
    for i in range(1, len(verdict)):
        if bool(verdict[i]) != flags[-1]:
            cuts.append(0.5 * (u[i - 1] + u[i]))
            flags.append(bool(verdict[i]))
    cuts.append(float(n_segments))
    return [(cuts[i], cuts[i + 1], flags[i]) for i in range(len(flags))]


def visibility_pieces(visible, art: VectorArt):
    """Per path: a list of (u0, u1, visible) pieces of its parameter range, as the SVG
    draws them (``visible``: None, per path ``(n,)`` or per sample ``(n, k)``)."""
    n, s = art.n_paths, art.n_segments
    if visible is None:
        return [[(0.0, float(s), True)] for _ in range(n)]
    v = np.asarray(visible.detach().cpu() if torch.is_tensor(visible) else visible)
    if v.shape == (n,):
        return [[(0.0, float(s), bool(v[i]))] for i in range(n)]
    if v.ndim != 2 or v.shape[0] != n or v.shape[1] < 1:
        raise ValueError(f"visible must be None, ({n},) per path or ({n}, k) per sample, got {v.shape}")
    v = v.astype(bool)
    if art.closed:  # a fill cannot be cut open: the majority of its samples decides
        return [[(0.0, float(s), bool(v[i].mean() >= 0.5))] for i in range(n)]
    u = np.linspace(0.0, float(s), v.shape[1])  # the parameters of VectorArt.sample(k), open paths
    return [_pieces(v[i], u, s) for i in range(n)]


def _layer_paint(width: float, color: str) -> str:
    """The stroke of the contour layer's lines (its contours and a horizon)."""
    if not (width > 0 and np.isfinite(width)):
        raise ValueError(f"contour_width must be positive, got {width}")
    return (f'fill="none" stroke="{color}" stroke-width="{_num(width)}" '
            f'stroke-linecap="round" stroke-linejoin="round"')


def _horizon_group(pieces, width: float, color: str, prefix: str = "") -> list[str]:
    """SVG lines of the ``<g id="horizon">`` group: one ``class="horizon"`` path of the
    horizon's visible pieces, ``(2, 2)`` pixel segments each (``core.visibility.horizon``)."""
    ends = [np.asarray(p, dtype=np.float64) for p in pieces]
    if any(e.shape != (2, 2) or not np.all(np.isfinite(e)) for e in ends):
        raise ValueError("horizon pieces must be finite pixel segments (2, 2)")
    lines = [f'<g id="{prefix}horizon">']
    if ends:
        d = "".join(f"M{_num(a[0])} {_num(a[1])}L{_num(b[0])} {_num(b[1])}" for a, b in ends)
        lines.append(f'<path id="{prefix}horizon-line" class="horizon" data-visible="true" d="{d}" '
                     f'{_layer_paint(width, color)}/>')
    return lines + ["</g>"]


def _contour_group(contours, width: float, color: str, prefix: str = "") -> list[str]:
    """SVG lines of the ``<g id="contours">`` group: one stroked path per contour path
    ``(m, 4, 2)`` of pixel cubics (``core.visibility.contours``); a path ending at its start closes."""
    paint = _layer_paint(width, color)
    lines = [f'<g id="{prefix}contours">']
    for i, path in enumerate(contours):
        ctrl = np.asarray(path, dtype=np.float64)
        if ctrl.ndim != 3 or ctrl.shape[1:] != (4, 2) or not np.all(np.isfinite(ctrl)):
            raise ValueError(f"contour {i} must be finite cubics (m, 4, 2), got shape {ctrl.shape}")
        if not len(ctrl):
            continue
        d = [f"M{_num(ctrl[0, 0, 0])} {_num(ctrl[0, 0, 1])}"]
        d += ["C" + " ".join(f"{_num(x)} {_num(y)}" for x, y in q[1:]) for q in ctrl]
        if np.allclose(ctrl[-1, 3], ctrl[0, 0]) and len(ctrl) > 1:
            d.append("Z")
        lines.append(f'<path id="{prefix}contour-{i}" data-visible="true" d="{"".join(d)}" {paint}/>')
    lines.append("</g>")
    return lines


def _header(width: int, height: int, background) -> list[str]:
    lines = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
             f'viewBox="0 0 {width} {height}">']
    if background is not None:
        lines.append(f'<rect width="{width}" height="{height}" fill="{background}"/>')
    return lines


def to_svg(art: VectorArt, camera: Camera, visible=None, hidden_opacity: float = 0.2,
           tolerance_px: float = 0.25, background=None, near: float = NEAR_CLIP,
           contours=None, contour_width: float = 1.0, contour_color: str = "#000000", horizon=None) -> str:
    """SVG (a string) of ``art`` seen by ``camera``, ``viewBox="0 0 W H"`` at the image size.

    One ``<path id="path-<i>" data-path="<i>">`` per path i; with per-sample visibility
    ``visible (n, k)`` (samples at the parameters of ``VectorArt.sample(k)``) a stroke is
    split where the verdict changes, into ``path-<i>-<j>`` elements (same ``data-path``).
    ``visible (n,)`` marks whole paths; hidden ones are drawn at ``hidden_opacity`` and left
    out at 0; a closed (filled) path takes the majority verdict of its samples. Sketch paths
    are strokes of ``art.stroke_width`` px (round caps and joins, colour and alpha from
    ``art.colors``); icons are even-odd fills, the hidden ones under the visible ones and
    each group in far-to-near order (the rasteriser's order). Parts with camera depth below ``near`` are cut off (fills are closed along the
    near plane). ``background``: None (transparent) or a CSS colour for a full-size rect.
    ``contours``: None, or the camera's view-dependent contour paths (``(m, 4, 2)`` pixel
    cubics each, ``core.visibility.contours.ContourExtractor``), drawn as a ``<g id="contours">`` of
    ``contour_width`` px ``contour_color`` strokes under the strokes (written first).
    ``horizon``: None, or the visible pieces of a ground's horizon (``(2, 2)`` pixel
    segments, ``core.visibility.horizon``), a ``<g id="horizon">`` drawn as the contours
    are, under everything (a horizon lies behind all).
    """
    body = svg_elements(art, camera, visible, hidden_opacity, tolerance_px, near, contours,
                        contour_width, contour_color, horizon=horizon)
    return "\n".join(_header(camera.width, camera.height, background) + body + ["</svg>"]) + "\n"


def svg_elements(art: VectorArt, camera: Camera, visible=None, hidden_opacity: float = 0.2,
                 tolerance_px: float = 0.25, near: float = NEAR_CLIP, contours=None,
                 contour_width: float = 1.0, contour_color: str = "#000000",
                 prefix: str = "", horizon=None) -> list[str]:
    """The SVG lines ``to_svg`` draws between its header and its end (same arguments), with
    every ``id`` starting with ``prefix`` (several results in one drawing, ``scene_svg``)."""
    if not isinstance(art, VectorArt):
        raise TypeError(f"art must be a VectorArt, got {type(art).__name__}")
    if not isinstance(camera, Camera):
        raise TypeError(f"camera must be a core.camera.Camera, got {type(camera).__name__}")
    if not (tolerance_px > 0 and np.isfinite(tolerance_px)):
        raise ValueError(f"tolerance_px must be positive, got {tolerance_px}")
    if not 0.0 <= hidden_opacity <= 1.0:
        raise ValueError(f"hidden_opacity must be in [0, 1], got {hidden_opacity}")
    pts = art.points.detach().cpu().to(torch.float64)
    if not bool(torch.isfinite(pts).all()):
        raise ValueError("control points contain NaN or Inf")
    pieces = visibility_pieces(visible, art)
    segs = art.segments().detach().cpu().to(torch.float64).numpy()      # (n, s, 4, 3)
    view = camera.view_matrix_cv()
    cam_ctrl = segs @ view[:3, :3].T + view[:3, 3]
    k = camera.intrinsics()
    colors = art.colors.detach().cpu().to(torch.float64).numpy()
    order = range(art.n_paths)
    if art.closed and art.n_paths:
        order = np.argsort(-path_depths(art, [camera])[0].cpu().numpy(), kind="stable")
        # Hidden fills go under every visible one, so a faint loop never veils the front.
        order = sorted(order, key=lambda i: pieces[i][0][2])
    lines = [] if horizon is None else _horizon_group(horizon, contour_width, contour_color, prefix)
    if contours is not None:
        lines += _contour_group(contours, contour_width, contour_color, prefix)
    for i in order:
        i = int(i)
        cubics = [_ProjectedCubic(c, k[0, 0], k[0, 2], k[1, 2]) for c in cam_ctrl[i]]
        rgb, alpha = _hex(colors[i, :3]), float(np.clip(colors[i, 3], 0.0, 1.0))
        if art.closed:
            paint = f'fill="{rgb}" fill-opacity="{_num(alpha)}" fill-rule="evenodd" stroke="none"'
        else:
            paint = (f'fill="none" stroke="{rgb}" stroke-opacity="{_num(alpha)}" '
                     f'stroke-width="{_num(art.stroke_width)}" stroke-linecap="round" stroke-linejoin="round"')
        split = len(pieces[i]) > 1
        for j, (u0, u1, shown) in enumerate(pieces[i]):
            if not shown and hidden_opacity == 0:
                continue
            d = _path_data(cubics, _runs(cubics, u0, u1, near, art.closed), tolerance_px, art.closed)
            if not d:
                continue
            ident = f"{prefix}path-{i}-{j}" if split else f"{prefix}path-{i}"
            fade = "" if shown else f' opacity="{_num(hidden_opacity)}"'
            lines.append(f'<path id="{ident}" data-path="{i}" data-visible="{str(shown).lower()}" '
                         f'd="{d}" {paint}{fade}/>')
    return lines


def group_id(name: str) -> str:
    """An XML id from an object name (letters, digits, ``_ . -``; never starting with a digit)."""
    ident = re.sub(r"[^A-Za-z0-9_.-]", "_", name) or "_"
    return ident if not ident[0].isdigit() and ident[0] not in ".-" else "_" + ident


def scene_svg(groups, width: int, height: int, background=None) -> str:
    """One drawing of several results: ``groups`` = ``[(name, elements)]`` (``svg_elements``
    made with ``prefix=group_id(name) + "-"``) in the order to draw them (far to near), each
    a ``<g id="..." data-name="...">``."""
    lines = _header(width, height, background)
    for name, elements in groups:
        lines.append(f'<g id="{group_id(name)}" data-name="{escape(name, quote=True)}">')
        lines += elements
        lines.append("</g>")
    return "\n".join(lines + ["</svg>"]) + "\n"


def to_svg_sequence(art: VectorArt, cameras, visibilities, directory, prefix: str = "view",
                    contours=None, **options) -> list[Path]:
    """One SVG per camera (a camera path) in ``directory`` (created), named
    ``<prefix>_0000.svg`` ...; ``visibilities`` is None or one ``visible`` per camera;
    ``contours`` is None, one contour list per camera, or a function of the camera that
    gives it (e.g. a ``core.visibility.contours.ContourExtractor``). ``options`` go to ``to_svg``.
    Returns the written paths."""
    cameras = list(cameras)
    if visibilities is None:
        visibilities = [None] * len(cameras)
    visibilities = list(visibilities)
    if len(visibilities) != len(cameras):
        raise ValueError(f"{len(cameras)} cameras but {len(visibilities)} visibilities")
    if contours is None or callable(contours):
        per_camera = [None if contours is None else contours(cam) for cam in cameras]
    else:
        per_camera = list(contours)
        if len(per_camera) != len(cameras):
            raise ValueError(f"{len(cameras)} cameras but {len(per_camera)} contour lists")
    out_dir = Path(directory)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for idx, (cam, vis, lines) in enumerate(zip(cameras, visibilities, per_camera)):
        path = out_dir / f"{prefix}_{idx:04d}.svg"
        path.write_text(to_svg(art, cam, vis, contours=lines, **options), encoding="utf-8")
        written.append(path)
    return written
