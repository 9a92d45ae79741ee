"""Tests of `tunnelgraph.io.flightlog`: every common flight log recognised by content, and the
front-end's priors from a ``.bin`` or ``.ulg`` log equal to those from the ``.tlog``."""

from __future__ import annotations

import shutil
import struct
from pathlib import Path

import numpy as np
import pytest
import yaml
from pymavlink.DFReader import DFReader_binary
from ulog_writer import telemetry_ulog_bytes

from tunnelgraph.config import Config
from tunnelgraph.errors import TelemetryError
from tunnelgraph.frontend.run import (
    _read_logs,
    _telemetry,
    clock_search_window,
    run_frontend,
    settings_from_config,
)
from tunnelgraph.io.dataflash import read_dataflash
from tunnelgraph.io.flightlog import detect_format, read_flight_log
from tunnelgraph.io.survey import load_survey
from tunnelgraph.io.tlog import TelemetryLog, read_tlog

from conftest import SAMPLE, shared_file

# DataFlash format characters used below -> struct codes
_DF_STRUCT = {"Q": "Q", "B": "B", "c": "h", "C": "H", "f": "f", "N": "16s"}


def dataflash_bytes(log: TelemetryLog) -> bytes:
    """`log` as an ArduPilot-4 DataFlash log: ATT (centidegrees, as ArduCopter writes it), XKF1
    (EKF3 core 0, NED m and m/s), RFND (cm, downward instance) and the rangefinder limits as
    PARM; times in µs since boot."""
    out = bytearray()
    fmts: dict[str, tuple[int, str]] = {}

    def fmt(type_id: int, name: str, f: str, cols: str) -> None:
        length = 3 + struct.calcsize("<" + "".join(_DF_STRUCT[c] for c in f))
        out.extend(b"\xa3\x95\x80")
        out.extend(
            struct.pack("<BB4s16s64s", type_id, length, name.encode(), f.encode(), cols.encode())
        )
        fmts[name] = (type_id, f)

    def msg(name: str, *values: object) -> None:
        type_id, f = fmts[name]
        out.extend(b"\xa3\x95" + bytes([type_id]))
        out.extend(struct.pack("<" + "".join(_DF_STRUCT[c] for c in f), *values))

    fmt(64, "PARM", "QNf", "TimeUS,Name,Value")
    fmt(65, "ATT", "QccccCCCCB", "TimeUS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw,ErrRP,ErrYaw,AEKF")
    fmt(66, "XKF1", "QBccCfffffffccc", "TimeUS,C,Roll,Pitch,Yaw,VN,VE,VD,dPD,PN,PE,PD,GX,GY,GZ")
    fmt(67, "RFND", "QBCBB", "TimeUS,Instance,Dist,Stat,Orient")
    msg("PARM", 0, b"SYSID_THISMAV", float(log.system_id))
    msg("PARM", 0, b"RNGFND1_MIN_CM", log.distance_min_m * 100)
    msg("PARM", 0, b"RNGFND1_MAX_CM", log.distance_max_m * 100)
    rows: list[tuple[int, int, tuple]] = []
    for t, (r, p, y) in zip(log.attitude_t, np.rad2deg(log.attitude_rpy), strict=True):
        cd = (round(r * 100), round(p * 100), round((y % 360) * 100) % 36000)
        rows.append(
            (round(t * 1e6), 0, ("ATT", round(t * 1e6), 0, cd[0], 0, cd[1], 0, cd[2], 0, 0, 3))
        )
    for t, pn, vn in zip(log.position_t, log.position_ned, log.velocity_ned, strict=True):
        rows.append(
            (round(t * 1e6), 1, ("XKF1", round(t * 1e6), 0, 0, 0, 0, *vn, 0.0, *pn, 0, 0, 0))
        )
    for t, d in zip(log.distance_t, log.distance_m, strict=True):
        good = log.distance_min_m <= d <= log.distance_max_m
        rows.append(
            (round(t * 1e6), 2, ("RFND", round(t * 1e6), 0, round(d * 100), 4 if good else 3, 25))
        )
    for _, _, m in sorted(rows, key=lambda r: (r[0], r[1])):
        msg(*m)
    return bytes(out)


# --- recognised by content ----------------------------------------------------------------


