"""Enable this source tree as a Blender extension without building or installing a zip.

A temporary user extension repository is added to the preferences with the source folder
linked into it as ``<id>``, so Blender imports the tree as ``bl_ext.<repo>.<id>`` exactly as
it imports an installed extension (relative imports, ``extension_path_user``, preferences
under ``__package__``). Used by the Blender tests and by ``scripts/generate_headless.py``.
Nothing is written to the user's extension folders and the repository is removed again by
``DevExtension.close()``.

Works in a Blender started with ``--python`` and with the ``bpy`` module from PyPI.
"""
from __future__ import annotations

import os
import shutil
import tempfile
import tomllib
from contextlib import contextmanager
from pathlib import Path

import bpy

ROOT = Path(__file__).resolve().parent.parent
_COPY_IGNORE = shutil.ignore_patterns(".venv", ".git", "__pycache__", "dist", "out", "*.blend*")


def extension_id(root: Path = ROOT) -> str:
    with open(root / "blender_manifest.toml", "rb") as fh:
        return tomllib.load(fh)["id"]


class DevExtension:
    """A temporary repository holding ``root`` as an extension; ``enable()`` / ``close()``."""

    def __init__(self, root: Path = ROOT, repo_module: str = "dream3dvg_dev"):
        self.root = Path(root)
        self.repo_module = repo_module
        self.package_id = extension_id(self.root)
        self.module_name = f"bl_ext.{repo_module}.{self.package_id}"
        self.directory = tempfile.mkdtemp(prefix=f"{repo_module}-")
        link = os.path.join(self.directory, self.package_id)
        try:
            os.symlink(self.root, link, target_is_directory=True)
        except OSError:  # no symlinks (Windows without developer mode): copy the sources
            shutil.copytree(self.root, link, ignore=_COPY_IGNORE)
        self.repo = None

    def add_repository(self):
        """The repository entry in the preferences (created again after a factory reset)."""
        repos = bpy.context.preferences.extensions.repos
        for repo in repos:
            if repo.module == self.repo_module:
                self.repo = repo
                return repo
        self.repo = repos.new(name="Dream3DVG dev", module=self.repo_module,
                              custom_directory=self.directory, source="USER")
        return self.repo

    def enable(self):
        """Enable the add-on; returns its root module. Raises RuntimeError when it fails."""
        import addon_utils

        bpy.context.preferences.use_preferences_save = False  # never persist the temp repo
        self.add_repository()
        result = bpy.ops.preferences.addon_enable(module=self.module_name)
        loaded_default, loaded_state = addon_utils.check(self.module_name)
        if result != {"FINISHED"} or not loaded_state:
            raise RuntimeError(f"enabling {self.module_name} failed ({result})")
        import sys
        return sys.modules[self.module_name]

    def disable(self) -> None:
        import addon_utils

        if addon_utils.check(self.module_name)[1]:
            bpy.ops.preferences.addon_disable(module=self.module_name)

    def remove_repository(self) -> None:
        repos = bpy.context.preferences.extensions.repos
        for repo in list(repos):
            if repo.module == self.repo_module:
                repos.remove(repo)
        self.repo = None

    def close(self) -> None:
        self.disable()
        self.remove_repository()
        shutil.rmtree(self.directory, ignore_errors=True)


@contextmanager
def fresh_addon(root: Path = ROOT):
    """Blender's factory settings (an empty scene) with the add-on enabled from ``root``;
    yields its root module, and disables it and removes the temporary repository after."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    extension = DevExtension(root)
    try:
        yield extension.enable()
    finally:
        extension.close()

