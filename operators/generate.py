"""Generate and Cancel: one generation at a time, in a worker thread, with a live result.

The main thread reads the chosen source into plain data (``scene.sources``), a worker
thread builds its guidance (``core.guidance.registry``) and runs ``core.training.trainer.generate``,
posting events to a queue. A ``bpy.app.timers`` tick drains the queue on the main thread
(only the newest snapshot is applied: older ones are dropped), rewrites the result curve and
the progress, and at the end writes the final curves, the Gaussians point cloud and the
importance-field weights.

Blender data is only ever touched on the main thread and only looked up by name at each
tick, so saving mid-run, renaming nothing and deleting the result object are all safe (a
deleted result is created again by the next snapshot). In background mode
(``bpy.app.background``) timers never fire, so the operator drives the same tick in a loop
until the worker is done.
"""
from __future__ import annotations

import queue
import threading
import time
import traceback
from collections import deque
from dataclasses import dataclass, field

import bpy
import numpy as np

from ..scene import curves, deform, points, read, store
from ..scene.bake import clear_bake
from ..scene.objects import is_result
from ..scene.preferences import get_preferences
from ..scene.sources import SourceError, read_source

_TICK_S = 0.1
# A live snapshot rewrites every spline (a few ms for 128 paths); showing one at most every
# half second keeps Blender responsive without making the preview feel stale.
_LIVE_INTERVAL_S = 0.5
_JOB: "Job | None" = None


# The scene or the settings cannot start a generation (message shown to the user).
InputError = SourceError


class AlreadyRunning(RuntimeError):
    """Generate was asked for while a generation runs (one at a time)."""


@dataclass
class Inputs:
    """Everything the worker needs, as plain data (no Blender references)."""

    source: str  # the scene.sources key (MESH, SPLAT, TEXT, ...)
    guidance: str  # its core source (core.guidance.registry)
    style: str
    source_name: str = ""
    data: dict = field(default_factory=dict)  # the core source's inputs (arrays, strings)
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))
    at_cursor: bool = False  # no object to overlay: the result is centred on the 3D cursor


# -- reading the scene (main thread) -------------------------------------------------------

def gather_inputs(context, settings) -> Inputs:
    """Read what the settings point at into ``Inputs``; raises InputError with a message."""
    source, name, data = read_source(context, settings)
    # The drawing's scale goes to the guidance too (its lines are found at it), as to the trainer.
    data = dict(data, detail=float(settings.detail))
    return Inputs(source=source.key, guidance=source.guidance, style=settings.style, source_name=name,
                  data=data, origin=read.cursor_location(context.scene), at_cursor=source.at_cursor)


