"""Per-axis coverage of the marginals and the calibration pulls on constructed cases."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from tunnelgraph import geometry as geo
from tunnelgraph.evaluation.metrics import coverage, nees, tangent_errors

gtsam = pytest.importorskip("gtsam")


def perturbed(n: int, sig: np.ndarray, seed: int = 0):
    """True poses, and estimates off by right perturbations drawn from N(0, diag(sig^2))."""
    rng = np.random.default_rng(seed)
    true = np.stack(
        [geo.make_pose(geo.exp_so3(rng.normal(0, 0.3, 3)), rng.normal(0, 5, 3)) for _ in range(n)]
    )
    est = np.stack([true[k] @ gtsam.Pose3.Expmap(rng.normal(0, sig)).matrix() for k in range(n)])
    return true, est, np.tile(np.diag(sig**2), (n, 1, 1))


def test_consistent_marginals_cover_68_95_997_percent():
    sig = np.array([0.001, 0.002, 0.001, 0.01, 0.02, 0.05])
    true, est, cov = perturbed(4000, sig)
    xi = tangent_errors(est, true)
    cov_ = coverage(xi, cov)
    for axis in ("lateral", "vertical", "axial"):
        assert np.allclose(cov_[axis], [0.683, 0.954, 0.997], atol=0.02), (axis, cov_[axis])
    assert abs(nees(xi, cov)[0].mean() - 6) < 0.3


def test_optimistic_marginals_undercover():
    sig = np.array([0.001, 0.002, 0.001, 0.01, 0.02, 0.05])
    true, est, cov = perturbed(2000, sig)
    cov_ = coverage(tangent_errors(est, true), cov / 9.0)  # told sigma / 3
    assert all(cov_[a][0] < 0.35 for a in ("lateral", "vertical", "axial"))


def test_calibration_pulls_flag_an_estimate_far_from_its_prior(caplog):
    from tunnelgraph.backend.graph.solve import calibration_pulls
    from tunnelgraph.config import GraphConfig
    from tunnelgraph.records import Calibration

    cfg = GraphConfig(section_scale={"sigma": 0.005})
    B = geo.make_pose(geo.exp_so3(np.radians([0.3, 0.0, 0.0])), [0.0, 0.0, 0.0])
    cal = Calibration(B, 1.02, {"measurement": 1.01, "registration": 0.99})
    with caplog.at_level(logging.WARNING):
        pulls = calibration_pulls(cal, cfg)
    assert pulls["section_scale"] == pytest.approx(4.0)
    assert pulls["section_bias_rx"] == pytest.approx(0.1, abs=1e-6)  # 0.3 deg of a 3 deg prior
    assert pulls["odometry_scale_measurement"] == pytest.approx(0.2)
    assert "section_scale is 4.0 prior sigmas" in caplog.text
    assert "odometry_scale" not in caplog.text
