"""The registration_focal family: the registration camera's focal length as a calibration
variable (a Cal3f in GTSAM's own SfM factor for the marker corners; the registrations moved by
`factors.focal_sensitivity`)."""

from __future__ import annotations

import numpy as np
import pytest
from constructed_survey import Truth, camera_only_config, constructed_survey
from test_graph import factor_jacobians_match_numerical, rand_pose

from tunnelgraph import geometry as geo
from tunnelgraph.backend.graph import solve_graph
from tunnelgraph.backend.graph.factors import (
    calibrated_factor,
    focal_prior_factor,
    focal_sensitivity,
)
from tunnelgraph.config import GraphConfig
from tunnelgraph.records import Calibration

pytest.importorskip("gtsam")

EPS = 0.004  # the registration camera's true focal / the survey's - 1


def test_the_focal_sensitivity_moves_the_depth_in_the_camera_frame() -> None:
    """qTp Exp(S_f e) = (R, (x, y, z (1 + e))) to first order in e, for any rotation."""
    import gtsam

    rng = np.random.default_rng(1)
    for _ in range(4):
        qTp = geo.make_pose(geo.exp_so3(rng.normal(0, 0.3, 3)), [0.3, -0.2, 9.0])
        e = 1e-5
        got = qTp @ gtsam.Pose3.Expmap(e * focal_sensitivity(qTp)).matrix()
        want = qTp.copy()
        want[2, 3] *= 1 + e
        assert np.allclose(got[:3, :3], qTp[:3, :3], atol=1e-12)
        assert np.abs(got[:3, 3] - want[:3, 3]).max() < 1e-9
    stacked = focal_sensitivity(np.stack([qTp, qTp]))
    assert stacked.shape == (2, 6) and np.allclose(stacked[1], focal_sensitivity(qTp))


def camera_jacobians_match_numerical(factor, values, key, kind="Cal3f", eps=1e-6) -> None:
    """The factor's Jacobian by the registration camera's variable at `key` (its last key, a
    GTSAM `kind`: Cal3f or Cal3Bundler, whose last dim() columns these are) against central
    differences along each of its tangent directions (`retract`)."""
    import gtsam

    A, _ = factor.linearize(values).jacobian()
    c0 = getattr(values, f"at{kind}")(key)
    m = c0.dim()
    for j in range(m):
        out = []
        for sgn in (1, -1):
            d = np.zeros(m)
            d[j] = sgn * eps
            v = gtsam.Values(values)
            v.update(key, c0.retract(d))
            out.append(factor.whitenedError(v))
        num = (out[0] - out[1]) / (2 * eps)
        assert np.allclose(A[:, A.shape[1] - m + j], num, atol=1e-5), (j, num)


def calibrated_values(rng, camera):  # type: ignore[no-untyped-def]
    """Random values of a calibrated registration factor's keys: R 0, X 1, B 3, s 4, the
    fisheye correction 5, the registration camera `camera` 6."""
    import gtsam

    v = gtsam.Values()
    for k in range(2):
        v.insert(k, gtsam.Pose3(rand_pose(rng)))
    v.insert(3, gtsam.Pose3(rand_pose(rng, 0.05, 0.1)))
    v.insert(4, np.array([1.03]))
    v.insert(5, rng.normal(0, 0.01, 4))
    v.insert(6, camera)
    return v


def test_the_registration_factor_with_the_focal_jacobians_through_gtsam() -> None:
    """With the focal alone and with the fisheye correction too: every Jacobian against
    central differences; at f = 1 the error is the factor's without the focal."""
    import gtsam

    rng = np.random.default_rng(8)
    n = gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, 0.01), np.full(3, 0.05)])
    for _ in range(3):
        v = calibrated_values(rng, gtsam.Cal3f(1.0 + rng.normal(0, 0.01), 0.0, 0.0))
        qTp = rand_pose(rng)
        S = rng.normal(0, 0.5, (6, 4))
        with_focal = calibrated_factor(n, 0, 1, 3, 4, qTp, None, None, 6)
        v_no_fish = gtsam.Values(v)
        v_no_fish.erase(5)
        camera_jacobians_match_numerical(with_focal, v_no_fish, 6)
        both = calibrated_factor(n, 0, 1, 3, 4, qTp, 5, S, 6)
        camera_jacobians_match_numerical(both, v, 6)
        # the Pose3 / Vector blocks: the focal's column(s) checked above, the rest here
        A, _ = both.linearize(v).jacobian()
        plain = calibrated_factor(n, 0, 1, 3, 4, qTp, 5, S)
        v1 = gtsam.Values(v)
        v1.update(6, gtsam.Cal3f(1.0, 0.0, 0.0))
        assert np.allclose(both.whitenedError(v1), plain.whitenedError(v1), atol=1e-12)
        v2 = gtsam.Values(v)
        v2.erase(6)
        factor_jacobians_match_numerical(plain, v2)
        Ap, _ = plain.linearize(v1).jacobian()
        A1, _ = both.linearize(v1).jacobian()
        assert np.allclose(A1[:, :-1], Ap, atol=1e-9)
    prior = focal_prior_factor(gtsam.noiseModel.Isotropic.Sigma(1, 0.005), 6)
    camera_jacobians_match_numerical(prior, v, 6)
    assert np.isclose(prior.error(v), 0.5 * ((v.atCal3f(6).fx() - 1.0) / 0.005) ** 2)


