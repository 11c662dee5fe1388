"""core.vector.raster against closed forms (widths, areas, even-odd, compositing), gradcheck and
clipping. SVG fidelity against resvg lives in test_export.py."""
import math

import numpy as np
import pytest
import torch

from core.camera import Camera, orbit_camera
from core.vector.paths import VectorArt, random_init
from core.vector.raster import render, render_batch

# A camera on +Y looking at the origin: world x maps to image x, world z to image -y.
CAM = Camera.look_at((0.0, -4.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 0.5, 64, 64)


def px_per_unit(cam=CAM, depth=4.0):
    return cam.focal / depth


def line(x0, x1, z=0.0, y=0.0):
    """A straight open cubic from (x0, y, z) to (x1, y, z), control points evenly spaced."""
    xs = np.linspace(x0, x1, 4)
    return np.stack([xs, np.full(4, y), np.full(4, z)], -1)


def square_loop(half, y=0.0, cx=0.0, cz=0.0, turns=1):
    """A closed path of 4 straight cubics around a square of half-size ``half`` (in the
    x-z plane at depth 4 - y); ``turns=2`` goes around twice in the same 4 segments."""
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=np.float64) * half
    corners += [cx, cz]
    if turns == 2:  # each segment spans half the square: corner -> opposite corner via a side
        corners = corners[[0, 2, 0, 2]]
        mids = np.array([[1, -1], [-1, 1], [1, -1], [-1, 1]], dtype=np.float64) * half + [cx, cz]
        pts = []
        for i in range(4):
            a, m, b = corners[i], mids[i], corners[(i + 1) % 4]
            pts += [a, m, m]  # a cubic a -> m -> b with doubled middle control points
        pts = np.asarray(pts)
    else:
        pts = []
        for i in range(4):
            a, b = corners[i], corners[(i + 1) % 4]
            pts += [a, a + (b - a) / 3, a + 2 * (b - a) / 3]
        pts = np.asarray(pts)
    return np.stack([pts[:, 0], np.full(len(pts), y), pts[:, 1]], -1)


def coverage(img):
    return 1.0 - img.mean(0)


def test_stroke_width_matches_the_requested_pixels():
    for width in (1.0, 3.0, 6.0):
        art = VectorArt(torch.tensor(line(-0.5, 0.5)[None], dtype=torch.float64), "sketch", stroke_width=width)
        img = render(art, CAM)
        cross = coverage(img)[:, 32]  # a column through the middle of the horizontal line
        assert cross.sum().item() == pytest.approx(width, abs=0.02)
        # length: the line spans 1 world unit plus round caps of the half-width on both ends
        assert coverage(img).sum().item() == pytest.approx(width * px_per_unit() + math.pi * width ** 2 / 4, rel=0.05)


def test_fill_area_and_even_odd_rule():
    half = 0.5
    art = VectorArt(torch.tensor(square_loop(half)[None]), "icon",
                    torch.tensor([[0.0, 0.0, 0.0, 1.0]]))
    area = coverage(render(art, CAM)).sum().item()
    side = 2 * half * px_per_unit()
    assert area == pytest.approx(side * side, rel=0.01)
    # the same square traced twice: every inner point is crossed twice, so even-odd leaves it empty
    twice = VectorArt(torch.tensor(square_loop(half, turns=2)[None]), "icon",
                      torch.tensor([[0.0, 0.0, 0.0, 1.0]]))
    cov = coverage(render(twice, CAM))
    assert cov[26:38, 26:38].max().item() < 1e-6
    assert cov.sum().item() > 10.0  # only the anti-aliased boundary remains


