"""The joint optimisation loop of the vector branch: config, events, cancel, NaN guard, checkpoints.

``generate(config, guidance)`` seeds paths on ``guidance.initial_points``, then each step
samples a batch of training cameras (``core.camera.CameraSampler``), asks the guidance for
its targets at progress ``p = step / steps`` (a text guidance steps its own Gaussians there),
renders the paths with the training opacity of the visibility module (curves the importance
field deems unimportant are drawn with their importance as opacity) and takes one Adam step
on the control points, the icon fills and the importance field.

Reproducibility: every random draw comes from generators seeded by ``config.seed`` (init,
cameras, loss augmentations) plus torch's global RNG, which is seeded at the start and saved
in checkpoints; on CPU the same seed gives the same result and a resumed checkpoint continues
on the same trajectory as an uninterrupted run.
"""
from __future__ import annotations

import copy
import dataclasses
import math
import pickle
import re
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ..camera import CameraSampler, orbit_camera
from ..device import pick_device
from ..files import check_writable
from ..guidance.base import object_diameter
from ..guidance.detail import DETAIL
from ..guidance.features import feature_polylines, line_strokes
from ..vector.icons import PALETTE_SIZE, regions_init, sliver_penalty, target_palette
from ..vector.losses import LOSS_KINDS, bend_penalty, build_loss, sunk_penalty
from ..vector.palette import palette, snap
from ..vector.paths import (MAX_SEGMENTS, STYLES, VectorArt, farthest_point_seeds, init_from_points, stroke_width_problem,
                    voxel_downsample)
from ..vector.raster import render_batch
from ..vector.surface_lift import BAND, LIFT, lift_off_surface
from ..visibility import (ImportanceField, VisibilityEvaluator, curve_visibility, split_by_verdict,
                         training_opacity)
from .artifact import Artifact

__all__ = ["GenerateConfig", "Event", "TrainingDiverged", "generate", "initial_art", "line_points",
           "strokes_along_lines", "CHECKPOINT_VERSION", "INIT_KINDS"]

CHECKPOINT_VERSION = 1
# Learning rate of the control points per style. Sketch strokes start on the mesh's own
# lines and only need to settle: at 0.01 they wandered off into curls across the face
# (Suzanne, 600 steps: the eyes no longer read), at 0.003 they stay on the features
# (contour recall 0.962 -> 0.955, precision 0.948 -> 0.944, and a drawing that reads).
LR_POINTS = {"sketch": 0.003, "icon": 0.01}
# How much longer than a fresh line stroke a stroke laid on a crease may be: creases are
# exact 3D lines, so a longer cubic fits them from the start.
CREASE_STROKE = 3.0
# At most this share of the strokes starts on feature lines (creases, ridges, valleys; the
# most salient first), the rest where the lines have no stroke yet: salience alone would
# spend them all on a few strong features. With the contour layer the outline is drawn and
# the features are what is left to draw; in the paper's mode strokes draw the silhouettes
# too, and half start on the line drawing of 16 views.
CREASE_SHARE = {True: 0.9, False: 0.5}
# Feature strokes weighed for each one kept: those on the silhouettes make way for the next.
CANDIDATES = 3
# A finished stroke whose visible samples lie on the silhouettes (within 3 px at 256 px) in
# more than this share of the views repeats the contour layer: it goes. Below it, the
# export hides its pieces where the layer draws them (``core.visibility.layer_overlap``): a nose's
# crest is the outline from the side and an inner line from the front.
MAX_ON_CONTOUR = 0.8
# A stroke laid on a feature line (a crease, ridge or valley: an exact 3D line) moves at
# this share of the others' steps: it only settles. At full steps the line targets' pull
# took it off its line (sculpted head, 150 steps: 0.81 of the inner pixels drawn after
# the first step, 0.64 at the end; 0.76 at this rate).
FEATURE_RATE = 0.1
# The stopping rule: every tenth of the steps, training stops once no stroke collapsed
# since the last check (the kept strokes stand) and the mean loss of that tenth is within
# this share of the tenth before's (the coarse-to-fine targets are part of it: while they
# sharpen the loss moves).
STOP_CHANGE = 0.01
STOP_WINDOW = 10  # steps at least in each mean: a step's loss depends on its random cameras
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


@dataclass
class Event:
    """Progress of a running generation, posted every ``event_every`` steps and at the end.

    ``art`` is ``VectorArt.to_numpy()``; ``preview`` an ``(h, w, 3)`` uint8 render of a fixed
    view with visible strokes opaque and hidden ones at ``hidden_opacity``. ``phase``: "placing"
    while collapsed strokes are still moved to undrawn lines, then "settling", and "done"
    (``step`` may then be short of ``total``: the stopping rule ended training).
    """

    step: int
    total: int
    losses: dict
    art: dict
    preview: np.ndarray
    elapsed_s: float
    eta_s: float
    gaussians: dict | None = None
    phase: str = "training"


class TrainingDiverged(RuntimeError):
    """The loss or the parameters stayed non-finite after every allowed recovery."""


