"""The view-dependent driver: which strokes the current camera sees, kept up to date.

When the scene camera moves (``depsgraph_update_post``: its matrix, lens or the render size
changed) or the frame changes (``frame_change_post``), every result object with the driver
on gets ``core.visibility`` verdicts for that camera and its per-spline (and per fill face)
material slots set: 0 visible, 1 hidden. Objects with ``follow_viewport`` take the 3D
viewport's view instead, read by a timer at most every ``VIEWPORT_INTERVAL_S``.

Per object the camera-independent work is cached (``VisibilityEvaluator``: the curve
samples and the field's point features; the occluder's embree BVH, shared by key); the cache
is dropped when the curve data changes (a depsgraph geometry update that is not our own
material write) or a visibility setting changes. A camera change then costs the view part
of the field, one ray per sample and a foreach_set, written only when a verdict changed.

Frames: curves live in the object's normalised space (``scene.curves``), so a world camera
is carried into it by the inverse of the object's ``matrix_world``; the occluder (the
guidance mesh, or a proxy of the Gaussians) is carried into the same space, and cached by
its evaluated geometry's content (``scene.occluders.fingerprint``), so a bent or edited
guidance is never judged by a stale BVH.

The scene: what else hides a result (its ``occluders`` setting: every other visible mesh,
a collection, or none) is ``scene.occluders``' shared ``SceneOccluder``, handed to the
verdicts and the contour extractor as a ``blocker`` in the result's space; its rebuild
count is part of the view key, so an object moving in front re-evaluates. Strokes bound to
a deforming guidance are re-posed first (``scene.deform``).

Contours: results with ``show_contours`` and a mesh occluder also get the visible contours
of that mesh for the same camera (``core.visibility.contours``, its ``ContourExtractor`` cached per
occluder like the BVH, sharing it) written into their ``Contours`` child
(``scene.contours``) in the same pass, under the same view key: no camera change, no write.
With ``show_intersections`` the layer also draws where the guidance cuts the other meshes
that hide it (``scene.intersections``), in every place the contours go.
A result converted to Grease Pencil has its drawing (``scene.grease_pencil``) rewritten in
that pass too, from the same verdicts (``write_pencil``).

Re-entrancy: our own writes tag the curve for an update, which calls the handler again; the
cached view key makes that call a no-op, and ``_self_written`` keeps it from reading the
curve back. Handlers are ``@persistent`` and re-attach after a file load.
"""
from __future__ import annotations

import math
import time

import bpy
import numpy as np
from bpy.app.handlers import persistent

from ..core.vector.bezier import bezier_arrays
from . import contours, curves, deform, driver_cache, grease_pencil, intersections, occluders, points, store
from .objects import attach_child, child, is_result, remove_curve_child
from .read import camera_from_object

__all__ = ["evaluate", "evaluate_with_layer", "scene_blocker", "write_pencil", "pause", "contour_paths", "horizon_paths", "contour_problem", "contour_layer", "contour_frame", "world_inverse", "contour_camera", "contours_enabled", "update_object", "update_scene", "object_camera", "scene_camera",
           "viewport_camera", "results", "settings_changed", "clear_cache",
           "split_object", "VIEWPORT_INTERVAL_S", "stats"]

VIEWPORT_INTERVAL_S = 0.1

_occluders: dict[tuple, object] = {}
_self_written: set[int] = set()
_paused: set[int] = set()  # session_uids the handlers skip for now (``paused``)
_busy = False
_warned: set[str] = set()  # messages already printed
_extractors: dict[tuple, object] = {}  # occluder key -> ContourExtractor
stats = {"updates": 0, "writes": 0, "last_ms": 0.0, "contour_writes": 0, "contour_ms": 0.0}


def clear_cache() -> None:
    driver_cache.clear()
    occluders.clear()
    deform.forget()
    _occluders.clear()
    _extractors.clear()
    intersections.clear()
    _inverses.clear()
    _frames.clear()
    _self_written.clear()


def settings_changed(obj) -> None:
    """A visibility setting of ``obj`` changed: rebuild and, when on, update now."""
    entry = driver_cache.entries.get(obj.session_uid)
    if entry is not None:
        entry.evaluator_key = entry.view_key = entry.split_key = None
    s = obj.dream3dvg
    if not s.split_segments or not s.driver_enabled:
        _remove_split(obj)
    if not (s.show_contours and s.driver_enabled) and not s.baked:
        contours.remove_contours(obj)
    scene = bpy.context.scene
    # A result being made has its settings before its splines: nothing to judge yet.
    if is_result(obj) and len(obj.data.splines) and s.driver_enabled and not s.baked and scene is not None:
        camera = _driving_camera(scene)
        if camera is not None and not s.follow_viewport:
            try:
                update_object(obj, camera)
            except ValueError as exc:
                _failed(obj, exc)


