"""Table II the paper's way (`evaluation.paper_checkpoints`) on a constructed case, and Table I's
two statistics.

The constructed case: a circular tunnel of radius R along world x, the measurement camera on its
axis looking along it (OpenCV axes: x right = world -y, y down = world -z, z forward = world x),
the laser plane z = o in P, a ring of m points evenly spaced on the lining at a random phase,
checkpoint markers that the ring plane of one frame passes exactly. Bounds follow from the
construction (module doc of `paper_checkpoints`):
- the k nearest ring points to a marker lie within H = (k / 2) s of it along the ring (s = 2 pi
  R / m; the two nearest bracket it), and the least-squares line through points on a circular
  arc crosses it twice inside their span, so it misses the marker by at most H^2 / (2 R);
- the marker's ray leaves the ring plane at atan(o / R) and the line's normal is within H / R of
  the radial direction, so |nu . r| >= cos(atan(o / R)) cos(H / R);
- the located marker is within eps = H^2 / (2 R) / (cos(atan(o / R)) cos(H / R)) of the truth.
"""

from __future__ import annotations

import logging

import numpy as np
import pytest

from tunnelgraph import geometry as geo
from tunnelgraph.cameras import FisheyeCamera, fisheye_focal_for_fov
from tunnelgraph.evaluation.metrics import (
    EvaluationSettings,
    checkpoint_errors,
    direction_spread,
    paper_checkpoints_or_none,
)
from tunnelgraph.evaluation.paper_checkpoints import (
    PaperCheckpointSettings,
    laser_line_distance,
    locate_marker,
    paper_checkpoint_errors,
)
from tunnelgraph.records import (
    CheckpointDetections,
    DirectionWindow,
    FrontendResult,
    LaserPlane,
    Truth,
)
from tunnelgraph.rings import angles_to_mean, angular_std

R, O, M, K = 4.0, 0.45, 720, 6  # tunnel radius, laser offset, ring points, neighbours (m, m)
STEP = 0.02  # camera travel per frame (m)
_F = fisheye_focal_for_fov(2880, 2880, 235.0, (0.0, 0.0, 0.0, 0.0))
CAM = FisheyeCamera(2880, 2880, _F, _F, 1439.5, 1439.5)
LASER = LaserPlane((0.0, 0.0, 1.0), O)
WRP = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # world <- P rotation
ANGLES = np.radians([-10.0, 45.0, 135.0, 190.0])  # marker polar angles (from world y, to z)
CHAINAGES = np.array([1.0, 2.0])  # checkpoint sections (m)


def eps_bound(k: int = K) -> float:
    """The construction's geometric error bound (m), module doc."""
    s = 2 * np.pi * R / M
    h = 0.5 * k * s
    return h**2 / (2 * R) / (np.cos(np.arctan(O / R)) * np.cos(h / R))


def build(offset_error: float = 0.0, seed: int = 0):
    """(detections, front-end result, frames, true wTp, truth) of the constructed survey; ring
    points triangulated with a laser plane assumed at O + offset_error."""
    rng = np.random.default_rng(seed)
    xs = np.arange(0.0, 2.6, STEP)  # camera positions along the axis
    # every checkpoint's ring plane is met exactly by one frame
    xs = np.unique(np.concatenate([xs, CHAINAGES - O]))
    F = xs.size
    wTp = np.array([geo.make_pose(WRP, [x, 0.0, 0.0]) for x in xs])
    psi = 2 * np.pi * (np.arange(M)[None, :] + rng.uniform(0, 1, (F, 1))) / M
    # ring on the lining in P (x right = -world y, y down = -world z), scaled as the assumed
    # plane triangulates it (ray through the camera centre, plane z = O + offset_error)
    ring = np.stack([-R * np.cos(psi), -R * np.sin(psi), np.full_like(psi, O)], axis=-1)
    ring *= (O + offset_error) / O
    pts = np.stack(
        [
            np.stack([np.full_like(ANGLES, c), R * np.cos(ANGLES), R * np.sin(ANGLES)], axis=1)
            for c in CHAINAGES
        ]
    )  # (S, A, 3) world
    flat = pts.reshape(-1, 3)
    fr, ids, px = [], [], []
    for f in range(F):
        x_p = geo.transform_points(geo.invert_pose(wTp[f]), flat)
        near = np.abs(x_p[:, 2] - O) <= 0.05
        uv, ok = CAM.project(x_p)
        for j in np.flatnonzero(near & ok):
            fr.append(f)
            ids.append(j)
            px.append(uv[j])
    det = CheckpointDetections(np.array(fr, np.int32), np.array(ids, np.int32), np.array(px))
    res = FrontendResult(
        p_y=ring.reshape(-1, 3).astype(np.float32),
        p_phi=psi.reshape(-1).astype(np.float32),
        p_offsets=np.arange(F + 1, dtype=np.int64) * M,
        qTp=np.broadcast_to(np.eye(4), (F, 4, 4)).copy(),
        qTp_cov=np.broadcast_to(np.eye(6), (F, 6, 6)).copy(),
        status=np.zeros(F, np.int8),
        n_obs=np.full(F, M, np.int32),
        n_inliers=np.full(F, M, np.int32),
        rms_px=np.zeros(F, np.float32),
        iterations=np.ones(F, np.int32),
        coverage=np.ones(F, np.float32),
    )
    truth = Truth(
        wTp=wTp,
        wTq=wTp,
        measurement_camera=CAM,
        registration_camera=None,  # type: ignore[arg-type]  # not read by these metrics
        laser=LASER,
        landmark_ids=np.zeros(0, np.int32),
        landmark_wTm=np.zeros((0, 4, 4)),
        landmark_corners=np.zeros((0, 4, 3)),
        checkpoint_chainage=CHAINAGES,
        checkpoint_points=pts,
        profile_center=(0.0, 0.0),
        profile_rho=np.full(64, R),
        alignment_radius=None,
        alignment_grade=0.0,
        bumps=np.zeros((0, 5)),
        clock_offset_s={},
        tunnel_heading_rad=0.0,
    )
    return det, res, np.arange(F, dtype=np.int64), wTp, truth