def _cancelled(cancel) -> bool:
    if cancel is None:
        return False
    if isinstance(cancel, threading.Event) or hasattr(cancel, "is_set"):
        return bool(cancel.is_set())
    return bool(cancel())


class _Run:
    """The optimised state (paths, fills, field, Adam) and what resuming needs (RNG, step)."""

    def __init__(self, cfg: GenerateConfig, guidance, loss_fn, device: torch.device):
        self.cfg, self.guidance, self.loss_fn, self.device = cfg, guidance, loss_fn, device
        art, cloud, features = _initial(cfg, guidance)
        self.respawn = _Respawner(cloud, cfg.init_length) if cloud is not None and cfg.respawn else None
        self.anchored = (torch.arange(art.n_paths) < features).to(device)  # on feature lines: FEATURE_RATE
        self.initial = art.detach()
        self.points = art.points.to(device).clone().requires_grad_(True)
        self.colors = art.colors.to(device).clone().requires_grad_(cfg.style == "icon")
        self.field = ImportanceField(seed=cfg.seed).to(device)
        groups = [{"params": [self.points], "lr": cfg.lr_points, "base_lr": cfg.lr_points},
                  {"params": list(self.field.parameters()), "lr": cfg.lr_field, "base_lr": cfg.lr_field}]
        if cfg.style == "icon":
            groups.append({"params": [self.colors], "lr": cfg.lr_colors, "base_lr": cfg.lr_colors})
        self.optimizer = torch.optim.Adam(groups)
        self.camera_gen = torch.Generator().manual_seed(cfg.seed + 1)
        self.step = 0
        self.lr_scale = 1.0
        self.recoveries = 0
        self.history: list[dict] = []
        self.elapsed = 0.0
        self.stopped = False  # the stopping rule ended training
        self._surface = None  # the guidance's SurfaceSample (or False), built on first use
        self._output = None   # (step, art) last handed out: the final one is asked for twice

    @property
    def finished(self) -> bool:
        return self.step >= self.cfg.steps or self.stopped

    def output_art(self) -> VectorArt:
        """The art handed out (events, artifact) on the CPU: sketch strokes lifted off the
        guidance's surface when it has one (``core.vector.surface_lift``: whole pieces instead of
        dashes under exact ray casting), and once the run is complete without the strokes
        that lie on no line (``_on_line_share``). Training goes on from the raw points."""
        if self._output is not None and self._output[0] == self.step:
            return self._output[1]
        art = self.art().detach().to("cpu")
        if self.cfg.style == "icon":
            if self.finished and self.cfg.palette_size > 0:
                art = self._snapped(art)
            self._output = (self.step, art)
            return art
        if self.cfg.surface_lift > 0:
            if self._surface is None:  # built once; False: the guidance knows no surface
                make = getattr(self.guidance, "surface_sample", None)  # duck-typed guidances lack it
                self._surface = (make(self.cfg.seed) if make is not None else None) or False
            if self._surface:
                art = lift_off_surface(art, self._surface, lift=self.cfg.surface_lift)
        # A finished stroke that crosses empty space (a splat's hole) draws nothing of the
        # object from any view: the guidance that can tell drops it (``strokes_on_object``);
        # the paper's mode keeps its strokes, as it keeps those on no line.
        on_object = getattr(self.guidance, "strokes_on_object", None)  # duck-typed guidances lack it
        if self.finished and self.cfg.contour_layer and on_object is not None:
            art = on_object(art)
        # With the contour layer strokes draw view-independent lines, so one that lies on no
        # line in most views is noise; in the paper's mode a stroke on the silhouette of a
        # few views is the best a fixed stroke can do, and stays.
        if (self.finished and self.cfg.min_on_line > 0 and self.cfg.contour_layer
                and hasattr(self.guidance, "lines")):
            share, on_contour = _on_line_share(art, self.guidance, copy.deepcopy(self.field).cpu(), self.cfg)
            # A stroke shorter than half a fresh one (~6 px in a 256 px test view) is a dash
            # or a dot from most views, wherever it lies.
            share[_polygon_length(art.points.numpy()) < 0.5 * self.cfg.init_length] = 0.0
            keep = (share >= self.cfg.min_on_line) & (on_contour <= MAX_ON_CONTOUR)
            if not keep.any():  # an empty drawing helps nobody: keep the best stroke
                keep[int(np.argmax(share))] = True
            art = art.subset(torch.as_tensor(np.flatnonzero(keep)))
        self._output = (self.step, art)
        return art

    def _snapped(self, art: VectorArt) -> VectorArt:
        """The finished icon with its fills snapped to ``palette_size`` colours: those of a
        fixed guidance's targets (the flat colours a person sees), else of the fills."""
        rgb = art.colors[:, :3].double().numpy()
        if self.guidance.state_dict():  # targets that move with the guidance: its fills decide
            centres = palette(rgb, np.ones(len(rgb)), self.cfg.palette_size)
        else:
            centres = target_palette(self.guidance, _line_views(self.cfg.resolution), self.cfg.palette_size)
        colors = art.colors.clone()
        colors[:, :3] = torch.as_tensor(snap(rgb, centres), dtype=colors.dtype)
        return VectorArt(art.points, art.style, colors, art.stroke_width)

    def art(self) -> VectorArt:
        colors = self.colors
        if self.cfg.style == "icon" and self.cfg.opaque_fills:
            colors = torch.cat([colors[:, :3], torch.ones_like(colors[:, 3:])], 1)
        return VectorArt(self.points, self.cfg.style, colors, self.cfg.stroke_px())

    def set_lr(self) -> None:
        decay = self.cfg.lr_decay ** (self.step / max(1, self.cfg.steps - 1))
        for g in self.optimizer.param_groups:
            g["lr"] = g["base_lr"] * self.lr_scale * decay

    def finite(self) -> bool:
        tensors = [self.points, self.colors, *self.field.parameters()]
        return all(bool(torch.isfinite(t).all()) for t in tensors)

    # -- snapshots (NaN guard) and checkpoints ------------------------------------------
    def snapshot(self) -> dict:
        return {"points": self.points.detach().clone(), "colors": self.colors.detach().clone(),
                "field": copy.deepcopy(self.field.state_dict()),
                "optimizer": copy.deepcopy(self.optimizer.state_dict())}

    def restore(self, snap: dict) -> None:
        with torch.no_grad():
            self.points.copy_(snap["points"])
            self.colors.copy_(snap["colors"])
        self.field.load_state_dict(snap["field"])
        self.optimizer.load_state_dict(copy.deepcopy(snap["optimizer"]))

    def save_checkpoint(self, path: str) -> None:
        state = {"version": CHECKPOINT_VERSION, "config": self.cfg.to_dict(), "step": self.step,
                 "lr_scale": self.lr_scale, "recoveries": self.recoveries, "history": self.history,
                 "elapsed": self.elapsed, **self.snapshot(),
                 "camera_rng": self.camera_gen.get_state(), "torch_rng": torch.get_rng_state(),
                 "loss_rng": [g.get_state() for g in self._loss_generators()],
                 "guidance": self.guidance.state_dict()}
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        torch.save(state, tmp)
        tmp.replace(path)  # never leave a half-written checkpoint behind

    def load_checkpoint(self, path) -> None:
        """Continue from a checkpoint of this config; ValueError names what is wrong with it."""
        path = Path(path)
        state = _read_checkpoint(path)
        _check_checkpoint(state, path, self)
        try:
            self.restore(state)
            self.camera_gen.set_state(state["camera_rng"])
            torch.set_rng_state(state["torch_rng"])
            for g, s in zip(self._loss_generators(), state["loss_rng"]):
                g.set_state(s)
            self.guidance.load_state_dict(state["guidance"])
        except (RuntimeError, ValueError, KeyError, TypeError, IndexError) as exc:
            raise ValueError(f"checkpoint {path} does not fit this run: {exc}") from None
        self.step, self.lr_scale, self.recoveries = int(state["step"]), float(state["lr_scale"]), \
            int(state["recoveries"])
        self.history, self.elapsed = list(state["history"]), float(state["elapsed"])

    def _loss_generators(self) -> list[torch.Generator]:
        """The generators of the losses' random augmentations, in module order."""
        return [m.generator for m in self.loss_fn.modules() if isinstance(getattr(m, "generator", None),
                                                                          torch.Generator)]