# -- cameras ----------------------------------------------------------------------------------

def scene_camera(scene):
    """The scene camera as a ``core.camera.Camera`` at the render size, or None."""
    cam = scene.camera
    if cam is None or cam.type != "CAMERA" or cam.data.type != "PERSP":
        return None
    return camera_from_object(cam, scene)


def viewport_camera(region, region_3d):
    """The view of a 3D viewport region as a Camera (perspective views only, else None):
    c2w = the inverse view matrix, fov from the projection matrix along the larger side."""
    from ..core.camera import Camera

    if region is None or region_3d is None or not region_3d.is_perspective:
        return None
    w, h = int(region.width), int(region.height)
    if w < 1 or h < 1:
        return None
    proj = np.array(region_3d.window_matrix, dtype=np.float64)
    focal = proj[0, 0] if w >= h else proj[1, 1]      # 1 / tan(half fov) along the larger side
    c2w = np.array(region_3d.view_matrix.inverted(), dtype=np.float64)
    return Camera(c2w, 2.0 * math.atan(1.0 / focal), w, h)


def world_inverse(obj) -> np.ndarray:
    """The inverse of ``obj.matrix_world`` (read only); a ValueError naming ``obj`` when it
    has none (scaled to zero along some axis)."""
    m = np.array([tuple(row) for row in obj.matrix_world], dtype=np.float64)  # 3x faster than from the Matrix
    inv = _inverses.get(m.tobytes())
    if inv is not None:  # only invertible matrices are kept
        return inv
    size = np.abs(m[:3, :3]).max() if np.all(np.isfinite(m)) else 0.0
    if not abs(np.linalg.det(m[:3, :3])) > 1e-12 * size ** 3:
        raise ValueError(f"{obj.name!r} is scaled to zero (or its matrix is not finite): "
                         f"give it a non-zero scale on every axis")
    return _inverse(m)


_object_cameras: dict[tuple, object] = {}  # (camera, matrix_world) -> the camera in the result's space


def object_camera(camera, obj):
    """``camera`` (world) carried into the normalised space of result ``obj`` (the driver
    asks several times per result and camera: made once per pair)."""
    from ..core.camera import Camera

    inv = world_inverse(obj)
    key = (camera.c2w.tobytes(), camera.fov, camera.width, camera.height, inv.tobytes())
    out = _object_cameras.get(key)
    if out is None:
        if len(_object_cameras) > 64:
            _object_cameras.clear()
        out = _object_cameras[key] = Camera(inv @ camera.c2w, camera.fov, camera.width, camera.height)
    return out


def contour_frame(obj) -> np.ndarray:
    """Where the contour layer of ``obj`` is drawn, as a matrix ``B`` in the result's space.

    The layer needs a rigid camera (its rays, depths and pixel sizes are lengths), which the
    result's own space gives only when ``matrix_world`` scales uniformly: then ``B`` is the
    identity. A non-uniform scale (or shear) would bend the camera, so the layer is drawn in
    the nearest similarity instead (the rotation of the polar decomposition, the mean scale,
    the same origin): ``matrix_world @ B``. Read only; computed once per distinct matrix
    (the driver asks several times per result and camera)."""
    m = np.array(obj.matrix_world, dtype=np.float64)
    key = m.tobytes()
    frame = _frames.get(key)
    if frame is None:
        if len(_frames) > 512:
            _frames.clear()
        frame = _frames[key] = _similar_frame(obj, m)
    return frame


def _similar_frame(obj, m: np.ndarray) -> np.ndarray:
    linear = m[:3, :3]
    u, sigma, vt = np.linalg.svd(linear)
    scale = float(np.cbrt(np.prod(sigma)))
    if np.allclose(sigma, scale, rtol=1e-6, atol=0.0):
        return _IDENTITY
    similar = np.eye(4)
    similar[:3, :3] = scale * (u @ vt)
    similar[:3, 3] = m[:3, 3]
    frame = world_inverse(obj) @ similar
    frame.setflags(write=False)
    return frame


_IDENTITY = np.eye(4)
_IDENTITY.setflags(write=False)
_frames: dict[bytes, np.ndarray] = {}  # matrix_world bytes -> contour_frame (read only)


def contour_camera(camera, obj):
    """``camera`` (world) in the contour layer's space of ``obj`` (``contour_frame``) with
    unit axes, so that depths and pixel sizes are lengths there, as core.visibility.contours expects."""
    from ..core.camera import Camera

    c2w = _inverse(contour_frame(obj)) @ object_camera(camera, obj).c2w
    c2w[:3, :3] /= np.linalg.norm(c2w[:3, :3], axis=0)
    return Camera(c2w, camera.fov, camera.width, camera.height)


# -- occluders ----------------------------------------------------------------------------------

def _occluder_object(obj):
    s = obj.dream3dvg
    for candidate in (s.occluder, s.points_object):
        if candidate is not None and candidate.type == "MESH" and candidate.name in bpy.data.objects:
            return candidate
    return None


