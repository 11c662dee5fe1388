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
