"""Tests of the ArduPilot DataFlash reader (`tunnelgraph.io.dataflash`)."""

from __future__ import annotations

import calendar
import logging
import struct
from pathlib import Path

import numpy as np
import pytest
from pymavlink.DFReader import DFReader_binary

from tunnelgraph.errors import TelemetryError
from tunnelgraph.io.dataflash import gps_to_unix, read_dataflash
from tunnelgraph.records import Gap

from conftest import shared_file

HEAD = b"\xa3\x95"
# DataFlash format characters -> struct codes (the subset used here)
STRUCT = {
    "Q": "Q",
    "B": "B",
    "b": "b",
    "c": "h",
    "C": "H",
    "f": "f",
    "I": "I",
    "H": "H",
    "N": "16s",
}


class Writer:
    """A minimal DataFlash writer: FMT definitions and messages, as ArduPilot lays them out."""

    def __init__(self) -> None:
        self.chunks: list[bytes] = []
        self.formats: dict[str, tuple[int, str]] = {}

    def fmt(self, type_id: int, name: str, fmt: str, columns: str) -> None:
        length = 3 + struct.calcsize("<" + "".join(STRUCT[c] for c in fmt))
        body = struct.pack(
            "<BB4s16s64s", type_id, length, name.encode(), fmt.encode(), columns.encode()
        )
        self.chunks.append(HEAD + b"\x80" + body)
        self.formats[name] = (type_id, fmt)

    def msg(self, name: str, *values) -> None:
        type_id, fmt = self.formats[name]
        code = "<" + "".join(STRUCT[c] for c in fmt)
        self.chunks.append(HEAD + bytes([type_id]) + struct.pack(code, *values))

    def bytes(self) -> bytes:
        return b"".join(self.chunks)


def synthetic_log(n: int = 50, corrupt_time_at: int | None = None) -> tuple[bytes, dict]:
    """An ArduPilot-4-style log: ATT and XKF1 at 10 Hz, two rangefinders, GPS time, params."""
    w = Writer()  # pymavlink knows the FMT record (type 0x80) without a definition
    w.fmt(64, "PARM", "QNf", "TimeUS,Name,Value")
    w.fmt(
        65, "ATT", "QccccCCCCB", "TimeUS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw,ErrRP,ErrYaw,AEKF"
    )
    w.fmt(
        66,
        "XKF1",
        "QBccCfffffffccc",
        "TimeUS,C,Roll,Pitch,Yaw,VN,VE,VD,dPD,PN,PE,PD,GX,GY,GZ",
    )
    w.fmt(67, "RFND", "QBCBB", "TimeUS,Instance,Dist,Stat,Orient")
    w.fmt(68, "GPS", "QBBIH", "TimeUS,I,Status,GMS,GWk")
    for name, value in (
        ("SYSID_THISMAV", 7.0),
        ("AHRS_EKF_TYPE", 3.0),
        ("RNGFND2_MIN_CM", 20.0),
        ("RNGFND2_MAX_CM", 1500.0),
    ):
        w.msg("PARM", 1_000_000, name.encode(), value)
    t0_us = 5_000_000
    rng = np.random.default_rng(0)
    want = {"t": [], "rpy_deg": [], "pos": [], "vel": [], "dist": [], "stat": []}
    week, gms0 = 2300, 345_600_000
    for i in range(n):
        t_us = t0_us + 100_000 * i
        # centidegrees on the wire
        roll, pitch, yaw = round(300 * np.sin(i / 7)) / 100, -2.0, (350.0 + 2.0 * i) % 360.0
        want["t"].append(t_us * 1e-6)
        want["rpy_deg"].append((roll, pitch, yaw))
        t_att = 10**13 if i == corrupt_time_at else t_us
        w.msg(
            "ATT", t_att, 0, round(roll * 100), 0, round(pitch * 100), 0, round(yaw * 100), 0, 0, 3
        )
        pos = (0.1 * i, -0.05 * i, -2.0)
        vel = (1.0, -0.5, 0.0)
        want["pos"].append(pos)
        want["vel"].append(vel)
        w.msg("XKF1", t_us + 200, 0, 0, 0, 0, *vel, 0.0, *pos, 0, 0, 0)
        w.msg("XKF1", t_us + 300, 1, 0, 0, 0, 9.0, 9.0, 9.0, 0.0, 9.0, 9.0, 9.0, 0, 0, 0)  # core 1
        dist_cm = int(300 + rng.integers(-5, 5))
        stat = 3 if i % 10 == 9 else 4  # every tenth reading out of range (high)
        want["dist"].append(dist_cm / 100)
        want["stat"].append(stat)
        w.msg("RFND", t_us + 400, 0, 123, 4, 0)  # instance 0 looks forward
        w.msg("RFND", t_us + 400, 1, dist_cm, stat, 25)  # instance 1 looks down
        if i % 5 == 0:
            w.msg("GPS", t_us + 500, 0, 3, gms0 + 100 * i, week)
    want["boot_unix_s"] = gps_to_unix(week, gms0) - (t0_us + 500) * 1e-6
    return w.bytes(), want


