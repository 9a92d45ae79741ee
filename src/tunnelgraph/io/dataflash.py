"""ArduPilot DataFlash logs (``.bin``, written on the autopilot's SD card): a robust reader.

What is read
------------
Messages are parsed by ``pymavlink.DFReader.DFReader_binary``, constructed directly (not through
``mavutil.mavlink_connection``, which picks a transport from the path string). The result is the
same `TelemetryLog` the ``.tlog`` reader returns, so the rest of the pipeline does not care where
the telemetry came from:

* attitude from ``ATT`` (Roll, Pitch, Yaw in degrees -> rad; roll and yaw wrapped to
  [-pi, pi]: ArduCopter 3.3 logs a roll of -181 deg when upside down);
* body rates from the first IMU's gyro (``IMU`` with instance 0, or ``IMU`` on old logs),
  interpolated at the ``ATT`` times (clamped at the ends); without IMU messages, from finite
  differences of the attitude (``rates_source`` says which);
* local position and velocity (NED, m and m/s) from the EKF: ``XKF1`` (EKF3), ``NKF1`` (EKF2) or
  ``EKF1`` (the EKF of ArduCopter 3.3 and older), fields PN, PE, PD, VN, VE, VD. When several are
  present, ``AHRS_EKF_TYPE`` (3 -> XKF1, 2 -> NKF1) decides, else the first of that list. Of the
  per-core messages (field ``C``) only the lowest core is read;
* the rangefinder from ``RFND`` (``Instance``/``Dist``/``Stat``/``Orient`` on ArduPilot 4, or
  ``Dist1``/``Orient1`` on 3.x), the downward-facing instance (orientation 25) if there is one.
  Readings whose ``Stat`` is not "good" (4) are stored as ``distance_max_m + 0.01`` m, the
  out-of-range convention of `TelemetryLog`. Limits come from the ``RNGFND1_MIN``/``_MAX`` (m),
  ``RNGFND1_MIN_CM``/``_MAX_CM`` or ``RNGFND_MIN_CM``/``_MAX_CM`` parameters, else 0.1-40 m;
* the MAVLink system id from the ``SYSID_THISMAV`` parameter (1 if absent).

Clocks: every time is the autopilot's boot clock in seconds, from ``TimeUS`` (µs) or, on old
logs, ``TimeMS`` (ms); old ``GPS`` messages carry the boot time in ``T`` (their ``TimeMS`` is the
GPS time of week). ``boot_unix_s`` is the median of GPS time (``GWk``/``GMS``, or ``Week``/
``TimeMS`` on old logs, converted to UTC with the leap-second table below) minus the boot time,
over GPS messages with a 3D fix and a non-zero week; without such messages it is 0 and a warning
is logged. ``heartbeat_t`` and ``system_time_t`` stay empty (DataFlash has no such messages).

Corruption
----------
DataFlash has no checksums. pymavlink resynchronises on the two header bytes 0xA3 0x95 after
garbage; each such skipped region counts once in ``n_bad``, as does each record rejected here
(non-finite or implausible values: ``|roll|`` or ``|pitch| > 360 deg``, position beyond
10,000 km, speed above 1,000 m/s, a time that jumps more than 60 s away from both neighbours). A
flipped byte inside a message body is *not* detectable and yields a wrong value. A final message
cut short by the end of the file sets ``truncated``. pymavlink prints its own diagnostics to
stdout/stderr; the reader captures them while parsing (``contextlib.redirect_*``, which is
process-wide: do not read logs from several threads at once) and logs them at debug level.
"""

from __future__ import annotations

import contextlib
import functools
import io
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tunnelgraph import geometry as geo
from tunnelgraph.errors import TelemetryError
from tunnelgraph.io.tlog import TelemetryLog
from tunnelgraph.records import Gap

logger = logging.getLogger(__name__)

