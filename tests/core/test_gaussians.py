"""The Gaussian renderer against closed forms, ray casts and gradcheck; density control.

Oracles: the closed-form projected 2D Gaussian (Jacobian by finite differences of
Camera.project, rotations by scipy), analytic ray-plane / ray-sphere depth, trimesh+embree
ray casts of meshes, torch.autograd.gradcheck.
"""
import math

import numpy as np
import pytest
import torch
import trimesh
from scipy.ndimage import binary_erosion
from scipy.spatial.transform import Rotation

from core.camera import Camera
from core.camera import test_views as sixteen_views
from core.gaussians import splatting
from core.gaussians import (SH_C0, GradientStats, Gaussians, densify_and_prune, fit_to_mesh,
                            from_mesh, prune, render, reset_opacity)


def _gaussians(means, scales, rotations, opacity, rgb, dtype=torch.float32):
    """Gaussians from plain values: scales (N,3) sigmas, rotations a scipy Rotation."""
    xyzw = rotations.as_quat()
    n = len(means)
    return Gaussians.from_numpy({
        "means": np.asarray(means), "log_scales": np.log(np.asarray(scales)),
        "quats": xyzw[:, [3, 0, 1, 2]],
        "opacity_logits": np.full(n, math.log(opacity / (1 - opacity))),
        "sh_dc": (np.broadcast_to(np.asarray(rgb, float), (n, 3)) - 0.5) / SH_C0}, dtype=dtype)


def _pixel_rays(cam):
    """World ray directions (H, W, 3) through pixel centres, scaled to unit camera depth."""
    k = cam.intrinsics()
    j, i = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
    d_cv = np.stack([(j - k[0, 2]) / k[0, 0], (i - k[1, 2]) / k[1, 1], np.ones_like(j)], -1)
    rot_cv = cam.view_matrix_cv()[:3, :3]  # world -> cv camera
    return d_cv @ rot_cv  # (rot_cv^T d)^T


# -- a single Gaussian ------------------------------------------------------------------------

def test_single_gaussian_matches_closed_form():
    cam = Camera.look_at([0.3, -4.0, 0.8], [0.05, 0.0, -0.02], [0, 0, 1], 0.5, 96, 80)
    rot = Rotation.from_euler("xyz", [[30, -20, 50]], degrees=True)
    scales = np.array([[0.12, 0.05, 0.08]])
    mean = np.array([[0.05, 0.02, -0.03]])
    opacity, rgb = 0.8, np.array([0.9, 0.3, 0.1])
    g = _gaussians(mean, scales, rot, opacity, rgb, dtype=torch.float64)
    out = render(g, cam, background=(0.0, 0.5, 1.0))

    # Closed form: mean by projection, cov = J W S W^T J^T + 0.3 I with J by finite differences.
    xy0, _ = cam.project(mean)
    eps = 1e-6
    jac = np.stack([(cam.project(mean + eps * e)[0] - cam.project(mean - eps * e)[0])[0] / (2 * eps)
                    for e in np.eye(3)], 1)  # (2, 3) d pixel / d world
    sigma3 = rot.as_matrix()[0] @ np.diag(scales[0] ** 2) @ rot.as_matrix()[0].T
    cov2 = jac @ sigma3 @ jac.T + 0.3 * np.eye(2)

    alpha = out["alpha"].numpy()
    j, i = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
    d = np.stack([j - xy0[0, 0], i - xy0[0, 1]], -1)
    closed = opacity * np.exp(-0.5 * np.einsum("hwi,ij,hwj->hw", d, np.linalg.inv(cov2), d))
    assert alpha.max() == pytest.approx(closed.max(), rel=0.01)

    # Image moments. The renderer drops alpha < 1/255, i.e. truncates the Gaussian at
    # Mahalanobis^2 = 2U, U = ln(255 o): the truncated second moment is cov * c(U).
    u = math.log(255 * opacity)
    c = (1 - (1 + u) * math.exp(-u)) / (1 - math.exp(-u))
    mass = alpha.sum()
    centre = np.einsum("hw,hwi->i", alpha, np.stack([j, i], -1)) / mass
    dc = np.stack([j, i], -1) - centre
    moments = np.einsum("hw,hwi,hwj->ij", alpha, dc, dc) / mass
    assert np.abs(centre - xy0[0]).max() < 0.01 * math.sqrt(cov2[0, 0])
    assert np.abs(moments - c * cov2).max() < 0.01 * np.abs(cov2).max()
    assert mass == pytest.approx(opacity * 2 * math.pi * math.sqrt(np.linalg.det(cov2))
                                 * (1 - math.exp(-u)), rel=0.01)
    # Colour over the background.
    bg = np.array([0.0, 0.5, 1.0])[:, None, None]
    assert np.allclose(out["rgb"].numpy(), rgb[:, None, None] * alpha + bg * (1 - alpha), atol=1e-9)
    # Depth: 'mean' mode gives the centre's camera depth wherever alpha > 0; 'surface' mode
    # the depth of the density maximum along each pixel's ray (exact for the 3D Gaussian:
    # t = d^T S^-1 (mu - o) / d^T S^-1 d with d scaled to unit camera depth).
    z = (cam.view_matrix_cv() @ np.append(mean[0], 1.0))[2]
    flat = render(g, cam, depth_mode="mean")["depth"].numpy()
    assert np.allclose(flat[alpha > 1e-3], z, rtol=1e-9)
    assert np.all(flat[alpha == 0] == 0) and np.all(out["depth"].numpy()[alpha == 0] == 0)
    rays = _pixel_rays(cam)
    prec = np.linalg.inv(sigma3)
    t = (rays @ prec @ (mean[0] - cam.eye)) / np.einsum("hwi,ij,hwj->hw", rays, prec, rays)
    sel = alpha > 0.05
    depth_extent = 3 * math.sqrt(cam.view_matrix_cv()[2, :3] @ sigma3 @ cam.view_matrix_cv()[2, :3])
    assert np.abs(out["depth"].numpy()[sel] - t[sel]).max() < 0.05 * depth_extent
    assert np.abs(t[sel] - z).max() > 0.3 * depth_extent  # the surface depth does vary