_inverses: dict[bytes, np.ndarray] = {}  # matrix bytes -> its inverse (read only)


def _inverse(matrix) -> np.ndarray:
    """``np.linalg.inv`` of a (4, 4) matrix, computed once per distinct matrix (do not
    write into the result)."""
    m = np.array(matrix, dtype=np.float64)
    key = m.tobytes()
    inv = _inverses.get(key)
    if inv is None:
        if len(_inverses) > 512:
            _inverses.clear()
        inv = _inverses[key] = np.linalg.inv(m)
    return inv


# trimesh's cached topology of a mesh: a function of its faces alone
_TOPOLOGY = ("edges_unique", "edges_unique_idx", "edges_unique_inverse")


def _share_topology(old, mesh) -> None:
    """Give ``mesh`` the topology ``old`` already computed when their faces are the same
    (a deformed guidance: only the vertices moved), so the contour extractor built on it
    finds its edges ready instead of sorting them again."""
    if old is None or old.faces.shape != mesh.faces.shape or not np.array_equal(old.faces, mesh.faces):
        return
    for name in _TOPOLOGY:
        value = old._cache[name]
        if value is None:
            return
        mesh._cache[name] = value


def _mesh_arrays(occ, depsgraph):
    """``read.mesh_arrays(occ, depsgraph)`` (world vertices, faces; the same errors) from
    the arrays the guidance's current fingerprint was read from."""
    from .read import MeshError

    evaluated = occ.evaluated_get(depsgraph)
    vertices, faces = occluders.current_arrays(evaluated, occ.name)
    if len(faces) == 0:
        raise MeshError(f"mesh {occ.name!r} has no faces to draw")
    m = np.array(evaluated.matrix_world, dtype=np.float64)
    vertices = vertices @ m[:3, :3].T + m[:3, 3]
    if not np.all(np.isfinite(vertices)):
        raise MeshError(f"mesh {occ.name!r} has NaN or Inf vertex coordinates")
    return vertices, faces


_pass: dict | None = None  # while update_scene runs: result -> its (key, occluder) of this pass


def _occluder(obj, depsgraph):
    """(key, RayOccluder or None) for ``obj``: its guidance mesh or Gaussians proxy, in the
    object's normalised space, cached by what it was built from (and, during one
    ``update_scene`` pass, in which nothing changes, looked up once per result)."""
    if _pass is not None and obj.session_uid in _pass:
        return _pass[obj.session_uid]
    found = _find_occluder(obj, depsgraph)
    if _pass is not None:
        _pass[obj.session_uid] = found
    return found


def _find_occluder(obj, depsgraph):
    from .read import MeshError

    occ = _occluder_object(obj)
    if occ is None:
        return None, None
    relative = world_inverse(obj) @ np.array(occ.matrix_world, dtype=np.float64)
    splat = points.is_splat(occ)
    depsgraph = depsgraph or bpy.context.evaluated_depsgraph_get()
    # The evaluated geometry's content, not the names and counts: a bent or edited mesh
    # must never be judged by a stale BVH.
    shape = (len(occ.data.vertices),) if splat else occluders.fingerprint(occ.evaluated_get(depsgraph), occ.name)
    key = (occ.name, occ.data.name, shape, splat, np.round(relative, 9).tobytes())
    if key not in _occluders:
        from ..core.guidance.raycast import MeshCaster
        from ..core.visibility import RayOccluder

        previous = None
        for old in [k for k in _occluders if k[0] == occ.name]:
            if not old[3]:
                previous = _occluders[old].mesh
            del _occluders[old]
        if splat:
            gaussians = points.transform_gaussians(points.read_points(occ), relative)
            _occluders[key] = RayOccluder.from_gaussians(gaussians)
        else:
            import trimesh

            vertices, faces = _mesh_arrays(occ, depsgraph)
            inv = world_inverse(obj)
            local = vertices @ inv[:3, :3].T + inv[:3, 3]
            mesh = trimesh.Trimesh(local, faces, process=False)
            _share_topology(previous, mesh)
            try:
                _occluders[key] = RayOccluder(MeshCaster(mesh))
            except ValueError as exc:  # e.g. every face degenerate: name the mesh
                raise MeshError(f"occluder {occ.name!r} of {obj.name!r}: {exc}") from None
    return key, _occluders[key]