# clean_rows, rates_from_attitude and find_gaps are shared with the ULog reader (io/ulog.py)
__all__ = [
    "DataflashReadResult",
    "clean_rows",
    "find_gaps",
    "gps_to_unix",
    "rates_from_attitude",
    "read_dataflash",
]

_HEAD = b"\xa3\x95"
_FMT_TYPE = 0x80
_POSITION_TYPES = ("XKF1", "NKF1", "EKF1")
_EKF_TYPE_PARAM = {3: "XKF1", 2: "NKF1"}
_RFND_GOOD = 4  # RangeFinder::Status::Good
_DOWN = 25  # MAV_SENSOR_ROTATION_PITCH_270
_DEFAULT_RANGE = (0.1, 40.0)
_MAX_RANGE_M = 655.34  # what the uint16 cm field of TelemetryLog / DISTANCE_SENSOR holds
_MAX_POS_M = 1e7
_MAX_SPEED_MPS = 1e3
_MAX_TIME_JUMP_S = 60.0
_REBOOT_JUMP_S = 10.0
_GAP_FACTOR = 5.0
_GAP_MIN_S = 0.5
_MAX_LOGGED_LINES = 5

# GPS - UTC (s), from the date (unix s) each value took effect; GPS time started at 1980-01-06.
_GPS_EPOCH_UNIX = 315_964_800
_LEAP_SECONDS = (
    (915_148_800, 13),  # 1999-01-01
    (1_136_073_600, 14),  # 2006-01-01
    (1_230_768_000, 15),  # 2009-01-01
    (1_341_100_800, 16),  # 2012-07-01
    (1_435_708_800, 17),  # 2015-07-01
    (1_483_228_800, 18),  # 2017-01-01
)
_UNIX_MIN, _UNIX_MAX = 946_684_800, 4_102_444_800  # 2000 .. 2100


@dataclass(frozen=True, eq=False)
class DataflashReadResult:
    """What `read_dataflash` found.

    Attributes:
        log: The telemetry as a `TelemetryLog` (boot clock, NED, FRD, radians).
        counts: Messages per DataFlash type name as parsed (before any record was rejected).
        n_bad: Skipped garbage regions plus rejected records (see the module doc).
        gaps: Holes in the streams read, named by DataFlash type (``ATT``, ``XKF1``/``NKF1``/
            ``EKF1``, ``RFND``): a step longer than 5x the stream's median step and 0.5 s.
        truncated: True if the last message was cut short by the end of the file.
        position_source: The EKF message read for position/velocity, or None if none.
        rates_source: ``"IMU"`` or ``"ATT"`` (finite differences), or None without ATT.
        gps_time: True if ``boot_unix_s`` comes from GPS time (else it is 0).
    """

    log: TelemetryLog
    counts: dict[str, int]
    n_bad: int
    gaps: tuple[Gap, ...]
    truncated: bool = False
    position_source: str | None = None
    rates_source: str | None = None
    gps_time: bool = False


@dataclass
class _Collect:
    """Raw per-stream rows gathered while iterating (lists of tuples)."""

    att: list[tuple[float, float, float, float]] = field(default_factory=list)
    imu: list[tuple[float, float, float, float]] = field(default_factory=list)
    pos: dict[str, dict[int, list[tuple[float, ...]]]] = field(default_factory=dict)
    rfnd: dict[int, list[tuple[float, float, int, int]]] = field(default_factory=dict)
    gps: list[tuple[float, float]] = field(default_factory=list)  # (boot s, unix s)
    params: dict[str, float] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    n_rejected: int = 0


