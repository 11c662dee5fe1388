"""A training step's views in threads: the same loss and gradients as the whole batch on one
thread (the parts use the batch's divisors and are weighted by their share of the views),
for sketches with the contour layer and icons; a loss that cannot split runs whole."""
from __future__ import annotations

import pytest
import torch
import trimesh

from core.guidance.mesh import MeshGuidance
from core.training.config import GenerateConfig, ScheduleConfig
from core.training.step import step_gradients
from core.training.trainer import _Run
from core.vector.losses import CompositeLoss, StructureLoss, build_loss


def _run(style: str, loss=None) -> _Run:
    mesh = trimesh.creation.icosphere(3)
    mesh.vertices[:, 2] *= 0.6  # not a sphere: views differ
    config = GenerateConfig(style=style, n_paths=12, seed=4, schedule=ScheduleConfig(batch=4, resolution=64))
    guidance = MeshGuidance(mesh, style=style)
    return _Run(config, guidance, loss or build_loss("structure", style, seed=6), torch.device("cpu"))


def _step(run: _Run, threads: int):
    cameras = run.cfg.sampler(0).sample(4, 0, torch.Generator().manual_seed(9), 64, 64)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        total, parts = step_gradients(run, cameras, 0.3)
    finally:
        torch.set_num_threads(before)
    grads = [t.grad.clone() for g in run.optimizer.param_groups for t in g["params"] if t.grad is not None]
    return float(total.detach()), {k: float(v.detach()) for k, v in parts.items()}, grads


@pytest.mark.parametrize("style", ["sketch", "icon"])
def test_views_in_threads_give_the_whole_batchs_loss_and_gradients(style):
    run = _run(style)
    whole = _step(run, 1)
    split = _step(run, 2)
    assert split[0] == pytest.approx(whole[0], rel=1e-5)
    assert split[1].keys() == whole[1].keys()
    for k in whole[1]:
        assert split[1][k] == pytest.approx(whole[1][k], rel=1e-5, abs=1e-9)
    assert len(split[2]) == len(whole[2]) > 0
    for a, b in zip(split[2], whole[2]):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-7)
    assert any(float(g.abs().max()) > 0 for g in whole[2])
    # In parts with each part's own divisors the loss would differ: the batch's are used.
    part = StructureLoss(colour=style == "icon")
    target = torch.rand(4, 3, 32, 32)
    render = torch.rand(4, 3, 32, 32)
    own = [part(render[i:i + 2], target[i:i + 2])["multiscale"] for i in (0, 2)]
    shared = [part(render[i:i + 2], target[i:i + 2], normalisers=part.normalisers(target))["multiscale"]
              for i in (0, 2)]
    assert float(sum(shared) / 2) == pytest.approx(float(part(render, target)["multiscale"]), rel=1e-6)
    assert float(sum(own) / 2) != pytest.approx(float(part(render, target)["multiscale"]), rel=1e-6)


def test_a_loss_that_cannot_split_scores_the_whole_batch():
    class Whole(CompositeLoss):
        splits = False
        calls = 0

        def forward(self, render, target, progress=0.0, normalisers=None):
            assert normalisers is None
            Whole.calls += 1
            return super().forward(render, target, progress)

    run = _run("sketch", Whole([StructureLoss()]))
    _step(run, 2)
    assert Whole.calls == 1
