"""The whole path (simulate -> front-end -> none / sequential / graph -> evaluate) on a
noise-free tiny survey: no pixel noise, spurious pixels, occlusions or calibration error, no
hover drift, no wander of the measurement UAV, no telemetry noise or bias.

What is left is the registration's own floor (its model is a polyline through the sampled
ring), so the tests do not pin numbers. They check what noise-free implies, each bound derived
in a comment: chaining adds nothing to the errors of its two joint registrations, and those
are within the registrations' own reported covariances; every checkpoint error follows from
its section's pose error; without drift the landmark stabilisation is the identity; eq. 9 is
bounded by its mean directions' errors (triangle inequalities on the measured angles); the
free calibration's excess error is its scale estimate's lever.
"""

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tunnelgraph import geometry as geo
from tunnelgraph.config import config_to_yaml, parse_config
from tunnelgraph.frontend.run import run_frontend, settings_from_config
from tunnelgraph.io.measurements import write_measurements
from tunnelgraph.io.survey import load_survey, write_survey
from tunnelgraph.sim.simulate import simulate
from tunnelgraph.stages import load_inputs, solve_survey

# Every test here uses one noise-free simulate + front-end + three solves: all slow.
pytestmark = pytest.mark.slow

QUIET = {"position_sigma_m": 0.0, "roll_pitch_sigma_deg": 0.0, "yaw_sigma_deg": 0.0}
NOISE_FREE = {
    "simulation": {
        "seed": 3,
        "tunnel": {"length": 3.0},
        "measurement_camera": {
            "width": 1440,
            "height": 1440,
            "pixel_noise_px": 0.0,
            "spurious_fraction": 0.0,
        },
        "registration_camera": {
            "width": 1360,
            "height": 765,
            "pixel_noise_px": 0.0,
            "spurious_fraction": 0.0,
            "occlusion": {"arcs_per_frame": 0.0},
        },
        "laser": {"points_per_ring": 240, "blink": {"period_s": 4.0, "off_s": 0.2}},
        "calibration_error": {
            "measurement": {"focal_rel": 0.0},
            "laser": {"offset_m": 0.0, "tilt_x_deg": 0.0, "tilt_y_deg": 0.0},
            "residual": {"enabled": False},
        },
        "flight": {
            "cycle_length_m": 1.5,
            "mean_speed_mps": 0.5,
            "handoff_s": 2.0,
            "settle_s": 0.5,
            "measurement": {"wander": QUIET},
            # the flight this test was written for (tiny.yaml's; absent, it is the plan's)
            "registration": {"drift": {**QUIET, "oscillation_m": 0.0}, "standoff_m": 7.0},
        },
        "landmarks": {
            "min_side_px": 10.0,
            "corner_noise_px": 0.0,
            "ahead_m": 6.5,
            "angles_deg": [-15.0, 195.0],
        },
        "checkpoints": {"spacing_m": 1.5},
        "telemetry": {
            "yaw_drift_deg_per_min": 0.0,
            "roll_pitch_noise_deg": 0.0,
            "roll_pitch_bias_deg": 0.0,
            "flow_velocity_noise_mps": 0.0,
            "flow_scale_error": 0.0,
            "range_noise_m": 0.0,
        },
        "workers": 1,
    },
    "frontend": {"workers": 2},
}


# chi-square quantiles at p = 0.999 (scipy.stats.chi2.ppf(0.999, dof))
CHI2_999 = {3: 16.266, 6: 22.458}


