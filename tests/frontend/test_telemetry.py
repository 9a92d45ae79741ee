"""Tests of telemetry resampling, clock alignment and priors (`tunnelgraph.frontend.telemetry`)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from tunnelgraph import geometry as geo
from tunnelgraph.config import TelemetryConfig
from tunnelgraph.frontend import telemetry as tm
from tunnelgraph.io.tlog import TelemetryLog, read_tlog
from tunnelgraph.records import Gap
from tunnelgraph.sim.simulate import build_tunnel, world_R_ned

from conftest import shared_file

FPS = 30.0


def make_log(
    att_t: np.ndarray,
    rpy: np.ndarray,
    pos_t: np.ndarray | None = None,
    pos: np.ndarray | None = None,
    dist_t: np.ndarray | None = None,
    dist: np.ndarray | None = None,
    **kw,
) -> TelemetryLog:
    """A TelemetryLog from the streams given (others empty)."""
    pos_t = np.zeros(0) if pos_t is None else pos_t
    pos = np.zeros((pos_t.size, 3)) if pos is None else pos
    dist_t = np.zeros(0) if dist_t is None else dist_t
    dist = np.zeros(dist_t.size) if dist is None else dist
    fields = dict(
        system_id=1,
        boot_unix_s=1.7e9,
        attitude_t=att_t,
        attitude_rpy=rpy,
        attitude_rates=np.zeros((att_t.size, 3)),
        position_t=pos_t,
        position_ned=pos,
        velocity_ned=np.zeros((pos_t.size, 3)),
        distance_t=dist_t,
        distance_m=dist,
        system_time_t=np.zeros(0),
        heartbeat_t=np.zeros(0),
        distance_min_m=0.2,
        distance_max_m=12.0,
    )
    fields.update(kw)
    return TelemetryLog(**fields)


def drop_block(log: TelemetryLog, t0: float, t1: float) -> TelemetryLog:
    """`log` without any sample of any stream in [t0, t1)."""

    def keep(t: np.ndarray) -> np.ndarray:
        return (t < t0) | (t >= t1)

    a, p, d = keep(log.attitude_t), keep(log.position_t), keep(log.distance_t)
    return dataclasses.replace(
        log,
        attitude_t=log.attitude_t[a],
        attitude_rpy=log.attitude_rpy[a],
        attitude_rates=log.attitude_rates[a],
        position_t=log.position_t[p],
        position_ned=log.position_ned[p],
        velocity_ned=log.velocity_ned[p],
        distance_t=log.distance_t[d],
        distance_m=log.distance_m[d],
    )


def noise_from_config(tc: TelemetryConfig) -> tm.TelemetryNoise:
    """What a caller does: map the simulator's config onto the noise record."""
    return tm.TelemetryNoise(
        roll_pitch_noise_deg=tc.roll_pitch_noise_deg,
        roll_pitch_bias_deg=tc.roll_pitch_bias_deg,
        yaw_drift_deg_per_min=tc.yaw_drift_deg_per_min,
        flow_velocity_noise_mps=tc.flow_velocity_noise_mps,
        flow_scale_error=tc.flow_scale_error,
        position_z_noise_m=tc.range_noise_m,
        range_noise_m=tc.range_noise_m,
    )


def tangent_errors(T_est: np.ndarray, T_true: np.ndarray) -> np.ndarray:
    """(N, 6) GTSAM Pose3 local coordinates [rotation, translation] of T_true in T_est."""
    E = geo.invert_pose(T_est) @ T_true
    return np.concatenate([geo.log_so3(E[:, :3, :3]), E[:, :3, 3]], axis=1)


