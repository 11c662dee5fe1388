"""Generate many items on Ray, locally or on a cluster, resumable, with a gallery.

    python scripts/batch.py ITEM... --out DIR [--address ADDR] [--workers N]
           [--style sketch|icon] [--paths N] [--steps N] [--resolution N] [--seed N] [--no-blend]

ITEM: a mesh file trimesh reads, a 3DGS ``.ply`` splat, ``text:PROMPT``, or a ``.jsonl`` list of
items (``{"item": ..., "style": ..., "steps": ...}`` per line; relative paths are relative to
the list). Without ``--address`` a local Ray of ``--workers`` CPUs is started; ``--address
auto`` or ``ray://host:port`` uses a running cluster (item files must be readable on its
nodes; results come back to this machine). Each item is one ``core.training.trainer.generate``
(``batch/worker.py``); ``DIR/results.jsonl`` gets a line per finished item,
``DIR/<slug>/`` its outputs, ``DIR/index.html`` the gallery. A rerun skips the items
already done. Exit code 0 when every item is done, 1 when some failed, 2 for bad input
(every setting, item file and the resources are checked before Ray starts), 130 when
interrupted (Ctrl-C; the finished items are kept and a rerun resumes).
"""
from __future__ import annotations

import argparse
import math
import os
import socket
import sys
import time
from dataclasses import asdict
from pathlib import Path

import ray
from tqdm import tqdm

from core.files import check_writable
from core.guidance.detail import DETAIL

from .gallery import write_gallery
from .items import GROUNDS, STYLES, ItemError, Settings, check_settings, parse_items
from .store import ARTIFACT, GALLERY, RESULTS, VIEWS, Store

ROOT = Path(__file__).resolve().parents[1]
# Ray reruns an item whose worker died (killed, out of memory) this many times; an error of
# the item itself (a bad file, missing weights) is final at once.
MAX_RETRIES = 3
# Not shipped to a cluster with the code (working_dir).
UPLOAD_EXCLUDES = [".git", ".venv", "out", "dist", "docs", "**/__pycache__"]
# Seconds to reach a cluster's address: Ray itself retries an address where nothing
# listens for ever.
CONNECT_TIMEOUT = 10.0
INTERRUPTED = 130  # the shell's code for Ctrl-C
SHOWN = 4  # running items named on the progress line; the others are counted


@ray.remote(num_cpus=0)
class Progress:
    """The latest (phase, step, steps, eta_s) of each started item by slug, posted by the
    workers and read by the driver at each poll: Ray does not tell the driver which tasks run."""

    def __init__(self):
        self.states = {}

    def post(self, slug, phase, step=None, steps=None, eta_s=None):
        self.states[slug] = (phase, step, steps, eta_s)

    def latest(self):
        return self.states


@ray.remote(max_retries=MAX_RETRIES)
def generate_item(item, progress) -> dict:
    """The item's outputs, or its error message; seconds either way. Torch uses as many
    threads as the item has CPUs."""
    import torch

    from .worker import run_item

    torch.set_num_threads(max(1, int(ray.get_runtime_context().get_assigned_resources().get("CPU", 1))))
    started = time.perf_counter()
    try:
        result = run_item(item, lambda *state: progress.post.remote(item.slug, *state))
    except Exception as exc:  # the item's own failure: recorded with its message, not retried
        result = {"error": f"{type(exc).__name__}: {exc}"}
    return {**result, "seconds": round(time.perf_counter() - started, 2)}


def reach(address: str) -> None:
    """ItemError unless something listens at ``address`` (``host:port`` or
    ``ray://host:port``; ``auto`` is Ray's to find) within ``CONNECT_TIMEOUT``."""
    if address == "auto":
        return
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        raise ItemError(f"--address {address!r} is none of auto, HOST:PORT, ray://HOST:PORT")
    try:
        socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT).close()
    except OSError as exc:
        raise ItemError(f"--address {address}: no Ray cluster answers there within {CONNECT_TIMEOUT:g} s "
                        f"({exc.strerror or exc})") from None


def start_ray(address: str | None, workers: int | None) -> bool:
    """Join ``address`` (``reach`` it first) or start a local Ray of ``workers`` CPUs; False
    when Ray already runs in this process (the tests' shared cluster), which is then used as
    it is. ItemError when ``auto`` finds no cluster."""
    if ray.is_initialized():
        return False
    env = {"OMP_WAIT_POLICY": "PASSIVE"}  # spinning OpenMP threads starve the working ones
    if address is None:  # workers on this machine import the code where it lies
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)
        ray.init(num_cpus=workers or os.cpu_count(), include_dashboard=False, log_to_driver=False,
                 runtime_env={"env_vars": env})
        return True
    try:
        ray.init(address=address, log_to_driver=False,
                 runtime_env={"env_vars": env, "working_dir": str(ROOT), "excludes": UPLOAD_EXCLUDES})
    except ConnectionError as exc:  # "auto" with no cluster running
        raise ItemError(f"--address {address}: {exc}") from None
    return True


