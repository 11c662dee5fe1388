"""Text guidance: Stable Diffusion drives 3D Gaussians by Interval Score Matching and gives the
vector branch coarse-to-fine target images x0* (Dream3DVG, the paper's Sec. 3.2, Eqs. 2-3).

Every ``targets(cameras, progress)`` call is one training step of the Gaussian branch and
returns the targets of the vector branch from the same diffusion evaluation:

1. render the Gaussians at the cameras (square, ``resolution`` px, the cameras' FoV) over a
   white, black or random-colour background (augmentation; the targets are moved back onto
   white through the rendered alpha);
2. encode by the VAE: clean latents x0, with the gradient kept back to the Gaussians;
3. pick one t from the annealed range (``diffusion.annealed_range``), s = t - delta_t;
   DDIM-invert x0 to x_s in strides of 200 with the empty prompt, then one move s -> t;
4. one UNet call at x_t with the negative prompt, the view prompt ("<prompt>, front/side/back
   view", embeddings interpolated by azimuth) and, for the targets, the view prompt plus the
   style suffix of the paper's CLIP^text (Sec. 4.1);
5. ISM: grad = w(t) (CFG_7.5(x_t) - eps(x_s, s)) injected at the latents
   (loss = 0.5 ||x0 - sg(x0 - grad)||^2), plus TV (rgb, depth) and scale regularisers, one
   Adam step, densify/prune on the 3DGS schedule;
6. x0* = scheduled CFG (l0 = 1 at t = N .. l1 = 7.5 at t = 0) from the same predictions,
   decoded by the VAE, returned as (B, 3, H, W) in [0, 1] at the cameras' size.

The style suffix goes into the targets' prompt only: the Gaussians should stay a plain 3D
object (their depth feeds the visibility vote), while the vector branch is compared with
images that already look like line drawings / flat vector art (the metric's own wording).

Object frame: the normalised object space of the trainer (the object fits the unit sphere);
``front_azimuth_deg`` is the orbit azimuth that the "front view" prompt faces (-90: the
camera on -Y, Blender's Front view).
"""
from __future__ import annotations

import copy
import logging
import math
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from .. import gaussians as gs
from .. import weights as weights_mod
from ..camera import Camera, CameraSampler
from ..device import pick_device
from . import diffusion as dm
from .base import Guidance, fit_unit_sphere
from .registry import configure, register

__all__ = ["TextGuidance", "TextConfig", "TextRuntimeConfig", "IsmConfig", "TextGaussiansConfig", "DensifyConfig",
           "DiffusionModels", "STYLE_SUFFIX", "DEFAULT_MODEL", "load_diffusion"]

log = logging.getLogger(__name__)

DEFAULT_MODEL = "stabilityai/stable-diffusion-2-1-base"
STYLE_SUFFIX = {  # the paper's CLIP^text wording (Sec. 4.1)
    "sketch": "minimal 2d line drawing, on a white background, black and white",
    "icon": "minimal 2d vector art, linear color",
}
VIEWS = ("front", "side", "back")

# LucidDreamer's 3DGS learning rates (the ISM the paper's Sec. 3.2 follows): (start, end)
# of an exponential decay over the run; opacity stays constant.
LRS = {"means": (1.6e-4 * 3.5, 1.6e-6 * 3.5), "sh_dc": (0.005, 0.003), "opacity_logits": (0.05, 0.05),
       "log_scales": (0.005, 0.001), "quats": (0.001, 0.0002), "sh_rest": (0.005 / 20, 0.003 / 20)}


