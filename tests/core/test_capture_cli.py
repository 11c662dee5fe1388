"""Captures from the command line: ``scripts/demo.py --splat FILE --crop ... --ground`` and the
batch's ``--detail``, ``--crop`` and ``--ground`` (flags and .jsonl keys), which reach the
splat guidance; bad boxes are refused with a message before any work."""
from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from core.gaussians import save_ply
from core.gaussians.capture import crop_box
from core.gaussians.synthetic_capture import capture_like
from batch import cli
from batch.items import ItemError, Settings, check_settings, flags_of, parse_items
from batch.worker import guidance_of
from test_inputs import demo


@pytest.fixture(scope="module")
def splat_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("capture") / "torus.ply"
    save_ply(path, capture_like(trimesh.creation.torus(major_radius=1.0, minor_radius=0.35), n=3000, bumps=0,
                                floaters=40))
    return path


@pytest.mark.parametrize("args, message", [
    (["--crop", "0", "0", "0", "1", "1", "1"], r"--crop cuts a splat"),
    (["--splat", "SPLAT", "--crop", "5", "5", "5", "6", "6", "6"], r"the crop box holds none of the splat's"),
    (["--splat", "SPLAT", "--crop", "0", "0", "0", "1", "-1", "1"], r"a crop box needs corners lo < hi"),
])
def test_the_demo_refuses_a_crop_it_cannot_use(tmp_path, splat_file, args, message):
    proc = demo(*[str(splat_file) if a == "SPLAT" else a for a in args], tmp_path=tmp_path)
    assert proc.returncode == 2 and message in proc.stderr.replace("\\", ""), proc.stderr
    assert "Traceback" not in proc.stderr and not (tmp_path / "out").exists()


def test_batch_capture_settings_reach_the_guidance_and_give_the_same_item_again(tmp_path, splat_file):
    listing = tmp_path / "items.jsonl"
    box = [-1.5, -1.5, -1.0, 1.5, 1.5, 1.0]
    listing.write_text(json.dumps({"item": str(splat_file), "detail": 0.05, "crop": box, "ground": "keep"}) + "\n")
    [item] = parse_items([str(listing)], Settings())
    guidance, mesh, config = guidance_of(item)
    assert mesh is None and config.sketch.detail == guidance.detail == 0.05
    assert np.allclose(guidance.config.crop, crop_box(box[:3], box[3:])) and guidance.config.ground is False
    # The command line that names the same item gives the same slug (resume finds it).
    _, args = cli.parse_args([str(splat_file), "--out", str(tmp_path), *flags_of(item.settings)])
    again = check_settings(Settings(detail=args.detail, crop=tuple(args.crop), ground=args.ground), str)
    assert parse_items([str(splat_file)], again)[0].slug == item.slug


def test_batch_refuses_a_flat_crop_a_bad_detail_and_a_crop_of_a_mesh(tmp_path):
    with pytest.raises(ItemError, match=r"--crop: a crop box needs corners lo < hi"):
        check_settings(Settings(crop=(0, 0, 0, 1, 1, 0)), lambda name: f"--{name}")
    with pytest.raises(ItemError, match=r"--detail: detail must be"):
        check_settings(Settings(detail=0.7), lambda name: f"--{name}")
    mesh = tmp_path / "box.obj"
    trimesh.creation.box().export(mesh)
    [item] = parse_items([str(mesh)], check_settings(Settings(crop=(0, 0, 0, 1, 1, 1)), str))
    with pytest.raises(ValueError, match="--crop cuts a splat"):
        guidance_of(item)
