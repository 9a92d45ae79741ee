"""The joint graph (first slice, native GTSAM factors) on constructed cases."""

import numpy as np
import pytest
from test_sequential import survey_case

from tunnelgraph import geometry as geo
from tunnelgraph.backend.graph import GraphInput, solve_graph
from tunnelgraph.backend.graph.families import compose_relative
from tunnelgraph.backend.sequential import solve_none
from tunnelgraph.config import GraphConfig
from tunnelgraph.records import FrontendResult, Odometry

pytest.importorskip("gtsam")


def exact_odometry(T: np.ndarray, sig_rot=1e-3, sig_t=1e-3) -> Odometry:
    rel = np.stack([geo.invert_pose(T[i]) @ T[i + 1] for i in range(len(T) - 1)])
    cov = np.tile(np.diag(np.r_[np.full(3, sig_rot**2), np.full(3, sig_t**2)]), (len(rel), 1, 1))
    return Odometry(rel, cov, np.ones(len(rel), bool))


def case(bend_deg=0.0):
    wTp, q1Tq2, res, _, cycles = survey_case(bend_deg=bend_deg)
    wTq = np.stack([np.eye(4)] * 10 + [q1Tq2] * 10)
    return wTp, wTq, res, cycles


def test_compose_relative_is_the_product_with_propagated_covariance():
    rng = np.random.default_rng(0)
    T = np.stack(
        [geo.make_pose(geo.exp_so3(rng.normal(0, 0.1, 3)), rng.normal(0, 1, 3)) for _ in range(5)]
    )
    od = exact_odometry(T, 0.01, 0.02)
    rel, cov = compose_relative(od, 1, 4)
    assert np.allclose(rel, geo.invert_pose(T[1]) @ T[4], atol=1e-12)
    assert cov.shape == (6, 6) and np.all(np.linalg.eigvalsh(cov) > 0)
    # identity steps: the covariances simply add
    still = Odometry(np.tile(np.eye(4), (3, 1, 1)), od.cov[:3], np.ones(3, bool))
    assert np.allclose(compose_relative(still, 0, 3)[1], 3 * od.cov[0])
    gap = Odometry(od.T, od.cov, np.array([True, False, True, True]))
    assert compose_relative(gap, 0, 3) is None


def test_without_odometry_the_graph_is_the_chaining():
    _, _, res, cycles = case()
    sol = solve_graph(GraphInput(res, cycles, np.zeros(20, bool), {}), GraphConfig())
    ref = solve_none(res, cycles)
    assert np.array_equal(sol.frames, ref.frames)
    assert np.allclose(sol.poses, ref.poses, atol=1e-6)
    assert sol.covariances is not None and sol.covariances.shape == (20, 6, 6)


def test_odometry_straightens_the_bend_of_one_bad_registration():
    """The joint registration of cycle 2 is tilted by 1.5 deg; exact telemetry of both UAVs
    across the joint outvotes it (chaining alone cannot)."""
    wTp, wTq, res, cycles = case(bend_deg=1.5)
    od = {"measurement": exact_odometry(wTp), "registration": exact_odometry(wTq)}
    sol = solve_graph(GraphInput(res, cycles, np.zeros(20, bool), od), GraphConfig())
    ref = solve_none(res, cycles)
    far = list(sol.frames).index(19)
    e_graph = np.linalg.norm((geo.invert_pose(wTp[19]) @ sol.poses[far])[:3, 3])
    e_none = np.linalg.norm((geo.invert_pose(wTp[19]) @ ref.poses[far])[:3, 3])
    assert e_none > 0.01 and e_graph < 1e-3


