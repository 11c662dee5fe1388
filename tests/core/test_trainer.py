"""The training loop end to end on small meshes: convergence on a cube's edges, events,
cancel, determinism, checkpoint/resume and the NaN guard."""
import dataclasses
import json
import math
import threading

import numpy as np
import pytest
import torch
import trimesh

from core.camera import orbit_camera
from core.guidance.mesh import MeshGuidance
from core.training.artifact import Artifact, load_artifact, save_artifact
from core.training.config import ProgressConfig, ScheduleConfig, SketchConfig, StartConfig
from core.training.trainer import Event, GenerateConfig, TrainingDiverged, generate
from core.vector.paths import VectorArt
from core.weights import WeightsMissing

torch.set_num_threads(2)


def tiny(**kw) -> GenerateConfig:
    # min_on_line=0: these runs are too short for any stroke to have found its line, and
    # the pruning of a finished sketch has its own test.
    base = dict(n_paths=6, steps=6, batch=2, resolution=48, event_every=1000, preview_size=16,
                init_points=512, init="points", min_on_line=0.0)
    return GenerateConfig.from_dict({**base, **kw})


@pytest.fixture(scope="module")
def cube():
    return MeshGuidance(trimesh.creation.box(), style="sketch")


class Wrapped:
    """A guidance that forwards to another and lets a test alter its targets."""

    def __init__(self, inner, alter=None, gaussians=None):
        self.inner, self.alter, self._gaussians, self.calls = inner, alter, gaussians, 0
        self.style, self.transform = inner.style, inner.transform

    def targets(self, cameras, progress):
        out = self.inner.targets(cameras, progress)
        self.calls += 1
        return self.alter(self.calls, out) if self.alter else out

    def layer_targets(self, cameras, progress):
        out, ink = self.inner.layer_targets(cameras, progress)
        self.calls += 1
        return (self.alter(self.calls, out) if self.alter else out), ink

    def depth(self, camera):
        return self.inner.depth(camera)

    def initial_points(self, n, generator):
        return self.inner.initial_points(n, generator)

    @property
    def gaussians(self):
        return self._gaussians

    def state_dict(self):
        return {}

    def load_state_dict(self, state):
        pass


# -- the cube: strokes converge onto its 12 edges -----------------------------------------

def cube_edges(mesh) -> np.ndarray:
    """(12, 2, 3) end points of the edges between faces meeting at an angle (not diagonals)."""
    sharp = mesh.face_adjacency_angles > 0.5
    return mesh.vertices[mesh.face_adjacency_edges[sharp]]


def distance_to_segments(points, a, b) -> np.ndarray:
    """(P, E) distance of each point to each segment a-b (closed form)."""
    ab = b - a
    t = np.clip(((points[:, None] - a[None]) * ab[None]).sum(-1) / (ab * ab).sum(-1)[None], 0.0, 1.0)
    return np.linalg.norm(points[:, None] - (a[None] + t[..., None] * ab[None]), axis=-1)


def edge_scores(art: VectorArt, mesh):
    """Per edge the covered fraction of its length (a stroke within 3% of the bbox diagonal),
    and the fraction of stroke samples farther than 5% from every edge."""
    edges = cube_edges(mesh)
    diag = float(np.linalg.norm(mesh.bounds[1] - mesh.bounds[0]))
    samples = art.sample_arclength(64).detach().double().numpy().reshape(-1, 3)
    stray = float((distance_to_segments(samples, edges[:, 0], edges[:, 1]).min(1) > 0.05 * diag).mean())
    covered = []
    for a, b in edges:
        along = a + np.linspace(0.0, 1.0, 200)[:, None] * (b - a)
        nearest = np.linalg.norm(along[:, None] - samples[None], axis=-1).min(1)
        covered.append(float((nearest < 0.03 * diag).mean()))
    return np.array(covered), stray


