"""core.weights: where models are looked up, offline behaviour, corrupt-download detection."""
import json
import struct

import pytest
import torch
from safetensors.torch import save_file

from core import weights as W

SD = "stabilityai/stable-diffusion-2-1-base"


@pytest.fixture
def clean_env(tmp_path, monkeypatch):
    """An empty HF cache and torch home, no user weights folder, offline."""
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hf"))
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    monkeypatch.delenv("DREAM3DVG_WEIGHTS", raising=False)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    return tmp_path


def write_sd_folder(root):
    """A minimal but complete diffusers SD layout (tiny tensors; the checks are format-level)."""
    root.mkdir(parents=True, exist_ok=True)
    index = {"_class_name": "StableDiffusionPipeline", "unet": ["diffusers", "UNet2DConditionModel"],
             "vae": ["diffusers", "AutoencoderKL"], "text_encoder": ["transformers", "CLIPTextModel"],
             "tokenizer": ["transformers", "CLIPTokenizer"], "scheduler": ["diffusers", "DDIMScheduler"],
             "safety_checker": [None, None], "feature_extractor": [None, None]}
    (root / "model_index.json").write_text(json.dumps(index))
    for sub, weight in (("unet", "diffusion_pytorch_model.safetensors"), ("vae", "diffusion_pytorch_model.safetensors"),
                        ("text_encoder", "model.safetensors")):
        (root / sub).mkdir()
        (root / sub / "config.json").write_text(json.dumps({"x": 1}))
        save_file({"w": torch.arange(64, dtype=torch.float32)}, str(root / sub / weight))
    (root / "tokenizer").mkdir()
    (root / "tokenizer" / "vocab.json").write_text(json.dumps({"a": 0}))
    (root / "tokenizer" / "merges.txt").write_text("#version: 0.2\n")
    (root / "scheduler").mkdir()
    (root / "scheduler" / "scheduler_config.json").write_text(json.dumps({"num_train_timesteps": 1000}))
    return root


def write_hub_cache(cache, repo_id, files_from):
    """The hub cache layout: models--org--name/{refs/main, snapshots/<rev>/..., blobs/}."""
    repo = cache / ("models--" + repo_id.replace("/", "--"))
    rev = "0123456789abcdef0123456789abcdef01234567"
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text(rev)
    (repo / "blobs").mkdir()
    snap = repo / "snapshots" / rev
    files_from(snap)
    return repo, snap


def test_offline_missing_gives_one_exact_message(clean_env, no_network):
    with pytest.raises(W.WeightsMissing) as err:
        W.resolve_model(SD, "stable-diffusion", allow_download=True, online_access=False)
    cache = clean_env / "hf"
    assert str(err.value) == (
        "Stable Diffusion (diffusers format) 'stabilityai/stable-diffusion-2-1-base' is not available locally. "
        f"Looked in: the Hugging Face cache {cache}/models--stabilityai--stable-diffusion-2-1-base. "
        "Nothing was downloaded (HF_HUB_OFFLINE is set; Blender's online access is off). "
        "To get it: run `hf download stabilityai/stable-diffusion-2-1-base` (older huggingface_hub: "
        "`huggingface-cli download stabilityai/stable-diffusion-2-1-base`) on a machine with internet; "
        "it fills the Hugging Face cache; or enable Preferences > System > Allow Online Access in Blender "
        "and press Download in the Dream3DVG add-on preferences; or point the add-on's weights folder "
        "(or $DREAM3DVG_WEIGHTS) at a folder with model_index.json, unet/, vae/, text_encoder/, "
        "tokenizer/, scheduler/.")
    assert not isinstance(err.value, W.WeightsCorrupt)


def test_missing_message_lists_every_user_folder(clean_env, no_network, monkeypatch):
    env_dir, arg_dir = clean_env / "env_weights", clean_env / "arg_weights"
    monkeypatch.setenv("DREAM3DVG_WEIGHTS", str(env_dir))
    with pytest.raises(W.WeightsMissing) as err:
        W.resolve_model(SD, "stable-diffusion", weights_dir=arg_dir)
    msg = str(err.value)
    for place in (arg_dir / SD, arg_dir / "stable-diffusion-2-1-base", env_dir / SD, "the Hugging Face cache"):
        assert str(place) in msg
    assert "downloads were not requested" in msg


