"""Losses of the vector branch: structure loss behaviour and the perceptual losses' loading.

Perceptual models are tiny random-weight networks built here, saved in the layouts the real
weights come in, and loaded through ``core.weights`` like a user's files; nothing is
downloaded.
"""
import json

import numpy as np
import pytest
import math
import torch
from scipy.ndimage import gaussian_filter

from core.vector.losses import (ClipLoss, StructureLoss, VGGLoss, augment_pairs, build_loss, gaussian_blur,
                         scale_weights)
from core.vector.networks import ModifiedResNet, VGG16Features, load_clip, load_vgg16
from core.weights import WeightsMissing

H = W = 96


def line_image(x0, width=1.5, h=H, w=W):
    """White image with one soft vertical black line at column ``x0`` (differentiable)."""
    xs = torch.arange(w, dtype=torch.float32) + 0.5
    ink = torch.exp(-0.5 * ((xs - x0) / width) ** 2).expand(h, w)
    return (1.0 - ink).expand(1, 3, h, w).clone()


@pytest.fixture()
def no_weights(tmp_path, monkeypatch):
    """An environment where no model exists anywhere the resolver looks."""
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hub"))
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    monkeypatch.setenv("DREAM3DVG_WEIGHTS", str(tmp_path / "weights"))
    return tmp_path


def test_blur_matches_scipy():
    x = torch.rand(2, 1, 40, 33, dtype=torch.float64)
    for sigma in (0.7, 2.0, 4.5):
        ours = gaussian_blur(x, sigma).numpy()
        ref = np.stack([gaussian_filter(x[i, 0].numpy(), sigma, mode="constant", truncate=3.0)
                        for i in range(2)])[:, None]
        # scipy's radius is int(truncate*sigma + 0.5), ours ceil(3 sigma): same up to a tail.
        assert np.abs(ours - ref).max() < 2e-3


def test_blur_gradcheck():
    x = torch.rand(1, 1, 7, 6, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: gaussian_blur(t, 1.3), (x,))


def test_scale_weights_move_from_coarse_to_fine():
    for levels in (1, 3, 5):
        for p in (0.0, 0.3, 1.0):
            w = scale_weights(levels, p)
            assert w.shape == (levels,) and abs(float(w.sum()) - 1) < 1e-6 and bool((w > 0).all())
    assert int(scale_weights(5, 0.0).argmax()) == 4
    assert int(scale_weights(5, 1.0).argmax()) == 0
    early, late = scale_weights(5, 0.0), scale_weights(5, 1.0)
    assert early[-1] > late[-1] and early[0] < late[0]


@pytest.mark.parametrize("colour", [False, True])
def test_structure_zero_for_identical_images(colour):
    g = torch.Generator().manual_seed(0)
    img = torch.rand(3, 3, 64, 48, generator=g)
    loss = StructureLoss(colour=colour)
    for p in (0.0, 0.5, 1.0):
        parts = loss(img, img.clone(), p)
        assert float(parts["multiscale"]) == pytest.approx(0.0, abs=1e-7)
    # The line-distance term measures the rendered ink off the target's lines: exactly 0
    # when all ink sits on line pixels.
    hard = torch.ones(1, 3, 32, 32)
    hard[..., 10, 4:20] = 0.0
    parts = StructureLoss()(hard, hard.clone(), 0.5)
    assert float(sum(parts.values())) == pytest.approx(0.0, abs=1e-7)


@pytest.mark.parametrize("p", [0.0, 0.5, 1.0])
def test_structure_decreases_as_stroke_moves_onto_line(p):
    target = line_image(torch.tensor(48.0))
    loss = StructureLoss()
    values = []
    for offset in (36.0, 24.0, 12.0, 6.0, 3.0, 1.0, 0.0):
        x0 = torch.tensor(48.0 + offset, requires_grad=True)
        total = sum(loss(line_image(x0), target, p).values())
        total.backward()
        values.append(float(total.detach()))
        if offset > 0:  # the gradient pulls the stroke towards the line, from far and near
            assert float(x0.grad) > 0, (offset, float(x0.grad))
    assert all(a > b for a, b in zip(values, values[1:])), values


def test_structure_rejects_bad_shapes():
    with pytest.raises(ValueError, match="differ in shape"):
        StructureLoss()(torch.ones(1, 3, 8, 8), torch.ones(1, 3, 8, 9))
    with pytest.raises(ValueError, match="B, 3, H, W"):
        StructureLoss()(torch.ones(3, 8, 8), torch.ones(3, 8, 8))
    with pytest.raises(ValueError, match="loss must be one of"):
        build_loss("lpips")


