"""The settings and state of a result object, stored with it (``Object.dream3dvg``).

A PropertyGroup, so Blender saves it with the object, copies it when the object is
duplicated, and keeps the ID properties when the add-on is disabled (giving them back on
the next register). Changing a visibility setting re-runs the driver, which is why this
module sits above ``scene.driver``; the encoded field and art live in ``scene.store``.
"""
from __future__ import annotations

import bpy
import numpy as np
from bpy.props import (BoolProperty, EnumProperty, FloatProperty, FloatVectorProperty, IntProperty,
                       PointerProperty, StringProperty)

from . import driver
from .materials import set_hidden_opacity

__all__ = ["Dream3DVGObjectSettings", "OCCLUDER_MODES", "MAX_CONTOUR_WIDTH_PX", "CLASSES"]


OCCLUDER_MODES = (
    ("SCENE", "Scene", "Every mesh of the scene shown in renders (and every result's guidance) "
     "hides the strokes behind it"),
    ("COLLECTION", "Collection", "Only the meshes of the Occluder Collection (and the guidance) hide strokes"),
    ("GUIDANCE", "Guidance Only", "Only the result's own guidance hides its strokes"),
)


# Wider contour lines than this many pixels are no outline but a smear over the drawing.
MAX_CONTOUR_WIDTH_PX = 64.0


def _refused(settings, name: str) -> bool:
    """Put a NaN or Inf of setting ``name`` (Python can set one; Blender clamps only the
    panel's input) back to its default, and a contour width over ``MAX_CONTOUR_WIDTH_PX``
    down to it, with a message; returns whether it did (the write re-enters the update)."""
    value = getattr(settings, name)
    prop = settings.bl_rna.properties[name]
    fixed = None
    if not np.all(np.isfinite(np.atleast_1d(np.asarray(value, dtype=np.float64)))):
        fixed = tuple(prop.default_array) if prop.is_array else prop.default
    elif name == "contour_width" and value > MAX_CONTOUR_WIDTH_PX:
        fixed = MAX_CONTOUR_WIDTH_PX
    if fixed is None:
        return False
    shown = tuple(value) if prop.is_array else value
    print(f"Dream3DVG: {prop.name} of {settings.id_data.name!r} cannot be {shown}: set to {fixed}")
    setattr(settings, name, fixed)
    return True


def _checked(name: str, then=None):
    """An update callback for setting ``name``: refused values fixed first, then ``then``
    (default: let the driver re-evaluate)."""
    def update(self, context) -> None:
        if not _refused(self, name):
            (then or _changed)(self, context)
    return update


def _changed(self, context) -> None:
    """A visibility setting changed: let the driver re-evaluate."""
    driver.settings_changed(self.id_data)


