"""The add-on hides a stroke's pieces where the contour layer already draws its line, as the
demo's export does (core.visibility.layer_overlap): a stroke on a sphere's silhouette from
the scene camera is hidden in the viewport and in Export SVG while the layer is on, and
shown without it; a stroke on the sphere's front stays shown."""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import bpy
import numpy as np
import pytest
import torch

from dream3dvg_testing import addon_module
from test_driver import OFFSET, occluder_sphere, scene_with_camera, transform  # noqa: F401 (a fixture)

from core.vector.paths import VectorArt


def _local_eye(scene) -> np.ndarray:
    m = transform()
    return np.linalg.inv(m[:3, :3]) @ (np.array(scene.camera.matrix_world.translation) - m[:3, 3])


def _strokes(eye: np.ndarray, radius: float) -> VectorArt:
    """An arc of the sphere's silhouette circle from ``eye`` (the tangent points of a sphere
    of ``radius``) and an arc on the front, both 7 points (2 cubics), in the result's space."""
    d = np.linalg.norm(eye)
    axis = eye / d
    u = np.cross(axis, [0.0, 0.0, 1.0])
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    t = np.linspace(-0.4, 0.4, 7)[:, None]
    rim = radius ** 2 / d * axis + radius * math.sqrt(1 - radius ** 2 / d ** 2) * (np.cos(t) * u + np.sin(t) * v)
    front = np.cos(0.3 * t) * axis + np.sin(0.3 * t) * u + 0.3 * v
    front = 1.02 * radius * front / np.linalg.norm(front, axis=1, keepdims=True)
    return VectorArt(torch.tensor(np.stack([rim, front]), dtype=torch.float32), "sketch")


@pytest.fixture
def result(addon, scene_with_camera):  # noqa: F811 (the imported fixture)
    curves = addon_module(addon, "scene.curves")
    # The rim of a sphere a little larger than the occluder (0.99 against 0.97): just outside
    # its outline, so the depth test sees it, and within the layer's 4 px of it.
    obj = curves.write_curves("result", _strokes(_local_eye(scene_with_camera), 0.99), transform())
    obj.dream3dvg.occluder = occluder_sphere()
    return obj


def _slots(obj):
    return [s.material_index for s in obj.data.splines]


def _update(addon, obj):
    driver = addon_module(addon, "scene.driver")
    driver.update_object(obj, driver.scene_camera(bpy.context.scene), force=True)


def test_a_stroke_on_the_outline_is_left_to_the_layer(addon, result, tmp_path):
    result.dream3dvg.show_contours = False
    _update(addon, result)
    assert _slots(result) == [0, 0]  # both seen: the rim stroke is not behind the sphere
    result.dream3dvg.show_contours = True
    _update(addon, result)
    assert _slots(result) == [1, 0]  # the layer draws the rim: its stroke is hidden
    result.dream3dvg.split_segments = True
    path = tmp_path / "view.svg"
    assert bpy.ops.dream3dvg.export_svg(filepath=str(path), object_name="result", scope="RESULT") == {"FINISHED"}
    pieces = [(p.get("data-path"), p.get("data-visible")) for p in ET.parse(path).getroot().iter()
              if p.tag.endswith("path") and p.get("data-path") is not None]
    assert {v for k, v in pieces if k == "0"} == {"false"} and "true" in {v for k, v in pieces if k == "1"}
