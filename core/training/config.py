"""The settings of one generation (``GenerateConfig``) and their checks."""
from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass, field

import numpy as np

from ..camera import CameraSampler
from ..guidance.detail import DETAIL
from ..vector.icons import PALETTE_SIZE
from ..vector.losses import LOSS_KINDS
from ..vector.paths import MAX_SEGMENTS, STYLES, stroke_width_problem
from ..vector.surface_lift import BAND, LIFT

__all__ = ["GenerateConfig", "INIT_KINDS", "LR_POINTS", "MAX_RESOLUTION", "MAX_BATCH", "MAX_PREVIEW", "MAX_PATHS",
           "MAX_SEED"]

# Learning rate of the control points per style. Sketch strokes start on the mesh's own
# lines and only need to settle: at 0.01 they wandered off into curls across the face
# (Suzanne, 600 steps: the eyes no longer read), at 0.003 they stay on the features
# (contour recall 0.962 -> 0.955, precision 0.948 -> 0.944, and a drawing that reads).
LR_POINTS = {"sketch": 0.003, "icon": 0.01}
INIT_KINDS = ("auto", "lines", "points", "regions")
_CAMERA_FIELDS = {f.name for f in dataclasses.fields(CameraSampler)} - {"extra"}
_DEVICE = re.compile(r"^(cpu|mps|cuda(:\d+)?)$")
# Settings older artifacts recorded that no longer act: read and dropped.
_RETIRED = frozenset({"guidance"})
# Upper bounds keep one step within a laptop's memory (a 10000 px batch of 4 needs > 10 GB
# before the first step); the seed bound is the range of Blender's Seed field.
MAX_RESOLUTION, MAX_BATCH, MAX_PREVIEW, MAX_PATHS, MAX_SEED = 1024, 16, 512, 4096, 2 ** 31 - 1
_INTEGER_RANGES = {"n_paths": (1, MAX_PATHS), "steps": (1, None), "batch": (1, MAX_BATCH),
                   "resolution": (16, MAX_RESOLUTION), "seed": (0, MAX_SEED), "event_every": (1, None),
                   "preview_size": (16, MAX_PREVIEW), "init_points": (1, 1_000_000),
                   "checkpoint_every": (0, None), "max_recoveries": (0, None), "palette_size": (0, 64),
                   "segments": (1, MAX_SEGMENTS)}


def _one_of(name: str, value, choices) -> None:
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"{name} must be one of {list(choices)}, got {value!r}")


def _integer(name: str, value, low: int, high: int | None) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low \
            or (high is not None and value > high):
        bound = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise ValueError(f"{name} must be an integer {bound}, got {value!r}")


def _number(name: str, value, low: float, high: float, low_open: bool = False) -> None:
    """A finite int or float in [low, high] ((low, high] with ``low_open``)."""
    ok = (not isinstance(value, bool) and isinstance(value, (int, float, np.integer, np.floating))
          and math.isfinite(value) and (value > low if low_open else value >= low) and value <= high)
    if not ok:
        bound = (f"> {low}" if low_open else f">= {low}") if high == math.inf else f"in [{low}, {high}]"
        raise ValueError(f"{name} must be a finite number {bound}, got {value!r}")


def _check_camera(camera) -> None:
    """``camera`` overrides CameraSampler fields: pairs stay pairs, numbers numbers."""
    if not isinstance(camera, dict):
        raise ValueError(f"camera must be a dict of CameraSampler settings, got {camera!r}")
    unknown = set(camera) - _CAMERA_FIELDS
    if unknown:
        raise ValueError(f"unknown camera settings {sorted(unknown, key=str)}; known: {sorted(_CAMERA_FIELDS)}")
    default = CameraSampler()
    for name, value in camera.items():
        if name == "every":
            _integer("camera every", value, 1, None)
        elif isinstance(getattr(default, name), tuple):
            if not isinstance(value, (tuple, list)) or len(value) != 2:
                raise ValueError(f"camera {name} must be a pair (low, high), got {value!r}")
            for bound in value:
                _number(f"camera {name}", bound, -math.inf, math.inf)
        else:
            _number(f"camera {name}", value, -math.inf, math.inf)


