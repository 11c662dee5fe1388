"""The evaluation: a path's visibility from a camera by the importance field and the depth
votes (``VisibilityEvaluator``, ``curve_visibility``) and the opacity training draws with."""
from __future__ import annotations

import numpy as np
import torch

from ..camera import NEAR, Camera
from ..vector.paths import VectorArt
from .depth_rules import (DEFAULT_TOLERANCE, PLAIN_TOLERANCE, RULES, _depth_maps, _front_antipodal, _front_default,
                          _front_plain, is_soft)
from .field import ImportanceField
from .occluders import RayOccluder
from .pieces import HIDDEN_PIECE, MIN_PIECE, RELATIVE_PIECE, VisibilityResult, merge_short_runs, screen_weights

__all__ = ["VisibilityEvaluator", "curve_visibility", "training_opacity", "SCENE_MARGIN"]

# A sample this close behind another object's surface (normalised units, as the guidance
# occluder's own tolerance) is not hidden by it: strokes may touch what they stand on.
SCENE_MARGIN = 0.004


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
