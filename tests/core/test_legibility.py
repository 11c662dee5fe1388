"""Legibility measure against closed forms: a sphere's silhouette circle, a cube's projected
edges, a box's outline in front of another, and path lengths of known curves."""
import math

import numpy as np
import pytest
import torch
import trimesh
from scipy import ndimage

from core.camera import orbit_camera
from core.guidance.raycast import raycast
from core.training.metrics import (contour_pixels, feature_pixels, legibility, object_diameter,
                          piece_lengths, visible_ink, visible_strokes)
from core.vector.paths import VectorArt
from core.vector.svg import to_svg

SIZE = 256
HEAD = f'<svg xmlns="http://www.w3.org/2000/svg" width="{SIZE}" height="{SIZE}" viewBox="0 0 {SIZE} {SIZE}">'
INK = 'fill="none" stroke="#000000" stroke-width="1.5" stroke-linecap="round"'


def front_camera():
    """On +X at 3.5, looking at the origin (the first test view)."""
    return orbit_camera(3.5, 0.0, 90.0, 0.55, SIZE, SIZE)


def svg(*elements: str) -> str:
    return "\n".join([HEAD, *elements, "</svg>"])


def path(d: str, visible: bool = True, extra: str = "") -> str:
    return f'<path d="{d}" data-visible="{str(visible).lower()}" {INK}{extra}/>'


def circle_d(cx: float, cy: float, r: float, n: int = 256) -> str:
    t = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    pts = [f"{cx + r * math.cos(a):.3f} {cy + r * math.sin(a):.3f}" for a in t]
    return "M" + "L".join(pts) + "Z"


def segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of ``points (N, 2)`` to the segment a-b."""
    t = np.clip((points - a) @ (b - a) / ((b - a) @ (b - a)), 0.0, 1.0)
    return np.linalg.norm(points - (a + t[:, None] * (b - a)), axis=1)


def pixel_centres(mask: np.ndarray) -> np.ndarray:
    y, x = np.nonzero(mask)
    return np.stack([x + 0.5, y + 0.5], axis=1)


@pytest.fixture(scope="module")
def ball():
    """A sphere of radius 0.5 at the origin and its silhouette radius (px) in front_camera."""
    cam = front_camera()
    radius_px = cam.focal * math.tan(math.asin(0.5 / 3.5))
    return trimesh.creation.icosphere(subdivisions=4, radius=0.5), cam, radius_px


def test_silhouette_circle_is_recalled_and_precise(ball):
    mesh, cam, r = ball
    out = legibility([svg(path(circle_d(128, 128, r)))], mesh, [cam])
    assert out["contour_recall"] > 0.97 and out["precision"] > 0.97


def test_sphere_contour_is_its_rim_and_the_band_where_depth_jumps(ball):
    """Contour pixels fill the rim inwards to where neighbouring pixels' depths differ by 2%
    of the diameter (1 here): orthographically, where the slope s / sqrt(R^2 - s^2) exceeds
    0.02 / (the pixel's footprint)."""
    mesh, cam, r = ball
    contour = contour_pixels(raycast(mesh, cam), object_diameter(mesh))
    rho = np.linalg.norm(pixel_centres(contour) - 128.0, axis=1)
    footprint = 3.5 / cam.focal
    k = 0.02 / footprint
    inner = 0.5 * k / math.hypot(1.0, k) / footprint
    assert rho.max() == pytest.approx(r, abs=1.0)
    assert rho.min() == pytest.approx(inner, abs=1.5)


def test_shifted_circle_misses(ball):
    mesh, cam, r = ball
    out = legibility([svg(path(circle_d(148, 128, r)))], mesh, [cam])
    # Only near the two crossings: about (2 / pi) asin(5 / 20) of either circle.
    assert out["contour_recall"] < 0.25 and out["precision"] < 0.25


def test_dash_share_pools_pieces_over_views(ball):
    mesh, cam, r = ball
    dashes = [path(f"M{20 + 10 * i} 20L{22 + 10 * i} 20") for i in range(3)]
    long = [path(f"M20 {200 + 10 * i}L60 {200 + 10 * i}") for i in range(3)]
    out = legibility([svg(*dashes, long[0]), svg(*long[1:])], mesh, [cam, cam])
    assert [v["dash_share"] for v in out["views"]] == [0.75, 0.0]
    assert out["dash_share"] == pytest.approx(3 / 6)
    assert legibility([svg(*dashes)], mesh, [cam])["dash_share"] == 1.0
    assert legibility([svg(*long)], mesh, [cam])["dash_share"] == 0.0


def test_hidden_pieces_are_ignored_and_every_visible_group_counts(ball):
    mesh, cam, r = ball
    circle = path(circle_d(128, 128, r), extra=' data-path="0"')
    hidden = [path(f"M40 {y}L216 {y}", visible=False, extra=' data-path="1" opacity="0.2"')
              for y in range(60, 200, 8)]
    contours = '<g id="contours">' + path("M10 250L250 250") + "</g>"
    drawn = svg(circle, *hidden, contours)
    assert np.array_equal(visible_ink(drawn), visible_ink(svg(circle, contours)))
    assert visible_ink(drawn)[249, 10:250].all()
    assert len(piece_lengths(drawn)) == 2
    assert visible_strokes(drawn) == 1
    view = legibility([drawn], mesh, [cam])["views"][0]
    assert view["ink_pixels"] == visible_ink(drawn).sum()
    assert view["precise"] == visible_ink(svg(circle)).sum()  # the group's line is far from features


def test_piece_lengths_of_known_curves():
    kappa = 4.0 / 3.0 * math.tan(math.pi / 8)  # quarter circle of radius 100 as one cubic
    quarter = f"M100 0C100 {100 * kappa} {100 * kappa} 100 0 100"
    lengths = piece_lengths(svg(path("M0 0C1 0 2 0 3 0"), path(quarter), path("M0 0 3 0 3 4Z")))
    assert lengths == pytest.approx([3.0, 50 * math.pi, 12.0], abs=0.05)
    with pytest.raises(ValueError, match="'a'"):
        piece_lengths(svg(path("M0 0a5 5 0 0 1 10 0")))


def test_piece_lengths_of_an_exported_straight_stroke():
    cam = front_camera()
    a, b = np.array([0.0, -0.6, -0.2]), np.array([0.4, 0.5, 0.3])
    art = VectorArt(torch.as_tensor(np.linspace(a, b, 4)[None]), "sketch", stroke_width=1.5)
    xy, _ = cam.project(np.stack([a, b]))
    length = float(np.linalg.norm(xy[1] - xy[0]))
    assert piece_lengths(to_svg(art, cam)) == pytest.approx([length], abs=0.3)
    halves = np.arange(32) < 16  # first half shown, second hidden
    shown = piece_lengths(to_svg(art, cam, visible=halves[None]))
    assert len(shown) == 1 and 0.3 * length < shown[0] < 0.7 * length


def test_cube_creases_lie_on_its_inner_edges_and_contours_on_its_outline():
    cube = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    cam = orbit_camera(3.5, 45.0, 60.0, 0.55, SIZE, SIZE)
    hits = raycast(cube, cam)
    diameter = object_diameter(cube)
    assert diameter == pytest.approx(math.sqrt(3.0))
    contour = contour_pixels(hits, diameter)
    creases = feature_pixels(hits, diameter) & ~contour
    assert contour.any() and not (contour & ndimage.binary_erosion(hits.mask, iterations=2)).any()
    corner = np.array([0.5, 0.5, 0.5])
    ends = [corner * s for s in (np.array([-1, 1, 1]), np.array([1, -1, 1]), np.array([1, 1, -1]))]
    xy, _ = cam.project(np.stack([corner, *ends]))
    crease_xy = pixel_centres(creases)
    near_edge = np.min([segment_distance(crease_xy, xy[0], xy[k]) for k in (1, 2, 3)], axis=0)
    assert near_edge.max() < 1.5
    for k in (1, 2, 3):  # every inner edge is drawn along its length
        for t in np.linspace(0.1, 0.9, 9):
            p = xy[0] + t * (xy[k] - xy[0])
            assert np.linalg.norm(crease_xy - p, axis=1).min() < 1.5


def box(extents, centre) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=extents, transform=trimesh.transformations.translation_matrix(centre))


