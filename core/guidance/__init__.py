"""Guidance sources: each gives target images and depth through one interface.

``MeshGuidance`` (a trimesh, exact ray casting) and ``SplatGuidance`` (a Gaussian splat,
rendered) need no model weights. The text guidance (``core.guidance.text``) imports the
diffusion stack, so it is only loaded when asked for: ``from core.guidance.text import ...``.
"""
from .base import Guidance, fit_unit_sphere
from .lines import reference_lines
from .mesh import MeshGuidance
from .raycast import Hits, MeshCaster, point_visibility, raycast
from .splat import SplatGuidance
from .targets import CoarseToFine

__all__ = ["Guidance", "fit_unit_sphere", "MeshGuidance", "SplatGuidance", "CoarseToFine",
           "raycast", "Hits", "MeshCaster", "reference_lines", "point_visibility"]
