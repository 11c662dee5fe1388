"""Blender data -> plain arrays for the core (main thread only).

World space throughout (Blender's: right-handed, Z up, metres). Nothing here keeps a
reference to Blender data, so the results can go to a worker thread. The module imports
only numpy at load time (torch lazily), so the add-on registers without them.
"""
from __future__ import annotations

from contextlib import contextmanager

import numpy as np
from mathutils import Color

from .points import PointsError, read_points

__all__ = ["MeshError", "mesh_flat", "mesh_arrays", "material_groups", "triangle_colors", "read_splat", "bounds_box",
           "cursor_location", "camera_from_object"]


class MeshError(ValueError):
    """The object cannot serve as guidance (not a mesh, no faces, no splat attributes)."""


def _world(matrix, points: np.ndarray) -> np.ndarray:
    m = np.array(matrix, dtype=np.float64)
    return points @ m[:3, :3].T + m[:3, 3]


def mesh_flat(mesh) -> tuple[np.ndarray, np.ndarray]:
    """A Blender mesh's vertex coordinates (float32, flat) and triangle corners (int32, flat;
    n-gons as Blender triangulates them, its ``loop_triangles``). Through the attribute
    arrays where they exist: ``position`` and ``.corner_vert`` are read whole (a few µs for
    20k faces), where the per-item ``co`` and ``loop_triangles.vertices`` take milliseconds."""
    co = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
    corner_vert = np.empty(len(mesh.loops), dtype=np.int32)
    loops = np.empty(len(mesh.loop_triangles) * 3, dtype=np.int32)
    position, corners = mesh.attributes.get("position"), mesh.attributes.get(".corner_vert")
    if position is not None and position.data_type == "FLOAT_VECTOR" and position.domain == "POINT":
        position.data.foreach_get("vector", co)
    else:
        mesh.vertices.foreach_get("co", co)
    if corners is not None and corners.data_type == "INT" and corners.domain == "CORNER":
        corners.data.foreach_get("value", corner_vert)
    else:
        mesh.loops.foreach_get("vertex_index", corner_vert)
    mesh.loop_triangles.foreach_get("loops", loops)
    return co, corner_vert[loops]


@contextmanager
def _evaluated(obj, depsgraph):
    """``(evaluated object, its mesh with loop triangles)``, freed on leaving."""
    evaluated = obj.evaluated_get(depsgraph)
    mesh = evaluated.to_mesh()
    try:
        mesh.calc_loop_triangles()
        yield evaluated, mesh
    finally:
        evaluated.to_mesh_clear()


def _triangle_slots(evaluated, mesh) -> np.ndarray:
    """Per loop triangle its material slot (an index past the slots draws with the last
    slot's material, as Blender does)."""
    slot = np.empty(len(mesh.loop_triangles), dtype=np.int32)
    mesh.loop_triangles.foreach_get("material_index", slot)
    return np.clip(slot, 0, max(len(evaluated.material_slots) - 1, 0))


def material_groups(obj, depsgraph) -> np.ndarray | None:
    """The material of each triangle of ``mesh_arrays(obj, depsgraph)`` as (F,) int64 labels
    (slots holding one material share a label, as do the empty slots: Blender's default), or
    None where the triangles show fewer than two: the borders a sketch draws there."""
    with _evaluated(obj, depsgraph) as (evaluated, mesh):
        slot = _triangle_slots(evaluated, mesh)
        names = [None if s.material is None else s.material.name for s in evaluated.material_slots]
    if not names:
        return None
    first = {}  # a material's label: the first slot that holds it
    groups = np.array([first.setdefault(name, len(first)) for name in names], dtype=np.int64)[slot]
    return groups if len(np.unique(groups)) > 1 else None


# A new material's colour (scene linear): a mesh whose materials all keep it chose no colour.
_DEFAULT_LINEAR = (0.8, 0.8, 0.8)


def _material_linear(material) -> tuple:
    """The scene-linear colour a material shows flat: its Principled BSDF's unlinked Base
    Color, else its viewport display colour (Blender's Solid mode); an empty slot Blender's
    default."""
    if material is None:
        return _DEFAULT_LINEAR
    color = material.diffuse_color
    if material.use_nodes and material.node_tree is not None:
        for node in material.node_tree.nodes:
            base = node.inputs.get("Base Color") if node.type == "BSDF_PRINCIPLED" else None
            if base is not None and not base.is_linked:
                color = base.default_value
                break
    return tuple(color[:3])


