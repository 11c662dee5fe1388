"""The diffusion maths of the text guidance against closed forms (stub noise predictors)."""
import math

import pytest
import torch

from core.guidance import diffusion as dm


def sd_abar(dtype=torch.float64):
    """SD's scaled-linear schedule (beta 0.00085 .. 0.012), written out independently."""
    betas = torch.linspace(0.00085 ** 0.5, 0.012 ** 0.5, 1000, dtype=dtype) ** 2
    return torch.cumprod(1 - betas, 0)


def nonlinear_eps(x, t):
    """A predictor that depends on x and t in a non-trivial way (no structure to exploit)."""
    return torch.tanh(1.3 * x + 0.002 * t) + 0.1 * torch.sin(3 * x)


def test_inversion_then_denoising_returns_x0():
    abar = sd_abar()
    x0 = torch.randn(2, 4, 8, 8, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    for t_to in (1, 150, 200, 737, 999):
        x_t, traj = dm.ddim_invert(x0, nonlinear_eps, abar, t_to, stride=200)
        assert [b for _, b, _ in traj] == list(range(200, t_to, 200)) + [t_to]
        assert not torch.allclose(x_t, x0)
        back = dm.ddim_denoise(x_t, traj, abar)
        assert torch.allclose(back, x0, atol=1e-5, rtol=0), (t_to, (back - x0).abs().max())


def test_ddim_step_closed_form():
    # With eps = the true noise, one step from the clean latent is the forward process.
    abar = sd_abar()
    x0, noise = torch.randn(3, 4, dtype=torch.float64), torch.randn(3, 4, dtype=torch.float64)
    x = dm.ddim_step(x0, noise, 1.0, abar[600])
    assert torch.allclose(x, abar[600].sqrt() * x0 + (1 - abar[600]).sqrt() * noise)
    # ...and moving between two noise levels keeps the same x0 and eps.
    y = dm.ddim_step(x, noise, abar[600], abar[100])
    assert torch.allclose(y, abar[100].sqrt() * x0 + (1 - abar[100]).sqrt() * noise)


def test_interval_points_with_a_known_predictor():
    # eps_fn = constant noise n: every DDIM move is exact, so x_s and x_t are the forward
    # process at s and t with that noise, and the target is n.
    abar = sd_abar()
    x0, n = torch.randn(1, 4, 4, 4, dtype=torch.float64), torch.randn(1, 4, 4, 4, dtype=torch.float64)
    calls = []
    eps_fn = lambda x, t: calls.append(t) or n
    pts = dm.interval_points(x0, eps_fn, abar, t=800, delta_t=80, stride=200)
    assert pts.s == 720 and calls == [0, 200, 400, 600, 720] and pts.calls == 5
    assert torch.allclose(pts.x_s, abar[720].sqrt() * x0 + (1 - abar[720]).sqrt() * n)
    assert torch.allclose(pts.x_t, abar[800].sqrt() * x0 + (1 - abar[800]).sqrt() * n)
    assert torch.equal(pts.eps_s, n)
    with pytest.raises(ValueError):
        dm.interval_points(x0, eps_fn, abar, t=1000, delta_t=80)


def test_ism_gradient_is_weighted_cfg_minus_target():
    # Stub UNet: eps(x, t | y) = a_y * x + b_y * t / 1000, so every term has a closed form.
    abar = sd_abar()
    a = {"empty": 0.3, "neg": -0.2, "cond": 0.9}
    b = {"empty": 0.1, "neg": 0.05, "cond": -0.4}
    eps = lambda y: (lambda x, t: a[y] * x + b[y] * t / 1000)
    x0 = torch.randn(2, 4, 8, 8, dtype=torch.float64)
    t = 612
    pts = dm.interval_points(x0, eps("empty"), abar, t, delta_t=80)
    grad = dm.ism_weight(abar[t]) * (dm.cfg(eps("neg")(pts.x_t, t), eps("cond")(pts.x_t, t), 7.5) - pts.eps_s)
    # Independent closed form of the same quantity.
    e_u = a["neg"] * pts.x_t + b["neg"] * t / 1000
    e_c = a["cond"] * pts.x_t + b["cond"] * t / 1000
    e_s = a["empty"] * pts.x_s + b["empty"] * pts.s / 1000
    w = math.sqrt((1 - float(abar[t])) / float(abar[t]))
    assert torch.allclose(grad, w * (e_u + 7.5 * (e_c - e_u) - e_s))


def test_scheduled_x0_scale_runs_from_l0_to_l1():
    abar = sd_abar()
    x_t = torch.randn(1, 4, 4, 4, dtype=torch.float64)
    e_u, e_c, e_s = (torch.randn(1, 4, 4, 4, dtype=torch.float64) for _ in range(3))

    def scale_used(t):
        # x0* is affine in the scale: recover it from x0* (paper eq. 4 solved for lambda).
        x0 = dm.scheduled_x0(x_t, e_u, e_c, e_s, abar[min(t, 999)], t, 1000, 1.0, 7.5)
        a = abar[min(t, 999)]
        delta_star = (x_t - a.sqrt() * x0) / (1 - a).sqrt()
        lam = ((delta_star - e_u) * (e_c - e_s)).sum() / ((e_c - e_s) ** 2).sum()
        return float(lam)

    assert scale_used(1000) == pytest.approx(1.0, abs=1e-9)
    assert scale_used(0) == pytest.approx(7.5, abs=1e-9)
    for t in (250, 500, 900):
        assert scale_used(t) == pytest.approx(1.0 + 6.5 * (1 - t / 1000), abs=1e-9)
    assert dm.cfg_scale_at(1000, 1000) == 1.0 and dm.cfg_scale_at(0, 1000) == 7.5


def test_scheduled_x0_recovers_x0_for_exact_predictions():
    # If all predictions equal the true noise, delta = 0 and x0* is the clean latent.
    abar = sd_abar()
    x0, n = torch.randn(2, 4, 4, 4, dtype=torch.float64), torch.randn(2, 4, 4, 4, dtype=torch.float64)
    x_t = abar[500].sqrt() * x0 + (1 - abar[500]).sqrt() * n
    assert torch.allclose(dm.scheduled_x0(x_t, n, n, n, abar[500], 500, 1000), x0)


def test_annealed_ranges():
    assert dm.annealed_range(0.0) == (700, 900)
    assert dm.annealed_range(0.5) == (300, 540)
    assert dm.annealed_range(1.0) == (100, 140)
    g = torch.Generator().manual_seed(0)
    ts = [dm.sample_timestep(0.5, generator=g) for _ in range(200)]
    assert min(ts) >= 300 and max(ts) <= 540 and len(set(ts)) > 50
    with pytest.raises(ValueError):
        dm.annealed_range(float("nan"))


def test_view_weights_interpolate_front_side_back():
    w = dm.view_weights([0.0, 45.0, 90.0, 135.0, 180.0, -90.0, -45.0, 270.0])
    expect = torch.tensor([[1, 0, 0], [0.5, 0.5, 0], [0, 1, 0], [0, 0.5, 0.5], [0, 0, 1],
                           [0, 1, 0], [0.5, 0.5, 0], [0, 1, 0]], dtype=torch.float64)
    assert torch.allclose(w, expect)
    assert torch.allclose(w.sum(1), torch.ones(8, dtype=torch.float64))


def test_v_prediction_conversion():
    abar = sd_abar()
    x0, n = torch.randn(3, 4, dtype=torch.float64), torch.randn(3, 4, dtype=torch.float64)
    a = abar[300]
    x_t = a.sqrt() * x0 + (1 - a).sqrt() * n
    v = a.sqrt() * n - (1 - a).sqrt() * x0  # the definition of v (Salimans & Ho 2022)
    assert torch.allclose(dm.v_to_eps(v, x_t, a), n)
