"""Several views at once on a CPU: a thread per view, torch on one thread in each.

Building a splat view (a render, then numpy/scipy line maps) is a long chain of small ops:
torch's intra-op threads share only a third of it (measured on the donut: with 2 threads the
main thread still does 65% of the CPU work), while whole views in threads overlap almost
fully, since torch, numpy and scipy release the GIL inside their kernels. ``map_views`` is
for loops over independent views whose work is thread-safe (no shared mutable state).
"""
from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

import torch

# Held while views are built in threads: a nested or concurrent call runs serially instead of
# stacking pools (and the torch thread count it restores stays the caller's).
_BUSY = threading.Lock()


def map_views(fn, items) -> list:
    """``[fn(x) for x in items]``, by as many threads as torch may use (its thread count, the
    CPUs a batch item or the add-on is given), each with torch on one thread; order kept, the
    first exception raised. Serial with one thread, one item, or inside another call."""
    items = list(items)
    threads = torch.get_num_threads()
    workers = min(threads, len(items))
    if workers < 2 or not _BUSY.acquire(blocking=False):
        return [fn(x) for x in items]
    try:
        torch.set_num_threads(1)
        with ThreadPoolExecutor(workers, thread_name_prefix="dream3dvg-view") as pool:
            return list(pool.map(fn, items))
    finally:
        torch.set_num_threads(threads)
        _BUSY.release()