def _read_checkpoint(path: Path) -> dict:
    """The checkpoint's contents, read with torch's weights-only unpickler: a checkpoint holds
    tensors and plain data only, so a file that asks for any other Python object (which is
    how a crafted pickle runs code) is refused before anything of it runs."""
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        asked = re.search(r"GLOBAL (\S+)", str(exc))
        raise ValueError(f"checkpoint {path} is refused: it asks for the Python object "
                         f"{asked.group(1) if asked else '(unknown)'}, and a checkpoint holds only tensors "
                         "and plain data (loading other objects could run code)") from None
    except Exception as exc:  # torch raises several types for a truncated/corrupt file
        raise ValueError(f"checkpoint {path} cannot be read: {exc}") from None
    if not isinstance(state, dict) or state.get("version") != CHECKPOINT_VERSION:
        raise ValueError(f"{path} is not a dream3dvg checkpoint of version {CHECKPOINT_VERSION}")
    return state


_CHECKPOINT_TYPES = {"config": dict, "points": torch.Tensor, "colors": torch.Tensor, "field": dict,
                     "optimizer": dict, "history": list, "camera_rng": torch.Tensor,
                     "torch_rng": torch.Tensor, "loss_rng": list, "guidance": dict}


def _check_checkpoint(state: dict, path: Path, run: _Run) -> None:
    """The checks ``load_artifact`` makes on an artifact, for a checkpoint of ``run``'s config:
    every part there with its type, the same config, paths of the run's shape with finite
    points (``VectorArt``'s checks), a step within the run, finite counters."""
    for key, kind in _CHECKPOINT_TYPES.items():
        if not isinstance(state.get(key), kind):
            raise ValueError(f"checkpoint {path} has no valid {key!r} (wanted {kind.__name__}, "
                             f"got {type(state.get(key)).__name__})")
    cfg, saved = run.cfg, state["config"]
    for key in ("style", "n_paths", "steps", "batch", "resolution", "seed", "loss", "contour_layer", "opaque_fills"):
        if saved.get(key) != getattr(cfg, key):
            raise ValueError(f"checkpoint {path} was made with {key}={saved.get(key)!r}, "
                             f"this run has {key}={getattr(cfg, key)!r}")
    for key in ("points", "colors"):
        if tuple(state[key].shape) != tuple(getattr(run, key).shape):
            raise ValueError(f"checkpoint {path}: {key} have shape {tuple(state[key].shape)}, this run's "
                             f"paths need {tuple(getattr(run, key).shape)}")
    try:
        VectorArt(state["points"], cfg.style, state["colors"], cfg.stroke_px())
        _integer("step", state.get("step"), 0, cfg.steps)
        _integer("recoveries", state.get("recoveries"), 0, None)
        _number("lr_scale", state.get("lr_scale"), 0.0, 1.0, low_open=True)
        _number("elapsed", state.get("elapsed"), 0.0, math.inf)
        for key in ("field", "optimizer"):
            _finite_tensors(key, state[key])
    except ValueError as exc:
        raise ValueError(f"checkpoint {path}: {exc}") from None


