"""Installing the Python packages the add-on needs (``scene.packages`` says which).

Blender bundles numpy but not torch & co. The **Install dependencies** button pip-installs
the pinned packages with Blender's own Python into the extension's user directory
(``scene.packages.site_packages``), which ``register()`` appends to ``sys.path`` (numpy is
constrained to the bundled version so pip never brings a second one in).
"""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import threading
from collections import deque

import bpy

from ..scene.packages import OPTIONAL, REQUIRED, TEXT, add_site_packages, refresh, site_packages

TORCH_INDEX = {
    "CPU": "https://download.pytorch.org/whl/cpu",
    "CUDA": "https://download.pytorch.org/whl/cu128",
}

def pip_commands(target: str, torch_variant: str, with_text: bool, constraints: str,
                 python: str | None = None) -> list[list[str]]:
    """The pip runs that install the pinned packages into ``target``.

    torch comes from the PyTorch index of ``torch_variant`` ('CPU' or 'CUDA') in a run of its
    own (mixing indexes would let pip pick either build); the rest comes from PyPI.
    ``constraints`` is a pip constraints file (it pins numpy to Blender's bundled version).
    """
    if torch_variant not in TORCH_INDEX:
        raise ValueError(f"torch variant must be one of {sorted(TORCH_INDEX)}, got {torch_variant!r}")
    base = [python or sys.executable, "-m", "pip", "install", "--disable-pip-version-check",
            "--no-input", "--upgrade", "--target", target, "--constraint", constraints]
    torch_name, torch_version, _ = REQUIRED["torch"]
    rest = {**REQUIRED, **OPTIONAL, **(TEXT if with_text else {})}
    pins = [f"{pip}=={version}" for name, (pip, version, _) in rest.items() if name != "torch"]
    return [
        base + ["--index-url", TORCH_INDEX[torch_variant], f"{torch_name}=={torch_version}"],
        base + pins,
    ]


class BackgroundTask:
    """One long job at a time in a thread (a pip install, a model download), with the last
    lines of its log kept for the UI and the whole log optionally written to a file.

    ``work(log)`` does the job, calls ``log(line)`` as it goes and returns whether it worked.
    """

    def __init__(self, max_lines: int = 400):
        self.log: deque[str] = deque(maxlen=max_lines)
        self.state = "idle"  # idle | running | done | failed
        self.title = ""
        self._thread: threading.Thread | None = None

    @property
    def running(self) -> bool:
        return self.state == "running"

    def start(self, title: str, work, log_path: str | None = None, blocking: bool = False) -> None:
        if self.running:
            raise RuntimeError(f"{self.title} is still running")
        self.log.clear()
        self.title, self.state = title, "running"
        self._thread = threading.Thread(target=self._run, args=(work, log_path), daemon=True)
        self._thread.start()
        if blocking:
            self._thread.join()

    def _run(self, work, log_path) -> None:
        sink = open(log_path, "w", encoding="utf-8") if log_path else None

        def log(text: str) -> None:
            self.log.append(text)
            if sink:
                sink.write(text + "\n")
                sink.flush()
        try:
            ok = bool(work(log))
        except Exception as ex:  # the log is the place for it: the UI shows it
            log(f"{type(ex).__name__}: {ex}")
            ok = False
        finally:
            if sink:
                sink.close()
        self.state = "done" if ok else "failed"


def run_commands(commands: list[list[str]]):
    """A ``BackgroundTask`` job running ``commands`` one after the other (stops at a failure)."""
    env = dict(os.environ, PYTHONNOUSERSITE="1", PIP_NO_INPUT="1")

    def work(log) -> bool:
        for cmd in commands:
            log("$ " + " ".join(cmd))
            proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
            for line in proc.stdout:
                log(line.rstrip())
            if proc.wait() != 0:
                log(f"failed with exit code {proc.returncode}")
                return False
        log("Done.")
        return True
    return work


TASK = BackgroundTask()  # the one install or download running, shown in the preferences


def _root_package() -> str:
    return __package__.rsplit(".", 1)[0]


def _redraw_preferences() -> None:
    wm = getattr(bpy.context, "window_manager", None)
    for window in (wm.windows if wm else ()):
        for area in window.screen.areas:
            if area.type == "PREFERENCES":
                area.tag_redraw()


def refuse_network_task(op, action: str) -> bool:
    """Report on ``op`` why a download or install cannot start now (online access is off, or
    one is already running) and return True; False when it may start."""
    if not bpy.app.online_access:
        op.report({"ERROR"}, "Online access is disabled (Preferences > System > Network > "
                             f"Allow Online Access): enable it to {action}")
        return True
    if TASK.running:
        op.report({"WARNING"}, f"{TASK.title} is still running")
        return True
    return False


class DREAM3DVG_OT_install_dependencies(bpy.types.Operator):
    """Install torch, trimesh, scipy, plyfile, fpsample (and the text-mode packages) into
    this extension's own folder with pip"""

    bl_idname = "dream3dvg.install_dependencies"
    bl_label = "Install Dependencies"
    bl_options = {"REGISTER", "INTERNAL"}

    def execute(self, context):
        if refuse_network_task(self, "install, or install the packages yourself"):
            return {"CANCELLED"}
        package = _root_package()
        target = site_packages(package, create=True)
        if target is None:
            self.report({"ERROR"}, "Not loaded as an extension: no user directory to install into")
            return {"CANCELLED"}
        prefs = context.preferences.addons[package].preferences
        import numpy
        constraints = os.path.join(tempfile.mkdtemp(prefix="dream3dvg-pip-"), "constraints.txt")
        with open(constraints, "w", encoding="utf-8") as fh:
            fh.write(f"numpy=={numpy.__version__}\n")
        commands = pip_commands(target, prefs.torch_variant, prefs.install_text_packages, constraints)
        log_path = os.path.join(os.path.dirname(target), "install.log")
        TASK.start("Installing dependencies", run_commands(commands), log_path,
                   blocking=bpy.app.background)
        when_done(lambda: add_site_packages(package))
        return {"FINISHED"} if TASK.state != "failed" else {"CANCELLED"}


def when_done(then) -> None:
    """Call ``then()`` once TASK has succeeded (now in background mode, else from a timer
    that also redraws the preferences while it runs)."""
    def poll():
        _redraw_preferences()
        if TASK.running:
            return 0.5
        refresh()
        if TASK.state == "done":
            then()
        return None
    if bpy.app.background:
        poll()
    else:
        bpy.app.timers.register(poll, first_interval=0.5)


class DREAM3DVG_OT_refresh_dependencies(bpy.types.Operator):
    """Check again which Python packages import"""

    bl_idname = "dream3dvg.refresh_dependencies"
    bl_label = "Check Again"
    bl_options = {"INTERNAL"}

    def execute(self, context):
        refresh()
        return {"FINISHED"}


CLASSES = (DREAM3DVG_OT_install_dependencies, DREAM3DVG_OT_refresh_dependencies)
