"""View-dependent visibility of 3D paths: the importance field and the depth votes.

Method (the paper's Sec. 3.3, Eqs. 5-6, with the changes measured in the README):

* ``ImportanceField`` f(p, v) = sigmoid(MLP(gamma(p), view features)) scores how much a point
  matters from a view. A curve's importance is the mean over its ``k`` samples; curves with
  importance < ``tau_alpha`` form the non-important set D.
* Curves in D are sent to a depth test of their samples; a curve is visible if it is
  important or at least ``vote_fraction`` of its samples pass -- except that with exact
  depth the default rule's test is authoritative: importance never revives a sample the
  mesh hides (``DEFAULT_TOLERANCE``'s ``override``). ``rule="antipodal"`` is the
  paper's antipodal-depth vote exactly; ``rule="default"`` is a depth test whose tolerance
  adapts to the depth source (exact or soft alpha), the local depth slope and the coverage
  edge, with the antipodal evidence as a tie-breaker (far more accurate, see
  ``DEFAULT_TOLERANCE``);
  ``rule="plain"`` is a depth test with a fixed tolerance (for comparison). A ``RayOccluder``
  replaces depth maps by rays cast from the eye to each sample (the fast path of the
  Blender driver, and exact for a guidance mesh).
* Per-sample verdicts are kept, so a curve can be split where its visibility changes
  (``VisibilityResult.intervals``), which lifts the paper's all-or-nothing limitation.

Conventions: points in the normalised object space of the guidance (object in the unit
sphere), cameras of ``core.camera``, depth = distance along the viewing axis. A sample's
verdict concerns occlusion only: a sample outside the image is not occluded (visible); a
sample at or behind the camera's near plane cannot be drawn and counts as hidden.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from ..camera import NEAR, Camera
from ..vector.paths import VectorArt
from ..gaussians.surface_gaussians import (NEIGHBOURS, ROUND_RATIO, THINNESS, flattened_axes, is_round,
                                surface_normals)

__all__ = [
    "positional_encoding", "ImportanceField", "VisibilityResult", "VisibilityEvaluator",
    "RayOccluder", "curve_visibility", "training_opacity", "sample_parameters", "RULES",
    "DEFAULT_TOLERANCE", "is_soft", "merge_short_runs", "screen_weights", "split_by_verdict",
    "MIN_PIECE", "HIDDEN_PIECE", "SCENE_MARGIN",
]

RULES = ("default", "antipodal", "plain")

# The default rule (normalised units: object radius 1; pixels of the depth map). With
# mf = d_z - D(d_xy), how far a sample lies behind the front surface, and mb the same behind
# the antipodal camera's surface, a sample is in front when the pixel is empty (alpha < 0.5),
# or mf <= abs + slope * s (s: the depth change per pixel there, the one-sided smaller
# difference so occluding edges do not count), or -- for soft depth only -- it lies within
# ``edge_px`` of the coverage edge, or mf <= band + 2 slope s and mf < mb (the antipodal
# evidence as a tie-breaker). Exact depth (binary alpha: a mesh) needs none of the soft
# terms, which would only blur it; a splat's depth is the mean depth of the Gaussians over
# a pixel, biased towards the camera by about their footprint times the slope, and its
# coverage overshoots the silhouette. Chosen by measurement (README: visibility).
# With exact depth, ``plane`` > 0 reads the depth at the sample's sub-pixel position (the
# pixel's surface as a plane, from the one-sided gradient), so ``abs`` can be tight enough
# for trained strokes, which settle a few thousandths under the surface. ``override``: how
# far behind the front surface an important curve's sample may still be drawn; 0 for exact
# depth (the test is authoritative there), 2% of the diameter for soft depth (unbounded, as
# in the paper, the learned field draws strokes the splat hides). Each measured (README:
# how visibility is decided).
DEFAULT_TOLERANCE = {
    "exact": {"abs": 0.004, "slope": 0.0, "edge_px": 0.0, "band": 0.0, "plane": 1.0, "override": 0.0},
    "soft": {"abs": 0.02, "slope": 1.0, "edge_px": 2.0, "band": 0.1, "plane": 0.0,
             "override": 0.04},
}
PLAIN_TOLERANCE = 0.04  # the fixed tolerance of rule="plain" (2% of the object's diameter)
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
# A sample this close behind another object's surface (normalised units, as the guidance
# occluder's own tolerance) is not hidden by it: strokes may touch what they stand on.
SCENE_MARGIN = 0.004


# -- the importance field -----------------------------------------------------------------

def positional_encoding(x: torch.Tensor, n_freqs: int = 6) -> torch.Tensor:
    """NeRF encoding: ``x (..., D)`` -> ``(..., D * (1 + 2 n_freqs))``.

    The input followed by sin and cos of ``2^i x`` for i = 0..n_freqs-1, as in the authors'
    code (no factor pi): 39 features for a 3D point with 6 frequencies.
    """
    if n_freqs < 0:
        raise ValueError(f"n_freqs must be >= 0, got {n_freqs}")
    feats = [x]
    for i in range(n_freqs):
        scaled = x * (2.0 ** i)
        feats += [torch.sin(scaled), torch.cos(scaled)]
    return torch.cat(feats, -1)


class ImportanceField(nn.Module):
    """f(p, v) in (0, 1): the importance of point ``p`` seen from the camera eye ``v``.

    Inputs: gamma(p) (``n_freqs`` frequencies) and the view features, the encoding of the
    unit direction from the point to the eye (``view_freqs``) and of the log distance
    (``distance_freqs``); unlike the authors' depth-only input, two views at the same
    distance are told apart. MLP ``hidden`` (128 -> 64) -> 1 with LayerNorm: the authors'
    BatchNorm makes eval differ from train and couples the samples of a batch (tiny or
    single-camera batches give different, non-deterministic outputs); LayerNorm normalises
    each point alone, so the same point and view always score the same. The last layer
    starts small with its bias at logit(``init_importance``), so all curves start important
    (drawn) and become unimportant only as the losses ask.

    The first layer is split into a point part and a view part (one linear map of the
    concatenated features), so the point part of fixed samples can be cached across views.
    """

    def __init__(self, n_freqs: int = 6, view_freqs: int = 4, distance_freqs: int = 2,
                 hidden=(128, 64), init_importance: float = 0.9, seed: int = 0):
        super().__init__()
        hidden = [int(h) for h in hidden]
        if not hidden or min(hidden) < 1:
            raise ValueError(f"hidden sizes must be positive, got {hidden}")
        if not 0.0 < init_importance < 1.0:
            raise ValueError(f"init_importance must be in (0, 1), got {init_importance}")
        self._config = {"n_freqs": int(n_freqs), "view_freqs": int(view_freqs),
                        "distance_freqs": int(distance_freqs), "hidden": hidden,
                        "init_importance": float(init_importance), "seed": int(seed)}
        point_dim = 3 * (1 + 2 * n_freqs)
        view_dim = 3 * (1 + 2 * view_freqs) + (1 + 2 * distance_freqs)
        with torch.random.fork_rng(devices=[]):  # the same seed gives the same weights
            torch.manual_seed(seed)
            self.point_in = nn.Linear(point_dim, hidden[0])
            self.view_in = nn.Linear(view_dim, hidden[0], bias=False)
            layers: list[nn.Module] = [nn.LayerNorm(hidden[0]), nn.ReLU()]
            for a, b in zip(hidden[:-1], hidden[1:]):
                layers += [nn.Linear(a, b), nn.LayerNorm(b), nn.ReLU()]
            out = nn.Linear(hidden[-1], 1)
            nn.init.normal_(out.weight, std=0.01)
            nn.init.constant_(out.bias, math.log(init_importance / (1.0 - init_importance)))
            self.head = nn.Sequential(*layers, out)

    # -- features -------------------------------------------------------------------------
    def point_part(self, points: torch.Tensor) -> torch.Tensor:
        """The camera-independent first-layer term of ``points (..., 3)``: ``(..., hidden[0])``."""
        return self.point_in(positional_encoding(points, self._config["n_freqs"]))

    def view_features(self, points: torch.Tensor, eye) -> torch.Tensor:
        """Encoded unit direction point -> eye and log distance, broadcast over ``points``."""
        eye = torch.as_tensor(eye, dtype=points.dtype, device=points.device)
        offset = eye - points
        dist = offset.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        c = self._config
        return torch.cat([positional_encoding(offset / dist, c["view_freqs"]),
                          positional_encoding(dist.log(), c["distance_freqs"])], -1)

    def from_point_part(self, point_part: torch.Tensor, points: torch.Tensor, eye) -> torch.Tensor:
        """Importance from a cached ``point_part`` (see ``point_part``) and the view."""
        h = point_part + self.view_in(self.view_features(points, eye))
        return torch.sigmoid(self.head(h)).squeeze(-1)

    def forward(self, points: torch.Tensor, eye) -> torch.Tensor:
        """``points (..., 3)``, ``eye (3,)`` or broadcastable ``(..., 3)`` -> importance ``(...)``."""
        if points.shape[-1] != 3:
            raise ValueError(f"points must have shape (..., 3), got {tuple(points.shape)}")
        dtype = self.point_in.weight.dtype
        points = points.to(dtype)
        eye = torch.as_tensor(eye, dtype=dtype, device=points.device)
        points, eye = torch.broadcast_tensors(points, eye.expand_as(points) if eye.dim() == 1 else eye)
        return self.from_point_part(self.point_part(points), points, eye)

    # -- storage --------------------------------------------------------------------------
    def config(self) -> dict:
        """A json-able dict that ``from_config`` rebuilds the (untrained) field from."""
        return {k: (list(v) if isinstance(v, list) else v) for k, v in self._config.items()}

    @classmethod
    def from_config(cls, config: dict) -> "ImportanceField":
        return cls(**config)

    def to_dict(self) -> dict:
        """``{"config": ..., "state": {name: np.ndarray}}``, the Artifact's ``field`` entry."""
        return {"config": self.config(),
                "state": {k: v.detach().cpu().numpy() for k, v in self.state_dict().items()}}

    @classmethod
    def from_dict(cls, d: dict) -> "ImportanceField":
        if not isinstance(d, dict) or "config" not in d or "state" not in d:
            raise ValueError("an importance field dict needs 'config' and 'state' entries")
        field = cls.from_config(d["config"])
        field.load_state_dict({k: torch.as_tensor(np.asarray(v)) for k, v in d["state"].items()})
        return field


