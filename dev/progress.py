"""The progress lines the command-line tools print on stderr."""
from __future__ import annotations

import sys
import time


def preparation_report(enabled: bool = True, every_s: float = 1.0):
    """``progress(phase, done, total)`` for ``SplatGuidance``: a line on stderr per phase of
    a capture's preparation (load, clean, normalise, flatten) and for the views it renders,
    at most one a second (a capture of millions prepares for minutes)."""
    started, last = time.perf_counter(), {"phase": None, "at": -every_s}

    def report(phase: str, done: int, total: int) -> None:
        now = time.perf_counter()
        if enabled and (phase != last["phase"] or now - last["at"] >= every_s):
            print(f"preparing: {phase} {done}/{total} ({now - started:.0f} s)", file=sys.stderr, flush=True)
            last.update(phase=phase, at=now)
    return report