def pose_error_transform() -> np.ndarray:
    """A fixed world-frame error applied to every pose: the checkpoint error is then the same
    whichever frame measures a marker."""
    return geo.make_pose(
        geo.rot_z(np.radians(0.4)) @ geo.rot_x(np.radians(0.3)), [0.04, -0.03, 0.02]
    )


SETTINGS = EvaluationSettings(max_checkpoint_distance_m=0.05)


def test_noise_free_paper_metric_equals_the_pose_only_one_within_the_geometric_error():
    det, res, frames, wTp, truth = build()
    est = pose_error_transform() @ wTp
    pose = checkpoint_errors(frames, est, truth, SETTINGS)
    paper = paper_checkpoint_errors(
        det, res, frames, est, CAM, LASER, truth, 0.05, PaperCheckpointSettings(neighbours=K)
    )
    eps_mm = eps_bound() * 1e3
    assert 0.1 < eps_mm < 5.0  # the bound is meaningful at this scale (pose errors ~ 50 mm)
    assert paper["n_sections"] == pose["n_sections"] == 2
    e_pose = np.array([m["error_mm"] for m in pose["markers"]])
    e_paper = np.array([m["error_mm"] for m in paper["markers"]])
    assert np.abs(e_pose).max() > 20 * eps_mm  # the pose error is far larger than the bound
    assert np.all(np.linalg.norm(e_paper - e_pose, axis=1) <= eps_mm)
    for a in ("lateral", "vertical", "axial", "norm"):
        assert abs(paper[a]["mean"] - pose[a]["mean"]) <= eps_mm
        assert abs(paper[a]["max"] - pose[a]["max"]) <= eps_mm
    # every marker located within the bound's assumptions
    h_mm = 0.5 * K * 2 * np.pi * R / M * 1e3
    assert all(m["located"] and m["span_mm"] <= h_mm + eps_mm for m in paper["markers"])


def test_laser_offset_error_shows_the_range_error_it_must():
    e = 0.002  # laser plane assumed 2 mm farther than it is
    det, res, frames, wTp, truth = build(offset_error=e)
    assumed = LaserPlane((0.0, 0.0, 1.0), O + e)
    paper = paper_checkpoint_errors(det, res, frames, wTp, CAM, assumed, truth, 0.05)
    pose = checkpoint_errors(frames, wTp, truth, SETTINGS)
    assert pose["norm"]["max"] < 1e-6  # exact poses: the pose-only metric sees nothing
    # analytic: every ring point and so the marker scale by (O + e) / O about the camera centre
    eps_mm = eps_bound() * (1 + e / O) * 1e3
    for m in paper["markers"]:
        x = truth.checkpoint_points[m["section"], m["marker"]]
        c = wTp[m["frame"], :3, 3]
        d = (x - c) * e / O  # world: x axial, y lateral, z vertical
        expected = np.array([d[1], d[2], d[0]]) * 1e3  # (lateral, vertical, axial) mm
        assert np.linalg.norm(np.array(m["error_mm"]) - expected) <= eps_mm
    radial = R * e / O * 1e3  # ~17.8 mm across the lining
    assert radial > 10 * eps_mm
    assert paper["norm"]["mean"] == pytest.approx(np.hypot(radial, e * 1e3), abs=eps_mm)


def test_the_frame_is_the_one_where_the_laser_crosses_the_marker():
    det, res, frames, wTp, truth = build()
    paper = paper_checkpoint_errors(det, res, frames, wTp, CAM, LASER, truth, 0.05)
    for m in paper["markers"]:
        x = truth.checkpoint_points[m["section"], m["marker"]]
        assert np.isclose(wTp[m["frame"], 0, 3] + O, x[0])  # ring plane through the marker
        assert m["plane_distance_mm"] < 1e-6


