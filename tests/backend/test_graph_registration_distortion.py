"""The registration_distortion family: the registration camera's radial distortion (k1) as a
calibration variable, sharing the focal's variable (a Cal3Bundler in GTSAM's own SfM factor for
the marker corners; the registrations moved by the front-end's sensitivity to it)."""

from __future__ import annotations

import numpy as np
import pytest
from constructed_survey import Truth, camera_only_config, constructed_survey
from test_graph import factor_jacobians_match_numerical, rand_pose
from test_graph_registration_focal import calibrated_values, camera_jacobians_match_numerical

from tunnelgraph import geometry as geo
from tunnelgraph.backend.graph import solve_graph
from tunnelgraph.backend.graph.factors import calibrated_factor
from tunnelgraph.backend.graph.solve import (
    registration_camera_distort,
    registration_camera_undistort,
)
from tunnelgraph.config import GraphConfig
from tunnelgraph.records import Calibration

pytest.importorskip("gtsam")

KAPPA = 0.01  # the camera's true k1 minus the survey's (normalised plane)
FOCAL = 0.003


def test_the_registration_factor_with_the_distortion_jacobians_through_gtsam() -> None:
    """With the camera a Cal3Bundler (focal and k1; k2 moves nothing), alone and with the
    fisheye correction: every Jacobian against central differences; at the survey's camera the
    error is the factor's without it."""
    import gtsam

    rng = np.random.default_rng(11)
    n = gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, 0.01), np.full(3, 0.05)])
    for _ in range(3):
        cam = gtsam.Cal3Bundler(1.0 + rng.normal(0, 0.01), rng.normal(0, 0.01), 0.0, 0.0, 0.0)
        v = calibrated_values(rng, cam)
        qTp = rand_pose(rng)
        S = rng.normal(0, 0.5, (6, 4))
        Sk = rng.normal(0, 2.0, (6, 1))
        alone = calibrated_factor(n, 0, 1, 3, 4, qTp, None, None, 6, Sk)
        v_no_fish = gtsam.Values(v)
        v_no_fish.erase(5)
        camera_jacobians_match_numerical(alone, v_no_fish, 6, "Cal3Bundler")
        both = calibrated_factor(n, 0, 1, 3, 4, qTp, 5, S, 6, Sk)
        camera_jacobians_match_numerical(both, v, 6, "Cal3Bundler")
        A, _ = both.linearize(v).jacobian()
        assert np.allclose(A[:, -1], 0.0)  # k2
        assert np.linalg.norm(A[:, -2]) > 1e-3  # k1 moves the registration
        plain = calibrated_factor(n, 0, 1, 3, 4, qTp, 5, S)
        v1 = gtsam.Values(v)
        v1.update(6, gtsam.Cal3Bundler(1.0, 0.0, 0.0, 0.0, 0.0))
        assert np.allclose(both.whitenedError(v1), plain.whitenedError(v1), atol=1e-12)
        v2 = gtsam.Values(v)
        v2.erase(6)
        factor_jacobians_match_numerical(plain, v2)
        Ap, _ = plain.linearize(v1).jacobian()
        A1, _ = both.linearize(v1).jacobian()
        assert np.allclose(A1[:, :-3], Ap, atol=1e-9)


def test_the_corner_model_is_gtsams_cal3bundler_and_undistort_inverts_it() -> None:
    """`registration_camera_distort` is what GTSAM's PinholeCamera with a Cal3Bundler
    (f = 1 + focal, k1 = kappa) projects (the model of the corners' SfM factor), and
    `registration_camera_undistort` inverts it to 1e-12."""
    import gtsam

    rng = np.random.default_rng(4)
    x = rng.uniform(-0.9, 0.9, (40, 2))
    for focal, kappa in ((0.004, 0.02), (-0.002, -0.05)):
        K = gtsam.Cal3Bundler(1.0 + focal, kappa, 0.0, 0.0, 0.0)
        cam = gtsam.PinholeCameraCal3Bundler(gtsam.Pose3(), K)
        want = np.array([cam.project(np.r_[xi, 1.0]) for xi in x])
        m = registration_camera_distort(x, focal, kappa)
        assert np.allclose(m, want, atol=1e-12)
        assert np.abs(registration_camera_undistort(m, focal, kappa) - x).max() < 1e-12
        assert np.abs(m - x).max() > 1e-3


def distortion_config(focal: bool, distortion: bool) -> GraphConfig:
    """The constructed survey's graph with the registration camera's intrinsics the only
    calibration variables, their priors wide (0.1: the data's information, not the priors',
    decides them; on this short survey the two are strongly correlated)."""
    return camera_only_config(
        registration_focal={"enabled": focal, "sigma": 0.1},
        registration_distortion={"enabled": distortion, "sigma": 0.1},
    )


