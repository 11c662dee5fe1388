"""Visibility against exact ray casting: the importance field, the depth rules, the split,
the training opacity and the ray-cast fast path.

The oracle is ``core.guidance.point_visibility`` (embree rays from the eye to each sample).
Agreement figures of both rules are printed (run with -s) for the README.
"""
import functools
import json
import math
from contextlib import contextmanager

import numpy as np
import pytest
import torch

from core.camera import test_views as make_test_views
from core.guidance.raycast import caster_for, point_visibility, raycast
from core.training.metrics import visibility_agreement
from core.vector.paths import VectorArt
from core.visibility import (DEFAULT_TOLERANCE, ImportanceField, RayOccluder, VisibilityEvaluator,
                             VisibilityResult,
                             curve_visibility,
                             positional_encoding, sample_parameters, training_opacity)

from visibility_scenes import arc_strokes, sphere, surface_strokes, suzanne

K = 32


@pytest.fixture(scope="module")
def views():
    return make_test_views(256, 256)


@pytest.fixture(scope="module")
def sphere_mesh():
    return sphere()


@pytest.fixture(scope="module")
def suzanne_mesh(tmp_path_factory):
    return suzanne(tmp_path_factory.mktemp("suzanne"))


@contextmanager
def one_thread():
    """Tiny torch ops on a loaded 2-core machine run ~10x faster without a thread pool."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


def cached_depth(render_fn):
    """A depth_fn that renders each camera once (keyed by its rounded pose and size)."""
    cache = {}

    def depth(camera):
        key = (np.round(camera.c2w, 9).tobytes(), camera.width, camera.height, camera.fov)
        if key not in cache:
            cache[key] = render_fn(camera)
        return cache[key]
    return depth


def mesh_depth(mesh):
    caster = caster_for(mesh)

    def render(camera):
        hits = raycast(caster, camera)
        return hits.depth, hits.mask.astype(np.float64)
    return cached_depth(render)


def gaussian_depth(mesh, n=10000):
    from core.gaussians import from_mesh, render as splat

    gaussians = from_mesh(mesh, n=n, generator=torch.Generator().manual_seed(0))

    def render(camera):
        with one_thread(), torch.no_grad():
            out = splat(gaussians, camera)
        return out["depth"].double().numpy(), out["alpha"].double().numpy()
    return cached_depth(render)


def agreement(art, mesh, views, depth_fn=None, occluder=None, rule="default"):
    """Mean per-sample and per-curve agreement with the oracle over the views, of the depth
    rule alone (no run merging: ``test_dash_free`` scores that)."""
    ev = VisibilityEvaluator(art, depth_fn=depth_fn, occluder=occluder, rule=rule, k=K, min_piece=0.0)
    caster = caster_for(mesh)
    s, c = [], []
    for cam in views:
        res = ev(cam)
        truth = point_visibility(caster, ev.samples, cam.eye).reshape(art.n_paths, K)
        a = visibility_agreement(res, truth)
        s.append(a["sample"])
        c.append(a["curve"])
    return float(np.mean(s)), float(np.mean(c))


def report(label, **numbers):
    print("VISIBILITY", json.dumps({"case": label, **{k: round(v, 4) for k, v in numbers.items()}}))


# -- encoding and field ------------------------------------------------------------------------

def test_positional_encoding_matches_definition():
    x = torch.tensor([[0.3, -1.2, 2.0]])
    enc = positional_encoding(x, 6)
    assert enc.shape == (1, 39)
    assert torch.equal(enc[:, :3], x)
    for i in range(6):
        assert torch.allclose(enc[:, 3 + 6 * i: 6 + 6 * i], torch.sin(x * 2 ** i))
        assert torch.allclose(enc[:, 6 + 6 * i: 9 + 6 * i], torch.cos(x * 2 ** i))
    with pytest.raises(ValueError):
        positional_encoding(x, -1)


def test_field_starts_high_and_is_deterministic():
    a, b = ImportanceField(seed=3), ImportanceField(seed=3)
    pts = torch.randn(50, 3)
    eye = torch.tensor([3.5, 0.0, 0.0])
    fa = a(pts, eye)
    assert torch.equal(fa, b(pts, eye))
    assert fa.min() > 0.85 and fa.max() < 0.95  # init_importance 0.9: every curve drawn
    # LayerNorm, not BatchNorm: a point scores the same alone or in a batch, train or eval.
    assert torch.allclose(a(pts[:1], eye), fa[:1], atol=1e-6)
    a.eval()
    assert torch.allclose(a(pts, eye), fa, atol=1e-6)


@one_thread()
def test_field_tells_apart_views_at_the_same_distance():
    """Two eyes at the same distance from every point see different importance once fitted:
    the direction input does what the authors' depth-only input cannot."""
    field = ImportanceField(seed=0)
    pts = torch.zeros(1, 3) + torch.randn(64, 3) * 0.05
    front, back = torch.tensor([0.0, -3.5, 0.0]), torch.tensor([0.0, 3.5, 0.0])
    # Same distance from the origin, and for these near-origin points nearly the same depth.
    assert abs(front.norm() - back.norm()) < 1e-9
    opt = torch.optim.Adam(field.parameters(), lr=2e-2)
    for _ in range(60):
        loss = (field(pts, front) - 0.95).pow(2).mean() + (field(pts, back) - 0.1).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        assert field(pts, front).mean() > 0.85
        assert field(pts, back).mean() < 0.2