def test_synthetic_log_is_read_field_by_field(tmp_path: Path) -> None:
    data, want = synthetic_log()
    path = tmp_path / "a.bin"
    path.write_bytes(data)
    res = read_dataflash(path)
    log = res.log
    assert res.counts == {"ATT": 50, "FMT": 5, "GPS": 10, "PARM": 4, "RFND": 100, "XKF1": 100}
    assert (res.n_bad, res.gaps, res.truncated) == (0, (), False)
    assert (res.position_source, res.rates_source, res.gps_time) == ("XKF1", "ATT", True)
    assert log.system_id == 7
    assert log.boot_unix_s == pytest.approx(want["boot_unix_s"], abs=1e-6)

    t = np.array(want["t"])
    np.testing.assert_allclose(log.attitude_t, t, atol=1e-9)
    rpy = np.deg2rad(np.array(want["rpy_deg"]))
    rpy[:, 2] = np.arctan2(np.sin(rpy[:, 2]), np.cos(rpy[:, 2]))
    np.testing.assert_allclose(log.attitude_rpy, rpy, atol=1e-6)
    # rates from attitude differences: the yaw rate is 20 deg/s
    np.testing.assert_allclose(log.attitude_rates[:, 2], np.deg2rad(20.0), rtol=0.05)

    # position from XKF1 core 0 only
    np.testing.assert_allclose(log.position_t, t + 2e-4, atol=1e-9)
    np.testing.assert_allclose(log.position_ned, want["pos"], atol=1e-6)
    np.testing.assert_allclose(log.velocity_ned, want["vel"], atol=1e-6)

    # the downward rangefinder (instance 1), in metres; out-of-range readings above the max
    assert (log.distance_orientation, log.distance_min_m, log.distance_max_m) == (25, 0.2, 15.0)
    good = np.array(want["stat"]) == 4
    np.testing.assert_allclose(log.distance_m[good], np.array(want["dist"])[good], atol=1e-9)
    assert np.all(log.distance_m[~good] > log.distance_max_m)


def test_a_corrupt_time_is_dropped_and_counted(tmp_path: Path) -> None:
    data, _ = synthetic_log(corrupt_time_at=20)
    path = tmp_path / "b.bin"
    path.write_bytes(data)
    res = read_dataflash(path)
    assert res.counts["ATT"] == 50 and res.log.attitude_t.size == 49
    assert res.n_bad == 1
    assert np.all(np.diff(res.log.attitude_t) > 0) and res.log.attitude_t[-1] < 10.0


def test_gps_to_unix_uses_leap_seconds() -> None:
    # the week-number rollovers: 2019-04-07 00:00 GPS was 2019-04-06 23:59:42 UTC (18 leap
    # seconds), 1999-08-22 00:00 GPS was 1999-08-21 23:59:47 UTC (13)
    assert gps_to_unix(2048, 0.0) == calendar.timegm((2019, 4, 6, 23, 59, 42))
    assert gps_to_unix(1024, 0.0) == calendar.timegm((1999, 8, 21, 23, 59, 47))
    # mid 2016: 17 leap seconds
    assert gps_to_unix(1890, 0.0) == pytest.approx(calendar.timegm((2016, 3, 27, 0, 0, 0)) - 17)


# ---------------------------------------------------------------------------------------------
# Real logs


def test_real_ardusub_log(caplog: pytest.LogCaptureFixture) -> None:
    path = shared_file("telemetry", "ardusub_small.BIN")
    with caplog.at_level(logging.WARNING, logger="tunnelgraph.io.dataflash"):
        res = read_dataflash(path)
    log = res.log
    c = res.counts
    assert (c["ATT"], c["XKF1"], c["IMU"], c["PARM"], c["FMT"]) == (237, 237, 594, 876, 152)
    assert (res.n_bad, res.gaps, res.truncated) == (0, (), False)
    assert (res.position_source, res.rates_source) == ("XKF1", "IMU")
    # no GPS on this vehicle: boot time unknown, with a warning
    assert not res.gps_time and log.boot_unix_s == 0.0
    assert "no GPS time" in caplog.text
    # ATT at 10 Hz over 23.6 s of boot clock (the rest of the 401 s file is parameters only)
    assert log.attitude_t.size == 237
    assert log.attitude_t[0] == pytest.approx(265.738465)
    assert log.attitude_t[-1] == pytest.approx(289.338397)
    assert np.median(np.diff(log.attitude_t)) == pytest.approx(0.1, abs=1e-3)
    assert np.all(np.diff(log.attitude_t) > 0) and np.all(np.diff(log.position_t) > 0)
    # the vehicle sits still, level: sub-degree roll/pitch, heading ~214 deg, tiny motion
    assert np.max(np.abs(np.rad2deg(log.attitude_rpy[:, :2]))) < 1.0
    assert np.rad2deg(log.attitude_rpy[0, 2]) == pytest.approx(213.93 - 360.0, abs=0.01)
    assert np.max(np.abs(log.position_ned)) < 0.05 and np.max(np.abs(log.velocity_ned)) < 0.05
    assert np.max(np.abs(log.attitude_rates)) < 0.05
    assert log.distance_t.size == 0