def read_dataflash(path: str | Path) -> DataflashReadResult:
    """Read an ArduPilot DataFlash ``.bin`` log into a `TelemetryLog` plus a report.

    See the module doc for the messages and fields used.

    Raises:
        TelemetryError: the file is missing, empty or unreadable, pymavlink cannot parse it,
            or it holds neither ATT nor EKF position messages.
    """
    path = Path(path)
    if not path.is_file():
        raise TelemetryError(f"DataFlash log not found: {path}")
    size = path.stat().st_size
    if size == 0:
        raise TelemetryError(f"{path}: empty DataFlash log")

    chatter = io.StringIO()
    col = _Collect()
    n_skipped = 0
    truncated = False
    try:
        with contextlib.redirect_stdout(chatter), contextlib.redirect_stderr(chatter):
            reader = _reader_class()(str(path), zero_time_base=True)
            try:
                n_skipped, end = _iterate(reader, col, path)
                truncated = _tail_truncated(reader, end)
            finally:
                reader.close()
    except TelemetryError:
        raise
    except Exception as exc:  # pymavlink raises bare Exception, struct.error, ValueError, ...
        raise TelemetryError(
            f"{path}: pymavlink cannot parse this DataFlash log ({exc!r})"
        ) from exc
    finally:
        _log_chatter(chatter.getvalue(), path)

    if not col.counts:
        raise TelemetryError(f"{path}: no DataFlash messages found ({size} bytes)")
    if truncated:
        logger.warning("%s: last message truncated by the end of the file", path)
    if n_skipped:
        logger.warning("%s: %d garbage regions skipped", path, n_skipped)
    if col.n_rejected:
        logger.warning("%s: %d records with implausible values rejected", path, col.n_rejected)

    result = _assemble(col, path)
    n_bad = n_skipped + col.n_rejected + result.n_bad
    gaps = result.gaps
    for gap in gaps:
        logger.info("%s: %s gap from t = %.3f s to %.3f s", path, *gap)
    return DataflashReadResult(
        log=result.log,
        counts=dict(sorted(col.counts.items())),
        n_bad=n_bad,
        gaps=gaps,
        truncated=truncated,
        position_source=result.position_source,
        rates_source=result.rates_source,
        gps_time=result.gps_time,
    )


# ----------------------------------------------------------------------------------------------
# Parsing


@functools.cache
def _reader_class() -> type:
    """``DFReader_binary`` indexing with its pure-Python indexer.

    pymavlink's optional Cython indexer (``dfindexer``) prints one line per garbage byte with C
    stdio, which ``contextlib.redirect_*`` cannot capture; the Python indexer prints through
    ``sys.stderr``. Messages are then read one by one with ``recv_msg`` in both cases.
    """
    from pymavlink.DFReader import DFReader_binary

    class _PythonIndexedReader(DFReader_binary):  # type: ignore[misc]
        def init_arrays_fast(self, progress_callback: Any = None) -> None:
            self.init_arrays(progress_callback=progress_callback)

    return _PythonIndexedReader


def _iterate(reader: Any, col: _Collect, path: Path) -> tuple[int, int]:
    """Pull every message; return (garbage regions skipped, end offset of the last message)."""
    n_skipped = 0
    end = 0
    while True:
        start = reader.offset
        try:
            msg = reader.recv_msg()
        except RecursionError:
            # pymavlink recurses once per unparsable message; a long run of them ends here
            n_skipped += 1
            if reader.offset <= start:
                break
            continue
        if msg is None:
            break
        msg_start = reader.offset - msg.fmt.len
        if msg_start > start:
            n_skipped += 1
        end = reader.offset
        name = msg.get_type()
        col.counts[name] = col.counts.get(name, 0) + 1
        try:
            _collect(msg, name, col)
        except (AttributeError, KeyError, TypeError, ValueError, OverflowError):
            col.n_rejected += 1
    return n_skipped, end


