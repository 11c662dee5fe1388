"""Pinhole cameras in Blender's convention, orbit sampling and the 16 test views.

Convention (ARCHITECTURE.md): ``c2w`` is Blender's ``matrix_world`` of the camera, which
looks along its local -Z with +Y up. ``fov`` is the full angle along the larger image side
(Blender's sensor_fit AUTO). Pixels: x right, y down, origin at the top-left corner, pixel
centres at +0.5. Depth is the distance along the viewing axis, positive in front.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

__all__ = [
    "Camera", "orbit_camera", "test_views", "CameraSampler", "project_many",
    "fov_from_lens", "NEAR",
]

# Points closer to the image plane than this (camera units) count as behind the camera.
NEAR = 1e-3


def _as_matrix(c2w) -> np.ndarray:
    m = np.asarray(c2w.detach().cpu() if torch.is_tensor(c2w) else c2w, dtype=np.float64)
    if m.shape == (3, 4):
        m = np.vstack([m, [0.0, 0.0, 0.0, 1.0]])
    if m.shape != (4, 4):
        raise ValueError(f"camera c2w must be 4x4 (or 3x4), got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError("camera c2w contains NaN or Inf")
    rot = m[:3, :3]
    scale = np.linalg.norm(rot, axis=0)
    if np.any(scale < 1e-12):
        raise ValueError("camera c2w has a degenerate (zero-scale) rotation")
    # Blender camera objects may carry scale; projection only needs the rigid part.
    m[:3, :3] = rot / scale
    return m


@dataclass(frozen=True)
class Camera:
    """A perspective camera: ``c2w`` (4,4), ``fov`` in radians along the larger side."""

    c2w: np.ndarray
    fov: float
    width: int
    height: int

    def __post_init__(self):
        object.__setattr__(self, "c2w", _as_matrix(self.c2w))
        if not (isinstance(self.width, (int, np.integer)) and isinstance(self.height, (int, np.integer))):
            raise ValueError(f"image size must be integers, got {self.width!r} x {self.height!r}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width} x {self.height}")
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        fov = float(self.fov)
        if not (0.0 < fov < math.pi):
            raise ValueError(f"fov must be in (0, pi) radians, got {fov}")
        object.__setattr__(self, "fov", fov)

    # -- geometry -------------------------------------------------------------------------
    @property
    def eye(self) -> np.ndarray:
        return self.c2w[:3, 3].copy()

    @property
    def forward(self) -> np.ndarray:
        return -self.c2w[:3, 2]

    @property
    def up(self) -> np.ndarray:
        return self.c2w[:3, 1].copy()

    @property
    def w2c(self) -> np.ndarray:
        rot = self.c2w[:3, :3]
        out = np.eye(4)
        out[:3, :3] = rot.T
        out[:3, 3] = -rot.T @ self.c2w[:3, 3]
        return out

    @property
    def focal(self) -> float:
        """Focal length in pixels (the same along x and y: square pixels)."""
        return 0.5 * max(self.width, self.height) / math.tan(0.5 * self.fov)

    def intrinsics(self) -> np.ndarray:
        """K for the OpenCV-style camera (x right, y down, looking along +z)."""
        f = self.focal
        return np.array([[f, 0.0, 0.5 * self.width], [0.0, f, 0.5 * self.height], [0.0, 0.0, 1.0]])

    def view_matrix_cv(self) -> np.ndarray:
        """World to OpenCV camera (x right, y down, +z forward): Blender's w2c flipped in y, z."""
        flip = np.diag([1.0, -1.0, -1.0, 1.0])
        return flip @ self.w2c

    def project(self, points):
        """Project world points ``(..., 3)`` to pixels ``(..., 2)`` and depth ``(...)``.

        Torch input stays differentiable (same dtype and device); numpy input gives numpy.
        Points at or behind the camera get depth <= 0 and a finite but meaningless xy:
        callers that draw must clip (see ``core.vector.raster``).
        """
        if isinstance(points, np.ndarray):
            return _project_np(self, points)
        return _project_torch(self.view_matrix_cv(), self.intrinsics(), points)

    def antipodal(self, center=(0.0, 0.0, 0.0)) -> "Camera":
        """The camera reflected through ``center``, looking back at it (same up, fov, size)."""
        center = np.asarray(center, dtype=np.float64)
        return Camera.look_at(2.0 * center - self.eye, center, self.up, self.fov, self.width, self.height)

    def with_size(self, width: int, height: int) -> "Camera":
        return Camera(self.c2w, self.fov, width, height)

    @staticmethod
    def look_at(eye, target, up=(0.0, 0.0, 1.0), fov=0.55, width=256, height=256) -> "Camera":
        eye = np.asarray(eye, dtype=np.float64)
        target = np.asarray(target, dtype=np.float64)
        up = np.asarray(up, dtype=np.float64)
        forward = target - eye
        dist = np.linalg.norm(forward)
        if not np.isfinite(dist) or dist < 1e-12:
            raise ValueError("look_at needs an eye distinct from the target")
        forward = forward / dist
        right = np.cross(forward, up)
        if np.linalg.norm(right) < 1e-8:  # looking straight along `up`: any right will do
            right = np.cross(forward, [1.0, 0.0, 0.0] if abs(forward[0]) < 0.9 else [0.0, 1.0, 0.0])
        right /= np.linalg.norm(right)
        cam_up = np.cross(right, forward)
        c2w = np.eye(4)
        c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, cam_up, -forward, eye
        return Camera(c2w, fov, width, height)


