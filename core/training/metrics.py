"""How good a 3D sketch is, measured on the 16 test views against a mesh.

Weight-free metrics (always available, need the guidance mesh):

* ``chamfer_px``: symmetric chamfer distance in pixels between the ink of our drawing of what
  the view shows (``drawn_pieces``: the visible pieces of the strokes, split per sample as in
  Blender and the SVG export) and the mesh's reference line drawing (exact silhouettes + creases,
  ``core.guidance.reference_lines``): the mean of the two directed mean distances from
  each drawing's ink pixels to the other's nearest ink pixel (``distance_transform_edt``).
* ``visibility_accuracy``: the fraction of in-frame curve samples whose verdict matches
  exact ray-cast visibility against the mesh (``point_visibility``), and ``curve_accuracy``
  for the per-curve verdicts (the oracle votes over its samples with the same fraction).
* Adjacent-view consistency over neighbouring test views (azimuth steps of 45 degrees in
  each ring): ``adjacent_chamfer_px`` between the two drawings, beside the same number for
  the reference drawings (how much the object's own lines move: a sketch cannot be more
  stable than that and stay faithful), and ``flip_rate``, the fraction of curves whose
  verdict changes between the two views, beside the oracle's ``oracle_flip_rate``.

With weights (found locally through ``core.weights``, never downloaded): ``clip_text``, the
cosine similarity of CLIP ViT-B/32 embeddings of each view and of the prompt + the style
suffix (the paper's Sec. 4.1; we report the plain cosine), and ``alpips``, AlexNet LPIPS
between adjacent views (LPIPS v0.1: torchvision's AlexNet + the linear heads ``alex.pth``).
Missing weights leave the value None and say why under ``unavailable``.

Legibility (``legibility``): how well the SVGs the product exports read as a line drawing of
the mesh, on the visible pieces only (``data-visible="false"`` elements dropped, everything
else counts, whichever group it is in), rendered with resvg (ink = coverage > 0.25):
``contour_recall`` (share of contour pixels with ink within 3 px), ``precision`` (share of ink
within 3 px of a feature pixel) and ``dash_share`` (share of pieces shorter than 4 px of arc
length). Contour and feature pixels: ``contour_pixels``, ``feature_pixels``.

What the strokes add to the contour layer (``stroke_legibility``), on the strokes' and the
layer's visible ink apart: ``inner_recall`` (share of inner-feature pixels with stroke ink
within 3 px), ``redundancy`` (share of stroke ink within 3 px of the layer's ink),
``stroke_precision`` (share of stroke ink within 3 px of a contour or inner-feature pixel)
and ``mean_piece_px`` (mean length of the strokes' visible pieces). Inner-feature pixels
(``inner_pixels``) are defined here on the ray-cast image, not from the mesh's ridge
lines the strokes start on: creases, plus pixels where the interpolated normals turn by
at least ``ridge_deg`` per two ``scale`` of surface (a directional curvature from the hit
points three pixels either side) and most in that direction, away from the contours.
"""
from __future__ import annotations

import io
import math
import re
import xml.etree.ElementTree as ET

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..camera import Camera, test_views
from ..guidance.base import object_diameter
from ..guidance.lines import crease_lines, drop_specks, mark_nearer
from ..guidance.raycast import Hits, caster_for, raycast
from ..vector.paths import VectorArt
from ..visibility import MIN_PIECE, ImportanceField, VisibilityEvaluator, VisibilityResult, split_by_verdict

__all__ = [
    "ink_mask", "chamfer_px", "drawn_pieces", "visibility_agreement", "adjacent_pairs", "AlexLPIPS",
    "load_alex_lpips", "ClipTextScore", "STYLE_SUFFIX", "evaluate", "object_diameter",
    "contour_pixels", "feature_pixels", "visible_ink", "visible_rgba", "piece_lengths", "visible_strokes",
    "legibility", "inner_pixels", "stroke_legibility", "isoperimetric_quotients", "srgb_to_lab", "icon_legibility",
]

STYLE_SUFFIX = {"sketch": "minimal 2d line drawing, on a white background, black and white",
                "icon": "minimal 2d vector art, linear color"}


# -- images ----------------------------------------------------------------------------------

