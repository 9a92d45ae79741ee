"""The calibration on a curve (issue 14): a constructed survey measured exactly through every
calibration error the graph models, straight and on horizontal curves of R = 150 m either
hand. No factor of the calibration stage may assume a straight alignment, so the estimate's
fixed point is the truth on the curve as on the straight (a biased estimate here would be a
model error, not noise)."""

from __future__ import annotations

import numpy as np
import pytest
from constructed_survey import Truth, constructed_config, constructed_survey

from tunnelgraph import geometry as geo
from tunnelgraph.backend.graph import solve_graph
from tunnelgraph.config import GraphConfig

pytest.importorskip("gtsam")

TRUTH = Truth(
    section_scale=1.012, bias_deg=(0.3, -0.2, 0.0), focal=0.003, odometry_scale=(1.02, 0.99)
)


def config() -> GraphConfig:
    """The defaults (the registration camera's focal refined among them) on a constructed
    survey (`constructed_config`)."""
    return constructed_config()


@pytest.mark.parametrize(
    "radius", [None, 150.0, -150.0], ids=["straight", "R150_right", "R150_left"]
)
def test_the_calibration_is_unbiased_on_a_curve(radius) -> None:
    wTp, data = constructed_survey(TRUTH, radius)
    sol = solve_graph(data, config())
    cal = sol.calibration
    assert cal is not None
    rot = np.degrees(geo.log_so3(cal.section_bias[:3, :3]))
    assert abs(cal.section_scale - TRUTH.section_scale) < 2e-4, cal.section_scale
    assert np.abs(rot - TRUTH.bias_deg).max() < 0.01, rot
    assert abs(cal.registration_focal - TRUTH.focal) < 1e-4, cal.registration_focal
    assert abs(cal.odometry_scale["measurement"] - TRUTH.odometry_scale[0]) < 1e-3
    assert abs(cal.odometry_scale["registration"] - TRUTH.odometry_scale[1]) < 1e-3
    d = geo.invert_pose(wTp[sol.frames]) @ sol.poses
    assert np.abs(d[:, :3, 3]).max() < 1e-3
    assert np.degrees(geo.rotation_angle(d[:, :3, :3])).max() < 0.01


def test_the_constructed_curve_turns() -> None:
    """The curved survey is curved: its 10.8 m of R = 150 m turn the travel direction by
    4.1 deg and leave the last section 0.39 m off the first one's line of travel (the checks
    above are not straight ones)."""
    wTp, _ = constructed_survey(TRUTH, 150.0)
    z0, z1 = wTp[0][:3, 2], wTp[-1][:3, 2]
    assert 4.0 < np.degrees(np.arccos(z0 @ z1)) < 4.3
    d = wTp[-1][:3, 3] - wTp[0][:3, 3]
    assert 0.3 < np.linalg.norm(d - (d @ z0) * z0) < 0.5
