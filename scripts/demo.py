"""Sketch (or iconify) a mesh end to end without Blender's UI: `make demo`.

    .venv/bin/python scripts/demo.py [--mesh FILE [--up Y] | --splat FILE.ply] [--style sketch|icon] [--steps N] [--out DIR]

``--splat`` sketches a 3DGS capture (``SplatGuidance`` at its defaults: Detail 0.025,
floaters and ground dropped; the metrics are then its contour paths and visible pieces
per view, as ``bench/capture.py`` counts them, and the .blend holds its point cloud).
Without ``--mesh`` or ``--splat`` it sketches Suzanne, made with Blender's own operator through the bpy
module. Writes into ``--out`` (default ``out/demo/``): the artifact (``dream3dvg_demo.npz``),
one SVG per test view (``views/view_XX.svg``, strokes split where their visibility changes,
hidden parts faint, the exact contour layer under the strokes unless ``--paper``), a contact
sheet of the 16 test views (``contact_sheet.png``; ``contact_sheet_layers.png`` shows the
contour layer in blue), the
Gaussians of the mesh (``gaussians.ply``), the metrics (``metrics.json``: legibility as
``bench/quality.py`` measures it, visibility against ray casts, chamfer against the
untrained initialisation) and, when the Blender scene writers are importable, ``dream3dvg_demo.blend``.
Bad input (a setting out of range, an unreadable mesh) prints the message alone and exits 2.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import torch  # noqa: E402
import trimesh  # noqa: E402

from core.camera import test_views  # noqa: E402
from core.files import check_writable  # noqa: E402
from core.gaussians import from_mesh, save_ply  # noqa: E402
from core.gaussians.capture import crop_box  # noqa: E402
from core.gaussians.splat_file import load_capture  # noqa: E402
from core.guidance.detail import DETAIL  # noqa: E402
from core.guidance.mesh import MeshGuidance  # noqa: E402
from core.guidance.splat import GROUNDS, SplatGuidance, ground_settings  # noqa: E402
from core.meshfile import UP_AXES  # noqa: E402
from core.training.artifact import save_artifact  # noqa: E402
from core.training.config import GenerateConfig, ProgressConfig, ScheduleConfig, SketchConfig  # noqa: E402
from core.training.metrics import legibility  # noqa: E402
from core.training.report import (LAYER_COLOR, VIEW_SIZE, contact_sheet, layer_counts, measure, view_label,  # noqa: E402
                                  view_svgs, views_asked, write_views)
from core.training.trainer import generate  # noqa: E402
from core.vector.paths import STYLES  # noqa: E402
from core.visibility.contours import contour_layer  # noqa: E402
from dev.blend import write_blend  # noqa: E402
from dev.cases import DEFAULTS  # noqa: E402
from dev.meshes import load_mesh  # noqa: E402
from dev.progress import preparation_report  # noqa: E402


def read_inputs(args) -> tuple[trimesh.Trimesh, MeshGuidance, GenerateConfig]:
    """The mesh, its guidance and the config of the command line; ValueError names bad input.
    An unset ``--paths`` / ``--steps`` takes the style's default (0 is refused, not defaulted)."""
    if args.segments is not None and args.style != "sketch":
        raise ValueError(f"--segments is for sketches; an icon's loops are always {STYLES['icon'][1]} cubics")
    if args.mesh is not None and Path(args.mesh).is_dir():
        raise ValueError(f"--mesh {args.mesh} is a folder, not a mesh file")
    defaults = DEFAULTS[args.style]
    segments = defaults.get("segments", STYLES["sketch"][1]) if args.segments is None else args.segments
    config = GenerateConfig(style=args.style, seed=args.seed,
                            n_paths=defaults["n_paths"] if args.paths is None else args.paths,
                            schedule=ScheduleConfig(batch=args.batch, resolution=args.resolution,
                                                    steps=defaults["steps"] if args.steps is None else args.steps),
                            sketch=SketchConfig(contour_layer=not args.paper, segments=segments, detail=args.detail),
                            progress=ProgressConfig(event_every=5))
    if args.splat is not None:
        if args.mesh is not None:
            raise ValueError("--mesh and --splat are two inputs: give one")
        crop = None if args.crop is None else crop_box(args.crop[:3], args.crop[3:])
        report = preparation_report(not args.quiet)
        report("load", 0, 1)
        return None, SplatGuidance(load_capture(args.splat), style=args.style, detail=config.sketch.detail, crop=crop,
                                   progress=report, **ground_settings(args.ground)), config
    if args.crop is not None:
        raise ValueError("--crop cuts a splat (--splat FILE); crop a mesh before")
    mesh = load_mesh(args.mesh, args.up)
    return mesh, MeshGuidance(mesh, style=args.style, detail=config.sketch.detail,
                              groups=mesh.face_attributes.get("material"),
                              colors=mesh.face_attributes.get("colors")), config


