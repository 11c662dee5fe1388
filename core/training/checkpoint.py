"""Checkpoints of a run: read with torch's weights-only unpickler and checked against the run
before anything of them is used."""
from __future__ import annotations

import math
import pickle
import re
from pathlib import Path

import torch

from ..vector.paths import VectorArt
from .config import _integer, _number

__all__ = ["CHECKPOINT_VERSION"]

CHECKPOINT_VERSION = 1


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
    version = state.get("version") if isinstance(state, dict) else None
    # a version that is no number (a tensor of several values) cannot be compared: no checkpoint
    if not isinstance(version, (int, float)) or version != CHECKPOINT_VERSION:
        raise ValueError(f"{path} is not a dream3dvg checkpoint of version {CHECKPOINT_VERSION}")
    return state


_CHECKPOINT_TYPES = {"config": dict, "points": torch.Tensor, "colors": torch.Tensor, "field": dict,
                     "optimizer": dict, "history": list, "camera_rng": torch.Tensor,
                     "torch_rng": torch.Tensor, "loss_rng": list, "guidance": dict}


def _check_checkpoint(state: dict, path: Path, run) -> None:
    """The checks ``load_artifact`` makes on an artifact, for a checkpoint of ``run``'s config:
    every part there with its type, the same config, paths of the run's shape with finite
    points (``VectorArt``'s checks), a step within the run, finite counters."""
    for key, kind in _CHECKPOINT_TYPES.items():
        if not isinstance(state.get(key), kind):
            raise ValueError(f"checkpoint {path} has no valid {key!r} (wanted {kind.__name__}, "
                             f"got {type(state.get(key)).__name__})")
    cfg, saved, flat = run.cfg, state["config"], run.cfg.to_dict()
    for key in ("style", "n_paths", "steps", "batch", "resolution", "seed", "loss", "contour_layer", "opaque_fills"):
        if saved.get(key) != flat[key]:
            raise ValueError(f"checkpoint {path} was made with {key}={saved.get(key)!r}, "
                             f"this run has {key}={flat[key]!r}")
    for key in ("points", "colors"):
        if tuple(state[key].shape) != tuple(getattr(run, key).shape):
            raise ValueError(f"checkpoint {path}: {key} have shape {tuple(state[key].shape)}, this run's "
                             f"paths need {tuple(getattr(run, key).shape)}")
    try:
        VectorArt(state["points"], cfg.style, state["colors"], cfg.stroke_px())
        _integer("step", state.get("step"), 0, cfg.schedule.steps)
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
