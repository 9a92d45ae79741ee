"""Calibration boards: geometry as OpenCV defines it, detection on real photographs and on
rendered images whose true corner pixels are known."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from tunnelgraph.calibrate.boards import BoardSpec, detect_board
from tunnelgraph.cameras import FisheyeCamera, PinholeCamera, fisheye_focal_for_fov
from tunnelgraph.errors import CalibrationError
from tunnelgraph.sim.boards import board_albedo, calibration_poses, render_board

from conftest import shared_file

TUTORIAL = BoardSpec("charuco", (5, 7), 0.04, 0.02, "DICT_6X6_250")
BOARD = BoardSpec("charuco", (9, 7), 0.04, 0.03, "DICT_5X5_100")


@pytest.mark.parametrize("squares", [(5, 7), (9, 7), (8, 6)])
@pytest.mark.parametrize("legacy", [False, True])
def test_corner_ids_and_positions_are_opencvs(squares, legacy):
    spec = BoardSpec("charuco", squares, 0.03, 0.02, "DICT_5X5_100", legacy)
    ours = spec.corners_b()
    theirs = spec.charuco().getChessboardCorners()
    assert ours.shape == (spec.n_corners, 3)
    np.testing.assert_allclose(ours, theirs, atol=1e-7)  # OpenCV stores float32


@pytest.mark.parametrize(
    "kwargs, key",
    [
        (dict(kind="charuco", squares=(2, 7), square_m=0.04, marker_m=0.02), "squares"),
        (dict(kind="charuco", squares=(5, 7), square_m=0.0, marker_m=0.02), "square size"),
        (dict(kind="charuco", squares=(5, 7), square_m=0.04, marker_m=0.04), "marker size"),
        (dict(kind="charuco", squares=(5, 7), square_m=0.04, marker_m=None), "marker size"),
        (
            dict(kind="charuco", squares=(5, 7), square_m=0.04, marker_m=0.02, dictionary="X"),
            "dictionary",
        ),
    ],
)
def test_invalid_boards_are_refused_naming_the_value(kwargs, key):
    kwargs.setdefault("dictionary", "DICT_6X6_250")
    with pytest.raises(CalibrationError, match=key):
        BoardSpec(**kwargs)


def test_real_charuco_photographs():
    """OpenCV's tutorial photographs (5 x 7 board, DICT_6X6_250): the whole board in
    choriginal.jpg, part of it behind an occluder in chocclusion_original.jpg."""
    full = detect_board(cv2.imread(str(shared_file("markers", "choriginal.jpg"))), TUTORIAL, "a")
    assert full is not None
    np.testing.assert_array_equal(full.ids, np.arange(TUTORIAL.n_corners))
    part = detect_board(
        cv2.imread(str(shared_file("markers", "chocclusion_original.jpg"))), TUTORIAL, "b"
    )
    assert part is not None and 6 <= len(part.ids) < TUTORIAL.n_corners
    # with the camera's published calibration, each photograph's corners undistort onto a plane:
    # a homography from the board maps them to within a fraction of a pixel
    fs = cv2.FileStorage(str(shared_file("markers", "tutorial_camera_charuco.yml")), 0)
    K, dist = fs.getNode("camera_matrix").mat(), fs.getNode("distortion_coefficients").mat()
    for view in (full, part):
        und = cv2.undistortPoints(view.px.reshape(-1, 1, 2), K, dist, P=K).reshape(-1, 2)
        obj = TUTORIAL.corners_b()[view.ids, :2]
        H, _ = cv2.findHomography(obj, und, 0)
        proj = cv2.perspectiveTransform(obj.reshape(-1, 1, 2), H).reshape(-1, 2)
        assert np.sqrt(np.mean(np.sum((proj - und) ** 2, axis=1))) < 0.5
    # a photograph of loose markers shows no board
    loose = cv2.imread(str(shared_file("markers", "singlemarkersoriginal.jpg")))
    assert detect_board(loose, TUTORIAL, "c") is None


def _fisheye(w: int) -> FisheyeCamera:
    k = (0.012, -0.0025, 0.0005, 0.0)
    f = fisheye_focal_for_fov(w, w, 235.0, k)
    return FisheyeCamera(w, w, f, f, (w - 1) / 2 + 2.5, (w - 1) / 2 - 1.5, k, 235.0)


def _pinhole() -> PinholeCamera:
    return PinholeCamera(960, 540, 570.0, 571.0, 482.0, 268.0, (-0.09, 0.07, 0.0, 0.0, 0.0))


@pytest.mark.parametrize("cam", [_fisheye(720), _pinhole()], ids=["fisheye", "pinhole"])
def test_rendered_charuco_corners_land_on_the_true_projection(cam):
    """Renderer and detector together: the detected corners of rendered boards lie on the true
    projection of the board's corners (sub-pixel)."""
    rng = np.random.default_rng(11)
    albedo = board_albedo(BOARD)
    errs = []
    for cTb in calibration_poses(cam, BOARD, 4, rng):
        view = detect_board(render_board(cam, cTb, BOARD, rng, albedo=albedo), BOARD, "v")
        assert view is not None
        true_uv, ok = cam.project(BOARD.corners_b()[view.ids] @ cTb[:3, :3].T + cTb[:3, 3])
        assert ok.all()
        errs.append(view.px - true_uv)
    e = np.vstack(errs)
    # no offset (a half-pixel convention slip between renderer and detector would show here)
    assert np.abs(e.mean(axis=0)).max() < 0.05
    # sub-pixel scatter; the odd corner near the fisheye's rim (squeezed, blurred) is worse
    norm = np.hypot(e[:, 0], e[:, 1])
    assert np.sqrt(np.mean(norm**2)) < 0.3
    assert np.quantile(norm, 0.95) < 0.5 and norm.max() < 2.0


def test_rendered_checkerboard_is_found_whole_and_in_a_fixed_order():
    spec = BoardSpec("checkerboard", (8, 6), 0.03)
    cam = _pinhole()
    rng = np.random.default_rng(12)
    cTb = np.eye(4)
    cTb[:3, :3] = cv2.Rodrigues(np.array([0.25, -0.2, 0.05]))[0]
    cTb[:3, 3] = [-0.12, -0.08, 0.6]
    img = render_board(cam, cTb, spec, rng)
    view = detect_board(img, spec, "v")
    assert view is not None and len(view.ids) == spec.n_corners
    true_uv, _ = cam.project(spec.corners_b() @ cTb[:3, :3].T + cTb[:3, 3])
    # the numbering is a convention (a checkerboard is symmetric): corner 0 nearest the image's
    # top-left; the true corners in that order are either as generated or turned by 180 deg
    d0 = np.abs(view.px - true_uv).max()
    d1 = np.abs(view.px - true_uv[::-1]).max()
    assert min(d0, d1) < 0.3
    assert view.px[0].sum() <= view.px[-1].sum()