# -- depth of Gaussians on analytic surfaces ---------------------------------------------------

def _disc_rotations(normals):
    """Rotations (scipy) whose local z is each unit normal."""
    helper = np.where(np.abs(normals[:, 2:]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    x = np.cross(helper, normals)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    return Rotation.from_matrix(np.stack([x, np.cross(normals, x), normals], 2))


def _fibonacci_sphere(n, radius):
    k = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * k / n)
    theta = math.pi * (1 + 5 ** 0.5) * k
    unit = np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], 1)
    return radius * unit, unit


SIZE = 64


def _check_depth(g, hit_depth_fn, min_views=16):
    checked = 0
    for cam in sixteen_views(SIZE, SIZE):
        out = render(g, cam)
        alpha, depth = out["alpha"].numpy(), out["depth"].numpy()
        truth = hit_depth_fn(cam)  # NaN where the ray misses
        sel = (alpha > 0.5) & np.isfinite(truth)
        assert sel.sum() > 50
        rel = np.abs(depth[sel] - truth[sel]) / truth[sel]
        assert rel.max() < 0.01, f"view {checked}: depth off by {rel.max():.3%}"
        checked += 1
    assert checked >= min_views


def test_depth_of_gaussians_on_a_sphere():
    radius, n = 0.8, 4000
    pts, normals = _fibonacci_sphere(n, radius)
    sigma = 1.0 * math.sqrt(4 * math.pi * radius ** 2 / n)
    g = _gaussians(pts, np.tile([sigma, sigma, 0.05 * sigma], (n, 1)), _disc_rotations(normals),
                   0.95, [0.6, 0.6, 0.6])

    def sphere_depth(cam):
        d = _pixel_rays(cam)  # unit camera depth per ray: t is the camera depth
        o = cam.eye
        a = np.einsum("hwi,hwi->hw", d, d)
        b = 2 * d @ o
        c = o @ o - radius ** 2
        disc = b * b - 4 * a * c
        with np.errstate(invalid="ignore"):
            t = (-b - np.sqrt(disc)) / (2 * a)
        # Leave out the grazing rim (ray more than 66 deg off the normal), where one pixel
        # spans a large depth range and any splat's depth is a mixture.
        cos = np.abs(np.einsum("hwi,hwi->hw", (o + t[..., None] * d) / radius, d)) / np.sqrt(a)
        return np.where((disc > 0) & (cos > 0.4), t, np.nan)

    _check_depth(g, sphere_depth)


