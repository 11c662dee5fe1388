"""What a result object keeps in the .blend: the importance field, the art's style and
colours, the generation's settings, and references to its occluder and Gaussians.

Everything lives in ``Object.dream3dvg`` (``scene.result_settings``), so it is saved with
the object, copied with it when it is duplicated, and survives the add-on being disabled.
Arrays are stored as a base64 string of an ``.npz`` (exact float32/float64 bits, no pickle),
the rest as JSON.

The curve object's ``matrix_world`` is the normalised -> world transform (see
``scene.curves``); ``transform`` below records the one it was generated with.
"""
from __future__ import annotations

import base64
import hashlib
import io
import json

import bpy
import numpy as np

from . import sources

__all__ = ["StoreError", "encode_arrays", "decode_arrays", "store_field", "load_field",
           "store_art_meta", "load_art_meta", "store_artifact"]


class StoreError(ValueError):
    """Data stored with an object is missing or damaged."""


# -- arrays <-> text ------------------------------------------------------------------------

def encode_arrays(arrays: dict) -> str:
    buf = io.BytesIO()
    np.savez_compressed(buf, **{k: np.asarray(v) for k, v in arrays.items()})
    return base64.b64encode(buf.getvalue()).decode("ascii")


def decode_arrays(text: str) -> dict:
    try:
        with np.load(io.BytesIO(base64.b64decode(text.encode("ascii"), validate=True)),
                     allow_pickle=False) as npz:
            return {k: npz[k] for k in npz.files}
    except (ValueError, OSError, EOFError) as exc:
        raise StoreError(f"stored arrays are damaged: {exc}") from None


def _pack(meta: dict, arrays: dict) -> str:
    return json.dumps({"meta": meta, "npz": encode_arrays(arrays)})


def _unpack(text: str, what: str, name: str) -> tuple[dict, dict]:
    try:
        d = json.loads(text)
        return d["meta"], decode_arrays(d["npz"])
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise StoreError(f"{what} stored with {name!r} is damaged: {exc}") from None


# -- the importance field --------------------------------------------------------------------

def store_field(obj, field: dict | None) -> None:
    """Keep ``field`` (``{"config": dict, "state": {name: array}}`` or None) with ``obj``."""
    if field is None:
        obj.dream3dvg.field_data = ""
        return
    if not isinstance(field, dict) or "state" not in field:
        raise StoreError("an importance field is {'config': dict, 'state': {name: array}}")
    obj.dream3dvg.field_data = _pack(field.get("config", {}), field["state"])


def load_field(obj) -> dict | None:
    """The field stored with ``obj`` as ``{"config", "state"}`` (numpy arrays), or None."""
    text = obj.dream3dvg.field_data
    if not text:
        return None
    config, state = _unpack(text, "the importance field", obj.name)
    return {"config": config, "state": state}


# -- the art's non-geometric part ------------------------------------------------------------

def store_art_meta(obj, style: str, colors: np.ndarray, stroke_width: float) -> None:
    """Keep style, colours and stroke width with ``obj`` (skipped when unchanged: the live
    preview calls this every tick)."""
    colors = np.ascontiguousarray(colors, dtype=np.float32).reshape(-1, 4)
    signature = f"{style}|{float(stroke_width)!r}|{hashlib.sha1(colors.tobytes()).hexdigest()}"
    if obj.dream3dvg.art_signature == signature and obj.dream3dvg.art_data:
        return
    obj.dream3dvg.style = style
    obj.dream3dvg.art_data = _pack({"style": style, "stroke_width": float(stroke_width)}, {"colors": colors})
    obj.dream3dvg.art_signature = signature


def load_art_meta(obj) -> dict:
    """``{"style", "stroke_width", "colors" (n, 4)}`` as written by ``store_art_meta``."""
    if not obj.dream3dvg.art_data:
        raise StoreError(f"object {obj.name!r} has no Dream3DVG art data (not a generated result)")
    meta, arrays = _unpack(obj.dream3dvg.art_data, "the art data", obj.name)
    return {"style": meta["style"], "stroke_width": meta["stroke_width"], "colors": arrays["colors"]}


# -- a whole artifact --------------------------------------------------------------------------

def store_artifact(obj, artifact, options: dict | None = None) -> None:
    """Keep a generation's field, settings and references with its curve object ``obj``.

    ``options`` may carry ``source_name`` (the guidance object: it becomes the occluder) and
    ``points_name`` (the Gaussians object; default ``"<obj name> gaussians"`` if it exists).
    """
    s = obj.dream3dvg
    options = options or {}
    store_field(obj, artifact.field)
    try:
        s.config_data = json.dumps({"config": artifact.config, "step": int(artifact.step)})
    except TypeError as exc:
        raise StoreError(f"artifact config is not JSON-serialisable: {exc}") from None
    s.transform = tuple(np.asarray(artifact.transform, dtype=np.float64).ravel())
    plane = artifact.extra.get("horizon_plane")
    s.horizon_plane = (0.0,) * 6 if plane is None else tuple(np.asarray(plane, dtype=np.float64).ravel())
    # Paper mode (``contour_layer=False``) and icons were made without the contour layer.
    config = artifact.config if isinstance(artifact.config, dict) else {}
    s.show_contours = config.get("style", "sketch") == "sketch" and bool(config.get("contour_layer", True))
    # Opaque icons were trained with every loop drawn far to near; older icons were not.
    s.opaque_fills = config.get("style") == "icon" and bool(config.get("opaque_fills", False))
    points = bpy.data.objects.get(options.get("points_name") or f"{obj.name} gaussians")
    if points is not None and points.dream3dvg.role == "POINTS":
        s.points_object = points
    source = bpy.data.objects.get(options.get("source_name") or "")
    if source is None:
        source = _source_from_scene(obj)
    if source is not None and source != obj:
        s.occluder = source
    elif s.occluder is None and s.points_object is not None:
        s.occluder = s.points_object


def _source_from_scene(obj):
    """The guidance object picked in the scene settings (``Scene.dream3dvg``), if any."""
    for scene in obj.users_scene or bpy.data.scenes:
        settings = getattr(scene, "dream3dvg", None)
        if settings is None:
            continue
        source = sources.find(settings.source)
        picked = source.chosen(settings) if source else None
        if picked is not None:
            return picked
    return None

