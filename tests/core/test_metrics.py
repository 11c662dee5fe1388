"""Metrics: chamfer against closed-form shifts, the oracle's own accuracy, adjacency,
AlexNet-LPIPS from local state dicts, and the whole evaluation on Suzanne."""
import json
import math

import numpy as np
import pytest
import torch

from core.camera import test_views as make_test_views
from core.guidance.raycast import point_visibility
from core.training.metrics import (STYLE_SUFFIX, AlexLPIPS, adjacent_pairs, chamfer_px, drawn_pieces, evaluate,
                          ink_mask, load_alex_lpips)
from core.vector.paths import VectorArt, bezier
from core.visibility import VisibilityEvaluator

from visibility_scenes import arc_strokes, sphere, surface_strokes, suzanne


@pytest.fixture(scope="module")
def suzanne_mesh(tmp_path_factory):
    return suzanne(tmp_path_factory.mktemp("suzanne"))


@pytest.fixture
def no_weights(tmp_path, monkeypatch):
    """Every weights location points at an empty folder."""
    monkeypatch.setenv("DREAM3DVG_WEIGHTS", str(tmp_path / "weights"))
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hub"))
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")


class Oracle:
    """An occluder that answers with exact ray casting."""

    def __init__(self, mesh):
        self.mesh = mesh

    def visible(self, points, eye):
        return point_visibility(self.mesh, points, eye)


# -- chamfer ---------------------------------------------------------------------------------

def _drawing(h=64, w=64):
    img = np.zeros((h, w), bool)
    img[20, 10:50] = True            # a horizontal line
    rr = np.arange(64)
    img[rr[15:45], 30] = True         # a vertical one
    return img


def test_chamfer_of_a_drawing_with_itself_is_zero():
    d = _drawing()
    assert chamfer_px(d, d) == 0.0
    assert chamfer_px(np.zeros((8, 8), bool), np.zeros((8, 8), bool)) == 0.0


@pytest.mark.parametrize("shift", [1, 3, 5])
def test_chamfer_of_a_line_shifted_across_itself_is_the_shift(shift):
    a = np.zeros((64, 64), bool)
    a[20, 10:50] = True
    b = np.roll(a, shift, axis=0)
    # Every pixel of one line is exactly `shift` from the other (same length, parallel).
    assert chamfer_px(a, b) == pytest.approx(shift, abs=1e-9)


def test_chamfer_of_a_shifted_drawing_is_about_the_shift():
    d = _drawing()
    moved = np.roll(np.roll(d, 3, axis=0), 4, axis=1)  # 5 px diagonal shift
    value = chamfer_px(d, moved)
    assert 2.0 < value <= 5.0 + 1e-9  # lines slide along themselves: at most the shift


def test_chamfer_edge_cases():
    d = _drawing()
    assert chamfer_px(d, np.zeros_like(d)) == pytest.approx(math.hypot(64, 64))
    with pytest.raises(ValueError):
        chamfer_px(d, d[:10])


def test_ink_mask_reads_dark_pixels():
    img = torch.ones(3, 4, 4)
    img[:, 1, 2] = 0.0
    img[:, 2, 2] = 0.6
    m = ink_mask(img)
    assert m[1, 2] and not m[2, 2] and m.sum() == 1
    with pytest.raises(ValueError):
        ink_mask(torch.ones(2, 4, 4))


# -- adjacency -------------------------------------------------------------------------------

def test_drawn_pieces_are_the_visible_runs_of_each_stroke():
    """Arcs crossing the sphere's silhouette, verdicts by exact ray casting: the drawn pieces
    pass through every visible sample, lie where rays reach them (up to the half sample
    spacing at each cut) and leave out the hidden samples."""
    mesh, cam, k = sphere(), make_test_views(128, 128)[0], 32
    rng = np.random.default_rng(4)
    art = arc_strokes(30, rng, float_max=0.0, degrees=(120, 160))
    res = VisibilityEvaluator(art, occluder=Oracle(mesh), k=k)(cam)
    assert 0.2 < res.sample_visible.mean() < 0.8
    pieces = drawn_pieces(art, res)
    dense = bezier(pieces.points.double()[:, None], torch.linspace(0, 1, 400, dtype=torch.float64))
    dense = dense.reshape(-1, 3).numpy()
    assert point_visibility(mesh, dense, cam.eye).mean() > 0.95
    samples = art.sample(k).double().numpy()
    gap = np.linalg.norm(samples[..., None, :] - dense[None, None], axis=-1).min(-1)
    assert gap[res.sample_visible].max() < 1e-2
    # A hidden sample with hidden neighbours lies inside a hidden run: nothing is drawn there.
    hidden = ~res.sample_visible
    inner = hidden & np.roll(hidden, 1, 1) & np.roll(hidden, -1, 1)
    inner[:, [0, -1]] = False
    assert inner.sum() > 50 and gap[inner].min() > 0.02
    whole = drawn_pieces(art, res.__class__(**{**res.__dict__, "sample_visible": np.ones_like(hidden)}))
    assert whole.n_paths == art.n_paths and torch.allclose(whole.points.double(), art.points.double(), atol=1e-6)