def test_depth_of_gaussians_on_a_plane():
    # A tilted square patch; its normal is chosen so that no test view sees it edge-on.
    normal = np.array([0.92, 0.38, 0.0])
    normal /= np.linalg.norm(normal)
    cos = [abs(normal @ (cam.eye / np.linalg.norm(cam.eye))) for cam in sixteen_views(8, 8)]
    assert min(cos) > 0.3
    t1 = np.cross(normal, [1.0, 0.0, 0.0])
    t1 /= np.linalg.norm(t1)
    t2 = np.cross(normal, t1)
    side, m = 2.0, 32  # discs of ~2 px sigma: well above the 0.3 px^2 dilation
    rng = np.random.default_rng(0)
    uv = (np.stack(np.meshgrid(np.arange(m), np.arange(m)), -1).reshape(-1, 2) + 0.5
          + rng.uniform(-0.3, 0.3, (m * m, 2))) / m * side - side / 2
    pts = uv[:, :1] * t1 + uv[:, 1:] * t2
    sigma = 1.0 * side / m
    g = _gaussians(pts, np.tile([sigma, sigma, 0.05 * sigma], (m * m, 1)),
                   _disc_rotations(np.tile(normal, (m * m, 1))), 0.95, [0.2, 0.4, 0.8])

    def plane_depth(cam):
        d = _pixel_rays(cam)
        t = -(cam.eye @ normal) / (d @ normal)
        hit = cam.eye + t[..., None] * d
        inside = (np.abs(hit @ t1) < side / 2 - 2 * sigma) & (np.abs(hit @ t2) < side / 2 - 2 * sigma)
        return np.where(inside & (t > 0), t, np.nan)

    _check_depth(g, plane_depth)


# -- Gaussians from meshes ---------------------------------------------------------------------

MESHES = {
    "icosphere": lambda: trimesh.creation.icosphere(subdivisions=3, radius=1.0),
    "box": lambda: trimesh.creation.box(extents=(1.4, 1.0, 1.2)),
    "torus": lambda: trimesh.creation.torus(major_radius=0.9, minor_radius=0.35),
}


def _raycast_depth(mesh, cam):
    d = _pixel_rays(cam).reshape(-1, 3)
    origins = np.tile(cam.eye, (len(d), 1))
    loc, ray, _ = mesh.ray.intersects_location(origins, d / np.linalg.norm(d, axis=1, keepdims=True),
                                               multiple_hits=False)
    depth = np.full(len(d), np.nan)
    depth[ray] = (loc - cam.eye) @ cam.forward
    return depth.reshape(cam.height, cam.width)


@pytest.mark.parametrize("name", sorted(MESHES))
def test_gaussians_from_mesh_match_raycast(name):
    mesh = MESHES[name]()
    g = from_mesh(mesh, n=4000, generator=torch.Generator().manual_seed(1))
    size = float(np.linalg.norm(mesh.extents))
    covered = []
    for cam in sixteen_views(SIZE, SIZE):
        out = render(g, cam)
        alpha, depth = out["alpha"].numpy(), out["depth"].numpy()
        truth = _raycast_depth(mesh, cam)
        hit = np.isfinite(truth)
        both = hit & (alpha > 0.5)
        assert np.median(np.abs(depth[both] - truth[both])) < 0.01 * size
        interior = binary_erosion(hit, iterations=2)
        covered.append((alpha[interior] > 0.95).mean())
        assert covered[-1] >= 0.99, f"{name}: only {covered[-1]:.2%} of the silhouette covered"


