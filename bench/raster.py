"""Rasteriser speed and memory: prints ONE JSON line.

Median forward and forward+backward milliseconds (CPU with ``--threads`` torch threads, 2
by default, or ``--device cuda``) for 32/128/512 sketch paths, "short" (a fresh init:
strokes a few px long) and "long" (canvas-spanning: control points anywhere in the unit
sphere), at 224 and 512 px, batch 1 and 4, and for 128 filled icons (224 px batch 1 and 4,
the icon training step, and 512 px batch 1). Peak memory is the peak resident set size
(``resource.getrusage``, ru_maxrss) of a fresh subprocess rendering 512 long paths at
512 px, batch 4, forward+backward, next to the current RSS of the same process before
rendering (always on the CPU; ru_maxrss is in KiB on Linux).
``--quick``: one repeat, no 512-path runs at 512 px batch 4 except the memory probe.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
# Idle OpenMP threads sleep instead of spinning: on a shared or busy machine spinning
# threads steal the cores the working ones need (measured here: 20-60x slower with 2
# threads). Must be set before torch loads its OpenMP runtime; an explicit setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

from core.camera import orbit_camera  # noqa: E402
from core.vector.paths import VectorArt, random_init  # noqa: E402
from core.vector.raster import render_batch  # noqa: E402


def make_art(kind: str, n: int, seed: int = 0) -> VectorArt:
    gen = torch.Generator().manual_seed(seed)
    if kind == "short":
        return random_init(n, "sketch", gen)
    if kind == "long":
        d = torch.randn((n, 4, 3), generator=gen)
        r = torch.rand((n, 4, 1), generator=gen) ** (1 / 3)
        return VectorArt(d / d.norm(dim=-1, keepdim=True) * r, "sketch")
    return random_init(n, "icon", gen, scale=3.0)


def cameras(batch: int, size: int):
    return [orbit_camera(3.5, 360.0 * i / batch + 20.0, 70.0, 0.55, size, size) for i in range(batch)]


def _sync(device: str):
    if device == "cuda":
        torch.cuda.synchronize()


def time_one(art: VectorArt, cams, repeats: int, device: str = "cpu"):
    fwd, both = [], []
    for _ in range(repeats + 1):  # the first run warms up
        points = art.points.detach().clone().to(device).requires_grad_(True)
        colors = art.colors.detach().clone().to(device).requires_grad_(True)
        live = VectorArt(points, art.style, colors, art.stroke_width)
        _sync(device)
        t0 = time.perf_counter()
        img = render_batch(live, cams)
        _sync(device)
        t1 = time.perf_counter()
        img.mean().backward()
        _sync(device)
        t2 = time.perf_counter()
        fwd.append((t1 - t0) * 1e3)
        both.append((t2 - t0) * 1e3)
    return round(statistics.median(fwd[1:]), 1), round(statistics.median(both[1:]), 1)


def _current_rss_mb() -> float:
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20
    except OSError:  # not Linux: the peak so far is the best we have
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def memory_probe() -> dict:
    """Run in a fresh process: peak RSS of the 512-path, 512 px, batch-4 forward+backward."""
    before = _current_rss_mb()
    art = make_art("long", 512)
    points = art.points.clone().requires_grad_(True)
    img = render_batch(VectorArt(points, "sketch"), cameras(4, 512))
    img.mean().backward()
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"rss_before_mb": round(before), "peak_rss_mb": round(peak)}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu", help="cpu (default) or cuda")
    parser.add_argument("--memory-probe", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.memory_probe:
        print(json.dumps(memory_probe()))
        return
    repeats = 1 if args.quick else 3
    results = {}
    start = time.perf_counter()
    for kind in ("short", "long"):
        for n in (32, 128, 512):
            for size in (224, 512):
                for batch in (1, 4):
                    if args.quick and n == 512 and size == 512 and batch == 4:
                        continue
                    fwd, both = time_one(make_art(kind, n), cameras(batch, size), repeats, args.device)
                    results[f"sketch_{kind}_{n}_{size}px_b{batch}"] = {"fwd_ms": fwd, "fwd_bwd_ms": both}
    for size, batch in ((224, 1), (224, 4), (512, 1)):
        fwd, both = time_one(make_art("icon", 128), cameras(batch, size), repeats, args.device)
        results[f"icon_128_{size}px_b{batch}"] = {"fwd_ms": fwd, "fwd_bwd_ms": both}
    probe = subprocess.run([sys.executable, os.path.abspath(__file__), "--memory-probe",
                            "--threads", str(args.threads)], capture_output=True, text=True, check=True)
    memory = json.loads(probe.stdout.strip().splitlines()[-1])
    targets = {"short128_224_b1_fwd_bwd_ms<=100": results["sketch_short_128_224px_b1"]["fwd_bwd_ms"] <= 100,
               "long128_224_b1_fwd_bwd_ms<=500": results["sketch_long_128_224px_b1"]["fwd_bwd_ms"] <= 500,
               "mem512_512_b4_peak_rss<3GB": memory["peak_rss_mb"] < 3072}
    print(json.dumps({"bench": "raster", "threads": args.threads, "device": args.device,
                      "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"), "quick": args.quick,
                      "timings": results, "memory": {**memory, "what": "peak RSS (ru_maxrss) of a fresh "
                                                     "process, 512 long paths, 512 px, batch 4, fwd+bwd"},
                      "targets_met": targets, "total_s": round(time.perf_counter() - start, 1)}))


if __name__ == "__main__":
    main()
