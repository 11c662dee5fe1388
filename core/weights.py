"""Locating model weights: a local folder or file, the user's weights folder, the Hugging Face
cache, the torch hub cache; offline unless the caller allows a download and the user is online.

``resolve_model(name_or_path, kind)`` returns a ``pathlib.Path``: a folder for the folder
formats ("stable-diffusion", "shap-e": diffusers layout with model_index.json; "clip-vit":
a transformers CLIPModel folder) and a file for the single-file formats ("clip-rn101",
"vgg16", "alexnet", "lpips-alex"). Everything found is checked for half-downloaded or corrupt
content before it is returned (:class:`WeightsCorrupt`). Nothing touches the network unless
``allow_download=True`` and neither ``HF_HUB_OFFLINE`` nor Blender's online access (passed in
as ``online_access``; the core never imports bpy) forbids it.

Where it looks, in order, for a hub id such as ``stabilityai/stable-diffusion-2-1-base``:
1. each user weights folder (``weights_dir`` argument, then ``$DREAM3DVG_WEIGHTS``, a
   ``os.pathsep``-separated list): ``<dir>/<org>/<name>``, ``<dir>/<name>``, and for
   single-file kinds ``<dir>/<known file name>``;
2. the Hugging Face hub cache (``$HF_HUB_CACHE``, else ``$HF_HOME/hub``, else
   ``~/.cache/huggingface/hub``), read with ``local_files_only=True``;
3. for torchvision backbones, the torch hub checkpoint folder (``$TORCH_HOME/hub/checkpoints``).
"""
from __future__ import annotations

import json
import os
import struct
from dataclasses import dataclass
from pathlib import Path

__all__ = [
    "WeightsMissing", "WeightsCorrupt", "ModelSpec", "MODELS", "resolve_model", "download_model",
    "hub_cache_dir", "is_offline", "canonical_kind", "check_safetensors", "check_folder",
]


class WeightsMissing(Exception):
    """A model is not available locally (one message: model, where we looked, how to get it)."""


class WeightsCorrupt(WeightsMissing):
    """A model was found but is half-downloaded or damaged; the message names the bad file."""


@dataclass(frozen=True)
class ModelSpec:
    kind: str
    title: str
    default: str  # hub id (or file name) used when the caller passes None
    files: tuple[str, ...] = ()  # single-file kinds: accepted file names, preferred first
    urls: tuple[str, ...] = ()  # single-file kinds hosted outside the hub (torchvision)
    layout: str = ""  # folder kinds: what the folder must hold, for the message
    aliases: tuple[str, ...] = ()  # short names that mean the default (e.g. "RN101")


MODELS: dict[str, ModelSpec] = {
    "stable-diffusion": ModelSpec(
        "stable-diffusion", "Stable Diffusion (diffusers format)", "stabilityai/stable-diffusion-2-1-base",
        layout="model_index.json, unet/, vae/, text_encoder/, tokenizer/, scheduler/"),
    "shap-e": ModelSpec(
        "shap-e", "Shap-E text-to-3D (diffusers format)", "openai/shap-e",
        layout="model_index.json, prior/, text_encoder/, tokenizer/, scheduler/, shap_e_renderer/"),
    "clip-vit": ModelSpec(
        "clip-vit", "CLIP ViT-B/32 (transformers CLIPModel)", "openai/clip-vit-base-patch32",
        layout="config.json, model.safetensors (or pytorch_model.bin), vocab.json + merges.txt",
        aliases=("ViT-B/32", "ViT-B-32")),
    "clip-rn101": ModelSpec(
        "clip-rn101", "CLIP RN101 (OpenAI/open_clip weights)", "timm/resnet101_clip.openai",
        files=("open_clip_model.safetensors", "open_clip_pytorch_model.bin", "RN101.pt"), aliases=("RN101",),
        urls=("https://openaipublic.azureedge.net/clip/models/"
              "8fa8567bab74a42d41c5915025a8e4538c3bdbe8804a470a72f30b0d94fab599/RN101.pt",)),
    "vgg16": ModelSpec(
        "vgg16", "VGG16 (torchvision ImageNet weights)", "timm/vgg16.tv_in1k",
        files=("model.safetensors", "vgg16-397923af.pth", "pytorch_model.bin"), aliases=("vgg16",),
        urls=("https://download.pytorch.org/models/vgg16-397923af.pth",)),
    "alexnet": ModelSpec(
        "alexnet", "AlexNet (torchvision ImageNet weights, the LPIPS backbone)", "alexnet-owt-7be5be79.pth",
        files=("alexnet-owt-7be5be79.pth",), aliases=("alexnet",),
        urls=("https://download.pytorch.org/models/alexnet-owt-7be5be79.pth",)),
    "lpips-alex": ModelSpec(
        "lpips-alex", "LPIPS v0.1 AlexNet linear heads", "alex.pth",
        files=("alex.pth",), aliases=("alex", "lpips"),
        urls=("https://github.com/richzhang/PerceptualSimilarity/raw/master/lpips/weights/v0.1/alex.pth",)),
}

