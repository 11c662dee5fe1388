"""Guidance sources in Blender: one entry per source, looked up by the panel, the Generate
operator and the result store.

An entry says how its source appears (the *Guidance* choice of ``Scene.dream3dvg``: key,
label, icon), which settings it adds to ``Scene.dream3dvg`` (drawn in the panel under the
choice), the object it draws (the result's occluder), the message shown while it cannot
start (``problem``), and how the scene becomes plain data for a worker thread (``read``),
which the core source registered under ``guidance`` builds itself from
(``core.guidance.registry``). A new source is one core file and one entry here.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, PointerProperty, StringProperty

from . import paint, read
from .packages import REQUIRED, TEXT, missing, missing_message
from .points import is_splat
from .preferences import get_preferences
from .text_model import resolve_text_model, text_weights_problem

__all__ = ["Source", "SourceError", "register", "unregister", "find", "all_sources", "problem",
           "read_source", "enum_items"]


class SourceError(ValueError):
    """The scene or the settings cannot start a generation (the message says what to do)."""


@dataclass(frozen=True)
class Source:
    """One guidance source as Blender sees it (see the module doc).

    ``problem(context, settings)``: None when a generation can start, else the message (cheap:
    the panel calls it on every redraw). ``read(context, settings)``: ``(name, inputs)``, the
    name a result is called after and the plain inputs of the core source's ``from_inputs``;
    called only when ``problem`` found nothing, raises SourceError. ``chosen(settings)``: the
    object picked in the settings, if any (a result's occluder). ``at_cursor``: the source
    has no object to overlay, so results are centred on the 3D cursor.
    """

    key: str
    guidance: str
    label: str
    description: str
    icon: str
    problem: Callable
    read: Callable
    properties: dict = field(default_factory=dict)
    chosen: Callable = lambda settings: None
    at_cursor: bool = False


_SOURCES: dict[str, Source] = {}


def register(source: Source) -> Source:
    """Add ``source`` (its properties reach ``Scene.dream3dvg`` when the add-on registers)."""
    if source.key in _SOURCES and _SOURCES[source.key] is not source:
        raise ValueError(f"a guidance source {source.key!r} is registered already")
    _SOURCES[source.key] = source
    return source


def unregister(key: str) -> None:
    _SOURCES.pop(key, None)


def all_sources() -> tuple[Source, ...]:
    return tuple(_SOURCES.values())


def find(key: str) -> Source | None:
    """The source of a *Guidance* choice; None for a choice no registered source makes (a
    file saved with a source this add-on does not have)."""
    return _SOURCES.get(key)


_items: list = []  # Blender keeps pointers into the strings of dynamic items: keep them alive


def enum_items(_self=None, _context=None) -> list:
    """The *Guidance* choices, numbered in registration order (stable for saved files)."""
    _items[:] = [(s.key, s.label, s.description, s.icon, i) for i, s in enumerate(_SOURCES.values())]
    return _items


def problem(context, settings) -> str | None:
    """Why a generation cannot start now (missing packages first), or None."""
    absent = missing(REQUIRED)
    if absent:
        return missing_message(absent)
    source = find(settings.source)
    if source is None:
        return "Choose a guidance source"
    return source.problem(context, settings)


def read_source(context, settings) -> tuple[Source, str, dict]:
    """(source, name, plain inputs) of what the settings point at; SourceError with the
    same message the panel shows when it cannot start."""
    message = problem(context, settings)
    if message:
        raise SourceError(message)
    source = find(settings.source)
    try:
        name, inputs = source.read(context, settings)
    except read.MeshError as ex:
        raise SourceError(str(ex)) from None
    return source, name, inputs


# -- the sources ----------------------------------------------------------------------------

def _is_mesh(_self, obj) -> bool:
    return obj.type == "MESH"


def _picked(context, settings, name: str):
    return getattr(settings, name) or context.active_object


def _mesh_problem(context, settings) -> str | None:
    obj = _picked(context, settings, "mesh_object")
    if obj is None or obj.type != "MESH":
        return "Select a mesh object, or pick one in the Mesh field"
    return None


def _read_mesh(context, settings) -> tuple[str, dict]:
    obj = _picked(context, settings, "mesh_object")
    depsgraph = context.evaluated_depsgraph_get()
    vertices, faces = read.mesh_arrays(obj, depsgraph)
    inputs = {"vertices": vertices, "faces": faces, "crease_angle": math.degrees(settings.mesh_crease_angle)}
    # An icon fills with the mesh's paint or its materials' colours; a sketch draws their
    # borders where Material Borders is on.
    borders = settings.mesh_material_borders
    colors, groups = paint.mesh_paint(obj, depsgraph, colors=borders or settings.style == "icon", groups=borders)
    inputs.update({k: v for k, v in (("colors", colors), ("groups", groups)) if v is not None})
    return obj.name, inputs


def _is_bounds(_self, obj) -> bool:
    return obj.type in ("MESH", "EMPTY")


def _splat_problem(context, settings) -> str | None:
    obj = _picked(context, settings, "splat_object")
    if obj is None:
        return "Select a splat point cloud (import one with Import PLY)"
    if not is_splat(obj):
        return f"{obj.name!r} is not a splat point cloud (import one with Import PLY)"
    if settings.splat_bounds is not None:
        try:
            read.bounds_box(settings.splat_bounds)
        except read.MeshError as ex:
            return str(ex)
    return None


def _read_splat(context, settings) -> tuple[str, dict]:
    obj = _picked(context, settings, "splat_object")
    bounds = settings.splat_bounds
    return obj.name, {"gaussians": read.read_splat(obj), "ground": settings.splat_ground.lower(),
                      "crop": None if bounds is None else read.bounds_box(bounds)}


def _text_problem(context, settings) -> str | None:
    if not settings.prompt.strip():
        return "Type a prompt to draw"
    absent = missing(TEXT)
    if absent:
        return missing_message(absent)
    return text_weights_problem(get_preferences(context))


def _read_text(context, settings) -> tuple[str, dict]:
    from ..core.weights import WeightsMissing

    try:
        model = resolve_text_model(get_preferences(context))
    except WeightsMissing as ex:
        raise SourceError(str(ex)) from None
    return "prompt", {"prompt": settings.prompt.strip(), "negative_prompt": settings.negative_prompt,
                      "model": model}


register(Source(
    key="MESH", guidance="mesh", label="Mesh", icon="MESH_DATA",
    description="Draw a mesh object (evaluated with its modifiers)",
    properties={"mesh_object": PointerProperty(name="Mesh", type=bpy.types.Object, poll=_is_mesh,
                                               description="Mesh to draw (empty: the active object)"),
                "mesh_crease_angle": FloatProperty(
                    name="Crease Angle", subtype="ANGLE", default=math.radians(40.0), min=math.radians(1.0),
                    max=math.radians(80.0),  # the coarse-to-fine targets start at 80 and sharpen to it
                    description="Faces meeting at more than this angle make a crease: a line sketches draw and "
                                "icons shade sharp (Line Art's Crease Threshold is 180 degrees minus this)"),
                "mesh_material_borders": BoolProperty(
                    name="Material Borders", default=True,
                    description="Sketches draw where the mesh's material or its flat paint (colour "
                                "attribute or texture) changes: painted eyes, lips; as Line Art's "
                                "Material Borders do")},
    problem=_mesh_problem, read=_read_mesh, chosen=lambda settings: settings.mesh_object))

register(Source(
    key="SPLAT", guidance="splat", label="Splat", icon="POINTCLOUD_DATA",
    description="Draw a Gaussian splat point cloud (imported PLY)",
    properties={"splat_object": PointerProperty(name="Splat", type=bpy.types.Object, poll=_is_mesh,
                                                description="Splat point cloud to draw (empty: the active object)"),
                "splat_bounds": PointerProperty(name="Bounds", type=bpy.types.Object, poll=_is_bounds,
                                                description="A box (cube mesh or cube empty): only the Gaussians "
                                                            "inside it are drawn (empty: the whole capture)"),
                "splat_ground": EnumProperty(name="Ground", default="DROP",
                                             items=[("DROP", "Drop", "A ground plane under the object is left out"),
                                                    ("KEEP", "Keep", "A ground plane is drawn as part of the capture"),
                                                    ("HORIZON", "Horizon line", "A ground plane under the object "
                                                     "is left out and drawn as its horizon line, with the contours")])},
    problem=_splat_problem, read=_read_splat, chosen=lambda settings: settings.splat_object))

register(Source(
    key="TEXT", guidance="text", label="Text", icon="FONT_DATA",
    description="Draw what a text prompt describes (needs diffusion model weights)",
    properties={"prompt": StringProperty(name="Prompt", description="What to draw", default=""),
                "negative_prompt": StringProperty(name="Negative", description="What to avoid", default="")},
    problem=_text_problem, read=_read_text, at_cursor=True))
