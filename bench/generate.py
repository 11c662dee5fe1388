"""Benchmark of generation from a mesh: prints ONE JSON line.

A 64-stroke sketch of Suzanne (224 px, batch 4, 1000 steps; target <= 10 min on 2 cores,
mean test-view chamfer clearly below the untrained initialisation, visibility accuracy
>= 95%) and a 128-path icon of Suzanne (issue 12: <= 6 min). The line records the machine's
load average (``os.getloadavg``) at the start and the end: on a shared machine other runs
inflate the times. ``--quick`` runs a few steps of each to check that the benchmark works.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from core.guidance.mesh import MeshGuidance  # noqa: E402
from core.training.config import GenerateConfig, ProgressConfig, ScheduleConfig  # noqa: E402
from core.training.report import measure  # noqa: E402
from core.training.trainer import generate  # noqa: E402
from dev.meshes import suzanne  # noqa: E402


def run(style: str, n_paths: int, steps: int, mesh) -> dict:
    guidance = MeshGuidance(mesh, style=style)
    config = GenerateConfig(style=style, n_paths=n_paths,
                            schedule=ScheduleConfig(steps=steps, batch=4, resolution=224),
                            progress=ProgressConfig(event_every=steps + 1))
    started = time.perf_counter()
    artifact = generate(config, guidance)
    wall = time.perf_counter() - started
    out = {"paths": n_paths, "steps": steps, "wall_s": round(wall, 1), "s_per_step": round(wall / steps, 3)}
    if style == "sketch":
        after, before = measure(artifact, guidance, config)
        out.update(chamfer_px_init=round(before["mean"]["chamfer_px"], 2),
                   chamfer_px=round(after["mean"]["chamfer_px"], 2),
                   visibility_accuracy=round(after["mean"]["visibility_accuracy"], 4),
                   curve_accuracy=round(after["mean"]["curve_accuracy"], 4))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="a few steps only (checks the benchmark runs)")
    parser.add_argument("--sketch-steps", type=int, default=None, help="steps of the sketch run (1000; 0 skips it)")
    parser.add_argument("--icon-steps", type=int, default=None, help="steps of the icon run (1000; 0 skips it)")
    args = parser.parse_args()
    torch.set_num_threads(2)
    mesh = suzanne()
    steps = {"sketch": 10, "icon": 5} if args.quick else {"sketch": 1000, "icon": 1000}
    for style, chosen in (("sketch", args.sketch_steps), ("icon", args.icon_steps)):
        steps[style] = steps[style] if chosen is None else chosen
    result = {"bench": "generate", "quick": args.quick, "threads": torch.get_num_threads(),
              "load_average_start": [round(x, 2) for x in os.getloadavg()]}
    for style, n_paths in (("sketch", 64), ("icon", 128)):
        if steps[style] > 0:
            result[style] = run(style, n_paths, steps[style], mesh)
    result["load_average_end"] = [round(x, 2) for x in os.getloadavg()]
    result["targets"] = {"sketch_wall_s": 600, "icon_wall_s": 360, "visibility_accuracy": 0.95}
    print(json.dumps(result))


if __name__ == "__main__":
    main()
