"""The fisheye-intrinsics family (`solve.graph.fisheye`): the graph refines the measurement
camera's focal length, principal point and k1 through each registration's front-end
sensitivity to them. Fault injection into the measurements of a constructed survey: every
registration is replaced by the one a camera off by a known correction would have given, to
first order (qTp Exp(-S_i c)); the graph must find the correction and the poses."""

from dataclasses import replace

import numpy as np
import pytest
from test_solve_gn import survey

from tunnelgraph import geometry as geo
from tunnelgraph.backend.graph import solve_graph
from tunnelgraph.backend.graph.solve import apply_calibration
from tunnelgraph.config import GraphConfig
from tunnelgraph.records import FISHEYE_KEYS

gtsam = pytest.importorskip("gtsam")

C_TRUE = np.array([0.002, 0.6, -0.8, 0.0015])  # relative focal, cx px, cy px, k1
GRAPH = {
    "section_bias": {"enabled": True},
    "section_scale": {"enabled": True},
    "odometry_scale": {"enabled": False},
    "registration_focal": {"enabled": False},
    "fisheye": {
        "enabled": True,
        "sigma_focal": 0.005,
        "sigma_principal_px": 2.0,
        "sigma_k1": 0.005,
    },
    "noise": {"self_check": False},
    "robust": {"loss": "none"},
    "calibration": {"stride": 2, "cycles": 5},
}


def sensitivities(qTp: np.ndarray) -> np.ndarray:
    """(F, 6, 4) made-up sensitivities that change with the registered distance d, as the
    front-end's do (the lever of a ray-angle error grows with range), so that no constant
    pose bias or scale can stand in for them."""
    d = np.linalg.norm(qTp[:, :3, 3], axis=1)
    S = np.zeros((len(d), 6, 4))
    S[:, 5, 0] = 4.0 * d**2  # focal: depth, growing faster than a scale would
    S[:, 1, 1], S[:, 3, 1] = 0.01 * d, 0.005  # cx: yaw and sideways
    S[:, 0, 2], S[:, 4, 2] = 0.01 * d, 0.006 * d**2  # cy: pitch and height
    S[:, 3, 3] = 5.0 * d**2  # k1: sideways
    return S


@pytest.fixture(scope="module")
def injected():
    data, q1Tp = survey(cycles=6, sections=10, seed=7)
    res = data.res
    S = sensitivities(res.qTp)
    seen = res.qTp @ geo.exp_se3(-(S @ C_TRUE))  # the registrations of the uncorrected camera
    bad = replace(data, res=replace(res, qTp=seen, qTp_dcam=S))
    on = solve_graph(bad, GraphConfig(**GRAPH))
    held = solve_graph(bad, GraphConfig(**{**GRAPH, "fisheye": {"enabled": False}}))
    return q1Tp, on, held


def rms_mm(sol, q1Tp) -> float:
    e = geo.invert_pose(q1Tp[sol.frames]) @ sol.poses
    return float(np.sqrt(np.mean(np.sum(e[:, :3, 3] ** 2, axis=1))) * 1e3)


def test_the_graph_finds_the_injected_correction_within_its_sigma(injected):
    _, on, _ = injected
    est = np.array(on.calibration.fisheye)
    sig = on.info["calibration_sigma"]["fisheye_correction"]
    sd = np.array([sig[k] for k in FISHEYE_KEYS])
    prior = np.array([0.005, 2.0, 2.0, 0.005])
    assert np.all(sd < 0.6 * prior)  # the survey observes every parameter (focal least)
    assert np.all(np.abs(est - C_TRUE) <= 3 * sd), (est, C_TRUE, sd)


def test_the_correction_brings_the_poses_back(injected):
    q1Tp, on, held = injected
    assert rms_mm(on, q1Tp) < 0.5 * rms_mm(held, q1Tp), (rms_mm(on, q1Tp), rms_mm(held, q1Tp))
    assert np.allclose(held.calibration.fisheye, 0.0, atol=1e-9)  # held by its tight prior


def test_apply_calibration_moves_each_registration_by_its_sensitivity():
    rng = np.random.default_rng(1)
    qTp = np.stack([geo.make_pose(geo.exp_so3(rng.normal(0, 0.1, 3)), rng.normal(0, 3, 3))] * 3)
    S = rng.normal(0, 0.1, (3, 6, 4))
    S[2] = np.nan  # a frame without sensitivities keeps its registration
    c = np.array([0.01, 0.2, -0.1, 0.003])
    out = apply_calibration(qTp, np.eye(4), 1.0, S, c)
    for i in range(2):
        want = qTp[i] @ gtsam.Pose3.Expmap(S[i] @ c).matrix()
        np.testing.assert_allclose(out[i], want, atol=1e-12)
    np.testing.assert_allclose(out[2], qTp[2], atol=1e-12)
    np.testing.assert_allclose(apply_calibration(qTp, np.eye(4), 1.0, S, np.zeros(4)), qTp)


def test_the_sections_are_retriangulated_through_the_corrected_fisheye():
    """A solution's fisheye correction re-triangulates the cloud's points: each point back to
    its pixel through the survey's camera, then through the corrected camera onto the same
    laser plane; the bias and scale follow as before (p_true = B (p_c / s))."""
    from tunnelgraph.backend.graph.solve import calibrated_sections
    from tunnelgraph.cameras import FisheyeCamera, fisheye_with
    from tunnelgraph.records import Calibration, LaserPlane

    data, _ = survey(cycles=2, sections=4, seed=1)
    cam = FisheyeCamera(2880, 2880, 698.5, 698.5, 1439.5, 1439.5, (0.012, -0.0025, 0.0, 0.0))
    laser = LaserPlane(np.array([0.0, 0.0, 1.0]), 0.45)
    phi = np.linspace(-np.pi, np.pi, 50, endpoint=False)
    r = 3.0 + 0.5 * np.cos(phi)
    p = np.stack([r * np.cos(phi), r * np.sin(phi), np.full_like(phi, 0.45)], axis=1)
    res = replace(data.res, p_y=p.astype(np.float32), p_offsets=np.array([0, 50] + [50] * 7))
    c = (0.002, 0.7, -0.4, 0.001)
    B = geo.make_pose(geo.exp_so3([0.01, -0.02, 0.0]), [0.0, 0.0, 0.0])
    cal = Calibration(B, 0.98, {}, c)
    out = calibrated_sections(res, cal, cam, laser).p_y.astype(float)
    uv, ok = cam.project(p.astype(np.float32).astype(float))
    assert ok.all()
    ray = fisheye_with(cam, c).unproject(uv)
    want = geo.transform_points(B, ray * (0.45 / ray[:, 2:3]) / 0.98)
    np.testing.assert_allclose(out, want, atol=1e-5)
    assert np.abs(out - geo.transform_points(B, p / 0.98)).max() > 0.01  # it moved them
    # without the camera (second-stage graph inputs) only B and s apply
    plain = calibrated_sections(res, cal).p_y.astype(float)
    np.testing.assert_allclose(plain, geo.transform_points(B, p / 0.98), atol=1e-5)