@pytest.mark.slow
def test_cube_strokes_converge_onto_the_edges(cube):
    assert len(cube_edges(cube.mesh)) == 12
    # Views from below too (polar 30..150): the bottom edges need them. No zoom-in schedule
    # in so short a run.
    # The paper's mode: strokes alone draw every edge (no contour layer draws the outline).
    cfg = GenerateConfig(n_paths=20, seed=0,
                         schedule=ScheduleConfig(steps=200, batch=2, resolution=128, camera_every=10**6,
                                                 camera={"polar_range": (30.0, 150.0)}, lr_points=0.01),
                         progress=ProgressConfig(event_every=1000), start=StartConfig(init_length=0.3),
                         sketch=SketchConfig(contour_layer=False))  # a short run: the faster rate
    result = generate(cfg, cube)
    covered, stray = edge_scores(result.art, cube.mesh)
    init_covered, init_stray = edge_scores(VectorArt(torch.as_tensor(result.extra["initial_points"])), cube.mesh)
    print(f"cube: per-edge coverage {np.round(covered, 2)}, stray {stray:.3f} "
          f"(init: coverage min {init_covered.min():.2f}, stray {init_stray:.3f})")
    assert covered.min() >= 0.8, covered
    assert stray <= 0.10, stray
    # The surface penalty keeps the strokes on the visible side of the faces: few samples
    # sink more than 0.5% of the size inside the box (where ray casting hides them).
    lo, hi = cube.mesh.bounds
    pts = result.art.sample(32).detach().double().numpy().reshape(-1, 3)
    sunk = np.minimum(pts - lo, hi - pts).min(1) > 0.005 * np.linalg.norm(hi - lo)
    print(f"cube: sunk share {sunk.mean():.3f}")
    assert sunk.mean() <= 0.03  # 0.053 without it (surface_weight=0)


def test_with_the_contour_layer_strokes_leave_the_silhouettes_to_it():
    """A sphere has no line but its silhouette. With the contour layer drawing it, the loss
    sees the silhouettes composited over the strokes, strokes have nothing left to draw and
    the finished sketch keeps only the one best; without the layer they draw the outline."""
    sphere = MeshGuidance(trimesh.creation.icosphere(subdivisions=3))
    ink = sphere.contour_ink([orbit_camera(3.5, 0.0, 90.0, 0.55, 64, 64)], 1.0)
    lines = sphere.lines(orbit_camera(3.5, 0.0, 90.0, 0.55, 64, 64))
    assert ink.shape == (1, 1, 64, 64) and float(ink[0, 0][torch.from_numpy(lines)].min()) > 0.5
    assert not sphere.lines(orbit_camera(3.5, 0.0, 90.0, 0.55, 64, 64), silhouettes=False).any()
    base = dict(n_paths=8, steps=40, batch=2, resolution=64, init_length=0.3, event_every=1000)
    layered = generate(GenerateConfig.from_dict(base), sphere)
    alone = generate(GenerateConfig.from_dict({**base, "contour_layer": False}), sphere)
    assert layered.art.n_paths == 1 and alone.art.n_paths >= 4


def test_line_init_lays_strokes_on_the_target_lines(cube):
    from core.training.initial import initial_art
    from core.training.stroke_lines import line_points

    edges = cube_edges(cube.mesh)
    diag = float(np.linalg.norm(cube.mesh.bounds[1] - cube.mesh.bounds[0]))
    cloud = line_points(cube, 96)
    off = distance_to_segments(cloud, edges[:, 0], edges[:, 1]).min(1) / diag
    surface = cube.initial_points(len(cloud), torch.Generator().manual_seed(0))
    surface_off = distance_to_segments(surface, edges[:, 0], edges[:, 1]).min(1) / diag
    # within 4% of the diagonal (3 px at 96 px): most line points, few surface samples
    assert len(cloud) > 500 and float((off < 0.04).mean()) >= 0.85
    assert float((surface_off < 0.04).mean()) < 0.4
    # The paper's mode: no contour layer weeds out creases that are mostly outline.
    cfg = GenerateConfig(n_paths=16, schedule=ScheduleConfig(resolution=96),
                         start=StartConfig(init="lines", init_length=0.2),
                         sketch=SketchConfig(contour_layer=False))
    art = initial_art(cfg, cube)
    again = initial_art(cfg, cube)
    assert torch.equal(art.points, again.points) and art.points.shape == (16, 4, 3)
    # Half start on the cube's creases (its 12 edges, exactly), the rest straight along the
    # line cloud where it has no stroke yet.
    from core.training.initial import CREASE_SHARE

    on_creases = int(CREASE_SHARE[False] * 16)
    samples = art.sample(16).double().numpy()
    off_edges = distance_to_segments(samples[:on_creases].reshape(-1, 3), edges[:, 0], edges[:, 1]).min(1)
    assert off_edges.max() < 1e-5
    lengths = (art.points[on_creases:, -1] - art.points[on_creases:, 0]).norm(dim=-1)
    torch.testing.assert_close(lengths, torch.full((16 - on_creases,), 0.2), atol=1e-5, rtol=0)
    _, stray = edge_scores(art, cube.mesh)
    points = initial_art(dataclasses.replace(cfg, start=dataclasses.replace(cfg.start, init="points")), cube)
    assert stray < edge_scores(points, cube.mesh)[1]
    with pytest.raises(ValueError, match="init"):
        GenerateConfig(start=StartConfig(init="sphere"))


