"""Tests of the MAVLink .tlog writer and reader (`tunnelgraph.io.tlog`)."""

from __future__ import annotations

import logging
import os
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil

from tunnelgraph.errors import TelemetryError
from tunnelgraph.io.tlog import TelemetryLog, read_tlog, tlog_bytes, write_tlog
from tunnelgraph.records import Gap

from conftest import TEST_DATA, shared_file

REAL_TLOG = TEST_DATA / "telemetry" / "ardusub_small.tlog"  # vendored, see tests/data/README.md
BOOT_UNIX_S = 1_718_000_000.123456  # 2024-06-10


def make_log(
    seed: int = 0, duration_s: float = 30.0, t0: float = 12.3456, **overrides
) -> TelemetryLog:
    """A synthetic log: ATTITUDE 20 Hz, LOCAL_POSITION_NED and DISTANCE_SENSOR 10 Hz,
    SYSTEM_TIME 5 Hz, HEARTBEAT 1 Hz, times jittered by up to 2 ms."""
    rng = np.random.default_rng(seed)

    def times(rate_hz: float) -> np.ndarray:
        n = int(duration_s * rate_hz)
        return t0 + np.arange(n) / rate_hz + rng.uniform(0.0, 0.002, n)

    att_t, pos_t, dist_t = times(20.0), times(10.0), times(10.0)
    rpy = np.column_stack(
        [
            rng.uniform(-0.5, 0.5, att_t.size),
            rng.uniform(-0.5, 0.5, att_t.size),
            rng.uniform(-np.pi, np.pi, att_t.size),
        ]
    )
    fields = dict(
        system_id=1,
        boot_unix_s=BOOT_UNIX_S,
        attitude_t=att_t,
        attitude_rpy=rpy,
        attitude_rates=rng.normal(0.0, 0.3, (att_t.size, 3)),
        position_t=pos_t,
        position_ned=rng.normal(0.0, 20.0, (pos_t.size, 3)),
        velocity_ned=rng.normal(0.0, 2.0, (pos_t.size, 3)),
        distance_t=dist_t,
        distance_m=rng.uniform(0.5, 9.5, dist_t.size),
        system_time_t=times(5.0),
        heartbeat_t=times(1.0),
        distance_min_m=0.2,
        distance_max_m=10.0,
    )
    fields.update(overrides)
    return TelemetryLog(**fields)


@contextmanager
def plain_pymavlink() -> Iterator[None]:
    """Let a test use mavutil, then undo its process-wide state (dialect, MAVLINK20 variable)."""
    saved_env = {k: os.environ.get(k) for k in ("MAVLINK20", "MAVLINK_DIALECT")}
    saved_dialect = mavutil.current_dialect
    try:
        yield
    finally:
        for key, value in saved_env.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
        mavutil.set_dialect(saved_dialect)


def split_records(data: bytes) -> list[bytes]:
    """Records of a file written by `tlog_bytes` (MAVLink 2, unsigned): 8 + 12 + payload bytes."""
    out, ofs = [], 0
    while ofs < len(data):
        assert data[ofs + 8] == 0xFD
        n = 8 + 12 + data[ofs + 9]
        out.append(data[ofs : ofs + n])
        ofs += n
    assert ofs == len(data)
    return out


def msgid(record: bytes) -> int:
    return record[15] | (record[16] << 8) | (record[17] << 16)


ATTITUDE_ID = 30


def ms_times(t: np.ndarray) -> np.ndarray:
    """Times as the reader returns them: whole milliseconds."""
    return np.rint(np.asarray(t) * 1000) / 1000


