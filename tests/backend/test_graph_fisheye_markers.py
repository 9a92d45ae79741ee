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
    assert got.sigma == 0.5 / survey.measurement_camera.fx  # CORNER_SIGMA_PX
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


def test_calibrated_bearing_jacobians_match_numerical_derivatives() -> None:
    import gtsam

    from tunnelgraph.backend.graph.factors import calibrated_bearing_error

    rng = np.random.default_rng(2)
    for _ in range(4):
        X = geo.make_pose(geo.exp_so3(rng.normal(0, 0.3, 3)), rng.normal(0, 1, 3))
        pt = rng.normal(0, 3, 3)
        p = X[:3, :3].T @ (pt - X[:3, 3])
        b0 = p / np.linalg.norm(p) + rng.normal(0, 0.01, 3)
        b0 /= np.linalg.norm(b0)
        J, c = rng.normal(0, 0.1, (3, 4)), rng.normal(0, 0.01, 4)
        _, (JX, Jp, Jc) = calibrated_bearing_error(X, pt, c, b0, J)

        def f(X_, p_, c_, b0=b0, J=J):
            return calibrated_bearing_error(X_, p_, c_, b0, J, False)[0]

        eps = 1e-6
        nX, nP, nC = np.zeros((2, 6)), np.zeros((2, 3)), np.zeros((2, 4))
        for j in range(6):
            d = np.zeros(6)
            d[j] = eps
            up, dn = gtsam.Pose3.Expmap(d).matrix(), gtsam.Pose3.Expmap(-d).matrix()
            nX[:, j] = (f(X @ up, pt, c) - f(X @ dn, pt, c)) / (2 * eps)
        for j in range(3):
            d = np.zeros(3)
            d[j] = eps
            nP[:, j] = (f(X, pt + d, c) - f(X, pt - d, c)) / (2 * eps)
        for j in range(4):
            d = np.zeros(4)
            d[j] = eps
            nC[:, j] = (f(X, pt, c + d) - f(X, pt, c - d)) / (2 * eps)
        assert np.allclose(JX, nX, atol=1e-8)
        assert np.allclose(Jp, nP, atol=1e-8)
        assert np.allclose(Jc, nC, atol=1e-8)


def test_without_a_correction_it_measures_what_gtsams_bearing_factor_measures() -> None:
    """Same zero, and the same error to first order (the two use different 2D charts of the
    sphere only in their signs and axes: the norms agree)."""
    import gtsam

    from tunnelgraph.backend.graph.factors import calibrated_bearing_error

    X = geo.make_pose(geo.exp_so3([0.1, 0.2, -0.1]), [0.5, 0.2, 0.1])
    pt = np.array([2.0, 3.0, 4.0])
    p = X[:3, :3].T @ (pt - X[:3, 3])
    exact = p / np.linalg.norm(p)
    zero = np.zeros((3, 4))
    assert np.abs(calibrated_bearing_error(X, pt, np.zeros(4), exact, zero, False)[0]).max() < 1e-12
    b0 = geo.exp_so3([1e-3, 0.0, 2e-3]) @ exact
    nat = gtsam.BearingFactor3D(1, 2, gtsam.Unit3(b0), gtsam.noiseModel.Unit.Create(2))
    v = gtsam.Values()
    v.insert(1, gtsam.Pose3(X))
    v.insert(2, pt)
    mine = calibrated_bearing_error(X, pt, np.zeros(4), b0, zero, False)[0]
    assert np.linalg.norm(mine) == pytest.approx(np.linalg.norm(nat.unwhitenedError(v)), rel=1e-3)


def test_corrected_bearings_are_the_corrected_fisheyes_to_first_order(tmp_path) -> None:
    import shutil

    from tunnelgraph.backend.graph.solve import corrected_bearings
    from tunnelgraph.cameras import fisheye_with
    from tunnelgraph.io.survey import load_survey
    from tunnelgraph.stages import fisheye_marker_bearings

    from conftest import SAMPLE

    root = tmp_path / "s"
    shutil.copytree(SAMPLE, root)
    survey = load_survey(root)
    fm = fisheye_marker_bearings(survey)
    assert fm is not None and fm.dcam is not None
    c = np.array([5e-4, 0.3, -0.2, 2e-4])  # relative focal, cx px, cy px, k1
    got = corrected_bearings(fm, c).bearings.reshape(-1, 3)
    det = survey.fisheye_markers
    assert det is not None
    want = fisheye_with(survey.measurement_camera, c).unproject(det.corners.reshape(-1, 2))
    moved = np.degrees(np.arccos(np.clip(np.sum(fm.bearings.reshape(-1, 3) * want, 1), -1, 1)))
    left = np.degrees(np.arccos(np.clip(np.sum(got * want, 1), -1, 1)))
    assert moved.max() > 0.02  # the correction matters
    assert left.max() < 0.01 * moved.max()  # and the first order takes out 99 % of it