def test_real_arducopter_33_log() -> None:
    path = shared_file("telemetry", "arducopter_log171.bin")
    res = read_dataflash(path)
    log = res.log
    c = res.counts
    assert (c["ATT"], c["EKF1"], c["GPS"], c["IMU"]) == (2383, 2383, 1199, 11916)
    assert (res.n_bad, res.truncated) == (0, False)
    assert (res.position_source, res.rates_source, res.gps_time) == ("EKF1", "IMU", True)
    # old log: TimeMS boot clock, ATT at ~10 Hz with one 2.1 s logging gap
    assert log.attitude_t.size == 2383 and log.position_t.size == 2383
    assert log.attitude_t[0] == pytest.approx(11.478) and log.attitude_t[-1] == pytest.approx(
        253.981
    )
    assert np.median(np.diff(log.attitude_t)) == pytest.approx(0.1, abs=0.005)
    assert np.all(np.diff(log.attitude_t) > 0)
    assert res.gaps == (Gap("ATT", 72.586, 74.688), Gap("EKF1", 72.586, 74.688))
    # attitude bounded (the flight ends upside down: roll logged as -181 deg, wrapped here)
    rpy = log.attitude_rpy
    assert np.all(np.abs(rpy[:, [0, 2]]) <= np.pi) and np.all(np.abs(rpy[:, 1]) <= np.pi / 2)
    assert np.rad2deg(abs(rpy[-1, 0])) > 175.0
    # a flight of tens of metres at a few m/s
    assert 20.0 < np.max(np.abs(log.position_ned)) < 200.0
    assert 2.0 < np.max(np.linalg.norm(log.velocity_ned[:, :2], axis=1)) < 25.0
    # boot time from GPS (2015-11-21): pymavlink's own clock, which assumes 18 leap seconds
    # where 17 applied in 2015, is one second earlier
    assert calendar.timegm((2015, 11, 21, 0, 0, 0)) < log.boot_unix_s
    assert log.boot_unix_s < calendar.timegm((2015, 11, 22, 0, 0, 0))
    reader = DFReader_binary(str(path))
    try:
        pymavlink_boot = reader.clock.timebase
    finally:
        reader.close()
    assert log.boot_unix_s - pymavlink_boot == pytest.approx(1.0, abs=0.1)


# ---------------------------------------------------------------------------------------------
# Damaged files


@pytest.mark.parametrize("fraction", [0.3, 0.6174, 0.999])
def test_truncated_copy(tmp_path: Path, fraction: float) -> None:
    data = shared_file("telemetry", "arducopter_log171.bin").read_bytes()
    path = tmp_path / "cut.bin"
    path.write_bytes(data[: int(len(data) * fraction)])
    res = read_dataflash(path)
    assert res.truncated and res.n_bad == 0
    n = res.log.attitude_t.size
    assert 0.25 * 2383 * fraction < n <= 2383
    assert np.all(np.diff(res.log.attitude_t) > 0)


def test_garbage_inside_is_skipped_and_counted(tmp_path: Path) -> None:
    data = shared_file("telemetry", "ardusub_small.BIN").read_bytes()
    rng = np.random.default_rng(1)
    mid = len(data) // 2
    junk = rng.integers(0, 256, 300, dtype=np.uint8).tobytes().replace(HEAD, b"\x00\x00")
    path = tmp_path / "junk.bin"
    path.write_bytes(data[:mid] + junk + data[mid:])
    res = read_dataflash(path)
    assert res.n_bad >= 1 and not res.truncated
    assert res.log.attitude_t.size >= 236  # at most the message hit by the junk is lost


def test_missing_empty_and_unreadable_files(tmp_path: Path) -> None:
    with pytest.raises(TelemetryError, match="not found.*nope.bin"):
        read_dataflash(tmp_path / "nope.bin")
    (tmp_path / "empty.bin").write_bytes(b"")
    with pytest.raises(TelemetryError, match="empty"):
        read_dataflash(tmp_path / "empty.bin")
    rng = np.random.default_rng(3)
    (tmp_path / "noise.bin").write_bytes(rng.integers(0, 256, 20_000, dtype=np.uint8).tobytes())
    with pytest.raises(TelemetryError, match="no DataFlash messages"):
        read_dataflash(tmp_path / "noise.bin")


def test_a_corrupt_format_definition_is_a_telemetry_error(tmp_path: Path) -> None:
    """pymavlink gives up on the whole file when a FMT record holds an unknown type code."""
    data = bytearray(shared_file("telemetry", "ardusub_small.BIN").read_bytes())
    ofs = data.find(b"ATT\x00")  # the Name field of the FMT record that defines ATT
    assert ofs > 0
    data[ofs + 4] = ord("!")  # first character of its Format field
    path = tmp_path / "badfmt.bin"
    path.write_bytes(bytes(data))
    with pytest.raises(TelemetryError, match="pymavlink cannot parse"):
        read_dataflash(path)