@dataclass(frozen=True)
class NoiseFree:
    """The run: survey folder, loaded inputs (with truth), metrics and result folder per label."""

    root: Path
    inputs: Any
    metrics: dict[str, dict[str, Any]]
    folders: dict[str, Path]


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> NoiseFree:
    cfg = parse_config(NOISE_FREE)
    root = tmp_path_factory.mktemp("nf") / "survey"
    sim = simulate(cfg.simulation, name="noise_free")
    write_survey(root, sim.survey, sim.truth, extra_files=dict(sim.tlogs))
    m = run_frontend(load_survey(root), settings_from_config(cfg.frontend))
    write_measurements(root, m, config_to_yaml(cfg))
    inputs = load_inputs(root)
    folders = {meth: root.parent / meth for meth in ("none", "sequential", "graph")}
    out = {meth: solve_survey(cfg, inputs, meth, folders[meth]).metrics for meth in folders}
    fixed = cfg.solve.graph
    for family in ("section_scale", "odometry_scale", "section_bias", "fisheye"):
        fixed = fixed.toggled(family, False)
    cfg_fixed = cfg.model_copy(update={"solve": cfg.solve.model_copy(update={"graph": fixed})})
    folders["graph_no_calibration"] = root.parent / "g0"
    out["graph_no_calibration"] = solve_survey(
        cfg_fixed, inputs, "graph", folders["graph_no_calibration"]
    ).metrics
    # the registration-depth lever of the ring's scale (the next tests) holds only where nothing
    # but the registrations places the sections along the tunnel: the fisheye markers off
    for label, graph in (
        ("graph_fisheye_held", cfg.solve.graph.toggled("fisheye", False)),
        ("graph_no_calibration_no_markers", fixed),
    ):
        graph = graph.toggled("fisheye_markers", False)
        c = cfg.model_copy(update={"solve": cfg.solve.model_copy(update={"graph": graph})})
        folders[label] = root.parent / label
        out[label] = solve_survey(c, inputs, "graph", folders[label]).metrics
    return NoiseFree(root, inputs, out, folders)


def pose_table(run: NoiseFree, label: str) -> np.ndarray:
    """pose_errors.csv of one result (structured array: frame, ..._mm, rotation_deg)."""
    return np.genfromtxt(run.folders[label] / "pose_errors.csv", delimiter=",", names=True)


def registration_errors(run: NoiseFree) -> tuple[np.ndarray, np.ndarray]:
    """(delta (F, 4, 4), xi (F, 6)): error of every raw registration, est = true @ delta (right
    perturbation, P_true <- P_est), and its GTSAM tangent [rotation rad, translation m]."""
    import gtsam

    t = run.inputs.truth
    true = geo.invert_pose(t.wTq) @ t.wTp
    delta = geo.invert_pose(true) @ run.inputs.data.raw.qTp
    xi = np.array([gtsam.Pose3.Logmap(gtsam.Pose3(d)) for d in delta])
    return delta, xi


def joint_rotation_sigma_bound(run: NoiseFree) -> float:
    """Largest rotation error (rad) of the joint that its two registrations' covariances allow:
    the joint's rotation error vector is omega_a - omega_b (one true pose), covariance
    C_a + C_b (independent registrations); its norm is at most sqrt(chi2_3(0.999) lambda_max)."""
    d = run.inputs.data
    a, b = d_joint_frames(run)
    C = d.raw.qTp_cov[a][:3, :3] + d.raw.qTp_cov[b][:3, :3]
    return float(np.sqrt(CHI2_999[3] * np.linalg.eigvalsh(C).max()))


def d_joint_frames(run: NoiseFree) -> tuple[int, int]:
    """(a, b): the joint frames of cycles 1 and 2 as the methods report them."""
    a, b = run.metrics["none"]["joints"][0]["frames"]
    return int(a), int(b)


def assert_checkpoints_follow_the_poses(run: NoiseFree, label: str) -> None:
    """Each marker X is mapped by E = est_f true_f^-1 of its section f (a rigid motion whose
    rotation angle is the section's rotation error and which moves the camera centre p_f by the
    section's translation error), so |E X - X| <= translation_f + 2 sin(rot_f / 2) |X - p_f|."""
    t = run.inputs.truth
    pe = pose_table(run, label)
    row = {int(f): i for i, f in enumerate(pe["frame"])}
    markers = run.metrics[label]["checkpoint_error_mm"]["markers"]
    assert markers and all(mk["covered"] for mk in markers)
    for mk in markers:
        i = row[mk["frame"]]
        X = t.checkpoint_points[mk["section"]][mk["marker"]]
        lever_mm = np.linalg.norm(X - t.wTp[mk["frame"], :3, 3]) * 1e3
        rot = np.radians(pe["rotation_deg"][i])
        bound = pe["translation_mm"][i] + 2 * np.sin(rot / 2) * lever_mm
        assert np.linalg.norm(mk["error_mm"]) <= bound + 1e-4  # CSV: 6 decimals


