"""Strokes that follow their guidance mesh as it deforms (armature, shape keys, modifiers,
edit mode) or moves: *Follow Deformation* per result.

At generation each stroke is bound to the guidance's surface as it was then
(``core.vector.surface_binding.StrokeBinding``: per sample a triangle, barycentric coordinates and
an offset in that triangle's frame), stored with the result (``binding_data``) so a saved
file keeps following. On a frame change or an edit the driver asks ``follow``: when the
evaluated guidance changed (``scene.occluders.fingerprint``) or moved, the strokes are
re-posed from it and written into the splines, where every reader (the verdicts, the
contour layer, Export SVG, Bake, a render) finds them.

The binding lives in the result's normalised space: the guidance's world vertices are
carried there by the inverse of the result's ``matrix_world``, so moving the result moves
its strokes as always, while moving or bending the guidance carries them along.
"""
from __future__ import annotations

import bpy
import numpy as np

from . import curves, driver_cache, store
from .occluders import current_arrays, fingerprint
from .points import is_splat

__all__ = ["bind", "follow", "forget", "binding_of"]

_bindings: dict[int, tuple] = {}   # session_uid -> (binding_data text, StrokeBinding)
_posed: dict[int, tuple] = {}      # session_uid -> key of the geometry posed last


def forget() -> None:
    _bindings.clear()
    _posed.clear()


_inverse: list = [None, None]     # matrix_world bytes -> its inverse, the last one asked


def _to_local(obj, world_vertices: np.ndarray) -> np.ndarray:
    m = np.array(obj.matrix_world, dtype=np.float64)
    if _inverse[0] != m.tobytes():
        _inverse[:] = [m.tobytes(), np.linalg.inv(m)]
    inv = _inverse[1]
    return world_vertices @ inv[:3, :3].T + inv[:3, 3]


def bind(obj, world_vertices: np.ndarray, faces: np.ndarray) -> None:
    """Bind result ``obj``'s current strokes to the guidance surface ``world_vertices`` /
    ``faces`` (world space, the evaluated mesh the strokes were generated on)."""
    from ..core.vector.surface_binding import StrokeBinding

    points = curves.read_curves(obj)
    closed = bool(obj.data.splines[0].use_cyclic_u)
    binding = StrokeBinding.bind(points, closed, _to_local(obj, world_vertices), faces)
    obj.dream3dvg.binding_data = store.encode_arrays(binding.to_arrays())
    _bindings[obj.session_uid] = (obj.dream3dvg.binding_data, binding)
    _posed.pop(obj.session_uid, None)


def binding_of(obj):
    """The ``StrokeBinding`` stored with ``obj`` (decoded once per text), or None."""
    from ..core.vector.surface_binding import StrokeBinding

    text = obj.dream3dvg.binding_data
    if not text:
        return None
    cached = _bindings.get(obj.session_uid)
    if cached is None or cached[0] != text:
        cached = (text, StrokeBinding.from_arrays(store.decode_arrays(text)))
        _bindings[obj.session_uid] = cached
    return cached[1]


def _guidance(obj):
    occ = obj.dream3dvg.occluder
    if occ is None or occ.type != "MESH" or is_splat(occ):
        return None
    return occ


def follow(obj, depsgraph=None) -> bool:
    """Re-pose ``obj``'s strokes from its evaluated guidance when that changed since the
    last pose (``depsgraph``: the evaluated one, None asks for it); returns whether the
    splines were written. Raises ValueError (the driver
    says it once) when the guidance's topology no longer matches the binding."""
    s = obj.dream3dvg
    occ = _guidance(obj)
    if not s.follow_deformation or occ is None or not s.binding_data:
        return False
    # asked only now: getting the evaluated depsgraph evaluates what is pending
    evaluated = occ.evaluated_get(depsgraph or bpy.context.evaluated_depsgraph_get())
    key = (fingerprint(evaluated, occ.name), np.array(evaluated.matrix_world).tobytes(),
           np.array(obj.matrix_world).tobytes(), hash(s.binding_data))
    if _posed.get(obj.session_uid) == key:
        return False
    binding = binding_of(obj)
    vertices, _ = current_arrays(evaluated, occ.name)  # as the fingerprint above read them
    if len(vertices) != binding.n_vertices:
        raise ValueError(f"guidance {occ.name!r} has {len(vertices)} vertices, the strokes were "
                         f"bound to {binding.n_vertices}: Follow Deformation paused (generate again)")
    m = np.array(evaluated.matrix_world, dtype=np.float64)
    posed = binding.pose(_to_local(obj, vertices @ m[:3, :3].T + m[:3, 3]))
    curves.write_points(obj, posed)
    driver_cache.curves_written(obj)
    _posed[obj.session_uid] = key
    return True
