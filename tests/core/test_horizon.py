"""The horizon of a ground plane (``core.visibility.horizon``) against closed forms: a level
camera's horizon through the principal point, a pitched one's f tan(a) higher, none from
below or straight down, and far points of the plane on the line from any camera."""
from __future__ import annotations

import math

import numpy as np
import pytest

from core.camera import Camera
from core.visibility.horizon import coverage_hidden, horizon_line, horizon_pieces, sight_hidden

UP = np.array([0.0, 0.0, 1.0])


def _pitched(pitch: float, height: float = 1.5, width: int = 320, rows: int = 240) -> Camera:
    eye = np.array([0.3, -0.2, height])
    forward = np.array([math.cos(pitch), 0.0, -math.sin(pitch)])
    return Camera.look_at(eye, eye + forward, UP, 0.8, width, rows)


def test_a_level_camera_has_its_horizon_through_the_principal_point_row():
    cam = _pitched(0.0)
    line = horizon_line(cam, np.zeros(3), UP)
    assert np.allclose(line[:, 1], 0.5 * cam.height, atol=1e-9)
    assert np.allclose(sorted(line[:, 0]), [0.0, cam.width], atol=1e-9)  # clipped to the frame


@pytest.mark.parametrize("pitch_deg", [5.0, 12.0, -10.0])
def test_pitching_down_moves_the_horizon_up_by_f_tan_a(pitch_deg):
    cam = _pitched(math.radians(pitch_deg))
    line = horizon_line(cam, np.zeros(3), UP)
    row = 0.5 * cam.height - cam.focal * math.tan(math.radians(pitch_deg))
    assert np.allclose(line[:, 1], row, atol=1e-9)


def test_no_horizon_from_below_the_plane_or_looking_straight_down_or_off_the_frame():
    assert horizon_line(_pitched(0.0, height=-1.0), np.zeros(3), UP) is None
    down = Camera.look_at([0.0, 0.0, 3.0], [0.0, 0.0, 0.0], (0.0, 1.0, 0.0), 0.8, 320, 240)
    assert horizon_line(down, np.zeros(3), UP) is None
    assert horizon_line(_pitched(math.radians(60.0)), np.zeros(3), UP) is None  # above the frame's top
    assert horizon_pieces(down, np.zeros(3), UP) == []


def test_far_points_of_a_random_plane_project_onto_the_line():
    rng, checked = np.random.default_rng(3), 0
    for _ in range(40):
        normal = rng.normal(size=3)
        normal /= np.linalg.norm(normal)
        point = rng.normal(size=3)
        cam = Camera.look_at(point + 2.0 * normal + rng.normal(size=3), point + rng.normal(size=3),
                             rng.normal(size=3), rng.uniform(0.4, 1.2), 300, 200)
        line = horizon_line(cam, point, normal)
        if line is None:
            continue
        across = np.array([line[0, 1] - line[1, 1], line[1, 0] - line[0, 0]])
        across /= np.linalg.norm(across)
        basis = np.linalg.svd(normal[None])[2][1:]  # two directions in the plane
        turn = np.linspace(0.0, 2.0 * math.pi, 7200, endpoint=False)
        far = point + 1e6 * np.c_[np.cos(turn), np.sin(turn)] @ basis
        xy, depth = cam.project(far)
        seen = (depth > 0) & np.all((xy >= 0) & (xy <= (cam.width, cam.height)), axis=1)
        assert seen.sum() >= 10
        assert np.abs((xy[seen] - line[0]) @ across).max() < 0.01
        checked += 1
    assert checked >= 5


def test_pieces_are_cut_where_something_covers_the_horizon():
    cam = _pitched(0.0)
    mask = np.zeros((cam.height, cam.width), dtype=bool)
    mask[:, 100:140] = True
    pieces = horizon_pieces(cam, np.zeros(3), UP, coverage_hidden(mask))
    assert len(pieces) == 2
    assert np.allclose(sorted(x for p in pieces for x in p[:, 0]), [0.0, 100.0, 140.0, cam.width], atol=0.5)
    [long] = horizon_pieces(cam, np.zeros(3), UP, coverage_hidden(mask), min_length_px=150.0)
    assert np.allclose(sorted(long[:, 0]), [140.0, cam.width], atol=0.5)


def test_a_wall_in_the_line_of_sight_hides_the_horizon_behind_it():
    cam = _pitched(0.0)  # looking along +x from (0.3, -0.2, 1.5)

    def wall(eye, points):  # the plane x = 5 where y < -0.2: the right half of the view
        t = (5.0 - eye[0]) / (points[:, 0] - eye[0])
        return (t > 0) & (t < 1) & (eye[1] + t * (points[:, 1] - eye[1]) < -0.2)

    [piece] = horizon_pieces(cam, np.zeros(3), UP, sight_hidden(cam, wall))
    assert np.allclose(sorted(piece[:, 0]), [0.0, 0.5 * cam.width], atol=0.5)
