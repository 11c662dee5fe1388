"""Dash-free visibility: short runs merged along a stroke, strokes lifted off the surface,
and no blinking along an orbit. The oracle is exact ray casting (``point_visibility``)."""
import math

import numpy as np
import pytest
import torch
import trimesh

from core.camera import Camera, orbit_camera
from core.camera import test_views as make_test_views
from core.guidance.raycast import caster_for, point_visibility
from core.training.metrics import visibility_agreement
from core.vector.paths import VectorArt
from core.vector.surface_lift import SurfaceSample, lift_off_surface, oriented_normals
from core.visibility import RayOccluder, VisibilityEvaluator, merge_short_runs, screen_weights

from visibility_scenes import surface_strokes, suzanne

K = 32
t, f = True, False


@pytest.fixture(scope="module")
def suzanne_mesh(tmp_path_factory):
    return suzanne(tmp_path_factory.mktemp("suzanne"))


def test_merge_flips_short_runs_shortest_first():
    rows = np.array([[t, t, t, f, t, t, f, f, f, f],    # one-sample gap inside a long run
                     [t, f, t, f, t, f, t, f, t, f],    # alternating: all merge into one run
                     [t, t, t, f, f, f, f, t, t, t]])   # long runs stay
    out = merge_short_runs(rows, np.ones(rows.shape), 2.5, closed=False)
    assert out[0].tolist() == [t, t, t, t, t, t, f, f, f, f]
    assert len(set(out[1].tolist())) == 1
    assert out[2].tolist() == rows[2].tolist()
    # Lengths are the weights, not sample counts: a run of one heavy sample stays (and the
    # two-sample run after it, now the shortest, joins the run after that).
    heavy = np.ones(rows.shape)
    heavy[0, 3] = 5.0
    assert merge_short_runs(rows[:1], heavy[:1], 2.5, closed=False)[0].tolist() == [t, t, t] + [f] * 7
    # On a closed loop the runs at both ends are one run across the seam.
    loop = np.array([[t, t, f, f, f, f, f, t]])
    assert merge_short_runs(loop, np.ones(loop.shape), 2.5, closed=True)[0].tolist() == loop[0].tolist()
    assert merge_short_runs(loop, np.ones(loop.shape), 2.5, closed=False)[0].tolist() == [f] * 8
    assert merge_short_runs(rows, np.ones(rows.shape), 0.0, closed=False).tolist() == rows.tolist()
    # One limit per row: row 1 left alone (0), row 2's runs of 3 and 4 all under 5.
    per_row = merge_short_runs(rows, np.ones(rows.shape), np.array([2.5, 0.0, 5.0]), closed=False)
    assert per_row[0].tolist() == out[0].tolist() and per_row[1].tolist() == rows[1].tolist()
    assert len(set(per_row[2].tolist())) == 1


def test_hidden_runs_stand_from_their_share_of_the_limit():
    """A gap of 3 between two long visible runs stands at a limit of 5 when hidden runs need
    half of it (the pieces either side stay whole); a visible run of 3 does not."""
    gap = np.array([[t] * 8 + [f] * 3 + [t] * 8])
    piece = ~gap
    ones = np.ones(gap.shape)
    assert merge_short_runs(gap, ones, 5.0, closed=False, hidden_scale=0.5).tolist() == gap.tolist()
    assert merge_short_runs(gap, ones, 5.0, closed=False).tolist() == [[t] * 19]
    assert merge_short_runs(piece, ones, 5.0, closed=False, hidden_scale=0.5).tolist() == [[f] * 19]
    # A gap under half the limit still closes.
    assert merge_short_runs(gap, ones, 7.0, closed=False, hidden_scale=0.5).tolist() == [[t] * 19]