def test_strokes_of_several_cubics_start_on_the_creases_and_straight_along_the_lines(cube):
    """``segments=3``: crease strokes of three cubics lie on the cube's edges (each edge is
    one stroke: up to 3 x 3 x init_length may be); the others are straight, of
    ``init_length``, with their 10 control points evenly along the line."""
    from core.training.initial import CREASE_SHARE, initial_art, strokes_along_lines

    edges = cube_edges(cube.mesh)
    cfg = GenerateConfig(n_paths=16, schedule=ScheduleConfig(resolution=96),
                         start=StartConfig(init="lines", init_length=0.2),
                         sketch=SketchConfig(segments=3, contour_layer=False))
    art = initial_art(cfg, cube)
    assert art.points.shape == (16, 10, 3) and art.n_segments == 3
    on_creases = int(CREASE_SHARE[False] * 16)
    samples = art.sample(31).double().numpy()
    assert distance_to_segments(samples[:on_creases].reshape(-1, 3), edges[:, 0], edges[:, 1]).min(1).max() < 1e-5
    spans = np.linalg.norm(np.diff(art.points[:on_creases, ::3].double().numpy(), axis=1), axis=-1)
    edge = np.linalg.norm(edges[0, 1] - edges[0, 0])  # 2 / sqrt(3) in the normalised space
    assert np.allclose(spans, edge / 3, atol=1e-5)  # each edge whole, in three equal cubics
    rest = art.points[on_creases:].double()
    steps = rest[:, 1:] - rest[:, :-1]
    torch.testing.assert_close(steps, steps[:, :1].expand_as(steps), atol=1e-6, rtol=0)
    torch.testing.assert_close(steps.norm(dim=-1).sum(1), torch.full((16 - on_creases,), 0.2, dtype=torch.float64),
                               atol=1e-5, rtol=0)
    line = np.stack([np.linspace(-1, 1, 200), np.zeros(200), np.zeros(200)], 1)
    along = strokes_along_lines(line, 4, 0.3, torch.Generator().manual_seed(0), 1.0, segments=2)
    assert along.points.shape == (4, 7, 3) and along.points[..., 1:].abs().max() < 1e-6  # on the x axis


def test_a_sketch_of_three_cubic_strokes_trains_saves_and_reloads(cube, tmp_path):
    events = []
    result = generate(tiny(segments=3, steps=4, event_every=2, init="lines", init_length=0.3), cube,
                      on_event=events.append)
    assert result.art.points.shape == (6, 10, 3) and torch.isfinite(result.art.points).all()
    assert [e.art["points"].shape for e in events] == [(6, 10, 3)] * 2
    assert all(np.isfinite(h["total"]) for h in result.history)
    moved = result.art.points - torch.as_tensor(result.extra["initial_points"])
    assert moved.abs().max() > 0  # the optimiser moved the points of every cubic's shape
    back = load_artifact(save_artifact(tmp_path / "three.npz", result))
    assert torch.equal(back.art.points, result.art.points) and back.art.n_segments == 3
    assert GenerateConfig.from_dict(back.config).sketch.segments == 3


def test_a_checkpoint_resumes_only_a_run_of_its_segments(cube, tmp_path):
    path = tmp_path / "two.pt"
    generate(tiny(segments=2, checkpoint_every=6, checkpoint_path=str(path)), cube)
    with pytest.raises(ValueError, match=r"points have shape \(6, 7, 3\)"):
        generate(tiny(), cube, resume=path)
    assert generate(tiny(segments=2), cube, resume=path).art.points.shape == (6, 7, 3)


# -- config -----------------------------------------------------------------------------

