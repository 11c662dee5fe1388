"""Our sketch beside Blender's own Line Art of the same mesh, same camera: a README picture.

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python scripts/lineart_compare.py --artifact out/demo/dream3dvg_demo.npz \
        --out docs/lineart_suzanne.png [--view 14 [--view 13 ...]] [--mesh FILE [--up Y] | --case NAME]

Left: the SVG of test view ``--view`` (``core.camera.test_views(512, 512)``; repeated: one
row per view) exactly as
``scripts/demo.py`` exports it (``view_svgs``: strokes split by visibility, hidden pieces
faint, the contour layer under them), rasterised by resvg. The guidance is rebuilt as the
demo builds it: Suzanne (``dev.meshes.suzanne``) unless ``--mesh`` names the file the
artifact was made from, or ``--case`` a mesh of ``bench/quality.py`` (``--out DIR`` there
keeps each case's artifact).

Right: Blender's Line Art of the guidance's normalised mesh (``guidance.mesh``) from a
Blender camera with ``matrix_world = camera.c2w`` and the same FoV, rendered by Workbench at
512 x 512 on white (``dev.lineart.render_lineart``: contour and crease lines at Line Art's
defaults, crease threshold 140 degrees between faces, visible lines only), its lines as
wide as our contour lines at the object's distance.

A missing or unreadable artifact prints the message alone and exits 2.
"""
from __future__ import annotations

import argparse
import io
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from core.camera import test_views  # noqa: E402
from core.guidance.mesh import MeshGuidance  # noqa: E402
from core.meshfile import UP_AXES  # noqa: E402
from core.training.artifact import load_artifact  # noqa: E402
from core.training.config import GenerateConfig  # noqa: E402
from core.training.report import view_svgs  # noqa: E402
from core.visibility.contours import CONTOUR_WEIGHT  # noqa: E402
from dev.lineart import render_lineart  # noqa: E402
from dev.meshes import load_mesh  # noqa: E402

SIZE = 512
LABEL_H = 32


def our_tile(artifact, guidance, config: GenerateConfig, camera):
    import resvg_py
    from PIL import Image

    svg = view_svgs(artifact, guidance, config, [camera])[0]
    png = bytes(resvg_py.svg_to_bytes(svg_string=svg, background="#ffffff"))
    return Image.open(io.BytesIO(png)).convert("RGB")


def compose(rows, labels):
    """``rows`` of (ours, Line Art) tiles side by side, one row per view, labels under them."""
    from PIL import Image, ImageDraw, ImageFont

    w, h = rows[0][0].size
    sheet = Image.new("RGB", (2 * w, len(rows) * h + LABEL_H), "white")
    draw = ImageDraw.Draw(sheet)
    font = ImageFont.load_default(size=16)
    for r, row in enumerate(rows):
        for i, tile in enumerate(row):
            sheet.paste(tile, (i * w, r * h))
            draw.rectangle([i * w, r * h, i * w + w - 1, r * h + h - 1], outline=(200, 200, 200))
    for i, text in enumerate(labels):
        draw.text((i * w + w / 2, len(rows) * h + LABEL_H / 2), text, fill=(40, 40, 40), font=font, anchor="mm")
    return sheet


def _input_error(parser, message: str) -> int:
    print(f"{parser.prog}: error: {message}", file=sys.stderr)
    return 2


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--artifact", required=True, help="the demo's dream3dvg_demo.npz")
    parser.add_argument("--out", default=str(ROOT / "docs" / "lineart_suzanne.png"))
    parser.add_argument("--view", type=int, action="append", help="test view index, 0..15 (repeatable; 14)")
    parser.add_argument("--mesh", help="the mesh file the artifact was made from; default Suzanne")
    parser.add_argument("--case", help="a bench/quality.py case the artifact was made from (instead of --mesh)")
    parser.add_argument("--up", choices=UP_AXES, default="Z", help="the mesh file's up axis")
    parser.add_argument("--crease", type=float, default=40.0,
                        help="Line Art draws faces meeting at more than this many degrees as creases (40: its default)")
    args = parser.parse_args(argv)
    cameras = test_views(SIZE, SIZE)
    views = args.view or [14]
    # Input errors: the message alone and exit 2 (returned, not raised: bpy may be loaded).
    bad = [v for v in views if not 0 <= v < len(cameras)]
    if bad:
        return _input_error(parser, f"--view must be in 0..{len(cameras) - 1}, got {bad[0]}")
    if args.case is not None and args.mesh is not None:
        return _input_error(parser, "--mesh and --case both name the mesh: give one")
    try:
        artifact = load_artifact(args.artifact)
        config = GenerateConfig.from_dict(artifact.config)
        mesh = _case_mesh(args.case) if args.case is not None else load_mesh(args.mesh, args.up)
        guidance = MeshGuidance(mesh, style=config.style, detail=config.sketch.detail,
                                groups=mesh.face_attributes.get("material"))
    except ValueError as exc:  # ArtifactError, a bad config, an unreadable mesh, an unknown case
        return _input_error(parser, str(exc))

    rows = []
    for view in views:
        camera = cameras[view]
        # Our contour lines' width at this size (the training renders' stroke width scaled
        # and weighted, as view_svgs draws them).
        contour_px = CONTOUR_WEIGHT * artifact.art.stroke_width * camera.width / config.schedule.resolution
        rows.append((our_tile(artifact, guidance, config, camera), render_lineart(guidance.mesh, camera, contour_px,
                                                                                   crease_deg=args.crease,
                                                                                   groups=guidance.face_groups)))
    layer = " + contour layer" if config.style == "sketch" and config.sketch.contour_layer else ""
    crease = "" if args.crease == 40.0 else f", creases over {args.crease:g} degrees"
    sheet = compose(rows, [f"Dream3DVG: {artifact.art.n_paths} strokes{layer}", f"Blender Line Art (same camera{crease})"])
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(out)
    print(f"wrote {out} (views {views})")
    return 0


def _case_mesh(name: str):
    """The mesh of a ``bench/quality.py`` case; ValueError naming the known ones."""
    from dev.cases import CASES

    if name not in CASES:
        raise ValueError(f"--case must be one of {sorted(CASES)}, got {name!r}")
    return CASES[name][0]()


if __name__ == "__main__":
    code = main()
    from dev.bpy_exit import leave

    leave(code)