@pytest.mark.parametrize("gap, drawn", [(1.3, True), (0.01, False)])
def test_depth_jumps_over_two_percent_of_the_diameter_are_contours(gap, drawn):
    """A small box in front of a large one: its outline is a contour over the large box
    when its front lies ``gap`` before the large box's front (2% of the diameter is ~0.05)."""
    back = box((0.2, 1.6, 1.6), (-0.9, 0.0, 0.0))
    front = box((0.2, 0.4, 0.4), (-0.9 + 0.1 + gap - 0.1, 0.0, 0.0))
    scene = trimesh.util.concatenate([back, front])
    cam = front_camera()
    hits = raycast(scene, cam)
    contour = contour_pixels(hits, object_diameter(scene))
    inside = contour & ndimage.binary_erosion(hits.mask, iterations=4)
    if not drawn:
        assert not inside.any() and contour.any()
        return
    face_x = -0.8 + gap
    corners = np.array([[face_x, y, z] for y, z in ((-0.2, -0.2), (0.2, -0.2), (0.2, 0.2), (-0.2, 0.2))])
    xy, _ = cam.project(corners)
    found = pixel_centres(inside)
    outline = np.min([segment_distance(found, xy[k], xy[(k + 1) % 4]) for k in range(4)], axis=0)
    assert outline.max() < 1.5
    side = float(np.linalg.norm(xy[1] - xy[0]))
    assert len(found) == pytest.approx(4 * side, rel=0.1)


def test_empty_drawing_recalls_nothing_and_has_no_precision(ball):
    mesh, cam, _ = ball
    out = legibility([svg()], mesh, [cam])
    assert out["contour_recall"] == 0.0 and out["precision"] is None and out["dash_share"] is None
    with pytest.raises(ValueError, match="one SVG per camera"):
        legibility([svg(), svg()], mesh, [cam])


def test_stroke_measures_tell_a_stroke_on_an_inner_crease_from_one_on_the_outline():
    """A box seen from above a corner: its vertical front edge is an inner crease, its top
    back edges are outline. A stroke on the inner edge adds to the contour layer (no
    redundancy, its crease recalled, all ink precise); one on the outline only repeats it."""
    from core.guidance.mesh import MeshGuidance
    from core.training.metrics import stroke_legibility
    from core.training.trainer import GenerateConfig
    from core.visibility.contours import contour_layer

    guidance = MeshGuidance(trimesh.creation.box((1.0, 1.0, 1.0)))
    h = 1.0 / math.sqrt(3.0)  # the normalised box's half side
    cam = orbit_camera(3.5, 45.0, 60.0, 0.55, 128, 128)
    layer = contour_layer(guidance, GenerateConfig())(cam)

    def scored(a, b):
        line = torch.tensor(np.linspace(a, b, 4)[None], dtype=torch.float32) * h
        svg = to_svg(VectorArt(line, "sketch", stroke_width=1.5), cam, contours=layer, contour_width=2.25)
        return stroke_legibility([svg], guidance.mesh, [cam])

    inner = scored([1.0, 1.0, -0.9], [1.0, 1.0, 0.9])     # the edge nearest the camera
    outline = scored([-0.1, -1.0, 1.0], [1.0, -1.0, 1.0])  # half a top back edge: outline
    assert inner["redundancy"] < 0.05 and inner["stroke_precision"] > 0.95
    assert 0.0 < inner["inner_recall"] < 1.0  # one of the three inner edges
    assert outline["redundancy"] > 0.95 and outline["inner_recall"] == 0.0


def test_a_materials_border_is_an_inner_feature_where_it_projects():
    """A sphere painted on one side of a great circle whose plane holds the eye (a UV
    sphere's meridians at longitudes 0 and 180, the camera on +X): the border projects to
    the image's middle column, so its pixels are that column down the disc; unpainted, the
    sphere has no inner feature at all."""
    from core.training.metrics.legibility import group_pixels, inner_pixels

    sphere = trimesh.creation.uv_sphere(count=[64, 64])
    groups = (sphere.triangles_center[:, 1] > 0).astype(int)
    cam = front_camera()
    hits = raycast(sphere, cam)
    border = group_pixels(hits, groups)
    x0 = float(cam.project(np.zeros((1, 3)))[0][0, 0])  # the centre's column (pixel centres at + 0.5)
    rows, cols = np.nonzero(border)
    assert np.all(np.abs(cols + 0.5 - x0) <= 1.0)
    height = hits.mask[:, int(x0)].sum()
    assert 0.9 * height <= len(np.unique(rows)) <= height
    diameter = object_diameter(sphere)
    smooth = raycast(sphere, cam, smooth_angle=40.0)
    assert not inner_pixels(hits, smooth, diameter).any()
    inner = inner_pixels(hits, smooth, diameter, groups=groups)
    assert inner.any() and not (inner & ~border).any()  # the border away from the outline


