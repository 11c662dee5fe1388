"""Splat guidance draws structure, not texture: detail lines only between coarse colour
regions (``SplatGuidance.region_lines``), and each training pose rendered once (camera pool)."""
import threading

import numpy as np
import pytest
import torch
import trimesh
from scipy import ndimage

from core.camera import CameraSampler, orbit_camera
from core.camera import test_views as views16
from core.gaussians import SH_C0, Gaussians, from_mesh
from core.guidance import MeshGuidance, SplatGuidance, raycast
from core.guidance.lines import luminance_lines
from core.training.metrics import feature_pixels, object_diameter
from core.training.trainer import GenerateConfig, generate
from test_guidance import ink_near, sphere_gaussians
from visibility_scenes import suzanne

torch.set_num_threads(2)
CENTRE = np.array([0.1, -0.2, 0.05])  # sphere_gaussians' centre
VIEW = orbit_camera(3.5, 90.0, 70.0, 0.55, 96, 96)  # looks along -Y: sees the x = 0.1 plane edge-on


def coloured(g: Gaussians, rgb: np.ndarray) -> Gaussians:
    """``g`` with per-Gaussian colours ``rgb`` (N, 3) in [0, 1]."""
    return Gaussians(**{**g.tensors(), "sh_dc": (torch.as_tensor(rgb).to(g.sh_dc) - 0.5) / SH_C0})


def speckled(g: Gaussians, seed: int = 0) -> Gaussians:
    """Each Gaussian black or white at random: texture at the finest grain a splat has."""
    grey = np.random.default_rng(seed).integers(0, 2, (g.n, 1)).astype(float)
    return coloured(g, np.repeat(grey, 3, axis=1))


def test_a_speckled_splat_draws_no_detail_where_luminance_edges_are_everywhere():
    g = SplatGuidance(speckled(sphere_gaussians(6000)))
    for cam in (VIEW, orbit_camera(3.5, 200.0, 110.0, 0.55, 96, 96)):
        buf = g.buffers(cam)
        rgb = g.render(cam)["rgb"].permute(1, 2, 0).double().numpy()
        texture = luminance_lines(rgb, 0.1) & buf.mask
        assert texture.sum() > 0.15 * buf.mask.sum()
        assert buf.detail.sum() <= 0.005 * buf.mask.sum()


def test_two_colour_halves_draw_their_boundary_and_nothing_else():
    g0 = sphere_gaussians(6000)
    # Red and blue of about equal luminance: a part boundary luminance edges miss.
    left = (g0.means[:, 0].numpy() < CENTRE[0])[:, None]
    g = SplatGuidance(coloured(g0, np.where(left, [[0.2, 0.3, 0.8]], [[0.85, 0.2, 0.2]])))
    t = np.linalg.inv(g.transform)
    angle = np.linspace(0.0, 2.0 * np.pi, 90, endpoint=False)
    circle = CENTRE + 0.8 * np.stack([np.zeros_like(angle), np.cos(angle), np.sin(angle)], 1)
    circle = circle @ t[:3, :3].T + t[:3, 3]
    centre = CENTRE @ t[:3, :3].T + t[:3, 3]
    # The half of the boundary circle that faces the camera, away from the limb.
    normal = (circle - centre) / np.linalg.norm(circle - centre, axis=1, keepdims=True)
    to_eye = VIEW.eye - circle
    facing = np.einsum("nk,nk->n", normal, to_eye / np.linalg.norm(to_eye, axis=1, keepdims=True)) > 0.4
    xy, _ = VIEW.project(circle[facing])
    detail = g.buffers(VIEW).detail
    assert facing.sum() > 20 and ink_near(detail.astype(float), xy, 1.5).mean() >= 0.95
    ys, xs = np.nonzero(detail)
    along = np.linalg.norm(np.stack([xs + 0.5, ys + 0.5], 1)[:, None] - VIEW.project(circle)[0][None], axis=-1)
    assert (along.min(1) <= 2.5).mean() >= 0.95


