"""Target images from per-view buffers, coarse to fine, shared by mesh and splat guidance.

The schedule mirrors the paper's progressive guidance (large diffusion time early = smooth
images, small time late = detail) with geometric means instead of a diffusion model. With
``c = 1 - min(1, p / fine_at)`` the coarseness at training progress ``p``:

- sketches: line width ``lerp(width_fine, width_coarse, c)`` and Gaussian blur
  ``sigma_coarse * c`` (both in px at a ``reference_width`` = 512 px wide image, scaled to
  the actual width; 3 px fine lines match the strokes' width). Only silhouettes (outlines
  and occluding contours) before ``crease_start``; from there creases enter, first only the
  sharp ones: the crease threshold falls from ``crease_angle_coarse`` to the guidance's
  ``crease_angle`` between ``crease_start`` and ``crease_full``. Luminance edges (detail)
  follow the creases.
- icons: the flat-shaded colour image blurred by ``icon_sigma_coarse * c`` down to
  ``icon_sigma_fine`` (a half-pixel blur that anti-aliases the single-sample edges).

All images are float arrays in [0, 1] on a white background.
"""
from __future__ import annotations

import threading
from abc import abstractmethod
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace

import numpy as np
import torch
from scipy import ndimage

from ..camera import Camera
from ..parallel_views import map_views
from .base import Guidance
from .lines import drop_specks, ink

__all__ = ["BufferedGuidance", "CoarseToFine", "ViewBuffers", "ViewCache", "sketch_target",
           "line_pixels", "line_coverage",
           "icon_target", "check_progress", "check_cameras", "check_count", "sample_seed",
           "flat_shade", "stack"]


@dataclass(frozen=True)
class CoarseToFine:
    """The coarse-to-fine schedule of targets (see the module docstring)."""

    fine_at: float = 0.8
    reference_width: int = 512
    width_fine: float = 3.0
    width_coarse: float = 6.0
    sigma_coarse: float = 4.0
    crease_start: float = 0.2
    crease_full: float = 0.6
    crease_angle_coarse: float = 80.0
    icon_sigma_coarse: float = 8.0
    icon_sigma_fine: float = 0.5

    def coarseness(self, progress: float) -> float:
        return 1.0 - min(1.0, progress / self.fine_at) if self.fine_at > 0 else 0.0

    def _px(self, value: float, width: int) -> float:
        return value * width / self.reference_width

    def line_width(self, progress: float, width: int) -> float:
        c = self.coarseness(progress)
        return self._px(self.width_fine + (self.width_coarse - self.width_fine) * c, width)

    def line_sigma(self, progress: float, width: int) -> float:
        return self._px(self.sigma_coarse * self.coarseness(progress), width)

    def icon_sigma(self, progress: float, width: int) -> float:
        c = self.coarseness(progress)
        return self._px(self.icon_sigma_fine + (self.icon_sigma_coarse - self.icon_sigma_fine) * c,
                        width)

    def crease_threshold(self, progress: float, crease_angle: float) -> float | None:
        """Crease angle (deg) in force at ``progress``, or None before creases enter."""
        if progress < self.crease_start:
            return None
        span = max(self.crease_full - self.crease_start, 1e-12)
        u = min(1.0, (progress - self.crease_start) / span)
        return self.crease_angle_coarse + (crease_angle - self.crease_angle_coarse) * u


@dataclass(frozen=True)
class ViewBuffers:
    """What one view's targets are made from (compact enough to cache).

    ``depth`` (H, W) float32 viewing-axis depth (0 off the object), ``mask`` (H, W) bool,
    for sketches ``silhouette`` (H, W) bool 1-px outline and occluding contours and
    ``crease_cos`` (H, W) float32 cosine of the sharpest normal turn drawn on each pixel
    (``lines.crease_map``), both None for icons,
    ``color`` (H, W, 3) float32 object colour composited on white (or None), ``detail``
    (H, W) bool luminance edges (or None), ``alpha`` (H, W) float32 soft coverage (None:
    ``mask`` is the coverage), ``speck``: crease and detail pieces smaller than this many
    pixels are noise and dropped (estimated normals; 0 keeps all).
    """

    depth: np.ndarray
    mask: np.ndarray
    silhouette: np.ndarray | None = None
    crease_cos: np.ndarray | None = None
    color: np.ndarray | None = None
    detail: np.ndarray | None = None
    alpha: np.ndarray | None = None
    speck: int = 0

    def depth_alpha(self) -> tuple[torch.Tensor, torch.Tensor]:
        """float32 tensors (H, W): depth where the coverage is > 0 (0 elsewhere), coverage."""
        alpha = self.mask if self.alpha is None else self.alpha
        depth = np.where(alpha > 0, self.depth, 0.0)
        return (torch.from_numpy(depth.astype(np.float32)),
                torch.from_numpy(np.asarray(alpha, dtype=np.float32)))


