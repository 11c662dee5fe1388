"""Generate on Suzanne headless: the result lands in the scene; one generation at a time;
cancel, deleting the result and saving mid-run all leave a consistent scene; the headless
script runs with the bpy module (or the Blender running these tests)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from types import SimpleNamespace

import bpy
import mathutils
import numpy as np
import pytest

from core.training.defaults import STYLE_DEFAULTS
from core.vector.paths import MAX_SEGMENTS
from dream3dvg_testing import ROOT, addon_module, load_script

TINY = {"n_paths": 6, "steps": 3, "resolution": 32, "seed": 1}


def _configure(obj, **values):
    settings = bpy.context.scene.dream3dvg
    settings.source, settings.mesh_object, settings.style = "MESH", obj, "sketch"
    for key, value in {**TINY, **values}.items():
        setattr(settings, key, value)
    return settings


def _tick_until(job, condition, timeout_s=120.0):
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert job.running, f"job ended early: {job.state} {job.message}"
        assert time.monotonic() < deadline, "timed out waiting for the worker"
        job.tick()
        time.sleep(0.01)


def _world_points(obj) -> np.ndarray:
    m = np.array(obj.matrix_world)
    pts = np.array([p.co[:] for s in obj.data.splines for p in s.bezier_points])
    return pts @ m[:3, :3].T + m[:3, 3]


def _bbox(obj):
    corners = np.array([obj.matrix_world @ mathutils.Vector(c) for c in obj.bound_box])
    return corners.min(0), corners.max(0)


@pytest.fixture
def gen(addon):
    module = addon_module(addon, "operators.generate")
    yield module
    job = module.current_job()
    if job is not None and job.running:
        job.cancel.set()
        job.wait()


def test_generate_draws_a_painted_border_in_blender(gen):
    """A UV sphere with a second material on its cap: Generate, through the panel's settings
    and the background worker, returns strokes on the cap's border ring (the only line
    inside a sphere's outline), in world space."""
    bpy.ops.mesh.primitive_uv_sphere_add(segments=48, ring_count=24, location=(1.0, -2.0, 0.5))
    sphere = bpy.context.active_object
    for name in ("skin", "paint"):
        sphere.data.materials.append(bpy.data.materials.new(name))
    for polygon in sphere.data.polygons:
        polygon.material_index = int(polygon.center.z > 0.5)
    settings = _configure(sphere, resolution=64, segments=4)
    assert bpy.ops.dream3dvg.generate() == {"FINISHED"}
    job = gen.current_job()
    assert job.state == "done", job.message
    points = _world_points(bpy.data.objects[settings.result_name]) - np.array([1.0, -2.0, 0.5])
    rim = min(sphere.data.vertices[v].co.z for p in sphere.data.polygons if p.material_index == 1
              for v in p.vertices)  # the border's height: the painted cap's lowest vertices
    on_ring = np.abs(points[:, 2] - rim) < 0.05
    assert on_ring.mean() > 0.5 and np.abs(np.linalg.norm(points[on_ring, :2], axis=1)
                                            - np.sqrt(1 - rim ** 2)).max() < 0.05


def test_generate_on_suzanne(gen, suzanne):
    settings = _configure(suzanne)
    assert bpy.ops.dream3dvg.generate() == {"FINISHED"}
    job = gen.current_job()
    assert job.state == "done" and job.step == TINY["steps"], job.message
    result = bpy.data.objects[settings.result_name]
    assert result.type == "CURVE"
    # A finished sketch keeps the strokes that lie on lines (GenerateConfig.min_on_line).
    assert len(result.data.splines) == job.artifact.art.n_paths <= TINY["n_paths"]
    assert all(s.type == "BEZIER" and len(s.bezier_points) == STYLE_DEFAULTS["sketch"]["segments"] + 1 for s in result.data.splines)
    # Placed over the mesh: the artifact's normalised -> world map is the object's matrix.
    np.testing.assert_allclose(np.array(result.matrix_world), job.artifact.transform, atol=1e-5)
    lo, hi = _bbox(suzanne)
    margin = 0.5 * np.linalg.norm(hi - lo)  # strokes hug the mesh, within its bounding sphere
    pts = _world_points(result)
    assert np.all(pts > lo - margin) and np.all(pts < hi + margin)
    assert settings.status.startswith("Done")
    # The field weights and settings are stored with the result; the mesh occludes it.
    stored = result.dream3dvg
    assert stored.field_data and json.loads(stored.config_data)["step"] == TINY["steps"]
    assert stored.occluder == suzanne


