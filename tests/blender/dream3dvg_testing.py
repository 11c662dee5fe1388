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


# -- drawing panels without a window ------------------------------------------------------
# Blender draws panels only with a window, which the bpy module and ``blender -b`` lack, so
# ``draw()`` runs against a recording layout that checks each call against Blender's RNA.

def _icons() -> set:
    import bpy

    return set(bpy.types.UILayout.bl_rna.functions["label"].parameters["icon"].enum_items.keys())


class RecordingLayout:
    """Records labels, props, operators; fails on an unknown property, operator or icon."""

    def __init__(self, root=None):
        self.root = root or self
        if root is None:
            self.labels, self.props, self.operators, self.progress_calls = [], [], [], []
        self.enabled = self.active = self.alert = True
        self.scale_y = 1.0
        self.use_property_split = False
        self.enabled_operators = []

    def _child(self):
        child = RecordingLayout(self.root)
        child.enabled = self.enabled
        return child

    row = column = box = split = lambda self, **_kw: self._child()

    def _icon(self, icon):
        assert icon in _icons(), f"unknown icon {icon!r}"

    def label(self, text="", icon="NONE", **_kw):
        self._icon(icon)
        self.root.labels.append(text)

    def prop(self, data, name, **kw):
        assert name in data.bl_rna.properties, f"{type(data).__name__} has no property {name!r}"
        self._icon(kw.get("icon", "NONE"))
        self.root.props.append(name)

    def operator(self, idname, **kw):
        import bpy

        category, name = idname.split(".")
        assert hasattr(bpy.types, f"{category.upper()}_OT_{name}"), f"operator {idname} not registered"
        self._icon(kw.get("icon", "NONE"))
        self.root.operators.append((idname, self.enabled))

    def separator(self, **_kw):
        pass

    def progress(self, factor=0.0, type="BAR", text=""):
        assert 0.0 <= factor <= 1.0
        self.root.progress_calls.append((factor, text))


class ProxyPanel:
    """``self`` for a draw(): the layout plus, for preferences, the real property group."""

    def __init__(self, layout, data=None):
        self.layout, self._data = layout, data

    def __getattr__(self, name):
        return getattr(self._data, name)