@dataclass
class GenerateConfig:
    """Everything one generation depends on. Lengths are in the normalised object space
    (the object fits the unit sphere); ``stroke_width`` and ``resolution`` are in pixels of
    the training renders. ``stroke_width=None`` is the paper's 3 px at 512 px scaled to
    ``resolution``, which is also the width of the mesh guidance's fine lines: the ink of a
    stroke lying on a target line then matches the line's, so the structure loss has no
    reason to shorten or lengthen strokes that sit on lines.

    ``camera`` overrides fields of ``CameraSampler``; ``camera_every`` (None: a quarter of
    the steps, the authors' 500 of 2000) is how often its ranges shrink. ``init`` chooses
    the initial paths (see ``initial_art``); ``init_scale`` enlarges the fresh strokes/loops
    of the authors' rule (``core.vector.paths.init_from_points``), ``init_length`` is the length of
    the strokes laid along the target lines; with ``respawn`` strokes that collapse are
    laid again where the lines have no stroke (every tenth of the run, until 70%). ``lr_decay`` is the
    factor the learning rates reach at the last step (exponential decay). ``surface_weight``
    weighs ``losses.sunk_penalty`` (0 turns it off), which keeps strokes from settling just
    under the guidance's surface, where exact ray casting hides them; ``surface_lift``
    lifts the handed-out strokes that far off the guidance mesh (``core.vector.surface_lift``).
    ``contour_layer`` (sketches, guidances that know their silhouettes): the exact
    view-dependent contours (``core.visibility.contours``) are drawn beside the strokes, so training
    composites the targets' silhouettes over the strokes' render and strokes are laid on
    the other lines only: they spend themselves on creases and inner features. False is
    the paper's mode, where strokes alone draw everything. ``min_on_line``: a finished
    sketch with the contour layer keeps only strokes whose visible samples lie on the
    guidance's lines (within 3 px at 256 px, silhouettes included) at least that share of
    the time over 16 views; the others draw nothing a line drawing has (0 keeps all);
    strokes shorter than half ``init_length`` go too (dashes from most views), and so do
    strokes on the silhouettes in more than ``MAX_ON_CONTOUR`` of the time (they repeat
    the layer). ``detail``: the drawing's scale as a share of the object's diameter
    (``core.guidance.detail.DETAIL``, the Detail setting): strokes start on the ridges and valleys found at it (0:
    creases only); a mesh guidance's own ``detail`` should match. Strokes laid on such
    feature lines move at ``FEATURE_RATE`` of the others' steps. ``stop_early``: training
    ends before ``steps`` once the loss and the kept strokes stop changing (``STOP_CHANGE``).
    ``segments``: cubics per sketch stroke (open, joined C0; icons' loops are always 4). 1 is
    the paper's one-cubic stroke; more let a stroke follow a long feature: crease strokes
    then cover up to ``segments`` x ``CREASE_STROKE`` x ``init_length`` of a crease, while
    fresh line and respawned strokes keep ``init_length`` (straight, they would cut across
    a curved line) with their control points evenly along it.

    Icons (``core.vector.icons``): ``opaque_fills`` fixes every fill's alpha at 1 and draws all
    loops opaque in training: the far-to-near order alone hides what lies behind, so the
    field stays untrained and important and every loop is drawn in every view, as
    training drew it (a loop lying behind the surface it paints still fills that part of
    the silhouette); False learns translucent fills with the field's opacities, as the
    paper does.
    ``palette_size`` colours (0: no snap) the finished icon's fills are snapped to: the
    colours of the guidance's targets for a fixed guidance, else a k-means of the fills.
    ``shape_weight`` weighs ``icons.sliver_penalty`` (needles and self-crossing loops).
    ``bend_weight`` weighs ``losses.bend_penalty`` of sketch strokes (curls and hairpins).
    """

    style: str = "sketch"
    n_paths: int = 64
    steps: int = 1000
    batch: int = 4
    resolution: int = 224
    seed: int = 0
    lr_points: float | None = None  # None: the style's LR_POINTS
    lr_colors: float = 0.01
    lr_field: float = 1e-3
    lr_decay: float = 0.1
    tau_alpha: float = 0.75
    a: float = 0.25
    vote_fraction: float = 0.75
    hidden_opacity: float = 0.2
    camera: dict = field(default_factory=dict)
    camera_every: int | None = None
    loss: str = "structure"
    clip_model: str | None = None
    vgg_model: str | None = None
    device: str = "cpu"
    stroke_width: float | None = None
    init: str = "auto"
    init_scale: float = 4.0
    init_length: float = 0.1
    init_points: int = 4096
    respawn: bool = True
    contour_layer: bool = True
    min_on_line: float = 0.85
    event_every: int = 10
    preview_size: int = 128
    checkpoint_every: int = 0
    checkpoint_path: str | None = None
    max_recoveries: int = 3
    surface_weight: float = 10.0  # losses.sunk_penalty: keeps strokes on the visible side
    surface_lift: float = LIFT    # core.vector.surface_lift: final strokes just off the surface (0: off)
    opaque_fills: bool = True
    palette_size: int = PALETTE_SIZE
    shape_weight: float = 1.0
    bend_weight: float = 0.05
    segments: int = STYLES["sketch"][1]
    detail: float = DETAIL
    stop_early: bool = True

    def __post_init__(self):
        if self.lr_points is None and isinstance(self.style, str) and self.style in LR_POINTS:
            self.lr_points = LR_POINTS[self.style]
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the first bad setting."""
        _one_of("style", self.style, sorted(STYLES))
        _one_of("loss", self.loss, LOSS_KINDS)
        _one_of("init", self.init, INIT_KINDS)
        if not isinstance(self.device, str) or not _DEVICE.match(self.device):
            raise ValueError(f"device must be 'cpu', 'cuda', 'cuda:N' or 'mps', got {self.device!r}")
        for name, (low, high) in _INTEGER_RANGES.items():
            _integer(name, getattr(self, name), low, high)
        if self.camera_every is not None:
            _integer("camera_every", self.camera_every, 1, None)
        for name in ("lr_points", "lr_colors", "lr_field", "init_scale", "init_length"):
            _number(name, getattr(self, name), 0.0, math.inf, low_open=True)
        for name, lo, hi in (("lr_decay", 1e-6, 1.0), ("tau_alpha", 0.0, 1.0), ("vote_fraction", 0.0, 1.0),
                             ("hidden_opacity", 0.0, 1.0), ("a", 0.0, math.inf),
                             ("surface_weight", 0.0, math.inf), ("shape_weight", 0.0, math.inf),
                             ("bend_weight", 0.0, math.inf), ("surface_lift", 0.0, BAND), ("detail", 0.0, 0.5),
                             ("min_on_line", 0.0, 1.0)):
            _number(name, getattr(self, name), lo, hi)
        if self.stroke_width is not None:
            _number("stroke_width", self.stroke_width, 0.0, math.inf)
            problem = stroke_width_problem(self.style, self.stroke_width)
            if problem:
                raise ValueError(f"stroke_width: {problem}")
        for name in ("clip_model", "vgg_model", "checkpoint_path"):
            if getattr(self, name) is not None and not isinstance(getattr(self, name), str):
                raise ValueError(f"{name} must be None or a path, got {getattr(self, name)!r}")
        for name in ("respawn", "contour_layer", "opaque_fills", "stop_early"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")
        _check_camera(self.camera)
        if self.checkpoint_every and not self.checkpoint_path:
            raise ValueError("checkpoint_every needs a checkpoint_path")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(d: dict) -> "GenerateConfig":
        """The config of a ``to_dict`` (or JSON) dict; ValueError names a bad or unknown setting."""
        if not isinstance(d, dict):
            raise ValueError(f"GenerateConfig settings must be a dict, got {type(d).__name__}")
        known = {f.name for f in dataclasses.fields(GenerateConfig)}
        d = {k: v for k, v in d.items() if k not in _RETIRED}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown GenerateConfig settings {sorted(unknown, key=str)}")
        d = dict(d)
        if isinstance(d.get("camera"), dict):  # JSON turns the sampler's tuples into lists
            d["camera"] = {k: tuple(v) if isinstance(v, list) else v for k, v in d["camera"].items()}
        return GenerateConfig(**d)

    def stroke_px(self) -> float:
        """The stroke width of the training renders in pixels."""
        return float(self.stroke_width) if self.stroke_width is not None else 3.0 * self.resolution / 512

    def sampler(self, pool: int = 0) -> CameraSampler:
        """The training cameras; ``pool`` > 0 draws each phase from that many fixed poses
        (seeded by ``seed``), for a guidance that caches its views (``camera`` may override)."""
        every = self.camera_every if self.camera_every is not None else max(1, self.steps // 4)
        return CameraSampler(**{"every": every, "pool": pool, "pool_seed": self.seed, **self.camera})
