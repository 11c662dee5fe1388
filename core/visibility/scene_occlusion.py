"""Occlusion by every mesh of a scene, in world space: strokes hidden by OTHER objects.

* ``CasterCache`` holds one ``MeshCaster`` (an embree BVH) per distinct geometry, shared by
  every object that uses it and every result that asks: building a BVH is the expensive
  part, so it happens once per geometry and again only when that geometry's key changes.
* ``Instance`` places a caster in the world by a local -> world affine matrix. The BVH stays
  in the mesh's local space and the transform is applied per query (the segment is carried
  into local space), so an object that only moves costs no rebuild.
* ``SceneOccluder`` answers "does any instance's surface cross the segment eye -> point?".
  Each instance first culls the segments whose slab test misses its world AABB, so a query
  only pays embree for the objects that lie along its rays.
* ``FramedOccluder`` asks the same from another frame (e.g. a result's local space).
* ``CasterCache.lazy`` defers a BVH until a query first reaches its instance's box (a
  guidance deformed every frame that only its own result looks at is never built twice).
"""
from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Callable, Iterable, NamedTuple, Sequence

import numpy as np
import trimesh

from ..guidance.raycast import MeshCaster, check_mesh

__all__ = ["CasterCache", "LazyCaster", "Instance", "SceneOccluder", "FramedOccluder"]

# The world AABB is padded by this share of its diagonal before culling: embree works in
# float32 (~1e-7 of the mesh size), so a hit it reports may lie a hair outside the exact box.
_BOX_PAD = 1e-6
# Elements (boxes x points) per batch of the vectorised slab test: ~2 MB per temporary.
_BATCH_ELEMENTS = 1 << 18


class CasterCache:
    """MeshCaster per geometry key, shared by every result (one BVH per distinct geometry)."""

    def __init__(self):
        self._casters: dict = {}
        self._lock = threading.Lock()  # the trainer's worker and Blender's main thread may both ask
        self.builds = 0

    def get(self, key, build: Callable[[], tuple]) -> MeshCaster:
        """The caster of ``key``; ``build() -> (vertices (V, 3), faces (F, 3))`` in the mesh's
        local space is called only when the key is new."""
        with self._lock:  # held while building, so two askers never build one key twice
            caster = self._casters.get(key)
            if isinstance(caster, LazyCaster):
                return caster._built_locked()
            if caster is None:
                caster = self._casters[key] = self._build(*build())
            return caster

    def lazy(self, key, build: Callable[[], tuple]):
        """The caster of ``key`` as ``get`` gives it, except that a new key's BVH is built
        only when first queried (``LazyCaster``); ``build`` is called now (the arrays are
        read while they are current), the BVH later."""
        with self._lock:
            caster = self._casters.get(key)
            if caster is None:
                vertices, faces = build()
                caster = self._casters[key] = LazyCaster(self, vertices, faces)
            return caster

    def _build(self, vertices, faces) -> MeshCaster:
        return self._build_mesh(_trimesh(vertices, faces))

    def _build_mesh(self, mesh) -> MeshCaster:
        self.builds += 1
        return MeshCaster(mesh)

    def retain(self, keys: Iterable) -> None:
        """Forget every caster whose key is not in ``keys`` (geometry gone or changed)."""
        keep = set(keys)
        with self._lock:
            for key in [k for k in self._casters if k not in keep]:
                del self._casters[key]

    def clear(self) -> None:
        with self._lock:
            self._casters.clear()

    def __len__(self) -> int:
        return len(self._casters)

    def __contains__(self, key) -> bool:
        return key in self._casters


def _trimesh(vertices, faces):
    return trimesh.Trimesh(np.asarray(vertices, dtype=np.float64),
                           np.asarray(faces, dtype=np.int64), process=False)


class LazyCaster:
    """A ``MeshCaster`` to be: its mesh (checked as ``MeshCaster`` checks it, so a bad mesh
    fails where it always did) and bounds now, its BVH on the first query (counted in its
    ``CasterCache``'s builds then). Answers as the ``MeshCaster`` it becomes."""

    def __init__(self, cache: CasterCache, vertices, faces):
        self._cache = cache
        self.mesh = check_mesh(_trimesh(vertices, faces))
        self._caster = None

    def _built_locked(self) -> MeshCaster:
        if self._caster is None:
            self._caster = self._cache._build_mesh(self.mesh)
        return self._caster

    def built(self) -> MeshCaster:
        if self._caster is None:
            with self._cache._lock:
                return self._built_locked()
        return self._caster

    @property
    def is_built(self) -> bool:
        return self._caster is not None

    def occluded(self, origin, points, margin=0.0) -> np.ndarray:
        return self.built().occluded(origin, points, margin)


