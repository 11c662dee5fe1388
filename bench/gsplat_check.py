"""Our torch Gaussian renderer against gsplat's CUDA rasteriser: one JSON line.

20k Gaussians from a sphere (``core.gaussians.from_mesh``) at 256x256, seen from the 16 test
views: max and mean absolute difference of rgb, alpha and depth (where alpha > 0.5) between
``backend="torch"`` and ``backend="gsplat"`` on the same CUDA device, and the median forward
and forward+backward milliseconds of each. Without CUDA or gsplat it says which is missing
(and still times the torch backend on the device it has).
"""
import json
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch  # noqa: E402
import trimesh  # noqa: E402

from core.camera import test_views  # noqa: E402
from core.gaussians import from_mesh, render  # noqa: E402


def _sync():
    if torch.cuda.is_available():
        torch.cuda.synchronize()


def median_ms(fn, repeats=5) -> float:
    fn()
    times = []
    for _ in range(repeats):
        _sync()
        t0 = time.perf_counter()
        fn()
        _sync()
        times.append(time.perf_counter() - t0)
    return round(1e3 * statistics.median(times), 2)


def timings(g, cam, backend) -> dict:
    def forward_backward():
        out = render(g, cam, backend=backend)
        (out["rgb"].mean() + out["alpha"].mean() + out["depth"].mean()).backward()

    with torch.no_grad():
        fwd = median_ms(lambda: render(g, cam, backend=backend))
    return {"forward_ms": fwd, "forward_backward_ms": median_ms(forward_backward)}


def main():
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        import gsplat  # noqa: F401
        missing = None if device.type == "cuda" else "CUDA"
    except ImportError:
        missing = "gsplat" if device.type == "cuda" else "CUDA and gsplat"
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=1.0)
    g = from_mesh(sphere, n=20_000, generator=torch.Generator().manual_seed(0)).to(device)
    views = test_views(256, 256)
    out = {"bench": "gsplat_check", "device": torch.cuda.get_device_name() if device.type == "cuda" else "cpu",
           "missing": missing}
    if missing is None:
        diffs = {"rgb": [], "alpha": [], "depth": []}
        with torch.no_grad():
            for cam in views:
                a, b = render(g, cam, backend="torch"), render(g, cam, backend="gsplat")
                solid = (a["alpha"] > 0.5) & (b["alpha"] > 0.5)
                for key in diffs:
                    d = (a[key] - b[key]).abs()
                    d = d[solid] if key == "depth" else d
                    diffs[key].append((float(d.max()), float(d.mean())))
        out["max_abs"] = {k: round(max(m for m, _ in v), 5) for k, v in diffs.items()}
        out["mean_abs"] = {k: round(statistics.mean(m for _, m in v), 6) for k, v in diffs.items()}
    g.requires_grad_()
    out["torch"] = timings(g, views[1], "torch")
    if missing is None:
        out["gsplat"] = timings(g, views[1], "gsplat")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