def test_a_gross_outlier_registration_is_down_weighted_by_the_robust_loss():
    wTp, wTq, res, cycles = case()
    qTp = res.qTp.copy()
    qTp[15] = qTp[15] @ geo.make_pose(geo.rot_x(np.radians(10)), [0.5, 0.0, 0.0])
    cov = np.tile(np.diag([0.003**2] * 3 + [0.01**2] * 3), (20, 1, 1))  # a realistic 0.2 deg, 1 cm
    bad = FrontendResult(**{**res.__dict__, "qTp": qTp, "qTp_cov": cov})
    od = {"measurement": exact_odometry(wTp, 1e-3, 2e-3), "registration": exact_odometry(wTq)}
    err = {}
    for loss in ("none", "huber"):
        s = GraphConfig(robust={"loss": loss}, marginals=False)
        sol = solve_graph(GraphInput(bad, cycles, np.zeros(20, bool), od), s)
        d = geo.invert_pose(wTp[sol.frames]) @ sol.poses
        err[loss] = np.linalg.norm(d[:, :3, 3], axis=1).max()
    assert err["none"] > 0.01  # the outlier drags its neighbours with a Gaussian loss
    assert err["huber"] < 0.5 * err["none"]


def numerical_jacobians(f, poses, eps=1e-6):
    """Central differences of f(poses) w.r.t. right perturbations Exp(d) of each pose."""
    import gtsam

    out = []
    for k in range(len(poses)):
        J = np.zeros((6, 6))
        for j in range(6):
            d = np.zeros(6)
            d[j] = eps
            plus = list(poses)
            minus = list(poses)
            plus[k] = poses[k] @ gtsam.Pose3.Expmap(d).matrix()
            minus[k] = poses[k] @ gtsam.Pose3.Expmap(-d).matrix()
            J[:, j] = (f(*plus) - f(*minus)) / (2 * eps)
        out.append(J)
    return out


def rand_pose(rng, s_rot=0.5, s_t=2.0):
    return geo.make_pose(geo.exp_so3(rng.normal(0, s_rot, 3)), rng.normal(0, s_t, 3))


def test_calibrated_registration_jacobians_match_numerical_derivatives():
    import gtsam

    from tunnelgraph.backend.graph.factors import calibrated_registration_error

    rng = np.random.default_rng(3)
    for _ in range(5):
        qTp, R, X, B = rand_pose(rng), rand_pose(rng), rand_pose(rng), rand_pose(rng, 0.05, 0.1)
        s = 1.0 + rng.normal(0, 0.05)
        e, J = calibrated_registration_error(qTp, R, X, B, s)
        D = np.linalg.inv(R) @ X @ B
        D[:3, 3] *= s
        assert np.allclose(e, gtsam.Pose3.Logmap(gtsam.Pose3(np.linalg.inv(qTp) @ D)), atol=1e-12)
        num = numerical_jacobians(
            lambda r, x, b, m=qTp, s=s: calibrated_registration_error(m, r, x, b, s, False)[0],
            [R, X, B],
        )
        h = 1e-6
        num.append(
            (
                calibrated_registration_error(qTp, R, X, B, s + h, False)[0]
                - calibrated_registration_error(qTp, R, X, B, s - h, False)[0]
            ).reshape(6, 1)
            / (2 * h)
        )
        for a, n in zip(J, num, strict=True):
            assert a.shape == n.shape and np.allclose(a, n, atol=1e-6), np.abs(a - n).max()