@dataclass
class DiffusionModels:
    """The parts of a Stable Diffusion checkpoint the guidance uses, on one device."""

    unet: torch.nn.Module
    vae: torch.nn.Module
    text_encoder: torch.nn.Module
    tokenizer: object
    scheduler: object
    device: torch.device
    dtype: torch.dtype

    @property
    def abar(self) -> torch.Tensor:
        """alphas_cumprod (N,) float32 on the device."""
        return self.scheduler.alphas_cumprod.to(self.device, torch.float32)

    @property
    def vae_factor(self) -> int:
        return 2 ** (len(self.vae.config.block_out_channels) - 1)

    @property
    def unet_factor(self) -> int:
        return 2 ** (len(self.unet.config.block_out_channels) - 1)

    @property
    def prediction_type(self) -> str:
        return self.scheduler.config.get("prediction_type", "epsilon")


def _variant(folder: Path) -> str | None:
    """'fp16' when a component only ships fp16 files (from_pretrained needs to be told)."""
    full = list(folder.glob("*model.safetensors")) + list(folder.glob("*model.bin")) + list(folder.glob("*model.safetensors.index.json"))
    return None if full or not list(folder.glob("*.fp16.*")) else "fp16"


def load_diffusion(path, device: torch.device, dtype: torch.dtype) -> DiffusionModels:
    """Load a diffusers-format SD folder (already resolved by core.weights), offline."""
    from diffusers import AutoencoderKL, DDIMScheduler, UNet2DConditionModel
    from transformers import CLIPTextModel, CLIPTokenizer
    path = Path(path)
    kw = {"local_files_only": True}
    unet = UNet2DConditionModel.from_pretrained(path, subfolder="unet", torch_dtype=dtype,
                                                variant=_variant(path / "unet"), **kw)
    vae = AutoencoderKL.from_pretrained(path, subfolder="vae", torch_dtype=dtype, variant=_variant(path / "vae"), **kw)
    text_encoder = CLIPTextModel.from_pretrained(path, subfolder="text_encoder", dtype=dtype,
                                                 variant=_variant(path / "text_encoder"), **kw)
    tokenizer = CLIPTokenizer.from_pretrained(path, subfolder="tokenizer", **kw)
    # SD checkpoints ship a PNDM config; DDIM reads the same beta schedule from it.
    scheduler = DDIMScheduler.from_pretrained(path, subfolder="scheduler", **kw)
    models = DiffusionModels(unet, vae, text_encoder, tokenizer, scheduler, device, dtype)
    for m in (unet, vae, text_encoder):
        m.to(device).eval().requires_grad_(False)
    return models


def _lr(pair: tuple[float, float], progress: float) -> float:
    a, b = pair
    return a * (b / a) ** min(max(progress, 0.0), 1.0)


def _tv(x: torch.Tensor) -> torch.Tensor:
    """Mean absolute total variation of (..., H, W)."""
    return (x[..., 1:, :] - x[..., :-1, :]).abs().mean() + (x[..., :, 1:] - x[..., :, :-1]).abs().mean()


@dataclass
class TextRuntimeConfig:
    """Which weights and where they run: ``model`` resolved by ``core.weights.resolve_model``
    (in ``weights_dir``, with ``online_access`` / ``allow_download`` as it reads them) on
    ``device`` in ``dtype`` (None: float16 on CUDA, else float32); ``low_memory`` slices
    attention, checkpoints the VAE and steps at most 2 views at a time."""

    model: str = DEFAULT_MODEL
    device: str = "auto"
    dtype: torch.dtype | None = None
    low_memory: bool = False
    weights_dir: object = None
    online_access: bool | None = None
    allow_download: bool = False


@dataclass
class IsmConfig:
    """The diffusion guidance (ISM): the prompts (``negative_prompt``; ``style_suffix`` adds the
    style's words; views are named from ``front_azimuth_deg``), classifier-free
    ``guidance_scale``, the x0* schedule ``l0``/``l1``, ``delta_t`` = t - s of ISM
    (LucidDreamer's default 80) and ``inversion_stride`` its DDIM inversion stride (200);
    ``x0_from`` "t" denoises x_t into x0* (the paper's Eq. 3), "s" applies delta* to x_s
    with abar_s (the authors' code); ``bg_augment`` the probability of another background."""

    negative_prompt: str = ""
    style_suffix: bool = True
    front_azimuth_deg: float = -90.0
    guidance_scale: float = 7.5
    l0: float = 1.0
    l1: float = 7.5
    delta_t: int = 80
    inversion_stride: int = 200
    x0_from: str = "t"
    bg_augment: float = 0.5


