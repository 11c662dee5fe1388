"""What hides a result's strokes besides its own guidance: the other meshes of the scene.

The evaluated depsgraph's mesh instances (modifiers applied, collection instances
included) become one ``core.scene_occlusion.SceneOccluder`` shared by every result: one BVH
per distinct geometry (``CasterCache``, keyed by the evaluated mesh's content), a transform
per instance. A camera move reuses it as it is; a moved object changes only its matrix; a
BVH is rebuilt only when its geometry changed (a depsgraph geometry update, or on a frame
change an object whose evaluation may animate: modifiers, shape keys).

What occludes (``Object.dream3dvg.occluders`` per result, ``scene.result_settings``):
- SCENE: every mesh shown in renders, plus the guidance meshes of the scene's results even
  when hidden from render (a sketch stands for its object, so it hides what is behind it);
- COLLECTION: the same, limited to the objects of ``occluder_collection`` (and instances
  made by them);
- GUIDANCE: only the result's own guidance (the behaviour of a result alone).

Result curves, their children (fills, contour layers, split copies) and splat point clouds
never occlude; a result's own guidance is left out of its scene set, since its own
occluder (in ``scene.driver``) already judges it with the guidance's tolerances.
"""
from __future__ import annotations

import hashlib

import bpy
import numpy as np

from .objects import CHILD_ROLES, is_result
from .points import is_splat

__all__ = ["scene_occluder", "blocker_for", "fingerprint", "local_arrays", "mark_geometry", "mark_frame",
           "clear", "stats"]

_casters = None   # core.scene_occlusion.CasterCache, made on first use (the add-on registers without torch)
_fingerprints: dict[str, tuple] = {}   # object name -> geometry key of its evaluated mesh
_dirty: set[str] = set()               # objects whose geometry must be fingerprinted again
_scene: dict = {"key": None, "occluder": None}
stats = {"scene_builds": 0}


def _cache():
    global _casters
    if _casters is None:
        from ..core.scene_occlusion import CasterCache

        _casters = CasterCache()
    return _casters


def clear() -> None:
    if _casters is not None:
        _casters.clear()
    _fingerprints.clear()
    _dirty.clear()
    _scene.update(key=None, occluder=None)


def mark_geometry(depsgraph) -> None:
    """Depsgraph geometry updates of meshes (edits, edit mode, modifiers): fingerprint again."""
    for u in depsgraph.updates:
        if not u.is_updated_geometry:
            continue
        original = u.id.original
        if isinstance(original, bpy.types.Object):
            _dirty.add(original.name)
        elif isinstance(original, bpy.types.Mesh):
            _dirty.update(o.name for o in bpy.data.objects if o.data is original)


def _may_animate(obj) -> bool:
    """Does ``obj``'s evaluated geometry change with the frame (modifiers, shape keys)?"""
    return bool(obj.modifiers) or getattr(obj.data, "shape_keys", None) is not None


def mark_frame(scene) -> None:
    """A frame change: objects whose evaluation may animate get fingerprinted again."""
    _dirty.update(o.name for o in scene.objects if o.type == "MESH" and _may_animate(o))


def _raw_arrays(evaluated) -> tuple[np.ndarray, np.ndarray]:
    """The evaluated mesh of ``evaluated`` in its own space, flat: float32 vertex
    coordinates and int32 triangle corners (n-gons as Blender triangulates them)."""
    mesh = evaluated.data
    co = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
    mesh.vertices.foreach_get("co", co)
    tris = np.empty(len(mesh.loop_triangles) * 3, dtype=np.int32)
    mesh.loop_triangles.foreach_get("vertices", tris)
    return co, tris


def local_arrays(evaluated) -> tuple[np.ndarray, np.ndarray]:
    """The evaluated mesh in its own space: vertices (V, 3) float64, triangles (F, 3) int64."""
    co, tris = _raw_arrays(evaluated)
    return co.reshape(-1, 3).astype(np.float64), tris.reshape(-1, 3).astype(np.int64)


def fingerprint(evaluated, name: str) -> tuple:
    """The geometry key of an evaluated mesh object (object ``name``): its vertex positions'
    digest and counts, recomputed only when ``name`` was marked or is new."""
    if name in _fingerprints and name not in _dirty:
        return _fingerprints[name]
    co, tris = _raw_arrays(evaluated)
    digest = hashlib.blake2b(co.tobytes(), digest_size=16)
    digest.update(tris.tobytes())
    key = (name, len(co) // 3, len(tris) // 3, digest.hexdigest())
    _fingerprints[name] = key
    _dirty.discard(name)
    return key


def _occludes(original) -> bool:
    """May this (original) object occlude at all: a mesh with faces that is not part of a
    result and not a splat point cloud."""
    s = getattr(original, "dream3dvg", None)
    return original.type == "MESH" and not (s is not None and s.role in CHILD_ROLES) \
        and not is_splat(original)


def _guidances(scene) -> set[str]:
    return {o.dream3dvg.occluder.name for o in scene.objects
            if is_result(o) and o.dream3dvg.occluder is not None}


def _shown(owner, guidances) -> bool:
    return owner.name in guidances or not (owner.hide_render or owner.hide_get())


def scene_occluder(scene, depsgraph=None):
    """The scene's occluder for the evaluated ``depsgraph`` (built anew only when an
    instance, a matrix or a geometry changed). Instances are named by the object a user
    sees: the object itself, or the instancer for a collection instance."""
    from ..core.scene_occlusion import Instance, SceneOccluder

    casters = _cache()
    depsgraph = depsgraph or bpy.context.evaluated_depsgraph_get()
    guidances = _guidances(scene)
    rows, live = [], set()
    for inst in depsgraph.object_instances:
        evaluated = inst.object
        original = evaluated.original
        if evaluated.type != "MESH" or not _occludes(original):
            continue
        owner = inst.parent.original if inst.is_instance and inst.parent is not None else original
        if not _shown(owner, guidances) or len(evaluated.data.polygons) == 0:
            continue
        key = fingerprint(evaluated, original.name)
        live.add(key)
        caster = casters.get(key, lambda e=evaluated: local_arrays(e))  # built once per key
        rows.append((owner.name, key, np.array(inst.matrix_world, dtype=np.float64), caster))
    state = tuple((n, k, m.tobytes()) for n, k, m, _ in rows)
    if state != _scene["key"]:
        casters.retain(live)
        _scene["occluder"] = SceneOccluder([Instance(n, m, c) for n, _, m, c in rows])
        _scene["key"] = state
        stats["scene_builds"] += 1
    return _scene["occluder"]


def blocker_for(obj, occluder):
    """What hides result ``obj``'s strokes besides its own guidance, in its local space (a
    ``FramedOccluder``), or None for Guidance Only or when nothing else is there."""
    s = obj.dream3dvg
    mode = s.occluders
    if mode == "GUIDANCE" or occluder is None:
        return None
    own = {o.name for o in (s.occluder, s.points_object) if o is not None}
    chosen = occluder.without(own)
    if mode == "COLLECTION":
        members = {o.name for o in s.occluder_collection.all_objects} if s.occluder_collection else set()
        chosen = chosen.without(set(chosen.names) - members)
    if len(chosen) == 0:
        return None
    return chosen.in_frame(np.array(obj.matrix_world, dtype=np.float64))