def test_registration_with_the_fisheye_correction_jacobians_match_numerical_derivatives():
    """e = Log((qTp Exp(S c))^-1 S_s(R^-1 X B)): its value, and its five Jacobians (R, X, B,
    s, c) against central differences; with c = 0 the first four are those without it."""
    import gtsam

    from tunnelgraph.backend.graph.factors import calibrated_registration_error

    rng = np.random.default_rng(5)
    for _ in range(5):
        qTp, R, X, B = rand_pose(rng), rand_pose(rng), rand_pose(rng), rand_pose(rng, 0.05, 0.1)
        s = 1.0 + rng.normal(0, 0.05)
        S = rng.normal(0, 0.5, (6, 4))
        c = rng.normal(0, 0.05, 4)
        e, J = calibrated_registration_error(qTp, R, X, B, s, True, S, c)
        D = np.linalg.inv(R) @ X @ B
        D[:3, 3] *= s
        M = qTp @ gtsam.Pose3.Expmap(S @ c).matrix()
        assert np.allclose(e, gtsam.Pose3.Logmap(gtsam.Pose3(np.linalg.inv(M) @ D)), atol=1e-12)
        assert len(J) == 5 and J[4].shape == (6, 4)

        def f(r, x, b, s=s, c=c, qTp=qTp, S=S):
            return calibrated_registration_error(qTp, r, x, b, s, False, S, c)[0]

        num = numerical_jacobians(f, [R, X, B])
        h = 1e-6
        num.append(((f(R, X, B, s + h) - f(R, X, B, s - h)) / (2 * h)).reshape(6, 1))
        Jc = np.zeros((6, 4))
        for j in range(4):
            d = np.zeros(4)
            d[j] = h
            Jc[:, j] = (f(R, X, B, s, c + d) - f(R, X, B, s, c - d)) / (2 * h)
        num.append(Jc)
        for a, n in zip(J, num, strict=True):
            assert a.shape == n.shape and np.allclose(a, n, atol=1e-6), np.abs(a - n).max()
        e0, J0 = calibrated_registration_error(qTp, R, X, B, s, True, S, np.zeros(4))
        e1, J1 = calibrated_registration_error(qTp, R, X, B, s)
        assert np.allclose(e0, e1, atol=1e-12)
        for a, b in zip(J0[:4], J1, strict=True):
            assert np.allclose(a, b, atol=1e-12)


def factor_jacobians_match_numerical(factor, values, eps=1e-6):
    """The linearised factor's Jacobians (whitened) against central differences of its
    whitened error, for Pose3 (right perturbation) and Vector keys."""
    import gtsam

    lin = factor.linearize(values)
    A, _ = lin.jacobian()
    col = 0
    for key in factor.keys():
        try:
            p = values.atPose3(key)
            dim = 6
        except RuntimeError:
            p = None
            dim = values.atVector(key).size
        for j in range(dim):
            d = np.zeros(dim)
            d[j] = eps
            vals = []
            for sgn in (1, -1):
                v = gtsam.Values(values)
                if p is not None:
                    v.update(key, p.compose(gtsam.Pose3.Expmap(sgn * d)))
                else:
                    v.update(key, values.atVector(key) + sgn * d)
                vals.append(factor.whitenedError(v))
            num = (vals[0] - vals[1]) / (2 * eps)
            # the linearised factor's sign convention: A dx = -b with b = -whitened error
            assert np.allclose(A[:, col + j], num, atol=1e-5), (key, j, A[:, col + j], num)
        col += dim


def test_graph_custom_factors_jacobians_through_gtsam():
    import gtsam

    from tunnelgraph.backend.graph.factors import calibrated_factor, scaled_odometry_factor

    rng = np.random.default_rng(5)
    v = gtsam.Values()
    for k in range(3):
        v.insert(k, gtsam.Pose3(rand_pose(rng)))
    v.insert(3, gtsam.Pose3(rand_pose(rng, 0.05, 0.1)))
    v.insert(4, np.array([1.03]))
    n = gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, 0.01), np.full(3, 0.05)])
    factor_jacobians_match_numerical(calibrated_factor(n, 0, 1, 3, 4, rand_pose(rng)), v)
    factor_jacobians_match_numerical(scaled_odometry_factor(n, 1, 2, 4, rand_pose(rng)), v)