@dataclass
class TextGaussiansConfig:
    """The Gaussians the guidance owns: ``n_gaussians`` from ``init`` ("sphere": random points
    in a ball of ``init_radius``; "ellipsoid": of semi-axes ``init_radii`` along x, y, z;
    "shap-e"; a ``trimesh.Trimesh`` or a ``core.gaussians.Gaussians``), and the weights of
    their total variation (``lambda_tv``) and scale (``lambda_scale``) terms."""

    init: object = "sphere"
    n_gaussians: int = 4096
    init_radius: float = 0.5
    init_radii: tuple = (0.4, 0.4, 0.6)
    lambda_tv: float = 1.0
    lambda_scale: float = 1.0


@dataclass
class DensifyConfig:
    """3DGS densification of the owned Gaussians: every ``densify_every`` steps until
    ``densify_until`` of the run, where the view-space gradient exceeds ``densify_grad``;
    pruned under ``prune_opacity``; opacities reset every ``opacity_reset_every`` steps."""

    densify_every: int = 100
    densify_until: float = 0.75
    densify_grad: float = 7.5e-4
    prune_opacity: float = 0.005
    opacity_reset_every: int = 300


@dataclass
class TextConfig:
    """The settings of a :class:`TextGuidance`, grouped (its docstring says what each does)."""

    style: str = "sketch"
    mode: str = "joint"
    pretrain_steps: int = 1000
    resolution: int | None = None
    seed: int = 0
    runtime: TextRuntimeConfig = field(default_factory=TextRuntimeConfig)
    ism: IsmConfig = field(default_factory=IsmConfig)
    gaussians: TextGaussiansConfig = field(default_factory=TextGaussiansConfig)
    densify: DensifyConfig = field(default_factory=DensifyConfig)

    def __post_init__(self):
        if self.style not in STYLE_SUFFIX:
            raise ValueError(f"style must be one of {sorted(STYLE_SUFFIX)}, got {self.style!r}")
        if self.mode not in ("joint", "sequential"):
            raise ValueError(f"mode must be 'joint' or 'sequential', got {self.mode!r}")
        if self.ism.x0_from not in ("t", "s"):
            raise ValueError(f"x0_from must be 't' (the paper) or 's' (the authors' code), got {self.ism.x0_from!r}")
        if not 0.0 <= self.ism.bg_augment <= 1.0:
            raise ValueError(f"bg_augment is a probability in [0, 1], got {self.ism.bg_augment}")