def _opacity_changed(self, context) -> None:
    set_hidden_opacity(self.id_data, self.hidden_opacity)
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
        ("POINTS", "Points", "Gaussians as a point cloud"),
        ("PENCIL", "Grease Pencil", "The result drawn as Grease Pencil, written by the driver")])
    style: EnumProperty(name="Style", default="sketch",
                        items=[("sketch", "Sketch", ""), ("icon", "Icon", "")])
    driver_enabled: BoolProperty(name="Live Visibility", default=True, update=_changed,
                                 description="Update visible/hidden strokes when the camera moves")
    follow_viewport: BoolProperty(name="Follow Viewport", default=False, update=_changed,
                                  description="Take the visibility from the 3D viewport's view "
                                  "instead of the scene camera (preview only: renders use the camera)")
    hidden_opacity: FloatProperty(name="Hidden Opacity", default=0.2, min=0.0, max=1.0,
                                  subtype="FACTOR", update=_checked("hidden_opacity", _opacity_changed),
                                  description="Opacity of hidden strokes (0 culls them)")
    split_segments: BoolProperty(name="Split Per Segment", default=False, update=_changed,
                                 description="Split curves where their visibility changes")
    opaque_fills: BoolProperty(name="Opaque Fills", default=False, update=_changed,
                               description="Draw every loop of an icon, nearer loops covering "
                               "farther ones, as it was trained (off: fade the loops the object hides)")
    show_contours: BoolProperty(name="Contours", default=True, update=_changed,
                                description="Draw the visible contours of the occluder mesh for the "
                                "current camera beside the strokes (needs a mesh occluder)")
    contour_width: FloatProperty(name="Contour Width", default=2.0, min=0.1, soft_max=8.0,
                                 subtype="PIXEL", update=_checked("contour_width"),
                                 description="Width of the contour lines in pixels of the camera "
                                 "(the default: the outline a little heavier than the strokes; at most 64)")
    contour_color: FloatVectorProperty(name="Contour Color", subtype="COLOR", size=3, min=0.0,
                                       max=1.0, default=(0.0, 0.0, 0.0), update=_checked("contour_color"))
    tau_alpha: FloatProperty(name="Importance Threshold", default=0.75, min=0.0, max=1.0,
                             update=_checked("tau_alpha"))
    vote_a: FloatProperty(name="Depth Tolerance", default=0.25, min=0.0, soft_max=1.0,
                          description="a of the antipodal vote (kept with the result)")
    samples: IntProperty(name="Samples", default=32, min=2, max=256, update=_changed,
                         description="Samples per curve in the visibility test (k)")
    occluder: PointerProperty(name="Occluder", type=bpy.types.Object, update=_changed,
                              description="Mesh or splat that hides strokes behind it")
    occluders: EnumProperty(name="Occluders", default="SCENE", items=OCCLUDER_MODES, update=_changed,
                            description="What hides this result's strokes and contours besides its guidance")
    show_intersections: BoolProperty(name="Intersections", default=False, update=_changed,
                                     description="Draw in the contour layer the lines where the "
                                     "guidance cuts the other meshes that hide it (Occluders), "
                                     "as Line Art's intersection lines")
    occluder_collection: PointerProperty(name="Occluder Collection", type=bpy.types.Collection,
                                         update=_changed,
                                         description="The meshes that hide strokes when Occluders is Collection")
    follow_deformation: BoolProperty(name="Follow Deformation", default=True, update=_changed,
                                     description="Strokes follow the guidance mesh as it deforms "
                                     "(armature, shape keys, modifiers, edits) and moves")
    binding_data: StringProperty(name="Binding", default="", options={"HIDDEN"},
                                 description="The strokes bound to the guidance's surface (base64 npz)")
    points_object: PointerProperty(name="Gaussians", type=bpy.types.Object,
                                   description="The Gaussians point cloud of this result")
    baked: BoolProperty(name="Baked", default=False,
                        description="Visibility is baked to keyframes (the driver is off)")
    transform: FloatVectorProperty(name="Transform", size=16, default=tuple(np.eye(4).ravel()),
                                   description="Normalised -> world transform at generation")
    horizon_plane: FloatVectorProperty(name="Horizon Plane", size=6, default=(0.0,) * 6, options={"HIDDEN"},
                                       description="The ground plane drawn as a horizon line: a point and "
                                       "the unit normal, normalised space (a zero normal: none)")
    field_data: StringProperty(name="Field", default="", options={"HIDDEN"},
                               description="Importance field: JSON config + base64 npz state")
    art_data: StringProperty(name="Art", default="", options={"HIDDEN"},
                             description="Style, stroke width and colours (JSON + base64 npz)")
    art_signature: StringProperty(name="Art Signature", default="", options={"HIDDEN"})
    config_data: StringProperty(name="Config", default="", options={"HIDDEN"},
                                description="The generation settings (JSON)")


CLASSES = (Dream3DVGObjectSettings,)


def register() -> None:
    bpy.types.Object.dream3dvg = PointerProperty(type=Dream3DVGObjectSettings)


def unregister() -> None:
    del bpy.types.Object.dream3dvg