def ink_mask(image, threshold: float = 0.5) -> np.ndarray:
    """``(H, W)`` bool: pixels darker than ``threshold`` in an image ``(3, H, W)`` or ``(H, W)``
    in [0, 1] on white (luminance, Rec. 709 weights)."""
    img = np.asarray(image.detach().cpu() if torch.is_tensor(image) else image, dtype=np.float64)
    if img.ndim == 3 and img.shape[0] == 3:
        img = np.tensordot([0.2126, 0.7152, 0.0722], img, axes=1)
    if img.ndim != 2:
        raise ValueError(f"image must be (3, H, W) or (H, W), got shape {img.shape}")
    return img < threshold


def chamfer_px(a, b) -> float:
    """Symmetric chamfer distance in pixels between two ink masks ``(H, W)`` bool.

    0.5 * (mean over a's ink of the distance to b's nearest ink + the same from b to a).
    Both empty: 0. One empty: the image diagonal (nothing drawn is as far as it gets).
    """
    from scipy.ndimage import distance_transform_edt

    a, b = np.asarray(a, dtype=bool), np.asarray(b, dtype=bool)
    if a.shape != b.shape or a.ndim != 2:
        raise ValueError(f"masks must be two (H, W) arrays of one shape, got {a.shape} and {b.shape}")
    if not a.any() and not b.any():
        return 0.0
    if not a.any() or not b.any():
        return float(math.hypot(*a.shape))
    to_b = distance_transform_edt(~b)
    to_a = distance_transform_edt(~a)
    return float(0.5 * (to_b[a].mean() + to_a[b].mean()))


# -- visibility ------------------------------------------------------------------------------

def visibility_agreement(result: VisibilityResult, truth, vote_fraction: float = 0.75) -> dict:
    """Agreement of ``result`` with true per-sample visibility ``truth (n, k)`` bool.

    ``sample``: the share of in-frame samples whose final verdict (``sample_visible``, what
    the product draws: the depth test, or importance where the rule lets it override)
    matches; ``curve``: the share of curves whose ``visible`` matches the truth's own vote
    (over the same in-frame samples, with ``vote_fraction``). Pass a result computed without
    a field to judge the depth test alone.
    """
    truth = np.asarray(truth, dtype=bool)
    if truth.shape != result.sample_front.shape:
        raise ValueError(f"truth {truth.shape} must match the samples {result.sample_front.shape}")
    inf = result.in_frame
    sample = float((result.sample_visible == truth)[inf].mean()) if inf.any() else 1.0
    counted = np.where(inf.any(1, keepdims=True), inf, True)
    truth_curve = (truth & counted).sum(1) / counted.sum(1) >= vote_fraction - 1e-9
    return {"sample": sample, "curve": float((result.visible == truth_curve).mean()),
            "truth_curve": truth_curve}


def adjacent_pairs(cameras: list[Camera]) -> list[tuple[int, int]]:
    """Neighbouring views: each view and the next one by azimuth in its ring (same polar
    angle, same distance from the origin), wrapping around the ring."""
    rings: dict[tuple, list[tuple[float, int]]] = {}
    for i, cam in enumerate(cameras):
        eye = cam.eye
        r = float(np.linalg.norm(eye))
        polar = math.degrees(math.acos(np.clip(eye[2] / max(r, 1e-12), -1, 1)))
        rings.setdefault((round(polar, 3), round(r, 3)), []).append((math.atan2(eye[1], eye[0]), i))
    pairs = []
    for members in rings.values():
        order = [i for _, i in sorted(members)]
        if len(order) > 1:
            pairs += [(order[j], order[(j + 1) % len(order)]) for j in range(len(order))
                      if len(order) > 2 or j == 0]
    return pairs


# -- ALPIPS ----------------------------------------------------------------------------------

_ALEX_CONVS = ((0, 3, 64, 11, 4, 2), (3, 64, 192, 5, 1, 2), (6, 192, 384, 3, 1, 1),
               (8, 384, 256, 3, 1, 1), (10, 256, 256, 3, 1, 1))  # torchvision index, in, out, k, s, p


