"""Legibility of the SVGs the product exports, on their visible pieces: how well a sketch
reads as a line drawing of the mesh (``legibility``), what its strokes add to the contour
layer (``stroke_legibility``; ``ink_legibility`` scores any drawing's ink mask, Blender's Line
Art's too, the same way) and how an icon's fills read as flat parts (``icon_legibility``)."""
from __future__ import annotations

import io
import math
import re
import xml.etree.ElementTree as ET

import numpy as np

from ...guidance.base import object_diameter
from ...guidance.lines import crease_lines, drop_specks, mark_nearer
from ...guidance.raycast import Hits, caster_for, raycast
from .evaluate import _mean

__all__ = ["contour_pixels", "feature_pixels", "visible_ink", "visible_rgba", "piece_lengths", "visible_strokes",
           "legibility", "inner_pixels", "group_pixels", "ink_legibility", "stroke_legibility",
           "isoperimetric_quotients", "srgb_to_lab", "icon_legibility"]

_COMMAND = re.compile(r"([A-Za-z])([^A-Za-z]*)")
_NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")
_ARITY = {"M": 2, "L": 2, "C": 6, "Z": 0}   # numbers per command (absolute, as core.vector.svg writes)
_CHORDS = np.linspace(0.0, 1.0, 65)          # a cubic's length: 64 chords, well under 0.1 px off


def contour_pixels(hits: Hits, diameter: float, jump_fraction: float = 0.02) -> np.ndarray:
    """(H, W) bool: the mask boundary and depth jumps over ``jump_fraction * diameter``
    between 4-neighbours, each drawn on the nearer pixel of its pair (a miss is farthest)."""
    far = np.where(hits.mask, hits.depth, np.inf)
    with np.errstate(invalid="ignore"):  # inf - inf between two misses: nan, no edge
        horizontal, vertical = (np.abs(np.diff(far, axis=axis)) > jump_fraction * diameter
                                for axis in (1, 0))
    return mark_nearer(horizontal, vertical, hits.depth, hits.mask)


def feature_pixels(hits: Hits, diameter: float, crease_deg: float = 40.0,
                   jump_fraction: float = 0.02) -> np.ndarray:
    """(H, W) bool: contour pixels plus creases (viewer-facing normals of neighbouring hits
    more than ``crease_deg`` apart, on the nearer pixel). A crease across a depth jump marks
    the same nearer pixel the jump does, so excluding such pairs changes nothing."""
    return contour_pixels(hits, diameter, jump_fraction) | crease_lines(hits, crease_deg)


def _visible_root(svg: str, layer: str | None = None) -> ET.Element:
    """The parsed SVG without the elements marked ``data-visible="false"``; ``layer``
    "strokes" keeps only the strokes' paths (those with a ``data-path``), "contours" only
    the others (the contour layer's)."""
    root = ET.fromstring(svg)
    for parent in root.iter():
        for child in list(parent):
            stroke = child.get("data-path") is not None
            if child.get("data-visible") == "false" or (
                    child.tag.rsplit("}", 1)[-1] == "path" and layer == ("contours" if stroke else "strokes")):
                parent.remove(child)
    return root


def _paths(root: ET.Element) -> list[ET.Element]:
    return [el for el in root.iter() if el.tag.rsplit("}", 1)[-1] == "path"]


def visible_rgba(svg: str, layer: str | None = None) -> np.ndarray:
    """(H, W, 4) float RGBA in [0, 1] at the SVG's own size: resvg's render of the visible
    elements (of ``layer``, see ``_visible_root``) on a transparent canvas (straight, not
    premultiplied, colour)."""
    import resvg_py
    from PIL import Image

    text = ET.tostring(_visible_root(svg, layer), encoding="unicode")  # prefixed names: still SVG
    png = bytes(resvg_py.svg_to_bytes(svg_string=text, skip_system_fonts=True))
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGBA"), dtype=np.float64) / 255.0


