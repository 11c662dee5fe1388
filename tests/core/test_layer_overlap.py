"""Stroke pieces on the contour layer are hidden in that view; a stroke that only crosses
the layer, or runs beside it farther than the radius, keeps its piece whole."""
import numpy as np
import torch

from core.camera import orbit_camera
from core.guidance.raycast import camera_rays
from core.vector.paths import VectorArt
from core.visibility import curve_visibility
from core.visibility.layer_overlap import off_the_layer

CAM = orbit_camera(3.5, 0.0, 90.0, 0.55, 128, 128)


def _stroke(a, b):
    """A straight cubic whose picture runs from pixel ``a`` to pixel ``b`` (at depth 3.5)."""
    rays = camera_rays(CAM)
    ends = [CAM.eye + 3.5 * rays[int(y), int(x)] for x, y in (a, b)]
    return np.linspace(ends[0], ends[1], 4)


def test_only_the_stroke_on_the_layer_is_hidden():
    layer = [np.array([[[10.5, 64.5], [50.5, 64.5], [80.5, 64.5], [118.5, 64.5]]])]  # a horizontal line
    strokes = np.stack([_stroke((20, 64), (100, 64)),    # along it
                        _stroke((64, 20), (64, 110)),    # across it
                        _stroke((20, 80), (100, 80))])   # beside it, 16 px away
    art = VectorArt(torch.as_tensor(strokes, dtype=torch.float32), "sketch", stroke_width=1.5)
    nothing = (np.zeros((128, 128)), np.zeros((128, 128)))  # no surface: every sample is in front
    result = curve_visibility(art, CAM, depth_fn=lambda camera: nothing)
    assert result.sample_visible.all()
    out = off_the_layer(art, CAM, result, layer)
    assert not out.sample_visible[0].any() and not out.visible[0]
    assert out.sample_visible[1].all() and out.sample_visible[2].all()  # the crossing gap merges back
    assert off_the_layer(art, CAM, result, []) is result


def test_a_stroke_whose_ink_touches_the_layers_ink_within_3_px_is_hidden():
    """Centres 3.5 px apart at 256 px (1.75 px at this 128 px camera): the layer's ink
    (2.25 px wide) comes within 3 px of the stroke's centre, and the two read as one line."""
    layer = [np.array([[[10.5, 62.75], [50.5, 62.75], [80.5, 62.75], [118.5, 62.75]]])]
    art = VectorArt(torch.as_tensor(_stroke((20, 64), (100, 64))[None], dtype=torch.float32), "sketch",
                    stroke_width=1.5)
    nothing = (np.zeros((128, 128)), np.zeros((128, 128)))
    result = curve_visibility(art, CAM, depth_fn=lambda camera: nothing)
    assert result.sample_visible.all()
    assert not off_the_layer(art, CAM, result, layer).sample_visible.any()


def test_the_layers_polylines_hide_what_its_cubics_hide():
    """The driver's form (``off_the_lines``: the pixel polylines the layer is fitted to, a
    closed one back to its start, and the evaluator's own samples) gives the verdicts of the
    cubics' form: a square outline, a stroke along its closing side, one across the square."""
    from core.visibility import VisibilityEvaluator
    from core.visibility.layer_overlap import off_the_lines

    corners = np.array([[20.5, 20.5], [100.5, 20.5], [100.5, 100.5], [20.5, 100.5]])
    sides = [np.linspace(a, b, 4) for a, b in zip(corners, np.roll(corners, -1, 0))]
    strokes = np.stack([_stroke((20, 30), (20, 90)),     # along the closing side (x = 20.5)
                        _stroke((30, 60), (90, 60))])    # across the inside
    art = VectorArt(torch.as_tensor(strokes, dtype=torch.float32), "sketch", stroke_width=1.5)
    nothing = (np.zeros((128, 128)), np.zeros((128, 128)))
    evaluator = VisibilityEvaluator(art, depth_fn=lambda camera: nothing)
    result = evaluator(CAM)
    cubics = off_the_layer(art, CAM, result, [np.stack(sides)])
    lines = off_the_lines(evaluator.samples, CAM, result, [(corners, True)])
    np.testing.assert_array_equal(lines.sample_visible, cubics.sample_visible)
    assert not lines.visible[0] and lines.sample_visible[1].all()
    open_square = off_the_lines(evaluator.samples, CAM, result, [(corners, False)])  # no closing side
    assert open_square.sample_visible.all()


