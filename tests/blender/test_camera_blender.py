"""Our Camera against Blender's own projection (bpy_extras.object_utils.world_to_camera_view)
for real camera objects: random poses, lenses, sensor sizes and fits, and aspect ratios."""
import math

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")
from bpy_extras.object_utils import world_to_camera_view  # noqa: E402
from mathutils import Euler, Matrix, Vector  # noqa: E402

from core.camera import Camera, fov_from_lens  # noqa: E402

SIZES = [(640, 480), (480, 640), (512, 512), (1920, 1080), (300, 900)]
FITS = ["AUTO", "HORIZONTAL", "VERTICAL"]


def blender_camera(rng, fit, width, height):
    scene = bpy.context.scene
    data = bpy.data.cameras.new("probe")
    data.lens = float(rng.uniform(12.0, 120.0))
    data.sensor_width = float(rng.uniform(18.0, 50.0))
    data.sensor_height = float(rng.uniform(12.0, 40.0))
    data.sensor_fit = fit
    obj = bpy.data.objects.new("probe", data)
    scene.collection.objects.link(obj)
    rot = Euler(tuple(rng.uniform(-math.pi, math.pi, 3)), "XYZ").to_matrix().to_4x4()
    obj.matrix_world = Matrix.Translation(Vector(tuple(rng.normal(0.0, 3.0, 3)))) @ rot
    scene.render.resolution_x, scene.render.resolution_y = width, height
    scene.render.resolution_percentage = 100
    scene.render.pixel_aspect_x = scene.render.pixel_aspect_y = 1.0
    bpy.context.view_layer.update()
    return scene, obj


@pytest.mark.parametrize("fit", FITS)
def test_projection_matches_world_to_camera_view(fit):
    rng = np.random.default_rng(FITS.index(fit))
    for width, height in SIZES:
        for _ in range(3):
            scene, obj = blender_camera(rng, fit, width, height)
            d = obj.data
            cam = Camera(np.array(obj.matrix_world),
                         fov_from_lens(d.lens, d.sensor_width, d.sensor_height, d.sensor_fit, width, height),
                         width, height)
            # points in front of the camera, spread over (and beyond) the view
            local = np.column_stack([rng.uniform(-1, 1, (50, 2)) * 0.8, -rng.uniform(0.5, 20.0, 50)])
            local[:, :2] *= -local[:, 2:3]
            world = np.array([tuple(obj.matrix_world @ Vector(tuple(p))) for p in local])
            xy, depth = cam.project(world)
            ref = np.array([tuple(world_to_camera_view(scene, obj, Vector(tuple(p)))) for p in world])
            ref_xy = np.column_stack([ref[:, 0] * width, (1.0 - ref[:, 1]) * height])
            tol = 1e-4 * max(width, height)
            assert np.abs(xy - ref_xy).max() < tol, (fit, width, height)
            assert np.allclose(depth, ref[:, 2], rtol=1e-5, atol=1e-6)
            bpy.data.objects.remove(obj)
            bpy.data.cameras.remove(d)
