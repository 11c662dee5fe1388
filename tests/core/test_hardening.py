"""Issue 22 items 9, 13 and 16: a one-path sketch, a splat with nothing visible, and artifacts
and checkpoints whose parts would crash later, refused at load naming the file and the part."""
import math

import numpy as np
import pytest
import torch
import trimesh

from core.gaussians import Gaussians, from_mesh
from core.guidance import MeshGuidance, SplatGuidance
from core.guidance.features import crease_polylines, line_strokes
from core.training.artifact import Artifact, ArtifactError, load_artifact, save_artifact
from core.training.trainer import GenerateConfig, generate
from core.vector.paths import random_init
from core.visibility import ImportanceField

torch.set_num_threads(2)
TINY = dict(steps=2, batch=1, resolution=32, event_every=1000, preview_size=16, min_on_line=0.0)


@pytest.fixture(scope="module")
def box():
    return trimesh.creation.box()


def test_no_crease_stroke_asked_for_is_an_empty_set_and_a_one_path_sketch_trains(box):
    assert line_strokes(crease_polylines(box, 40.0), 0, max_length=0.8, min_length=0.3).shape == (0, 4, 3)
    assert len(line_strokes(crease_polylines(box, 40.0), 1, max_length=0.8, min_length=0.3)) == 1  # the box has 12 creases
    artifact = generate(GenerateConfig.from_dict({"n_paths": 1, "init": "lines", **TINY}), MeshGuidance(box, style="sketch"))
    assert artifact.art.n_paths == 1 and torch.isfinite(artifact.art.points).all()


def test_a_splat_whose_gaussians_are_all_transparent_is_refused_by_name(box):
    g = from_mesh(box, n=200, generator=torch.Generator().manual_seed(0))
    g.opacity_logits = torch.full_like(g.opacity_logits, -200.0)  # sigmoid: exactly 0 in float32
    with pytest.raises(ValueError, match="every Gaussian of the splat is transparent"):
        SplatGuidance(g)
    g.opacity_logits[::2] = 4.0  # half of them visible: drawn from those
    assert SplatGuidance(g).initial_points(8, torch.Generator().manual_seed(0)).shape == (8, 3)


def good(style="sketch") -> Artifact:
    art = random_init(3, style, torch.Generator().manual_seed(0))
    gaussians = from_mesh(trimesh.creation.box(), n=200, generator=torch.Generator().manual_seed(0)).to_numpy()
    return Artifact(art=art, field=ImportanceField(hidden=(8, 4)).to_dict(), gaussians=gaussians,
                    transform=np.diag([2.0, 2.0, 2.0, 1.0]))


def field_with(name, value) -> dict:
    field = ImportanceField(hidden=(8, 4)).to_dict()
    field["state"][name] = value
    return field


@pytest.mark.parametrize("change, message", [
    (lambda a: setattr(a, "field", field_with("point_in.weight", np.zeros((8, 5), np.float32))),
     r"field state 'point_in.weight' is float32 \(8, 5\), its config needs float \(8, 39\)"),
    (lambda a: setattr(a, "field", field_with("head.0.bias", np.full(8, np.nan, np.float32))),
     "field state 'head.0.bias' contains NaN"),
    (lambda a: a.field["state"].pop("view_in.weight"), "field state has"),
    (lambda a: a.field.update(config={"hidden": 8}), "builds no importance field"),
    (lambda a: a.field.update(config={"hidden": [10 ** 9, 10 ** 9]}), "its config needs float"),  # no 4 EB
    (lambda a: setattr(a, "transform", np.zeros((4, 4))), "transform is singular"),
    (lambda a: setattr(a, "transform", np.diag([1.0, 1.0, 0.0, 1.0])), "transform is singular"),
    (lambda a: setattr(a, "art", a.art.subset(torch.zeros(0, dtype=torch.long))), "has no paths"),
    (lambda a: a.gaussians["means"].__setitem__((0, 0), np.nan), "gaussians: .*means contains NaN"),
    (lambda a: a.gaussians.update(quats=np.ones((3, 4), np.float32)), r"gaussians: .*quats must have shape \(200, 4\)"),
    (lambda a: a.gaussians.pop("log_scales"), "gaussians: .*missing log_scales"),
])
def test_an_artifact_that_would_crash_later_is_refused_at_load_naming_file_and_part(tmp_path, change, message):
    """Written past save_artifact's own checks (as a damaged or hand-made file would be)."""
    path = save_artifact(tmp_path / "good.npz", good())
    with np.load(path) as npz:
        arrays = {k: npz[k] for k in npz.files}
    artifact = good()
    change(artifact)
    with pytest.raises(ValueError, match=message):  # save refuses it too: nothing unreadable is written
        save_artifact(tmp_path / "bad.npz", artifact)
    assert not (tmp_path / "bad.npz").exists()
    bad = forged(artifact, arrays)
    np.savez(tmp_path / "forged.npz", **bad)
    with pytest.raises(ArtifactError, match=f"{tmp_path / 'forged.npz'}.*{message}"):
        load_artifact(tmp_path / "forged.npz")


