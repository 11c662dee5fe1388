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
import io
import json
import math
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402
import trimesh  # noqa: E402

from core.camera import test_views  # noqa: E402
from core.files import check_writable  # noqa: E402
from core.gaussians import from_mesh, save_ply  # noqa: E402
from core.gaussians.capture import crop_box  # noqa: E402
from core.gaussians.splat_file import load_capture  # noqa: E402
from core.guidance.detail import DETAIL  # noqa: E402
from core.guidance.mesh import MeshGuidance  # noqa: E402
from core.guidance.splat import SplatGuidance  # noqa: E402
from core.meshfile import UP_AXES, load_mesh_file  # noqa: E402
from core.training.artifact import save_artifact  # noqa: E402
from core.training.metrics import evaluate, legibility, piece_lengths  # noqa: E402
from core.training.trainer import GenerateConfig, generate, prefetch  # noqa: E402
from core.vector.paths import STYLES, VectorArt  # noqa: E402
from core.vector.svg import to_svg  # noqa: E402
from core.visibility import ImportanceField, curve_visibility  # noqa: E402
from core.visibility.contours import CONTOUR_WEIGHT, contour_layer  # noqa: E402
from core.visibility.layer_overlap import off_the_layer  # noqa: E402

# Defaults measured on 2 CPU cores (see README): a sketch, whose strokes start on the
# mesh's feature lines and only settle, in about a minute; three cubics let one stroke
# follow a long feature (a brow, a lip, a groove).
DEFAULTS = {"sketch": dict(n_paths=64, steps=150, segments=3), "icon": dict(n_paths=64, steps=600)}
VIEW_SIZE = 256
LAYER_COLOR = "#2f6fd6"  # the contour layer on the layers sheet


def suzanne() -> trimesh.Trimesh:
    """Blender's monkey, triangulated, in Blender's frame (Z up, facing -Y)."""
    import bpy
    import bmesh  # importable only once bpy is

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.mesh.primitive_monkey_add()
    obj = bpy.context.active_object
    bm = bmesh.new()
    bm.from_mesh(obj.data)
    bmesh.ops.triangulate(bm, faces=bm.faces[:])
    verts = np.array([v.co[:] for v in bm.verts], dtype=np.float64)
    faces = np.array([[v.index for v in f.verts] for f in bm.faces], dtype=np.int64)
    bm.free()
    return trimesh.Trimesh(verts, faces, process=True)


def load_mesh(path: str | None, up: str = "Z") -> trimesh.Trimesh:
    return suzanne() if path is None else load_mesh_file(path, up)


def read_inputs(args) -> tuple[trimesh.Trimesh, MeshGuidance, GenerateConfig]:
    """The mesh, its guidance and the config of the command line; ValueError names bad input.
    An unset ``--paths`` / ``--steps`` takes the style's default (0 is refused, not defaulted)."""
    if args.segments is not None and args.style != "sketch":
        raise ValueError(f"--segments is for sketches; an icon's loops are always {STYLES['icon'][1]} cubics")
    if args.mesh is not None and Path(args.mesh).is_dir():
        raise ValueError(f"--mesh {args.mesh} is a folder, not a mesh file")
    defaults = DEFAULTS[args.style]
    config = GenerateConfig(style=args.style, event_every=5, batch=args.batch, resolution=args.resolution,
                            seed=args.seed, n_paths=defaults["n_paths"] if args.paths is None else args.paths,
                            steps=defaults["steps"] if args.steps is None else args.steps,
                            contour_layer=not args.paper,
                            segments=defaults.get("segments", STYLES["sketch"][1]) if args.segments is None
                            else args.segments, detail=args.detail)
    if args.splat is not None:
        if args.mesh is not None:
            raise ValueError("--mesh and --splat are two inputs: give one")
        crop = None if args.crop is None else crop_box(args.crop[:3], args.crop[3:])
        report = preparation_report(not args.quiet)
        report("load", 0, 1)
        return None, SplatGuidance(load_capture(args.splat), style=args.style, detail=config.detail, crop=crop,
                                   ground=args.ground == "drop", progress=report), config
    if args.crop is not None:
        raise ValueError("--crop cuts a splat (--splat FILE); crop a mesh before")
    mesh = load_mesh(args.mesh, args.up)
    return mesh, MeshGuidance(mesh, style=args.style, detail=config.detail), config


def preparation_report(enabled: bool = True, every_s: float = 1.0):
    """``progress(phase, done, total)`` for ``SplatGuidance``: a line on stderr per phase of
    a capture's preparation (load, clean, normalise, flatten) and for the views it renders,
    at most one a second (a capture of millions prepares for minutes)."""
    started, last = time.perf_counter(), {"phase": None, "at": -every_s}

    def report(phase: str, done: int, total: int) -> None:
        now = time.perf_counter()
        if enabled and (phase != last["phase"] or now - last["at"] >= every_s):
            print(f"preparing: {phase} {done}/{total} ({now - started:.0f} s)", file=sys.stderr, flush=True)
            last.update(phase=phase, at=now)
    return report


