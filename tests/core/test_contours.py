"""core.visibility.contours: the visible occluding contours against closed forms and exact ray casts."""
import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from core.camera import Camera
from core.guidance.lines import DEPTH_TOL, hits_from_depth, silhouette_lines
from core.guidance.raycast import raycast
from core.training.metrics import contour_pixels, object_diameter
from core.vector.paths import random_init
from core.vector.svg import to_svg, to_svg_sequence
from core.visibility.contours import ContourExtractor, depth_contours, fit_cubics, fit_paths, layer_extractor, sample_cubics
from core.guidance.edge_chains import smooth_along
from core.visibility.contours.polylines import _join

SIZE = 256
FOV = 0.6
NS = "{http://www.w3.org/2000/svg}"


def camera(eye, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)):
    return Camera.look_at(eye, target, up, FOV, SIZE, SIZE)


def points_of(paths, k=64):
    return np.concatenate([sample_cubics(c, k).reshape(-1, 2) for c in paths])


def closed(path):
    return bool(np.allclose(path[-1, 3], path[0, 0]))


def distance_to_polyline(points, line):
    a, ab = line[:-1], np.diff(line, axis=0)
    t = np.clip(np.einsum("nsk,sk->ns", points[:, None] - a, ab) / np.maximum((ab * ab).sum(1), 1e-18), 0, 1)
    return np.linalg.norm(points[:, None] - (a + t[..., None] * ab), axis=-1).min(1)


def distance_to_pixels(points, mask):
    """Distance of each point to the nearest pixel square of ``mask`` (0 inside one)."""
    centres = np.argwhere(mask)[:, ::-1] + 0.5
    near = cKDTree(centres).query(points, k=8)[1]
    gap = np.maximum(np.abs(points[:, None] - centres[near]) - 0.5, 0.0)
    return np.linalg.norm(gap, axis=-1).min(1)


def exact_contour_pixels(extractor, cam):
    return silhouette_lines(raycast(extractor.caster, cam), cam.eye, caster=extractor.caster)


def assert_matches_ray_cast(extractor, cam, paths, recall_px=1.5, recall=0.99):
    """Every fitted point within 1 px of the exact contour pixels, and nearly every such
    pixel within ``recall_px`` of a fitted point. Points in the image's outer pixel ring are
    left out: the reference marks no pair that leaves the image."""
    exact = exact_contour_pixels(extractor, cam)
    pts = points_of(paths)
    pts = pts[np.all((pts >= 1) & (pts <= SIZE - 1), axis=1)]
    assert distance_to_pixels(pts, exact).max() <= 1.0
    curve = points_of(paths, 1024)  # dense: within ~0.1 px of the curves
    near = cKDTree(curve).query(np.argwhere(exact)[:, ::-1] + 0.5)[0] <= recall_px
    assert near.mean() >= recall


def assert_fits_polylines(extractor, cam, tol=0.5):
    polylines = extractor.polylines(cam)
    for (line, is_closed), path in zip(polylines, extractor.fit(polylines)):
        line = np.vstack([line, line[:1]]) if is_closed else line
        assert distance_to_polyline(sample_cubics(path, 64).reshape(-1, 2), line).max() <= tol


@pytest.fixture(scope="module")
def sphere():
    return ContourExtractor(trimesh.creation.icosphere(5, radius=1.0))


@pytest.fixture(scope="module")
def torus():
    return ContourExtractor(trimesh.creation.torus(1.0, 0.35, major_sections=128, minor_sections=48))


def test_sphere_is_one_circle_of_the_closed_form_radius(sphere):
    d = 4.0
    cam = camera((0.0, -d, 0.0))
    paths = sphere(cam)
    assert len(paths) == 1 and closed(paths[0])
    pts = points_of(paths)
    radius = cam.focal * 1.0 / math.sqrt(d * d - 1.0)
    r = np.linalg.norm(pts - SIZE / 2, axis=1)
    assert np.abs(r - radius).max() < 0.5
    # ... all the way round: no gap in angle wider than a couple of pixels of arc.
    dense = points_of(paths, 512) - SIZE / 2
    angle = np.sort(np.arctan2(dense[:, 1], dense[:, 0]))
    gaps = np.diff(np.r_[angle, angle[0] + 2 * np.pi])
    assert gaps.max() * radius < 2.0


def test_sphere_off_centre_matches_ray_cast(sphere):
    cam = camera((1.5, -3.5, 1.0), target=(0.4, 0.0, -0.3))
    paths = sphere(cam)
    assert len(paths) == 1 and closed(paths[0])
    assert_matches_ray_cast(sphere, cam, paths)


