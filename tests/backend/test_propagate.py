"""`solve.graph.calibration.propagate`: the calibration stage's uncertainty carried into the
sections' marginals (`backend/graph/propagate.py`), on constructed surveys whose registrations
see the ring through a known scale error."""

from dataclasses import replace

import numpy as np
import pytest
from test_solve_gn import survey

from tunnelgraph import geometry as geo
from tunnelgraph.backend.graph import solve_graph
from tunnelgraph.backend.graph.propagate import (
    calibration_covariance,
    perturbed,
    propagated_covariances,
)
from tunnelgraph.backend.graph.solve import calibrated_input, run_stage, sections
from tunnelgraph.config import GraphConfig

gtsam = pytest.importorskip("gtsam")

SCALE = 1.01  # the ring seen 1 % large: every registered translation 1 % long
GRAPH = {
    "section_scale": {"enabled": True},
    "section_bias": {"enabled": False},
    "odometry_scale": {"enabled": False},
    "fisheye": {"enabled": False},
    "registration_focal": {"enabled": False},
    "noise": {"self_check": False},
    "robust": {"loss": "none"},  # Gaussian noise: least squares is the estimator
}
STAGE = {"stride": 3, "cycles": 3}


def scaled_survey(seed: int):
    data, q1Tp = survey(cycles=5, sections=10, seed=seed)
    qTp = data.res.qTp.copy()
    qTp[:, :3, 3] *= SCALE
    return replace(data, res=replace(data.res, qTp=qTp)), q1Tp


def config(propagate: bool) -> GraphConfig:
    return GraphConfig(**GRAPH, calibration={**STAGE, "propagate": propagate})


def stage_one(data, cfg):
    s1 = cfg.model_copy(
        update={"frame_stride": cfg.calibration.stride, "marginals": "none", "init": "chain"}
    )
    d1 = replace(data, cycles=data.cycles[: cfg.calibration.cycles])
    sol, b, o = run_stage(d1, s1, 30.0)
    return sol.calibration, calibration_covariance(b, o)


def test_the_first_order_move_is_the_resolved_one():
    """One Gauss-Newton step from the second stage's optimum with the calibration moved by
    one sigma equals solving the second stage again with that calibration, to first order."""
    data, _ = scaled_survey(3)
    cfg = config(True)
    cal, cov = stage_one(data, cfg)
    assert cov.shape == (13, 13) and np.all(np.linalg.eigvalsh(cov) > 0)
    sd_scale = float(np.sqrt(cov[6, 6]))
    assert 1e-4 < sd_scale < 0.05  # observed by the data, not just its 5 % prior
    data2, stage2 = calibrated_input(data, cal, cfg)
    sol2, b2, o2 = run_stage(data2, stage2, 30.0)
    frames = sections(b2)
    d = np.zeros(13)
    d[6] = sd_scale  # the scale alone, one sigma
    add = propagated_covariances(data, cal, np.diag(d**2), cfg, b2, o2, frames)
    moved, _, _ = run_stage(*calibrated_input(data, perturbed(cal, d), cfg), 30.0)
    diff = geo.invert_pose(sol2.poses) @ moved.poses
    want = np.linalg.norm(diff[:, :3, 3], axis=1)
    got = np.sqrt(np.trace(add[:, 3:, 3:], axis1=1, axis2=2))
    assert want.max() > 1e-4  # the scale moves the sections
    assert np.allclose(got, want, rtol=0.02, atol=1e-6)


def test_propagation_widens_the_marginals_and_leaves_the_poses():
    data, _ = scaled_survey(3)
    off = solve_graph(data, config(False))
    on = solve_graph(data, config(True))
    assert np.array_equal(on.poses, off.poses)
    extra = on.covariances - off.covariances
    assert np.all(np.linalg.eigvalsh(0.5 * (extra + extra.transpose(0, 2, 1))) > -1e-12)
    assert np.trace(extra[:, 3:, 3:], axis1=1, axis2=2).max() > 0
    sig = on.info["calibration_sigma"]
    assert sig["section_scale"] > 0 and "calibration_sigma" not in off.info
    # no calibration stage (its families off): nothing to propagate
    plain = {**GRAPH, "section_scale": {"enabled": False}}
    a = solve_graph(data, GraphConfig(**plain, calibration={**STAGE, "propagate": True}))
    b = solve_graph(data, GraphConfig(**plain, calibration={**STAGE, "propagate": False}))
    assert np.array_equal(a.covariances, b.covariances)