@pytest.mark.parametrize("bad, message", [
    (dict(n_paths=0), "n_paths"), (dict(steps=0), "steps"), (dict(resolution=8), "resolution"),
    (dict(style="oil"), "style"), (dict(loss="l2"), "loss"), (dict(device="tpu"), "device"),
    (dict(lr_points=-1.0), "lr_points"), (dict(camera={"zoom": 2}), "unknown camera"),
    (dict(checkpoint_every=5), "checkpoint_path"), (dict(batch=1.5), "batch"),
    (dict(surface_weight=-1.0), "surface_weight"), (dict(surface_weight=math.inf), "surface_weight"),
    # issue 14 items 1-4: zero / too large sizes, seeds torch cannot take
    (dict(n_paths=-3), "n_paths"), (dict(resolution=10000), r"resolution .*\[16, 1024\]"),
    (dict(preview_size=4096), r"preview_size .*\[16, 512\]"), (dict(batch=1000), r"batch .*\[1, 16\]"),
    (dict(seed=2 ** 70), "seed"), (dict(seed=1.5), "seed"), (dict(seed=-1), "seed"),
    (dict(style=["sketch"]), "style"),
    (dict(camera={"every": 0}), "camera every"), (dict(camera={"radius_start": 5.0}), "camera radius_start"),
    (dict(camera=[1, 2]), "camera must be a dict"), (dict(stroke_width=0.0), "sketch's stroke width"),
    (dict(lr_points=float("nan")), "lr_points"), (dict(respawn="yes"), "respawn"),
    (dict(segments=0), r"segments .*\[1, 8\]"), (dict(segments=9), "segments"), (dict(segments=2.0), "segments"),
])
def test_config_rejects_bad_values(bad, message):
    with pytest.raises(ValueError, match=message):
        GenerateConfig.from_dict(bad)


def test_config_round_trips_through_json():
    cfg = GenerateConfig(style="icon", n_paths=12,
                         schedule=ScheduleConfig(camera={"radius_start": (4.0, 4.5)}, camera_every=7))
    back = GenerateConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert back == cfg
    assert back.sampler().every == 7 and back.sampler().radius_start == (4.0, 4.5)
    assert GenerateConfig(schedule=ScheduleConfig(steps=2000)).sampler().every == 500  # the authors' 500 of 2000
    with pytest.raises(ValueError, match="unknown GenerateConfig"):
        GenerateConfig.from_dict({"n_path": 3})
    # Artifacts written before the guidance kind was dropped from the config still load.
    assert GenerateConfig.from_dict({**cfg.to_dict(), "guidance": "splat"}) == cfg


def test_config_from_a_non_dict_is_a_value_error():
    with pytest.raises(ValueError, match="must be a dict"):
        GenerateConfig.from_dict(["steps", 3])


def test_a_fill_only_icon_config_is_accepted():
    """Issue 14 item 14: a fill has no stroke, so an icon may have stroke width 0."""
    assert GenerateConfig(style="icon", stroke_width=0.0).stroke_px() == 0.0


def test_style_mismatch_and_missing_weights_fail_before_training(cube, monkeypatch, tmp_path):
    with pytest.raises(ValueError, match="style"):
        generate(tiny(style="icon"), cube)
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path))
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    monkeypatch.setenv("DREAM3DVG_WEIGHTS", str(tmp_path))
    with pytest.raises(WeightsMissing):
        generate(tiny(loss="clip"), cube)


# -- events, cancel, artifact --------------------------------------------------------------

def test_events_and_artifact(cube, tmp_path):
    events, steps = [], []
    result = generate(tiny(steps=7, event_every=3), cube, on_event=events.append,
                      on_step=lambda *heard: steps.append(heard))
    assert [e.step for e in events] == [3, 6, 7]
    # Every step is heard, with the ETA and phase its event (if any) has.
    assert [s[:2] for s in steps] == [(k, 7) for k in range(1, 8)]
    assert [s[2:] for s in steps if s[0] in (3, 6, 7)] == [(e.eta_s, e.phase) for e in events]
    for e in events:
        assert isinstance(e, Event) and e.total == 7
        assert e.preview.shape == (16, 16, 3) and e.preview.dtype == np.uint8
        assert e.art["points"].shape == (6, 4, 3) and np.isfinite(e.losses["total"])
        assert e.elapsed_s > 0 and e.eta_s >= 0 and e.gaussians is None
    assert events[-1].eta_s == 0
    assert isinstance(result, Artifact) and result.step == 7 and not result.extra["cancelled"]
    assert len(result.history) == 7 and result.field["config"]["seed"] == 0
    assert np.allclose(result.transform, cube.transform)
    np.testing.assert_array_equal(events[-1].art["points"], result.art.points.numpy())
    path = save_artifact(tmp_path / "run.npz", result)
    back = load_artifact(path)
    assert torch.equal(back.art.points, result.art.points) and back.config == result.config