def check_resources(args) -> None:
    """ItemError naming a flag whose resources are no count, or more than a worker has: an
    item asking for more CPUs than any node holds waits for ever. The local Ray is checked
    before it starts, a cluster once joined (``check_fits``)."""
    if args.workers is not None and args.workers < 1:
        raise ItemError(f"--workers must be at least 1, got {args.workers}")
    for flag, value in (("--item-cpus", args.item_cpus), ("--text-gpus", args.text_gpus)):
        if value is not None and (not math.isfinite(value) or value <= 0):
            raise ItemError(f"{flag} must be a number > 0, got {value:g}")
    if args.address is None and args.item_cpus is not None:
        check_fits(args.item_cpus, args.workers or os.cpu_count(), "the local Ray (--workers)")


def check_fits(item_cpus: float, cpus: float, where: str) -> None:
    if item_cpus > cpus:
        raise ItemError(f"--item-cpus {item_cpus:g} is more than the {cpus:g} CPUs of {where}: "
                        "no item could ever start")


def largest_node_cpus() -> float:
    return max((node["Resources"].get("CPU", 0.0) for node in ray.nodes() if node["Alive"]), default=0.0)


def cpu_shares(items: int, free: float, largest: float) -> list[int]:
    """The CPUs of each of ``items`` items: 1 each when there are at least as many items as
    free CPUs, else the free CPUs split as evenly as whole CPUs go, at most a node's each
    (an item runs on one node)."""
    whole = int(free)
    if items >= whole:
        return [1] * items
    return [min(int(largest), whole // items + (i < whole % items)) for i in range(items)]


def progress_text(item, state) -> str:
    """One item's part of the progress line: its phase, and in training its step and ETA."""
    phase, step, steps, eta_s = state
    name = item.item if item.prompt is not None else Path(item.item).name
    if phase != "train":
        return f"{name}: {phase}"
    return f"{name}: train {step}/{steps} ETA {tqdm.format_interval(eta_s)}"


def resources(item, item_cpus: float, text_gpus: float | None) -> dict:
    """Text items take ``text_gpus`` (None: the cluster has no GPU, where they would wait
    for ever, so they take CPUs like the other items)."""
    if item.prompt is not None and text_gpus is not None:
        return {"num_gpus": text_gpus, "num_cpus": 1}
    return {"num_cpus": item_cpus}


def line_of(item, **fields) -> dict:
    return {"item": item.item, "slug": item.slug, "sha1": item.digest, "settings": asdict(item.settings), **fields}


def record_of(item, result: dict, store: Store) -> dict:
    """The results.jsonl line of a finished task, its folder installed when it is done."""
    if "error" in result:
        return line_of(item, status="failed", error=result["error"], seconds=result["seconds"])
    folder = store.install(item.slug, result["files"])
    if "warning" in result["metrics"]:
        tqdm.write(f"{item.item}: warning: {result['metrics']['warning']}", file=sys.stderr)
    return line_of(item, status="done", seconds=result["seconds"], artifact=str(folder / ARTIFACT),
                   views=str(folder / VIEWS), metrics=result["metrics"])


def run(items, store: Store, item_cpus: float | None = None, text_gpus: float = 1) -> dict:
    """Run ``items`` on Ray, appending each line as its item finishes; counts of each status.
    ``item_cpus`` None: fewer items than free CPUs share those (``cpu_shares``), else 1 each."""
    counts = {"done": 0, "failed": 0}
    if ray.cluster_resources().get("GPU", 0) == 0:
        if any(item.prompt is not None for item in items):
            print("no GPU in the Ray cluster: text items run on CPUs (minutes per step)", file=sys.stderr)
        text_gpus = None
    on_cpus = [item for item in items if item.prompt is None or text_gpus is None]
    shares = ([item_cpus] * len(on_cpus) if item_cpus is not None else
              cpu_shares(len(on_cpus), ray.available_resources().get("CPU", 0), largest_node_cpus()))
    cpus = dict(zip(on_cpus, shares))
    progress = Progress.remote()
    pending = {generate_item.options(**resources(item, cpus.get(item), text_gpus)).remote(item, progress): item
               for item in items}
    with tqdm(total=len(items), unit="item", dynamic_ncols=True, file=sys.stderr) as bar:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
            for ref in ready:
                item = pending.pop(ref)
                try:
                    record = record_of(item, ray.get(ref), store)
                except ray.exceptions.RayError as exc:  # its worker died on every try
                    record = line_of(item, status="failed", error=f"{type(exc).__name__}: {exc}".splitlines()[0])
                store.append(record)
                write_gallery(store)
                counts[record["status"]] += 1
                bar.update(1)
            states = ray.get(progress.latest.remote())
            running = [progress_text(item, states[item.slug]) for item in pending.values() if item.slug in states]
            more = f" (+{len(running) - SHOWN} more)" if len(running) > SHOWN else ""
            bar.set_postfix_str(f"done {counts['done']}, failed {counts['failed']}, running {len(running)}"
                                + "".join(f"; {text}" for text in running[:SHOWN]) + more)
    return counts


def parse_args(argv):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("items", nargs="+", metavar="ITEM", help="mesh file, .ply splat, text:PROMPT or .jsonl list")
    parser.add_argument("--out", required=True, help="folder of the results (resumed when it has some)")
    parser.add_argument("--address", help="a running Ray cluster: auto or ray://host:port (default: a local one)")
    parser.add_argument("--workers", type=int, help="CPUs of the local Ray (default: this machine's)")
    parser.add_argument("--style", choices=STYLES, default="sketch")
    parser.add_argument("--paths", type=int, help="strokes / icon paths (default: the style's)")
    parser.add_argument("--steps", type=int, help="optimisation steps (default: the style's)")
    parser.add_argument("--resolution", type=int, default=224)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--up", choices=("Z", "Y"), default="Z", help="up axis of the mesh files")
    parser.add_argument("--no-blend", action="store_true", help="skip the .blend files")
    parser.add_argument("--detail", type=float, default=DETAIL,
                        help=f"the smallest feature worth a line, a share of the object's size (default {DETAIL})")
    parser.add_argument("--crop", type=float, nargs=6, metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1"),
                        help="splats: keep the Gaussians inside this box (corners in the file's frame)")
    parser.add_argument("--ground", choices=GROUNDS, default="drop",
                        help="splats: a ground plane under the object is dropped (default), kept, or "
                             "dropped and drawn as its horizon line")
    parser.add_argument("--item-cpus", type=float,
                        help="CPUs each mesh/splat item asks Ray for (default: fewer items than free CPUs "
                             "share them, else 1 each)")
    parser.add_argument("--text-gpus", type=float, default=1, help="GPUs each text item asks Ray for")
    return parser, parser.parse_args(argv)


def open_store(out: str) -> Store:
    """The store of ``--out``; ValueError naming it when it is a file or cannot be written."""
    if os.path.exists(out) and not os.path.isdir(out):
        raise ValueError(f"--out {out} is a file, not a folder")
    check_writable(Path(out) / RESULTS, "--out results file")
    return Store(out)


def main(argv=None) -> int:
    parser, args = parse_args(argv)
    try:
        defaults = check_settings(Settings(style=args.style, paths=args.paths, steps=args.steps,
                                           resolution=args.resolution, seed=args.seed, up=args.up,
                                           blend=not args.no_blend, detail=args.detail,
                                           crop=None if args.crop is None else tuple(args.crop), ground=args.ground),
                                  lambda name: f"--{name}")
        check_resources(args)
        if args.address is not None:
            reach(args.address)
        items = parse_items(args.items, defaults, local=args.address is None)
        store = open_store(args.out)
    except ValueError as exc:  # ItemError included: the message alone, before any work
        parser.exit(2, f"{parser.prog}: error: {exc}\n")
    started = time.perf_counter()
    done = store.done()
    todo = [item for item in items if item.slug not in done]
    if len(todo) < len(items):
        print(f"resuming: {len(items) - len(todo)} of {len(items)} items already done, skipped")
    counts = {"done": 0, "failed": 0}
    try:
        if todo:
            counts = run_on_ray(todo, store, args)
    except ItemError as exc:
        parser.exit(2, f"{parser.prog}: error: {exc}\n")
    except KeyboardInterrupt:  # every finished item is already on disk: say so, no traceback
        write_gallery(store)
        print(f"\ninterrupted: the finished items are kept in {store.out / RESULTS}; "
              "the same command resumes", file=sys.stderr)
        return INTERRUPTED
    write_gallery(store)
    print(f"batch: {counts['done']} done, {counts['failed']} failed, {len(items) - len(todo)} skipped "
          f"in {time.perf_counter() - started:.1f} s; {store.out / RESULTS}, {store.out / GALLERY}")
    return 1 if counts["failed"] else 0


def run_on_ray(todo, store: Store, args) -> dict:
    """``run`` on the Ray of ``--address`` / ``--workers``; ItemError for a cluster that
    cannot be reached or has no node big enough for ``--item-cpus``."""
    owned = start_ray(args.address, args.workers)
    try:
        if args.address is not None and args.item_cpus is not None:
            check_fits(args.item_cpus, largest_node_cpus(), f"any node of the cluster at {args.address}")
        return run(todo, store, args.item_cpus, args.text_gpus)
    finally:
        if owned:
            ray.shutdown()

if __name__ == "__main__":
    sys.exit(main())
