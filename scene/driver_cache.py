"""What the visibility driver keeps per result object between camera moves.

Below both the driver (``scene.driver``, which fills it) and the curve writer
(``scene.curves``, which marks it stale when it rewrites the splines), so neither imports
the other.
"""
from __future__ import annotations

__all__ = ["Entry", "entries", "entry", "curves_written", "clear"]


class Entry:
    """The cache of one result object (keyed by ``session_uid``)."""

    def __init__(self):
        self.dirty = True          # the curve points must be read again
        self.points = None         # control points the evaluator was built from
        self.evaluator = None
        self.evaluator_key = None  # settings + occluder key the evaluator was built with
        self.view_key = None       # camera + object matrix of the verdicts written last
        self.split_key = None      # intervals of the split object written last


entries: dict[int, Entry] = {}


def entry(obj) -> Entry:
    return entries.setdefault(obj.session_uid, Entry())


def curves_written(obj) -> None:
    """The splines of ``obj`` were rewritten: read them again before the next verdicts."""
    e = entry(obj)
    e.dirty = True
    e.view_key = None


def clear() -> None:
    entries.clear()