def _camera_key(camera: Camera) -> tuple:
    return camera.c2w.tobytes(), camera.fov, camera.width, camera.height


class ViewCache:
    """Least-recently-used buffers per camera (same pose, fov and size = same key); views
    may be built in threads (``prefetch``) or on a thread of their own while the caller goes
    on (``build_behind``), so the table is locked, the builds are not. Views built behind for
    a later use are held apart, out of the least-recently-used order, until first asked for."""

    def __init__(self, build, size: int = 16):
        self._build = build
        self._size = int(size)
        self._items: OrderedDict = OrderedDict()
        self._pending: dict = {}  # key -> Future of a view being built behind
        self._held: dict = {}  # key -> buffers built behind for later, until asked for
        self._dropped: set = set()  # keys forgotten while being built behind
        self._behind: ThreadPoolExecutor | None = None
        self._lock = threading.Lock()

    def __call__(self, camera: Camera) -> ViewBuffers:
        key = _camera_key(camera)
        with self._lock:
            buf = self._items.pop(key, None)
            if buf is None:
                buf = self._held.pop(key, None)
            pending = self._pending.get(key) if buf is None else None
            if pending is not None and pending.cancel():  # queued, not started: built here, now
                del self._pending[key]
                pending = None
        if buf is None:  # being built behind: waited for rather than built twice
            buf = pending.result() if pending is not None else self._build(camera)
        self._keep(key, buf)
        return buf

    def _keep(self, key, buf: ViewBuffers) -> None:
        if self._size > 0:
            with self._lock:
                self._items[key] = buf
                while len(self._items) > self._size:
                    self._items.popitem(last=False)

    def prefetch(self, cameras, most: int | None = None) -> None:
        """Builds the views of ``cameras`` not held yet, the first ``most`` of them (all:
        None), several at once (``core.parallel_views``), no more than the cache holds.
        Nothing on one thread: a view asked for is then built when asked, and no sooner."""
        if torch.get_num_threads() < 2:
            return
        with self._lock:
            missing = {key: cam for cam in cameras if not self._known(key := _camera_key(cam))}
        cams = list(missing.values())[:min(self._size, len(missing) if most is None else most)]
        for cam, buf in zip(cams, map_views(self._build, cams)):
            self._keep(_camera_key(cam), buf)

    def _known(self, key) -> bool:
        """Whether the view of ``key`` is held or being built (call with the lock held)."""
        return key in self._items or key in self._held or key in self._pending

    def forget(self, cameras) -> None:
        """The views of ``cameras`` dropped; those queued behind are not built, and one being
        built is not kept (a builder behind the steps builds no view of a phase gone by)."""
        with self._lock:
            for cam in cameras:
                key = _camera_key(cam)
                self._items.pop(key, None)
                self._held.pop(key, None)
                pending = self._pending.get(key)
                if pending is not None and not pending.cancel():
                    self._dropped.add(key)
                elif pending is not None:
                    del self._pending[key]

    def build_behind(self, cameras, most: int = 1, hold: bool = False) -> None:
        """Queues the views of ``cameras`` neither held nor queued on one thread of the
        cache's own, in order, so that at most ``most`` wait or are being built: the caller
        goes on (a training step on the other CPU); a view it asks for is waited for while
        being built, taken out of the queue and built at once while waiting. ``hold``: views
        for a later use (after training), held apart until asked for, so that the views in
        use push none of them out. A build that fails raises where its view is asked for."""
        cap = most if hold else min(most, self._size)  # held views take no room in the cache
        with self._lock:
            waiting = sum(not f.done() for f in self._pending.values())
            for cam in cameras:
                key = _camera_key(cam)
                if waiting >= cap or self._known(key):
                    continue
                if self._behind is None:
                    self._behind = ThreadPoolExecutor(1, thread_name_prefix="dream3dvg-behind")
                self._pending[key] = self._behind.submit(self._built_behind, key, cam, hold)
                waiting += 1

    def stop_behind(self) -> None:
        """The views queued behind and not started yet are not built (one being built ends)."""
        with self._lock:
            for key in [k for k, f in self._pending.items() if f.cancel()]:
                del self._pending[key]

    def _built_behind(self, key, camera: Camera, hold: bool) -> ViewBuffers:
        try:
            buf = self._build(camera)
            with self._lock:
                dropped = key in self._dropped
                self._dropped.discard(key)
                if hold and not dropped:
                    self._held[key] = buf
            if not (hold or dropped):
                self._keep(key, buf)
            return buf
        finally:
            with self._lock:
                self._pending.pop(key, None)