def test_adjacent_pairs_follow_each_ring():
    views = make_test_views(64, 64)
    pairs = adjacent_pairs(views)
    assert len(pairs) == 16
    for i, j in pairs:
        a, b = views[i].eye, views[j].eye
        assert a[2] == pytest.approx(b[2])  # same ring
        cos = np.dot(a[:2], b[:2]) / (np.linalg.norm(a[:2]) * np.linalg.norm(b[:2]))
        assert math.degrees(math.acos(np.clip(cos, -1, 1))) == pytest.approx(45.0, abs=1e-6)


# -- AlexNet LPIPS -------------------------------------------------------------------------

def _fake_lpips_files(folder):
    """State dicts with torchvision's AlexNet layout and LPIPS' head names, random values."""
    gen = torch.Generator().manual_seed(0)
    ref = AlexLPIPS()
    alex = {}
    for j, idx in enumerate((0, 3, 6, 8, 10)):
        conv = ref.convs[j]
        alex[f"features.{idx}.weight"] = torch.randn(conv.weight.shape, generator=gen) * 0.05
        alex[f"features.{idx}.bias"] = torch.zeros(conv.bias.shape)
    alex["classifier.1.weight"] = torch.zeros(2, 2)  # ignored parts of the full network
    heads = {f"lin{j}.model.1.weight": torch.rand(ref.lins[j].weight.shape, generator=gen)
             for j in range(5)}
    pa, ph = folder / "alexnet-owt-7be5be79.pth", folder / "alex.pth"
    torch.save(alex, pa)
    torch.save(heads, ph)
    return pa, ph


def test_alex_lpips_from_local_files(tmp_path):
    pa, ph = _fake_lpips_files(tmp_path)
    lpips = load_alex_lpips(pa, ph)
    gen = torch.Generator().manual_seed(1)
    x = torch.rand(2, 3, 64, 64, generator=gen)
    y = torch.rand(2, 3, 64, 64, generator=gen)
    assert torch.allclose(lpips(x, x), torch.zeros(2), atol=1e-7)
    d = lpips(x, y)
    assert torch.all(d > 0)
    assert torch.allclose(d, lpips(y, x), atol=1e-6)
    # A small change is closer than a big one.
    assert lpips(x, (x + 0.02).clamp(0, 1)).mean() < lpips(x, 1 - x).mean()
    with pytest.raises(ValueError, match="AlexNet"):
        AlexLPIPS.from_state_dicts({}, torch.load(ph))


def _tiny_clip(folder):
    """A random CLIPModel of a few kB with a letters-only BPE vocabulary, saved as a folder."""
    from transformers import CLIPConfig, CLIPModel

    cfg = CLIPConfig(text_config=dict(vocab_size=54, hidden_size=32, intermediate_size=37, num_hidden_layers=1,
                                      num_attention_heads=2, max_position_embeddings=77,
                                      bos_token_id=0, eos_token_id=1, pad_token_id=1),
                     vision_config=dict(hidden_size=32, intermediate_size=37, num_hidden_layers=1,
                                        num_attention_heads=2, image_size=32, patch_size=8),
                     projection_dim=16)
    torch.manual_seed(0)
    CLIPModel(cfg).save_pretrained(folder)
    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    for c in "abcdefghijklmnopqrstuvwxyz":
        vocab[c], vocab[c + "</w>"] = len(vocab), len(vocab) + 1
    (folder / "vocab.json").write_text(json.dumps(vocab))
    (folder / "merges.txt").write_text("#version: 0.2\n")
    return folder


def test_clip_text_score_is_the_models_own_cosine(tmp_path):
    """Against CLIPModel's forward: logits_per_image / logit_scale is the same cosine."""
    import torch.nn.functional as F

    from core.training.metrics import ClipTextScore

    scorer = ClipTextScore.load(_tiny_clip(tmp_path / "clip"))
    images = torch.rand(3, 3, 64, 64, generator=torch.Generator().manual_seed(0))
    got = scorer(images, "a monkey")
    x = F.interpolate(images, size=(32, 32), mode="bicubic", align_corners=False, antialias=True).clamp(0, 1)
    x = (x - torch.tensor(scorer.mean).view(1, 3, 1, 1)) / torch.tensor(scorer.std).view(1, 3, 1, 1)
    tokens = scorer.tokenizer(["a monkey"], return_tensors="pt", padding=True)
    with torch.no_grad():
        out = scorer.model(input_ids=tokens["input_ids"], attention_mask=tokens["attention_mask"], pixel_values=x)
    assert torch.allclose(got, out.logits_per_image[:, 0] / scorer.model.logit_scale.exp(), atol=1e-5)