def test_format_from_content_not_from_suffix(tmp_path: Path) -> None:
    tlog = tmp_path / "looks_like.bin"
    shutil.copy(SAMPLE / "telemetry" / "measurement.tlog", tlog)
    df = tmp_path / "looks_like.tlog"
    shutil.copy(shared_file("telemetry", "arducopter_log171.bin"), df)
    ulg = tmp_path / "flight.dat"
    ulg.write_bytes(telemetry_ulog_bytes(read_tlog(SAMPLE / "telemetry" / "measurement.tlog").log))
    assert [detect_format(p) for p in (tlog, df, ulg)] == ["tlog", "dataflash", "ulog"]
    assert read_flight_log(tlog).format == "tlog"
    assert read_flight_log(df).format == "dataflash"
    assert read_flight_log(ulg).format == "ulog"


def test_tlog_starting_mid_record_is_still_read(tmp_path: Path) -> None:
    data = (SAMPLE / "telemetry" / "measurement.tlog").read_bytes()
    cut = tmp_path / "cut.tlog"
    cut.write_bytes(data[5:])  # the first record loses its timestamp's first bytes
    res = read_flight_log(cut)
    full = read_tlog(SAMPLE / "telemetry" / "measurement.tlog").log
    assert res.format == "tlog" and res.n_bad == 1
    assert res.log.attitude_t.size >= full.attitude_t.size - 1
    renamed = tmp_path / "cut.dat"  # without the suffix, the content decides: unknown
    renamed.write_bytes(data[5:])
    with pytest.raises(TelemetryError, match=r"cut\.dat: not a flight log"):
        read_flight_log(renamed)


def test_unknown_content_names_the_file_and_the_formats(tmp_path: Path) -> None:
    bad = tmp_path / "notes.bin"
    bad.write_bytes(b"time,roll,pitch\n0,1,2\n")
    with pytest.raises(
        TelemetryError, match=r"notes\.bin: not a flight log .*\.tlog.*\.bin.*\.ulg"
    ):
        read_flight_log(bad)
    empty = tmp_path / "empty.ulg"
    empty.write_bytes(b"")
    with pytest.raises(TelemetryError, match=r"empty\.ulg: empty flight log"):
        read_flight_log(empty)
    with pytest.raises(TelemetryError, match="not found"):
        read_flight_log(tmp_path / "missing.bin")


@pytest.mark.parametrize(
    "name", ["arducopter_log171.bin", "ardusub_small.BIN", "ardusub_small.tlog"]
)
def test_real_logs_read_as_their_own_reader_reads_them(name: str) -> None:
    path = shared_file("telemetry", name)
    res = read_flight_log(path)
    own = read_dataflash(path) if res.format == "dataflash" else read_tlog(path)
    assert res.format == ("tlog" if name.endswith(".tlog") else "dataflash")
    for field in ("attitude_t", "attitude_rpy", "position_t", "position_ned", "distance_m"):
        np.testing.assert_array_equal(getattr(res.log, field), getattr(own.log, field))
    assert res.counts == own.counts and res.n_bad == own.n_bad


# --- the same priors from each format -------------------------------------------------------


def _survey_with_logs(
    root: Path, logs: dict[str, Path | None], offsets: dict | None = None
) -> Path:
    """A copy of the sample survey whose telemetry entries are `logs` (None: no log)."""
    shutil.copytree(SAMPLE, root)
    m = yaml.safe_load((root / "survey.yaml").read_text())
    tele = {}
    for uav, src in logs.items():
        if src is not None:
            dst = root / "telemetry" / f"{uav}_{src.name}"
            shutil.copy(src, dst)
            tele[uav] = f"telemetry/{dst.name}"
    m["files"]["telemetry"] = tele
    m["telemetry_clock_offset_s"] = offsets or {}
    (root / "survey.yaml").write_text(yaml.safe_dump(m))
    return root


@pytest.fixture(scope="module")
def tlog_frontend():
    """The sample survey's front-end with its .tlog logs (settings, measurements)."""
    settings = settings_from_config(Config().frontend.model_copy(update={"workers": 1}))
    return settings, run_frontend(load_survey(SAMPLE), settings)