def test_field_round_trips_through_config_and_state():
    field = ImportanceField(view_freqs=3, hidden=(32, 16), init_importance=0.8, seed=5)
    with torch.no_grad():
        field.head[-1].bias += 0.3  # a trained-looking change
    stored = json.loads(json.dumps(field.to_dict()["config"]))
    again = ImportanceField.from_dict({"config": stored, "state": field.to_dict()["state"]})
    pts, eye = torch.randn(10, 3), torch.tensor([1.0, 2.0, 3.0])
    assert torch.equal(again(pts, eye), field(pts, eye))
    with pytest.raises(ValueError):
        ImportanceField.from_dict({"state": {}})
    with pytest.raises(ValueError):
        ImportanceField(init_importance=1.0)


# -- training opacity --------------------------------------------------------------------------

def _small_art(n=6, seed=0):
    return arc_strokes(n, np.random.default_rng(seed))


def test_training_opacity_uses_importance_in_d_and_one_elsewhere(views):
    art = _small_art()
    field = ImportanceField(seed=1, init_importance=0.75)  # straddles tau: some curves in D
    cams = views[:3]
    op = training_opacity(art, cams, field, tau_alpha=0.75, k=K)
    with torch.no_grad():
        imp = torch.stack([field(art.sample(K), torch.as_tensor(c.eye)).mean(-1) for c in cams])
    in_d = imp < 0.75
    assert op.shape == (3, art.n_paths)
    assert 0 < int(in_d.sum()) < in_d.numel()
    assert torch.allclose(op[in_d], imp[in_d].to(op.dtype), atol=1e-6)
    assert torch.all(op[~in_d] == 1.0)


def test_training_opacity_gradient_reaches_the_field(views):
    """Autograd matches central differences in the output bias (curves in D: exact), the
    straight-through path gives important curves a gradient too, and the points get none."""
    art = _small_art()
    art.points.requires_grad_(True)
    field = ImportanceField(seed=2, init_importance=0.4).double()  # all in D
    weights = torch.linspace(-1.0, 1.0, art.n_paths, dtype=torch.float64)
    bias = field.head[-1].bias

    def loss():
        return (training_opacity(art, views[:2], field, k=8) * weights).sum()

    value = loss()
    value.backward()
    assert art.points.grad is None  # samples enter the field detached
    eps = 1e-6
    with torch.no_grad():
        bias += eps
        up = loss()
        bias -= 2 * eps
        down = loss()
        bias += eps
    assert bias.grad.item() == pytest.approx(((up - down) / (2 * eps)).item(), rel=1e-5)
    high = ImportanceField(seed=2, init_importance=0.9)  # every curve important
    (training_opacity(art, views[:2], high, k=8) * weights.float()).sum().backward()
    assert high.head[-1].bias.grad.abs().item() > 0
    off = ImportanceField(seed=2, init_importance=0.9)
    op = training_opacity(art, views[:2], off, k=8, straight_through=False)
    assert torch.all(op == 1.0)
    grad = torch.autograd.grad(op.sum(), off.head[-1].bias, allow_unused=True)[0]
    assert grad is None or grad.abs().item() == 0  # without it, important curves learn nothing


