"""Blender data -> plain arrays for the core (main thread only).

World space throughout (Blender's: right-handed, Z up, metres). Nothing here keeps a
reference to Blender data, so the results can go to a worker thread. The module imports
only numpy at load time (torch and trimesh lazily), so the add-on registers without them.
"""
from __future__ import annotations

import numpy as np

__all__ = ["MeshError", "mesh_arrays", "read_mesh", "read_splat", "cursor_location",
           "camera_from_object", "SPLAT_ATTRIBUTES"]


class MeshError(ValueError):
    """The object cannot serve as guidance (not a mesh, no faces, no splat attributes)."""


def _world(matrix, points: np.ndarray) -> np.ndarray:
    m = np.array(matrix, dtype=np.float64)
    return points @ m[:3, :3].T + m[:3, 3]


def mesh_arrays(obj, depsgraph) -> tuple[np.ndarray, np.ndarray]:
    """The evaluated mesh (modifiers applied) as world-space ``vertices (V, 3)`` float64 and
    triangle ``faces (F, 3)`` int64 (n-gons triangulated the way Blender draws them)."""
    if obj is None or obj.type != "MESH":
        raise MeshError(f"{getattr(obj, 'name', obj)!r} is not a mesh object")
    evaluated = obj.evaluated_get(depsgraph)
    mesh = evaluated.to_mesh()
    try:
        mesh.calc_loop_triangles()
        n_vert, n_tri = len(mesh.vertices), len(mesh.loop_triangles)
        if n_tri == 0:
            raise MeshError(f"mesh {obj.name!r} has no faces to draw")
        co = np.empty(n_vert * 3, dtype=np.float32)
        mesh.vertices.foreach_get("co", co)
        tris = np.empty(n_tri * 3, dtype=np.int32)
        mesh.loop_triangles.foreach_get("vertices", tris)
        vertices = _world(evaluated.matrix_world, co.reshape(-1, 3).astype(np.float64))
    finally:
        evaluated.to_mesh_clear()
    if not np.all(np.isfinite(vertices)):
        raise MeshError(f"mesh {obj.name!r} has NaN or Inf vertex coordinates")
    return vertices, tris.reshape(-1, 3).astype(np.int64)


def read_mesh(obj, depsgraph):
    """``trimesh.Trimesh`` of the evaluated mesh in world space (vertex order kept)."""
    import trimesh  # optional dependency: imported only when a mesh is really read

    vertices, faces = mesh_arrays(obj, depsgraph)
    return trimesh.Trimesh(vertices=vertices, faces=faces, process=False)


# Point attribute -> (Gaussians field, components): the layout scene/points.py writes.
SPLAT_ATTRIBUTES = {
    "log_scale": ("log_scales", 3),
    "rotation": ("quats", 4),
    "opacity_logit": ("opacity_logits", 1),
    "sh_dc": ("sh_dc", 3),
}


def read_splat(obj) -> dict:
    """The Gaussians of a splat point-cloud object as ``Gaussians.to_numpy()`` arrays, means
    in world space (scales follow the object's uniform scale; rotation ignores the object's
    rotation unless it is identity, so apply transforms for rotated splats)."""
    if obj is None or obj.type != "MESH":
        raise MeshError(f"{getattr(obj, 'name', obj)!r} is not a splat point-cloud object")
    mesh = obj.data
    n = len(mesh.vertices)
    if n == 0:
        raise MeshError(f"splat object {obj.name!r} has no points")
    absent = [name for name in SPLAT_ATTRIBUTES if name not in mesh.attributes]
    if absent:
        raise MeshError(f"object {obj.name!r} is not a splat: no attribute(s) {', '.join(absent)} "
                        "(import a PLY with Dream3DVG > Import PLY)")
    co = np.empty(n * 3, dtype=np.float32)
    mesh.vertices.foreach_get("co", co)
    out = {"means": _world(obj.matrix_world, co.reshape(-1, 3).astype(np.float64)).astype(np.float32)}
    for name, (field, width) in SPLAT_ATTRIBUTES.items():
        attr = mesh.attributes[name]
        key = "vector" if attr.data_type in {"FLOAT_VECTOR", "FLOAT_COLOR", "QUATERNION"} else "value"
        if attr.data_type == "FLOAT_COLOR":
            key = "color"
        values = np.empty(n * width, dtype=np.float32)
        attr.data.foreach_get(key, values)
        out[field] = values.reshape(n, width) if width > 1 else values
    scale = float(np.cbrt(abs(np.linalg.det(np.array(obj.matrix_world, dtype=np.float64)[:3, :3]))))
    if scale > 0:
        out["log_scales"] = (out["log_scales"] + np.log(scale)).astype(np.float32)
    return out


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
