"""The joint optimisation loop of the vector branch: events, cancel, NaN guard, the stopping
rule and checkpoints (the settings: ``config``; the initial paths: ``initial``).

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
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ..camera import orbit_camera
from ..device import pick_device
from ..files import check_writable
from ..vector.icons import target_palette
from ..vector.losses import build_loss
from ..vector.palette import palette, snap
from ..vector.paths import VectorArt
from ..vector.raster import render_batch
from ..vector.surface_lift import lift_off_surface
from ..visibility import ImportanceField, curve_visibility, split_by_verdict
from .artifact import Artifact
from .checkpoint import CHECKPOINT_VERSION, _check_checkpoint, _read_checkpoint
from .config import GenerateConfig
from .initial import _collapsed, _initial, _Respawner
from .step import step_gradients
from .stroke_lines import MAX_ON_CONTOUR, _line_views, _on_line_share, _polygon_length, forget, prefetch

__all__ = ["GenerateConfig", "Event", "TrainingDiverged", "generate"]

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
# Views queued on the builder thread at once while the steps run (``_train``): the phase's
# whole pool (32 poses for a splat, each asked for in its phase's first steps), so that CPU
# never waits for the next step to ask.
BEHIND = 64
STOP_WINDOW = 10  # steps at least in each mean: a step's loss depends on its random cameras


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
        self.respawn = _Respawner(cloud, cfg.start.init_length) if cloud is not None and cfg.start.respawn else None
        self.anchored = (torch.arange(art.n_paths) < features).to(device)  # on feature lines: FEATURE_RATE
        self.initial = art.detach()
        self.points = art.points.to(device).clone().requires_grad_(True)
        self.colors = art.colors.to(device).clone().requires_grad_(cfg.style == "icon")
        self.field = ImportanceField(seed=cfg.seed).to(device)
        groups = [{"params": [self.points], "lr": cfg.schedule.lr_points, "base_lr": cfg.schedule.lr_points},
                  {"params": list(self.field.parameters()), "lr": cfg.schedule.lr_field,
                   "base_lr": cfg.schedule.lr_field}]
        if cfg.style == "icon":
            groups.append({"params": [self.colors], "lr": cfg.schedule.lr_colors, "base_lr": cfg.schedule.lr_colors})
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
        return self.step >= self.cfg.schedule.steps or self.stopped

    def output_art(self) -> VectorArt:
        """The art handed out (events, artifact) on the CPU: sketch strokes lifted off the
        guidance's surface when it has one (``core.vector.surface_lift``: whole pieces instead of
        dashes under exact ray casting), and once the run is complete without the strokes
        that lie on no line (``_on_line_share``). Training goes on from the raw points."""
        if self._output is not None and self._output[0] == self.step:
            return self._output[1]
        art = self.art().detach().to("cpu")
        if self.cfg.style == "icon":
            if self.finished and self.cfg.icon.palette_size > 0:
                art = self._snapped(art)
            self._output = (self.step, art)
            return art
        if self.cfg.sketch.surface_lift > 0:
            if self._surface is None:  # built once; False: the guidance knows no surface
                make = getattr(self.guidance, "surface_sample", None)  # duck-typed guidances lack it
                self._surface = (make(self.cfg.seed) if make is not None else None) or False
            if self._surface:
                art = lift_off_surface(art, self._surface, lift=self.cfg.sketch.surface_lift)
        # A finished stroke that crosses empty space (a splat's hole) draws nothing of the
        # object from any view: the guidance that can tell drops it (``strokes_on_object``);
        # the paper's mode keeps its strokes, as it keeps those on no line.
        on_object = getattr(self.guidance, "strokes_on_object", None)  # duck-typed guidances lack it
        if self.finished and self.cfg.sketch.contour_layer and on_object is not None:
            art = on_object(art)
        # With the contour layer strokes draw view-independent lines, so one that lies on no
        # line in most views is noise; in the paper's mode a stroke on the silhouette of a
        # few views is the best a fixed stroke can do, and stays.
        if self.finished and self.judged_on_lines:
            share, on_contour = _on_line_share(art, self.guidance, copy.deepcopy(self.field).cpu(), self.cfg)
            # A stroke shorter than half a fresh one (~6 px in a 256 px test view) is a dash
            # or a dot from most views, wherever it lies.
            share[_polygon_length(art.points.numpy()) < 0.5 * self.cfg.start.init_length] = 0.0
            keep = (share >= self.cfg.sketch.min_on_line) & (on_contour <= MAX_ON_CONTOUR)
            if not keep.any():  # an empty drawing helps nobody: keep the best stroke
                keep[int(np.argmax(share))] = True
            art = art.subset(torch.as_tensor(np.flatnonzero(keep)))
        self._output = (self.step, art)
        return art

    @property
    def judged_on_lines(self) -> bool:
        """Whether the finished sketch keeps only the strokes that lie on the guidance's lines
        (``_on_line_share`` over the 16 line views)."""
        cfg = self.cfg
        return (cfg.style == "sketch" and cfg.sketch.min_on_line > 0 and cfg.sketch.contour_layer
                and hasattr(self.guidance, "lines"))

    def _snapped(self, art: VectorArt) -> VectorArt:
        """The finished icon with its fills snapped to ``palette_size`` colours: those of a
        fixed guidance's targets (the flat colours a person sees), else of the fills."""
        rgb = art.colors[:, :3].double().numpy()
        if self.guidance.state_dict():  # targets that move with the guidance: its fills decide
            centres = palette(rgb, np.ones(len(rgb)), self.cfg.icon.palette_size)
        else:
            centres = target_palette(self.guidance, _line_views(self.cfg.schedule.resolution),
                                     self.cfg.icon.palette_size)
        colors = art.colors.clone()
        colors[:, :3] = torch.as_tensor(snap(rgb, centres), dtype=colors.dtype)
        return VectorArt(art.points, art.style, colors, art.stroke_width)

    def art(self) -> VectorArt:
        colors = self.colors
        if self.cfg.style == "icon" and self.cfg.icon.opaque_fills:
            colors = torch.cat([colors[:, :3], torch.ones_like(colors[:, 3:])], 1)
        return VectorArt(self.points, self.cfg.style, colors, self.cfg.stroke_px())

    def set_lr(self) -> None:
        decay = self.cfg.schedule.lr_decay ** (self.step / max(1, self.cfg.schedule.steps - 1))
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


