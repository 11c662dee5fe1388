"""A training step on the CPU, whole or in parts per thread (``core.training.step``): one JSON line.

Spot (``../shared/meshes/spot.obj``) as a ``MeshGuidance``, the trainer's defaults (64 paths,
batch 4, 224 px), its targets built first. ``step_gradients`` timed over ``STEPS`` camera
batches, the three ways taking turns over ``ROUNDS`` rounds (medians of wall ms per step;
``*_cpu_ms`` the process CPU time): torch on one thread (``one_thread``), on two intra-op
threads with the batch whole (``two_threads_whole``) and on two threads in parts
(``two_threads_parts``). ``kernel_ms``: the CPU time of torch's own ops in one step on one
thread (the torch profiler), ``torch_ops`` their count: the rest of a step is Python and
numpy, which holds the GIL. ``load`` is os.getloadavg()[0] at start and end.
"""
import json
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402
import torch  # noqa: E402
import trimesh  # noqa: E402

from core.guidance.mesh import MeshGuidance  # noqa: E402
from core.training import step as step_module  # noqa: E402
from core.training.config import GenerateConfig  # noqa: E402
from core.training.trainer import _Run  # noqa: E402
from core.vector.losses import build_loss  # noqa: E402
from dev.meshes import SPOT  # noqa: E402

STEPS, ROUNDS = 6, 2


def main():
    load = os.getloadavg()[0]
    config = GenerateConfig(n_paths=64)
    run = _Run(config, MeshGuidance(trimesh.load(SPOT, force="mesh")), build_loss("structure", "sketch"),
               torch.device("cpu"))
    res = config.schedule.resolution
    batches = [config.sampler(0).sample(config.schedule.batch, i, torch.Generator().manual_seed(i), res, res)
               for i in range(STEPS)]
    for cameras in batches:
        step_module.targets_of(run, cameras, 0.3)  # the guidance's views, built once
    ways = {"one_thread": (1, False), "two_threads_whole": (2, False), "two_threads_parts": (2, True)}
    parts = step_module._parts
    wall = {k: [] for k in ways}
    cpu = {k: [] for k in ways}
    try:
        for _ in range(ROUNDS):
            for name, (threads, split) in ways.items():
                torch.set_num_threads(threads)
                step_module._parts = parts if split else (lambda _run, _n: 1)
                for cameras in batches:
                    t, c = time.perf_counter(), time.process_time()
                    step_module.step_gradients(run, cameras, 0.3)
                    wall[name].append(1e3 * (time.perf_counter() - t))
                    cpu[name].append(1e3 * (time.process_time() - c))
        torch.set_num_threads(1)
        step_module._parts = lambda _run, _n: 1
        from torch.profiler import ProfilerActivity, profile

        with profile(activities=[ProfilerActivity.CPU]) as prof:
            step_module.step_gradients(run, batches[0], 0.3)
        events = prof.key_averages()
        kernel_ms = sum(e.self_cpu_time_total for e in events) / 1e3
        n_ops = sum(e.count for e in events)
    finally:
        step_module._parts = parts
    out = {"bench": "step_threads", "paths": config.n_paths, "batch": config.schedule.batch, "resolution": res,
           "steps": STEPS * ROUNDS,
           **{f"{k}_ms": round(float(np.median(v)), 1) for k, v in wall.items()},
           **{f"{k}_cpu_ms": round(float(np.median(v)), 1) for k, v in cpu.items()},
           "kernel_ms": round(kernel_ms, 1), "torch_ops": int(n_ops),
           "load": [round(load, 2), round(os.getloadavg()[0], 2)]}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