def check_cameras(cameras) -> list[Camera]:
    cams = list(cameras) if not isinstance(cameras, Camera) else [cameras]
    if not cams:
        raise ValueError("targets need at least one camera")
    if not all(isinstance(c, Camera) for c in cams):
        raise ValueError("cameras must be core.camera.Camera objects")
    if len({(c.width, c.height) for c in cams}) != 1:
        raise ValueError("all cameras of a batch must share one image size")
    return cams


def sample_seed(generator: torch.Generator) -> int:
    """A numpy seed drawn from a torch generator (same generator state, same seed)."""
    if not isinstance(generator, torch.Generator):
        raise ValueError("initial_points needs a torch.Generator")
    return int(torch.randint(0, 2**62, (1,), generator=generator).item())


def check_count(n) -> int:
    if not isinstance(n, (int, np.integer)) or n <= 0:
        raise ValueError(f"the number of points must be a positive integer, got {n!r}")
    return int(n)


def check_progress(progress) -> float:
    p = float(progress)
    if not np.isfinite(p) or p < 0.0 or p > 1.0:
        raise ValueError(f"progress must be in [0, 1], got {progress!r}")
    return p


def line_pixels(buf: ViewBuffers, progress: float, crease_angle: float, schedule: CoarseToFine,
                silhouettes: bool = True) -> np.ndarray:
    """(H, W) bool: the 1-px lines of one view at ``progress``: silhouettes (outlines and
    occluding contours; left out with ``silhouettes=False``, where a contour layer draws
    them) and, once the schedule lets them in, creases and detail lines."""
    if buf.silhouette is None or buf.crease_cos is None:
        raise ValueError("these view buffers hold no line drawing")
    lines = buf.silhouette.copy() if silhouettes else np.zeros_like(buf.silhouette)
    angle = schedule.crease_threshold(progress, crease_angle)
    if angle is not None:
        inner = buf.crease_cos < np.cos(np.radians(angle))
        if buf.detail is not None:
            inner |= buf.detail
        lines |= drop_specks(inner, buf.speck) if buf.speck > 1 else inner
    return lines


def line_coverage(lines: np.ndarray, progress: float, schedule: CoarseToFine) -> np.ndarray:
    """(H, W) ink in [0, 1] of 1-px ``lines`` at the schedule's width and blur for ``progress``."""
    width = lines.shape[1]
    return ink(lines, schedule.line_width(progress, width), schedule.line_sigma(progress, width))


def sketch_target(buf: ViewBuffers, progress: float, crease_angle: float,
                  schedule: CoarseToFine) -> np.ndarray:
    """(H, W, 3) black lines on white for one view at ``progress``."""
    coverage = line_coverage(line_pixels(buf, progress, crease_angle, schedule), progress, schedule)
    return np.repeat((1.0 - coverage)[..., None], 3, axis=-1)


def icon_target(buf: ViewBuffers, progress: float, schedule: CoarseToFine) -> np.ndarray:
    """(H, W, 3) the view's flat colour image on white, blurred for ``progress``."""
    if buf.color is None:
        raise ValueError("these view buffers hold no colour image")
    sigma = schedule.icon_sigma(progress, buf.mask.shape[1])
    # Blur the darkness against the white page, so the page stays exactly white.
    dark = 1.0 - buf.color.astype(np.float64)
    if sigma > 0:
        dark = ndimage.gaussian_filter(dark, (sigma, sigma, 0), mode="constant")
    return np.clip(1.0 - dark, 0.0, 1.0)


# Light direction in the OpenCV camera frame (x right, y down, z forward): from upper left.
_LIGHT_CV = np.array([-0.45, -0.65, -0.6]) / np.linalg.norm([-0.45, -0.65, -0.6])


def flat_shade(hits, camera: Camera, base: np.ndarray, levels: int,
               ambient: float = 0.45) -> np.ndarray:
    """(H, W, 3) ``base`` colours (H, W, 3) under posterised Lambert shading.

    The light sits at the camera's upper left, so every view is lit alike; the diffuse
    term ``max(0, n.l)`` is rounded up to a multiple of ``1 / levels`` and the colour is
    scaled by ``ambient + (1 - ambient) * diffuse``: a few flat shade bands, as in an icon.
    """
    light = (camera.c2w[:3, :3] * np.array([1.0, -1.0, -1.0])) @ _LIGHT_CV
    n = hits.normal
    n = np.where((np.einsum("...k,...k", n, hits.rays) > 0)[..., None], -n, n)
    lambert = np.clip(n @ light, 0.0, 1.0)
    shade = ambient + (1.0 - ambient) * np.ceil(lambert * levels - 1e-9) / levels
    return base * shade[..., None]


