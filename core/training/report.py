"""The test-view report of a result: the product's verdicts per view, the SVGs as the export
writes them (strokes split where their visibility changes, the contour layer under them),
a contact sheet of the views and the measures; the demo, the benchmarks and the batch
write their reports with it."""
from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np
import torch

from ..vector.paths import VectorArt
from ..vector.svg import to_svg
from ..visibility import ImportanceField, curve_visibility
from ..visibility.contours import CONTOUR_WEIGHT, contour_layer
from ..visibility.horizon import horizon_layer
from ..visibility.layer_overlap import off_the_layer
from .config import GenerateConfig
from .metrics import evaluate, piece_lengths
from .stroke_lines import prefetch, views_asked

__all__ = ["VIEW_SIZE", "LAYER_COLOR", "at_size", "measure", "view_verdicts", "views_asked", "view_svgs", "layer_counts",
           "view_label", "contact_sheet", "write_views"]

VIEW_SIZE = 256
LAYER_COLOR = "#2f6fd6"  # the contour layer on the layers sheet


def at_size(art: VectorArt, config: GenerateConfig, size: int) -> VectorArt:
    """The art with its stroke width (pixels of the training renders) scaled to ``size`` px views."""
    return VectorArt(art.points, art.style, art.colors, art.stroke_width * size / config.schedule.resolution)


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
    prefetch(guidance, views_asked(cameras))
    return [curve_visibility(art, cam, field=field, depth_fn=guidance.depth, tau_alpha=config.visibility.tau_alpha,
                             a=config.visibility.a, vote_fraction=config.visibility.vote_fraction) for cam in cameras]


def view_svgs(artifact, guidance, config: GenerateConfig, cameras, contour_color: str = "#000000") -> list[str]:
    """The SVG of each camera (all of one size) as the product exports it: an opaque icon's
    every loop, far to near; strokes at the
    view's size, split where the product's verdicts change, hidden pieces faint, and with
    ``config.sketch.contour_layer`` the exact visible contours of the guidance's surface under
    them, ``CONTOUR_WEIGHT`` times as wide as the strokes, in ``contour_color``; stroke
    pieces on the layer's lines hidden in that view (``core.visibility.layer_overlap``).
    A result that keeps its ground's plane draws the plane's horizon as the contours are
    drawn (``core.visibility.horizon``), under the rest."""
    sizes = {(cam.width, cam.height) for cam in cameras}
    if len(sizes) != 1:
        raise ValueError(f"view_svgs needs cameras of one size, got {sorted(sizes)}")
    art = at_size(artifact.art, config, max(sizes.pop()))
    horizon = horizon_layer(artifact.extra.get("horizon_plane"), guidance)
    lines = dict(contour_width=CONTOUR_WEIGHT * art.stroke_width, contour_color=contour_color)
    if art.style == "icon" and config.icon.opaque_fills:  # far-to-near order hides what lies behind, as in training
        return [to_svg(art, cam, horizon=None if horizon is None else horizon(cam), **lines) for cam in cameras]
    field = ImportanceField.from_dict(artifact.field)
    layer = contour_layer(guidance, config)
    svgs = []
    for cam, vis in zip(cameras, view_verdicts(art, field, guidance, config, cameras)):
        contours = None if layer is None else layer(cam)
        if contours is not None:
            vis = off_the_layer(art, cam, vis, contours)
        svgs.append(to_svg(art, cam, visible=vis.sample_visible, hidden_opacity=config.visibility.hidden_opacity,
                           contours=contours, horizon=None if horizon is None else horizon(cam), **lines))
    return svgs


def layer_counts(guidance, config: GenerateConfig, cameras, svgs: list[str]) -> dict:
    """Contour paths (the layer's) and visible SVG pieces (strokes and contours) per view."""
    layer = contour_layer(guidance, config)
    paths = [len(layer(cam)) for cam in cameras] if layer is not None else [0] * len(cameras)
    pieces = [len(piece_lengths(svg)) for svg in svgs]
    return {"contour_paths_per_view": float(np.mean(paths)), "contour_paths_most": max(paths),
            "visible_pieces_per_view": float(np.mean(pieces)), "visible_pieces_most": max(pieces)}


def view_label(cam) -> str:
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
    contact_sheet(svgs, [view_label(c) for c in cameras]).save(out / "contact_sheet.png")