def _extractor(obj, depsgraph=None):
    """The ``ContourExtractor`` of ``obj``'s occluder (a mesh: ``contours_enabled``; None
    without one), built on the occluder's own BVH and cached by the occluder's key."""
    key, occluder = _occluder(obj, depsgraph)
    if occluder is None:
        return None
    frame = contour_frame(obj)
    key = (*key, frame.tobytes())
    if key not in _extractors:
        from ..core.visibility.contours import layer_extractor

        for old in [k for k in _extractors if k[0] == key[0]]:
            del _extractors[old]
        mesh = occluder.caster
        if frame is not _IDENTITY:  # the occluder carried into the layer's own space
            import trimesh

            local, inv = occluder.caster.mesh, _inverse(frame)
            vertices = np.asarray(local.vertices) @ inv[:3, :3].T + inv[:3, 3]
            mesh = trimesh.Trimesh(vertices, local.faces, process=False)
            _share_topology(local, mesh)
        _extractors[key] = layer_extractor(mesh)
    return _extractors[key]


def _layer_blocker(obj, blocker):
    """``blocker`` (in the result's space) queried from the contour layer's space."""
    frame = contour_frame(obj)
    if blocker is None or frame is _IDENTITY:
        return blocker
    return blocker.occluder.in_frame(blocker.to_world @ frame)


def contours_enabled(obj) -> bool:
    """Does result ``obj`` draw a contour layer (the toggle on and a mesh occluder)?"""
    occ = _occluder_object(obj)
    return bool(obj.dream3dvg.show_contours) and occ is not None and not points.is_splat(occ)


def contour_problem(obj) -> str | None:
    """Why result ``obj``, its Contours on, draws no contour layer (no mesh occluder: deleted,
    or a splat), or None."""
    if not obj.dream3dvg.show_contours or contours_enabled(obj):
        return None
    occ = _occluder_object(obj)
    why = f"its occluder {occ.name!r} is a splat" if occ is not None else "it has no occluder mesh (deleted?)"
    return f"{obj.name!r} draws no contour layer: {why}; the layer needs a mesh as its Occluder"


def contour_paths(obj, camera, depsgraph=None, polylines: bool = False, blocker=False):
    """The visible contours of result ``obj``'s occluder seen by the world ``camera``
    (``core.visibility.contours``), cut where the rest of the scene hides them (``blocker``: False
    asks ``scene_blocker``): pixel cubics ``(m, 4, 2)`` per path (the SVG's), or with
    ``polylines`` the ``[(points (n, 2), closed)]`` they are fitted to (the scene's layer);
    None when ``obj`` has no layer."""
    if not contours_enabled(obj):
        return None
    extractor = _extractor(obj, depsgraph)
    if extractor is None:
        return None
    if blocker is False:
        blocker = scene_blocker(obj, depsgraph)
    lines = _layer_lines(obj, extractor, depsgraph, blocker)
    return _single_threaded(lambda c: lines(c) if polylines else extractor.fit(lines(c)), contour_camera(camera, obj))


def _layer_lines(obj, extractor, depsgraph, blocker, with_depth: bool = False):
    """``camera -> [(points, closed)]``: what the contour layer of ``obj`` draws for a camera of
    its layer's space, as pixel polylines: the ``extractor``'s contours and, with
    *Intersections*, where the guidance cuts the rest of the scene (``scene.intersections``),
    both cut by ``blocker`` (the scene in the result's space); ``with_depth`` as in
    ``ContourExtractor.polylines``."""
    key, occluder = _occluder(obj, depsgraph)
    crossings = intersections.curves(obj, key, occluder.caster, blocker, contour_frame(obj))
    blocker = _layer_blocker(obj, blocker)
    return lambda c: (extractor.polylines(c, blocker, with_depth=with_depth)
                      + intersections.layer_lines(extractor, crossings, c, blocker, with_depth=with_depth))


def _near_depth(obj) -> float:
    """Depth of the contour plane in ``obj``'s space: just past the scene camera's near clip."""
    cam = bpy.context.scene.camera if bpy.context.scene is not None else None
    clip = cam.data.clip_start if cam is not None and cam.type == "CAMERA" else 0.1
    scale = abs(np.linalg.det(np.array(obj.matrix_world, dtype=np.float64)[:3, :3])) ** (1.0 / 3.0)
    return contours.NEAR_FACTOR * clip / scale


def horizon_paths(obj, camera, depsgraph=None, blocker=False) -> list | None:
    """The visible pieces ``(2, 2)`` of result ``obj``'s horizon (``core.visibility.horizon``:
    the ground plane its capture left out) seen by the world ``camera``, in the contour
    layer's pixels, cut where its occluder or the rest of the scene (``blocker`` as in
    ``contour_paths``) hides them; None without a plane or with Contours off."""
    from ..core.visibility.contours import LAYER_MIN_PX
    from ..core.visibility.horizon import horizon_pieces, sight_hidden

    s = obj.dream3dvg
    plane = np.array(s.horizon_plane, dtype=np.float64).reshape(2, 3)
    if not (s.show_contours and plane[1].any()):  # a zero normal: no plane kept (older results too)
        return None
    if blocker is False:
        blocker = scene_blocker(obj, depsgraph)
    _, occluder = _occluder(obj, depsgraph)
    frame = contour_frame(obj)  # the layer's space -> the result's, where the occluders are
    inv = _inverse(frame)

    def occluded(eye, points):
        eye, points = frame[:3, :3] @ eye + frame[:3, 3], points @ frame[:3, :3].T + frame[:3, 3]
        hidden = np.zeros(len(points), dtype=bool)
        for test in (None if occluder is None else occluder.caster, blocker):
            if test is not None:
                hidden |= test.occluded(eye, points)
        return hidden
    local = contour_camera(camera, obj)
    point, normal = inv[:3, :3] @ plane[0] + inv[:3, 3], frame[:3, :3].T @ plane[1]
    return horizon_pieces(local, point, normal, sight_hidden(local, occluded), min_length_px=LAYER_MIN_PX)


