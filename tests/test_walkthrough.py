"""The README's "Your own survey" walkthrough, run end to end on a rendered survey treated as
real: record (board images for both cameras and the laser, the survey's videos and flight
logs) -> `calibrate camera` x 2 and `calibrate laser` -> `survey init` -> `run`; only then is
the simulator's ground truth moved in, and `evaluate` scores the result.

What a surveyor would do with real hardware, the test does with the simulator: the board
images are rendered through the survey's *true* cameras and laser plane (the hardware), the
survey's frames, logs and mounting come from the simulated flight. Nothing else of the
simulation is read before the evaluation: not its calibration files, not its labels.
"""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
import yaml

from tunnelgraph.calibrate.boards import BoardSpec
from tunnelgraph.calibrate.intrinsics import params_of
from tunnelgraph.calibrate.laser import tilts_deg
from tunnelgraph.cli import main
from tunnelgraph.io.media import read_calibration
from tunnelgraph.io.survey import load_survey, load_truth
from tunnelgraph.sim.boards import (
    BoardLaser,
    BoardLook,
    board_albedo,
    calibration_poses,
    laser_board_poses,
    render_board,
)
from tunnelgraph.survey_init.segment import boundary_errors

from conftest import TINY_RENDERED

pytestmark = pytest.mark.slow

BOARD = BoardSpec("charuco", (9, 7), 0.04, 0.03, "DICT_5X5_100")
BOARD_ARGS = ["--squares", "9x7", "--square-size", "0.04", "--marker-size", "0.03"]
BOARD_ARGS += ["--dictionary", "DICT_5X5_100"]
# a coarser board for the laser at the tiny survey's quarter resolution (small markers leave
# white around them for the line)
LASER_BOARD = BoardSpec("charuco", (6, 5), 0.1, 0.06, "DICT_4X4_50")
LASER_ARGS = ["--squares", "6x5", "--square-size", "0.1", "--marker-size", "0.06"]
LASER_ARGS += ["--dictionary", "DICT_4X4_50"]


def _record(sim, root):
    """The surveyor's recordings: board images of each camera, the laser line on a board."""
    truth = load_truth(sim)
    rng = np.random.default_rng(18)
    cams = {
        "measurement": (truth.measurement_camera, 20),
        "registration": (truth.registration_camera, 30),
    }
    albedo = board_albedo(BOARD)
    for name, (cam, n) in cams.items():
        folder = root / f"{name}_board"
        folder.mkdir(parents=True)
        for i, cTb in enumerate(calibration_poses(cam, BOARD, n, rng)):
            cv2.imwrite(
                str(folder / f"{i:02d}.png"), render_board(cam, cTb, BOARD, rng, albedo=albedo)
            )
    folder = root / "laser_board"
    folder.mkdir()
    albedo = board_albedo(LASER_BOARD)
    cam = truth.measurement_camera
    look = BoardLook(light_dn=110.0)
    poses = laser_board_poses(cam, LASER_BOARD, truth.laser, 20, rng, distance_m=(0.5, 0.65))
    for i, cTb in enumerate(poses):
        img = render_board(cam, cTb, LASER_BOARD, rng, look, albedo, BoardLaser(truth.laser))
        cv2.imwrite(str(folder / f"{i:02d}.png"), img)
    return truth