def test_section_scale_is_recovered_from_the_registration_uavs_motion():
    """Registrations of a ring 2 % too large (their translations 2 % long) with exact odometry
    of the registration UAV: the two cycles see the joint section from different distances,
    so the scale is observable; the graph estimates it and the poses come out exact."""
    wTp, wTq, res, cycles = case()
    qTp = np.stack([geo.invert_pose(wTq[i]) @ wTp[i] for i in range(20)])
    qTp[:, :3, 3] *= 1.02
    scaled = FrontendResult(**{**res.__dict__, "qTp": qTp})
    od = {"registration": exact_odometry(wTq)}
    err = {}
    for on in (False, True):
        s = GraphConfig(
            section_scale={"enabled": on},
            section_bias={"enabled": False},
            odometry_scale={"enabled": False},
            fisheye={"enabled": False},
            registration_focal={"enabled": False},
        )
        sol = solve_graph(GraphInput(scaled, cycles, np.zeros(20, bool), od), s)
        d = geo.invert_pose(wTp[sol.frames]) @ sol.poses
        err[on] = np.linalg.norm(d[:, :3, 3], axis=1).max()
        if on:
            assert sol.calibration is not None
            assert abs(sol.calibration.section_scale - 1.02) < 1e-3
    assert err[False] > 0.05 and err[True] < 2e-3, err


def test_section_bias_is_recovered_from_odometry_and_registrations():
    """Registrations of sections seen through a constant 1 deg / 2 cm bias; exact odometry of
    both UAVs over a moving survey: the graph estimates the bias and removes it. (On this
    1.8 m case the bias's translation is weakly observable: a weak prior is used.)"""
    wTp, wTq, res, cycles = case()
    B = geo.make_pose(geo.exp_so3(np.radians([0.0, 1.0, 0.0])), [0.02, 0.0, 0.0])
    qTp = np.stack([geo.invert_pose(wTq[i]) @ wTp[i] @ B for i in range(20)])
    biased = FrontendResult(**{**res.__dict__, "qTp": qTp})
    od = {"measurement": exact_odometry(wTp), "registration": exact_odometry(wTq)}
    err = {}
    for on in (False, True):
        s = GraphConfig(
            section_bias={"enabled": on, "sigma_deg": 30.0, "sigma_m": 3.0},
            hover={"enabled": False},
            marginals=False,
        )
        sol = solve_graph(GraphInput(biased, cycles, np.zeros(20, bool), od), s)
        d = geo.invert_pose(wTp[sol.frames]) @ sol.poses
        err[on] = np.degrees(geo.rotation_angle(d[:, :3, :3])).max()
        if on:
            assert sol.calibration is not None
            got = sol.calibration.to_dict()["section_bias"]
            assert np.allclose(got["rotation_deg"], [0.0, 1.0, 0.0], atol=0.01)
            assert np.allclose(got["translation_m"], [0.02, 0, 0], atol=1e-3)
    assert err[False] > 0.5 and err[True] < 0.01


def test_marker_corners_by_planar_pnp():
    from tunnelgraph.backend.graph.families import corners_in_camera, marker_corners_3d

    cTm = geo.make_pose(geo.rot_x(0.3) @ geo.rot_y(-0.2), [0.5, -0.3, 6.0])
    pts = geo.transform_points(cTm, marker_corners_3d(0.4))
    n = pts[:, :2] / pts[:, 2:3]  # normalised image coordinates
    got = corners_in_camera(n, 0.4)
    assert got is not None and np.allclose(got, pts, atol=1e-6)


def test_calibrated_sections_undo_the_ring_scale_and_bias():
    """A ring triangulated as p = s B^-1 p_true (the registration's model) comes back exact."""
    from test_sequential import result, ring

    from tunnelgraph.backend.graph import calibrated_sections
    from tunnelgraph.records import Calibration

    true = ring()
    B = geo.make_pose(geo.exp_so3(np.radians([0.5, -0.7, 0.0])), [0.0, 0.0, 0.0])
    s = 0.989
    meas = s * geo.transform_points(geo.invert_pose(B), true)
    res = result(np.tile(np.eye(4), (2, 1, 1)), meas)
    got = calibrated_sections(res, Calibration(B, s)).section(1)
    assert np.allclose(got, true, atol=1e-5)
    assert calibrated_sections(res, None) is res
    assert calibrated_sections(res, Calibration()) is res
