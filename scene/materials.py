"""The flat materials of results: strokes, fills, contours and splat points.

Every material is an emission faded by a Mix with Transparent (the ``Opacity`` node), so
Workbench, EEVEE and Cycles draw the same flat colour; the viewport colour carries it too,
alpha included, for Workbench and the solid viewport. A result has two slots on its curves
and on its fill: ``VISIBLE`` (alpha 1) and ``HIDDEN`` (alpha = the hidden opacity; 0 draws
nothing); the driver sets per-spline / per-face material indices.
"""
from __future__ import annotations

import bpy

from .objects import fill_object

__all__ = ["stroke_material", "ensure_materials", "material_names", "set_hidden_opacity",
           "VISIBLE", "HIDDEN"]

VISIBLE, HIDDEN = 0, 1


def _blend_settings(mat) -> None:
    # EEVEE (4.2+: surface_render_method, older: blend_method) must blend, not clip, alpha.
    if hasattr(mat, "surface_render_method"):
        mat.surface_render_method = "BLENDED"
    if hasattr(mat, "blend_method"):
        mat.blend_method = "BLEND"
    mat.use_backface_culling = False


def stroke_material(name: str, rgba, alpha: float, color_attribute: str | None = None):
    """A flat (emission) material of ``rgba`` faded by ``alpha`` (a Mix with Transparent);
    with ``color_attribute`` the colour and alpha come from that attribute (fills). An
    existing material of that name only gets its values updated."""
    mat = bpy.data.materials.get(name)
    if mat is None or not mat.use_nodes or mat.node_tree.nodes.get("Opacity") is None:
        mat = mat or bpy.data.materials.new(name)
        _build_fade_nodes(mat, color_attribute)
    nodes = mat.node_tree.nodes
    nodes["Opacity"].inputs[1].default_value = float(alpha)
    if not color_attribute:
        nodes["Emission"].inputs["Color"].default_value = (*[float(c) for c in rgba[:3]], 1.0)
        nodes["Opacity"].inputs[0].default_value = float(rgba[3])
    # Workbench (and the solid viewport) draws the viewport colour, alpha included.
    mat.diffuse_color = (*[float(c) for c in rgba[:3]], float(rgba[3]) * float(alpha))
    mat["dream3dvg_rgba"] = [float(c) for c in rgba]
    return mat


def _build_fade_nodes(mat, color_attribute: str | None) -> None:
    mat.use_nodes = True
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    nodes.clear()
    out = nodes.new("ShaderNodeOutputMaterial")
    emit = nodes.new("ShaderNodeEmission")
    emit.name = "Emission"
    clear = nodes.new("ShaderNodeBsdfTransparent")
    mix = nodes.new("ShaderNodeMixShader")
    fade = nodes.new("ShaderNodeMath")
    fade.name = fade.label = "Opacity"
    fade.operation = "MULTIPLY"
    if color_attribute:
        attr = nodes.new("ShaderNodeAttribute")
        attr.attribute_name = color_attribute
        links.new(attr.outputs["Color"], emit.inputs["Color"])
        links.new(attr.outputs["Alpha"], fade.inputs[0])
    links.new(fade.outputs[0], mix.inputs["Fac"])
    links.new(clear.outputs[0], mix.inputs[1])
    links.new(emit.outputs[0], mix.inputs[2])
    links.new(mix.outputs[0], out.inputs["Surface"])
    _blend_settings(mat)


def material_names(obj_name: str, fill: bool) -> tuple[str, str]:
    kind = "fill " if fill else ""
    return f"{obj_name} {kind}visible", f"{obj_name} {kind}hidden"


def ensure_materials(obj, rgba, hidden_opacity: float, fill: bool = False) -> None:
    """Exactly two slots on ``obj``: 0 visible (alpha 1), 1 hidden (alpha ``hidden_opacity``)."""
    names = material_names(obj.name, fill)
    attribute = "Col" if fill else None
    mats = [stroke_material(names[0], rgba, 1.0, attribute),
            stroke_material(names[1], rgba, hidden_opacity, attribute)]
    data = obj.data
    if [m.name if m else None for m in data.materials] != list(names):
        data.materials.clear()
        for m in mats:
            data.materials.append(m)


def set_hidden_opacity(obj, alpha: float) -> None:
    """Fade of the hidden material(s) of a result (its curves and its fill)."""
    for target in (obj, fill_object(obj)):
        if target is None or len(target.data.materials) < 2 or target.data.materials[1] is None:
            continue
        mat = target.data.materials[1]
        node = mat.node_tree.nodes.get("Opacity") if mat.node_tree else None
        if node is not None:
            node.inputs[1].default_value = float(alpha)
        rgba = list(mat.get("dream3dvg_rgba", mat.diffuse_color))
        mat.diffuse_color = (*rgba[:3], float(rgba[3]) * float(alpha))