# -- the depth rules against ray casting -------------------------------------------------------

@pytest.mark.parametrize("float_max", [0.0, 0.04])
@pytest.mark.parametrize("scene", ["sphere", "suzanne"])
def test_default_rule_matches_ray_casting_with_mesh_depth(request, views, scene, float_max):
    """Arcs on the sphere, surface walks on Suzanne; floating up to ``float_max``."""
    mesh = request.getfixturevalue(f"{scene}_mesh")
    if scene == "sphere":
        art = arc_strokes(120, np.random.default_rng(10), float_max=float_max)
    else:
        art = surface_strokes(mesh, 120, np.random.default_rng(11), float_max=float_max)
    depth = mesh_depth(mesh)
    s, c = agreement(art, mesh, views, depth)
    s_paper, c_paper = agreement(art, mesh, views, depth, rule="antipodal")
    report(f"{scene} mesh-depth float<={float_max}", default_sample=s, default_curve=c,
           antipodal_sample=s_paper, antipodal_curve=c_paper)
    assert s >= 0.95 and c >= 0.90
    assert s > s_paper


def test_default_rule_hides_strokes_sunk_beneath_the_surface(sphere_mesh, views):
    """Trained strokes settle a hair under the surface; exact ray casting hides them from
    every view, and so must the default rule with exact depth. A 2% tolerance (the earlier
    preset) called the front-facing ones visible."""
    art = arc_strokes(80, np.random.default_rng(15), float_max=0.0)
    sink = torch.as_tensor(np.random.default_rng(16).uniform(0.008, 0.02, (art.n_paths, 1, 1)))
    art = VectorArt(art.points * (1.0 - sink).to(art.points.dtype))
    depth = mesh_depth(sphere_mesh)
    s, c = agreement(art, sphere_mesh, views, depth)
    loose = dict(DEFAULT_TOLERANCE["exact"], abs=0.02, plane=0.0)
    ev = VisibilityEvaluator(art, depth_fn=depth, k=K, tolerance=loose)
    caster = caster_for(sphere_mesh)
    s_loose = float(np.mean([visibility_agreement(ev(cam), point_visibility(caster, ev.samples, cam.eye)
                                                  .reshape(art.n_paths, K))["sample"] for cam in views]))
    report("sphere sunk 0.8-2%", default_sample=s, default_curve=c, loose_sample=s_loose)
    assert s >= 0.95 and c >= 0.90
    assert s_loose <= s - 0.1


@pytest.fixture(scope="module")
def sphere_splat_depth(sphere_mesh):
    return gaussian_depth(sphere_mesh, n=5000)


@pytest.fixture(scope="module")
def suzanne_splat_depth(suzanne_mesh):
    return gaussian_depth(suzanne_mesh)


@pytest.mark.slow
def test_default_rule_with_gaussian_depth_of_a_sphere(sphere_mesh, views, sphere_splat_depth):
    """Depth rendered from Gaussians made from the mesh (fuzzy: mean depths of discs,
    coverage overshooting the silhouette), strokes floating up to 2% of the size."""
    art = arc_strokes(100, np.random.default_rng(20), float_max=0.04)
    s, c = agreement(art, sphere_mesh, views, sphere_splat_depth)
    s_paper, c_paper = agreement(art, sphere_mesh, views, sphere_splat_depth, rule="antipodal")
    report("sphere gaussian-depth float<=0.04", default_sample=s, default_curve=c,
           antipodal_sample=s_paper, antipodal_curve=c_paper)
    assert s >= 0.95 and c >= 0.90


