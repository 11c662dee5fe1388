"""Download Model Weights: the text mode's Stable Diffusion checkpoint, where the
preferences say weights live (``scene.text_model``); the only other use of the network."""
from __future__ import annotations

from types import SimpleNamespace

import bpy

from ..scene.packages import TEXT, missing, missing_message
from ..scene.text_model import TEXT_MODEL_KIND, hub_cache, weights_dir
from . import dependencies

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
        if missing(TEXT):
            self.report({"ERROR"}, missing_message(missing(TEXT)))
            return {"CANCELLED"}

        def work(log) -> bool:
            from ..core.weights import download_model

            log(f"Downloading the {TEXT_MODEL_KIND} model ...")
            with hub_cache(prefs):
                path = download_model(None, TEXT_MODEL_KIND, weights_dir=weights_dir(prefs),
                                      online_access=True)
            log(f"Ready: {path}")
            return True

        task.start("Downloading model weights", work, blocking=bpy.app.background)
        dependencies.when_done(lambda: None)  # redraws the preferences while it runs
        return {"FINISHED"} if task.state != "failed" else {"CANCELLED"}


CLASSES = (DREAM3DVG_OT_download_weights,)
