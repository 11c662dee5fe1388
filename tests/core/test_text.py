"""TextGuidance on tiny random-weight SD models saved in the real diffusers layout and loaded
through core.weights, the loader users hit."""
import warnings

import numpy as np
import pytest
import torch

from core import weights as W
from core.camera import orbit_camera
from core.guidance import diffusion as dm
from core.guidance.text import IsmConfig, TextGaussiansConfig, TextGuidance, TextRuntimeConfig
from core.training.config import ProgressConfig, ScheduleConfig, StartConfig
from diffusion_fixtures import random_models, save_models

RES = 32  # tiny VAE halves, tiny UNet halves once: latents 16 x 16


TINY_UNET = dict(sample_size=8, block_out_channels=(32, 64), layers_per_block=1,
                 down_block_types=("CrossAttnDownBlock2D", "DownBlock2D"),
                 up_block_types=("UpBlock2D", "CrossAttnUpBlock2D"), cross_attention_dim=32,
                 attention_head_dim=8, norm_num_groups=32)
TINY_VAE = dict(block_out_channels=(32, 32), latent_channels=4, layers_per_block=1, norm_num_groups=32,
                down_block_types=("DownEncoderBlock2D",) * 2, up_block_types=("UpDecoderBlock2D",) * 2,
                sample_size=RES)
TINY_TEXT = dict(hidden_size=32, intermediate_size=37, num_hidden_layers=2, num_attention_heads=4,
                 max_position_embeddings=77, projection_dim=32)


@pytest.fixture(scope="session")
def tiny_weights(tmp_path_factory):
    """A user weights folder holding the tiny model under the default hub id's name."""
    root = tmp_path_factory.mktemp("weights")
    models = random_models(TINY_UNET, TINY_VAE, TINY_TEXT, root / "raw_tokenizer")
    save_models(models, root / "stabilityai" / "stable-diffusion-2-1-base")
    return root


@pytest.fixture(autouse=True)
def one_thread():
    """Tiny models: one thread is ~20x faster than two on a shared, loaded CPU (OpenMP spin)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def offline(no_network, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")


def few(**kw) -> TextGaussiansConfig:
    """The test's few Gaussians, with ``kw`` of their other settings."""
    return TextGaussiansConfig(n_gaussians=300, **kw)


def make(tiny_weights, **kw):
    args = dict(runtime=TextRuntimeConfig(weights_dir=tiny_weights, device="cpu"), resolution=RES, gaussians=few(),
                seed=0)
    args.update(kw)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return TextGuidance("a cat", **args)


def cams(n=2, size=RES, az0=0.0):
    return [orbit_camera(4.0, az0 + 90.0 * i, 75.0, 0.5, size, size) for i in range(n)]


def test_loads_through_weights_and_gives_targets(tiny_weights, offline):
    g = make(tiny_weights)
    assert g.models.unet.config.cross_attention_dim == 32  # the tiny model, not something else
    before = {k: v.detach().clone() for k, v in g.gaussians.tensors().items()}
    with pytest.warns(RuntimeWarning, match=r"on the CPU: \d+\.\d s per step measured"):
        out = g.targets(cams(2, size=48), 0.0)
    assert out.shape == (2, 3, 48, 48) and out.dtype == torch.float32
    assert float(out.min()) >= 0 and float(out.max()) <= 1
    assert 700 <= g.last_step["t"] <= 900 and g.last_step["s"] == g.last_step["t"] - 80
    moved = [k for k, v in g.gaussians.tensors().items() if not torch.equal(v.detach(), before[k])]
    assert "means" in moved and "sh_dc" in moved
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the CPU warning comes once
        g.targets(cams(1), 0.5)
    assert 300 <= g.last_step["t"] <= 540
    depth, alpha = g.depth(cams(1)[0])
    assert depth.shape == alpha.shape == (RES, RES) and float(alpha.max()) > 0
    pts = g.initial_points(50, torch.Generator().manual_seed(0))
    assert pts.shape == (50, 3) and np.all(np.linalg.norm(pts, axis=1) <= 1.0)


def test_non_square_cameras_get_the_centre_crop(tiny_weights):
    g = make(tiny_weights, ism=IsmConfig(bg_augment=0.0))
    wide = [orbit_camera(4.0, 30.0, 75.0, 0.5, 40, 24)]
    assert g.targets(wide, 0.2).shape == (1, 3, 24, 40)
    with pytest.raises(ValueError, match="one image size"):
        g.targets([wide[0], cams(1)[0]], 0.2)


