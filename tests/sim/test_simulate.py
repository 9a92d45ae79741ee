"""Simulator tests: determinism, sensor models against geometry, motion, landmarks, telemetry."""

import numpy as np
import pytest

from tunnelgraph import geometry as geo
from tunnelgraph.io.survey import write_survey
from tunnelgraph.io.tlog import read_tlog
from tunnelgraph.sim.simulate import (
    build_cameras,
    build_lasers,
    build_tunnel,
    simulate,
    world_R_ned,
)
from tunnelgraph.tunnel import cast_rays

from conftest import NOISE_FREE, tiny


@pytest.fixture(scope="module")
def clean(tiny_noise_free):
    # (cfg, simulate(cfg)) of tiny(**NOISE_FREE): one session fixture, shared with test_lightsection
    return tiny_noise_free


@pytest.mark.slow  # four simulations of tiny.yaml
def test_same_config_same_bytes(tmp_path, tiny_config):
    a = write_survey(
        tmp_path / "a", *(lambda s: (s.survey, s.truth))(simulate(tiny_config.simulation))
    )
    cfg2 = tiny_config.simulation.model_copy(update={"workers": 2})
    s2 = simulate(cfg2)
    b = write_survey(tmp_path / "b", s2.survey, s2.truth, extra_files=s2.tlogs)
    for rel in ("survey.yaml", "frames.npz", "ground_truth/truth.npz", "ground_truth/truth.yaml"):
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    s3 = simulate(tiny_config.simulation)
    assert s3.tlogs == s2.tlogs
    # A different seed changes the data.
    s4 = simulate(tiny_config.simulation.model_copy(update={"seed": 4}))
    assert not np.array_equal(s4.survey.frames.q_px[:50], s3.survey.frames.q_px[:50])


def test_measurement_pixels_triangulate_onto_the_true_lining(clean):
    cfg, sim = clean
    tunnel = build_tunnel(cfg)
    p_cam, _, _, _ = build_cameras(cfg)
    laser, _ = build_lasers(cfg)
    f, t = sim.survey.frames, sim.truth
    n = np.asarray(laser.normal)
    worst, count = 0.0, 0
    for i in range(0, f.n, 7):
        uv = f.p_pixels(i).astype(float)
        if not f.laser_on[i]:
            assert len(uv) == 0
            continue
        rays = p_cam.unproject(uv)
        pts = rays * (laser.offset / (rays @ n))[:, None]  # ray-plane intersection
        w = geo.transform_points(t.wTp[i], pts)
        worst = max(worst, np.abs(tunnel.inside(w)).max())
        count += len(uv)
    assert count > 1000
    # Pixels are stored as float32 (~1e-4 px); that maps to well under 0.1 mm on the lining.
    assert worst < 1e-4


def test_registration_pixels_see_the_laser_ring(clean):
    cfg, sim = clean
    tunnel = build_tunnel(cfg)
    _, _, q_cam, _ = build_cameras(cfg)
    laser, _ = build_lasers(cfg)
    f, t = sim.survey.frames, sim.truth
    worst, count = 0.0, 0
    for i in range(0, f.n, 5):
        uv = f.q_pixels(i).astype(float)
        if len(uv) == 0:
            continue
        assert np.all((uv >= -0.5) & (uv <= [q_cam.width - 0.5, q_cam.height - 0.5]))
        rays = geo.transform_points(t.wTq[i], q_cam.unproject(uv)) - t.wTq[i, :3, 3]
        o = np.broadcast_to(t.wTq[i, :3, 3], rays.shape)
        hit = o + cast_rays(tunnel, o, rays)[:, None] * rays
        # The lining point seen by the registration camera lies in the true laser plane.
        p = geo.transform_points(geo.invert_pose(t.wTp[i]), hit)
        worst = max(worst, np.abs(p @ np.asarray(laser.normal) - laser.offset).max())
        count += len(uv)
    assert count > 500
    assert worst < 1e-3


