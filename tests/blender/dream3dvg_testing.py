"""Helpers for the Blender tests (importable from test modules: pytest puts this folder on
sys.path). Fixtures live in conftest.py."""
from __future__ import annotations

import importlib
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SCRIPTS = os.path.join(ROOT, "scripts")


def load_script(name: str):
    """A module from scripts/ (not a package) by file name, e.g. load_script('build_extension')."""
    if SCRIPTS not in sys.path:
        sys.path.insert(0, SCRIPTS)
    return importlib.import_module(name)


def addon_module(addon, name: str):
    """A submodule of the enabled add-on, e.g. addon_module(addon, 'operators.generate')."""
    return importlib.import_module(f"{addon.__name__}.{name}")
