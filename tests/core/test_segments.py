"""Sketch paths of several cubics (``GenerateConfig.segments``) through the modules that
draw them: initialisation, the visibility split and the SVG export (resvg renders)."""
import re

import numpy as np
import pytest
import torch

from core.camera import Camera
from core.vector.paths import VectorArt, bezier, init_from_points, random_init
from core.visibility import VisibilityResult, split_by_verdict

CAM = Camera.look_at((0.0, -4.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 0.5, 128, 96)


def test_fresh_strokes_of_several_cubics_follow_the_authors_rule():
    cloud = torch.randn((2000, 3), generator=torch.Generator().manual_seed(0)).numpy()
    for art in (random_init(20, "sketch", torch.Generator().manual_seed(1), segments=3),
                init_from_points(cloud, 20, "sketch", torch.Generator().manual_seed(1), segments=3)):
        assert art.points.shape == (20, 10, 3) and art.n_segments == 3
        steps = (art.points[:, 1:] - art.points[:, :-1]).abs()  # 0.001 + U^3 * 0.01 per axis
        assert steps.min() >= 0.001 - 1e-6 and steps.max() <= 0.011 + 1e-6
    # An icon's loop stays 4 cubics, whatever a sketch would take.
    assert random_init(3, "icon", torch.Generator().manual_seed(1), segments=3).points.shape == (3, 12, 3)


def _result(rows: np.ndarray, n_segments: int) -> VisibilityResult:
    n = len(rows)
    return VisibilityResult(importance=np.zeros(n), important=np.zeros(n, bool), sample_front=rows,
                            in_frame=np.ones_like(rows), sample_visible=rows, front_fraction=np.zeros(n),
                            visible=np.zeros(n, bool), n_segments=n_segments, closed=False)


def test_split_pieces_of_a_three_cubic_path_trace_it_exactly():
    gen = torch.Generator().manual_seed(3)
    art = VectorArt(torch.randn((1, 10, 3), generator=gen, dtype=torch.float64), "sketch")
    k = 31  # samples at u = i / 10 (VectorArt.sample(31) of 3 cubics): no cut falls on a joint
    row = np.zeros(k, bool)
    row[4:17] = True   # visible over u in (0.35, 1.65): across the first joint
    row[24:] = True    # and from u = 2.35 to the end
    pieces, shown = split_by_verdict(art, _result(row[None], 3))
    # By hand: cuts halfway between samples of different verdicts, then at every joint.
    runs = [(0.0, 0.35, False), (0.35, 1.65, True), (1.65, 2.35, False), (2.35, 3.0, True)]
    want = []
    for u0, u1, visible in runs:
        bounds = [u0, *[j for j in range(1, 3) if u0 < j < u1], u1]
        want += [(a, b, visible) for a, b in zip(bounds[:-1], bounds[1:])]
    assert pieces.points.shape == (len(want), 4, 3) and shown.tolist() == [v for _, _, v in want]
    t = torch.linspace(0.0, 1.0, 41, dtype=torch.float64)
    for cubic, (a, b, _) in zip(pieces.points, want):
        exact = art._evaluate(a + t * (b - a))[0]
        torch.testing.assert_close(bezier(cubic, t), exact, atol=1e-9, rtol=0)


def test_svg_of_a_two_cubic_stroke_has_two_cubic_commands_and_resvg_draws_it():
    from core.training.metrics import visible_ink
    from core.vector.svg import to_svg

    # In the plane y = 0, parallel to the image: the projection of each cubic is a cubic.
    pts = torch.tensor([[[-1.2, 0.0, -0.6], [-0.9, 0.0, 0.5], [-0.3, 0.0, 0.6], [0.0, 0.0, 0.0],
                         [0.3, 0.0, -0.6], [0.9, 0.0, -0.5], [1.2, 0.0, 0.6]]], dtype=torch.float64)
    art = VectorArt(0.6 * pts, "sketch", stroke_width=2.0)
    svg = to_svg(art, CAM)
    d = re.search(r' d="([^"]+)"', svg).group(1)
    assert d.startswith("M") and d.count("C") == 2 and "L" not in d
    ink = visible_ink(svg)
    exact, _ = CAM.project(art.sample(2000)[0].numpy())
    rows, cols = np.floor(exact[:, 1]).astype(int), np.floor(exact[:, 0]).astype(int)
    assert ink[rows, cols].all()  # the whole curve is drawn, both cubics
    v, u = np.nonzero(ink)
    centres = np.stack([u + 0.5, v + 0.5], 1)
    gap = np.linalg.norm(centres[:, None] - exact[None], axis=-1).min(1)
    assert gap.max() <= 0.5 * art.stroke_width + 1.0  # and nothing else


@pytest.mark.parametrize("segments", [2, 3])
def test_sample_and_arclength_sample_stay_on_the_cubics(segments):
    art = random_init(4, "sketch", torch.Generator().manual_seed(segments), scale=20.0, segments=segments)
    dense = torch.cat([bezier(c, torch.linspace(0, 1, 400)) for c in art.segments()[0]])
    for points in (art.sample(50)[0], art.sample_arclength(50)[0]):
        assert torch.cdist(points.double(), dense.double()).min(1).values.max() < 1e-3
