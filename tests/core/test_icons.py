"""Icons that read (issue 12): the icon measures against closed forms and a stub guidance of
known mask and colour, the opaque-fill culling of the rasteriser against a render that
cannot cull, the sliver term, the region init, palette and opaque fills of the trainer, and
the export's layering of hidden loops."""
import math

import numpy as np
import pytest
import torch
import trimesh

from core.camera import orbit_camera
from core.guidance.mesh import MeshGuidance
from core.guidance.targets import ViewBuffers
from core.training.metrics import icon_legibility, isoperimetric_quotients, srgb_to_lab
from core.training.stroke_lines import _line_views
from core.training.config import IconConfig, ProgressConfig, ScheduleConfig
from core.training.trainer import GenerateConfig, generate
from core.vector.icons import regions_init, sliver_penalty
from core.vector.paths import VectorArt, random_init
from core.vector.raster import render_batch
from core.vector.svg import to_svg

pytest.importorskip("resvg_py")
SIZE = 96
HEAD = f'<svg xmlns="http://www.w3.org/2000/svg" width="{SIZE}" height="{SIZE}" viewBox="0 0 {SIZE} {SIZE}">'
RED = (1.0, 0.0, 0.0)


def svg(*paths: str) -> str:
    return "\n".join([HEAD, *paths, "</svg>"])


def circle_d(cx: float, cy: float, r: float) -> str:
    """A circle as 4 cubic arcs (kappa 0.5523: within 0.03% of the radius)."""
    k = 0.5522847498 * r
    return (f"M{cx + r} {cy}C{cx + r} {cy + k} {cx + k} {cy + r} {cx} {cy + r}"
            f"C{cx - k} {cy + r} {cx - r} {cy + k} {cx - r} {cy}C{cx - r} {cy - k} {cx - k} {cy - r} {cx} {cy - r}"
            f"C{cx + k} {cy - r} {cx + r} {cy - k} {cx + r} {cy}Z")


def fill(d: str, colour: str = "#ff0000", opacity: float = 1.0, visible: bool = True) -> str:
    return f'<path d="{d}" data-visible="{str(visible).lower()}" fill="{colour}" fill-opacity="{opacity}"/>'


class Disc:
    """A stub guidance: every view shows a red disc of radius ``r`` px at the centre."""

    def __init__(self, r: float):
        y, x = np.mgrid[:SIZE, :SIZE] + 0.5
        self.mask = (x - SIZE / 2) ** 2 + (y - SIZE / 2) ** 2 <= r * r
        self.color = np.where(self.mask[..., None], np.array(RED), 1.0)

    def buffers(self, camera):
        return ViewBuffers(depth=self.mask.astype(np.float32), mask=self.mask, color=self.color)


def test_isoperimetric_quotients_of_known_shapes():
    rect = "M10 10L70 10L70 13L10 13Z"                       # 60 x 3
    eight = "M10 10L50 50L50 10L10 50Z"                      # a bow tie: its lobes cancel
    q = isoperimetric_quotients(svg(fill(circle_d(48, 48, 30)), fill(rect), fill(eight),
                                    fill(circle_d(20, 20, 5), visible=False)))
    assert len(q) == 3  # hidden elements are not measured
    assert q[0] == pytest.approx(1.0, abs=2e-3)
    assert q[1] == pytest.approx(math.pi * 60 * 3 / 63 ** 2, rel=1e-6)  # 4 pi A / P^2, P = 126
    assert q[2] == pytest.approx(0.0, abs=1e-9)


