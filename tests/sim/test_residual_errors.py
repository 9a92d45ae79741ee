"""The simulator's residual errors (`calibration_error.residual`): drawn per seed with their
configured sigmas, and each one applied where the hardware has it."""

import numpy as np
import pytest

from tunnelgraph import geometry as geo
from tunnelgraph.cameras import fisheye_focal_for_fov, pinhole_focal_for_hfov
from tunnelgraph.sim.simulate import (
    RESIDUAL_EDGE_THETA_DEG,
    body_T_cameras,
    build_cameras,
    build_lasers,
    draw_residual_errors,
    frame_time_jitter,
    simulate,
    true_body_T_cameras,
)

from conftest import NOISE_FREE, tiny


def test_off_draws_nothing_and_leaves_the_configured_errors_alone():
    cfg = tiny(**NOISE_FREE)
    res = draw_residual_errors(cfg)
    assert all(v == 0 or v == [0.0] * 6 for v in res.as_dict().values())
    p_true, p_as, q_true, q_as = build_cameras(cfg)
    assert p_as.k == p_true.k and (p_as.cx, p_as.cy) == (p_true.cx, p_true.cy)
    assert q_as.dist == q_true.dist and q_as.fx == q_true.fx
    assert build_lasers(cfg)[0].cone_deg == 0.0
    for a, b in zip(body_T_cameras(cfg), true_body_T_cameras(cfg), strict=True):
        np.testing.assert_array_equal(a, b)
    assert np.all(frame_time_jitter(cfg, 50) == 0)


def test_draws_are_per_seed_with_the_configured_sigmas():
    """Over 400 seeds every drawn value has mean ~0 and the std its sigma asks for, counted in
    the unit the sigma is given in (pixels at 80 deg off-axis, pixels at the side edge, ...)."""
    base = tiny()
    r = base.calibration_error.residual
    m, q = base.measurement_camera, base.registration_camera
    fx = fisheye_focal_for_fov(m.width, m.height, m.fov_deg, m.k)
    th = np.deg2rad(RESIDUAL_EDGE_THETA_DEG)
    fq = pinhole_focal_for_hfov(q.width, q.hfov_deg)
    x = 0.5 * q.width / fq
    rows = []
    for seed in range(400):
        d = draw_residual_errors(base.model_copy(update={"seed": seed}))
        rows.append(
            [
                d.fisheye_k1 * fx * th**3,  # px of radius at 80 deg
                d.fisheye_cx_px,
                d.fisheye_cy_px,
                d.registration_focal_rel,
                d.registration_k1 * fq * x**3,  # px at the side edge
                d.laser_cone_deg,
                *d.mount_p,
                *d.mount_q,
            ]
        )
    a = np.asarray(rows)
    want = [
        r.fisheye_edge_px,
        r.fisheye_principal_point_px,
        r.fisheye_principal_point_px,
        r.registration_focal_rel,
        r.registration_edge_px,
        r.laser_cone_deg,
        *[r.mounting_deg] * 3,
        *[r.mounting_m] * 3,
        *[r.mounting_deg] * 3,
        *[r.mounting_m] * 3,
    ]
    assert min(want) > 0  # every residual error is on by default
    # 400 normal draws: the sample std is within 12 % (3.4 sigma of its 3.5 % spread)
    np.testing.assert_allclose(a.std(axis=0), want, rtol=0.12)
    assert np.all(np.abs(a.mean(axis=0)) < 0.2 * np.asarray(want))
    # the streams are independent of each other (no two columns correlate)
    c = np.corrcoef(a.T)
    assert np.abs(c[np.triu_indices_from(c, 1)]).max() < 0.2
    # the same seed draws the same values
    assert draw_residual_errors(base) == draw_residual_errors(base.model_copy())


@pytest.fixture(scope="module")
def strong():
    """A noise-free tiny survey with large residual errors (sigmas x 20-50) so that each
    one's effect is far above rounding."""
    over = dict(NOISE_FREE)
    over["calibration_error"] = dict(
        NOISE_FREE["calibration_error"],
        residual={
            "enabled": True,
            "fisheye_edge_px": 20.0,
            "fisheye_principal_point_px": 10.0,
            "registration_focal_rel": 0.05,
            "registration_edge_px": 20.0,
            "laser_cone_deg": 1.0,
            "mounting_deg": 2.0,
            "mounting_m": 0.05,
            "frame_time_jitter_s": 0.005,
        },
    )
    cfg = tiny(**over)
    return cfg, simulate(cfg), draw_residual_errors(cfg)


