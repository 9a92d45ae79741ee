"""The graph's marker-corner estimates in Q_1 (for control points), their marginals, and their
round trip through a result folder (poses.npz, landmarks.csv)."""

import numpy as np
import pytest
from test_graph_families import NATIVE_ONLY
from test_sequential import survey_case

from tunnelgraph import geometry as geo
from tunnelgraph.backend.graph import GraphInput, solve_graph
from tunnelgraph.backend.graph.families import marker_corners_3d
from tunnelgraph.backend.sequential import solve_none
from tunnelgraph.config import GraphConfig
from tunnelgraph.deliver.control import landmarks_from_views
from tunnelgraph.io.results import LANDMARKS_CSV, load_solution, write_solution
from tunnelgraph.records import LandmarkRays

pytest.importorskip("gtsam")

MARKERS = {
    2: geo.make_pose(np.eye(3), [-2.0, 0.5, 8.0]),
    7: geo.make_pose(geo.rot_y(0.2), [2.5, -0.5, 9.0]),
}


def case(noise_px=0.0, seed=0, markers=None):
    """Two cycles (test_sequential.survey_case, world = Q_1), two markers of 0.4 m seen from
    both hover positions, corner noise in pixels of a 1000 px focal length."""
    rng = np.random.default_rng(seed)
    wTp, q1Tq2, res, _, cycles = survey_case(bend_deg=0.0)
    wTq = [np.eye(4), q1Tq2]
    frames, ids, obs = [], [], []
    for f in range(20):
        Q = wTq[0 if f < 10 else 1]
        for mid, wTm in (markers or MARKERS).items():
            c = geo.transform_points(geo.invert_pose(Q) @ wTm, marker_corners_3d(0.4))
            frames.append(f)
            ids.append(mid)
            obs.append(c[:, :2] / c[:, 2:3] + rng.normal(0, noise_px / 1000.0, (4, 2)))
    lm = LandmarkRays(np.array(frames), np.array(ids), np.array(obs), 0.4, 0.5 / 1000.0)
    return res, cycles, lm


def true_corners(markers=None):
    m = markers or MARKERS
    return np.stack([geo.transform_points(T, marker_corners_3d(0.4)) for T in m.values()])


def solve(lm, res, cycles, marginals=True):
    cfg = GraphConfig(**{**NATIVE_ONLY, "marginals": marginals}, landmarks={"every": 1})
    return solve_graph(GraphInput(res, cycles, np.zeros(20, bool), {}, landmarks=lm), cfg)


def test_the_graph_returns_its_marker_corners_in_q1_with_marginals():
    res, cycles, lm = case()
    sol = solve(lm, res, cycles)
    est = sol.landmarks
    assert est is not None and est.source == "graph"
    assert est.ids.tolist() == [2, 7]
    assert np.abs(est.corners - true_corners()).max() < 1e-5  # exact views: exact corners
    assert est.covariances is not None and est.covariances.shape == (2, 4, 3, 3)
    assert np.all(np.linalg.eigvalsh(est.covariances) > 0)
    # without marginals: the corners, no covariance
    bare = solve(lm, res, cycles, marginals=False).landmarks
    assert bare is not None and bare.covariances is None
    assert np.allclose(bare.corners, est.corners, atol=1e-9)
    # the landmarks family off: no corner variables, no estimate
    off = GraphConfig(**NATIVE_ONLY, landmarks={"enabled": False})
    assert (
        solve_graph(GraphInput(res, cycles, np.zeros(20, bool), {}, landmarks=lm), off).landmarks
        is None
    )