# -- occluders for the ray-cast fast path --------------------------------------------------

def _icosahedron() -> tuple[np.ndarray, np.ndarray]:
    g = (1.0 + 5.0 ** 0.5) / 2.0
    v = np.array([[-1, g, 0], [1, g, 0], [-1, -g, 0], [1, -g, 0], [0, -1, g], [0, 1, g],
                  [0, -1, -g], [0, 1, -g], [g, 0, -1], [g, 0, 1], [-g, 0, -1], [-g, 0, 1]], float)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
                  [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
                  [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]])
    # Unit circumradius scaled by 1.1: the faces (inradius 0.79) and vertices straddle the
    # ellipsoid, so the proxy is neither systematically inside nor outside it.
    return 1.1 * v / np.linalg.norm(v, axis=1, keepdims=True), f


def _gaussian_arrays(gaussians):
    """means, scales, rotation matrices and opacities of a ``Gaussians`` or its ``to_numpy`` dict."""
    def get(name):
        v = gaussians[name] if isinstance(gaussians, dict) else getattr(gaussians, name)
        return np.asarray(v.detach().cpu() if torch.is_tensor(v) else v, dtype=np.float64)

    means, log_scales, quats, logits = (get(k) for k in ("means", "log_scales", "quats", "opacity_logits"))
    n = len(means)
    if means.shape != (n, 3) or log_scales.shape != (n, 3) or quats.shape != (n, 4) or logits.shape != (n,):
        raise ValueError("gaussians need means (N,3), log_scales (N,3), quats (N,4), opacity_logits (N,)")
    from ..gaussians import quat_to_matrix

    rot = quat_to_matrix(torch.as_tensor(quats)).numpy()
    return means, np.exp(log_scales), rot, 1.0 / (1.0 + np.exp(-logits))