def test_pixel_model_errors_enter_the_assumed_cameras(strong):
    cfg, sim, d = strong
    p_true, p_as, q_true, q_as = build_cameras(cfg)
    s = sim.survey
    assert s.measurement_camera == p_as and sim.truth.measurement_camera == p_true
    assert p_as.k[0] - p_true.k[0] == pytest.approx(d.fisheye_k1, abs=1e-15)
    assert p_as.cx - p_true.cx == pytest.approx(d.fisheye_cx_px)
    assert p_as.cy - p_true.cy == pytest.approx(d.fisheye_cy_px)
    assert q_as.fx / q_true.fx - 1 == pytest.approx(d.registration_focal_rel)
    assert q_as.dist[0] - q_true.dist[0] == pytest.approx(d.registration_k1, abs=1e-15)
    assert sim.truth.residual_errors == d.as_dict()


def test_the_true_laser_is_a_cone(strong):
    """Every true ring point lies on the cone z - z0 = rho tan(c) about the plane's normal (the
    camera frame's z), c the drawn angle; the assumed laser stays a plane."""
    cfg, sim, d = strong
    assert abs(d.laser_cone_deg) > 0.1
    z0 = cfg.laser.offset_m
    pts = np.vstack([p[np.isfinite(p).all(axis=1)] for p in sim.p_true_points[::5]])
    rho = np.hypot(pts[:, 0], pts[:, 1])
    np.testing.assert_allclose(
        pts[:, 2] - z0, rho * np.tan(np.deg2rad(d.laser_cone_deg)), atol=1e-9
    )
    assert not hasattr(sim.survey.laser, "cone_deg")


def test_mounting_error_moves_the_true_cameras_not_the_stated_ones(strong):
    cfg, sim, d = strong
    design = body_T_cameras(cfg)
    np.testing.assert_array_equal(sim.survey.bTp, design[0])
    np.testing.assert_array_equal(sim.survey.bTq, design[1])
    mounted = (sim.world.bTp, sim.world.bTq)
    for stated, true, m in zip(design, mounted, (d.mount_p, d.mount_q), strict=True):
        e = geo.invert_pose(stated) @ true  # the error in the camera frame
        np.testing.assert_allclose(np.rad2deg(geo.log_so3(e[:3, :3])), m[:3], atol=1e-9)
        np.testing.assert_allclose(e[:3, 3], m[3:], atol=1e-12)
    # the truth is the mounted camera: body pose at the frame's true time times the true mount
    times = sim.survey.frames.time
    t_true = times + frame_time_jitter(cfg, len(times))
    idx = np.arange(0, len(times), 37)
    np.testing.assert_allclose(
        sim.truth.wTp[idx], sim.world.motion.measurement(t_true[idx]) @ sim.world.bTp, atol=1e-12
    )
    np.testing.assert_allclose(
        sim.truth.wTq[idx], sim.world.motion.registration(t_true[idx]) @ sim.world.bTq, atol=1e-12
    )


def test_frame_times_jitter_about_their_stamps(strong):
    cfg, sim, d = strong
    times = sim.survey.frames.time
    fps = cfg.measurement_camera.fps
    np.testing.assert_allclose(times, np.arange(len(times)) / fps)  # stamps stay nominal
    j = frame_time_jitter(cfg, len(times))
    assert np.abs(j).max() <= 0.4 / fps + 1e-15
    assert j.std() == pytest.approx(d.jitter_sigma_s, rel=0.15)
    # the registration camera's (rendered) frames have their own jitter
    assert not np.array_equal(j, frame_time_jitter(cfg, len(times), 1))
    # the poses really are at the jittered times: the stamp's pose differs by the motion
    moved = sim.world.motion.measurement(times) @ sim.world.bTp
    step = np.linalg.norm(moved[:, :3, 3] - sim.truth.wTp[:, :3, 3], axis=1)
    assert step.max() > 1e-4
