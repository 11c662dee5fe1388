"""The lines strokes should draw, seen from 16 fixed views: where strokes start on them
(``line_points``), what of itself each 3D feature line shows there off the silhouettes
(``feature_cover``, which the feature strokes are chosen by), how much of a finished stroke
lies on them (``_on_line_share``); the guidance's views built ahead (``prefetch``)."""
from __future__ import annotations

import numpy as np
import torch

from ..camera import orbit_camera
from ..guidance.lines import _densify
from ..vector.paths import VectorArt
from ..visibility import VisibilityEvaluator
from .config import GenerateConfig

__all__ = ["line_points", "prefetch", "forget", "views_asked", "feature_cover", "MAX_ON_CONTOUR", "CELL_PX"]

# A finished stroke whose visible samples lie on the silhouettes (within 3 px at 256 px) in
# more than this share of the views repeats the contour layer: it goes. Below it, the
# export hides its pieces where the layer draws them (``core.visibility.layer_overlap``): a nose's
# crest is the outline from the side and an inner line from the front.
MAX_ON_CONTOUR = 0.8
# The cells (px at 256 px) in which ``feature_cover`` counts what a line shows: about the
# 3 px within which a stroke recalls a line pixel.
CELL_PX = 3.0


def _stroke_lines(guidance, camera, silhouettes: bool) -> np.ndarray:
    """(H, W) bool: the lines strokes should draw in one view: the guidance's finest lines
    (without silhouettes when a contour layer draws them), else its fine target's ink."""
    if hasattr(guidance, "lines"):
        return guidance.lines(camera, silhouettes=silhouettes)
    target = guidance.targets([camera], 1.0)[0].detach().cpu().numpy()
    return 1.0 - np.tensordot(np.array([0.2126, 0.7152, 0.0722]), target, axes=1) > 0.5


def line_points(guidance, resolution: int, silhouettes: bool = True) -> np.ndarray:
    """``(M, 3)`` points on the lines strokes should draw (``_stroke_lines``) seen from 16
    fixed views (8 azimuths at polar 60 and 100 degrees): the line pixels on the object
    (alpha > 0.5), lifted to 3D with the guidance's depth."""
    pts = []
    views = _line_views(resolution)
    prefetch(guidance, views)
    for cam in views:
        ink = _stroke_lines(guidance, cam, silhouettes)
        depth, alpha = (np.asarray(t.detach().cpu() if torch.is_tensor(t) else t, dtype=np.float64)
                        for t in guidance.depth(cam))
        v, u = np.nonzero(ink & (alpha > 0.5) & (depth > 0))
        z = depth[v, u]
        k = cam.intrinsics()
        cv = np.stack([(u + 0.5 - k[0, 2]) / k[0, 0] * z, (v + 0.5 - k[1, 2]) / k[1, 1] * z, z], 1)
        to_world = np.linalg.inv(cam.view_matrix_cv())
        pts.append(cv @ to_world[:3, :3].T + to_world[:3, 3])
    return np.concatenate(pts) if pts else np.zeros((0, 3))


def prefetch(guidance, cameras, most: int | None = None) -> None:
    """The guidance's views of ``cameras`` (the first ``most`` not built yet) built ahead,
    in threads where it can (``BufferedGuidance.prefetch``); a guidance without views
    builds nothing."""
    ahead = getattr(guidance, "prefetch", None)
    if ahead is not None:
        ahead(cameras, most)


def views_asked(cameras) -> list:
    """The guidance views the visibility rule asks for to judge ``cameras``: each camera's and
    its antipode's (its two depth maps), to be built ahead."""
    return [c for cam in cameras for c in (cam, cam.antipodal())]


def forget(guidance, cameras) -> None:
    """The guidance's views of ``cameras`` dropped from its cache (views no step asks for
    again); a guidance without views keeps nothing."""
    drop = getattr(guidance, "forget", None)
    if drop is not None:
        drop(cameras)


def _line_views(resolution: int) -> list:
    """The 16 fixed views strokes are laid and judged from (8 azimuths at polar 60 and 100)."""
    return [orbit_camera(4.0, azimuth + (22.5 if polar > 90 else 0.0), polar, 0.6, resolution, resolution)
            for polar in (60.0, 100.0) for azimuth in range(0, 360, 45)]