class RayOccluder:
    """Occlusion by rays from the eye to each sample against one embree BVH (built once).

    A sample is hidden when the first hit along the ray from the eye lies closer than the
    sample by more than ``tolerance`` (normalised units), which forgives strokes drawn a
    hair under the surface. Build it from the guidance mesh (exact) or, for a splat, from
    ``from_gaussians`` (a proxy mesh of the Gaussians' cores). Embree's
    occlusion query answers each ray (``MeshCaster.occluded``).

    ``exact`` says whether the mesh is the object itself (the guidance mesh: its verdict is
    authoritative, importance does not override it, as for mesh depth maps) or a proxy.
    """

    def __init__(self, mesh, tolerance: float = 0.004, exact: bool = True):
        from ..guidance.raycast import MeshCaster

        if not (tolerance >= 0.0 and np.isfinite(tolerance)):
            raise ValueError(f"tolerance must be >= 0, got {tolerance}")
        # a mesh is checked and its BVH built now, not on a move; a caster is taken as it is
        self.caster = mesh if isinstance(mesh, MeshCaster) else MeshCaster(mesh)
        self.tolerance = float(tolerance)
        self.exact = bool(exact)

    @classmethod
    def from_gaussians(cls, gaussians, level: float = 0.5, min_opacity: float = 0.25,
                       tolerance: float = 0.02, round_ratio: float = ROUND_RATIO,
                       neighbours: int = NEIGHBOURS, thinness: float = THINNESS) -> "RayOccluder":
        """Each Gaussian of opacity > ``min_opacity`` becomes a 20-face ellipsoid where its
        density falls to ``level`` x its peak (Mahalanobis radius sqrt(2 ln(1 / level)),
        1.18 sigma); all merged into one mesh. The union of the Gaussians' cores stands for
        the surface their overlapping footprints make opaque: sizing each by where its own
        alpha reaches 0.5 left gaps wherever captures mix opacities (README: how visibility
        is decided).

        Round Gaussians (smallest axis > ``round_ratio`` x largest) are flattened into
        discs on the surface their ``neighbours`` nearest means span, ``thinness`` x their
        radius thick (``core.gaussians.surface_gaussians``): as round ellipsoids they stand out of
        the surface, and rays to strokes just above it graze through them.
        """
        import trimesh

        means, scales, rot, opacity = _gaussian_arrays(gaussians)
        if not 0.0 < level < 1.0:
            raise ValueError(f"level must be in (0, 1), got {level}")
        keep = opacity > min_opacity
        if not keep.any():
            raise ValueError(f"no Gaussian has opacity above {min_opacity}: nothing can occlude")
        means, scales, rot = means[keep], scales[keep], rot[keep]
        axes = rot * (scales * math.sqrt(2.0 * math.log(1.0 / level)))[:, None, :]  # R diag(s r)
        round_ = is_round(scales, round_ratio)
        if round_.any() and len(means) >= 3:
            axes[round_] = flattened_axes(axes[round_], surface_normals(means, round_, neighbours),
                                          thinness)
        v, f = _icosahedron()
        verts = np.einsum("nij,vj->nvi", axes, v) + means[:, None]
        faces = f[None] + (np.arange(len(means)) * len(v))[:, None, None]
        mesh = trimesh.Trimesh(verts.reshape(-1, 3), faces.reshape(-1, 3), process=False)
        return cls(mesh, tolerance, exact=False)

    @property
    def mesh(self):
        return self.caster.mesh

    def visible(self, points, eye) -> np.ndarray:
        """``points (N, 3)``, ``eye (3,)`` (normalised space) -> ``(N,)`` bool: not occluded."""
        return ~self.caster.occluded(eye, points, self.tolerance)


