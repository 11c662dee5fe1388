"""A splat's colour regions as a person sees them (shading and sprinkles are no parts), their
boundaries as 3D lines, and sketch strokes that start on them (issue 21: a donut's icing
edge). Oracles: the plane that splits the sphere's colours (closed form), pixel paths drawn
by hand, a plane's depth map, a circle seen from views round it, a torus iced on top (its
icing's edge a circle)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import ndimage
from scipy.spatial import cKDTree

from core.camera import Camera, orbit_camera
from core.gaussians import SH_C0, Gaussians, matrix_to_quat
from core.guidance import SplatGuidance
from core.guidance.chains import lift_chain, pixel_chains, settle_on_views
from core.guidance.features import fit_strokes, line_pieces
from core.training.initial import _initial, initial_art
from core.vector.paths import VectorArt
from core.training.config import GenerateConfig, ScheduleConfig, SketchConfig
from test_guidance import ink_near, sphere_gaussians
from test_splat_regions import CENTRE, coloured

torch.set_num_threads(2)
TAN, PINK, BLUE = np.array([0.80, 0.68, 0.48]), np.array([0.90, 0.55, 0.75]), np.array([0.20, 0.30, 0.85])
VIEWS = [orbit_camera(3.5, azimuth, polar, 0.55, 128, 128) for azimuth in (0.0, 120.0, 240.0) for polar in (80.0, 100.0)]


def _donut_like_sphere(n=20000, seed=0):
    """A sphere split by the plane z = CENTRE_z: below it tan dough shaded from 0.55 to 1.0
    of its colour by height, above it pink icing with blue sprinkles on 8% of the Gaussians
    in one hemisphere of it and 35% in the other (their density changes along x = CENTRE_x)."""
    g = sphere_gaussians(n)
    means = g.means.double().numpy()
    rng = np.random.default_rng(seed)
    below = means[:, 2] < CENTRE[2]
    height = (means[:, 2] - means[:, 2].min()) / np.ptp(means[:, 2])
    rgb = np.where(below[:, None], TAN * (0.55 + 0.45 * height)[:, None] / 0.8, PINK)
    dense = means[:, 0] > CENTRE[0]
    sprinkle = ~below & (rng.random(n) < np.where(dense, 0.35, 0.08))
    rgb[sprinkle] = BLUE
    return coloured(g, rgb.clip(0.0, 1.0))


@pytest.fixture(scope="module")
def donut_like():
    return SplatGuidance(_donut_like_sphere())


def _edge_circle(g: SplatGuidance, camera: Camera):
    """The icing edge (the splitting plane's circle on the sphere), normalised, and which of
    its points face ``camera`` (the dot of normal and view direction > 0.5: away from the
    limb). Even there the nearer of two overlapping discs covers the farther one, so the
    rendered colours meet up to a disc's radius (~1.7 px here) off the plane (3.5 px at most measured)."""
    t = np.linalg.inv(g.transform)
    angle = np.linspace(0.0, 2.0 * np.pi, 180, endpoint=False)
    normal = np.stack([np.cos(angle), np.sin(angle), np.zeros_like(angle)], 1)
    circle = (CENTRE + 0.8 * normal) @ t[:3, :3].T + t[:3, 3]
    to_eye = camera.eye - circle
    facing = np.einsum("nk,nk->n", normal, to_eye / np.linalg.norm(to_eye, axis=1, keepdims=True)) > 0.5
    return circle, facing


def test_shading_and_sprinkle_density_are_no_region_boundaries(donut_like):
    for camera in VIEWS:
        circle, facing = _edge_circle(donut_like, camera)
        detail = donut_like.buffers(camera).detail
        xy = camera.project(circle)[0]
        assert facing.sum() > 20 and ink_near(detail.astype(float), xy[facing], 4.0).mean() >= 0.95  # drawn
        ys, xs = np.nonzero(detail)
        off = np.linalg.norm(np.stack([xs + 0.5, ys + 0.5], 1)[:, None] - xy[None], axis=-1).min(1)
        assert (off <= 4.0).mean() >= 0.95  # and nothing else: not the shading, not the sprinkles


def test_the_region_boundaries_become_3d_lines_on_the_icing_edge(donut_like):
    lines = donut_like.feature_lines(VIEWS)
    points = np.concatenate([p for p, _ in lines])
    centre = np.linalg.inv(donut_like.transform) @ np.r_[CENTRE, 1.0]
    radius = 0.8 / donut_like.transform[0, 0]
    # On the sphere and on the splitting plane, within a few pixels of the 128 px views.
    assert np.abs(np.linalg.norm(points - centre[:3], axis=1) - radius).max() < 0.08
    assert np.abs(points[:, 2] - centre[2]).max() < 0.08
    around = np.arctan2(points[:, 1] - centre[1], points[:, 0] - centre[0])
    assert len(np.unique(np.floor((around + np.pi) / (np.pi / 8)))) == 16  # all the way round
    # Views that see the same edge add no second copy of it.
    length = sum(np.linalg.norm(np.diff(p, axis=0), axis=1).sum() for p, _ in lines)
    assert length < 1.5 * 2 * np.pi * radius


def test_sketch_strokes_start_on_the_icing_edge(donut_like):
    cfg = GenerateConfig(style="sketch", n_paths=8, schedule=ScheduleConfig(steps=1, resolution=96),
                         sketch=SketchConfig(segments=2))
    art = initial_art(cfg, donut_like)
    samples = art.sample(16).double().numpy()
    centre = np.linalg.inv(donut_like.transform) @ np.r_[CENTRE, 1.0]
    on_edge = np.abs(samples[..., 2] - centre[2]).max(1) < 0.08
    assert on_edge.sum() >= 4


def test_pixel_chains_follow_a_drawn_line_in_order():
    lines = np.zeros((40, 40), dtype=bool)
    path = [(5, c) for c in range(5, 30)] + [(r, 29) for r in range(6, 25)]  # an L, walked end to end
    for r, c in path:
        lines[r, c] = True
    lines[20, 5] = True  # a speck
    [chain] = pixel_chains(lines, 3)
    assert len(chain) == len(path) - 1                  # the corner's diagonal step saves one pixel
    assert {tuple(chain[0]), tuple(chain[-1])} == {path[0], path[-1]}
    assert np.abs(np.diff(chain, axis=0)).max() == 1    # neighbours follow neighbours


def test_a_chain_lifts_onto_the_plane_its_depth_shows_and_splits_at_a_jump():
    camera = Camera.look_at((0.0, 0.0, 3.5), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 0.55, 64, 64)
    depth = np.full((64, 64), 3.5)
    depth[:, 40:] = 2.5                                  # a nearer plane on the right
    chain = np.stack([np.full(50, 30), np.arange(5, 55)], 1)
    runs = lift_chain(chain, depth, camera, jump=0.2, smooth=0.0)
    assert len(runs) == 2
    assert np.allclose(runs[0][:, 2], 0.0, atol=1e-9) and np.allclose(runs[1][:, 2], 1.0, atol=1e-9)
    xy, z = camera.project(runs[0])
    assert np.allclose(xy, chain[:len(runs[0]), ::-1] + 0.5, atol=1e-6)


def _line_view(camera: Camera, points: np.ndarray):
    """``settle_on_views``' view of a 3D line drawn by ``points`` (dense): its 1-px line's
    distance map, no depth limit, all of the image on the object."""
    xy = camera.project(points)[0]
    lines = np.zeros((camera.height, camera.width), dtype=bool)
    lines[np.floor(xy[:, 1]).astype(int), np.floor(xy[:, 0]).astype(int)] = True
    return camera, ndimage.distance_transform_edt(~lines), np.full(lines.shape, np.inf), np.ones(lines.shape, bool)


@pytest.mark.parametrize("bias", [0.04, -0.03])
def test_a_chain_lifted_off_its_line_settles_back_onto_it_along_its_rays(bias):
    # The near arc of a circle seen from above, lifted too deep (or too shallow) along the
    # rays of the view that found it, as a splat's blended depth lifts an edge.
    angle = np.radians(np.linspace(-80.0, 80.0, 300))
    circle = np.stack([0.7 * np.cos(angle), 0.7 * np.sin(angle), np.full_like(angle, 0.3)], 1)
    cameras = [orbit_camera(3.5, azimuth, 60.0, 0.55, 128, 128) for azimuth in range(0, 360, 45)]
    finder = cameras[0]
    ray = (circle - finder.eye) / np.linalg.norm(circle - finder.eye, axis=1, keepdims=True)
    settled = settle_on_views(circle + bias * ray, finder.eye, [_line_view(c, circle) for c in cameras], 0.05)
    assert np.linalg.norm(settled - circle, axis=1).max() < 0.004  # a quarter of a pixel, from 0.04
    assert np.allclose(finder.project(settled)[0], finder.project(circle)[0], atol=1e-6)  # still on its ray


def test_a_colour_band_under_the_outline_keeps_its_boundary():
    # A pink cap seen from 15 degrees below the sphere's equator: a band between its
    # boundary and the outline, thinner than twice the region window (a donut's icing from
    # below). The outline does not wear it away as a band between two colours would be.
    g0 = sphere_gaussians(20000)
    height = 0.25
    top = (g0.means.double().numpy()[:, 2] > CENTRE[2] + height)[:, None]
    g = SplatGuidance(coloured(g0, np.where(top, PINK, TAN)))
    t = np.linalg.inv(g.transform)
    angle = np.linspace(0.0, 2.0 * np.pi, 180, endpoint=False)
    normal = np.stack([np.cos(angle) * math.sqrt(0.64 - height ** 2), np.sin(angle) * math.sqrt(0.64 - height ** 2),
                       np.full_like(angle, height)], 1) / 0.8
    circle = (CENTRE + 0.8 * normal) @ t[:3, :3].T + t[:3, 3]
    for azimuth in (0.0, 120.0, 240.0):
        camera = orbit_camera(3.5, azimuth, 105.0, 0.55, 128, 128)
        to_eye = camera.eye - circle
        facing = np.einsum("nk,nk->n", normal, to_eye / np.linalg.norm(to_eye, axis=1, keepdims=True)) > 0.3
        detail = g.buffers(camera).detail
        assert facing.sum() > 20 and ink_near(detail.astype(float), camera.project(circle)[0][facing], 4.0).mean() >= 0.9


def test_strokes_fitted_to_short_feature_lines_stay_on_them(donut_like):
    # Pieces of a few pixels of line, each fitted with six cubics (the demo's strokes): a
    # fit to a dozen points overshot its piece many times over.
    pieces = [p for p, _ in line_pieces(donut_like.feature_lines(VIEWS), 0.15, 0.1)]
    art = VectorArt(torch.as_tensor(fit_strokes(pieces, 6), dtype=torch.float32), "sketch")
    for piece, samples in zip(pieces, art.sample(64).double().numpy()):
        assert cKDTree(piece).query(samples)[0].max() < 0.01
        assert np.linalg.norm(np.diff(samples, axis=0), axis=1).sum() < 1.1 * np.linalg.norm(np.diff(piece, axis=0), axis=1).sum()


# A torus (ring radius R, tube radius r) iced where its tube is higher than ICED, the icing
# ICING thick: seen from above its edge is the icing's lip, a circle of radius LIP round the
# axis at height LIP_Z.
R, r, ICED, ICING = 0.6, 0.25, 0.1, 0.03
LIP, LIP_Z = R + (r + ICING) * math.sqrt(1.0 - (ICED / r) ** 2), (r + ICING) * ICED / r


def _iced_torus(n=8000, seed=0) -> Gaussians:
    """Flat opaque discs on the torus, tan dough below and a pink icing shell above."""
    rng = np.random.default_rng(seed)
    u, v = rng.random(n) * 2 * np.pi, rng.random(n) * 2 * np.pi
    normal = np.stack([np.cos(v) * np.cos(u), np.cos(v) * np.sin(u), np.sin(v)], 1)
    tangent = np.stack([-np.sin(u), np.cos(u), np.zeros(n)], 1)
    iced = r * np.sin(v) > ICED
    sigma = math.sqrt(4 * np.pi ** 2 * R * r / n)
    return Gaussians.from_numpy({
        "means": R * np.stack([np.cos(u), np.sin(u), np.zeros(n)], 1) + (r + ICING * iced)[:, None] * normal,
        "log_scales": np.log(np.tile([sigma, sigma, 0.05 * sigma], (n, 1))),
        "quats": matrix_to_quat(np.stack([tangent, np.cross(normal, tangent), normal], 2)),
        "opacity_logits": np.full(n, 4.0), "sh_dc": (np.where(iced[:, None], PINK, TAN) - 0.5) / SH_C0})


def test_an_iced_torus_gives_its_icing_edge_as_one_line_all_round_and_strokes_on_it():
    g = SplatGuidance(_iced_torus())
    cfg = GenerateConfig(style="sketch", n_paths=16, schedule=ScheduleConfig(steps=1, resolution=96),
                         sketch=SketchConfig(segments=6))
    views = [orbit_camera(3.5, azimuth + (22.5 if polar > 90 else 0.0), polar, 0.55, 96, 96)
             for polar in (60.0, 100.0) for azimuth in range(0, 360, 45)]  # the trainer's line views
    t = g.transform
    lines = [p @ t[:3, :3].T + t[:3, 3] for p, _ in g.feature_lines(views)]
    points = np.concatenate(lines)
    # On the lip's circle, within about 3 px of these views (a pixel: ~0.018; the lip is a
    # step over the dough, and the colours' boundary on it is blurred by the region window)...
    assert np.abs(np.hypot(points[:, 0], points[:, 1]) - LIP).max() < 0.05
    assert np.percentile(np.abs(points[:, 2] - LIP_Z), 95) < 0.06
    # ... all the way round as one line (the views' arcs joined), and once: about one
    # circumference of line.
    around = [np.unwrap(np.arctan2(p[:, 1], p[:, 0])) for p in lines]
    assert len(lines) <= 2 and max(np.ptp(a) for a in around) > np.radians(330.0)
    length = sum(np.linalg.norm(np.diff(p, axis=0), axis=1).sum() for p in lines)
    assert 0.85 < length / (2 * np.pi * LIP) < 1.2
    # The sketch's first strokes lie on it.
    art, _, on_lines = _initial(cfg, g)
    assert on_lines >= 4
    samples = art.sample(32).double().numpy()[:on_lines] @ t[:3, :3].T + t[:3, 3]
    assert np.hypot(np.hypot(samples[..., 0], samples[..., 1]) - LIP, samples[..., 2] - LIP_Z).max() < 0.06