def test_ring_visibility_grows_with_distance(clean):
    cfg, sim = clean
    f, t = sim.survey.frames, sim.truth
    d = np.linalg.norm(t.wTp[:, :3, 3] - t.wTq[:, :3, 3], axis=1)
    nq = np.diff(f.q_offsets)
    on = f.laser_on & ~f.handoff
    near = nq[on & (d < np.quantile(d[on], 0.2))].mean()
    far = nq[on & (d > np.quantile(d[on], 0.8))].mean()
    ppr = cfg.laser.points_per_ring
    assert 0 < near < far <= ppr
    assert far / ppr > 0.5  # most of the ring is in view from the far end of a cycle


def test_assumed_calibration_carries_the_configured_error(tiny_sim, tiny_config):
    cfg = tiny_config.simulation
    s, t = tiny_sim.survey, tiny_sim.truth
    rel = cfg.calibration_error.measurement.focal_rel
    assert s.measurement_camera.fx == pytest.approx(t.measurement_camera.fx * (1 + rel))
    assert s.laser.offset == pytest.approx(t.laser.offset + cfg.calibration_error.laser.offset_m)
    tilt = np.degrees(np.arccos(np.dot(s.laser.normal, t.laser.normal)))
    assert tilt == pytest.approx(np.hypot(0.05, 0.05), rel=1e-3)


def test_landmark_corners_are_projections_of_the_true_markers(clean):
    cfg, sim = clean
    _, _, q_cam, _ = build_cameras(cfg)
    f, t = sim.survey.frames, sim.truth
    assert len(f.lm_id) > 100
    qTw = geo.invert_pose(t.wTq[f.lm_frame])
    idx = np.searchsorted(t.landmark_ids, f.lm_id)
    uv, ok = q_cam.project(geo.transform_points(qTw, t.landmark_corners[idx]).reshape(-1, 3))
    assert ok.all()
    assert np.abs(uv.reshape(-1, 4, 2) - f.lm_corners).max() < 1e-3
    # Every marker is seen, and the next cycle's markers are also seen from the earlier hover.
    assert set(f.lm_id) == set(t.landmark_ids)
    seen_cycles = {c: set(f.cycle[f.lm_frame[f.lm_id == c]]) for c in t.landmark_ids}
    assert any(len(v) > 1 for v in seen_cycles.values())


def test_timeline_and_handoff_motion(tiny_sim, tiny_config):
    cfg = tiny_config.simulation
    s, t = tiny_sim.survey, tiny_sim.truth
    f = s.frames
    assert len(s.cycles) == 2
    assert np.allclose(np.diff(f.time), 1 / cfg.measurement_camera.fps)
    c1, c2 = s.cycles
    assert c2.handoff_first == c1.last_frame + 1 and c2.first_frame == c2.handoff_last + 1
    ho = slice(c1.last_frame, c2.first_frame + 1)
    # During the hand-off the measurement UAV only drifts; the registration UAV moves a cycle.
    p_move = np.linalg.norm(t.wTp[ho, :3, 3] - t.wTp[c1.last_frame, :3, 3], axis=1).max()
    q_move = t.wTq[c2.first_frame, 0, 3] - t.wTq[c1.last_frame, 0, 3]
    assert p_move < 0.15
    assert q_move == pytest.approx(cfg.flight.cycle_length_m, abs=0.15)
    # Over the survey the ring travels the configured length.
    ring = t.wTp[:, :3, 3] + t.wTp[:, :3, 2] * t.laser.offset
    assert ring[-1, 0] - ring[0, 0] == pytest.approx(cfg.tunnel.length, abs=0.15)


def test_checkpoints_on_the_lining(tiny_sim, tiny_config):
    tunnel = build_tunnel(tiny_config.simulation)
    t = tiny_sim.truth
    assert t.checkpoint_points.shape == (3, 4, 3)  # 0, 1.5, 3.0 m with 4 markers each
    assert np.abs(tunnel.inside(t.checkpoint_points)).max() < 1e-9