# -- depth maps -----------------------------------------------------------------------------

def _map(x, name: str) -> np.ndarray:
    arr = np.asarray(x.detach().cpu() if torch.is_tensor(x) else x, dtype=np.float64)
    arr = np.squeeze(arr)
    if arr.ndim != 2 or arr.size == 0:
        raise ValueError(f"{name} map must be (H, W), got shape {np.shape(x)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} map contains NaN or Inf")
    return arr


def _depth_maps(depth_fn, camera: Camera):
    out = depth_fn(camera)
    if not isinstance(out, (tuple, list)) or len(out) != 2:
        raise ValueError("depth_fn(camera) must return (depth, alpha)")
    depth, alpha = _map(out[0], "depth"), _map(out[1], "alpha")
    if depth.shape != alpha.shape:
        raise ValueError(f"depth {depth.shape} and alpha {alpha.shape} maps differ in shape")
    return depth, alpha


def _pixel_coords(camera: Camera, shape, xy: np.ndarray) -> np.ndarray:
    """Pixel coordinates in a map of ``shape`` (the camera's image, possibly resampled)."""
    h, w = shape
    return xy * np.array([w / camera.width, h / camera.height])


def _nearest(img: np.ndarray, xy: np.ndarray, fill: float):
    """Nearest-pixel lookup at continuous pixel coords ``xy (N, 2)``; ``fill`` outside."""
    h, w = img.shape
    col, row = np.floor(xy[:, 0]).astype(np.int64), np.floor(xy[:, 1]).astype(np.int64)
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    out = np.full(len(xy), fill, dtype=np.float64)
    out[inside] = img[row[inside], col[inside]]
    return out, inside