def contour_layer(obj, camera, depsgraph=None, blocker=False) -> dict | None:
    """What ``contours.write_contours`` needs to draw the contours of the world ``camera``
    into a contour child of ``obj`` (plain data: a bake keeps one per frame), or None when
    ``obj`` has no layer. ``blocker`` as in ``contour_paths``. A horizon
    (``horizon_paths``) is one more open polyline of the layer, kept current with it."""
    paths = contour_paths(obj, camera, depsgraph, polylines=True, blocker=blocker)
    horizon = horizon_paths(obj, camera, depsgraph, blocker)
    if paths is None and horizon is None:
        return None
    s = obj.dream3dvg
    polylines = (paths or []) + [(piece, False) for piece in horizon or []]
    return dict(polylines=polylines, camera=contour_camera(camera, obj), depth=_near_depth(obj),
                width_px=s.contour_width, rgb=tuple(s.contour_color), frame=contour_frame(obj))


def _write_contours(obj, layer, started: float) -> bool:
    """Rewrite the live contour child of ``obj`` with ``layer`` (``contour_layer``, begun at
    ``started``), or remove it when None."""
    if layer is None:
        return contours.remove_contours(obj) > 0
    contours.write_contours(obj, **layer)
    stats["contour_writes"] += 1
    stats["contour_ms"] = 1e3 * (time.perf_counter() - started)
    return True


def _off_the_layer(obj, evaluator, camera, result, layer):
    """``result`` with the stroke samples on ``layer``'s lines hidden (``core.visibility.
    layer_overlap``): where the contour layer draws a fold's outline, the stroke on that
    fold does not draw it twice. Icons and results without a layer keep theirs."""
    from ..core.visibility.layer_overlap import off_the_lines

    if layer is None or result.closed:
        return result
    return off_the_lines(evaluator.samples, object_camera(camera, obj), result, layer["polylines"])


def _nothing_occludes(camera):
    """A depth map with no coverage: with no occluder only the field decides."""
    return np.zeros((2, 2)), np.zeros((2, 2))


# -- evaluation -------------------------------------------------------------------------------------

def _evaluator(obj, depsgraph=None):
    from ..core.visibility import ImportanceField, VisibilityEvaluator

    entry = driver_cache.entry(obj)
    if entry.dirty or entry.points is None:
        control = curves.read_curves(obj)
        if entry.points is None or not np.array_equal(control, entry.points):
            entry.points = control
            entry.evaluator = None
        entry.dirty = False
    s = obj.dream3dvg
    occ_key, occluder = _occluder(obj, depsgraph)
    key = (s.tau_alpha, s.samples, occ_key, hash(s.field_data))
    if entry.evaluator is None or entry.evaluator_key != key:
        art = curves.read_art(obj)
        stored = store.load_field(obj)
        field = ImportanceField.from_dict(stored).eval() if stored is not None else None
        source = {"occluder": occluder} if occluder is not None else \
            {"depth_fn": _nothing_occludes, "rule": "plain"}
        # on one torch thread, as the verdicts (small matrices; see _single_threaded)
        entry.evaluator = _single_threaded(
            lambda _: VisibilityEvaluator(art, field, tau_alpha=s.tau_alpha, a=s.vote_a,
                                          k=s.samples, **source), None)
        entry.evaluator_key = key
        entry.view_key = entry.split_key = None
    return entry.evaluator


def _single_threaded(evaluator, camera):
    """Run ``evaluator(camera)`` with torch on one thread: its matrices are small (k * n rows),
    and on the main thread intra-op threads only fight the generation worker (and each other
    on a busy machine: measured 6x slower with 2 threads under load, bench/driver.py)."""
    import torch

    threads = torch.get_num_threads()
    if threads == 1:
        return evaluator(camera)
    torch.set_num_threads(1)
    try:
        return evaluator(camera)
    finally:
        torch.set_num_threads(threads)