def stack(images: list[np.ndarray]) -> torch.Tensor:
    """List of (H, W, 3) arrays -> (B, 3, H, W) float32 tensor."""
    return torch.from_numpy(np.stack(images).astype(np.float32)).permute(0, 3, 1, 2).contiguous()


class BufferedGuidance(Guidance):
    """A guidance whose targets and depth come from cached per-view ``ViewBuffers``.

    Subclasses call ``_setup`` and implement ``_build(camera) -> ViewBuffers``.
    """

    # Whether ``_build`` may run in several threads at once (``prefetch``).
    parallel_builds = False

    def _setup(self, style: str, crease_angle: float, schedule: CoarseToFine | None,
               cache_size: int, levels: int) -> None:
        if style not in ("sketch", "icon"):
            raise ValueError(f"style must be 'sketch' or 'icon', got {style!r}")
        if not (0.0 < crease_angle < 180.0):
            raise ValueError(f"crease_angle must be in (0, 180) degrees, got {crease_angle}")
        if int(levels) < 1:
            raise ValueError(f"icon shade levels must be >= 1, got {levels}")
        self.style = style
        self.levels = int(levels)
        self.crease_angle = float(crease_angle)
        self.schedule = schedule or CoarseToFine()
        self._views = ViewCache(self._build, cache_size)

    @abstractmethod
    def _build(self, camera: Camera) -> ViewBuffers:
        """The buffers of one view (called on a cache miss)."""

    def buffers(self, camera: Camera) -> ViewBuffers:
        """The (cached) buffers of one view."""
        return self._views(camera)

    def prefetch(self, cameras, most: int | None = None) -> None:
        """Builds the views of ``cameras`` (the first ``most`` not held yet) ahead of their
        use, in threads where the guidance's ``_build`` is thread-safe (``parallel_builds``);
        otherwise they are built when asked."""
        if self.parallel_builds:
            self._views.prefetch(cameras, most)

    def forget(self, cameras) -> None:
        """The cached views of ``cameras`` dropped: views no one will ask for again make room."""
        self._views.forget(cameras)

    def build_behind(self, cameras, most: int = 1, hold: bool = False) -> None:
        """Queues the views of ``cameras`` to be built on a thread of their own while the
        caller goes on (``ViewCache.build_behind``; ``hold``: for a use after training), where
        ``_build`` is thread-safe; otherwise they are built when asked."""
        if self.parallel_builds:
            self._views.build_behind(cameras, most, hold)

    def stop_behind(self) -> None:
        """The views queued by ``build_behind`` and not started yet are not built."""
        self._views.stop_behind()

    def targets(self, cameras, progress: float, schedule: CoarseToFine | None = None) -> torch.Tensor:
        """(B, 3, H, W) float32 in [0, 1], white background, for ``progress`` in [0, 1]
        (``schedule`` overrides the guidance's own)."""
        cams = check_cameras(cameras)
        p = check_progress(progress)
        schedule = schedule or self.schedule
        if self.style == "icon":
            return stack([icon_target(self._views(c), p, schedule) for c in cams])
        return stack([sketch_target(self._views(c), p, self.crease_angle, schedule)
                      for c in cams])

    def layer_targets(self, cameras, progress: float) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``(targets, contour ink)`` for strokes that share the page with the contour layer
        (None for icons: a fill has no contour layer). Creases enter from the start: the
        silhouettes alone are the layer's, and a silhouette-only phase would only teach the
        strokes to vanish."""
        if self.style == "icon":
            return self.targets(cameras, progress), None
        early = replace(self.schedule, crease_start=0.0,
                        crease_full=self.schedule.crease_full - self.schedule.crease_start)
        return self.targets(cameras, progress, early), self.contour_ink(cameras, progress)

    def depth(self, camera: Camera) -> tuple[torch.Tensor, torch.Tensor]:
        """(depth, alpha) float32 (H, W): viewing-axis depth where alpha > 0, else 0."""
        return self._views(camera).depth_alpha()

    def contour_ink(self, cameras, progress: float) -> torch.Tensor | None:
        """(B, 1, H, W) float32 ink of the silhouettes alone, drawn as the targets draw them,
        for a trainer whose strokes share the page with the exact contour layer; None for
        icons (a fill has no contour layer)."""
        if self.style == "icon":
            return None
        cams, p = check_cameras(cameras), check_progress(progress)
        return torch.from_numpy(np.stack([line_coverage(self._views(c).silhouette, p, self.schedule)
                                          for c in cams]).astype(np.float32))[:, None]

    def lines(self, camera: Camera, silhouettes: bool = True) -> np.ndarray:
        """(H, W) bool: the finest 1-px lines of one view (progress 1), without the
        silhouettes when ``silhouettes`` is False."""
        return line_pixels(self._views(camera), 1.0, self.crease_angle, self.schedule, silhouettes)