def _bilinear(img: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear lookup (pixel centres at +0.5), clamped at the border like grid_sample."""
    h, w = img.shape
    x = np.clip(xy[:, 0] - 0.5, 0.0, w - 1.0)
    y = np.clip(xy[:, 1] - 0.5, 0.0, h - 1.0)
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = x - x0, y - y0
    top = img[y0, x0] * (1 - fx) + img[y0, x1] * fx
    bottom = img[y1, x0] * (1 - fx) + img[y1, x1] * fx
    return top * (1 - fy) + bottom * fy


def _depth_gradient(depth: np.ndarray, covered: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed depth change per pixel along x and y: per axis the one-sided difference to a
    covered neighbour of the smaller magnitude, so a smooth slope counts fully and a step
    (an occluding edge) does not; 0 where no neighbour on that axis is covered."""
    def axis_gradient(d, c):
        diff = np.diff(d, axis=1)
        diff[~(c[:, 1:] & c[:, :-1])] = np.inf
        pad = np.full((d.shape[0], 1), np.inf)
        left, right = np.hstack([pad, diff]), np.hstack([diff, pad])
        one_sided = np.where(np.abs(left) <= np.abs(right), left, right)
        return np.where(np.isfinite(one_sided), one_sided, 0.0)

    return axis_gradient(depth, covered), axis_gradient(depth.T, covered.T).T


def _depth_slope(depth: np.ndarray, covered: np.ndarray) -> np.ndarray:
    """Depth change per pixel (the magnitude of ``_depth_gradient``)."""
    return np.hypot(*_depth_gradient(depth, covered))


def is_soft(alpha: np.ndarray) -> bool:
    """Whether a coverage map has soft (splat) edges rather than a binary (mesh) mask."""
    return bool(np.any((alpha > 0.02) & (alpha < 0.98)))


def _behind(camera, depth, alpha, xy, z):
    """Per sample: mf = z - D (-inf where the pixel is empty: nothing in front), its pixel
    coordinates in the map, the map's coverage (alpha >= 0.5) and whether it falls inside.

    Nearest pixel, not bilinear: at a silhouette a bilinear depth would mix the object's
    depth with the background's 0 and put a surface where there is none."""
    pix = _pixel_coords(camera, depth.shape, xy)
    covered = alpha >= 0.5  # alpha < 0.5: empty space, nothing occludes
    d, inside = _nearest(depth, pix, 0.0)
    cov, _ = _nearest(covered.astype(np.float64), pix, 0.0)
    behind = np.where(cov > 0.5, z - d, -np.inf)
    return behind, pix, covered, inside


def _front_default(camera, back_camera, maps, back_fn, xy, z, points, tol) -> tuple[np.ndarray, np.ndarray]:
    """Per sample: whether it passes the default rule's depth test, and whether an important
    curve may still draw it (it lies at most ``tol["override"]`` behind the front surface)."""
    from scipy.ndimage import distance_transform_edt

    depth, alpha = maps
    mf, pix, covered, inside = _behind(camera, depth, alpha, xy, z)
    if tol["plane"] > 0:
        # The pixel's surface as a plane through its centre: the depth at the sample's
        # sub-pixel position, so a tight tolerance holds on slopes too.
        gx, gy = _depth_gradient(depth, covered)
        offset = pix - (np.floor(pix) + 0.5)
        mf = mf - (_nearest(gx, pix, 0.0)[0] * offset[:, 0] + _nearest(gy, pix, 0.0)[0] * offset[:, 1])
    slope, _ = _nearest(_depth_slope(depth, covered), pix, 0.0)
    front = ~inside | (mf <= tol["abs"] + tol["slope"] * slope)
    if tol["edge_px"] > 0:
        edge, _ = _nearest(distance_transform_edt(covered), pix, 0.0)
        front |= edge <= tol["edge_px"]
    if tol["band"] > 0:
        undecided = ~front & (mf <= tol["band"] + 2.0 * tol["slope"] * slope)
        if undecided.any():
            bd, ba = back_fn(back_camera)
            xyb, zb = back_camera.project(points)
            mb, _, _, _ = _behind(back_camera, bd, ba, xyb, zb)
            mb = np.where(np.isfinite(mb), mb, np.inf)  # nothing behind, seen from the back
            front |= undecided & (mf < mb)
    return front, front | (mf <= tol["override"])


def _front_plain(camera, depth, alpha, xy, z, tol: float) -> np.ndarray:
    mf, _, _, inside = _behind(camera, depth, alpha, xy, z)
    return ~inside | (mf <= tol)


def _front_antipodal(camera, back_camera, maps, back_maps, points, xy, z, a: float) -> np.ndarray:
    """The paper's vote: |d_z - D(d_xy)| - tau_d < |d-_z - D-(d-_xy)|, tau_d = a |D - D-|."""
    xyb, zb = back_camera.project(points)
    d = _bilinear(maps[0], _pixel_coords(camera, maps[0].shape, xy))
    db = _bilinear(back_maps[0], _pixel_coords(back_camera, back_maps[0].shape, xyb))
    tau = a * np.abs(d - db)
    return np.abs(z - d) - tau < np.abs(zb - db)


# -- results -----------------------------------------------------------------------------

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


def _runs(row: np.ndarray, closed: bool) -> list[tuple[int, int, bool]]:
    """(start, length, value) runs of equal values; on a closed curve the wrap joins runs."""
    change = np.nonzero(row[1:] != row[:-1])[0] + 1
    starts = np.concatenate([[0], change])
    lengths = np.diff(np.concatenate([starts, [len(row)]]))
    runs = [(int(s), int(n), bool(row[s])) for s, n in zip(starts, lengths)]
    if closed and len(runs) > 1 and runs[0][2] == runs[-1][2]:
        last = runs.pop()
        runs[0] = (last[0], last[1] + runs[0][1], last[2])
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
    # rows of one run (the common case) or no merging: nothing to do
    for i in np.flatnonzero(out.any(1) & ~out.all(1) & (limits > 0)):
        row, w, min_length = out[i], weights[i], limits[i]  # row: a view, written in place
        # [start, count, value, weight] per run, merged in the list (not re-read per flip)
        runs = [[start, count, value, w[(start + np.arange(count)) % len(row)].sum()]
                for start, count, value in _runs(row, closed)]
        flipped = False
        while len(runs) > 1:
            lengths = [r[3] / (1.0 if r[2] else hidden_scale) for r in runs]
            shortest = int(np.argmin(lengths))
            if lengths[shortest] >= min_length:
                break
            runs[shortest][2] = not runs[shortest][2]
            runs, flipped = _joined(runs, closed), True
        if flipped:
            for start, count, value, _ in runs:
                row[(start + np.arange(count)) % len(row)] = value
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


# -- evaluation -------------------------------------------------------------------------------

class VisibilityEvaluator:
    """Visibility of one art from any camera, caching what does not depend on the camera.

    Built once per art (the samples, and the field's point part of the first layer), then
    called per camera: ``evaluator(camera) -> VisibilityResult``. Give either ``occluder``
    (a ``RayOccluder``: rays from the eye to the samples) or ``depth_fn(camera) -> (depth,
    alpha)`` (maps torch or numpy (H, W), depth along the viewing axis, alpha in [0, 1]).
    ``field=None`` sends every curve to the depth test (importance reported as 0).
    ``tolerance``: for ``rule="default"`` None (the preset of ``DEFAULT_TOLERANCE`` picked per
    view: "soft" when the alpha map has soft edges, else "exact"), a preset name or a dict
    with the preset's keys; for ``rule="plain"`` the fixed tolerance (normalised units).
    ``min_piece``: the shortest run of one verdict along a curve, as a fraction of the
    image's larger side (``MIN_PIECE``; 0 keeps every per-sample verdict): shorter runs take
    their neighbours' verdict, so the driver, the SVG export, bake and the preview draw
    whole pieces instead of dashes (a curve shorter than that is no stroke: the trainer
    prunes them).
    """

    def __init__(self, art: VectorArt, field: ImportanceField | None = None, depth_fn=None,
                 occluder: RayOccluder | None = None, tau_alpha: float = 0.75, a: float = 0.25,
                 vote_fraction: float = 0.75, k: int = 32, rule: str = "default",
                 tolerance: dict | str | float | None = None, center=(0.0, 0.0, 0.0),
                 min_piece: float = MIN_PIECE):
        if rule not in RULES:
            raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
        if (depth_fn is None) == (occluder is None):
            raise ValueError("give exactly one of depth_fn and occluder")
        if occluder is not None and rule == "antipodal":
            raise ValueError("the antipodal rule votes on depth maps: give depth_fn, not occluder")
        if not 0.0 <= vote_fraction <= 1.0:
            raise ValueError(f"vote_fraction must be in [0, 1], got {vote_fraction}")
        if art.n_paths == 0:
            raise ValueError("the art has no paths")
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}")
        if not (isinstance(min_piece, (int, float)) and 0.0 <= min_piece < 1.0):
            raise ValueError(f"min_piece must be a fraction of the image side in [0, 1), got {min_piece!r}")
        self.min_piece = float(min_piece)
        self.art_shape = (art.n_paths, art.n_segments, art.closed)
        self.field, self.depth_fn, self.occluder = field, depth_fn, occluder
        self.tau_alpha, self.a, self.vote_fraction, self.k, self.rule = tau_alpha, a, vote_fraction, k, rule
        self.center = np.asarray(center, dtype=np.float64)
        if rule == "default":
            if isinstance(tolerance, str) and tolerance not in DEFAULT_TOLERANCE:
                raise ValueError(f"tolerance preset must be one of {sorted(DEFAULT_TOLERANCE)}")
            if isinstance(tolerance, dict) and set(tolerance) != set(DEFAULT_TOLERANCE["soft"]):
                raise ValueError(f"a tolerance dict needs the keys {sorted(DEFAULT_TOLERANCE['soft'])}")
            self.tolerance = tolerance  # None: chosen per view from the alpha map
        else:
            self.tolerance = PLAIN_TOLERANCE if tolerance is None else float(tolerance)
        with torch.no_grad():
            samples = art.sample(k).detach()
            self.samples = samples.to(torch.float64).cpu().numpy().reshape(-1, 3)
            if field is not None:
                dtype = field.point_in.weight.dtype
                self._field_points = samples.to(dtype).reshape(-1, 3)
                self._point_part = field.point_part(self._field_points)

    def _default_tolerance(self, alpha: np.ndarray) -> dict:
        if isinstance(self.tolerance, dict):
            return self.tolerance
        preset = self.tolerance or ("soft" if is_soft(alpha) else "exact")
        return DEFAULT_TOLERANCE[preset]

    def importance(self, camera: Camera, curves: np.ndarray | None = None) -> np.ndarray:
        """Mean importance ``(n,)`` of the curves (0 without a field); with ``curves`` (n,)
        bools, only those are evaluated and the others are NaN."""
        n = self.art_shape[0]
        if self.field is None:
            return np.zeros(n)
        rows = np.ones(n, dtype=bool) if curves is None else np.asarray(curves, dtype=bool)
        out = np.full(n, np.nan)
        part, points = self._point_part, self._field_points
        if not rows.all():  # the k samples of a curve are consecutive rows
            idx = torch.from_numpy(np.flatnonzero(rows))
            part = part.view(n, self.k, -1)[idx].view(-1, part.shape[-1])
            points = points.view(n, self.k, 3)[idx].view(-1, 3)
        if len(points):
            with torch.no_grad():
                f = self.field.from_point_part(part, points, camera.eye)
            out[rows] = f.reshape(-1, self.k).mean(1).double().numpy()
        return out

    def front(self, camera: Camera, blocker=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(n*k,)`` bools: the samples that pass the depth (or ray) test, those that fall
        inside the image in front of the near plane (the ones the view can draw), and those
        an important curve may draw (all of them, except where the default rule's depth is
        authoritative: see ``DEFAULT_TOLERANCE["exact"]["override"]``). ``blocker``: other
        geometry in the same space (``occluded(eye, points, margin)``, e.g. the rest of the
        scene, ``core.visibility.scene_occlusion``); a sample it hides fails and cannot be revived."""
        return self._front(camera, *camera.project(self.samples), blocker)

    def _front(self, camera: Camera, xy: np.ndarray, z: np.ndarray, blocker=None):
        pts = self.samples
        in_frame = (xy[:, 0] >= 0) & (xy[:, 0] < camera.width) & (xy[:, 1] >= 0) & \
            (xy[:, 1] < camera.height) & (z > NEAR)
        revivable = np.ones(len(pts), dtype=bool)
        if self.occluder is not None:
            front = self.occluder.visible(pts, camera.eye)
            if getattr(self.occluder, "exact", False):  # duck-typed occluders count as proxies
                revivable = front.copy()
        else:
            maps = _depth_maps(self.depth_fn, camera)
            if self.rule == "antipodal":
                back = camera.antipodal(self.center)
                front = _front_antipodal(camera, back, maps, _depth_maps(self.depth_fn, back),
                                         pts, xy, z, self.a)
            elif self.rule == "plain":
                front = _front_plain(camera, *maps, xy, z, self.tolerance)
            else:
                front, revivable = _front_default(camera, camera.antipodal(self.center), maps,
                                                  lambda c: _depth_maps(self.depth_fn, c), xy, z, pts,
                                                  self._default_tolerance(maps[1]))
        if blocker is not None:
            # Another object in front is not the guidance: no importance draws through it.
            # Asked only where a sample could still be drawn (the rest fails anyway).
            ask = np.flatnonzero((front | revivable) & (z > NEAR))
            clear = np.ones(len(pts), dtype=bool)
            if len(ask):
                clear[ask] = ~blocker.occluded(camera.eye, pts[ask], SCENE_MARGIN)
            front, revivable = front & clear, revivable & clear
        return front & (z > NEAR), in_frame, revivable & (z > NEAR)

    def __call__(self, camera: Camera, blocker=None) -> VisibilityResult:
        """Verdicts for ``camera``; ``blocker`` as in ``front``."""
        n, n_segments, closed = self.art_shape
        xy, z = camera.project(self.samples)
        front, in_frame, revivable = (v.reshape(n, self.k) for v in self._front(camera, xy, z, blocker))
        # The vote counts the samples the view can draw; a curve wholly out of frame votes
        # with all its samples (so it is visible: nothing in the view occludes it).
        counted = np.where(in_frame.any(1, keepdims=True), in_frame, True)
        # Importance can only change curves with a sample that fails the test but may be
        # revived: the field (the driver's largest cost after the rays) runs for those only.
        importance = self.importance(camera, (~front & revivable).any(1))
        important = (importance >= self.tau_alpha if self.field is not None  # NaN: False
                     else np.zeros(n, dtype=bool))
        sample_visible = front | (important[:, None] & revivable)
        if self.min_piece > 0:
            weights = screen_weights(xy.reshape(n, self.k, 2), z.reshape(n, self.k), closed)
            # A run short against the whole curve is information, not noise: on a curve
            # a few pieces long the limit shrinks with it (a quarter of its screen length).
            length = np.where(np.isfinite(weights), weights, 0.0).sum(1)
            shortest = np.minimum(self.min_piece * max(camera.width, camera.height), RELATIVE_PIECE * length)
            sample_visible = merge_short_runs(sample_visible, weights, shortest, closed, HIDDEN_PIECE)
        fraction = (front & counted).sum(1) / counted.sum(1)
        drawn = (sample_visible & counted).sum(1) / counted.sum(1)
        return VisibilityResult(
            importance=importance, important=important, sample_front=front, in_frame=in_frame,
            sample_visible=sample_visible, front_fraction=fraction,
            visible=drawn >= self.vote_fraction - 1e-9, n_segments=n_segments, closed=closed)


def curve_visibility(art: VectorArt, camera: Camera, field: ImportanceField | None = None,
                     depth_fn=None, tau_alpha: float = 0.75, a: float = 0.25,
                     vote_fraction: float = 0.75, k: int = 32, rule: str = "default",
                     occluder: RayOccluder | None = None, tolerance=None,
                     center=(0.0, 0.0, 0.0), min_piece: float = MIN_PIECE) -> VisibilityResult:
    """Visibility of every curve of ``art`` from ``camera`` (see ``VisibilityEvaluator``).

    A curve is visible if at least ``vote_fraction`` of its ``k`` samples are visible: they
    pass the depth test of ``rule`` or belong to a curve of importance >= ``tau_alpha``
    (where the rule lets importance override the test); ``a`` is the antipodal rule's
    threshold factor; ``center`` the object centre the antipodal camera is reflected through.
    """
    return VisibilityEvaluator(art, field, depth_fn, occluder, tau_alpha, a, vote_fraction, k,
                               rule, tolerance, center, min_piece)(camera)


def training_opacity(art: VectorArt, cameras: list[Camera], field: ImportanceField,
                     tau_alpha: float = 0.75, k: int = 32, straight_through: bool = True) -> torch.Tensor:
    """``(B, n)`` opacity of each curve in each training view, for the rasterizer.

    Curves in D (importance < ``tau_alpha``) are drawn with their importance as opacity, the
    others with 1. Gradients: the loss reaches the field's parameters through the opacity.
    With ``straight_through`` (default) an important curve's opacity is ``1`` in value but
    passes its gradient to its importance, so a curve that starts important (the field's
    init) can still learn to become unimportant; without it, important curves get no
    gradient and stay important for ever. The samples enter the field detached: the field
    learns when a stroke matters, it does not pull strokes towards where it scores high
    (the geometry learns from the rendering alone).
    """
    if field is None:
        raise ValueError("training_opacity needs an ImportanceField")
    if not cameras:
        raise ValueError("training_opacity needs at least one camera")
    dtype = field.point_in.weight.dtype
    samples = art.sample(k).detach().to(dtype)                                # (n, k, 3)
    eyes = torch.as_tensor(np.stack([c.eye for c in cameras]), dtype=dtype)   # (B, 3)
    pts = samples[None].expand(len(cameras), -1, -1, -1)
    importance = field(pts, eyes[:, None, None, :].expand_as(pts)).mean(-1)   # (B, n)
    in_d = importance < tau_alpha
    if straight_through:
        high = importance + (1.0 - importance).detach()
    else:
        high = torch.ones_like(importance)
    return torch.where(in_d, importance, high)
