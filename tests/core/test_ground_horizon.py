"""A capture's ground drawn as its horizon line (issue 21, item 3): ``--ground horizon``
leaves the ground out of the object as ``drop`` does and keeps its plane with the result,
which the export draws as the plane's vanishing line. Oracles: the capture's construction
(its ground is the plane z = the mesh's lowest point, normal +Z) and the closed form of a
pitched camera's horizon (the row f tan(pitch) above the principal point)."""
from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest
import trimesh

from core.camera import orbit_camera
from core.gaussians.synthetic_capture import capture_like
from core.guidance.splat import SplatGuidance, ground_settings
from core.training.artifact import load_artifact, save_artifact
from core.training.config import GenerateConfig
from core.training.report import view_svgs
from core.training.trainer import generate


@pytest.fixture(scope="module")
def torus():
    return trimesh.creation.torus(major_radius=1.0, minor_radius=0.35)


@pytest.fixture(scope="module")
def capture(torus):
    return capture_like(torus, n=6000, bumps=0, floaters=50)


@pytest.fixture(scope="module")
def horizon(capture):
    return SplatGuidance(capture, style="sketch", **ground_settings("horizon"))


def test_the_horizon_keeps_the_dropped_grounds_plane_and_drop_and_keep_are_unchanged(torus, capture, horizon):
    point, normal = horizon.horizon_plane
    assert math.degrees(math.acos(min(1.0, normal @ (0.0, 0.0, 1.0)))) < 2.0
    ground = (torus.bounds[0, 2] - horizon.transform[2, 3]) / horizon.transform[2, 2]  # z = lowest, normalised
    assert abs(point[2] - ground) < 0.01
    drop = SplatGuidance(capture, style="sketch", **ground_settings("drop"))
    keep = SplatGuidance(capture, style="sketch", **ground_settings("keep"))
    assert drop.horizon_plane is None and keep.horizon_plane is None
    assert drop.gaussians.n == horizon.gaussians.n < keep.gaussians.n
    assert np.array_equal(drop.transform, horizon.transform)
    with pytest.raises(ValueError, match="ground must be one of drop, keep, horizon"):
        ground_settings("sky")
    with pytest.raises(ValueError, match="needs ground=True"):
        SplatGuidance(capture, style="sketch", ground=False, horizon=True)


def _horizon_pieces(svg: str) -> list[np.ndarray]:
    [d] = re.findall(r'<g id="horizon">\s*<path id="horizon-line" class="horizon"[^>]* d="([^"]+)"', svg)
    return [np.array(seg, dtype=np.float64).reshape(2, 2)
            for seg in re.findall(r"M([-\d.]+) ([-\d.]+)L([-\d.]+) ([-\d.]+)", d)]


def test_the_result_carries_the_plane_and_its_svg_draws_the_vanishing_line(horizon, tmp_path):
    config = GenerateConfig.from_dict(dict(n_paths=4, steps=2, batch=1, resolution=48, event_every=1000,
                                           preview_size=16, init_points=256, init="points", min_on_line=0.0,
                                           contour_layer=False))
    artifact = load_artifact(save_artifact(tmp_path / "a.npz", generate(config, horizon)))
    assert np.allclose(artifact.extra["horizon_plane"], horizon.horizon_plane)
    cam = orbit_camera(6.0, 30.0, 88.0, 0.55, 128, 128)  # looking at the object, 2 degrees down
    svg = view_svgs(artifact, horizon, config, [cam])[0]
    pieces = _horizon_pieces(svg)
    row = 0.5 * cam.height - cam.focal * math.tan(math.radians(2.0))
    ends = np.concatenate(pieces)
    assert len(pieces) == 2  # cut where the torus stands in front of it
    assert np.abs(ends[:, 1] - row).max() < 0.5
    assert sorted(ends[:, 0])[0] == 0.0 and sorted(ends[:, 0])[-1] == cam.width
    mask = horizon.buffers(cam).mask
    for x in np.linspace(ends[:, 0].min() + 1, ends[:, 0].max() - 1, 200):
        inside = any(p[:, 0].min() <= x <= p[:, 0].max() for p in pieces)
        assert inside != mask[int(row), int(x)] or abs(x - np.round(ends[:, 0])).min() < 1.5
    down = view_svgs(artifact, horizon, config, [orbit_camera(3.5, 30.0, 5.0, 0.55, 64, 64)])[0]
    assert 'id="horizon"' in down and 'class="horizon"' not in down  # its horizon is outside the frame
    del artifact.extra["horizon_plane"]  # an artifact of before: no plane, no horizon
    assert 'id="horizon"' not in view_svgs(artifact, horizon, config, [cam])[0]


def test_the_batch_takes_the_horizon_choice_from_its_flag_and_its_lists(capture, tmp_path):
    from batch import cli
    from batch.items import Settings, check_settings, parse_items
    from batch.worker import guidance_of
    from core.gaussians import save_ply

    splat = tmp_path / "torus.ply"
    save_ply(splat, capture)
    listing = tmp_path / "items.jsonl"
    listing.write_text(json.dumps({"item": str(splat), "ground": "horizon"}) + "\n")
    [item] = parse_items([str(listing)], Settings())
    guidance, _, _ = guidance_of(item)
    assert guidance.config.ground is True and guidance.config.horizon is True
    assert guidance.horizon_plane is not None
    _, args = cli.parse_args([str(splat), "--out", str(tmp_path), "--ground", "horizon"])
    assert parse_items([str(splat)], check_settings(Settings(ground=args.ground), str))[0].slug == item.slug
