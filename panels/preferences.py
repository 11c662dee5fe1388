"""Add-on preferences: where the Python dependencies and model weights come from, and the
compute device."""
from __future__ import annotations

import bpy
from bpy.props import BoolProperty, EnumProperty, StringProperty

from ..operators import dependencies
from ..scene import packages
from ..scene.preferences import ADDON_PACKAGE

_LOG_LINES = 12


class Dream3DVGPreferences(bpy.types.AddonPreferences):
    bl_idname = ADDON_PACKAGE

    dependency_source: EnumProperty(
        name="Dependencies",
        items=[("IMPORTABLE", "Already Importable", "Use the packages Blender's Python already finds "
                "(installed system-wide or via PYTHONPATH)"),
               ("INSTALL", "Install Into Extension", "pip-install the pinned packages into this "
                "extension's own user folder")],
        default="IMPORTABLE")
    torch_variant: EnumProperty(
        name="PyTorch Build",
        items=[("CPU", "CPU", "Smaller download, runs everywhere"),
               ("CUDA", "CUDA", "NVIDIA GPUs (large download)")],
        default="CPU")
    install_text_packages: BoolProperty(
        name="Text Prompt Packages", default=False,
        description="Also install diffusers and transformers (needed only for text prompts)")

    weights_source: EnumProperty(
        name="Model Weights",
        items=[("HF_CACHE", "Hugging Face Cache", "Models already in the Hugging Face cache "
                "(HF_HOME, default ~/.cache/huggingface)"),
               ("FOLDER", "Folder", "Models in diffusers format inside a folder of your choice")],
        default="HF_CACHE")
    weights_folder: StringProperty(name="Models Folder", subtype="DIR_PATH", default="",
                                   description="Folder holding one sub-folder per model")
    hf_cache: StringProperty(name="Cache Folder", subtype="DIR_PATH", default="",
                             description="Hugging Face cache to use (empty: the default one)")

    device: EnumProperty(
        name="Device",
        items=[("AUTO", "Auto", "CUDA if available, then Apple MPS, else CPU"),
               ("CPU", "CPU", "Always the CPU"),
               ("CUDA", "CUDA", "An NVIDIA GPU"),
               ("MPS", "MPS", "Apple Silicon GPU")],
        default="AUTO")

    def draw(self, context):
        layout = self.layout
        box = layout.box()
        box.label(text="Python Dependencies", icon="SCRIPTPLUGINS")
        box.row().prop(self, "dependency_source", expand=True)
        draw_dependency_status(box)
        if self.dependency_source == "INSTALL":
            row = box.row()
            row.prop(self, "torch_variant", expand=True)
            box.prop(self, "install_text_packages")
            row = box.row()
            row.enabled = not dependencies.TASK.running
            row.operator("dream3dvg.install_dependencies", icon="IMPORT")
            if not bpy.app.online_access:
                box.label(text="Online access is off (Preferences > System > Network)", icon="ERROR")
            target = packages.site_packages(ADDON_PACKAGE)
            if target:
                box.label(text=f"Into: {target}")
            draw_task_log(box)

        box = layout.box()
        box.label(text="Model Weights (text prompts only)", icon="FILE_FOLDER")
        box.row().prop(self, "weights_source", expand=True)
        box.prop(self, "weights_folder" if self.weights_source == "FOLDER" else "hf_cache")
        row = box.row()
        row.enabled = bpy.app.online_access and not dependencies.TASK.running
        row.operator("dream3dvg.download_weights", icon="URL")
        if self.dependency_source != "INSTALL":
            draw_task_log(box)

        box = layout.box()
        box.label(text="Compute", icon="SETTINGS")
        box.prop(self, "device")


def draw_dependency_status(layout) -> None:
    missing = packages.missing(packages.REQUIRED)
    row = layout.row()
    if missing:
        row.label(text="Missing: " + ", ".join(missing), icon="ERROR")
    else:
        row.label(text="Required packages import", icon="CHECKMARK")
    row.operator("dream3dvg.refresh_dependencies", text="", icon="FILE_REFRESH")
    optional = packages.missing(packages.OPTIONAL) + packages.missing(packages.TEXT)
    if optional:
        layout.label(text="Optional, not found: " + ", ".join(optional), icon="INFO")


def draw_task_log(layout) -> None:
    """The running (or last) install / download and the end of its log."""
    task = dependencies.TASK
    if task.state == "idle":
        return
    col = layout.box().column(align=True)
    col.label(text=f"{task.title}: {task.state}", icon="CONSOLE")
    for line in list(task.log)[-_LOG_LINES:]:
        col.label(text=line[:160])


CLASSES = (Dream3DVGPreferences,)