def test_from_mesh_colours_and_errors():
    mesh = trimesh.creation.box()
    mesh.visual.vertex_colors = np.tile([255, 0, 0, 255], (len(mesh.vertices), 1))
    g = from_mesh(mesh, n=200)
    assert torch.allclose(g.colors(), torch.tensor([1.0, 0.0, 0.0]).expand(200, 3), atol=1e-5)
    assert torch.allclose(from_mesh(trimesh.creation.box(), n=50).colors(),
                          torch.tensor([0.7, 0.7, 0.7]).expand(50, 3), atol=1e-5)
    # Same seed, same Gaussians; the disc normal is the face normal.
    a = from_mesh(mesh, n=300, generator=torch.Generator().manual_seed(3))
    b = from_mesh(mesh, n=300, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a.means, b.means)
    # On the unit box a point's face is its largest coordinate: the normal is that axis.
    normals = a.rotations()[:, :, 2].numpy()
    axis = np.abs(a.means.numpy()).argmax(1)
    assert np.allclose(np.abs(normals[np.arange(300), axis]), 1, atol=1e-4)
    with pytest.raises(ValueError, match="no faces"):
        from_mesh(trimesh.Trimesh(vertices=np.zeros((3, 3)), faces=np.zeros((0, 3), int)))
    with pytest.raises(ValueError, match="n must be positive"):
        from_mesh(mesh, n=0)


# -- gradients ---------------------------------------------------------------------------------

@pytest.mark.parametrize("cache", [True, False])
def test_gradcheck_all_parameters(monkeypatch, cache):
    if not cache:  # the backward pass that recomputes the forward blocks
        monkeypatch.setattr(splatting, "CACHE_ELEMENTS", 0)
    torch.manual_seed(0)
    n = 5
    cam = Camera.look_at([0.2, -3.0, 0.5], [0, 0, 0], [0, 0, 1], 0.6, 11, 9)
    params = [torch.randn(n, 3) * 0.3, torch.log(torch.rand(n, 3) * 0.2 + 0.1), torch.randn(n, 4),
              torch.randn(n) * 0.5 + 0.5, torch.randn(n, 3) * 0.5]
    params = [p.double().requires_grad_() for p in params]
    bg = torch.tensor([0.2, 0.5, 0.9], dtype=torch.float64)

    def fn(*p):
        out = render(Gaussians(*p), cam, background=bg)
        return out["rgb"], out["alpha"], out["depth"]

    assert render(Gaussians(*params), cam)["alpha"].max() > 0.5  # a non-trivial scene
    assert torch.autograd.gradcheck(fn, params, eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True)


def test_viewspace_gradient_is_the_pixel_mean_gradient():
    g = _gaussians([[0.0, 0.0, 0.0]], [[0.1, 0.1, 0.1]], Rotation.identity(1), 0.7, [0.5] * 3,
                   dtype=torch.float64).requires_grad_()
    cam = Camera.look_at([0, -3, 0], [0, 0, 0], [0, 0, 1], 0.6, 32, 32)
    weight = torch.linspace(0, 1, 32, dtype=torch.float64)[None, :]
    out = render(g, cam)
    (out["alpha"] * weight).sum().backward()  # more alpha to the right pays
    grad = out["viewspace_points"].grad
    assert grad[0, 0] > 0 and abs(grad[0, 1]) < 1e-6 * abs(grad[0, 0])
    assert out["radii"][0] > 0


# -- density control ---------------------------------------------------------------------------

def _scene(n=40, seed=0):
    gen = torch.Generator().manual_seed(seed)
    g = Gaussians(torch.randn(n, 3, generator=gen) * 0.4, torch.full((n, 3), math.log(0.05)),
                  torch.randn(n, 4, generator=gen), torch.full((n,), 2.0), torch.zeros(n, 3),
                  torch.zeros(n, 3, 3)).requires_grad_()
    opt = torch.optim.Adam([{"params": [p], "lr": 1e-3} for p in g.parameters()])
    return g, opt


