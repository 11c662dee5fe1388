"""Where the text mode's diffusion model lives, as the add-on's preferences say (the
Hugging Face cache or a folder), and the message the panel shows when it is missing.
Never downloads (``operators.models`` does, on request)."""
from __future__ import annotations

import os
import time
from contextlib import contextmanager

import bpy

__all__ = ["TEXT_MODEL_KIND", "resolve_text_model", "text_weights_problem", "hub_cache", "weights_dir"]

TEXT_MODEL_KIND = "stable-diffusion"  # core.weights kind of the text mode's diffusion model
# The panel asks on every redraw; looking through the cache for a model takes milliseconds,
# so the answer is kept for a few seconds (and dropped when the preferences change).
_RECHECK_S = 5.0
_checked: dict = {"key": None, "at": 0.0, "problem": None}


@contextmanager
def hub_cache(prefs):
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


def weights_dir(prefs) -> str | None:
    folder = prefs.weights_folder if (prefs and prefs.weights_source == "FOLDER") else ""
    return bpy.path.abspath(folder) if folder else None


def resolve_text_model(prefs) -> str:
    """Path of the text mode's model; raises ``core.weights.WeightsMissing`` (one message:
    the model, where it looked, how to get it). Never downloads."""
    from ..core.weights import resolve_model

    with hub_cache(prefs):
        return str(resolve_model(None, TEXT_MODEL_KIND, weights_dir=weights_dir(prefs),
                                 online_access=bpy.app.online_access))


def text_weights_problem(prefs) -> str | None:
    """None when the text model resolves locally, else the WeightsMissing message
    (re-checked at most every ``_RECHECK_S`` seconds for the same preferences)."""
    from ..core.weights import WeightsMissing

    key = (prefs.weights_source, prefs.weights_folder, prefs.hf_cache) if prefs else None
    now = time.monotonic()
    if _checked["key"] != key or now - _checked["at"] > _RECHECK_S:
        try:
            resolve_text_model(prefs)
            problem = None
        except WeightsMissing as ex:
            problem = str(ex)
        _checked.update(key=key, at=now, problem=problem)
    return _checked["problem"]
