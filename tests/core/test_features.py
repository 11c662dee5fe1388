"""The mesh's feature lines as strokes: closed-form cases (a box, a cylinder, a cubic, a
painted sphere)."""
import numpy as np
import pytest
import trimesh

from core.guidance.features import _fit_cubic, _split_by_length, crease_polylines, line_strokes


def _on_segments(points, a, b):
    ab = b - a
    t = np.clip(((points[:, None] - a[None]) * ab[None]).sum(-1) / (ab * ab).sum(-1)[None], 0.0, 1.0)
    return np.linalg.norm(points[:, None] - (a[None] + t[..., None] * ab[None]), axis=-1).min(1)


def test_a_box_has_its_twelve_edges_as_creases_and_no_diagonal():
    box = trimesh.creation.box((2.0, 1.0, 0.5))
    lines = crease_polylines(box, 40.0)
    # Corners join three edges: every chain stops there, so each edge is a line of its own.
    assert len(lines) == 12 and all(len(p) == 2 and abs(turn - 90.0) < 1e-6 for p, turn in lines)
    total = sum(np.linalg.norm(p[1] - p[0]) for p, _ in lines)
    assert abs(total - 4 * (2.0 + 1.0 + 0.5)) < 1e-9


def test_crease_line_strokes_lie_on_the_edges_longest_first_and_never_too_long():
    box = trimesh.creation.box((2.0, 1.0, 0.5))
    edges = box.vertices[box.face_adjacency_edges[np.degrees(box.face_adjacency_angles) > 40]]
    strokes = line_strokes(crease_polylines(box, 40.0), 10, max_length=0.8, min_length=0.3)
    assert strokes.shape == (10, 4, 3)
    t = np.linspace(0, 1, 33)[:, None]
    samples = np.stack([(1 - t) ** 3 * s[0] + 3 * t * (1 - t) ** 2 * s[1] + 3 * t ** 2 * (1 - t) * s[2] + t ** 3 * s[3]
                        for s in strokes])
    assert _on_segments(samples.reshape(-1, 3), edges[:, 0], edges[:, 1]).max() < 1e-9
    lengths = np.linalg.norm(strokes[:, 3] - strokes[:, 0], axis=1)
    assert lengths.max() <= 0.8 + 1e-9 and np.all(np.diff(lengths) <= 1e-9)  # salience order
    # The 0.5 edges are one piece of 0.5, the 1.0 ones two of 0.5, the 2.0 ones three of 0.667.
    assert np.allclose(lengths[:4], 2.0 / 3.0)


def test_a_smooth_mesh_has_no_creases_and_a_cylinder_its_two_rims():
    assert crease_polylines(trimesh.creation.icosphere(subdivisions=3), 40.0) == []
    rims = crease_polylines(trimesh.creation.cylinder(radius=1.0, height=1.0, sections=32), 40.0)
    # Each rim is one closed chain (no junction), turning 360/32 degrees per vertex: no cut.
    assert len(rims) == 2 and all(len(p) == 33 and np.allclose(p[0], p[-1]) for p, _ in rims)


def test_fit_recovers_a_cubic_from_its_samples_and_pieces_keep_their_length():
    ctrl = np.array([[0.0, 0, 0], [1, 2, 0], [3, -1, 1], [4, 0, 0]])
    t = np.linspace(0, 1, 200)[:, None]
    curve = (1 - t) ** 3 * ctrl[0] + 3 * t * (1 - t) ** 2 * ctrl[1] + 3 * t ** 2 * (1 - t) * ctrl[2] + t ** 3 * ctrl[3]
    fit = _fit_cubic(curve)
    u = np.linspace(0, 1, 400)[:, None]
    fitted = (1 - u) ** 3 * fit[0] + 3 * u * (1 - u) ** 2 * fit[1] + 3 * u ** 2 * (1 - u) * fit[2] + u ** 3 * fit[3]
    # Chord-length parameters are not the true ones, so the fit is close, not exact (size 4).
    gap = np.linalg.norm(fitted[:, None] - curve[None], axis=-1).min(1)
    assert gap.max() < 0.05 and np.allclose(fit[[0, 3]], ctrl[[0, 3]])
    pieces = _split_by_length(curve, 1.0)
    arc = lambda p: np.linalg.norm(np.diff(p, axis=0), axis=1).sum()
    assert all(arc(p) <= 1.0 + 1e-9 for p in pieces)
    assert abs(sum(arc(p) for p in pieces) - arc(curve)) < 1e-9