def check_out(out: Path) -> Path:
    """``--out`` as a folder the outputs can be written into; ValueError naming it otherwise."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file, not a folder")
    check_writable(out / "metrics.json", "--out metrics file")
    return out


def train(config: GenerateConfig, guidance, progress: bool = True):
    """``generate`` with a terminal progress bar (tqdm) showing the loss and the ETA."""
    from tqdm import tqdm

    bar = tqdm(total=config.steps, unit="step", disable=not progress, dynamic_ncols=True)

    def on_event(event):
        bar.update(event.step - bar.n)
        bar.set_postfix(loss=f"{event.losses['total']:.4f}", eta=f"{event.eta_s:.0f}s")
    try:
        return generate(config, guidance, on_event=on_event)
    finally:
        bar.close()


def at_size(art: VectorArt, config: GenerateConfig, size: int) -> VectorArt:
    """The art with its stroke width (pixels of the training renders) scaled to ``size`` px views."""
    return VectorArt(art.points, art.style, art.colors, art.stroke_width * size / config.resolution)


def measure(artifact, guidance, config: GenerateConfig, size: int = VIEW_SIZE) -> tuple[dict, dict]:
    """``core.training.metrics.evaluate`` of the result (with its field) and of its untrained
    initialisation (every curve to the depth test) on the test views at ``size`` px."""
    art = at_size(artifact.art, config, size)
    initial = at_size(VectorArt(torch.as_tensor(artifact.extra["initial_points"]), art.style,
                                stroke_width=artifact.art.stroke_width), config, size)
    field = ImportanceField.from_dict(artifact.field)
    return (evaluate(art, guidance.mesh, field=field, resolution=size),
            evaluate(initial, guidance.mesh, resolution=size))


def view_verdicts(art: VectorArt, field: ImportanceField, guidance, config: GenerateConfig, cameras):
    """Per test view the visibility result of the product's rule (field + guidance depth)."""
    prefetch(guidance, [c for cam in cameras for c in (cam, cam.antipodal())])  # the rule's two depth maps
    return [curve_visibility(art, cam, field=field, depth_fn=guidance.depth, tau_alpha=config.tau_alpha,
                             a=config.a, vote_fraction=config.vote_fraction) for cam in cameras]


def view_svgs(artifact, guidance, config: GenerateConfig, cameras, contour_color: str = "#000000") -> list[str]:
    """The SVG of each camera (all of one size) as the product exports it: an opaque icon's
    every loop, far to near; strokes at the
    view's size, split where the product's verdicts change, hidden pieces faint, and with
    ``config.contour_layer`` the exact visible contours of the guidance's surface under
    them, ``CONTOUR_WEIGHT`` times as wide as the strokes, in ``contour_color``; stroke
    pieces on the layer's lines hidden in that view (``core.visibility.layer_overlap``)."""
    sizes = {(cam.width, cam.height) for cam in cameras}
    if len(sizes) != 1:
        raise ValueError(f"view_svgs needs cameras of one size, got {sorted(sizes)}")
    art = at_size(artifact.art, config, max(sizes.pop()))
    if art.style == "icon" and config.opaque_fills:  # far-to-near order hides what lies behind, as in training
        return [to_svg(art, cam) for cam in cameras]
    field = ImportanceField.from_dict(artifact.field)
    layer = contour_layer(guidance, config)
    svgs = []
    for cam, vis in zip(cameras, view_verdicts(art, field, guidance, config, cameras)):
        contours = None if layer is None else layer(cam)
        if contours is not None:
            vis = off_the_layer(art, cam, vis, contours)
        svgs.append(to_svg(art, cam, visible=vis.sample_visible, hidden_opacity=config.hidden_opacity,
                           contours=contours, contour_width=CONTOUR_WEIGHT * art.stroke_width,
                           contour_color=contour_color))
    return svgs


def layer_counts(guidance, config: GenerateConfig, cameras, svgs: list[str]) -> dict:
    """Contour paths (the layer's) and visible SVG pieces (strokes and contours) per view."""
    layer = contour_layer(guidance, config)
    paths = [len(layer(cam)) for cam in cameras] if layer is not None else [0] * len(cameras)
    pieces = [len(piece_lengths(svg)) for svg in svgs]
    return {"contour_paths_per_view": float(np.mean(paths)), "contour_paths_most": max(paths),
            "visible_pieces_per_view": float(np.mean(pieces)), "visible_pieces_most": max(pieces)}


def _label(cam) -> str:
    eye = cam.eye
    azimuth = math.degrees(math.atan2(eye[1], eye[0])) % 360
    polar = math.degrees(math.acos(eye[2] / np.linalg.norm(eye)))
    return f"az {azimuth:.0f}  polar {polar:.0f}"


