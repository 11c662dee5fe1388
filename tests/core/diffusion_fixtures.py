"""Stable Diffusion models of a given architecture with random weights, for the text-mode
tests and ``bench/text_step.py``: the shapes and the speed of an architecture, no download.

A byte-level CLIP tokenizer (every text tokenises, no vocabulary file to fetch) and the
diffusers folder layout that ``core.guidance.text.load_diffusion`` reads.
"""
from __future__ import annotations

import json
from pathlib import Path

import torch

from core.guidance.text import DiffusionModels

def _byte_chars() -> list[str]:
    """CLIP's (GPT-2's) byte -> printable unicode table, so any text tokenises."""
    keep = [*range(ord("!"), ord("~") + 1), *range(ord("¡"), ord("¬") + 1), *range(ord("®"), ord("ÿ") + 1)]
    extra = [b for b in range(256) if b not in keep]
    return [chr(c) for c in keep] + [chr(256 + i) for i in range(len(extra))]


def byte_level_tokenizer(folder, merges=("t h", "th e</w>", "c a", "ca t</w>")):
    """A CLIPTokenizer whose vocabulary is the 256 byte symbols (+ end-of-word forms), a few
    merges and the two special tokens: written to ``folder`` (vocab.json, merges.txt)."""
    from transformers import CLIPTokenizer
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    chars = _byte_chars()
    vocab = {c: i for i, c in enumerate(chars + [c + "</w>" for c in chars])}
    for m in merges:
        vocab.setdefault(m.replace(" ", ""), len(vocab))
    for special in ("<|startoftext|>", "<|endoftext|>"):
        vocab[special] = len(vocab)
    (folder / "vocab.json").write_text(json.dumps(vocab), encoding="utf-8")
    (folder / "merges.txt").write_text("#version: 0.2\n" + "\n".join(merges) + "\n", encoding="utf-8")
    return CLIPTokenizer(str(folder / "vocab.json"), str(folder / "merges.txt"), model_max_length=77)


def random_models(unet_config: dict, vae_config: dict, text_config: dict, tokenizer_dir,
                  device="cpu", dtype=torch.float32, seed: int = 0) -> DiffusionModels:
    """:class:`DiffusionModels` of the given architecture with random weights and SD's
    scaled-linear DDIM schedule; the text config's vocabulary must cover the byte tokenizer."""
    from diffusers import AutoencoderKL, DDIMScheduler, UNet2DConditionModel
    from transformers import CLIPTextConfig, CLIPTextModel
    torch.manual_seed(seed)
    tok = byte_level_tokenizer(tokenizer_dir)
    ids = {"bos_token_id": tok.bos_token_id, "eos_token_id": tok.eos_token_id, "pad_token_id": tok.pad_token_id}
    text_config = {"vocab_size": max(len(tok), text_config.get("vocab_size", 0)), **text_config, **ids}
    dev = torch.device(device)
    with dev:  # build in place: the SD 2.1 UNet is 865M parameters
        unet, vae = UNet2DConditionModel(**unet_config), AutoencoderKL(**vae_config)
        text = CLIPTextModel(CLIPTextConfig(**text_config))
    scheduler = DDIMScheduler(beta_schedule="scaled_linear", beta_start=0.00085, beta_end=0.012,
                              clip_sample=False, set_alpha_to_one=False)
    for m in (unet, vae, text):
        m.to(dev, dtype).eval().requires_grad_(False)
    return DiffusionModels(unet, vae, text, tok, scheduler, dev, dtype)


def save_models(models: DiffusionModels, folder) -> Path:
    """Write ``models`` in the diffusers folder layout (what ``load_diffusion`` reads)."""
    folder = Path(folder)
    for name in ("unet", "vae", "text_encoder", "tokenizer", "scheduler"):
        getattr(models, name).save_pretrained(folder / name)
    (folder / "model_index.json").write_text(json.dumps({
        "_class_name": "StableDiffusionPipeline", "unet": ["diffusers", "UNet2DConditionModel"],
        "vae": ["diffusers", "AutoencoderKL"], "text_encoder": ["transformers", "CLIPTextModel"],
        "tokenizer": ["transformers", "CLIPTokenizer"], "scheduler": ["diffusers", "DDIMScheduler"],
        "safety_checker": [None, None], "feature_extractor": [None, None]}), encoding="utf-8")
    return folder