def _finite_tensors(where: str, value) -> None:
    """ValueError naming the first tensor inside ``value`` (nested dicts and lists) with NaN
    or Inf: a run resumed from it diverges at its first step."""
    if isinstance(value, dict):
        for name, inner in value.items():
            _finite_tensors(f"{where}[{name!r}]", inner)
    elif isinstance(value, (list, tuple)):
        for i, inner in enumerate(value):
            _finite_tensors(f"{where}[{i}]", inner)
    elif torch.is_tensor(value) and value.is_floating_point() and not bool(torch.isfinite(value).all()):
        raise ValueError(f"{where} contains NaN or Inf")


def _stroke_lines(guidance, camera, silhouettes: bool) -> np.ndarray:
    """(H, W) bool: the lines strokes should draw in one view: the guidance's finest lines
    (without silhouettes when a contour layer draws them), else its fine target's ink."""
    if hasattr(guidance, "lines"):
        return guidance.lines(camera, silhouettes=silhouettes)
    target = guidance.targets([camera], 1.0)[0].detach().cpu().numpy()
    return 1.0 - np.tensordot(np.array([0.2126, 0.7152, 0.0722]), target, axes=1) > 0.5


def line_points(guidance, resolution: int, silhouettes: bool = True) -> np.ndarray:
    """``(M, 3)`` points on the lines strokes should draw (``_stroke_lines``) seen from 16
    fixed views (8 azimuths at polar 60 and 100 degrees): the line pixels on the object
    (alpha > 0.5), lifted to 3D with the guidance's depth."""
    pts = []
    views = _line_views(resolution)
    prefetch(guidance, views)
    for cam in views:
        ink = _stroke_lines(guidance, cam, silhouettes)
        depth, alpha = (np.asarray(t.detach().cpu() if torch.is_tensor(t) else t, dtype=np.float64)
                        for t in guidance.depth(cam))
        v, u = np.nonzero(ink & (alpha > 0.5) & (depth > 0))
        z = depth[v, u]
        k = cam.intrinsics()
        cv = np.stack([(u + 0.5 - k[0, 2]) / k[0, 0] * z, (v + 0.5 - k[1, 2]) / k[1, 1] * z, z], 1)
        to_world = np.linalg.inv(cam.view_matrix_cv())
        pts.append(cv @ to_world[:3, :3].T + to_world[:3, 3])
    return np.concatenate(pts) if pts else np.zeros((0, 3))


def prefetch(guidance, cameras) -> None:
    """The guidance's views of ``cameras`` built ahead, in threads where it can
    (``BufferedGuidance.prefetch``); a guidance without views builds nothing."""
    ahead = getattr(guidance, "prefetch", None)
    if ahead is not None:
        ahead(cameras)


def _line_views(resolution: int) -> list:
    """The 16 fixed views strokes are laid and judged from (8 azimuths at polar 60 and 100)."""
    return [orbit_camera(4.0, azimuth + (22.5 if polar > 90 else 0.0), polar, 0.6, resolution, resolution)
            for polar in (60.0, 100.0) for azimuth in range(0, 360, 45)]


