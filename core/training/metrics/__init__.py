"""How good a result is: a sketch measured on the 16 test views against a mesh (``evaluate``),
the exported SVGs' legibility (``legibility``), the weighted networks (``perceptual``).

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
points three pixels either side) and most in that direction, away from the contours; for
a mesh with a label per face (material slots) also where the label changes (``group_pixels``).
"""
from .evaluate import (STYLE_SUFFIX, adjacent_pairs, chamfer_px, drawn_pieces, evaluate, ink_mask, object_diameter,
                       visibility_agreement)
from .legibility import (contour_pixels, feature_pixels, icon_legibility, ink_legibility, inner_pixels,
                         isoperimetric_quotients, legibility, piece_lengths, srgb_to_lab, stroke_legibility,
                         visible_ink, visible_rgba, visible_strokes)
from .perceptual import AlexLPIPS, ClipTextScore, load_alex_lpips

__all__ = [
    "ink_mask", "chamfer_px", "drawn_pieces", "visibility_agreement", "adjacent_pairs", "AlexLPIPS",
    "load_alex_lpips", "ClipTextScore", "STYLE_SUFFIX", "evaluate", "object_diameter",
    "contour_pixels", "feature_pixels", "visible_ink", "visible_rgba", "piece_lengths", "visible_strokes",
    "legibility", "inner_pixels", "ink_legibility", "stroke_legibility", "isoperimetric_quotients", "srgb_to_lab",
    "icon_legibility",
]
