"""Gaussians <-> a point-cloud-like Mesh object (vertices only) with the 3DGS attributes.

Layout (the names of the 3DGS .ply, which other Blender splat add-ons import verbatim):
FLOAT point attributes ``opacity`` (logit), ``scale_0..2`` (log standard deviations),
``rot_0..3`` (quaternion w x y z), ``f_dc_0..2`` (SH DC), ``f_rest_0..`` (higher SH, channel
major as in the .ply) and a FLOAT_COLOR ``Col`` (RGB from the DC term, alpha = opacity) for
display. Vertex positions are the means in the object's local frame; the object's
``matrix_world`` places them (the generation's normalised -> world transform).

Display: a Geometry Nodes modifier turns the vertices into points of radius = the mean of
the three standard deviations, with a material that shows ``Col``.
"""
from __future__ import annotations

import bpy
import numpy as np
from mathutils import Matrix

from .materials import stroke_material

__all__ = ["PointsError", "write_points", "read_points", "transform_gaussians", "is_splat",
           "DISPLAY_GROUP"]

DISPLAY_GROUP = "Dream3DVG Splat Display"
_SCALARS = ([("opacity", "opacity_logits", None)] + [(f"scale_{i}", "log_scales", i) for i in range(3)]
            + [(f"rot_{i}", "quats", i) for i in range(4)] + [(f"f_dc_{i}", "sh_dc", i) for i in range(3)])
SH_C0 = 0.28209479177387814  # Y_0^0, as core.gaussians (not imported: torch stays lazy)


class PointsError(ValueError):
    """An object that does not hold Gaussians (missing attributes, wrong sizes)."""


def _as_dict(gaussians) -> dict:
    d = gaussians if isinstance(gaussians, dict) else gaussians.to_numpy()
    need = ("means", "log_scales", "quats", "opacity_logits", "sh_dc")
    missing = [k for k in need if d.get(k) is None]
    if missing:
        raise PointsError(f"Gaussians need {', '.join(missing)}")
    out = {k: np.asarray(d[k], dtype=np.float32) for k in need}
    if d.get("sh_rest") is not None:
        out["sh_rest"] = np.asarray(d["sh_rest"], dtype=np.float32)
    n = len(out["means"])
    shapes = {"means": (n, 3), "log_scales": (n, 3), "quats": (n, 4), "opacity_logits": (n,), "sh_dc": (n, 3)}
    for k, shape in shapes.items():
        if out[k].shape != shape:
            raise PointsError(f"Gaussians.{k} must be {shape}, got {out[k].shape}")
    if n == 0:
        raise PointsError("no Gaussians to write")
    if not all(np.all(np.isfinite(v)) for v in out.values()):
        raise PointsError("Gaussians contain NaN or Inf")
    return out


def _set_float(mesh, name: str, values: np.ndarray) -> None:
    attr = mesh.attributes.get(name)
    if attr is None or attr.data_type != "FLOAT" or attr.domain != "POINT":
        if attr is not None:
            mesh.attributes.remove(attr)
        attr = mesh.attributes.new(name, "FLOAT", "POINT")
    attr.data.foreach_set("value", np.ascontiguousarray(values, dtype=np.float32))


def _colors(d: dict) -> np.ndarray:
    rgb = np.clip(SH_C0 * d["sh_dc"] + 0.5, 0.0, 1.0)
    alpha = 1.0 / (1.0 + np.exp(-d["opacity_logits"].astype(np.float64)))
    return np.concatenate([rgb, alpha[:, None]], 1).astype(np.float32)


def write_points(name: str, gaussians, transform=None, scene=None, collection=None):
    """Create or replace the point-cloud object ``name`` from ``gaussians`` (a ``Gaussians``
    or its ``to_numpy()`` dict, means in the frame ``transform`` (4, 4) maps to world)."""
    d = _as_dict(gaussians)
    n = len(d["means"])
    matrix = np.eye(4) if transform is None else np.asarray(transform, dtype=np.float64)
    if matrix.shape != (4, 4) or not np.all(np.isfinite(matrix)):
        raise PointsError(f"transform must be a finite 4x4 matrix, got shape {matrix.shape}")
    obj = bpy.data.objects.get(name)
    if obj is not None and (obj.type != "MESH" or obj.dream3dvg.role != "POINTS"):
        raise PointsError(f"an object named {name!r} exists and is not a Dream3DVG point cloud")
    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(n)
    mesh.vertices.foreach_set("co", d["means"].ravel())
    for attr_name, key, col in _SCALARS:
        _set_float(mesh, attr_name, d[key] if col is None else d[key][:, col])
    if "sh_rest" in d:
        rest = d["sh_rest"].transpose(0, 2, 1).reshape(n, -1)   # channel-major, as the .ply
        for i in range(rest.shape[1]):
            _set_float(mesh, f"f_rest_{i}", rest[:, i])
    col = mesh.color_attributes.new("Col", "FLOAT_COLOR", "POINT")
    col.data.foreach_set("color", _colors(d).ravel())
    mesh.update()
    if obj is None:
        obj = bpy.data.objects.new(name, mesh)
        (collection or (scene or bpy.context.scene).collection).objects.link(obj)
        obj.dream3dvg.role = "POINTS"
    else:
        old, obj.data = obj.data, mesh
        if old.users == 0:
            bpy.data.meshes.remove(old)
    obj.matrix_world = Matrix(matrix.tolist())
    _ensure_display(obj)
    return obj


def is_splat(obj) -> bool:
    return obj is not None and obj.type == "MESH" and all(
        a in obj.data.attributes for a, _, _ in _SCALARS)