def test_torus_from_above_is_two_circles(torus):
    d, major, minor = 4.0, 1.0, 0.35
    cam = camera((0.0, 0.0, d), up=(0.0, 1.0, 0.0))
    paths = torus(cam)
    assert len(paths) == 2 and all(closed(p) for p in paths)
    # Tangents from the eye to the tube's cross-section circle, rotated about the axis.
    axis_angle, half = math.atan2(major, d), math.asin(minor / math.hypot(major, d))
    expected = [cam.focal * math.tan(axis_angle + s * half) for s in (-1, 1)]  # hole, rim
    radii = sorted((np.linalg.norm(points_of([p]) - SIZE / 2, axis=1) for p in paths), key=np.mean)
    for r, radius in zip(radii, expected):
        assert np.abs(r - radius).max() < 0.5


def test_torus_from_the_side_has_its_known_silhouette(torus):
    d, major, minor = 4.0, 1.0, 0.35
    cam = camera((d, 0.0, 0.0))
    paths = torus(cam)
    pts = points_of(paths) - SIZE / 2
    outer = major + minor  # the widest ring, tangent from the eye
    width = cam.focal * outer / math.sqrt(d * d - outer * outer)
    # The near tube's cross-section sets the height at the centre column.
    height = cam.focal * minor / math.sqrt((d - major) ** 2 - minor * minor)
    assert abs(np.abs(pts[:, 0]).max() - width) < 0.5
    assert abs(np.abs(pts[:, 1]).max() - height) < 0.5
    assert_matches_ray_cast(torus, cam, paths)


def test_oblique_torus_with_t_junctions_matches_ray_cast(torus):
    cam = camera((2.6, -2.2, 1.6))
    paths = torus(cam)
    assert len(paths) >= 2
    assert_matches_ray_cast(torus, cam, paths)
    assert_fits_polylines(torus, cam)


def test_cube_from_a_corner_is_its_outline_hexagon_only():
    cube = ContourExtractor(trimesh.creation.box(extents=(1.0, 1.0, 1.0)))
    cam = camera((2.5, 2.2, 2.0))
    paths = cube(cam)
    assert len(paths) == 1 and closed(paths[0]) and len(paths[0]) == 6
    corners = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
    xy = cam.project(corners)[0]
    # The outline: the 6 corners that are neither the nearest nor the farthest one.
    outline = [i for i, c in enumerate(corners) if abs(c.sum()) < 1.0]
    hexagon = xy[outline][np.argsort(np.arctan2(*(xy[outline] - xy[outline].mean(0)).T[::-1]))]
    ends = paths[0][:, 0]
    assert cKDTree(ends).query(hexagon)[0].max() < 0.05
    pts = points_of(paths)
    assert distance_to_polyline(pts, np.vstack([hexagon, hexagon[:1]])).max() < 0.05
    # No inner edge: nothing near the projected near corner, where three of them meet.
    near_corner = xy[np.argmax(corners.sum(1))]
    assert np.linalg.norm(pts - near_corner, axis=1).min() > 20.0


@pytest.mark.parametrize("depth_tol", [DEPTH_TOL, 0.0], ids=["drawn-as-ray-cast", "ray-tests-only"])
def test_sphere_behind_a_box_loses_the_hidden_part_of_its_contour(depth_tol):
    """Both rules hide contours: the ray test from the eye, and (by default) the pixel pair
    of the exact ray cast, which sees no step where the box hides the sphere's rim."""
    box = trimesh.creation.box(extents=(1.2, 0.2, 3.0))
    box.apply_translation((0.0, -2.0, 0.0))
    sphere = trimesh.creation.icosphere(4, radius=1.0)
    both = ContourExtractor(trimesh.util.concatenate([sphere, box]), depth_tol=depth_tol)
    d = 6.0
    cam = camera((0.0, -d, 0.0))
    paths = both(cam)
    pts = points_of(paths) - SIZE / 2
    radius = cam.focal / math.sqrt(d * d - 1.0)
    on_circle = np.abs(np.linalg.norm(pts, axis=1) - radius) < 0.5
    box_half_width = cam.focal * 0.6 / (d - 2.1)  # the box's front face
    # Both arcs are there, and neither reaches behind the box.
    assert (pts[on_circle, 0] < -box_half_width - 2).any() and (pts[on_circle, 0] > box_half_width + 2).any()
    assert np.abs(pts[on_circle, 0]).min() > box_half_width - 0.5
    # And every fitted point lies on a contour the exact ray cast draws.
    assert_matches_ray_cast(both, cam, paths)


