"""The settings of one generation (``GenerateConfig``), grouped by concern, and their checks."""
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

__all__ = ["GenerateConfig", "ScheduleConfig", "StartConfig", "LossConfig", "VisibilityConfig", "SketchConfig",
           "IconConfig", "ProgressConfig", "INIT_KINDS", "LR_POINTS", "MAX_RESOLUTION", "MAX_BATCH", "MAX_PREVIEW",
           "MAX_PATHS", "MAX_SEED"]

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
class ScheduleConfig:
    """How long and how fast: ``steps``, a ``batch`` of views per step rendered at
    ``resolution`` px, the learning rates (``lr_points`` None: the style's ``LR_POINTS``) and
    ``lr_decay``, the factor they reach at the last step (exponential decay). ``camera``
    overrides fields of ``CameraSampler``; ``camera_every`` (None: a quarter of the steps,
    the authors' 500 of 2000) is how often its ranges shrink. ``stop_early``: training ends
    before ``steps`` once the loss and the kept strokes stop changing (``STOP_CHANGE``)."""

    steps: int = 1000
    batch: int = 4
    resolution: int = 224
    lr_points: float | None = None
    lr_colors: float = 0.01
    lr_field: float = 1e-3
    lr_decay: float = 0.1
    camera: dict = field(default_factory=dict)
    camera_every: int | None = None
    stop_early: bool = True


@dataclass
class StartConfig:
    """Where the paths start: ``init`` chooses the initial paths (see ``initial_art``);
    ``init_scale`` enlarges the fresh strokes/loops of the authors' rule
    (``core.vector.paths.init_from_points``), ``init_length`` is the length of the strokes
    laid along the target lines, ``init_points`` the points they are drawn from; with
    ``respawn`` strokes that collapse are laid again where the lines have no stroke (every
    tenth of the run, until 70%)."""

    init: str = "auto"
    init_scale: float = 4.0
    init_length: float = 0.1
    init_points: int = 4096
    respawn: bool = True


@dataclass
class LossConfig:
    """The image loss (``core.vector.losses``) and the weights of its networks (None: found
    by ``core.weights``)."""

    loss: str = "structure"
    clip_model: str | None = None
    vgg_model: str | None = None


@dataclass
class VisibilityConfig:
    """The visibility rule (``core.visibility``): curves of importance under ``tau_alpha`` go
    to the depth vote, ``a`` and ``vote_fraction`` its parameters; hidden pieces are drawn at
    ``hidden_opacity`` in previews and exports."""

    tau_alpha: float = 0.75
    a: float = 0.25
    vote_fraction: float = 0.75
    hidden_opacity: float = 0.2


@dataclass
class SketchConfig:
    """What only sketches use.

    ``segments``: cubics per stroke (open, joined C0; icons' loops are always 4). 1 is the
    paper's one-cubic stroke; more let a stroke follow a long feature: crease strokes then
    cover up to ``segments`` x ``CREASE_STROKE`` x ``init_length`` of a crease, while fresh
    line and respawned strokes keep ``init_length`` (straight, they would cut across a
    curved line) with their control points evenly along it.
    ``contour_layer`` (guidances that know their silhouettes): the exact view-dependent
    contours (``core.visibility.contours``) are drawn beside the strokes, so training
    composites the targets' silhouettes over the strokes' render and strokes are laid on
    the other lines only: they spend themselves on creases and inner features. False is
    the paper's mode, where strokes alone draw everything. ``min_on_line``: a finished
    sketch with the contour layer keeps only strokes whose visible samples lie on the
    guidance's lines (within 3 px at 256 px, silhouettes included) at least that share of
    the time over 16 views; the others draw nothing a line drawing has (0 keeps all);
    strokes shorter than half ``init_length`` go too (dashes from most views), and so do
    strokes on the silhouettes in more than ``MAX_ON_CONTOUR`` of the time (they repeat
    the layer). ``surface_weight`` weighs ``losses.sunk_penalty`` (0 turns it off), which
    keeps strokes from settling just under the guidance's surface, where exact ray casting
    hides them; ``surface_lift`` lifts the handed-out strokes that far off the guidance mesh
    (``core.vector.surface_lift``; 0: off). ``bend_weight`` weighs ``losses.bend_penalty``
    (curls and hairpins). ``detail``: the drawing's scale as a share of the object's
    diameter (``core.guidance.detail.DETAIL``, the Detail setting): strokes start on the
    ridges and valleys found at it (0: creases only); a mesh guidance's own ``detail``
    should match. Strokes laid on such feature lines move at ``FEATURE_RATE`` of the others'
    steps.
    """

    segments: int = STYLES["sketch"][1]
    contour_layer: bool = True
    min_on_line: float = 0.85
    surface_weight: float = 10.0
    surface_lift: float = LIFT
    bend_weight: float = 0.05
    detail: float = DETAIL