def test_augmentations_warp_both_images_alike():
    g = torch.Generator().manual_seed(3)
    img = torch.rand(2, 3, 80, 80, generator=g)
    pairs = augment_pairs(img, img.clone(), 4, 64, g)
    assert len(pairs) == 5
    for a, b in pairs:
        assert a.shape == (2, 3, 64, 64) and torch.equal(a, b)
    # A white image stays white under the warps (fill is white); the warps differ.
    white = augment_pairs(torch.ones(1, 3, 50, 50), torch.ones(1, 3, 50, 50), 3, 32, g)
    assert all(torch.allclose(a, torch.ones_like(a), atol=1e-6) for a, _ in white)
    assert not torch.allclose(pairs[1][0], pairs[2][0])


def tiny_resnet():
    torch.manual_seed(0)
    return ModifiedResNet(layers=(1, 2, 1, 1), width=8, output_dim=16, heads=4, image_size=64).eval()


def test_clip_rn_loads_open_clip_file_through_weights(tmp_path, no_weights):
    from safetensors.torch import save_file

    model = tiny_resnet()
    folder = tmp_path / "rn"
    folder.mkdir()
    state = {"visual." + k: v.contiguous() for k, v in model.state_dict().items()}
    state["logit_scale"] = torch.tensor(1.0)  # text-side entries of a full CLIP are skipped
    save_file(state, str(folder / "open_clip_model.safetensors"))
    loaded = load_clip(str(folder))
    x = torch.rand(2, 3, 64, 64)
    assert torch.allclose(loaded(x), model(x), atol=1e-6)
    assert all(not p.requires_grad for p in loaded.parameters())

    loss = ClipLoss(loaded, n_aug=4, seed=0)
    target = line_image(torch.tensor(40.0), h=72, w=72).expand(2, -1, -1, -1)
    render = line_image(torch.tensor(30.0), h=72, w=72).expand(2, -1, -1, -1).clone().requires_grad_(True)
    value = loss(render, target)["clip"]
    value.backward()
    assert torch.isfinite(value) and 0.0 <= float(value.detach()) <= 2.0
    assert torch.isfinite(render.grad).all() and float(render.grad.abs().sum()) > 0
    assert float(ClipLoss(loaded)(target, target.clone())["clip"]) == pytest.approx(0.0, abs=1e-5)


def test_clip_rn_loads_torchscript_archive(tmp_path, no_weights):
    model = tiny_resnet()
    path = tmp_path / "RN101.pt"
    torch.jit.trace(model, torch.rand(1, 3, 64, 64)).save(str(path))
    loaded = load_clip(str(path))
    x = torch.rand(1, 3, 64, 64)
    assert torch.allclose(loaded(x), model(x), atol=1e-6)


def test_rn101_architecture_is_inferred_from_its_state_dict():
    rn101 = ModifiedResNet()  # the real RN101 shape with random weights
    rebuilt = ModifiedResNet.from_state_dict(rn101.state_dict())
    assert [len(getattr(rebuilt, f"layer{i}")) for i in range(1, 5)] == [3, 4, 23, 3]
    assert rebuilt.attnpool.heads == 32 and rebuilt.image_size == 224
    assert sum(p.numel() for p in rebuilt.parameters()) == sum(p.numel() for p in rn101.parameters())


def test_clip_vit_from_hugging_face_folder(tmp_path, no_weights):
    from transformers import CLIPConfig, CLIPModel

    cfg = CLIPConfig(text_config={"hidden_size": 16, "intermediate_size": 32, "num_hidden_layers": 1,
                                  "num_attention_heads": 2, "vocab_size": 50, "max_position_embeddings": 16},
                     vision_config={"hidden_size": 16, "intermediate_size": 32, "num_hidden_layers": 1,
                                    "num_attention_heads": 2, "image_size": 32, "patch_size": 8},
                     projection_dim=8)
    torch.manual_seed(0)
    folder = tmp_path / "vit"
    CLIPModel(cfg).save_pretrained(str(folder))
    (folder / "vocab.json").write_text(json.dumps({"a": 0}))
    (folder / "merges.txt").write_text("#version: 0.2\n")
    model = load_clip(str(folder))
    render = torch.rand(1, 3, 40, 40, requires_grad=True)
    value = ClipLoss(model)(render, torch.rand(1, 3, 40, 40))["clip"]
    value.backward()
    assert torch.isfinite(value) and torch.isfinite(render.grad).all()
    assert float(render.grad.abs().sum()) > 0


def test_vgg_loads_torchvision_file_through_weights(tmp_path, no_weights):
    torch.manual_seed(0)
    vgg = VGG16Features(channels=(4, 6, 8, 8, 8)).eval()
    state = {k: v for k, v in vgg.state_dict().items()}
    state["classifier.0.weight"] = torch.zeros(2, 2)  # the head is ignored
    path = tmp_path / "vgg16-397923af.pth"
    torch.save(state, path)
    loaded = load_vgg16(str(path))
    x = torch.rand(1, 3, 48, 48)
    for a, b in zip(loaded(x), vgg(x)):
        assert torch.allclose(a, b, atol=1e-6)
    assert [t.shape[1] for t in loaded(x)] == [4, 6, 8, 8, 8]
    render = torch.rand(2, 3, 48, 48, requires_grad=True)
    loss = VGGLoss(loaded)
    value = loss(render, torch.rand(2, 3, 48, 48))["vgg"]
    value.backward()
    assert torch.isfinite(value) and float(value.detach()) > 0 and float(render.grad.abs().sum()) > 0
    assert float(loss(x, x.clone())["vgg"]) == pytest.approx(0.0, abs=1e-7)


