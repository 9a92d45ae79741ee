"""The intrinsics fit: exact on exact corners, within its σ on noisy ones, equal to OpenCV's
calibrateCamera on the same corners (an independent implementation) and to the published
calibration of OpenCV's tutorial photographs."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from tunnelgraph.calibrate.boards import BoardSpec, BoardView, detect_board
from tunnelgraph.calibrate.intrinsics import (
    NAMES,
    calibrate_intrinsics,
    params_of,
    pixels,
    pose_from_rays,
)
from tunnelgraph.cameras import FisheyeCamera, PinholeCamera, fisheye_focal_for_fov
from tunnelgraph.errors import CalibrationError
from tunnelgraph.sim.boards import calibration_poses

from conftest import shared_file

BOARD = BoardSpec("charuco", (9, 7), 0.04, 0.03, "DICT_5X5_100")
TUTORIAL = BoardSpec("charuco", (5, 7), 0.04, 0.02, "DICT_6X6_250")


def fisheye() -> FisheyeCamera:
    k = (0.012, -0.0025, 0.0005, 0.0001)
    f = fisheye_focal_for_fov(1440, 1440, 235.0, k)
    return FisheyeCamera(1440, 1440, 1.003 * f, 0.999 * f, 722.7, 717.4, k, 235.0)


def pinhole() -> PinholeCamera:
    return PinholeCamera(1360, 765, 812.0, 808.8, 683.8, 378.9, (-0.09, 0.07, 4e-4, -3e-4, 0.0))


def synthetic_views(cam, n: int, noise_px: float, seed: int) -> list[BoardView]:
    """Every corner of `n` board poses projected exactly, plus Gaussian pixel noise."""
    rng = np.random.default_rng(seed)
    views = []
    corners = BOARD.corners_b()
    for i, cTb in enumerate(calibration_poses(cam, BOARD, n, rng)):
        uv, ok = cam.project(corners @ cTb[:3, :3].T + cTb[:3, 3])
        ids = np.flatnonzero(ok)
        px = uv[ids] + rng.normal(0.0, noise_px, (len(ids), 2))
        views.append(BoardView(f"v{i}", ids.astype(np.int64), px))
    return views


def test_pose_from_rays_is_exact_beyond_90_degrees_off_axis():
    cTb = np.eye(4)
    cTb[:3, :3] = cv2.Rodrigues(np.array([0.3, 1.9, -0.2]))[0]
    cTb[:3, 3] = [0.35, -0.05, -0.12]  # behind the camera's image plane
    p_c = BOARD.corners_b() @ cTb[:3, :3].T + cTb[:3, 3]
    theta = np.degrees(np.arctan2(np.hypot(p_c[:, 0], p_c[:, 1]), p_c[:, 2]))
    assert theta.min() > 90.0
    rays = p_c / np.linalg.norm(p_c, axis=1, keepdims=True)
    est = pose_from_rays(BOARD.corners_b()[:, :2], rays)
    assert est is not None
    np.testing.assert_allclose(est, cTb, atol=1e-9)
    assert pose_from_rays(BOARD.corners_b()[:3, :2], rays[:3]) is None  # too few corners


@pytest.mark.parametrize("make, model", [(fisheye, "fisheye"), (pinhole, "pinhole")])
def test_exact_corners_give_the_exact_camera(make, model):
    cam = make()
    views = synthetic_views(cam, 10, 0.0, seed=1)
    fit = calibrate_intrinsics(views, BOARD, model, cam.width, cam.height, fov_deg=235.0)
    np.testing.assert_allclose(params_of(fit.camera), params_of(cam), rtol=1e-7, atol=1e-8)
    assert fit.rms_px < 1e-6 and fit.n_rejected == 0


@pytest.mark.parametrize("make, model", [(fisheye, "fisheye"), (pinhole, "pinhole")])
def test_noisy_corners_give_the_camera_within_its_sigma(make, model):
    cam = make()
    views = synthetic_views(cam, 16, 0.1, seed=2)
    fit = calibrate_intrinsics(views, BOARD, model, cam.width, cam.height, fov_deg=235.0)
    z = (params_of(fit.camera) - params_of(cam)) / fit.sigma
    assert np.all(np.abs(z) < 4.0), dict(zip(NAMES[model], z, strict=True))
    # the residual scatter is the noise put in (0.1 px per coordinate: RMS of the norm 0.14)
    assert 0.12 < fit.rms_px < 0.16


def test_an_outlier_corner_is_rejected_and_does_not_move_the_fit():
    cam = pinhole()
    views = synthetic_views(cam, 10, 0.1, seed=3)
    clean = calibrate_intrinsics(views, BOARD, "pinhole", cam.width, cam.height)
    bad = views[4].px.copy()
    bad[7] += [6.0, -4.0]
    views[4] = BoardView(views[4].source, views[4].ids, bad)
    fit = calibrate_intrinsics(views, BOARD, "pinhole", cam.width, cam.height)
    assert fit.n_rejected == 1 and clean.n_rejected == 0
    # one corner fewer of ~450: the fit moves by a small fraction of its σ (the outlier's
    # pull, 6 px, would move it by several σ)
    assert np.all(np.abs(params_of(fit.camera) - params_of(clean.camera)) < 0.5 * clean.sigma)


def test_fixed_parameters_stay_put_and_have_no_sigma():
    cam = pinhole()
    fit = calibrate_intrinsics(
        synthetic_views(cam, 8, 0.1, seed=4), BOARD, "pinhole", cam.width, cam.height, fix=("k3",)
    )
    assert fit.camera.dist[4] == 0.0 and np.isnan(fit.sigma_of("k3"))
    assert np.isfinite(fit.sigma_of("k2"))


def test_refusals_name_the_problem():
    cam = pinhole()
    views = synthetic_views(cam, 3, 0.1, seed=5)
    with pytest.raises(CalibrationError, match="at least 3"):
        calibrate_intrinsics(views[:2], BOARD, "pinhole", cam.width, cam.height)
    with pytest.raises(CalibrationError, match="'k4' is not a pinhole parameter"):
        calibrate_intrinsics(views, BOARD, "pinhole", cam.width, cam.height, fix=("k4",))


def test_coverage_warnings():
    cam = pinhole()
    # only the corners in the image's left third (as if the board never went further)
    left = []
    for v in synthetic_views(cam, 12, 0.1, seed=6):
        keep = v.px[:, 0] < cam.width / 3
        if keep.sum() >= 6:
            left.append(BoardView(v.source, v.ids[keep], v.px[keep]))
    assert 3 <= len(left) < 8
    fit = calibrate_intrinsics(left, BOARD, "pinhole", cam.width, cam.height)
    assert any("cover" in w for w in fit.warnings) and any("views" in w for w in fit.warnings)
    fish = fisheye()
    central = []  # only the corners within 60 deg of the axis
    for v in synthetic_views(fish, 16, 0.1, seed=7):
        keep = np.arccos(fish.unproject(v.px)[:, 2]) < np.deg2rad(60.0)
        if keep.sum() >= 6:
            central.append(BoardView(v.source, v.ids[keep], v.px[keep]))
    fit = calibrate_intrinsics(central, BOARD, "fisheye", 1440, 1440, fov_deg=235.0)
    assert fit.max_theta_deg < 70.0
    assert any("off-axis" in w for w in fit.warnings)


def _tutorial_views() -> list[BoardView]:
    views = []
    for name in ("img_00.jpg", "img_01.jpg", "img_02.jpg", "img_03.jpg"):
        v = detect_board(cv2.imread(str(shared_file("markers", name))), TUTORIAL, name)
        assert v is not None
        views.append(v)
    return views


def test_real_photographs_match_opencv_and_the_published_calibration():
    """OpenCV's ChArUco tutorial photographs (four views of a 5 x 7 board): our fit equals
    `cv2.calibrateCameraExtended` on the same corners (parameters and σ), and the tutorial's
    published calibration of the same four images lies within our σ."""
    views = _tutorial_views()
    fit = calibrate_intrinsics(views, TUTORIAL, "pinhole", 640, 480)
    obj = [TUTORIAL.corners_b()[v.ids].astype(np.float32) for v in views]
    img = [v.px.astype(np.float32) for v in views]
    rms, K, d, *_rest = cv2.calibrateCameraExtended(obj, img, (640, 480), None, None)
    sd = _rest[2].ravel()[:9]
    theirs = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2], *d.ravel()[:5]])
    ours = params_of(fit.camera)
    assert np.all(np.abs(ours - theirs) < 0.01 * fit.sigma)
    np.testing.assert_allclose(fit.sigma, sd, rtol=0.01)
    assert abs(fit.rms_px - rms) < 1e-4
    fs = cv2.FileStorage(str(shared_file("markers", "tutorial_camera_charuco.yml")), 0)
    Kp, dp = fs.getNode("camera_matrix").mat(), fs.getNode("distortion_coefficients").mat()
    published = np.array([Kp[0, 0], Kp[1, 1], Kp[0, 2], Kp[1, 2], *dp.ravel()])
    assert np.all(np.abs(ours - published) < 2.0 * fit.sigma)
    # the published RMS (0.18 px) and ours are the same sub-pixel quality
    assert fit.rms_px < 2 * fs.getNode("avg_reprojection_error").real()


def test_pixels_equal_the_camera_models_projection():
    for cam in (fisheye(), pinhole()):
        rng = np.random.default_rng(8)
        p = rng.normal(size=(50, 3)) + [0, 0, 3.0]
        uv, ok = cam.project(p)
        np.testing.assert_allclose(pixels(cam, p)[ok], uv[ok], atol=1e-9)
