"""Losses of the vector branch: a weight-free structure loss and the paper's perceptual ones.

Images are float tensors ``(B, 3, H, W)`` in [0, 1] on a white background (ARCHITECTURE.md).
Every loss maps ``(render, target, progress)`` to a dict of named scalar tensors; ``progress``
``p`` in [0, 1] is the training progress that drives the coarse-to-fine schedule.

- ``StructureLoss`` (default, needs no weights): multi-scale L2 between image pyramids of the
  ink (``1 - luminance`` for sketches, ``1 - rgb`` for icons), each level normalised by the
  target's energy so all levels count alike; coarse levels dominate early, fine ones late.
  For sketches a one-sided distance-field term (mean distance of the rendered ink to the
  nearest target line) gives fresh strokes a gradient wherever they are, not only within a
  blur radius of a line.
- ``ClipLoss``: cosine distance of CLIP image embeddings over 1 plain + 4 augmented pairs
  (RandomPerspective 0.5, RandomResizedCrop at scale 0.8), the authors' setting: the
  attention-pool output of a CLIP ResNet (RN101 by default) or the projected output of a
  ViT CLIP in the Hugging Face layout.
- ``VGGLoss``: distance of channel-normalised VGG16 features, the outputs of the 5 blocks'
  last convolutions before their ReLU (weight 0.01 in the authors' code).

The perceptual networks (``core.vector.networks``) load a local state dict found by
``core.weights``; nothing is ever downloaded, a missing model raises ``WeightsMissing``.
"""
from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .networks import VGG16Features, load_clip, load_vgg16

__all__ = ["LOSS_KINDS", "ink", "gaussian_blur", "scale_weights", "StructureLoss", "ClipLoss",
           "VGGLoss", "augment_pairs", "build_loss", "CompositeLoss", "sunk_penalty", "bend_penalty"]

LOSS_KINDS = ("structure", "clip", "clip+vgg")
_LUMA = (0.2126, 0.7152, 0.0722)  # Rec. 709


def _check_pair(render: torch.Tensor, target: torch.Tensor) -> None:
    if render.dim() != 4 or render.shape[1] != 3:
        raise ValueError(f"render must be (B, 3, H, W), got {tuple(render.shape)}")
    if tuple(render.shape) != tuple(target.shape):
        raise ValueError(f"render {tuple(render.shape)} and target {tuple(target.shape)} differ in shape")


def ink(images: torch.Tensor, colour: bool = False) -> torch.Tensor:
    """How much is drawn: ``1 - luminance`` ``(B, 1, H, W)``, or ``1 - rgb`` when ``colour``."""
    if colour:
        return 1.0 - images
    w = images.new_tensor(_LUMA).view(1, 3, 1, 1)
    return 1.0 - (images * w).sum(1, keepdim=True)


def _gaussian_kernel(sigma: float, dtype, device) -> torch.Tensor:
    radius = max(1, int(math.ceil(3.0 * sigma)))
    x = torch.arange(-radius, radius + 1, dtype=dtype, device=device)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