def _collect(msg: Any, name: str, col: _Collect) -> None:
    """Keep the fields of one message that the reader uses."""
    cols = msg.fmt.colhash
    if name == "PARM":
        col.params[str(msg.Name)] = float(msg.Value)
        return
    if name == "ATT":
        att = (_boot_s(msg), float(msg.Roll), float(msg.Pitch), float(msg.Yaw))
        if _finite(att) and abs(att[1]) <= 360 and abs(att[2]) <= 360 and -360 <= att[3] <= 720:
            col.att.append(att)
        else:
            col.n_rejected += 1
        return
    if name == "IMU":
        if "I" in cols and int(msg.I) != 0:
            return
        gyr = (_boot_s(msg), float(msg.GyrX), float(msg.GyrY), float(msg.GyrZ))
        if _finite(gyr) and max(abs(v) for v in gyr[1:]) < 1e3:
            col.imu.append(gyr)
        else:
            col.n_rejected += 1
        return
    if name in _POSITION_TYPES:
        core = int(msg.C) if "C" in cols else 0
        pos = (
            _boot_s(msg),
            float(msg.PN),
            float(msg.PE),
            float(msg.PD),
            float(msg.VN),
            float(msg.VE),
            float(msg.VD),
        )
        ok = (
            _finite(pos)
            and max(abs(v) for v in pos[1:4]) < _MAX_POS_M
            and max(abs(v) for v in pos[4:]) < _MAX_SPEED_MPS
        )
        if ok:
            col.pos.setdefault(name, {}).setdefault(core, []).append(pos)
        else:
            col.n_rejected += 1
        return
    if name == "RFND":
        if "Dist" in cols:
            inst = int(msg.Instance) if "Instance" in cols else 0
            dist = _metres(msg, "Dist")
            stat = int(msg.Stat) if "Stat" in cols else _RFND_GOOD
            orient = int(msg.Orient) if "Orient" in cols else _DOWN
        elif "Dist1" in cols:
            inst = 0
            dist = _metres(msg, "Dist1")
            stat = _RFND_GOOD
            orient = int(msg.Orient1) if "Orient1" in cols else _DOWN
        else:
            return
        row = (_boot_s(msg), dist, stat, orient)
        if math.isfinite(row[0]) and math.isfinite(dist) and 0 <= dist <= 1e4:
            col.rfnd.setdefault(inst, []).append(row)
        else:
            col.n_rejected += 1
        return
    if name == "GPS":
        _collect_gps(msg, cols, col)


def _collect_gps(msg: Any, cols: dict[str, int], col: _Collect) -> None:
    """A (boot s, unix s) pair from a GPS message with a 3D fix and a known week."""
    if "I" in cols and int(msg.I) != 0:
        return
    if "GWk" in cols and "GMS" in cols and "TimeUS" in cols:
        week, tow_ms, boot = int(msg.GWk), float(msg.GMS), float(msg.TimeUS) * 1e-6
    elif "Week" in cols and "TimeMS" in cols and "T" in cols:
        week, tow_ms, boot = int(msg.Week), float(msg.TimeMS), float(msg.T) * 1e-3
    else:
        return
    status = int(msg.Status) if "Status" in cols else 3
    if week <= 0 or status < 3 or not math.isfinite(tow_ms):
        return
    col.gps.append((boot, gps_to_unix(week, tow_ms)))


def gps_to_unix(week: int, tow_ms: float) -> float:
    """Unix time (UTC, s) of a GPS week number and time of week (ms), with leap seconds."""
    gps_s = _GPS_EPOCH_UNIX + week * 604_800 + tow_ms * 1e-3
    leap = 13
    for since, value in _LEAP_SECONDS:
        if gps_s - value >= since:
            leap = value
    return gps_s - leap


def _boot_s(msg: Any) -> float:
    """Boot-clock time (s) of a message: TimeUS (µs) or TimeMS (ms)."""
    cols = msg.fmt.colhash
    if "TimeUS" in cols:
        return float(msg.TimeUS) * 1e-6
    if "TimeMS" in cols:
        return float(msg.TimeMS) * 1e-3
    raise KeyError("no TimeUS or TimeMS field")


