"""One batch item on a Ray worker: the guidance of the item, ``core.training.trainer.generate``
(the call the panel makes) and the test-view report ``scripts/demo.py`` writes too
(``core.training.report``), made in a private temporary folder and handed back as bytes.
The worker never writes into ``--out``: the driver alone does, so a worker that dies leaves
nothing behind there and the cluster needs no shared disk for the results.
"""
from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import trimesh

from core.camera import test_views
from core.device import pick_device
from core.gaussians import Gaussians, from_mesh
from core.gaussians.capture import crop_box
from core.gaussians.splat_file import load_capture
from core.guidance import MeshGuidance, SplatGuidance
from core.guidance.splat import ground_settings
from core.meshfile import load_mesh_file
from core.training.artifact import save_artifact
from core.training.config import GenerateConfig, ScheduleConfig, SketchConfig
from core.training.metrics import legibility
from core.training.report import VIEW_SIZE, measure, view_svgs, views_asked, write_views
from core.training.trainer import generate
from dev import blend
from dev.cases import DEFAULTS

from .items import Item
from .store import ARTIFACT, BLEND, METRICS

# A mesh whose largest connected part spans less than this share of the whole is drawn as
# dots: it is normalised as one object, so far-apart parts leave each a few pixels.
SPREAD_SHARE = 0.1
# Seconds between two training-step reports at most: each is a call to the driver's progress
# actor, which refreshes the command line once a second; a step of a small item takes
# milliseconds, and a report per step floods the actor (a Ctrl-C then waited behind them).
REPORT_EVERY_S = 0.5


class BlendError(RuntimeError):
    """The item's .blend could not be written: the item is not done."""


def is_splat(path: str) -> bool:
    """A .splat file, or a .ply whose header has the 3DGS colour property (other .ply files are meshes)."""
    if path.lower().endswith(".splat"):
        return True
    if not path.lower().endswith(".ply"):
        return False
    with open(path, "rb") as f:
        return b"f_dc_0" in f.read(1 << 16).split(b"end_header")[0]


def kind_of(item: Item) -> str:
    """The item's guidance source: "text", "splat" or "mesh"."""
    return "text" if item.prompt is not None else "splat" if is_splat(item.item) else "mesh"


def config_of(item: Item, kind: str) -> GenerateConfig:
    s, defaults = item.settings, DEFAULTS[item.settings.style]
    return GenerateConfig(style=s.style, seed=s.seed, n_paths=defaults["n_paths"] if s.paths is None else s.paths,
                          device=str(pick_device("auto")) if kind == "text" else "cpu",
                          schedule=ScheduleConfig(resolution=s.resolution,
                                                  steps=defaults["steps"] if s.steps is None else s.steps),
                          sketch=SketchConfig(detail=s.detail))


def guidance_of(item: Item):
    """(guidance, source mesh or None, config); the readers' errors name the bad input."""
    style, kind = item.settings.style, kind_of(item)
    if kind == "text":
        from core.guidance.text import TextGuidance, TextRuntimeConfig  # the diffusion stack, only when asked for

        config = config_of(item, kind)
        guidance = TextGuidance(item.prompt, style=style, runtime=TextRuntimeConfig(device=config.device),
                                seed=item.settings.seed)
        return guidance, None, config
    s = item.settings
    if kind == "splat":
        crop = None if s.crop is None else crop_box(s.crop[:3], s.crop[3:])
        return (SplatGuidance(load_capture(item.item), style=style, detail=s.detail, crop=crop,
                              **ground_settings(s.ground)), None, config_of(item, "splat"))
    if s.crop is not None:
        raise ValueError(f"{item.item}: --crop cuts a splat; this is a mesh (crop it in Blender)")
    mesh = load_mesh_file(item.item, s.up)
    return (MeshGuidance(mesh, style=style, detail=s.detail, groups=mesh.face_attributes.get("material"),
                         colors=mesh.face_attributes.get("colors")), mesh, config_of(item, "mesh"))


def mesh_metrics(artifact, guidance, config, svgs, cameras) -> dict:
    """The demo's measures of a mesh result (they ray-cast the mesh)."""
    after, before = measure(artifact, guidance, config)
    legible = legibility(svgs, guidance.mesh, cameras) if config.style == "sketch" else {}
    return {"chamfer_px_before": before["mean"]["chamfer_px"], "chamfer_px_after": after["mean"]["chamfer_px"],
            "visibility_accuracy": after["mean"]["visibility_accuracy"],
            "curve_accuracy": after["mean"]["curve_accuracy"],
            **{k: legible.get(k) for k in ("contour_recall", "precision", "dash_share")}}