def test_bad_input(tiny_weights):
    for prompt in ("", "   "):
        with pytest.raises(ValueError, match="non-empty prompt"):
            TextGuidance(prompt, runtime=TextRuntimeConfig(weights_dir=tiny_weights, device="cpu"))
    with pytest.raises(ValueError, match="style"):
        make(tiny_weights, style="oil")
    with pytest.raises(ValueError, match="multiple of 4"):
        make(tiny_weights, resolution=30)
    with pytest.raises(ValueError, match="mode"):
        make(tiny_weights, mode="both")


def test_offline_without_weights_no_network(tmp_path, monkeypatch, offline):
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hf"))
    monkeypatch.delenv("DREAM3DVG_WEIGHTS", raising=False)
    with pytest.raises(W.WeightsMissing) as err:
        TextGuidance("a cat", runtime=TextRuntimeConfig(device="cpu", allow_download=True))
    assert str(err.value).startswith("Stable Diffusion (diffusers format) "
                                     "'stabilityai/stable-diffusion-2-1-base' is not available locally.")
    assert "hf download stabilityai/stable-diffusion-2-1-base" in str(err.value)


def test_corrupt_real_layout_is_detected(tiny_weights, tmp_path):
    import shutil
    sd = tmp_path / "sd"
    shutil.copytree(tiny_weights / "stabilityai" / "stable-diffusion-2-1-base", sd)
    assert W.resolve_model(sd, "stable-diffusion") == sd
    weights = sd / "unet" / "diffusion_pytorch_model.safetensors"
    weights.write_bytes(weights.read_bytes()[:-1000])
    with pytest.raises(W.WeightsCorrupt, match="diffusion_pytorch_model.safetensors is truncated"):
        TextGuidance("a cat", runtime=TextRuntimeConfig(model=str(sd), device="cpu"))
    shutil.copy(tiny_weights / "stabilityai" / "stable-diffusion-2-1-base" / "unet" / weights.name, weights)
    (sd / "unet" / "config.json").unlink()
    with pytest.raises(W.WeightsCorrupt, match="unet/config.json is missing"):
        TextGuidance("a cat", runtime=TextRuntimeConfig(model=str(sd), device="cpu"))


def test_view_prompts_follow_azimuth(tiny_weights):
    g = make(tiny_weights)
    front = orbit_camera(4.0, g.config.ism.front_azimuth_deg, 75.0, 0.5, RES, RES)
    back = orbit_camera(4.0, g.config.ism.front_azimuth_deg + 180.0, 75.0, 0.5, RES, RES)
    side = orbit_camera(4.0, g.config.ism.front_azimuth_deg + 90.0, 75.0, 0.5, RES, RES)
    e = g.view_embeddings([front, side, back], g.emb_views)
    for i in range(3):
        assert torch.allclose(e[i], g.emb_views[i], atol=1e-6)
    assert not torch.allclose(g.emb_views[0], g.emb_views[2])


def test_state_dict_round_trip_continues_identically(tiny_weights):
    a = make(tiny_weights)
    a.targets(cams(2), 0.1)
    state = a.state_dict()
    b = make(tiny_weights, seed=5)
    b.load_state_dict(state)
    for k, v in a.gaussians.tensors().items():
        assert torch.equal(v.detach(), getattr(b.gaussians, k).detach())
    ta, tb = a.targets(cams(2, az0=10.0), 0.2), b.targets(cams(2, az0=10.0), 0.2)
    assert torch.allclose(ta, tb, atol=1e-5)
    for k, v in a.gaussians.tensors().items():
        assert torch.allclose(v.detach(), getattr(b.gaussians, k).detach(), atol=1e-6)


def test_sequential_mode_pretrains_then_keeps_gaussians(tiny_weights):
    g = make(tiny_weights, mode="sequential", pretrain_steps=2)
    start = g.gaussians.means.detach().clone()
    g.targets(cams(1), 0.0)
    assert g.pretrained and g.step_count == 2
    after = g.gaussians.means.detach().clone()
    assert not torch.equal(start, after)
    g.targets(cams(1), 0.5)
    assert torch.equal(after, g.gaussians.means.detach()) and g.step_count == 2


def test_mesh_init(tiny_weights):
    import trimesh
    mesh = trimesh.creation.box(extents=(2.0, 1.0, 0.5))
    mesh.apply_translation((5.0, 0, 0))
    g = make(tiny_weights, gaussians=few(init=mesh))
    assert np.allclose(g.transform[:3, 3], (5.0, 0, 0))
    assert float(g.gaussians.means.detach().norm(dim=1).max()) <= 1.0
    assert torch.allclose(g.gaussians.opacities(), torch.full((g.gaussians.n,), 0.1), atol=1e-5)