@pytest.mark.slow
def test_default_rule_with_gaussian_depth_of_suzanne(suzanne_mesh, views, suzanne_splat_depth):
    art = surface_strokes(suzanne_mesh, 100, np.random.default_rng(21), float_max=0.04)
    s, c = agreement(art, suzanne_mesh, views, suzanne_splat_depth)
    s_paper, c_paper = agreement(art, suzanne_mesh, views, suzanne_splat_depth, rule="antipodal")
    report("suzanne gaussian-depth float<=0.04", default_sample=s, default_curve=c,
           antipodal_sample=s_paper, antipodal_curve=c_paper)
    assert s >= 0.95 and c >= 0.90


@pytest.mark.parametrize("flatness,lowest_opacity", [(0.05, None), (1.0, None), (1.0, 0.05)])
def test_ray_occluder_of_gaussians_matches_ray_casting(suzanne_mesh, views, flatness, lowest_opacity):
    """Flat discs; round Gaussians (whose proxies are flattened onto the surface their
    neighbours span: as round ellipsoids they agreed on 0.91 of samples); and round ones of
    opacities spread over [0.05, 0.99] (proxies sized by where each alone reaches alpha 0.5
    left gaps: 0.87)."""
    from core.gaussians import from_mesh

    gaussians = from_mesh(suzanne_mesh, n=20000, generator=torch.Generator().manual_seed(0),
                          flatness=flatness)
    if lowest_opacity is not None:
        o = torch.empty(gaussians.n).uniform_(lowest_opacity, 0.99, generator=torch.Generator().manual_seed(2))
        gaussians.opacity_logits.data = torch.log(o / (1 - o))
    occluder = RayOccluder.from_gaussians(gaussians)
    art = surface_strokes(suzanne_mesh, 60, np.random.default_rng(22), float_max=0.04)
    s, c = agreement(art, suzanne_mesh, views, occluder=occluder)
    report(f"suzanne ray-occluder(gaussian proxy, flatness {flatness}, lowest opacity {lowest_opacity})",
           sample=s, curve=c)
    assert s >= 0.95 and c >= 0.90
    with pytest.raises(ValueError, match="opacity"):
        RayOccluder.from_gaussians(gaussians.to_numpy() | {"opacity_logits": np.full(gaussians.n, -5.0)})


@pytest.mark.slow
def test_splat_guidance_depth_of_round_gaussians(suzanne_mesh, views):
    """Round Gaussians blur every occluding edge outwards; SplatGuidance reads depth and
    coverage from the splat with them flattened onto the surface (0.918 of samples as they
    were)."""
    from core.gaussians import from_mesh
    from core.guidance.splat import SplatGuidance

    guidance = SplatGuidance(from_mesh(suzanne_mesh, n=10000, generator=torch.Generator().manual_seed(0),
                                       flatness=1.0))
    mesh = suzanne_mesh.copy()
    mesh.apply_transform(np.linalg.inv(guidance.transform))  # the guidance's normalised frame
    art = surface_strokes(mesh, 100, np.random.default_rng(21), float_max=0.04)
    depth = cached_depth(lambda cam: tuple(t.double().numpy() for t in guidance.depth(cam)))
    s, c = agreement(art, mesh, views, depth)
    report("suzanne round-gaussian splat depth float<=0.04", default_sample=s, default_curve=c)
    assert s >= 0.95 and c >= 0.95


def test_ray_occluder_of_the_mesh_is_exact(suzanne_mesh, views):
    art = surface_strokes(suzanne_mesh, 60, np.random.default_rng(12), float_max=0.04)
    s, c = agreement(art, suzanne_mesh, views, occluder=RayOccluder(suzanne_mesh))
    report("suzanne ray-occluder(mesh)", sample=s, curve=c)
    assert s >= 0.995 and c >= 0.98