def test_telemetry_logs_match_the_true_motion(tmp_path, tiny_sim, tiny_config):
    cfg = tiny_config.simulation
    t = tiny_sim.truth
    path = tmp_path / "m.tlog"
    path.write_bytes(tiny_sim.tlogs["telemetry/measurement.tlog"])
    res = read_tlog(path)
    lg = res.log
    assert res.n_bad == 0 and not res.truncated
    dur = tiny_sim.survey.frames.time[-1]
    off = cfg.telemetry.clock_offset_s.measurement
    assert len(lg.attitude_t) == pytest.approx((dur + 10) * cfg.telemetry.attitude_hz, abs=2)
    assert lg.attitude_t[0] == pytest.approx(off - 5.0, abs=0.05)
    # Attitude vs truth at camera frames (boot time = camera time + offset).
    bTp = tiny_sim.survey.bTp
    wTb = t.wTp @ geo.invert_pose(bTp)
    nRb = world_R_ned(np.deg2rad(cfg.telemetry.tunnel_heading_deg)).T @ wTb[:, :3, :3]
    rpy_true = geo.matrix_to_rpy(nRb)
    tf = tiny_sim.survey.frames.time + off
    for k in range(3):
        est = np.interp(tf, lg.attitude_t, np.unwrap(lg.attitude_rpy[:, k]))
        err = np.angle(np.exp(1j * (est - rpy_true[:, k])))
        bound = 1.5 if k < 2 else 1.0  # deg: bias + noise (roll/pitch), yaw drift over 10 s
        assert np.degrees(np.abs(err)).max() < bound
    # Rangefinder: height above the flat invert / cos(tilt).
    h = np.interp(tf, lg.distance_t, lg.distance_m)
    assert np.abs(h - wTb[:, 2, 3]).max() < 0.1
    # Optical-flow odometry: displacement along the tunnel within the flow scale error.
    north = np.interp(tf, lg.position_t, lg.position_ned[:, 0])
    east = np.interp(tf, lg.position_t, lg.position_ned[:, 1])
    psi = np.deg2rad(cfg.telemetry.tunnel_heading_deg)
    along = (north - north[0]) * np.cos(psi) + (east - east[0]) * np.sin(psi)
    true_along = wTb[:, 0, 3] - wTb[0, 0, 3]
    assert along[-1] == pytest.approx(true_along[-1], rel=0.05, abs=0.05)
    # The registration UAV's log is a separate system with its own clock.
    path2 = tmp_path / "r.tlog"
    path2.write_bytes(tiny_sim.tlogs["telemetry/registration.tlog"])
    r2 = read_tlog(path2).log
    assert r2.system_id == 2
    assert r2.attitude_t[0] == pytest.approx(
        cfg.telemetry.clock_offset_s.registration - 5, abs=0.05
    )


@pytest.mark.slow  # a simulation of its own
def test_curved_tunnel_simulates_and_stays_inside():
    cfg = tiny(tunnel={"alignment": {"radius": 40.0, "grade": 0.02}, "length": 3.0})
    sim = simulate(cfg)
    tunnel = build_tunnel(cfg)
    assert np.all(tunnel.inside(sim.truth.wTp[:, :3, 3]) > 0.5)
    assert np.all(tunnel.inside(sim.truth.wTq[:, :3, 3]) > 0.5)
    assert len(sim.survey.frames.q_px) > 1000


def test_design_profile_from_file(tmp_path):
    from conftest import shared_file

    prof = shared_file("tunnel_profiles", "maoliling_design_secondary_lining.txt")
    cfg = tiny(
        tunnel={"profile": {"kind": "polyline", "path": str(prof)}},
        flight={"measurement": {"height_m": 5.0}, "registration": {"height_m": 5.0}},
    )
    sim = simulate(cfg)
    tunnel = build_tunnel(cfg)
    assert tunnel.profile.width == pytest.approx(15.4, abs=0.1)
    assert len(sim.survey.frames.p_px) > 1000