def _metres(msg: Any, column: str) -> float:
    """A distance field in metres (pymavlink applies the 'C' x0.01 multiplier; FMTU units cm)."""
    value = float(getattr(msg, column))
    fmt = msg.fmt
    i = fmt.colhash[column]
    if fmt.msg_mults[i] is None and fmt.units is not None and fmt.units[i] == "cm":
        value *= 0.01
    return value


def _finite(row: tuple[float, ...]) -> bool:
    return all(math.isfinite(v) for v in row)


def _tail_truncated(reader: Any, end: int) -> bool:
    """True if the bytes after the last message start a known message that was cut short."""
    data = reader.data_map
    n = reader.data_len
    ofs = data.find(_HEAD, end) if end < n else -1
    while 0 <= ofs and ofs + 3 <= n:
        fmt = reader.formats.get(data[ofs + 2])
        if fmt is not None:
            return ofs + fmt.len > n
        ofs = data.find(_HEAD, ofs + 1)
    return False


def _log_chatter(text: str, path: Path) -> None:
    """Forward what pymavlink printed to the debug log (a few lines and a count)."""
    lines = [ln for ln in text.splitlines() if ln.strip()]
    for ln in lines[:_MAX_LOGGED_LINES]:
        logger.debug("%s: pymavlink: %s", path, ln)
    if len(lines) > _MAX_LOGGED_LINES:
        logger.debug("%s: pymavlink printed %d more lines", path, len(lines) - _MAX_LOGGED_LINES)


# ----------------------------------------------------------------------------------------------
# Assembly


@dataclass(frozen=True)
class _Assembled:
    log: TelemetryLog
    gaps: tuple[Gap, ...]
    n_bad: int
    position_source: str | None
    rates_source: str | None
    gps_time: bool


def _assemble(col: _Collect, path: Path) -> _Assembled:
    """Turn the collected rows into a `TelemetryLog`."""
    n_bad = 0

    def clean(name: str, rows: Sequence[tuple[float, ...]], width: int) -> np.ndarray:
        nonlocal n_bad
        arr, dropped = clean_rows(name, np.array(rows, dtype=np.float64).reshape(-1, width), path)
        n_bad += dropped
        return arr

    pos_source = _choose_position(col, path)
    if not col.att and pos_source is None:
        raise TelemetryError(
            f"{path}: no ATT or EKF position messages (XKF1, NKF1, EKF1) in this DataFlash log"
        )
    att = clean("ATT", col.att, 4)
    imu = clean("IMU", col.imu, 4)
    gaps: list[Gap] = []
    gaps += find_gaps("ATT", att[:, 0])

    # Old logs write roll as int16 centidegrees without wrapping it (-181 deg upside down).
    rpy = np.deg2rad(att[:, 1:4])
    rpy[:, 0::2] = np.arctan2(np.sin(rpy[:, 0::2]), np.cos(rpy[:, 0::2]))
    rates_source: str | None = None
    if att.shape[0]:
        if imu.shape[0] >= 2:
            rates = np.column_stack([np.interp(att[:, 0], imu[:, 0], imu[:, k]) for k in (1, 2, 3)])
            rates_source = "IMU"
        else:
            rates = rates_from_attitude(att[:, 0], rpy)
            rates_source = "ATT"
    else:
        rates = np.zeros((0, 3))

    if pos_source is not None:
        cores = col.pos[pos_source]
        core = min(cores)
        if len(cores) > 1:
            logger.info("%s: %s cores %s; reading core %d", path, pos_source, sorted(cores), core)
        pos = clean(pos_source, cores[core], 7)
        gaps += find_gaps(pos_source, pos[:, 0])
    else:
        logger.warning("%s: no EKF position messages (XKF1, NKF1, EKF1)", path)
        pos = np.zeros((0, 7))

    dist_t, dist_m, lo, hi, orient = _rangefinder(col, path)
    if dist_t.size:
        rows = clean("RFND", list(zip(dist_t, dist_m, strict=True)), 2)
        dist_t, dist_m = rows[:, 0], rows[:, 1]
        gaps += find_gaps("RFND", dist_t)

    boot_unix_s, gps_time = _boot_unix(col, path)
    sysid = int(col.params.get("SYSID_THISMAV", 1))
    if not 1 <= sysid <= 255:
        sysid = 1
    log = TelemetryLog(
        system_id=sysid,
        boot_unix_s=boot_unix_s,
        attitude_t=att[:, 0],
        attitude_rpy=rpy,
        attitude_rates=rates,
        position_t=pos[:, 0],
        position_ned=pos[:, 1:4],
        velocity_ned=pos[:, 4:7],
        distance_t=dist_t,
        distance_m=dist_m,
        system_time_t=np.zeros(0),
        heartbeat_t=np.zeros(0),
        distance_min_m=lo,
        distance_max_m=hi,
        distance_orientation=orient,
    )
    return _Assembled(log, tuple(gaps), n_bad, pos_source, rates_source, gps_time)