def test_chaining_is_exact_to_the_registration_floor(run):
    """Chaining (eq. 3) of the joint sections a, b (one true pose) gives Q_1 <- Q_2 an error
    Delta = delta_a delta_b^-1 of the two registrations and nothing else."""
    m = run.metrics["none"]
    delta, xi = registration_errors(run)
    a, b = d_joint_frames(run)
    t = run.inputs.truth
    np.testing.assert_array_equal(t.wTp[a], t.wTp[b])  # the joint holds still (no wander)
    Delta = delta[a] @ geo.invert_pose(delta[b])
    theta = geo.rotation_angle(Delta[:3, :3])
    # the joint's rotation error is exactly that of Delta (1e-9 deg: rounding)
    assert m["cycle_rotation_error_deg"][1] == pytest.approx(np.degrees(theta), abs=1e-9)
    assert m["joints"][0]["joint_rotation_error_deg"] == pytest.approx(np.degrees(theta), abs=1e-9)
    # the two registrations are within their own reported covariance (chi2_6 at p = 0.999),
    # and so is the joint's rotation
    for f in (a, b):
        C = run.inputs.data.raw.qTp_cov[f]
        assert xi[f] @ np.linalg.solve(C, xi[f]) <= CHI2_999[6]
    assert theta <= joint_rotation_sigma_bound(run)
    # every section: cycle 1 is placed by its own registration (Q_1 is the true reference), so
    # its error is |t_delta_f|; in cycle 2 the joint adds |Delta(y_f) - y_f| with y_f the
    # section's position in P_b: <= 2 sin(theta / 2) |y_f| + |t_Delta| (triangle inequality)
    pe = pose_table(run, "none")
    frames = pe["frame"].astype(np.int64)
    own = np.linalg.norm(delta[frames, :3, 3], axis=1) * 1e3
    y = (geo.invert_pose(t.wTp[b]) @ t.wTp[frames])[:, :3, 3]
    joint = (2 * np.sin(theta / 2) * np.linalg.norm(y, axis=1) + np.linalg.norm(Delta[:3, 3])) * 1e3
    in2 = frames >= b
    np.testing.assert_allclose(pe["translation_mm"][~in2], own[~in2], atol=1e-5)  # 6 decimals
    assert np.all(pe["translation_mm"][in2] <= own[in2] + joint[in2] + 1e-5)
    assert_checkpoints_follow_the_poses(run, "none")


def test_sequential_stays_within_its_direction_floor(run):
    """Eq. 9 turns d_begin (mapped by the chaining) onto d_end. With eps_e, eps_b the angles of
    the two means to the true axis (the metrics' d_*_error_deg) and theta the chaining's joint
    error, the correction's angle is <= eps_e + eps_b + theta (triangle inequality through the
    true axis), and the corrected joint error lies between |angle - theta| and angle + theta
    (the metric on SO(3) is bi-invariant)."""
    m = run.metrics["sequential"]
    theta = run.metrics["none"]["cycle_rotation_error_deg"][1]
    j = m["joints"][0]
    assert j["adjusted"] and tuple(j["frames"]) == d_joint_frames(run)
    assert j["rotation_deg"] <= j["d_end_error_deg"] + j["d_begin_error_deg"] + theta + 1e-9
    err = m["cycle_rotation_error_deg"][1]
    assert abs(j["rotation_deg"] - theta) - 1e-9 <= err <= j["rotation_deg"] + theta + 1e-9
    assert_checkpoints_follow_the_poses(run, "sequential")
    # no drift and no corner noise: every frame's landmark rays equal the reference's, so
    # s_r = 1 and t_r = 0 (eq. 6-7) and the stabilised rays are the raw ones, bit for bit
    d = run.inputs.data
    np.testing.assert_array_equal(d.stab.status, d.raw.status)
    np.testing.assert_array_equal(d.stab.qTp, d.raw.qTp)
    for w_raw, w_stab in zip(d.windows["raw"], d.windows["stab"], strict=True):
        np.testing.assert_array_equal(w_raw.d, w_stab.d)
    by = m["direction_angle_deg"]["by_variant"]
    assert by["raw"] == by["stab"]


