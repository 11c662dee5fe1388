"""A batch of one item (issue 23 item 4): the shared donut splat through ``scripts/batch.py`` on
a local Ray of 1 CPU and of 2, where the lone item gets both (torch threads = its CPUs).

Prints one JSON line: each run's item seconds (``results.jsonl``), the torch threads the worker
used, the ratio of the 2-CPU time to the 1-CPU time (target <= 0.6), and what the command line
showed, read from its stderr as a user sees it: the longest gap between two refreshes of the
progress line and between two training steps shown (target: <= 5 s). The load average says
how busy the machine was, since its 2 cores may be shared.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DONUT = ROOT.parent / "shared" / "meshes" / "donut_fused.ply"
# Few, small steps: on 2 cores shared with other runs a full-size donut step takes seconds.
FLAGS = ["--steps", "12", "--paths", "32", "--resolution", "96", "--no-blend"]
# ``--defaults``: the item as a user runs it (the batch's default settings).
DEFAULT_FLAGS = ["--no-blend"]
STEP = re.compile(r"donut_fused\.ply: train (\d+)/\d+")


def shown_lines(proc) -> list[tuple[float, str]]:
    """Each line or carriage-return refresh of ``proc``'s stderr with the time it came."""
    found, part = [], b""
    while chunk := proc.stderr.read1(4096):
        part += chunk
        *done, part = re.split(rb"[\r\n]", part)
        found += [(time.monotonic(), line.decode(errors="replace")) for line in done if line.strip()]
    return found


def gap(times: list[float]) -> float:
    """The longest wait between two of ``times`` (nan for fewer than two)."""
    return round(max((b - a for a, b in zip(times, times[1:])), default=float("nan")), 2)


def measure(workers: int, out: Path, flags: list[str]) -> dict:
    # Its stdout is dropped: the bench prints its JSON line alone.
    proc = subprocess.Popen([sys.executable, str(ROOT / "scripts" / "batch.py"), str(DONUT), "--out", str(out),
                             "--workers", str(workers), *flags],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=ROOT)
    seen = []
    reader = threading.Thread(target=lambda: seen.extend(shown_lines(proc)))
    reader.start()
    assert proc.wait() == 0, f"batch failed: {seen[-3:]}"
    reader.join()
    [record] = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    refreshes = [t for t, line in seen if "running 1" in line]
    steps = {}  # the first time each step was shown
    for t, line in seen:
        match = STEP.search(line)
        if match:
            steps.setdefault(int(match[1]), t)
    step_times = sorted(steps.values())
    return {"item_s": record["seconds"], "train_s": record["metrics"]["train_s"],
            "threads": record["metrics"]["threads"], "max_refresh_gap_s": gap(refreshes),
            "steps_shown": len(steps), "max_step_gap_s": gap(step_times)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--defaults", action="store_true", help="the batch's default settings, not the small run")
    flags = DEFAULT_FLAGS if parser.parse_args().defaults else FLAGS
    if not DONUT.is_file():
        sys.exit(f"{DONUT} is missing: the bench needs ../shared/meshes")
    with tempfile.TemporaryDirectory() as tmp:
        load = os.getloadavg()[0]
        one, two = (measure(workers, Path(tmp) / f"out{workers}", flags) for workers in (1, 2))
    print(json.dumps({"bench": "batch_one", "item": DONUT.name, "flags": " ".join(flags), "cpus_1": one, "cpus_2": two,
                      "ratio_2_to_1": round(two["item_s"] / one["item_s"], 2),
                      "train_ratio_2_to_1": round(two["train_s"] / one["train_s"], 2),
                      "cpu_count": os.cpu_count(), "loadavg_1min_before": round(load, 2),
                      "loadavg_1min_after": round(os.getloadavg()[0], 2)}))


if __name__ == "__main__":
    main()
