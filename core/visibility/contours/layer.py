"""The contour layer of a result: the extractor the product draws with, and the layer of a
result as a function of the camera (a mesh's exact contours, a splat's depth contours)."""
from __future__ import annotations

import numpy as np

from ...camera import Camera
from .extract import ContourExtractor, depth_contours

__all__ = ["LAYER_MIN_PX", "CONTOUR_WEIGHT", "layer_extractor", "contour_layer"]

# The contour layer leaves out pieces shorter than this (px): they read as dashes.
LAYER_MIN_PX = 4.0
# Contours are drawn this much wider than the strokes: the outline carries the heavier line,
# as in hand line drawing, and stays legible where a fold is seen nearly edge-on.
CONTOUR_WEIGHT = 1.5


def layer_extractor(mesh) -> ContourExtractor:
    """The ``ContourExtractor`` the product draws its contour layer with (export, demo and
    the Blender driver alike): pieces under ``LAYER_MIN_PX`` are left out, and a
    fold seen nearly edge-on (a depth step of 2% of the object's size between pixels) is a
    contour, as the legibility measure counts one."""
    return ContourExtractor(mesh, min_length_px=LAYER_MIN_PX, jump_fraction=0.02)


def contour_layer(guidance, config):
    """The contour layer of a result, a function of the camera giving its contour paths, or
    None: for a sketch made with ``contour_layer`` (a ``GenerateConfig`` or its flat
    ``to_dict``), the exact contours of the guidance's surface when it has one (a mesh,
    ``layer_extractor``), else those of its per-view depth buffers (a splat's front layer,
    ``depth_contours``): the silhouettes its training composited over the strokes."""
    settings = config if isinstance(config, dict) else config.to_dict()
    if settings.get("style") != "sketch" or not settings.get("contour_layer", False):
        return None
    mesh = getattr(guidance, "surface_mesh", None)
    if mesh is not None:
        return layer_extractor(mesh)
    if hasattr(guidance, "buffers"):
        detail = getattr(guidance, "detail", 0.0)  # a splat's Detail setting (core.detail)

        def from_depth(camera: Camera) -> list[np.ndarray]:
            buf = guidance.buffers(camera)
            return depth_contours(buf.depth, buf.mask, camera, min_length_px=LAYER_MIN_PX, detail=detail)
        return from_depth
    return None
