"""A splat's colour regions as a person sees them (shading and sprinkles are no parts), their
boundaries as 3D lines, and sketch strokes that start on them (issue 21: a donut's icing
edge). Oracles: the plane that splits the sphere's colours (closed form), pixel paths drawn
by hand, a plane's depth map."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from core.camera import Camera, orbit_camera
from core.guidance import SplatGuidance
from core.guidance.chains import lift_chain, pixel_chains
from core.training.initial import initial_art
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