def focal_survey(eps: float):
    """The constructed survey (`constructed_survey`) whose only error is the registration
    camera's focal: 1 + eps times the survey's."""
    return constructed_survey(Truth(focal=eps))


def focal_config(on: bool) -> GraphConfig:
    """The constructed survey's graph with the focal the only calibration variable."""
    return camera_only_config(registration_focal={"enabled": on})


def test_the_focal_is_recovered_where_the_fisheye_measures_the_markers() -> None:
    """The registration camera's 0.4 % focal error shortens every depth it measures; the
    fisheye's bearings to the same markers are metric in depth, so the graph estimates the
    focal and the sections come out exact; held at the survey's focal they do not."""
    wTp, data = focal_survey(EPS)
    err = {}
    for on in (False, True):
        sol = solve_graph(data, focal_config(on))
        # the solution's frame Q_1 is the world here (the registration camera's first hover)
        d = geo.invert_pose(wTp[sol.frames]) @ sol.poses
        err[on] = np.abs(d[:, :3, 3]).max()
        if on:
            assert sol.calibration is not None
            assert abs(sol.calibration.registration_focal - EPS) < 0.05 * EPS
            assert "registration_focal" in sol.info["calibration_pulls"]
    assert err[False] > 0.01, err
    assert err[True] < 1e-3, err


def test_with_no_focal_error_the_family_leaves_the_solution_alone() -> None:
    wTp, data = focal_survey(0.0)
    sol = solve_graph(data, focal_config(True))
    assert sol.calibration is not None and abs(sol.calibration.registration_focal) < 1e-5
    d = geo.invert_pose(wTp[sol.frames]) @ sol.poses
    assert np.abs(d[:, :3, 3]).max() < 1e-4


def test_the_calibration_round_trips_through_solution_yaml_with_the_focal() -> None:
    from tunnelgraph.errors import TunnelgraphError

    cal = Calibration(np.eye(4), 1.001, {"measurement": 1.0}, (0.0, 0.0, 0.0, 0.0), 0.0023)
    back = Calibration.from_dict(cal.to_dict())
    assert back is not None and back.registration_focal == pytest.approx(0.0023)
    old = cal.to_dict()
    del old["registration_focal_rel"]  # solutions written before the family
    got = Calibration.from_dict(old)
    assert got is not None and got.registration_focal == 0.0
    with pytest.raises(TunnelgraphError, match="registration_focal_rel"):
        Calibration.from_dict({**cal.to_dict(), "registration_focal_rel": "x"})
    with pytest.raises(TunnelgraphError, match="registration_focal_rel"):
        Calibration.from_dict({**cal.to_dict(), "registration_focal_rel": float("nan")})


def test_the_focal_uncertainty_reaches_the_sections_marginals() -> None:
    """With the calibration's propagation on, the focal's σ is written and widens the
    sections' depth σ (a focal error scales every registered depth); the calibration layout
    carries it last."""
    from tunnelgraph.backend.graph.propagate import calibration_layout, perturbed

    _, data = focal_survey(EPS)
    sig = {}
    for prop in (False, True):
        cfg = focal_config(True).model_copy(
            update={
                "calibration": focal_config(True).calibration.model_copy(
                    update={"propagate": prop}
                ),
                "marginals": "all",
            }
        )
        sol = solve_graph(data, cfg)
        assert sol.covariances is not None
        sig[prop] = np.sqrt(sol.covariances[:, 5, 5])  # P's z: along the tunnel here
        if prop:
            s = sol.info["calibration_sigma"]["registration_focal_rel"]
            assert 0 < s < 0.005  # the data know it better than its prior
    assert np.all(sig[True] >= sig[False] - 1e-12) and np.any(sig[True] > 1.05 * sig[False])
    units = ["measurement", "registration"]
    assert "registration_focal" not in calibration_layout(units, 13)
    assert calibration_layout(units, 14)["registration_focal"] == slice(13, 14)
    d = np.zeros(14)
    d[13] = 0.001
    two = Calibration(odometry_scale={u: 1.0 for u in units})
    assert perturbed(two, d).registration_focal == pytest.approx(0.001)