def check_out(out: Path) -> Path:
    """``--out`` as a folder the outputs can be written into; ValueError naming it otherwise."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file, not a folder")
    check_writable(out / "metrics.json", "--out metrics file")
    return out


def train(config: GenerateConfig, guidance, progress: bool = True):
    """``generate`` with a terminal progress bar (tqdm) showing the loss and the ETA."""
    from tqdm import tqdm

    bar = tqdm(total=config.schedule.steps, unit="step", disable=not progress, dynamic_ncols=True)

    def on_event(event):
        bar.update(event.step - bar.n)
        bar.set_postfix(loss=f"{event.losses['total']:.4f}", eta=f"{event.eta_s:.0f}s")
    try:  # the test views are built behind while training runs, where a CPU is free
        return generate(config, guidance, on_event=on_event, then=views_asked(test_views(VIEW_SIZE, VIEW_SIZE)))
    finally:
        bar.close()


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--mesh", help="mesh file (any format trimesh reads); default Suzanne")
    parser.add_argument("--splat", help="a 3DGS .ply or .splat capture to sketch instead of a mesh")
    parser.add_argument("--crop", type=float, nargs=6, metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1"),
                        help="--splat: keep the Gaussians inside this box (corners in the file's frame)")
    parser.add_argument("--ground", choices=GROUNDS, default="drop",
                        help="--splat: a ground plane under the object is dropped (default), kept, or "
                             "dropped and drawn as its horizon line")
    parser.add_argument("--up", choices=UP_AXES, default="Z",
                        help="the mesh file's up axis (OBJ from most tools: Y; Blender: Z)")
    parser.add_argument("--style", choices=("sketch", "icon"), default="sketch")
    parser.add_argument("--steps", type=int, help="optimisation steps")
    parser.add_argument("--paths", type=int, help="number of strokes / icon paths")
    parser.add_argument("--resolution", type=int, default=224)
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=str(ROOT / "out" / "demo"))
    parser.add_argument("--no-blend", action="store_true", help="skip the .blend file")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--paper", action="store_true",
                        help="the paper's mode: strokes alone, no view-dependent contour layer")
    parser.add_argument("--segments", type=int,
                        help=f"cubic segments per sketch stroke (default {DEFAULTS['sketch']['segments']}; "
                             "1: the paper's one cubic)")
    parser.add_argument("--detail", type=float, default=DETAIL,
                        help=f"the smallest feature worth a line, a share of the object's size "
                             f"(default {DETAIL}; 0: creases only)")
    args = parser.parse_args(argv)
    torch.set_num_threads(max(1, min(torch.get_num_threads(), 2)))

    started = time.perf_counter()
    try:
        mesh, guidance, config = read_inputs(args)
        out = check_out(Path(args.out))
    except ValueError as exc:  # input errors: the message alone; tracebacks stay for real bugs
        parser.exit(2, f"{parser.prog}: error: {exc}\n")
    (out / "views").mkdir(parents=True, exist_ok=True)
    artifact = train(config, guidance, progress=not args.quiet)
    train_s = time.perf_counter() - started

    if mesh is None:
        gaussians = guidance.gaussians
    else:
        gaussians = from_mesh(guidance.mesh, generator=torch.Generator().manual_seed(args.seed))
        artifact.gaussians = gaussians.to_numpy()
    save_artifact(out / "dream3dvg_demo.npz", artifact)
    save_ply(out / "gaussians.ply", gaussians)

    cameras = test_views(VIEW_SIZE, VIEW_SIZE)
    svgs = view_svgs(artifact, guidance, config, cameras)
    write_views(out, svgs, cameras)
    if contour_layer(guidance, config) is not None:  # the two layers apart: contours in blue
        layers = view_svgs(artifact, guidance, config, cameras, contour_color=LAYER_COLOR)
        contact_sheet(layers, [view_label(c) for c in cameras]).save(out / "contact_sheet_layers.png")
    if mesh is None:  # no mesh to score against: what the drawing holds
        return _splat_summary(args, artifact, guidance, config, cameras, svgs, out, train_s, started)
    legible = legibility(svgs, guidance.mesh, cameras) if args.style == "sketch" else {}

    after, before = measure(artifact, guidance, config)
    blend_error = None if args.no_blend else write_blend(out / "dream3dvg_demo.blend", artifact, gaussians, mesh)
    summary = {
        "mesh": args.mesh or "suzanne", "style": args.style, "n_paths": config.n_paths, "steps": config.schedule.steps,
        "train_s": round(train_s, 1), "total_s": round(time.perf_counter() - started, 1),
        "chamfer_px_before": before["mean"]["chamfer_px"], "chamfer_px_after": after["mean"]["chamfer_px"],
        "visibility_accuracy": after["mean"]["visibility_accuracy"],
        "curve_accuracy": after["mean"]["curve_accuracy"],
        **{k: legible.get(k) for k in ("contour_recall", "precision", "dash_share", "visible_strokes_per_view")},
        "paths_kept": artifact.art.n_paths,
        "blend": "skipped" if args.no_blend else (blend_error or "written"),
        "config": config.to_dict(), "trained": after, "initial": before,
    }
    (out / "metrics.json").write_text(json.dumps(summary, indent=1), encoding="utf-8")
    short = {k: summary[k] for k in ("train_s", "contour_recall", "precision", "dash_share",
                                     "visibility_accuracy", "paths_kept", "blend")}
    print(f"wrote {out}: " + json.dumps(short))
    return summary


def _splat_summary(args, artifact, guidance, config, cameras, svgs, out: Path, train_s: float,
                   started: float) -> dict:
    """The metrics of a splat's demo (``layer_counts``), written and printed as ``main``'s."""
    blend_error = None if args.no_blend else write_blend(out / "dream3dvg_demo.blend", artifact,
                                                         guidance.gaussians, None)
    summary = {"splat": args.splat, "style": args.style, "n_paths": config.n_paths, "steps": config.schedule.steps,
               "gaussians": guidance.gaussians.n, "train_s": round(train_s, 1),
               "total_s": round(time.perf_counter() - started, 1), "paths_kept": artifact.art.n_paths,
               **(layer_counts(guidance, config, cameras, svgs) if args.style == "sketch" else {}),
               "blend": "skipped" if args.no_blend else (blend_error or "written"), "config": config.to_dict()}
    (out / "metrics.json").write_text(json.dumps(summary, indent=1), encoding="utf-8")
    print(f"wrote {out}: " + json.dumps({k: v for k, v in summary.items() if k != "config"}))
    return summary


if __name__ == "__main__":
    main()
    from dev.bpy_exit import leave

    leave(0)