def _on_line_share(art: VectorArt, guidance, field, cfg: GenerateConfig, k: int = 32
                   ) -> tuple[np.ndarray, np.ndarray]:
    """``(n,)`` twice: the share of each stroke's visible samples, over the 16 line views,
    that lie within 3 px (at 256 px) of the guidance's lines, and of its silhouettes alone;
    0 for a stroke no view shows."""
    from scipy.ndimage import distance_transform_edt

    on, contour, seen = np.zeros(art.n_paths), np.zeros(art.n_paths), np.zeros(art.n_paths)
    radius = 3.0 * cfg.resolution / 256
    evaluator = VisibilityEvaluator(art, field, depth_fn=guidance.depth, tau_alpha=cfg.tau_alpha, a=cfg.a,
                                    vote_fraction=cfg.vote_fraction, k=k)
    views = _line_views(cfg.resolution)
    prefetch(guidance, views)
    for cam in views:
        vis = evaluator(cam)
        lines, inner = guidance.lines(cam), guidance.lines(cam, silhouettes=False)
        xy = cam.project(evaluator.samples)[0].reshape(art.n_paths, k, 2)
        col, row = (np.floor(xy[..., i]).astype(int) for i in (0, 1))
        inside = (col >= 0) & (col < cam.width) & (row >= 0) & (row < cam.height)
        shown = vis.sample_visible & inside
        for total, drawn in ((on, lines), (contour, lines & ~inner)):
            hit = np.zeros_like(shown)
            hit[shown] = (distance_transform_edt(~drawn) <= radius)[row[shown], col[shown]]
            total += hit.sum(1)
        seen += shown.sum(1)
    return tuple(np.where(seen > 0, t / np.maximum(seen, 1), 0.0) for t in (on, contour))


def _line_direction(down: np.ndarray, tree, seed: np.ndarray, radius: float, fallback: np.ndarray) -> np.ndarray:
    """Main axis of the line cloud within ``radius`` of ``seed`` (PCA), else ``fallback``."""
    near = down[tree.query_ball_point(seed, radius)]
    if len(near) >= 3:
        return np.linalg.svd(near - near.mean(0), full_matrices=False)[2][0]
    return fallback / max(np.linalg.norm(fallback), 1e-12)


def _straight(seed: np.ndarray, direction: np.ndarray, length: float, segments: int = 1) -> np.ndarray:
    """(3 segments + 1, 3) control points of a straight stroke of ``length`` centred on
    ``seed``, evenly spaced (each cubic then moves at constant speed)."""
    return seed[None] + direction[None] * (np.linspace(-0.5, 0.5, 3 * segments + 1) * length)[:, None]


def strokes_along_lines(cloud: np.ndarray, n_paths: int, length: float, generator: torch.Generator,
                        stroke_width: float, voxel: float = 0.02, segments: int = 1) -> VectorArt:
    """Straight strokes of ``length`` (of ``segments`` cubics) centred on ``n_paths``
    farthest-point seeds of a line cloud, each along the main axis of the cloud around its
    seed (PCA of the points within ``length``), so a fresh stroke already lies along its line."""
    from scipy.spatial import cKDTree

    down = voxel_downsample(cloud, voxel)
    seeds = farthest_point_seeds(down, n_paths, generator)
    tree = cKDTree(down)
    fallbacks = torch.randn((n_paths, 3), generator=generator, dtype=torch.float64).numpy()
    points = [_straight(s, _line_direction(down, tree, s, length, f), length, segments)
              for s, f in zip(seeds, fallbacks)]
    return VectorArt(torch.as_tensor(np.stack(points), dtype=torch.float32), "sketch", stroke_width=stroke_width)


def _polygon_length(points: np.ndarray) -> np.ndarray:
    """(n,) length of each path's control polygon (an upper bound of the curve's)."""
    return np.linalg.norm(np.diff(points, axis=1), axis=-1).sum(1)


def _collapsed(p: np.ndarray, length: float) -> np.ndarray:
    """Indices of the strokes whose control polygon is shorter than a quarter of ``length``."""
    return np.nonzero(_polygon_length(p) < 0.25 * length)[0]


class _Respawner:
    """Moves strokes that collapsed (control polygon shorter than a quarter of ``length``:
    strokes the loss shrank because no line wanted them) onto the part of the line cloud
    farthest from every other stroke, and clears their Adam moments. Deterministic."""

    def __init__(self, cloud: np.ndarray, length: float, voxel: float = 0.02):
        from scipy.spatial import cKDTree

        self.down = voxel_downsample(cloud, voxel)
        self.tree = cKDTree(self.down)
        self.length = float(length)

    def lay(self, p: np.ndarray, dead: np.ndarray) -> np.ndarray:
        """``p (n, 3 s + 1, 3)`` with the strokes ``dead`` laid, one after the other, where the
        line cloud is farthest from every other stroke (the others: all but ``dead``)."""
        from scipy.spatial import cKDTree

        p = p.copy()
        segments = (p.shape[1] - 1) // 3
        alive = np.setdiff1d(np.arange(len(p)), dead)
        t = np.linspace(0.0, 1.0, 8)[:, None, None, None]  # 8 points on each control-polygon leg
        samples = (p[alive, :-1] * (1 - t) + p[alive, 1:] * t).reshape(-1, 3)
        gap = cKDTree(samples).query(self.down)[0] if len(samples) else np.full(len(self.down), np.inf)
        for i in dead:
            seed = self.down[int(np.argmax(gap))]
            p[i] = _straight(seed, _line_direction(self.down, self.tree, seed, self.length, p[i, -1] - p[i, 0]
                                                   + np.array([1e-3, 0.0, 0.0])), self.length, segments)
            gap = np.minimum(gap, np.linalg.norm(self.down - seed, axis=1))
        return p

    def __call__(self, points: torch.Tensor, optimizer: torch.optim.Optimizer) -> np.ndarray:
        """The indices of the strokes moved (none when all or none collapsed)."""
        with torch.no_grad():
            p = points.detach().cpu().double().numpy()
            dead = _collapsed(p, self.length)
            if len(dead) == 0 or len(dead) == len(p):
                return dead[:0]
            points[dead] = torch.as_tensor(self.lay(p, dead)[dead], dtype=points.dtype, device=points.device)
            state = optimizer.state.get(points, {})
            for key in ("exp_avg", "exp_avg_sq"):
                if key in state:
                    state[key][dead] = 0
        return dead