def test_cancel_returns_the_last_good_state(cube):
    stop = threading.Event()

    def on_event(e):
        if e.step == 3:
            stop.set()
    result = generate(tiny(steps=10, event_every=1), cube, on_event=on_event, cancel=stop)
    assert result.extra["cancelled"] and result.step == 3 and len(result.history) == 3
    assert isinstance(result.art, VectorArt) and result.art.n_paths == 6
    assert torch.isfinite(result.art.points).all()
    # a callable works too, and cancelling before the first step gives the initial paths
    # (as handed out: lifted off the surface, unless that is off)
    first = generate(tiny(surface_lift=0.0), cube, cancel=lambda: True)
    assert first.step == 0 and first.extra["cancelled"]
    np.testing.assert_array_equal(first.art.points.numpy(), first.extra["initial_points"])


def test_handed_out_strokes_are_lifted_off_the_surface():
    """Events and the artifact carry the same lifted strokes: every sample that lay within
    the band of the sphere now lies at least about the lift above it (radius, closed form)."""
    from core.vector.surface_lift import LIFT

    sphere = MeshGuidance(trimesh.creation.icosphere(subdivisions=4))
    events = []
    # The paper's mode: strokes laid on the sphere's silhouettes.
    config = tiny(steps=3, event_every=3, init="lines", init_length=0.3, contour_layer=False)
    lifted = generate(config, sphere, on_event=events.append)
    flat = generate(tiny(steps=3, init="lines", init_length=0.3, surface_lift=0.0, contour_layer=False), sphere)
    np.testing.assert_array_equal(events[-1].art["points"], lifted.art.points.numpy())
    radius = lambda art: np.linalg.norm(art.sample(64).double().numpy(), axis=-1)
    before, after = radius(flat.art), radius(lifted.art)
    near = np.abs(before - 1.0) < 0.05
    assert near.mean() > 0.5 and (before[near] < 1.0).any()   # strokes along chords, a bit inside
    # An icosphere's faces lie up to 0.3% inside the unit sphere: the lift is from the faces.
    assert after[near].min() > 1.0 + LIFT - 0.004
    assert np.abs(after - before).max() < 0.05   # lifted, not moved elsewhere


def test_strokes_of_a_splat_are_lifted_off_its_gaussians():
    """A splat-guided sketch is lifted off the splat's surface (its Gaussians' centres with
    normals oriented by the views that see them): on a splat of the unit sphere, samples
    that lay near the sphere end about the lift outside it (radius, closed form)."""
    from core.gaussians import from_mesh
    from core.guidance.splat import SplatGuidance
    from core.vector.surface_lift import LIFT

    ball = trimesh.creation.icosphere(subdivisions=4)
    splat = SplatGuidance(from_mesh(ball, n=4000, generator=torch.Generator().manual_seed(0)))
    config = dict(steps=2, init="points", contour_layer=False)  # short strokes across the surface
    lifted = generate(tiny(**config), splat)
    flat = generate(tiny(surface_lift=0.0, **config), splat)
    radius = lambda art: np.linalg.norm(art.sample(64).double().numpy(), axis=-1)
    before, after = radius(flat.art), radius(lifted.art)
    near = np.abs(before - 1.0) < 0.03  # the Gaussians' centres lie within 0.002 of radius 1
    assert near.mean() > 0.5 and (before[near] < 1.0).any()
    assert after[near].min() > 1.0 + 0.8 * LIFT
    assert np.abs(after - before).max() < 0.05


def test_gaussians_of_the_guidance_are_reported(cube):
    from core.gaussians import from_mesh

    g = from_mesh(cube.mesh, n=64, generator=torch.Generator().manual_seed(0))
    events = []
    result = generate(tiny(steps=2, event_every=1), Wrapped(cube, gaussians=g), on_event=events.append)
    for d in [result.gaussians, events[-1].gaussians]:
        assert d is not None
        np.testing.assert_allclose(np.asarray(d["means"]), g.means.detach().numpy())


