"""Dream3DVG: occlusion-aware 3D vector sketches and icons in Blender.

Blender imports this folder as ``bl_ext.<repository>.dream3dvg`` (an extension; see
blender_manifest.toml), so every import inside it is relative. Registering needs only bpy
and numpy: torch and the other heavy packages are imported inside the operators, and when
they are missing the panel says so instead of failing here.

Modules registered, in order; each exposes ``CLASSES`` (bpy classes) and optionally
``register()`` / ``unregister()`` for what is not a class (properties, handlers, timers).
"""
from __future__ import annotations

import importlib
import os

import bpy

# Training runs in a worker thread beside Blender's own: idle OpenMP threads that spin
# (the default) starve both on small machines. Only effective before torch is imported.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

_MODULES = (  # property groups first: operators and panels refer to them
    "panels.settings",
    "panels.preferences",
    "scene.result_settings",
    "scene.driver",
    "operators.dependencies",
    "operators.models",
    "operators.generate",
    "operators.export",
    "operators.ply",
    "operators.bake",
    "operators.pencil",
    "panels.main",
)

_registered: list = []  # (module, classes) in registration order, for a clean unregister


def _modules():
    return [importlib.import_module("." + name, __package__) for name in _MODULES]


def register() -> None:
    from .scene import packages

    # The extension's private site-packages (Install dependencies) before anything asks.
    packages.add_site_packages(__package__)
    try:
        for module in _modules():
            classes = tuple(getattr(module, "CLASSES", ()))
            for cls in classes:
                bpy.utils.register_class(cls)
            _registered.append((module, classes))
            if hasattr(module, "register"):
                module.register()
    except Exception:
        unregister()  # leave Blender as it was: no half-registered add-on
        raise


def unregister() -> None:
    from .scene import packages

    while _registered:
        module, classes = _registered.pop()
        if hasattr(module, "unregister"):
            module.unregister()
        for cls in reversed(classes):
            if getattr(cls, "is_registered", False):
                bpy.utils.unregister_class(cls)
    packages.remove_site_packages()
