"""Artifact files: a generation result (paths, importance field, Gaussians, settings) as
one npz with JSON metadata, read back exactly (float bits, no pickle).
"""
from __future__ import annotations

import json
import os
import zipfile
import zlib
from dataclasses import dataclass, field as dc_field
from pathlib import Path

import numpy as np
import torch

from ..gaussians.gaussian_model import Gaussians
from ..vector.paths import VectorArt
from ..visibility import ImportanceField

__all__ = ["Artifact", "save_artifact", "load_artifact", "ArtifactError", "ARTIFACT_VERSION"]

ARTIFACT_VERSION = 1
_FORMAT = "dream3dvg-artifact"
_META = "__meta__"


class ArtifactError(ValueError):
    """An artifact file that cannot be read: not an artifact, another version, damaged."""


@dataclass
class Artifact:
    """A generation result.

    ``art``: the paths (normalised object space). ``field``: the importance field, None or
    ``{"config": json-able dict, "state": {name: np.ndarray}}``. ``gaussians``: None or
    ``Gaussians.to_numpy()`` (a dict of arrays; None values are kept). ``config``: json-able
    settings; ``step``: steps done; ``history``: json-able per-step records; ``transform``:
    (4, 4) normalised object space -> world; ``extra``: json-able values or np.ndarrays.
    """

    art: VectorArt
    field: dict | None = None
    gaussians: dict | None = None
    config: dict = dc_field(default_factory=dict)
    step: int = 0
    history: list = dc_field(default_factory=list)
    transform: np.ndarray = dc_field(default_factory=lambda: np.eye(4))
    extra: dict = dc_field(default_factory=dict)


def _split_arrays(prefix: str, d: dict, arrays: dict) -> dict:
    """Move np.ndarray / tensor values of ``d`` into ``arrays`` under prefix/name; return
    the json-able rest with a list of array keys and None keys."""
    rest, keys, nones = {}, [], []
    for name, value in d.items():
        if torch.is_tensor(value):
            value = value.detach().cpu().numpy()
        if isinstance(value, np.ndarray):
            arrays[f"{prefix}/{name}"] = value
            keys.append(name)
        elif value is None:
            nones.append(name)
        else:
            rest[name] = value
    return {"values": rest, "arrays": keys, "none": nones}


def _checked_transform(transform) -> np.ndarray:
    """The (4, 4) float64 normalised -> world map; ValueError unless it is finite, 4x4 and
    invertible (a singular one flattens the result, and every export inverts it)."""
    transform = np.asarray(transform, dtype=np.float64)
    if transform.shape != (4, 4) or not np.all(np.isfinite(transform)):
        raise ValueError(f"artifact transform must be a finite 4x4 matrix, got shape {transform.shape}"
                         + ("" if transform.shape != (4, 4) else " with NaN or Inf"))
    if np.linalg.matrix_rank(transform) < 4:
        raise ValueError("artifact transform is singular (it maps the result onto a plane, a line or a point)")
    return transform


def _checked_art(art: VectorArt) -> VectorArt:
    if art.n_paths == 0:
        raise ValueError("artifact art has no paths")
    return art


def _checked_field(config, state: dict) -> None:
    """ValueError naming the part of ``state`` that is not the state of the importance field
    ``config`` builds: a name missing or extra, a shape, NaN or Inf."""
    try:
        with torch.device("meta"):  # the config's shapes without memory: a config may ask for terabytes
            expected = ImportanceField.from_config(config).state_dict()
    except (TypeError, ValueError) as exc:
        raise ValueError(f"artifact field config {config!r} builds no importance field: {exc}") from None
    if set(state) != set(expected):
        raise ValueError(f"artifact field state has {sorted(state)}, its config needs {sorted(expected)}")
    for name, tensor in expected.items():
        value = np.asarray(state[name])
        if value.shape != tuple(tensor.shape) or not np.issubdtype(value.dtype, np.floating):
            raise ValueError(f"artifact field state {name!r} is {value.dtype} {value.shape}, "
                             f"its config needs float {tuple(tensor.shape)}")
        if not np.all(np.isfinite(value)):
            raise ValueError(f"artifact field state {name!r} contains NaN or Inf")


def _checked_gaussians(gaussians: dict) -> None:
    try:
        Gaussians.from_numpy(gaussians)  # its checks: every part there, shapes that agree, finite
    except (TypeError, ValueError) as exc:
        raise ValueError(f"artifact gaussians: {exc}") from None


