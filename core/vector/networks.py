"""The frozen perceptual networks of the paper's losses, in the layouts their published
weights use, so those state dicts load as they are.

- ``ModifiedResNet``: CLIP's image ResNet (OpenAI's layout; RN101 is the authors' choice),
  and a ViT CLIP from a Hugging Face folder (``load_clip`` picks by what it is given);
- ``VGG16Features``: torchvision's ``features`` layout, tapped at the 5 blocks' last
  convolutions before their ReLU.

Weights are found by ``core.weights`` (local folders, the Hugging Face cache); nothing is
downloaded, a missing model raises ``WeightsMissing``.
"""
from __future__ import annotations

import json
import math
import re
from collections import OrderedDict
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["ModifiedResNet", "VGG16Features", "load_clip", "load_vgg16"]


# -- CLIP ResNet (OpenAI's ModifiedResNet layout, so its state dicts load) -----------------

class _Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, inplanes: int, planes: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.avgpool = nn.AvgPool2d(stride) if stride > 1 else nn.Identity()
        self.conv3 = nn.Conv2d(planes, planes * 4, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * 4)
        self.downsample = None
        if stride > 1 or inplanes != planes * 4:
            # Anti-aliased downsampling: average pool first, then a 1x1 conv (stride 1).
            self.downsample = nn.Sequential(OrderedDict([
                ("-1", nn.AvgPool2d(stride)),
                ("0", nn.Conv2d(inplanes, planes * 4, 1, bias=False)),
                ("1", nn.BatchNorm2d(planes * 4))]))

    def forward(self, x):
        out = F.relu(self.bn1(self.conv1(x)))
        out = F.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(self.avgpool(out)))
        identity = x if self.downsample is None else self.downsample(x)
        return F.relu(out + identity)


class _AttentionPool(nn.Module):
    """Single-query multi-head attention: the mean token attends over all spatial tokens."""

    def __init__(self, spacial: int, embed_dim: int, heads: int, output_dim: int):
        super().__init__()
        self.positional_embedding = nn.Parameter(torch.randn(spacial * spacial + 1, embed_dim) / embed_dim ** 0.5)
        self.k_proj = nn.Linear(embed_dim, embed_dim)
        self.q_proj = nn.Linear(embed_dim, embed_dim)
        self.v_proj = nn.Linear(embed_dim, embed_dim)
        self.c_proj = nn.Linear(embed_dim, output_dim)
        self.heads = heads

    def forward(self, x):
        b, c = x.shape[:2]
        tokens = x.flatten(2).transpose(1, 2)                      # (B, HW, C)
        tokens = torch.cat([tokens.mean(1, keepdim=True), tokens], 1)
        tokens = tokens + self.positional_embedding.to(tokens.dtype)
        d = c // self.heads
        q = self.q_proj(tokens[:, :1]).view(b, 1, self.heads, d).transpose(1, 2)
        k = self.k_proj(tokens).view(b, -1, self.heads, d).transpose(1, 2)
        v = self.v_proj(tokens).view(b, -1, self.heads, d).transpose(1, 2)
        att = F.scaled_dot_product_attention(q, k, v)              # (B, heads, 1, d)
        return self.c_proj(att.transpose(1, 2).reshape(b, c))


