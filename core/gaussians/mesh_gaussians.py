"""3D Gaussians that cover a triangle mesh: flat discs on the surface, coloured like it.

``from_mesh`` draws area-uniform candidate points on the surface (trimesh), keeps a
farthest-point subset of them (fpsample) so that the n discs are evenly spaced (no clumps,
no gaps, unlike plain random samples), and places one flat Gaussian on each: its disc lies
in the face plane, tangent sigma = ``COVER`` * sqrt(area / n) and normal sigma = ``flatness``
times that.

``COVER`` by measurement (n = 4000 on an icosphere, a box and a torus, 16 test views, worst
view's fraction of the 2-px-eroded silhouette with alpha > 0.95): at 64 px 0.45 -> 98.5%,
0.5 -> 99.9%, 0.55 -> 100%; at 160 px (less help from the 0.3 px^2 dilation) 0.55 -> 99.7%,
0.7 -> 100%. 0.7 keeps that margin; larger factors only blur.
"""
from __future__ import annotations

import math

import numpy as np
import torch
import trimesh

from .gaussian_model import SH_C0, Gaussians, matrix_to_quat

__all__ = ["from_mesh", "fit_to_mesh", "mesh_views", "surface_colors", "COVER", "DEFAULT_GREY"]

COVER = 0.7
DEFAULT_GREY = (0.7, 0.7, 0.7)
OVERSAMPLE = 4  # candidates per kept sample for the farthest-point selection


def _seed(generator: torch.Generator | None) -> int:
    if generator is None:
        return 0
    return int(torch.randint(0, 2**31 - 1, (1,), generator=generator))


def _check_mesh(mesh) -> None:
    if not isinstance(mesh, trimesh.Trimesh):
        raise TypeError(f"from_mesh needs a trimesh.Trimesh, got {type(mesh).__name__}")
    if len(mesh.faces) == 0:
        raise ValueError("the mesh has no faces")
    if not np.all(np.isfinite(mesh.vertices)):
        raise ValueError("the mesh has NaN or Inf vertices")
    if not mesh.area > 0:
        raise ValueError("the mesh has zero surface area")


def _surface_samples(mesh, n: int, seed: int):
    """n evenly spread surface points: (points (n,3), face index (n,), barycentric (n,3))."""
    import fpsample
    pts, faces, bary = trimesh.sample.sample_surface(mesh, OVERSAMPLE * n, seed=seed,
                                                     return_barycentric=True)
    keep = fpsample.bucket_fps_kdline_sampling(pts, n, 7, start_idx=0)
    return pts[keep], faces[keep], bary[keep]


def _uv_image(visual):
    material = getattr(visual, "material", None)
    for attr in ("image", "baseColorTexture"):
        image = getattr(material, attr, None)
        if image is not None:
            return image
    return None


def surface_colors(mesh, faces: np.ndarray, bary: np.ndarray, colors=None) -> np.ndarray:
    """RGB in [0,1] (n, 3) at surface points given by face index and barycentric coordinates.

    ``colors``: None (the mesh's vertex colours, face colours or UV texture, else
    ``DEFAULT_GREY``), one RGB for all, or per-vertex RGB(A) (V, 3|4); 0..255 integers or
    0..1 floats.
    """
    n = len(faces)
    if colors is not None:
        arr = np.asarray(colors)
        arr = arr / 255.0 if np.issubdtype(arr.dtype, np.integer) else arr.astype(np.float64)
        if arr.shape in ((3,), (4,)):
            return np.tile(arr[:3], (n, 1))
        if arr.ndim == 2 and arr.shape[0] == len(mesh.vertices) and arr.shape[1] in (3, 4):
            return np.einsum("nk,nkc->nc", bary, arr[mesh.faces[faces], :3])
        raise ValueError(f"colors must be one RGB or per-vertex (V, 3|4), got {arr.shape}")
    visual = mesh.visual
    kind = getattr(visual, "kind", None)
    if kind == "vertex":
        vc = np.asarray(visual.vertex_colors, dtype=np.float64)[:, :3] / 255.0
        return np.einsum("nk,nkc->nc", bary, vc[mesh.faces[faces]])
    if kind == "face":
        return np.asarray(visual.face_colors, dtype=np.float64)[faces, :3] / 255.0
    if kind == "texture" and getattr(visual, "uv", None) is not None:
        image = _uv_image(visual)
        uv = np.einsum("nk,nkc->nc", bary, np.asarray(visual.uv)[mesh.faces[faces]])
        if image is not None:
            return trimesh.visual.color.uv_to_interpolated_color(uv, image)[:, :3] / 255.0
        main = getattr(getattr(visual, "material", None), "main_color", None)
        if main is not None:
            return np.tile(np.asarray(main[:3], dtype=np.float64) / 255.0, (n, 1))
    return np.tile(np.asarray(DEFAULT_GREY), (n, 1))