def _verdicts(obj, evaluator, camera, blocker):
    """The evaluator's verdicts for the object-space ``camera`` (``blocker``: the rest of
    the scene, or None); an icon with opaque fills draws every loop (its far-to-near order
    hides what lies behind, as in training)."""
    result = _single_threaded(lambda c: evaluator(c, blocker), camera)
    return result.all_drawn() if result.closed and obj.dream3dvg.opaque_fills else result


def scene_blocker(obj, depsgraph=None, occluder=None):
    """What hides result ``obj`` besides its guidance (``scene.occluders.blocker_for``) in
    its normalised space, or None; ``occluder``: the scene's, when already at hand."""
    if obj.dream3dvg.occluders == "GUIDANCE":
        return None
    if occluder is None:
        occluder = occluders.scene_occluder(bpy.context.scene, depsgraph)
    return occluders.blocker_for(obj, occluder)


def _follow(obj, depsgraph) -> None:
    """Re-pose ``obj``'s strokes on its deformed guidance (``scene.deform``) when it changed."""
    if deform.follow(obj, depsgraph):
        _self_written.add(obj.session_uid)


def evaluate(obj, camera, depsgraph=None):
    """``core.visibility`` verdicts (a ``VisibilityResult``) of result ``obj`` seen by the
    world ``camera``, with the rest of the scene hiding what it covers and the stroke pieces
    on its contour layer hidden (``_off_the_layer``): exactly what the driver writes and the
    exporters use. The strokes follow their deformed guidance and the splines are read
    again first (edits made since the last depsgraph update count)."""
    return evaluate_with_layer(obj, camera, depsgraph)[0]


def evaluate_with_layer(obj, camera, depsgraph=None):
    """``(evaluate(...), contour_layer(...))`` of one view, the layer found once."""
    _follow(obj, depsgraph)
    driver_cache.entry(obj).dirty = True
    evaluator, blocker = _evaluator(obj, depsgraph), scene_blocker(obj, depsgraph)
    result = _verdicts(obj, evaluator, object_camera(camera, obj), blocker)
    layer = contour_layer(obj, camera, depsgraph, blocker)
    return _off_the_layer(obj, evaluator, camera, result, layer), layer


def _view_key(obj, camera) -> tuple:
    return (camera.c2w.tobytes(), camera.fov, camera.width, camera.height,
            np.array(obj.matrix_world, dtype=np.float64).tobytes(), occluders.stats["scene_builds"])


def update_object(obj, camera, depsgraph=None, force: bool = False, occluder=None) -> bool:
    """Set the material slots of ``obj`` for the world ``camera`` (splitting per segment when
    asked; ``occluder``: the scene's, when already at hand). Does nothing when neither the
    camera, the object nor the scene changed since the last call. Returns whether any slot
    was written."""
    global _busy
    entry = driver_cache.entry(obj)
    _follow(obj, depsgraph)
    evaluator = _evaluator(obj, depsgraph)
    blocker = scene_blocker(obj, depsgraph, occluder)
    key = _view_key(obj, camera)
    if not force and key == entry.view_key:
        return False
    result = _verdicts(obj, evaluator, object_camera(camera, obj), blocker)
    started = time.perf_counter()
    layer = contour_layer(obj, camera, depsgraph, blocker)
    result = _off_the_layer(obj, evaluator, camera, result, layer)
    if (problem := contour_problem(obj)) is not None:
        _say_once(problem)
    _busy = True
    try:
        curves.ensure_materials_of(obj)
        wrote_curve = curves.set_path_visibility(obj, result.visible)
        wrote_split = obj.dream3dvg.split_segments and not result.closed and _write_split(obj, entry, result)
        wrote_contours = _write_contours(obj, layer, started)
        if grease_pencil.pencil_object(obj) is not None:
            write_pencil(obj, camera, depsgraph, result=result, blocker=blocker)
    finally:
        _busy = False
    entry.view_key = key
    if wrote_curve:  # its geometry update comes back to the handler: not a user edit
        _self_written.add(obj.session_uid)
    if wrote_curve or wrote_split or wrote_contours:
        stats["writes"] += 1
    return bool(wrote_curve or wrote_split or wrote_contours)