def assert_streams_equal(got: TelemetryLog, want: TelemetryLog) -> None:
    """`got` (read back) equals `want` up to the wire's quantisation."""
    f32 = np.float32
    np.testing.assert_array_equal(got.attitude_t, ms_times(want.attitude_t))
    np.testing.assert_array_equal(got.attitude_rpy, want.attitude_rpy.astype(f32))
    np.testing.assert_array_equal(got.attitude_rates, want.attitude_rates.astype(f32))
    np.testing.assert_array_equal(got.position_t, ms_times(want.position_t))
    np.testing.assert_array_equal(got.position_ned, want.position_ned.astype(f32))
    np.testing.assert_array_equal(got.velocity_ned, want.velocity_ned.astype(f32))
    np.testing.assert_array_equal(got.distance_t, ms_times(want.distance_t))
    np.testing.assert_allclose(got.distance_m, want.distance_m, rtol=0, atol=0.005 + 1e-12)
    np.testing.assert_array_equal(got.system_time_t, ms_times(want.system_time_t))
    np.testing.assert_allclose(got.heartbeat_t, want.heartbeat_t, rtol=0, atol=1e-3)


# ---------------------------------------------------------------------------------------------
# Round trip and format


def test_round_trip(tmp_path: Path) -> None:
    log = make_log()
    path = write_tlog(tmp_path / "a.tlog", log)
    res = read_tlog(path)

    got = res.log
    assert (got.system_id, got.component_id) == (1, 1)
    assert abs(got.boot_unix_s - log.boot_unix_s) < 1e-3
    assert_streams_equal(got, log)
    # the float32 wire format is within 1e-6 relative of the input
    np.testing.assert_allclose(got.attitude_rpy, log.attitude_rpy, rtol=1e-6, atol=0)
    np.testing.assert_array_equal(got.distance_m, np.rint(log.distance_m * 100) / 100)
    assert (got.distance_min_m, got.distance_max_m) == (0.2, 10.0)
    assert got.distance_orientation == 25

    assert res.counts == {
        "ATTITUDE": 600,
        "DISTANCE_SENSOR": 300,
        "HEARTBEAT": 30,
        "LOCAL_POSITION_NED": 300,
        "SYSTEM_TIME": 150,
    }
    assert res.n_records == 1380
    assert (res.n_bad, res.truncated, res.gaps) == (0, False, ())


def test_file_is_read_by_plain_pymavlink(tmp_path: Path) -> None:
    log = make_log(seed=1)
    path = write_tlog(tmp_path / "b.tlog", log)

    with plain_pymavlink():
        conn = mavutil.mavlink_connection(str(path), dialect="common")
        counts: Counter[str] = Counter()
        stamps = []
        while (msg := conn.recv_match()) is not None:
            counts[msg.get_type()] += 1
            stamps.append(msg._timestamp)
            assert (msg.get_srcSystem(), msg.get_srcComponent()) == (1, 1)
        conn.close()
    assert counts == {
        "ATTITUDE": log.attitude_t.size,
        "LOCAL_POSITION_NED": log.position_t.size,
        "DISTANCE_SENSOR": log.distance_t.size,
        "SYSTEM_TIME": log.system_time_t.size,
        "HEARTBEAT": log.heartbeat_t.size,
    }

    # 8-byte big-endian unix microseconds = boot_unix_s + t, merged in time order
    records = split_records(path.read_bytes())
    stamps_us = np.array([int.from_bytes(r[:8], "big") for r in records])
    all_t = np.concatenate(
        [log.heartbeat_t, log.system_time_t, log.attitude_t, log.position_t, log.distance_t]
    )
    want_us = np.sort(np.rint(log.boot_unix_s * 1e6) + np.rint(all_t * 1e6)).astype(np.int64)
    np.testing.assert_array_equal(stamps_us, want_us)
    np.testing.assert_allclose(np.array(stamps), want_us / 1e6, rtol=0, atol=2e-6)
    # one sequence number over the file, mod 256
    seqs = np.array([r[12] for r in records])
    np.testing.assert_array_equal(seqs, np.arange(len(records)) % 256)


def test_same_input_gives_same_bytes(tmp_path: Path) -> None:
    a, b = tlog_bytes(make_log(seed=3)), tlog_bytes(make_log(seed=3))
    assert a == b
    assert write_tlog(tmp_path / "c.tlog", make_log(seed=3)).read_bytes() == a
    assert tlog_bytes(make_log(seed=4)) != a