def visible_ink(svg: str, threshold: float = 0.25, layer: str | None = None) -> np.ndarray:
    """(H, W) bool at the SVG's own size: coverage (resvg's alpha on a transparent canvas)
    of the visible elements (of ``layer``) above ``threshold``."""
    return visible_rgba(svg, layer)[..., 3] > threshold


def _bezier_points(ctrl: np.ndarray) -> np.ndarray:
    """``(65, 2)`` points (64 chords) of a line (2 points) or cubic (4 points) ``(k, 2)``."""
    n = len(ctrl) - 1
    t = _CHORDS[:, None]
    basis = np.hstack([math.comb(n, j) * t ** j * (1 - t) ** (n - j) for j in range(n + 1)])
    return basis @ ctrl


def _path_length(d: str) -> float:
    """Arc length in px of SVG path data of absolute M, L, C and Z commands."""
    return float(sum(np.linalg.norm(np.diff(run, axis=0), axis=1).sum() for run in _subpaths(d)))


def _subpaths(d: str) -> list[np.ndarray]:
    """The polylines ``(N, 2)`` (64 chords per cubic) of SVG path data of absolute M, L, C
    and Z commands: one per M, a Z closing it back to its start."""
    runs, pen, start = [], None, None
    for command, args in _COMMAND.findall(d):
        if command not in _ARITY:
            raise ValueError(f"path command {command!r}: only absolute M, L, C and Z are read")
        nums = np.array(_NUMBER.findall(args), dtype=np.float64)
        arity = _ARITY[command]
        takes = len(nums) == 0 if arity == 0 else len(nums) > 0 and len(nums) % arity == 0
        if not takes:
            raise ValueError(f"path command {command} with {len(nums)} numbers in {d!r}")
        if command == "M":
            start = pen = nums[:2]
            runs.append([start[None]])
            nums = nums[2:]  # further pairs are implicit line-tos
        elif pen is None:
            raise ValueError(f"path data must start with M: {d!r}")
        if command == "Z":
            runs[-1].append(start[None])
            pen = start
            continue
        for ctrl in nums.reshape(-1, arity // 2, 2):
            runs[-1].append(_bezier_points(np.vstack([pen, ctrl]))[1:])
            pen = ctrl[-1]
    return [np.concatenate(run) for run in runs]


def piece_lengths(svg: str, layer: str | None = None) -> np.ndarray:
    """Arc lengths (px) of the visible path elements (of ``layer``): the pieces a viewer sees."""
    return np.array([_path_length(p.get("d", "")) for p in _paths(_visible_root(svg, layer))])


def visible_strokes(svg: str) -> int:
    """How many strokes (``data-path`` values) have a visible piece."""
    return len({p.get("data-path") for p in _paths(_visible_root(svg))} - {None})


def _within(mask: np.ndarray, radius: float) -> np.ndarray:
    """(H, W) bool: pixels at most ``radius`` px (Euclidean) from a pixel of ``mask``."""
    from scipy.ndimage import distance_transform_edt

    if not mask.any():
        return np.zeros(mask.shape, dtype=bool)
    return distance_transform_edt(~mask) <= radius


def _share(part: int, whole: int) -> float | None:
    return part / whole if whole else None


def legibility(svgs, mesh, cameras, radius_px: float = 3.0, dash_px: float = 4.0,
               ink_threshold: float = 0.25, crease_deg: float = 40.0,
               jump_fraction: float = 0.02) -> dict:
    """Legibility of one SVG per camera (the product's export of that view) against the exact
    ray-cast line drawing of ``mesh`` (a ``trimesh.Trimesh`` or ``MeshCaster``, in the cameras'
    space; its diameter is ``object_diameter``).

    Per view (``views``): contour pixels and those with ink within ``radius_px``
    (``contour_recall``), ink pixels and those within ``radius_px`` of a feature pixel
    (``precision``), visible pieces and those shorter than ``dash_px`` (``dash_share``),
    ``visible_strokes``. The top-level shares pool the counts over all views (None where
    there is nothing to count); ``visible_strokes_per_view`` is the mean.
    """
    svgs, cameras = list(svgs), list(cameras)
    if len(svgs) != len(cameras) or not cameras:
        raise ValueError(f"legibility needs one SVG per camera, got {len(svgs)} and {len(cameras)}")
    caster = caster_for(mesh)
    diameter = object_diameter(caster.mesh)
    views = []
    for svg, camera in zip(svgs, cameras):
        hits = raycast(caster, camera)
        contour = contour_pixels(hits, diameter, jump_fraction)
        feature = contour | crease_lines(hits, crease_deg)
        ink = visible_ink(svg, ink_threshold)
        if ink.shape != contour.shape:
            raise ValueError(f"SVG of {ink.shape[::-1]} px for a camera of {contour.shape[::-1]} px")
        lengths = piece_lengths(svg)
        view = {"contour_pixels": int(contour.sum()),
                "recalled": int((contour & _within(ink, radius_px)).sum()),
                "ink_pixels": int(ink.sum()),
                "precise": int((ink & _within(feature, radius_px)).sum()),
                "pieces": len(lengths), "dashes": int((lengths < dash_px).sum()),
                "visible_strokes": visible_strokes(svg)}
        view.update(contour_recall=_share(view["recalled"], view["contour_pixels"]),
                    precision=_share(view["precise"], view["ink_pixels"]),
                    dash_share=_share(view["dashes"], view["pieces"]))
        views.append(view)
    total = {key: sum(v[key] for v in views)
             for key in ("contour_pixels", "recalled", "ink_pixels", "precise", "pieces", "dashes")}
    return {"contour_recall": _share(total["recalled"], total["contour_pixels"]),
            "precision": _share(total["precise"], total["ink_pixels"]),
            "dash_share": _share(total["dashes"], total["pieces"]),
            "pieces": total["pieces"],
            "visible_strokes_per_view": float(np.mean([v["visible_strokes"] for v in views])),
            "diameter": diameter, "views": views}


def _turn_rate(hits: Hits, offset: int, max_gap: float) -> list[np.ndarray]:
    """Per direction (x, y, two diagonals), the angle (radians) between the normals of the
    hits ``offset`` px either side of each pixel over the distance of their points (0 where
    either misses or they lie ``max_gap`` or more apart): a normal curvature, free of the
    foreshortening near outlines."""
    h, w = hits.mask.shape
    pad = offset
    normal = np.pad(hits.normal, ((pad, pad), (pad, pad), (0, 0)))
    point = np.pad(hits.points, ((pad, pad), (pad, pad), (0, 0)))
    mask = np.pad(hits.mask, pad)
    out = []
    for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
        a = (slice(pad - offset * dy, pad - offset * dy + h), slice(pad - offset * dx, pad - offset * dx + w))
        b = (slice(pad + offset * dy, pad + offset * dy + h), slice(pad + offset * dx, pad + offset * dx + w))
        gap = np.linalg.norm(point[a] - point[b], axis=-1)
        angle = np.arccos(np.clip((normal[a] * normal[b]).sum(-1), -1.0, 1.0))
        ok = mask[a] & mask[b] & (gap > 0) & (gap < max_gap)
        out.append(np.where(ok, angle / np.maximum(gap, 1e-12), 0.0))
    return out


def group_pixels(hits: Hits, groups: np.ndarray) -> np.ndarray:
    """(H, W) bool: where the hit faces' ``groups`` (one label per face: a material slot, a
    colour) differ between 4-neighbours, on the nearer pixel of each pair."""
    label = np.where(hits.mask, np.asarray(groups)[np.maximum(hits.face, 0)], -1)
    both = hits.mask[:, 1:] & hits.mask[:, :-1], hits.mask[1:, :] & hits.mask[:-1, :]
    horizontal = both[0] & (label[:, 1:] != label[:, :-1])
    vertical = both[1] & (label[1:, :] != label[:-1, :])
    return mark_nearer(horizontal, vertical, hits.depth, hits.mask)


def inner_pixels(hits: Hits, smooth: Hits, diameter: float, crease_deg: float = 40.0, ridge_deg: float = 20.0,
                 scale: float = 0.025, radius_px: float = 3.0, jump_fraction: float = 0.02,
                 groups: np.ndarray | None = None) -> np.ndarray:
    """(H, W) bool: the inner features a line drawing adds to its contours, farther than
    ``radius_px`` from every contour pixel: creases of ``hits`` (face normals) and the
    ridges and valleys of ``smooth`` (the same view cast with normals smoothed across
    edges flatter than ``crease_deg``): pixels whose normal curvature reaches
    ``ridge_deg`` per two ``scale`` x ``diameter`` in some direction, kept where it is
    largest across that direction (non-maximum suppression, a 1-px line), in pieces of
    10 px or more; with ``groups`` (a label per face) also where they change
    (``group_pixels``: a material's or a colour's border)."""
    threshold = math.radians(ridge_deg) / (2 * scale * diameter)
    rates = _turn_rate(smooth, 3, 4 * scale * diameter)
    ridge = np.zeros(hits.mask.shape, dtype=bool)
    best = np.argmax(np.stack(rates), axis=0)
    for k, ((dy, dx), rate) in enumerate(zip(((0, 1), (1, 0), (1, 1), (1, -1)), rates)):
        pad = np.pad(rate, 1)
        h, w = rate.shape
        ahead = pad[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]
        behind = pad[1 - dy:1 - dy + h, 1 - dx:1 - dx + w]
        ridge |= (best == k) & (rate >= threshold) & (rate >= ahead) & (rate > behind)
    contour = contour_pixels(hits, diameter, jump_fraction)
    # Pieces under 10 px are the tessellation's ripples in the interpolated normals.
    lines = crease_lines(hits, crease_deg) | drop_specks(ridge, 10)
    if groups is not None:
        lines |= group_pixels(hits, groups)
    return lines & hits.mask & ~_within(contour, radius_px)


def ink_legibility(inks, mesh, cameras, radius_px: float = 3.0, crease_deg: float = 40.0, ridge_deg: float = 20.0,
                   scale: float = 0.025, jump_fraction: float = 0.02, groups: np.ndarray | None = None) -> dict:
    """How one ink mask per camera (``(H, W)`` bool at the camera's size: any drawing's
    lines, the strokes of ours or Blender's Line Art) draws the inner features of ``mesh``
    (as ``legibility``): ``inner_recall`` (share of ``inner_pixels``, with ``crease_deg``,
    ``ridge_deg``, ``scale`` and ``groups``, a label per face of ``mesh``, that have ink
    within ``radius_px``) and ``stroke_precision`` (share of ink within ``radius_px`` of a
    contour or inner-feature pixel), both pooled over the views."""
    return _ink_scores({"ink": inks}, mesh, cameras, radius_px, crease_deg, ridge_deg, scale, jump_fraction,
                       groups)["ink"]


def _ink_scores(ink_sets: dict, mesh, cameras, radius_px: float, crease_deg: float, ridge_deg: float,
                scale: float, jump_fraction: float, groups: np.ndarray | None) -> dict:
    """``ink_legibility`` of each list of ink masks in ``ink_sets`` (name: one mask per
    camera), the views cast once for all of them."""
    ink_sets = {name: list(inks) for name, inks in ink_sets.items()}
    cameras = list(cameras)
    if not cameras or any(len(inks) != len(cameras) for inks in ink_sets.values()):
        raise ValueError(f"ink_legibility needs one ink mask per camera, got "
                         f"{[len(inks) for inks in ink_sets.values()]} and {len(cameras)}")
    caster = caster_for(mesh)
    diameter = object_diameter(caster.mesh)
    totals = {name: dict(inner=0, recalled=0, ink=0, precise=0) for name in ink_sets}
    for v, camera in enumerate(cameras):
        hits = raycast(caster, camera)
        inner = inner_pixels(hits, raycast(caster, camera, smooth_angle=crease_deg), diameter, crease_deg,
                             ridge_deg, scale, radius_px, jump_fraction, groups)
        near_features = _within(inner | contour_pixels(hits, diameter, jump_fraction), radius_px)
        for name, inks in ink_sets.items():
            ink, total = inks[v], totals[name]
            if np.shape(ink) != hits.mask.shape:
                raise ValueError(f"ink mask of {np.shape(ink)[::-1]} px for a camera of {hits.mask.shape[::-1]} px")
            total["inner"] += int(inner.sum())
            total["recalled"] += int((inner & _within(ink, radius_px)).sum())
            total["ink"] += int(ink.sum())
            total["precise"] += int((ink & near_features).sum())
    return {name: {"inner_recall": _share(t["recalled"], t["inner"]),
                   "stroke_precision": _share(t["precise"], t["ink"]),
                   "inner_pixels": t["inner"], "stroke_ink": t["ink"]} for name, t in totals.items()}


def stroke_legibility(svgs, mesh, cameras, radius_px: float = 3.0, ink_threshold: float = 0.25,
                      crease_deg: float = 40.0, ridge_deg: float = 20.0, scale: float = 0.025,
                      jump_fraction: float = 0.02, groups: np.ndarray | None = None) -> dict:
    """What the strokes of one SVG per camera add to the contour layer, against ``mesh``
    (as ``legibility``): ``inner_recall`` and ``stroke_precision`` (``ink_legibility`` of
    the strokes' visible ink), ``redundancy`` (pooled over views) and ``mean_piece_px``
    (see the module's docstring); ``drawing_inner_recall`` and ``drawing_precision``, the
    same two of the whole drawing's ink (strokes and layer), are what compares with another
    drawing's lines (Line Art's contours recall the inner features that are fold outlines
    too, and its precision counts them)."""
    svgs, cameras = list(svgs), list(cameras)
    if len(svgs) != len(cameras) or not cameras:
        raise ValueError(f"stroke_legibility needs one SVG per camera, got {len(svgs)} and {len(cameras)}")
    strokes = [visible_ink(svg, ink_threshold, "strokes") for svg in svgs]
    scores = _ink_scores({"strokes": strokes, "drawing": [visible_ink(svg, ink_threshold) for svg in svgs]},
                         mesh, cameras, radius_px, crease_deg, ridge_deg, scale, jump_fraction, groups)
    drawn, drawing = scores["strokes"], scores["drawing"]
    redundant = sum(int((ink & _within(visible_ink(svg, ink_threshold, "contours"), radius_px)).sum())
                    for ink, svg in zip(strokes, svgs))
    lengths = np.concatenate([piece_lengths(svg, "strokes") for svg in svgs])
    return {**drawn, "redundancy": _share(redundant, drawn["stroke_ink"]),
            "mean_piece_px": float(lengths.mean()) if len(lengths) else None,
            "drawing_inner_recall": drawing["inner_recall"], "drawing_precision": drawing["stroke_precision"]}


def isoperimetric_quotients(svg: str) -> np.ndarray:
    """``4 pi A / P^2`` of each visible path element (1 for a disc, -> 0 for a needle). A is
    the shoelace area of the element's whole outline (all its subpaths as one polygon, so
    a self-crossing loop whose lobes cancel scores low), P its length."""
    out = []
    for el in _paths(_visible_root(svg)):
        runs = _subpaths(el.get("d", ""))
        ring = np.concatenate(runs) if runs else np.zeros((0, 2))
        x, y = ring[:, 0], ring[:, 1]
        area = 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))
        perimeter = float(np.linalg.norm(ring - np.roll(ring, -1, axis=0), axis=1).sum())
        out.append(4.0 * math.pi * area / perimeter ** 2 if perimeter > 0 else 0.0)
    return np.array(out)