def test_icons_optimise_fills_within_range():
    guidance = MeshGuidance(trimesh.creation.icosphere(subdivisions=2), style="icon")
    result = generate(tiny(style="icon", n_paths=4, steps=4, lr_colors=0.05), guidance)
    colors = result.art.colors
    assert result.art.points.shape == (4, 12, 3)
    assert bool(((colors >= 0) & (colors <= 1)).all())
    assert not np.allclose(colors.numpy(), generate(tiny(style="icon", n_paths=4, steps=1), guidance,
                                                    cancel=lambda: True).art.colors.numpy())


# -- determinism and resume ------------------------------------------------------------------

def test_same_seed_same_result(cube):
    a = generate(tiny(seed=3), cube)
    b = generate(tiny(seed=3), cube)
    c = generate(tiny(seed=4), cube)
    assert torch.equal(a.art.points, b.art.points)
    assert [h["total"] for h in a.history] == [h["total"] for h in b.history]
    assert not torch.allclose(a.art.points, c.art.points)
    assert torch.equal(torch.get_rng_state(), torch.get_rng_state())  # (caller's RNG untouched below)
    state = torch.get_rng_state()
    generate(tiny(steps=1), cube)
    assert torch.equal(state, torch.get_rng_state())


def test_resumed_checkpoint_matches_an_uninterrupted_run(cube, tmp_path):
    ckpt = tmp_path / "ckpt.pt"
    cfg = tiny(steps=8, checkpoint_every=4, checkpoint_path=str(ckpt), event_every=1)
    stop = threading.Event()
    half = generate(cfg, cube, on_event=lambda e: stop.set() if e.step == 4 else None, cancel=stop)
    assert half.step == 4 and ckpt.exists()
    resumed = generate(cfg, cube, resume=ckpt)
    straight = generate(tiny(steps=8), cube)
    assert resumed.step == straight.step == 8
    torch.testing.assert_close(resumed.art.points, straight.art.points, atol=1e-6, rtol=0)
    assert [h["total"] for h in resumed.history] == pytest.approx([h["total"] for h in straight.history],
                                                                 abs=1e-6)
    with pytest.raises(ValueError, match="n_paths"):
        generate(tiny(steps=8, n_paths=5), cube, resume=ckpt)
    with pytest.raises(FileNotFoundError):
        generate(cfg, cube, resume=tmp_path / "none.pt")


# -- NaN guard -----------------------------------------------------------------------------------

def test_nan_guard_restores_and_lowers_the_learning_rate(cube):
    def nan_once(call, targets):
        return torch.full_like(targets, float("nan")) if call == 3 else targets
    clean = generate(tiny(steps=6), cube)
    result = generate(tiny(steps=6), Wrapped(cube, nan_once))
    assert result.extra["recoveries"] == 1 and result.extra["lr_scale"] == 0.5
    assert torch.isfinite(result.art.points).all() and result.step == 6
    assert result.history[2]["total"] is None and all(h["total"] is not None for h in result.history[3:])
    # the first two steps are the clean run's; after the restore the run goes on at half rate
    torch.testing.assert_close(torch.tensor([h["total"] for h in result.history[:2]]),
                               torch.tensor([h["total"] for h in clean.history[:2]]))


def test_nan_guard_gives_up_with_a_clear_error(cube):
    def always(call, targets):
        targets = targets.clone()
        targets[:, :, 0, 0] = float("inf")
        return targets
    with pytest.raises(TrainingDiverged, match="non-finite"):
        generate(tiny(steps=10, max_recoveries=2), Wrapped(cube, always))


def test_nan_guard_catches_non_finite_opacities(cube):
    """Issue 14 item 5: a learning rate that throws the points far away makes the field's
    opacities non-finite; the guard restores and finally raises TrainingDiverged."""
    with pytest.raises(TrainingDiverged, match="non-finite"):
        generate(tiny(lr_points=1e30), cube)


# -- checkpoints a user may have been sent (issue 14 items 7, 8, 12) -----------------------------