def test_later_strokes_are_on_top_and_nearer_icons_are_on_top():
    pts = torch.tensor(np.stack([line(-0.5, 0.5), line(-0.5, 0.5)[:, [2, 1, 0]]]))
    colors = torch.tensor([[1.0, 0, 0, 1], [0, 0, 1.0, 1]])
    img = render(VectorArt(pts, "sketch", colors, 5.0), CAM)
    assert img[:, 32, 32].tolist() == pytest.approx([0.0, 0.0, 1.0], abs=1e-3)
    img = render(VectorArt(pts, "sketch", colors.flip(0), 5.0), CAM)
    assert img[:, 32, 32].tolist() == pytest.approx([1.0, 0.0, 0.0], abs=1e-3)
    near, far = square_loop(0.3, y=-1.0), square_loop(0.5, y=1.0)
    for shapes, paint in (((near, far), [0, 1]), ((far, near), [1, 0])):
        art = VectorArt(torch.tensor(np.stack(shapes)), "icon", colors[paint])
        # whatever the path order, the near square (red) must be on top
        assert render(art, CAM)[:, 32, 32].tolist() == pytest.approx([1.0, 0.0, 0.0], abs=1e-3)


def test_opacity_and_colour_alpha_blend_over_the_background():
    art = VectorArt(torch.tensor(line(-0.5, 0.5)[None]), "sketch",
                    torch.tensor([[0.2, 0.4, 0.6, 0.8]]), 5.0)
    img = render(art, CAM, opacity=torch.tensor([0.5]), background=(1.0, 0.5, 0.0))
    a = 0.8 * 0.5
    expect = [a * c + (1 - a) * b for c, b in zip((0.2, 0.4, 0.6), (1.0, 0.5, 0.0))]
    assert img[:, 32, 32].tolist() == pytest.approx(expect, abs=1e-4)
    assert img[:, 2, 2].tolist() == pytest.approx([1.0, 0.5, 0.0], abs=1e-6)


def test_batch_matches_single_views_and_per_view_opacity():
    art = random_init(20, "icon", torch.Generator().manual_seed(2), scale=3.0)
    cams = [orbit_camera(3.5, az, 70, 0.55, 48, 40) for az in (0, 120, 240)]
    op = torch.rand((3, 20), generator=torch.Generator().manual_seed(3))
    batch = render_batch(art, cams, op)
    assert batch.shape == (3, 3, 40, 48)
    for i, cam in enumerate(cams):
        # the batch samples each path as finely as its most demanding view needs (chord
        # error <= 0.1 px), so single views differ by at most a sliver of edge coverage
        diff = (batch[i] - render(art, cam, op[i])).abs()
        assert diff.max() < 0.06 and diff.mean() < 2e-3


def test_empty_art_renders_the_background():
    art = VectorArt(torch.zeros((0, 4, 3)), "sketch")
    img = render_batch(art, [CAM, CAM], background=0.25)
    assert img.shape == (2, 3, 64, 64) and torch.all(img == 0.25)