def test_joint_run_with_the_trainer_uses_x0_star(tiny_weights, monkeypatch):
    trainer = pytest.importorskip("core.training.trainer")
    initial_paths = pytest.importorskip("core.training.initial")
    g = make(tiny_weights, ism=IsmConfig(bg_augment=0.0))
    returned, x0_stars, loss_targets = [], [], []
    real_targets, real_x0 = g.targets, dm.scheduled_x0

    def spy_targets(cameras, p):
        out = real_targets(cameras, p)
        returned.append(out)
        return out

    def spy_x0(*a, **k):
        x = real_x0(*a, **k)
        x0_stars.append(x)
        return x

    real_build = trainer.build_loss

    def spy_build(*a, **k):
        fn = real_build(*a, **k)

        def wrapped(render, target, p):
            loss_targets.append(target)
            return fn(render, target, p)
        return wrapped

    initial = []
    real_init = initial_paths.init_from_points

    def spy_init(*a, **k):
        art = real_init(*a, **k)
        initial.append(art.points.detach().clone())
        return art

    monkeypatch.setattr(g, "targets", spy_targets)
    monkeypatch.setattr(dm, "scheduled_x0", spy_x0)
    monkeypatch.setattr(trainer, "build_loss", spy_build)
    monkeypatch.setattr(initial_paths, "init_from_points", spy_init)
    g_before = g.gaussians.means.detach().clone()
    config = trainer.GenerateConfig(n_paths=4, schedule=ScheduleConfig(steps=5, batch=2, resolution=RES),
                                    start=StartConfig(init_points=64),
                                    progress=ProgressConfig(event_every=5, preview_size=16))
    result = trainer.generate(config, g)
    assert result.step == 5 and len(returned) == 5 and len(loss_targets) == 5
    assert not torch.equal(g_before, g.gaussians.means.detach())  # the Gaussians moved
    final = torch.as_tensor(np.asarray(result.art.points), dtype=initial[0].dtype)
    assert float((final - initial[0]).abs().max()) > 1e-6  # ... and so did the curves
    assert result.gaussians is not None and result.gaussians["means"].shape[0] == g.gaussians.n
    for target, out, x0 in zip(loss_targets, returned, x0_stars):
        assert target is out  # the curves' loss sees exactly what targets() returned ...
        assert torch.allclose(out, g._decode(x0), atol=1e-5)  # ... the decoded x0* (white bg)
    # ... which is not the raw Gaussian render of those views.
    from core.gaussians import render
    views = cams(2)
    with torch.no_grad():
        raw = torch.stack([render(g.gaussians, c)["rgb"] for c in views])
    assert float((g.targets(views, 1.0) - raw).abs().mean()) > 1e-3


def test_sphere_ellipsoid_and_gaussian_inits(tiny_weights):
    sphere = make(tiny_weights, gaussians=few(init="sphere", init_radius=0.5)).gaussians.means.detach()
    assert float(sphere.norm(dim=1).max()) <= 0.5 + 1e-6 and float(sphere.norm(dim=1).max()) > 0.45
    ell = make(tiny_weights, gaussians=few(init="ellipsoid", init_radii=(0.2, 0.3, 0.6))).gaussians.means.detach()
    assert float((ell / torch.tensor([0.2, 0.3, 0.6])).norm(dim=1).max()) <= 1 + 1e-6
    assert float(ell[:, 2].abs().max()) > 0.5 and float(ell[:, 0].abs().max()) <= 0.2 + 1e-6
    far = make(tiny_weights).gaussians.clone()
    far.means = far.means * 10 + 3.0
    g = make(tiny_weights, gaussians=few(init=far))
    assert float(g.gaussians.means.detach().norm(dim=1).max()) == pytest.approx(0.9, abs=1e-4)
    back = g.gaussians.means.detach().double().numpy() @ g.transform[:3, :3].T + g.transform[:3, 3]
    assert np.allclose(back, far.means.double().numpy(), atol=1e-4)
    with pytest.raises(ValueError, match="init must be"):
        make(tiny_weights, gaussians=few(init="cube"))


@pytest.mark.parametrize("x0_from", ["t", "s"])
def test_x0_star_is_taken_from_x_t_or_x_s(tiny_weights, monkeypatch, x0_from):
    g = make(tiny_weights, ism=IsmConfig(x0_from=x0_from, bg_augment=0.0))
    seen = {}
    real_points, real_x0 = dm.interval_points, dm.scheduled_x0
    monkeypatch.setattr(dm, "interval_points", lambda *a, **k: seen.setdefault("pts", real_points(*a, **k)))
    monkeypatch.setattr(dm, "scheduled_x0", lambda *a, **k: seen.setdefault("args", a) and real_x0(*a, **k))
    g.targets(cams(1), 0.4)
    pts, args = seen["pts"], seen["args"]
    assert args[0] is (pts.x_t if x0_from == "t" else pts.x_s)
    assert float(args[4]) == pytest.approx(float(g.abar[pts.t if x0_from == "t" else pts.s]))
    assert args[5] == pts.t  # the CFG schedule follows t either way