@register("text")
class TextGuidance(Guidance):
    """Stable Diffusion ISM guidance that owns and optimises 3D Gaussians (see module doc).

    Settings come as a :class:`TextConfig` (``config``), any of its fields (a setting or a
    group) given by keyword replacing the config's. ``gaussians.init``: "sphere" (default) or
    "ellipsoid" (random points in a ball of ``init_radius`` / an ellipsoid of semi-axes
    ``init_radii`` along x, y, z), "shap-e" (diffusers ShapEPipeline from the prompt; needs
    its weights), a ``trimesh.Trimesh`` or a ``core.gaussians.Gaussians`` (normalised into
    the unit sphere; ``.transform`` maps back). ``mode``: "joint" (both branches every step) or "sequential"
    (``pretrain(pretrain_steps)`` runs first, then the Gaussians stay fixed). ``models``:
    prebuilt :class:`DiffusionModels` (benchmarks); otherwise ``runtime.model`` is resolved
    by ``core.weights.resolve_model`` (raises WeightsMissing with instructions).
    ``resolution`` defaults to 512 (256 with ``runtime.low_memory``).
    """

    Config = TextConfig

    def __init__(self, prompt: str, config: TextConfig | None = None, models: DiffusionModels | None = None,
                 **settings):
        if not isinstance(prompt, str) or not prompt.strip():
            raise ValueError("TextGuidance needs a non-empty prompt (what to draw, e.g. 'a corgi sneezing')")
        self.config = cfg = configure(TextConfig, config, settings)
        self.prompt, self.style = prompt.strip(), cfg.style
        self.generator = torch.Generator().manual_seed(int(cfg.seed))
        self.step_count, self.pretrained = 0, False
        self.seconds_per_step: float | None = None
        self._warned_cpu = False

        if models is None:
            rt = cfg.runtime
            dev = pick_device(rt.device)
            dtype = rt.dtype or (torch.float16 if dev.type == "cuda" else torch.float32)
            path = weights_mod.resolve_model(rt.model, "stable-diffusion", weights_dir=rt.weights_dir,
                                             allow_download=rt.allow_download, online_access=rt.online_access)
            models = load_diffusion(path, dev, dtype)
        self.models = models
        self.device = models.device
        if cfg.runtime.low_memory:
            if hasattr(models.unet, "set_attention_slice"):
                models.unet.set_attention_slice("auto")
            for name in ("enable_slicing", "enable_gradient_checkpointing"):
                if hasattr(models.vae, name):
                    getattr(models.vae, name)()
        self.resolution = int(cfg.resolution or (256 if cfg.runtime.low_memory else 512))
        align = models.vae_factor * models.unet_factor  # 8 * 8 for SD
        if self.resolution % align:
            raise ValueError(f"resolution must be a multiple of {align}, got {self.resolution}")
        self.max_batch = 2 if cfg.runtime.low_memory else 4
        self.abar = models.abar
        self.n_steps = len(self.abar)
        self._encode_prompts()

        self.transform = np.eye(4)
        self._gaussians = self._initial_gaussians(cfg.gaussians.init, int(cfg.gaussians.n_gaussians))
        self._build_optimizer()

    @classmethod
    def from_inputs(cls, inputs: dict, style: str, device: str, progress=None) -> "TextGuidance":
        """From ``{"prompt", "negative_prompt", "model"}`` (the model's resolved path; its
        loading reports no ``progress``)."""
        return cls(inputs["prompt"], style=style, ism=IsmConfig(negative_prompt=inputs.get("negative_prompt", "")),
                   runtime=TextRuntimeConfig(model=inputs["model"], device=device))

    # -- prompts ------------------------------------------------------------------------------
    def _embed(self, texts: list[str]) -> torch.Tensor:
        tok = self.models.tokenizer
        ids = tok(texts, padding="max_length", max_length=tok.model_max_length, truncation=True,
                  return_tensors="pt").input_ids.to(self.device)
        with torch.no_grad():
            return self.models.text_encoder(ids)[0].to(self.models.dtype)

    def _encode_prompts(self) -> None:
        views = [f"{self.prompt}, {v} view" for v in VIEWS]
        suffix = STYLE_SUFFIX[self.style]
        styled = [f"{self.prompt}, {v} view, {suffix}" for v in VIEWS]
        ism = self.config.ism
        emb = self._embed(["", ism.negative_prompt] + views + (styled if ism.style_suffix else []))
        self.emb_empty, self.emb_negative = emb[0], emb[1]
        self.emb_views = emb[2:5]
        self.emb_styled = emb[5:8] if self.config.ism.style_suffix else None
        if self.config.runtime.low_memory and self.device.type != "cpu":
            self.models.text_encoder.to("cpu")  # only needed once; frees ~0.7 GB for SD 2.1

    def view_embeddings(self, cameras: list[Camera], table: torch.Tensor) -> torch.Tensor:
        """(B, L, D) prompt embeddings interpolated front/side/back by camera azimuth."""
        az = [math.degrees(math.atan2(c.eye[1], c.eye[0])) - self.config.ism.front_azimuth_deg for c in cameras]
        w = dm.view_weights(az).to(self.device, table.dtype)
        return torch.einsum("bv,vld->bld", w, table)

    # -- Gaussians ----------------------------------------------------------------------------
    def _initial_gaussians(self, init, n):
        cfg = self.config.gaussians
        if isinstance(init, gs.Gaussians):
            return self._normalised_gaussians(init)
        if isinstance(init, str) and init in ("sphere", "ellipsoid"):
            r = np.asarray(cfg.init_radii if init == "ellipsoid" else (cfg.init_radius,) * 3, dtype=np.float64)
            return self._random_gaussians(n, r)
        if isinstance(init, str) and init == "shap-e":
            init = self._shap_e_mesh()
        if hasattr(init, "vertices") and hasattr(init, "faces"):
            mesh = init.copy()
            centre, scale = fit_unit_sphere(np.asarray(mesh.vertices), margin=0.9)
            mesh.apply_translation(-centre)
            mesh.apply_scale(1.0 / scale)
            self.transform = np.diag([scale, scale, scale, 1.0])
            self.transform[:3, 3] = centre
            # Start faint (opacity 0.1) like the random init: ISM reshapes the surface freely.
            return gs.from_mesh(mesh, n=n, generator=self.generator, opacity=0.1).to(self.device)
        raise ValueError(f"init must be 'sphere', 'ellipsoid', 'shap-e', a trimesh.Trimesh or Gaussians, got {init!r}")

    def _normalised_gaussians(self, g):
        g = g.clone().to(torch.float32)
        centre, scale = fit_unit_sphere(g.means.numpy(), margin=0.9)
        self.transform = np.diag([scale, scale, scale, 1.0])
        self.transform[:3, 3] = centre
        g.means = (g.means - torch.as_tensor(centre, dtype=torch.float32)) / scale
        g.log_scales = g.log_scales - math.log(scale)
        return g.to(self.device)

    def _random_gaussians(self, n: int, radii: np.ndarray):
        """Points uniform in an ellipsoid, grey, opacity 0.1, scales from 3-NN distances."""
        from scipy.spatial import cKDTree
        if n < 4:
            raise ValueError(f"n_gaussians must be at least 4, got {n}")
        d = torch.randn(n, 3, generator=self.generator, dtype=torch.float64)
        d = d / d.norm(dim=1, keepdim=True)
        r = torch.rand(n, 1, generator=self.generator, dtype=torch.float64) ** (1 / 3)
        pts = (d * r).numpy() * radii
        dist, _ = cKDTree(pts).query(pts, k=4)
        s = np.sqrt(np.maximum((dist[:, 1:] ** 2).mean(1), 1e-10))
        grey = 0.5 + 0.05 * torch.randn(n, 3, generator=self.generator, dtype=torch.float64)
        g = gs.Gaussians(
            means=torch.as_tensor(pts, dtype=torch.float32),
            log_scales=torch.as_tensor(np.log(s), dtype=torch.float32)[:, None].repeat(1, 3),
            quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(n, 1),
            opacity_logits=torch.full((n,), math.log(0.1 / 0.9)),
            sh_dc=((grey - 0.5) / gs.SH_C0).float())
        return g.to(self.device)

    def _shap_e_mesh(self):
        from diffusers import ShapEPipeline
        import trimesh
        # Not exercised by the tests (no Shap-E weights offline): diffusers' documented call.
        cfg = self.config.runtime
        path = weights_mod.resolve_model("openai/shap-e", "shap-e", weights_dir=cfg.weights_dir,
                                         allow_download=cfg.allow_download, online_access=cfg.online_access)
        pipe = ShapEPipeline.from_pretrained(path, local_files_only=True,
                                             torch_dtype=self.models.dtype).to(self.device)
        out = pipe(self.prompt, guidance_scale=15.0, num_inference_steps=64, frame_size=64,
                   output_type="mesh", generator=torch.Generator(self.device).manual_seed(0))
        m = out.images[0]
        verts = m.verts.detach().cpu().numpy().astype(np.float64)
        # Shap-E meshes are Y-up; the core is Z-up (Blender).
        verts = verts[:, [0, 2, 1]] * np.array([1.0, -1.0, 1.0])
        del pipe
        return trimesh.Trimesh(verts, m.faces.detach().cpu().numpy()[:, ::-1], process=True)

    def _build_optimizer(self) -> None:
        g = self._gaussians.requires_grad_(True)
        groups = [{"params": [t], "name": k, "lr": _lr(LRS[k], 0.0)} for k, t in g.tensors().items()]
        self.optimizer = torch.optim.Adam(groups, eps=1e-15)
        self._grad_stats = gs.GradientStats.new(g.n, device=self.device)

    @property
    def gaussians(self):
        return self._gaussians

    # -- rendering ----------------------------------------------------------------------------
    def _render(self, cameras: list[Camera], backgrounds: torch.Tensor):
        """Square renders (B,3,R,R) over ``backgrounds`` (B,3), plus alpha and depth."""
        rgbs, alphas, depths, outs = [], [], [], []
        for cam, bg in zip(cameras, backgrounds):
            cam = cam.with_size(self.resolution, self.resolution)
            out = gs.render(self._gaussians, cam, background=0.0)
            rgbs.append(out["rgb"] + (1 - out["alpha"])[None] * bg[:, None, None])
            alphas.append(out["alpha"])
            depths.append(out["depth"])
            outs.append((out, cam))
        return torch.stack(rgbs), torch.stack(alphas), torch.stack(depths), outs

    def _backgrounds(self, b: int) -> torch.Tensor:
        """White, or with probability ``bg_augment`` black or a random colour (half each)."""
        u = torch.rand(b, generator=self.generator)
        colours = torch.rand(b, 3, generator=self.generator)
        bg = torch.ones(b, 3)
        bg[u < self.config.ism.bg_augment / 2] = 0.0
        mixed = (u >= self.config.ism.bg_augment / 2) & (u < self.config.ism.bg_augment)
        bg[mixed] = colours[mixed]
        return bg.to(self.device)

    def depth(self, camera: Camera):
        with torch.no_grad():
            out = gs.render(self._gaussians, camera, background=1.0)
        return out["depth"].detach(), out["alpha"].detach()

    def initial_points(self, n: int, generator: torch.Generator) -> np.ndarray:
        """``n`` Gaussian means drawn with probability proportional to opacity."""
        with torch.no_grad():
            w = self._gaussians.opacities().detach().double().cpu().clamp_min(1e-6)
            idx = torch.multinomial(w, n, replacement=n > len(w), generator=generator)
            return self._gaussians.means.detach().cpu().double()[idx].numpy()

    # -- the diffusion step -------------------------------------------------------------------
    def _unet(self, x: torch.Tensor, t: int, emb: torch.Tensor) -> torch.Tensor:
        """Noise prediction eps(x, t | emb) in float32, whatever the model predicts."""
        m = self.models
        ts = torch.full((x.shape[0],), t, device=self.device, dtype=torch.long)
        with torch.no_grad():
            out = m.unet(x.to(m.dtype), ts, encoder_hidden_states=emb).sample.float()
        if m.prediction_type == "v_prediction":
            out = dm.v_to_eps(out, x.float(), dm.abar_at(self.abar, t))
        return out

    def _encode(self, images: torch.Tensor) -> torch.Tensor:
        vae = self.models.vae
        post = vae.encode((images * 2 - 1).to(self.models.dtype)).latent_dist
        return post.mean.float() * vae.config.scaling_factor

    def _decode(self, latents: torch.Tensor) -> torch.Tensor:
        vae = self.models.vae
        with torch.no_grad():
            img = vae.decode((latents / vae.config.scaling_factor).to(self.models.dtype)).sample.float()
        return ((img + 1) / 2).clamp(0, 1)

    def _step(self, cameras: list[Camera], progress: float, optimise: bool, want_targets: bool):
        b, cfg = len(cameras), self.config.ism
        bg = self._backgrounds(b) if optimise else torch.ones(b, 3, device=self.device)
        with torch.set_grad_enabled(optimise):
            rgb, alpha, depth, outs = self._render(cameras, bg)
            x0 = self._encode(rgb)
        t = dm.sample_timestep(progress, self.n_steps, self.generator)
        empty = self.emb_empty.expand(b, -1, -1)
        pts = dm.interval_points(x0.detach(), lambda x, k: self._unet(x, k, empty), self.abar, t,
                                 cfg.delta_t, cfg.inversion_stride)
        embs = [self.emb_negative.expand(b, -1, -1), self.view_embeddings(cameras, self.emb_views)]
        if want_targets and self.emb_styled is not None:
            embs.append(self.view_embeddings(cameras, self.emb_styled))
        eps = self._unet(pts.x_t.repeat(len(embs), 1, 1, 1), t, torch.cat(embs)).chunk(len(embs))
        eps_u, eps_c = eps[0], eps[1]
        abar_t = self.abar[t]
        losses = {}
        if optimise:
            grad = torch.nan_to_num(dm.ism_weight(abar_t) * (dm.cfg(eps_u, eps_c, cfg.guidance_scale) - pts.eps_s))
            ism = 0.5 * F.mse_loss(x0, (x0 - grad).detach(), reduction="sum")
            tv = _tv(rgb) + _tv(depth)
            scale = self._gaussians.scales().mean()
            total = ism + self.config.gaussians.lambda_tv * tv + self.config.gaussians.lambda_scale * scale
            self._optimise(total, outs, progress)
            losses = {"ism": float(ism.detach()) / b, "tv": float(tv.detach()), "scale": float(scale.detach())}
        self.last_step = {"t": t, "s": pts.s, "unet_calls": pts.calls + 1, **losses}
        if not want_targets:
            return None
        # The paper denoises x_t with abar_t; the authors' code applies the same delta* to x_s.
        x_from, abar_from = (pts.x_t, abar_t) if cfg.x0_from == "t" else (pts.x_s, dm.abar_at(self.abar, pts.s))
        x0_star = dm.scheduled_x0(x_from, eps_u, eps[-1], pts.eps_s, abar_from, t, self.n_steps, cfg.l0, cfg.l1)
        img = self._decode(x0_star)
        # Undo the background augmentation: img = fg a + c (1 - a)  ->  fg a + (1 - a).
        a = alpha.detach()[:, None]
        a = F.interpolate(a, size=img.shape[-2:], mode="bilinear", align_corners=False)
        img = (img + (1 - bg[:, :, None, None]) * (1 - a)).clamp(0, 1)
        return img

    def _optimise(self, total: torch.Tensor, outs: list[dict], progress: float) -> None:
        for group in self.optimizer.param_groups:
            group["lr"] = _lr(LRS[group["name"]], progress)
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        self.step_count += 1
        densify = progress <= self.config.densify.densify_until
        if densify:
            for out, cam in outs:
                if out.get("viewspace_points") is not None and out["viewspace_points"].grad is not None:
                    self._grad_stats.update(out, cam)
        self.optimizer.step()
        if densify and self.step_count % self.config.densify.densify_every == 0:
            # The object lives in the unit sphere: extent 1 (3DGS's percent_dense 0.01 of it).
            self.last_densify = gs.densify_and_prune(
                self._gaussians, self.optimizer, self._grad_stats, grad_threshold=self.config.densify.densify_grad,
                min_opacity=self.config.densify.prune_opacity, extent=1.0, max_world_scale=0.1, generator=self.generator)
        reset_every = self.config.densify.opacity_reset_every
        if densify and reset_every and self.step_count % reset_every == 0:
            gs.reset_opacity(self._gaussians, self.optimizer)

    def _timed(self, fn):
        """Run one training step ``fn()``, record its seconds, warn once when on the CPU."""
        start = time.perf_counter()
        out = fn()
        self.seconds_per_step = time.perf_counter() - start
        if self.device.type == "cpu" and not self._warned_cpu:
            self._warned_cpu = True
            msg = (f"TextGuidance runs Stable Diffusion on the CPU: {self.seconds_per_step:.1f} s per step "
                   f"measured ({self.seconds_per_step * 2000 / 3600:.1f} h for 2000 steps); a CUDA GPU is ~100x faster")
            warnings.warn(msg, RuntimeWarning, stacklevel=3)
            log.warning(msg)
        return out

    def pretrain(self, steps: int | None = None, batch: int = 4, on_step=None) -> None:
        """Sequential mode's first stage: ISM on the Gaussians alone for ``steps`` steps."""
        steps = self.config.pretrain_steps if steps is None else int(steps)
        sampler = CameraSampler(every=max(1, steps // 4))
        for i in range(steps):
            cams = sampler.sample(min(batch, self.max_batch), i, self.generator, self.resolution, self.resolution)
            self._timed(lambda: self._step(cams, i / steps, True, False))
            if on_step is not None:
                on_step(i, self.last_step)
        self.pretrained = True

    def targets(self, cameras: list[Camera], progress: float) -> torch.Tensor:
        """One ISM step on the Gaussians (joint mode) and the x0* targets (B,3,H,W) in [0,1]."""
        if not cameras:
            raise ValueError("targets needs at least one camera")
        sizes = {(c.width, c.height) for c in cameras}
        if len(sizes) != 1:
            raise ValueError(f"all cameras of a batch must share one image size, got {sorted(sizes)}")
        if self.config.mode == "sequential" and not self.pretrained:
            self.pretrain(batch=len(cameras))
        optimise = self.config.mode == "joint"
        chunks = [cameras[i:i + self.max_batch] for i in range(0, len(cameras), self.max_batch)]
        imgs = self._timed(lambda: torch.cat([self._step(c, progress, optimise, True) for c in chunks]))
        w, h = sizes.pop()
        side = max(w, h)
        imgs = F.interpolate(imgs, size=(side, side), mode="bilinear", align_corners=False, antialias=side < imgs.shape[-1])
        # The square render has the cameras' FoV along its side, i.e. along the larger image
        # side: the camera's image is its centre crop.
        top, left = (side - h) // 2, (side - w) // 2
        return imgs[:, :, top:top + h, left:left + w].cpu()

    # -- checkpoints --------------------------------------------------------------------------
    def state_dict(self) -> dict:
        # Deep copies: torch's optimiser state dicts alias the live moment tensors, and a
        # loaded copy would keep aliasing them (two guidances stepping the same buffers).
        return {"gaussians": self._gaussians.to_numpy(), "optimizer": copy.deepcopy(self.optimizer.state_dict()),
                "step_count": self.step_count, "pretrained": self.pretrained,
                "transform": self.transform.copy(), "generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        missing = {"gaussians", "optimizer"} - set(state)
        if missing:
            raise ValueError(f"TextGuidance state lacks {sorted(missing)}")
        self._gaussians = gs.Gaussians.from_numpy(state["gaussians"], device=self.device)
        self._build_optimizer()
        self.optimizer.load_state_dict(copy.deepcopy(state["optimizer"]))
        self.step_count = int(state.get("step_count", 0))
        self.pretrained = bool(state.get("pretrained", False))
        if "transform" in state:
            self.transform = np.asarray(state["transform"], dtype=np.float64)
        if "generator" in state:
            self.generator.set_state(state["generator"])