def write_pencil(obj, camera, depsgraph=None, frame: int | None = None, result=None,
                 blocker=False) -> None:
    """Draw result ``obj`` seen by the world ``camera`` into its Grease Pencil child
    (``scene.grease_pencil``): the pieces Export SVG draws, and its contour layer. ``frame``:
    a bake's keyframe; None: the live drawing, one keyframe at the scene's start frame.
    ``result``: the verdicts when already at hand; ``blocker`` as in ``contour_paths``."""
    from ..core.vector.pencil import piece_polylines

    pencil = grease_pencil.pencil_object(obj)
    if pencil is None:
        return
    if contour_frame(obj) is not _IDENTITY:  # its strokes sit on the result's own axes
        raise ValueError(f"{obj.name!r} is scaled non-uniformly: its Grease Pencil drawing needs "
                         "a uniform scale (apply the scale, or scale it the same on every axis)")
    scene = bpy.context.scene
    if result is None:
        result = evaluate(obj, camera, depsgraph)
    s = obj.dream3dvg
    art = curves.read_art(obj)
    local = contour_camera(camera, obj)  # unit axes: depths in the result's units, as radii are
    lines = piece_polylines(art, local, result.sample_visible if s.split_segments else result.visible,
                            grease_pencil.TOLERANCE_PX)
    if frame is None:
        frame = scene.frame_start
        grease_pencil.clear_frames(pencil, keep=frame)
    contour_lines = None
    if contours_enabled(obj) and (extractor := _extractor(obj, depsgraph)) is not None:
        if blocker is False:
            blocker = scene_blocker(obj, depsgraph)
        contour_lines = _single_threaded(_layer_lines(obj, extractor, depsgraph, blocker, with_depth=True), local)
    grease_pencil.write_frame(pencil, obj, lines, local, art.stroke_width, contour_lines,
                              s.contour_width, s.contour_color, s.hidden_opacity, art.colors.numpy(), frame)


def pause(obj, on: bool = True) -> None:
    """Leave ``obj`` alone from now on (``on``), or no longer: a bake walking the frames
    writes it itself."""
    (_paused.add if on else _paused.discard)(obj.session_uid)


def results(scene, viewport: bool | None = False):
    """The result objects of ``scene`` the driver updates (``viewport``: only those that
    follow the viewport, False: only those that follow the camera, None: both)."""
    out = []
    for obj in scene.objects:
        if not is_result(obj):
            continue
        s = obj.dream3dvg
        if s.driver_enabled and not s.baked and obj.session_uid not in _paused and \
                (viewport is None or s.follow_viewport == viewport):
            out.append(obj)
    return out


def update_scene(scene, depsgraph=None, force: bool = False, camera_moved: bool = False) -> int:
    """Update every camera-driven result of ``scene``; returns how many wrote.
    ``camera_moved``: the depsgraph handler saw only the camera move (the scene's occluder
    stands as it is, ``occluders.scene_occluder``)."""
    objs = results(scene)
    if not objs:
        return 0
    camera = _driving_camera(scene)
    if camera is None:
        return 0
    global _pass
    t0 = time.perf_counter()
    wrote = 0
    occluder = occluders.scene_occluder(scene, depsgraph, camera_moved)
    _pass = {}
    try:
        for obj in objs:
            try:
                wrote += update_object(obj, camera, depsgraph, force, occluder)
            except ValueError as exc:  # a damaged or hand-edited result: say so once, keep going
                _failed(obj, exc)
    finally:
        _pass = None
    stats["updates"] += 1
    stats["last_ms"] = 1e3 * (time.perf_counter() - t0)
    return wrote


def _driving_camera(scene):
    """``scene_camera(scene)`` for a handler: a camera it cannot use (scaled to zero) is
    named once and judged by no one, never an exception out of the handler."""
    try:
        return scene_camera(scene)
    except ValueError as exc:
        _say_once(f"camera {scene.camera.name!r} is not used: {exc}")
        return None


def _failed(obj, exc) -> None:
    """``obj`` could not be judged: say so once, and draw no outline of an earlier view."""
    _say_once(f"visibility of {obj.name!r} not updated: {exc}")
    entry = driver_cache.entries.get(obj.session_uid)
    if entry is not None:
        entry.view_key = None
    contours.remove_contours(obj)


def _say_once(message: str) -> None:
    if message not in _warned:
        _warned.add(message)
        print(f"Dream3DVG: {message}")


# -- per-segment split -----------------------------------------------------------------------------

def split_object(obj):
    """The per-segment split copy of result ``obj``, or None."""
    return child(obj, "SPLIT")