def _preview(run: _Run, camera) -> np.ndarray:
    """The fixed preview view of the handed-out art as the SVG export draws it: visible pieces
    opaque, hidden ones at ``hidden_opacity``."""
    cfg = run.cfg
    with torch.no_grad():
        art = run.output_art().to(run.device)
        vis = curve_visibility(art, camera, field=run.field, depth_fn=run.guidance.depth,
                               tau_alpha=cfg.visibility.tau_alpha, a=cfg.visibility.a,
                               vote_fraction=cfg.visibility.vote_fraction)
        pieces, shown = split_by_verdict(art, vis)
        opacity = torch.where(torch.as_tensor(shown), 1.0, cfg.visibility.hidden_opacity).to(pieces.points.dtype)
        img = render_batch(pieces, [camera], opacity=opacity[None])[0]
    return (img.clamp(0, 1).permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)


def _gaussians(guidance) -> dict | None:
    g = guidance.gaussians
    return None if g is None else g.to_numpy()


def _artifact(run: _Run, cancelled: bool) -> Artifact:
    art = run.output_art()
    transform = getattr(run.guidance, "transform", None)
    transform = np.eye(4) if transform is None else np.asarray(transform, dtype=np.float64)
    extra = {"cancelled": cancelled, "stopped_early": run.stopped, "recoveries": run.recoveries,
             "lr_scale": run.lr_scale, "elapsed_s": run.elapsed, "initial_points": run.initial.points.numpy()}
    plane = getattr(run.guidance, "horizon_plane", None)
    if plane is not None:  # a capture's ground, drawn as its horizon (core.visibility.horizon)
        extra["horizon_plane"] = np.asarray(plane, dtype=np.float64)
    return Artifact(art=art, field=run.field.to_dict(),
                    gaussians=_gaussians(run.guidance), config=run.cfg.to_dict(), step=run.step,
                    history=list(run.history), transform=transform, extra=extra)