def clean_rows(name: str, rows: np.ndarray, path: Path) -> tuple[np.ndarray, int]:
    """Drop time outliers, sort by time (stable), drop repeated times; column 0 is time (s).

    Returns the cleaned rows and the number of outliers dropped (repeated times are logged but
    not counted as bad).
    """
    t = rows[:, 0]
    n = t.size
    keep = np.ones(n, dtype=bool)
    if n >= 3:
        # A time far from both its neighbours (in file order) is a corrupt stamp.
        prev = np.concatenate([[t[1]], t[:-1]])
        nxt = np.concatenate([t[1:], [t[-2]]])
        far = (np.abs(t - prev) > _MAX_TIME_JUMP_S) & (np.abs(t - nxt) > _MAX_TIME_JUMP_S)
        near = np.abs(prev - nxt) <= _MAX_TIME_JUMP_S
        keep &= ~(far & near)
    n_out = int(np.sum(~keep))
    if n_out:
        logger.warning("%s: %d %s records with corrupt times dropped", path, n_out, name)
    rows, t = rows[keep], t[keep]
    if t.size > 1 and np.min(np.diff(t)) < -_REBOOT_JUMP_S:
        logger.warning("%s: %s time jumps back by more than %g s", path, name, _REBOOT_JUMP_S)
    order = np.argsort(t, kind="stable")
    if t.size > 1 and np.any(np.diff(t) < 0):
        logger.info("%s: %s messages out of time order; sorted", path, name)
    rows = rows[order]
    uniq = np.ones(rows.shape[0], dtype=bool)
    uniq[1:] = np.diff(rows[:, 0]) != 0
    if not np.all(uniq):
        logger.info("%s: %d repeated %s times dropped", path, int(np.sum(~uniq)), name)
    return rows[uniq], n_out


def _choose_position(col: _Collect, path: Path) -> str | None:
    """The EKF message to read positions from (see the module doc)."""
    present = [n for n in _POSITION_TYPES if n in col.pos]
    if not present:
        return None
    ekf_type = col.params.get("AHRS_EKF_TYPE")
    preferred = _EKF_TYPE_PARAM.get(int(ekf_type)) if ekf_type is not None else None
    choice = preferred if preferred in present else present[0]
    if len(present) > 1:
        logger.info("%s: EKF messages %s; reading %s", path, present, choice)
    return choice


