"""The importance field f(p, v): how much a point of a path matters from a view (the
paper's Eq. 5), an MLP over the point's positional encoding and view features."""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

__all__ = ["positional_encoding", "ImportanceField"]


def positional_encoding(x: torch.Tensor, n_freqs: int = 6) -> torch.Tensor:
    """NeRF encoding: ``x (..., D)`` -> ``(..., D * (1 + 2 n_freqs))``.

    The input followed by sin and cos of ``2^i x`` for i = 0..n_freqs-1, as in the authors'
    code (no factor pi): 39 features for a 3D point with 6 frequencies.
    """
    if n_freqs < 0:
        raise ValueError(f"n_freqs must be >= 0, got {n_freqs}")
    feats = [x]
    for i in range(n_freqs):
        scaled = x * (2.0 ** i)
        feats += [torch.sin(scaled), torch.cos(scaled)]
    return torch.cat(feats, -1)


class ImportanceField(nn.Module):
    """f(p, v) in (0, 1): the importance of point ``p`` seen from the camera eye ``v``.

    Inputs: gamma(p) (``n_freqs`` frequencies) and the view features, the encoding of the
    unit direction from the point to the eye (``view_freqs``) and of the log distance
    (``distance_freqs``); unlike the authors' depth-only input, two views at the same
    distance are told apart. MLP ``hidden`` (128 -> 64) -> 1 with LayerNorm: the authors'
    BatchNorm makes eval differ from train and couples the samples of a batch (tiny or
    single-camera batches give different, non-deterministic outputs); LayerNorm normalises
    each point alone, so the same point and view always score the same. The last layer
    starts small with its bias at logit(``init_importance``), so all curves start important
    (drawn) and become unimportant only as the losses ask.

    The first layer is split into a point part and a view part (one linear map of the
    concatenated features), so the point part of fixed samples can be cached across views.
    """

    def __init__(self, n_freqs: int = 6, view_freqs: int = 4, distance_freqs: int = 2,
                 hidden=(128, 64), init_importance: float = 0.9, seed: int = 0):
        super().__init__()
        hidden = [int(h) for h in hidden]
        if not hidden or min(hidden) < 1:
            raise ValueError(f"hidden sizes must be positive, got {hidden}")
        if not 0.0 < init_importance < 1.0:
            raise ValueError(f"init_importance must be in (0, 1), got {init_importance}")
        self._config = {"n_freqs": int(n_freqs), "view_freqs": int(view_freqs),
                        "distance_freqs": int(distance_freqs), "hidden": hidden,
                        "init_importance": float(init_importance), "seed": int(seed)}
        point_dim = 3 * (1 + 2 * n_freqs)
        view_dim = 3 * (1 + 2 * view_freqs) + (1 + 2 * distance_freqs)
        with torch.random.fork_rng(devices=[]):  # the same seed gives the same weights
            torch.manual_seed(seed)
            self.point_in = nn.Linear(point_dim, hidden[0])
            self.view_in = nn.Linear(view_dim, hidden[0], bias=False)
            layers: list[nn.Module] = [nn.LayerNorm(hidden[0]), nn.ReLU()]
            for a, b in zip(hidden[:-1], hidden[1:]):
                layers += [nn.Linear(a, b), nn.LayerNorm(b), nn.ReLU()]
            out = nn.Linear(hidden[-1], 1)
            nn.init.normal_(out.weight, std=0.01)
            nn.init.constant_(out.bias, math.log(init_importance / (1.0 - init_importance)))
            self.head = nn.Sequential(*layers, out)

    # -- features -------------------------------------------------------------------------
    def point_part(self, points: torch.Tensor) -> torch.Tensor:
        """The camera-independent first-layer term of ``points (..., 3)``: ``(..., hidden[0])``."""
        return self.point_in(positional_encoding(points, self._config["n_freqs"]))

    def view_features(self, points: torch.Tensor, eye) -> torch.Tensor:
        """Encoded unit direction point -> eye and log distance, broadcast over ``points``."""
        eye = torch.as_tensor(eye, dtype=points.dtype, device=points.device)
        offset = eye - points
        dist = offset.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        c = self._config
        return torch.cat([positional_encoding(offset / dist, c["view_freqs"]),
                          positional_encoding(dist.log(), c["distance_freqs"])], -1)

    def from_point_part(self, point_part: torch.Tensor, points: torch.Tensor, eye) -> torch.Tensor:
        """Importance from a cached ``point_part`` (see ``point_part``) and the view."""
        h = point_part + self.view_in(self.view_features(points, eye))
        return torch.sigmoid(self.head(h)).squeeze(-1)

    def forward(self, points: torch.Tensor, eye) -> torch.Tensor:
        """``points (..., 3)``, ``eye (3,)`` or broadcastable ``(..., 3)`` -> importance ``(...)``."""
        if points.shape[-1] != 3:
            raise ValueError(f"points must have shape (..., 3), got {tuple(points.shape)}")
        dtype = self.point_in.weight.dtype
        points = points.to(dtype)
        eye = torch.as_tensor(eye, dtype=dtype, device=points.device)
        points, eye = torch.broadcast_tensors(points, eye.expand_as(points) if eye.dim() == 1 else eye)
        return self.from_point_part(self.point_part(points), points, eye)

    # -- storage --------------------------------------------------------------------------
    def config(self) -> dict:
        """A json-able dict that ``from_config`` rebuilds the (untrained) field from."""
        return {k: (list(v) if isinstance(v, list) else v) for k, v in self._config.items()}

    @classmethod
    def from_config(cls, config: dict) -> "ImportanceField":
        return cls(**config)

    def to_dict(self) -> dict:
        """``{"config": ..., "state": {name: np.ndarray}}``, the Artifact's ``field`` entry."""
        return {"config": self.config(),
                "state": {k: v.detach().cpu().numpy() for k, v in self.state_dict().items()}}

    @classmethod
    def from_dict(cls, d: dict) -> "ImportanceField":
        if not isinstance(d, dict) or "config" not in d or "state" not in d:
            raise ValueError("an importance field dict needs 'config' and 'state' entries")
        field = cls.from_config(d["config"])
        field.load_state_dict({k: torch.as_tensor(np.asarray(v)) for k, v in d["state"].items()})
        return field
