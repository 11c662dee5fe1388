"""Differentiable rasteriser of the exact perspective projection of 3D Bézier paths.

Pure PyTorch (CPU, CUDA, MPS), no compiled extension. Each 3D cubic is sampled densely (the
number of samples per cubic adapts to its projected size and bend, so the chord error stays
near ``CHORD_TOL_PX``) and the *samples* are projected with the camera; the control points
are never projected as a 2D Bézier, so depth changes along a curve are drawn exactly.

Conventions
- Images are ``(3, H, W)`` / ``(B, 3, H, W)`` float in [0, 1]; pixels x right, y down, pixel
  centres at +0.5 (``core.camera``).
- Strokes (``style="sketch"``) are ``art.stroke_width`` pixels wide in total, with round caps
  and joins: a pixel's coverage is the 1D box-filter overlap of a 1 px pixel with the band
  ``|d| <= width/2`` around the path (d = distance of the pixel centre to the projected
  polyline), i.e. a 1 px linear anti-aliasing ramp. diffvg's ``stroke_width`` is the
  half-width: diffvg 1.5 draws what ours draws at 3.0.
- Fills (``style="icon"``) use the even-odd rule; the edge is anti-aliased by the signed
  distance to the boundary (coverage ``clamp(0.5 + sd, 0, 1)``).
- A path's alpha is ``coverage * colors[:, 3] * opacity``; paths are composited with the
  over operator onto ``background`` (white by default): strokes in path order (path 0 at the
  bottom, like SVG document order), icons far-to-near by the mean camera depth of each path
  in each view (``path_depths``).
- Points with camera depth below ``NEAR_CLIP`` are clipped away: polyline edges that cross
  the near plane are cut where they meet it, edges behind it are dropped, and closed paths
  are closed again along the near plane, so nothing explodes (finite values and gradients).
- Art with 0 paths renders the background; paths out of view give a zero gradient.
- In a batch, each path is sampled as finely as its most demanding view needs, so a view
  rendered alone can differ from its batch render by a sliver of edge coverage.
- Rendering runs in the dtype of ``art.points`` (float32, or float64 e.g. for gradcheck).

Algorithm, for all views at once (paths and pixels numbered per view), without autograd
first: the nearest-edge search visits only the pixels near each polyline edge (a short
window per pixel column along the edge's major axis) and keeps, for every (path, pixel)
within reach, the nearest edge. Strokes: those pixels are the fragments. Fills: each path's
box is cut into ``TILE`` x ``TILE`` (path, tile) entries, and even-odd parity comes from
per-row crossing counts (a sort, ``searchsorted`` per tile row and a small in-tile
histogram). An entry no edge comes near is a block, wholly inside or outside (one parity
test); an inside block of an opaque fill hides every entry below it in its tile (the
transmittance under it is below 1e-6), so those are dropped before the search and the
per-pixel parity, and what lies under an opaque interior pixel is culled likewise, so opaque
icons cost about one fragment per pixel there, however many loops lie behind. Then only the
fragments in the anti-aliasing band get a differentiable coverage, from their nearest edge
alone, and the fragments are composited by a segmented suffix sum of ``log(1 - alpha)`` (a
log-space cumulative product of transmittance), so memory grows with the covered pixels, not
with paths x pixels.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from ..camera import Camera, project_many
from .paths import VectorArt, bezier, stroke_width_problem

__all__ = ["render", "render_batch", "subdivisions", "path_depths", "sample_polylines",
           "NEAR_CLIP", "CHORD_TOL_PX", "TILE"]

NEAR_CLIP = 1e-2          # camera units; edges closer than this to the camera are clipped
CHORD_TOL_PX = 0.1        # target distance of the polyline chords from the projected curve
MIN_SUBDIV, MAX_SUBDIV = 4, 64  # polyline edges per cubic (>= 4 so inner control points get gradients)
TILE = 8                  # pixel tile edge used to pair edges with pixels
_CHUNK = 1 << 21          # (pair x pixel) elements evaluated at once in the no-grad search
_ALPHA_MAX = 1.0 - 1e-6   # keeps log(1 - alpha) finite while passing gradients at alpha = 1


# -- inputs -----------------------------------------------------------------------------------

def _background(background, dtype, device) -> torch.Tensor:
    bg = torch.as_tensor(background, dtype=dtype, device=device).reshape(-1)
    if bg.numel() == 1:
        bg = bg.expand(3)
    if bg.numel() != 3 or not bool(torch.isfinite(bg).all()):
        raise ValueError(f"background must be a finite grey level or RGB triple, got {background!r}")
    return bg


def _opacity(opacity, n_views: int, n_paths: int, dtype, device) -> torch.Tensor:
    if opacity is None:
        return torch.ones((n_views, n_paths), dtype=dtype, device=device)
    op = opacity if torch.is_tensor(opacity) else torch.as_tensor(np.asarray(opacity))
    op = op.to(device=device, dtype=dtype)
    if op.dim() == 1 and op.shape[0] == n_paths:
        op = op.expand(n_views, n_paths)
    if tuple(op.shape) != (n_views, n_paths):
        raise ValueError(f"opacity must be ({n_paths},) or ({n_views}, {n_paths}) for {n_paths} "
                         f"paths and {n_views} views, got {tuple(op.shape)}")
    if not bool(torch.isfinite(op).all()):
        raise ValueError("opacity contains NaN or Inf")
    return op


def _check_art(art: VectorArt, cameras) -> None:
    if not isinstance(art, VectorArt):
        raise TypeError(f"art must be a VectorArt, got {type(art).__name__}")
    if len(cameras) == 0:
        raise ValueError("render_batch needs at least one camera")
    for cam in cameras:
        if not isinstance(cam, Camera):
            raise TypeError(f"cameras must be core.camera.Camera objects, got {type(cam).__name__}")
    if not bool(torch.isfinite(art.points).all()):
        raise ValueError("control points contain NaN or Inf")
    if not bool(torch.isfinite(art.colors).all()):
        raise ValueError("colors contain NaN or Inf")
    problem = stroke_width_problem(art.style, art.stroke_width)
    if problem:
        raise ValueError(problem)


# -- sampling --------------------------------------------------------------------------------

def subdivisions(art: VectorArt, cameras, near: float = NEAR_CLIP) -> torch.Tensor:
    """Polyline edges per cubic for each path, ``(n_paths,)`` long, from the projected bend.

    A chord over a parameter step h deviates from the curve by about h^2 |C''| / 8, with C''
    the second derivative of the projected curve (estimated by second differences of 9
    projected samples); paths reaching behind the near plane in any view get the maximum.
    The most any of ``cameras`` needs: a batch rendered in parts draws the same polylines
    when each part is given the whole batch's (``render_batch``'s ``subdiv``).
    """
    with torch.no_grad():
        segs = art.segments().detach()
        t = torch.linspace(0.0, 1.0, 9, dtype=segs.dtype, device=segs.device)
        xy, z = project_many(cameras, bezier(segs, t))            # (B, n, s, 9, 2), (B, n, s, 9)
        second = (xy[..., 2:, :] - 2 * xy[..., 1:-1, :] + xy[..., :-2, :]).norm(dim=-1)
        bend = second.amax(-1) * 64.0                              # |C''| with h = 1/8
        length = (xy[..., 1:, :] - xy[..., :-1, :]).norm(dim=-1).sum(-1)
        k = torch.maximum(torch.sqrt(bend / (8.0 * CHORD_TOL_PX)), length / 16.0)
        k = torch.nan_to_num(k, nan=MAX_SUBDIV, posinf=MAX_SUBDIV)
        k = k.amax(dim=(0, 2))
        behind = (z < near).flatten(2).any(-1).any(0)
        k = torch.where(behind, torch.full_like(k, MAX_SUBDIV), k)
        return k.ceil().clamp(MIN_SUBDIV, MAX_SUBDIV).long()


def sample_polylines(art: VectorArt, subdiv: torch.Tensor):
    """World-space polyline of every path: ``points (N, 3)`` (differentiable in art.points),
    ``edges (E, 2)`` point indices in path order (closed paths wrap around) and
    ``edge_path (E,)``. Path p has ``subdiv[p]`` edges per cubic at uniform parameters.
    """
    segs = art.segments()                                          # (n, s, 4, 3)
    device = segs.device
    n, s = art.n_paths, art.n_segments
    subdiv = subdiv.to(device)
    count = subdiv * s + (0 if art.closed else 1)                  # points per path
    offset = torch.cumsum(count, 0) - count
    path = torch.repeat_interleave(torch.arange(n, device=device), count)
    local = torch.arange(path.numel(), device=device) - offset[path]
    k = subdiv[path]
    seg = torch.div(local, k, rounding_mode="floor").clamp(max=s - 1)
    t = ((local - seg * k).to(segs.dtype) / k.to(segs.dtype))[:, None]
    points = bezier(segs[path, seg][:, None], t[:, None]).reshape(-1, 3)
    n_edges = count if art.closed else count - 1
    e_path = torch.repeat_interleave(torch.arange(n, device=device), n_edges)
    e_local = torch.arange(e_path.numel(), device=device) - (torch.cumsum(n_edges, 0) - n_edges)[e_path]
    start = offset[e_path]
    edges = torch.stack([start + e_local, start + (e_local + 1) % count[e_path]], -1)
    return points, edges, e_path


def path_depths(art: VectorArt, cameras, k: int = 32) -> torch.Tensor:
    """Mean camera depth of each path in each view, ``(B, n_paths)`` (no gradient).

    The far-to-near order of icons in ``render_batch`` and in ``core.vector.svg.to_svg``.
    """
    with torch.no_grad():
        _, z = project_many(cameras, art.detach().sample(k))
        return z.mean(-1)


# -- near-plane clipping ------------------------------------------------------------------

def _clip_view(points, xy, z, edges, e_path, camera: Camera, closed: bool, near: float):
    """2D edge end points ``a, b (E', 2)`` of one view after near-plane clipping, ``e_path``."""
    za, zb = z[edges[:, 0]], z[edges[:, 1]]
    front_a, front_b = za >= near, zb >= near
    keep = front_a | front_b
    a, b = xy[edges[:, 0]], xy[edges[:, 1]]
    cross = (front_a ^ front_b).nonzero().flatten()
    if cross.numel() == 0:
        return a[keep], b[keep], e_path[keep]
    e0, e1 = edges[cross, 0], edges[cross, 1]
    s = ((near - za[cross]) / (zb[cross] - za[cross]))[:, None]   # where the edge meets the plane
    hit, _ = camera.project(points[e0] + s * (points[e1] - points[e0]))
    fa = front_a[cross, None]
    a = a.index_put((cross,), torch.where(fa, a[cross], hit))
    b = b.index_put((cross,), torch.where(fa, hit, b[cross]))
    a, b, path = [a[keep]], [b[keep]], [e_path[keep]]
    if closed:  # walk each loop: join every exit from the front half-space to the next entry
        exits = front_a[cross].tolist()
        owner = e_path[cross].tolist()
        by_path: dict[int, list[int]] = {}
        for i, p in enumerate(owner):
            by_path.setdefault(p, []).append(i)
        join_a, join_b, join_p = [], [], []
        for p, idx in by_path.items():
            first = next(j for j, i in enumerate(idx) if exits[i])
            idx = idx[first:] + idx[:first]
            for j in range(0, len(idx) - 1, 2):
                join_a.append(idx[j])
                join_b.append(idx[j + 1])
                join_p.append(p)
        if join_a:
            a.append(hit[join_a])
            b.append(hit[join_b])
            path.append(torch.as_tensor(join_p, device=e_path.device))
    return torch.cat(a), torch.cat(b), torch.cat(path)


# -- rasterisation -----------------------------------------------------------------

def _distance2(px, py, ax, ay, bx, by):
    """Squared distance of points (px, py) to segments a-b (all broadcast together)."""
    dx, dy = bx - ax, by - ay
    qx, qy = px - ax, py - ay
    len2 = dx * dx + dy * dy
    t = ((qx * dx + qy * dy) / len2.clamp_min(1e-12)).clamp(0.0, 1.0)
    ex, ey = qx - t * dx, qy - t * dy
    return ex * ex + ey * ey


def _distance2_inplace(px, py, a, b):
    """``_distance2`` of pixel centres ``(P, K)`` to edges ``a, b (P, 2)``, without
    autograd and with few temporaries (the hot loop of the nearest-edge search)."""
    d = b - a
    inv = 1.0 / (d * d).sum(-1).clamp_min(1e-12)
    qx, qy = px - a[:, :1], py - a[:, 1:]
    t = qx * d[:, :1]
    t.addcmul_(qy, d[:, 1:]).mul_(inv[:, None]).clamp_(0.0, 1.0)
    qx.addcmul_(t, d[:, :1], value=-1.0)
    qy.addcmul_(t, d[:, 1:], value=-1.0)
    return qx.mul_(qx).addcmul_(qy, qy)


def _tile_ranges(lo, hi, n_tx: int, n_ty: int, W: int, H: int):
    """Inclusive tile index ranges of boxes [lo, hi] (pixels) clipped to the image, and counts."""
    inside = (hi[:, 0] >= 0) & (hi[:, 1] >= 0) & (lo[:, 0] <= W) & (lo[:, 1] <= H)
    tx0 = (lo[:, 0] / TILE).floor().clamp(0, n_tx - 1).long()
    ty0 = (lo[:, 1] / TILE).floor().clamp(0, n_ty - 1).long()
    tx1 = (hi[:, 0] / TILE).floor().clamp(0, n_tx - 1).long()
    ty1 = (hi[:, 1] / TILE).floor().clamp(0, n_ty - 1).long()
    count = torch.where(inside, (tx1 - tx0 + 1) * (ty1 - ty0 + 1), torch.zeros_like(tx0))
    return tx0, ty0, tx1, count


def _expand_tiles(tx0, ty0, tx1, count, n_tx: int):
    """(owner, tile) for every tile of every owner's range."""
    owner = torch.repeat_interleave(torch.arange(count.numel(), device=count.device), count)
    local = torch.arange(owner.numel(), device=count.device) - (torch.cumsum(count, 0) - count)[owner]
    width = (tx1 - tx0 + 1)[owner]
    tx = tx0[owner] + local % width
    ty = ty0[owner] + torch.div(local, width, rounding_mode="floor")
    return owner, ty * n_tx + tx


_PIX = {}


def _tile_pixels(device):
    """Offsets (x, y) of the pixels inside a tile, ``(TILE*TILE,)`` each."""
    if device not in _PIX:
        i = torch.arange(TILE * TILE, device=device)
        _PIX[device] = (i % TILE, torch.div(i, TILE, rounding_mode="floor"))
    return _PIX[device]


def _nearest_edges(a, b, e_path, reach: float, W: int, H: int):
    """Every (path, pixel) whose centre lies within ``reach`` of one of the path's edges
    ``a, b (E, 2)``: sorted keys ``path * H * W + pixel``, the squared distance (float32) and
    the nearest edge. No gradient.

    Only pixels near an edge are visited: along the edge's major axis, every pixel column
    within reach of it holds its pixel centres within reach in a window of
    ``+-reach * sqrt(2)`` around the edge's point at the column centre (clamped to the edge),
    so ``floor(2 sqrt(2) reach) + 1`` pixels per column. The window is laid out in float64
    (exact for float32 end points; MPS has none, and its float32 rounding stays inside the
    1e-3 px margin for coordinates up to about 1e4 px). (float32 bits of d^2, edge index)
    pack into one int64, so a single ``scatter_reduce`` amin finds the minimum and its
    (lowest) argmin at once.
    """
    device, n_edges = a.device, a.shape[0]
    ends = torch.stack([a, b], 1).to(torch.float32 if device.type == "mps" else torch.float64)  # (E, 2 ends, xy)
    steep = (ends[:, 1, 1] - ends[:, 0, 1]).abs() > (ends[:, 1, 0] - ends[:, 0, 0]).abs()
    uv = torch.where(steep[:, None, None], ends.flip(-1), ends)     # u: the major axis
    ua, va, ub, vb = uv[:, 0, 0], uv[:, 0, 1], uv[:, 1, 0], uv[:, 1, 1]
    n_u = torch.where(steep, H, W)
    n_v = torch.where(steep, W, H)
    r = reach + 1e-3
    u_lo, u_hi = torch.minimum(ua, ub), torch.maximum(ua, ub)
    big = float(max(W, H) + 1)
    first = torch.maximum(torch.ceil(u_lo - r - 0.5).clamp(-1, big).long(), torch.zeros_like(n_u))
    last = torch.minimum(torch.floor(u_hi + r - 0.5).clamp(-1, big).long(), n_u - 1)
    off = (torch.minimum(va, vb) - r > n_v) | (torch.maximum(va, vb) + r < 0)
    count = torch.where(off, 0, (last - first + 1).clamp_min(0))
    edge = torch.repeat_interleave(torch.arange(n_edges, device=device), count)
    col = first[edge] + torch.arange(edge.numel(), device=device) - (torch.cumsum(count, 0) - count)[edge]
    slope = torch.where(ub != ua, (vb - va) / (ub - ua), torch.zeros_like(ua))
    uc = torch.minimum(torch.maximum(col.to(ends.dtype) + 0.5, u_lo[edge]), u_hi[edge])
    v = va[edge] + (uc - ua[edge]) * slope[edge]
    w = r * math.sqrt(2.0)
    n_rows = int(2.0 * w) + 1
    row0 = torch.ceil(v - w - 0.5).clamp(-n_rows - 1, big).long()
    keys, packs = [], []
    step = max(1, _CHUNK // n_rows)
    rows = torch.arange(n_rows, device=device)
    for lo in range(0, edge.numel(), step):
        e, c, s = edge[lo:lo + step], col[lo:lo + step, None], steep[edge[lo:lo + step], None]
        row = row0[lo:lo + step, None] + rows
        ok = (row >= 0) & (row < n_v[e][:, None])
        x, y = torch.where(s, row, c), torch.where(s, c, row)
        d2 = _distance2_inplace(x.to(a.dtype) + 0.5, y.to(a.dtype) + 0.5, a[e], b[e]).float()
        ok = (ok & (d2 < reach * reach)).flatten().nonzero().squeeze(1)
        e = e.index_select(0, torch.div(ok, n_rows, rounding_mode="floor"))
        keys.append(e_path.index_select(0, e) * (H * W) + (y * W + x).flatten().index_select(0, ok))
        packs.append((d2.flatten().index_select(0, ok).view(torch.int32).to(torch.int64) << 32) | e)
    key = torch.cat(keys) if keys else torch.zeros(0, dtype=torch.long, device=device)
    packed = torch.cat(packs) if packs else key
    key, inverse = torch.unique(key, return_inverse=True)
    best = torch.full(key.shape, 0x7F800000 << 32, dtype=torch.int64, device=device)
    best.scatter_reduce_(0, inverse, packed, reduce="amin")
    return key, (best >> 32).to(torch.int32).view(torch.float32), best & 0xFFFFFFFF


def _lookup(keys, query):
    """Slot of each query in the sorted unique ``keys``, and whether it is there."""
    slot = torch.searchsorted(keys, query).clamp_max(max(keys.numel() - 1, 0))
    found = keys[slot] == query if keys.numel() else torch.zeros_like(query, dtype=torch.bool)
    return slot, found


def _crossings(a, b, e_path, W: int, H: int):
    """Where the rays from the pixel centres towards +x cross the edges, row by row.

    Returns the sorted keys ``(path * H + row) * (W + 1) + j`` of all crossings (one at
    column boundary j lies right of the pixel columns ``< j``) and ``(path, row, j)`` of
    those strictly inside a tile.
    """
    device = a.device
    ya, yb = a[:, 1], b[:, 1]
    r0 = torch.ceil(torch.minimum(ya, yb) - 0.5).clamp(0, H).long()
    r1 = torch.ceil(torch.maximum(ya, yb) - 0.5).clamp(0, H).long()  # rows r0..r1-1: centres in [ymin, ymax)
    count = (r1 - r0).clamp_min(0)
    edge = torch.repeat_interleave(torch.arange(count.numel(), device=device), count)
    row = r0[edge] + torch.arange(edge.numel(), device=device) - (torch.cumsum(count, 0) - count)[edge]
    w = (row.to(a.dtype) + 0.5 - ya[edge]) / (yb[edge] - ya[edge])
    x_cross = a[edge, 0] + w * (b[edge, 0] - a[edge, 0])
    j = torch.ceil(x_cross - 0.5).clamp(0, W).long()
    path = e_path[edge]
    keys, _ = torch.sort((path * H + row) * (W + 1) + j)
    inner = ((j % TILE != 0) & (j > 0)).nonzero().squeeze(1)
    return keys, tuple(t.index_select(0, inner) for t in (path, row, j))


def _right_of(keys, entry_key, col: int, rows: int, n_tiles: int, n_tx: int, W: int, H: int):
    """Crossings right of pixel column ``col`` of each (path, tile) entry's tile in its first
    ``rows`` rows, ``(n_entries, rows)``: two ``searchsorted`` in the sorted crossing keys
    per row. Columns past the image's edge count none (its crossings at j = W lie at them)."""
    tile = entry_key % n_tiles
    y = (torch.div(tile, n_tx, rounding_mode="floor") * TILE)[:, None] + torch.arange(rows, device=keys.device)
    x = (tile % n_tx * TILE + col)[:, None].clamp_max(W)
    base = (torch.div(entry_key, n_tiles, rounding_mode="floor")[:, None] * H + y) * (W + 1)
    return torch.searchsorted(keys, base + W, right=True) - torch.searchsorted(keys, base + x, right=True)


def _parity(crossings, entry_key, n_tiles: int, n_tx: int, W: int, H: int):
    """Even-odd inside test of every pixel of every (path, tile) entry: ``(n_entries, T*T)``.

    A pixel is inside when an odd number of its path's edges cross the ray from its centre
    towards +x (``_crossings``): those right of the whole tile per entry row
    (``_right_of``), plus those inside the tile, in a small per-entry histogram over
    mirrored columns whose prefix sums count the crossings right of each pixel.
    """
    keys, (path, row, j) = crossings
    n_entries = entry_key.numel()
    right = _right_of(keys, entry_key, TILE - 1, TILE, n_tiles, n_tx, W, H)
    key = path * n_tiles + torch.div(row, TILE, rounding_mode="floor") * n_tx + torch.div(j - 1, TILE, rounding_mode="floor")
    slot, found = _lookup(entry_key, key)
    flat = (slot * TILE + row % TILE) * TILE + (TILE - 1 - (j - 1) % TILE)
    hist = torch.zeros(n_entries * TILE * TILE, dtype=torch.int32, device=keys.device)
    hist.index_add_(0, flat[found], torch.ones_like(flat[found], dtype=torch.int32))
    inside_tile = hist.reshape(n_entries, TILE, TILE).cumsum(-1)
    return ((right[:, :, None] + inside_tile) & 1).bool().flip(-1).reshape(n_entries, TILE * TILE)


def _entry_pixels(entry_key, n_paths: int, n_tiles: int, n_tx: int, W: int, H: int):
    """The pixels of the (path, tile) entries that lie in the image, as flat entry pixels
    ``entry * T*T + i`` (``(n, T*T)`` bool), and each entry's first pixel index
    ``view * H * W + pixel`` (``n_paths`` paths per view)."""
    ox, oy = _tile_pixels(entry_key.device)
    tile = entry_key % n_tiles
    view = torch.div(entry_key, n_tiles * n_paths, rounding_mode="floor")
    x0, y0 = tile % n_tx * TILE, torch.div(tile, n_tx, rounding_mode="floor") * TILE
    return (ox < (W - x0)[:, None]) & (oy < (H - y0)[:, None]), (view * H + y0) * W + x0


def _flat_pixels(origin, flat, W: int):
    """Pixel index of flat entry pixels ``entry * T*T + i`` from the entries' first pixels."""
    ox, oy = _tile_pixels(origin.device)
    return (origin.index_select(0, torch.div(flat, TILE * TILE, rounding_mode="floor"))
            + (oy * W + ox).index_select(0, flat % (TILE * TILE)))


def _fill_fragments(a, b, e_path, opaque, n_views: int, H: int, W: int):
    """Fragments of even-odd fills (paths numbered as in ``_render_views``; ``opaque``: alpha
    1), sorted by pixel and bottom to top within one: ``pix``, ``path``, the nearest edge of
    those in the anti-aliasing band (-1 for the others: they lie inside, fully covered) and
    whether each lies inside. No gradient.

    Each path's box is cut into ``TILE`` x ``TILE`` (path, tile) entries. An entry no edge's
    reach box touches is a block: wholly inside or wholly outside its path (no edge passes
    between its pixel centres), so one parity test decides it. What lies under the interior
    of an opaque fill shows through 1e-6 of it, so it is culled: entries below an inside
    block of an opaque path in its tile before the nearest-edge search and the per-pixel
    parity, fragments below an opaque inside pixel before the sort. A block gives 64
    fragments of coverage 1 without a search or per-pixel parity.
    """
    device = a.device
    n_tx, n_ty = -(-W // TILE), -(-H // TILE)
    n_tiles, n_pix = n_tx * n_ty, TILE * TILE
    n_all = opaque.numel()
    n_paths = n_all // n_views
    lo, hi = torch.minimum(a, b) - (0.5 + 1e-3), torch.maximum(a, b) + (0.5 + 1e-3)
    tx0, ty0, tx1, count = _tile_ranges(lo, hi, n_tx, n_ty, W, H)
    pair_edge, pair_tile = _expand_tiles(tx0, ty0, tx1, count, n_tx)
    pair_key = e_path.index_select(0, pair_edge) * n_tiles + pair_tile
    edge_key = torch.unique(pair_key)
    init = torch.full((n_all, 2), math.inf, dtype=a.dtype, device=device)
    plo = init.scatter_reduce(0, e_path[:, None].expand(-1, 2), lo, "amin")
    phi = (-init).scatter_reduce(0, e_path[:, None].expand(-1, 2), hi, "amax")
    has = torch.isfinite(plo[:, 0])
    plo, phi = torch.where(has[:, None], plo, -1.0), torch.where(has[:, None], phi, -1.0)
    owner, tile = _expand_tiles(*_tile_ranges(plo, phi, n_tx, n_ty, W, H), n_tx)
    box_key = owner * n_tiles + tile                              # sorted and unique
    block_key = box_key[~_lookup(edge_key, box_key)[1]]
    crossings = _crossings(a, b, e_path, W, H)
    block_key = block_key[(_right_of(crossings[0], block_key, 0, 1, n_tiles, n_tx, W, H)[:, 0] & 1).bool()]
    # per (view, tile) cell: the topmost inside block of an opaque path
    level = torch.div(block_key, n_tiles, rounding_mode="floor")
    cell = torch.div(level, n_paths, rounding_mode="floor") * n_tiles + block_key % n_tiles
    solid = opaque.index_select(0, level)
    top = torch.full((n_views * n_tiles,), -1, dtype=level.dtype, device=device).scatter_reduce(
        0, cell[solid], level[solid], "amax")
    block_key = block_key[level >= top.index_select(0, cell)]
    level = torch.div(edge_key, n_tiles, rounding_mode="floor")
    edge_key = edge_key[level >= top.index_select(0, torch.div(level, n_paths, rounding_mode="floor") * n_tiles
                                                  + edge_key % n_tiles)]
    # the band: only edges with an entry left are searched
    live = torch.zeros(a.shape[0], dtype=torch.bool, device=device)
    live = live.index_fill_(0, pair_edge[_lookup(edge_key, pair_key)[1]], True).nonzero().squeeze(1)
    key, _, nearest = _nearest_edges(a.index_select(0, live), b.index_select(0, live), e_path.index_select(0, live),
                                     0.5, W, H)
    band_pix = key % (H * W)
    bx, by = band_pix % W, torch.div(band_pix, W, rounding_mode="floor")
    slot, found = _lookup(edge_key, torch.div(key, H * W, rounding_mode="floor") * n_tiles
                          + torch.div(by, TILE, rounding_mode="floor") * n_tx + torch.div(bx, TILE, rounding_mode="floor"))
    band_edge = torch.full((edge_key.numel() * n_pix,), -1, dtype=torch.long, device=device)
    band_edge[(slot * n_pix + by % TILE * TILE + bx % TILE)[found]] = live.index_select(0, nearest[found])
    inside = _parity(crossings, edge_key, n_tiles, n_tx, W, H).flatten()
    in_image, origin = _entry_pixels(edge_key, n_paths, n_tiles, n_tx, W, H)
    take = ((inside | (band_edge >= 0)) & in_image.flatten()).nonzero().squeeze(1)
    block_in, block_origin = _entry_pixels(block_key, n_paths, n_tiles, n_tx, W, H)
    block_take = block_in.flatten().nonzero().squeeze(1)
    pix = torch.cat([_flat_pixels(origin, take, W), _flat_pixels(block_origin, block_take, W)])
    path = torch.div(torch.cat([edge_key.index_select(0, torch.div(take, n_pix, rounding_mode="floor")),
                                block_key.index_select(0, torch.div(block_take, n_pix, rounding_mode="floor"))]),
                     n_tiles, rounding_mode="floor")
    edge = torch.cat([band_edge.index_select(0, take), band_edge.new_full(block_take.shape, -1)])
    inside = torch.cat([inside.index_select(0, take), inside.new_ones(block_take.shape)])
    # likewise per pixel: what lies under an opaque fill's interior there
    solid = (edge < 0) & opaque.index_select(0, path)
    top = torch.full((n_views * H * W,), -1, dtype=path.dtype, device=device).scatter_reduce(
        0, pix[solid], path[solid], "amax")
    shown = (path >= top.index_select(0, pix)).nonzero().squeeze(1)
    pix, path, edge, inside = (t.index_select(0, shown) for t in (pix, path, edge, inside))
    order = torch.argsort(pix * n_all + path)                     # one fragment per (pixel, path)
    return tuple(t.index_select(0, order) for t in (pix, path, edge, inside))


def _composite(pix, rgb, alpha, n_pixels: int, background):
    """Over-composite fragments onto ``background``: ``(n_pixels, 3)``.

    ``pix (F,)`` must be sorted, and within a pixel the fragments go bottom to top. The
    transmittance above each fragment is ``exp(sum log(1 - alpha))`` over the fragments
    after it in its pixel: a segmented suffix sum, done in float64 (on the CPU for MPS,
    which has no float64) so one long cumulative sum keeps its precision.
    """
    dtype, device = alpha.dtype, alpha.device
    color = torch.zeros((n_pixels, 3), dtype=dtype, device=device)
    trans = torch.ones(n_pixels, dtype=dtype, device=device)
    alpha = alpha.clamp(0.0, 1.0) * _ALPHA_MAX
    log_t = torch.log1p(-alpha)
    work = torch.device("cpu") if device.type == "mps" else device
    log_t = log_t.to(work, torch.float64)
    pix_w = pix.to(work)
    inclusive = torch.cumsum(log_t, 0)
    last = torch.ones_like(pix_w, dtype=torch.bool)
    last[:-1] = pix_w[1:] != pix_w[:-1]
    group = torch.cumsum(last.long(), 0) - last.long()            # group index of each fragment
    total = inclusive[last]                                       # inclusive sum at each group end
    before = torch.cat([total.new_zeros(1), total[:-1]])
    above = (total.index_select(0, group) - inclusive).to(device, dtype)
    trans = trans.index_put((pix[last.to(device)],), torch.exp((total - before).to(device, dtype)))
    color = color.index_add(0, pix, rgb * (alpha * torch.exp(above))[:, None])
    return color + trans[:, None] * background


def _render_views(a, b, e_path, rgb, alpha_scale, n_views: int, H: int, W: int, closed: bool,
                  half_width: float, background):
    """All views at once: edges ``a, b (E, 2)`` in pixels owned by ``e_path``; ``(B, 3, H, W)``.

    Path ``v * n + level`` is the path at stacking ``level`` (0 at the bottom) of view v;
    ``rgb (B * n, 3)`` and ``alpha_scale (B * n,)`` follow that numbering, and fragments
    are numbered by pixel ``v * H * W + y * W + x``, so the views never meet.
    """
    device, n_paths = a.device, rgb.shape[0] // n_views
    with torch.no_grad():
        ad, bd = a.detach(), b.detach()
        if closed:
            pix, path, edge, inside = _fill_fragments(ad, bd, e_path, alpha_scale.detach() >= 1.0, n_views, H, W)
            band = (edge >= 0).nonzero().squeeze(1)
        else:
            key, d2, edge = _nearest_edges(ad, bd, e_path, half_width + 0.5, W, H)
            path = torch.div(key, H * W, rounding_mode="floor")
            # keys run by path (= stacking order), so a stable sort by pixel keeps each
            # pixel's fragments bottom to top
            pix, order = torch.sort(torch.div(path, n_paths, rounding_mode="floor") * (H * W) + key % (H * W),
                                    stable=True)
            path = path.index_select(0, order)
            # only fragments in the anti-aliasing band need a differentiable coverage; the
            # core of a stroke is fully covered
            edge = edge.index_select(0, order)
            band = (d2.index_select(0, order) > max(half_width - 0.5, 0.0) ** 2).nonzero().squeeze(1)
        band_edge = edge.index_select(0, band)
        band_pix = pix.index_select(0, band) % (H * W)
        fx = (band_pix % W).to(a.dtype) + 0.5
        fy = torch.div(band_pix, W, rounding_mode="floor").to(a.dtype) + 0.5
        band_inside = inside.index_select(0, band) if closed else None
    ea, eb = a.index_select(0, band_edge), b.index_select(0, band_edge)
    dist = torch.sqrt(_distance2(fx, fy, ea[:, 0], ea[:, 1], eb[:, 0], eb[:, 1]) + 1e-12)
    if closed:
        band_cover = (0.5 + torch.where(band_inside, dist, -dist)).clamp(0.0, 1.0)
    else:  # overlap of the pixel's 1 px box filter with the band |d| <= half_width
        band_cover = (torch.minimum(dist + 0.5, dist.new_tensor(half_width))
                      - torch.maximum(dist - 0.5, dist.new_tensor(-half_width))).clamp(0.0, 1.0)
    cover = torch.ones(pix.shape, dtype=a.dtype, device=device).index_put((band,), band_cover)
    alpha = cover * alpha_scale.index_select(0, path)
    image = _composite(pix, rgb.index_select(0, path), alpha, n_views * H * W, background)
    return image.reshape(n_views, H, W, 3).permute(0, 3, 1, 2)


# -- public API -----------------------------------------------------------------------------

def render_batch(art: VectorArt, cameras, opacity=None, background=1.0, near: float = NEAR_CLIP,
                 subdiv: torch.Tensor | None = None) -> torch.Tensor:
    """Render ``art`` from every camera: ``(B, 3, H, W)`` (all cameras share one size), laid
    out channels-last in memory (``(B, H, W, 3)`` permuted), which the losses' depthwise
    convolutions take about twice as fast on the CPU as a contiguous tensor.

    ``opacity`` is None (all 1), ``(n_paths,)`` or ``(B, n_paths)``; ``background`` a grey
    level or an RGB triple; ``subdiv``: the polylines' edges per cubic (``subdivisions``; None:
    what these cameras need). Differentiable in ``art.points``, ``art.colors`` and ``opacity``.
    See the module docstring for widths, anti-aliasing, order and clipping.
    """
    cameras = list(cameras)
    _check_art(art, cameras)
    if len({(c.width, c.height) for c in cameras}) != 1:
        raise ValueError("all cameras of a batch must share one image size")
    H, W = cameras[0].height, cameras[0].width
    dtype = art.points.dtype if art.points.is_floating_point() else torch.float32
    device = art.points.device
    bg = _background(background, dtype, device)
    op = _opacity(opacity, len(cameras), art.n_paths, dtype, device)
    if art.n_paths == 0:
        return bg[None, :, None, None].expand(len(cameras), 3, H, W).clone()
    colors = art.colors.to(dtype)
    points, edges, e_path = sample_polylines(art, subdivisions(art, cameras, near) if subdiv is None else subdiv)
    xy, z = project_many(cameras, points)
    arange = torch.arange(art.n_paths, device=device)
    if art.closed:  # stacking order: far to near
        stack = torch.argsort(path_depths(art, cameras), dim=1, descending=True)
    else:
        stack = arange.expand(len(cameras), -1)
    # path -> its number in _render_views: view * n_paths + stacking level
    level = torch.empty_like(stack).scatter_(1, stack, arange.expand_as(stack).contiguous())
    level = level + torch.arange(len(cameras), device=device)[:, None] * art.n_paths
    clipped = [_clip_view(points, xy[i], z[i], edges, e_path, cam, art.closed, near) for i, cam in enumerate(cameras)]
    a, b = torch.cat([c[0] for c in clipped]), torch.cat([c[1] for c in clipped])
    path = torch.cat([level[i].index_select(0, c[2]) for i, c in enumerate(clipped)])
    alpha = colors[:, 3] * op
    return _render_views(a, b, path, colors[stack.flatten(), :3], alpha.gather(1, stack).flatten(), len(cameras),
                         H, W, art.closed, 0.5 * float(art.stroke_width), bg)


def render(art: VectorArt, camera: Camera, opacity=None, background=1.0, near: float = NEAR_CLIP) -> torch.Tensor:
    """Render ``art`` from one camera: ``(3, H, W)``; ``opacity`` is None or ``(n_paths,)``."""
    if opacity is not None:
        op = opacity if torch.is_tensor(opacity) else torch.as_tensor(np.asarray(opacity))
        if op.dim() != 1:
            raise ValueError(f"opacity for one view must be (n_paths,), got {tuple(op.shape)}")
        opacity = op
    return render_batch(art, [camera], opacity, background, near)[0]
