"""Which Python packages the add-on needs and whether they import.

Blender bundles numpy but not torch & co: they come from the extension's private
site-packages (filled by *Install dependencies*, ``operators.dependencies``), appended to
``sys.path`` so Blender's bundled numpy keeps precedence, or from wherever the user made
them importable. The panel, the sources' input checks and the installer all ask here.
"""
from __future__ import annotations

import importlib
import importlib.util
import os
import sys

import bpy

__all__ = ["REQUIRED", "OPTIONAL", "TEXT", "importable", "refresh", "missing", "missing_message",
           "site_packages", "add_site_packages", "remove_site_packages"]

# import name -> (pip name, pinned version, why). Pins match requirements.txt (a test checks).
REQUIRED = {
    "torch": ("torch", "2.13.0", "the optimiser and renderers"),
    "trimesh": ("trimesh", "5.2.5", "mesh guidance and ray casting"),
    "scipy": ("scipy", "1.17.1", "nearest neighbours and linear algebra"),
    "plyfile": ("plyfile", "1.0.3", "PLY splats"),
    "fpsample": ("fpsample", "1.0.2", "farthest-point seeding of the paths"),
}
OPTIONAL = {
    "embreex": ("embreex", "4.4.0.post1", "fast ray casting (Embree)"),
    "xxhash": ("xxhash", "4.1.0", "fast content hashes of meshes (trimesh: 0.2 ms for 20k faces, its hashlib fallback 1-3 ms)"),
}
TEXT = {
    "diffusers": ("diffusers", "0.43.0", "text prompts (Stable Diffusion)"),
    "transformers": ("transformers", "5.27.1", "text prompts (CLIP text encoder)"),
    "safetensors": ("safetensors", "0.8.0", "loading model weights"),
    "huggingface_hub": ("huggingface_hub", "2.7.0", "locating model weights"),
}

_status_cache: dict[str, bool] = {}
_added_paths: list[str] = []  # what add_site_packages put on sys.path, removed at unregister


def importable(name: str) -> bool:
    """Whether ``name`` can be imported (cached; ``refresh()`` after an install)."""
    if name not in _status_cache:
        try:
            _status_cache[name] = importlib.util.find_spec(name) is not None
        except (ImportError, ValueError):
            _status_cache[name] = False
    return _status_cache[name]


def refresh() -> None:
    _status_cache.clear()
    importlib.invalidate_caches()


def missing(group: dict = REQUIRED) -> list[str]:
    """Import names of ``group`` that do not import."""
    return [name for name in group if not importable(name)]


def missing_message(names: list[str]) -> str:
    return ("Missing Python packages: " + ", ".join(names)
            + ". Install them in Preferences > Add-ons > Dream3DVG (Install dependencies).")


def site_packages(package: str, create: bool = False) -> str | None:
    """The extension's private site-packages folder, or None when not loaded as an extension."""
    try:
        return bpy.utils.extension_path_user(package, path="site-packages", create=create)
    except (ValueError, RuntimeError, TypeError):
        return None


def add_site_packages(package: str) -> None:
    """Append the private site-packages (when it exists) to sys.path."""
    path = site_packages(package)
    if path and os.path.isdir(path) and path not in sys.path:
        sys.path.append(path)
        _added_paths.append(path)
        refresh()


def remove_site_packages() -> None:
    """Undo ``add_site_packages`` (modules already imported from there stay imported)."""
    while _added_paths:
        path = _added_paths.pop()
        if path in sys.path:
            sys.path.remove(path)
    refresh()