def srgb_to_lab(rgb: np.ndarray) -> np.ndarray:
    """CIE L*a*b* (D65) of sRGB colours ``(..., 3)`` in [0, 1] (IEC 61966-2-1, CIE 15)."""
    c = np.asarray(rgb, dtype=np.float64)
    linear = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    xyz = linear @ np.array([[0.4124564, 0.3575761, 0.1804375],
                             [0.2126729, 0.7151522, 0.0721750],
                             [0.0193339, 0.1191920, 0.9503041]]).T
    t = xyz / np.array([0.95047, 1.0, 1.08883])
    f = np.where(t > (6 / 29) ** 3, np.cbrt(t), t / (3 * (6 / 29) ** 2) + 4 / 29)
    return np.stack([116 * f[..., 1] - 16, 500 * (f[..., 0] - f[..., 1]), 200 * (f[..., 1] - f[..., 2])], -1)


def _fill_opacity(el: ET.Element) -> float:
    return float(el.get("fill-opacity", 1.0)) * float(el.get("opacity", 1.0))


def icon_legibility(svgs, guidance, cameras, sliver: float = 0.05) -> dict:
    """How well the SVGs of an icon (one per camera, the product's export) read as the
    guidance's flat icon of the object, on the visible elements only.

    Per view: ``iou`` of the visible fills' coverage (resvg alpha > 0.5) with the object's
    ray-cast mask (``guidance.buffers(camera).mask``), the visible loops and the ``slivers``
    among them (``isoperimetric_quotients`` < ``sliver``), and ``delta_e``, the mean CIE76
    colour difference inside the mask between the SVG on white and the guidance's
    posterised shaded image (``buffers.color``). Top level: ``iou`` and ``delta_e`` are
    means over views, ``sliver_share`` pools the loops of all views, ``fill_opacity`` is the
    mean ``fill-opacity * opacity`` of the visible loops, ``colours`` the distinct fills.
    """
    svgs, cameras = list(svgs), list(cameras)
    if len(svgs) != len(cameras) or not cameras:
        raise ValueError(f"icon_legibility needs one SVG per camera, got {len(svgs)} and {len(cameras)}")
    views, opacities, colours = [], [], set()
    for svg, camera in zip(svgs, cameras):
        buf = guidance.buffers(camera)
        rgba = visible_rgba(svg)
        if rgba.shape[:2] != buf.mask.shape:
            raise ValueError(f"SVG of {rgba.shape[1::-1]} px for a camera of {buf.mask.shape[::-1]} px")
        drawn = rgba[..., 3] > 0.5
        on_white = rgba[..., :3] * rgba[..., 3:] + (1.0 - rgba[..., 3:])
        error = np.linalg.norm(srgb_to_lab(on_white) - srgb_to_lab(buf.color), axis=-1)
        quotients = isoperimetric_quotients(svg)
        elements = _paths(_visible_root(svg))
        opacities += [_fill_opacity(el) for el in elements]
        colours |= {el.get("fill") for el in elements}
        views.append({"iou": float((drawn & buf.mask).sum() / max((drawn | buf.mask).sum(), 1)),
                      "delta_e": float(error[buf.mask].mean()) if buf.mask.any() else None,
                      "loops": len(quotients), "slivers": int((quotients < sliver).sum())})
    loops = sum(v["loops"] for v in views)
    return {"iou": _mean(v["iou"] for v in views), "delta_e": _mean(v["delta_e"] for v in views),
            "sliver_share": _share(sum(v["slivers"] for v in views), loops),
            "fill_opacity": float(np.mean(opacities)) if opacities else None,
            "colours": len(colours - {None}), "loops_per_view": loops / len(views), "views": views}