def test_the_corner_marginals_match_the_monte_carlo_spread():
    """0.5 px corner noise (the configured sigma), 40 draws, markers turned 0.5 rad (a
    fronto-parallel far marker has the two-fold planar-pose ambiguity, whose bimodal spread
    no linearised marginal describes: measured 1.9x for such a marker). The corners' RMS
    error is below their marginal sigma, by the share of the registrations' and the hover's
    sigmas (noise-free in this case, in the marginals all the same): measured 0.75-0.85 on
    every axis; the sampling error of a sigma from 40 draws is ~11 %."""
    markers = {
        2: geo.make_pose(geo.rot_y(-0.5), [-1.5, 0.5, 6.0]),
        7: geo.make_pose(geo.rot_y(0.5), [2.0, -0.5, 7.0]),
    }
    errs, sig = [], None
    for seed in range(40):
        res, cycles, lm = case(noise_px=0.5, seed=seed, markers=markers)
        sol = solve(lm, res, cycles)
        errs.append(sol.landmarks.corners - true_corners(markers))
        sig = np.sqrt(np.diagonal(sol.landmarks.covariances, axis1=2, axis2=3))
    rms = np.sqrt(np.mean(np.square(errs), axis=0))  # (2, 4, 3) about the truth
    ratio = (rms / sig).mean(axis=(0, 1))
    assert np.all((ratio > 0.6) & (ratio < 1.1)), ratio


def test_the_corner_estimates_are_mapped_into_q1():
    """World -> Q_1 through the gauge pose: points transformed, covariances rotated."""
    import gtsam

    from tunnelgraph.backend.graph.solve import corner_keys, landmark_estimate

    v = gtsam.Values()
    rng = np.random.default_rng(1)
    w_pts = rng.normal(0, 3, (8, 3))
    for k, p in enumerate(w_pts):  # markers 3 and 5, in key order
        v.insert(gtsam.symbol("l", 4 * (3 if k < 4 else 5) + k % 4), p)
    v.insert(gtsam.symbol("x", 0), gtsam.Pose3())
    keys = corner_keys(v)
    assert len(keys) == 8
    A = rng.normal(0, 1, (8, 3, 3))
    covs = A @ np.swapaxes(A, 1, 2)
    q1_w = geo.make_pose(geo.exp_so3([0.3, -0.2, 1.0]), [1.0, 2.0, 3.0])
    est = landmark_estimate(v, q1_w, covs)
    R = q1_w[:3, :3]
    assert est.ids.tolist() == [3, 5]
    assert np.allclose(est.corners.reshape(8, 3), geo.transform_points(q1_w, w_pts))
    assert np.allclose(est.covariances.reshape(8, 3, 3), R @ covs @ R.T)
    assert landmark_estimate(gtsam.Values(), q1_w, None) is None


def test_none_places_the_markers_from_their_views():
    res, cycles, lm = case()
    sol = solve_none(res, cycles)
    est = landmarks_from_views(sol, lm, cycles)
    assert est is not None and est.source == "cycle_views"
    assert np.abs(est.corners - true_corners()).max() < 1e-6


def test_marker_estimates_survive_the_result_folder(tmp_path):
    res, cycles, lm = case()
    sol = solve(lm, res, cycles)
    times = np.arange(20) / 30.0
    write_solution(tmp_path, sol, times, "{}\n", {"variant": "raw"})
    back = load_solution(tmp_path).landmarks
    assert back is not None and back.source == "graph"
    assert np.array_equal(back.ids, sol.landmarks.ids)
    assert np.array_equal(back.corners, sol.landmarks.corners)
    assert np.array_equal(back.covariances, sol.landmarks.covariances)
    lines = (tmp_path / LANDMARKS_CSV).read_text().splitlines()
    assert lines[1] == "id,corner,x,y,z,sigma_x_m,sigma_y_m,sigma_z_m" and len(lines) == 2 + 8
    row = lines[2 + 5].split(",")  # marker 7, corner 1
    assert row[:2] == ["7", "1"]
    assert np.allclose([float(v) for v in row[2:5]], sol.landmarks.corners[1, 1], atol=1e-6)
    sx = np.sqrt(sol.landmarks.covariances[1, 1, 0, 0])
    assert np.isclose(float(row[5]), sx, atol=1e-6)
    # a solution without markers leaves no stale landmarks.csv
    import dataclasses

    write_solution(tmp_path, dataclasses.replace(sol, landmarks=None), times, "{}\n", {})
    assert not (tmp_path / LANDMARKS_CSV).exists()
    assert load_solution(tmp_path).landmarks is None