def _project_np(cam: Camera, points: np.ndarray):
    pts = np.asarray(points, dtype=np.float64)
    if pts.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., 3), got {pts.shape}")
    vm = cam.view_matrix_cv()
    pc = pts @ vm[:3, :3].T + vm[:3, 3]
    z = pc[..., 2]
    safe = np.where(np.abs(z) < NEAR, NEAR, z)
    k = cam.intrinsics()
    xy = np.stack([k[0, 0] * pc[..., 0] / safe + k[0, 2], k[1, 1] * pc[..., 1] / safe + k[1, 2]], -1)
    return xy, z


def _project_torch(view_cv: np.ndarray, k: np.ndarray, points: torch.Tensor):
    if not torch.is_tensor(points):
        raise TypeError("points must be a torch tensor or a numpy array")
    if points.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., 3), got {tuple(points.shape)}")
    dtype = points.dtype if points.is_floating_point() else torch.float32
    vm = torch.as_tensor(view_cv, dtype=dtype, device=points.device)
    pc = points.to(dtype) @ vm[:3, :3].T + vm[:3, 3]
    z = pc[..., 2]
    # Keep the division finite for points on the image plane; they are clipped by callers.
    safe = torch.where(z.abs() < NEAR, torch.full_like(z, NEAR), z)
    x = float(k[0, 0]) * pc[..., 0] / safe + float(k[0, 2])
    y = float(k[1, 1]) * pc[..., 1] / safe + float(k[1, 2])
    return torch.stack([x, y], -1), z


def project_many(cameras, points: torch.Tensor):
    """Project ``points (..., 3)`` into every camera: xy ``(B, ..., 2)``, depth ``(B, ...)``.

    One batched matrix product for all cameras; every camera must share width and height.
    """
    if len({(c.width, c.height) for c in cameras}) != 1:
        raise ValueError("all cameras of a batch must share one image size")
    dtype = points.dtype if points.is_floating_point() else torch.float32
    vm = torch.as_tensor(np.stack([c.view_matrix_cv() for c in cameras]), dtype=dtype, device=points.device)
    k = torch.as_tensor(np.stack([c.intrinsics() for c in cameras]), dtype=dtype, device=points.device)
    flat = points.reshape(-1, 3).to(dtype)
    pc = torch.einsum("bij,nj->bni", vm[:, :3, :3], flat) + vm[:, None, :3, 3]
    z = pc[..., 2]
    safe = torch.where(z.abs() < NEAR, torch.full_like(z, NEAR), z)
    x = k[:, None, 0, 0] * pc[..., 0] / safe + k[:, None, 0, 2]
    y = k[:, None, 1, 1] * pc[..., 1] / safe + k[:, None, 1, 2]
    shape = (len(cameras),) + tuple(points.shape[:-1])
    return torch.stack([x, y], -1).reshape(shape + (2,)), z.reshape(shape)


def fov_from_lens(lens_mm: float, sensor_width: float, sensor_height: float, sensor_fit: str,
                  width: int, height: int, pixel_aspect: float = 1.0) -> float:
    """Blender's lens/sensor settings to our fov along the larger image side.

    ``sensor_fit`` is Blender's 'AUTO', 'HORIZONTAL' or 'VERTICAL'. AUTO fits the sensor
    width to the larger side; HORIZONTAL fits it to the image width and VERTICAL fits the
    sensor height to the image height.
    """
    if pixel_aspect != 1.0:
        raise ValueError("only square pixels (pixel aspect 1) are supported")
    if lens_mm <= 0:
        raise ValueError(f"lens must be positive, got {lens_mm}")
    fit = sensor_fit.upper()
    if fit == "AUTO":
        return 2.0 * math.atan(0.5 * sensor_width / lens_mm)
    if fit == "HORIZONTAL":
        half_w = 0.5 * sensor_width / lens_mm  # tan of half the horizontal fov
    elif fit == "VERTICAL":
        half_w = 0.5 * sensor_height / lens_mm * width / height
    else:
        raise ValueError(f"unknown sensor fit {sensor_fit!r}")
    half_big = half_w if width >= height else half_w * height / width
    return 2.0 * math.atan(half_big)


def orbit_eye(radius, azimuth_deg, polar_deg, target=(0.0, 0.0, 0.0)) -> np.ndarray:
    a, p = math.radians(azimuth_deg), math.radians(polar_deg)
    offset = radius * np.array([math.sin(p) * math.cos(a), math.sin(p) * math.sin(a), math.cos(p)])
    return np.asarray(target, dtype=np.float64) + offset


