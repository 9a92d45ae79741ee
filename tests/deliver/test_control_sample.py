"""End to end on the committed sample survey: solve the graph, take the true marker corners
(world frame) + 2 mm noise as control points, fit the Helmert transformation Q_1 -> world, and
check that the transformed sections land on the truth as closely as the survey allows."""

import numpy as np
import pytest
import yaml

from tunnelgraph import geometry as geo
from tunnelgraph.backend.solve import solve
from tunnelgraph.config import GraphConfig
from tunnelgraph.deliver.control import fit_control_points, read_control_points, write_control

pytest.importorskip("gtsam")

CONTROL_SIGMA = 0.002  # m


@pytest.mark.slow  # sample_measured (~20 s) and one graph solve (~3 s)
@pytest.mark.parametrize("fixed_scale", [False, True])
def test_control_points_deliver_the_sample_survey_in_the_world_frame(
    sample_measured, tmp_path, fixed_scale
):
    from tunnelgraph.stages import load_inputs

    inputs = load_inputs(sample_measured)
    truth = inputs.truth
    sol, _, _ = solve("graph", inputs.data, None, GraphConfig(), inputs.survey.fps)
    est = sol.landmarks
    assert est is not None and est.ids.size == truth.landmark_ids.size
    # control points: the true corners in the world + 2 mm, through the file reader
    rng = np.random.default_rng(0)
    lines = ["id,corner,x,y,z,sigma_m"]
    for m, mid in enumerate(truth.landmark_ids):
        for c in range(4):
            y = truth.landmark_corners[m, c] + rng.normal(0, CONTROL_SIGMA, 3)
            lines.append(f"{mid},{c},{y[0]:.5f},{y[1]:.5f},{y[2]:.5f},{CONTROL_SIGMA}")
    path = tmp_path / "control.csv"
    path.write_text("\n".join(lines) + "\n")
    cf = fit_control_points(read_control_points(path), est, fixed_scale=fixed_scale)
    assert cf.fit.redundancy == 3 * 16 - (6 if fixed_scale else 7) and not cf.unmatched
    doc = yaml.safe_load(write_control(tmp_path, cf).read_text())
    assert len(doc["residuals"]) == 16

    # the survey's own accuracy, through the true pose of Q_1 (the evaluation's mapping)
    wTq1 = truth.wTq[inputs.survey.cycles[0].first_frame]
    order = [list(truth.landmark_ids).index(i) for i in est.ids]
    corner_err = np.linalg.norm(
        geo.transform_points(wTq1, est.corners) - truth.landmark_corners[order], axis=2
    )
    p_true = truth.wTp[sol.frames][:, :3, 3]
    e_true_q1 = np.linalg.norm(geo.transform_points(wTq1, sol.poses[:, :3, 3]) - p_true, axis=1)
    e_helmert = np.linalg.norm(cf.fit.transform.apply(sol.poses[:, :3, 3]) - p_true, axis=1)
    # Bound. |H(p) - p_true| <= |T1(p) - p_true| + |H(p) - T1(p)|, T1 the true Q_1 pose. The
    # second term is the similarity D = H T1^-1 fitted to move the estimated corners (truth +
    # their errors e_j, through T1) onto the control points (truth + n_j): at the corners'
    # centroid it moves by at most max|e_j - n_j|; its rotation and scale, fitted over the
    # corners' RMS radius rho, grow that by r / rho at a distance r from the centroid.
    corners_w = truth.landmark_corners.reshape(-1, 3)
    centroid = corners_w.mean(axis=0)
    rho = np.sqrt(np.mean(np.sum((corners_w - centroid) ** 2, axis=1)))
    r_max = np.linalg.norm(p_true - centroid, axis=1).max()
    move = corner_err.max() + 3 * np.sqrt(3) * CONTROL_SIGMA  # 3-sigma control noise, 3D
    bound = move * (1 + r_max / rho)
    assert e_helmert.max() < e_true_q1.max() + bound, (e_helmert.max(), e_true_q1.max(), bound)
    assert np.sqrt(np.mean(e_helmert**2)) < np.sqrt(np.mean(e_true_q1**2)) + bound
    # the fit's residuals are the corners' non-similar error plus the control noise
    assert np.abs(cf.fit.residuals).max() < move
    # a metric survey: the fitted scale is 1 within 1 % (the marker size fixes it)
    assert abs(cf.fit.transform.scale - 1) < 0.01
    # measured (seed 0): corners 7 mm RMS, 9 mm max through T1; sections 44 mm max through
    # T1, 45 mm through the Helmert; the bound 44 + 33 mm (rho 4.5 m, r_max 3.1 m)