def test_ties_are_ordered_by_stream() -> None:
    t = np.array([1.0, 2.0])
    log = TelemetryLog(
        system_id=3,
        boot_unix_s=BOOT_UNIX_S,
        attitude_t=t,
        attitude_rpy=np.zeros((2, 3)),
        attitude_rates=np.zeros((2, 3)),
        position_t=t,
        position_ned=np.zeros((2, 3)),
        velocity_ned=np.zeros((2, 3)),
        distance_t=t,
        distance_m=np.ones(2),
        system_time_t=t,
        heartbeat_t=t,
    )
    ids = [msgid(r) for r in split_records(tlog_bytes(log))]
    # HEARTBEAT 0, SYSTEM_TIME 2, ATTITUDE 30, LOCAL_POSITION_NED 32, DISTANCE_SENSOR 132
    assert ids == [0, 2, 30, 32, 132] * 2


def test_distance_out_of_range_is_max_plus_one_cm(tmp_path: Path) -> None:
    log = make_log(seed=5)
    d = log.distance_m.copy()
    d[:4] = [0.1, 10.5, 0.2, 10.0]  # below min, above max, exactly min, exactly max
    path = write_tlog(tmp_path / "d.tlog", make_log(seed=5, distance_m=d))
    got = read_tlog(path).log.distance_m
    np.testing.assert_allclose(got[:4], [10.01, 10.01, 0.2, 10.0], rtol=0, atol=1e-12)


def test_time_boot_ms_wrap_is_unwrapped(tmp_path: Path) -> None:
    wrap_s = 2**32 / 1000.0  # ~49.7 days
    log = make_log(seed=6, duration_s=6.0, t0=wrap_s - 3.0)
    path = write_tlog(tmp_path / "e.tlog", log)
    records = split_records(path.read_bytes())
    boot_ms = [int.from_bytes(r[18:22], "little") for r in records if msgid(r) == ATTITUDE_ID]
    assert min(boot_ms) < 5000 < 2**32 - 5000 < max(boot_ms)  # the counter did wrap on the wire
    res = read_tlog(path)
    assert_streams_equal(res.log, log)
    assert abs(res.log.boot_unix_s - log.boot_unix_s) < 1e-3


# ---------------------------------------------------------------------------------------------
# Validation


def _bad_log(field: str) -> dict:
    good = make_log(seed=7, duration_s=3.0)
    if field == "attitude_rpy":
        return {"attitude_rpy": good.attitude_rpy[:-1]}
    if field == "velocity_ned":
        return {"velocity_ned": good.velocity_ned[:, :2]}
    if field == "position_ned":
        bad = good.position_ned.copy()
        bad[5, 1] = np.nan
        return {"position_ned": bad}
    if field == "distance_t":
        bad = good.distance_t.copy()
        bad[[3, 4]] = bad[[4, 3]]
        return {"distance_t": bad}
    if field == "heartbeat_t":
        return {"heartbeat_t": np.array([1.0, np.inf])}
    if field == "boot_unix_s":
        return {"boot_unix_s": float("nan")}
    if field == "system_id":
        return {"system_id": 256}
    if field == "attitude_t":
        return {"attitude_t": good.attitude_t - 13.0}  # negative boot-clock times
    raise AssertionError(field)


@pytest.mark.parametrize(
    "field",
    [
        "attitude_rpy",
        "velocity_ned",
        "position_ned",
        "distance_t",
        "heartbeat_t",
        "boot_unix_s",
        "system_id",
        "attitude_t",
    ],
)
def test_invalid_log_raises_naming_the_field(field: str) -> None:
    with pytest.raises(TelemetryError, match=rf"TelemetryLog\.{field}\b"):
        make_log(seed=7, duration_s=3.0, **_bad_log(field))


def test_log_arrays_are_read_only_copies() -> None:
    t = np.array([0.0, 1.0])
    log = make_log(seed=8, duration_s=3.0, system_time_t=t)
    t[0] = 5.0
    assert log.system_time_t[0] == 0.0
    with pytest.raises(ValueError):
        log.system_time_t[0] = 3.0