def _path_samples(path, k=33):
    """(3 s + 1, 3) open path -> (s * k, 3) points on each of its cubics."""
    t = np.linspace(0, 1, k)[:, None]
    return np.concatenate([(1 - t) ** 3 * c[0] + 3 * t * (1 - t) ** 2 * c[1] + 3 * t ** 2 * (1 - t) * c[2]
                           + t ** 3 * c[3] for c in (path[j:j + 4] for j in range(0, len(path) - 1, 3))])


def test_strokes_of_several_cubics_follow_a_box_edge_whole_and_a_rim_closely():
    box = trimesh.creation.box((2.0, 1.0, 0.5))
    edges = box.vertices[box.face_adjacency_edges[np.degrees(box.face_adjacency_angles) > 40]]
    strokes = line_strokes(crease_polylines(box, 40.0), 12, max_length=0.8, min_length=0.3, segments=3)
    assert strokes.shape == (12, 10, 3)
    # Pieces may be 3 x 0.8 long: every edge is one piece, the 2.0 ones first, in three
    # cubics of equal length meeting on the edge (straight lines: exact).
    for path in strokes:
        assert _on_segments(_path_samples(path), edges[:, 0], edges[:, 1]).max() < 1e-9
    lengths = np.linalg.norm(strokes[:, -1] - strokes[:, 0], axis=1)
    assert np.allclose(sorted(lengths, reverse=True), [2.0] * 4 + [1.0] * 4 + [0.5] * 4)
    joins = strokes[:, ::3]
    assert np.allclose(np.linalg.norm(np.diff(joins, axis=1), axis=-1), lengths[:, None] / 3)
    # The rims of a cylinder (radius 1, 128 sides, z = +-0.5): three cubics per piece lie on
    # the circle within the polygon's own sagitta; one cubic over the same 120 degrees cannot.
    cylinder = trimesh.creation.cylinder(radius=1.0, height=1.0, sections=128)

    def off_circle(segments):
        paths = line_strokes(crease_polylines(cylinder, 40.0), 6, max_length=3.0 / segments, min_length=0.3, segments=segments)
        p = np.concatenate([_path_samples(path) for path in paths])
        return np.hypot(np.linalg.norm(p[:, :2], axis=1) - 1.0, np.abs(p[:, 2]) - 0.5).max()
    sagitta = 1.0 - np.cos(np.pi / 128)  # how far the polygon's sides lie inside the circle
    assert off_circle(3) < 2 * sagitta and off_circle(1) > 10 * off_circle(3)


def test_a_chain_goes_straight_through_a_crossing_and_stops_at_a_corner():
    from core.guidance.edge_chains import chain_edges

    # Two lines crossing at vertex 0 (a plus sign); at vertex 7 three edges 90, 45 and 135
    # degrees apart.
    points = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0],
                       [5, 0, 0], [6, 0, 0], [6, 1, 0], [7, -1, 0]], dtype=float)
    edges = np.array([[0, 1], [1, 2], [0, 3], [0, 4], [0, 5], [6, 7], [7, 8], [7, 9]])
    plain = chain_edges(edges)
    through = chain_edges(edges, points, through_deg=30.0)
    assert len(plain) == 7 and max(len(c) for c in plain) == 3
    lines = sorted(sorted(c.tolist()) for c in through)
    assert [0, 1, 2, 3] in lines and [0, 4, 5] in lines  # the plus: two straight lines
    assert sum(7 in c for c in through) == 3  # no way through 7 turns under 30 degrees


def _arc(a0, a1, n=20, radius=1.0):
    t = np.linspace(a0, a1, n)
    return np.stack([radius * np.cos(t), radius * np.sin(t), np.zeros_like(t)], 1)


def test_pieces_of_one_line_join_and_a_line_turning_away_does_not():
    """Two pieces of a straight line 0.05 apart become one line (turn averaged by length);
    a piece starting at the gap but at right angles stays apart; nothing joins across more
    than the gap."""
    from core.guidance.features import join_lines

    x = np.linspace(0.0, 1.0, 11)[:, None] * [1.0, 0.0, 0.0]
    first, second = x, x + [1.05, 0.0, 0.0]
    across = np.linspace(0.0, 0.5, 6)[:, None] * [0.0, 1.0, 0.0] + [1.02, 0.01, 0.0]
    joined = join_lines([(first, 10.0), (second[::-1], 30.0), (across, 50.0)], gap=0.1)
    assert len(joined) == 2
    line, turn = max(joined, key=lambda item: len(item[0]))
    assert len(line) == 22 and np.allclose(sorted(line[[0, -1], 0]), [0.0, 2.05]) and abs(turn - 20.0) < 1e-9
    assert len(join_lines([(first, 10.0), (second + [0.1, 0.0, 0.0], 30.0)], gap=0.1)) == 2