def test_lab_of_reference_colours():
    lab = srgb_to_lab(np.array([[1.0, 1.0, 1.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]))
    np.testing.assert_allclose(lab[0], [100.0, 0.0, 0.0], atol=0.01)
    np.testing.assert_allclose(lab[1], [0.0, 0.0, 0.0], atol=0.01)
    np.testing.assert_allclose(lab[2], [53.24, 80.09, 67.20], atol=0.02)  # CIE values of sRGB red


def test_icon_legibility_against_a_disc_of_known_colour():
    guide, cams = Disc(30.0), [orbit_camera(3.5, 0.0, 90.0, 0.55, SIZE, SIZE)]
    exact = icon_legibility([svg(fill(circle_d(48, 48, 30)))], guide, cams)
    assert exact["iou"] > 0.98 and exact["delta_e"] < 3.0
    assert exact["sliver_share"] == 0.0 and exact["fill_opacity"] == 1.0 and exact["colours"] == 1
    half = icon_legibility([svg(fill(circle_d(48, 48, 15), "#000000"),
                                fill("M0 0L96 0L96 1L0 1Z", "#ff0000", 0.6), fill(circle_d(48, 48, 40), visible=False))],
                           guide, cams)
    # the small disc inside the target's, the strip (96 px, a sliver) outside it
    assert half["iou"] == pytest.approx(math.pi * 15 ** 2 / (math.pi * 30 ** 2 + 96), abs=0.01)
    assert half["fill_opacity"] == pytest.approx(0.8) and half["colours"] == 2 and half["sliver_share"] == 0.5
    # inside the small disc: black vs red; outside it: white vs red
    lab = srgb_to_lab(np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], list(RED)]))
    expected = 0.25 * np.linalg.norm(lab[0] - lab[2]) + 0.75 * np.linalg.norm(lab[1] - lab[2])
    assert half["delta_e"] == pytest.approx(expected, rel=0.03)


def test_culling_under_opaque_fills_changes_neither_image_nor_gradients():
    """Alpha just under 1 turns the culling off: the two renders must agree."""
    art = random_init(24, "icon", torch.Generator().manual_seed(3), scale=4.0)
    cams = [orbit_camera(3.5, a, 70.0, 0.55, 64, 64) for a in (10.0, 140.0)]
    results = []
    for alpha in (1.0, 1.0 - 1e-7):
        points = art.points.clone().requires_grad_(True)
        colors = torch.cat([art.colors[:, :3], torch.full((24, 1), alpha)], 1).requires_grad_(True)
        image = render_batch(VectorArt(points, "icon", colors, 0.0), cams)
        (image * torch.linspace(0, 1, 64)).sum().backward()
        results.append((image.detach(), points.grad, colors.grad[:, :3]))
    for culled, full in zip(*results):
        np.testing.assert_allclose(culled.numpy(), full.numpy(), atol=1e-5 * float(full.abs().max()))


def test_sliver_penalty_fattens_a_needle_and_spares_a_disc():
    t = torch.arange(12) / 12 * 2 * math.pi
    cams = [orbit_camera(3.5, 0.0, 90.0, 0.55, 128, 128)]
    disc = torch.stack([torch.zeros(12), 0.3 * torch.cos(t), 0.3 * torch.sin(t)], -1)[None]
    assert float(sliver_penalty(VectorArt(disc, "icon"), cams)) == 0.0
    needle = torch.stack([torch.zeros(12), 0.5 * torch.cos(t), 0.01 * torch.sin(t)], -1)[None].requires_grad_(True)
    opt = torch.optim.Adam([needle], lr=0.01)
    first = float(sliver_penalty(VectorArt(needle, "icon"), cams).detach())
    for _ in range(30):
        opt.zero_grad()
        sliver_penalty(VectorArt(needle, "icon"), cams).backward()
        opt.step()
    assert first > 0.1 and float(sliver_penalty(VectorArt(needle.detach(), "icon"), cams)) < 0.5 * first


def test_spike_on_a_fat_loop_is_penalised_and_pulled_in():
    """A disc with one point drawn out into a spike is fat overall (4 pi A / P^2 near 0.6,
    no sliver), yet its outline doubles back at the tip: the penalty sees the spike alone,
    and a few steps on it shorten the spike."""
    t = torch.arange(12) / 12 * 2 * math.pi
    cams = [orbit_camera(3.5, 0.0, 90.0, 0.55, 128, 128)]
    spiky = torch.stack([torch.zeros(12), 0.3 * torch.cos(t), 0.3 * torch.sin(t)], -1)
    spiky[[11, 0, 1]] = torch.tensor([[0.0, 0.6, -0.02], [0.0, 0.9, 0.0], [0.0, 0.6, 0.02]])
    assert isoperimetric_quotients(to_svg(VectorArt(spiky[None], "icon"), cams[0]))[0] > 0.5
    points = spiky[None].clone().requires_grad_(True)
    first = float(sliver_penalty(VectorArt(points.detach(), "icon"), cams))
    opt = torch.optim.Adam([points], lr=0.01)
    for _ in range(20):
        opt.zero_grad()
        sliver_penalty(VectorArt(points, "icon"), cams).backward()
        opt.step()
    assert first > 0.005 and float(sliver_penalty(VectorArt(points.detach(), "icon"), cams)) < 0.5 * first
    assert float(points.detach()[0, 0, 1]) < 0.9   # the tip came in


