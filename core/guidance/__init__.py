"""Guidance sources: each gives target images and depth through one interface.

``MeshGuidance`` (a trimesh, exact ray casting) and ``SplatGuidance`` (a Gaussian splat,
rendered) need no model weights; ``core.guidance.text.TextGuidance`` needs Stable Diffusion
(the diffusion packages are imported only when it loads a model). Each source registers
itself by name with its ``Config`` dataclass (``core.guidance.registry``): ``build(name,
inputs, style, device)`` makes one from the plain data the scene layer reads. The mesh's
feature lines the sources draw and the trainer starts strokes on are here too
(``features``, ``curvature``, ``ridges``, ``edge_chains``; a splat's region boundaries:
``chains``).

May import: the shared utilities at the top of ``core``, ``vector`` and ``gaussians``.
"""
from .base import Guidance, fit_unit_sphere
from .lines import reference_lines
from .mesh import MeshConfig, MeshGuidance
from .raycast import Hits, MeshCaster, point_visibility, raycast
from .registry import build, names, register, source
from .splat import SplatConfig, SplatGuidance
from .targets import CoarseToFine

__all__ = ["Guidance", "fit_unit_sphere", "MeshGuidance", "MeshConfig", "SplatGuidance",
           "SplatConfig", "CoarseToFine", "raycast", "Hits", "MeshCaster", "reference_lines",
           "point_visibility", "build", "names", "register", "source"]
