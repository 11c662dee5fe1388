"""The view-dependent contour layer: the visible occluding contours of a surface for one
camera, as 2D cubic Bézier paths in pixels, recomputed per view beside the fixed strokes.

``extract`` (contour edges, their visibility, a splat's depth contours), ``polylines``
(chains and joining on screen), ``fit`` (cubic fitting), ``layer`` (the layer of a result).
"""
from .extract import ContourExtractor, depth_contours
from .fit import fit_cubics, fit_paths, sample_cubics
from .layer import CONTOUR_WEIGHT, LAYER_MIN_PX, contour_layer, layer_extractor

__all__ = ["CONTOUR_WEIGHT", "LAYER_MIN_PX", "ContourExtractor", "depth_contours", "layer_extractor", "contour_layer",
           "fit_paths", "fit_cubics", "sample_cubics"]