@dataclass(frozen=True, eq=False)  # eq=False: arrays have no truth value; identity hash
class Instance:
    """One object of the scene: ``caster`` (local space) placed by ``matrix`` local -> world."""

    name: str
    matrix: np.ndarray
    caster: MeshCaster


class _Placed(NamedTuple):
    """An instance with what every query needs precomputed."""

    instance: Instance
    to_local: np.ndarray  # (4, 4) world -> local
    lo: np.ndarray        # (3,) padded world AABB
    hi: np.ndarray


def _check_affine(matrix, what: str) -> np.ndarray:
    """``matrix`` as a (4, 4) float64 invertible affine map, else a ValueError naming ``what``."""
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape != (4, 4):
        raise ValueError(f"{what}: matrix must be (4, 4), got {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError(f"{what}: matrix has NaN or Inf entries")
    if not np.allclose(m[3], (0.0, 0.0, 0.0, 1.0)):
        raise ValueError(f"{what}: matrix is not affine (last row {m[3].tolist()})")
    # Relative test: a condition number this large leaves no usable inverse in float64.
    if np.linalg.cond(m[:3, :3]) > 1e12:
        raise ValueError(f"{what}: matrix is singular")
    return m


def _check_points(points) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {p.shape}")
    return p


def _check_eye(eye) -> np.ndarray:
    e = np.asarray(eye, dtype=np.float64).reshape(-1)
    if e.shape != (3,):
        raise ValueError(f"eye must have shape (3,), got {e.shape}")
    return e


def _check_margin(margin, n: int) -> np.ndarray:
    """``margin`` (a number or one per point) as ``(n,)`` finite float64."""
    m = np.asarray(margin, dtype=np.float64)
    if m.ndim > 1 or (m.ndim == 1 and len(m) != n) or not np.all(np.isfinite(m)):
        raise ValueError(f"margin must be a finite number or one per point ({n}), got shape {m.shape}")
    return np.broadcast_to(m, (n,))


def transform_points(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``points (..., 3)`` mapped by the affine ``matrix (4, 4)``."""
    return points @ matrix[:3, :3].T + matrix[:3, 3]


def world_box(matrix: np.ndarray, bounds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The world AABB (lo, hi) of a local box ``bounds (2, 3)``: the box of its 8 corners
    mapped (an affine map sends the box to a parallelepiped spanned by them), padded."""
    corners = np.array(np.meshgrid(*bounds.T, indexing="ij")).reshape(3, -1).T
    world = transform_points(matrix, corners)
    lo, hi = world.min(0), world.max(0)
    pad = _BOX_PAD * max(float(np.linalg.norm(hi - lo)), 1e-300)
    return lo - pad, hi + pad


def segments_meet_box(eye: np.ndarray, points: np.ndarray, lo: np.ndarray,
                      hi: np.ndarray) -> np.ndarray:
    """Bool ``(N,)``: does the segment eye -> point meet the box [lo, hi]? (slab test)

    Per axis the segment e + t d, t in [0, 1], lies between the slabs for t in an interval;
    it meets the box when the three intervals overlap within [0, 1]. An axis the segment
    runs parallel to admits all t when the eye lies between its slabs, none otherwise."""
    d = points - eye
    with np.errstate(divide="ignore", invalid="ignore"):
        t_lo, t_hi = (lo - eye) / d, (hi - eye) / d
    parallel = d == 0.0
    inside = (eye >= lo) & (eye <= hi)
    enter = np.where(parallel, np.where(inside, -np.inf, np.inf), np.minimum(t_lo, t_hi))
    leave = np.where(parallel, np.inf, np.maximum(t_lo, t_hi))  # enter = inf already excludes
    return np.maximum(enter.max(1), 0.0) <= np.minimum(leave.min(1), 1.0)


def segments_meet_boxes(eye: np.ndarray, points: np.ndarray, lo: np.ndarray,
                        hi: np.ndarray) -> np.ndarray:
    """Bool ``(B, N)``: ``segments_meet_box`` of one eye's segments against each of the
    boxes ``lo, hi (B, 3)`` at once (the same arithmetic per element, an axis at a time)."""
    d = points - eye
    enter = leave = None
    with np.errstate(divide="ignore", invalid="ignore"):  # once, not per axis: it is slow
        for k in range(3):
            dk = d[:, k]
            t_lo, t_hi = (lo[:, k] - eye[k])[:, None] / dk, (hi[:, k] - eye[k])[:, None] / dk
            parallel = dk == 0.0
            inside = ((eye[k] >= lo[:, k]) & (eye[k] <= hi[:, k]))[:, None]
            e = np.where(parallel, np.where(inside, -np.inf, np.inf), np.minimum(t_lo, t_hi))
            f = np.where(parallel, np.inf, np.maximum(t_lo, t_hi))
            enter = e if enter is None else np.maximum(enter, e)
            leave = f if leave is None else np.minimum(leave, f)
    return np.maximum(enter, 0.0) <= np.minimum(leave, 1.0)


def _clear(lo: np.ndarray, hi: np.ndarray, eye: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Bool ``(B,)``: does box b lie clear of every segment eye -> ``pts`` by far more than
    rounding? Then the slab test (whose every step rounds by ~1e-16 relative) finds that
    no segment meets it too, so leaving it out changes no verdict. Two tests: the box
    apart from the AABB of the eye and the points along some axis; or the box's bounding
    sphere apart from the cone of the segments (each lies within ``r`` of the segment from
    the eye to the centre ``c`` of the points, ``r`` their largest distance from ``c``)."""
    q_lo, q_hi = pts.min(0), pts.max(0)
    p_lo, p_hi = np.minimum(q_lo, eye), np.maximum(q_hi, eye)
    tol = 1e-9 * (1.0 + max(np.abs(p_lo).max(), np.abs(p_hi).max(),
                            np.abs(lo).max(initial=0.0), np.abs(hi).max(initial=0.0)))
    apart = ((lo > p_hi + tol) | (hi < p_lo - tol)).any(1)
    c = 0.5 * (q_lo + q_hi)
    off = pts - c
    r = float(np.sqrt(np.einsum("ij,ij->i", off, off).max()))
    axis = c - eye
    centre, radius = 0.5 * (lo + hi), 0.5 * np.sqrt(((hi - lo) ** 2).sum(1))
    t = np.clip((centre - eye) @ axis / max(float(axis @ axis), 1e-300), 0.0, 1.0)
    dist = np.sqrt(((centre - eye - t[:, None] * axis) ** 2).sum(1))
    return apart | (dist > r + radius + tol)


def _place(instance: Instance) -> _Placed:
    matrix = _check_affine(instance.matrix, f"instance {instance.name!r}")
    lo, hi = world_box(matrix, np.asarray(instance.caster.mesh.bounds, dtype=np.float64))
    return _Placed(instance, np.linalg.inv(matrix), lo, hi)


class SceneOccluder:
    """Occlusion of world segments eye -> point by a set of placed instances."""

    _cull = True  # tests switch the AABB cull off on an instance to show it changes nothing

    def __init__(self, instances: Sequence[Instance], reuse: "SceneOccluder | None" = None):
        """``reuse``: an occluder whose placements of the very same ``Instance`` objects are
        taken as they are (a scene where one object changed re-places only that one)."""
        known = {id(p.instance): p for p in reuse._placed} if reuse is not None else {}
        placed = []
        for instance in instances:
            p = known.get(id(instance))
            placed.append(p if p is not None and p.instance is instance else _place(instance))
        self._placed = tuple(placed)
        self._boxes()

    def _boxes(self) -> None:
        self._lo = np.array([p.lo for p in self._placed]).reshape(-1, 3)
        self._hi = np.array([p.hi for p in self._placed]).reshape(-1, 3)

    @classmethod
    def _of(cls, placed: Sequence[_Placed]) -> "SceneOccluder":
        out = cls.__new__(cls)
        out._placed = tuple(placed)
        out._boxes()
        return out

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.instance.name for p in self._placed)

    @property
    def instances(self) -> tuple[Instance, ...]:
        return tuple(p.instance for p in self._placed)

    def __len__(self) -> int:
        return len(self._placed)

    def without(self, names: Iterable[str]) -> "SceneOccluder":
        """The same casters and precomputations, the instances named in ``names`` left out."""
        drop = {names} if isinstance(names, str) else set(names)
        return self._of(p for p in self._placed if p.instance.name not in drop)

    def only(self, names: Iterable[str]) -> "SceneOccluder":
        """The same, keeping only the instances named in ``names``."""
        keep = {names} if isinstance(names, str) else set(names)
        return self._of(p for p in self._placed if p.instance.name in keep)

    def occluded(self, eye, points, margin=0.0) -> np.ndarray:
        """Bool ``(N,)``: does some instance's surface cross the segment from ``eye (3,)`` to
        each of ``points (N, 3)`` (world space) closer than the point's distance minus
        ``margin`` (world units; one for all or one per point)?"""
        eye, points = _check_eye(eye), _check_points(points)
        margin = _check_margin(margin, len(points))
        world_len = np.linalg.norm(points - eye, axis=1)
        hidden = np.zeros(len(points), dtype=bool)
        # A segment no longer than the margin has nothing in range to be hidden by.
        todo = np.flatnonzero(world_len - margin > 0)
        if len(todo) == 0 or not self._placed:
            return hidden
        # ``alive``: the segments of ``todo`` not hidden yet (``todo[alive]`` is what the
        # next instance is asked about, in order); ``meets``: instance -> its slab test on them
        meets = self._meets(eye, points[todo]) if self._cull else None
        alive = np.ones(len(todo), dtype=bool)
        for k, placed in enumerate(self._placed):
            if meets is not None:
                row = meets.get(k)
                if row is None:  # clear of every segment
                    continue
                ask = np.flatnonzero(alive & row)
            else:
                ask = np.flatnonzero(alive)
            if len(ask) == 0:
                if not alive.any():
                    break
                continue
            todo_here = todo[ask]
            # An affine map keeps a segment a segment and the hit's fraction along it, so
            # "hit before |p - e| - margin" is "hit before local length * (1 - margin / |p - e|)".
            local_eye = transform_points(placed.to_local, eye)
            local_pts = transform_points(placed.to_local, points[todo_here])
            ratio = (np.linalg.norm(local_pts - local_eye, axis=1)
                     / np.maximum(world_len[todo_here], 1e-300))
            hit = placed.instance.caster.occluded(local_eye, local_pts, margin[todo_here] * ratio)
            hidden[todo_here[hit]] = True
            alive[ask[hit]] = False  # a hidden point needs no other instance
        return hidden

    def _meets(self, eye, pts) -> dict:
        """Instance index -> bool per segment eye -> ``pts``: does it meet the instance's
        world box (``segments_meet_box``, batched over instances)? Instances clear of all
        the segments (``_clear``) are left out: none of them meets those."""
        near = np.flatnonzero(~_clear(self._lo, self._hi, eye, pts))
        out = {}
        step = max(1, _BATCH_ELEMENTS // max(len(pts), 1))
        for s in range(0, len(near), step):
            batch = near[s:s + step]
            out.update(zip(batch.tolist(), segments_meet_boxes(eye, pts, self._lo[batch], self._hi[batch])))
        return out

    def visible(self, points, eye) -> np.ndarray:
        return ~self.occluded(eye, points, 0.0)

    def in_frame(self, to_world) -> "FramedOccluder":
        return FramedOccluder(self, to_world)


class FramedOccluder:
    """``SceneOccluder`` queried from a frame that ``to_world (4, 4)`` maps to world.

    Eye and points are in that frame; a margin in its units is scaled to world units by the
    cube root of |det| of the linear part (exact for a uniform scale, a mean otherwise)."""

    def __init__(self, occluder: SceneOccluder, to_world):
        self.occluder = occluder
        self.to_world = _check_affine(to_world, "frame")
        self.scale = float(np.cbrt(abs(np.linalg.det(self.to_world[:3, :3]))))

    def occluded(self, eye, points, margin=0.0) -> np.ndarray:
        eye, points = _check_eye(eye), _check_points(points)
        return self.occluder.occluded(transform_points(self.to_world, eye),
                                      transform_points(self.to_world, points),
                                      _check_margin(margin, len(points)) * self.scale)

    def visible(self, points, eye) -> np.ndarray:
        return ~self.occluded(eye, points, 0.0)

    def __len__(self) -> int:
        return len(self.occluder)