def test_bumpy_mesh_curves_fit_their_polylines_and_match_ray_cast():
    mesh = trimesh.creation.icosphere(5, radius=1.0)
    v = mesh.vertices
    mesh.vertices = v * (1.0 + 0.12 * np.sin(5 * v[:, :1]) * np.cos(4 * v[:, 1:2]) * np.sin(3 * v[:, 2:]))[:, :1]
    bumpy = ContourExtractor(mesh)
    for eye in ((0.0, -3.5, 0.5), (2.0, 2.5, -1.2)):
        cam = camera(eye)
        assert_fits_polylines(bumpy, cam)
        assert_matches_ray_cast(bumpy, cam, bumpy(cam), recall=0.97)


def test_the_layer_also_draws_the_measures_depth_steps():
    """``layer_extractor`` marks a contour where the pixel pair across it steps in depth by
    2% of the object's size (the legibility measure's contour pixels, ``core.training.metrics``) as
    well as by the tangent-plane rule: on folds seen nearly edge-on it recalls more of the
    measure's pixels, and each drawn point stays within 1 px of a pixel one rule marks."""
    mesh = trimesh.creation.icosphere(5, radius=1.0)
    v = mesh.vertices
    mesh.vertices = v * (1.0 + 0.12 * np.sin(5 * v[:, :1]) * np.cos(4 * v[:, 1:2]) * np.sin(3 * v[:, 2:]))[:, :1]
    plain, layer = ContourExtractor(mesh, min_length_px=4.0), layer_extractor(mesh)
    cam = camera((2.0, 2.5, -1.2))
    hits = raycast(plain.caster, cam)
    measure = contour_pixels(hits, object_diameter(mesh))
    either = measure | silhouette_lines(hits, cam.eye, caster=plain.caster)
    recall = []
    for extractor in (plain, layer):
        paths = extractor(cam)
        pts = points_of(paths)
        pts = pts[np.all((pts >= 1) & (pts <= SIZE - 1), axis=1)]
        assert distance_to_pixels(pts, either).max() <= 1.0
        curve = cKDTree(points_of(paths, 1024))
        recall.append((curve.query(np.argwhere(measure)[:, ::-1] + 0.5)[0] <= 1.5).mean())
    assert recall[1] >= recall[0] + 0.01


def test_open_mesh_boundary_is_a_contour():
    plane = trimesh.Trimesh([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], [[0, 1, 2], [0, 2, 3]])
    cam = camera((0.3, -0.2, 4.0), up=(0.0, 1.0, 0.0))
    paths = ContourExtractor(plane)(cam)
    square = cam.project(np.asarray(plane.vertices, dtype=np.float64))[0]
    assert len(paths) == 1 and closed(paths[0]) and len(paths[0]) == 4
    assert distance_to_polyline(points_of(paths), np.vstack([square, square[:1]])).max() < 0.05


def test_contours_follow_the_camera_and_repeat_exactly(torus):
    a, b = camera((2.6, -2.2, 1.6)), camera((2.2, -2.6, 1.6))
    first, again, moved = torus(a), torus(a), torus(b)
    assert all(np.array_equal(p, q) for p, q in zip(first, again)) and len(first) == len(again)
    assert not (len(first) == len(moved) and all(p.shape == q.shape and np.allclose(p, q)
                                                 for p, q in zip(first, moved)))


def test_nothing_in_view_gives_no_paths(sphere):
    behind = Camera.look_at((0.0, -4.0, 0.0), (0.0, -8.0, 0.0), (0.0, 0.0, 1.0), FOV, SIZE, SIZE)
    assert sphere(behind) == []


@pytest.mark.parametrize("tol", [0.2, 0.5])
def test_fit_cubics_stays_within_tolerance_and_keeps_corners(tol):
    rng = np.random.default_rng(0)
    t = np.linspace(0, 3 * np.pi, 300)
    wiggle = np.c_[40 * t, 60 * np.sin(t) + 0.2 * rng.standard_normal(len(t))]
    square = np.array([[0, 0], [100, 0], [100, 100], [0, 100]], dtype=float)
    fitted_wiggle, fitted_square = fit_paths([(wiggle, False), (square, True)], tol)
    assert distance_to_polyline(sample_cubics(fitted_wiggle, 64).reshape(-1, 2), wiggle).max() <= tol
    assert len(fitted_square) == 4 and closed(fitted_square)
    assert cKDTree(fitted_square[:, 0]).query(square)[0].max() < 1e-9
    theta = np.linspace(0.0, 2 * np.pi, 200, endpoint=False)
    circle = np.c_[np.cos(theta), np.sin(theta)] * 100
    fitted_circle = fit_cubics(circle, tol, closed=True)
    assert len(fitted_circle) <= 8  # a cubic spans a quarter circle within 0.03 px here
    assert np.abs(np.linalg.norm(sample_cubics(fitted_circle, 64), axis=-1) - 100).max() <= tol


