"""Evaluation metrics on hand-computed cases (ground truth of the committed sample survey)."""

from dataclasses import replace

import numpy as np
import pytest

from tunnelgraph import geometry as geo
from tunnelgraph.evaluation.metrics import (
    EvaluationSettings,
    checkpoint_errors,
    direction_spread,
    plane_distances,
    pose_errors,
    relative_errors,
    surface_distances,
    tunnel_from_truth,
)
from tunnelgraph.io.survey import load_truth
from tunnelgraph.records import DirectionWindow, LaserPlane
from tunnelgraph.tunnel import Alignment

from conftest import ROOT

SAMPLE = ROOT / "datasets" / "sample_tiny"


@pytest.fixture(scope="module")
def truth():
    return load_truth(SAMPLE)


def all_frames(t):
    return np.arange(t.wTp.shape[0], dtype=np.int64)


def test_plane_distance_by_hand():
    laser = LaserPlane((0.0, 0.0, 2.0), 0.9)  # unnormalised: the plane z = 0.45 in P
    wTp = geo.make_pose(geo.rot_y(np.pi / 2), [1.0, 0.0, 0.0])[None]  # P z -> world +x
    pts = np.array([[1.45, 3.0, 1.0], [0.0, 0.0, 0.0], [1.5, -2.0, 0.0]])
    assert np.allclose(plane_distances(laser, wTp, pts)[:, 0], [0.0, 1.45, 0.05])


def test_checkpoint_error_of_a_known_offset_is_that_offset_per_axis(truth):
    fr = all_frames(truth)
    delta = np.array([0.030, -0.012, 0.005])  # world x (axial), y (lateral), z (vertical)
    est = truth.wTp[fr].copy()
    est[:, :3, 3] += delta
    ck = checkpoint_errors(fr, est, truth, EvaluationSettings(max_checkpoint_distance_m=0.05))
    # tiny: checkpoints at 0, 1.5 and 3 m; the rings (0.45 m ahead of the camera) reach 1.5 only
    assert ck["n_sections"] == 1
    assert np.isclose(ck["lateral"]["mean"], 12.0) and np.isclose(ck["lateral"]["std"], 0.0)
    assert np.isclose(ck["vertical"]["mean"], 5.0)
    assert np.isclose(ck["axial"]["mean"], 30.0)
    assert np.isclose(ck["norm"]["mean"], 1e3 * np.linalg.norm(delta))
    covered = [m for m in ck["markers"] if m["covered"]]
    assert len(covered) >= 4 and all(m["plane_distance_mm"] < 50 for m in covered)
    e = np.array([m["error_mm"] for m in ck["markers"]])  # uncovered ones have errors too
    assert np.allclose(e, [12.0, 5.0, 30.0] * np.array([-1, 1, 1]))


def test_checkpoint_error_of_a_rotation_about_the_camera(truth):
    """A rotation of the chosen section about its camera moves its marker by R m - m."""
    fr = all_frames(truth)
    R = geo.rot_z(np.radians(1.0))  # about P's z, the ring axis
    est = truth.wTp[fr] @ geo.make_pose(R, [0, 0, 0])[None]
    ck = checkpoint_errors(fr, est, truth, EvaluationSettings())
    for m in ck["markers"]:
        T = truth.wTp[m["frame"]]
        x = truth.checkpoint_points[m["section"], m["marker"]]
        m_p = geo.transform_points(geo.invert_pose(T), x[None])[0]
        want = T[:3, :3] @ (R @ m_p - m_p)  # world x, y, z = axial, lateral, vertical
        assert np.allclose(m["error_mm"], 1e3 * want[[1, 2, 0]], atol=1e-6)


def test_uncovered_checkpoints_are_left_out(truth):
    fr = np.arange(130, 140, dtype=np.int64)  # a hand-off: no ring near any checkpoint
    ck = checkpoint_errors(fr, truth.wTp[fr], truth, EvaluationSettings())
    assert ck["n_sections"] < 3
    assert not all(m["covered"] for m in ck["markers"])


def test_pose_and_relative_errors_by_hand(truth):
    fr = np.arange(0, truth.wTp.shape[0], dtype=np.int64)
    est = truth.wTp.copy()
    est[:, :3, 3] += [0.0, 0.02, 0.0]
    pe = pose_errors(fr, est, truth)
    assert np.allclose(pe["translation_mm"], 20.0) and np.allclose(pe["lateral_mm"], 20.0)
    assert np.allclose(pe["rotation_deg"], 0.0, atol=1e-5)
    s = pe["chainage_m"]
    assert np.allclose(relative_errors(s, est, truth.wTp, 1.0), 0.0, atol=1e-9)
    # a lateral drift of 1 % of the chainage: relative error ~1 % over any length
    drift = truth.wTp.copy()
    drift[:, 1, 3] += 0.01 * s
    rel = relative_errors(s, drift, truth.wTp, 1.0)
    assert rel.size > 0 and np.allclose(rel, 1.0, atol=0.1)


def test_surface_distance_of_points_on_and_off_the_lining(truth):
    tun = tunnel_from_truth(truth)
    s = np.linspace(0.2, 2.8, 50)
    th = np.linspace(-np.pi, np.pi, 50, endpoint=False)
    on = tun.surface_point(s, th)
    assert np.allclose(surface_distances(tun, on), 0.0, atol=1e-9)
    # 5 cm along the outward normal of the walls (theta = 0 is a vertical wall: normal = radial)
    frame = np.array([tun.surface_frame(1.0, a) for a in (0.0, np.pi)])
    base = np.array([tun.surface_point(1.0, a) for a in (0.0, np.pi)])
    out = base - 0.05 * frame[:, :3, 2]  # surface_frame z points into the tunnel
    assert np.allclose(surface_distances(tun, out), 0.05, atol=2e-3)


def test_direction_spread_by_hand():
    m = np.array([1.0, 0.0, 0.0])
    a = np.radians([1.0, 2.0, 3.0])
    d = np.stack([np.cos(a), np.sin(a), 0 * a], axis=1)
    w = DirectionWindow(1, "begin", np.zeros((3, 2), np.int64), d, 0.1 * d, np.ones(3, bool), m)
    out = direction_spread({"raw": (w,)})
    assert np.isclose(out["raw"]["mean"], 2.0) and np.isclose(out["raw"]["std"], 1.0)
    assert out["raw"]["n"] == 3


def test_start_frame_axes_follow_a_curved_alignment(truth):
    curved = replace(truth, alignment_radius=100.0)
    R = Alignment(100.0, 0.0).frame(0.0)[:3, :3]
    assert np.allclose(R, np.eye(3))  # the start frame is the tangent at chainage 0
    assert tunnel_from_truth(curved).alignment.radius == 100.0