def initial_art(cfg: GenerateConfig, guidance) -> VectorArt:
    """The untrained paths of ``cfg`` (see ``_initial``)."""
    return _initial(cfg, guidance)[0]


def _initial(cfg: GenerateConfig, guidance) -> tuple[VectorArt, np.ndarray | None, int]:
    """The untrained paths of ``cfg`` (deterministic in ``cfg.seed``), the line cloud
    they were laid on (None for the points rule) and how many of them, the first, lie on
    feature lines.

    ``init="points"``: the authors' rule, seeds by farthest-point sampling of
    ``guidance.initial_points`` with tiny random strokes / small loops. ``init="lines"``
    (sketches): cubics fitted to the guidance mesh's creases, most salient first
    (``core.guidance.features``, up to ``CREASE_STROKE`` x ``init_length`` long per cubic, for at most
    ``CREASE_SHARE`` of the strokes), then straight
    strokes along the lines of the guidance's own targets (``line_points``) where those
    have no stroke yet: strokes start where the loss wants them. ``"auto"`` takes "lines" for
    sketches with a fixed guidance (one without optimised state, whose targets are pure
    functions of the camera, so asking for a few is free of side effects), else "points";
    for icons it takes "regions": loops on the colour regions of such a guidance's targets
    (``icons.regions_init``).
    """
    generator = torch.Generator().manual_seed(cfg.seed)
    kind = cfg.init
    if kind == "auto":
        kind = ("lines" if cfg.style == "sketch" else "regions") if not guidance.state_dict() else "points"
    if kind == "regions":
        if cfg.style != "icon":
            raise ValueError("init='regions' is for icons; sketches start from lines or points")
        art = regions_init(guidance, _line_views(cfg.resolution), cfg.n_paths, generator,
                           cfg.palette_size or PALETTE_SIZE, cfg.stroke_px())
        if art is not None:
            return art, None, 0
    if kind == "lines":
        if cfg.style != "sketch":
            raise ValueError("init='lines' is for sketches; icons start from points")
        cloud = line_points(guidance, cfg.resolution, silhouettes=not cfg.contour_layer)
        creases = _feature_strokes(cfg, guidance)
        if len(cloud) >= 3:
            art = strokes_along_lines(cloud, cfg.n_paths, cfg.init_length, generator, cfg.stroke_px(),
                                      segments=cfg.segments)
            if len(creases):  # the creases first, the rest where the line cloud has no stroke
                p = art.points.double().numpy()
                p[:len(creases)] = creases
                p = _Respawner(cloud, cfg.init_length).lay(p, np.arange(len(creases), len(p)))
                art = VectorArt(torch.as_tensor(p, dtype=torch.float32), "sketch", stroke_width=cfg.stroke_px())
            return art, cloud, len(creases)
    cloud = np.asarray(guidance.initial_points(cfg.init_points, generator), dtype=np.float64)
    return init_from_points(cloud, cfg.n_paths, cfg.style, generator=generator, scale=cfg.init_scale,
                            stroke_width=cfg.stroke_px(), segments=cfg.segments), None, 0


def _feature_lines(cfg: GenerateConfig, guidance) -> list:
    """The guidance's 3D feature lines: a mesh's creases, ridges and valleys
    (``core.guidance.features``), else those the guidance finds itself (``feature_lines``: a splat's
    colour-region boundaries), else none."""
    mesh = getattr(guidance, "surface_mesh", None)
    if mesh is not None:
        return feature_polylines(mesh, guidance.crease_angle, cfg.detail * object_diameter(mesh))
    own = getattr(guidance, "feature_lines", None)  # duck-typed guidances lack it
    return [] if own is None else own(_line_views(cfg.resolution))