def test_one_run_refuses_a_second_survives_save_and_delete_and_cancels_cleanly(gen, suzanne, tmp_path):
    """One mid-run scenario (a single worker keeps the test fast)."""
    settings = _configure(suzanne, steps=150)
    job = gen.start_job(bpy.context)  # non-blocking: the worker runs, we tick by hand
    assert job.running
    with pytest.raises(RuntimeError, match="already running"):
        bpy.ops.dream3dvg.generate()
    assert gen.current_job() is job and job.running

    _tick_until(job, lambda: job.applied_step > 0)  # a live snapshot is in the scene
    name = settings.result_name
    saved = str(tmp_path / "mid.blend")
    bpy.ops.wm.save_as_mainfile(filepath=saved)

    bpy.data.objects.remove(bpy.data.objects[name])  # the user deletes the live result
    deleted_at = job.applied_step
    _tick_until(job, lambda: job.applied_step > deleted_at)
    assert len(bpy.data.objects[name].data.splines) == TINY["n_paths"]

    assert bpy.ops.dream3dvg.cancel() == {"FINISHED"}  # background mode: waits for the worker
    assert job.state == "cancelled" and 0 < job.step < 150
    result = bpy.data.objects[name]
    assert len(result.data.splines) == TINY["n_paths"]
    assert np.all(np.isfinite(_world_points(result)))
    np.testing.assert_allclose(np.array(result.matrix_world), job.artifact.transform, atol=1e-5)
    assert settings.status.startswith(f"Cancelled at step {job.step}")

    bpy.ops.wm.open_mainfile(filepath=saved)  # the file saved mid-run opens with its snapshot
    assert len(bpy.data.objects[name].data.splines) == TINY["n_paths"]
    assert bpy.context.scene.dream3dvg.status.startswith("Interrupted")


def test_worker_failure_is_a_message_not_a_traceback(gen, suzanne):
    settings = _configure(suzanne)
    inputs = gen.gather_inputs(bpy.context, settings)
    config = dict(gen.config_values(settings), resolution=8)  # below the trainer's minimum
    job = gen.Job(inputs, config, bpy.context.scene.name, "failing result")
    job.start()
    job.wait()
    assert job.state == "failed" and "resolution" in job.message
    assert "failing result" not in bpy.data.objects
    assert settings.status == job.message


def test_result_name_never_takes_a_foreign_object(gen, suzanne):
    inputs = gen.Inputs(source="MESH", guidance="mesh", style="sketch", source_name="Suzanne")
    assert gen._result_name(inputs) == "Suzanne sketch"
    bpy.data.objects.new("Suzanne sketch", bpy.data.meshes.new("m"))  # a user's object
    assert gen._result_name(inputs) == "Suzanne sketch 1"


def test_missing_mesh_is_a_message(gen):
    settings = bpy.context.scene.dream3dvg
    settings.source = "MESH"
    with pytest.raises(RuntimeError, match="Select a mesh object"):
        bpy.ops.dream3dvg.generate()
    assert gen.current_job() is None or not gen.current_job().running


def test_headless_script_saves_the_file(addon, tmp_path):
    """The script's main() as `python scripts/generate_headless.py ...` runs it with the bpy
    module (in this process: the add-on is already enabled, so it is used as installed)."""
    out = tmp_path / "out.blend"
    script = load_script("generate_headless")
    code = script.main(["--paths", "4", "--steps", "2", "--resolution", "32", "--out", str(out)])
    assert code == 0
    bpy.ops.wm.open_mainfile(filepath=str(out))
    settings = bpy.context.scene.dream3dvg
    assert settings.status.startswith("Done")
    assert 1 <= len(bpy.data.objects[settings.result_name].data.splines) <= 4
    assert bpy.data.objects[settings.result_name].dream3dvg.is_result


def test_headless_script_command_line(tmp_path):
    """A fresh process: `python scripts/generate_headless.py ...` (bpy module) or
    `blender -b --python scripts/generate_headless.py -- ...`; a missing mesh exits 2
    before any heavy import."""
    script = os.path.join(ROOT, "scripts", "generate_headless.py")
    args = ["--mesh", "Nope", "--out", str(tmp_path / "x.blend")]
    if bpy.app.binary_path:
        cmd = [bpy.app.binary_path, "-b", "--factory-startup", "--python", script, "--", *args]
    else:
        cmd = [sys.executable, script, *args]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=ROOT)
    report = json.loads([line for line in proc.stdout.splitlines() if line.startswith("{")][-1])
    assert not report["ok"] and "Nope" in report["error"], proc.stdout + proc.stderr
    assert not (tmp_path / "x.blend").exists()
    if not bpy.app.binary_path:  # Blender itself exits 0 after a --python script returns
        assert proc.returncode == 2


# -- the headless script refuses bad input and never loses a result (issue 14 items 10, 11, 13) --

def _headless(args, capsys) -> tuple[int, dict]:
    code = load_script("generate_headless").main(args)
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    assert len(lines) == 1, lines
    return code, json.loads(lines[0])


