"""What a result object keeps in the .blend: its settings, the importance field, the art's
style and colours, and references to its occluder and Gaussians.

Everything lives in ``Object.dream3dvg`` (a PropertyGroup), so it is saved with the object,
copied with it when it is duplicated, and survives the add-on being disabled (Blender keeps
the ID properties and gives them back on the next register). Arrays are stored as a base64
string of an ``.npz`` (exact float32/float64 bits, no pickle), the rest as JSON.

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
from bpy.props import (BoolProperty, EnumProperty, FloatProperty, FloatVectorProperty, IntProperty,
                       PointerProperty, StringProperty)

__all__ = ["StoreError", "encode_arrays", "decode_arrays", "store_field", "load_field",
           "store_art_meta", "load_art_meta", "store_artifact", "settings_of", "CLASSES"]


class StoreError(ValueError):
    """Data stored with an object is missing or damaged."""


def _changed(self, context) -> None:
    """A visibility setting changed: let the driver re-evaluate (imported late: no cycle)."""
    from . import driver
    driver.settings_changed(self.id_data)


def _opacity_changed(self, context) -> None:
    from . import curves
    curves.set_hidden_opacity(self.id_data, self.hidden_opacity)
    _changed(self, context)


class Dream3DVGObjectSettings(bpy.types.PropertyGroup):
    """Per-object state of a Dream3DVG result (``Object.dream3dvg``)."""

    is_result: BoolProperty(name="Dream3DVG Result", default=False,
                            description="This curve object is a generated result the driver updates")
    role: EnumProperty(name="Role", default="NONE", items=[
        ("NONE", "None", ""), ("CURVES", "Curves", "The editable curves of a result"),
        ("FILL", "Fill", "The filled Coons patches of an icon result"),
        ("SPLIT", "Split", "Per-segment split copy of the curves, written by the driver"),
        ("CONTOURS", "Contours", "The visible contours of the current camera, written by the driver"),
        ("BAKED_CONTOURS", "Baked Contours", "The contours of one frame of a visibility bake"),
        ("POINTS", "Points", "Gaussians as a point cloud")])
    style: EnumProperty(name="Style", default="sketch",
                        items=[("sketch", "Sketch", ""), ("icon", "Icon", "")])
    driver_enabled: BoolProperty(name="Live Visibility", default=True, update=_changed,
                                 description="Update visible/hidden strokes when the camera moves")
    follow_viewport: BoolProperty(name="Follow Viewport", default=False, update=_changed,
                                  description="Take the visibility from the 3D viewport's view "
                                  "instead of the scene camera (preview only: renders use the camera)")
    hidden_opacity: FloatProperty(name="Hidden Opacity", default=0.2, min=0.0, max=1.0,
                                  subtype="FACTOR", update=_opacity_changed,
                                  description="Opacity of hidden strokes (0 culls them)")
    split_segments: BoolProperty(name="Split Per Segment", default=False, update=_changed,
                                 description="Split curves where their visibility changes")
    show_contours: BoolProperty(name="Contours", default=True, update=_changed,
                                description="Draw the visible contours of the occluder mesh for the "
                                "current camera beside the strokes (needs a mesh occluder)")
    contour_width: FloatProperty(name="Contour Width", default=1.5, min=0.1, soft_max=8.0,
                                 subtype="PIXEL", update=_changed,
                                 description="Width of the contour lines in pixels of the camera")
    contour_color: FloatVectorProperty(name="Contour Color", subtype="COLOR", size=3, min=0.0,
                                       max=1.0, default=(0.0, 0.0, 0.0), update=_changed)
    tau_alpha: FloatProperty(name="Importance Threshold", default=0.75, min=0.0, max=1.0,
                             update=_changed)
    vote_a: FloatProperty(name="Depth Tolerance", default=0.25, min=0.0, soft_max=1.0,
                          description="a of the antipodal vote (kept with the result)")
    samples: IntProperty(name="Samples", default=32, min=2, max=256, update=_changed,
                         description="Samples per curve in the visibility test (k)")
    occluder: PointerProperty(name="Occluder", type=bpy.types.Object, update=_changed,
                              description="Mesh or splat that hides strokes behind it")
    points_object: PointerProperty(name="Gaussians", type=bpy.types.Object,
                                   description="The Gaussians point cloud of this result")
    baked: BoolProperty(name="Baked", default=False,
                        description="Visibility is baked to keyframes (the driver is off)")
    transform: FloatVectorProperty(name="Transform", size=16, default=tuple(np.eye(4).ravel()),
                                   description="Normalised -> world transform at generation")
    field_data: StringProperty(name="Field", default="", options={"HIDDEN"},
                               description="Importance field: JSON config + base64 npz state")
    art_data: StringProperty(name="Art", default="", options={"HIDDEN"},
                             description="Style, stroke width and colours (JSON + base64 npz)")
    art_signature: StringProperty(name="Art Signature", default="", options={"HIDDEN"})
    config_data: StringProperty(name="Config", default="", options={"HIDDEN"},
                                description="The generation settings (JSON)")


def settings_of(obj) -> Dream3DVGObjectSettings:
    return obj.dream3dvg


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
    # Paper mode (``contour_layer=False``) and icons were made without the contour layer.
    config = artifact.config if isinstance(artifact.config, dict) else {}
    s.show_contours = config.get("style", "sketch") == "sketch" and bool(config.get("contour_layer", True))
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
    """The guidance object named in the scene settings (F1's ``Scene.dream3dvg``), if any."""
    for scene in obj.users_scene or bpy.data.scenes:
        settings = getattr(scene, "dream3dvg", None)
        if settings is None:
            continue
        source = getattr(settings, "source", "MESH")
        picked = settings.mesh_object if source == "MESH" else (
            settings.splat_object if source == "SPLAT" else None)
        if picked is not None:
            return picked
    return None


CLASSES = (Dream3DVGObjectSettings,)


def register() -> None:
    bpy.types.Object.dream3dvg = PointerProperty(type=Dream3DVGObjectSettings)


def unregister() -> None:
    del bpy.types.Object.dream3dvg