# ---------------------------------------------------------------------------------------------
# Damaged files


def test_truncated_last_record(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    log = make_log(seed=9)
    records = split_records(tlog_bytes(log))
    last = records[-1]
    data = b"".join(records[:-1]) + last[: len(last) // 2]
    path = tmp_path / "f.tlog"
    path.write_bytes(data)

    with caplog.at_level(logging.WARNING, logger="tunnelgraph.io.tlog"):
        res = read_tlog(path)
    assert res.truncated
    assert res.n_bad == 0
    assert res.n_records == len(records) - 1
    assert "truncated" in caplog.text

    # everything but the last message is intact
    full = read_tlog(write_tlog(tmp_path / "full.tlog", log)).log
    counts_full = read_tlog(tmp_path / "full.tlog").counts
    lost = [k for k in counts_full if res.counts.get(k, 0) != counts_full[k]]
    assert len(lost) == 1 and res.counts[lost[0]] == counts_full[lost[0]] - 1
    for name in ("attitude_t", "position_t", "distance_t", "system_time_t", "heartbeat_t"):
        a, b = getattr(res.log, name), getattr(full, name)
        assert a.size in (b.size, b.size - 1)
        np.testing.assert_array_equal(a, b[: a.size])


def test_garbage_between_records_is_skipped(tmp_path: Path) -> None:
    log = make_log(seed=10)
    records = split_records(tlog_bytes(log))
    garbage = np.random.default_rng(0).integers(0, 256, 301, dtype=np.uint8).tobytes()
    garbage = b"\xfd" + garbage + b"\xfe\x00"  # markers inside garbage must not fool the reader
    mid = len(records) // 2
    path = tmp_path / "g.tlog"
    path.write_bytes(b"".join(records[:mid]) + garbage + b"".join(records[mid:]))

    res = read_tlog(path)
    assert res.n_bad == 1
    assert not res.truncated
    assert res.n_records == len(records)
    assert_streams_equal(res.log, log)


def test_valid_frame_with_1970_stamp_inside_garbage_is_not_a_record(tmp_path: Path) -> None:
    log = make_log(seed=19)
    records = split_records(tlog_bytes(log))
    stray = make_log(seed=19, system_id=9, heartbeat_t=np.array([1.0]), **_no_timed_streams())
    (frame,) = split_records(tlog_bytes(stray))
    noise = np.random.default_rng(1).integers(0, 256, (2, 40), dtype=np.uint8)
    garbage = noise[0].tobytes() + bytes(8) + frame[8:] + noise[1].tobytes()  # stamp 0 = 1970
    mid = len(records) // 2
    path = tmp_path / "stray.tlog"
    path.write_bytes(b"".join(records[:mid]) + garbage + b"".join(records[mid:]))

    res = read_tlog(path)
    assert res.n_records == len(records) and res.n_bad == 1
    with pytest.raises(TelemetryError, match="system 9"):
        read_tlog(path, system_id=9)


def _no_timed_streams() -> dict:
    z = np.zeros(0)
    return dict(
        attitude_t=z,
        attitude_rpy=np.zeros((0, 3)),
        attitude_rates=np.zeros((0, 3)),
        position_t=z,
        position_ned=np.zeros((0, 3)),
        velocity_ned=np.zeros((0, 3)),
        distance_t=z,
        distance_m=z,
        system_time_t=z,
    )


def test_garbage_inside_a_record_loses_only_that_record(tmp_path: Path) -> None:
    log = make_log(seed=11)
    records = split_records(tlog_bytes(log))
    mid = next(i for i in range(len(records) // 2, len(records)) if msgid(records[i]) == 30)
    rec = records[mid]
    broken = rec[:20] + bytes(range(40)) + rec[20:]  # 40 bytes pushed into the payload
    path = tmp_path / "h.tlog"
    path.write_bytes(b"".join(records[:mid]) + broken + b"".join(records[mid + 1 :]))

    res = read_tlog(path)
    assert res.n_bad == 1
    assert res.n_records == len(records) - 1
    got, want_t = res.log.attitude_t, ms_times(log.attitude_t)
    k = int(np.searchsorted(want_t, got[-1]))  # sanity: the end is there
    assert k == want_t.size - 1
    # exactly the one broken ATTITUDE message is missing; all others, before and after, intact
    assert got.size == want_t.size - 1
    missing = np.setdiff1d(want_t, got)
    assert missing.size == 1
    keep = want_t != missing[0]
    np.testing.assert_array_equal(got, want_t[keep])
    np.testing.assert_array_equal(res.log.attitude_rpy, log.attitude_rpy.astype(np.float32)[keep])
    np.testing.assert_array_equal(res.log.position_t, ms_times(log.position_t))


def test_random_bytes_raise(tmp_path: Path) -> None:
    path = tmp_path / "random.tlog"
    path.write_bytes(np.random.default_rng(12).integers(0, 256, 20_000, dtype=np.uint8).tobytes())
    with pytest.raises(TelemetryError, match="no MAVLink messages"):
        read_tlog(path)
    empty = tmp_path / "empty.tlog"
    empty.write_bytes(b"")
    with pytest.raises(TelemetryError, match="no MAVLink messages"):
        read_tlog(empty)


def test_missing_file_raises_naming_the_path(tmp_path: Path) -> None:
    path = tmp_path / "nowhere" / "x.tlog"
    with pytest.raises(TelemetryError, match="x.tlog"):
        read_tlog(path)


# ---------------------------------------------------------------------------------------------
# Stream clean-up and reports


def test_gap_in_attitude_is_reported(tmp_path: Path) -> None:
    log = make_log(seed=13)
    t = log.attitude_t
    keep = (t < 20.0) | (t >= 23.0)  # 3 s of ATTITUDE deleted
    cut = make_log(
        seed=13,
        attitude_t=t[keep],
        attitude_rpy=log.attitude_rpy[keep],
        attitude_rates=log.attitude_rates[keep],
    )
    res = read_tlog(write_tlog(tmp_path / "gap.tlog", cut))
    before, after = t[~keep][0] - 0.05, t[~keep][-1] + 0.05  # neighbours, 20 Hz
    assert len(res.gaps) == 1
    gap = res.gaps[0]
    assert isinstance(gap, Gap) and gap.stream == "ATTITUDE"
    assert abs(gap.start_t - before) < 0.005 and abs(gap.end_t - after) < 0.005
    assert 3.0 < gap.end_t - gap.start_t < 3.1


def test_out_of_order_and_duplicate_messages(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    log = make_log(seed=14)
    records = split_records(tlog_bytes(log))
    att = [i for i, r in enumerate(records) if msgid(r) == ATTITUDE_ID]
    i, j = att[100], att[101]
    records[i], records[j] = records[j], records[i]  # two ATTITUDE messages swapped
    records.insert(att[300], records[att[200]])  # an ATTITUDE message repeated much later
    path = tmp_path / "ooo.tlog"
    path.write_bytes(b"".join(records))

    with caplog.at_level(logging.INFO, logger="tunnelgraph.io.tlog"):
        res = read_tlog(path)
    assert res.counts["ATTITUDE"] == log.attitude_t.size + 1  # as in the file
    assert_streams_equal(res.log, log)  # sorted, the repeat dropped
    assert "out of time order" in caplog.text and "repeated" in caplog.text


def test_system_choice(tmp_path: Path) -> None:
    small = make_log(seed=15, duration_s=10.0, system_id=2)
    big = make_log(seed=16, duration_s=20.0, system_id=1)
    gcs = make_log(seed=17, duration_s=60.0, system_id=255)  # more ATTITUDE, but the GCS id
    path = tmp_path / "multi.tlog"
    path.write_bytes(tlog_bytes(small) + tlog_bytes(big) + tlog_bytes(gcs))

    default = read_tlog(path)
    assert default.log.system_id == 1
    assert_streams_equal(default.log, big)
    assert default.n_records == sum(len(split_records(tlog_bytes(x))) for x in (small, big, gcs))
    chosen = read_tlog(path, system_id=2)
    assert chosen.log.system_id == 2
    assert_streams_equal(chosen.log, small)
    assert read_tlog(path, system_id=255).log.attitude_t.size == gcs.attitude_t.size
    with pytest.raises(TelemetryError, match="system 7"):
        read_tlog(path, system_id=7)


def test_empty_streams_have_the_right_shapes(tmp_path: Path) -> None:
    z = np.zeros(0)
    log = make_log(
        seed=18,
        position_t=z,
        position_ned=np.zeros((0, 3)),
        velocity_ned=np.zeros((0, 3)),
        distance_t=z,
        distance_m=z,
        system_time_t=z,
    )
    res = read_tlog(write_tlog(tmp_path / "att.tlog", log))
    got = res.log
    assert got.position_t.shape == (0,) and got.distance_t.shape == (0,)
    assert got.position_ned.shape == (0, 3) and got.velocity_ned.shape == (0, 3)
    assert got.distance_m.shape == (0,) and got.system_time_t.shape == (0,)
    assert got.attitude_t.size == log.attitude_t.size
    # without SYSTEM_TIME the boot time comes from the record stamps (here exact to 0.5 ms)
    assert abs(got.boot_unix_s - log.boot_unix_s) < 1e-3


# ---------------------------------------------------------------------------------------------
# A real log (ArduSub, QGroundControl), read by hand with pymavlink to get the numbers below


@pytest.fixture(scope="module")
def real() -> object:
    return read_tlog(shared_file("telemetry", "ardusub_small.tlog"))


def test_real_log_counts(real) -> None:
    # Checked by hand with mavutil: 35,916 items = 35,912 records + 4 BAD_DATA (frames of the
    # camera component 100 whose CRC does not match the current message definitions). The
    # README's 794 SYSTEM_TIME include 2 sent by the ground station (system 255).
    assert real.log.system_id == 1 and real.log.component_id == 1
    assert real.counts["ATTITUDE"] == 5245
    assert real.counts["SYSTEM_TIME"] == 792
    assert real.counts["LOCAL_POSITION_NED"] == 792
    assert real.counts["HEARTBEAT"] == 263
    assert "DISTANCE_SENSOR" not in real.counts
    assert (real.n_records, real.n_bad, real.truncated) == (35912, 4, False)
    assert real.log.attitude_t.size == 5245  # no repeated time_boot_ms
    assert real.log.position_t.size == 792
    assert real.log.distance_t.shape == (0,) and real.log.distance_m.shape == (0,)


def test_real_log_values(real) -> None:
    log = real.log
    t = log.attitude_t
    assert np.all(np.diff(t) > 0)
    assert 260.0 < t[-1] - t[0] < 267.0  # 263 s
    assert np.all(np.isfinite(log.attitude_rpy))
    assert np.all(np.abs(log.attitude_rpy) <= np.pi)
    assert np.all(np.abs(log.attitude_rpy[:, :2]) < 0.5)  # a submarine stays near level
    assert np.all(np.isfinite(log.position_ned)) and np.all(np.diff(log.position_t) > 0)
    assert 1_672_531_200 < log.boot_unix_s < 1_798_761_600  # 2023-01-01 .. 2027-01-01
    # heartbeats (from record stamps) lie within the span of the timed messages
    assert t[0] - 2.0 < log.heartbeat_t[0] and log.heartbeat_t[-1] < t[-1] + 2.0


def test_real_log_matches_plain_pymavlink(real) -> None:
    with plain_pymavlink():
        conn = mavutil.mavlink_connection(str(REAL_TLOG), dialect="common")
        ms, roll = [], []
        while (m := conn.recv_match(type="ATTITUDE")) is not None:
            if m.get_srcSystem() == 1:
                ms.append(m.time_boot_ms)
                roll.append(m.roll)
        conn.close()
    np.testing.assert_array_equal(real.log.attitude_t, np.array(ms) / 1000)
    np.testing.assert_array_equal(real.log.attitude_rpy[:, 0], np.array(roll))
