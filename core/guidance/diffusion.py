"""Diffusion maths of the text guidance, as pure functions of tensors and noise predictors.

Conventions: ``abar`` is the scheduler's ``alphas_cumprod`` (N,) indexed by integer timestep
``t`` in [0, N); ``CLEAN`` (= -1) is the clean latent, whose abar is 1. A noise predictor is a
callable ``eps_fn(x, t) -> eps`` with ``x`` (B,C,h,w) and an integer ``t``; latents and
predictions share shape and dtype. Nothing here knows about UNets or prompts, so each formula
is tested with closed-form stub predictors (tests/core/test_text_diffusion.py).

References: DDIM (Song et al. 2021) eq. 12 with eta = 0 for both directions; Interval Score
Matching (LucidDreamer, Liang et al. 2024); the scheduled-CFG target x0* and the time
annealing of Dream3DVG (the paper's Sec. 3.2, Eqs. 2-3).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch

__all__ = [
    "CLEAN", "abar_at", "ddim_step", "ddim_invert", "ddim_denoise", "ism_weight",
    "IntervalPoints", "interval_points", "cfg", "cfg_scale_at", "scheduled_x0",
    "annealed_range", "sample_timestep", "view_weights", "v_to_eps",
]

CLEAN = -1  # timestep index of the clean latent x0 (abar = 1)

NoisePredictor = Callable[[torch.Tensor, int], torch.Tensor]


def abar_at(abar: torch.Tensor, t: int) -> torch.Tensor:
    """alphas_cumprod at timestep ``t`` as a 0-d tensor; ``CLEAN`` gives exactly 1."""
    if t == CLEAN:
        return torch.ones((), dtype=abar.dtype, device=abar.device)
    if not 0 <= t < len(abar):
        raise ValueError(f"timestep {t} outside [0, {len(abar)})")
    return abar[t]


def ddim_step(x: torch.Tensor, eps: torch.Tensor, abar_from, abar_to) -> torch.Tensor:
    """One deterministic DDIM move of ``x`` from noise level ``abar_from`` to ``abar_to``.

    x0 = (x - sqrt(1 - a) eps) / sqrt(a), then x' = sqrt(a') x0 + sqrt(1 - a') eps. The same
    formula inverts (a' < a, more noise) and denoises (a' > a); with the same ``eps`` the move
    a' -> a undoes a -> a' exactly.
    """
    a = torch.as_tensor(abar_from, dtype=x.dtype, device=x.device)
    b = torch.as_tensor(abar_to, dtype=x.dtype, device=x.device)
    x0 = (x - (1 - a).sqrt() * eps) / a.sqrt()
    return b.sqrt() * x0 + (1 - b).sqrt() * eps


def _stride_points(t_to: int, stride: int) -> list[int]:
    """Timesteps stride, 2*stride, ... strictly below ``t_to``, then ``t_to`` itself."""
    if stride <= 0:
        raise ValueError(f"inversion stride must be positive, got {stride}")
    if t_to <= 0:
        return []
    return list(range(stride, t_to, stride)) + [t_to]


def ddim_invert(x0: torch.Tensor, eps_fn: NoisePredictor, abar: torch.Tensor, t_to: int,
                stride: int = 200) -> tuple[torch.Tensor, list[tuple[int, int, torch.Tensor]]]:
    """Deterministic DDIM inversion of the clean latent ``x0`` up to timestep ``t_to``.

    The first move leaves the clean latent with the prediction eps(x0, 0); later moves go in
    strides of ``stride`` timesteps (the last one shortened to land on ``t_to``), each using
    eps(x_a, a) at its start. Returns ``(x_t_to, trajectory)``; ``trajectory`` lists
    ``(t_from, t_to, eps)`` per move so that :func:`ddim_denoise` can walk back.
    ``t_to <= 0`` returns ``x0`` itself (no move).
    """
    x, t_cur, traj = x0, CLEAN, []
    for t_next in _stride_points(t_to, stride):
        eps = eps_fn(x, max(t_cur, 0))
        x = ddim_step(x, eps, abar_at(abar, t_cur), abar_at(abar, t_next))
        traj.append((t_cur, t_next, eps))
        t_cur = t_next
    return x, traj


def ddim_denoise(x: torch.Tensor, trajectory, abar: torch.Tensor) -> torch.Tensor:
    """Walk a :func:`ddim_invert` trajectory backwards with its recorded predictions."""
    for t_from, t_to, eps in reversed(trajectory):
        x = ddim_step(x, eps, abar_at(abar, t_to), abar_at(abar, t_from))
    return x


def ism_weight(abar_t) -> torch.Tensor:
    """w(t) = sqrt((1 - abar_t) / abar_t) (LucidDreamer's weighting of the ISM gradient)."""
    a = torch.as_tensor(abar_t)
    return ((1 - a) / a).sqrt()


@dataclass
class IntervalPoints:
    """The ISM quantities at one step: x_s, x_t and the target noise eps(x_s, s)."""

    s: int
    t: int
    x_s: torch.Tensor
    x_t: torch.Tensor
    eps_s: torch.Tensor
    calls: int  # noise-predictor evaluations spent (for the bench and for tests)


def interval_points(x0: torch.Tensor, eps_fn: NoisePredictor, abar: torch.Tensor, t: int,
                    delta_t: int, stride: int = 200) -> IntervalPoints:
    """ISM's x_s (s = max(t - delta_t, 0)) by strided inversion, then one move s -> t.

    ``eps_fn`` is the unconditional (empty prompt) predictor. Cost: ceil(s / stride) + 1
    predictor calls.
    """
    if not 0 < t < len(abar):
        raise ValueError(f"ISM timestep t={t} must be in (0, {len(abar)})")
    s = max(t - int(delta_t), 0)
    x_s, traj = ddim_invert(x0, eps_fn, abar, s, stride)
    eps_s = eps_fn(x_s, s)
    x_t = ddim_step(x_s, eps_s, abar_at(abar, s if traj else CLEAN), abar_at(abar, t))
    return IntervalPoints(s=s, t=t, x_s=x_s, x_t=x_t, eps_s=eps_s, calls=len(traj) + 1)


def cfg(eps_uncond: torch.Tensor, eps_cond: torch.Tensor, scale: float) -> torch.Tensor:
    """Classifier-free guidance: eps_u + scale (eps_c - eps_u)."""
    return eps_uncond + scale * (eps_cond - eps_uncond)


def cfg_scale_at(t: float, n_steps: int, l0: float = 1.0, l1: float = 7.5) -> float:
    """The scheduled CFG scale l0 + (l1 - l0)(1 - t/N): l0 at t = N, l1 at t = 0."""
    return l0 + (l1 - l0) * (1.0 - float(t) / n_steps)


def scheduled_x0(x_t: torch.Tensor, eps_uncond_t: torch.Tensor, eps_cond_t: torch.Tensor,
                 eps_s: torch.Tensor, abar_t, t: float, n_steps: int, l0: float = 1.0,
                 l1: float = 7.5) -> torch.Tensor:
    """Dream3DVG's coarse-to-fine target latent x0* (the paper's Sec. 3.2, Eq. 3).

    delta = eps(x_t, y) - eps(x_s); delta* = eps(x_t) + [l0 + (l1 - l0)(1 - t/N)] delta;
    x0* = (x_t - sqrt(1 - abar_t) delta*) / sqrt(abar_t). ``eps_cond_t`` is the prediction
    with the (view-dependent) prompt, ``eps_uncond_t`` the one with the negative prompt.
    """
    a = torch.as_tensor(abar_t, dtype=x_t.dtype, device=x_t.device)
    delta = eps_cond_t - eps_s
    delta_star = eps_uncond_t + cfg_scale_at(t, n_steps, l0, l1) * delta
    return (x_t - (1 - a).sqrt() * delta_star) / a.sqrt()


def annealed_range(progress: float, n_steps: int = 1000) -> tuple[int, int]:
    """Timestep range [max(0.1, 0.7 - 0.8p), min(0.9, 0.94 - 0.8p)] * N at progress p.

    [700, 900] at p = 0, [300, 540] at p = 0.5, [100, 140] at p = 1 for N = 1000.
    """
    p = float(progress)
    if not math.isfinite(p):
        raise ValueError(f"progress must be finite, got {progress}")
    p = min(max(p, 0.0), 1.0)
    lo = max(0.1, 0.7 - 0.8 * p)
    hi = min(0.9, 0.94 - 0.8 * p)
    return int(round(lo * n_steps)), int(round(hi * n_steps))


def sample_timestep(progress: float, n_steps: int = 1000, generator: torch.Generator | None = None) -> int:
    """One t for the whole batch, uniform over the integers of :func:`annealed_range`."""
    lo, hi = annealed_range(progress, n_steps)
    return int(torch.randint(lo, hi + 1, (1,), generator=generator).item())


def view_weights(azimuth_deg) -> torch.Tensor:
    """Weights (B, 3) of the (front, side, back) view prompts at camera azimuths (degrees).

    Azimuth 0 is the front (the orbit's +X camera looking at the object's front, as in
    threestudio/LucidDreamer), 180 the back. The weights interpolate linearly in |azimuth|:
    front -> side over 0..90 degrees, side -> back over 90..180, and sum to 1.
    """
    az = torch.as_tensor(azimuth_deg, dtype=torch.float64).reshape(-1)
    a = torch.remainder(az + 180.0, 360.0) - 180.0
    a = a.abs()
    u = (a / 90.0).clamp(0, 1)  # front -> side
    v = ((a - 90.0) / 90.0).clamp(0, 1)  # side -> back
    front = torch.where(a <= 90, 1 - u, torch.zeros_like(a))
    side = torch.where(a <= 90, u, 1 - v)
    back = torch.where(a <= 90, torch.zeros_like(a), v)
    return torch.stack([front, side, back], dim=1)


def v_to_eps(v: torch.Tensor, x_t: torch.Tensor, abar_t) -> torch.Tensor:
    """Noise from a v-prediction (SD 2.x 768 px models): eps = sqrt(a) v + sqrt(1 - a) x_t."""
    a = torch.as_tensor(abar_t, dtype=x_t.dtype, device=x_t.device)
    return a.sqrt() * v + (1 - a).sqrt() * x_t
