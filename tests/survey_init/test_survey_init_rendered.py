"""`tunnelgraph survey init` on a rendered survey treated as real: only its frames, flight logs
and calibration files go in (plus a rig file with the manifest's assumed laser plane, mountings
and markers, what a user knows); the simulator's labels are the truth to compare with."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from tunnelgraph.cli import main
from tunnelgraph.io.survey import load_survey
from tunnelgraph.survey_init.segment import boundary_errors

from conftest import ROOT

CONFIG = ROOT / "configs" / "sim" / "tiny_rendered.yaml"

# The survey is rendered once (~45 s); the front-end then runs on the frames: slow.
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def rendered(rendered_tiny, tmp_path_factory):
    root = tmp_path_factory.mktemp("rendered")
    sim = rendered_tiny
    m = yaml.safe_load((sim / "survey.yaml").read_text())
    rig = root / "rig.yaml"
    rig.write_text(yaml.safe_dump({k: m[k] for k in ("laser_plane", "extrinsics", "landmarks")}))
    return sim, rig


def _args(sim, rig, out, logs: bool):
    args = ["survey", "init", "--rig", str(rig), "--out", str(out), "-q"]
    for c in ("measurement", "registration"):
        args += [f"--{c}", str(sim / "media" / c)]
        args += [f"--{c}-calibration", str(sim / "media" / f"{c}.yaml")]
        if logs:
            args += [f"--{c}-log", str(sim / "telemetry" / f"{c}.tlog")]
    return args


@pytest.mark.parametrize("logs", [True, False], ids=["with logs", "frames only"])
def test_segmentation_matches_the_simulators_labels(rendered, tmp_path, logs, caplog):
    sim, rig = rendered
    out = tmp_path / "survey"
    with caplog.at_level("INFO", logger="tunnelgraph"):
        assert main(_args(sim, rig, out, logs)) == 0
    truth, got = load_survey(sim), load_survey(out)
    printed = caplog.text
    assert f"{len(truth.cycles)} cycles, {len(truth.cycles) - 1} hand-offs" in printed
    # every hand-off found, every cycle and hand-off boundary within 1 s of the labels
    assert boundary_errors(got.cycles, truth.cycles).max() <= truth.fps
    np.testing.assert_array_equal(got.frames.time, truth.frames.time)
    # the blink states: the measurement camera's laser-on frames as simulated, but for frames
    # next to a switch (the exposure sees the laser part of the time)
    on = truth.frames.laser_on
    near_switch = np.zeros(on.size, bool)
    for k in np.flatnonzero(on[1:] != on[:-1]):
        near_switch[max(0, k - 1) : k + 3] = True
    near_switch[:2] = True  # the first frame's exposure straddles the survey's start
    wrong = np.flatnonzero(got.frames.laser_on != on)
    assert np.all(near_switch[wrong]), wrong
    rec = yaml.safe_load((out / "survey_init.yaml").read_text())
    assert rec["motion_sources"]["registration"] == ("telemetry" if logs else "image motion")
    delay = yaml.safe_load((sim / "ground_truth" / "config.resolved.yaml").read_text())
    delay_s = delay["simulation"]["render"]["registration_delay_s"]
    assert abs(rec["sync"]["registration_offset_s"] + delay_s) <= 1.0 / truth.fps
    if logs:  # the logs' clocks found by correlation with the image motion
        true_offsets = yaml.safe_load((sim / "ground_truth" / "truth.yaml").read_text())
        for uav, v in rec["telemetry_clock_offset_s"].items():
            assert abs(v["offset_s"] - true_offsets["clock_offset_s"][uav]) <= 0.2


def test_frontend_and_solve_accept_the_survey(rendered, tmp_path):
    sim, rig = rendered
    out = tmp_path / "survey"
    assert main(_args(sim, rig, out, True)) == 0
    assert main(["frontend", str(CONFIG), "--survey", str(out), "--workers", "1", "-q"]) == 0
    res = tmp_path / "none"
    assert (
        main(
            [
                "solve",
                str(CONFIG),
                "--survey",
                str(out),
                "--method",
                "none",
                "--out",
                str(res),
                "-q",
            ]
        )
        == 0
    )
    with np.load(res / "poses.npz") as z:
        frames = z["frames"]
    s = load_survey(out)
    # most of every cycle's sections have a pose
    for c in s.cycles:
        inside = (frames >= c.first_frame) & (frames <= c.last_frame)
        assert inside.sum() >= 0.5 * (c.last_frame - c.first_frame + 1)