def test_evaluate_uses_local_clip_and_lpips(tmp_path, suzanne_mesh, no_weights):
    pa, ph = _fake_lpips_files(tmp_path)
    art = surface_strokes(suzanne_mesh, 6, np.random.default_rng(0))
    out = evaluate(art, suzanne_mesh, cameras=make_test_views(64, 64)[:3], prompt="a monkey",
                   clip_model=str(_tiny_clip(tmp_path / "clip")), lpips_weights=(pa, ph))
    assert isinstance(out["clip_text"], float) and -1.0 <= out["clip_text"] <= 1.0
    assert isinstance(out["alpips"], float) and out["alpips"] >= 0.0
    assert out["unavailable"] == {}


def test_missing_weights_are_reported_not_downloaded(suzanne_mesh, no_weights):
    art = surface_strokes(suzanne_mesh, 6, np.random.default_rng(0))
    out = evaluate(art, suzanne_mesh, cameras=make_test_views(64, 64)[:2], prompt="a monkey")
    assert out["clip_text"] is None and out["alpips"] is None
    assert "CLIP" in out["unavailable"]["clip_text"]
    assert "alex" in out["unavailable"]["alpips"].lower()


# -- the evaluation --------------------------------------------------------------------------

def test_visibility_accuracy_of_the_oracle_is_one(suzanne_mesh, no_weights):
    art = surface_strokes(suzanne_mesh, 20, np.random.default_rng(1), float_max=0.04)
    out = evaluate(art, suzanne_mesh, cameras=make_test_views(128, 128)[::3], occluder=Oracle(suzanne_mesh),
                   min_piece=0.0)
    assert out["mean"]["visibility_accuracy"] == 1.0
    assert out["mean"]["curve_accuracy"] == 1.0
    assert out["adjacent"]["flip_rate"] == out["adjacent"]["oracle_flip_rate"]


def test_evaluate_on_suzanne_is_json_and_complete(suzanne_mesh, no_weights):
    art = surface_strokes(suzanne_mesh, 24, np.random.default_rng(2), float_max=0.02)
    out = evaluate(art, suzanne_mesh, resolution=128)
    json.dumps(out)  # json-able as it is
    assert len(out["views"]) == 16 and len(out["adjacent"]["pairs"]) == 16
    m = out["mean"]
    assert 0.9 <= m["visibility_accuracy"] <= 1.0 and 0.0 < m["chamfer_px"] < 128
    assert out["adjacent"]["reference_adjacent_chamfer_px"] > 0
    assert out["unavailable"]["clip_text"] == "no prompt given"


def test_chamfer_rewards_strokes_on_the_outline(no_weights):
    """Arcs drawn on the sphere's silhouette circle of view 0 score about a pixel; the same
    number of arcs scattered over the sphere score many pixels."""
    mesh = sphere()
    cam = make_test_views(256, 256)[0]
    eye = cam.eye / np.linalg.norm(cam.eye)
    d = np.linalg.norm(cam.eye)
    centre, radius = eye / d, math.sqrt(1 - 1 / d ** 2)  # the tangent circle seen from the eye
    u = np.cross(eye, [0.0, 0.0, 1.0])
    u /= np.linalg.norm(u)
    v = np.cross(eye, u)
    h = 4 / 3 * math.tan(math.pi / 8) * radius
    ctrl = []
    for q in range(4):
        a0, a1 = q * math.pi / 2, (q + 1) * math.pi / 2
        p0 = centre + radius * (math.cos(a0) * u + math.sin(a0) * v)
        p1 = centre + radius * (math.cos(a1) * u + math.sin(a1) * v)
        t0 = -math.sin(a0) * u + math.cos(a0) * v
        t1 = -math.sin(a1) * u + math.cos(a1) * v
        ctrl.append([p0 * 1.002, (p0 + h * t0) * 1.002, (p1 - h * t1) * 1.002, p1 * 1.002])
    outline = VectorArt(torch.tensor(np.array(ctrl), dtype=torch.float32))
    good = evaluate(outline, mesh, cameras=[cam], occluder=Oracle(mesh))["mean"]["chamfer_px"]
    scattered = arc_strokes(4, np.random.default_rng(3), float_max=0.0)
    bad = evaluate(scattered, mesh, cameras=[cam], occluder=Oracle(mesh))["mean"]["chamfer_px"]
    assert good < 2.0
    assert bad > 4 * good


def test_style_suffixes_are_the_papers():
    assert STYLE_SUFFIX["sketch"] == "minimal 2d line drawing, on a white background, black and white"
    assert STYLE_SUFFIX["icon"] == "minimal 2d vector art, linear color"
