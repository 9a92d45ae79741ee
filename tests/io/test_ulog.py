"""Tests of the PX4 ULog reader (`tunnelgraph.io.ulog`) on logs written by the test writer
(`ulog_writer`, from the format specification) and checked with pyulog as an independent reader."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
from pyulog import ULog
from ulog_writer import rpy_to_quaternion, telemetry_ulog_bytes, write_telemetry_ulog

from tunnelgraph import geometry as geo
from tunnelgraph.errors import TelemetryError
from tunnelgraph.io.tlog import TelemetryLog
from tunnelgraph.io.ulog import quaternion_to_matrix, read_ulog

BOOT_UNIX_S = 1_718_000_000.25


def trajectory(duration_s: float = 20.0, t0: float = 31.5) -> TelemetryLog:
    """A known flight: attitude 50 Hz with the yaw turning through +-180 deg, a climbing circle
    at 10 Hz (position and its exact velocity), a rangefinder at 10 Hz with every 7th reading
    beyond its 12 m limit."""
    ta = t0 + np.arange(int(duration_s * 50)) / 50.0
    tp = t0 + np.arange(int(duration_s * 10)) / 10.0
    w = 2 * np.pi / duration_s
    rpy = np.column_stack(
        [
            0.2 * np.sin(3 * w * ta),
            -0.15 * np.cos(2 * w * ta),
            np.angle(np.exp(1j * (3.0 + w * ta))),
        ]
    )
    pos = np.column_stack([5 * np.cos(w * tp), 5 * np.sin(w * tp), -1.0 - 0.05 * tp])
    vel = np.column_stack([-5 * w * np.sin(w * tp), 5 * w * np.cos(w * tp), -0.05 + 0 * tp])
    dist = 2.0 + 0.5 * np.sin(w * tp)
    dist[::7] = 12.01
    return TelemetryLog(
        system_id=3,
        boot_unix_s=BOOT_UNIX_S,
        attitude_t=ta,
        attitude_rpy=rpy,
        attitude_rates=np.column_stack([np.cos(ta), np.sin(ta), 0.1 + 0 * ta]),
        position_t=tp,
        position_ned=pos,
        velocity_ned=vel,
        distance_t=tp,
        distance_m=dist,
        system_time_t=np.zeros(0),
        heartbeat_t=np.zeros(0),
        distance_min_m=0.25,
        distance_max_m=12.0,
    )


def wrap(a: np.ndarray) -> np.ndarray:
    return np.angle(np.exp(1j * a))


def test_writer_output_decodes_with_pyulog(tmp_path: Path) -> None:
    truth = trajectory()
    path = write_telemetry_ulog(tmp_path / "a.ulg", truth)
    u = ULog(str(path))
    assert not u.file_corruption
    assert u.initial_parameters["MAV_SYS_ID"] == 3
    att = u.get_dataset("vehicle_attitude").data
    np.testing.assert_array_equal(att["timestamp_sample"], np.round(truth.attitude_t * 1e6))
    q = np.column_stack([att[f"q[{k}]"] for k in range(4)])
    # the quaternion means R = Rz(yaw) Ry(pitch) Rx(roll): checked with the textbook formula
    w, x, y, z = q.T.astype(np.float64)
    R00 = 1 - 2 * (y * y + z * z)
    R10 = 2 * (x * y + w * z)
    R21 = 2 * (y * z + w * x)
    R = geo.rpy_to_matrix(*truth.attitude_rpy.T)
    np.testing.assert_allclose(R00, R[:, 0, 0], atol=1e-6)
    np.testing.assert_allclose(R10, R[:, 1, 0], atol=1e-6)
    np.testing.assert_allclose(R21, R[:, 2, 1], atol=1e-6)
    pos = u.get_dataset("vehicle_local_position").data
    np.testing.assert_allclose(pos["x"], truth.position_ned[:, 0], rtol=1e-7)
    down = u.get_dataset("distance_sensor", 1).data
    assert set(down["orientation"]) == {25}
    np.testing.assert_array_equal(down["signal_quality"] == 0, truth.distance_m > 12.0)


def test_known_trajectory_is_read_back(tmp_path: Path) -> None:
    truth = trajectory()
    res = read_ulog(write_telemetry_ulog(tmp_path / "a.ulg", truth))
    lg = res.log
    assert res.rates_source == "vehicle_angular_velocity" and res.gps_time and res.n_bad == 0
    assert lg.system_id == 3
    for name in ("attitude_t", "position_t", "distance_t"):  # µs on the wire
        np.testing.assert_allclose(getattr(lg, name), getattr(truth, name), atol=1e-6, rtol=0)
    err = wrap(lg.attitude_rpy - truth.attitude_rpy)
    assert np.max(np.abs(err)) < 1e-6  # float32 quaternion
    np.testing.assert_allclose(lg.attitude_rates, truth.attitude_rates, atol=1e-6)
    np.testing.assert_allclose(lg.position_ned, truth.position_ned, atol=1e-5)
    np.testing.assert_allclose(lg.velocity_ned, truth.velocity_ned, atol=1e-6)
    assert lg.distance_min_m == pytest.approx(0.25) and lg.distance_max_m == pytest.approx(12.0)
    far = truth.distance_m > 12.0
    np.testing.assert_array_equal(lg.distance_m > lg.distance_max_m, far)
    np.testing.assert_allclose(lg.distance_m[~far], truth.distance_m[~far], atol=1e-6)
    assert lg.distance_orientation == 25
    assert lg.boot_unix_s == pytest.approx(BOOT_UNIX_S, abs=2e-6)
    assert res.counts["vehicle_attitude"] == truth.attitude_t.size
    assert res.counts["distance_sensor/1"] == truth.distance_t.size


def test_quaternion_to_matrix_inverts_the_writer() -> None:
    rng = np.random.default_rng(5)
    rpy = np.column_stack(
        [rng.uniform(-3, 3, 50), rng.uniform(-1.5, 1.5, 50), rng.uniform(-3, 3, 50)]
    )
    R = quaternion_to_matrix(2.5 * rpy_to_quaternion(rpy))  # scale: normalised first
    np.testing.assert_allclose(R, geo.rpy_to_matrix(*rpy.T), atol=1e-12)


def test_rates_from_attitude_without_the_gyro_topic(tmp_path: Path) -> None:
    truth = trajectory()
    topics = ("vehicle_attitude", "vehicle_local_position", "distance_sensor")
    path = tmp_path / "b.ulg"
    path.write_bytes(telemetry_ulog_bytes(truth, topics=topics))
    res = read_ulog(path)
    assert res.rates_source == "vehicle_attitude" and not res.gps_time
    assert res.log.boot_unix_s == 0.0
    # body rates of the known attitude, by central differences of the rotation
    R = geo.rpy_to_matrix(*truth.attitude_rpy.T)
    t = truth.attitude_t
    w_true = geo.log_so3(np.swapaxes(R[:-2], -1, -2) @ R[2:]) / (t[2:] - t[:-2])[:, None]
    np.testing.assert_allclose(res.log.attitude_rates[1:-1], w_true, atol=2e-3)


def test_log_without_rangefinder_has_no_distances(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "c.ulg"
    path.write_bytes(
        telemetry_ulog_bytes(trajectory(), topics=("vehicle_attitude", "vehicle_local_position"))
    )
    with caplog.at_level(logging.WARNING):
        res = read_ulog(path)
    assert res.log.distance_t.size == 0 and "no distance_sensor" in caplog.text


@pytest.mark.parametrize("missing", ["vehicle_attitude", "vehicle_local_position"])
def test_missing_needed_topic_is_named(tmp_path: Path, missing: str) -> None:
    topics = tuple(t for t in ("vehicle_attitude", "vehicle_local_position") if t != missing)
    path = tmp_path / "d.ulg"
    path.write_bytes(telemetry_ulog_bytes(trajectory(), topics=topics))
    with pytest.raises(TelemetryError, match=rf"d\.ulg: no {missing} samples"):
        read_ulog(path)


def test_not_a_ulog_file(tmp_path: Path) -> None:
    bad = tmp_path / "x.ulg"
    bad.write_bytes(b"ULog\x00" + bytes(40))
    with pytest.raises(TelemetryError, match=r"x\.ulg: not a ULog file"):
        read_ulog(bad)
    with pytest.raises(TelemetryError, match="not found"):
        read_ulog(tmp_path / "nope.ulg")


def test_cut_log_keeps_the_complete_messages(tmp_path: Path) -> None:
    data = telemetry_ulog_bytes(trajectory())
    path = tmp_path / "cut.ulg"
    path.write_bytes(data[: int(len(data) * 0.6)])
    lg = read_ulog(path).log
    full = trajectory()
    assert 0 < lg.attitude_t.size < full.attitude_t.size
    np.testing.assert_allclose(lg.attitude_t, full.attitude_t[: lg.attitude_t.size], atol=1e-6)
