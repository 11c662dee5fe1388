"""Results as Grease Pencil: Convert, the live drawing, Bake into keyframes, and Blender's own
Grease Pencil SVG exporter against our Export SVG of the same frame.

Oracles: ``wm.grease_pencil_export_svg`` in camera view (Blender's projection and its own
SVG writer), resvg rendering both SVGs to pixels, the driver's verdicts, and renders of
a Build modifier.
"""
from __future__ import annotations

import re

import bpy
import numpy as np
import pytest
from scipy import ndimage

from dream3dvg_testing import addon_module
from test_driver import OFFSET, SCALE, place_camera, sphere_strokes, transform

EYE = OFFSET + np.array([5.0, -3.0, 1.5])


@pytest.fixture
def mods(addon):
    return {name: addon_module(addon, f"scene.{name}") for name in ("curves", "driver", "grease_pencil")} | \
        {"export": addon_module(addon, "operators.export")}


@pytest.fixture
def result(mods):
    scene = bpy.context.scene
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 240, 160, 100
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    scene.collection.objects.link(cam)
    scene.camera = cam
    place_camera(cam, EYE)
    bpy.ops.mesh.primitive_monkey_add(size=2.0 * SCALE * 0.9, location=tuple(OFFSET))
    monkey = bpy.context.active_object
    obj = mods["curves"].write_curves("result", sphere_strokes(30, length=0.6, segments=2), transform())
    obj.dream3dvg.occluder = monkey
    bpy.context.view_layer.update()
    return obj


def strokes(pencil, layer="Strokes", frame=None):
    layer = pencil.data.layers[layer]
    frames = list(layer.frames) if frame is None else [f for f in layer.frames if f.frame_number == frame]
    return [np.array([tuple(p.position) for p in s.points]) for s in frames[0].drawing.strokes] if frames else []


def camera_view():
    """Put the 3D viewport in camera view: Blender's exporter then projects by the camera."""
    area = next(a for a in bpy.context.screen.areas if a.type == "VIEW_3D")
    space = area.spaces.active
    space.camera = bpy.context.scene.camera
    space.region_3d.view_perspective = "CAMERA"


def ink(svg_text: str, width: int, height: int) -> np.ndarray:
    import io

    import resvg_py
    from PIL import Image

    png = bytes(resvg_py.svg_to_bytes(svg_string=svg_text, width=width, height=height))
    rgba = np.asarray(Image.open(io.BytesIO(png)).convert("RGBA"), dtype=np.float64) / 255.0
    return rgba[..., 3] > 0.25


def test_convert_draws_the_svgs_pieces_in_three_layers(mods, result):
    assert bpy.ops.dream3dvg.convert_grease_pencil(object_name="result") == {"FINISHED"}
    pencil = mods["grease_pencil"].pencil_object(result)
    assert pencil is not None and pencil.type == "GREASEPENCIL"
    assert [layer.name for layer in pencil.data.layers] == ["Strokes", "Hidden", "Contours"]
    camera = mods["driver"].scene_camera(bpy.context.scene)
    verdicts = mods["driver"].evaluate(result, camera)
    assert len(strokes(pencil)) == int(verdicts.visible.sum()) > 0
    assert len(strokes(pencil, "Hidden")) == int((~verdicts.visible).sum()) > 0
    assert len(strokes(pencil, "Contours")) >= 2
    assert pencil.data.layers["Hidden"].opacity == pytest.approx(result.dream3dvg.hidden_opacity)
    # Each stroke point lies on its Bézier (the pieces are sampled from the curves).
    from core.vector.pencil import path_points

    ctrl = mods["curves"].read_curves(result)
    for line in strokes(pencil)[:5]:
        dense = np.concatenate([path_points(c, False, np.linspace(0, 2, 400)) for c in ctrl])
        gap = np.linalg.norm(line[:, None] - dense[None], axis=-1).min(1)
        assert gap.max() < 0.02


def test_blenders_grease_pencil_svg_agrees_with_our_svg(mods, result, tmp_path):
    scene = bpy.context.scene
    bpy.ops.dream3dvg.convert_grease_pencil(object_name="result")
    pencil = mods["grease_pencil"].pencil_object(result)
    camera_view()
    bpy.context.view_layer.objects.active = pencil
    pencil.select_set(True)
    gp_path = tmp_path / "gp.svg"
    assert bpy.ops.wm.grease_pencil_export_svg(filepath=str(gp_path), selected_object_type="ACTIVE",
                                               use_clip_camera=True, use_uniform_width=True) == {"FINISHED"}
    gp_text = gp_path.read_text()
    # The visible ink only: Blender's Hidden layer group out, our hidden pieces out.
    gp_visible = re.sub(r'<g id="layer\.Hidden[^"]*">.*?</g>', "", gp_text, flags=re.S)
    ours = mods["export"].svg_for(result, mods["driver"].scene_camera(scene))
    ours_visible = re.sub(r'<path [^>]*data-visible="false"[^>]*/>', "", ours)
    w, h = scene.render.resolution_x, scene.render.resolution_y
    a, b = ink(gp_visible, w, h), ink(ours_visible, w, h)
    assert a.sum() > 200 and b.sum() > 200
    near_b = ndimage.distance_transform_edt(~b) <= 1.0
    near_a = ndimage.distance_transform_edt(~a) <= 1.0
    assert (a & near_b).sum() / a.sum() >= 0.99
    assert (b & near_a).sum() / b.sum() >= 0.99
    gp_pieces = len(re.findall(r"<polyline", gp_visible))
    our_pieces = len(re.findall(r'<path [^>]*data-visible="true"', ours_visible))
    assert abs(gp_pieces - our_pieces) <= 0.05 * our_pieces