@pytest.fixture(scope="module")
def speckled_suzanne(tmp_path_factory):
    mesh = suzanne(tmp_path_factory.mktemp("suzanne"))
    return mesh, SplatGuidance(speckled(from_mesh(mesh, generator=torch.Generator().manual_seed(0))))


def test_fine_lines_of_a_speckled_suzanne_lie_on_the_meshes_lines(speckled_suzanne):
    mesh, g = speckled_suzanne
    scored = mesh.copy()
    scored.apply_transform(np.linalg.inv(g.transform))
    diameter = object_diameter(scored)
    precise = drawn = 0
    for cam in views16(128, 128)[::4]:
        lines = g.lines(cam)
        near = ndimage.distance_transform_edt(~feature_pixels(raycast(scored, cam), diameter)) <= 3.0 * 128 / 256
        precise, drawn = precise + (lines & near).sum(), drawn + lines.sum()
    assert drawn > 0 and precise / drawn >= 0.85


# -- the camera pool ---------------------------------------------------------------------------

def _keys(cams):
    return [c.c2w.tobytes() + bytes(str(c.fov), "ascii") for c in cams]


def test_a_pooled_sampler_draws_each_phase_from_its_fixed_seeded_poses():
    s = CameraSampler(pool=6, every=10)
    gen = torch.Generator().manual_seed(0)
    phase0 = {k for step in range(10) for k in _keys(s.sample(4, step, gen, 16, 16))}
    assert phase0 <= set(_keys(s.poses(0, 16, 16))) and len(phase0) == 6
    batch = s.sample(4, 3, gen, 16, 16)
    assert len(set(_keys(batch))) == 4  # distinct poses in a batch while the pool has enough
    assert set(_keys(s.poses(10, 16, 16))).isdisjoint(phase0)
    # A fresh sampler (a resumed run) rebuilds the same pools; another seed other ones.
    assert _keys(CameraSampler(pool=6, every=10).poses(15, 16, 16)) == _keys(s.poses(10, 16, 16))
    assert _keys(CameraSampler(pool=6, every=10, pool_seed=1).poses(0, 16, 16)) != _keys(s.poses(0, 16, 16))
    # Poses keep the phase's ranges.
    (r_lo, r_hi), (f_lo, f_hi) = s.ranges(10)
    jitter = np.sqrt(3) * s.eye_jitter
    assert all(r_lo - jitter <= np.linalg.norm(c.eye) <= r_hi + jitter and f_lo <= c.fov <= f_hi
               for c in s.poses(10, 16, 16))
    assert len(CameraSampler(pool=2).sample(5, 0, gen, 16, 16)) == 5
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="pool"):
            CameraSampler(pool=bad)


class Counting(MeshGuidance):
    """A mesh guidance that asks for a camera pool and records the poses it is shown."""

    camera_pool = 3

    def targets(self, cameras, progress, schedule=None):
        self.seen = getattr(self, "seen", []) + [_keys(cameras)]
        return super().targets(cameras, progress, schedule)


def tiny(**kw) -> GenerateConfig:
    base = dict(n_paths=4, steps=8, batch=2, resolution=32, event_every=1000, preview_size=16,
                init_points=256, init="points", camera_every=4)
    return GenerateConfig.from_dict({**base, **kw})


def test_the_trainer_draws_from_the_guidances_pool_and_resumes_on_the_same_poses(tmp_path):
    box = trimesh.creation.box()
    straight = Counting(box, style="sketch")
    done = generate(tiny(), straight)
    for phase in (straight.seen[:4], straight.seen[4:]):
        assert len({k for batch in phase for k in batch}) <= 3
    ckpt = tmp_path / "ckpt.pt"
    cfg = tiny(checkpoint_every=4, checkpoint_path=str(ckpt), event_every=1)
    stop = threading.Event()
    generate(cfg, Counting(box, style="sketch"), on_event=lambda e: stop.set() if e.step == 4 else None,
             cancel=stop)
    resumed = Counting(box, style="sketch")
    again = generate(cfg, resumed, resume=ckpt)
    assert resumed.seen == straight.seen[4:]
    torch.testing.assert_close(again.art.points, done.art.points, atol=1e-6, rtol=0)