def _tangent_frames(normals: np.ndarray) -> np.ndarray:
    """Rotations (n, 3, 3) with columns (t1, t2, normal), right-handed."""
    helper = np.where(np.abs(normals[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    t1 = np.cross(normals, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(normals, t1)
    return np.stack([t1, t2, normals], 2)


def from_mesh(mesh: trimesh.Trimesh, n: int | None = None, generator: torch.Generator | None = None,
              colors=None, opacity: float = 0.95, flatness: float = 0.05, cover: float = COVER,
              dtype=torch.float32):
    """Gaussians covering the surface of ``mesh`` (see the module doc).

    ``n`` defaults to 20000; ``generator`` seeds the surface sampling (same seed, same
    Gaussians); ``colors`` as in ``surface_colors``. Units are the mesh's.
    """
    _check_mesh(mesh)
    n = 20000 if n is None else int(n)
    if n <= 0:
        raise ValueError(f"n must be positive, got {n}")
    if not 0.0 < opacity < 1.0:
        raise ValueError(f"opacity must be in (0, 1), got {opacity}")
    pts, faces, bary = _surface_samples(mesh, n, _seed(generator))
    normals = np.asarray(mesh.face_normals)[faces]
    sigma = cover * math.sqrt(mesh.area / n)
    log_scales = np.log(np.tile([sigma, sigma, flatness * sigma], (n, 1)))
    rgb = surface_colors(mesh, faces, bary, colors)
    d = {"means": pts, "log_scales": log_scales, "quats": matrix_to_quat(_tangent_frames(normals)),
         "opacity_logits": np.full(n, math.log(opacity / (1.0 - opacity))),
         "sh_dc": (rgb - 0.5) / SH_C0}
    return Gaussians.from_numpy(d, dtype=dtype)


def mesh_views(mesh, camera, colors=None):
    """Ray-cast albedo (3,H,W), alpha (H,W) and camera depth (H,W) of ``mesh`` (numpy).

    Colours as in ``surface_colors``; background pixels have alpha 0 and depth 0.
    """
    k = camera.intrinsics()
    j, i = np.meshgrid(np.arange(camera.width) + 0.5, np.arange(camera.height) + 0.5)
    d_cv = np.stack([(j - k[0, 2]) / k[0, 0], (i - k[1, 2]) / k[1, 1], np.ones_like(j)], -1)
    dirs = (d_cv @ camera.view_matrix_cv()[:3, :3]).reshape(-1, 3)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    origins = np.broadcast_to(camera.eye, dirs.shape)
    loc, ray, tri = mesh.ray.intersects_location(origins, dirs, multiple_hits=False)
    rgb = np.zeros((len(dirs), 3))
    alpha = np.zeros(len(dirs))
    depth = np.zeros(len(dirs))
    if len(ray):
        bary = trimesh.triangles.points_to_barycentric(mesh.triangles[tri], loc)
        rgb[ray] = surface_colors(mesh, tri, bary, colors)
        alpha[ray] = 1.0
        depth[ray] = (loc - camera.eye) @ camera.forward
    shape = (camera.height, camera.width)
    return rgb.T.reshape((3,) + shape), alpha.reshape(shape), depth.reshape(shape)


def fit_to_mesh(g, mesh, steps: int = 100, size: int = 128, generator=None, colors=None,
                lr: float = 0.1, depth_weight: float = 1.0) -> list[float]:
    """A short photometric fit of Gaussians ``g`` (in place) to ray-cast views of ``mesh``.

    Each step renders one random orbit view (distance 3.5 bounding radii, fov 0.55, the
    test views' framing) and takes an Adam step on L1(rgb over black) + L1(alpha) +
    ``depth_weight`` * L1(depth) / radius against the mesh's albedo, silhouette and depth.
    Learning rates follow the 3DGS ratios scaled by ``lr``. Returns the loss per step.
    """
    from ..camera import orbit_camera
    from .splatting import render
    _check_mesh(mesh)
    gen = generator if generator is not None else torch.Generator().manual_seed(0)
    centre = mesh.bounds.mean(0)
    radius = float(np.linalg.norm(mesh.vertices - centre, axis=1).max())
    g.requires_grad_()
    rates = {"means": 0.016 * lr * radius, "log_scales": 0.5 * lr, "quats": 0.1 * lr,
             "opacity_logits": 5 * lr, "sh_dc": 0.25 * lr, "sh_rest": 0.0125 * lr}
    opt = torch.optim.Adam([{"params": [v], "lr": rates[k]} for k, v in g.tensors().items()])
    losses = []
    for _ in range(int(steps)):
        az, polar = (torch.rand(2, generator=gen, dtype=torch.float64) * torch.tensor([360.0, 120.0])
                     + torch.tensor([0.0, 30.0])).tolist()
        cam = orbit_camera(3.5 * radius, az, polar, 0.55, size, size, target=centre)
        rgb, alpha, depth = (torch.as_tensor(a, dtype=g.means.dtype)
                             for a in mesh_views(mesh, cam, colors))
        out = render(g, cam, background=0.0)
        loss = ((out["rgb"] - rgb * alpha).abs().mean() + (out["alpha"] - alpha).abs().mean()
                + depth_weight * ((out["depth"] - depth).abs() * alpha).mean() / radius)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    return losses
