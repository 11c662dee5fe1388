"""A capture's ground drawn as its horizon in Blender: one more polyline of the result's
``Contours`` child, rewritten by the driver as the camera moves, and a ``<g id="horizon">``
in Export SVG. Oracles: the closed form of a camera without roll (the horizon row f
tan(pitch) above the principal point) and Blender's own projection of the child's points."""
from __future__ import annotations

import math

import bpy
import numpy as np

from test_contours_blender import child, mods, projected_points, result, scene  # noqa: F401 (fixtures)
from test_driver import OFFSET, SCALE, place_camera

from dream3dvg_testing import addon_module


def _horizon_rows(contours_obj, pieces: int) -> np.ndarray:
    """The image rows of the child's last ``pieces`` splines (the horizon's, drawn last)."""
    got = projected_points(contours_obj)[-pieces:]
    assert pieces and all(len(p) == 2 for p in got)
    return np.concatenate(got)[:, 1]


def _expected_row(eye) -> float:
    scene = bpy.context.scene
    cam = scene.camera.data
    width, height = scene.render.resolution_x, scene.render.resolution_y
    focal = cam.lens / cam.sensor_width * max(width, height)  # sensor fit AUTO
    pitch = math.atan2(eye[2], math.hypot(eye[0], eye[1]))     # looking down at OFFSET
    return 0.5 * height - focal * math.tan(pitch)


def test_the_contour_layer_draws_the_horizon_and_follows_the_camera(addon, mods, scene, result):
    driver = mods["driver"]
    bpy.context.view_layer.update()
    plain = len(child(mods, result).data.splines)
    ground = -1.0 / SCALE  # in the result's space (its z is the world's, scaled): 1 below OFFSET
    result.dream3dvg.horizon_plane = (0.0, 0.0, ground, 0.0, 0.0, 1.0)
    driver.settings_changed(result)
    assert len(child(mods, result).data.splines) > plain
    rows = []
    for eye in ([6.0, 0.5, 1.0], [6.0, 0.5, 1.3]):
        place_camera(scene.camera, OFFSET + np.array(eye))
        bpy.context.view_layer.update()
        got = _horizon_rows(child(mods, result), len(driver.horizon_paths(result, driver.scene_camera(scene))))
        assert np.abs(got - _expected_row(eye)).max() < 0.05
        rows.append(got.mean())
    assert rows[0] - rows[1] > 15.0  # pitched further down: the horizon moved up the frame
    export = addon_module(addon, "operators.export")
    svg = export.svg_for(result, driver.scene_camera(scene))
    assert 'id="horizon"' in svg and 'class="horizon"' in svg
    result.dream3dvg.horizon_plane = (0.0,) * 6  # no plane (a result of before): no horizon
    assert 'id="horizon"' not in export.svg_for(result, driver.scene_camera(scene))