def test_two_arcs_of_a_ring_close_into_one_ring():
    """Two halves of a circle with small gaps at both ends: one closed line through both."""
    from core.guidance.features import join_lines

    joined = join_lines([(_arc(0.03, np.pi - 0.03), 20.0), (_arc(np.pi + 0.03, 2 * np.pi - 0.03), 20.0)], gap=0.1)
    assert len(joined) == 1
    ring = joined[0][0]
    assert np.allclose(ring[0], ring[-1]) and len(ring) == 41
    assert np.allclose(np.linalg.norm(ring[:, :2], axis=1), 1.0)


def test_pieces_that_share_their_end_join_without_a_zero_length_edge():
    """A ridge's two halves that meet at one vertex, and two arcs of a ring that meet at
    both ends: joined, the shared vertex is there once (a ring ends where it starts), and
    the 6-cubic path fitted to the line has no cubic of zero length (a repeated vertex is a
    zero-length edge that the fit took for a corner, its cubic spanning nothing)."""
    from core.guidance.features import _fit_path, join_lines

    x = np.linspace(0.0, 1.0, 11)[:, None] * [1.0, 0.0, 0.0]
    arcs = [(_arc(0.0, np.pi, 21), 20.0), (_arc(np.pi, 2 * np.pi, 21), 20.0)]
    for lines, count in (([(x, 10.0), (x[::-1] + [1.0, 0.0, 0.0], 10.0)], 21), (arcs, 41)):
        [(line, _)] = join_lines(lines, gap=0.1)
        assert len(line) == count and (np.linalg.norm(np.diff(line, axis=0), axis=1) > 1e-9).all()
        cubics = _fit_path(line, 6).reshape(-1, 3)
        spans = np.linalg.norm(cubics[3::3] - cubics[:-1:3], axis=1)
        assert (spans > 0.05).all()
    assert np.allclose(line[0], line[-1])


def _dense(*corners, n=40):
    corners = np.asarray(corners, dtype=float)
    return np.vstack([a + np.linspace(0, 1, n, endpoint=False)[:, None] * (b - a)
                      for a, b in zip(corners[:-1], corners[1:])] + [corners[-1:]])


def test_a_path_turns_at_the_corners_of_its_feature():
    """An L (legs of 1 and 2, a right angle) fitted with 3 cubics: the joint of the first two
    is the corner, the longer leg takes the two others (joined at its middle), and every
    cubic lies on its leg; a square ring of 4 cubics has its joints on its 4 corners and its
    ends meet."""
    from core.guidance.features import _fit_path

    corner, end = np.array([1.0, 0.0, 0.0]), np.array([1.0, 2.0, 0.0])
    path = _fit_path(_dense([0, 0, 0], corner, end), 3)
    assert path.shape == (10, 3)
    np.testing.assert_allclose(path[[0, 3, 6, 9]], [[0, 0, 0], corner, [1, 1, 0], end], atol=1e-12)
    starts, ends = np.array([[0.0, 0.0, 0.0], corner]), np.array([corner, end])
    assert _on_segments(_path_samples(path), starts, ends).max() < 1e-9
    square = _dense([0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 0])
    ring = _fit_path(square, 4)
    np.testing.assert_allclose(ring[[0, 3, 6, 9, 12]], [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 0]],
                               atol=1e-12)
    sides = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    assert _on_segments(_path_samples(ring), sides, np.roll(sides, -1, axis=0)).max() < 1e-9


def test_a_path_with_fewer_cubics_than_corners_keeps_the_sharpest():
    """A polyline turning by 30 (gentle, under ``CORNER_TURN``), 90 and 60 degrees, fitted
    with 2 cubics: the one joint is at the right angle."""
    from core.guidance.features import _corners, _fit_path

    a = np.array([0.0, 0.0, 0.0])
    b = a + [1.0, 0.0, 0.0]
    c = b + [np.cos(np.radians(30)), np.sin(np.radians(30)), 0.0]
    d = c + [np.cos(np.radians(120)), np.sin(np.radians(120)), 0.0]
    e = d + [np.cos(np.radians(180)), np.sin(np.radians(180)), 0.0]
    points = np.stack([a, b, c, d, e])
    assert _corners(points, 3) == [2, 3] and _corners(points, 1) == [2]
    np.testing.assert_allclose(_fit_path(_dense(a, b, c, d, e), 2)[3], c, atol=1e-12)


