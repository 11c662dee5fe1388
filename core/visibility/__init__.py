"""View-dependent visibility: which parts of the paths a view shows, and the contour layer.

Method (the paper's Sec. 3.3, Eqs. 5-6, with the changes measured in the README):

* ``ImportanceField`` f(p, v) = sigmoid(MLP(gamma(p), view features)) scores how much a point
  matters from a view. A curve's importance is the mean over its ``k`` samples; curves with
  importance < ``tau_alpha`` form the non-important set D.
* Curves in D are sent to a depth test of their samples; a curve is visible if it is
  important or at least ``vote_fraction`` of its samples pass -- except that with exact
  depth the default rule's test is authoritative: importance never revives a sample the
  mesh hides (``DEFAULT_TOLERANCE``'s ``override``). ``rule="antipodal"`` is the
  paper's antipodal-depth vote exactly; ``rule="default"`` is a depth test whose tolerance
  adapts to the depth source (exact or soft alpha), the local depth slope and the coverage
  edge, with the antipodal evidence as a tie-breaker (far more accurate, see
  ``DEFAULT_TOLERANCE``);
  ``rule="plain"`` is a depth test with a fixed tolerance (for comparison). A ``RayOccluder``
  replaces depth maps by rays cast from the eye to each sample (the fast path of the
  Blender driver, and exact for a guidance mesh).
* Per-sample verdicts are kept, so a curve can be split where its visibility changes
  (``VisibilityResult.intervals``), which lifts the paper's all-or-nothing limitation.

Conventions: points in the normalised object space of the guidance (object in the unit
sphere), cameras of ``core.camera``, depth = distance along the viewing axis. A sample's
verdict concerns occlusion only: a sample outside the image is not occluded (visible); a
sample at or behind the camera's near plane cannot be drawn and counts as hidden.

Modules: ``field`` (the importance field), ``depth_rules`` (a sample against a depth map),
``occluders`` (the ray-cast fast path), ``pieces`` (verdicts per sample, runs, splits),
``evaluator`` (a path's visibility from a camera); ``contours`` (the view-dependent
contour layer: extraction, chains, fitting, the layer of a result), ``layer_overlap``
(stroke pieces the layer draws), ``scene_occlusion`` (the other meshes of a scene as
occluders), ``intersections`` (the lines where a guidance cuts them), ``horizon`` (a
capture's ground drawn as its horizon line). This package's names below are the
evaluation's public API.

May import: the shared utilities at the top of ``core``, ``vector``, ``gaussians`` and
``guidance`` (depth and lines come from the guidance); never ``training``.
"""
from .depth_rules import DEFAULT_TOLERANCE, RULES, is_soft
from .evaluator import SCENE_MARGIN, VisibilityEvaluator, curve_visibility, training_opacity
from .field import ImportanceField, positional_encoding
from .occluders import RayOccluder
from .pieces import (HIDDEN_PIECE, MIN_PIECE, VisibilityResult, merge_short_runs, sample_parameters,
                     screen_weights, split_by_verdict)

__all__ = [
    "positional_encoding", "ImportanceField", "VisibilityResult", "VisibilityEvaluator",
    "RayOccluder", "curve_visibility", "training_opacity", "sample_parameters", "RULES",
    "DEFAULT_TOLERANCE", "is_soft", "merge_short_runs", "screen_weights", "split_by_verdict",
    "MIN_PIECE", "HIDDEN_PIECE", "SCENE_MARGIN",
]
