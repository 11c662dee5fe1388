"""Files written before GenerateConfig was grouped by concern still load: the fixtures are an
artifact and a checkpoint that commit 66e8000 (one flat dataclass) wrote for a 2-step sketch
of a box (``GenerateConfig(n_paths=4, steps=2, batch=1, resolution=32, seed=3, ...)``)."""
import dataclasses
from pathlib import Path

import torch
import trimesh

from core.guidance import MeshGuidance
from core.training.artifact import load_artifact
from core.training.config import GenerateConfig, ProgressConfig, ScheduleConfig, SketchConfig, StartConfig
from core.training.trainer import generate

FIXTURES = Path(__file__).with_name("fixtures")
OLD_ARTIFACT = FIXTURES / "flat_config_66e8000.npz"
OLD_CHECKPOINT = FIXTURES / "flat_config_66e8000.ckpt"
# What the old run was made with, in the grouped form.
EXPECTED = GenerateConfig(
    n_paths=4, seed=3,
    schedule=ScheduleConfig(steps=2, batch=1, resolution=32, camera={"radius_start": (4.0, 4.5)}),
    start=StartConfig(init="points"),
    sketch=SketchConfig(contour_layer=False, min_on_line=0.5),
    progress=ProgressConfig(event_every=1000, checkpoint_every=2,
                            checkpoint_path="tests/core/fixtures/flat_config_66e8000.ckpt"))


def test_an_old_artifact_reads_to_the_same_config_and_writes_the_same_names():
    saved = load_artifact(OLD_ARTIFACT).config
    assert "schedule" not in saved and saved["steps"] == 2  # written flat, before the grouping
    config = GenerateConfig.from_dict(saved)
    assert config == EXPECTED
    # The saved form keeps the flat names: what it writes now is what it read.
    assert config.to_dict() == GenerateConfig.from_dict(config.to_dict()).to_dict()
    # In the old order too (the same bytes), then what came since at its default.
    assert list(config.to_dict())[:len(saved)] == list(saved)
    assert config.to_dict() == {**saved, "camera": {"radius_start": (4.0, 4.5)}, "stop_early": True}


def test_an_old_checkpoint_resumes_to_the_old_result():
    old = load_artifact(OLD_ARTIFACT)
    # Its run is complete (step 2 of 2): the resumed run hands out the same strokes at once.
    config = dataclasses.replace(EXPECTED, progress=ProgressConfig(event_every=1000))
    resumed = generate(config, MeshGuidance(trimesh.creation.box()), resume=OLD_CHECKPOINT)
    assert resumed.step == old.step == 2
    assert torch.equal(resumed.art.points, old.art.points)
    assert resumed.history == old.history
