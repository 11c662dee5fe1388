"""Adaptive density control of 3D Gaussians (the 3DGS recipe), for a torch training loop.

Typical use, with ``opt`` a ``torch.optim.Adam`` over ``g.parameters()`` (one group per
tensor or not, any learning rates)::

    stats = GradientStats.new(g.n)
    out = render(g, camera); loss(out).backward()
    stats.update(out, camera)
    if step % 100 == 0:
        densify_and_prune(g, opt, stats, grad_threshold=2e-4, extent=1.0)
    if step % 3000 == 0:
        reset_opacity(g, opt)

Every edit replaces the Gaussians' tensors in place (``g.means`` etc. become new leaf
tensors) and swaps them in the optimiser, carrying the per-row state (Adam's moments) of the
rows that survive and starting new rows at zero.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from .gaussian_model import quat_to_matrix

__all__ = ["GradientStats", "densify_and_prune", "prune", "reset_opacity",
           "replace_in_optimizer"]


@dataclass
class GradientStats:
    """Accumulated view-space positional gradient norms per Gaussian.

    The gradient is taken in normalised device coordinates (pixel gradient times W/2, H/2),
    the unit of the 3DGS threshold (2e-4); ``max_radii`` is the largest footprint radius in
    pixels seen since the last reset.
    """

    grad_sum: torch.Tensor
    count: torch.Tensor
    max_radii: torch.Tensor

    @staticmethod
    def new(n: int, device=None) -> "GradientStats":
        return GradientStats(torch.zeros(n, device=device), torch.zeros(n, device=device),
                             torch.zeros(n, device=device))

    def update(self, out: dict, camera) -> None:
        """Add one rendered view: ``out`` from ``render`` after ``backward()``."""
        probe = out.get("viewspace_points")
        if probe is None or probe.grad is None:
            raise ValueError("GradientStats.update needs a render output after backward() "
                             "(its viewspace_points has no gradient)")
        grad = probe.grad.reshape(-1, 2)  # gsplat keeps a leading camera axis
        if grad.shape[0] != self.grad_sum.shape[0]:
            raise ValueError(f"stats are for {self.grad_sum.shape[0]} Gaussians, the render "
                             f"has {grad.shape[0]}")
        visible = out["radii"] > 0
        scale = torch.tensor([0.5 * camera.width, 0.5 * camera.height], dtype=probe.dtype)
        norm = (grad.detach() * scale.to(grad.device)).norm(dim=1).to(self.grad_sum.dtype)
        self.grad_sum += torch.where(visible, norm, torch.zeros_like(norm))
        self.count += visible.to(self.count.dtype)
        self.max_radii = torch.maximum(self.max_radii, out["radii"].detach().to(self.max_radii.dtype))

    def mean_grad(self) -> torch.Tensor:
        return self.grad_sum / self.count.clamp_min(1)


def replace_in_optimizer(optimizer, old: torch.Tensor, new: torch.Tensor, keep: torch.Tensor,
                         n_new: int) -> None:
    """Swap parameter ``old`` for ``new`` = cat(old[keep], n_new fresh rows) in ``optimizer``.

    Per-row state tensors (first dimension = rows of ``old``, e.g. Adam's ``exp_avg`` and
    ``exp_avg_sq``) are re-indexed the same way, fresh rows at zero; other state (``step``)
    is kept. A tensor the optimiser does not hold is ignored.
    """
    if optimizer is None:
        return
    for group in optimizer.param_groups:
        for i, p in enumerate(group["params"]):
            if p is not old:
                continue
            state = optimizer.state.pop(old, {})
            for key, value in state.items():
                if torch.is_tensor(value) and value.ndim > 0 and value.shape[0] == old.shape[0]:
                    fresh = value.new_zeros((n_new,) + tuple(value.shape[1:]))
                    state[key] = torch.cat([value[keep], fresh])
            group["params"][i] = new
            if state:
                optimizer.state[new] = state
            return


def _rebuild(g, optimizer, keep: torch.Tensor, added: dict | None = None) -> None:
    """Replace every tensor of ``g`` by cat(old[keep], added[name]) (in place)."""
    for name, old in g.tensors().items():
        extra = added[name] if added else old[:0]
        new = torch.cat([old.detach()[keep], extra.detach().to(old.dtype)])
        new.requires_grad_(old.requires_grad)
        replace_in_optimizer(optimizer, old, new, keep, extra.shape[0])
        setattr(g, name, new)


def prune(g, optimizer, mask: torch.Tensor) -> int:
    """Remove the Gaussians where ``mask`` (N,) is True; returns how many were removed."""
    mask = torch.as_tensor(mask, dtype=torch.bool, device=g.means.device)
    if mask.shape != (g.n,):
        raise ValueError(f"prune mask must have shape ({g.n},), got {tuple(mask.shape)}")
    _rebuild(g, optimizer, torch.nonzero(~mask).squeeze(1))
    return int(mask.sum())


def reset_opacity(g, optimizer, max_opacity: float = 0.01) -> None:
    """Clamp every opacity to ``max_opacity`` and zero its optimiser state (3DGS)."""
    if not 0.0 < max_opacity < 1.0:
        raise ValueError(f"max_opacity must be in (0, 1), got {max_opacity}")
    old = g.opacity_logits
    new = torch.minimum(old.detach(), torch.logit(torch.tensor(max_opacity, dtype=old.dtype)))
    new.requires_grad_(old.requires_grad)
    replace_in_optimizer(optimizer, old, new, torch.zeros(0, dtype=torch.long), g.n)
    g.opacity_logits = new


def densify_and_prune(g, optimizer, stats: GradientStats, grad_threshold: float = 2e-4,
                      extent: float = 1.0, percent_dense: float = 0.01,
                      min_opacity: float = 0.005, max_screen_radius: float | None = None,
                      max_world_scale: float | None = None, n_split: int = 2,
                      generator: torch.Generator | None = None) -> dict:
    """One round of 3DGS density control; ``stats`` is reset for the new set.

    Gaussians whose mean view-space gradient is >= ``grad_threshold`` are cloned when their
    largest scale is <= ``percent_dense * extent`` (a copy at the same place: the two then
    move apart under the optimiser) and split otherwise (``n_split`` samples from the
    Gaussian itself, scales divided by 0.8 * n_split, the original removed). Then Gaussians
    with opacity < ``min_opacity``, a footprint radius > ``max_screen_radius`` px or a largest
    scale > ``max_world_scale`` (world units; 3DGS uses 0.1 * extent) are pruned.
    Returns the counts {"cloned", "split", "pruned", "n"}.
    """
    if stats.grad_sum.shape[0] != g.n:
        raise ValueError(f"stats are for {stats.grad_sum.shape[0]} Gaussians, g has {g.n}")
    with torch.no_grad():
        grad = stats.mean_grad().to(g.means.device)
        max_scale = g.scales().amax(1)
        hot = grad >= grad_threshold
        clone = hot & (max_scale <= percent_dense * extent)
        split = hot & ~clone
        n = g.n
        # Clones: exact copies appended at the end.
        keep = torch.arange(n, device=g.means.device)
        added = {k: v[clone] for k, v in g.tensors().items()}
        # Splits: n_split children sampled from the parent's own distribution.
        idx = torch.nonzero(split).squeeze(1).repeat(n_split)
        std = g.scales()[idx]
        noise = torch.randn(std.shape, generator=generator, dtype=std.dtype).to(std.device) * std
        children = {k: v[idx] for k, v in g.tensors().items()}
        children["means"] = g.means[idx] + (quat_to_matrix(g.quats[idx]) @ noise[:, :, None])[..., 0]
        children["log_scales"] = torch.log(std / (0.8 * n_split))
        added = {k: torch.cat([added[k], children[k]]) for k in added}
    _rebuild(g, optimizer, keep, added)
    with torch.no_grad():
        n_clone = int(clone.sum())
        drop = torch.zeros(g.n, dtype=torch.bool, device=g.means.device)
        drop[:n] = split  # split parents go; their children stay
        drop |= g.opacities() < min_opacity
        if max_screen_radius is not None:
            radii = stats.max_radii.to(g.means.device)
            radii = torch.cat([radii, radii.new_zeros(g.n - n)])  # new rows: not yet seen
            drop |= radii > max_screen_radius
        if max_world_scale is not None:
            drop |= g.scales().amax(1) > max_world_scale
        n_pruned = int(drop.sum()) - int(split.sum())
    prune(g, optimizer, drop)
    fresh = GradientStats.new(g.n, device=stats.grad_sum.device)
    stats.grad_sum, stats.count, stats.max_radii = fresh.grad_sum, fresh.count, fresh.max_radii
    return {"cloned": n_clone, "split": int(split.sum()), "pruned": n_pruned, "n": g.n}
