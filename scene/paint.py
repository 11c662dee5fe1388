"""A Blender mesh's paint -> plain arrays for the mesh guidance (``mesh_paint``, one evaluation
of the mesh): which material each triangle shows (``_material_groups``: a sketch draws their
borders) and its colour (``_triangle_colors``: vertex paint, the materials' image textures
or Base Color; icons fill with it, a sketch draws where flat paint changes). Triangles are
``scene.read.mesh_arrays``', in its order."""
from __future__ import annotations

import numpy as np
from mathutils import Color

from .read import evaluated_mesh

__all__ = ["mesh_paint"]

# A new material's colour (scene linear): a mesh whose materials all keep it chose no colour.
_DEFAULT_LINEAR = (0.8, 0.8, 0.8)


def mesh_paint(obj, depsgraph, colors: bool = True, groups: bool = True) -> tuple:
    """``(triangle colours or None, material groups or None)`` of ``obj``'s evaluated mesh,
    each only when asked for (``_triangle_colors``, ``_material_groups``)."""
    with evaluated_mesh(obj, depsgraph) as (evaluated, mesh):
        return (_triangle_colors(evaluated, mesh) if colors else None,
                _material_groups(evaluated, mesh) if groups else None)


def _material_groups(evaluated, mesh) -> np.ndarray | None:
    """The material of each triangle as (F,) int64 labels (slots holding one material share
    a label, as do the empty slots: Blender's default), or None where the triangles show
    fewer than two."""
    slot = _triangle_slots(evaluated, mesh)
    names = [None if s.material is None else s.material.name for s in evaluated.material_slots]
    if not names:
        return None
    first = {}  # a material's label: the first slot that holds it
    groups = np.array([first.setdefault(name, len(first)) for name in names], dtype=np.int64)[slot]
    return groups if len(np.unique(groups)) > 1 else None


def _triangle_colors(evaluated, mesh) -> np.ndarray | None:
    """sRGB in [0, 1] of each triangle: per corner (F, 3, 3) from the mesh's active colour
    attribute (vertex paint), else per triangle (F, 3) from its material, the image texture
    on its Base Color sampled at the triangle's UV centre, else its flat colour
    (``_material_paint``); None for a mesh with neither, whose materials all keep a new
    material's grey, or whose paint is not finite."""
    attribute = mesh.color_attributes.active_color
    if attribute is not None and attribute.domain in ("POINT", "CORNER"):
        rgba = np.empty(len(attribute.data) * 4, dtype=np.float32)
        attribute.data.foreach_get("color_srgb", rgba)
        loops = np.empty(len(mesh.loop_triangles) * 3, dtype=np.int32)
        mesh.loop_triangles.foreach_get("loops" if attribute.domain == "CORNER" else "vertices", loops)
        colors = rgba.reshape(-1, 4)[loops, :3].reshape(-1, 3, 3).astype(np.float64)
    else:
        paints = [_material_paint(s.material) for s in evaluated.material_slots]
        if all(image is None and np.allclose(c, _DEFAULT_LINEAR, atol=1e-4) for c, image in paints):
            return None
        slot = _triangle_slots(evaluated, mesh)
        uv = _uv_centres(mesh)
        colors = np.empty((len(slot), 3))
        for i, (linear, image) in enumerate(paints):
            faces = slot == i
            if image is not None and uv is not None:
                colors[faces] = _sampled(image, uv[faces])
            else:
                colors[faces] = tuple(Color(linear).from_scene_linear_to_srgb())
    return np.clip(colors, 0.0, 1.0) if np.isfinite(colors).all() else None


def _triangle_slots(evaluated, mesh) -> np.ndarray:
    """Per loop triangle its material slot (an index past the slots draws with the last
    slot's material, as Blender does)."""
    slot = np.empty(len(mesh.loop_triangles), dtype=np.int32)
    mesh.loop_triangles.foreach_get("material_index", slot)
    return np.clip(slot, 0, max(len(evaluated.material_slots) - 1, 0))


def _material_paint(material) -> tuple[tuple, object]:
    """``(scene-linear colour, image or None)`` a material shows: its Principled BSDF's Base
    Color, an image texture when one feeds it (else the unlinked value), else its viewport
    display colour (Blender's Solid mode); an empty slot Blender's default."""
    if material is None:
        return _DEFAULT_LINEAR, None
    if material.use_nodes and material.node_tree is not None:
        for node in material.node_tree.nodes:
            base = node.inputs.get("Base Color") if node.type == "BSDF_PRINCIPLED" else None
            if base is None:
                continue
            if not base.is_linked:
                return tuple(base.default_value[:3]), None
            source = base.links[0].from_node
            if source.type == "TEX_IMAGE" and source.image is not None:
                return tuple(material.diffuse_color[:3]), source.image
    return tuple(material.diffuse_color[:3]), None


def _uv_centres(mesh) -> np.ndarray | None:
    """(F, 2) the render UV map's coordinates at each triangle's centre, None without UVs."""
    layer = next((uv for uv in mesh.uv_layers if uv.active_render), None) or mesh.uv_layers.active
    if layer is None:
        return None
    uv = np.empty(len(layer.data) * 2, dtype=np.float32)
    layer.data.foreach_get("uv", uv)
    loops = np.empty(len(mesh.loop_triangles) * 3, dtype=np.int32)
    mesh.loop_triangles.foreach_get("loops", loops)
    return uv.reshape(-1, 2)[loops].reshape(-1, 3, 2).mean(1).astype(np.float64)


def _sampled(image, uv: np.ndarray) -> np.ndarray:
    """(n, 3) sRGB of ``image`` at ``uv`` (n, 2), the nearest pixel, repeated past [0, 1] as
    the Image Texture node's default; a float image (scene linear) turned to sRGB."""
    width, height = image.size
    channels = image.channels
    if width == 0 or height == 0 or channels < 3:
        return np.full((len(uv), 3), np.nan)  # nothing to read: not paint
    pixels = np.empty(width * height * channels, dtype=np.float32)
    image.pixels.foreach_get(pixels)
    pixels = pixels.reshape(height, width, channels)  # row 0 is the bottom, v = 0
    col = np.clip((np.mod(uv[:, 0], 1.0) * width).astype(int), 0, width - 1)
    row = np.clip((np.mod(uv[:, 1], 1.0) * height).astype(int), 0, height - 1)
    rgb = pixels[row, col, :3].astype(np.float64)
    if image.is_float:
        rgb = np.where(rgb <= 0.0031308, 12.92 * rgb, 1.055 * np.maximum(rgb, 0.0) ** (1 / 2.4) - 0.055)
    return rgb
