"""Main-thread cost of one Generate timer tick while a generation runs (target <= 5 ms).

A Job is fed synthetic trainer events (128 paths, an event every step as the worker would
post them) without training, and its tick is timed: ticks that only drain the queue and
update the progress, ticks that also write a live snapshot's curves into the scene (at most
one every ``_LIVE_INTERVAL_S``) and, for icons, the ticks that write the fills right after.
Sketch and icon styles. Prints one JSON line (milliseconds).

    .venv/bin/python bench/generate_tick.py
"""
from __future__ import annotations

import importlib
import json
import os
import sys
import time
from types import SimpleNamespace

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
N_PATHS, TICKS = 128, 40


def main() -> None:
    sys.path.insert(0, ROOT)
    import bpy
    from dev.extension_dev import DevExtension

    bpy.ops.wm.read_factory_settings(use_empty=True)
    ext = DevExtension(repo_module="dream3dvg_bench")
    addon = ext.enable()
    gen = importlib.import_module(addon.__name__ + ".operators.generate")
    rng = np.random.default_rng(0)
    out = {"n_paths": N_PATHS}
    try:
        for style, n_points in (("sketch", 4), ("icon", 12)):
            job = gen.Job(gen.Inputs(source="MESH", guidance="mesh", style=style, source_name="bench"),
                          {"steps": 10_000}, bpy.context.scene.name, f"bench {style}")
            job.state, job.matrix = "running", np.eye(4)
            drain, write, fill = [], [], []
            for step in range(-1, TICKS):  # step -1 creates the object (not timed)
                art = {"points": rng.normal(size=(N_PATHS, n_points, 3)).astype(np.float32),
                       "colors": rng.uniform(size=(N_PATHS, 4)).astype(np.float32),
                       "style": style, "stroke_width": 3.0}
                job.events.put(("event", SimpleNamespace(step=step + 2, total=10_000, losses={"total": 1.0},
                                                          art=art, elapsed_s=1.0, eta_s=9.0)))
                due = step < 0 or step % 4 == 0
                job._applied_at = -float("inf") if due else time.perf_counter()
                applied, filling = job.applied_step, job._fill_pending is not None
                job.tick()
                if step >= 0:
                    kind = fill if filling else write if job.applied_step != applied else drain
                    kind.append(job.tick_ms[-1])
            out[style] = {"drain_ms_median": round(float(np.median(drain)), 3),
                          "write_ms_median": round(float(np.median(write)), 3),
                          "write_ms_max": round(float(np.max(write)), 3)}
            if fill:  # icons: the fill meshes follow on the tick after the curves
                out[style].update(fill_ms_median=round(float(np.median(fill)), 3),
                                  fill_ms_max=round(float(np.max(fill)), 3))
    finally:
        ext.close()
    out["live_interval_s"] = gen._LIVE_INTERVAL_S
    print(json.dumps(out))


if __name__ == "__main__":
    main()
    from dev.bpy_exit import leave

    leave(0)