def _rangefinder(col: _Collect, path: Path) -> tuple[np.ndarray, np.ndarray, float, float, int]:
    """(times, distances, min, max, orientation) of the rangefinder instance to read."""
    lo, hi = _DEFAULT_RANGE
    if not col.rfnd:
        return np.zeros(0), np.zeros(0), lo, hi, _DOWN

    def score(inst: int) -> tuple[int, int, int]:
        rows = col.rfnd[inst]
        down = sum(1 for r in rows if r[3] == _DOWN)
        return (down > 0, len(rows), -inst)

    inst = max(col.rfnd, key=score)
    rows = col.rfnd[inst]
    orients = [r[3] for r in rows]
    orient = max(set(orients), key=orients.count)
    if len(col.rfnd) > 1:
        logger.warning("%s: rangefinders %s; reading instance %d", path, sorted(col.rfnd), inst)
    if not 0 <= orient <= 255:
        orient = _DOWN
    lo, hi = _range_limits(col.params, inst, path)
    t = np.array([r[0] for r in rows], dtype=np.float64)
    d = np.array([r[1] for r in rows], dtype=np.float64)
    good = np.array([r[2] == _RFND_GOOD for r in rows], dtype=bool)
    d = np.where(good, d, hi + 0.01)
    d = np.minimum(d, _MAX_RANGE_M)
    return t, d, lo, hi, orient


def _range_limits(params: dict[str, float], inst: int, path: Path) -> tuple[float, float]:
    """(min, max) distance (m) of rangefinder `inst` (0-based) from the parameters."""
    digit = "123456789A"[inst] if 0 <= inst < 10 else "1"
    candidates = [(f"RNGFND{digit}_MIN", f"RNGFND{digit}_MAX", 1.0)]
    candidates.append((f"RNGFND{digit}_MIN_CM", f"RNGFND{digit}_MAX_CM", 0.01))
    if inst == 0:
        candidates.append(("RNGFND_MIN_CM", "RNGFND_MAX_CM", 0.01))
    for k_lo, k_hi, scale in candidates:
        if k_lo in params and k_hi in params:
            lo, hi = params[k_lo] * scale, params[k_hi] * scale
            if 0 <= lo <= hi <= _MAX_RANGE_M - 0.01:
                return float(lo), float(hi)
            logger.warning("%s: implausible %s/%s = %g/%g", path, k_lo, k_hi, lo, hi)
    logger.info("%s: no rangefinder limits in the parameters; using %s m", path, _DEFAULT_RANGE)
    return _DEFAULT_RANGE


def _boot_unix(col: _Collect, path: Path) -> tuple[float, bool]:
    """(boot_unix_s, from GPS?) from the GPS messages (see the module doc)."""
    if col.gps:
        pairs = np.array(col.gps, dtype=np.float64)
        boot = pairs[:, 1] - pairs[:, 0]
        value = float(np.median(boot))
        if _UNIX_MIN <= value <= _UNIX_MAX:
            lo, hi = np.percentile(boot - value, [5, 95])
            if hi - lo > 1.0:
                logger.warning("%s: GPS boot times spread by %.3f s", path, hi - lo)
            return value, True
        logger.warning("%s: implausible GPS time (boot at unix %.0f s)", path, value)
    logger.warning("%s: no GPS time in the log; boot_unix_s set to 0", path)
    return 0.0, False


def rates_from_attitude(t: np.ndarray, rpy: np.ndarray) -> np.ndarray:
    """Body rates (N, 3) rad/s from consecutive attitudes, interpolated at the sample times."""
    n = t.size
    if n < 2:
        return np.zeros((n, 3))
    R = geo.rpy_to_matrix(rpy[:, 0], rpy[:, 1], rpy[:, 2])
    dt = np.diff(t)
    w = geo.log_so3(np.swapaxes(R[:-1], -1, -2) @ R[1:]) / dt[:, None]
    mid = 0.5 * (t[:-1] + t[1:])
    return np.column_stack([np.interp(t, mid, w[:, k]) for k in range(3)])


def find_gaps(name: str, t: np.ndarray) -> list[Gap]:
    """Steps longer than 5x the stream's median step and than 0.5 s."""
    if t.size < 3:
        return []
    dt = np.diff(t)
    limit = max(_GAP_FACTOR * float(np.median(dt)), _GAP_MIN_S)
    return [Gap(name, float(t[i]), float(t[i + 1])) for i in np.flatnonzero(dt > limit)]