def test_markers_without_detections_are_listed_not_counted():
    det, res, frames, wTp, truth = build()
    keep = det.id != 0  # section 0 loses its marker 0
    det = CheckpointDetections(det.frame[keep], det.id[keep], det.px[keep])
    paper = paper_checkpoint_errors(det, res, frames, wTp, CAM, LASER, truth, 0.05)
    assert paper["n_sections"] == 1
    assert paper["uncovered"] == [{"section": 0, "chainage_m": 1.0, "unlocated_markers": [0]}]
    assert paper["markers"][0]["located"] is False


def test_locate_marker_refuses_too_few_points():
    det, res, *_ = build()
    f = int(det.frame[0])
    p = np.asarray(res.section(f), float)
    assert locate_marker(det.px[0], p[:3], CAM, LASER, PaperCheckpointSettings(6)) is None
    assert locate_marker(det.px[0], p, CAM, LASER, PaperCheckpointSettings(6)) is not None


def test_laser_line_distance_by_hand():
    uv = np.array([[0.0, 0.0], [10.0, 0.0], [50.0, 50.0]])
    assert laser_line_distance(np.array([4.0, 3.0]), uv) == pytest.approx(3.0)
    assert laser_line_distance(np.array([4.0, 3.0]), uv[:1]) == np.inf


def test_no_detections_means_no_metric_and_a_log_line(caplog):
    det, res, frames, wTp, truth = build()
    survey = type("S", (), {"checkpoints": None, "media": {}})()
    sol = type("Sol", (), {"frames": frames})()
    with caplog.at_level(logging.INFO, logger="tunnelgraph.evaluation.metrics"):
        out = paper_checkpoints_or_none(survey, truth, res, sol, wTp, SETTINGS)  # type: ignore[arg-type]
    assert out is None
    assert "no checkpoint detections" in caplog.text


def test_rendered_surveys_have_no_paper_metric(caplog):
    det, res, frames, wTp, truth = build()
    survey = type("S", (), {"checkpoints": det, "media": {"measurement": "media/m"}})()
    sol = type("Sol", (), {"frames": frames})()
    with caplog.at_level(logging.INFO, logger="tunnelgraph.evaluation.metrics"):
        out = paper_checkpoints_or_none(survey, truth, res, sol, wTp, SETTINGS)  # type: ignore[arg-type]
    assert out is None and "pixel-list surveys only" in caplog.text


# --- Table I: both statistics -----------------------------------------------------------------


def _cone(theta: float, n: int) -> np.ndarray:
    """n unit directions at angle theta from +z, evenly around it (their mean is +z)."""
    az = 2 * np.pi * np.arange(n) / n
    return np.stack(
        [np.sin(theta) * np.cos(az), np.sin(theta) * np.sin(az), np.full(n, np.cos(theta))], axis=1
    )


def test_angular_std_by_hand():
    d = _cone(0.1, 8)
    # every angle is 0.1 rad: the std of the angles is 0, the directions' spread is not
    assert np.allclose(angles_to_mean(d, [0, 0, 1]), 0.1)
    assert angular_std(d) == pytest.approx(0.1 * np.sqrt(8 / 7))
    assert angular_std(d, [0, 0, 1]) == pytest.approx(0.1 * np.sqrt(8 / 7))
    assert np.isnan(angular_std(d[:1]))
    # a 2D Gaussian spread of per-axis sigma: sqrt(2) sigma
    rng = np.random.default_rng(1)
    s = 0.01
    g = np.column_stack([rng.normal(0, s, (20000, 2)), np.ones(20000)])
    assert angular_std(g) == pytest.approx(np.sqrt(2) * s, rel=0.02)


def test_direction_spread_reports_both_statistics_in_deg_and_rad():
    m = np.array([0.0, 0.0, 1.0])
    wins = []
    for c, th in ((1, 0.05), (2, 0.15)):
        d = _cone(th, 6)
        wins.append(
            DirectionWindow(c, "begin", np.zeros((6, 2), np.int64), d, 0.1 * d, np.ones(6, bool), m)
        )
    out = direction_spread({"raw": tuple(wins)})["raw"]
    assert out["n"] == 12
    assert out["mean_rad"] == pytest.approx(0.10) and out["mean"] == pytest.approx(np.degrees(0.1))
    assert out["std_rad"] == pytest.approx(np.std([0.05] * 6 + [0.15] * 6, ddof=1))
    sig = np.array([0.05, 0.15]) * np.sqrt(6 / 5)
    assert out["inlier_std_rad"]["n"] == 2
    assert out["inlier_std_rad"]["mean"] == pytest.approx(sig.mean())
    assert out["inlier_std_rad"]["std"] == pytest.approx(sig.std(ddof=1))
    assert out["inlier_std_deg"]["mean"] == pytest.approx(np.degrees(sig.mean()))