def spread_warning(mesh: trimesh.Trimesh) -> str | None:
    """Why the drawing of ``mesh`` would be dots, or None: its parts (connected by faces) lie
    so far apart that the largest spans less than ``SPREAD_SHARE`` of the whole."""
    labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(mesh.faces))
    if labels.max() == 0:
        return None
    corners = mesh.vertices[mesh.faces]  # (faces, 3, 3)
    low = np.full((labels.max() + 1, 3), np.inf)
    high = np.full((labels.max() + 1, 3), -np.inf)
    np.minimum.at(low, labels, corners.min(1))
    np.maximum.at(high, labels, corners.max(1))
    largest = np.linalg.norm(high - low, axis=1).max()
    whole = np.linalg.norm(high.max(0) - low.min(0))
    if largest >= SPREAD_SHARE * whole:
        return None
    return (f"its {labels.max() + 1} parts lie far apart: the largest spans {largest / whole:.1%} of the whole, "
            "so each is drawn a few pixels wide; draw the parts as separate items")


def write_blend(path: Path, artifact, mesh: trimesh.Trimesh) -> None:
    """``dev.blend.write_blend`` for one of many items in this process; BlendError when it fails.
    The demo registers the add-on in a fresh bpy session, once per process: its classes are
    unregistered after each file, so the next item registers them again."""
    try:
        error = blend.write_blend(path, artifact, Gaussians.from_numpy(artifact.gaussians), mesh)
    finally:
        addon = sys.modules.get("dream3dvg")
        if addon is not None:
            addon.unregister()
    if error:
        raise BlendError(f"{BLEND} not written: {error} (--no-blend skips the .blend files)")


def _every(seconds: float, on_step, clock=time.monotonic):
    """``on_step`` for the first and last steps and at most once per ``seconds`` between."""
    last = [-float("inf")]

    def heard(step, steps, eta, phase):
        now = clock()
        if step in (1, steps) or now - last[0] >= seconds:
            last[0] = now
            on_step(step, steps, eta, phase)
    return heard


def run_item(item: Item, report=None) -> dict:
    """``{"files": {relative path: bytes}, "metrics": {...}}`` of one finished item.
    ``report(phase, step=None, steps=None, eta_s=None)``, when given, hears of each phase
    (load, train, views, metrics, blend) and of the training steps: the first, the last and
    one per ``REPORT_EVERY_S`` between."""
    report = report or (lambda *_args, **_kw: None)
    started = time.perf_counter()
    report("load")
    guidance, mesh, config = guidance_of(item)
    # The command line shows the steps; it needs no art or preview (``on_step``, not events).
    # The test views are built behind while training runs, where a CPU is free.
    artifact = generate(config, guidance, on_step=_every(REPORT_EVERY_S, lambda step, steps, eta, _phase:
                                                         report("train", step, steps, eta)),
                        then=views_asked(test_views(VIEW_SIZE, VIEW_SIZE)))
    train_s = time.perf_counter() - started
    report("views")
    with tempfile.TemporaryDirectory(prefix="dream3dvg-item-") as tmp:
        out = Path(tmp)
        if mesh is not None:  # the demo stores the mesh's Gaussians with the result too
            artifact.gaussians = from_mesh(guidance.mesh, generator=torch.Generator().manual_seed(config.seed)).to_numpy()
        save_artifact(out / ARTIFACT, artifact)
        cameras = test_views(VIEW_SIZE, VIEW_SIZE)
        svgs = view_svgs(artifact, guidance, config, cameras)
        write_views(out, svgs, cameras)
        metrics = {"kind": kind_of(item), "style": config.style, "n_paths": config.n_paths,
                   "steps": config.schedule.steps, "paths_kept": artifact.art.n_paths, "train_s": round(train_s, 2),
                   "threads": torch.get_num_threads()}
        if mesh is not None:
            report("metrics")
            metrics.update(mesh_metrics(artifact, guidance, config, svgs, cameras))
        warning = spread_warning(mesh) if mesh is not None else None
        if warning:
            metrics["warning"] = warning
        if not item.settings.blend:
            metrics["blend"] = "skipped"
        elif mesh is None:
            metrics["blend"] = "skipped: only mesh items have a source object to save"
        else:
            report("blend")
            write_blend(out / BLEND, artifact, mesh)
            metrics["blend"] = "written"
        metrics["total_s"] = round(time.perf_counter() - started, 2)
        (out / METRICS).write_text(json.dumps({**metrics, "config": config.to_dict()}, indent=1), encoding="utf-8")
        files = {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}
    return {"files": files, "metrics": metrics}
