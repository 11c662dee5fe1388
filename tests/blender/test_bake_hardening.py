"""Bake hardening (issue 22 items 2, 3, 4, 6, 10, 17): a failed or cancelled bake leaves
nothing behind and names the frame; bake owns its objects and materials by role and mark,
never by name; a new generation clears a bake; long ranges ask first and show progress.

Oracles: what Blender holds afterwards, read back (objects by role and parent, materials
and their users, F-curves, splines of a user's own object), against what it held before.
"""
from __future__ import annotations

from types import SimpleNamespace

import bpy
import numpy as np
import pytest

from dream3dvg_testing import addon_module
from test_contours_blender import EYES, child, mods, result, scene  # noqa: F401 (fixtures)
from test_driver import OFFSET, place_camera, sphere_strokes, transform


@pytest.fixture
def bake(addon):
    return addon_module(addon, "scene.bake")


def orbit(scene, frames=(1, 4)):
    """The camera keyed from one eye to another over ``frames``."""
    for frame, eye in zip(frames, (EYES[0], [2.0, 6.0, 1.5])):
        place_camera(scene.camera, OFFSET + np.array(eye))
        scene.camera.keyframe_insert("location", frame=frame)
        scene.camera.keyframe_insert("rotation_euler", frame=frame)


def state(result):
    """What a bake may change, read back from Blender."""
    return {"children": sorted((c.name, c.dream3dvg.role) for c in result.children),
            "materials": sorted((m.name, m.users) for m in bpy.data.materials),
            "slots": [m.name for m in result.data.materials],
            "keys": result.data.animation_data is not None,
            "baked": result.dream3dvg.baked,
            "objects": sorted(o.name for o in bpy.data.objects),
            "frame": bpy.context.scene.frame_current}


def baked_children(result):
    return [c for c in result.children if c.dream3dvg.role == "BAKED_CONTOURS"]


def test_a_bake_failing_mid_range_rolls_back_and_names_the_frame(bake, mods, scene, result):
    orbit(scene)
    ortho = bpy.data.objects.new("Ortho", bpy.data.cameras.new("Ortho"))
    ortho.data.type = "ORTHO"
    scene.collection.objects.link(ortho)
    scene.timeline_markers.new("start", frame=1).camera = scene.camera
    scene.timeline_markers.new("switch", frame=4).camera = ortho
    before = state(result)
    with pytest.raises(ValueError, match="'result' failed at frame 4: .*perspective camera"):
        bake.bake_visibility(bpy.context, result, 1, 6)
    assert state(result) == before
    scene.frame_set(2)  # the driver has the result back: its live layer follows the camera
    assert child(mods, result) is not None and not baked_children(result)


def test_ctrl_c_and_cancel_keep_nothing(bake, mods, scene, result, monkeypatch):
    orbit(scene)
    before = state(result)
    calls = []
    evaluate = bake.driver.evaluate_with_layer

    def interrupted(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return evaluate(*args, **kwargs)

    monkeypatch.setattr(bake.driver, "evaluate_with_layer", interrupted)
    with pytest.raises(KeyboardInterrupt):
        bake.bake_visibility(bpy.context, result, 1, 4)
    assert state(result) == before
    monkeypatch.undo()
    walk = bake.Bake(bpy.context, result, 1, 4)  # what the modal operator's Esc does
    walk.step()
    walk.step()
    walk.rollback()
    assert state(result) == before


def test_bake_owns_its_objects_by_role_never_by_name(bake, mods, scene, result):
    orbit(scene)
    theirs = bpy.data.curves.new("theirs", "CURVE")
    theirs.splines.new("POLY").points.add(3)
    user_curve = bpy.data.objects.new("result contours 0002", theirs)
    user_mesh = bpy.data.objects.new("result contours 0003", bpy.data.meshes.new("m"))
    for o in (user_curve, user_mesh):
        scene.collection.objects.link(o)
    points = [tuple(p.co) for p in theirs.splines[0].points]
    bake.bake_visibility(bpy.context, result, 1, 4)
    assert len(baked_children(result)) == 4
    for o in (user_curve, user_mesh):
        assert o.parent is None and o.animation_data is None and o.dream3dvg.role == "NONE"
    assert [tuple(p.co) for p in theirs.splines[0].points] == points and len(theirs.splines) == 1
    bake.clear_bake(result)
    assert not baked_children(result)
    assert user_curve.name in bpy.data.objects and user_mesh.name in bpy.data.objects


def test_a_users_material_named_like_a_baked_one_is_left_alone(bake, scene, result):
    theirs = bpy.data.materials.new("result path 000")
    theirs.use_fake_user = True
    bake.bake_visibility(bpy.context, result, 1, 2)
    assert theirs.name == "result path 000" and theirs.get("dream3dvg_baked") is None
    assert result.data.materials[0] != theirs
    bake.clear_bake(result)
    assert "result path 000" in bpy.data.materials


def test_clear_bake_after_renaming_leaves_no_orphans(bake, scene, result):
    orbit(scene)
    orphans = {m.name for m in bpy.data.materials if m.users == 0}
    bake.bake_visibility(bpy.context, result, 1, 4)
    result.name = "renamed"
    bake.clear_bake(result)
    assert {m.name for m in bpy.data.materials if m.users == 0} == orphans
    assert not [m for m in bpy.data.materials if m.get("dream3dvg_baked")]


def test_a_new_generation_clears_the_bake(addon, mods, bake, scene, result):
    generate = addon_module(addon, "operators.generate")
    bake.bake_visibility(bpy.context, result, 1, 3)
    job = SimpleNamespace(result_name="result", matrix=transform(), options={},
                          scene=lambda: bpy.context.scene)
    generate.write_live(job, sphere_strokes(24, seed=3))
    assert not result.dream3dvg.baked and not baked_children(result)
    assert [m.name for m in result.data.materials] == ["result visible", "result hidden"]
    place_camera(scene.camera, OFFSET + np.array(EYES[1]))
    bpy.context.view_layer.update()  # the driver is back: a live layer for the new camera
    assert child(mods, result) is not None


def test_negative_start_frame_is_refused(bake, scene, result):
    with pytest.raises(RuntimeError, match="start frame -7 is negative"):
        bpy.ops.dream3dvg.bake_visibility(object_name="result", frame_start=-7, frame_end=3)
    assert not result.dream3dvg.baked
    scene.frame_start, scene.frame_end = 2, 3  # unset: the scene's range
    assert bpy.ops.dream3dvg.bake_visibility(object_name="result") == {"FINISHED"}
    assert sorted(c.name for c in baked_children(result)) == ["result contours 0002", "result contours 0003"]


def test_thousands_of_objects_are_asked_for_and_progress_is_printed(bake, scene, result, capsys):
    n = bake.WARN_OBJECTS + 1
    with pytest.raises(ValueError, match=f"makes {n} contour objects"):
        bake.bake_visibility(bpy.context, result, 1, n)
    assert not result.dream3dvg.baked and not baked_children(result)
    result.dream3dvg.show_contours = False  # no objects made: no question
    assert bake.objects_made(result, n) == 0
    result.dream3dvg.show_contours = True
    capsys.readouterr()
    bake.bake_visibility(bpy.context, result, 1, 20)
    lines = [ln for ln in capsys.readouterr().out.splitlines() if "baking 'result'" in ln]
    assert len(lines) == 9 and lines[-1].endswith("(18/20)")