def config_values(settings, device: str = "AUTO") -> dict:
    """GenerateConfig settings from the scene settings (the device is resolved later)."""
    steps = int(settings.steps)
    return {
        "style": settings.style, "n_paths": int(settings.n_paths), "steps": steps,
        "resolution": int(settings.resolution), "seed": int(settings.seed),
        "tau_alpha": float(settings.tau_alpha), "a": float(settings.vote_a),
        "hidden_opacity": float(settings.hidden_opacity),
        "contour_layer": bool(settings.contour_layer),
        "segments": int(settings.segments),
        "detail": float(settings.detail),
        # Live updates every few steps (every step for short runs).
        "event_every": max(1, min(10, steps // 100)),
        "device": device,
    }


# -- the worker (no bpy in here) -----------------------------------------------------------

def build_guidance(inputs: Inputs, device: str = "cpu", progress=None):
    from ..core.guidance.registry import build

    return build(inputs.guidance, inputs.data, inputs.style, device, progress)


def placement(inputs: Inputs, transform: np.ndarray) -> np.ndarray:
    """World matrix of the result: the guidance's normalised -> world map; a result with no
    object to overlay (text) is centred on the 3D cursor."""
    m = np.asarray(transform, dtype=np.float64).copy()
    if inputs.at_cursor:
        m[:3, 3] += inputs.origin
    return m


class Job:
    """One generation: worker thread, event queue, cancel flag, and the main-thread state."""

    def __init__(self, inputs: Inputs, config: dict, scene_name: str, result_name: str,
                 options: dict | None = None):
        self.inputs, self.config = inputs, dict(config)
        self.scene_name, self.result_name = scene_name, result_name
        self.options = dict(options or {})  # visibility defaults for the scene writers
        self.events: queue.Queue = queue.Queue()
        self.cancel = threading.Event()
        self.state = "starting"  # starting | running | done | cancelled | failed
        self.step, self.total = 0, int(config["steps"])
        self.phase = ""  # the trainer's (Event.phase): placing, settling, done
        self.preparing = ""  # the guidance's preparation, e.g. "views 12/80"
        self.losses: dict = {}
        self.elapsed_s, self.eta_s = 0.0, None
        self.message = ""
        self.matrix: np.ndarray | None = None
        self.artifact = None
        self.applied_step = -1
        self._applied_at = -float("inf")
        self._pending: dict | None = None  # newest snapshot not yet in the scene
        self._fill_pending: dict | None = None  # an icon snapshot whose fill is still due
        self.discard = False  # set when a file load leaves the result nowhere to go
        self.discard_live = False  # set when a live snapshot could not be written
        self.tick_ms: deque = deque(maxlen=2000)  # main-thread ms per tick, newest last
        self._thread: threading.Thread | None = None

    @property
    def running(self) -> bool:
        return self.state in ("starting", "running")

    @property
    def progress(self) -> float:
        return self.step / self.total if self.total else 0.0

    # worker side
    def start(self) -> None:
        self._thread = threading.Thread(target=self._work, name="dream3dvg-generate", daemon=True)
        self._thread.start()

    def _work(self) -> None:
        try:
            from ..core.device import pick_device
            from ..core.training.config import GenerateConfig
            from ..core.training.trainer import generate

            device = str(pick_device(self.config["device"]))
            config = GenerateConfig.from_dict(dict(self.config, device=device))
            guidance = build_guidance(self.inputs, device,
                                      lambda phase, done, total: self.events.put(("preparing", (phase, done, total))))
            self.events.put(("matrix", placement(self.inputs, guidance.transform)))
            artifact = generate(config, guidance, on_event=lambda e: self.events.put(("event", e)),
                                cancel=self.cancel)
            self.events.put(("done", artifact))
        except Exception as ex:  # shown in the panel; the traceback goes to the console
            traceback.print_exc()
            self.events.put(("failed", f"{type(ex).__name__}: {ex}"))

    def join(self, timeout: float | None = None) -> None:
        if self._thread is not None:
            self._thread.join(timeout)

    # main-thread side
    def tick(self) -> bool:
        """Drain the queue, apply the newest snapshot; returns whether the job still runs."""
        t0 = time.perf_counter()
        latest, final = None, None
        while True:
            try:
                kind, payload = self.events.get_nowait()
            except queue.Empty:
                break
            if kind == "matrix":
                self.matrix = payload
                self.state = "running" if self.state == "starting" else self.state
            elif kind == "preparing":
                phase, done, total = payload
                self.preparing = f"{phase} {done}/{total}" if total > 1 else str(phase)
            elif kind == "event":
                latest = payload
            else:
                final = (kind, payload)
        if latest is not None:
            self.step, self.total = int(latest.step), int(latest.total)
            self.phase = str(getattr(latest, "phase", ""))
            self.losses = dict(latest.losses)
            self.elapsed_s, self.eta_s = float(latest.elapsed_s), float(latest.eta_s)
            self._pending = latest.art
        due = t0 - self._applied_at >= _LIVE_INTERVAL_S
        live = not (self.discard or self.discard_live)
        if self._fill_pending is not None and live and final is None:
            self._apply_fill()  # the tick after the curves: keeps each tick short
        elif self._pending is not None and due and live and final is None:
            self._apply_snapshot(self._pending)  # (the final result supersedes a snapshot)
        if final is not None:
            self._finish(*final)
        self.tick_ms.append(1000.0 * (time.perf_counter() - t0))
        return self.running

    def wait(self, poll_s: float = 0.02) -> None:
        """Tick until the worker is done (background mode, scripts, tests)."""
        while self.tick():
            time.sleep(poll_s)

    def scene(self):
        return bpy.data.scenes.get(self.scene_name) or bpy.context.scene

    def _apply_snapshot(self, art: dict) -> None:
        self._pending = None
        try:
            write_live(self, art)
        except ValueError as ex:  # the scene writers' errors: stop previewing, keep training
            self.message = f"Live preview stopped: {ex}"
            self.discard_live = True
            return
        self.applied_step = self.step
        self._applied_at = time.perf_counter()
        if art.get("style") == "icon":
            self._fill_pending = art

    def _apply_fill(self) -> None:
        art, self._fill_pending = self._fill_pending, None
        try:
            write_live_fill(self, art)
        except ValueError as ex:
            self.message = f"Live preview stopped: {ex}"
            self.discard_live = True

    def _finish(self, kind: str, payload) -> None:
        if kind == "failed":
            self.state, self.message = "failed", f"Failed: {payload}"
        else:
            artifact = payload
            self.artifact = artifact
            self.step = int(artifact.step)
            cancelled = bool(artifact.extra.get("cancelled"))
            self.state = "cancelled" if cancelled else "done"
            self.matrix = placement(self.inputs, artifact.transform)
            verb = f"Cancelled at step {self.step}" if cancelled else "Done"
            self.message = (f"{verb}: {artifact.art.n_paths} paths, {self.step}/{self.total} steps "
                            f"in {float(artifact.extra.get('elapsed_s', self.elapsed_s)):.1f} s")
            if not self.discard:
                try:
                    write_final(self, artifact)
                    self.applied_step = self.step
                except ValueError as ex:
                    self.state, self.message = "failed", f"Failed to write the result: {ex}"
        if not self.discard:
            settings = getattr(self.scene(), "dream3dvg", None)
            if settings is not None:
                settings.status = self.message
        _redraw()


# -- the scene writers (scene.curves / scene.points / scene.store) ----------------------------

def _unbake(job: Job) -> None:
    """A new generation replaces the strokes a bake keyed: the bake goes (its keys, per-path
    materials and contour objects), and the driver takes the result back, saying so."""
    obj = bpy.data.objects.get(job.result_name)
    if is_result(obj) and obj.dream3dvg.baked:
        clear_bake(obj)
        print(f"Dream3DVG: the visibility bake of {obj.name!r} was cleared by a new generation")


def write_live(job: Job, art: dict) -> None:
    """A live snapshot: only the curves (the cheapest thing that shows progress); an icon's
    fills follow on the next tick (``write_live_fill``)."""
    _unbake(job)
    curves.write_curves(job.result_name, art, job.matrix, scene=job.scene(), options=job.options,
                        fill=False)


def write_live_fill(job: Job, art: dict) -> None:
    obj = bpy.data.objects.get(job.result_name)
    if is_result(obj):
        curves.write_fill(obj, art)


def write_final(job: Job, artifact) -> None:
    """The end result: curves, the Gaussians point cloud (when the guidance has one) and the
    importance field, stored with the curve object so a saved file keeps working."""
    _unbake(job)
    obj = curves.write_curves(job.result_name, artifact.art, job.matrix, scene=job.scene(),
                              options=job.options)
    points_name = f"{job.result_name} gaussians"
    if artifact.gaussians is not None:
        points.write_points(points_name, artifact.gaussians, job.matrix, scene=job.scene())
    store.store_artifact(obj, artifact, options=dict(job.options, points_name=points_name))
    data = job.inputs.data
    if "faces" in data and "vertices" in data:  # a mesh: its strokes follow it from now on
        deform.bind(obj, data["vertices"], data["faces"])


def current_job() -> "Job | None":
    return _JOB


def start_job(context, settings=None, prefs=None) -> Job:
    """Read the scene and start a worker (does not wait). Raises InputError / AlreadyRunning."""
    global _JOB
    if _JOB is not None and _JOB.running:
        raise AlreadyRunning("A generation is already running: cancel it or wait for it to finish")
    settings = settings or context.scene.dream3dvg
    inputs = gather_inputs(context, settings)
    device = prefs.device if prefs else "AUTO"
    result_name = _result_name(inputs)
    options = {"tau_alpha": settings.tau_alpha, "a": settings.vote_a,
               "hidden_opacity": settings.hidden_opacity, "split_segments": settings.split_segments,
               "driver_enabled": settings.driver_enabled, "source_name": inputs.source_name}
    job = Job(inputs, config_values(settings, device), context.scene.name, result_name, options)
    settings.result_name = result_name
    settings.status = "Running"
    _JOB = job
    job.start()
    return job


def _result_name(inputs: Inputs) -> str:
    """``"<source> <style>"``: a new Generate on the same source updates its earlier result;
    a name taken by an object that is not a result gets a number."""
    base = f"{inputs.source_name or 'Dream3DVG'} {inputs.style}"
    name, i = base, 1
    while (obj := bpy.data.objects.get(name)) is not None and not is_result(obj):
        name, i = f"{base} {i}", i + 1
    return name


def _redraw() -> None:
    wm = getattr(bpy.context, "window_manager", None)
    if wm is None:
        return
    for window in wm.windows:
        for area in window.screen.areas:
            if area.type == "VIEW_3D":
                area.tag_redraw()


def _timer() -> float | None:
    job = _JOB
    if job is None:
        return None
    try:
        still = job.tick()
    except Exception as ex:  # never leave a dead timer and a job that claims to run
        traceback.print_exc()
        job.cancel.set()
        job.discard = True
        job.state, job.message = "failed", f"Failed: {type(ex).__name__}: {ex}"
        still = False
    _redraw()
    return _TICK_S if still else None


# -- operators ------------------------------------------------------------------------------

class DREAM3DVG_OT_generate(bpy.types.Operator):
    """Draw the chosen mesh, splat or prompt as 3D vector art (runs in the background; the
    result updates live)"""

    bl_idname = "dream3dvg.generate"
    bl_label = "Generate"
    bl_options = {"REGISTER"}

    def execute(self, context):
        try:
            job = start_job(context, prefs=get_preferences(context))
        except (AlreadyRunning, InputError) as ex:
            self.report({"ERROR"}, str(ex))
            return {"CANCELLED"}
        if bpy.app.background:
            job.wait()
            if job.state == "failed":
                self.report({"ERROR"}, job.message)
                return {"CANCELLED"}
            self.report({"INFO"}, job.message)
            return {"FINISHED"}
        if not bpy.app.timers.is_registered(_timer):
            bpy.app.timers.register(_timer, first_interval=_TICK_S, persistent=True)
        self.report({"INFO"}, f"Generating {job.config['n_paths']} paths ({job.total} steps)")
        return {"FINISHED"}


class DREAM3DVG_OT_cancel(bpy.types.Operator):
    """Stop the running generation; the last result stays in the scene"""

    bl_idname = "dream3dvg.cancel"
    bl_label = "Cancel"
    bl_options = {"REGISTER"}

    @classmethod
    def poll(cls, context):
        return _JOB is not None and _JOB.running

    def execute(self, context):
        _JOB.cancel.set()
        if bpy.app.background:
            _JOB.wait()
        return {"FINISHED"}


@bpy.app.handlers.persistent
def _on_load_pre(*_args) -> None:
    """Opening another file mid-run: stop the run, its result has nowhere to go."""
    if _JOB is not None and _JOB.running:
        _JOB.discard = True
        _JOB.cancel.set()


@bpy.app.handlers.persistent
def _on_load_post(*_args) -> None:
    """A file saved mid-run says 'Running' in its status: say what really happened."""
    for scene in bpy.data.scenes:
        settings = getattr(scene, "dream3dvg", None)
        if settings is not None and settings.status == "Running" and not (_JOB and _JOB.running):
            settings.status = "Interrupted: the file was saved during a generation"


CLASSES = (DREAM3DVG_OT_generate, DREAM3DVG_OT_cancel)


def register() -> None:
    bpy.app.handlers.load_pre.append(_on_load_pre)
    bpy.app.handlers.load_post.append(_on_load_post)


def unregister() -> None:
    global _JOB
    for handlers, fn in ((bpy.app.handlers.load_pre, _on_load_pre),
                         (bpy.app.handlers.load_post, _on_load_post)):
        if fn in handlers:
            handlers.remove(fn)
    if bpy.app.timers.is_registered(_timer):
        bpy.app.timers.unregister(_timer)
    if _JOB is not None and _JOB.running:
        _JOB.discard = True
        _JOB.cancel.set()
        _JOB.join(timeout=5.0)
    _JOB = None