def gaussian_blur(x: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian blur of ``(B, C, H, W)`` with zero padding (ink is 0 off the canvas)."""
    if sigma <= 0:
        return x
    k = _gaussian_kernel(sigma, x.dtype, x.device)
    c, r = x.shape[1], k.numel() // 2
    x = F.conv2d(x, k.view(1, 1, 1, -1).expand(c, 1, 1, -1), padding=(0, r), groups=c)
    return F.conv2d(x, k.view(1, 1, -1, 1).expand(c, 1, -1, 1), padding=(r, 0), groups=c)


def scale_weights(levels: int, progress: float, spread: float = 1.0, floor: float = 0.1) -> torch.Tensor:
    """Weights ``(levels,)`` summing to 1 over pyramid levels (0 = finest).

    A Gaussian bump centred on the coarsest level at p = 0 that slides to the finest at
    p = 1, plus a floor so no level is ever switched off.
    """
    p = float(min(1.0, max(0.0, progress)))
    centre = (levels - 1) * (1.0 - p)
    lv = torch.arange(levels, dtype=torch.float64)
    w = torch.exp(-0.5 * ((lv - centre) / spread) ** 2) + floor
    return (w / w.sum()).to(torch.float32)


def _line_distance(target_ink: torch.Tensor, threshold: float = 0.5) -> torch.Tensor:
    """Euclidean distance (in units of the larger image side) of each pixel to the nearest
    target pixel with ink > threshold; ``(B, 1, H, W)``, no gradient. An image with no line
    gets zeros (the term then has nothing to pull towards)."""
    from scipy.ndimage import distance_transform_edt

    lines = (target_ink.detach() > threshold).cpu().numpy()
    out = np.zeros(lines.shape, dtype=np.float32)
    side = float(max(lines.shape[-2:]))
    for b in range(lines.shape[0]):
        mask = lines[b].any(0)
        if mask.any():
            out[b, 0] = distance_transform_edt(~mask) / side
    return torch.from_numpy(out).to(device=target_ink.device, dtype=target_ink.dtype)


class StructureLoss(nn.Module):
    """Multi-scale ink comparison plus (sketches) a distance-to-line term; needs no weights.

    ``levels`` pyramid levels, each a 2x average pooling of the last, blurred with ``sigma``
    pixels of its own level (so level l acts at about ``2**l * sigma`` full-resolution px).
    Each level's squared error is divided by the batch's target energy at that level, so
    the loss of an empty drawing is about 1 at every level.
    ``distance_weight`` scales the distance term, whose value is the mean distance of the
    rendered ink to the nearest target line in units of the image side.
    """

    def __init__(self, levels: int = 5, sigma: float = 1.0, colour: bool = False,
                 distance_weight: float = 1.0, spread: float = 1.0, floor: float = 0.1):
        super().__init__()
        if levels < 1:
            raise ValueError(f"levels must be >= 1, got {levels}")
        self.levels, self.sigma, self.colour = int(levels), float(sigma), bool(colour)
        self.distance_weight, self.spread, self.floor = float(distance_weight), float(spread), float(floor)

    def pyramid(self, x: torch.Tensor) -> list[torch.Tensor]:
        out = []
        for lv in range(self.levels):
            if lv:
                if min(x.shape[-2:]) < 2:
                    break
                x = F.avg_pool2d(x, 2, ceil_mode=True)
            out.append(gaussian_blur(x, self.sigma))
        return out

    def normalisers(self, target: torch.Tensor) -> list[torch.Tensor]:
        """Per pyramid level the batch's target energy, the divisor of that level's error.
        One per batch: a close-up that shows hardly any line would make a per-image
        normaliser blow up the error of a stray stroke. Given to ``forward`` for a part of
        the batch, the part's loss times its share of the views sums to the whole's."""
        return [(b * b).mean() + 1e-4 for b in self.pyramid(ink(target.detach(), self.colour))]

    def forward(self, render: torch.Tensor, target: torch.Tensor, progress: float = 0.0,
                normalisers: list[torch.Tensor] | None = None) -> dict:
        _check_pair(render, target)
        r_ink, t_ink = ink(render, self.colour), ink(target.detach(), self.colour)
        pr, pt = self.pyramid(r_ink), self.pyramid(t_ink)
        w = scale_weights(len(pr), progress, self.spread, self.floor).to(render.device)
        energies = normalisers if normalisers is not None else [(b * b).mean() + 1e-4 for b in pt]
        total = render.new_zeros(())
        for lv, (a, energy) in enumerate(zip(pr, energies)):
            total = total + w[lv] * ((a - pt[lv]) ** 2).mean() / energy
        parts = {"multiscale": total}
        if self.distance_weight > 0 and not self.colour:
            dist = _line_distance(t_ink)
            drawn = r_ink.clamp_min(0)
            per = (drawn * dist).sum(dim=(1, 2, 3)) / (drawn.sum(dim=(1, 2, 3)) + 1e-6)
            parts["line_distance"] = self.distance_weight * per.mean()
        return parts


# -- augmentations (plain torch: the same random warp for render and target) ---------------

def _homography(src: torch.Tensor, dst: torch.Tensor) -> torch.Tensor:
    """3x3 H with H @ [src, 1] ~ [dst, 1] for 4 point pairs ``(4, 2)`` (float64)."""
    rows, rhs = [], []
    for (x, y), (u, v) in zip(src.tolist(), dst.tolist()):
        rows.append([x, y, 1, 0, 0, 0, -u * x, -u * y])
        rows.append([0, 0, 0, x, y, 1, -v * x, -v * y])
        rhs += [u, v]
    h = torch.linalg.solve(torch.tensor(rows, dtype=torch.float64), torch.tensor(rhs, dtype=torch.float64))
    return torch.cat([h, h.new_ones(1)]).view(3, 3)


def _perspective_grid(h: int, w: int, distortion: float, generator: torch.Generator) -> torch.Tensor:
    """Sampling grid ``(h, w, 2)`` in [-1, 1] for a random perspective warp: each image corner
    moves inwards by up to ``distortion`` of half the image size (torchvision's rule)."""
    half_w, half_h = w / 2.0, h / 2.0
    r = torch.rand(8, generator=generator, dtype=torch.float64)
    dx, dy = distortion * half_w * r[:4], distortion * half_h * r[4:]
    corners = torch.tensor([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], dtype=torch.float64)
    inward = torch.tensor([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=torch.float64)
    moved = corners + inward * torch.stack([dx, dy], 1)
    out_to_in = _homography(moved, corners)  # output pixel -> input pixel
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64),
                            indexing="ij")
    pts = torch.stack([xs, ys, torch.ones_like(xs)], -1) @ out_to_in.T
    src = pts[..., :2] / pts[..., 2:]
    return torch.stack([src[..., 0] / (w - 1) * 2 - 1, src[..., 1] / (h - 1) * 2 - 1], -1)


def _crop_grid(size: int, scale: float, generator: torch.Generator) -> torch.Tensor:
    """Grid ``(size, size, 2)`` of a square crop covering ``scale`` of the area at a random place."""
    side = math.sqrt(scale)
    ox, oy = (torch.rand(2, generator=generator, dtype=torch.float64) * (1.0 - side)).tolist()
    t = torch.linspace(0.0, 1.0, size, dtype=torch.float64)
    xs = (ox + side * t) * 2 - 1
    ys = (oy + side * t) * 2 - 1
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([gx, gy], -1)


def _warp(images: torch.Tensor, grid: torch.Tensor, fill: float = 1.0) -> torch.Tensor:
    g = grid.to(images.dtype).to(images.device).expand(images.shape[0], -1, -1, -1)
    # Sample (image - fill) with zero padding, so what falls outside reads as the fill colour.
    return F.grid_sample(images - fill, g, mode="bilinear", padding_mode="zeros", align_corners=True) + fill


def augment_pairs(render: torch.Tensor, target: torch.Tensor, n_aug: int, size: int,
                  generator: torch.Generator, distortion: float = 0.5, crop_scale: float = 0.8):
    """``1 + n_aug`` pairs ``(render_i, target_i)`` at ``size`` px: the plain pair, then pairs
    warped alike by a random perspective (white fill) followed by a random square crop."""
    pairs = [(F.interpolate(render, size=(size, size), mode="bilinear", align_corners=False),
              F.interpolate(target, size=(size, size), mode="bilinear", align_corners=False))]
    h, w = render.shape[-2:]
    for _ in range(n_aug):
        persp = _perspective_grid(h, w, distortion, generator)
        crop = _crop_grid(size, crop_scale, generator)
        pairs.append(tuple(_warp(_warp(x, persp), crop) for x in (render, target)))
    return pairs


def _normalise(x: torch.Tensor, mean, std) -> torch.Tensor:
    return (x - x.new_tensor(mean).view(1, 3, 1, 1)) / x.new_tensor(std).view(1, 3, 1, 1)


class ClipLoss(nn.Module):
    """Mean cosine distance ``1 - cos`` of CLIP embeddings over 1 plain + ``n_aug`` warped pairs."""

    def __init__(self, model: nn.Module, n_aug: int = 4, seed: int = 0):
        super().__init__()
        self.model, self.n_aug = model, int(n_aug)
        self.generator = torch.Generator().manual_seed(seed)

    def forward(self, render, target, progress: float = 0.0) -> dict:
        _check_pair(render, target)
        size = self.model.image_size
        pairs = augment_pairs(render, target.detach(), self.n_aug, size, self.generator)
        r = torch.cat([a for a, _ in pairs])
        with torch.no_grad():
            t = self.model(_normalise(torch.cat([b for _, b in pairs]), self.model.mean, self.model.std))
        e = self.model(_normalise(r, self.model.mean, self.model.std))
        dist = 1.0 - F.cosine_similarity(e, t, dim=-1)
        return {"clip": dist.mean()}


class VGGLoss(nn.Module):
    """Sum over the 5 taps of the mean squared difference of unit-normalised feature vectors."""

    def __init__(self, model: VGG16Features, weight: float = 0.01):
        super().__init__()
        self.model, self.weight = model, float(weight)

    def forward(self, render, target, progress: float = 0.0) -> dict:
        _check_pair(render, target)
        fr = self.model(_normalise(render, VGG16Features.mean, VGG16Features.std))
        with torch.no_grad():
            ft = self.model(_normalise(target.detach(), VGG16Features.mean, VGG16Features.std))
        total = render.new_zeros(())
        for a, b in zip(fr, ft):
            a = a / (a.norm(dim=1, keepdim=True) + 1e-10)
            b = b / (b.norm(dim=1, keepdim=True) + 1e-10)
            total = total + ((a - b) ** 2).sum(1).mean()
        return {"vgg": self.weight * total}


class CompositeLoss(nn.Module):
    """Sum of several losses: returns ``(total, parts)`` with every named part."""

    def __init__(self, losses: list[nn.Module]):
        super().__init__()
        self.losses = nn.ModuleList(losses)

    def forward(self, render, target, progress: float = 0.0, normalisers: list | None = None):
        """``normalisers``: ``self.normalisers`` of the whole batch, when ``render`` and
        ``target`` are a part of it."""
        parts = {}
        for i, loss in enumerate(self.losses):
            parts.update(loss(render, target, progress) if normalisers is None
                         else loss(render, target, progress, normalisers[i]))
        total = sum(parts.values())
        return total, parts

    @property
    def splits(self) -> bool:
        """Can a batch be scored in parts (``normalisers``) whose shares sum to the whole's
        loss? Every part's loss is then a mean over its views with batch-wide divisors;
        the perceptual losses draw random augmentations per call, so they cannot."""
        return all(hasattr(loss, "normalisers") for loss in self.losses)

    def normalisers(self, target) -> list:
        """Per loss, its batch-wide divisors of ``target`` (``StructureLoss.normalisers``)."""
        return [loss.normalisers(target) for loss in self.losses]


def build_loss(kind: str = "structure", style: str = "sketch", clip_model: str | None = None,
               vgg_model: str | None = None, seed: int = 0, **structure) -> CompositeLoss:
    """The vector branch's loss by name: 'structure' (no weights), 'clip', 'clip+vgg'.

    The perceptual kinds load their models through ``core.weights`` and raise
    ``WeightsMissing`` when they are absent. ``structure`` keywords go to ``StructureLoss``.
    """
    if kind not in LOSS_KINDS:
        raise ValueError(f"loss must be one of {LOSS_KINDS}, got {kind!r}")
    if kind == "structure":
        return CompositeLoss([StructureLoss(colour=(style == "icon"), **structure)])
    losses = [ClipLoss(load_clip(clip_model), seed=seed)]
    if kind == "clip+vgg":
        losses.append(VGGLoss(load_vgg16(vgg_model)))
    return CompositeLoss(losses)


def sunk_penalty(points: torch.Tensor, cameras, depth_fn, band: float = 0.05,
                 margin: float = 0.002) -> torch.Tensor:
    """Mean over views and samples of how far 3D samples sink just under the front surface.

    ``points (..., 3)`` in the guidance's normalised space, ``depth_fn(camera) -> (depth,
    alpha)`` maps (H, W) of viewing-axis depth. A sample whose pixel is covered and that
    lies behind the surface by less than ``band`` (normalised units) costs how far it lies
    behind ``surface - margin``; samples farther behind are genuinely occluded and cost
    nothing. Why: the image losses see only projections, so strokes on a convex surface
    settle along its chords, a few thousandths inside, where exact ray casting hides them;
    this pushes them to the visible side. Gradients reach ``points`` through the projected
    depth; the map itself is a constant (nearest pixel).
    """
    pts = points.reshape(-1, 3)
    total = pts.new_zeros(())
    for cam in cameras:
        depth, alpha = (torch.as_tensor(m).to(pts) for m in depth_fn(cam))
        xy, z = cam.project(pts)
        h, w = depth.shape
        col = torch.floor(xy[:, 0].detach() * (w / cam.width)).long()
        row = torch.floor(xy[:, 1].detach() * (h / cam.height)).long()
        inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
        col, row = col.clamp(0, w - 1), row.clamp(0, h - 1)
        behind = z - depth[row, col] + margin
        near = inside & (alpha[row, col] >= 0.5) & (behind < band + margin)
        total = total + torch.where(near, behind.clamp_min(0.0), torch.zeros_like(behind)).mean()
    return total / max(1, len(cameras))


def bend_penalty(points: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Mean over cubic segments of how much their control polygon bends, scale-free: the
    squared second differences (P0 - 2 P1 + P2, P1 - 2 P2 + P3) over the squared polygon
    length, plus half of the one at each joint with a neighbour (the kink where two cubics
    of a path meet, shared between them). 0 for a straight, evenly spaced path; large for
    loops and hairpins. ``points`` ``(n, 3 s + 1, 3)`` of open paths. Why: feature lines
    of a shape are straight or gently curved, and a stroke that curls to cover two lines
    at once reads as a scribble."""
    segs = points.unfold(1, 4, 3).transpose(-1, -2)                       # (n, s, 4, 3)
    second = segs[:, :, :-2] - 2 * segs[:, :, 1:-1] + segs[:, :, 2:]      # (n, s, 2, 3)
    length = (segs[:, :, 1:] - segs[:, :, :-1]).norm(dim=-1).sum(-1)     # (n, s)
    bend = (second ** 2).sum((-1, -2))                                     # (n, s)
    if segs.shape[1] > 1:
        joint = (points[:, 2:-3:3] - 2 * points[:, 3:-3:3] + points[:, 4::3]).pow(2).sum(-1)  # (n, s - 1)
        bend = bend + 0.5 * (F.pad(joint, (0, 1)) + F.pad(joint, (1, 0)))
    return (bend / (length ** 2 + eps)).mean()