def test_the_propagated_covariance_is_the_resolved_one_along_every_direction():
    """S Σ_c Sᵀ from the one-step moves equals Σ_j D_j D_jᵀ with D_j from solving the second
    stage again with the calibration moved along each eigenvector of Σ_c (the bias's rotation
    and translation included: its prior is loosened so that it is free): within 1 % per
    section (0.24 % on this case, a third of a degree of bias rotation per sigma)."""
    data, _ = scaled_survey(4)
    cfg = config(True).model_copy(
        update={
            "section_bias": GraphConfig().section_bias.model_copy(update={"sigma_m": 0.01}),
            "relative_tolerance": 1e-12,  # re-solves converged below the moves compared
            "max_iterations": 50,
        }
    )
    cal, cov = stage_one(data, cfg)
    data2, stage2 = calibrated_input(data, cal, cfg)
    sol2, b2, o2 = run_stage(data2, stage2, 30.0)
    add = propagated_covariances(data, cal, cov, cfg, b2, o2, sections(b2))
    w, U = np.linalg.eigh(cov)
    want = np.zeros_like(add)
    for j in np.flatnonzero(w > 0):
        d = np.sqrt(w[j]) * U[:, j]
        moved, _, _ = run_stage(*calibrated_input(data, perturbed(cal, d), cfg), 30.0)
        pairs = zip(sol2.poses, moved.poses, strict=True)
        D = np.stack([gtsam.Pose3(a).localCoordinates(gtsam.Pose3(b)) for a, b in pairs])
        want += D[:, :, None] * D[:, None, :]
    sd = np.sqrt(np.einsum("kii->ki", want))
    assert np.all(sd[:, 3:] > 1e-5)  # the calibration moves every section on every axis
    err = np.linalg.norm(add - want, axis=(1, 2)) / np.linalg.norm(want, axis=(1, 2))
    assert err.max() < 0.01, err.max()


def test_travel_directions_are_rebuilt_with_the_calibration():
    """With the travel-direction factors on (they read the sections, which the calibration
    rescales), the propagation rebuilds them and still widens the marginals."""
    data, _ = scaled_survey(3)
    travel = {"enabled": True, "every": 3, "points": 60}
    off = solve_graph(
        data, GraphConfig(**GRAPH, travel=travel, calibration={**STAGE, "propagate": False})
    )
    on = solve_graph(
        data, GraphConfig(**GRAPH, travel=travel, calibration={**STAGE, "propagate": True})
    )
    assert on.info["factors"].get("travel", 0) > 0
    extra = on.covariances - off.covariances
    assert np.all(np.linalg.eigvalsh(0.5 * (extra + extra.transpose(0, 2, 1))) > -1e-12)
    assert np.trace(extra[:, 3:, 3:], axis1=1, axis2=2).min() > 0


def test_the_moved_residuals_are_gtsams():
    """The first-order moves read the factors as GTSAM whitens them: at the calibration the
    graph was built with, the registrations' and odometry's residuals computed in numpy
    (Logmap of z^-1 h(x), square-root information, Huber's weight) are GTSAM's right-hand
    side, and nothing moves; one sigma of scale moves every registration."""
    from tunnelgraph.backend.graph.propagate import BETWEEN, _Moves

    data, _ = scaled_survey(3)
    cfg = config(True).model_copy(update={"robust": GraphConfig().robust})  # Huber
    cal, cov = stage_one(data, cfg)
    data2, stage2 = calibrated_input(data, cal, cfg)
    _, b2, o2 = run_stage(data2, stage2, 30.0)
    m = _Moves(b2, data, cal, cfg, o2.result)
    assert len(m.kinds) == sum(k in BETWEEN for k in b2.kinds) > 0
    gtsam_b = m.b0[m.between_rows]
    factors = [b2.graph.at(i) for i, k in enumerate(b2.kinds) if k in BETWEEN]
    R = np.array([f.noiseModel().noise().R() for f in factors])
    weight = np.linalg.norm(m.W, axis=(1, 2)) / np.linalg.norm(R, axis=(1, 2))
    assert weight.max() == pytest.approx(1.0) and weight.min() < 0.9  # Huber's, read
    assert np.allclose(-np.einsum("fij,fj->fi", m.W, m.e_ref), gtsam_b, atol=1e-9)
    assert np.array_equal(m.db(cal), np.zeros(m.rows))
    d = np.zeros(cov.shape[0])
    d[6] = np.sqrt(cov[6, 6])
    moved = m.db(perturbed(cal, d))[m.between_rows]
    reg = m.kinds == "registration"
    assert np.all(np.linalg.norm(moved[reg], axis=1) > 0)


def test_the_propagation_and_the_model_test_share_one_factorisation(monkeypatch):
    """The second stage factorises its normal equations once for the propagation and the
    model test together, and the model test's statistics are those of its own factorisation."""
    from tunnelgraph.backend.graph import variance

    data, _ = scaled_survey(3)
    graph = {**GRAPH, "noise": {"self_check": True}}
    cfg = GraphConfig(**graph, calibration={**STAGE, "propagate": True})
    made = []
    real = variance.NormalSolver

    def counted(*a, **k):
        made.append(1)
        return real(*a, **k)

    monkeypatch.setattr(variance, "NormalSolver", counted)
    shared = solve_graph(data, cfg)
    assert len(made) == 1  # stage 1 (calibrating) runs neither
    monkeypatch.setattr(variance.SharedNormal, "get", lambda self: counted(self.graph, self.values))
    apart = solve_graph(data, cfg)
    assert len(made) == 3
    assert shared.info["model_test"] and shared.info["model_test"] == apart.info["model_test"]
    assert np.array_equal(shared.covariances, apart.covariances)