def test_fisheye_body_occlusion_hides_its_sectors():
    cfg = tiny(
        measurement_camera={
            "spurious_fraction": 0.0,
            "pixel_noise_px": 0.0,
            "body_occlusion": [{"center_deg": 90.0, "width_deg": 30.0}],
        }
    )
    sim = simulate(cfg)
    p_cam = build_cameras(cfg)[0]
    px = sim.survey.frames.p_px.astype(float)
    az = np.degrees(np.arctan2(px[:, 1] - p_cam.cy, px[:, 0] - p_cam.cx))
    assert len(px) > 1000
    assert not np.any(np.abs(az - 90.0) < 14.9)
    assert np.any(np.abs(az - 90.0) < 20.0)


# --- registration-camera faults (issue 16, item 9) ----------------------------------------------

FAULTS = {"faults": {"fraction": 0.3, "ghost_axial_m": [0.15, 0.25], "occluded_deg": [240, 270]}}


@pytest.fixture(scope="module")
def faulty_pair(tiny_noise_free):
    """(clean, faulty) tiny surveys of the same seed, noise free."""
    from tunnelgraph.sim.simulate import simulate

    clean = tiny_noise_free[1]
    over = dict(NOISE_FREE)
    over["registration_camera"] = {**NOISE_FREE["registration_camera"], **FAULTS}
    return clean, simulate(tiny(**over))


def test_faults_are_off_by_default(tiny_sim, tiny_config):
    assert tiny_config.simulation.registration_camera.faults.fraction == 0
    assert tiny_sim.faults is None


def test_faults_change_only_the_registration_pixels_of_faulty_frames(faulty_pair):
    clean, bad = faulty_pair
    plan = bad.faults
    assert plan is not None
    fc, fb = clean.survey.frames, bad.survey.frames
    assert np.array_equal(fc.p_px, fb.p_px) and np.array_equal(fc.lm_corners, fb.lm_corners)
    assert 0.2 < plan.faulty.mean() < 0.4 and not np.any(plan.faulty & ~fc.laser_on)
    for i in range(fc.n):
        same = np.array_equal(fc.q_pixels(i), fb.q_pixels(i))
        assert same != bool(plan.faulty[i]), i


def test_a_faulty_frame_shows_a_second_ring_and_hides_most_of_the_first(faulty_pair):
    """Noise free: every pixel of a faulty frame lies on the true ring or on the ring the
    laser casts from its emitter moved by the planned offset; most of the true ring is gone."""
    from tunnelgraph.sim.simulate import ring_world

    clean, bad = faulty_pair
    cam, t = bad.truth.registration_camera, bad.truth
    i = int(np.flatnonzero(bad.faults.faulty)[len(np.flatnonzero(bad.faults.faulty)) // 2])
    uv_c, uv_b = clean.survey.frames.q_pixels(i), bad.survey.frames.q_pixels(i)
    phi = np.linspace(0, 2 * np.pi, 4000, endpoint=False)[None]
    wTe = t.wTp[i : i + 1] @ geo.make_pose(np.eye(3), bad.faults.ghost_p[i])
    ghost, _ = cam.project(
        geo.transform_points(
            geo.invert_pose(t.wTq[i]), ring_world(bad.world.tunnel, wTe, t.laser, phi)[0]
        )
    )
    from scipy.spatial import cKDTree

    on_true = cKDTree(uv_c).query(uv_b)[0] < 1e-6
    on_ghost = cKDTree(ghost[np.isfinite(ghost).all(axis=1)]).query(uv_b)[0] < 2.0
    assert np.all(on_true | on_ghost)
    assert on_true.sum() < 0.5 * len(uv_c) and on_ghost.sum() > 0.5 * len(uv_c)


def test_faults_are_not_rendered():
    from tunnelgraph.config import parse_config

    with pytest.raises(Exception, match="pixel lists only"):
        parse_config(
            {
                "simulation": {
                    "registration_camera": {"faults": {"fraction": 0.2}},
                    "render": {"enabled": True},
                }
            }
        )