def test_screen_weights_are_half_gaps_and_the_near_plane_never_merges():
    xy = np.array([[[0.0, 0.0], [3.0, 0.0], [3.0, 4.0], [3.0, 6.0]]])
    z = np.array([[1.0, 1.0, 1.0, -1.0]])
    w = screen_weights(xy, z, closed=False)
    assert w[0, :3].tolist() == [1.5, 3.5, 3.0] and math.isinf(w[0, 3])
    # The run behind the near plane never turns visible: the short run beside it yields.
    behind = merge_short_runs(np.array([[t, t, t, f]]), w, 100.0, closed=False)
    assert behind.tolist() == [[f, f, f, f]]
    assert np.allclose(screen_weights(xy[:, :3], z[:, :3], closed=True), [[4.0, 3.5, 4.5]])


def _straight_stroke(x0, x1, y=0.0, z=0.6):
    """A straight stroke along x in the plane z (seen from +z), as one cubic."""
    ctrl = np.array([[x0 + (x1 - x0) * s, y, z] for s in (0, 1 / 3, 2 / 3, 1)])
    return ctrl


def test_a_thin_occluder_no_longer_cuts_a_stroke_but_a_wide_one_does():
    """A pole (a thin box) in front of a long stroke hides a 2 px run: merged away. A wide
    board hides a long run: kept, and it agrees with exact ray casts."""
    cam = Camera.look_at((0, 0, 5.0), (0, 0, 0), (0, 1, 0), 0.6, 256, 256)
    art = VectorArt(torch.as_tensor(np.stack([_straight_stroke(-1, 1), _straight_stroke(-1, 1, y=0.5)]),
                    dtype=torch.float32), "sketch", stroke_width=2.0)
    pole = trimesh.creation.box((0.012, 3.0, 0.1))
    pole.apply_translation((0.0, 0.0, 1.5))
    board = trimesh.creation.box((0.6, 0.2, 0.1))
    board.apply_translation((0.0, 0.5, 1.5))
    scene = trimesh.util.concatenate([pole, board])
    raw = VisibilityEvaluator(art, occluder=RayOccluder(scene), k=256, min_piece=0.0)(cam)
    merged = VisibilityEvaluator(art, occluder=RayOccluder(scene), k=256)(cam)
    truth = point_visibility(caster_for(scene), raw_samples(art, 256), cam.eye).reshape(2, 256)
    assert (raw.sample_visible == truth).all()
    assert (~truth[0]).sum() >= 1 and (~truth[1]).sum() > 40     # the scene does what it says
    assert merged.sample_visible[0].all()                          # the pole's dash is gone
    assert (merged.sample_visible[1] == truth[1]).all()            # the board's gap stays


def raw_samples(art, k):
    return art.sample(k).double().numpy().reshape(-1, 3)


def _pieces_px(result, evaluator, camera):
    """Screen lengths (px) of the visible runs of every stroke."""
    xy, z = camera.project(evaluator.samples)
    n = result.sample_visible.shape[0]
    w = screen_weights(xy.reshape(n, K, 2), z.reshape(n, K), False)
    out = []
    for row, wr in zip(result.sample_visible, w):
        change = np.flatnonzero(np.diff(row.astype(int))) + 1
        for run in np.split(np.arange(K), change):
            if row[run[0]]:
                out.append(wr[run].sum())
    return np.array(out)


def _wobbly(mesh, n, seed):
    """Strokes on the surface that dip in and out of it by a few thousandths, as trained
    strokes do (the image losses see only projections)."""
    art = surface_strokes(mesh, n, np.random.default_rng(seed), float_max=0.0)
    rng = np.random.default_rng(seed + 1)
    pts = art.points.double().numpy()
    normals = SurfaceSample.from_mesh(mesh).signed_distance(pts.reshape(-1, 3))[1].reshape(pts.shape)
    pts = pts - normals * rng.uniform(0.0, 0.01, size=pts.shape[:2] + (1,))
    return VectorArt(torch.as_tensor(pts, dtype=torch.float32), "sketch", stroke_width=2.0)


