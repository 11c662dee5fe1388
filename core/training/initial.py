"""The initial paths of a run (``initial_art``): sketch strokes on the guidance's feature lines
and along the target lines, icon loops on the target's regions or points, and the respawn
of collapsed strokes."""
from __future__ import annotations

import numpy as np
import torch

from ..guidance.base import object_diameter
from ..guidance.features import fit_strokes, line_pieces
from ..vector.icons import PALETTE_SIZE, regions_init
from ..vector.paths import VectorArt, farthest_point_seeds, init_from_points, voxel_downsample
from .config import GenerateConfig
from .stroke_lines import MAX_ON_CONTOUR, _line_views, _polygon_length, feature_cover, line_points

__all__ = ["initial_art", "strokes_along_lines", "CREASE_SHARE", "CREASE_STROKE"]

# How much longer than a fresh line stroke a stroke laid on a crease may be: creases are
# exact 3D lines, so a longer cubic fits them from the start.
CREASE_STROKE = 3.0
# At most this share of the strokes starts on feature lines (creases, ridges, valleys; the
# most salient first), the rest where the lines have no stroke yet: salience alone would
# spend them all on a few strong features. With the contour layer the outline is drawn and
# the features are what is left to draw; in the paper's mode strokes draw the silhouettes
# too, and half start on the line drawing of 16 views.
CREASE_SHARE = {True: 0.9, False: 0.5}
# A feature piece is worth a stroke when it shows at least this many cells (``feature_cover``,
# 3 px at 256 px, summed over the 16 line views) that the pieces chosen before it do not.
MIN_CELLS = 4
# No feature piece shorter than this many ``init_length`` (a fresh line stroke, ~12 px at
# 256 px) gets a stroke: at half of it the sculpted head's eyeballs and nostrils got fans
# of short crossed ticks (its visible pieces 33 px, strokes-only precision 0.931; at one:
# 41 px, 0.957, inner recall 0.754 -> 0.719; the other cases alike within 0.004).
MIN_FEATURE = 1.0


def _line_direction(down: np.ndarray, tree, seed: np.ndarray, radius: float, fallback: np.ndarray) -> np.ndarray:
    """Main axis of the line cloud within ``radius`` of ``seed`` (PCA), else ``fallback``."""
    near = down[tree.query_ball_point(seed, radius)]
    if len(near) >= 3:
        return np.linalg.svd(near - near.mean(0), full_matrices=False)[2][0]
    return fallback / max(np.linalg.norm(fallback), 1e-12)


def _straight(seed: np.ndarray, direction: np.ndarray, length: float, segments: int = 1) -> np.ndarray:
    """(3 segments + 1, 3) control points of a straight stroke of ``length`` centred on
    ``seed``, evenly spaced (each cubic then moves at constant speed)."""
    return seed[None] + direction[None] * (np.linspace(-0.5, 0.5, 3 * segments + 1) * length)[:, None]


def strokes_along_lines(cloud: np.ndarray, n_paths: int, length: float, generator: torch.Generator,
                        stroke_width: float, voxel: float = 0.02, segments: int = 1) -> VectorArt:
    """Straight strokes of ``length`` (of ``segments`` cubics) centred on ``n_paths``
    farthest-point seeds of a line cloud, each along the main axis of the cloud around its
    seed (PCA of the points within ``length``), so a fresh stroke already lies along its line."""
    from scipy.spatial import cKDTree

    down = voxel_downsample(cloud, voxel)
    seeds = farthest_point_seeds(down, n_paths, generator)
    tree = cKDTree(down)
    fallbacks = torch.randn((n_paths, 3), generator=generator, dtype=torch.float64).numpy()
    points = [_straight(s, _line_direction(down, tree, s, length, f), length, segments)
              for s, f in zip(seeds, fallbacks)]
    return VectorArt(torch.as_tensor(np.stack(points), dtype=torch.float32), "sketch", stroke_width=stroke_width)


def _collapsed(p: np.ndarray, length: float) -> np.ndarray:
    """Indices of the strokes whose control polygon is shorter than a quarter of ``length``."""
    return np.nonzero(_polygon_length(p) < 0.25 * length)[0]