def _on_line_share(art: VectorArt, guidance, field, cfg: GenerateConfig, k: int = 32
                   ) -> tuple[np.ndarray, np.ndarray]:
    """``(n,)`` twice: the share of each stroke's visible samples, over the 16 line views,
    that lie within 3 px (at 256 px) of the guidance's lines, and of its silhouettes alone;
    0 for a stroke no view shows."""
    from scipy.ndimage import distance_transform_edt

    on, contour, seen = np.zeros(art.n_paths), np.zeros(art.n_paths), np.zeros(art.n_paths)
    radius = 3.0 * cfg.schedule.resolution / 256
    evaluator = VisibilityEvaluator(art, field, depth_fn=guidance.depth, tau_alpha=cfg.visibility.tau_alpha,
                                    a=cfg.visibility.a, vote_fraction=cfg.visibility.vote_fraction, k=k)
    views = _line_views(cfg.schedule.resolution)
    prefetch(guidance, views_asked(views))
    for cam in views:
        vis = evaluator(cam)
        lines, inner = guidance.lines(cam), guidance.lines(cam, silhouettes=False)
        xy = cam.project(evaluator.samples)[0].reshape(art.n_paths, k, 2)
        col, row = (np.floor(xy[..., i]).astype(int) for i in (0, 1))
        inside = (col >= 0) & (col < cam.width) & (row >= 0) & (row < cam.height)
        shown = vis.sample_visible & inside
        for total, drawn in ((on, lines), (contour, lines & ~inner)):
            hit = np.zeros_like(shown)
            hit[shown] = (distance_transform_edt(~drawn) <= radius)[row[shown], col[shown]]
            total += hit.sum(1)
        seen += shown.sum(1)
    return tuple(np.where(seen > 0, t / np.maximum(seen, 1), 0.0) for t in (on, contour))


def feature_cover(lines, guidance, resolution: int, spacing: float = 0.004, depth_tol: float = 0.01
                  ) -> tuple[list[np.ndarray], np.ndarray]:
    """What each 3D polyline of ``lines`` shows of itself in the 16 line views: ``(cells,
    on_contour)``, per line the distinct ids of the ``CELL_PX`` cells (at 256 px) of each
    view where a point of it is visible (its camera depth within ``depth_tol`` of the
    guidance's) and farther than 3 px from the silhouettes (the contour layer draws
    those), and the share of its visible points that lie on them (0 where none shows).
    Points are taken every ``spacing`` along each line."""
    from scipy.ndimage import distance_transform_edt

    samples = [_densify(np.asarray(p, dtype=np.float64), spacing) for p in lines]
    owner = np.repeat(np.arange(len(samples)), [len(s) for s in samples])
    if not len(owner):
        return [np.zeros(0, np.int64) for _ in lines], np.zeros(len(lines))
    points = np.concatenate(samples)
    views = _line_views(resolution)
    prefetch(guidance, views)
    cell = CELL_PX * resolution / 256
    width = int(np.ceil(resolution / cell)) + 1
    ids, shown, on = [], np.zeros(len(lines)), np.zeros(len(lines))
    for v, cam in enumerate(views):
        depth, alpha = (np.asarray(t.detach().cpu() if torch.is_tensor(t) else t, dtype=np.float64)
                        for t in guidance.depth(cam))
        xy, z = cam.project(points)
        col, row = np.floor(xy[:, 0]).astype(int), np.floor(xy[:, 1]).astype(int)
        inside = (z > 0) & (col >= 0) & (col < cam.width) & (row >= 0) & (row < cam.height)
        seen = np.zeros(len(points), dtype=bool)
        seen[inside] = (alpha[row[inside], col[inside]] > 0.5) & (
            z[inside] <= depth[row[inside], col[inside]] * (1.0 + depth_tol))
        contour = guidance.lines(cam) & ~guidance.lines(cam, silhouettes=False)
        near = np.zeros(len(points), dtype=bool)
        near[seen] = (distance_transform_edt(~contour) <= 3.0 * resolution / 256)[row[seen], col[seen]]
        shown += np.bincount(owner[seen], minlength=len(lines))
        on += np.bincount(owner[near], minlength=len(lines))
        keep = seen & ~near
        ids.append(np.stack([owner[keep], (v * width + (row[keep] / cell).astype(np.int64)) * width
                             + (col[keep] / cell).astype(np.int64)], 1))
    pairs = np.unique(np.concatenate(ids), axis=0)
    split = np.searchsorted(pairs[:, 0], np.arange(len(lines) + 1))
    cells = [pairs[a:b, 1] for a, b in zip(split[:-1], split[1:])]
    return cells, np.where(shown > 0, on / np.maximum(shown, 1), 0.0)


def _polygon_length(points: np.ndarray) -> np.ndarray:
    """(n,) length of each path's control polygon (an upper bound of the curve's)."""
    return np.linalg.norm(np.diff(points, axis=1), axis=-1).sum(1)
