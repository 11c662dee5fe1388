"""Baking visibility: per-path keyframes over a frame range, so renders and other tools see
the view-dependent visibility without the add-on running.

``Spline.material_index`` cannot carry it: Blender accepts keyframes on it but never
evaluates them for curves (checked on 4.5: the value stays put on frame change). What does
animate in every engine is a material's node values and viewport colour. So the bake gives
each path its own material (``<object> path 007``, the path's colour, marked as a bake's)
and keyframes its opacity: the ``Opacity`` node's factor (EEVEE, Cycles) and
``diffuse_color`` alpha (Workbench), 1 where the path is visible and the hidden opacity
where it is not, with constant interpolation. Icons do the same on their fill faces. The
driver leaves baked objects alone; ``clear`` restores the two shared slots and hands the
object back to it.

The contour layer differs per frame in shape, not only in opacity, so a bake writes one
contour child per frame (named ``<object> contours 0007``, owned by its role
``BAKED_CONTOURS``, never found by name) whose ``hide_render`` and ``hide_viewport`` are
keyed to show it on its frame only: a render of the range draws each frame's own contours
in every engine. Over ``WARN_OBJECTS`` frames that many objects are made only when asked.

A result drawn as Grease Pencil (``scene.grease_pencil``) gets a keyframe per frame in its
layers instead (strokes, hidden strokes and contours of that frame): one object for any
range.

Strokes that follow a deforming guidance (``scene.deform``) are keyed too: every spline
point on every frame of the range, so the render shows the bent strokes without the add-on.

A ``Bake`` walks the frames one ``step`` at a time, only reading (and writing the Grease
Pencil keyframes); ``finish`` writes the rest at the end, so a frame costs the same however
many came before (objects and animation made during the walk would be evaluated on every
later frame). Anything failing, or a cancel, ``rollback``s all of it.
"""
from __future__ import annotations

import bpy
import numpy as np

from . import driver, driver_cache
from .bake_keys import clear_point_keys, keyframe_opacity, keyframe_points, show_on_frame_only
from .contours import BAKED_ROLE, remove_contours, write_contours
from .curves import ensure_materials_of, read_curves
from .grease_pencil import clear_frames, pencil_object
from .materials import stroke_material
from .objects import fill_object
from .store import load_art_meta

__all__ = ["Bake", "objects_made", "bake_visibility", "report_progress", "clear_bake", "path_material_name", "contour_frame_name",
           "WARN_OBJECTS"]

WARN_OBJECTS = 1000   # a longer bake with contours makes this many objects only when asked
_BAKED = "dream3dvg_baked"   # marks a material a bake made (its name may change with the result's)


def path_material_name(obj_name: str, index: int, fill: bool = False) -> str:
    return f"{obj_name} {'fill ' if fill else ''}path {index:03d}"


def contour_frame_name(obj_name: str, frame: int) -> str:
    return f"{obj_name} contours {frame:04d}"


def objects_made(obj, frames: int) -> int:
    """How many contour objects a bake of ``frames`` frames of ``obj`` makes."""
    return frames if pencil_object(obj) is None and driver.contours_enabled(obj) else 0


