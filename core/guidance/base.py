"""The one interface every guidance source implements (mesh, splat, text).

The trainer asks a guidance for target images of a batch of cameras at training progress
``p`` in [0, 1], and the visibility module asks it for a depth map of any camera. A guidance
may own state that it optimises itself (the text guidance's Gaussians): it steps that state
inside ``targets`` because the same diffusion evaluation serves both branches.
"""
from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np
import torch

from ..camera import Camera
from ..vector.surface_lift import SurfaceSample

__all__ = ["Guidance", "fit_unit_sphere", "object_diameter"]


class Guidance(ABC):
    """Where target images and depth come from. ``style`` is 'sketch' or 'icon'."""

    style: str = "sketch"
    # A registered source (``core.guidance.registry``) sets its settings dataclass here.
    Config: type | None = None

    @classmethod
    def from_inputs(cls, inputs: dict, style: str, device: str = "cpu", progress=None) -> "Guidance":
        """A guidance from the plain data the scene layer reads (arrays, strings): what a
        registered source implements so the worker builds any source the same way.
        ``progress(phase, done, total)``, when given, hears of a long preparation."""
        raise NotImplementedError(f"{cls.__name__} is not built from plain inputs")

    @abstractmethod
    def targets(self, cameras: list[Camera], progress: float) -> torch.Tensor:
        """Target images ``(B, 3, H, W)`` in [0, 1] on a white background."""

    @abstractmethod
    def depth(self, camera: Camera) -> tuple[torch.Tensor, torch.Tensor]:
        """``(depth, alpha)``, each ``(H, W)``: camera depth where alpha > 0, 0 elsewhere."""

    @abstractmethod
    def initial_points(self, n: int, generator: torch.Generator) -> np.ndarray:
        """``(n, 3)`` points on or inside the object, where curves are seeded."""

    @property
    def gaussians(self):
        """The Gaussians this guidance renders or optimises, or None."""
        return None

    @property
    def surface_mesh(self):
        """The object's surface as a ``trimesh.Trimesh`` in the guidance's space, when the
        guidance knows it exactly (a mesh), else None."""
        return None

    def surface_sample(self, seed: int = 0) -> SurfaceSample | None:
        """Points of the object's surface with outward normals (``core.vector.surface_lift``), that
        the handed-out strokes are lifted off; None when the guidance knows no surface."""
        mesh = self.surface_mesh
        return None if mesh is None else SurfaceSample.from_mesh(mesh, seed=seed)

    def state_dict(self) -> dict:
        """Optimised state for checkpoints (empty when the guidance is fixed)."""
        return {}

    def load_state_dict(self, state: dict) -> None:
        if state:
            raise ValueError(f"{type(self).__name__} has no state to restore")


def fit_unit_sphere(points: np.ndarray, margin: float = 1.0) -> tuple[np.ndarray, float]:
    """Centre and scale that map ``points`` into the unit sphere: ``(p - centre) / scale``.

    The centre is the bounding-box centre (stable under re-sampling, unlike the centroid).
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) == 0:
        raise ValueError("cannot normalise an empty point set")
    centre = 0.5 * (pts.min(0) + pts.max(0))
    radius = float(np.linalg.norm(pts - centre, axis=1).max())
    if radius < 1e-12:
        raise ValueError("the object has no extent (all points coincide)")
    return centre, radius / margin


def object_diameter(mesh) -> float:
    """Twice the largest distance of a used vertex from the bounding-box centre: the diameter
    of the sphere the guidances fit the object into (2 in their normalised space)."""
    return 2.0 * fit_unit_sphere(mesh.vertices[np.unique(mesh.faces)])[1]