def nees(xi: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Squared Mahalanobis distances xi^T cov^-1 xi, (N,)."""
    return np.einsum("ni,ni->n", xi, np.linalg.solve(cov, xi[..., None])[..., 0])


# ---------------------------------------------------------------------------------------------
# Resampling


def test_attitude_interpolates_across_the_yaw_wrap() -> None:
    t = np.array([10.0, 10.1, 10.2])
    yaw = np.deg2rad([178.0, -178.0, -174.0])
    log = make_log(t, np.column_stack([[0.1, 0.2, 0.3], [0.0, 0.0, 0.0], yaw]))
    res = tm.attitude_at(log, [10.0, 10.05, 10.15, 10.2])
    assert res.valid.all()
    np.testing.assert_allclose(res.values[:, 0], [0.1, 0.15, 0.25, 0.3], atol=1e-12)
    got_yaw = np.rad2deg(res.values[:, 2])
    np.testing.assert_allclose(np.abs(got_yaw[1]), 180.0, atol=1e-9)
    np.testing.assert_allclose(got_yaw[[0, 2, 3]], [178.0, -176.0, -174.0], atol=1e-9)
    assert np.all(np.abs(res.values[:, [0, 2]]) <= np.pi)


def test_resampling_outside_coverage_and_in_gaps_is_nan_and_masked() -> None:
    t = np.concatenate([np.arange(0.0, 2.0, 0.1), np.arange(3.0, 4.0, 0.1)])  # gap 1.9 -> 3.0
    rpy = np.column_stack([t, 0 * t, 0 * t])
    pos = np.column_stack([t, 2 * t, -t])
    log = make_log(t, rpy, t, pos)
    q = np.array([-0.1, 0.0, 0.55, 1.9, 2.5, 3.0, 3.95, 4.5])
    att, p = tm.attitude_at(log, q), tm.position_at(log, q)
    want = np.array([False, True, True, True, False, True, False, False])
    np.testing.assert_array_equal(att.valid, want)
    np.testing.assert_array_equal(p.valid, want)
    assert np.isnan(att.values[~want]).all() and np.isnan(p.values[~want]).all()
    np.testing.assert_allclose(p.values[want], np.column_stack([q, 2 * q, -q])[want], atol=1e-12)
    np.testing.assert_allclose(att.values[want, 0], q[want], atol=1e-12)
    # the gap of each stream is reported; the 0.5 s threshold is inclusive
    gaps = tm.stream_gaps(log)
    assert [g.stream for g in gaps] == ["ATTITUDE", "LOCAL_POSITION_NED"]
    assert all(g.start_t == pytest.approx(1.9) and g.end_t == pytest.approx(3.0) for g in gaps)
    assert tm.stream_gaps(log, max_gap_s=1.2) == ()
    assert tm.position_at(log, [2.5], max_gap_s=1.2).valid.all()


def test_height_masks_out_of_range_readings_and_tilts() -> None:
    t = np.arange(0.0, 1.0, 0.1)
    rpy = np.column_stack([np.full(t.size, 0.1), np.full(t.size, -0.2), np.zeros(t.size)])
    dist = np.full(t.size, 3.0)
    dist[4] = 12.01  # out of range (above distance_max_m = 12)
    log = make_log(t, rpy, dist_t=t, dist=dist)
    q = np.array([0.05, 0.35, 0.4, 0.45, 0.5, 0.55])
    h = tm.height_at(log, q)
    np.testing.assert_array_equal(h.valid, [True, False, False, False, True, True])
    np.testing.assert_allclose(h.values[h.valid], 3.0 * np.cos(0.1) * np.cos(0.2), atol=1e-12)
    # a rangefinder that does not look down gives no heights
    fwd = dataclasses.replace(log, distance_orientation=0)
    assert not tm.height_at(fwd, q).valid.any()


def test_camera_and_boot_clocks() -> None:
    t = np.array([0.0, 1.5])
    np.testing.assert_allclose(tm.camera_to_boot(t, 153.25), [153.25, 154.75])
    np.testing.assert_allclose(tm.boot_to_camera(tm.camera_to_boot(t, -2.0), -2.0), t)


# ---------------------------------------------------------------------------------------------
# Clock offset


def smooth_signal(rng: np.random.Generator, t: np.ndarray) -> np.ndarray:
    """A smooth random signal (sum of 30 sinusoids of 0.05..1 Hz)."""
    f = rng.uniform(0.05, 1.0, 30)
    ph = rng.uniform(0, 2 * np.pi, 30)
    return np.sum(np.cos(2 * np.pi * f * t[:, None] + ph), axis=1)


def test_clock_offset_of_a_synthetic_signal() -> None:
    rng = np.random.default_rng(5)
    offset = 37.4321
    t_cam = np.arange(0.0, 40.0, 1 / FPS)
    t_log = np.sort(rng.uniform(offset - 10, offset + 50, 1500))  # ~25 Hz, irregular
    sig_log = smooth_signal(np.random.default_rng(9), t_log - offset)
    sig_cam = smooth_signal(np.random.default_rng(9), t_cam) + rng.normal(0, 0.1, t_cam.size)
    est = tm.estimate_clock_offset(t_log, sig_log, t_cam, sig_cam, (20.0, 55.0))
    assert abs(est.offset - offset) < 0.1 / FPS, est
    assert not est.ambiguous and est.score > 0.95
    assert est.second_score < 0.8 * est.score or np.isnan(est.second_score)


def test_clock_offset_of_a_periodic_signal_is_ambiguous() -> None:
    t_cam = np.arange(0.0, 20.0, 1 / FPS)
    t_log = np.arange(-10.0, 40.0, 0.04)
    sig = np.sin(2 * np.pi * t_log / 2.0)  # period 2 s, offset 0 (mod 2 s)
    est = tm.estimate_clock_offset(t_log, sig, t_cam, np.sin(2 * np.pi * t_cam / 2.0), (-3, 3))
    assert est.ambiguous
    assert abs(abs(est.second_offset - est.offset) - 2.0) < 0.05
    # a peak on the border of the search range is flagged too
    rng = np.random.default_rng(2)
    s_log = smooth_signal(rng, t_log)
    est = tm.estimate_clock_offset(t_log, s_log, t_cam, np.interp(t_cam, t_log, s_log), (0, 1))
    assert est.ambiguous and abs(est.offset) < 1e-9


def test_clock_offset_without_overlap_and_bad_arguments() -> None:
    t = np.arange(0.0, 10.0, 0.1)
    est = tm.estimate_clock_offset(t, np.sin(t), t, np.sin(t), (100.0, 110.0))
    assert np.isnan(est.offset) and est.ambiguous
    with pytest.raises(ValueError, match="search"):
        tm.estimate_clock_offset(t, np.sin(t), t, np.sin(t), (1.0, 1.0))
    with pytest.raises(ValueError, match="1-D"):
        tm.estimate_clock_offset(t, np.sin(t)[:-1], t, np.sin(t), (0.0, 1.0))


@pytest.mark.parametrize("search_halfwidth", [4.5, 20.0])
def test_clock_offset_of_the_simulated_log(tmp_path: Path, tiny_sim, search_halfwidth) -> None:
    """Speed |v| (horizontal) from LOCAL_POSITION_NED vs the true camera trajectory's speed."""
    path = tmp_path / "m.tlog"
    path.write_bytes(tiny_sim.tlogs["telemetry/measurement.tlog"])
    log = read_tlog(path).log
    truth = tiny_sim.truth.clock_offset_s["measurement"]
    t_cam = tiny_sim.survey.frames.time
    v = np.gradient(tiny_sim.truth.wTp[:, :3, 3], t_cam, axis=0)
    speed_cam = np.hypot(v[:, 0], v[:, 1])
    speed_log = np.hypot(log.velocity_ned[:, 0], log.velocity_ned[:, 1])
    search = (truth - search_halfwidth, truth + search_halfwidth)
    est = tm.estimate_clock_offset(log.position_t, speed_log, t_cam, speed_cam, search)
    err = est.offset - truth
    assert abs(err) < 1 / FPS, f"offset error {err * 1e3:.2f} ms"
    assert abs(err) < 0.1 / FPS, f"offset error {err * 1e3:.2f} ms"  # measured: 0.9 ms
    assert not est.ambiguous and est.score > 0.99


# ---------------------------------------------------------------------------------------------
# Priors: exact cases


def test_noise_defaults_match_the_simulator_config() -> None:
    tc = TelemetryConfig()
    assert noise_from_config(tc) == tm.TelemetryNoise()
    with pytest.raises(ValueError, match="roll_pitch_noise_deg"):
        tm.TelemetryNoise(roll_pitch_noise_deg=-1.0)
    with pytest.raises(ValueError, match="max_gap_s"):
        tm.TelemetryNoise(max_gap_s=0.0)


def test_relative_priors_are_exact_for_exact_linear_motion() -> None:
    """Constant velocity and yaw rate are interpolated exactly: priors equal the truth."""
    ta, tp = np.arange(0.0, 10.0, 0.04), np.arange(0.0, 10.0, 0.1)
    roll, pitch, yaw_rate, v = 0.05, -0.03, 0.2, np.array([0.3, -0.2, 0.05])
    rpy = np.column_stack([np.full(ta.size, roll), np.full(ta.size, pitch), yaw_rate * ta - 3.0])
    rpy[:, 2] = np.arctan2(np.sin(rpy[:, 2]), np.cos(rpy[:, 2]))
    log = make_log(ta, rpy, tp, tp[:, None] * v)
    offset = 1.234
    t_cam = np.arange(0.0, 8.0, 1 / FPS)
    bTc = geo.make_pose(geo.rpy_to_matrix(0.3, -0.2, 1.0), [0.25, 0.0, 0.15])
    rel = tm.relative_motion_priors(log, t_cam, offset, bTc)
    assert rel.valid.all() and rel.biTbj.shape == (t_cam.size - 1, 4, 4)

    t = t_cam + offset
    nRb = geo.rpy_to_matrix(roll, pitch, yaw_rate * t - 3.0)
    nTb = geo.make_pose(nRb, t[:, None] * v)
    want = geo.invert_pose(nTb[:-1]) @ nTb[1:]
    np.testing.assert_allclose(rel.biTbj, want, atol=1e-9)
    cTb = geo.invert_pose(bTc)
    np.testing.assert_allclose(rel.ciTcj, cTb @ want @ bTc, atol=1e-9)
    # covariances: symmetric, positive definite, camera = Ad(cTb) body Ad(cTb)^T
    for cov in (rel.cov_b, rel.cov_c):
        np.testing.assert_allclose(cov, np.swapaxes(cov, 1, 2), atol=1e-18)
        assert np.all(np.linalg.eigvalsh(cov) > 0)
    Ad = np.zeros((6, 6))
    Ad[:3, :3] = Ad[3:, 3:] = cTb[:3, :3]
    Ad[3:, :3] = geo.skew(cTb[:3, 3]) @ cTb[:3, :3]
    np.testing.assert_allclose(rel.cov_c, Ad @ rel.cov_b @ Ad.T, rtol=1e-6, atol=1e-11)  # floor
    # gravity: roll/pitch and the down vector in the body frame
    g = tm.gravity_priors(log, t_cam, offset)
    np.testing.assert_allclose(g.roll, roll, atol=1e-12)
    np.testing.assert_allclose(g.down_b, np.swapaxes(nRb, 1, 2)[:, :, 2], atol=1e-12)


def test_covariance_model_matches_monte_carlo() -> None:
    """Noise drawn exactly as the model says (white roll/pitch and z, random-walk yaw and
    horizontal position, irregular sample times): mean NEES of the 6-vectors is 6."""
    noise = tm.TelemetryNoise(flow_scale_error=0.0)
    rng = np.random.default_rng(11)
    t_cam = np.arange(0.0, 4.0, 1 / FPS)
    values = []
    for _ in range(150):
        ta = np.arange(0.5, 5.5, 0.04) + rng.uniform(0, 0.004, 125)
        tp = np.arange(0.5, 5.5, 0.1) + rng.uniform(0, 0.01, 50)
        rp = rng.normal(0, noise.roll_pitch_noise_rad, (ta.size, 2)) + [0.1, -0.05]
        q = noise.yaw_drift_rad_per_sqrt_s
        yaw = 1.0 + np.cumsum(np.r_[0.0, rng.normal(0, q * np.sqrt(np.diff(ta)))])
        steps = rng.normal(0, 1, (tp.size - 1, 2)) * noise.flow_velocity_noise_mps
        xy = np.cumsum(np.r_[[[0.0, 0.0]], steps * np.diff(tp)[:, None]], axis=0)
        z = rng.normal(0, noise.position_z_noise_m, tp.size)
        log = make_log(ta, np.column_stack([rp, yaw]), tp, np.column_stack([xy, z]))
        rel = tm.relative_motion_priors(log, t_cam, 1.0, np.eye(4), noise)
        xi = tangent_errors(rel.biTbj, np.broadcast_to(np.eye(4), rel.biTbj.shape))
        values.append(nees(xi, rel.cov_b))
    mean = float(np.mean(values))
    assert 5.7 < mean < 6.3, f"Monte-Carlo mean NEES {mean:.3f}"


# ---------------------------------------------------------------------------------------------
# Priors against the simulator


@pytest.fixture(scope="module")
def sim_priors(tiny_sim, tiny_config, tmp_path_factory):
    """Priors of the simulated measurement UAV (true clock offset) and its true body poses."""
    path = tmp_path_factory.mktemp("tlog") / "m.tlog"
    path.write_bytes(tiny_sim.tlogs["telemetry/measurement.tlog"])
    log = read_tlog(path).log
    noise = noise_from_config(tiny_config.simulation.telemetry)
    t_cam = tiny_sim.survey.frames.time
    offset = tiny_sim.truth.clock_offset_s["measurement"]
    pri = tm.telemetry_priors(log, t_cam, offset, tiny_sim.survey.bTp, noise)
    wTb = tiny_sim.truth.wTp @ geo.invert_pose(tiny_sim.survey.bTp)
    return log, noise, pri, wTb


def test_relative_priors_match_the_simulated_truth(tiny_sim, sim_priors) -> None:
    _, _, pri, wTb = sim_priors
    rel = pri.relative
    assert rel.valid.all() and pri.gaps == ()
    xi_b = tangent_errors(rel.biTbj, geo.invert_pose(wTb[:-1]) @ wTb[1:])
    wTp = tiny_sim.truth.wTp
    xi_c = tangent_errors(rel.ciTcj, geo.invert_pose(wTp[:-1]) @ wTp[1:])
    nees_b, nees_c = float(np.mean(nees(xi_b, rel.cov_b))), float(np.mean(nees(xi_c, rel.cov_c)))
    # measured 8.71 (rotation ~1 per axis; forward translation 3.3, see the report)
    assert 2.0 < nees_b < 15.0, f"mean NEES (body) {nees_b:.2f}"
    assert nees_c == pytest.approx(nees_b, rel=1e-3), f"mean NEES (camera) {nees_c:.2f}"
    # each rotation axis alone is consistent
    z2 = np.mean(xi_b**2 / np.einsum("nii->ni", rel.cov_b), axis=0)
    assert np.all((z2[:3] > 0.5) & (z2[:3] < 2.0)), z2


def test_roll_pitch_priors_match_the_simulated_truth(sim_priors) -> None:
    _, noise, pri, wTb = sim_priors
    g = pri.gravity
    nRb = world_R_ned(np.deg2rad(TelemetryConfig().tunnel_heading_deg)).T @ wTb[:, :3, :3]
    true = geo.matrix_to_rpy(nRb)
    assert g.valid.all()
    for err in (g.roll - true[:, 0], g.pitch - true[:, 1]):
        assert abs(np.mean(err)) < noise.roll_pitch_bias_rad  # the constant bias
        assert np.max(np.abs(err - np.mean(err))) < 4 * noise.roll_pitch_noise_rad
        assert np.max(np.abs(err)) < noise.roll_pitch_bias_rad + 4 * noise.roll_pitch_noise_rad
        assert np.max(np.abs(err) / g.sigma) < 4.0


def test_height_priors_match_the_simulated_truth(tiny_sim, tiny_config, sim_priors) -> None:
    _, _, pri, wTb = sim_priors
    h = pri.height
    _, _, v = build_tunnel(tiny_config.simulation).alignment.world_to_section(wTb[:, :3, 3])
    assert h.valid.all()
    err = h.height_m - v  # v: height of the body origin above the flat invert
    assert np.max(np.abs(err)) < 0.05
    assert np.sqrt(np.mean(err**2)) < 2 * np.mean(h.sigma_m)


def test_priors_across_a_deleted_block_are_invalid(tiny_sim, sim_priors) -> None:
    log, noise, _, _ = sim_priors
    t_cam = tiny_sim.survey.frames.time
    offset = tiny_sim.truth.clock_offset_s["measurement"]
    t0 = offset + 3.0
    cut = drop_block(log, t0, t0 + 3.0)
    pri = tm.telemetry_priors(cut, t_cam, offset, tiny_sim.survey.bTp, noise)
    assert {g.stream for g in pri.gaps} == {"ATTITUDE", "LOCAL_POSITION_NED", "DISTANCE_SENSOR"}
    tb = t_cam + offset

    def in_gap(t: np.ndarray) -> np.ndarray:
        """Frames strictly between the last sample before the block and the first after."""
        return (tb > t[t < t0][-1]) & (tb < t[t >= t0][0])

    att_gap, pos_gap = in_gap(cut.attitude_t), in_gap(cut.position_t)
    assert att_gap.sum() > 80 and not pri.gravity.valid[att_gap].any()
    assert pri.gravity.valid[~att_gap].all()
    height_gap = att_gap | in_gap(cut.distance_t)
    assert not pri.height.valid[height_gap].any() and pri.height.valid[~height_gap].all()
    inside = att_gap | pos_gap
    pair_in = inside[:-1] | inside[1:]
    assert not pri.relative.valid[pair_in].any() and pri.relative.valid[~pair_in].all()
    assert np.isnan(pri.relative.biTbj[pair_in]).all()
    # frames far apart on both sides of the gap: one pair that skips the gap is invalid too
    i, j = np.flatnonzero(tb < t0 - 0.1)[-1], np.flatnonzero(tb > t0 + 3.1)[0]
    rel = tm.relative_motion_priors(cut, t_cam[[i, j]], offset, tiny_sim.survey.bTp, noise)
    assert not rel.valid[0]


# ---------------------------------------------------------------------------------------------
# Priors on real logs


def test_priors_on_the_real_tlog() -> None:
    res = read_tlog(shared_file("telemetry", "ardusub_small.tlog"))
    log = res.log
    assert res.counts["ATTITUDE"] == 5245 and res.counts["LOCAL_POSITION_NED"] == 792
    assert log.distance_t.size == 0  # no rangefinder on this vehicle
    offset = float(log.attitude_t[0])
    t_cam = np.arange(0.0, log.attitude_t[-1] - offset, 1 / FPS)
    bTc = geo.make_pose(np.eye(3), [0.2, 0.0, 0.1])
    pri = tm.telemetry_priors(log, t_cam, offset, bTc)
    assert pri.gaps == tm.stream_gaps(log) == ()  # no step over 0.5 s in this log
    rel = pri.relative
    # invalid only before the first LOCAL_POSITION_NED sample and after the last one
    tb = t_cam + offset
    covered = (tb >= log.position_t[0]) & (tb <= log.position_t[-1])
    np.testing.assert_array_equal(rel.valid, covered[:-1] & covered[1:])
    assert rel.valid.sum() > 0.99 * rel.valid.size
    assert np.all(np.isfinite(rel.cov_b[rel.valid]))
    assert np.all(np.linalg.eigvalsh(rel.cov_b[rel.valid]) > 0)
    assert pri.gravity.valid.all() and not pri.height.valid.any()
    # a 3 s block deleted from the log: a reported gap, invalid priors across it
    t0 = offset + 100.0
    cut = drop_block(log, t0, t0 + 3.0)
    pri = tm.telemetry_priors(cut, t_cam, offset, bTc)
    assert {g.stream for g in pri.gaps} == {"ATTITUDE", "LOCAL_POSITION_NED"}
    across = (tb[:-1] < t0 + 3.0) & (tb[1:] > t0 - 0.1)
    assert not pri.relative.valid[across].any()
    assert pri.relative.valid[~across & covered[:-1] & covered[1:]].sum() > 0.97 * rel.valid.sum()


def test_priors_on_the_real_dataflash_log_with_a_gap() -> None:
    from tunnelgraph.io.dataflash import read_dataflash

    res = read_dataflash(shared_file("telemetry", "arducopter_log171.bin"))
    log = res.log
    (gap,) = [g for g in tm.stream_gaps(log) if g.stream == "ATTITUDE"]
    assert (gap.start_t, gap.end_t) == pytest.approx((72.586, 74.688))
    offset = 60.0
    t_cam = np.arange(0.0, 30.0, 1 / FPS)
    pri = tm.telemetry_priors(log, t_cam, offset, np.eye(4))
    assert Gap("ATTITUDE", gap.start_t, gap.end_t) in pri.gaps
    tb = t_cam + offset
    across = (tb[1:] > gap.start_t) & (tb[:-1] < gap.end_t)
    assert across.sum() > 60 and not pri.relative.valid[across].any()
    assert pri.relative.valid[~across].all()
