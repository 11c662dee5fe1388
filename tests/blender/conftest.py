"""Fixtures for the tests that need Blender (the bpy module, or a real Blender through
tests/run_blender.py). Without bpy the whole folder is skipped.

- ``factory_reset`` (autouse): every test starts from factory settings with an empty scene
  (``bpy.ops.wm.read_factory_settings(use_empty=True)``), which also disables add-ons and
  drops extension repositories added at run time.
- ``addon``: the add-on enabled from this source tree as the extension
  ``bl_ext.dream3dvg_dev.dream3dvg`` (a temporary user repository linking the tree, see
  dev/extension_dev.py); yields the root module, disabled again afterwards.
  ``dream3dvg_testing.addon_module(addon, "operators.generate")`` gets a submodule.
- ``suzanne``: a monkey mesh object named "Suzanne", active and selected.
"""
from __future__ import annotations

import importlib.util

import pytest

HAVE_BPY = importlib.util.find_spec("bpy") is not None
if not HAVE_BPY:
    collect_ignore_glob = ["test_*.py"]


def pytest_report_header(config):
    if not HAVE_BPY:
        return "tests/blender: skipped (no bpy module and not inside Blender)"
    return None


@pytest.fixture(autouse=True)
def factory_reset():
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.context.preferences.use_preferences_save = False
    yield


@pytest.fixture(scope="session")
def dev_extension():
    from dev.extension_dev import DevExtension

    ext = DevExtension()
    yield ext
    ext.close()


@pytest.fixture
def addon(factory_reset, dev_extension):
    module = dev_extension.enable()
    yield module
    dev_extension.disable()
    dev_extension.remove_repository()


@pytest.fixture
def suzanne():
    import bpy

    bpy.ops.mesh.primitive_monkey_add()
    obj = bpy.context.active_object
    obj.name = "Suzanne"
    return obj
