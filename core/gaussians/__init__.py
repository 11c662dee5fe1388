"""3D Gaussians (the 3DGS model) and their public entry points, in one place.

The parameter set is ``core.gaussians.gaussian_model.Gaussians`` (its layout is documented there); the
renderer lives in ``core.gaussians.splatting``, the .ply I/O in ``core.gaussians.ply``, densification in
``core.gaussians.densify`` and mesh sampling in ``core.gaussians.mesh_gaussians``. Those modules import the
model, never this one, so gathering them here makes no import cycle.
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