def save_artifact(path, artifact: Artifact) -> Path:
    """Write ``artifact`` to ``path`` (npz; written to a temporary file, then renamed)."""
    if not isinstance(artifact, Artifact):
        raise TypeError(f"save_artifact needs an Artifact, got {type(artifact).__name__}")
    transform = _checked_transform(artifact.transform)
    art = _checked_art(artifact.art).to_numpy()
    arrays = {"art/points": art["points"], "art/colors": art["colors"], "transform": transform}
    meta = {"format": _FORMAT, "version": ARTIFACT_VERSION,
            "art": {"style": art["style"], "stroke_width": art["stroke_width"]},
            "config": artifact.config, "step": int(artifact.step), "history": artifact.history,
            "field": None, "gaussians": None,
            "extra": _split_arrays("extra", artifact.extra, arrays)}
    if artifact.field is not None:
        if set(artifact.field) - {"config", "state"} or "state" not in artifact.field:
            raise ValueError("artifact field must be {'config': dict, 'state': {name: array}}")
        meta["field"] = {"config": artifact.field.get("config", {}),
                         "state": _split_arrays("field", artifact.field["state"], arrays)}
        _checked_field(meta["field"]["config"], _join_arrays("field", meta["field"]["state"], arrays))
    if artifact.gaussians is not None:
        _checked_gaussians(artifact.gaussians)
        meta["gaussians"] = _split_arrays("gaussians", artifact.gaussians, arrays)
    try:
        text = json.dumps(meta)
    except TypeError as exc:
        raise ValueError(f"artifact config/history/extra must be JSON-serialisable: {exc}") from None
    arrays[_META] = np.frombuffer(text.encode("utf-8"), dtype=np.uint8)
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
    os.replace(tmp, path)
    return path


def _join_arrays(prefix: str, spec: dict, arrays: dict) -> dict:
    out = dict(spec["values"])
    for name in spec["arrays"]:
        out[name] = arrays[f"{prefix}/{name}"]
    for name in spec["none"]:
        out[name] = None
    return out


def load_artifact(path) -> Artifact:
    """Read an artifact written by ``save_artifact``; ``ArtifactError`` names what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise ArtifactError(f"no artifact file at {path}")
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {name: npz[name] for name in npz.files}
    except (zipfile.BadZipFile, zlib.error, NotImplementedError, OSError, ValueError, EOFError, KeyError) as exc:
        raise ArtifactError(f"{path} is not a readable artifact (damaged, truncated or another "
                            f"file type): {exc}") from None
    if _META not in arrays:
        raise ArtifactError(f"{path} is an npz file but not a dream3dvg artifact (no metadata)")
    try:
        meta = json.loads(arrays.pop(_META).tobytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ArtifactError(f"{path}: damaged artifact metadata: {exc}") from None
    if not isinstance(meta, dict) or meta.get("format") != _FORMAT:
        raise ArtifactError(f"{path} is not a dream3dvg artifact (format {meta.get('format') if isinstance(meta, dict) else None!r})")
    if meta.get("version") != ARTIFACT_VERSION:
        raise ArtifactError(f"{path} is artifact version {meta.get('version')!r}; this build reads "
                            f"version {ARTIFACT_VERSION} (re-run the generation or use a matching build)")
    try:
        art = _checked_art(VectorArt.from_numpy({"points": arrays["art/points"], "colors": arrays["art/colors"],
                                                 "style": meta["art"]["style"],
                                                 "stroke_width": meta["art"]["stroke_width"]}))
        field = None
        if meta["field"] is not None:
            field = {"config": meta["field"]["config"], "state": _join_arrays("field", meta["field"]["state"], arrays)}
            _checked_field(field["config"], field["state"])
        gaussians = _join_arrays("gaussians", meta["gaussians"], arrays) if meta["gaussians"] is not None else None
        if gaussians is not None:
            _checked_gaussians(gaussians)
        return Artifact(art=art, field=field, gaussians=gaussians, config=meta["config"],
                        step=int(meta["step"]), history=meta["history"],
                        transform=_checked_transform(arrays["transform"]),
                        extra=_join_arrays("extra", meta["extra"], arrays))
    except KeyError as exc:
        raise ArtifactError(f"{path}: artifact is missing {exc}") from None
    except ValueError as exc:
        raise ArtifactError(f"{path}: artifact content is invalid: {exc}") from None
    except (TypeError, AttributeError) as exc:  # metadata of another shape than save_artifact writes
        raise ArtifactError(f"{path}: artifact metadata has the wrong structure: {exc}") from None