def test_no_download_unless_allowed_and_online(clean_env, monkeypatch, no_network):
    calls = []
    monkeypatch.setattr(W, "download_model", lambda *a, **k: calls.append(a) or (_ for _ in ()).throw(OSError("x")))
    for kwargs in ({"allow_download": False}, {"allow_download": True, "online_access": False}):
        with pytest.raises(W.WeightsMissing):
            W.resolve_model(SD, "stable-diffusion", **kwargs)
    monkeypatch.delenv("HF_HUB_OFFLINE")
    with pytest.raises(W.WeightsMissing):
        W.resolve_model(SD, "stable-diffusion", allow_download=False, online_access=True)
    assert calls == []
    with pytest.raises(W.WeightsMissing) as err:  # allowed and online: it tries, and says how it failed
        W.resolve_model(SD, "stable-diffusion", allow_download=True, online_access=True)
    assert calls == [(SD, "stable-diffusion")] and "download attempt (OSError: x)" in str(err.value)


def test_download_model_refuses_offline(clean_env, no_network, monkeypatch):
    with pytest.raises(W.WeightsMissing, match="refusing to download"):
        W.download_model(SD, "stable-diffusion")
    monkeypatch.delenv("HF_HUB_OFFLINE")
    with pytest.raises(W.WeightsMissing, match="Blender's online access is off"):
        W.download_model(SD, "stable-diffusion", online_access=False)


def test_local_folder_user_folder_and_hub_cache(clean_env, no_network, monkeypatch):
    local = write_sd_folder(clean_env / "my_sd")
    assert W.resolve_model(local, "stable-diffusion") == local
    user = clean_env / "weights"
    write_sd_folder(user / "stabilityai" / "stable-diffusion-2-1-base")
    assert W.resolve_model(SD, "stable-diffusion", weights_dir=user) == user / SD
    monkeypatch.setenv("DREAM3DVG_WEIGHTS", str(user))
    assert W.resolve_model(SD, "stable-diffusion") == user / SD
    monkeypatch.delenv("DREAM3DVG_WEIGHTS")
    _, snap = write_hub_cache(clean_env / "hf", SD, write_sd_folder)
    assert W.resolve_model(SD, "stable-diffusion") == snap
    # HF_HOME is honoured when HF_HUB_CACHE is not set.
    monkeypatch.delenv("HF_HUB_CACHE")
    monkeypatch.setenv("HF_HOME", str(clean_env / "home"))
    (clean_env / "home").mkdir()
    (clean_env / "hf").rename(clean_env / "home" / "hub")
    assert W.resolve_model(SD, "stable-diffusion").parents[2] == clean_env / "home" / "hub"


def truncate(path, keep):
    data = path.read_bytes()
    path.write_bytes(data[:keep])


@pytest.mark.parametrize("damage, named", [
    (lambda r: (r / "unet" / "config.json").unlink(), "unet/config.json"),
    (lambda r: truncate(r / "unet" / "diffusion_pytorch_model.safetensors", 100), "unet/diffusion_pytorch_model.safetensors"),
    (lambda r: truncate(r / "vae" / "diffusion_pytorch_model.safetensors", 4), "vae/diffusion_pytorch_model.safetensors"),
    (lambda r: (r / "text_encoder" / "model.safetensors").write_bytes(b""), "text_encoder/model.safetensors"),
    (lambda r: (r / "text_encoder" / "model.safetensors").unlink(), "text_encoder has no weight file"),
    (lambda r: __import__("shutil").rmtree(r / "scheduler"), "scheduler is missing"),
    (lambda r: (r / "tokenizer" / "merges.txt").unlink(), "tokenizer has no tokenizer files"),
    (lambda r: (r / "model_index.json").write_text("{"), "model_index.json is not valid JSON"),
])
def test_corrupt_folder_is_detected(clean_env, damage, named):
    root = write_sd_folder(clean_env / "sd")
    damage(root)
    with pytest.raises(W.WeightsCorrupt) as err:
        W.resolve_model(root, "stable-diffusion")
    assert named in str(err.value)


def test_sharded_weights_need_every_shard(clean_env):
    root = write_sd_folder(clean_env / "sd")
    unet = root / "unet"
    (unet / "diffusion_pytorch_model.safetensors").unlink()
    save_file({"a": torch.zeros(3)}, str(unet / "diffusion_pytorch_model-00001-of-00002.safetensors"))
    (unet / "diffusion_pytorch_model.safetensors.index.json").write_text(json.dumps(
        {"weight_map": {"a": "diffusion_pytorch_model-00001-of-00002.safetensors",
                        "b": "diffusion_pytorch_model-00002-of-00002.safetensors"}}))
    with pytest.raises(W.WeightsCorrupt, match="00002-of-00002.safetensors is missing"):
        W.resolve_model(root, "stable-diffusion")
    save_file({"b": torch.zeros(3)}, str(unet / "diffusion_pytorch_model-00002-of-00002.safetensors"))
    assert W.resolve_model(root, "stable-diffusion") == root


