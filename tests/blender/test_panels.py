"""The N-panel and the preferences draw in every state without a traceback, name only real
properties, operators and icons, and show the right message for each problem.

Blender draws panels only with a window, which the bpy module and ``blender -b`` lack, so
``draw()`` runs against a recording layout that checks each call against Blender's RNA."""
from __future__ import annotations

import importlib.util
from types import SimpleNamespace

import bpy
import numpy as np
import pytest

from dream3dvg_testing import ProxyPanel, RecordingLayout, addon_module

def _context(active=None):
    return SimpleNamespace(scene=bpy.context.scene, active_object=active,
                           preferences=bpy.context.preferences)


def _draw_main(addon, active=None):
    """The main panel's layout; its sub-panels draw too (every call is checked against RNA),
    and the result sub-panel stays hidden: ``active`` is never a result here."""
    main = addon_module(addon, "panels.main")
    layout = RecordingLayout()
    context = _context(active)
    main.VIEW3D_PT_dream3dvg.draw(ProxyPanel(layout), context)
    export = RecordingLayout()
    main.VIEW3D_PT_dream3dvg_visibility.draw(ProxyPanel(RecordingLayout()), context)
    main.VIEW3D_PT_dream3dvg_export.draw(ProxyPanel(export), context)
    assert [op for op, _ in export.operators] == ["dream3dvg.export_svg", "dream3dvg.bake_visibility",
                                                  "dream3dvg.import_ply", "dream3dvg.export_ply"]
    assert not main.VIEW3D_PT_dream3dvg_result.poll(context)
    return layout


def _text(layout) -> str:
    return " ".join(layout.labels)


def test_missing_mesh_message_and_disabled_generate(addon):
    layout = _draw_main(addon, active=None)
    assert "Select a mesh object" in _text(layout)
    assert ("dream3dvg.generate", False) in layout.operators


def test_ready_with_a_mesh(addon, suzanne):
    layout = _draw_main(addon, active=suzanne)
    assert ("dream3dvg.generate", True) in layout.operators
    assert {"style", "source", "mesh_object", "mesh_material_borders", "mesh_crease_angle", "n_paths", "steps", "resolution",
            "seed"} <= set(layout.props)
    assert "Select" not in _text(layout) and "Missing" not in _text(layout)


def test_contour_layer_and_segments_show_for_sketches_only(addon, suzanne):
    assert {"contour_layer", "segments"} <= set(_draw_main(addon, active=suzanne).props)
    bpy.context.scene.dream3dvg.style = "icon"  # an icon's loop is always 4 cubics
    assert not {"contour_layer", "segments"} & set(_draw_main(addon, active=suzanne).props)


def test_missing_dependency_message(addon, suzanne, monkeypatch):
    packages = addon_module(addon, "scene.packages")
    monkeypatch.setitem(packages._status_cache, "torch", False)
    layout = _draw_main(addon, active=suzanne)
    assert "Missing Python packages: torch" in _text(layout)
    assert ("dream3dvg.generate", False) in layout.operators


def test_text_mode_shows_weights_missing(addon, monkeypatch, tmp_path):
    if not all(importlib.util.find_spec(m) for m in ("diffusers", "transformers")):
        pytest.skip("the text-mode packages are not installed")
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path))  # an empty cache: no weights anywhere
    monkeypatch.delenv("DREAM3DVG_WEIGHTS", raising=False)
    settings = bpy.context.scene.dream3dvg
    settings.source = "TEXT"
    assert "Type a prompt" in _text(_draw_main(addon))
    settings.prompt = "a cat"
    addon_module(addon, "scene.text_model")._checked["key"] = object()  # force a fresh check
    weights = addon_module(addon, "core.weights")
    with pytest.raises(weights.WeightsMissing) as expected:
        weights.resolve_model(None, "stable-diffusion", online_access=False)
    layout = _draw_main(addon)
    assert _text(layout).split()[:6] == str(expected.value).split()[:6]
    assert {"prompt", "negative_prompt"} <= set(layout.props)
    assert ("dream3dvg.generate", False) in layout.operators


def test_running_job_shows_progress_and_cancel(addon, suzanne):
    gen = addon_module(addon, "operators.generate")
    job = gen.Job(gen.Inputs(source="MESH", guidance="mesh", style="sketch"), {"steps": 40}, "Scene", "r")
    job.state, job.step, job.losses, job.elapsed_s, job.eta_s = "running", 10, {"total": 0.5}, 3.0, 75.0
    job.phase = "settling"  # the trainer's Event.phase
    gen._JOB = job
    try:
        layout = _draw_main(addon, active=suzanne)
    finally:
        gen._JOB = None
    assert layout.progress_calls == [(0.25, "Step 10/40, settling")]
    assert [op for op, _ in layout.operators] == ["dream3dvg.cancel"]
    assert "ETA 1m 15s" in _text(layout)


def test_preferences_draw_in_both_dependency_modes(addon):
    prefs_module = addon_module(addon, "panels.preferences")
    prefs = addon_module(addon, "scene.preferences").get_preferences()
    for source in ("IMPORTABLE", "INSTALL"):
        prefs.dependency_source = source
        for weights in ("HF_CACHE", "FOLDER"):
            prefs.weights_source = weights
            layout = RecordingLayout()
            prefs_module.Dream3DVGPreferences.draw(ProxyPanel(layout, prefs), bpy.context)
            assert "device" in layout.props
            assert ("weights_folder" if weights == "FOLDER" else "hf_cache") in layout.props
            has_install = any(op == "dream3dvg.install_dependencies" for op, _ in layout.operators)
            assert has_install == (source == "INSTALL")


def test_result_subpanel_shows_for_a_result_and_its_fill(addon):
    main = addon_module(addon, "panels.main")
    curves = addon_module(addon, "scene.curves")
    rng = np.random.default_rng(0)
    art = {"points": rng.normal(size=(3, 12, 3)).astype(np.float32), "style": "icon",
           "colors": rng.uniform(size=(3, 4)).astype(np.float32), "stroke_width": 3.0}
    result = curves.write_curves("icon result", art, np.eye(4))
    panel = main.VIEW3D_PT_dream3dvg_result
    assert not panel.poll(_context(None))
    for active in (result, curves.fill_object(result)):
        assert panel.poll(_context(active))
        layout = RecordingLayout()
        panel.draw(ProxyPanel(layout), _context(active))
        assert layout.labels[0] == "icon result"
        assert {"driver_enabled", "hidden_opacity", "occluder"} <= set(layout.props)


def test_visibility_defaults_show_only_settings_that_act(addon):
    """Issue 14 item 15: Depth Tolerance (vote_a) acts only in the antipodal rule, which no
    UI path uses, so the panel does not offer it."""
    main = addon_module(addon, "panels.main")
    layout = RecordingLayout()
    main.VIEW3D_PT_dream3dvg_visibility.draw(ProxyPanel(layout), _context())
    assert "vote_a" not in layout.props
    assert {"tau_alpha", "hidden_opacity", "split_segments", "driver_enabled"} <= set(layout.props)
