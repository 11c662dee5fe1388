"""Legibility benchmark of sketches: prints ONE JSON line per case.

Each case is a sketch at the demo's defaults (``dev.cases.DEFAULTS``: 64 paths of 6
cubics, 150 steps or fewer where the stopping rule ends training, ``steps_run``;
``GenerateConfig`` otherwise: 224 px, batch 4), its 16 test views exported at 256 px
exactly as the demo writes them (``core.training.report.view_svgs``), then measured
(``core.training.metrics.legibility``: contour recall@3px, precision@3px, dash share; and
``core.training.metrics.evaluate``'s visibility accuracy against ray casts; what the strokes add,
``stroke_legibility``: redundancy, inner recall, strokes-only precision, mean visible piece, and
``drawing_inner_recall`` / ``drawing_precision``, the same of strokes and layer together, which
compare with Line Art's lines and, unlike ``precision``, count a stroke on a ridge as drawn
right), with the strokes used and the times. Cases:

- ``suzanne``: Blender's monkey; ``spot``: ``../shared/meshes/spot.obj`` (CC0, Y up, turned
  to Blender's Z up; skipped when absent); ``torus_knot``: a tube along a (2, 3) torus knot;
  ``chair``: seat, back and four legs (overlapping boxes); ``sculpted_head`` and ``gourd``:
  smooth organic shapes made in ``dev/sculpts.py`` (no 40 degree crease; ridges and valleys);
  ``painted_head``: the head with irises, lips and brows painted on as materials (their borders
  count as inner features: ``stroke_legibility(groups=)``);
- ``splat``: Gaussians of Suzanne (``core.gaussians.from_mesh``) each coloured black or white
  at random (texture the sketch should not draw), guided by ``SplatGuidance`` and scored
  against the mesh's lines (the mesh mapped into the splat guidance's normalised space).

Icon cases (issue 12): ``suzanne_icon`` and ``spot_icon``, icons at the demo's icon
defaults, measured by ``core.training.metrics.icon_legibility`` on the 16 exported test views
(silhouette IoU, sliver share, mean fill opacity, colours used, mean Delta E against the
posterised shaded target). ``--paths`` and ``--resolution`` shrink a run for development.

``--crease DEG`` sets the guidance's crease angle (the panel's *Crease Angle*, 40 by
default; the measure's creases stay at 40). ``--paper`` runs the paper's mode (strokes alone, no contour layer); ``--segments N``
gives sketch strokes N cubics (the demo's 6 by default; 1 is the paper's). ``--case NAME``
(repeatable) picks cases, ``--steps N`` overrides the steps, ``--quick`` runs
a few steps (checks the benchmark runs), ``--out DIR`` keeps each case's SVGs and contact
sheet in ``DIR/<case>/``. Targets are issue 10's, where it sets them.

``--lineart`` adds an independent reference: after each sketch case's line, one line per
crease angle of ``LINEART_CREASES`` (``"mode": "lineart"``, ``crease_deg``) scoring
Blender's own Line Art of the same mesh on the same 16 test views by the same measure
(``ink_legibility``: ``inner_recall``, ``stroke_precision``). Line Art draws contour and
crease lines (faces meeting at more than ``crease_deg``; 40 is its default) and, for a
case whose guidance has ``face_groups`` (``painted_head``), the borders of one material per
label (``"materials": true``); ``dev.lineart.lineart_ink``: its Workbench render at 256 px,
lines ``LINEART_STROKE_PX`` wide, ink where grey < 0.8. Its lines do not depend on
training (nor on ``--quick`` or ``--steps``).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from core.camera import test_views  # noqa: E402
from core.guidance.mesh import MeshGuidance  # noqa: E402
from core.training.artifact import save_artifact  # noqa: E402
from core.training.config import GenerateConfig, ProgressConfig, ScheduleConfig, SketchConfig  # noqa: E402
from core.training.metrics import evaluate, icon_legibility, ink_legibility, legibility, stroke_legibility  # noqa: E402
from core.training.report import VIEW_SIZE, at_size, view_svgs, write_views  # noqa: E402
from core.training.trainer import generate  # noqa: E402
from core.visibility import ImportanceField  # noqa: E402
from dev.cases import CASES, DEFAULTS, ICON_CASES  # noqa: E402
from dev.meshes import SPOT  # noqa: E402

QUICK_STEPS = 5
TARGETS = {
    "suzanne": dict(contour_recall=0.90, precision=0.90, dash_share=0.03, visibility_accuracy=0.97, train_s=360),
    "spot": dict(contour_recall=0.85, precision=0.85, dash_share=0.03, visibility_accuracy=0.97, train_s=360),
    "splat": dict(precision=0.85, dash_share=0.03, visibility_accuracy=0.95, train_s=480),
}
# With the contour layer (the default; issue 11), where the issue sets them; issue 10's elsewhere.
LAYER_TARGETS = {**TARGETS,
                 "suzanne": dict(TARGETS["suzanne"], contour_recall=0.97, precision=0.95, dash_share=0.02),
                 "spot": dict(TARGETS["spot"], contour_recall=0.95, precision=0.93, dash_share=0.02)}


# What the strokes add to the contour layer (issue 20): redundancy at most, inner recall,
# strokes-only precision and mean visible piece (px at 256) at least, training s at most.
_STROKES = dict(redundancy=0.15, inner_recall=0.70, stroke_precision=0.90, mean_piece_px=40, train_s=90)
_ORGANIC = dict(redundancy=0.20, inner_recall=0.60, stroke_precision=0.85, mean_piece_px=35, train_s=90,
                contour_recall=0.95, precision=0.93, dash_share=0.02)
STROKE_TARGETS = {"suzanne": dict(_STROKES, inner_recall=0.85), "spot": _STROKES,
                  "sculpted_head": _ORGANIC, "gourd": _ORGANIC, "painted_head": _ORGANIC}
ICON_TARGETS = dict(iou=0.95, sliver_share=0.05, fill_opacity=0.95, delta_e=12.0)
LINEART_CREASES = (40, 20)  # Line Art's default crease, and one that draws the facets of curved parts
LINEART_STROKE_PX = 2.0     # Line Art's line width at 256 px (ours: strokes 1.5 px, contour layer 2.25 px)


def exported(config: GenerateConfig, guidance, out: Path | None, name: str):
    """``(artifact, training seconds, test cameras, their SVGs)`` of one case, as the demo
    exports it; with ``out`` its SVGs, contact sheet and artifact are kept in ``out/name``."""
    trained = time.perf_counter()
    artifact = generate(config, guidance)
    train_s = time.perf_counter() - trained
    cameras = test_views(VIEW_SIZE, VIEW_SIZE)
    svgs = view_svgs(artifact, guidance, config, cameras)
    if out is not None:
        write_views(out / name, svgs, cameras)
        save_artifact(out / name / "artifact.npz", artifact)
    return artifact, train_s, cameras, svgs


def run_icon_case(name: str, steps: int, out: Path | None, paths: int | None = None,
                  resolution: int | None = None) -> dict:
    started = time.perf_counter()
    guidance = MeshGuidance(ICON_CASES[name](), style="icon")
    config = GenerateConfig(style="icon", n_paths=paths or DEFAULTS["icon"]["n_paths"],
                            schedule=ScheduleConfig(steps=steps, resolution=resolution or ScheduleConfig.resolution),
                            progress=ProgressConfig(event_every=steps + 1))
    artifact, train_s, cameras, svgs = exported(config, guidance, out, name)
    measured = icon_legibility(svgs, guidance, cameras)
    return {**{k: v for k, v in measured.items() if k != "views"}, "paths": artifact.art.n_paths,
            "resolution": config.schedule.resolution, "steps": steps, "train_s": train_s,
            "total_s": time.perf_counter() - started}


def case_meshes(name: str, **settings):
    """``(guidance, scored mesh)`` of a sketch case (``settings``: the guidance's, e.g. its
    ``crease_angle``): the lines are the mesh's, in the space the guidance (and so the art)
    lives in."""
    make_mesh, make_guidance = CASES[name]
    mesh = make_mesh()
    guidance = make_guidance(mesh, **settings)
    scored = mesh.copy()
    scored.apply_transform(np.linalg.inv(guidance.transform))
    return guidance, scored


def run_case(name: str, steps: int, out: Path | None, paper: bool = False,
             segments: int = DEFAULTS["sketch"]["segments"], crease: float | None = None) -> dict:
    started = time.perf_counter()
    guidance, scored = case_meshes(name, **({} if crease is None else {"crease_angle": crease}))
    config = GenerateConfig(style="sketch", n_paths=DEFAULTS["sketch"]["n_paths"],
                            schedule=ScheduleConfig(steps=steps),
                            progress=ProgressConfig(event_every=steps + 1),
                            sketch=SketchConfig(contour_layer=not paper, segments=segments))
    artifact, train_s, cameras, svgs = exported(config, guidance, out, name)
    legible = legibility(svgs, scored, cameras)
    added = stroke_legibility(svgs, scored, cameras, groups=getattr(guidance, "face_groups", None))
    rays = evaluate(at_size(artifact.art, config, VIEW_SIZE), scored, field=ImportanceField.from_dict(artifact.field),
                    cameras=cameras, depth_fn=guidance.depth, tau_alpha=config.visibility.tau_alpha,
                    a=config.visibility.a, vote_fraction=config.visibility.vote_fraction)
    return {"contour_recall": legible["contour_recall"], "precision": legible["precision"],
            "dash_share": legible["dash_share"], "visibility_accuracy": rays["mean"]["visibility_accuracy"],
            **{k: added[k] for k in ("redundancy", "inner_recall", "stroke_precision", "mean_piece_px",
                                       "drawing_inner_recall", "drawing_precision")},
            "paths": artifact.art.n_paths, "visible_strokes_per_view": legible["visible_strokes_per_view"],
            "visible_pieces": legible["pieces"], "steps": steps, "steps_run": artifact.step, "train_s": train_s,
            "total_s": time.perf_counter() - started}


def run_lineart(name: str) -> list[dict]:
    """Blender's Line Art of a sketch case's mesh on the 16 test views, scored as our
    strokes are (``ink_legibility``), at each crease of ``LINEART_CREASES``."""
    from dev.lineart import lineart_ink  # imports bpy: only with --lineart

    guidance, scored = case_meshes(name)
    groups = getattr(guidance, "face_groups", None)
    cameras = test_views(VIEW_SIZE, VIEW_SIZE)
    lines = []
    for crease in LINEART_CREASES:
        started = time.perf_counter()
        inks = [lineart_ink(scored, camera, LINEART_STROKE_PX, crease, groups) for camera in cameras]
        render_s = time.perf_counter() - started
        measured = ink_legibility(inks, scored, cameras, groups=groups)
        lines.append({"crease_deg": crease, "materials": groups is not None, "stroke_px": LINEART_STROKE_PX,
                      **measured, "render_s": render_s, "total_s": time.perf_counter() - started})
    return lines


def _rounded(values: dict) -> dict:
    return {k: round(v, 4) if isinstance(v, float) else v for k, v in values.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--case", action="append", choices=[*CASES, *ICON_CASES],
                        help="a case (repeatable; default all)")
    parser.add_argument("--paths", type=int, help="icon paths (the demo's icon default)")
    parser.add_argument("--resolution", type=int, help="icon training resolution (224)")
    parser.add_argument("--steps", type=int, help=f"optimisation steps ({DEFAULTS['sketch']['steps']})")
    parser.add_argument("--quick", action="store_true", help=f"{QUICK_STEPS} steps (checks the benchmark runs)")
    parser.add_argument("--out", type=Path, help="keep each case's SVGs and contact sheet in OUT/<case>/")
    parser.add_argument("--crease", type=float,
                        help="the guidance's crease angle in degrees (40; the panel's Crease Angle); the measure's "
                             "creases stay at 40")
    parser.add_argument("--paper", action="store_true",
                        help="the paper's mode: strokes alone, without the view-dependent contour layer")
    parser.add_argument("--segments", type=int, default=DEFAULTS["sketch"]["segments"],
                        help=f"cubics per sketch stroke ({DEFAULTS['sketch']['segments']}; 1: the paper's)")
    parser.add_argument("--lineart", action="store_true",
                        help="after each sketch case, Blender's Line Art of its mesh scored the same way")
    args = parser.parse_args()
    if args.steps is not None and args.steps < 1:
        parser.error("--steps must be at least 1")
    torch.set_num_threads(2)
    for name in args.case or [*CASES, *ICON_CASES]:
        icon = name in ICON_CASES
        steps = args.steps or (QUICK_STEPS if args.quick else DEFAULTS["icon" if icon else "sketch"]["steps"])
        line = {"bench": "quality", "case": name, "mode": "icon" if icon else "paper" if args.paper else "contours",
                "quick": args.quick, "threads": torch.get_num_threads()}
        if name.startswith("spot") and not SPOT.is_file():
            line["skipped"] = f"{SPOT} not found"
        elif icon:
            line.update(_rounded(run_icon_case(name, steps, args.out, args.paths, args.resolution)))
        else:
            line.update(_rounded(run_case(name, steps, args.out, args.paper, args.segments, args.crease)),
                        segments=args.segments, **({} if args.crease is None else {"crease_angle": args.crease}))
        line["targets"] = ICON_TARGETS if icon else (TARGETS if args.paper else LAYER_TARGETS).get(name)
        if not icon and not args.paper and name in STROKE_TARGETS:
            line["targets"] = {**(line["targets"] or {}), **STROKE_TARGETS[name]}
        line["load"] = round(os.getloadavg()[0], 2)
        print(json.dumps(line), flush=True)
        if args.lineart and not icon and "skipped" not in line:
            for measured in run_lineart(name):
                print(json.dumps({"bench": "quality", "case": name, "mode": "lineart", **_rounded(measured),
                                  "load": round(os.getloadavg()[0], 2)}), flush=True)


if __name__ == "__main__":
    main()
    from dev.bpy_exit import leave

    leave(0)