def _write_split(obj, entry: driver_cache.Entry, result) -> bool:
    from ..core.vector.paths import sub_path

    intervals = result.intervals()
    key = tuple(tuple(p) for p in intervals)
    if key == entry.split_key:
        return False
    pieces, verdicts = [], []
    for i, path in enumerate(intervals):
        for u0, u1, shown in path:
            pieces.append(sub_path(entry.points[i], u0, u1))
            verdicts.append(shown)
    copy = split_object(obj)
    if copy is None:
        cu = bpy.data.curves.new(f"{obj.name} split", "CURVE")
        cu.dimensions = "3D"
        copy = attach_child(obj, f"{obj.name} split", cu, "SPLIT")
    cu = copy.data
    for attr in ("bevel_depth", "bevel_resolution", "use_fill_caps"):
        setattr(cu, attr, getattr(obj.data, attr))
    if [m for m in cu.materials] != [m for m in obj.data.materials]:
        cu.materials.clear()
        for m in obj.data.materials:
            cu.materials.append(m)
    shapes = [len(p) for p in pieces]
    if [3 * (len(s.bezier_points) - 1) + 1 for s in cu.splines] != shapes:
        cu.splines.clear()
        for count in shapes:
            spline = cu.splines.new("BEZIER")
            spline.bezier_points.add((count - 1) // 3)
            for p in spline.bezier_points:
                p.handle_left_type = p.handle_right_type = "FREE"
    for spline, piece in zip(cu.splines, pieces):
        co, left, right = (a[0].astype(np.float32) for a in bezier_arrays(piece[None], False))
        spline.bezier_points.foreach_set("co", co.ravel())
        spline.bezier_points.foreach_set("handle_left", left.ravel())
        spline.bezier_points.foreach_set("handle_right", right.ravel())
    cu.splines.foreach_set("material_index", np.where(verdicts, 0, 1).astype(np.int32))
    cu.update_tag()
    copy.matrix_parent_inverse.identity()
    copy.matrix_basis.identity()
    obj.hide_render = True          # the split copy renders; the source stays editable
    obj.display_type = "WIRE"
    entry.split_key = key
    return True


def _remove_split(obj) -> None:
    copy = split_object(obj)
    if copy is None:
        return
    remove_curve_child(copy)
    obj.hide_render = False
    obj.display_type = "TEXTURED"
    entry = driver_cache.entries.get(obj.session_uid)
    if entry is not None:
        entry.split_key = None


# -- handlers ---------------------------------------------------------------------------------------

def _mark_edits(depsgraph) -> None:
    """Curves edited by someone else than the driver: read them again next time."""
    changed = {u.id.original for u in depsgraph.updates
               if isinstance(u.id, bpy.types.Curve) and u.is_updated_geometry}
    if not changed:
        return
    for obj in bpy.data.objects:
        if obj.data in changed and is_result(obj):
            entry = driver_cache.entries.get(obj.session_uid)
            if entry is None:
                continue
            if obj.session_uid in _self_written:
                _self_written.discard(obj.session_uid)
            else:
                entry.dirty = True
                entry.view_key = None


@persistent
def _on_depsgraph_update(scene, depsgraph) -> None:
    camera_moved = occluders.note_updates(scene, depsgraph)  # every update, ours too
    if _busy:
        return
    _mark_edits(depsgraph)
    occluders.mark_geometry(depsgraph)
    update_scene(scene, depsgraph, camera_moved=camera_moved)


@persistent
def _on_frame_change(scene, depsgraph=None) -> None:
    occluders.mark_frame(scene, depsgraph)  # every frame: its updates say what to read again
    if _busy:
        return
    update_scene(scene, depsgraph)


@persistent
def _on_load_post(*_args) -> None:
    clear_cache()
    _start_viewport_timer()


@persistent
def _on_undo(*_args) -> None:
    """Undo swaps the data under our cache: start afresh (the next update re-reads)."""
    clear_cache()


def _viewport_tick():
    """Follow the first perspective 3D viewport for objects that ask to."""
    wm = getattr(bpy.context, "window_manager", None)
    scene = bpy.context.scene
    if wm is None or scene is None:
        return VIEWPORT_INTERVAL_S
    objs = results(scene, viewport=True)
    if not objs:
        return 5 * VIEWPORT_INTERVAL_S
    for window in wm.windows:
        for area in window.screen.areas:
            if area.type != "VIEW_3D":
                continue
            region = next((r for r in area.regions if r.type == "WINDOW"), None)
            r3d = area.spaces.active.region_3d
            if r3d.view_perspective == "CAMERA":
                camera = _driving_camera(scene)
            else:
                camera = viewport_camera(region, r3d)
            if camera is None:
                continue
            for obj in objs:
                try:
                    update_object(obj, camera)
                except ValueError as exc:
                    _failed(obj, exc)
            return VIEWPORT_INTERVAL_S
    return VIEWPORT_INTERVAL_S


def _start_viewport_timer() -> None:
    if not bpy.app.background and not bpy.app.timers.is_registered(_viewport_tick):
        bpy.app.timers.register(_viewport_tick, first_interval=VIEWPORT_INTERVAL_S, persistent=True)


_HANDLERS = ((bpy.app.handlers.depsgraph_update_post, _on_depsgraph_update),
             (bpy.app.handlers.frame_change_post, _on_frame_change),
             (bpy.app.handlers.load_post, _on_load_post),
             (bpy.app.handlers.undo_post, _on_undo),
             (bpy.app.handlers.redo_post, _on_undo))

CLASSES = ()


def register() -> None:
    for handlers, fn in _HANDLERS:
        if fn not in handlers:
            handlers.append(fn)
    _start_viewport_timer()


def unregister() -> None:
    for handlers, fn in _HANDLERS:
        while fn in handlers:
            handlers.remove(fn)
    if bpy.app.timers.is_registered(_viewport_tick):
        bpy.app.timers.unregister(_viewport_tick)
    clear_cache()