def test_graph_recovers_the_truth_tightly(run):
    """Registrations, exact telemetry odometry of both UAVs, hover and hand-off factors, the
    calibration held: no worse than chaining, its marginals cover the errors, and its joint
    rotation is within what the joint registrations' covariances allow."""
    m = run.metrics["graph_no_calibration"]
    assert m["pose_error_mm"]["rms"] < run.metrics["none"]["pose_error_mm"]["rms"]
    # noise-free data against noise-model sigmas: the errors must not exceed the marginals
    # (NEES mean at most its expectation, the dof)
    assert m["nees"]["n"] == m["frames_with_pose"] and m["nees"]["mean"] <= m["nees"]["dof"]
    assert np.radians(m["cycle_rotation_error_deg"][1]) <= joint_rotation_sigma_bound(run)
    assert_checkpoints_follow_the_poses(run, "graph_no_calibration")


def test_graph_calibration_on_a_short_survey_is_within_its_observability(run):
    """With the calibration families free on this 1.5 m-cycle survey (the fisheye's
    intrinsics held: the next test; the fisheye markers off in both solves, as they tie the
    sections to the markers and so take away the lever below) the ring's scale s is estimated
    from a 1.5 m depth baseline only. A ring scaled by s registers with the camera at s times
    its true position in Q (projection is invariant to scaling about Q's origin), so each
    section moves by (s - 1)(q_f - p_f) against the solution with the calibration held.
    Removing that lever must leave errors no larger than the held solution's largest: the
    scale estimate is what costs the accuracy, nothing else."""
    import yaml

    from tunnelgraph.evaluation.metrics import start_frame_rotation

    label = "graph_fisheye_held"
    m = run.metrics[label]
    assert np.radians(m["cycle_rotation_error_deg"][1]) <= joint_rotation_sigma_bound(run)
    s = yaml.safe_load((run.folders[label] / "solution.yaml").read_text())["section_scale"]
    free, held = pose_table(run, label), pose_table(run, "graph_no_calibration_no_markers")
    np.testing.assert_array_equal(free["frame"], held["frame"])
    f = free["frame"].astype(np.int64)
    t = run.inputs.truth
    lever = (t.wTq[f, :3, 3] - t.wTp[f, :3, 3]) @ start_frame_rotation(t) * 1e3  # mm
    axes = ("axial_mm", "lateral_mm", "vertical_mm")  # the columns of start_frame_rotation
    e_free = np.column_stack([free[k] for k in axes])
    rest = e_free - (s - 1.0) * lever
    assert np.all(np.linalg.norm(rest, axis=1) <= held["translation_mm"].max())
    assert_checkpoints_follow_the_poses(run, label)


def test_graph_fisheye_correction_without_a_camera_error_is_zero_within_its_sigma(run):
    """The survey's fisheye model is exact here: the correction the graph estimates for its
    intrinsics must be zero within 3 of the sigmas it reports for it (calibration stage), and
    every checkpoint error must still follow from its section's pose error."""
    import yaml

    sol = yaml.safe_load((run.folders["graph"] / "solution.yaml").read_text())
    est = sol["fisheye_correction"]
    sd = sol["calibration_sigma"]["fisheye_correction"]
    assert set(est) == set(sd) == {"focal_rel", "cx_px", "cy_px", "k1"}
    for k in est:
        assert sd[k] > 0 and abs(est[k]) <= 3 * sd[k], (k, est[k], sd[k])
    assert_checkpoints_follow_the_poses(run, "graph")