def test_a_coarse_polyline_is_followed_by_its_cubics_not_overshot():
    """A low-poly crease: a quarter of a 16-gon (five vertices, turns of 22.5 degrees, under
    ``CORNER_TURN``) fitted with 6 cubics, so each cubic has a vertex or none between its
    ends: every cubic stays on the edges (within 2% of an edge's length) and the path is
    the polyline's length, where a cubic fitted to its few vertices is free between them."""
    from core.guidance.features import _fit_path

    angles = np.radians(np.arange(0, 91, 22.5))
    points = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], 1)
    edge = np.linalg.norm(points[1] - points[0])
    samples = _path_samples(_fit_path(points, 6))
    assert _on_segments(samples, points[:-1], points[1:]).max() < 0.02 * edge  # a vertex rounded off
    length = np.linalg.norm(np.diff(samples, axis=0), axis=1).sum()
    assert abs(length / (4 * edge) - 1.0) < 0.01


def _painted_sphere(z_cut: float = 0.5, subdivisions: int = 4):
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    return sphere, (sphere.triangles_center[:, 2] > z_cut).astype(int)


def test_a_painted_cap_has_its_border_as_one_closed_ring_on_the_closed_form_circle():
    """The border between a sphere's cap (faces above z = 0.5) and the rest: one closed line,
    the staircase of triangle edges smoothed onto the circle z = 0.5, r = sqrt(0.75)."""
    from core.guidance.features import BOUNDARY_TURN, boundary_polylines

    sphere, groups = _painted_sphere()
    edge = sphere.edges_unique_length.mean()
    (ring, turn), = boundary_polylines(sphere, groups, edge)
    assert turn == BOUNDARY_TURN and np.allclose(ring[0], ring[-1])
    radius = np.linalg.norm(ring[:, :2], axis=1)
    # The raw border zig-zags by up to an edge about the circle; smoothed, within half an edge.
    assert np.abs(ring[:, 2] - 0.5).max() < 0.5 * edge and np.abs(radius - np.sqrt(0.75)).max() < 0.5 * edge
    length = np.linalg.norm(np.diff(ring, axis=0), axis=1).sum()
    assert abs(length - 2 * np.pi * np.sqrt(0.75)) < 0.03 * length
    assert boundary_polylines(sphere, np.zeros(len(sphere.faces), int), edge) == []


def test_a_border_along_a_crease_is_left_to_the_crease_and_one_elsewhere_is_a_feature():
    """A box whose top face is painted: its border is the top's four edges, creases already,
    so the features are the box's own. A painted sphere's ring is a feature of its own."""
    from core.guidance.features import feature_polylines

    box = trimesh.creation.box((1.0, 1.0, 1.0))
    top = (box.triangles_center[:, 2] > 0.49).astype(int)
    plain = feature_polylines(box, 40.0, 0.05)
    painted = feature_polylines(box, 40.0, 0.05, top)
    assert len(painted) == len(plain) and all(np.allclose(a, b) for (a, _), (b, _) in zip(painted, plain))
    sphere, groups = _painted_sphere()
    assert feature_polylines(sphere, 40.0, 0.05) == []
    (ring, _), = feature_polylines(sphere, 40.0, 0.05, groups)
    assert np.abs(ring[:, 2] - 0.5).max() < 0.05


def test_groups_must_be_one_integer_per_face():
    from core.guidance.features import boundary_polylines
    from core.guidance.mesh import MeshGuidance

    sphere, groups = _painted_sphere(subdivisions=2)
    with pytest.raises(ValueError, match="one label per face"):
        boundary_polylines(sphere, groups[:-1], 0.1)
    with pytest.raises(ValueError, match="one integer label per face"):
        MeshGuidance(sphere, groups=groups.astype(float))
    assert MeshGuidance(sphere, groups=np.zeros(len(sphere.faces), int)).face_groups is None  # one group: none
    assert MeshGuidance(sphere).face_groups is None


def test_a_painted_spheres_sketch_draws_its_border_and_keeps_it():
    """A plain sphere has no feature to start a stroke on; painted, its sketch starts strokes
    on the cap's border ring and the finished sketch keeps them (the ring is a line of the
    guidance's own targets, so the judge of the finished strokes finds them on a line)."""
    from core.guidance.mesh import MeshGuidance
    from core.training.config import GenerateConfig, ScheduleConfig, SketchConfig
    from core.training.initial import _initial
    from core.training.trainer import generate

    sphere, groups = _painted_sphere()
    guidance = MeshGuidance(sphere, groups=groups)
    cfg = GenerateConfig(n_paths=6, schedule=ScheduleConfig(steps=3, resolution=64), sketch=SketchConfig(segments=4))
    art, _, on_features = _initial(cfg, guidance)
    assert on_features >= 1 and _initial(cfg, MeshGuidance(sphere))[2] == 0

    def on_ring(points):
        radius = np.linalg.norm(points[..., :2], axis=-1)
        return np.maximum(np.abs(points[..., 2] - 0.5), np.abs(radius - np.sqrt(0.75))).max(-1) < 0.03

    assert on_ring(art.sample(16)[:on_features].double().numpy()).all()
    finished = generate(cfg, guidance).art
    assert on_ring(finished.sample(16).double().numpy()).any()