def test_your_own_survey_end_to_end(rendered_tiny, tmp_path):
    sim = rendered_tiny
    rec = tmp_path / "record"
    truth = _record(sim, rec)
    cal = tmp_path / "calibration"

    # 1. calibrate: both cameras from board images, then the laser through the fisheye's
    fish = ["--model", "fisheye", "--fov-deg", str(truth.measurement_camera.fov_deg)]
    argv = ["calibrate", "camera", str(rec / "measurement_board"), *fish, *BOARD_ARGS]
    assert main([*argv, "--out", str(cal / "measurement.yaml"), "-q"]) == 0
    argv = ["calibrate", "camera", str(rec / "registration_board"), "--model", "pinhole"]
    assert main([*argv, *BOARD_ARGS, "--out", str(cal / "registration.yaml"), "-q"]) == 0
    argv = [
        "calibrate",
        "laser",
        str(rec / "laser_board"),
        "--camera",
        str(cal / "measurement.yaml"),
    ]
    assert main([*argv, *LASER_ARGS, "--out", str(cal / "laser.yaml"), "-q"]) == 0
    for name, model, true_cam in (
        ("measurement", "opencv_fisheye", truth.measurement_camera),
        ("registration", "opencv_pinhole", truth.registration_camera),
    ):
        err = params_of(read_calibration(cal / f"{name}.yaml", model)) - params_of(true_cam)
        assert abs(err[0]) < 5e-4 * true_cam.fx and np.hypot(err[2], err[3]) < 0.3, name
    laser = yaml.safe_load((cal / "laser.yaml").read_text())
    fit = laser["calibration"]
    tx, ty = tilts_deg(np.array(truth.laser.normal))
    # the targets (0.01 deg, 0.3 mm) are for the paper's full-resolution fisheye; this
    # one has a quarter of its pixels across, so four times the angle per pixel
    assert abs(fit["tilt_x_deg"] - tx) < 0.04 and abs(fit["tilt_y_deg"] - ty) < 0.04
    assert abs(laser["laser_plane"]["offset"] - truth.laser.offset) < 1.2e-3

    # 2. survey init: the videos, the logs, the calibrations and a rig file (what the user
    # knows: the laser plane just calibrated, the mountings, the markers)
    manifest = yaml.safe_load((sim / "survey.yaml").read_text())
    rig = tmp_path / "rig.yaml"
    rig.write_text(
        yaml.safe_dump(
            {
                "laser_plane": laser["laser_plane"],
                "extrinsics": manifest["extrinsics"],
                "landmarks": manifest["landmarks"],
            }
        )
    )
    survey = tmp_path / "my_survey"
    argv = ["survey", "init", "--rig", str(rig), "--out", str(survey), "-q"]
    for c in ("measurement", "registration"):
        argv += [f"--{c}", str(sim / "media" / c), f"--{c}-calibration", str(cal / f"{c}.yaml")]
        argv += [f"--{c}-log", str(sim / "telemetry" / f"{c}.tlog")]
    assert main(argv) == 0
    mine, labels = load_survey(survey), load_survey(sim)
    assert len(mine.cycles) == len(labels.cycles)
    assert boundary_errors(mine.cycles, labels.cycles).max() <= labels.fps  # within 1 s

    # 3. run: front-end on the frames, every method, exports, report
    cfg = yaml.safe_load(TINY_RENDERED.read_text())
    cfg["survey"] = str(survey)
    cfg.setdefault("frontend", {})["workers"] = 1
    run_cfg = tmp_path / "run.yaml"
    run_cfg.write_text(yaml.safe_dump(cfg))
    out = tmp_path / "run"
    assert main(["run", str(run_cfg), "--out", str(out), "-q"]) == 0
    assert (out / "report" / "report.html").is_file()

    # 4. only now the truth: evaluate every method against it
    shutil.copytree(sim / "ground_truth", survey / "ground_truth")
    for method in ("none", "sequential", "graph"):
        res = out / method
        assert (res / "cloud.las").is_file() and (res / "poses.tum").is_file()
        assert (
            main(["evaluate", str(run_cfg), "--survey", str(survey), "--result", str(res), "-q"])
            == 0
        )
        m = json.loads((res / "metrics.json").read_text())
        assert m["frames_with_pose"] >= 0.7 * sum(
            c.last_frame - c.first_frame + 1 for c in mine.cycles
        )
        # sanity, not accuracy (that is the benchmarks'): a 10 m survey is placed to decimetres
        for axis in ("lateral", "vertical", "axial"):
            assert m["checkpoint_error_mm"][axis]["max"] < 300.0