_TRUE = {"1", "true", "yes", "on"}
_KIND_ALIASES = {"vgg": "vgg16", "lpips": "lpips-alex", "sd": "stable-diffusion"}


def canonical_kind(name, kind: str) -> str:
    """The MODELS key for ``kind``; "clip" means ViT when the name says so, else RN101."""
    if kind == "clip":
        return "clip-vit" if "vit" in str(name or "").lower() else "clip-rn101"
    return _KIND_ALIASES.get(kind, kind)


def hub_cache_dir() -> Path:
    """The Hugging Face hub cache folder, read from the environment at call time."""
    if os.environ.get("HF_HUB_CACHE"):
        return Path(os.environ["HF_HUB_CACHE"]).expanduser()
    home = os.environ.get("HF_HOME") or os.path.join(os.environ.get("XDG_CACHE_HOME", "~/.cache"), "huggingface")
    return Path(home).expanduser() / "hub"


def _torch_checkpoints_dir() -> Path:
    home = os.environ.get("TORCH_HOME") or os.path.join(os.environ.get("XDG_CACHE_HOME", "~/.cache"), "torch")
    return Path(home).expanduser() / "hub" / "checkpoints"


def is_offline(online_access: bool | None = None) -> bool:
    """True when HF_HUB_OFFLINE is set or Blender's online access (if known) is off."""
    return os.environ.get("HF_HUB_OFFLINE", "").strip().lower() in _TRUE or online_access is False


def _user_dirs(weights_dir) -> list[Path]:
    dirs = []
    if weights_dir:
        dirs += [Path(p) for p in ([weights_dir] if isinstance(weights_dir, (str, Path)) else weights_dir)]
    env = os.environ.get("DREAM3DVG_WEIGHTS", "")
    dirs += [Path(p) for p in env.split(os.pathsep) if p]
    return [d.expanduser() for d in dirs]


# -- integrity checks ---------------------------------------------------------------------

def check_safetensors(path: Path) -> None:
    """Raise WeightsCorrupt unless ``path`` is a complete safetensors file.

    Format: 8-byte little-endian header length n, n bytes of JSON mapping tensor names to
    ``data_offsets`` [begin, end) in the data block that follows; the file ends where the
    largest offset ends.
    """
    path = Path(path)
    size = path.stat().st_size
    if size < 8:
        raise WeightsCorrupt(f"weights file {path} is truncated ({size} bytes): delete it and download again")
    with open(path, "rb") as fh:
        (n,) = struct.unpack("<Q", fh.read(8))
        if 8 + n > size:
            raise WeightsCorrupt(f"weights file {path} is truncated (header says {n} bytes, file has "
                                 f"{size}): delete it and download again")
        try:
            header = json.loads(fh.read(n))
        except (ValueError, UnicodeDecodeError):
            raise WeightsCorrupt(f"weights file {path} has an unreadable safetensors header: "
                                 "delete it and download again") from None
    ends = [v["data_offsets"][1] for k, v in header.items() if k != "__metadata__" and isinstance(v, dict)]
    expected = 8 + n + (max(ends) if ends else 0)
    if size < expected:
        raise WeightsCorrupt(f"weights file {path} is truncated ({size} of {expected} bytes): "
                             "delete it and download again")