@dataclass
class IconConfig:
    """What only icons use (``core.vector.icons``).

    ``opaque_fills`` fixes every fill's alpha at 1 and draws all loops opaque in training:
    the far-to-near order alone hides what lies behind, so the field stays untrained and
    important and every loop is drawn in every view, as training drew it (a loop lying
    behind the surface it paints still fills that part of the silhouette); False learns
    translucent fills with the field's opacities, as the paper does. ``palette_size``
    colours (0: no snap) the finished icon's fills are snapped to: the colours of the
    guidance's targets for a fixed guidance, else a k-means of the fills. ``shape_weight``
    weighs ``icons.sliver_penalty`` (needles and self-crossing loops)."""

    opaque_fills: bool = True
    palette_size: int = PALETTE_SIZE
    shape_weight: float = 1.0


@dataclass
class ProgressConfig:
    """A running generation's events (every ``event_every`` steps, a ``preview_size`` px
    preview), checkpoints (every ``checkpoint_every`` steps to ``checkpoint_path``; 0: none)
    and recoveries from non-finite steps (at most ``max_recoveries``)."""

    event_every: int = 10
    preview_size: int = 128
    checkpoint_every: int = 0
    checkpoint_path: str | None = None
    max_recoveries: int = 3


@dataclass
class GenerateConfig:
    """Everything one generation depends on, grouped by concern. Lengths are in the
    normalised object space (the object fits the unit sphere); ``stroke_width`` and
    ``resolution`` are in pixels of the training renders. ``stroke_width=None`` is the
    paper's 3 px at 512 px scaled to ``resolution``, which is also the width of the mesh
    guidance's fine lines: the ink of a stroke lying on a target line then matches the
    line's, so the structure loss has no reason to shorten or lengthen strokes that sit on
    lines.

    Saved (artifacts, checkpoints, the .blend, ``metrics.json``) as one flat dict of the
    settings' names (``to_dict`` / ``from_dict``), the names the panel and the command
    lines use too: files written before the grouping read as they were.
    """

    style: str = "sketch"
    n_paths: int = 64
    seed: int = 0
    device: str = "cpu"
    stroke_width: float | None = None
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    start: StartConfig = field(default_factory=StartConfig)
    losses: LossConfig = field(default_factory=LossConfig)
    visibility: VisibilityConfig = field(default_factory=VisibilityConfig)
    sketch: SketchConfig = field(default_factory=SketchConfig)
    icon: IconConfig = field(default_factory=IconConfig)
    progress: ProgressConfig = field(default_factory=ProgressConfig)

    def __post_init__(self):
        if self.schedule.lr_points is None and isinstance(self.style, str) and self.style in LR_POINTS:
            self.schedule = dataclasses.replace(self.schedule, lr_points=LR_POINTS[self.style])
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the first bad setting (by its flat name)."""
        flat = self.to_dict()
        _one_of("style", flat["style"], sorted(STYLES))
        _one_of("loss", flat["loss"], LOSS_KINDS)
        _one_of("init", flat["init"], INIT_KINDS)
        if not isinstance(self.device, str) or not _DEVICE.match(self.device):
            raise ValueError(f"device must be 'cpu', 'cuda', 'cuda:N' or 'mps', got {self.device!r}")
        for name, (low, high) in _INTEGER_RANGES.items():
            _integer(name, flat[name], low, high)
        if flat["camera_every"] is not None:
            _integer("camera_every", flat["camera_every"], 1, None)
        for name in ("lr_points", "lr_colors", "lr_field", "init_scale", "init_length"):
            _number(name, flat[name], 0.0, math.inf, low_open=True)
        for name, lo, hi in (("lr_decay", 1e-6, 1.0), ("tau_alpha", 0.0, 1.0), ("vote_fraction", 0.0, 1.0),
                             ("hidden_opacity", 0.0, 1.0), ("a", 0.0, math.inf),
                             ("surface_weight", 0.0, math.inf), ("shape_weight", 0.0, math.inf),
                             ("bend_weight", 0.0, math.inf), ("surface_lift", 0.0, BAND), ("detail", 0.0, 0.5),
                             ("min_on_line", 0.0, 1.0)):
            _number(name, flat[name], lo, hi)
        if self.stroke_width is not None:
            _number("stroke_width", self.stroke_width, 0.0, math.inf)
            problem = stroke_width_problem(self.style, self.stroke_width)
            if problem:
                raise ValueError(f"stroke_width: {problem}")
        for name in ("clip_model", "vgg_model", "checkpoint_path"):
            if flat[name] is not None and not isinstance(flat[name], str):
                raise ValueError(f"{name} must be None or a path, got {flat[name]!r}")
        for name in ("respawn", "contour_layer", "opaque_fills", "stop_early"):
            if not isinstance(flat[name], bool):
                raise ValueError(f"{name} must be True or False, got {flat[name]!r}")
        _check_camera(flat["camera"])
        if flat["checkpoint_every"] and not flat["checkpoint_path"]:
            raise ValueError("checkpoint_every needs a checkpoint_path")

    def to_dict(self) -> dict:
        """The settings as one flat dict by name in ``SAVED_ORDER`` (JSON-able but for the
        camera's tuples)."""
        flat = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            flat.update(dataclasses.asdict(value) if f.name in _GROUPS else {f.name: value})
        return {name: flat[name] for name in SAVED_ORDER}

    @staticmethod
    def from_dict(d: dict) -> "GenerateConfig":
        """The config of a ``to_dict`` (or JSON) dict of flat names, the panel's and the
        command lines' too; ValueError names a bad or unknown setting."""
        if not isinstance(d, dict):
            raise ValueError(f"GenerateConfig settings must be a dict, got {type(d).__name__}")
        d = {k: v for k, v in d.items() if k not in _RETIRED}
        unknown = set(d) - set(_GROUP_OF)
        if unknown:
            raise ValueError(f"unknown GenerateConfig settings {sorted(unknown, key=str)}")
        if isinstance(d.get("camera"), dict):  # JSON turns the sampler's tuples into lists
            d["camera"] = {k: tuple(v) if isinstance(v, list) else v for k, v in d["camera"].items()}
        top = {k: v for k, v in d.items() if _GROUP_OF[k] is None}
        groups = {g: kind(**{k: v for k, v in d.items() if _GROUP_OF[k] == g}) for g, kind in _GROUPS.items()}
        return GenerateConfig(**top, **groups)

    def stroke_px(self) -> float:
        """The stroke width of the training renders in pixels."""
        return float(self.stroke_width) if self.stroke_width is not None else 3.0 * self.schedule.resolution / 512

    def sampler(self, pool: int = 0) -> CameraSampler:
        """The training cameras; ``pool`` > 0 draws each phase from that many fixed poses
        (seeded by ``seed``), for a guidance that caches its views (``camera`` may override)."""
        s = self.schedule
        every = s.camera_every if s.camera_every is not None else max(1, s.steps // 4)
        return CameraSampler(**{"every": every, "pool": pool, "pool_seed": self.seed, **s.camera})


# The flat names in the order the one flat dataclass had before the grouping (a new setting
# goes last): artifacts, checkpoints and metrics.json are written as they were, byte for byte.
SAVED_ORDER = ("style", "n_paths", "steps", "batch", "resolution", "seed", "lr_points", "lr_colors", "lr_field",
               "lr_decay", "tau_alpha", "a", "vote_fraction", "hidden_opacity", "camera", "camera_every", "loss",
               "clip_model", "vgg_model", "device", "stroke_width", "init", "init_scale", "init_length",
               "init_points", "respawn", "contour_layer", "min_on_line", "event_every", "preview_size",
               "checkpoint_every", "checkpoint_path", "max_recoveries", "surface_weight", "surface_lift",
               "opaque_fills", "palette_size", "shape_weight", "bend_weight", "segments", "detail", "stop_early")
# The groups by attribute name, and the group (None: the config itself) of each flat name.
_GROUPS = {f.name: f.default_factory for f in dataclasses.fields(GenerateConfig)
           if f.default_factory is not dataclasses.MISSING}
_GROUP_OF = {**{f.name: None for f in dataclasses.fields(GenerateConfig) if f.name not in _GROUPS},
             **{f.name: group for group, kind in _GROUPS.items() for f in dataclasses.fields(kind)}}