def _feature_strokes(cfg: GenerateConfig, guidance) -> np.ndarray:
    """Strokes on the guidance's feature lines (``_feature_lines``), the most salient first, for
    at most ``CREASE_SHARE`` of the paths; with the contour layer, only those that lie on
    the silhouettes at most ``MAX_ON_CONTOUR`` of the time (the layer draws the others):
    the next most salient take their place."""
    layered = cfg.contour_layer and hasattr(guidance, "lines")
    n = int(CREASE_SHARE[layered] * cfg.n_paths)
    lines = _feature_lines(cfg, guidance)
    strokes = line_strokes(lines, CANDIDATES * n if layered else n, CREASE_STROKE * cfg.init_length,
                           cfg.init_length / 2, cfg.segments)
    if layered and len(strokes):
        art = VectorArt(torch.as_tensor(strokes, dtype=torch.float32), "sketch", stroke_width=cfg.stroke_px())
        strokes = strokes[_on_line_share(art, guidance, None, cfg)[1] <= MAX_ON_CONTOUR]
    return strokes[:n]


def _preview(run: _Run, camera) -> np.ndarray:
    """The fixed preview view of the handed-out art as the SVG export draws it: visible pieces
    opaque, hidden ones at ``hidden_opacity``."""
    cfg = run.cfg
    with torch.no_grad():
        art = run.output_art().to(run.device)
        vis = curve_visibility(art, camera, field=run.field, depth_fn=run.guidance.depth,
                               tau_alpha=cfg.tau_alpha, a=cfg.a, vote_fraction=cfg.vote_fraction)
        pieces, shown = split_by_verdict(art, vis)
        opacity = torch.where(torch.as_tensor(shown), 1.0, cfg.hidden_opacity).to(pieces.points.dtype)
        img = render_batch(pieces, [camera], opacity=opacity[None])[0]
    return (img.clamp(0, 1).permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)


def _gaussians(guidance) -> dict | None:
    g = guidance.gaussians
    return None if g is None else g.to_numpy()


def _artifact(run: _Run, cancelled: bool) -> Artifact:
    art = run.output_art()
    transform = getattr(run.guidance, "transform", None)
    transform = np.eye(4) if transform is None else np.asarray(transform, dtype=np.float64)
    return Artifact(art=art, field=run.field.to_dict(),
                    gaussians=_gaussians(run.guidance), config=run.cfg.to_dict(), step=run.step,
                    history=list(run.history), transform=transform,
                    extra={"cancelled": cancelled, "stopped_early": run.stopped, "recoveries": run.recoveries,
                           "lr_scale": run.lr_scale,
                           "elapsed_s": run.elapsed, "initial_points": run.initial.points.numpy()})


def generate(config: GenerateConfig, guidance, on_event: Callable[[Event], None] | None = None,
             cancel=None, resume=None) -> "Artifact":
    """Optimise ``config.n_paths`` paths against ``guidance``; returns an ``Artifact``.

    ``cancel``: a ``threading.Event`` or a callable, checked before every step; when set the
    last good state comes back with ``extra["cancelled"] = True`` and ``step < steps``.
    ``resume``: a checkpoint path written by an earlier run of the same config.
    Raises ``TrainingDiverged`` when the loss or parameters stay non-finite after
    ``max_recoveries`` restores of the last good state (each halving the learning rates).
    """
    if isinstance(config, dict):
        config = GenerateConfig.from_dict(config)
    config.validate()
    if guidance.style != config.style:
        raise ValueError(f"guidance style {guidance.style!r} differs from config style {config.style!r}")
    device = pick_device(config.device)
    if config.checkpoint_every:
        check_writable(config.checkpoint_path, "checkpoint")
    loss_fn = build_loss(config.loss, config.style, config.clip_model, config.vgg_model, seed=config.seed + 2)
    # Our own seeded global RNG for whatever draws from it; the caller's stays as it was.
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        torch.manual_seed(config.seed + 3)
        run = _Run(config, guidance, loss_fn, device)
        if resume is not None:
            run.load_checkpoint(resume)
        return _train(run, on_event, cancel)


def _targets(run: _Run, cameras, p: float) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The step's targets and, with the contour layer, the silhouette ink composited over
    the strokes' render (``BufferedGuidance.layer_targets``; guidances without it: None)."""
    layered = getattr(run.guidance, "layer_targets", None) if run.cfg.contour_layer else None
    targets, contours = layered(cameras, p) if layered else (run.guidance.targets(cameras, p), None)
    return targets.to(run.device), None if contours is None else contours.to(run.device)


def _losses(run: _Run, cameras, targets: torch.Tensor, contours: torch.Tensor | None, p: float):
    """``(total, parts)`` of one step, or None when a value on the way is non-finite: the
    NaN guard treats non-finite opacities (which the rasteriser refuses) like a NaN loss."""
    config, art = run.cfg, run.art()
    opaque = config.style == "icon" and config.opaque_fills
    opacity = None if opaque else training_opacity(art, cameras, run.field, tau_alpha=config.tau_alpha)
    if opacity is not None and not bool(torch.isfinite(opacity).all()):
        return None
    render = render_batch(art, cameras, opacity=opacity)
    if contours is not None:  # black contour ink over the strokes' render (white page)
        render = render * (1.0 - contours.to(render))
    total, parts = run.loss_fn(render, targets, p)
    if config.surface_weight > 0:
        # 32 samples per cubic: a stroke of several cubics is held off the surface as densely.
        parts = dict(parts, sunk=sunk_penalty(art.sample(32 * art.n_segments), cameras, run.guidance.depth))
        total = total + config.surface_weight * parts["sunk"]
    if config.style == "sketch" and config.bend_weight > 0:
        parts = dict(parts, bend=bend_penalty(art.points))
        total = total + config.bend_weight * parts["bend"]
    if config.style == "icon" and config.shape_weight > 0:
        parts = dict(parts, shape=sliver_penalty(art, cameras))
        total = total + config.shape_weight * parts["shape"]
    return (total, parts) if bool(torch.isfinite(total)) else None