def test_svg_draws_contours_under_the_strokes(sphere):
    cam = camera((0.0, -4.0, 0.0))
    art = random_init(3)
    plain = to_svg(art, cam)
    contours = sphere(cam)
    svg = to_svg(art, cam, contours=contours, contour_width=2.0, contour_color="#3366cc")
    root = ET.fromstring(svg)
    children = list(root)
    group = root.find(f"{NS}g")
    assert group.get("id") == "contours"
    assert children.index(group) < min(children.index(p) for p in root.findall(f"{NS}path"))
    paths = group.findall(f"{NS}path")
    assert len(paths) == len(contours) == 1
    p = paths[0]
    assert p.get("data-visible") == "true" and p.get("fill") == "none"
    assert p.get("stroke") == "#3366cc" and p.get("stroke-width") == "2"
    assert p.get("stroke-linecap") == "round" and p.get("d").endswith("Z")
    numbers = np.array([float(x) for x in p.get("d").replace("M", " ").replace("C", " ")
                        .replace("Z", " ").split()]).reshape(-1, 2)
    assert np.allclose(numbers, np.r_[contours[0][:1, 0], contours[0][:, 1:].reshape(-1, 2)], atol=1e-3)
    # Without contours the document is what it was.
    assert to_svg(art, cam, contours=None) == plain and "contours" not in plain


def test_svg_sequence_takes_contours_per_camera_or_from_a_function(sphere, tmp_path):
    cams = [camera((0.0, -4.0, 0.0)), camera((0.0, -3.0, 0.0))]
    art = random_init(2)
    from_function = to_svg_sequence(art, cams, None, tmp_path / "f", contours=sphere)
    from_list = to_svg_sequence(art, cams, None, tmp_path / "l", contours=[sphere(c) for c in cams])
    for a, b in zip(from_function, from_list):
        assert a.read_text() == b.read_text() and 'id="contours"' in a.read_text()
    assert from_function[0].read_text() != from_function[1].read_text()
    with pytest.raises(ValueError):
        to_svg_sequence(art, cams, None, tmp_path / "x", contours=[[]])


def test_depth_map_contours_of_a_sphere_and_a_torus():
    """The splat path: contours traced from a front-layer depth map (here an exact one)."""
    ball = trimesh.creation.icosphere(5, radius=1.0)
    cam = camera((0.0, -4.0, 0.0))
    hits = raycast(ball, cam)
    paths = depth_contours(hits.depth, hits.mask, cam)
    assert len(paths) == 1 and closed(paths[0])
    r = np.linalg.norm(points_of(paths) - SIZE / 2, axis=1)
    # Lines are drawn on the object's side of the outline: up to a pixel inside it.
    assert np.all(r < cam.focal / math.sqrt(15.0) + 0.5) and np.all(r > cam.focal / math.sqrt(15.0) - 1.5)
    ring = trimesh.creation.torus(1.0, 0.35, major_sections=128, minor_sections=48)
    cam = camera((2.6, -2.2, 1.6))
    hits = raycast(ring, cam)
    paths = depth_contours(hits.depth, hits.mask, cam)
    flat = hits_from_depth(hits.depth, hits.mask, cam)
    lines = silhouette_lines(flat, cam.eye)
    # Every point within 1 px of a pixel stepping by half the threshold (the hysteresis)...
    assert distance_to_pixels(points_of(paths), silhouette_lines(flat, cam.eye, 0.5 * DEPTH_TOL)).max() <= 1.0
    # ...and the full threshold's pixels drawn.
    assert (cKDTree(points_of(paths, 1024)).query(np.argwhere(lines)[:, ::-1] + 0.5)[0] <= 1.5).mean() > 0.97


def test_depth_map_contour_whose_step_hovers_at_the_threshold_is_one_line():
    """Two planes facing the camera, the far one's step swinging smoothly between 1.5x and
    0.75x the threshold along the contour: without hysteresis the contour is dashes, with
    it one line down the whole step."""
    cam = Camera.look_at((0.0, -4.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), FOV, 64, 64)
    rows = np.arange(64)[:, None]
    step = (1.125 + 0.375 * np.cos(2.0 * np.pi * rows / 16.0)) * DEPTH_TOL
    depth = np.where(np.arange(64)[None, :] < 32, 4.0, 4.0 * (1.0 + step))
    mask = np.ones((64, 64), dtype=bool)
    dashes = depth_contours(depth, mask, cam, hysteresis=1.0)
    (line,) = depth_contours(depth, mask, cam)
    assert len(dashes) >= 3
    xy = points_of([line])
    assert xy[:, 1].min() < 4 and xy[:, 1].max() > 60 and np.abs(xy[:, 0] - 31.5).max() < 1.0


