"""Guidance sources: each gives target images and depth through one interface."""
from .base import Guidance, fit_unit_sphere

__all__ = ["Guidance", "fit_unit_sphere"]
