"""The measures of a sketch on the 16 test views against a mesh (``evaluate``): chamfer to the
reference line drawing, visibility against exact ray casts, adjacent-view consistency, and
with weights CLIP^text and ALPIPS (``core.training.metrics.perceptual``)."""
from __future__ import annotations

import math

import numpy as np
import torch

from ...camera import Camera, test_views
from ...guidance.base import object_diameter
from ...vector.paths import VectorArt
from ...visibility import MIN_PIECE, ImportanceField, VisibilityEvaluator, VisibilityResult, split_by_verdict
from .perceptual import ClipTextScore, load_alex_lpips

__all__ = ["ink_mask", "chamfer_px", "drawn_pieces", "visibility_agreement", "adjacent_pairs", "STYLE_SUFFIX",
           "evaluate", "object_diameter"]

STYLE_SUFFIX = {"sketch": "minimal 2d line drawing, on a white background, black and white",
                "icon": "minimal 2d vector art, linear color"}


# -- images ----------------------------------------------------------------------------------

def ink_mask(image, threshold: float = 0.5) -> np.ndarray:
    """``(H, W)`` bool: pixels darker than ``threshold`` in an image ``(3, H, W)`` or ``(H, W)``
    in [0, 1] on white (luminance, Rec. 709 weights)."""
    img = np.asarray(image.detach().cpu() if torch.is_tensor(image) else image, dtype=np.float64)
    if img.ndim == 3 and img.shape[0] == 3:
        img = np.tensordot([0.2126, 0.7152, 0.0722], img, axes=1)
    if img.ndim != 2:
        raise ValueError(f"image must be (3, H, W) or (H, W), got shape {img.shape}")
    return img < threshold


def chamfer_px(a, b) -> float:
    """Symmetric chamfer distance in pixels between two ink masks ``(H, W)`` bool.

    0.5 * (mean over a's ink of the distance to b's nearest ink + the same from b to a).
    Both empty: 0. One empty: the image diagonal (nothing drawn is as far as it gets).
    """
    from scipy.ndimage import distance_transform_edt

    a, b = np.asarray(a, dtype=bool), np.asarray(b, dtype=bool)
    if a.shape != b.shape or a.ndim != 2:
        raise ValueError(f"masks must be two (H, W) arrays of one shape, got {a.shape} and {b.shape}")
    if not a.any() and not b.any():
        return 0.0
    if not a.any() or not b.any():
        return float(math.hypot(*a.shape))
    to_b = distance_transform_edt(~b)
    to_a = distance_transform_edt(~a)
    return float(0.5 * (to_b[a].mean() + to_a[b].mean()))


# -- visibility ------------------------------------------------------------------------------

def visibility_agreement(result: VisibilityResult, truth, vote_fraction: float = 0.75) -> dict:
    """Agreement of ``result`` with true per-sample visibility ``truth (n, k)`` bool.

    ``sample``: the share of in-frame samples whose final verdict (``sample_visible``, what
    the product draws: the depth test, or importance where the rule lets it override)
    matches; ``curve``: the share of curves whose ``visible`` matches the truth's own vote
    (over the same in-frame samples, with ``vote_fraction``). Pass a result computed without
    a field to judge the depth test alone.
    """
    truth = np.asarray(truth, dtype=bool)
    if truth.shape != result.sample_front.shape:
        raise ValueError(f"truth {truth.shape} must match the samples {result.sample_front.shape}")
    inf = result.in_frame
    sample = float((result.sample_visible == truth)[inf].mean()) if inf.any() else 1.0
    counted = np.where(inf.any(1, keepdims=True), inf, True)
    truth_curve = (truth & counted).sum(1) / counted.sum(1) >= vote_fraction - 1e-9
    return {"sample": sample, "curve": float((result.visible == truth_curve).mean()),
            "truth_curve": truth_curve}


def adjacent_pairs(cameras: list[Camera]) -> list[tuple[int, int]]:
    """Neighbouring views: each view and the next one by azimuth in its ring (same polar
    angle, same distance from the origin), wrapping around the ring."""
    rings: dict[tuple, list[tuple[float, int]]] = {}
    for i, cam in enumerate(cameras):
        eye = cam.eye
        r = float(np.linalg.norm(eye))
        polar = math.degrees(math.acos(np.clip(eye[2] / max(r, 1e-12), -1, 1)))
        rings.setdefault((round(polar, 3), round(r, 3)), []).append((math.atan2(eye[1], eye[0]), i))
    pairs = []
    for members in rings.values():
        order = [i for _, i in sorted(members)]
        if len(order) > 1:
            pairs += [(order[j], order[(j + 1) % len(order)]) for j in range(len(order))
                      if len(order) > 2 or j == 0]
    return pairs


# -- the whole evaluation ----------------------------------------------------------------------

def drawn_pieces(art: VectorArt, result: VisibilityResult) -> VectorArt:
    """The visible pieces of ``art`` in one view (``core.visibility.split_by_verdict``)."""
    pieces, shown = split_by_verdict(art, result)
    return pieces.subset(torch.as_tensor(np.flatnonzero(shown)))


