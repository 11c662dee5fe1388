"""Differentiable 3D Gaussian splatting (3DGS) in pure torch, fast enough on a CPU.

``render(gaussians, camera)`` follows the 3DGS rasterizer (Kerbl et al. 2023, as gsplat
implements it):

1. EWA projection: the world covariance R S S^T R^T goes to pixels through the view
   rotation and the Jacobian of the perspective projection at the mean; 0.3 px^2 is added
   to the 2D covariance (the usual low-pass dilation; opacity is not renormalised).
2. Culling: behind the near plane (0.01), opacity below 1/255, footprint off screen.
3. Footprint: the ellipse where opacity * G(d) >= 1/255, i.e. Mahalanobis radius
   sqrt(2 ln(255 opacity)) <= 3.33 sigma; pixels outside it get alpha 0 exactly, so the
   result does not depend on the tiling.
4. Tile binning (8x8 px): every (Gaussian, tile) pair where the footprint ellipse covers
   a pixel centre of the tile (not just its bounding box), sorted by tile and camera depth
   of the mean.
5. Per tile, front to back: alpha_i = min(0.99, opacity_i G_i(pixel)) (0 below 1/255),
   T_i = prod_{j<i} (1 - alpha_j) by a cumulative product, and a Gaussian that
   would bring T below 1e-4 ends the list (as in 3DGS). Tiles are processed in chunks of
   similar list length, padded to the chunk's longest list, and the lists in blocks of
   slots; the Gaussian exponent of all (slot, pixel) combinations of a block is one matrix
   product of per-slot quadratic coefficients with a fixed basis [1, u, v, u^2, uv, v^2] of
   tile-local pixel centres. A custom backward avoids storing autograd graphs of that size.

Outputs: ``rgb`` (3,H,W) composited over ``background``; ``alpha`` (H,W) = 1 - final
transmittance; ``depth`` (H,W) = sum_i w_i d_i(pixel) / max(alpha, 1e-4) with
w_i = alpha_i T_i. ``d_i`` is the Gaussian's depth along the pixel's ray ('surface', the
default: conditional mean E[z | pixel] of the projected Gaussian, i.e. the plane of a flat
disc) or the camera depth of its mean ('mean', as 3DGS/gsplat). So depth is the
alpha-normalised expected depth where alpha >= 1e-4 and fades to 0 on the empty background
(it is 0 where alpha is 0; never NaN).

Camera convention: ``Camera.view_matrix_cv()`` (OpenCV: x right, y down, +z forward) and
``Camera.intrinsics()``; pixel (row i, column j) has its centre at (j + 0.5, i + 0.5).
When the Gaussians live on a CUDA device and gsplat is importable, gsplat's
``rasterization`` does the same computation on the GPU.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from .gaussian_model import SH_C0, quat_to_matrix

__all__ = ["render", "sh_colors", "project"]

NEAR_PLANE = 0.01
DILATION = 0.3            # px^2 added to the projected covariance
SLOPE_EPS = 0.03          # px^2 regulariser of the depth regression on the pixel offset
ALPHA_MIN = 1.0 / 255.0   # alpha below this is dropped (3DGS)
ALPHA_MAX = 0.99          # alpha clamp (3DGS)
T_MIN = 1e-4              # a pixel's list ends where transmittance would fall below this
DEPTH_ALPHA_EPS = 1e-4    # depth = accumulated depth / max(alpha, this)
LOG_ALPHA_MIN = math.log(ALPHA_MIN)
LOG_ALPHA_MAX = math.log(ALPHA_MAX)
TILE = 8                  # tile side in pixels
BLOCK = 32                # fewest list slots composited at once (early-stop granularity)
BLOCK_ELEMENTS = 1 << 21  # (tile, slot, pixel) elements per block when lists allow more
CACHE_ELEMENTS = 1 << 26  # forward terms kept for backward up to this many (~9 B each)
CHUNK_SLOTS = 1 << 16     # (tile, slot) pairs per chunk of tiles with similar list lengths

_SH_C1 = 0.4886025119029199
_SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005,
          -1.0925484305920792, 0.5462742152960396)
_SH_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
          -0.4570457994644658, 1.445305721320277, -0.5900435899266435)


def sh_colors(g, eye) -> torch.Tensor:
    """RGB (N, 3) seen from ``eye`` (world (3,)): real SH up to the stored degree, + 0.5,
    clamped at 0 (the 3DGS convention; the basis signs and order of its ``eval_sh``)."""
    if g.sh_rest is None:
        return g.colors()
    d = g.means - torch.as_tensor(eye, dtype=g.means.dtype, device=g.means.device)
    x, y, z = (d / d.norm(dim=1, keepdim=True).clamp_min(1e-12)).detach().unbind(1)
    basis = [-_SH_C1 * y, _SH_C1 * z, -_SH_C1 * x]
    if g.sh_degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        basis += [_SH_C2[0] * x * y, _SH_C2[1] * y * z, _SH_C2[2] * (2 * zz - xx - yy),
                  _SH_C2[3] * x * z, _SH_C2[4] * (xx - yy)]
    if g.sh_degree >= 3:
        basis += [_SH_C3[0] * y * (3 * xx - yy), _SH_C3[1] * x * y * z,
                  _SH_C3[2] * y * (4 * zz - xx - yy), _SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy),
                  _SH_C3[4] * x * (4 * zz - xx - yy), _SH_C3[5] * z * (xx - yy),
                  _SH_C3[6] * x * (xx - 3 * yy)]
    rest = (torch.stack(basis, 1)[:, :, None] * g.sh_rest).sum(1)
    return (SH_C0 * g.sh_dc + rest + 0.5).clamp_min(0.0)


def _background(background, dtype, device) -> torch.Tensor:
    bg = torch.as_tensor(background, dtype=dtype, device=device)
    if bg.ndim == 0:
        bg = bg.expand(3)
    if bg.shape != (3,):
        raise ValueError(f"background must be a float or 3 values, got shape {tuple(bg.shape)}")
    return bg


def project(g, camera):
    """EWA projection of all Gaussians (no culling).

    Returns camera-space depth ``z`` (N,), pixel means ``xy`` (N, 2), the dilated 2D
    covariances ``cov2d`` (N, 2, 2) in px^2 and ``slope`` (N, 2): d depth / d pixel of the
    Gaussian's conditional mean depth along pixel rays, E[z | u, v] = z + slope . ((u,v) - xy)
    (for a flat disc: the depth of its plane), all differentiable.
    """
    dtype, device = g.means.dtype, g.means.device
    view = torch.as_tensor(camera.view_matrix_cv(), dtype=dtype, device=device)
    k = camera.intrinsics()
    fx, fy, cx, cy = float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2])
    pc = g.means @ view[:3, :3].T + view[:3, 3]
    z = pc[:, 2]
    zs = z.clamp_min(NEAR_PLANE)
    xy = torch.stack([fx * pc[:, 0] / zs + cx, fy * pc[:, 1] / zs + cy], 1)
    # The Jacobian is evaluated with x/z clamped to 1.3x the half field of view (3DGS):
    # far off-screen the linearisation is meaningless and would blow up the footprint.
    lim_x, lim_y = 1.3 * cx / fx, 1.3 * cy / fy
    tx = (pc[:, 0] / zs).clamp(-lim_x, lim_x)
    ty = (pc[:, 1] / zs).clamp(-lim_y, lim_y)
    zero = torch.zeros_like(z)
    jac = torch.stack([torch.stack([fx / zs, zero, -fx * tx / zs], 1),
                       torch.stack([zero, fy / zs, -fy * ty / zs], 1)], 1)  # (N, 2, 3)
    rs = quat_to_matrix(g.quats) * torch.exp(g.log_scales)[:, None, :]
    cam_rs = view[:3, :3] @ rs  # camera covariance = cam_rs cam_rs^T
    a = jac @ cam_rs  # (N, 2, 3): cov2d = a a^T
    eye2 = torch.eye(2, dtype=dtype, device=device)
    cov2d = a @ a.transpose(1, 2) + DILATION * eye2
    # Linearised (u, v, z) space: cov(z, uv) = (cam cov)_z J^T; regression of z on (u, v).
    # The undilated covariance gives the exact plane of a disc; SLOPE_EPS keeps edge-on
    # discs finite (by Cauchy-Schwarz the depth then stays within ~5.5 sigma_z of the
    # centre over the footprint).
    cov_z_uv = (a @ cam_rs[:, 2, :, None])[..., 0]
    slope = torch.linalg.solve(cov2d + (SLOPE_EPS - DILATION) * eye2, cov_z_uv)
    return z, xy, cov2d, slope


def render(g, camera, background=1.0, sh=True, depth_mode="surface", backend="auto") -> dict:
    """Render Gaussians ``g`` seen by ``camera`` (see the module doc for the exact model).

    ``background``: float or (3,) RGB in [0,1]. ``sh``: use the view-dependent SH colours
    when the Gaussians have higher degrees (else the DC colour). ``depth_mode``: 'surface'
    (each Gaussian contributes its conditional mean depth along the pixel's ray, the depth of
    a disc's plane: exact on flat surfaces) or 'mean' (the depth of its centre, as in 3DGS and
    gsplat's expected depth, biased towards the camera on slanted surfaces by up to the
    footprint radius times the depth slope). ``backend``: 'auto' (gsplat
    on CUDA when importable, else torch), 'torch' or 'gsplat'.

    Returns a dict: ``rgb`` (3,H,W), ``alpha`` (H,W), ``depth`` (H,W), and for densification
    ``viewspace_points`` (N, 2) (a zero tensor added to the pixel means: after backward its
    ``.grad`` is dL/d(pixel mean); None when no gradient is recorded), ``radii`` (N,) pixel
    radius of the footprint (0 where culled).
    """
    if backend not in ("auto", "torch", "gsplat"):
        raise ValueError(f"unknown backend {backend!r}")
    if depth_mode not in ("surface", "mean"):
        raise ValueError(f"unknown depth_mode {depth_mode!r}")
    dtype, device = g.means.dtype, g.means.device
    bg = _background(background, dtype, device)
    eye = camera.eye
    colors = sh_colors(g, eye) if sh else g.colors()
    track = torch.is_grad_enabled() and any(t.requires_grad for t in g.parameters())
    probe = torch.zeros((g.n, 2), dtype=dtype, device=device, requires_grad=True) if track else None
    z, xy, cov2d, slope = project(g, camera)
    if probe is not None:
        xy = xy + probe
    if depth_mode == "mean":
        slope = torch.zeros_like(slope)
    if backend == "gsplat" or (backend == "auto" and device.type == "cuda" and _gsplat() is not None):
        return _render_gsplat(g, camera, colors, bg, z, xy, slope)
    out = _render_torch(g, camera, colors, bg, z, xy, cov2d, slope)
    out["viewspace_points"] = probe
    return out


def _gsplat():
    try:
        import gsplat
    except ImportError:
        return None
    return gsplat


def _render_gsplat(g, camera, colors, bg, z, xy, slope) -> dict:
    """gsplat's CUDA rasterizer with the same conventions (the mapping is one to one).

    The per-pixel depth z + slope . (p - xy) is affine in the pixel p, so it is composited as
    three extra colour channels (constant, d/du, d/dv) and combined per pixel afterwards.
    """
    gs = _gsplat()
    if gs is None or g.means.device.type != "cuda":
        raise RuntimeError("the gsplat backend needs CUDA and the gsplat package")
    dev, dt = g.means.device, g.means.dtype
    view = torch.as_tensor(camera.view_matrix_cv(), dtype=dt, device=dev)[None]
    ks = torch.as_tensor(camera.intrinsics(), dtype=dt, device=dev)[None]
    depth0 = z - (slope * xy).sum(1)
    channels = torch.cat([colors, depth0[:, None], slope], 1)
    img, alphas, meta = gs.rasterization(
        g.means, g.quats, g.scales(), g.opacities(), channels, view, ks, camera.width,
        camera.height, near_plane=NEAR_PLANE, eps2d=DILATION, render_mode="RGB", tile_size=16,
        packed=False)
    img, alpha = img[0], alphas[0, ..., 0]
    means2d = meta["means2d"]  # (1, N, 2) pixels: its gradient feeds densification
    if means2d.requires_grad:
        means2d.retain_grad()
    v, u = torch.meshgrid(torch.arange(camera.height, dtype=dt, device=dev) + 0.5,
                          torch.arange(camera.width, dtype=dt, device=dev) + 0.5, indexing="ij")
    depth = img[..., 3] + u * img[..., 4] + v * img[..., 5]
    return {"rgb": (img[..., :3] + (1 - alpha)[..., None] * bg).permute(2, 0, 1),
            "alpha": alpha, "depth": depth / alpha.clamp_min(DEPTH_ALPHA_EPS),
            "radii": meta["radii"][0].to(dt).reshape(g.n, -1).amax(1),
            "viewspace_points": means2d}


def _tile_basis(dtype, device) -> torch.Tensor:
    """(6, TILE*TILE): 1, u, v, u^2, uv, v^2 at the tile's pixel centres, raster order."""
    c = torch.arange(TILE, dtype=dtype, device=device) + 0.5
    v, u = torch.meshgrid(c, c, indexing="ij")
    u, v = u.reshape(-1), v.reshape(-1)
    return torch.stack([torch.ones_like(u), u, v, u * u, u * v, v * v])