def _check_file(path: Path) -> None:
    if path.is_symlink() and not path.exists():
        raise WeightsCorrupt(f"{path} points to a missing cache blob (interrupted download): download again")
    if not path.is_file():
        raise WeightsCorrupt(f"{path} is missing")
    if path.stat().st_size == 0:
        raise WeightsCorrupt(f"{path} is empty (interrupted download): delete it and download again")
    if path.suffix == ".safetensors":
        check_safetensors(path)
    elif path.suffix == ".json":
        try:
            json.loads(path.read_text(encoding="utf-8"))
        except (ValueError, UnicodeDecodeError):
            raise WeightsCorrupt(f"{path} is not valid JSON (interrupted download?)") from None


_WEIGHT_STEMS = ("diffusion_pytorch_model", "model", "pytorch_model")


def _check_weights(folder: Path) -> None:
    """A model folder must hold one loadable weight set: a file, or an index and all shards."""
    indexes = sorted(folder.glob("*.index.json")) + sorted(folder.glob("*.index.*.json"))
    for index in indexes:
        _check_file(index)
        shards = set(json.loads(index.read_text(encoding="utf-8")).get("weight_map", {}).values())
        if not shards:
            raise WeightsCorrupt(f"{index} lists no weight files")
        for shard in sorted(shards):
            _check_file(folder / shard)
    singles = [p for stem in _WEIGHT_STEMS for p in folder.glob(f"{stem}*")
               if p.suffix in (".safetensors", ".bin") and ".index" not in p.name]
    for p in singles:
        _check_file(p)
    if not indexes and not singles:
        raise WeightsCorrupt(f"{folder} has no weight file (expected e.g. {folder / 'diffusion_pytorch_model.safetensors'} "
                             f"or {folder / 'model.safetensors'})")


_TOKENIZER_SETS = (("tokenizer.json",), ("vocab.json", "merges.txt"), ("spiece.model",), ("vocab.txt",))


def _check_tokenizer(folder: Path) -> None:
    for names in _TOKENIZER_SETS:
        if all((folder / n).exists() for n in names):
            for n in names:
                _check_file(folder / n)
            return
    raise WeightsCorrupt(f"{folder} has no tokenizer files (expected vocab.json + merges.txt or tokenizer.json)")


def _check_component(folder: Path, name: str) -> None:
    if not folder.is_dir():
        raise WeightsCorrupt(f"{folder} is missing (the model folder lists the component '{name}')")
    if (folder / "scheduler_config.json").exists():
        _check_file(folder / "scheduler_config.json")
    elif "tokenizer" in name:
        _check_tokenizer(folder)
    elif (folder / "preprocessor_config.json").exists():
        _check_file(folder / "preprocessor_config.json")
    else:
        _check_file(folder / "config.json")
        _check_weights(folder)


def _check_incomplete_blobs(folder: Path) -> None:
    """Hub cache snapshots live at models--org--name/snapshots/<rev>: look for partial blobs."""
    if folder.parent.name == "snapshots":
        blobs = folder.parent.parent / "blobs"
        partial = sorted(blobs.glob("*.incomplete")) if blobs.is_dir() else []
        if partial:
            raise WeightsCorrupt(f"{partial[0]} is a half-downloaded file in the Hugging Face cache "
                                 f"({len(partial)} in all): finish or repeat the download")
    for p in folder.rglob("*.incomplete"):
        raise WeightsCorrupt(f"{p} is a half-downloaded file: finish or repeat the download")


def check_folder(folder: Path, kind: str) -> None:
    """Raise WeightsCorrupt unless ``folder`` holds a complete model of ``kind``."""
    folder = Path(folder)
    _check_incomplete_blobs(folder)
    if kind in ("stable-diffusion", "shap-e"):
        index = folder / "model_index.json"
        _check_file(index)
        components = {k: v for k, v in json.loads(index.read_text(encoding="utf-8")).items()
                      if not k.startswith("_") and isinstance(v, list) and v and v[0] is not None}
        required = ("unet", "vae", "text_encoder", "tokenizer", "scheduler") if kind == "stable-diffusion" else ()
        for name in required:
            if name not in components:
                raise WeightsCorrupt(f"{index} lists no '{name}': not a Stable Diffusion pipeline")
        for name in components:
            if name in ("safety_checker", "feature_extractor", "image_encoder", "image_processor"):
                continue  # optional parts the guidance never loads
            _check_component(folder / name, name)
    elif kind == "clip-vit":
        _check_file(folder / "config.json")
        _check_weights(folder)
        _check_tokenizer(folder)
    else:
        raise ValueError(f"kind {kind!r} is a single-file kind, not a folder")


