"""Laser-plane calibration from rendered colour images of the laser line on a ChArUco board
(issue 18 item 3's targets: tilt within 0.01 deg, offset within 0.3 mm), through the library
and through `tunnelgraph calibrate laser`; the board's corners and the line's centres come
from the detectors run on the images, the camera from its calibration file."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import yaml

from tunnelgraph import geometry as geo
from tunnelgraph.calibrate.boards import BoardSpec, detect_board
from tunnelgraph.calibrate.laser import fit_laser_plane, laser_points, tilts_deg
from tunnelgraph.cameras import FisheyeCamera, PinholeCamera, fisheye_focal_for_fov
from tunnelgraph.cli import main
from tunnelgraph.io.media import write_calibration
from tunnelgraph.records import LaserPlane
from tunnelgraph.sim.boards import (
    BoardLaser,
    BoardLook,
    board_albedo,
    laser_board_poses,
    render_board,
)

pytestmark = pytest.mark.slow
BOARD = BoardSpec("charuco", (8, 6), 0.06, 0.036, "DICT_4X4_50")
BOARD_ARGS = ["--squares", "8x6", "--square-size", "0.06", "--marker-size", "0.036"]
BOARD_ARGS += ["--dictionary", "DICT_4X4_50"]
TILT_X, TILT_Y, OFFSET = 0.2, 0.3, 0.45  # the true sheet (deg, deg, m)


@pytest.fixture(scope="module")
def laser_images(tmp_path_factory):
    """24 PNG images (half the paper fisheye's resolution) and the camera's calibration file."""
    k = (0.012, -0.0025, 0.0005, 0.0)
    f = fisheye_focal_for_fov(1440, 1440, 235.0, k)
    cam = FisheyeCamera(1440, 1440, f, f, 722.5 + 3, 717.5 - 2, k, 235.0)
    n = geo.rot_x(np.deg2rad(TILT_X)) @ geo.rot_y(np.deg2rad(TILT_Y)) @ [0.0, 0.0, 1.0]
    plane = LaserPlane(tuple(float(x) for x in n), OFFSET)  # type: ignore[arg-type]
    rng = np.random.default_rng(31)
    folder = tmp_path_factory.mktemp("laser")
    (folder / "images").mkdir()
    albedo = board_albedo(BOARD)
    look = BoardLook(light_dn=110.0)  # exposed so that the line does not saturate on white
    for i, cTb in enumerate(laser_board_poses(cam, BOARD, plane, 24, rng)):
        img = render_board(cam, cTb, BOARD, rng, look, albedo, BoardLaser(plane))
        cv2.imwrite(str(folder / "images" / f"{i:02d}.png"), img)
    write_calibration(folder / "fisheye.yaml", cam)
    return folder, cam


def test_rendered_line_gives_the_true_plane(laser_images):
    folder, cam = laser_images
    per_view = []
    for p in sorted((folder / "images").iterdir()):
        img = cv2.imread(str(p))
        view = detect_board(img, BOARD, p.name)
        if view is not None:
            per_view.append(laser_points(img, cam, view, BOARD))
    fit = fit_laser_plane(per_view)
    assert len(fit.points_per_view) >= 18
    assert abs(fit.tilt_x_deg - TILT_X) < 0.01 and abs(fit.tilt_y_deg - TILT_Y) < 0.01
    assert abs(fit.offset_m - OFFSET) < 3e-4
    # the jackknife σ says the same: the errors are within 4 σ
    assert abs(fit.tilt_x_deg - TILT_X) < 4 * fit.sigma_tilt_x_deg
    assert abs(fit.offset_m - OFFSET) < 4 * fit.sigma_offset_m


def test_cli_writes_the_survey_laser_plane(laser_images, tmp_path):
    folder, _ = laser_images
    out = tmp_path / "laser.yaml"
    argv = ["calibrate", "laser", str(folder / "images"), "--camera", str(folder / "fisheye.yaml")]
    assert main([*argv, *BOARD_ARGS, "--out", str(out), "-q"]) == 0
    doc = yaml.safe_load(out.read_text())
    lp = doc["laser_plane"]
    assert lp["frame"] == "measurement camera"
    assert np.linalg.norm(lp["normal"]) == pytest.approx(1.0, abs=1e-12)
    tx, ty = tilts_deg(np.array(lp["normal"]))
    assert abs(tx - TILT_X) < 0.01 and abs(ty - TILT_Y) < 0.01
    assert abs(lp["offset"] - OFFSET) < 3e-4
    assert doc["calibration"]["tilt_x_deg"] == pytest.approx(tx)
    assert doc["calibration"]["n_images"] >= 18


def test_cli_refusals(laser_images, tmp_path, capsys):
    folder, _ = laser_images
    grey = tmp_path / "grey"
    grey.mkdir()
    img = cv2.imread(str(folder / "images" / "00.png"))
    cv2.imwrite(str(grey / "g.png"), cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))
    pin = tmp_path / "pinhole.yaml"
    write_calibration(pin, PinholeCamera(640, 480, 500.0, 500.0, 320.0, 240.0))
    small = tmp_path / "small.yaml"
    write_calibration(small, FisheyeCamera(720, 720, 200.0, 200.0, 360.0, 360.0))
    cases = [
        ([str(folder / "images")], str(tmp_path / "none.yaml"), "calibration file not found"),
        ([str(folder / "images")], str(pin), "model: expected opencv_fisheye"),
        ([str(folder / "images")], str(small), "is 1440 x 1440 px"),
    ]
    for inputs, camera, needle in cases:
        argv = ["calibrate", "laser", *inputs, "--camera", camera, *BOARD_ARGS]
        assert main([*argv, "--out", str(tmp_path / "out.yaml"), "-q"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0], err
    assert not (tmp_path / "out.yaml").exists()
    # grey images: the board is found, the line cannot be: colour is needed
    argv = ["calibrate", "laser", str(grey), "--camera", str(folder / "fisheye.yaml")]
    assert main([*argv, *BOARD_ARGS, "--out", str(tmp_path / "out.yaml"), "-q"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "g.png: the image is grey" in err[0], err