def forged(artifact: Artifact, arrays: dict) -> dict:
    """``arrays`` (a good artifact's npz) with ``artifact``'s parts written over them."""
    import json

    meta = json.loads(arrays["__meta__"].tobytes())
    out = {k: v for k, v in arrays.items() if not k.startswith(("field/", "gaussians/"))}
    out["art/points"], out["art/colors"] = artifact.art.points.numpy(), artifact.art.colors.numpy()
    out["transform"] = artifact.transform
    meta["field"] = {"config": artifact.field["config"],
                     "state": {"values": {}, "arrays": list(artifact.field["state"]), "none": []}}
    out.update({f"field/{k}": np.asarray(v) for k, v in artifact.field["state"].items()})
    meta["gaussians"] = {"values": {}, "arrays": list(artifact.gaussians), "none": []}
    out.update({f"gaussians/{k}": v for k, v in artifact.gaussians.items()})
    out["__meta__"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    return out


def test_a_good_artifact_still_round_trips(tmp_path):
    a = good("icon")
    b = load_artifact(save_artifact(tmp_path / "a.npz", a))
    restored = ImportanceField.from_dict(b.field)  # what turntable and the add-on do with it
    assert all(torch.equal(restored.state_dict()[k], torch.as_tensor(v)) for k, v in a.field["state"].items())
    assert Gaussians.from_numpy(b.gaussians).n == 200 and np.array_equal(b.transform, a.transform)


CKPT = dict(n_paths=3, steps=4, batch=1, resolution=32, event_every=1000, preview_size=16, init_points=256,
            init="points", min_on_line=0.0)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "good.pt"
    generate(GenerateConfig.from_dict({**CKPT, "checkpoint_every": 4, "checkpoint_path": str(path)}),
             MeshGuidance(trimesh.creation.box(), style="sketch"))
    return torch.load(path, weights_only=True)


def poisoned_optimizer(state: dict) -> None:
    moments = state["optimizer"]["state"][0]["exp_avg"]
    moments.view(-1)[0] = math.nan


def poisoned_field(state: dict) -> None:
    state["field"]["point_in.bias"][0] = math.inf


@pytest.mark.parametrize("change, config, message", [
    (poisoned_optimizer, {}, r"optimizer\['state'\]\[0\]\['exp_avg'\] contains NaN or Inf"),
    (poisoned_field, {}, r"field\['point_in.bias'\] contains NaN or Inf"),
    (lambda s: None, {"contour_layer": False}, "made with contour_layer=True, this run has contour_layer=False"),
])
def test_a_checkpoint_that_would_diverge_or_differ_is_refused_at_load(checkpoint, tmp_path, change, config, message):
    state = {k: (v.copy() if isinstance(v, dict) else v) for k, v in checkpoint.items()}
    state["optimizer"] = {"state": {k: dict(v) for k, v in checkpoint["optimizer"]["state"].items()},
                          "param_groups": checkpoint["optimizer"]["param_groups"]}
    state["optimizer"]["state"][0]["exp_avg"] = checkpoint["optimizer"]["state"][0]["exp_avg"].clone()
    state["field"] = {k: v.clone() for k, v in checkpoint["field"].items()}
    change(state)
    torch.save(state, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match=f"checkpoint {tmp_path / 'bad.pt'}.*{message}"):
        generate(GenerateConfig.from_dict({**CKPT, **config}), MeshGuidance(trimesh.creation.box(), style="sketch"),
                 resume=tmp_path / "bad.pt")