def read_points(obj, world: bool = False) -> dict:
    """The Gaussians of a point-cloud object as a ``Gaussians.to_numpy()`` dict (float32).

    ``world=False``: object-local values (what ``write_points`` was given). ``world=True``:
    means, scales and rotations carried through the object's ``matrix_world`` (rotation and
    uniform scale; a non-uniform scale raises PointsError)."""
    if obj is None or obj.type != "MESH":
        raise PointsError(f"{getattr(obj, 'name', obj)!r} is not a mesh point cloud")
    mesh = obj.data
    missing = [a for a, _, _ in _SCALARS if a not in mesh.attributes]
    if missing:
        raise PointsError(f"object {obj.name!r} is not a splat: no attribute(s) {', '.join(missing)} "
                          "(import a PLY with Dream3DVG > Import PLY)")
    n = len(mesh.vertices)
    if n == 0:
        raise PointsError(f"splat object {obj.name!r} has no points")
    co = np.empty(n * 3, dtype=np.float32)
    mesh.vertices.foreach_get("co", co)
    d = {"means": co.reshape(n, 3), "log_scales": np.empty((n, 3), np.float32),
         "quats": np.empty((n, 4), np.float32), "opacity_logits": np.empty(n, np.float32),
         "sh_dc": np.empty((n, 3), np.float32)}
    for attr_name, key, c in _SCALARS:
        values = np.empty(n, dtype=np.float32)
        mesh.attributes[attr_name].data.foreach_get("value", values)
        if c is None:
            d[key][:] = values
        else:
            d[key][:, c] = values
    n_rest = 0
    while f"f_rest_{n_rest}" in mesh.attributes:
        n_rest += 1
    if n_rest:
        if n_rest % 3:
            raise PointsError(f"object {obj.name!r}: {n_rest} f_rest_* attributes, not a multiple of 3")
        rest = np.empty((n, n_rest), np.float32)
        for i in range(n_rest):
            vals = np.empty(n, dtype=np.float32)
            mesh.attributes[f"f_rest_{i}"].data.foreach_get("value", vals)
            rest[:, i] = vals
        d["sh_rest"] = rest.reshape(n, 3, n_rest // 3).transpose(0, 2, 1).copy()
    if world:
        d = transform_gaussians(d, np.array(obj.matrix_world, dtype=np.float64))
    return d


def transform_gaussians(d: dict, matrix: np.ndarray) -> dict:
    """Gaussians carried through a similarity ``matrix`` (4, 4): rotation, uniform scale,
    translation. SH coefficients beyond DC are left as they are (they would need rotating)."""
    from ..core.gaussians import matrix_to_quat

    m = np.asarray(matrix, dtype=np.float64)
    lin = m[:3, :3]
    scale = np.linalg.norm(lin, axis=0)
    if np.any(scale < 1e-12) or np.ptp(scale) > 1e-5 * scale.max():
        raise PointsError(f"only rotations with a uniform scale can carry Gaussians (scales {scale})")
    rot = lin / scale
    if np.linalg.det(rot) < 0:
        raise PointsError("a mirroring transform cannot carry Gaussians")
    q = matrix_to_quat(rot[None])[0]
    out = dict(d)
    out["means"] = (d["means"] @ lin.T + m[:3, 3]).astype(np.float32)
    out["log_scales"] = (d["log_scales"] + np.log(scale[0])).astype(np.float32)
    out["quats"] = _quat_multiply(q, np.asarray(d["quats"], dtype=np.float64)).astype(np.float32)
    return out


def _quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of wxyz quaternions (a (4,), b (N, 4))."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b.T
    return np.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], 1)


# -- display -----------------------------------------------------------------------------------

def _display_material():
    return stroke_material("Dream3DVG splat", (1.0, 1.0, 1.0, 1.0), 1.0, color_attribute="Col")


def _display_group():
    group = bpy.data.node_groups.get(DISPLAY_GROUP)
    if group is not None:
        return group
    group = bpy.data.node_groups.new(DISPLAY_GROUP, "GeometryNodeTree")
    group.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    group.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    nodes, links = group.nodes, group.links
    g_in, g_out = nodes.new("NodeGroupInput"), nodes.new("NodeGroupOutput")
    to_points = nodes.new("GeometryNodeMeshToPoints")
    set_mat = nodes.new("GeometryNodeSetMaterial")
    set_mat.inputs["Material"].default_value = _display_material()
    total = None
    for i in range(3):  # radius = (exp(scale_0) + exp(scale_1) + exp(scale_2)) / 3
        named = nodes.new("GeometryNodeInputNamedAttribute")
        named.data_type = "FLOAT"
        named.inputs["Name"].default_value = f"scale_{i}"
        exp = nodes.new("ShaderNodeMath")
        exp.operation = "EXPONENT"
        links.new(named.outputs["Attribute"], exp.inputs[0])
        if total is None:
            total = exp
        else:
            add = nodes.new("ShaderNodeMath")
            add.operation = "ADD"
            links.new(total.outputs[0], add.inputs[0])
            links.new(exp.outputs[0], add.inputs[1])
            total = add
    mean = nodes.new("ShaderNodeMath")
    mean.operation = "DIVIDE"
    mean.inputs[1].default_value = 3.0
    links.new(total.outputs[0], mean.inputs[0])
    links.new(g_in.outputs[0], to_points.inputs["Mesh"])
    links.new(mean.outputs[0], to_points.inputs["Radius"])
    links.new(to_points.outputs["Points"], set_mat.inputs["Geometry"])
    links.new(set_mat.outputs["Geometry"], g_out.inputs[0])
    return group


def _ensure_display(obj) -> None:
    mod = obj.modifiers.get("Splat Display")
    if mod is None:
        mod = obj.modifiers.new("Splat Display", "NODES")
    mod.node_group = _display_group()