class _Respawner:
    """Moves strokes that collapsed (control polygon shorter than a quarter of ``length``:
    strokes the loss shrank because no line wanted them) onto the part of the line cloud
    farthest from every other stroke, and clears their Adam moments. Deterministic."""

    def __init__(self, cloud: np.ndarray, length: float, voxel: float = 0.02):
        from scipy.spatial import cKDTree

        self.down = voxel_downsample(cloud, voxel)
        self.tree = cKDTree(self.down)
        self.length = float(length)

    def lay(self, p: np.ndarray, dead: np.ndarray) -> np.ndarray:
        """``p (n, 3 s + 1, 3)`` with the strokes ``dead`` laid, one after the other, where the
        line cloud is farthest from every other stroke (the others: all but ``dead``)."""
        from scipy.spatial import cKDTree

        p = p.copy()
        segments = (p.shape[1] - 1) // 3
        alive = np.setdiff1d(np.arange(len(p)), dead)
        t = np.linspace(0.0, 1.0, 8)[:, None, None, None]  # 8 points on each control-polygon leg
        samples = (p[alive, :-1] * (1 - t) + p[alive, 1:] * t).reshape(-1, 3)
        gap = cKDTree(samples).query(self.down)[0] if len(samples) else np.full(len(self.down), np.inf)
        for i in dead:
            seed = self.down[int(np.argmax(gap))]
            p[i] = _straight(seed, _line_direction(self.down, self.tree, seed, self.length, p[i, -1] - p[i, 0]
                                                   + np.array([1e-3, 0.0, 0.0])), self.length, segments)
            gap = np.minimum(gap, np.linalg.norm(self.down - seed, axis=1))
        return p

    def __call__(self, points: torch.Tensor, optimizer: torch.optim.Optimizer) -> np.ndarray:
        """The indices of the strokes moved (none when all or none collapsed)."""
        with torch.no_grad():
            p = points.detach().cpu().double().numpy()
            dead = _collapsed(p, self.length)
            if len(dead) == 0 or len(dead) == len(p):
                return dead[:0]
            points[dead] = torch.as_tensor(self.lay(p, dead)[dead], dtype=points.dtype, device=points.device)
            state = optimizer.state.get(points, {})
            for key in ("exp_avg", "exp_avg_sq"):
                if key in state:
                    state[key][dead] = 0
        return dead


def initial_art(cfg: GenerateConfig, guidance) -> VectorArt:
    """The untrained paths of ``cfg`` (see ``_initial``)."""
    return _initial(cfg, guidance)[0]


def _initial(cfg: GenerateConfig, guidance) -> tuple[VectorArt, np.ndarray | None, int]:
    """The untrained paths of ``cfg`` (deterministic in ``cfg.seed``), the line cloud
    they were laid on (None for the points rule) and how many of them, the first, lie on
    feature lines.

    ``init="points"``: the authors' rule, seeds by farthest-point sampling of
    ``guidance.initial_points`` with tiny random strokes / small loops. ``init="lines"``
    (sketches): paths fitted to the guidance mesh's feature lines (``core.guidance.features``,
    up to ``CREASE_STROKE`` x ``init_length`` long per cubic, for at most ``CREASE_SHARE``
    of the strokes; ``_feature_strokes``), then straight
    strokes along the lines of the guidance's own targets (``line_points``) where those
    have no stroke yet: strokes start where the loss wants them. ``"auto"`` takes "lines" for
    sketches with a fixed guidance (one without optimised state, whose targets are pure
    functions of the camera, so asking for a few is free of side effects), else "points";
    for icons it takes "regions": loops on the colour regions of such a guidance's targets
    (``icons.regions_init``).
    """
    generator = torch.Generator().manual_seed(cfg.seed)
    kind = cfg.start.init
    if kind == "auto":
        kind = ("lines" if cfg.style == "sketch" else "regions") if not guidance.state_dict() else "points"
    if kind == "regions":
        if cfg.style != "icon":
            raise ValueError("init='regions' is for icons; sketches start from lines or points")
        art = regions_init(guidance, _line_views(cfg.schedule.resolution), cfg.n_paths, generator,
                           cfg.icon.palette_size or PALETTE_SIZE, cfg.stroke_px())
        if art is not None:
            return art, None, 0
    if kind == "lines":
        if cfg.style != "sketch":
            raise ValueError("init='lines' is for sketches; icons start from points")
        cloud = line_points(guidance, cfg.schedule.resolution, silhouettes=not cfg.sketch.contour_layer)
        creases = _feature_strokes(cfg, guidance)
        if len(cloud) >= 3:
            art = strokes_along_lines(cloud, cfg.n_paths, cfg.start.init_length, generator, cfg.stroke_px(),
                                      segments=cfg.sketch.segments)
            if len(creases):  # the creases first, the rest where the line cloud has no stroke
                p = art.points.double().numpy()
                p[:len(creases)] = creases
                p = _Respawner(cloud, cfg.start.init_length).lay(p, np.arange(len(creases), len(p)))
                art = VectorArt(torch.as_tensor(p, dtype=torch.float32), "sketch", stroke_width=cfg.stroke_px())
            return art, cloud, len(creases)
    cloud = np.asarray(guidance.initial_points(cfg.start.init_points, generator), dtype=np.float64)
    return init_from_points(cloud, cfg.n_paths, cfg.style, generator=generator, scale=cfg.start.init_scale,
                            stroke_width=cfg.stroke_px(), segments=cfg.sketch.segments), None, 0


