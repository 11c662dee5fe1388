"""Organic test shapes made here, smooth meshes with no crease a 40 degree rule sees:
what a sculpt or a scan gives the sketch to draw (``bench/quality.py`` cases).

- ``sculpted_head``: an egg-shaped head (Z up, facing -Y like Suzanne) displaced along its
  normals by Gaussian bumps and grooves: eye sockets with eyeballs in them, a brow ridge,
  a nose, lips parted by a mouth groove, a chin, ears.
- ``painted_head``: the same head with paint the shape does not show (irises, lips, brows,
  each a material): what a multi-material character gives the sketch to draw.
- ``gourd``: a squashed sphere with ten sharp grooves from pole to pole between broad
  lobes, a dimple and a stem on top (the stem meets the body in a valley).

Both are icospheres of 20480 faces, displaced (no process step merges anything).
"""
from __future__ import annotations

import numpy as np
import trimesh

__all__ = ["sculpted_head", "painted_head", "gourd"]


def _bump(x, z, cx, cz, sx, sz, height):
    return height * np.exp(-0.5 * (((x - cx) / sx) ** 2 + ((z - cz) / sz) ** 2))


def sculpted_head() -> trimesh.Trimesh:
    return _head()[0]


def painted_head() -> trimesh.Trimesh:
    """``sculpted_head`` with paint no shape shows: irises on the eyeballs, the lips and two
    brows, each a material of its own (``face_attributes["material"]``, 0 for the skin)."""
    mesh, unit = _head()
    centre = unit[mesh.faces].mean(1)
    x, z, front = centre[:, 0], centre[:, 2], centre[:, 1] < 0
    material = np.zeros(len(mesh.faces), dtype=np.int64)
    for side in (-1, 1):
        material[front & (((x - side * 0.32) / 0.16) ** 2 + ((z - 0.42) / 0.035) ** 2 < 1)] = 3  # brow
        material[front & ((x - side * 0.32) ** 2 + (z - 0.11) ** 2 < 0.05 ** 2)] = 1          # iris
    material[front & ((x / 0.2) ** 2 + ((z + 0.415) / 0.09) ** 2 < 1)] = 2                     # lips
    mesh.face_attributes["material"] = material
    return mesh


def _head() -> tuple[trimesh.Trimesh, np.ndarray]:
    """The sculpted head and the unit sphere's points it was displaced from."""
    sphere = trimesh.creation.icosphere(subdivisions=5)
    v = sphere.vertices
    x, z, front = v[:, 0], v[:, 2], np.clip(-v[:, 1], 0.0, 1.0)
    face = (sum(_bump(x, z, sx_ * 0.32, 0.12, 0.13, 0.11, -0.14) for sx_ in (-1, 1))    # eye sockets
            + sum(_bump(x, z, sx_ * 0.32, 0.11, 0.07, 0.06, 0.09) for sx_ in (-1, 1))   # eyeballs
            + _bump(x, z, 0.0, 0.33, 0.38, 0.05, 0.07)                                   # brow ridge
            + _bump(x, z, 0.0, -0.02, 0.07, 0.16, 0.22) + _bump(x, z, 0.0, -0.15, 0.1, 0.05, 0.06)  # nose
            + _bump(x, z, 0.0, -0.36, 0.2, 0.05, 0.06) + _bump(x, z, 0.0, -0.47, 0.17, 0.045, 0.05)  # lips
            + _bump(x, z, 0.0, -0.415, 0.2, 0.015, -0.05)                               # mouth groove
            + _bump(x, z, 0.0, -0.68, 0.18, 0.09, 0.06))                                 # chin
    side = np.clip(np.abs(x), 0.0, 1.0)
    ears = _bump(v[:, 1], z, 0.05, 0.05, 0.12, 0.2, 0.16) * side ** 4
    radius = 1.0 + 1.8 * face * front + ears
    out = v * radius[:, None] * np.array([0.82, 0.92, 1.08])
    return trimesh.Trimesh(out, sphere.faces, process=False), np.asarray(v)


def gourd() -> trimesh.Trimesh:
    sphere = trimesh.creation.icosphere(subdivisions=5)
    v = sphere.vertices
    phi, polar = np.arctan2(v[:, 1], v[:, 0]), np.arccos(np.clip(v[:, 2], -1.0, 1.0))
    poles = np.sin(polar) ** 0.5  # the grooves fade into the poles
    grooves = -0.12 * np.exp(-np.sin(5 * phi) ** 2 / 0.2) * poles
    top = -0.12 * np.exp(-(polar / 0.35) ** 2) + 0.45 * np.exp(-(polar / 0.11) ** 2)  # dimple, stem
    out = v * (1.0 + grooves + top)[:, None] * np.array([1.0, 1.0, 0.72])
    return trimesh.Trimesh(out, sphere.faces, process=False)
