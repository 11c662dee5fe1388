"""Benchmark of the CPU Gaussian renderer; prints one JSON line.

- 20k Gaussians covering a sphere (core.gaussians.from_mesh), 256x256, rgb+alpha+depth:
  median forward ms and forward+backward ms (targets: <= 200 and <= 600 on 2 cores).
- 200k Gaussians at 512x512: forward ms (no grad) and forward+backward ms, each with the
  peak resident memory during the call (sampled from /proc every 2 ms).
"""
import json
import os
import statistics
import sys
import threading
import time

import torch
import trimesh

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from core.camera import test_views  # noqa: E402
from core.gaussians import from_mesh, render  # noqa: E402


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def with_peak_rss(fn):
    """(seconds, peak RSS MB during fn, RSS MB before)."""
    before = rss_mb()
    peak = [before]
    done = threading.Event()

    def sample():
        while not done.is_set():
            peak[0] = max(peak[0], rss_mb())
            time.sleep(0.002)

    thread = threading.Thread(target=sample)
    thread.start()
    t0 = time.perf_counter()
    fn()
    seconds = time.perf_counter() - t0
    done.set()
    thread.join()
    return seconds, max(peak[0], rss_mb()), before


def median_ms(fn, repeats=5):
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def forward_backward(g, cam):
    out = render(g, cam)
    (out["rgb"].mean() + out["alpha"].mean() + out["depth"].mean()).backward()


def main():
    torch.set_num_threads(2)
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=1.0)
    cam = test_views(256, 256)[1]
    g = from_mesh(sphere, n=20_000, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        fwd = median_ms(lambda: render(g, cam))
    g.requires_grad_()
    fwd_bwd = median_ms(lambda: forward_backward(g, cam))

    big = from_mesh(sphere, n=200_000, generator=torch.Generator().manual_seed(0))
    cam512 = cam.with_size(512, 512)
    with torch.no_grad():
        render(big, cam512)  # warm-up
        big_fwd, big_peak, big_base = with_peak_rss(lambda: render(big, cam512))
    big.requires_grad_()
    big_fb, big_fb_peak, big_fb_base = with_peak_rss(lambda: forward_backward(big, cam512))
    x = torch.randn(10_000_000)
    calibration = median_ms(lambda: x * 2.0)  # ~5 ms on 2 quiet cores: shows machine load
    print(json.dumps({
        "bench": "gaussians", "threads": torch.get_num_threads(),
        "calibration_mul_10M_ms": round(calibration, 1),
        "n20k_256_forward_ms": round(fwd, 1), "n20k_256_forward_backward_ms": round(fwd_bwd, 1),
        "n200k_512_forward_ms": round(1e3 * big_fwd, 1),
        "n200k_512_forward_peak_rss_mb": round(big_peak, 1),
        "n200k_512_forward_rss_before_mb": round(big_base, 1),
        "n200k_512_forward_backward_ms": round(1e3 * big_fb, 1),
        "n200k_512_forward_backward_peak_rss_mb": round(big_fb_peak, 1),
        "n200k_512_forward_backward_rss_before_mb": round(big_fb_base, 1),
    }))


if __name__ == "__main__":
    main()
