"""`tunnelgraph calibrate camera`: the file it writes is the survey format's calibration file
(read back by our reader and by OpenCV's FileStorage), equal to the library's fit; every bad
input is one line naming it and exit code 2, before any image is decoded."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from tunnelgraph.calibrate.boards import BoardSpec, detect_board
from tunnelgraph.calibrate.intrinsics import calibrate_intrinsics, params_of
from tunnelgraph.cli import main
from tunnelgraph.io.media import read_calibration

from conftest import shared_file

TUTORIAL = ["--squares", "5x7", "--square-size", "0.04", "--marker-size", "0.02"]
TUTORIAL += ["--dictionary", "DICT_6X6_250"]


def _images() -> list[str]:
    return [str(shared_file("markers", f"img_0{i}.jpg")) for i in range(4)]


def test_cli_writes_the_calibration_the_survey_reads(tmp_path, caplog):
    out = tmp_path / "cal" / "registration.yaml"
    rc = main(
        ["calibrate", "camera", *_images(), "--model", "pinhole", *TUTORIAL, "-q"]
        + ["--out", str(out)]
    )
    assert rc == 0
    cam = read_calibration(out, "opencv_pinhole")
    spec = BoardSpec("charuco", (5, 7), 0.04, 0.02, "DICT_6X6_250")
    views = [detect_board(cv2.imread(p), spec, p) for p in _images()]
    lib = calibrate_intrinsics([v for v in views if v is not None], spec, "pinhole", 640, 480)
    np.testing.assert_allclose(params_of(cam), params_of(lib.camera), rtol=1e-12)
    fs = cv2.FileStorage(str(out), cv2.FILE_STORAGE_READ)  # OpenCV's own reader
    np.testing.assert_allclose(fs.getNode("camera_matrix").mat()[0, 0], lib.camera.fx)
    np.testing.assert_allclose(fs.getNode("std_deviations").mat().ravel(), lib.sigma)
    assert fs.getNode("avg_reprojection_error").real() == pytest.approx(lib.rms_px)
    assert fs.getNode("n_views").real() == 4
    assert "only 4 views" in fs.getNode("warnings").string()
    fs.release()


def test_cli_reads_a_video(tmp_path):
    """The same four photographs as a video: every frame is a view."""
    video = tmp_path / "board.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 5.0, (640, 480))
    for p in _images():
        w.write(cv2.imread(p))
    w.release()
    out = tmp_path / "cal.yaml"
    rc = main(
        ["calibrate", "camera", str(video), "--model", "pinhole", *TUTORIAL, "-q"]
        + ["--out", str(out)]
    )
    assert rc == 0
    fs = cv2.FileStorage(str(out), cv2.FILE_STORAGE_READ)
    assert fs.getNode("n_views").real() == 4
    assert fs.getNode("avg_reprojection_error").real() < 0.5  # MJPG re-encoding adds little
    fs.release()


@pytest.mark.parametrize(
    "change, needle",
    [
        (dict(inputs=["missing_dir/"]), "missing_dir: media not found"),
        (dict(model="fisheye"), "--fov-deg"),
        (dict(extra=["--fix", "k4"]), "--fix: 'k4'"),
        (dict(extra=["--every", "0"]), "--every"),
        (dict(squares="5by7"), "--squares"),
        (dict(marker="0.05"), "marker size"),
        (dict(out="cal.txt"), ".yaml"),
        (dict(out="/proc/cal.yaml"), "not writable"),
        (dict(inputs=["singlemarkers"]), "show the board"),
    ],
)
def test_bad_inputs_fail_in_one_line(tmp_path, capsys, change, needle):
    inputs = _images()
    if change.get("inputs") == ["singlemarkers"]:
        inputs = [str(shared_file("markers", "singlemarkersoriginal.jpg"))]
    elif "inputs" in change:
        inputs = [str(tmp_path / p) for p in change["inputs"]]
    out = change.get("out", "cal.yaml")
    out = out if out.startswith("/") else str(tmp_path / out)
    argv = ["calibrate", "camera", *inputs, "--model", change.get("model", "pinhole")]
    argv += ["--squares", change.get("squares", "5x7"), "--square-size", "0.04"]
    argv += ["--marker-size", change.get("marker", "0.02"), "--dictionary", "DICT_6X6_250"]
    argv += [*change.get("extra", []), "--out", out, "-q"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err
    assert not (tmp_path / "cal.yaml").exists()