def _assert_same_priors(a, b, rot_tol: float, trans_tol: float) -> None:
    """Relative, gravity and height priors equal within the formats' precision."""
    ra, rb = a.relative, b.relative
    np.testing.assert_array_equal(ra.valid, rb.valid)
    v = ra.valid
    np.testing.assert_allclose(rb.ciTcj[v, :3, :3], ra.ciTcj[v, :3, :3], atol=rot_tol, rtol=0)
    np.testing.assert_allclose(rb.ciTcj[v, :3, 3], ra.ciTcj[v, :3, 3], atol=trans_tol, rtol=0)
    # covariances: standard deviations to 0.1 %, correlations to 0.01
    sa = np.sqrt(np.einsum("nii->ni", ra.cov_c[v]))
    sb = np.sqrt(np.einsum("nii->ni", rb.cov_c[v]))
    np.testing.assert_allclose(sb, sa, rtol=1e-3)
    ca = ra.cov_c[v] / (sa[:, :, None] * sa[:, None, :])
    cb = rb.cov_c[v] / (sb[:, :, None] * sb[:, None, :])
    np.testing.assert_allclose(cb, ca, atol=1e-2)
    np.testing.assert_array_equal(a.gravity.valid, b.gravity.valid)
    g = a.gravity.valid
    np.testing.assert_allclose(b.gravity.roll[g], a.gravity.roll[g], atol=rot_tol)
    np.testing.assert_allclose(b.gravity.pitch[g], a.gravity.pitch[g], atol=rot_tol)
    np.testing.assert_array_equal(a.height.valid, b.height.valid)
    h = a.height.valid
    assert h.sum() > 0.9 * h.size
    np.testing.assert_allclose(b.height.height_m[h], a.height.height_m[h], atol=trans_tol)


@pytest.mark.parametrize("fmt", ["ulog", "dataflash"])
def test_same_priors_from_bin_and_ulg_as_from_tlog(tmp_path: Path, tlog_frontend, fmt: str) -> None:
    settings, m = tlog_frontend
    logs: dict[str, Path | None] = {}
    for uav in ("measurement", "registration"):
        lg = read_tlog(SAMPLE / "telemetry" / f"{uav}.tlog").log
        p = tmp_path / f"{uav}.{'ulg' if fmt == 'ulog' else 'bin'}"
        p.write_bytes(telemetry_ulog_bytes(lg) if fmt == "ulog" else dataflash_bytes(lg))
        logs[uav] = p
    survey = load_survey(_survey_with_logs(tmp_path / "s", logs))
    read = _read_logs(survey, settings)
    pri, source = _telemetry(survey, m.raw, settings, read)
    assert (
        source == m.clock_offset_source == {"measurement": "estimated", "registration": "estimated"}
    )
    # DataFlash stores attitude in centidegrees (1.7e-4 rad steps); tlog and ULog as float32
    rot_tol = 2e-4 if fmt == "dataflash" else 1e-6
    # the cameras' lever arms (< 0.5 m) turn a rotation error into a translation error
    trans_tol = max(1e-5, 0.5 * rot_tol)
    for uav in ("measurement", "registration"):
        assert pri[uav].clock_offset == pytest.approx(m.telemetry[uav].clock_offset, abs=2e-3)
        _assert_same_priors(m.telemetry[uav], pri[uav], rot_tol, trans_tol)


def test_real_dataflash_logs_give_priors_for_frames_in_their_span(tmp_path: Path, tlog_frontend):
    """The real ArduCopter and ArduSub logs as the measurement UAV's log of the sample survey,
    at a configured offset that puts the frames inside each log: priors without error, and the
    gravity priors equal to the log's own ATT, read independently with pymavlink."""
    settings, m = tlog_frontend
    for name, offset in (("arducopter_log171.bin", 100.0), ("ardusub_small.BIN", 270.0)):
        src = shared_file("telemetry", name)
        root = _survey_with_logs(
            tmp_path / name, {"measurement": src, "registration": None}, {"measurement": offset}
        )
        survey = load_survey(root)
        read = _read_logs(survey, settings)
        lo, hi = clock_search_window(read["measurement"], survey.frames.time)
        assert lo < offset < hi
        pri, source = _telemetry(survey, m.raw, settings, read)
        p = pri["measurement"]
        assert source == {"measurement": "configured"} and p.clock_offset == offset
        assert p.gravity.valid.all() and p.relative.valid.mean() > 0.95
        assert not p.height.valid.any()  # neither log holds a rangefinder
        df = DFReader_binary(str(src), zero_time_base=True)
        t, roll = [], []
        while (msg := df.recv_match(type="ATT")) is not None:
            cols = msg.fmt.colhash  # ArduCopter 3.3 stamps in TimeMS
            t.append(msg.TimeUS * 1e-6 if "TimeUS" in cols else msg.TimeMS * 1e-3)
            roll.append(np.deg2rad(msg.Roll))
        want = np.interp(survey.frames.time + offset, t, roll)
        np.testing.assert_allclose(p.gravity.roll, want, atol=1e-9)
