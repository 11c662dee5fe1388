"""Model weights for the text mode: where the preferences say they live, the panel's
"weights missing" message, and the Download button (the only other use of the network)."""
from __future__ import annotations

import os
from contextlib import contextmanager
from types import SimpleNamespace

import bpy

from . import dependencies

TEXT_MODEL_KIND = "stable-diffusion"  # core.weights kind of the text mode's diffusion model


@contextmanager
def _hub_cache(prefs):
    """core.weights reads the Hugging Face cache from the environment at call time."""
    cache = prefs.hf_cache if (prefs and prefs.weights_source == "HF_CACHE") else ""
    saved = os.environ.get("HF_HUB_CACHE")
    if cache:
        os.environ["HF_HUB_CACHE"] = bpy.path.abspath(cache)
    try:
        yield
    finally:
        if cache and saved is None:
            os.environ.pop("HF_HUB_CACHE", None)
        elif cache:
            os.environ["HF_HUB_CACHE"] = saved


def _weights_dir(prefs) -> str | None:
    folder = prefs.weights_folder if (prefs and prefs.weights_source == "FOLDER") else ""
    return bpy.path.abspath(folder) if folder else None


def resolve_text_model(prefs) -> str:
    """Path of the text mode's model; raises ``core.weights.WeightsMissing`` (one message:
    the model, where it looked, how to get it). Never downloads."""
    from ..core.weights import resolve_model

    with _hub_cache(prefs):
        return str(resolve_model(None, TEXT_MODEL_KIND, weights_dir=_weights_dir(prefs),
                                 online_access=bpy.app.online_access))


def text_weights_problem(prefs) -> str | None:
    """None when the text model resolves locally, else the WeightsMissing message."""
    from ..core.weights import WeightsMissing

    try:
        resolve_text_model(prefs)
    except WeightsMissing as ex:
        return str(ex)
    return None


class DREAM3DVG_OT_download_weights(bpy.types.Operator):
    """Download the text mode's Stable Diffusion weights (about 5 GB) into the Hugging Face
    cache, or into the models folder when one is chosen"""

    bl_idname = "dream3dvg.download_weights"
    bl_label = "Download Model Weights"
    bl_options = {"REGISTER", "INTERNAL"}

    def execute(self, context):
        if dependencies.refuse_network_task(self, "download"):
            return {"CANCELLED"}
        task = dependencies.TASK
        addon = context.preferences.addons.get(__package__.rsplit(".", 1)[0])
        # Plain values: the worker thread must not read Blender data.
        prefs = SimpleNamespace(**{k: getattr(addon.preferences, k) if addon else ""
                                   for k in ("weights_source", "weights_folder", "hf_cache")})
        if dependencies.missing(dependencies.TEXT):
            self.report({"ERROR"}, dependencies.missing_message(dependencies.missing(dependencies.TEXT)))
            return {"CANCELLED"}

        def work(log) -> bool:
            from ..core.weights import download_model

            log(f"Downloading the {TEXT_MODEL_KIND} model ...")
            with _hub_cache(prefs):
                path = download_model(None, TEXT_MODEL_KIND, weights_dir=_weights_dir(prefs),
                                      online_access=True)
            log(f"Ready: {path}")
            return True

        task.start("Downloading model weights", work, blocking=bpy.app.background)
        dependencies.when_done(lambda: None)  # redraws the preferences while it runs
        return {"FINISHED"} if task.state != "failed" else {"CANCELLED"}


CLASSES = (DREAM3DVG_OT_download_weights,)
