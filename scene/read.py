"""Blender data -> plain arrays for the core (main thread only).

World space throughout (Blender's: right-handed, Z up, metres). Nothing here keeps a
reference to Blender data, so the results can go to a worker thread. The module imports
only numpy at load time (torch lazily), so the add-on registers without them.
"""
from __future__ import annotations

from contextlib import contextmanager

import numpy as np

from .points import PointsError, read_points

__all__ = ["MeshError", "mesh_flat", "mesh_arrays", "evaluated_mesh", "read_splat", "bounds_box",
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
def evaluated_mesh(obj, depsgraph):
    """``(evaluated object, its mesh with loop triangles)``, freed on leaving."""
    evaluated = obj.evaluated_get(depsgraph)
    mesh = evaluated.to_mesh()
    try:
        mesh.calc_loop_triangles()
        yield evaluated, mesh
    finally:
        evaluated.to_mesh_clear()


def mesh_arrays(obj, depsgraph) -> tuple[np.ndarray, np.ndarray]:
    """The evaluated mesh (modifiers applied) as world-space ``vertices (V, 3)`` float64 and
    triangle ``faces (F, 3)`` int64 (n-gons triangulated the way Blender draws them)."""
    if obj is None or obj.type != "MESH":
        raise MeshError(f"{getattr(obj, 'name', obj)!r} is not a mesh object")
    with evaluated_mesh(obj, depsgraph) as (evaluated, mesh):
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