def test_focal_and_distortion_are_recovered_together() -> None:
    """The constructed survey measured through the registration camera's focal (+0.3 %) and
    k1 (+0.01): the corners and the ring (seen at radii that change along the cycle) carry
    both, the fisheye's bearings the true depth; refined together the sections come out
    exact and both estimates within 5 %; with the focal alone refined they do not."""
    wTp, data = constructed_survey(Truth(focal=FOCAL, kappa=KAPPA))
    err = {}
    for dist in (False, True):
        sol = solve_graph(data, distortion_config(True, dist))
        d = geo.invert_pose(wTp[sol.frames]) @ sol.poses
        err[dist] = np.abs(d[:, :3, 3]).max()
        if dist:
            cal = sol.calibration
            assert cal is not None
            assert abs(cal.registration_k1 - KAPPA) < 0.05 * KAPPA, cal.registration_k1
            assert abs(cal.registration_focal - FOCAL) < 0.05 * FOCAL, cal.registration_focal
            assert "registration_k1" in sol.info["calibration_pulls"]
    assert err[False] > 5e-3, err
    assert err[True] < 1e-3, err


def test_with_no_camera_error_the_family_leaves_the_solution_alone() -> None:
    wTp, data = constructed_survey(Truth())
    sol = solve_graph(data, distortion_config(True, True))
    cal = sol.calibration
    assert cal is not None and abs(cal.registration_k1) < 1e-5
    d = geo.invert_pose(wTp[sol.frames]) @ sol.poses
    assert np.abs(d[:, :3, 3]).max() < 1e-4


def test_surveys_measured_before_the_sensitivity_hold_the_distortion() -> None:
    """Measurements without `qTp_dqcam` (front-ends before it): the family is off, the focal
    solved as before."""
    from dataclasses import replace

    _, data = constructed_survey(Truth(focal=FOCAL))
    old = replace(data, res=replace(data.res, qTp_dqcam=None))
    a = solve_graph(old, distortion_config(True, True))
    b = solve_graph(old, distortion_config(True, False))
    assert a.calibration is not None and b.calibration is not None
    assert a.calibration.registration_k1 == 0.0
    assert a.calibration.registration_focal == pytest.approx(b.calibration.registration_focal)


def test_the_calibration_round_trips_through_solution_yaml_with_k1() -> None:
    from tunnelgraph.errors import TunnelgraphError

    cal = Calibration(np.eye(4), 1.0, {"measurement": 1.0}, (0.0,) * 4, 0.001, -0.0123)
    back = Calibration.from_dict(cal.to_dict())
    assert back is not None and back.registration_k1 == pytest.approx(-0.0123)
    old = cal.to_dict()
    del old["registration_k1"]  # solutions written before the family
    got = Calibration.from_dict(old)
    assert got is not None and got.registration_k1 == 0.0
    for bad in ("x", float("inf"), True):
        with pytest.raises(TunnelgraphError, match="registration_k1"):
            Calibration.from_dict({**cal.to_dict(), "registration_k1": bad})


def test_the_distortion_uncertainty_reaches_the_sections_marginals() -> None:
    """With the calibration's propagation on, k1's σ is written and the sections' depth σ
    is at least that of the focal alone; the layout carries the Cal3Bundler's three entries
    last and `perturbed` moves k1."""
    from tunnelgraph.backend.graph.propagate import calibration_layout, perturbed

    _, data = constructed_survey(Truth(focal=FOCAL, kappa=KAPPA))
    sig = {}
    for dist in (False, True):
        cfg = distortion_config(True, dist)
        cfg = cfg.model_copy(
            update={
                "calibration": cfg.calibration.model_copy(update={"propagate": True}),
                "marginals": "all",
            }
        )
        sol = solve_graph(data, cfg)
        assert sol.covariances is not None
        sig[dist] = np.sqrt(sol.covariances[:, 5, 5])
        if dist:
            s = sol.info["calibration_sigma"]["registration_k1"]
            assert 0 < s < 0.1  # the data know it better than its prior
    assert np.all(sig[True] >= sig[False] - 1e-9)
    units = ["measurement", "registration"]
    at = calibration_layout(units, 16)
    assert at["registration_focal"] == slice(13, 14)
    assert at["registration_k1"] == slice(14, 15) and at["registration_k2"] == slice(15, 16)
    d = np.zeros(16)
    d[14] = 0.003
    two = Calibration(odometry_scale={u: 1.0 for u in units}, registration_k1=0.01)
    assert perturbed(two, d).registration_k1 == pytest.approx(0.013)