@pytest.fixture(scope="module")
def ball():
    return MeshGuidance(trimesh.creation.icosphere(subdivisions=3, radius=1.0), style="icon")


def test_region_loops_lie_on_the_object_in_its_colours(ball):
    art = regions_init(ball, _line_views(64), 20, torch.Generator().manual_seed(0))
    assert art.n_paths == 20
    radius = art.sample(24).norm(dim=-1)
    assert float((radius - 1.0).abs().quantile(0.9)) < 0.1  # lifted onto the unit sphere
    target = np.concatenate([ball.buffers(c).color[ball.buffers(c).mask] for c in _line_views(64)])
    nearest = np.abs(art.colors[:, None, :3].numpy() - np.unique(target.round(3), axis=0)[None]).max(-1).min(1)
    assert nearest.max() < 0.02 and np.all(art.colors[:, 3].numpy() == 1.0)


def test_icons_are_opaque_with_a_small_palette_by_default(ball):
    cfg = GenerateConfig(style="icon", n_paths=16, schedule=ScheduleConfig(steps=6, resolution=48, batch=2),
                         progress=ProgressConfig(event_every=100), icon=IconConfig(palette_size=3))
    art = generate(cfg, ball).art
    assert np.all(art.colors[:, 3].numpy() == 1.0)
    assert len(np.unique(art.colors[:, :3].numpy(), axis=0)) <= 3
    translucent = generate(GenerateConfig.from_dict({**cfg.to_dict(), "opaque_fills": False, "lr_colors": 0.2}), ball).art
    assert not np.all(translucent.colors[:, 3].numpy() == 1.0)


def test_hidden_fills_are_drawn_under_the_visible_ones():
    front = torch.stack([torch.full((12,), 0.5), 0.2 * torch.cos(torch.arange(12) / 12 * 6.28),
                         0.2 * torch.sin(torch.arange(12) / 12 * 6.28)], -1)
    art = VectorArt(torch.stack([front, front - torch.tensor([1.0, 0.0, 0.0])]), "icon")
    cam = orbit_camera(3.5, 0.0, 90.0, 0.55, SIZE, SIZE)
    text = to_svg(art, cam, visible=np.array([True, False]))  # the near loop visible, the far one not
    assert text.index('id="path-1"') < text.index('id="path-0"')
    text = to_svg(art, cam, visible=np.array([False, True]))  # hidden near loop: still under
    assert text.index('id="path-0"') < text.index('id="path-1"')


def test_an_opaque_icon_is_exported_as_trained_every_loop_far_to_near(ball):
    """The loops behind the sphere paint its silhouette in training (far-to-near order),
    so the export draws them too, at full opacity; a translucent icon keeps its verdicts."""
    from core.training.report import view_svgs

    cfg = GenerateConfig(style="icon", n_paths=12, schedule=ScheduleConfig(steps=2, resolution=48, batch=1),
                         progress=ProgressConfig(event_every=100))
    result = generate(cfg, ball)
    cams = [orbit_camera(3.5, 0.0, 90.0, 0.55, 64, 64)]
    opaque = view_svgs(result, ball, cfg, cams)[0]
    assert opaque.count('data-visible="true"') == 12 and 'opacity="0.2"' not in opaque
    translucent = GenerateConfig.from_dict({**cfg.to_dict(), "opaque_fills": False})
    assert 'data-visible="false"' in view_svgs(generate(translucent, ball), ball, translucent, cams)[0]