def _check_single(path: Path) -> None:
    _check_file(path)
    if path.suffix in (".pth", ".pt", ".bin"):
        import zipfile
        # torch.save (>= 1.6) and TorchScript write zip archives, whose directory sits at the
        # end: a file that starts like a zip but has no readable directory was cut short.
        # (Older pickled checkpoints such as vgg16-397923af.pth are not zips; nothing to check.)
        with open(path, "rb") as fh:
            magic = fh.read(2)
        if magic == b"PK" and not zipfile.is_zipfile(path):
            raise WeightsCorrupt(f"weights file {path} is truncated: delete it and download again")


# -- resolution -----------------------------------------------------------------------------

def _validate(path: Path, spec: ModelSpec) -> Path:
    if spec.files:
        if path.is_dir():
            for name in spec.files:
                if (path / name).exists() or (path / name).is_symlink():
                    _check_incomplete_blobs(path)
                    _check_single(path / name)
                    return path / name
            raise WeightsCorrupt(f"{path} holds none of {', '.join(spec.files)} for {spec.title}")
        _check_single(path)
        return path
    if not path.is_dir():
        raise WeightsCorrupt(f"{path} is a file, but {spec.title} needs a folder with {spec.layout}")
    check_folder(path, spec.kind)
    return path


def _hub_snapshot(repo_id: str, cache: Path) -> Path | None:
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import LocalEntryNotFoundError
    try:
        return Path(snapshot_download(repo_id, cache_dir=cache, local_files_only=True))
    except (LocalEntryNotFoundError, FileNotFoundError, OSError, ValueError):
        return None


def _is_hub_id(name: str) -> bool:
    parts = name.split("/")
    return len(parts) == 2 and all(parts) and not name.startswith((".", "~")) and "\\" not in name


def _how_to_get(spec: ModelSpec, name: str, offline: bool, online_access, allow_download: bool) -> str:
    ways = []
    if _is_hub_id(name):
        ways.append(f"run `hf download {name}` (older huggingface_hub: `huggingface-cli download {name}`) "
                    "on a machine with internet; it fills the Hugging Face cache")
    for url in spec.urls:
        ways.append(f"download {url} into your weights folder")
    if online_access is False:
        ways.append("or enable Preferences > System > Allow Online Access in Blender and press Download "
                    "in the Dream3DVG add-on preferences")
    else:
        ways.append("or press Download in the Dream3DVG add-on preferences (needs Blender's online access)")
    if spec.layout:
        ways.append(f"or point the add-on's weights folder (or $DREAM3DVG_WEIGHTS) at a folder with {spec.layout}")
    else:
        ways.append(f"or put {spec.files[0]} in the add-on's weights folder (or $DREAM3DVG_WEIGHTS)")
    why = []
    if os.environ.get("HF_HUB_OFFLINE", "").strip().lower() in _TRUE:
        why.append("HF_HUB_OFFLINE is set")
    if online_access is False:
        why.append("Blender's online access is off")
    if not allow_download:
        why.append("downloads were not requested")
    dl = f"Nothing was downloaded ({'; '.join(why)})." if offline or not allow_download else "The download failed."
    return dl + " To get it: " + "; ".join(ways) + "."


