"""Calibration from rendered board images with known intrinsics (issue 18 item 2's targets:
focal length within 0.05 %, principal point within 0.3 px): the measurement camera's 235 deg
fisheye (half the paper's resolution, views out to 112 deg off-axis) and the registration
camera's pinhole with distortion (half resolution). The corners come from OpenCV's detector
run on the rendered images; nothing is taken from the renderer's truth but the comparison."""

from __future__ import annotations

import numpy as np
import pytest

from tunnelgraph.calibrate.boards import BoardSpec, detect_board
from tunnelgraph.calibrate.intrinsics import calibrate_intrinsics, params_of
from tunnelgraph.cameras import FisheyeCamera, PinholeCamera, fisheye_focal_for_fov
from tunnelgraph.sim.boards import board_albedo, calibration_poses, render_board

pytestmark = pytest.mark.slow
BOARD = BoardSpec("charuco", (9, 7), 0.04, 0.03, "DICT_5X5_100")


def _fisheye() -> FisheyeCamera:
    k = (0.012, -0.0025, 0.0005, 0.0)
    f = fisheye_focal_for_fov(1440, 1440, 235.0, k)
    return FisheyeCamera(1440, 1440, 1.003 * f, 0.999 * f, 722.7, 717.4, k, 235.0)


def _pinhole() -> PinholeCamera:
    return PinholeCamera(1360, 765, 812.0, 808.8, 683.8, 378.9, (-0.09, 0.07, 4e-4, -3e-4, 0.0))


@pytest.mark.parametrize(
    "make, model, n_views", [(_fisheye, "fisheye", 20), (_pinhole, "pinhole", 40)]
)
def test_rendered_boards_give_the_true_intrinsics(make, model, n_views):
    cam = make()
    rng = np.random.default_rng(1)
    albedo = board_albedo(BOARD)
    views = []
    for i, cTb in enumerate(calibration_poses(cam, BOARD, n_views, rng)):
        v = detect_board(render_board(cam, cTb, BOARD, rng, albedo=albedo), BOARD, f"v{i}")
        if v is not None:
            views.append(v)
    assert len(views) >= 0.8 * n_views
    fit = calibrate_intrinsics(views, BOARD, model, cam.width, cam.height, fov_deg=235.0)
    err = params_of(fit.camera) - params_of(cam)
    assert abs(err[0]) < 5e-4 * cam.fx and abs(err[1]) < 5e-4 * cam.fy
    assert np.hypot(err[2], err[3]) < 0.3
    assert fit.rms_px < 0.2
    if model == "fisheye":
        assert fit.max_theta_deg > 100.0  # beyond 180 deg of field: what cv2.fisheye cannot
