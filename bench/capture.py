"""Capture benchmark (issue 21): sketches of splats as people capture them. ONE JSON line per case.

Each case loads a .ply as a user would (``core.gaussians.ply.load_ply``), sketches it at the demo's
defaults (``dev.cases.DEFAULTS``; ``SplatGuidance`` defaults: Detail 0.025, floaters and
ground dropped) and exports the 16 test views as the demo does (``core.training.report.view_svgs``).
Per case: contour paths and visible SVG pieces per view (mean and most), how much the
contour layer's lines wobble (``layer_turn_deg_per_100px``, ``layer_turning``), the share of
visible stroke samples farther than 2% of the object's size from an opaque Gaussian
(opacity >= 0.5; strokes through empty space) and the farthest (the trainer drops finished
strokes across empty space: ``SplatGuidance.strokes_on_object``), the times (load and
preparation included in ``total_s``), when each phase of the preparation was first reported
(``progress_phases``, seconds) and the longest time without a report (preparation or a
training step, ``longest_silence_s``), the peak RSS and the 1-minute load average. Cases:

- ``donut``: the trained file ``../shared/meshes/donut_fused.ply`` (45.6k Gaussians, MIT);
  also the icing's edge in the 8 views from above: its pixels are where the render of the
  Gaussians labelled dough (tan: red over blue by 0.15) against the rest (pink icing, its
  sprinkles) crosses one half inside the object, ``icing_recall`` the share with visible
  ink within 3 px, and the edge counts as drawn in a view from ``ICING_DRAWN`` of it.
- ``capture``: ``core.gaussians.synthetic_capture.capture_like`` of Spot (``../shared/meshes/spot.obj``):
  texture, several scales, bumps, floaters, a ground, unnormalised quaternions, written with
  SH degree 3 and read back; scored against Spot's own lines (``core.training.metrics.legibility``).
- ``million``: the same with about 1 M Gaussians (600k on Spot, a 300k ground, bumps and
  floaters); the time and memory case.

``--steps N`` overrides the steps, ``--quick`` runs a few, ``--out DIR`` keeps each case's
SVGs, contact sheet and artifact in ``DIR/<case>/``.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from scipy import ndimage  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

from core.camera import test_views  # noqa: E402
from core.gaussians import SH_C0, Gaussians, render, save_ply  # noqa: E402
from core.gaussians.splat_file import load_capture  # noqa: E402
from core.gaussians.synthetic_capture import capture_like  # noqa: E402
from core.guidance.detail import OBJECT_SIZE  # noqa: E402
from core.guidance.splat import NEAR, OPAQUE, SplatGuidance  # noqa: E402
from core.training.artifact import save_artifact  # noqa: E402
from core.training.config import GenerateConfig, ProgressConfig, ScheduleConfig, SketchConfig  # noqa: E402
from core.training.metrics import legibility, visible_ink  # noqa: E402
from core.training.report import (VIEW_SIZE, at_size, layer_counts, view_svgs, view_verdicts,  # noqa: E402
                                  write_views)
from core.training.trainer import generate  # noqa: E402
from core.visibility import ImportanceField  # noqa: E402
from core.visibility.contours import contour_layer, sample_cubics  # noqa: E402
from dev.cases import DEFAULTS  # noqa: E402
from dev.meshes import SPOT, spot  # noqa: E402
from dev.progress import preparation_report  # noqa: E402

DONUT = ROOT.parent / "shared" / "meshes" / "donut_fused.ply"
QUICK_STEPS = 5
ICING_DRAWN = 0.5
TARGETS = {
    "donut": dict(contour_paths_per_view=20, visible_pieces_per_view=35, icing_drawn_views=8, total_s=150,
                  off_object_share=0.0),
    "capture": dict(precision=0.90, contour_recall=0.90, dash_share=0.03, off_object_share=0.0),
    "million": dict(total_s=600, peak_rss_gb=8.0, off_object_share=0.0),
}


def with_sh3(g: Gaussians) -> Gaussians:
    """``g`` with zero SH degree 1-3 terms: the file a raw trainer writes (45 f_rest_*)."""
    return Gaussians(**{**g.tensors(), "sh_rest": torch.zeros((g.n, 15, 3), dtype=g.sh_dc.dtype)})


def capture_file(n: int, folder: Path) -> tuple[Path, object]:
    """A capture-like splat of Spot with ``n`` surface Gaussians written as a .ply in
    ``folder``, and Spot (the mesh it was made from)."""
    mesh = spot()
    g = capture_like(mesh, n=n, bumps=n // 200, floaters=max(200, n // 300))
    path = folder / f"capture_{n}.ply"
    save_ply(path, with_sh3(g))
    return path, mesh


def off_object(art, cameras, field, guidance, config, k: int = 32) -> tuple[float, float]:
    """(share of visible stroke samples farther than ``NEAR`` of the object's size from an
    opaque Gaussian's centre, the farthest as a share of the size) over the views."""
    verdicts = view_verdicts(art, field, guidance, config, cameras)
    g = guidance.gaussians
    opaque = g.means.detach().double().numpy()[g.opacities().detach().numpy() >= OPAQUE]
    samples = art.sample(k).detach().double().numpy()
    distance = cKDTree(opaque).query(samples.reshape(-1, 3))[0].reshape(art.n_paths, k) / OBJECT_SIZE
    shown = np.concatenate([v.sample_visible.reshape(-1) for v in verdicts])
    far = np.concatenate([distance.reshape(-1)] * len(verdicts))[shown]
    if not len(far):
        return 0.0, 0.0
    return float((far > NEAR).mean()), float(far.max())


def layer_turning(guidance, config, cameras) -> float:
    """Degrees the contour layer's paths turn per 100 px of their length over ``cameras``
    (each cubic sampled at 8 points): how much its lines wobble (a straight line 0, a
    circle of radius r 5730 / r)."""
    layer = contour_layer(guidance, config)
    turn = length = 0.0
    for camera in cameras:
        for path in layer(camera) if layer is not None else []:
            points = sample_cubics(path, 8).reshape(-1, 2)
            step = np.diff(points, axis=0)
            size = np.linalg.norm(step, axis=1)
            step = step[size > 1e-6]
            angle = np.arctan2(step[:, 1], step[:, 0])
            turn += float(np.abs((np.diff(angle) + np.pi) % (2 * np.pi) - np.pi).sum())
            length += float(size.sum())
    return float(np.degrees(turn) * 100.0 / max(length, 1e-9))


def icing_recall(guidance, cameras, svgs) -> list[float]:
    """Per camera the share of the icing's edge pixels (the module doc) with ink within 3 px."""
    g = guidance.gaussians
    rgb = g.colors().detach()
    dough = ((rgb[:, 0] - rgb[:, 2]) > 0.15).to(rgb.dtype)[:, None].expand(-1, 3)
    labelled = Gaussians(**{**g.tensors(), "sh_dc": (dough - 0.5) / SH_C0, "sh_rest": None})
    out = []
    for cam, svg in zip(cameras, svgs):
        with torch.no_grad():
            r = render(labelled, cam, background=0.0)
        alpha = r["alpha"].numpy()
        inside = ndimage.binary_erosion(alpha > 0.5, iterations=3)
        region = r["rgb"][0].numpy() / np.maximum(alpha, 1e-6) > 0.5
        edge = (region ^ ndimage.binary_erosion(region)) & inside
        near = ndimage.distance_transform_edt(~visible_ink(svg)) <= 3.0
        out.append(float(near[edge].mean()) if edge.any() else float("nan"))
    return out


def run_case(name: str, steps: int, out: Path | None, folder: Path) -> dict:
    load = os.getloadavg()[0]
    started = time.perf_counter()
    mesh = None
    if name == "donut":
        path = DONUT
    else:
        path, mesh = capture_file(20_000 if name == "capture" else 600_000, folder)
    made = time.perf_counter()  # the input file exists: from here on it is the user's time
    phases, reports, printer = {}, [made], preparation_report()

    def report(phase, done, total):  # what the demo shows, and when each phase began
        phases.setdefault(phase, round(time.perf_counter() - made, 2))
        reports.append(time.perf_counter())
        printer(phase, done, total)
    report("load", 0, 1)
    loaded = load_capture(path)
    config = GenerateConfig(style="sketch", n_paths=DEFAULTS["sketch"]["n_paths"],
                            schedule=ScheduleConfig(steps=steps),
                            sketch=SketchConfig(segments=DEFAULTS["sketch"].get("segments", 1)),
                            progress=ProgressConfig(event_every=10))
    guidance = SplatGuidance(loaded, style="sketch", detail=config.sketch.detail, progress=report)
    prepared = time.perf_counter() - made
    trained = time.perf_counter()
    artifact = generate(config, guidance, on_event=lambda _event: reports.append(time.perf_counter()))
    train_s = time.perf_counter() - trained
    reports.append(time.perf_counter())
    cameras = test_views(VIEW_SIZE, VIEW_SIZE)
    field = ImportanceField.from_dict(artifact.field)
    svgs = view_svgs(artifact, guidance, config, cameras)
    if out is not None:
        write_views(out / name, svgs, cameras)
        save_artifact(out / name / "artifact.npz", artifact)
    off, farthest = off_object(at_size(artifact.art, config, VIEW_SIZE), cameras, field, guidance, config)
    line = {"gaussians": loaded.n, "object_gaussians": guidance.gaussians.n, "paths": artifact.art.n_paths,
            **layer_counts(guidance, config, cameras, svgs), "off_object_share": off, "off_object_farthest": farthest,
            "layer_turn_deg_per_100px": round(layer_turning(guidance, config, cameras), 1)}
    if mesh is not None:
        scored = mesh.copy()
        scored.apply_transform(np.linalg.inv(guidance.transform))
        legible = legibility(svgs, scored, cameras)
        line.update({k: legible[k] for k in ("precision", "contour_recall", "dash_share")})
    if name == "donut":
        above = [i for i, cam in enumerate(cameras) if cam.eye[2] > 0.3 * np.linalg.norm(cam.eye)]
        recall = icing_recall(guidance, [cameras[i] for i in above], [svgs[i] for i in above])
        line.update(icing_recall=float(np.nanmean(recall)), icing_recall_least=float(np.nanmin(recall)),
                    icing_drawn_views=int(sum(r >= ICING_DRAWN for r in recall)), icing_views=len(above))
    line.update(steps=steps, prepare_s=prepared, train_s=train_s, total_s=time.perf_counter() - made,
                progress_phases=phases, longest_silence_s=float(np.diff(reports).max()),
                make_input_s=made - started,
                peak_rss_gb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
                load_avg_1min=[round(load, 2), round(os.getloadavg()[0], 2)])
    return line


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--case", action="append", choices=list(TARGETS), help="a case (repeatable; default all)")
    parser.add_argument("--steps", type=int, help=f"optimisation steps ({DEFAULTS['sketch']['steps']})")
    parser.add_argument("--quick", action="store_true", help=f"{QUICK_STEPS} steps (checks the benchmark runs)")
    parser.add_argument("--out", type=Path, help="keep each case's SVGs and contact sheet in OUT/<case>/")
    args = parser.parse_args()
    if args.steps is not None and args.steps < 1:
        parser.error("--steps must be at least 1")
    torch.set_num_threads(2)
    steps = args.steps or (QUICK_STEPS if args.quick else DEFAULTS["sketch"]["steps"])
    with tempfile.TemporaryDirectory() as folder:
        for name in args.case or list(TARGETS):
            line = {"bench": "capture", "case": name, "quick": args.quick, "threads": torch.get_num_threads()}
            missing = DONUT if name == "donut" else SPOT
            if not missing.is_file():
                line["skipped"] = f"{missing} not found"
            else:
                line.update({k: round(v, 4) if isinstance(v, float) else v
                             for k, v in run_case(name, steps, args.out, Path(folder)).items()})
            line["targets"] = TARGETS[name]
            print(json.dumps(line), flush=True)


if __name__ == "__main__":
    main()
    from dev.bpy_exit import leave

    leave(0)