def test_densify_clones_splits_prunes_and_keeps_adam_state():
    g, opt = _scene()
    cam = Camera.look_at([0, -3, 0], [0, 0, 0], [0, 0, 1], 0.6, 48, 48)
    stats = GradientStats.new(g.n)
    for _ in range(2):
        out = render(g, cam, background=0.0)
        opt.zero_grad()
        ((out["rgb"] - 1.0) ** 2).mean().backward()
        stats.update(out, cam)
        opt.step()
    n0 = g.n
    grad = stats.mean_grad()
    with torch.no_grad():  # make the roles explicit: big ones split, small ones clone
        g.log_scales[: n0 // 2] = math.log(0.2)
        g.opacity_logits[-3:] = -8.0
    threshold = float(grad[grad > 0].median())
    hot = grad >= threshold
    big = g.scales().amax(1) > 0.01 * 10.0
    old_means = g.means.detach().clone()
    old_state = opt.state[g.means]["exp_avg"].clone()
    counts = densify_and_prune(g, opt, stats, grad_threshold=threshold, extent=10.0,
                               generator=torch.Generator().manual_seed(0))
    low = torch.zeros(n0, dtype=torch.bool)
    low[-3:] = True
    assert counts["cloned"] == int((hot & ~big).sum()) > 0
    assert counts["split"] == int((hot & big).sum()) > 0
    survivors = ~(hot & big) & ~low
    expected = int(survivors.sum()) + int((hot & ~big & ~low).sum()) + 2 * counts["split"]
    assert g.n == counts["n"] == expected
    # Optimiser holds exactly g's tensors, with per-row state of the new length.
    held = [p for group in opt.param_groups for p in group["params"]]
    assert all(a is b for a, b in zip(held, g.parameters()))
    for p in g.parameters():
        assert p.is_leaf and p.requires_grad
        assert opt.state[p]["exp_avg"].shape == p.shape == opt.state[p]["exp_avg_sq"].shape
    # Surviving rows keep their values and Adam moments, in order, at the front.
    k = int(survivors.sum())
    assert torch.equal(g.means[:k].detach(), old_means[survivors])
    assert torch.equal(opt.state[g.means]["exp_avg"][:k], old_state[survivors])
    assert torch.all(opt.state[g.means]["exp_avg"][k:] == 0)
    # Split children are smaller than the parent by 1 / (0.8 * 2).
    assert torch.allclose(g.scales()[-1], torch.full((3,), 0.2 / 1.6))
    assert stats.grad_sum.shape == (g.n,) and torch.all(stats.count == 0)
    # Training goes on.
    out = render(g, cam, background=0.0)
    opt.zero_grad()
    out["rgb"].mean().backward()
    opt.step()


def test_prune_and_reset_opacity():
    g, opt = _scene(n=10)
    sum(p.sum() for p in g.parameters()).backward()
    opt.step()
    assert prune(g, opt, torch.arange(10) < 4) == 4
    assert g.n == 6 and opt.state[g.sh_rest]["exp_avg"].shape == (6, 3, 3)
    reset_opacity(g, opt, 0.01)
    assert torch.all(g.opacities() <= 0.01 + 1e-6)
    assert torch.all(opt.state[g.opacity_logits]["exp_avg_sq"] == 0)
    with pytest.raises(ValueError, match="mask"):
        prune(g, opt, torch.ones(3, dtype=torch.bool))


def _dense_reference(g, cam, bg):
    """Per-pixel front-to-back compositing over all Gaussians (numpy float64), the 3DGS
    rules written out directly: no tiles, no footprints, no culling by screen position."""
    z, xy, cov2d, slope = (t.detach().numpy() for t in splatting.project(g, cam))
    opacity = torch.sigmoid(g.opacity_logits).detach().numpy()
    colors = g.colors().detach().numpy()
    j, i = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
    trans = np.ones(j.shape)
    rgb, depth = np.zeros(j.shape + (3,)), np.zeros(j.shape)
    for k in np.argsort(z, kind="stable"):
        if z[k] <= splatting.NEAR_PLANE or opacity[k] < splatting.ALPHA_MIN:
            continue
        d = np.stack([j - xy[k, 0], i - xy[k, 1]], -1)
        q = np.einsum("hwi,ij,hwj->hw", d, np.linalg.inv(cov2d[k]), d)
        alpha = np.minimum(0.99, opacity[k] * np.exp(-0.5 * q))
        alpha[alpha < splatting.ALPHA_MIN] = 0.0
        alpha[trans * (1 - alpha) < splatting.T_MIN] = 0.0  # that pixel's list has ended
        trans_next = np.where(trans < splatting.T_MIN, trans, trans * (1 - alpha))
        w = np.where(trans < splatting.T_MIN, 0.0, trans * alpha)
        rgb += w[..., None] * colors[k]
        depth += w * (z[k] + d @ slope[k])
        trans = trans_next
    acc = 1 - trans
    return rgb + trans[..., None] * bg, acc, depth / np.maximum(acc, splatting.DEPTH_ALPHA_EPS)


def test_tiled_renderer_matches_dense_compositing():
    """Thin slanted ellipses (whose bounding boxes are mostly empty), opaque layers that end
    the lists early, Gaussians behind the camera and off screen."""
    rng = np.random.default_rng(3)
    n = 80
    means = rng.normal(0, 0.5, (n, 3))
    means[:3] = [[0, -3.5, 0], [0, -5, 0], [4, 0, 0]]  # behind the camera, off screen
    scales = np.stack([rng.uniform(0.2, 0.6, n), rng.uniform(0.004, 0.02, n),
                       rng.uniform(0.004, 0.05, n)], 1)
    opacity = rng.uniform(0.3, 0.999, n)
    g = _gaussians(means, scales, Rotation.random(n, random_state=4), 0.5, [0.5] * 3,
                   dtype=torch.float64)
    g.opacity_logits.data = torch.as_tensor(np.log(opacity / (1 - opacity)))
    g.sh_dc.data = torch.as_tensor((rng.uniform(0, 1, (n, 3)) - 0.5) / SH_C0)
    cam = Camera.look_at([0.3, -3.0, 0.6], [0, 0, 0], [0, 0, 1], 0.7, 61, 45)
    bg = np.array([0.1, 0.7, 0.3])
    out = render(g, cam, background=tuple(bg), sh=False)
    rgb, alpha, depth = _dense_reference(g, cam, bg)
    assert alpha.max() > 0.99 and (alpha > 0).mean() > 0.3  # thin, overlapping, opaque
    assert np.abs(out["alpha"].numpy() - alpha).max() < 1e-9
    assert np.abs(out["rgb"].permute(1, 2, 0).numpy() - rgb).max() < 1e-9
    assert np.abs(out["depth"].numpy() - depth).max() < 1e-7


def test_flatten_round_squashes_round_gaussians_onto_their_plane():
    """Isotropic Gaussians on a tilted plane become discs in that plane: covariance
    sigma^2 (I - n n^T) + (0.1 sigma)^2 n n^T in closed form; flat ones are untouched."""
    from core.gaussians.surface_gaussians import flatten_round

    rng = np.random.default_rng(0)
    normal = np.array([0.3, -0.2, 0.9])
    normal /= np.linalg.norm(normal)
    u = np.cross(normal, [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    uv = rng.uniform(-1, 1, (300, 2))
    means = uv[:, :1] * u + uv[:, 1:] * v
    sigma = rng.uniform(0.02, 0.05, 300)
    scales = np.repeat(sigma[:, None], 3, 1)
    scales[:100, 2] *= 0.05  # the first 100 are flat already (discs along their own z)
    g = _gaussians(means, scales, Rotation.random(300, random_state=1), 0.8, [0.5] * 3,
                   dtype=torch.float64)
    flat = flatten_round(g)
    cov = flat.covariances().numpy()
    nn = np.outer(normal, normal)
    expected = sigma[:, None, None] ** 2 * (np.eye(3) - nn) + (0.1 * sigma[:, None, None]) ** 2 * nn
    assert np.abs(cov[100:] - expected[100:]).max() < 1e-9
    assert np.allclose(cov[:100], g.covariances().numpy()[:100], atol=1e-15)
    assert torch.equal(flat.means, g.means) and torch.equal(flat.opacity_logits, g.opacity_logits)
    discs = g.subset(torch.arange(100))
    assert flatten_round(discs) is discs  # nothing round: the same splat, rendered once


def test_render_edge_cases():
    cam = Camera.look_at([0, -3, 0], [0, 0, 0], [0, 0, 1], 0.6, 16, 12)
    behind = _gaussians([[0.0, -5.0, 0.0]], [[0.1] * 3], Rotation.identity(1), 0.9, [0, 0, 0])
    out = render(behind, cam, background=(0.1, 0.2, 0.3))
    assert torch.all(out["alpha"] == 0) and torch.all(out["depth"] == 0)
    assert torch.allclose(out["rgb"][:, 0, 0], torch.tensor([0.1, 0.2, 0.3]))
    with pytest.raises(ValueError, match="background"):
        render(behind, cam, background=(1.0, 1.0))
    with pytest.raises(ValueError, match="shape"):
        Gaussians(torch.zeros(2, 3), torch.zeros(2, 3), torch.zeros(3, 4), torch.zeros(2),
                  torch.zeros(2, 3))


def test_fit_to_mesh_reduces_the_loss():
    from core.gaussians.mesh_gaussians import mesh_views
    mesh = trimesh.creation.box(extents=(1.2, 0.8, 1.0))
    mesh.visual.face_colors = np.tile([40, 160, 220, 255], (len(mesh.faces), 1))
    # The ray-cast target: silhouette and depth agree with the oracle ray cast above.
    cam = sixteen_views(32, 32)[9]
    rgb, alpha, depth = mesh_views(mesh, cam)
    truth = _raycast_depth(mesh, cam)
    assert np.array_equal(alpha > 0, np.isfinite(truth))
    assert np.allclose(depth[alpha > 0], truth[alpha > 0])
    assert np.allclose(rgb[:, alpha > 0], (np.array([40, 160, 220]) / 255.0)[:, None])
    # Start from badly coloured, too small Gaussians; a short fit must improve the match.
    g = from_mesh(mesh, n=600, colors=(0.5, 0.5, 0.5), cover=0.4)
    losses = fit_to_mesh(g, mesh, steps=30, size=32, lr=0.2)
    assert np.mean(losses[-5:]) < 0.6 * np.mean(losses[:5])


def test_sh_colours_match_scipy_real_harmonics():
    # 3DGS's basis is the real SH built from the Condon-Shortley complex ones without the
    # (-1)^m factor: sqrt2 Im Y_l^|m| (m < 0), Y_l^0, sqrt2 Re Y_l^m (m > 0), m = -l..l.
    from scipy.special import sph_harm_y
    from core.gaussians.splatting import sh_colors
    means = torch.tensor([[0.3, -0.2, 0.5], [-1.0, 0.4, -0.3]], dtype=torch.float64)
    eye = np.array([0.1, -3.0, 0.7])
    d = means.numpy() - eye
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    theta, phi = np.arccos(d[:, 2]), np.arctan2(d[:, 1], d[:, 0])
    k = 0
    for l in range(1, 4):
        for m in range(-l, l + 1):
            y = sph_harm_y(l, abs(m), theta, phi)
            real = np.sqrt(2) * (y.imag if m < 0 else y.real) if m else y.real
            rest = torch.zeros(2, 15, 3, dtype=torch.float64)
            rest[:, k, 1] = 0.2
            g = Gaussians(means, torch.zeros(2, 3, dtype=torch.float64),
                          torch.tensor([[1.0, 0, 0, 0]] * 2, dtype=torch.float64),
                          torch.zeros(2, dtype=torch.float64), torch.zeros(2, 3, dtype=torch.float64),
                          rest)
            assert np.allclose(sh_colors(g, eye)[:, 1].numpy(), 0.5 + 0.2 * real, atol=1e-12), (l, m)
            k += 1


def test_densify_prunes_by_screen_and_world_size():
    g, opt = _scene(n=12)
    stats = GradientStats.new(g.n)
    stats.max_radii[:3] = 50.0  # seen too large on screen
    with torch.no_grad():
        g.log_scales[3:5] = math.log(0.5)  # too large in the world
    counts = densify_and_prune(g, opt, stats, grad_threshold=1.0, max_screen_radius=20.0,
                               max_world_scale=0.3)
    assert counts == {"cloned": 0, "split": 0, "pruned": 5, "n": 7} and g.n == 7
    assert torch.all(g.scales() < 0.3)
