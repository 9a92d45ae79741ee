"""Laser-plane calibration: the plane fit, the board-ray geometry and the board pose on exact
data, its refusals and warnings; rendered images of the line on a board against the known
plane (issue 18 item 3: tilt within 0.01 deg, offset within 0.3 mm) are in
test_laser_rendered.py."""

from __future__ import annotations

import numpy as np
import pytest

from tunnelgraph import geometry as geo
from tunnelgraph.calibrate.boards import BoardSpec, BoardView
from tunnelgraph.calibrate.laser import (
    board_pose,
    fit_laser_plane,
    points_on_board,
    tilts_deg,
)
from tunnelgraph.cameras import FisheyeCamera, fisheye_focal_for_fov
from tunnelgraph.errors import CalibrationError
from tunnelgraph.records import LaserPlane
from tunnelgraph.sim.boards import laser_board_poses

BOARD = BoardSpec("charuco", (8, 6), 0.06, 0.036, "DICT_4X4_50")


def _camera() -> FisheyeCamera:
    k = (0.012, -0.0025, 0.0005, 0.0)
    f = fisheye_focal_for_fov(1440, 1440, 235.0, k)
    return FisheyeCamera(1440, 1440, f, f, 722.5, 717.5, k, 235.0)


def _plane(tx_deg: float, ty_deg: float, offset: float) -> LaserPlane:
    n = geo.rot_x(np.deg2rad(tx_deg)) @ geo.rot_y(np.deg2rad(ty_deg)) @ [0.0, 0.0, 1.0]
    return LaserPlane(tuple(float(x) for x in n), offset)  # type: ignore[arg-type]


def _sheet_points(plane: LaserPlane, n_views: int, rng, noise_m: float = 0.0) -> list:
    """Points of the sheet along one chord per view (as the line on a board gives them)."""
    n = np.asarray(plane.normal)
    e1 = np.cross(n, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    views = []
    for _ in range(n_views):
        phi = rng.uniform(0, 2 * np.pi)
        centre = plane.offset * n + 0.6 * (np.cos(phi) * e1 + np.sin(phi) * e2)
        along = -np.sin(phi) * e1 + np.cos(phi) * e2
        s = np.linspace(-0.15, 0.15, 60)[:, None]
        pts = centre + s * along + rng.normal(0, noise_m, (60, 1)) * n
        views.append(pts)
    return views


def test_tilts_are_the_config_models_angles():
    p = _plane(0.2, -0.35, 0.45)
    tx, ty = tilts_deg(np.asarray(p.normal))
    assert tx == pytest.approx(0.2, abs=1e-12) and ty == pytest.approx(-0.35, abs=1e-12)


def test_plane_fit_is_exact_on_exact_points_and_robust_to_outliers():
    plane = _plane(0.3, -0.2, 0.45)
    rng = np.random.default_rng(1)
    views = _sheet_points(plane, 8, rng)
    fit = fit_laser_plane(views)
    np.testing.assert_allclose(fit.normal, plane.normal, atol=1e-12)
    assert fit.offset_m == pytest.approx(0.45, abs=1e-12) and fit.n_rejected == 0
    noisy = _sheet_points(plane, 8, np.random.default_rng(2), noise_m=2e-4)
    noisy[3][5] += 0.01 * np.asarray(plane.normal)  # a 10 mm stray point
    fit = fit_laser_plane(noisy)
    assert fit.n_rejected >= 1
    assert abs(fit.tilt_x_deg - 0.3) < 4 * fit.sigma_tilt_x_deg + 1e-6
    assert abs(fit.offset_m - 0.45) < 4 * fit.sigma_offset_m + 1e-9


def test_jackknife_sigma_matches_the_scatter_of_repeated_calibrations():
    """Over 200 simulated calibrations the tilt's and offset's spread equals the mean
    jackknife σ within 25 % (the jackknife of 10 images is itself uncertain by ~25 %)."""
    plane = _plane(0.1, 0.1, 0.45)
    est, sig = [], []
    for seed in range(200):
        fit = fit_laser_plane(_sheet_points(plane, 10, np.random.default_rng(seed), 3e-4))
        est.append([fit.tilt_x_deg, fit.tilt_y_deg, fit.offset_m])
        sig.append([fit.sigma_tilt_x_deg, fit.sigma_tilt_y_deg, fit.sigma_offset_m])
    ratio = np.std(est, axis=0) / np.mean(sig, axis=0)
    assert np.all((ratio > 0.75) & (ratio < 1.25)), ratio


def test_refusals_and_warnings():
    plane = _plane(0.0, 0.0, 0.45)
    views = _sheet_points(plane, 2, np.random.default_rng(3))
    with pytest.raises(CalibrationError, match="only 2 image"):
        fit_laser_plane(views)
    one_chord = [_sheet_points(plane, 1, np.random.default_rng(4))[0]] * 4
    fit = fit_laser_plane(one_chord)
    assert any("one line" in w for w in fit.warnings)
    assert any("only 4 images" in w for w in fit.warnings)


def test_board_pose_and_points_on_board_are_exact_on_exact_pixels():
    cam = _camera()
    plane = _plane(0.2, 0.1, 0.45)
    cTb = laser_board_poses(cam, BOARD, plane, 1, np.random.default_rng(5))[0]
    corners = BOARD.corners_b()
    uv, ok = cam.project(corners @ cTb[:3, :3].T + cTb[:3, 3])
    view = BoardView("v", np.flatnonzero(ok).astype(np.int64), uv[ok])
    est = board_pose(cam, view, BOARD)
    assert est is not None
    np.testing.assert_allclose(est, cTb, atol=1e-9)
    # exact pixels of the sheet's chord across the board: the points come back on the sheet,
    # only where the printed board is white (it is black on half the chord or more)
    R, t = cTb[:3, :3], cTb[:3, 3]
    a = np.asarray(plane.normal) @ R
    xs = np.linspace(0.0, BOARD.squares[0] * BOARD.square_m, 4000)
    ys = (plane.offset - np.asarray(plane.normal) @ t - a[0] * xs) / a[1]
    chord = np.column_stack([xs, ys, np.zeros_like(xs)]) @ R.T + t
    uv, ok = cam.project(chord)
    got = points_on_board(cam, uv[ok], cTb, BOARD)
    assert 50 < len(got) < 0.5 * ok.sum()
    np.testing.assert_allclose(got @ np.asarray(plane.normal), plane.offset, atol=1e-9)