def test_headless_script_reports_a_truncated_blend_as_one_line(addon, tmp_path, capsys):
    good = tmp_path / "good.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(good))
    (tmp_path / "cut.blend").write_bytes(good.read_bytes()[:2000])
    code, report = _headless(["--open", str(tmp_path / "cut.blend"), "--out", str(tmp_path / "x.blend")], capsys)
    assert code == 2 and not report["ok"] and "cannot open" in report["error"] and "cut.blend" in report["error"]


def test_headless_script_checks_the_output_before_generating(addon, tmp_path, capsys):
    started = time.perf_counter()
    code, report = _headless(["--steps", "50", "--out", "/proc/x.blend"], capsys)
    assert code == 2 and "cannot write the .blend output /proc/x.blend" in report["error"]
    assert time.perf_counter() - started < 10 and "Suzanne" not in bpy.data.objects


def test_headless_script_keeps_the_result_when_the_save_fails(addon, tmp_path, capsys, monkeypatch):
    from core.training.artifact import load_artifact

    def refuse(**_kw):
        raise RuntimeError("Error: cannot open file for writing")
    monkeypatch.setattr(bpy.ops, "wm", SimpleNamespace(save_as_mainfile=refuse))
    out = tmp_path / "result.blend"
    code, report = _headless(["--paths", "3", "--steps", "2", "--resolution", "32", "--out", str(out)], capsys)
    assert code == 1 and not report["ok"] and "cannot save" in report["error"]
    assert report["kept"] == str(tmp_path / "result.npz") and str(tmp_path / "result.npz") in report["note"]
    assert 1 <= load_artifact(report["kept"]).art.n_paths <= 3


def test_headless_script_adds_a_y_up_mesh_file(addon, tmp_path, capsys):
    obj_file = tmp_path / "tall.obj"
    obj_file.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 2\nv nan 0 0\n"
                        "f 1 3 2\nf 1 2 4\nf 2 3 4\nf 1 4 3\nf 1 2 5\n")
    with pytest.warns(UserWarning, match="1 of 5 vertices are NaN or Inf"):
        code, report = _headless(["--mesh", str(obj_file), "--up", "Y", "--paths", "2", "--steps", "1",
                                  "--resolution", "32", "--out", str(tmp_path / "o.blend")], capsys)
    assert code == 0 and report["ok"], report
    extent = np.ptp(np.array([v.co[:] for v in bpy.data.objects["tall"].data.vertices]), axis=0)
    np.testing.assert_allclose(extent, [1.0, 2.0, 1.0])


def test_the_contour_layer_setting_reaches_the_config(gen, suzanne):
    settings = _configure(suzanne)
    assert gen.config_values(settings)["contour_layer"] is True  # the default: with the layer
    settings.contour_layer = False                               # the paper's mode
    assert gen.config_values(settings)["contour_layer"] is False
    settings.contour_layer = True


def test_the_segments_setting_reaches_the_config(gen, suzanne):
    settings = _configure(suzanne)
    assert gen.config_values(settings)["segments"] == STYLE_DEFAULTS["sketch"]["segments"]  # the demo's
    settings.segments = 1                                # the paper's one cubic per stroke
    assert gen.config_values(settings)["segments"] == 1
    settings.segments = 3
    assert gen.config_values(settings)["segments"] == 3
    settings.segments = 99                               # the property clamps to the core's range
    assert gen.config_values(settings)["segments"] == MAX_SEGMENTS


def test_the_detail_setting_reaches_the_config_and_the_guidance(gen, suzanne):
    settings = bpy.context.scene.dream3dvg
    assert gen.config_values(settings)["detail"] == pytest.approx(0.025)
    settings.detail = 0.05
    assert gen.config_values(settings)["detail"] == pytest.approx(0.05)
    guidance = gen.build_guidance(gen.gather_inputs(bpy.context, settings))
    assert guidance.detail == pytest.approx(0.05)


def test_a_style_chosen_brings_its_defaults_and_keeps_values_that_were_set(gen, suzanne):
    settings = _configure(suzanne)
    for name, value in STYLE_DEFAULTS["sketch"].items():  # the panel starts at the sketch's
        setattr(settings, name, value)
    settings.style = "icon"
    values = gen.config_values(settings)
    assert (values["steps"], values["n_paths"]) == (STYLE_DEFAULTS["icon"]["steps"], STYLE_DEFAULTS["icon"]["n_paths"])
    settings.segments = 2
    settings.style = "sketch"
    values = gen.config_values(settings)
    assert {k: values[k] for k in ("steps", "n_paths", "segments")} == STYLE_DEFAULTS["sketch"]
    settings.steps = 7                                   # set by hand (or a script): it stays
    settings.style = "icon"
    assert (gen.config_values(settings)["steps"], settings.style) == (7, "icon")