def segment_ink(shape, segments, half_width: float = 1.0) -> np.ndarray:
    """(H, W) bool: pixels whose centres lie within ``half_width`` of one of ``segments``."""
    h, w = shape
    y, x = np.mgrid[0:h, 0:w]
    centres = np.stack([x.ravel() + 0.5, y.ravel() + 0.5], axis=1)
    near = np.min([segment_distance(centres, a, b) for a, b in segments], axis=0) <= half_width
    return near.reshape(shape)


@pytest.fixture(scope="module")
def corner_box():
    """A unit box seen from above its corner (0.5, 0.5, 0.5) and the projections of that
    corner's three edges, its inner creases."""
    cube = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    cam = orbit_camera(3.5, 45.0, 60.0, 0.55, 128, 128)
    corner = np.array([0.5, 0.5, 0.5])
    ends = [corner * s for s in (np.array([-1, 1, 1]), np.array([1, -1, 1]), np.array([1, 1, -1]))]
    xy, _ = cam.project(np.stack([corner, *ends]))
    return cube, cam, [(xy[0], xy[k]) for k in (1, 2, 3)]


def test_ink_on_a_boxs_inner_creases_recalls_them(corner_box):
    """Ink drawn on the three projected inner edges recalls all of the box's inner pixels
    (a box has no ridge and no other crease) and is all precise; ink on one edge recalls
    that edge's part of them: the two edges mirrored by the view's symmetry plane (x = y)
    recall the same share, and the three shares add up to the whole (a little more: the
    pixels near the corner are within 3 px of two edges); no ink recalls nothing."""
    from core.training.metrics.legibility import ink_legibility

    cube, cam, edges = corner_box
    shape = (cam.height, cam.width)
    every = ink_legibility([segment_ink(shape, edges)], cube, [cam])
    assert every["inner_recall"] > 0.97 and every["stroke_precision"] == 1.0
    shares = [ink_legibility([segment_ink(shape, [edge])], cube, [cam])["inner_recall"] for edge in edges]
    assert shares[0] == pytest.approx(shares[1], abs=0.02)
    assert min(shares) > 0.25 and 1.0 <= sum(shares) <= 1.2
    empty = ink_legibility([np.zeros(shape, dtype=bool)], cube, [cam])
    assert empty["inner_recall"] == 0.0 and empty["stroke_precision"] is None
    with pytest.raises(ValueError, match="one ink mask per camera"):
        ink_legibility([], cube, [cam])
    with pytest.raises(ValueError, match="ink mask of"):
        ink_legibility([np.zeros((64, 64), dtype=bool)], cube, [cam])


def test_stroke_measures_are_the_ink_measures_of_the_strokes_visible_ink():
    """``stroke_legibility`` of an SVG with strokes and a contour layer scores, for inner
    recall and precision, exactly the strokes' visible ink as ``ink_legibility`` does, over
    two views pooled, and for the drawing's two the ink of strokes and layer together."""
    from core.guidance.mesh import MeshGuidance
    from core.training.metrics.legibility import ink_legibility, stroke_legibility
    from core.training.trainer import GenerateConfig
    from core.visibility.contours import contour_layer

    guidance = MeshGuidance(trimesh.creation.box((1.0, 1.0, 1.0)))
    cams = [orbit_camera(3.5, 45.0, 60.0, 0.55, 128, 128), orbit_camera(3.5, 135.0, 60.0, 0.55, 128, 128)]
    layer = contour_layer(guidance, GenerateConfig())
    line = torch.tensor(np.linspace([1.0, 1.0, -0.9], [1.0, 1.0, 0.9], 4)[None], dtype=torch.float32) / math.sqrt(3)
    art = VectorArt(line, "sketch", stroke_width=1.5)
    svgs = [to_svg(art, cam, contours=layer(cam), contour_width=2.25) for cam in cams]
    strokes = stroke_legibility(svgs, guidance.mesh, cams)
    inks = ink_legibility([visible_ink(s, 0.25, "strokes") for s in svgs], guidance.mesh, cams)
    assert strokes["stroke_ink"] > 0 and 0.0 < strokes["inner_recall"] < 1.0
    assert {k: strokes[k] for k in inks} == inks
    # The whole drawing's two (strokes and layer) are the ink measures of all its visible ink.
    drawing = ink_legibility([visible_ink(s, 0.25) for s in svgs], guidance.mesh, cams)
    assert (strokes["drawing_inner_recall"], strokes["drawing_precision"]) == (
        drawing["inner_recall"], drawing["stroke_precision"])
    assert strokes["drawing_inner_recall"] >= strokes["inner_recall"] and drawing["stroke_ink"] > inks["stroke_ink"]