def test_paths_crossing_or_behind_the_camera_stay_finite():
    cam = Camera.look_at((0.0, -1.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 0.8, 32, 32)
    # one stroke from in front of the camera to far behind it, one fully behind
    through = torch.tensor([[[0.1, 2.0, 0.05], [0.1, 0.0, 0.05], [0.1, -2.0, 0.05], [0.1, -4.0, 0.05]],
                            [[0.0, -2.0, 0.0], [0.1, -2.5, 0.0], [0.2, -3.0, 0.0], [0.3, -3.0, 0.1]]],
                           dtype=torch.float64, requires_grad=True)
    img = render(VectorArt(through, "sketch"), cam)
    img.sum().backward()
    assert torch.isfinite(img).all() and torch.isfinite(through.grad).all()
    assert coverage(img).sum() > 1.0  # the front part is drawn
    behind_only = render(VectorArt(through.detach()[1:], "sketch"), cam)
    assert torch.all(behind_only == 1.0)
    # a loop around the camera: the clipped fill is closed along the near plane
    flat = square_loop(2.0)  # x-z square; turned into the x-y plane around the camera
    loop = torch.tensor(np.stack([flat[:, 0], flat[:, 2] - 1.0, np.full(12, 0.1)], -1)[None], requires_grad=True)
    img = render(VectorArt(loop, "icon"), cam)
    img.sum().backward()
    assert torch.isfinite(img).all() and torch.isfinite(loop.grad).all()
    assert loop.grad.abs().max() < 1e6
    assert coverage(img).sum() > 10.0  # the part in front is filled
    # nothing in view: the image is the background, and still differentiable (zero gradient)
    gone = torch.tensor(line(-0.5, 0.5, y=-3.0)[None], requires_grad=True)
    img = render(VectorArt(gone, "sketch"), cam)
    img.sum().backward()
    assert torch.all(img == 1.0) and torch.all(gone.grad == 0)


def test_gradcheck_points_colours_opacity():
    cam = Camera.look_at((0.0, -4.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 0.5, 12, 12)
    pts = torch.tensor([[[-0.2, 0.0, -0.1], [-0.05, 0.1, 0.2], [0.1, -0.1, 0.1], [0.22, 0.0, -0.13]],
                        [[-0.15, 0.2, 0.17], [0.0, 0.0, 0.0], [0.07, 0.1, -0.1], [0.19, 0.0, -0.21]]],
                       dtype=torch.float64, requires_grad=True)
    colors = torch.tensor([[0.2, 0.3, 0.4, 0.9], [0.6, 0.1, 0.5, 0.7]], dtype=torch.float64, requires_grad=True)
    opacity = torch.tensor([0.8, 0.6], dtype=torch.float64, requires_grad=True)

    def f(p, c, o):
        return render(VectorArt(p, "sketch", c, 2.3), cam, o)

    assert torch.autograd.gradcheck(f, (pts, colors, opacity), eps=1e-6, atol=1e-5, fast_mode=True)
    loop = torch.tensor(square_loop(0.2)[None], dtype=torch.float64)
    loop = (loop + 0.01 * torch.randn(loop.shape, generator=torch.Generator().manual_seed(0),
                                      dtype=torch.float64)).requires_grad_(True)
    fill = torch.tensor([[0.3, 0.5, 0.7, 0.8]], dtype=torch.float64, requires_grad=True)
    op1 = torch.tensor([0.9], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda p, c, o: render(VectorArt(p, "icon", c), cam, o),
                                    (loop, fill, op1), eps=1e-6, atol=1e-5, fast_mode=True)


def test_bad_input_is_refused_with_a_clear_error():
    art = VectorArt(torch.tensor(line(-0.5, 0.5)[None]), "sketch")
    with pytest.raises(ValueError, match="opacity"):
        render(art, CAM, opacity=torch.ones(3))
    with pytest.raises(ValueError, match="opacity"):
        render_batch(art, [CAM], opacity=torch.ones((2, 1)))
    with pytest.raises(ValueError, match="NaN"):
        render(art, CAM, opacity=torch.tensor([float("nan")]))
    with pytest.raises(ValueError, match="at least one camera"):
        render_batch(art, [])
    with pytest.raises(ValueError, match="one image size"):
        render_batch(art, [CAM, CAM.with_size(32, 64)])
    with pytest.raises(ValueError, match="image size"):
        render(art, CAM.with_size(0, 64))
    art.points.data[0, 1, 0] = float("nan")  # e.g. an optimiser step that diverged
    with pytest.raises(ValueError, match="NaN"):
        render(art, CAM)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    cam = orbit_camera(3.5, 10, 80, 0.55, 96, 96)
    for style, scale in (("sketch", 20.0), ("icon", 4.0)):
        art = random_init(30, style, torch.Generator().manual_seed(4), scale=scale)
        cpu = render(art, cam)
        gpu = render(art.to("cuda"), cam)
        assert torch.allclose(cpu, gpu.cpu(), atol=1e-4)


def plain_render(art, cameras, opacity, background=1.0):
    """Brute-force oracle of ``render_batch`` on the same clipped polylines: every pixel
    against every edge (nearest distance; for fills +x ray crossings with centres in [ymin,
    ymax)), over-composited path by path (fills far to near). No tiles, blocks, search or
    culling."""
    from core.vector.raster import NEAR_CLIP, _clip_view, path_depths, subdivisions, sample_polylines
    points, edges, e_path = sample_polylines(art, subdivisions(art, cameras, NEAR_CLIP))
    order = path_depths(art, cameras).argsort(dim=1, descending=True) if art.closed else \
        torch.arange(art.n_paths).expand(len(cameras), -1)
    half = 0.5 * art.stroke_width
    images = []
    for i, cam in enumerate(cameras):
        xy, z = cam.project(points)
        a, b, path = _clip_view(points, xy, z, edges, e_path, cam, art.closed, NEAR_CLIP)
        y, x = torch.meshgrid(torch.arange(cam.height, dtype=a.dtype) + 0.5,
                              torch.arange(cam.width, dtype=a.dtype) + 0.5, indexing="ij")
        px, py = x.reshape(-1, 1), y.reshape(-1, 1)
        d = b - a
        t = (((px - a[:, 0]) * d[:, 0] + (py - a[:, 1]) * d[:, 1]) / (d * d).sum(1).clamp_min(1e-12)).clamp(0, 1)
        d2 = (px - a[:, 0] - t * d[:, 0]) ** 2 + (py - a[:, 1] - t * d[:, 1]) ** 2
        ay, by = a[:, 1].detach(), b[:, 1].detach()
        x_cross = a[:, 0].detach() + (py - ay) / (by - ay) * (b[:, 0] - a[:, 0]).detach()
        crossed = (py >= torch.minimum(ay, by)) & (py < torch.maximum(ay, by)) & (x_cross > px)
        img = torch.as_tensor(background, dtype=a.dtype).expand(cam.height * cam.width, 3)
        for p in order[i].tolist():
            mine = path == p
            if not mine.any():
                continue
            dist = torch.sqrt(d2[:, mine].min(1).values + 1e-12)
            if art.closed:
                inside = crossed[:, mine].sum(1) % 2 == 1
                cover = (0.5 + torch.where(inside, dist, -dist)).clamp(0, 1)
            else:  # 1 px box filter across the band |d| <= half
                cover = (torch.clamp(dist + 0.5, max=half) - torch.clamp(dist - 0.5, min=-half)).clamp(0, 1)
            alpha = cover * art.colors[p, 3] * opacity[i, p]
            img = img * (1 - alpha[:, None]) + alpha[:, None] * art.colors[p, :3]
        images.append(img.T.reshape(3, cam.height, cam.width))
    return torch.stack(images)


def _agrees(points, colors, cameras, opacity, style="icon", width=0.0, seed=0):
    """Fast render and plain oracle agree on the image and on the gradients of a random
    weighting. The alpha of opaque fills is left out: the renderer culls what lies under
    their interiors, so their one-sided derivative at alpha 1 sees the background there."""
    weights = torch.rand((len(cameras), 3, cameras[0].height, cameras[0].width),
                         generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    grads = []
    for fn in (lambda art: render_batch(art, cameras, opacity), lambda art: plain_render(art, cameras, opacity)):
        p = points.clone().requires_grad_(True)
        c = colors.clone().requires_grad_(True)
        img = fn(VectorArt(p, style, c, width))
        (img * weights).sum().backward()
        grads.append((img.detach(), p.grad, c.grad))
    (fast, gp, gc), (plain, pp, pc) = grads
    assert (fast - plain).abs().max() < 1e-5

    def close(a, b):  # opaque alpha is 1 - 1e-6 in the renderer, summed over pixels: relative
        return a.numel() == 0 or (a - b).abs().max() <= 1e-4 * b.abs().max() + 1e-8

    shows_through = (colors[:, 3] * opacity).amax(0) < 1.0 if style == "icon" else torch.ones(len(colors), dtype=bool)
    assert close(gp, pp) and close(gc[:, :3], pc[:, :3]) and close(gc[shows_through, 3], pc[shows_through, 3])


def test_strokes_match_the_plain_oracle():
    # canvas-spanning strokes leave the image on all sides; 4.5 px reaches 8 pixels per column
    gen = torch.Generator().manual_seed(6)
    d = torch.randn((12, 4, 3), generator=gen, dtype=torch.float64)
    points = d / d.norm(dim=-1, keepdim=True) * torch.rand((12, 4, 1), generator=gen, dtype=torch.float64)
    colors = torch.cat([torch.rand((12, 3), generator=gen), 0.5 + 0.5 * torch.rand((12, 1), generator=gen)], 1).double()
    cams = [orbit_camera(3.0, az, 70, 0.55, 41, 35) for az in (30, 200)]
    for width in (1.0, 4.5):
        _agrees(points, colors, cams, torch.full((2, 12), 0.9, dtype=torch.float64), "sketch", width)


def test_fills_match_the_plain_oracle_on_random_icons():
    # odd image sizes leave partial tiles at the right and bottom; a mix of opaque and
    # translucent paths exercises the culling under opaque interiors
    gen = torch.Generator().manual_seed(5)
    art = random_init(24, "icon", gen, scale=4.0)
    cams = [orbit_camera(3.0, az, 70, 0.55, 45, 37) for az in (10, 130, 250)]
    opacity = torch.where(torch.rand(24, generator=gen) < 0.5, 1.0, 0.7).double().expand(3, 24)
    _agrees(art.points.double(), art.colors.double(), cams, opacity)


def two_turns(outer, inner, y=0.0):
    """A closed path of 4 half-turn cubics around the origin in the x-z plane: once at
    ``outer``, once at ``inner``; the inner disc is wound twice, so even-odd leaves a hole."""
    pts = []
    for i, (r0, r1) in enumerate([(outer, outer), (outer, inner), (inner, inner), (inner, outer)]):
        t0 = np.pi * (i % 2)
        p0, p3 = r0 * np.array([np.cos(t0), np.sin(t0)]), r1 * np.array([np.cos(t0 + np.pi), np.sin(t0 + np.pi)])
        pts += [p0, p0 + 4 / 3 * r0 * np.array([-np.sin(t0), np.cos(t0)]),
                p3 + 4 / 3 * r1 * np.array([-np.sin(t0), np.cos(t0)])]
    pts = np.asarray(pts)
    return np.stack([pts[:, 0], np.full(12, y), pts[:, 1]], -1)


def test_fills_match_the_plain_oracle_on_blocks_holes_and_clipping():
    # big opaque squares (whole tiles inside, stacked), a ring whose centre is an even-odd
    # hole, and a loop around the camera closed along the near plane, spanning the width
    # of an image 50 px wide: rows that cross the partial tiles at its right edge
    cam = Camera.look_at((0.0, -1.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 0.8, 50, 42)
    flat = square_loop(2.0)
    around = np.stack([flat[:, 0], flat[:, 2] - 1.0, np.full(12, 0.1)], -1)
    shapes = np.stack([square_loop(0.3, y=0.6, cx=-0.3), square_loop(0.18, y=0.3, cx=-0.12, cz=-0.08),
                       two_turns(0.45, 0.2, y=0.9) + [0.4, 0.0, 0.0], around])
    colors = torch.tensor([[0.9, 0.1, 0.1, 1.0], [0.1, 0.8, 0.2, 1.0], [0.2, 0.3, 0.9, 1.0], [0.5, 0.5, 0.1, 0.6]],
                          dtype=torch.float64)
    pts = torch.tensor(shapes) + 0.003 * torch.randn(shapes.shape, generator=torch.Generator().manual_seed(1),
                                                      dtype=torch.float64)
    _agrees(pts, colors, [cam], torch.ones((1, 4), dtype=torch.float64))