class AlexLPIPS(nn.Module):
    """LPIPS v0.1 with the AlexNet backbone (Zhang et al. 2018), without torchvision.

    ``features`` mirrors torchvision's ``alexnet().features`` (so its state dict loads);
    the five ReLU outputs are unit-normalised over channels, their squared differences
    weighted by the non-negative 1x1 heads ``lin0..lin4``, averaged over space and summed.
    Input: images ``(B, 3, H, W)`` in [0, 1].
    """

    shift = (-0.030, -0.088, -0.188)
    scale = (0.458, 0.448, 0.450)

    def __init__(self):
        super().__init__()
        self.convs = nn.ModuleList([nn.Conv2d(i, o, k, s, p) for _, i, o, k, s, p in _ALEX_CONVS])
        self.lins = nn.ModuleList([nn.Conv2d(o, 1, 1, bias=False) for _, _, o, *_ in _ALEX_CONVS])

    def features(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = (2.0 * x - 1.0 - x.new_tensor(self.shift).view(1, 3, 1, 1)) / x.new_tensor(self.scale).view(1, 3, 1, 1)
        taps = []
        for j, conv in enumerate(self.convs):
            if j in (1, 2):  # max-pools after the first two ReLUs, as in AlexNet
                x = F.max_pool2d(x, 3, 2)
            x = F.relu(conv(x))
            taps.append(x)
        return taps

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """``(B,)`` LPIPS distances between ``x`` and ``y``."""
        if x.shape != y.shape or x.dim() != 4 or x.shape[1] != 3:
            raise ValueError(f"LPIPS needs two (B, 3, H, W) batches of one shape, got {tuple(x.shape)}, {tuple(y.shape)}")
        total = x.new_zeros(x.shape[0])
        for fx, fy, lin in zip(self.features(x), self.features(y), self.lins):
            nx = fx / (fx.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
            ny = fy / (fy.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
            total = total + lin((nx - ny) ** 2).mean((1, 2, 3))
        return total

    @classmethod
    def from_state_dicts(cls, alexnet: dict, heads: dict) -> "AlexLPIPS":
        """From torchvision's AlexNet state dict and LPIPS' ``alex.pth`` (``linL.model.1.weight``)."""
        model = cls()
        state = {}
        for j, (idx, *_rest) in enumerate(_ALEX_CONVS):
            for name in ("weight", "bias"):
                key = f"features.{idx}.{name}"
                if key not in alexnet:
                    raise ValueError(f"not a torchvision AlexNet state dict (no {key})")
                state[f"convs.{j}.{name}"] = alexnet[key]
            head = [v for k, v in heads.items() if k.startswith(f"lin{j}.") and k.endswith("weight")]
            if len(head) != 1:
                raise ValueError(f"not an LPIPS AlexNet head file (no single lin{j} weight)")
            state[f"lins.{j}.weight"] = head[0]
        model.load_state_dict(state, strict=True)
        return model.eval().requires_grad_(False)


def _load_pickled_state(path) -> dict:
    state = torch.load(str(path), map_location="cpu", weights_only=True)
    if not isinstance(state, dict):
        raise ValueError(f"{path} holds no state dict")
    return state


def load_alex_lpips(alexnet=None, heads=None) -> AlexLPIPS:
    """AlexNet LPIPS from local weights (``core.weights`` kinds 'alexnet' and 'lpips-alex');
    raises ``WeightsMissing`` naming the missing file."""
    from ..weights import resolve_model

    return AlexLPIPS.from_state_dicts(_load_pickled_state(resolve_model(alexnet, "alexnet")),
                                      _load_pickled_state(resolve_model(heads, "lpips-alex")))


# -- CLIP^text --------------------------------------------------------------------------------

class ClipTextScore:
    """Cosine similarity of CLIP embeddings of images and a text (transformers CLIPModel)."""

    mean = (0.48145466, 0.4578275, 0.40821073)
    std = (0.26862954, 0.26130258, 0.27577711)

    def __init__(self, folder):
        from transformers import CLIPModel, CLIPTokenizer

        self.model = CLIPModel.from_pretrained(str(folder), local_files_only=True).eval()
        self.tokenizer = CLIPTokenizer.from_pretrained(str(folder), local_files_only=True)
        self.size = int(self.model.config.vision_config.image_size)

    @classmethod
    def load(cls, name_or_path=None) -> "ClipTextScore":
        """ViT-B/32 by default, found through ``core.weights`` (raises ``WeightsMissing``)."""
        from ..weights import resolve_model

        return cls(resolve_model(name_or_path, "clip-vit"))

    @torch.no_grad()
    def __call__(self, images: torch.Tensor, text: str) -> torch.Tensor:
        """``images (B, 3, H, W)`` in [0, 1] -> ``(B,)`` cosine similarities with ``text``."""
        x = F.interpolate(images.float(), size=(self.size, self.size), mode="bicubic",
                          align_corners=False, antialias=True).clamp(0, 1)
        x = (x - x.new_tensor(self.mean).view(1, 3, 1, 1)) / x.new_tensor(self.std).view(1, 3, 1, 1)
        tokens = self.tokenizer([text], padding=True, return_tensors="pt")
        img = _projected(self.model.get_image_features(pixel_values=x))
        txt = _projected(self.model.get_text_features(**tokens))
        return F.cosine_similarity(img, txt.expand_as(img), dim=-1)


def _projected(out) -> torch.Tensor:
    """The projected embedding: transformers 4 returns it, 5 puts it in ``pooler_output``."""
    return out if torch.is_tensor(out) else out.pooler_output


# -- the whole evaluation ----------------------------------------------------------------------

def drawn_pieces(art: VectorArt, result: VisibilityResult) -> VectorArt:
    """The visible pieces of ``art`` in one view (``core.visibility.split_by_verdict``)."""
    pieces, shown = split_by_verdict(art, result)
    return pieces.subset(torch.as_tensor(np.flatnonzero(shown)))


def _mesh_depth_fn(mesh):
    from ..guidance.raycast import caster_for, raycast

    caster = caster_for(mesh)

    def depth(camera: Camera):
        hits = raycast(caster, camera)
        return hits.depth, hits.mask.astype(np.float64)
    return depth


def _mean(values) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def evaluate(art: VectorArt, mesh, field: ImportanceField | None = None, cameras=None,
             resolution: int = 256, depth_fn=None, occluder=None, rule: str = "default",
             tau_alpha: float = 0.75, a: float = 0.25, vote_fraction: float = 0.75, k: int = 32,
             prompt: str | None = None, clip_model=None, lpips_weights=(None, None),
             min_piece: float = MIN_PIECE) -> dict:
    """Metrics of ``art`` (normalised object space of ``mesh``) over the test views.

    ``cameras`` default to the 16 test views at ``resolution``; the verdicts come from
    ``depth_fn`` or ``occluder`` when given, else from the mesh's exact depth with ``rule``.
    ``prompt`` enables CLIP^text (with ``clip_model``, a name or folder for
    ``core.weights``); ``lpips_weights`` = (alexnet, heads) names or paths for ALPIPS.
    ``min_piece``: the verdicts' run merging (``core.visibility.MIN_PIECE``, as the product
    draws them; 0 scores the depth rule's own verdicts).
    Returns a json-able dict: ``views`` (per view), ``mean`` (over views), ``adjacent``
    (consistency over neighbouring views), ``clip_text``, ``alpips`` and ``unavailable``.
    """
    from ..guidance.lines import reference_lines
    from ..guidance.raycast import caster_for, point_visibility
    from ..vector.raster import render

    cameras = list(cameras) if cameras is not None else test_views(resolution, resolution)
    if not cameras:
        raise ValueError("evaluate needs at least one camera")
    caster = caster_for(mesh)
    if depth_fn is None and occluder is None:
        depth_fn = _mesh_depth_fn(caster)
    evaluator = VisibilityEvaluator(art, field, depth_fn, occluder, tau_alpha, a, vote_fraction, k, rule,
                                    min_piece=min_piece)
    art_eval = art.detach()
    views, drawings, references, verdicts, truths, images = [], [], [], [], [], []
    for cam in cameras:
        res = evaluator(cam)
        truth = point_visibility(caster, evaluator.samples, cam.eye).reshape(res.sample_front.shape)
        agree = visibility_agreement(res, truth, vote_fraction)
        with torch.no_grad():
            image = render(drawn_pieces(art_eval, res), cam)
        ink = ink_mask(image)
        ref = reference_lines(caster.mesh, cam)
        views.append({"chamfer_px": chamfer_px(ink, ref), "visibility_accuracy": agree["sample"],
                      "curve_accuracy": agree["curve"], "visible_curves": int(res.visible.sum())})
        drawings.append(ink), references.append(ref), images.append(image)
        verdicts.append(res.visible), truths.append(agree["truth_curve"])
    pairs = adjacent_pairs(cameras)
    adjacent = {
        "pairs": [list(p) for p in pairs],
        "adjacent_chamfer_px": _mean(chamfer_px(drawings[i], drawings[j]) for i, j in pairs),
        "reference_adjacent_chamfer_px": _mean(chamfer_px(references[i], references[j]) for i, j in pairs),
        "flip_rate": _mean(float((verdicts[i] != verdicts[j]).mean()) for i, j in pairs),
        "oracle_flip_rate": _mean(float((truths[i] != truths[j]).mean()) for i, j in pairs),
    }
    out = {"views": views, "mean": {key: _mean(v[key] for v in views) for key in views[0]},
           "adjacent": adjacent, "clip_text": None, "alpips": None, "unavailable": {}}
    batch = torch.stack(images).float()
    _weighted_metrics(out, batch, pairs, art.style, prompt, clip_model, lpips_weights)
    return out


def _weighted_metrics(out: dict, batch, pairs, style, prompt, clip_model, lpips_weights) -> None:
    from ..weights import WeightsMissing

    if prompt is None:
        out["unavailable"]["clip_text"] = "no prompt given"
    else:
        try:
            scorer = ClipTextScore.load(clip_model)
            out["clip_text"] = float(scorer(batch, f"{prompt}, {STYLE_SUFFIX[style]}").mean())
        except WeightsMissing as exc:
            out["unavailable"]["clip_text"] = str(exc)
    if not pairs:
        out["unavailable"]["alpips"] = "no adjacent views"
        return
    try:
        lpips = load_alex_lpips(*lpips_weights)
    except WeightsMissing as exc:
        out["unavailable"]["alpips"] = str(exc)
        return
    i, j = (list(t) for t in zip(*pairs))
    with torch.no_grad():
        out["alpips"] = float(lpips(batch[i], batch[j]).mean())


# -- legibility of the exported SVGs ------------------------------------------------------------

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


def inner_pixels(hits: Hits, smooth: Hits, diameter: float, crease_deg: float = 40.0, ridge_deg: float = 20.0,
                 scale: float = 0.025, radius_px: float = 3.0, jump_fraction: float = 0.02) -> np.ndarray:
    """(H, W) bool: the inner features a line drawing adds to its contours, farther than
    ``radius_px`` from every contour pixel: creases of ``hits`` (face normals) and the
    ridges and valleys of ``smooth`` (the same view cast with normals smoothed across
    edges flatter than ``crease_deg``): pixels whose normal curvature reaches
    ``ridge_deg`` per two ``scale`` x ``diameter`` in some direction, kept where it is
    largest across that direction (non-maximum suppression, a 1-px line), in pieces of
    10 px or more."""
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
    return (crease_lines(hits, crease_deg) | drop_specks(ridge, 10)) & hits.mask & ~_within(contour, radius_px)


def stroke_legibility(svgs, mesh, cameras, radius_px: float = 3.0, ink_threshold: float = 0.25,
                      crease_deg: float = 40.0, ridge_deg: float = 20.0, scale: float = 0.025,
                      jump_fraction: float = 0.02) -> dict:
    """What the strokes of one SVG per camera add to the contour layer, against ``mesh``
    (as ``legibility``): ``inner_recall``, ``redundancy``, ``stroke_precision`` (pooled over
    views) and ``mean_piece_px`` (see the module's docstring; ``inner_pixels`` with
    ``ridge_deg`` and ``scale``)."""
    svgs, cameras = list(svgs), list(cameras)
    if len(svgs) != len(cameras) or not cameras:
        raise ValueError(f"stroke_legibility needs one SVG per camera, got {len(svgs)} and {len(cameras)}")
    caster = caster_for(mesh)
    diameter = object_diameter(caster.mesh)
    total = dict(inner=0, recalled=0, ink=0, redundant=0, precise=0)
    pieces = []
    for svg, camera in zip(svgs, cameras):
        hits = raycast(caster, camera)
        inner = inner_pixels(hits, raycast(caster, camera, smooth_angle=crease_deg), diameter, crease_deg,
                             ridge_deg, scale, radius_px, jump_fraction)
        features = inner | contour_pixels(hits, diameter, jump_fraction)
        strokes = visible_ink(svg, ink_threshold, "strokes")
        contours = visible_ink(svg, ink_threshold, "contours")
        total["inner"] += int(inner.sum())
        total["recalled"] += int((inner & _within(strokes, radius_px)).sum())
        total["ink"] += int(strokes.sum())
        total["redundant"] += int((strokes & _within(contours, radius_px)).sum())
        total["precise"] += int((strokes & _within(features, radius_px)).sum())
        pieces.append(piece_lengths(svg, "strokes"))
    lengths = np.concatenate(pieces)
    return {"inner_recall": _share(total["recalled"], total["inner"]),
            "redundancy": _share(total["redundant"], total["ink"]),
            "stroke_precision": _share(total["precise"], total["ink"]),
            "mean_piece_px": float(lengths.mean()) if len(lengths) else None,
            "inner_pixels": total["inner"], "stroke_ink": total["ink"]}


# -- icons ----------------------------------------------------------------------------------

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