def _feature_lines(cfg: GenerateConfig, guidance) -> list:
    """The guidance's 3D feature lines: a mesh's creases, ridges and valleys and its face
    groups' borders at the sketch's Detail (``MeshGuidance.feature_lines_at``, found once with
    its targets' lines), else those the guidance finds itself (``feature_lines``: a splat's
    colour-region boundaries), else none."""
    mesh = getattr(guidance, "surface_mesh", None)
    if mesh is not None:
        return guidance.feature_lines_at(cfg.sketch.detail * object_diameter(mesh))
    own = getattr(guidance, "feature_lines", None)  # duck-typed guidances lack it
    return [] if own is None else own(_line_views(cfg.schedule.resolution))


def _feature_strokes(cfg: GenerateConfig, guidance) -> np.ndarray:
    """Strokes on the guidance's feature lines (``_feature_lines``) for at most
    ``CREASE_SHARE`` of the paths, each on a piece of ``MIN_FEATURE`` to ``segments`` x
    ``CREASE_STROKE`` x ``init_length`` of one line. With the contour layer, greedily the
    piece that shows the most that the pieces chosen before it do not, times its feature's
    turn (``_most_shown`` of ``feature_cover``'s cells: visible off the silhouettes, over
    the 16 line views), none that lies on the silhouettes more than ``MAX_ON_CONTOUR`` of
    the time (the layer draws it); else the most salient (length x turn)."""
    layered = cfg.sketch.contour_layer and hasattr(guidance, "lines")
    n = int(CREASE_SHARE[layered] * cfg.n_paths)
    segments = cfg.sketch.segments
    pieces = line_pieces(_feature_lines(cfg, guidance), segments * CREASE_STROKE * cfg.start.init_length,
                         MIN_FEATURE * cfg.start.init_length)
    if not layered or n <= 0:
        return fit_strokes([p for p, _ in pieces[:max(n, 0)]], segments)
    cells, on_contour = feature_cover([p for p, _ in pieces], guidance, cfg.schedule.resolution)
    turn = np.array([salience / max(_length(p), 1e-12) for p, salience in pieces])
    chosen = _most_shown(cells, on_contour <= MAX_ON_CONTOUR, n, turn)
    return fit_strokes([pieces[i][0] for i in chosen], segments)


def _length(points: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())


def _most_shown(cells: list[np.ndarray], allowed: np.ndarray, n: int, weight: np.ndarray | None = None,
                least: int = MIN_CELLS) -> list[int]:
    """Up to ``n`` indices, greedily the one whose ``cells`` add the most not yet covered
    times its ``weight`` (a feature's turn: the strong ones first; ties: the lower index),
    among the ``allowed``, while it adds at least ``least`` cells."""
    import heapq

    weight = np.ones(len(cells)) if weight is None else np.asarray(weight, dtype=np.float64)
    covered = np.zeros(max((int(c.max()) + 1 for c in cells if len(c)), default=0), dtype=bool)
    heap = [(-len(c) * weight[i], i) for i, c in enumerate(cells) if allowed[i] and len(c) >= least]
    heapq.heapify(heap)
    chosen = []
    while heap and len(chosen) < n:
        _, i = heapq.heappop(heap)
        gain = int((~covered[cells[i]]).sum())
        if gain < least:
            continue
        if heap and gain * weight[i] < -heap[0][0]:  # others may add more now: look again later
            heapq.heappush(heap, (-gain * weight[i], i))
            continue
        chosen.append(i)
        covered[cells[i]] = True
    return chosen
