"""The fisheye_markers family: bearing factors from the section pose to the landmarks' corners."""

from __future__ import annotations

import numpy as np
import pytest

from tunnelgraph import geometry as geo
from tunnelgraph.backend.graph.families import (
    Context,
    Factors,
    GraphInput,
    Keys,
    add_fisheye_markers,
)
from tunnelgraph.config import GraphConfig
from tunnelgraph.records import CycleInfo, MarkerBearings

CORNERS = np.array(  # two markers on the walls, 4 m either side, 0.4 m squares (world)
    [
        [[0.2, 4.0, 0.2], [-0.2, 4.0, 0.2], [-0.2, 4.0, -0.2], [0.2, 4.0, -0.2]],
        [[-0.2, -4.0, 0.2], [0.2, -4.0, 0.2], [0.2, -4.0, -0.2], [-0.2, -4.0, -0.2]],
    ]
)


def solve(true_wTp, start_wTp, with_second_marker_placed=True):
    """X(0) from a loose start, the corners held: the bearings alone place it."""
    import gtsam
    from gtsam.symbol_shorthand import X as Xk

    pTw = geo.invert_pose(true_wTp)
    rays = geo.transform_points(pTw, CORNERS.reshape(-1, 3)).reshape(2, 4, 3)
    rays /= np.linalg.norm(rays, axis=2, keepdims=True)
    fm = MarkerBearings(np.array([0, 0]), np.array([0, 1]), rays, 1e-4)
    data = GraphInput(
        res=None,  # type: ignore[arg-type]  # the family reads no registration
        cycles=(CycleInfo(1, 0, 0),),
        handoff=np.zeros(1, bool),
        odometry={},
        fisheye_markers=fm,
    )
    ctx = Context(data, np.array([0]), {}, {}, [], 30.0, False, Keys.make())
    g, v = Factors(), gtsam.Values()
    v.insert(Xk(0), gtsam.Pose3(start_wTp))
    tight = gtsam.noiseModel.Isotropic.Sigma(3, 1e-9)
    for mid in (0, 1) if with_second_marker_placed else (0,):
        for c in range(4):
            key = gtsam.symbol("l", 4 * mid + c)
            v.insert(key, CORNERS[mid, c])
            g.graph.add(gtsam.PriorFactorPoint3(key, CORNERS[mid, c], tight))
    add_fisheye_markers(g, v, ctx, GraphConfig(robust={"loss": "none"}))
    out = gtsam.LevenbergMarquardtOptimizer(g.graph, v).optimize()
    return out.atPose3(Xk(0)).matrix(), g.counts()


def test_the_bearings_place_the_section_along_the_tunnel() -> None:
    # camera looking along world x (the tunnel axis): z forward = x, x right = -y, y down = -z
    R = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    true = geo.make_pose(R, [0.03, 0.1, -0.05])
    start = geo.make_pose(geo.exp_so3([0.01, -0.02, 0.01]) @ R, [-0.05, 0.0, 0.0])
    got, counts = solve(true, start)
    assert counts == {"fisheye_markers": 8}
    assert np.abs(got[:3, 3] - true[:3, 3]).max() < 1e-6
    assert np.abs(geo.log_so3(got[:3, :3] @ true[:3, :3].T)).max() < 1e-6


def test_a_marker_the_landmarks_did_not_place_gets_no_factor() -> None:
    R = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    true = geo.make_pose(R, [0.0, 0.0, 0.0])
    _, counts = solve(true, true, with_second_marker_placed=False)
    assert counts == {"fisheye_markers": 4}


def test_the_bearings_are_read_from_pixel_surveys_only(tmp_path) -> None:
    """The sample survey's fisheye detections become unit bearings through its fisheye; once
    the front-end has read the survey's media (frontend/media.yaml) they are the simulator's,
    not the frames', and are left out."""
    import shutil

    from tunnelgraph.io.survey import load_survey
    from tunnelgraph.stages import fisheye_marker_bearings

    from conftest import SAMPLE

    root = tmp_path / "s"
    shutil.copytree(SAMPLE, root)
    survey = load_survey(root)
    got = fisheye_marker_bearings(survey)
    det = survey.fisheye_markers
    assert got is not None and det is not None and len(got.id) == len(det) > 0
    assert np.allclose(np.linalg.norm(got.bearings, axis=2), 1.0)
    # back through the camera onto the detected pixels (the FOV mask aside: a noisy corner at
    # the image circle's edge may land just outside it)
    back, _ = survey.measurement_camera.project(got.bearings.reshape(-1, 3))
    assert np.abs(back - det.corners.reshape(-1, 2)).max() < 1e-6
    assert got.sigma == 0.5 / survey.measurement_camera.fx
    (root / "frontend").mkdir()
    (root / "frontend" / "media.yaml").write_text("source: media\n")
    assert fisheye_marker_bearings(survey) is None


@pytest.mark.slow  # the sample survey's front-end (sample_measured, shared) and two graph solves
def test_the_family_in_a_solve_of_the_sample(sample_measured, tmp_path) -> None:
    import yaml

    from tunnelgraph.cli import main

    out = {}
    for on in (False, True):
        cfg = tmp_path / f"{on}.yaml"
        cfg.write_text(yaml.safe_dump({"solve": {"graph": {"fisheye_markers": {"enabled": on}}}}))
        argv = ["solve", str(cfg), "--survey", str(sample_measured), "--method", "graph"]
        assert main([*argv, "--out", str(tmp_path / str(on)), "-q"]) == 0
        out[on] = yaml.safe_load((tmp_path / str(on) / "solution.yaml").read_text())
    assert out[True]["factors"]["fisheye_markers"] > 0
    assert "fisheye_markers" not in out[False]["factors"]