# -- the per-segment split ---------------------------------------------------------------------

def test_split_lowers_the_error_on_curves_across_the_silhouette(sphere_mesh, views):
    """Long arcs centred on the silhouette circle of view 0: all-or-nothing verdicts get
    about half of each wrong, the per-sample (split) verdicts nearly none."""
    cam = views[0]
    rng = np.random.default_rng(13)
    # Points on the silhouette circle seen from the eye (x = 1/3.5 plane for eye at +x 3.5).
    eye = cam.eye / np.linalg.norm(cam.eye)
    cos_t = 1.0 / np.linalg.norm(cam.eye)
    u = np.cross(eye, [0, 0, 1.0])
    u /= np.linalg.norm(u)
    v = np.cross(eye, u)
    ang = rng.uniform(0, 2 * np.pi, 40)
    centres = cos_t * eye + math.sqrt(1 - cos_t ** 2) * (np.cos(ang)[:, None] * u + np.sin(ang)[:, None] * v)
    art = arc_strokes(40, rng, float_max=0.0, degrees=(80, 100), centres=centres)
    res = curve_visibility(art, cam, depth_fn=mesh_depth(sphere_mesh), k=K)
    truth = point_visibility(sphere_mesh, art.sample(K).double().numpy().reshape(-1, 3), cam.eye).reshape(-1, K)
    m = res.in_frame
    mixed = (truth & m).any(1) & (~truth & m).any(1)
    assert mixed.sum() >= 20  # the scene does what it says: most arcs cross the silhouette
    whole = np.repeat(res.visible[:, None], K, 1)
    err_whole = (whole != truth)[m & mixed[:, None]].mean()
    err_split = (res.smoothed(2) != truth)[m & mixed[:, None]].mean()
    report("split on silhouette arcs", all_or_nothing_error=float(err_whole), split_error=float(err_split))
    assert err_split < 0.5 * err_whole


def test_intervals_cut_halfway_between_samples():
    t, f = True, False
    shape = dict(importance=np.zeros(2), important=np.zeros(2, bool), front_fraction=np.zeros(2),
                 visible=np.zeros(2, bool))
    rows = np.array([[t, t, f, f, f], [f, t, t, t, f]])
    open_res = VisibilityResult(sample_front=rows, in_frame=np.ones_like(rows), sample_visible=rows,
                                n_segments=1, closed=False, **shape)
    u = sample_parameters(5, 1, False)  # 0, .25, .5, .75, 1
    assert open_res.intervals() == [[(0.0, 0.375, True), (0.375, 1.0, False)],
                                    [(0.0, 0.125, False), (0.125, 0.875, True), (0.875, 1.0, False)]]
    assert np.allclose(u, [0, 0.25, 0.5, 0.75, 1.0])
    closed_res = VisibilityResult(sample_front=rows, in_frame=np.ones_like(rows), sample_visible=rows,
                                  n_segments=4, closed=True, **shape)
    # Samples at u = 0, .8, 1.6, 2.4, 3.2; sample 0 also owns (3.6, 4].
    got = closed_res.intervals()
    assert got[0] == [(0.0, pytest.approx(1.2), True), (pytest.approx(1.2), pytest.approx(3.6), False),
                      (pytest.approx(3.6), 4.0, True)]
    assert got[1] == [(0.0, pytest.approx(0.4), False), (pytest.approx(0.4), pytest.approx(2.8), True),
                      (pytest.approx(2.8), 4.0, False)]
    # A one-sample flicker disappears with min_run=2; a closed loop's runs join across the seam.
    flick = np.array([[t, t, f, t, t, t]])
    res = VisibilityResult(sample_front=flick, in_frame=np.ones_like(flick), sample_visible=flick,
                           n_segments=1, closed=False, importance=np.zeros(1), important=np.zeros(1, bool),
                           front_fraction=np.zeros(1), visible=np.zeros(1, bool))
    assert res.smoothed(2).all()
    assert res.intervals(min_run=2) == [[(0.0, 1.0, True)]]