def _train(run: _Run, on_event, cancel) -> Artifact:
    config, guidance, device = run.cfg, run.guidance, run.device
    sampler = config.sampler(getattr(guidance, "camera_pool", 0))
    preview_cam = orbit_camera(3.5, 30.0, 65.0, 0.55, config.preview_size, config.preview_size)
    last_good = run.snapshot()
    started = time.perf_counter() - run.elapsed

    while run.step < config.steps:
        if _cancelled(cancel):
            return _artifact(run, cancelled=True)
        step, p = run.step, run.step / config.steps
        run.set_lr()
        if sampler.pool:  # a phase's poses built at once (a no-op once they are held)
            prefetch(guidance, sampler.poses(step, config.resolution, config.resolution))
        cameras = sampler.sample(config.batch, step, run.camera_gen, config.resolution, config.resolution)
        targets, contours = _targets(run, cameras, p)
        losses = _losses(run, cameras, targets, contours, p)
        ok = losses is not None
        if ok:
            total, parts = losses
            run.optimizer.zero_grad(set_to_none=True)
            total.backward()
            grads = [t.grad for g in run.optimizer.param_groups for t in g["params"] if t.grad is not None]
            ok = all(bool(torch.isfinite(gr).all()) for gr in grads)
        if ok:
            before = run.points.detach()[run.anchored].clone()
            run.optimizer.step()
            with torch.no_grad():  # strokes on feature lines take FEATURE_RATE of their step
                run.points[run.anchored] = before + FEATURE_RATE * (run.points[run.anchored] - before)
            if config.style == "icon":
                with torch.no_grad():
                    run.colors.clamp_(0.0, 1.0)
            ok = run.finite()
        check = (step + 1) % max(1, config.steps // 10) == 0
        placing = run.respawn is not None and p < 0.7
        moved = 0
        if ok and check and placing:
            dead = run.respawn(run.points, run.optimizer)
            run.anchored[torch.as_tensor(dead, dtype=torch.long)] = False  # laid on the line cloud now
            moved = len(dead)
        elif ok and check and run.respawn is not None:
            moved = len(_collapsed(run.points.detach().cpu().double().numpy(), config.init_length))
        if ok:
            last_good = run.snapshot()
        else:
            run.restore(last_good)
            run.recoveries += 1
            run.lr_scale *= 0.5
            if run.recoveries > config.max_recoveries:
                raise TrainingDiverged(
                    f"loss or parameters became non-finite at step {step} and stayed so after "
                    f"{config.max_recoveries} restores of the last good state (learning rates x{run.lr_scale:.3g})")
        run.step += 1
        run.elapsed = time.perf_counter() - started
        values = {"total": total, **parts} if ok else {"total": None}
        record = {"step": run.step, **{k: None if v is None else float(v.detach()) for k, v in values.items()},
                  "elapsed_s": run.elapsed}
        run.history.append(record)
        run.stopped = bool(config.stop_early and ok and check and moved == 0 and _settled(run.history, config.steps))
        if config.checkpoint_every and run.step % config.checkpoint_every == 0:
            run.save_checkpoint(config.checkpoint_path)
        if on_event is not None and (run.step % config.event_every == 0 or run.finished):
            eta = 0.0 if run.finished else run.elapsed / run.step * (config.steps - run.step)
            losses = {k: v for k, v in record.items() if k not in ("step", "elapsed_s")}
            phase = "done" if run.finished else "placing" if placing else "settling"
            on_event(Event(run.step, config.steps, losses, run.output_art().to_numpy(), _preview(run, preview_cam),
                           run.elapsed, eta, _gaussians(guidance), phase))
        if run.stopped:
            break
    return _artifact(run, cancelled=False)


def _settled(history: list[dict], steps: int) -> bool:
    """Whether the mean total loss of the last tenth of ``steps`` (``STOP_WINDOW`` steps at
    least) is within ``STOP_CHANGE`` of the one before's (False before two such windows, or
    with a failed step among them)."""
    window = max(STOP_WINDOW, steps // 10)
    totals = [h["total"] for h in history[-2 * window:]]
    if len(totals) < 2 * window or any(t is None for t in totals):
        return False
    before, last = np.mean(totals[:window]), np.mean(totals[window:])
    return bool(abs(last - before) <= STOP_CHANGE * abs(before))  # a plain bool: artifacts are JSON
