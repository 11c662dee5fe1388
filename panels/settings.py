"""The settings of a generation, stored in the scene as ``bpy.types.Scene.dream3dvg``.

Scripts drive the add-on through these names (``scene.dream3dvg.n_paths = 64``, then
``bpy.ops.dream3dvg.generate()``). Visibility options are the defaults a new result object
gets; the driver keeps its own copy per object. The *Guidance* choices and the settings of
each source (``mesh_object``, ``prompt``, ...) come from ``scene.sources``.
"""
from __future__ import annotations

import bpy
from bpy.props import (BoolProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty,
                       StringProperty)

from ..core.training.defaults import STYLE_DEFAULTS
from ..scene import sources

_SKETCH = STYLE_DEFAULTS["sketch"]


def _style_defaults(settings, _context) -> None:
    """A style chosen brings its measured defaults (Paths, Steps; a sketch's Segments) while
    the settings still hold the other style's: values a user or a script set stay."""
    other = STYLE_DEFAULTS["icon" if settings.style == "sketch" else "sketch"]
    if all(getattr(settings, name) == other[name] for name in ("n_paths", "steps")):
        for name, value in STYLE_DEFAULTS[settings.style].items():
            setattr(settings, name, value)


class Dream3DVGSettings(bpy.types.PropertyGroup):
    style: EnumProperty(
        name="Style",
        items=[("sketch", "Sketch", "Open 3D Bézier strokes, black lines"),
               ("icon", "Icon", "Closed, filled 3D Bézier loops in colour")],
        default="sketch", update=_style_defaults,
        description="Sketch or icon; choosing one sets Paths, Steps (and Segments) to its defaults "
                    "unless they were changed")
    n_paths: IntProperty(name="Paths", description="Number of curves", default=_SKETCH["n_paths"], min=1,
                         soft_max=512, max=4096)
    steps: IntProperty(name="Steps", description="Optimisation steps (a sketch may stop sooner, once its "
                       "strokes have settled)", default=_SKETCH["steps"], min=1, soft_max=4000)
    resolution: IntProperty(name="Resolution", description="Training image size in pixels",
                            default=224, min=32, max=1024, subtype="PIXEL")
    seed: IntProperty(name="Seed", description="The same seed gives the same result", default=0, min=0)
    contour_layer: BoolProperty(name="Contour Layer", description="Sketches: the exact visible "
                                "silhouettes of each camera are drawn beside the strokes, which then "
                                "keep to creases and features; off: the paper's mode, strokes alone",
                                default=True)
    segments: IntProperty(name="Segments", description="Sketches: cubic Bézier segments per stroke; "
                          "1 is the paper's one-cubic stroke, more let a stroke follow a long feature",
                          default=_SKETCH["segments"], min=1, max=8)
    detail: FloatProperty(name="Detail", description="Sketches: the smallest feature worth a line, "
                          "as a share of the object's size (ridges and valleys are found, and a "
                          "splat's depth and outlines smoothed, at this scale; 0: creases only)",
                          default=0.025, min=0.0, max=0.2, precision=3, step=0.1)

    source: EnumProperty(name="Guidance", items=sources.enum_items, default=0,
                         description="Where the targets come from")

    tau_alpha: FloatProperty(name="Importance Threshold", description="tau_alpha: a curve whose "
                             "importance reaches this is visible without a depth vote",
                             default=0.75, min=0.0, max=1.0)
    vote_a: FloatProperty(name="Depth Tolerance", description="a: the tolerance of the paper's "
                          "antipodal depth vote (core.visibility rule='antipodal', for scripts) as a fraction "
                          "of the front-back depth gap; the default rule does not use it", default=0.25,
                          min=0.0, soft_max=1.0)
    hidden_opacity: FloatProperty(name="Hidden Opacity", description="Opacity of hidden strokes "
                                  "(0 culls them)", default=0.2, min=0.0, max=1.0, subtype="FACTOR")
    split_segments: BoolProperty(name="Split Per Segment", description="Split curves where their "
                                 "visibility changes instead of one verdict per curve", default=False)
    driver_enabled: BoolProperty(name="Live Visibility", description="Update visible/hidden strokes "
                                 "when the camera moves", default=True)

    result_name: StringProperty(name="Result", description="The curve object of the last generation",
                                default="")
    status: StringProperty(name="Status", description="Outcome of the last generation", default="")


CLASSES = (Dream3DVGSettings,)


def _source_properties() -> dict:
    return {name: prop for source in sources.all_sources() for name, prop in source.properties.items()}


def register() -> None:
    for name, prop in _source_properties().items():  # on the registered class: Blender adds them
        setattr(Dream3DVGSettings, name, prop)
    bpy.types.Scene.dream3dvg = PointerProperty(type=Dream3DVGSettings)


def unregister() -> None:
    if hasattr(bpy.types.Scene, "dream3dvg"):
        del bpy.types.Scene.dream3dvg
    for name in _source_properties():
        if hasattr(Dream3DVGSettings, name):
            delattr(Dream3DVGSettings, name)