# -- importance + votes --------------------------------------------------------------------------

def test_important_curves_stay_visible_and_others_vote(sphere_mesh, views):
    art = arc_strokes(30, np.random.default_rng(14), float_max=0.02)
    unmerged = functools.partial(curve_visibility, min_piece=0.0)  # the rule's own verdicts
    field = ImportanceField(seed=0, init_importance=0.9)
    depth = mesh_depth(sphere_mesh)
    # The paper's semantics (importance overrides the depth test without bound).
    skip = dict(DEFAULT_TOLERANCE["exact"], override=math.inf)
    with_field = unmerged(art, views[0], field=field, depth_fn=depth, tau_alpha=0.75, tolerance=skip)
    assert with_field.visible.all() and with_field.sample_visible.all()
    # The field runs only for curves with a hidden sample (it cannot change the others):
    # there it equals the field's mean over the curve's samples, elsewhere it is NaN.
    needed = ~with_field.sample_front.all(1)
    assert 0 < needed.sum() < art.n_paths
    assert with_field.important[needed].all() and np.isnan(with_field.importance[~needed]).all()
    with torch.no_grad():
        full = field(art.sample(K).reshape(-1, 3), views[0].eye).reshape(art.n_paths, K).mean(1)
    assert np.allclose(with_field.importance[needed], full.numpy()[needed], rtol=1e-5)
    no_field = unmerged(art, views[0], depth_fn=depth)
    assert not no_field.important.any() and np.all(no_field.importance == 0)
    assert 0 < no_field.visible.sum() < art.n_paths
    assert np.array_equal(with_field.sample_front, no_field.sample_front)
    # With exact depth the default is authoritative: important curves show only what the
    # mesh does not hide, samples within the override distance behind it aside.
    exact = unmerged(art, views[0], field=field, depth_fn=depth, tau_alpha=0.75)
    assert np.isnan(exact.importance).all()  # nothing to revive: the field is not run
    assert np.array_equal(exact.sample_visible, no_field.sample_front)
    assert np.array_equal(exact.visible, no_field.visible)
    near = dict(DEFAULT_TOLERANCE["exact"], override=0.5)
    partial = unmerged(art, views[0], field=field, depth_fn=depth, tau_alpha=0.75, tolerance=near)
    assert (partial.sample_visible >= exact.sample_visible).all()
    assert exact.sample_visible.sum() < partial.sample_visible.sum() < partial.sample_visible.size
    strict = unmerged(art, views[0], depth_fn=depth, vote_fraction=1.0)
    assert np.array_equal(strict.visible, no_field.front_fraction >= 1.0)


def test_bad_input_is_refused(sphere_mesh, views):
    art = arc_strokes(3, np.random.default_rng(0))
    depth = mesh_depth(sphere_mesh)
    with pytest.raises(ValueError, match="rule"):
        curve_visibility(art, views[0], depth_fn=depth, rule="nope")
    with pytest.raises(ValueError, match="exactly one"):
        curve_visibility(art, views[0])
    with pytest.raises(ValueError, match="antipodal"):
        curve_visibility(art, views[0], occluder=RayOccluder(sphere_mesh), rule="antipodal")
    with pytest.raises(ValueError, match="shape"):
        curve_visibility(art, views[0], depth_fn=lambda c: (np.zeros((4, 4)), np.zeros((5, 5))))
    with pytest.raises(ValueError, match="NaN"):
        curve_visibility(art, views[0], depth_fn=lambda c: (np.full((4, 4), np.nan), np.zeros((4, 4))))
    with pytest.raises(ValueError, match="vote_fraction"):
        curve_visibility(art, views[0], depth_fn=depth, vote_fraction=1.5)