def contact_sheet(svgs: list[str], labels: list[str], columns: int = 4):
    """The SVGs rasterised by resvg in a grid with a label under each (a PIL image)."""
    import resvg_py
    from PIL import Image, ImageDraw

    tiles = [Image.open(io.BytesIO(bytes(resvg_py.svg_to_bytes(svg_string=s, background="#ffffff"))))
             .convert("RGB") for s in svgs]
    w, h = tiles[0].size
    pad = 18
    rows = math.ceil(len(tiles) / columns)
    sheet = Image.new("RGB", (columns * w, rows * (h + pad)), "white")
    draw = ImageDraw.Draw(sheet)
    for i, (tile, text) in enumerate(zip(tiles, labels)):
        x, y = (i % columns) * w, (i // columns) * (h + pad)
        sheet.paste(tile, (x, y))
        draw.rectangle([x, y, x + w - 1, y + h - 1], outline=(200, 200, 200))
        draw.text((x + 4, y + h + 3), f"{i:02d}  {text}", fill=(60, 60, 60))
    return sheet


def write_views(out: Path, svgs: list[str], cameras) -> None:
    """``views/view_XX.svg`` per camera and their ``contact_sheet.png`` in ``out``."""
    (out / "views").mkdir(parents=True, exist_ok=True)
    for i, svg in enumerate(svgs):
        (out / "views" / f"view_{i:02d}.svg").write_text(svg, encoding="utf-8")
    contact_sheet(svgs, [_label(c) for c in cameras]).save(out / "contact_sheet.png")


def write_blend(path: Path, artifact, gaussians, mesh: trimesh.Trimesh) -> str | None:
    """The result, its Gaussians and the source ``mesh`` (original frame; None for a splat) as
    a .blend, through the add-on's scene writers; returns None, or the reason when that is
    impossible."""
    try:
        import importlib.util

        import bpy

        spec = importlib.util.spec_from_file_location("dream3dvg", ROOT / "__init__.py",
                                                      submodule_search_locations=[str(ROOT)])
        addon = importlib.util.module_from_spec(spec)
        sys.modules["dream3dvg"] = addon
        spec.loader.exec_module(addon)
        from dream3dvg.scene.curves import write_curves
        from dream3dvg.scene.points import write_points
        from dream3dvg.scene.store import store_artifact

        bpy.ops.wm.read_factory_settings(use_empty=True)
        addon.register()
        # The source mesh and the Gaussians first: storing the artifact makes the mesh the
        # occluder of the saved file's visibility driver.
        if mesh is not None:  # a splat has none: its point cloud is its source
            source = bpy.data.meshes.new("Dream3DVG demo source")
            source.from_pydata(mesh.vertices.tolist(), [], mesh.faces.tolist())
            bpy.context.scene.collection.objects.link(bpy.data.objects.new("Dream3DVG demo source", source))
        write_points("Dream3DVG demo gaussians", gaussians, artifact.transform)
        obj = write_curves("Dream3DVG demo", artifact.art, artifact.transform)
        # A splat's occluder is its point cloud (the store's fallback without a source).
        source = {"source_name": "Dream3DVG demo source"} if mesh is not None else {}
        store_artifact(obj, artifact, options={**source, "points_name": "Dream3DVG demo gaussians"})
        bpy.ops.wm.save_as_mainfile(filepath=str(path.resolve()))
        return None
    except Exception as exc:  # the .blend is an extra: report why and keep the other outputs
        return f"{type(exc).__name__}: {exc}"


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--mesh", help="mesh file (any format trimesh reads); default Suzanne")
    parser.add_argument("--splat", help="a 3DGS .ply or .splat capture to sketch instead of a mesh")
    parser.add_argument("--crop", type=float, nargs=6, metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1"),
                        help="--splat: keep the Gaussians inside this box (corners in the file's frame)")
    parser.add_argument("--ground", choices=("drop", "keep"), default="drop",
                        help="--splat: a ground plane under the object is dropped (default) or kept")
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
        contact_sheet(layers, [_label(c) for c in cameras]).save(out / "contact_sheet_layers.png")
    if mesh is None:  # no mesh to score against: what the drawing holds
        return _splat_summary(args, artifact, guidance, config, cameras, svgs, out, train_s, started)
    legible = legibility(svgs, guidance.mesh, cameras) if args.style == "sketch" else {}

    after, before = measure(artifact, guidance, config)
    blend_error = None if args.no_blend else write_blend(out / "dream3dvg_demo.blend", artifact, gaussians, mesh)
    summary = {
        "mesh": args.mesh or "suzanne", "style": args.style, "n_paths": config.n_paths, "steps": config.steps,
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
    summary = {"splat": args.splat, "style": args.style, "n_paths": config.n_paths, "steps": config.steps,
               "gaussians": guidance.gaussians.n, "train_s": round(train_s, 1),
               "total_s": round(time.perf_counter() - started, 1), "paths_kept": artifact.art.n_paths,
               **(layer_counts(guidance, config, cameras, svgs) if args.style == "sketch" else {}),
               "blend": "skipped" if args.no_blend else (blend_error or "written"), "config": config.to_dict()}
    (out / "metrics.json").write_text(json.dumps(summary, indent=1), encoding="utf-8")
    print(f"wrote {out}: " + json.dumps({k: v for k, v in summary.items() if k != "config"}))
    return summary


if __name__ == "__main__":
    main()
    from bpy_exit import leave

    leave(0)