def _render_torch(g, camera, colors, bg, z, xy, cov2d, slope) -> dict:
    width, height = camera.width, camera.height
    dtype, device = g.means.dtype, g.means.device
    ntx, nty = -(-width // TILE), -(-height // TILE)
    radii = torch.zeros(g.n, dtype=dtype, device=device)

    log_opacity = F.logsigmoid(g.opacity_logits)
    with torch.no_grad():
        keep = (z > NEAR_PLANE) & (log_opacity > math.log(ALPHA_MIN))
        # Mahalanobis radius of the alpha >= 1/255 footprint; exact axis-aligned box of it.
        k2 = 2.0 * (log_opacity - math.log(ALPHA_MIN)).clamp_min(0.0)
        half = torch.sqrt(k2[:, None] * torch.stack([cov2d[:, 0, 0], cov2d[:, 1, 1]], 1))
        # Columns j whose centre j + 0.5 lies in [x - half, x + half].
        lo = torch.ceil(xy - half - 0.5)
        hi = torch.floor(xy + half - 0.5)
        size = torch.tensor([width, height], dtype=dtype, device=device)
        keep &= (hi >= 0).all(1) & (lo <= size - 1).all(1) & (hi >= lo).all(1)
        keep &= torch.isfinite(xy).all(1) & torch.isfinite(half).all(1)
        vis = torch.nonzero(keep).squeeze(1)
        vis = vis[torch.argsort(z[vis], stable=True)]  # front to back
        radii[vis] = half[vis].amax(1)
        lo = (lo[vis].clamp(min=0) // TILE).long()
        hi = torch.minimum(hi[vis] // TILE, torch.tensor([ntx - 1, nty - 1], dtype=dtype,
                                                           device=device)).long()
    if len(vis) == 0:
        # Nothing visible: the background, still attached to the graph for callers' backward.
        zero = g.means.sum() * 0 if g.means.requires_grad else 0.0
        rgb = bg[:, None, None].expand(3, height, width) + zero
        blank = torch.zeros((height, width), dtype=dtype, device=device) + zero
        return {"rgb": rgb, "alpha": blank, "depth": blank.clone(), "radii": radii}

    # Per visible Gaussian (depth order): pixel mean, conic, log opacity, features.
    cov = cov2d[vis]
    det = cov[:, 0, 0] * cov[:, 1, 1] - cov[:, 0, 1] ** 2
    ca, cb, cc = cov[:, 1, 1] / det, -cov[:, 0, 1] / det, cov[:, 0, 0] / det  # conic
    # One row per visible Gaussian, so that each chunk gathers its pairs in one indexing.
    per_gauss = torch.cat([xy[vis], torch.stack([ca, cb, cc, log_opacity[vis], z[vis]], 1),
                           slope[vis], colors[vis]], 1)

    with torch.no_grad():
        pair_gauss, tile_counts, tile_offsets = _bin(lo, hi, ntx, nty, per_gauss[:, :2],
                                                     per_gauss[:, 2:5], k2[vis])
    basis = _tile_basis(dtype, device)
    tile_ids, tile_out = [], []
    for tiles, length in _chunks(tile_counts):
        counts = tile_counts[tiles]
        slot = torch.arange(length, device=device)
        valid = slot[None, :] < counts[:, None]
        gi = pair_gauss[torch.where(valid, tile_offsets[tiles][:, None] + slot, 0)]
        ox = ((tiles % ntx) * TILE).to(dtype)[:, None]
        oy = ((tiles // ntx) * TILE).to(dtype)[:, None]
        pairs = per_gauss[gi]
        mx, my, a, b, c, lo_op, zv, sx, sy = pairs[..., :9].unbind(-1)
        rgb = pairs[..., 9:]
        dx, dy = mx - ox, my - oy  # means in tile-local pixel coordinates
        # Exponent at tile-local pixel (u, v) = coef . [1, u, v, u^2, uv, v^2].
        const = lo_op - 0.5 * (a * dx * dx + 2 * b * dx * dy + c * dy * dy)
        const = torch.where(valid, const, torch.full_like(const, -1e4))  # padding: alpha 0
        rest = torch.stack([a * dx + b * dy, b * dx + c * dy, -0.5 * a, -b, -0.5 * c], -1)
        coef = torch.cat([const[..., None], rest * valid[..., None]], -1)
        # Features: rgb, 1 (-> alpha) and the depth z + slope.(p - mean) as its tile-local
        # constant and the two slopes, combined with (u, v) after compositing.
        depth0 = zv - sx * dx - sy * dy
        feats = torch.cat([rgb, torch.stack([torch.ones_like(zv), depth0, sx, sy], -1)], -1)
        tile_out.append(_Composite.apply(coef, feats, basis, counts))
        tile_ids.append(tiles)
    out = torch.zeros((ntx * nty, TILE * TILE, 7), dtype=dtype, device=device)
    out = out.index_copy(0, torch.cat(tile_ids), torch.cat(tile_out))
    u, v = basis[1], basis[2]
    depth = out[..., 4] + u * out[..., 5] + v * out[..., 6]
    img = torch.cat([out[..., :4], depth[..., None]], -1)  # rgb, alpha, depth
    img = img.reshape(nty, ntx, TILE, TILE, 5).permute(0, 2, 1, 3, 4)
    img = img.reshape(nty * TILE, ntx * TILE, 5)[:height, :width]
    alpha = img[..., 3]
    rgb = img[..., :3] + (1.0 - alpha)[..., None] * bg
    return {"rgb": rgb.permute(2, 0, 1), "alpha": alpha,
            "depth": img[..., 4] / alpha.clamp_min(DEPTH_ALPHA_EPS), "radii": radii}


def _block_weights(coef, basis, trans):
    """Alpha and compositing weights of one block of lists.

    coef (T, b, 6) exponent coefficients, basis (6, P), trans (T, P) transmittance in front
    of the block. Returns alpha (T, b, P), w = alpha_i T_i (0 where the early stop excludes
    slot i) and the inclusive transmittance T_{i+1}.
    """
    # The lower clamp only keeps exp() fast (it slows ~30x on large negative arguments);
    # alpha <= 1/255 is then dropped.
    power = (coef @ basis).clamp_(min=LOG_ALPHA_MIN - 1.0, max=LOG_ALPHA_MAX)
    alpha = torch.threshold_(power.exp_(), ALPHA_MIN, 0.0)
    t_incl = torch.rsub(alpha, 1.0)
    t_incl[:, 0] *= trans
    t_incl.cumprod_(1)
    # alpha_i T_i = T_i - T_{i+1}: exact in exact arithmetic, and alpha >= 1/255 keeps the
    # float32 cancellation below 2e-5 relative.
    w = torch.empty_like(t_incl)
    torch.sub(t_incl[:, :-1], t_incl[:, 1:], out=w[:, 1:])
    torch.sub(trans, t_incl[:, 0], out=w[:, 0])
    if bool((t_incl[:, -1] < T_MIN).any()):  # some pixel's list ends in this block
        w.masked_fill_(t_incl < T_MIN, 0.0)
    return alpha, w, t_incl


class _Rows:
    """The rows of a chunk still being composited: a prefix slice, or an index when some
    tiles of the prefix have already stopped (gathers only then)."""

    def __init__(self, n: int, index: torch.Tensor | None):
        self.n, self.index = n, index

    def _key(self, cols):
        first = slice(None, self.n) if self.index is None else self.index
        return first if cols is None else (first, cols)

    def get(self, x, cols=None):
        return x[self._key(cols)]

    def set(self, x, value, cols=None):
        x[self._key(cols)] = value

    def add(self, x, value):
        if self.index is None:
            x[:self.n] += value
        else:
            x.index_add_(0, self.index, value)


def _live_rows(counts, start, still_on) -> _Rows:
    n = int((counts > start).sum())  # counts are sorted: tiles with slots left are a prefix
    on = still_on[:n]
    return _Rows(n, None if bool(on.all()) else torch.nonzero(on).squeeze(1))


def _block_size(n_tiles: int, pixels: int) -> int:
    return max(BLOCK, BLOCK_ELEMENTS // max(1, n_tiles * pixels))


def _backward_terms(alpha, w):
    """What the backward pass needs of a block: w, q = [w > 0] alpha / (1 - alpha) on
    unclamped alphas, and the unclamped mask (clamped alphas equal exp(log 0.99) up to
    rounding; no gradient flows through them)."""
    unclamped = alpha < ALPHA_MAX * (1.0 - 1e-6)
    q = (alpha / (1.0 - alpha)).mul_(unclamped).mul_(w > 0)
    return w, q, unclamped


class _Composite(torch.autograd.Function):
    """Front-to-back compositing of per-tile depth-sorted lists, with the 3DGS early stop.

    Inputs: coef (T, L, 6) exponent coefficients per (tile, slot), feats (T, L, C) features,
    basis (6, P) tile-local pixel monomials, counts (T,) list lengths, sorted descending.
    Output: (T, P, C) = sum_i alpha_i T_i feats_i per pixel. Lists are walked in blocks of
    slots and a tile stops once every pixel's transmittance is below T_MIN, so opaque
    content costs only its front layers.

    Backward: with s_i = feats_i . grad and w_i = alpha_i T_i,
    d/d alpha_i = T_i s_i - (sum_{k>i} w_k s_k) / (1 - alpha_i), where the suffix sum is
    (out . grad) - sum_{k<=i} w_k s_k; through alpha = exp(power) this gives
    d/d power_i = w_i s_i - alpha_i / (1 - alpha_i) * suffix_i. The per-block terms are kept
    from the forward pass while they fit in CACHE_ELEMENTS, else recomputed.
    """

    @staticmethod
    def forward(ctx, coef, feats, basis, counts):
        n_tiles, length = coef.shape[:2]
        block = _block_size(n_tiles, basis.shape[1])
        out = coef.new_zeros((n_tiles, basis.shape[1], feats.shape[2]))
        trans = coef.new_ones((n_tiles, basis.shape[1]))
        used = torch.zeros(n_tiles, dtype=torch.long, device=coef.device)
        cache, cached = [], 0
        keep = ctx.needs_input_grad[0] or ctx.needs_input_grad[1]
        for start in range(0, length, block):
            rows = _live_rows(counts, start, trans.amax(1) >= T_MIN)
            if rows.n == 0 or (rows.index is not None and len(rows.index) == 0):
                break
            cols = slice(start, start + block)
            alpha, w, t_incl = _block_weights(rows.get(coef, cols), basis, rows.get(trans))
            rows.add(out, w.transpose(1, 2) @ rows.get(feats, cols))
            rows.set(trans, t_incl[:, -1])
            rows.set(used, min(start + block, length))
            cached += w.numel()
            keep = keep and cached <= CACHE_ELEMENTS
            cache.append(_backward_terms(alpha, w) if keep else None)
        ctx.cache = cache if keep else None
        ctx.save_for_backward(coef, feats, basis, counts, used, out)
        return out

    @staticmethod
    def backward(ctx, grad_out):
        coef, feats, basis, counts, used, out = ctx.saved_tensors
        n_tiles, length = coef.shape[:2]
        block = _block_size(n_tiles, basis.shape[1])
        d_coef, d_feats = torch.zeros_like(coef), torch.zeros_like(feats)
        total = (out * grad_out).sum(-1)  # sum over all i of w_i s_i, per pixel
        trans = torch.ones_like(total)
        acc = torch.zeros_like(total)
        for k, start in enumerate(range(0, length, block)):
            rows = _live_rows(counts, start, used > start)
            if rows.n == 0 or (rows.index is not None and len(rows.index) == 0):
                break
            cols = slice(start, start + block)
            if ctx.cache is not None:
                w, q, unclamped = ctx.cache[k]
            else:
                alpha, w, t_incl = _block_weights(rows.get(coef, cols), basis, rows.get(trans))
                w, q, unclamped = _backward_terms(alpha, w)
                rows.set(trans, t_incl[:, -1])
            g = rows.get(grad_out)
            ws = (rows.get(feats, cols) @ g.transpose(1, 2)).mul_(w)  # w_i s_i
            acc_incl = ws.cumsum(1).add_(rows.get(acc)[:, None])
            suffix = (rows.get(total)[:, None] - acc_incl).mul_(q)
            d_power = ws.mul_(unclamped).sub_(suffix)
            rows.set(d_coef, d_power @ basis.T, cols)
            rows.set(d_feats, w @ g, cols)
            rows.set(acc, acc_incl[:, -1])
        ctx.cache = None
        return d_coef, d_feats, None, None


def _bin(lo, hi, ntx: int, nty: int, means, conic, k2):
    """(Gaussian, tile) pairs of depth-sorted Gaussians whose footprint reaches a tile.

    ``lo``/``hi`` (M, 2) are the tile rectangles of the footprints' bounding boxes; a pair is
    kept only where some pixel centre of the tile lies inside the footprint ellipse
    (``_footprint_reaches``), which drops most of the box of a thin, slanted ellipse.
    Returns the Gaussian index of each pair sorted by tile (depth order within a tile), the
    pair count of each tile and each tile's offset into that list.
    """
    n_tx = hi[:, 0] - lo[:, 0] + 1
    n_ty = hi[:, 1] - lo[:, 1] + 1
    counts = n_tx * n_ty
    gauss = torch.repeat_interleave(torch.arange(len(lo), device=lo.device), counts)
    first = torch.cumsum(counts, 0) - counts
    local = torch.arange(len(gauss), device=lo.device) - first[gauss]
    tx = lo[gauss, 0] + local % n_tx[gauss]
    ty = lo[gauss, 1] + local // n_tx[gauss]
    reach = _footprint_reaches(tx, ty, means[gauss], conic[gauss], k2[gauss])
    gauss, tile = gauss[reach], (ty * ntx + tx)[reach]
    tile_sorted, order = torch.sort(tile, stable=True)
    tile_counts = torch.bincount(tile_sorted, minlength=ntx * nty)
    return gauss[order], tile_counts, torch.cumsum(tile_counts, 0) - tile_counts


def _footprint_reaches(tx, ty, means, conic, k2):
    """Whether the ellipse (p - mean)^T conic (p - mean) <= k2 meets the rectangle spanned
    by the pixel centres of tile (tx, ty): the minimum of that convex quadratic over the
    rectangle is 0 inside it, else on an edge, where it is a clamped 1D minimum."""
    a, b, c = conic.unbind(1)
    x0 = (tx * TILE).to(means.dtype) + 0.5 - means[:, 0]
    y0 = (ty * TILE).to(means.dtype) + 0.5 - means[:, 1]
    x1, y1 = x0 + (TILE - 1), y0 + (TILE - 1)
    inside = (x0 <= 0) & (x1 >= 0) & (y0 <= 0) & (y1 >= 0)
    best = torch.full_like(x0, math.inf)
    for dx in (x0, x1):  # vertical edges: best dy on the edge
        dy = torch.minimum(torch.maximum(-b * dx / c, y0), y1)
        best = torch.minimum(best, a * dx * dx + 2 * b * dx * dy + c * dy * dy)
    for dy in (y0, y1):  # horizontal edges
        dx = torch.minimum(torch.maximum(-b * dy / a, x0), x1)
        best = torch.minimum(best, a * dx * dx + 2 * b * dx * dy + c * dy * dy)
    # The margin keeps pairs whose pixels sit on the 1/255 boundary up to rounding.
    return inside | (best <= k2 * (1 + 1e-5) + 1e-6)


def _chunks(tile_counts: torch.Tensor):
    """Groups of non-empty tiles of similar list length, ~CHUNK_SLOTS (tile, slot) pairs each.

    Yields (tile ids, padded length)."""
    nonempty = torch.nonzero(tile_counts).squeeze(1)
    order = nonempty[torch.argsort(tile_counts[nonempty], descending=True)]
    counts = tile_counts[order].tolist()
    start = 0
    while start < len(order):
        length = counts[start]
        n_tiles = max(1, CHUNK_SLOTS // length)
        yield order[start:start + n_tiles], length
        start += n_tiles