class ModifiedResNet(nn.Module):
    """CLIP's image ResNet: 3-conv stem, anti-aliased bottlenecks, attention pooling.

    RN101 is ``layers=(3, 4, 23, 3), width=64, output_dim=512, heads=32, image_size=224``.
    Input: ``(B, 3, image_size, image_size)`` already normalised with ``CLIP_MEAN/STD``.
    """

    mean = (0.48145466, 0.4578275, 0.40821073)
    std = (0.26862954, 0.26130258, 0.27577711)

    def __init__(self, layers=(3, 4, 23, 3), width: int = 64, output_dim: int = 512,
                 heads: int = 32, image_size: int = 224):
        super().__init__()
        if image_size % 32:
            raise ValueError(f"CLIP ResNet image size must be a multiple of 32, got {image_size}")
        self.image_size = image_size
        self.conv1 = nn.Conv2d(3, width // 2, 3, stride=2, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(width // 2)
        self.conv2 = nn.Conv2d(width // 2, width // 2, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(width // 2)
        self.conv3 = nn.Conv2d(width // 2, width, 3, padding=1, bias=False)
        self.bn3 = nn.BatchNorm2d(width)
        inplanes = width
        for i, blocks in enumerate(layers):
            planes, stride = width * 2 ** i, 1 if i == 0 else 2
            mods = [_Bottleneck(inplanes, planes, stride)]
            inplanes = planes * 4
            mods += [_Bottleneck(inplanes, planes) for _ in range(1, blocks)]
            setattr(self, f"layer{i + 1}", nn.Sequential(*mods))
        self.attnpool = _AttentionPool(image_size // 32, width * 32, heads, output_dim)

    def forward(self, x):
        x = F.relu(self.bn1(self.conv1(x)))
        x = F.relu(self.bn2(self.conv2(x)))
        x = F.avg_pool2d(F.relu(self.bn3(self.conv3(x))), 2)
        for i in range(1, 5):
            x = getattr(self, f"layer{i}")(x)
        return self.attnpool(x)

    @staticmethod
    def from_state_dict(state: dict) -> "ModifiedResNet":
        """Build the architecture that ``state`` (OpenAI/open_clip keys, with or without the
        ``visual.`` prefix) describes and load it strictly."""
        state = {k[len("visual."):] if k.startswith("visual.") else k: v for k, v in state.items()
                 if not k.startswith(("transformer.", "token_embedding", "ln_final", "text_projection",
                                      "positional_embedding", "logit_scale"))}
        if "attnpool.c_proj.weight" not in state:
            raise ValueError("not a CLIP ResNet state dict (no attnpool.c_proj.weight)")
        layers = tuple(len({int(m.group(1)) for k in state for m in [re.match(rf"layer{i}\.(\d+)\.", k)] if m})
                       for i in range(1, 5))
        width = state["layer1.0.conv1.weight"].shape[0]
        tokens = state["attnpool.positional_embedding"].shape[0]
        model = ModifiedResNet(layers, width, state["attnpool.c_proj.weight"].shape[0],
                               heads=max(1, width * 32 // 64),
                               image_size=round(math.sqrt(tokens - 1)) * 32)
        model.load_state_dict(state, strict=True)
        return model


class _HFClipVision(nn.Module):
    """A ViT CLIP from a Hugging Face folder: the projected image embedding."""

    def __init__(self, folder: Path):
        super().__init__()
        from transformers import CLIPConfig, CLIPVisionModelWithProjection

        full = CLIPConfig.from_pretrained(str(folder), local_files_only=True)
        vision = full.vision_config
        vision.projection_dim = full.projection_dim  # lives on the top-level config of a CLIPModel
        self.model = CLIPVisionModelWithProjection.from_pretrained(str(folder), config=vision,
                                                                   local_files_only=True)
        cfg = self.model.config
        self.image_size = int(cfg.image_size)
        pre = folder / "preprocessor_config.json"
        stats = json.loads(pre.read_text()) if pre.exists() else {}
        self.mean = tuple(stats.get("image_mean", ModifiedResNet.mean))
        self.std = tuple(stats.get("image_std", ModifiedResNet.std))

    def forward(self, x):
        return self.model(pixel_values=x).image_embeds


def _read_state_dict(path: Path) -> dict:
    """A state dict from .safetensors, a TorchScript archive (OpenAI's .pt) or a pickled dict."""
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file
        return load_file(str(path))
    try:
        return dict(torch.jit.load(str(path), map_location="cpu").state_dict())
    except (RuntimeError, ValueError):  # not TorchScript: a pickled state dict
        pass
    state = torch.load(str(path), map_location="cpu", weights_only=True)
    for key in ("state_dict", "model"):
        if isinstance(state, dict) and key in state and isinstance(state[key], dict):
            state = state[key]
    if not isinstance(state, dict):
        raise ValueError(f"{path} holds no state dict")
    return state


def _resolve(name_or_path: str | None, kind: str) -> Path:
    from ..weights import resolve_model
    return Path(resolve_model(name_or_path, kind))


def _clip_kind(name_or_path: str | None) -> str:
    """'clip-vit' for a Hugging Face CLIP folder or a ViT hub id, else 'clip-rn101'."""
    if name_or_path is None:
        return "clip-rn101"
    local = Path(name_or_path).expanduser()
    if local.is_dir():
        return "clip-vit" if (local / "config.json").exists() else "clip-rn101"
    return "clip-vit" if "vit" in str(name_or_path).lower() else "clip-rn101"


def load_clip(name_or_path: str | None = None) -> nn.Module:
    """A frozen CLIP image encoder, resolved through ``core.weights`` (raises WeightsMissing).

    None means the authors' RN101. A Hugging Face CLIP folder (or ViT hub id) gives a ViT
    (``transformers``); anything else is read as a CLIP ResNet state dict (OpenAI's .pt,
    open_clip's files).
    """
    kind = _clip_kind(name_or_path)
    path = _resolve(name_or_path, kind)
    if kind == "clip-vit":
        model = _HFClipVision(path)
    else:
        model = ModifiedResNet.from_state_dict(_read_state_dict(path))
    return model.eval().requires_grad_(False)


# -- VGG16 features (torchvision's layout of `features`, so its state dicts load) ----------

_VGG16_CONVS = (0, 2, 5, 7, 10, 12, 14, 17, 19, 21, 24, 26, 28)
_VGG16_TAPS = (2, 7, 14, 21, 28)  # last conv of each block: its output before the ReLU


class VGG16Features(nn.Module):
    """VGG16's 13 convolutions; ``forward`` returns the 5 block outputs before their ReLU.

    ``channels`` are the 5 block widths ((64, 128, 256, 512, 512) for the real network).
    Input: ``(B, 3, H, W)`` normalised with the ImageNet mean/std.
    """

    mean = (0.485, 0.456, 0.406)
    std = (0.229, 0.224, 0.225)

    def __init__(self, channels=(64, 128, 256, 512, 512)):
        super().__init__()
        per_block = (2, 2, 3, 3, 3)
        layers, c_in, idx = OrderedDict(), 3, 0
        for block, (n, c_out) in enumerate(zip(per_block, channels)):
            if block:
                layers[str(idx)] = nn.MaxPool2d(2)
                idx += 1
            for _ in range(n):
                layers[str(idx)] = nn.Conv2d(c_in, c_out, 3, padding=1)
                layers[str(idx + 1)] = nn.ReLU()
                c_in, idx = c_out, idx + 2
        self.features = nn.Sequential(layers)

    def forward(self, x):
        taps = []
        for i, layer in enumerate(self.features):
            x = layer(x)
            if i in _VGG16_TAPS:
                taps.append(x)
                if len(taps) == len(_VGG16_TAPS):
                    break
        return taps

    @staticmethod
    def from_state_dict(state: dict) -> "VGG16Features":
        state = {k: v for k, v in state.items() if k.startswith("features.")}
        if f"features.{_VGG16_CONVS[-1]}.weight" not in state:
            raise ValueError("not a VGG16 state dict (no features.28.weight)")
        channels = tuple(state[f"features.{i}.weight"].shape[0] for i in _VGG16_TAPS)
        model = VGG16Features(channels)
        model.load_state_dict(state, strict=True)
        return model


def load_vgg16(name_or_path: str | None = None) -> VGG16Features:
    """Frozen VGG16 features, resolved through ``core.weights`` (raises WeightsMissing).

    Reads torchvision's or timm's VGG16 state dicts (the ``features.*`` entries)."""
    path = _resolve(name_or_path, "vgg16")
    return VGG16Features.from_state_dict(_read_state_dict(path)).eval().requires_grad_(False)