def _verdicts(strokes, layer, k=161):
    """``off_the_layer`` of straight strokes (pixel ends) in front of nothing, and the
    pixel x of each stroke's samples."""
    art = VectorArt(torch.as_tensor(np.stack([_stroke(a, b) for a, b in strokes]), dtype=torch.float32),
                    "sketch", stroke_width=1.5)
    nothing = (np.zeros((128, 128)), np.zeros((128, 128)))
    result = curve_visibility(art, CAM, depth_fn=lambda camera: nothing, k=k)
    assert result.sample_visible.all()
    x = CAM.project(art.sample(k).detach().double().numpy().reshape(-1, 3))[0][:, 0].reshape(len(strokes), k)
    return off_the_layer(art, CAM, result, layer).sample_visible, x


def test_a_stroke_going_on_past_the_layers_end_is_drawn_from_where_the_layer_stops():
    """A layer line from x = 10.5 to 60.5 (an outline fading into a fold) and strokes on it
    and 1 px beside it (in the radius, 2 px here), running on to x = 100.5: hidden along
    the line, drawn from its end on. Past the end a sample is hidden only within
    ``END_RADIUS`` (1 px at 128 px) of the end point, where the stroke's ink meets the
    layer's cap: no gap opens between the layer's end and the stroke (the full radius hid
    up to 2 px past it)."""
    from core.visibility.layer_overlap import END_RADIUS, LAYER_RADIUS

    layer = [np.array([[[10.5, 64.5], [27.2, 64.5], [43.8, 64.5], [60.5, 64.5]]])]
    shown, x = _verdicts([((20, 64), (100, 64)), ((20, 65), (100, 65))], layer)
    for row, offset in zip(range(2), (0.0, 1.0)):
        hidden, drawn = x[row][~shown[row]], x[row][shown[row]]
        assert hidden.min() < 21 and drawn.max() > 100  # hidden from the start, drawn to the end
        assert hidden.max() < drawn.min()  # one hidden run, then one drawn
        reach = np.sqrt(max((END_RADIUS * 128) ** 2 - offset ** 2, 0.0))
        assert 60.5 <= drawn.min() <= 60.5 + reach + 0.51  # sample spacing 0.5 px
        assert drawn.min() < 60.5 + np.sqrt((LAYER_RADIUS * 128) ** 2 - offset ** 2)


def test_past_a_layers_end_another_path_of_the_layer_still_hides():
    """A T: one layer line ends at x = 60.5 where a second, vertical one (x = 62.5) passes:
    a stroke along the first goes on past the end, but it is within the radius of the
    second there and stays hidden up to x = 64.5; then it is drawn."""
    from core.visibility.layer_overlap import LAYER_RADIUS

    layer = [np.array([[[10.5, 64.5], [27.2, 64.5], [43.8, 64.5], [60.5, 64.5]]]),
             np.array([[[62.5, 20.5], [62.5, 50.5], [62.5, 80.5], [62.5, 110.5]]])]
    shown, x = _verdicts([((20, 64), (100, 64))], layer)
    drawn = x[0][shown[0]]
    assert abs(drawn.min() - (62.5 + LAYER_RADIUS * 128)) <= 0.51 and (x[0][~shown[0]] < drawn.min()).all()


def test_the_layers_paths_are_densified_at_once_as_one_by_one():
    """``_densify_all`` (every path of a view's layer in one pass) gives each path's points
    as ``core.guidance.lines._densify`` gives them one path at a time."""
    from core.guidance.lines import _densify
    from core.visibility.layer_overlap import _densify_all

    rng = np.random.default_rng(3)
    paths = [rng.uniform(0, 100, (n, 2)) for n in (2, 5, 3, 9)]
    points, sizes = _densify_all(paths, 2.5)
    one_by_one = [_densify(p, 2.5) for p in paths]
    assert sizes.tolist() == [len(p) for p in one_by_one]
    np.testing.assert_allclose(points, np.concatenate(one_by_one), atol=1e-12)
    assert len(_densify_all([], 2.5)[0]) == 0
