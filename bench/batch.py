"""Batch throughput on a local Ray: 8 small mesh items with 1 worker and with 2 (issue 13).

Prints one JSON line: wall seconds of each run (Ray's start-up apart), the speed-up, and
Ray's overhead per item: the share of a worker's time that is not the item's own work
(scheduling, worker start and imports, moving the outputs back, writing results), i.e.
(workers x wall - sum of item seconds) / items; with 2 workers it also holds the tail where
one worker waits for the other's last item. The load average says how busy the machine was,
since the 2 cores may be shared.
"""
from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import ray  # noqa: E402
import trimesh  # noqa: E402

from batch import cli  # noqa: E402
from batch.items import Settings, parse_items  # noqa: E402
from batch.store import Store  # noqa: E402

SETTINGS = Settings(steps=40, paths=16, resolution=96, blend=False)
SHAPES = {"ball": lambda: trimesh.creation.icosphere(subdivisions=2), "box": trimesh.creation.box,
          "can": lambda: trimesh.creation.cylinder(0.5, 1.0, sections=24), "cone": lambda: trimesh.creation.cone(0.5, 1.0),
          "capsule": lambda: trimesh.creation.capsule(1.0, 0.4), "ring": lambda: trimesh.creation.annulus(0.3, 0.6, 1.0),
          "blob": lambda: trimesh.creation.icosphere(subdivisions=1).apply_scale((1.0, 0.6, 0.8)),
          "slab": lambda: trimesh.creation.box((1.0, 0.3, 0.6))}


def measure(items, workers: int, out: Path) -> dict:
    started = time.perf_counter()
    cli.start_ray(None, workers)
    up = time.perf_counter() - started
    try:
        started = time.perf_counter()
        counts = cli.run(items, Store(out))
        wall = time.perf_counter() - started
    finally:
        ray.shutdown()
    assert counts == {"done": len(items), "failed": 0}, counts
    work = sum(r["seconds"] for r in Store(out).latest().values())
    return {"ray_start_s": round(up, 1), "wall_s": round(wall, 1), "item_s_mean": round(work / len(items), 2),
            "overhead_s_per_item": round((workers * wall - work) / len(items), 2)}


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for name, make in SHAPES.items():
            make().export(tmp / f"{name}.obj")
        items = parse_items([str(tmp / f"{name}.obj") for name in SHAPES], SETTINGS)
        load = os.getloadavg()[0]
        one, two = (measure(items, workers, tmp / f"out{workers}") for workers in (1, 2))
    print(json.dumps({"bench": "batch", "items": len(items), "settings": vars(SETTINGS), "workers_1": one,
                      "workers_2": two, "speedup": round(one["wall_s"] / two["wall_s"], 2),
                      "items_per_min_2_workers": round(60 * len(items) / two["wall_s"], 1),
                      "cpu_count": os.cpu_count(), "loadavg_1min_before": round(load, 2),
                      "loadavg_1min_after": round(os.getloadavg()[0], 2)}))


if __name__ == "__main__":
    main()
