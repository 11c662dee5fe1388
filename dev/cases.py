"""The cases the command-line tools and benchmarks share: the demo's defaults per style and
the benchmark's meshes with the guidance each is sketched from."""
from __future__ import annotations

import torch
import trimesh

from core.gaussians import SH_C0, Gaussians, from_mesh
from core.guidance.mesh import MeshGuidance
from core.guidance.splat import SplatGuidance
from core.training.defaults import STYLE_DEFAULTS

from .meshes import chair, spot, suzanne, torus_knot
from .sculpts import gourd, painted_head, sculpted_head

DEFAULTS = STYLE_DEFAULTS  # the demo's, the batch's and the benchmarks' (the panel's too)


def textured_splat(mesh: trimesh.Trimesh, seed: int = 0) -> Gaussians:
    """Gaussians of ``mesh``, each black or white at random: texture edges everywhere."""
    generator = torch.Generator().manual_seed(seed)
    gaussians = from_mesh(mesh, generator=generator)
    rgb = torch.randint(0, 2, (gaussians.n, 1), generator=generator).expand(-1, 3).to(gaussians.sh_dc)
    return Gaussians(**{**gaussians.tensors(), "sh_dc": (rgb - 0.5) / SH_C0})


def mesh_guidance(mesh: trimesh.Trimesh, **settings) -> MeshGuidance:
    return MeshGuidance(mesh, style="sketch", **settings)


def painted_guidance(mesh: trimesh.Trimesh, **settings) -> MeshGuidance:
    """A sketch guidance that draws the borders of the mesh's materials (``face_attributes``)."""
    return MeshGuidance(mesh, style="sketch", groups=mesh.face_attributes["material"], **settings)


def textured_splat_guidance(mesh: trimesh.Trimesh, **settings) -> SplatGuidance:
    return SplatGuidance(textured_splat(mesh), style="sketch", **settings)


# name: (the mesh, the guidance made from it)
CASES = {"suzanne": (suzanne, mesh_guidance), "spot": (spot, mesh_guidance),
         "sculpted_head": (sculpted_head, mesh_guidance), "gourd": (gourd, mesh_guidance),
         "painted_head": (painted_head, painted_guidance),
         "torus_knot": (torus_knot, mesh_guidance), "chair": (chair, mesh_guidance),
         "splat": (suzanne, textured_splat_guidance)}
ICON_CASES = {"suzanne_icon": suzanne, "spot_icon": spot}
