"""One training step's losses and gradients, on the whole batch or on its views in threads.

On a CPU with several threads a step's views are scored in parts, a thread each (torch on
one thread in each, ``core.parallel_views``): a step is a long chain of small ops that
torch's intra-op threads share badly, while whole views in threads overlap. The parts'
losses use the whole batch's divisors (``CompositeLoss.normalisers``) and are weighted by
their share of the views, and draw the whole batch's polylines (``subdivisions``), so they
sum to the whole batch's loss; their gradients are summed in a fixed order: the same step
as on one thread, but for float rounding.
"""
from __future__ import annotations

import numpy as np
import torch

from ..parallel_views import map_views
from ..vector.icons import sliver_penalty
from ..vector.losses import bend_penalty, sunk_penalty
from ..vector.raster import render_batch, subdivisions
from ..visibility import training_opacity

__all__ = ["step_gradients", "targets_of", "losses_of"]


def targets_of(run, cameras, p: float) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The step's targets and, with the contour layer, the silhouette ink composited over
    the strokes' render (``BufferedGuidance.layer_targets``; guidances without it: None)."""
    layered = getattr(run.guidance, "layer_targets", None) if run.cfg.sketch.contour_layer else None
    targets, contours = layered(cameras, p) if layered else (run.guidance.targets(cameras, p), None)
    return targets.to(run.device), None if contours is None else contours.to(run.device)


def losses_of(run, cameras, targets: torch.Tensor, contours: torch.Tensor | None, p: float,
              whole: tuple | None = None):
    """``(total, parts)`` of ``cameras`` (``whole``: the whole batch's loss normalisers and
    polyline subdivisions, when these are a part of it), or None when a value on the way is
    non-finite: the NaN guard treats non-finite opacities (which the rasteriser refuses)
    like a NaN loss."""
    config, art = run.cfg, run.art()
    opaque = config.style == "icon" and config.icon.opaque_fills
    opacity = None if opaque else training_opacity(art, cameras, run.field, tau_alpha=config.visibility.tau_alpha)
    if opacity is not None and not bool(torch.isfinite(opacity).all()):
        return None
    normalisers, subdiv = whole or (None, None)
    render = render_batch(art, cameras, opacity=opacity, subdiv=subdiv)
    if contours is not None:  # black contour ink over the strokes' render (white page)
        render = render * (1.0 - contours.to(render))
    total, parts = run.loss_fn(render, targets, p) if normalisers is None else \
        run.loss_fn(render, targets, p, normalisers=normalisers)
    if config.sketch.surface_weight > 0:
        # 32 samples per cubic: a stroke of several cubics is held off the surface as densely.
        parts = dict(parts, sunk=sunk_penalty(art.sample(32 * art.n_segments), cameras, run.guidance.depth))
        total = total + config.sketch.surface_weight * parts["sunk"]
    if config.style == "sketch" and config.sketch.bend_weight > 0:
        parts = dict(parts, bend=bend_penalty(art.points))
        total = total + config.sketch.bend_weight * parts["bend"]
    if config.style == "icon" and config.icon.shape_weight > 0:
        parts = dict(parts, shape=sliver_penalty(art, cameras))
        total = total + config.icon.shape_weight * parts["shape"]
    return (total, parts) if bool(torch.isfinite(total)) else None


def _parts(run, n_views: int) -> int:
    """How many parts a batch of ``n_views`` is scored in: one per thread torch may use, on a
    CPU, with a loss that splits (``CompositeLoss.splits``); 1 otherwise."""
    if run.device.type != "cpu" or not getattr(run.loss_fn, "splits", False):
        return 1
    return max(1, min(torch.get_num_threads(), n_views))


def step_gradients(run, cameras, p: float):
    """The step's ``(total, parts)`` with every parameter's ``.grad`` set to its gradient,
    or None (a non-finite value on the way, ``losses_of``)."""
    targets, contours = targets_of(run, cameras, p)
    params = [t for g in run.optimizer.param_groups for t in g["params"]]
    run.optimizer.zero_grad(set_to_none=True)
    n_parts = _parts(run, len(cameras))
    if n_parts == 1:
        losses = losses_of(run, cameras, targets, contours, p)
        if losses is not None:
            losses[0].backward()
        return losses
    whole = run.loss_fn.normalisers(targets), subdivisions(run.art(), cameras)

    def part(rows: np.ndarray):
        index = torch.as_tensor(rows)
        losses = losses_of(run, [cameras[i] for i in rows], targets[index],
                           None if contours is None else contours[index], p, whole)
        if losses is None:
            return None
        share = len(rows) / len(cameras)
        total, parts = losses
        grads = torch.autograd.grad(share * total, params, allow_unused=True)
        return share * total.detach(), {k: share * v.detach() for k, v in parts.items()}, grads

    scored = map_views(part, np.array_split(np.arange(len(cameras)), n_parts))
    if any(s is None for s in scored):
        return None
    for i, t in enumerate(params):  # summed in part order: the same on every run
        grads = [s[2][i] for s in scored if s[2][i] is not None]
        t.grad = None if not grads else torch.stack(grads).sum(0)
    total = torch.stack([s[0] for s in scored]).sum()
    parts = {k: torch.stack([s[1][k] for s in scored]).sum() for k in scored[0][1]}
    return total, parts
