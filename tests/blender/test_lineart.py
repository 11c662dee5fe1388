"""Blender's Line Art as the benchmarks render it (``dev.lineart.render_lineart``): ink on a
box's projected edges, creases by the angle between the faces' normals, material borders.

Oracles: Blender's own Line Art, against ``core.camera``'s projection of the box's corners
and the ray-cast disc of a sphere."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy import ndimage

from core.camera import orbit_camera
from core.guidance.raycast import raycast
from dev.lineart import lineart_ink, render_lineart

CORNERS = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])


def distance_to_segments(points: np.ndarray, segments) -> np.ndarray:
    """Distance of each of ``points (N, 2)`` to the nearest of ``segments`` ((a, b) pairs)."""
    out = []
    for a, b in segments:
        t = np.clip((points - a) @ (b - a) / ((b - a) @ (b - a)), 0.0, 1.0)
        out.append(np.linalg.norm(points - (a + t[:, None] * (b - a)), axis=1))
    return np.min(out, axis=0)


def ink_centres(ink: np.ndarray) -> np.ndarray:
    y, x = np.nonzero(ink)
    return np.stack([x + 0.5, y + 0.5], axis=1)


@pytest.fixture(scope="module")
def corner_view():
    """A unit box seen from above its corner (0.5, 0.5, 0.5): the camera and the
    projections of its edges, the outline (the six not at the near or the far corner),
    the inner ones (the near corner's three) and the hidden ones (the far corner's)."""
    cam = orbit_camera(3.5, 45.0, 60.0, 0.55, 128, 128)
    xy, _ = cam.project(CORNERS)
    edges = [(i, j) for i in range(8) for j in range(i + 1, 8) if np.abs(CORNERS[i] - CORNERS[j]).sum() == 1.0]
    near, far = 7, 0  # (0.5, 0.5, 0.5) and (-0.5, -0.5, -0.5)
    outline = [(xy[i], xy[j]) for i, j in edges if near not in (i, j) and far not in (i, j)]
    inner = [(xy[i], xy[j]) for i, j in edges if near in (i, j)]
    hidden = [(xy[i], xy[j]) for i, j in edges if far in (i, j)]
    return cam, outline, inner, hidden


def drawn_along(ink: np.ndarray, segment, tolerance: float = 1.5) -> bool:
    """Whether ``ink`` lies within ``tolerance`` px of every tenth of ``segment``."""
    centres = ink_centres(ink)
    a, b = segment
    return all(np.linalg.norm(centres - (a + t * (b - a)), axis=1).min() < tolerance
               for t in np.linspace(0.1, 0.9, 9))


def test_line_art_draws_a_boxs_projected_edges(corner_view):
    cam, outline, inner, hidden = corner_view
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    image = render_lineart(box, cam, 2.0)
    assert image.mode == "RGB" and image.size == (cam.width, cam.height)
    ink = lineart_ink(box, cam, 2.0)
    assert distance_to_segments(ink_centres(ink), outline + inner).max() < 2.5
    assert all(drawn_along(ink, edge) for edge in outline + inner)
    assert not any(drawn_along(ink, edge) for edge in hidden)


@pytest.mark.parametrize("crease_deg, drawn", [(80.0, True), (100.0, False)])
def test_a_crease_is_where_the_faces_normals_differ_by_more_than_crease_deg(corner_view, crease_deg, drawn):
    """The box's faces meet with normals 90 degrees apart: creases at 80, none at 100 (the
    outline is drawn either way)."""
    cam, outline, inner, _ = corner_view
    ink = lineart_ink(trimesh.creation.box(extents=(1.0, 1.0, 1.0)), cam, 2.0, crease_deg=crease_deg)
    assert all(drawn_along(ink, edge) for edge in outline)
    assert [drawn_along(ink, edge) for edge in inner] == [drawn] * 3


def test_material_borders_are_drawn_with_groups():
    """A sphere painted on one side of the great circle whose plane holds the eye (a UV
    sphere's meridians at longitudes 0 and 180, the camera on +X): with the groups Line Art
    draws the border down the image's middle column; without them nothing inside the disc
    (its facets meet at under 6 degrees, no crease)."""
    sphere = trimesh.creation.uv_sphere(count=[64, 64])
    groups = (sphere.triangles_center[:, 1] > 0).astype(int)
    cam = orbit_camera(3.5, 0.0, 90.0, 0.55, 128, 128)
    inside = ndimage.binary_erosion(raycast(sphere, cam).mask, iterations=4)
    assert not (lineart_ink(sphere, cam, 2.0) & inside).any()
    border = lineart_ink(sphere, cam, 2.0, groups=groups) & inside
    x0 = float(cam.project(np.zeros((1, 3)))[0][0, 0])
    rows, cols = np.nonzero(border)
    assert np.all(np.abs(cols + 0.5 - x0) <= 2.0)
    assert len(np.unique(rows)) >= 0.9 * inside[:, int(x0)].sum()