def test_flat_paint_has_borders_and_a_gradient_none():
    """Vertex paint in two flat colours (a red cap) is a border on the cap's ring, the faces it
    blends across sent to one side; the same given per face corner, as Blender's reader
    passes it, gives the same groups; a gradient from pole to pole is no paint."""
    from core.guidance.mesh import MeshGuidance
    from core.vector.palette import paint_classes

    sphere, _ = _painted_sphere()
    red = np.where((sphere.vertices[:, 2] > 0.5)[:, None], [[255, 0, 0, 255]], [[255, 255, 255, 255]])
    painted = sphere.copy()
    painted.visual = trimesh.visual.ColorVisuals(painted, vertex_colors=red.astype(np.uint8))
    guidance = MeshGuidance(painted)
    assert len(np.unique(guidance.face_groups)) == 2
    (ring,) = guidance.ridges  # faces go to their corners' majority: within an edge of z = 0.5
    assert np.abs(ring[:, 2] - 0.5).max() < sphere.edges_unique_length.mean()
    corners = red[:, :3][sphere.faces] / 255.0
    np.testing.assert_array_equal(MeshGuidance(sphere, colors=corners).face_groups, guidance.face_groups)
    grey = np.repeat((sphere.vertices[:, 2:3] + 1.0) / 2.0, 3, axis=1)
    assert MeshGuidance(sphere, colors=grey[sphere.faces]).face_groups is None
    assert paint_classes(grey, np.ones(len(grey))) is None
    assert MeshGuidance(sphere, colors=corners, style="icon").face_groups is None  # icons fill, draw no borders


def test_a_blend_between_two_paints_joins_a_side_and_a_paint_of_its_own_stays():
    """Faces in a row: red, then one face of their blend (a texture's antialiased edge), then
    white; the blend joins the nearer side. A pink region touching only white is paint of
    its own, though its colour lies on the red-white line too."""
    from core.vector.palette import paint_classes

    red, white = [1.0, 0.0, 0.0], [1.0, 1.0, 1.0]
    pink = [1.0, 0.8, 0.8]  # nearer white
    colors = np.array([red] * 5 + [pink] + [white] * 5)
    row = np.stack([np.arange(10), np.arange(1, 11)], 1)  # face i touches face i + 1
    classes = paint_classes(colors, np.ones(11), pairs=row)
    assert len(set(classes[:5])) == 1 and len(set(classes[5:])) == 1 and classes[0] != classes[6]
    lips = np.array([red] * 5 + [white] * 3 + [pink] * 3)
    strip = np.stack([np.arange(10), np.arange(1, 11)], 1)  # red | white | pink: pink touches white only
    kept = paint_classes(lips, np.ones(11), pairs=strip)
    assert len(set(kept.tolist())) == 3
    assert len(set(paint_classes(colors, np.ones(11)).tolist())) == 3  # without neighbours nothing joins


def test_a_mesh_guidance_hands_out_the_feature_lines_its_targets_were_drawn_from():
    """``MeshGuidance.feature_lines_at`` at the guidance's own Detail gives exactly
    ``feature_polylines`` of its mesh (creases, paint borders, ridges, joined), from the pieces
    found once for the targets; at another scale it finds them afresh."""
    from core.guidance.base import object_diameter
    from core.guidance.features import feature_polylines
    from core.guidance.mesh import MeshGuidance

    mesh, groups = _painted_sphere()
    guidance = MeshGuidance(mesh, groups=groups)
    for detail in (guidance.detail, 2 * guidance.detail):
        scale = detail * object_diameter(guidance.mesh)
        handed = guidance.feature_lines_at(scale)
        fresh = feature_polylines(guidance.mesh, guidance.crease_angle, scale, guidance.face_groups)
        assert len(handed) == len(fresh) > 0
        for (a, turn_a), (b, turn_b) in zip(handed, fresh):
            np.testing.assert_array_equal(a, b)
            assert turn_a == turn_b
