"""The 3DGS branch: 3D Gaussians and their public entry points, in one place.

The parameter set is ``gaussian_model.Gaussians`` (its layout is documented there); the
renderer lives in ``splatting``, the .ply I/O in ``ply``, densification in ``densify`` and
mesh sampling in ``mesh_gaussians``; ``surface_gaussians`` flattens round Gaussians onto the
surface, ``capture`` cuts a capture to its object, ``splat_file`` reads .splat files (and
either kind of capture), ``splat_lod`` merges small Gaussians for rendering a capture of
millions, ``synthetic_capture`` makes capture-like splats of a mesh (benchmarks). Those
modules import the model, never this package, so gathering them here makes no import cycle.

May import: the shared utilities at the top of ``core`` (camera, device, files, weights).
"""
from __future__ import annotations

from .densify import GradientStats, densify_and_prune, prune, reset_opacity, replace_in_optimizer
from .gaussian_model import SH_C0, Gaussians, matrix_to_quat, quat_to_matrix
from .mesh_gaussians import fit_to_mesh, from_mesh
from .ply import PlyFormatError, load_ply, save_ply
from .splatting import render

__all__ = ["Gaussians", "SH_C0", "quat_to_matrix", "matrix_to_quat", "render", "save_ply",
           "load_ply", "PlyFormatError", "from_mesh", "fit_to_mesh", "GradientStats",
           "densify_and_prune", "prune", "reset_opacity", "replace_in_optimizer"]
