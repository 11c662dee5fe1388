"""Seconds per joint text-guidance step with the real SD-2.1-base architecture (random weights:
the speed does not depend on the values). Prints ONE JSON line.

One step = TextGuidance.targets(cameras, p) (render the Gaussians, VAE encode with gradient,
strided DDIM inversion + one CFG UNet call, ISM backward + Adam, x0* decode) plus the vector
branch's rasterisation, loss and backward against the returned targets, as in core.training.trainer.

    python bench/text_step.py                       # 512 px, batch 4, 3 timed steps (GPU)
    python bench/text_step.py --steps 1 --batch 1 --res 256   # a quick CPU form
    python bench/text_step.py --low-memory          # attention slicing, VAE checkpointing, 256 px
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
import warnings

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [ROOT, os.path.join(ROOT, "tests", "core")]  # the random-weight models are a test helper

import torch  # noqa: E402

# SD-2.1-base (stabilityai/stable-diffusion-2-1-base): unet/config.json, vae/config.json and
# text_encoder/config.json (OpenCLIP ViT-H/14 text tower, penultimate layer: 23 layers).
SD21_UNET = dict(sample_size=64, in_channels=4, out_channels=4, layers_per_block=2,
                 block_out_channels=(320, 640, 1280, 1280),
                 down_block_types=("CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "DownBlock2D"),
                 up_block_types=("UpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D"),
                 attention_head_dim=(5, 10, 20, 20), cross_attention_dim=1024, use_linear_projection=True,
                 norm_num_groups=32, norm_eps=1e-5, act_fn="silu", flip_sin_to_cos=True, freq_shift=0,
                 downsample_padding=1, mid_block_scale_factor=1, center_input_sample=False)
SD21_VAE = dict(in_channels=3, out_channels=3, latent_channels=4, layers_per_block=2, norm_num_groups=32,
                block_out_channels=(128, 256, 512, 512), down_block_types=("DownEncoderBlock2D",) * 4,
                up_block_types=("UpDecoderBlock2D",) * 4, act_fn="silu", sample_size=768, scaling_factor=0.18215)
SD21_TEXT = dict(vocab_size=49408, hidden_size=1024, intermediate_size=4096, num_hidden_layers=23,
                 num_attention_heads=16, max_position_embeddings=77, hidden_act="gelu", projection_dim=512,
                 layer_norm_eps=1e-5)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=3, help="timed steps (after one warm-up step)")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--res", type=int, default=None, help="diffusion resolution (default 512, 256 low-memory)")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--low-memory", action="store_true")
    ap.add_argument("--gaussians", type=int, default=20000)
    ap.add_argument("--no-warmup", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(2)
    warnings.simplefilter("ignore")

    from core.camera import CameraSampler
    from core.device import pick_device
    from core.guidance.text import TextGaussiansConfig, TextGuidance, TextRuntimeConfig
    from diffusion_fixtures import random_models
    from core.vector.losses import build_loss
    from core.vector.paths import init_from_points
    from core.vector.raster import render_batch

    device = pick_device(args.device)
    dtype = torch.float16 if device.type == "cuda" else torch.float32
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        models = random_models(SD21_UNET, SD21_VAE, SD21_TEXT, tmp, device=device, dtype=dtype)
    build_s = time.perf_counter() - t0
    guidance = TextGuidance("a corgi sneezing", models=models, runtime=TextRuntimeConfig(low_memory=args.low_memory),
                            resolution=args.res, gaussians=TextGaussiansConfig(n_gaussians=args.gaussians), seed=0)
    res = guidance.resolution
    gen = torch.Generator().manual_seed(0)
    art = init_from_points(guidance.initial_points(4096, gen), 32, "sketch", generator=gen, scale=4.0)
    points = art.points.to(device).clone().requires_grad_(True)
    opt = torch.optim.Adam([points], lr=0.01)
    loss_fn = build_loss("structure", "sketch")
    sampler = CameraSampler(every=500)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()

    def step(i: int, total: int) -> None:
        cams = sampler.sample(args.batch, i, gen, 224, 224)
        targets = guidance.targets(cams, i / max(total, 1)).to(device)
        a = type(art)(points, "sketch", art.colors.to(device), art.stroke_width)
        loss, _ = loss_fn(render_batch(a, cams), targets, i / max(total, 1))
        opt.zero_grad()
        loss.backward()
        opt.step()
        if device.type == "cuda":
            torch.cuda.synchronize()

    if not args.no_warmup:
        step(0, args.steps)
    times = []
    for i in range(args.steps):
        start = time.perf_counter()
        step(i, args.steps)
        times.append(time.perf_counter() - start)
    sec = sorted(times)[len(times) // 2]
    out = {
        "bench": "text_step", "device": torch.cuda.get_device_name() if device.type == "cuda" else str(device),
        "dtype": str(dtype).replace("torch.", ""), "res": res, "batch": args.batch, "low_memory": args.low_memory,
        "gaussians": guidance.gaussians.n, "timed_steps": args.steps, "s_per_step": round(sec, 3),
        "s_per_step_all": [round(t, 3) for t in times], "unet_calls_per_chunk": guidance.last_step["unet_calls"],
        "projected_2000_steps_min": round(sec * 2000 / 60, 1), "model_build_s": round(build_s, 1),
        "threads": torch.get_num_threads(),
    }
    if device.type == "cuda":
        out["peak_gpu_mem_gb"] = round(torch.cuda.max_memory_allocated() / 2 ** 30, 2)
    out["peak_rss_gb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20, 1)  # KiB
    print(json.dumps(out))


if __name__ == "__main__":
    main()