def test_hub_cache_incomplete_blob_and_broken_link(clean_env):
    repo, snap = write_hub_cache(clean_env / "hf", SD, write_sd_folder)
    (repo / "blobs" / "deadbeef.incomplete").write_bytes(b"partial")
    with pytest.raises(W.WeightsCorrupt, match="deadbeef.incomplete"):
        W.resolve_model(SD, "stable-diffusion")
    (repo / "blobs" / "deadbeef.incomplete").unlink()
    weight = snap / "vae" / "diffusion_pytorch_model.safetensors"
    weight.unlink()
    weight.symlink_to(repo / "blobs" / "missing-blob")
    with pytest.raises(W.WeightsCorrupt, match="missing cache blob"):
        W.resolve_model(SD, "stable-diffusion")


def test_safetensors_header_check(tmp_path):
    path = tmp_path / "w.safetensors"
    save_file({"x": torch.ones(10), "y": torch.zeros(2, 3)}, str(path))
    W.check_safetensors(path)  # a complete file passes
    n = struct.unpack("<Q", path.read_bytes()[:8])[0]
    for keep in (0, 7, 8 + n // 2, 8 + n, path.stat().st_size - 1):
        truncate(path, keep) if keep else path.write_bytes(b"")
        with pytest.raises(W.WeightsCorrupt, match="truncated"):
            W.check_safetensors(path)
        save_file({"x": torch.ones(10), "y": torch.zeros(2, 3)}, str(path))


def test_single_file_kinds(clean_env, no_network):
    user = clean_env / "weights"
    user.mkdir()
    torch.save({"features.0.weight": torch.zeros(2)}, str(user / "vgg16-397923af.pth"))
    assert W.resolve_model(None, "vgg16", weights_dir=user) == user / "vgg16-397923af.pth"
    ckpt = clean_env / "torch" / "hub" / "checkpoints"
    ckpt.mkdir(parents=True)
    torch.save({"w": torch.zeros(2)}, str(ckpt / "alexnet-owt-7be5be79.pth"))
    assert W.resolve_model(None, "alexnet") == ckpt / "alexnet-owt-7be5be79.pth"
    truncate(ckpt / "alexnet-owt-7be5be79.pth", 200)
    with pytest.raises(W.WeightsCorrupt, match="alexnet-owt-7be5be79.pth is truncated"):
        W.resolve_model(None, "alexnet")
    with pytest.raises(W.WeightsMissing) as err:
        W.resolve_model(None, "lpips-alex")
    assert "alex.pth" in str(err.value) and "PerceptualSimilarity" in str(err.value)
    with pytest.raises(ValueError, match="unknown model kind"):
        W.resolve_model(None, "dalle")


def test_kind_and_name_aliases(clean_env, no_network):
    user = clean_env / "weights"
    user.mkdir()
    torch.save({"w": torch.zeros(2)}, str(user / "RN101.pt"))
    assert W.resolve_model("RN101", "clip", weights_dir=user) == user / "RN101.pt"
    assert W.canonical_kind("openai/clip-vit-base-patch32", "clip") == "clip-vit"
    assert W.canonical_kind("vgg16", "vgg") == "vgg16"


def test_a_missing_path_is_named(clean_env, no_network):
    with pytest.raises(W.WeightsMissing, match="the path /nowhere/sd does not exist"):
        W.resolve_model("/nowhere/sd", "stable-diffusion")


def test_download_model_writes_where_resolve_looks(clean_env, monkeypatch, no_network):
    import huggingface_hub
    import torch.hub
    monkeypatch.delenv("HF_HUB_OFFLINE")
    calls = []

    real = huggingface_hub.snapshot_download

    def fake_snapshot(repo_id, local_dir=None, cache_dir=None, local_files_only=False, **kw):
        if local_files_only:  # resolve_model reading the cache: the real function, offline
            return real(repo_id, cache_dir=cache_dir, local_files_only=True)
        calls.append((repo_id, local_dir, cache_dir, kw.get("allow_patterns")))
        if local_dir is not None:
            return str(write_sd_folder(local_dir))
        return str(write_hub_cache(cache_dir, repo_id, write_sd_folder)[1])

    monkeypatch.setattr(huggingface_hub, "snapshot_download", fake_snapshot)
    user = clean_env / "weights"
    assert W.download_model(None, "stable-diffusion", weights_dir=user) == user / SD
    assert calls[-1][1] == user / SD and "model_index.json" in calls[-1][3]
    path = W.download_model(None, "stable-diffusion", online_access=True)
    assert calls[-1][2] == clean_env / "hf" and path.parent.name == "snapshots"
    monkeypatch.setattr(torch.hub, "download_url_to_file",
                        lambda url, dst, progress=False: calls.append(url) or torch.save({"w": torch.zeros(1)}, dst))
    assert W.download_model(None, "lpips-alex", weights_dir=user) == user / "alex.pth"
    assert calls[-1].endswith("/lpips/weights/v0.1/alex.pth")
