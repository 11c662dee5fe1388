"""Leaving a Python process that imported the ``bpy`` module.

bpy 4.x can hang for ever at interpreter exit: a static destructor of Blender's sound
system destroys a condition variable that its own delayed-close thread still waits on
(Blender issue #146640; seen here after ``make demo`` had written everything). It happens
whenever the module object outlives interpreter teardown, which the caller cannot rule
out. So once all output is written and flushed, a script leaves without the C++ teardown.
Inside a real Blender (``bpy.app.binary_path`` set) Blender's own exit is left alone.
"""
from __future__ import annotations

import os
import sys


def leave(code: int = 0) -> None:
    """Flush stdout and stderr and end the process with ``code``."""
    sys.stdout.flush()
    sys.stderr.flush()
    bpy = sys.modules.get("bpy")
    if bpy is not None and not getattr(bpy.app, "binary_path", ""):
        os._exit(int(code))
    sys.exit(code)
