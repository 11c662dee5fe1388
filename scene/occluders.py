"""What hides a result's strokes besides its own guidance: the other meshes of the scene.

The evaluated depsgraph's mesh instances (modifiers applied, collection instances
included) become one ``core.visibility.scene_occlusion.SceneOccluder`` shared by every result: one BVH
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
from .read import mesh_flat

__all__ = ["scene_occluder", "blocker_for", "fingerprint", "local_arrays", "current_arrays",
           "mark_geometry", "mark_frame", "note_updates", "clear", "stats"]

_casters = None   # core.visibility.scene_occlusion.CasterCache, made on first use (the add-on registers without torch)
# object name -> (geometry key of its evaluated mesh, the flat arrays the key was made of)
_fingerprints: dict[str, tuple] = {}
_dirty: set[str] = set()               # objects whose geometry must be fingerprinted again
# key: the state the occluder was gathered from; instances: (name, key, matrix) -> Instance
# (unchanged ones keep their placement); depsgraph, scene: pointers of the last gathering;
# clean: every depsgraph update since then moved only the scene camera
_scene: dict = {"key": None, "occluder": None, "instances": {}, "depsgraph": None,
                "scene": None, "clean": False}
_blockers: dict[int, tuple] = {}       # result session_uid -> (what it was made of, blocker)
_checked: dict = {}                    # geometry key -> can it be ray cast (``_castable``)
stats = {"scene_builds": 0, "scene_gathers": 0}


def _cache():
    global _casters
    if _casters is None:
        from ..core.visibility.scene_occlusion import CasterCache

        _casters = CasterCache()
    return _casters


def clear() -> None:
    if _casters is not None:
        _casters.clear()
    _fingerprints.clear()
    _dirty.clear()
    _blockers.clear()
    _checked.clear()
    _scene.update(key=None, occluder=None, instances={}, depsgraph=None, scene=None, clean=False)


def _plain_curves(ids) -> bool:
    """Are ``ids`` all curve data used only by curve objects that instance nothing (no
    modifier, no instancing)? Their geometry then cannot move a mesh: our own writes of
    result curves and contour layers come back as such updates."""
    if not all(isinstance(i, bpy.types.Curve) for i in ids):
        return False
    if not ids:
        return True
    users = {i.as_pointer() for i in ids}
    return all(o.type == "CURVE" and not o.modifiers and o.instance_type == "NONE"
               for o in bpy.data.objects if o.data is not None and o.data.as_pointer() in users)


def note_updates(scene, depsgraph) -> bool:
    """A depsgraph update (every one, our own writes included): returns whether it moved
    only ``scene``'s camera (its object or data; besides, only plain curve data may have
    changed, ``_plain_curves``). Any other change, a Scene update included, comes with its
    own ID; these cannot change what occludes."""
    camera = scene.camera
    ids = [u.id.original for u in depsgraph.updates]
    only = camera is not None and any(i == camera for i in ids) and \
        _plain_curves([i for i in ids if not (i == camera or i == camera.data)])
    if not only:
        _scene["clean"] = False
    return only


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


def mark_frame(scene, depsgraph=None) -> None:
    """A frame change: objects whose evaluation may animate get fingerprinted again; with
    the frame's ``depsgraph``, only those it evaluated again (its updates: an object it did
    not update keeps the evaluated mesh it had, so its fingerprint stands)."""
    _scene["clean"] = False
    if depsgraph is None:
        _dirty.update(o.name for o in scene.objects if o.type == "MESH" and _may_animate(o))
        return
    for u in depsgraph.updates:
        original = u.id.original
        if isinstance(original, bpy.types.Object):
            if original.type == "MESH" and (u.is_updated_geometry or _may_animate(original)):
                _dirty.add(original.name)
        elif isinstance(original, bpy.types.Mesh):
            _dirty.update(o.name for o in bpy.data.objects if o.data is original)


def _raw_arrays(evaluated) -> tuple[np.ndarray, np.ndarray]:
    """The evaluated mesh of ``evaluated`` in its own space, flat: float32 vertex
    coordinates and int32 triangle corners (n-gons as Blender triangulates them)."""
    return mesh_flat(evaluated.data)


def local_arrays(evaluated) -> tuple[np.ndarray, np.ndarray]:
    """The evaluated mesh in its own space: vertices (V, 3) float64, triangles (F, 3) int64."""
    co, tris = _raw_arrays(evaluated)
    return co.reshape(-1, 3).astype(np.float64), tris.reshape(-1, 3).astype(np.int64)


def fingerprint(evaluated, name: str) -> tuple:
    """The geometry key of an evaluated mesh object (object ``name``): its vertex positions'
    digest and counts, recomputed only when ``name`` was marked or is new."""
    if name in _fingerprints and name not in _dirty:
        return _fingerprints[name][0]
    co, tris = _raw_arrays(evaluated)
    digest = hashlib.blake2b(co.tobytes(), digest_size=16)
    digest.update(tris.tobytes())
    key = (name, len(co) // 3, len(tris) // 3, digest.hexdigest())
    _fingerprints[name] = (key, co, tris)
    _dirty.discard(name)
    return key


def current_arrays(evaluated, name: str) -> tuple[np.ndarray, np.ndarray]:
    """``local_arrays(evaluated)`` as its fingerprint (``fingerprint(evaluated, name)``,
    made anew when stale) read them: the mesh is read from Blender once per change."""
    fingerprint(evaluated, name)
    _, co, tris = _fingerprints[name]
    return co.reshape(-1, 3).astype(np.float64), tris.reshape(-1, 3).astype(np.int64)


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


def _castable(key, evaluated, name: str) -> bool:
    """Can the geometry ``key`` of mesh ``name`` hide anything (``check_mesh``: finite, a
    face with area)? One that cannot is left out of the scene, named once; judged once per
    geometry."""
    ok = _checked.get(key)
    if ok is None:
        import trimesh

        from ..core.guidance.raycast import check_mesh

        try:
            check_mesh(trimesh.Trimesh(*current_arrays(evaluated, name), process=False))
            ok = True
        except ValueError as exc:
            ok = False
            print(f"Dream3DVG: mesh {name!r} hides nothing (left out of the occluders): {exc}")
        if len(_checked) > 4096:
            _checked.clear()
        _checked[key] = ok
    return ok


def scene_occluder(scene, depsgraph=None, camera_moved: bool = False):
    """The scene's occluder for the evaluated ``depsgraph`` (built anew only when an
    instance, a matrix or a geometry changed). Instances are named by the object a user
    sees: the object itself, or the instancer for a collection instance.

    ``camera_moved``: the depsgraph handler's word that this update moved only the camera
    (``note_updates``): when every update since the last gathering at this depsgraph did,
    the occluder gathered then is still this one, and the instances are not walked again.
    The BVH of a geometry that replaces an object's earlier one (a deformed or edited mesh)
    is built when a query first needs it (``CasterCache.lazy``), one seen first at once."""
    from ..core.visibility.scene_occlusion import Instance, SceneOccluder

    casters = _cache()
    depsgraph = depsgraph or bpy.context.evaluated_depsgraph_get()
    where = (depsgraph.as_pointer(), scene.as_pointer())
    if camera_moved and _scene["clean"] and _scene["occluder"] is not None \
            and (_scene["depsgraph"], _scene["scene"]) == where:
        return _scene["occluder"]
    stats["scene_gathers"] += 1
    guidances = _guidances(scene)
    rows, live = [], set()
    # objects gathered last time: a new geometry of theirs (deformed, edited) has its BVH
    # built when a query first needs it; the geometry of an object new here is built now
    seen = {k[0] for _, k, _ in _scene["key"] or ()}
    for inst in depsgraph.object_instances:
        evaluated = inst.object
        original = evaluated.original
        if evaluated.type != "MESH" or not _occludes(original):
            continue
        owner = inst.parent.original if inst.is_instance and inst.parent is not None else original
        if not _shown(owner, guidances) or len(evaluated.data.polygons) == 0:
            continue
        name = original.name
        key = fingerprint(evaluated, name)
        if not _castable(key, evaluated, name):
            continue
        live.add(key)
        # one caster per key
        build = casters.lazy if name in seen else casters.get
        caster = build(key, lambda e=evaluated, n=name: current_arrays(e, n))
        rows.append((owner.name, key, np.array(inst.matrix_world, dtype=np.float64), caster))
    state = tuple((n, k, m.tobytes()) for n, k, m, _ in rows)
    if state != _scene["key"]:
        casters.retain(live)
        known, instances, made = _scene["instances"], [], {}
        for (n, k, m, c), row in zip(rows, state):
            instance = known.get(row)
            if instance is None or instance.caster is not c:
                instance = Instance(n, m, c)
            made[row] = instance
            instances.append(instance)
        _scene["occluder"] = SceneOccluder(instances, reuse=_scene["occluder"])
        _scene["key"], _scene["instances"] = state, made
        _blockers.clear()
        stats["scene_builds"] += 1
    _scene.update(depsgraph=where[0], scene=where[1], clean=True)
    return _scene["occluder"]


def blocker_for(obj, occluder):
    """What hides result ``obj``'s strokes besides its own guidance, in its local space (a
    ``FramedOccluder``), or None for Guidance Only or when nothing else is there."""
    s = obj.dream3dvg
    mode = s.occluders
    if mode == "GUIDANCE" or occluder is None:
        return None
    own = frozenset(o.name for o in (s.occluder, s.points_object) if o is not None)
    members = None
    if mode == "COLLECTION":
        members = frozenset(o.name for o in s.occluder_collection.all_objects) \
            if s.occluder_collection else frozenset()
    matrix = np.array(obj.matrix_world, dtype=np.float64)
    made_of = (mode, own, members, matrix.tobytes())
    cached = _blockers.get(obj.session_uid)
    if cached is not None and cached[0] is occluder and cached[1] == made_of:
        return cached[2]
    chosen = occluder.without(own)
    if members is not None:
        chosen = chosen.without(set(chosen.names) - members)
    blocker = None if len(chosen) == 0 else chosen.in_frame(matrix)
    _blockers[obj.session_uid] = (occluder, made_of, blocker)
    return blocker