class Bake:
    """The bake of result ``obj`` over ``frame_start..frame_end``: ``step()`` one frame at a
    time (False when none is left), then ``finish()``; ``rollback()`` leaves the object as
    it was before (but unbaked: a bake over a bake clears the old one first). ``allow_many``:
    make more than ``WARN_OBJECTS`` contour objects."""

    def __init__(self, context, obj, frame_start: int, frame_end: int, allow_many: bool = False):
        if frame_start < 0:
            raise ValueError(f"bake start frame {frame_start} is negative: bake from frame 0 or later")
        if frame_end < frame_start:
            raise ValueError(f"frame range {frame_start}..{frame_end} is empty")
        self.scene, self.obj = context.scene, obj
        self.frames = list(range(frame_start, frame_end + 1))
        self.pencil = pencil_object(obj)
        self.layered = objects_made(obj, 1) > 0
        if objects_made(obj, len(self.frames)) > WARN_OBJECTS and not allow_many:
            raise ValueError(f"baking frames {frame_start}..{frame_end} of {obj.name!r} makes "
                             f"{len(self.frames)} contour objects (one per frame): confirm to make "
                             f"them, bake a shorter range, or turn Contours off")
        if obj.dream3dvg.baked:
            clear_bake(obj)
        self.current = self.scene.frame_current
        self.index = 0
        self.verdicts, self.points, self.layers = [], [], []
        self.made: list = []          # materials made by ``finish`` (removed by a rollback)
        driver.pause(obj)
        if self.pencil is not None:
            clear_frames(self.pencil)

    def __len__(self) -> int:
        return len(self.frames)

    def step(self) -> bool:
        """Bake the next frame; returns whether frames are left. A failure rolls back and
        names the frame."""
        frame = self.frames[self.index]
        try:
            self.scene.frame_set(frame)
            camera = driver.scene_camera(self.scene)
            if camera is None:
                raise ValueError("the scene needs a perspective camera to bake visibility")
            result, layer = driver.evaluate_with_layer(self.obj, camera)
            self.verdicts.append(result.visible)
            self.points.append(read_curves(self.obj))
            if self.pencil is not None:  # one keyframe per frame in its layers, not an object per frame
                driver.write_pencil(self.obj, camera, frame=frame, result=result)
            elif self.layered:
                self.layers.append((frame, layer))
        except ValueError as exc:
            self.rollback()
            raise ValueError(f"bake of {self.obj.name!r} failed at frame {frame}: {exc}") from None
        except BaseException:  # Ctrl-C, or a bug: nothing half written either
            self.rollback()
            raise
        self.index += 1
        return self.index < len(self.frames)

    def finish(self) -> np.ndarray:
        """Write the keys, materials and contour objects; returns the verdicts
        ``(frames, n_paths)``."""
        try:
            self.scene.frame_set(self.current)
            verdicts = self._write()
        except BaseException:
            self.rollback()
            raise
        driver.pause(self.obj, False)
        return verdicts

    def _write(self) -> np.ndarray:
        obj, s, frames = self.obj, self.obj.dream3dvg, self.frames
        verdicts, points = np.array(self.verdicts, dtype=bool), np.array(self.points)
        if not np.allclose(points, points[:1]):
            keyframe_points(obj, frames, points)
        opacity = np.where(verdicts, 1.0, float(s.hidden_opacity))
        n = verdicts.shape[1]
        colors = np.resize(np.asarray(load_art_meta(obj)["colors"], dtype=np.float64), (n, 4))
        closed = bool(obj.data.splines[0].use_cyclic_u)
        strokes = colors if not closed else np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
        self._slots(obj, [path_material_name(obj.name, i) for i in range(n)], strokes, opacity, False)
        obj.data.splines.foreach_set("material_index", np.arange(n, dtype=np.int32))
        fill = fill_object(obj)
        if fill is not None:
            # Cycles/EEVEE read the colour from the fill's Col attribute; the per-path viewport
            # colour makes Workbench show it too.
            self._slots(fill, [path_material_name(obj.name, i, True) for i in range(n)],
                        colors, opacity, True)
            per = len(fill.data.polygons) // n
            fill.data.polygons.foreach_set("material_index", np.repeat(np.arange(n, dtype=np.int32), per))
        remove_contours(obj)  # the live layer follows the driver, which leaves baked objects alone
        for frame, layer in self.layers:
            if layer is not None:
                child = write_contours(obj, **layer, role=BAKED_ROLE, name=contour_frame_name(obj.name, frame))
                show_on_frame_only(child, frame, frames[0], frames[-1])
        s.baked = True
        obj.data.update_tag()
        return verdicts

    def _slots(self, target, names, rgbas, opacity: np.ndarray, fill: bool) -> None:
        """One new material per path on ``target`` (a name taken gets Blender's suffix)."""
        mats = []
        for i, name in enumerate(names):
            mat = bpy.data.materials.new(name)
            self.made.append(mat)
            mat[_BAKED] = True
            stroke_material(mat.name, rgbas[i], 1.0, "Col" if fill else None)
            keyframe_opacity(mat, self.frames, opacity[:, i])
            mats.append(mat)
        former = [m for m in target.data.materials if m is not None]
        target.data.materials.clear()
        for mat in mats:
            target.data.materials.append(mat)
        _remove_unused(former)

    def rollback(self) -> None:
        """Undo everything this bake wrote and give the object back to the driver."""
        driver.pause(self.obj, False)
        clear_bake(self.obj)
        _remove_unused([m for m in self.made if m.name in bpy.data.materials])
        self.made.clear()
        if self.scene.frame_current != self.current:
            self.scene.frame_set(self.current)


def bake_visibility(context, obj, frame_start: int, frame_end: int, allow_many: bool = False) -> np.ndarray:
    """Bake the verdicts of frames ``frame_start..frame_end`` into keyframes on ``obj``
    (and its fill) at once, with progress (the window manager's, and a printed line when
    headless); returns the verdicts ``(frames, n_paths)``. Ctrl-C rolls back."""
    bake = Bake(context, obj, frame_start, frame_end, allow_many)
    wm = context.window_manager
    wm.progress_begin(0, len(bake))
    try:
        while bake.step():
            wm.progress_update(bake.index)
            report_progress(bake)
    finally:
        wm.progress_end()
    return bake.finish()


def report_progress(bake: Bake) -> None:
    """Print a line every tenth of the range when there is no window to show progress."""
    tenth = max(1, len(bake) // 10)
    if bpy.app.background and bake.index % tenth == 0:
        print(f"Dream3DVG: baking {bake.obj.name!r}: frame {bake.frames[bake.index - 1]} "
              f"({bake.index}/{len(bake)})", flush=True)


def clear_bake(obj) -> None:
    """Remove the baked per-path materials and give the object back to the driver."""
    remove_contours(obj, BAKED_ROLE)
    clear_point_keys(obj)
    pencil = pencil_object(obj)
    if pencil is not None:  # the driver writes its live frame again
        clear_frames(pencil)
    for target in (obj, fill_object(obj)):
        if target is None:
            continue
        baked = [m for m in target.data.materials if m is not None and m.get(_BAKED)]
        if not baked:
            continue
        target.data.materials.clear()
        _remove_unused(baked)
    obj.dream3dvg.baked = False
    ensure_materials_of(obj)
    driver_cache.curves_written(obj)


def _remove_unused(mats) -> None:
    """Delete the add-on's materials of ``mats`` that nothing uses any more (the shared
    slots are made again by name, which may have changed with the result's)."""
    for mat in mats:
        if mat.users == 0 and ("dream3dvg_rgba" in mat or _BAKED in mat):
            bpy.data.materials.remove(mat)