def test_the_driver_keeps_the_drawing_current(mods, result):
    bpy.ops.dream3dvg.convert_grease_pencil(object_name="result")
    pencil = mods["grease_pencil"].pencil_object(result)
    before = strokes(pencil)
    scene = bpy.context.scene
    place_camera(scene.camera, OFFSET + np.array([-5.0, 3.0, -1.0]))
    bpy.context.view_layer.update()
    after = strokes(pencil)
    verdicts = mods["driver"].evaluate(result, mods["driver"].scene_camera(scene))
    assert len(after) == int(verdicts.visible.sum())
    assert len(before) != len(after) or any(not np.allclose(x[0], y[0]) for x, y in zip(before, after))
    assert all(len(layer.frames) == 1 for layer in pencil.data.layers)  # live: one keyframe


def test_bake_writes_a_keyframe_per_frame_into_one_object(mods, result, tmp_path):
    scene = bpy.context.scene
    cam = scene.camera
    for frame, eye in ((1, [5.0, -3.0, 1.5]), (8, [-5.0, 3.0, 1.0])):
        place_camera(cam, OFFSET + np.array(eye))
        cam.keyframe_insert("location", frame=frame)
        cam.keyframe_insert("rotation_euler", frame=frame)
    bpy.ops.dream3dvg.convert_grease_pencil(object_name="result")
    pencil = mods["grease_pencil"].pencil_object(result)
    objects = len(bpy.data.objects)
    assert bpy.ops.dream3dvg.bake_visibility(object_name="result", frame_start=1, frame_end=8) == {"FINISHED"}
    assert len(bpy.data.objects) <= objects  # no object per frame (the live Contours child goes)
    for layer in pencil.data.layers:
        if layer.name != "Hidden":
            assert [f.frame_number for f in layer.frames] == list(range(1, 9))
    for frame in (1, 8):
        scene.frame_set(frame)
        verdicts = mods["driver"].evaluate(result, mods["driver"].scene_camera(scene))
        assert len(strokes(pencil, frame=frame)) == int(verdicts.visible.sum())
    assert bpy.ops.dream3dvg.bake_visibility(object_name="result", clear=True) == {"FINISHED"}
    bpy.context.view_layer.update()
    assert all(len(layer.frames) == 1 for layer in pencil.data.layers)  # live again


def render_ink(scene, path) -> np.ndarray:
    """The rendered drawing's coverage (alpha over a transparent film), in [0, 1]."""
    from PIL import Image

    scene.render.filepath = str(path)
    bpy.ops.render.render(write_still=True)
    return np.asarray(Image.open(path).convert("RGBA"), dtype=np.float64)[..., 3] / 255.0


def test_a_build_modifier_draws_the_strokes_in(mods, result, tmp_path):
    """Grease Pencil's own modifiers apply: with Build the same view renders less ink at the
    start of the clip than later; without it both frames are the same picture."""
    scene = bpy.context.scene
    scene.render.engine = "BLENDER_WORKBENCH"
    scene.render.image_settings.file_format = "PNG"
    scene.render.image_settings.color_mode = "RGBA"
    scene.render.film_transparent = True
    scene.frame_start = 1
    bpy.ops.dream3dvg.convert_grease_pencil(object_name="result")
    pencil = mods["grease_pencil"].pencil_object(result)
    result.hide_render = True  # the drawing alone
    for child in result.children:
        if child is not pencil:
            child.hide_render = True
    bpy.data.objects["Suzanne"].hide_render = True
    frames = {}
    for frame in (2, 40):
        scene.frame_set(frame)
        frames[frame] = render_ink(scene, tmp_path / f"plain_{frame}.png")
    assert np.abs(frames[2] - frames[40]).max() < 0.01 and (frames[2] > 0.5).sum() > 50
    build = pencil.modifiers.new("build", "GREASE_PENCIL_BUILD")
    build.mode = "SEQUENTIAL"
    built = {}
    for frame in (2, 40):
        scene.frame_set(frame)
        built[frame] = (render_ink(scene, tmp_path / f"built_{frame}.png") > 0.5).sum()
    assert built[2] < 0.8 * built[40]


def test_icons_and_old_blenders_get_a_message(mods, addon):
    icon = mods["curves"].write_curves("icon", sphere_strokes(6, style="icon"), transform())
    scene = bpy.context.scene
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    scene.collection.objects.link(cam)
    scene.camera = cam
    with pytest.raises(RuntimeError, match="only sketches"):
        bpy.ops.dream3dvg.convert_grease_pencil(object_name="icon")
    assert mods["grease_pencil"].pencil_object(icon) is None