def triangle_colors(obj, depsgraph) -> np.ndarray | None:
    """sRGB in [0, 1] of the triangles of ``mesh_arrays(obj, depsgraph)``: per corner (F, 3, 3)
    from the mesh's active colour attribute (vertex paint), else per triangle (F, 3) from its
    materials' colours (``_material_linear``); None for a mesh with neither, or whose
    materials all keep a new material's grey."""
    with _evaluated(obj, depsgraph) as (evaluated, mesh):
        attribute = mesh.color_attributes.active_color
        if attribute is not None and attribute.domain in ("POINT", "CORNER"):
            rgba = np.empty(len(attribute.data) * 4, dtype=np.float32)
            attribute.data.foreach_get("color_srgb", rgba)
            loops = np.empty(len(mesh.loop_triangles) * 3, dtype=np.int32)
            mesh.loop_triangles.foreach_get("loops" if attribute.domain == "CORNER" else "vertices", loops)
            return np.clip(rgba.reshape(-1, 4)[loops, :3].reshape(-1, 3, 3).astype(np.float64), 0.0, 1.0)
        linear = [_material_linear(s.material) for s in evaluated.material_slots]
        if all(np.allclose(c, _DEFAULT_LINEAR, atol=1e-4) for c in linear):
            return None
        table = np.array([tuple(Color(c).from_scene_linear_to_srgb()) for c in linear], dtype=np.float64)
        return np.clip(table[_triangle_slots(evaluated, mesh)], 0.0, 1.0)


def mesh_arrays(obj, depsgraph) -> tuple[np.ndarray, np.ndarray]:
    """The evaluated mesh (modifiers applied) as world-space ``vertices (V, 3)`` float64 and
    triangle ``faces (F, 3)`` int64 (n-gons triangulated the way Blender draws them)."""
    if obj is None or obj.type != "MESH":
        raise MeshError(f"{getattr(obj, 'name', obj)!r} is not a mesh object")
    with _evaluated(obj, depsgraph) as (evaluated, mesh):
        if len(mesh.loop_triangles) == 0:
            raise MeshError(f"mesh {obj.name!r} has no faces to draw")
        co, tris = mesh_flat(mesh)
        vertices = _world(evaluated.matrix_world, co.reshape(-1, 3).astype(np.float64))
    if not np.all(np.isfinite(vertices)):
        raise MeshError(f"mesh {obj.name!r} has NaN or Inf vertex coordinates")
    return vertices, tris.reshape(-1, 3).astype(np.int64)


def read_splat(obj) -> dict:
    """The Gaussians of a splat point-cloud object (scene.points layout) as
    ``Gaussians.to_numpy()`` arrays carried into world space by the object's transform."""
    try:
        return read_points(obj, world=True)
    except PointsError as ex:
        raise MeshError(str(ex)) from None


def bounds_box(obj) -> np.ndarray:
    """(4, 4) world matrix that maps the cube [-1, 1]^3 onto the box ``obj`` is (a splat's
    *Bounds*, ``core.gaussians.capture``): an empty shown as a cube, or a mesh of 8 vertices on the
    corners of its local bounds (a cube, scaled, rotated or moved); MeshError otherwise."""
    name = getattr(obj, "name", obj)
    world = np.array(obj.matrix_world, dtype=np.float64)
    if obj.type == "EMPTY" and obj.empty_display_type == "CUBE":
        box = world @ np.diag([obj.empty_display_size] * 3 + [1.0])
    elif obj.type == "MESH" and len(obj.data.vertices) == 8:
        co = np.empty(24, dtype=np.float32)
        obj.data.vertices.foreach_get("co", co)
        co = co.reshape(8, 3).astype(np.float64)
        lo, hi = co.min(0), co.max(0)
        tol = 1e-6 * max(1.0, float(np.abs(co).max()))
        on_corner = np.isclose(co, lo, atol=tol) | np.isclose(co, hi, atol=tol)
        if not on_corner.all() or len({tuple(c) for c in (co > 0.5 * (lo + hi)).tolist()}) != 8:
            raise MeshError(f"Bounds {name!r} is not a box: its 8 vertices are not the corners of its bounds")
        local = np.diag([*(0.5 * (hi - lo)), 1.0])
        local[:3, 3] = 0.5 * (lo + hi)
        box = world @ local
    else:
        raise MeshError(f"Bounds {name!r} is not a box: use a cube mesh (Add > Mesh > Cube) or an "
                        "empty shown as a cube")
    if abs(np.linalg.det(box[:3, :3])) < 1e-12:
        raise MeshError(f"Bounds {name!r} is flat: give the box a size along all three axes")
    return box


def cursor_location(scene) -> np.ndarray:
    return np.array(scene.cursor.location, dtype=np.float64)


def camera_from_object(obj, scene, width: int | None = None, height: int | None = None):
    """A ``core.camera.Camera`` from a Blender camera object and the scene's render size (or
    the given one). Perspective cameras only; the render resolution percentage is applied."""
    from ..core.camera import Camera, fov_from_lens  # torch: imported only when needed

    if obj is None or obj.type != "CAMERA":
        raise ValueError(f"{getattr(obj, 'name', obj)!r} is not a camera object")
    cam = obj.data
    if cam.type != "PERSP":
        raise ValueError(f"camera {obj.name!r} is {cam.type}; only perspective cameras are supported")
    render = scene.render
    if width is None or height is None:
        pct = render.resolution_percentage / 100.0
        width = max(1, round(render.resolution_x * pct))
        height = max(1, round(render.resolution_y * pct))
    pixel_aspect = render.pixel_aspect_x / render.pixel_aspect_y
    fov = fov_from_lens(cam.lens, cam.sensor_width, cam.sensor_height, cam.sensor_fit, width, height,
                        pixel_aspect)
    return Camera(np.array(obj.matrix_world, dtype=np.float64), fov, int(width), int(height))