def test_missing_weights_raise_weights_missing(no_weights):
    with pytest.raises(WeightsMissing, match="CLIP RN101"):
        build_loss("clip")
    with pytest.raises(WeightsMissing, match="VGG16"):
        load_vgg16()
    with pytest.raises(WeightsMissing):
        load_clip("openai/clip-vit-base-patch32")


def test_sunk_penalty_pushes_only_samples_just_under_the_surface():
    """A flat front surface at depth 3 (closed form): a sample 0.01 behind it costs
    0.01 + margin and its gradient points to the camera; one in front and one far behind
    (genuinely occluded) cost nothing; outside the covered pixels nothing either."""
    from core.camera import Camera
    from core.vector.losses import sunk_penalty

    cam = Camera.look_at((0.0, 0.0, 3.5), (0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), width=32, height=32)
    covered = torch.zeros(32, 32)
    covered[:, :16] = 1.0  # the left half of the image holds the surface

    def depth_fn(camera):
        return torch.full((32, 32), 3.0) * covered, covered

    left = cam.eye + 3.0 * np.array([0.0, 0.0, -1.0]) + np.array([-0.1, 0.0, 0.0])  # depth 3, left half
    offsets = [0.01, -0.01, 0.3]  # behind, in front, far behind (along the viewing axis)
    pts = torch.tensor(np.array([left + [0.0, 0.0, -o] for o in offsets] +
                                [left + [0.2, 0.0, -0.01]]), requires_grad=True)
    xy, z = cam.project(pts.detach().numpy())
    assert xy[0, 0] < 16 <= xy[3, 0]  # the last sample projects onto the empty half
    loss = sunk_penalty(pts, [cam], depth_fn, band=0.05, margin=0.002)
    assert float(loss.detach()) == pytest.approx((0.01 + 0.002) / 4, rel=1e-6)
    loss.backward()
    grad = pts.grad.numpy()
    assert np.allclose(grad[1:], 0.0)
    toward_camera = (cam.eye - pts.detach().numpy()[0]) / np.linalg.norm(cam.eye - pts.detach().numpy()[0])
    assert np.dot(-grad[0], toward_camera) > 0  # descent moves the sunk sample out


def test_bend_penalty_is_zero_for_straight_strokes_and_grows_with_curling():
    from core.vector.losses import bend_penalty

    straight = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]]])
    # A symmetric arc: second differences (1, .3) - 0 ... closed form 2 * 0.09 / L^2.
    arc = torch.tensor([[[0.0, 0, 0], [1, 0.3, 0], [2, 0.3, 0], [3, 0, 0]]])
    hairpin = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [1, 0.01, 0], [0, 0.01, 0]]])
    length = 2 * math.hypot(1.0, 0.3) + 1.0
    assert float(bend_penalty(straight)) == 0.0
    assert math.isclose(float(bend_penalty(arc)), 2 * 0.09 / length ** 2, rel_tol=1e-5)
    assert float(bend_penalty(hairpin)) > 20 * float(bend_penalty(arc))
    # Scale-free: the same shape twice as large costs the same.
    assert math.isclose(float(bend_penalty(2 * arc)), float(bend_penalty(arc)), rel_tol=1e-5)
    # Several segments per path: the mean over segments (the arc, then a straight one), the
    # kink where they meet, P2 - 2 P3 + P4 = (0, 0.3, 0), shared half and half.
    two = torch.cat([arc, straight[:, 1:] + torch.tensor([3.0, 0, 0])], 1)
    assert two.shape == (1, 7, 3)
    want = 0.5 * ((2 * 0.09 + 0.5 * 0.09) / length ** 2 + 0.5 * 0.09 / 3.0 ** 2)
    assert math.isclose(float(bend_penalty(two)), want, rel_tol=1e-5)
    # Two straight, evenly spaced arms folded back at their joint: only the joint bends,
    # (2 a)^2 over (3 a)^2 per arm, half of it each.
    folded = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [2, 0, 0], [1, 0, 0], [0, 0, 0]]])
    assert math.isclose(float(bend_penalty(folded)), 0.5 * 4 / 9, rel_tol=1e-5)
    assert float(bend_penalty(torch.linspace(0, 6, 7)[None, :, None].expand(1, 7, 3).contiguous())) == 0.0
