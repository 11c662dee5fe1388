"""The networks of the measures that need weights: AlexNet LPIPS (ALPIPS, between adjacent
views) and CLIP ViT-B/32 (CLIP^text, a view against its prompt), found locally through
``core.weights``, never downloaded."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["AlexLPIPS", "load_alex_lpips", "ClipTextScore"]

_ALEX_CONVS = ((0, 3, 64, 11, 4, 2), (3, 64, 192, 5, 1, 2), (6, 192, 384, 3, 1, 1),
               (8, 384, 256, 3, 1, 1), (10, 256, 256, 3, 1, 1))  # torchvision index, in, out, k, s, p


class AlexLPIPS(nn.Module):
    """LPIPS v0.1 with the AlexNet backbone (Zhang et al. 2018), without torchvision.

    ``features`` mirrors torchvision's ``alexnet().features`` (so its state dict loads);
    the five ReLU outputs are unit-normalised over channels, their squared differences
    weighted by the non-negative 1x1 heads ``lin0..lin4``, averaged over space and summed.
    Input: images ``(B, 3, H, W)`` in [0, 1].
    """

    shift = (-0.030, -0.088, -0.188)
    scale = (0.458, 0.448, 0.450)

    def __init__(self):
        super().__init__()
        self.convs = nn.ModuleList([nn.Conv2d(i, o, k, s, p) for _, i, o, k, s, p in _ALEX_CONVS])
        self.lins = nn.ModuleList([nn.Conv2d(o, 1, 1, bias=False) for _, _, o, *_ in _ALEX_CONVS])

    def features(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = (2.0 * x - 1.0 - x.new_tensor(self.shift).view(1, 3, 1, 1)) / x.new_tensor(self.scale).view(1, 3, 1, 1)
        taps = []
        for j, conv in enumerate(self.convs):
            if j in (1, 2):  # max-pools after the first two ReLUs, as in AlexNet
                x = F.max_pool2d(x, 3, 2)
            x = F.relu(conv(x))
            taps.append(x)
        return taps

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """``(B,)`` LPIPS distances between ``x`` and ``y``."""
        if x.shape != y.shape or x.dim() != 4 or x.shape[1] != 3:
            raise ValueError(f"LPIPS needs two (B, 3, H, W) batches of one shape, got {tuple(x.shape)}, {tuple(y.shape)}")
        total = x.new_zeros(x.shape[0])
        for fx, fy, lin in zip(self.features(x), self.features(y), self.lins):
            nx = fx / (fx.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
            ny = fy / (fy.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
            total = total + lin((nx - ny) ** 2).mean((1, 2, 3))
        return total

    @classmethod
    def from_state_dicts(cls, alexnet: dict, heads: dict) -> "AlexLPIPS":
        """From torchvision's AlexNet state dict and LPIPS' ``alex.pth`` (``linL.model.1.weight``)."""
        model = cls()
        state = {}
        for j, (idx, *_rest) in enumerate(_ALEX_CONVS):
            for name in ("weight", "bias"):
                key = f"features.{idx}.{name}"
                if key not in alexnet:
                    raise ValueError(f"not a torchvision AlexNet state dict (no {key})")
                state[f"convs.{j}.{name}"] = alexnet[key]
            head = [v for k, v in heads.items() if k.startswith(f"lin{j}.") and k.endswith("weight")]
            if len(head) != 1:
                raise ValueError(f"not an LPIPS AlexNet head file (no single lin{j} weight)")
            state[f"lins.{j}.weight"] = head[0]
        model.load_state_dict(state, strict=True)
        return model.eval().requires_grad_(False)


def _load_pickled_state(path) -> dict:
    state = torch.load(str(path), map_location="cpu", weights_only=True)
    if not isinstance(state, dict):
        raise ValueError(f"{path} holds no state dict")
    return state


def load_alex_lpips(alexnet=None, heads=None) -> AlexLPIPS:
    """AlexNet LPIPS from local weights (``core.weights`` kinds 'alexnet' and 'lpips-alex');
    raises ``WeightsMissing`` naming the missing file."""
    from ...weights import resolve_model

    return AlexLPIPS.from_state_dicts(_load_pickled_state(resolve_model(alexnet, "alexnet")),
                                      _load_pickled_state(resolve_model(heads, "lpips-alex")))


class ClipTextScore:
    """Cosine similarity of CLIP embeddings of images and a text (transformers CLIPModel)."""

    mean = (0.48145466, 0.4578275, 0.40821073)
    std = (0.26862954, 0.26130258, 0.27577711)

    def __init__(self, folder):
        from transformers import CLIPModel, CLIPTokenizer

        self.model = CLIPModel.from_pretrained(str(folder), local_files_only=True).eval()
        self.tokenizer = CLIPTokenizer.from_pretrained(str(folder), local_files_only=True)
        self.size = int(self.model.config.vision_config.image_size)

    @classmethod
    def load(cls, name_or_path=None) -> "ClipTextScore":
        """ViT-B/32 by default, found through ``core.weights`` (raises ``WeightsMissing``)."""
        from ...weights import resolve_model

        return cls(resolve_model(name_or_path, "clip-vit"))

    @torch.no_grad()
    def __call__(self, images: torch.Tensor, text: str) -> torch.Tensor:
        """``images (B, 3, H, W)`` in [0, 1] -> ``(B,)`` cosine similarities with ``text``."""
        x = F.interpolate(images.float(), size=(self.size, self.size), mode="bicubic",
                          align_corners=False, antialias=True).clamp(0, 1)
        x = (x - x.new_tensor(self.mean).view(1, 3, 1, 1)) / x.new_tensor(self.std).view(1, 3, 1, 1)
        tokens = self.tokenizer([text], padding=True, return_tensors="pt")
        img = _projected(self.model.get_image_features(pixel_values=x))
        txt = _projected(self.model.get_text_features(**tokens))
        return F.cosine_similarity(img, txt.expand_as(img), dim=-1)


def _projected(out) -> torch.Tensor:
    """The projected embedding: transformers 4 returns it, 5 puts it in ``pooler_output``."""
    return out if torch.is_tensor(out) else out.pooler_output