def orbit_camera(radius, azimuth_deg, polar_deg, fov=0.55, width=256, height=256,
                 target=(0.0, 0.0, 0.0)) -> Camera:
    """Camera on a sphere around ``target``: polar angle from +Z, azimuth from +X to +Y."""
    return Camera.look_at(orbit_eye(radius, azimuth_deg, polar_deg, target), target,
                          (0.0, 0.0, 1.0), fov, width, height)


def test_views(width=256, height=256, radius=3.5, fov=0.55) -> list[Camera]:
    """The authors' 16 test views: azimuth 0..315 step 45 at polar 90 and then 60 degrees."""
    return [orbit_camera(radius, az, polar, fov, width, height)
            for polar in (90.0, 60.0) for az in range(0, 360, 45)]


@dataclass
class CameraSampler:
    """Random training cameras with the paper's ranges and the authors' shrinking schedule.

    Every ``every`` steps the radius range shrinks by ``radius_decay`` (from ``radius_start``
    towards ``radius_end``) and the lower fov bound by ``fov_decay`` (down to ``fov_min``),
    so early steps see the whole object from afar and later ones look closer.

    ``pool`` > 0: each phase of that schedule (``every`` steps) draws its cameras from a
    fixed set of ``pool`` poses of the phase's ranges, seeded by ``pool_seed`` and the phase
    alone (a resumed run rebuilds the same set), so a guidance whose views never change
    renders each pose once and serves the rest from its cache. The run's generator only
    picks which poses a batch gets (distinct ones while the pool has enough).
    """

    radius_start: tuple = (5.2, 5.5)
    radius_end: tuple = (3.5, 5.0)
    radius_decay: float = 0.95
    fov_range: tuple = (0.32, 0.60)
    fov_min: float = 0.16
    fov_decay: float = 0.75
    every: int = 500
    polar_range: tuple = (45.0, 105.0)
    azimuth_range: tuple = (-180.0, 180.0)
    eye_jitter: float = 0.025      # uniform +- on each eye coordinate
    target_jitter: float = 0.05    # normal std of the look-at target
    up_jitter: float = 0.01        # normal std added to the up vector
    pool: int = 0                  # poses per phase (0: every camera is new)
    pool_seed: int = 0
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        if isinstance(self.pool, bool) or not isinstance(self.pool, (int, np.integer)) or self.pool < 0:
            raise ValueError(f"camera pool must be an integer >= 0, got {self.pool!r}")
        self._pools = {}  # (phase, width, height) -> poses; not a field: no setting, no state

    def phase(self, step: int) -> int:
        """Index of the schedule's phase (``every`` steps each) that ``step`` falls in."""
        return max(0, int(step)) // max(1, int(self.every))

    def ranges(self, step: int):
        """(radius_lo, radius_hi), (fov_lo, fov_hi) in force at ``step``."""
        k = self.phase(step)
        shrink = self.radius_decay ** k
        r_lo = max(self.radius_end[0], self.radius_start[0] * shrink)
        r_hi = max(self.radius_end[1], self.radius_start[1] * shrink)
        f_lo = max(self.fov_min, self.fov_range[0] * self.fov_decay ** k)
        return (r_lo, r_hi), (f_lo, self.fov_range[1])

    def sample(self, n: int, step: int, generator: torch.Generator, width: int, height: int) -> list[Camera]:
        """``n`` training cameras for ``step``: new ones, or picked from the phase's pool."""
        if self.pool == 0:
            return self._draw(n, step, generator, width, height)
        poses = self.poses(step, width, height)
        pick = torch.multinomial(torch.ones(len(poses)), n, replacement=n > len(poses), generator=generator)
        return [poses[i] for i in pick.tolist()]

    def poses(self, step: int, width: int, height: int) -> list[Camera]:
        """The pool of ``step``'s phase (built once per phase and size)."""
        key = (self.phase(step), width, height)
        if key not in self._pools:
            seed = int(np.random.SeedSequence([int(self.pool_seed), key[0]]).generate_state(1)[0])
            self._pools[key] = self._draw(self.pool, step, torch.Generator().manual_seed(seed), width, height)
        return self._pools[key]

    def _draw(self, n: int, step: int, generator: torch.Generator, width: int, height: int) -> list[Camera]:
        (r_lo, r_hi), (f_lo, f_hi) = self.ranges(step)
        u = torch.rand((n, 7), generator=generator, dtype=torch.float64).numpy()
        g = torch.randn((n, 6), generator=generator, dtype=torch.float64).numpy()
        cams = []
        for i in range(n):
            radius = r_lo + (r_hi - r_lo) * u[i, 0]
            az = self.azimuth_range[0] + (self.azimuth_range[1] - self.azimuth_range[0]) * u[i, 1]
            polar = self.polar_range[0] + (self.polar_range[1] - self.polar_range[0]) * u[i, 2]
            fov = f_lo + (f_hi - f_lo) * u[i, 3]
            eye = orbit_eye(radius, az, polar) + self.eye_jitter * (2.0 * u[i, 4:7] - 1.0)
            target = self.target_jitter * g[i, :3]
            up = np.array([0.0, 0.0, 1.0]) + self.up_jitter * g[i, 3:6]
            cams.append(Camera.look_at(eye, target, up, fov, width, height))
        return cams