def generate(config: GenerateConfig, guidance, on_event: Callable[[Event], None] | None = None,
             cancel=None, resume=None, on_step: Callable[[int, int, float, str], None] | None = None,
             then=()) -> "Artifact":
    """Optimise ``config.n_paths`` paths against ``guidance``; returns an ``Artifact``.

    ``on_event`` hears an ``Event`` (the art, a preview) every ``event_every`` steps and at the
    end; ``on_step`` hears ``(step, steps, eta_s, phase)`` after every step, at no cost (a
    progress line that needs no art). ``then``: cameras whose guidance views the caller asks
    for after training (``core.training.report.views_asked``): with a CPU to spare they are
    built behind while the steps run.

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
    if config.progress.checkpoint_every:
        check_writable(config.progress.checkpoint_path, "checkpoint")
    loss_fn = build_loss(config.losses.loss, config.style, config.losses.clip_model, config.losses.vgg_model,
                         seed=config.seed + 2)
    # Our own seeded global RNG for whatever draws from it; the caller's stays as it was.
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        torch.manual_seed(config.seed + 3)
        run = _Run(config, guidance, loss_fn, device)
        if resume is not None:
            run.load_checkpoint(resume)
        return _train(run, on_event, cancel, on_step, then)


def _train(run: _Run, on_event, cancel, on_step=None, then=()) -> Artifact:
    """The training loop. With a camera pool, two CPUs or more and a guidance that can build
    views on a thread of its own, views are built there while the steps run, torch keeping a
    CPU less for the steps: the phase's pool, then the views asked for once training ends
    (the line views' antipodes the finished sketch is judged by, ``then``), then the next
    phase's pool. Else each is built as it is needed."""
    sampler = run.cfg.sampler(getattr(run.guidance, "camera_pool", 0))
    threads = torch.get_num_threads()
    behind = bool(sampler.pool) and threads >= 2 and getattr(run.guidance, "parallel_builds", False)
    if not behind:
        return _steps(run, sampler, on_event, cancel, on_step)
    torch.set_num_threads(threads - 1)
    try:
        return _steps(run, sampler, on_event, cancel, on_step, threads, _asked_after(run) + list(then))
    finally:
        run.guidance.stop_behind()  # a stopped run leaves the next phase's views unbuilt
        torch.set_num_threads(threads)


def _steps(run: _Run, sampler, on_event, cancel, on_step, behind: int = 0, later=()) -> Artifact:
    """The steps; ``behind``: the caller's torch threads, one of which builds views behind
    (``_train``: the pools and ``later``), given back to the finished art's judgement (its
    views in threads)."""
    config, guidance, device = run.cfg, run.guidance, run.device
    preview_cam = orbit_camera(3.5, 30.0, 65.0, 0.55, config.progress.preview_size, config.progress.preview_size)
    last_good = run.snapshot()
    started = time.perf_counter() - run.elapsed

    while run.step < config.schedule.steps:
        if _cancelled(cancel):
            return _artifact(run, cancelled=True)
        step, p = run.step, run.step / config.schedule.steps
        run.set_lr()
        cameras = sampler.sample(config.schedule.batch, step, run.camera_gen, config.schedule.resolution,
                                 config.schedule.resolution)
        if sampler.pool:
            size = config.schedule.resolution
            if step > 0 and sampler.phase(step) != sampler.phase(step - 1):
                # A phase never comes back: its views go, before they push out the line views.
                forget(guidance, sampler.poses(step - 1, size, size))
            if behind:  # this step builds what it lacks itself, the other CPU the rest
                _queue_behind(guidance, sampler, step, cameras, later, config.schedule.steps, size)
            else:
                # This step's views and the phase's next ones, a thread's worth: the pool is built
                # over the phase's first steps in parallel, never as one long pause between steps.
                prefetch(guidance, cameras + sampler.poses(step, size, size),
                         most=max(len(cameras), torch.get_num_threads()))
        losses = step_gradients(run, cameras, p)
        ok = losses is not None
        if ok:
            total, parts = losses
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
        check = (step + 1) % max(1, config.schedule.steps // 10) == 0
        placing = run.respawn is not None and p < 0.7
        moved = 0
        if ok and check and placing:
            dead = run.respawn(run.points, run.optimizer)
            run.anchored[torch.as_tensor(dead, dtype=torch.long)] = False  # laid on the line cloud now
            moved = len(dead)
        elif ok and check and run.respawn is not None:
            moved = len(_collapsed(run.points.detach().cpu().double().numpy(), config.start.init_length))
        if ok:
            last_good = run.snapshot()
        else:
            run.restore(last_good)
            run.recoveries += 1
            run.lr_scale *= 0.5
            if run.recoveries > config.progress.max_recoveries:
                raise TrainingDiverged(
                    f"loss or parameters became non-finite at step {step} and stayed so after "
                    f"{config.progress.max_recoveries} restores of the last good state "
                    f"(learning rates x{run.lr_scale:.3g})")
        run.step += 1
        run.elapsed = time.perf_counter() - started
        values = {"total": total, **parts} if ok else {"total": None}
        record = {"step": run.step, **{k: None if v is None else float(v.detach()) for k, v in values.items()},
                  "elapsed_s": run.elapsed}
        run.history.append(record)
        run.stopped = bool(config.schedule.stop_early and ok and check and moved == 0
                           and _settled(run.history, config.schedule.steps))
        if behind and run.finished:  # the finished art is judged over views built in threads
            guidance.stop_behind()
            torch.set_num_threads(behind)
        if config.progress.checkpoint_every and run.step % config.progress.checkpoint_every == 0:
            run.save_checkpoint(config.progress.checkpoint_path)
        eta = 0.0 if run.finished else run.elapsed / run.step * (config.schedule.steps - run.step)
        phase = "done" if run.finished else "placing" if placing else "settling"
        if on_step is not None:
            on_step(run.step, config.schedule.steps, eta, phase)
        if on_event is not None and (run.step % config.progress.event_every == 0 or run.finished):
            losses = {k: v for k, v in record.items() if k not in ("step", "elapsed_s")}
            on_event(Event(run.step, config.schedule.steps, losses, run.output_art().to_numpy(),
                           _preview(run, preview_cam), run.elapsed, eta, _gaussians(guidance), phase))
        if run.stopped:
            break
    return _artifact(run, cancelled=False)


def _asked_after(run: _Run) -> list:
    """The views the finished sketch is judged by that training never asked for: the line
    views' antipodes (``_on_line_share``'s visibility rule); none for icons or unjudged runs."""
    if not run.judged_on_lines:
        return []
    return [cam.antipodal() for cam in _line_views(run.cfg.schedule.resolution)]


def _queue_behind(guidance, sampler, step: int, cameras, later, steps: int, size: int) -> None:
    """Views for the builder thread (``_train``), in order: the phase's poses this step does
    not build itself, ``later`` (held for after training), the next phase's poses."""
    now = {id(c) for c in cameras}  # the sampler hands out its pool's own objects
    guidance.build_behind([c for c in sampler.poses(step, size, size) if id(c) not in now], BEHIND)
    guidance.build_behind(later, BEHIND, hold=True)
    following = (sampler.phase(step) + 1) * max(1, sampler.every)
    if following < steps:
        guidance.build_behind(sampler.poses(following, size, size), BEHIND)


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