@pytest.fixture(scope="module")
def checkpoint(cube, tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "good.pt"
    generate(tiny(checkpoint_every=6, checkpoint_path=str(path)), cube)
    return torch.load(path, weights_only=True)


@pytest.mark.parametrize("change, message", [
    (lambda s: s.pop("points"), "no valid 'points'"),
    (lambda s: s.update(points=torch.zeros(6, 7, 3)), r"points have shape \(6, 7, 3\)"),
    (lambda s: s.update(points=torch.full((6, 4, 3), float("nan"))), "NaN"),
    (lambda s: s.update(step=1_000_000), r"step must be an integer in \[0, 6\]"),
    (lambda s: s.update(lr_scale=float("inf")), "lr_scale"),
    (lambda s: s.update(torch_rng=torch.zeros(3)), "does not fit this run"),
    (lambda s: s.update(field={"bogus": torch.zeros(1)}), "does not fit this run"),
    (lambda s: s.update(version=7), "not a dream3dvg checkpoint"),
])
def test_a_damaged_checkpoint_is_refused_with_its_problem(cube, checkpoint, tmp_path, change, message):
    state = dict(checkpoint)
    change(state)
    torch.save(state, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match=message):
        generate(tiny(), cube, resume=tmp_path / "bad.pt")


class RunsCode:
    """A pickled object that runs a command when unpickled (how a crafted checkpoint attacks)."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        import os
        return os.system, (f"touch {self.marker}",)


def test_a_crafted_checkpoint_is_refused_without_running_code(cube, checkpoint, tmp_path):
    marker = tmp_path / "ran"
    torch.save(dict(checkpoint, history=[RunsCode(marker)]), tmp_path / "evil.pt")
    with pytest.raises(ValueError, match="refused: it asks for the Python object .*system"):
        generate(tiny(), cube, resume=tmp_path / "evil.pt")
    assert not marker.exists()


def test_an_unwritable_checkpoint_path_fails_before_training(cube, tmp_path):
    calls = []
    guidance = Wrapped(cube, alter=lambda call, targets: calls.append(call) or targets)
    with pytest.raises(ValueError, match="cannot write the checkpoint /proc/nowhere/c.pt"):
        generate(tiny(checkpoint_every=2, checkpoint_path="/proc/nowhere/c.pt"), guidance)
    with pytest.raises(ValueError, match="is a folder"):
        generate(tiny(checkpoint_every=2, checkpoint_path=str(tmp_path)), guidance)
    assert calls == []


def test_finished_strokes_go_through_the_guidances_on_object_hook():
    """A guidance that knows where its object is (``strokes_on_object``, a splat's) drops the
    finished strokes that cross empty space; the paper's mode keeps them all."""
    class KeepFirst(MeshGuidance):
        def strokes_on_object(self, art):
            return art.subset(torch.tensor([0]))

    box = KeepFirst(trimesh.creation.box(), style="sketch")
    kept = generate(tiny(steps=2, min_on_line=0.0), box)
    assert kept.art.n_paths == 1
    paper = generate(tiny(steps=2, min_on_line=0.0, contour_layer=False), box)
    assert paper.art.n_paths == tiny().n_paths


def test_strokes_on_feature_lines_move_at_their_rate(cube, monkeypatch):
    """Strokes laid on the cube's creases move at ``FEATURE_RATE`` of the others' steps: at
    rate 0 they come out exactly where they were laid (on the edges), while the strokes
    laid on the line cloud move."""
    import core.training.initial as initial
    import core.training.trainer as trainer

    monkeypatch.setattr(trainer, "FEATURE_RATE", 0.0)
    cfg = GenerateConfig(n_paths=16, schedule=ScheduleConfig(steps=8, batch=2, resolution=64, stop_early=False),
                         start=StartConfig(init="lines", init_length=0.2, respawn=False),
                         sketch=SketchConfig(contour_layer=False, min_on_line=0.0, surface_lift=0.0),
                         progress=ProgressConfig(event_every=1000))
    start = initial.initial_art(cfg, cube).points
    end = generate(cfg, cube).art.points
    on_creases = int(initial.CREASE_SHARE[False] * 16)
    assert torch.equal(end[:on_creases], start[:on_creases])
    assert (end[on_creases:] - start[on_creases:]).norm(dim=-1).amax(1).min() > 0


def test_training_stops_once_the_loss_settles_on_the_trajectory_of_the_full_run(tmp_path):
    """The stopping rule, checked on the run's own history (targets at their finest from
    the start, so the loss can settle): at the step it stopped, the mean loss of the last
    window (a tenth of the steps) is within ``STOP_CHANGE`` of the window before's; without
    the rule the same run goes on past that step along the same trajectory."""
    import core.training.trainer as trainer
    from core.guidance.targets import CoarseToFine

    guidance = MeshGuidance(trimesh.creation.box(), style="sketch",
                            schedule=CoarseToFine(fine_at=0.0, crease_start=0.0, crease_full=0.0))
    cfg = GenerateConfig(n_paths=8, schedule=ScheduleConfig(steps=300, batch=1, resolution=32),
                         start=StartConfig(init="lines"),
                         sketch=SketchConfig(contour_layer=False, min_on_line=0.0),
                         progress=ProgressConfig(event_every=1000))
    events = []
    stopped = generate(cfg, guidance, on_event=events.append)
    window = cfg.schedule.steps // 10
    assert stopped.extra["stopped_early"] and stopped.step < cfg.schedule.steps and stopped.step % window == 0
    calls = []
    going = generate(dataclasses.replace(cfg, schedule=dataclasses.replace(cfg.schedule, stop_early=False)), guidance,
                     cancel=lambda: calls.append(1) or len(calls) > stopped.step + 1)
    assert going.step == stopped.step + 1 and not going.extra["stopped_early"]
    totals = np.array([h["total"] for h in going.history])
    last, before = (totals[stopped.step - k * window:stopped.step - (k - 1) * window].mean() for k in (1, 2))
    assert abs(last - before) <= trainer.STOP_CHANGE * before
    assert [h["total"] for h in stopped.history] == list(totals[:stopped.step])
    assert events[-1].phase == "done" and events[-1].step == stopped.step and events[-1].total == cfg.schedule.steps
    save_artifact(tmp_path / "stopped.npz", stopped)  # what it records stays JSON
    assert load_artifact(tmp_path / "stopped.npz").extra["stopped_early"] is True


def test_feature_cover_counts_what_a_line_shows_off_the_silhouettes(cube):
    """A segment across the middle of the cube's top face shows in the 8 line views from
    above (polar 60) and in none from below, never on a silhouette, in about as many 3 px
    cells as its projected length spans (between its length and its length times
    |cos| + |sin| of its angle on screen, a cell each way for the ends); one inside the
    cube shows nowhere; an edge of the top face lies on the outline in some views."""
    from core.training.stroke_lines import CELL_PX, _line_views, feature_cover

    top = float(cube.mesh.vertices[:, 2].max())
    half = 0.3 * top
    across = np.array([[-half, 0.0, top], [half, 0.0, top]])
    inside = across * [1.0, 1.0, 0.0]
    corner = cube.mesh.vertices[np.argmax(cube.mesh.vertices @ [1.0, 1.0, 1.0])]
    edge = np.array([corner, corner * [-1.0, 1.0, 1.0]])
    resolution = 128
    cells, on_contour = feature_cover([across, inside, edge], cube, resolution)
    assert len(cells[1]) == 0 and on_contour[1] == 0.0 and on_contour[0] == 0.0
    assert 0.0 < on_contour[2] < 1.0
    low = high = 0.0
    cell = CELL_PX * resolution / 256
    for cam in _line_views(resolution):
        if cam.eye[2] <= top:  # from below the top face's plane: not seen
            continue
        step = np.diff(cam.project(across)[0], axis=0)[0]
        low += np.linalg.norm(step) / cell - 1
        high += np.abs(step).sum() / cell + 2
    assert low > 20 and low <= len(cells[0]) <= high


def test_the_most_shown_features_are_chosen_greedily():
    """Each pick adds the most cells not yet covered (times its weight), ties to the lower
    index; a piece that adds fewer than ``least`` new cells, or is not allowed, is not picked."""
    from core.training.initial import _most_shown

    cells = [np.arange(10), np.arange(1, 10), np.arange(20, 26), np.arange(8, 14), np.arange(30, 50)]
    allowed = np.array([True, True, True, True, False])
    assert _most_shown(cells, allowed, 5, least=4) == [0, 2, 3]
    assert _most_shown(cells, allowed, 1, least=4) == [0]
    assert _most_shown(cells, allowed, 5, least=5) == [0, 2]
    # Weighed by turn: the piece of 6 cells at twice the turn comes before the one of 10.
    assert _most_shown(cells, allowed, 2, weight=np.array([1.0, 1.0, 2.0, 1.0, 9.0]), least=4) == [2, 0]