def _mesh_depth_fn(mesh):
    from ...guidance.raycast import caster_for, raycast

    caster = caster_for(mesh)

    def depth(camera: Camera):
        hits = raycast(caster, camera)
        return hits.depth, hits.mask.astype(np.float64)
    return depth


def _mean(values) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def evaluate(art: VectorArt, mesh, field: ImportanceField | None = None, cameras=None,
             resolution: int = 256, depth_fn=None, occluder=None, rule: str = "default",
             tau_alpha: float = 0.75, a: float = 0.25, vote_fraction: float = 0.75, k: int = 32,
             prompt: str | None = None, clip_model=None, lpips_weights=(None, None),
             min_piece: float = MIN_PIECE) -> dict:
    """Metrics of ``art`` (normalised object space of ``mesh``) over the test views.

    ``cameras`` default to the 16 test views at ``resolution``; the verdicts come from
    ``depth_fn`` or ``occluder`` when given, else from the mesh's exact depth with ``rule``.
    ``prompt`` enables CLIP^text (with ``clip_model``, a name or folder for
    ``core.weights``); ``lpips_weights`` = (alexnet, heads) names or paths for ALPIPS.
    ``min_piece``: the verdicts' run merging (``core.visibility.MIN_PIECE``, as the product
    draws them; 0 scores the depth rule's own verdicts).
    Returns a json-able dict: ``views`` (per view), ``mean`` (over views), ``adjacent``
    (consistency over neighbouring views), ``clip_text``, ``alpips`` and ``unavailable``.
    """
    from ...guidance.lines import reference_lines
    from ...guidance.raycast import caster_for, point_visibility
    from ...vector.raster import render

    cameras = list(cameras) if cameras is not None else test_views(resolution, resolution)
    if not cameras:
        raise ValueError("evaluate needs at least one camera")
    caster = caster_for(mesh)
    if depth_fn is None and occluder is None:
        depth_fn = _mesh_depth_fn(caster)
    evaluator = VisibilityEvaluator(art, field, depth_fn, occluder, tau_alpha, a, vote_fraction, k, rule,
                                    min_piece=min_piece)
    art_eval = art.detach()
    views, drawings, references, verdicts, truths, images = [], [], [], [], [], []
    for cam in cameras:
        res = evaluator(cam)
        truth = point_visibility(caster, evaluator.samples, cam.eye).reshape(res.sample_front.shape)
        agree = visibility_agreement(res, truth, vote_fraction)
        with torch.no_grad():
            image = render(drawn_pieces(art_eval, res), cam)
        ink = ink_mask(image)
        ref = reference_lines(caster.mesh, cam)
        views.append({"chamfer_px": chamfer_px(ink, ref), "visibility_accuracy": agree["sample"],
                      "curve_accuracy": agree["curve"], "visible_curves": int(res.visible.sum())})
        drawings.append(ink), references.append(ref), images.append(image)
        verdicts.append(res.visible), truths.append(agree["truth_curve"])
    pairs = adjacent_pairs(cameras)
    adjacent = {
        "pairs": [list(p) for p in pairs],
        "adjacent_chamfer_px": _mean(chamfer_px(drawings[i], drawings[j]) for i, j in pairs),
        "reference_adjacent_chamfer_px": _mean(chamfer_px(references[i], references[j]) for i, j in pairs),
        "flip_rate": _mean(float((verdicts[i] != verdicts[j]).mean()) for i, j in pairs),
        "oracle_flip_rate": _mean(float((truths[i] != truths[j]).mean()) for i, j in pairs),
    }
    out = {"views": views, "mean": {key: _mean(v[key] for v in views) for key in views[0]},
           "adjacent": adjacent, "clip_text": None, "alpips": None, "unavailable": {}}
    batch = torch.stack(images).float()
    _weighted_metrics(out, batch, pairs, art.style, prompt, clip_model, lpips_weights)
    return out


def _weighted_metrics(out: dict, batch, pairs, style, prompt, clip_model, lpips_weights) -> None:
    from ...weights import WeightsMissing

    if prompt is None:
        out["unavailable"]["clip_text"] = "no prompt given"
    else:
        try:
            scorer = ClipTextScore.load(clip_model)
            out["clip_text"] = float(scorer(batch, f"{prompt}, {STYLE_SUFFIX[style]}").mean())
        except WeightsMissing as exc:
            out["unavailable"]["clip_text"] = str(exc)
    if not pairs:
        out["unavailable"]["alpips"] = "no adjacent views"
        return
    try:
        lpips = load_alex_lpips(*lpips_weights)
    except WeightsMissing as exc:
        out["unavailable"]["alpips"] = str(exc)
        return
    i, j = (list(t) for t in zip(*pairs))
    with torch.no_grad():
        out["alpips"] = float(lpips(batch[i], batch[j]).mean())