def resolve_model(name_or_path: str | os.PathLike | None, kind: str, *, weights_dir=None,
                  allow_download: bool = False, online_access: bool | None = None) -> Path:
    """Path of a complete local copy of a model of ``kind`` (see the module docstring).

    ``name_or_path``: an existing folder/file (used directly and checked), a hub id, a file
    name, or None for the kind's default. Raises :class:`WeightsCorrupt` for a damaged copy,
    :class:`WeightsMissing` when no copy exists and no download is allowed or it fails.
    """
    kind = canonical_kind(name_or_path, kind)
    if kind not in MODELS:
        raise ValueError(f"unknown model kind {kind!r}; known: {', '.join(MODELS)}")
    spec = MODELS[kind]
    name = str(name_or_path) if name_or_path not in (None, "") else spec.default
    if name in spec.aliases and not Path(name).expanduser().exists():
        name = spec.default
    local = Path(name).expanduser()
    if local.exists() or local.is_symlink():
        return _validate(local, spec)

    if local.is_absolute() or name.startswith((".", "~")) or os.sep * 2 in name or name.count("/") > 1:
        raise WeightsMissing(f"{spec.title}: the path {local} does not exist (a model folder or file was "
                             f"expected there; a hub id looks like '{spec.default}')")
    looked, corrupt = [], None
    short = name.rstrip("/").split("/")[-1]
    candidates = []
    for d in _user_dirs(weights_dir):
        candidates += [d / name, d / short] + [d / f for f in spec.files]
    cache = hub_cache_dir()
    for cand in dict.fromkeys(candidates):
        looked.append(str(cand))
        if cand.exists() or cand.is_symlink():
            try:
                return _validate(cand, spec)
            except WeightsCorrupt as err:
                corrupt = corrupt or err
    if _is_hub_id(name):
        folder = "models--" + name.replace("/", "--")
        looked.append(f"the Hugging Face cache {cache / folder}")
        snap = _hub_snapshot(name, cache)
        if snap is not None:
            try:
                return _validate(snap, spec)
            except WeightsCorrupt as err:
                corrupt = corrupt or err
    if spec.urls:
        for f in spec.files:
            cand = _torch_checkpoints_dir() / f
            if cand.name in {u.rsplit("/", 1)[-1] for u in spec.urls}:
                looked.append(str(cand))
                if cand.exists():
                    try:
                        return _validate(cand, spec)
                    except WeightsCorrupt as err:
                        corrupt = corrupt or err
    if corrupt is not None:
        raise corrupt
    offline = is_offline(online_access)
    if allow_download and not offline:
        try:
            return download_model(name, kind, weights_dir=weights_dir, online_access=online_access)
        except WeightsCorrupt:
            raise
        except Exception as err:  # network errors of any library: report them in the one message
            looked.append(f"download attempt ({type(err).__name__}: {err})")
    raise WeightsMissing(
        f"{spec.title} '{name}' is not available locally. Looked in: " + "; ".join(looked or ["(nowhere: no weights folder set)"])
        + ". " + _how_to_get(spec, name, offline, online_access, allow_download))


def download_model(name_or_path: str | None, kind: str, *, weights_dir=None,
                   online_access: bool | None = None) -> Path:
    """Download a model, then return :func:`resolve_model`'s answer. Hub ids go to
    ``<weights_dir>/<org>/<name>`` when ``weights_dir`` is given, else into the Hugging Face
    cache; single files (torchvision/LPIPS) to the first weights folder or the torch hub cache.

    Only call this after the user allowed network access; it refuses when offline.
    """
    spec = MODELS[canonical_kind(name_or_path, kind)]
    name = str(name_or_path) if name_or_path and name_or_path not in spec.aliases else spec.default
    if is_offline(online_access):
        raise WeightsMissing(f"refusing to download {spec.title} '{name}': offline "
                             "(HF_HUB_OFFLINE is set or Blender's online access is off)")
    if _is_hub_id(name):
        from huggingface_hub import snapshot_download
        patterns = None
        if kind in ("stable-diffusion", "shap-e"):
            patterns = ["model_index.json", "*/*.json", "*/*.txt", "*/*.model", "*/*.safetensors"]
        ignore = ["*.fp16.*", "*.ckpt", "*.msgpack", "*.h5", "*.onnx"]
        if weights_dir:  # the user's own folder: <dir>/<org>/<name>, where resolve_model looks
            snapshot_download(name, local_dir=_user_dirs(weights_dir)[0] / name, allow_patterns=patterns,
                              ignore_patterns=ignore)
        else:
            snapshot_download(name, cache_dir=hub_cache_dir(), allow_patterns=patterns, ignore_patterns=ignore)
    elif spec.urls:
        import torch.hub
        dirs = _user_dirs(weights_dir)
        target = dirs[0] if dirs else _torch_checkpoints_dir()
        target.mkdir(parents=True, exist_ok=True)
        url = next((u for u in spec.urls if u.rsplit("/", 1)[-1] == name), spec.urls[0])
        torch.hub.download_url_to_file(url, str(target / url.rsplit("/", 1)[-1]), progress=False)
        name = url.rsplit("/", 1)[-1]
    else:
        raise WeightsMissing(f"{spec.title} '{name}' is neither a hub id nor a known download")
    return resolve_model(name, kind, weights_dir=weights_dir, allow_download=False, online_access=online_access)