def _line(start, end, n=12):
    return np.linspace(start, end, n)


def test_dashes_of_one_line_join_across_the_reach_and_nothing_else_does():
    """Two collinear dashes 4 px apart join with a reach of 6 px (not without it); a corner's
    two arms 4 px apart and two parallel lines side by side (a double edge) never do."""
    dashes = [_line((0.0, 0.0), (10.0, 0.0)), _line((14.0, 0.0), (24.0, 0.0))]
    assert len(_join(dashes, 1.5)) == 2
    (joined, closed), = _join(dashes, 1.5, reach_px=6.0)
    assert not closed and np.ptp(joined[:, 0]) == 24.0
    corner = [_line((0.0, 0.0), (10.0, 0.0)), _line((12.0, 4.0), (12.0, 14.0))]
    assert len(_join(corner, 1.5, reach_px=6.0)) == 2
    side_by_side = [_line((0.0, 0.0), (10.0, 0.0)), _line((0.0, 3.0), (10.0, 3.0))]
    assert len(_join(side_by_side, 1.5, reach_px=6.0)) == 2


def test_smoothing_along_a_line_takes_out_its_wobble_and_keeps_its_ends():
    """A circle of radius 40 wobbling 1.5 px 31 times round (a period of 8.1 px): a Gaussian
    of 2 points (~2 px) along it leaves exp(-(2 pi / 8.1)^2 * 2^2 / 2) ~ 0.30 of the wobble;
    a closed loop stays closed, an open arc keeps its end points, a straight line stays on
    itself."""
    t = np.linspace(0.0, 2.0 * np.pi, 252)   # ~1 px apart
    r = 40.0 + 1.5 * np.sin(31.0 * t)
    loop = np.column_stack([r * np.cos(t), r * np.sin(t)])
    smooth = smooth_along(loop, True, 2.0)
    wobble = np.abs(np.hypot(*smooth.T) - 40.0).max()
    assert wobble < 0.35 * 1.5 and np.allclose(smooth[0], smooth[-1])
    arc = loop[:100]
    out = smooth_along(arc, False, 2.0)
    assert np.allclose(out[[0, -1]], arc[[0, -1]]) and np.abs(np.hypot(*out[8:-8].T) - 40.0).max() < 0.35 * 1.5
    straight = _line((0.0, 0.0), (30.0, 10.0), 40)
    np.testing.assert_allclose(smooth_along(straight, False, 2.0), straight, atol=1e-9)


def test_the_contour_layer_of_each_guidance_draws_its_training_silhouettes():
    """``contour_layer``: a mesh guidance gets its exact contours, a splat guidance those of
    its depth buffers; both lie on the silhouettes the trainer composites over the strokes
    (``contour_ink``), and paper mode or icons get none."""
    import torch

    from core.gaussians import from_mesh
    from core.guidance.mesh import MeshGuidance
    from core.guidance.splat import SplatGuidance
    from core.training.config import GenerateConfig, ScheduleConfig, SketchConfig
    from core.visibility.contours import contour_layer

    ball = trimesh.creation.icosphere(subdivisions=4)
    cam = Camera.look_at((0.0, -5.0, 1.0), (0, 0, 0), (0, 0, 1), 0.55, 96, 96)
    sketch = GenerateConfig(schedule=ScheduleConfig(resolution=96))
    for guidance in (MeshGuidance(ball), SplatGuidance(from_mesh(ball, n=6000, generator=torch.Generator().manual_seed(0)))):
        layer = contour_layer(guidance, sketch)
        paths = layer(cam)
        points = np.concatenate([sample_cubics(p, 8).reshape(-1, 2) for p in paths])
        inked = guidance.contour_ink([cam], 1.0)[0, 0].numpy() > 0.25
        dist = cKDTree(np.argwhere(inked)[:, ::-1] + 0.5).query(points)[0]
        assert len(paths) >= 1 and np.quantile(dist, 0.95) <= 1.5, type(guidance).__name__
        assert contour_layer(guidance, GenerateConfig(schedule=ScheduleConfig(resolution=96),
                                                      sketch=SketchConfig(contour_layer=False))) is None
    assert contour_layer(MeshGuidance(ball, style="icon"), GenerateConfig(style="icon")) is None