def test_lifted_and_merged_strokes_have_no_dashes_and_agree_with_rays(suzanne_mesh):
    art = _wobbly(suzanne_mesh, 60, 3)
    lifted = lift_off_surface(art, SurfaceSample.from_mesh(suzanne_mesh))
    caster = caster_for(suzanne_mesh)
    stats = {}
    for name, a, piece in (("raw", art, 0.0), ("dash-free", lifted, None)):
        ev = VisibilityEvaluator(a, occluder=RayOccluder(suzanne_mesh), k=K,
                                 **({} if piece is None else {"min_piece": piece}))
        agree, pieces = [], []
        for cam in make_test_views(256, 256):
            res = ev(cam)
            truth = point_visibility(caster, ev.samples, cam.eye).reshape(a.n_paths, K)
            agree.append(visibility_agreement(res, truth)["sample"])
            pieces.append(_pieces_px(res, ev, cam))
        pieces = np.concatenate(pieces)
        stats[name] = (float(np.mean(agree)), float((pieces < 4.0).mean()))
    print("DASH-FREE", stats)
    assert stats["raw"][1] > 0.1                       # the scene is dashed to begin with
    assert stats["dash-free"][1] <= 0.03
    assert stats["dash-free"][0] >= 0.97
    # Lifting moves samples by about their depth under the surface plus the lift (<= 0.02).
    moved = np.linalg.norm(raw_samples(lifted, 64) - raw_samples(art, 64), axis=1)
    assert np.median(moved) < 0.02 and moved.max() < 0.05


def test_strokes_do_not_blink_along_an_orbit(suzanne_mesh):
    """120 frames of a smooth orbit: the merged verdicts flip (per sample, frame to frame)
    no more often than 1.1x exact ray casting does on the same frames."""
    art = lift_off_surface(_wobbly(suzanne_mesh, 40, 5), SurfaceSample.from_mesh(suzanne_mesh))
    ev = VisibilityEvaluator(art, occluder=RayOccluder(suzanne_mesh), k=K)
    caster = caster_for(suzanne_mesh)
    ours, exact = [], []
    for i in range(120):
        cam = orbit_camera(3.5, 3.0 * i, 70.0 + 10.0 * math.sin(2 * math.pi * i / 120), 0.55, 256, 256)
        ours.append(ev(cam).sample_visible)
        exact.append(point_visibility(caster, ev.samples, cam.eye).reshape(art.n_paths, K))
    flips = lambda seq: np.abs(np.diff(np.array(seq).astype(int), axis=0)).sum()
    print("BLINK", {"ours": int(flips(ours)), "rays": int(flips(exact))})
    assert flips(exact) > 100                          # the orbit does change visibility
    assert flips(ours) <= 1.1 * flips(exact)


def test_normals_turn_towards_the_views_that_see_them():
    """Points of the unit sphere with normals of random sign: a point seen by the views in
    front of it (closed form: n . (eye - p) > 0) faces them; points no view sees (a band
    around the equator here) take their seen neighbours' side; with no view at all, the
    side away from the centre."""
    rng = np.random.default_rng(0)
    p = rng.normal(size=(3000, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    signed = p * rng.choice([-1.0, 1.0], size=(len(p), 1))
    eyes = np.array([[0.0, 0.0, 4.0], [0.0, 0.0, -4.0], [4.0, 0.0, 1.0]])
    seen = np.einsum("nd,vnd->vn", p, eyes[:, None] - p[None]) > 0
    seen &= np.abs(p[:, 2]) > 0.2  # the views miss the equator's band
    out = oriented_normals(p, signed, eyes, seen)
    assert np.allclose(np.abs(out), np.abs(p))
    unseen = ~seen.any(0)
    assert unseen.sum() > 100 and (np.einsum("nd,nd->n", out, p) > 0).mean() > 0.99
    assert np.allclose(oriented_normals(p, signed, eyes, np.zeros_like(seen)), p)
