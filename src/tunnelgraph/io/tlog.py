"""MAVLink telemetry logs (QGroundControl ``.tlog``): a deterministic writer and a robust reader.

File format
-----------
A ``.tlog`` is a plain concatenation of records. Each record is an 8-byte big-endian unsigned
integer, the unix time (microseconds) at which the ground station received the message, followed
by one packed MAVLink frame: v2 (marker ``0xFD``, 10-byte header, optional 13-byte signature) or
v1 (marker ``0xFE``, 6-byte header), then a 2-byte CRC. Messages are encoded and decoded with
``pymavlink.dialects.v20.common`` (MAVLink 2).

Conventions
-----------
SI units; angles in radians. MAVLink frames: the local frame is NED (x north, y east, z down, m),
the body frame is FRD. ATTITUDE roll/pitch/yaw are the ZYX Euler angles of body FRD in local NED,
rates are body-frame angular rates (rad/s).

Clocks: ``t`` is the autopilot's boot clock in seconds. On the wire ``time_boot_ms =
round(t * 1000) mod 2**32`` (the field is uint32 and wraps after ~49.7 days, as in the autopilot);
the reader unwraps it. The record timestamp is ``boot_unix_s + t`` (µs).

Reader design
-------------
The reader does its own record framing and uses pymavlink only to decode and CRC-check each
frame. ``pymavlink.mavutil.mavlink_connection`` was not used because it dispatches on the path
(a path containing ``/bin/`` is *executed*, ``.bin`` is read as DataFlash, a ``:`` may open a UDP
socket) and because it switches pymavlink's process-wide dialect and ``MAVLINK20`` environment
variable; a library reader must not have those side effects. Framing:

* a record is accepted if its frame has a known message id and a valid CRC, or an id unknown to
  the ``common`` dialect (e.g. ArduPilot-specific messages, which cannot be CRC-checked) with a
  plausible timestamp and a next record that starts with a MAVLink marker;
* anything else starts a *bad region*: the reader advances one byte at a time until a record is
  accepted again (while resynchronising, a plausible timestamp is also required: within 3 days of
  the last good record, as pymavlink's own tlog reader assumes). Each bad region counts once in
  ``n_bad`` and is logged as a warning. Frames that are well formed but fail their CRC (for
  example messages whose definition changed between MAVLink versions) are bad regions too;
* a final record cut short by the end of the file sets ``truncated``;
* an intact frame whose stamp lies more than 3 days from the file's median stamp keeps its
  message but loses its stamp (counted in ``n_bad``): such a HEARTBEAT is dropped.

pymavlink skips every CRC check when the environment variable ``MAV_IGNORE_CRC`` is set; the
framing then loses its main defence against garbage, so leave it unset.

The whole file is read into memory (a 1.5 MB, 36,000-message log reads in about 0.6 s).
On a fuzz test (200 copies of a 460-record log, 5 random byte flips, insertions or deletions
each) this framing lost at most the 5 damaged records per file, while pymavlink's
``mavlogfile`` lost up to 459 records of one file after losing the record alignment.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from tunnelgraph.errors import TelemetryError
from tunnelgraph.io.atomic import write_bytes_atomic

from ..records import Gap

logger = logging.getLogger(__name__)

__all__ = [
    "Gap",
    "STREAMS",
    "TelemetryLog",
    "TlogReadResult",
    "read_tlog",
    "tlog_bytes",
    "write_tlog",
]

#: Stream names (MAVLink message names), in the order used to break ties of equal timestamps.
STREAMS = ("HEARTBEAT", "SYSTEM_TIME", "ATTITUDE", "LOCAL_POSITION_NED", "DISTANCE_SENSOR")

#: MAVLink system id that ground stations use by convention; never chosen by default.
GCS_SYSTEM_ID = 255

_MARKER_V1 = 0xFE
_MARKER_V2 = 0xFD
_MARKERS = (_MARKER_V1, _MARKER_V2)
_TS_LEN = 8
_MIN_RECORD_HEAD = _TS_LEN + 3  # timestamp + marker + length + (v2) incompat flags
_MAX_TS_JUMP_US = 3 * 24 * 3600 * 10**6  # pymavlink's mavlogfile uses the same window
_ABS_TS_MIN_US = 946_684_800 * 10**6  # 2000-01-01, used before any good record was seen
_ABS_TS_MAX_US = 4_102_444_800 * 10**6  # 2100-01-01
_BOOT_MS_PERIOD = 2**32  # time_boot_ms is uint32
_FLOAT32_MAX = float(np.finfo(np.float32).max)
_REBOOT_JUMP_S = 10.0  # a backward jump of the boot clock larger than this suggests a reboot
_GAP_FACTOR = 5.0
_GAP_MIN_S = 0.5
_MAX_BAD_WARNINGS = 5  # bad regions reported one by one; the rest only in a summary

# HEARTBEAT content written for the vehicle: an armed ArduCopter quadrotor in GUIDED mode.
_HB_TYPE = mavlink.MAV_TYPE_QUADROTOR
_HB_AUTOPILOT = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
_HB_BASE_MODE = (
    mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
    | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
    | mavlink.MAV_MODE_FLAG_SAFETY_ARMED
)
_HB_CUSTOM_MODE = 4  # ArduCopter GUIDED
_HB_SYSTEM_STATUS = mavlink.MAV_STATE_ACTIVE

# DISTANCE_SENSOR content other than the distances.
_DS_TYPE = mavlink.MAV_DISTANCE_SENSOR_LASER
_DS_ID = 0
_DS_COVARIANCE_UNKNOWN = 255
_DS_MAX_CM = 65534  # max_distance + 1 must still fit in uint16


@dataclass(frozen=True, eq=False)
class TelemetryLog:
    """Vehicle telemetry of one MAVLink system, as numpy arrays (read-only copies).

    Every ``*_t`` array holds boot-clock times (s, the autopilot's time since boot), finite and
    non-decreasing. Angles are in radians, the local frame is NED and the body frame FRD.

    Attributes:
        system_id: MAVLink system id of the vehicle (0..255).
        boot_unix_s: Unix time (s) of the autopilot's boot; unix time = ``boot_unix_s + t``.
        attitude_t: (N,) ATTITUDE times (s), >= 0.
        attitude_rpy: (N, 3) roll, pitch, yaw (rad) of body FRD in local NED (ZYX Euler).
        attitude_rates: (N, 3) body angular rates roll, pitch, yaw (rad/s).
        position_t: (M,) LOCAL_POSITION_NED times (s), >= 0.
        position_ned: (M, 3) position in the local NED frame (m).
        velocity_ned: (M, 3) velocity in the local NED frame (m/s).
        distance_t: (K,) DISTANCE_SENSOR times (s), >= 0.
        distance_m: (K,) rangefinder distance (m). When written, a value outside
            [distance_min_m, distance_max_m] is encoded as max + 1 cm (out of range); when read,
            such values come back as they were on the wire, so mask ``distance_m >
            distance_max_m`` (or ``< distance_min_m``) before use.
        system_time_t: (J,) SYSTEM_TIME times (s), >= 0.
        heartbeat_t: (H,) HEARTBEAT times (s); HEARTBEAT has no boot time of its own, so these
            come from the record timestamps; ``boot_unix_s + heartbeat_t`` must be >= 0.
        component_id: MAVLink component id (0..255) of the autopilot, 1 by default.
        distance_min_m: Minimum distance the rangefinder can measure (m).
        distance_max_m: Maximum distance the rangefinder can measure (m), <= 655.34 m.
        distance_orientation: MAV_SENSOR_ORIENTATION of the rangefinder; 25
            (MAV_SENSOR_ROTATION_PITCH_270) points down.
    """

    system_id: int
    boot_unix_s: float
    attitude_t: np.ndarray
    attitude_rpy: np.ndarray
    attitude_rates: np.ndarray
    position_t: np.ndarray
    position_ned: np.ndarray
    velocity_ned: np.ndarray
    distance_t: np.ndarray
    distance_m: np.ndarray
    system_time_t: np.ndarray
    heartbeat_t: np.ndarray
    component_id: int = 1
    distance_min_m: float = 0.1
    distance_max_m: float = 40.0
    distance_orientation: int = mavlink.MAV_SENSOR_ROTATION_PITCH_270

    def __post_init__(self) -> None:
        for name in ("system_id", "component_id", "distance_orientation"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer):
                raise TelemetryError(f"TelemetryLog.{name}: expected an int, got {value!r}")
            if not 0 <= int(value) <= 255:
                raise TelemetryError(f"TelemetryLog.{name}: must be in 0..255, got {value}")
            object.__setattr__(self, name, int(value))
        for name in ("boot_unix_s", "distance_min_m", "distance_max_m"):
            value = _scalar(name, getattr(self, name))
            if value < 0:
                raise TelemetryError(f"TelemetryLog.{name}: must be >= 0, got {value}")
            object.__setattr__(self, name, value)
        if self.distance_min_m > self.distance_max_m:
            raise TelemetryError(
                f"TelemetryLog.distance_min_m: {self.distance_min_m} m exceeds "
                f"distance_max_m = {self.distance_max_m} m"
            )
        if round(self.distance_max_m * 100) > _DS_MAX_CM:
            raise TelemetryError(
                f"TelemetryLog.distance_max_m: {self.distance_max_m} m does not fit the uint16 "
                f"centimetre field (max {_DS_MAX_CM / 100} m)"
            )

        groups = (
            ("attitude_t", ("attitude_rpy", "attitude_rates")),
            ("position_t", ("position_ned", "velocity_ned")),
            ("distance_t", ("distance_m",)),
            ("system_time_t", ()),
            ("heartbeat_t", ()),
        )
        for t_name, value_names in groups:
            t = _array(t_name, getattr(self, t_name), (None,))
            if t.size and np.any(np.diff(t) < 0):
                i = int(np.argmax(np.diff(t) < 0))
                raise TelemetryError(
                    f"TelemetryLog.{t_name}: times must be non-decreasing, "
                    f"but [{i + 1}] = {t[i + 1]} s < [{i}] = {t[i]} s"
                )
            if t_name == "heartbeat_t":
                if t.size and self.boot_unix_s + t[0] < 0:
                    raise TelemetryError(
                        f"TelemetryLog.heartbeat_t: boot_unix_s + heartbeat_t[0] = "
                        f"{self.boot_unix_s + t[0]} s is before 1970"
                    )
            elif t.size and t[0] < 0:
                raise TelemetryError(
                    f"TelemetryLog.{t_name}: boot-clock times must be >= 0, got {t[0]} s"
                )
            object.__setattr__(self, t_name, t)
            for name in value_names:
                shape = (t.size,) if name == "distance_m" else (t.size, 3)
                values = _array(name, getattr(self, name), shape, t_name)
                if np.any(np.abs(values) > _FLOAT32_MAX):
                    raise TelemetryError(
                        f"TelemetryLog.{name}: values exceed the float32 range of the MAVLink field"
                    )
                object.__setattr__(self, name, values)


@dataclass(frozen=True, eq=False)
class TlogReadResult:
    """What `read_tlog` found.

    Attributes:
        log: Telemetry of the chosen system, streams sorted by time and de-duplicated.
        n_records: Records accepted in the file (all systems, all message types).
        n_bad: Bad regions skipped (garbage bytes, frames failing their CRC), each counted once.
        gaps: Holes in the streams: a step larger than 5x the stream's median step and 0.5 s.
        truncated: True if the last record was cut short by the end of the file.
        counts: Messages per type name of the chosen system and component, as in the file
            (before duplicates were removed); types unknown to the common dialect are named
            ``UNKNOWN_<msgid>`` as pymavlink does.
    """

    log: TelemetryLog
    n_records: int
    n_bad: int
    gaps: tuple[Gap, ...]
    truncated: bool
    counts: dict[str, int]


# ----------------------------------------------------------------------------------------------
# Writer


def tlog_bytes(log: TelemetryLog) -> bytes:
    """Encode `log` as a MAVLink 2 ``.tlog`` (deterministic bytes for the same input).

    All streams are merged by record time (µs); equal times are ordered HEARTBEAT, SYSTEM_TIME,
    ATTITUDE, LOCAL_POSITION_NED, DISTANCE_SENSOR, and messages of one stream keep their order.
    One sequence number counts up mod 256 over the whole file. Floats are float32 on the wire;
    DISTANCE_SENSOR distances are uint16 centimetres: rounded and clamped to [min, max], and a
    reading outside [distance_min_m, distance_max_m] is written as max + 1 cm (out of range).
    """
    mav = mavlink.MAVLink(None, srcSystem=log.system_id, srcComponent=log.component_id)
    boot_us = int(np.rint(log.boot_unix_s * 1e6))
    times = {
        "HEARTBEAT": log.heartbeat_t,
        "SYSTEM_TIME": log.system_time_t,
        "ATTITUDE": log.attitude_t,
        "LOCAL_POSITION_NED": log.position_t,
        "DISTANCE_SENSOR": log.distance_t,
    }
    rec_us = {name: boot_us + np.rint(t * 1e6).astype(np.int64) for name, t in times.items()}
    boot_ms = {
        name: np.rint(t * 1e3).astype(np.int64) % _BOOT_MS_PERIOD for name, t in times.items()
    }

    min_cm = int(round(log.distance_min_m * 100))
    max_cm = int(round(log.distance_max_m * 100))
    dist_cm = np.clip(np.rint(log.distance_m * 100), min_cm, max_cm).astype(np.int64)
    out_of_range = (log.distance_m < log.distance_min_m) | (log.distance_m > log.distance_max_m)
    dist_cm[out_of_range] = max_cm + 1

    def build(stream: str, i: int) -> Any:
        ms = int(boot_ms[stream][i])
        if stream == "HEARTBEAT":
            return mav.heartbeat_encode(
                _HB_TYPE, _HB_AUTOPILOT, _HB_BASE_MODE, _HB_CUSTOM_MODE, _HB_SYSTEM_STATUS
            )
        if stream == "SYSTEM_TIME":
            return mav.system_time_encode(int(rec_us[stream][i]), ms)
        if stream == "ATTITUDE":
            r, p, y = (float(v) for v in log.attitude_rpy[i])
            wr, wp, wy = (float(v) for v in log.attitude_rates[i])
            return mav.attitude_encode(ms, r, p, y, wr, wp, wy)
        if stream == "LOCAL_POSITION_NED":
            x, y, z = (float(v) for v in log.position_ned[i])
            vx, vy, vz = (float(v) for v in log.velocity_ned[i])
            return mav.local_position_ned_encode(ms, x, y, z, vx, vy, vz)
        return mav.distance_sensor_encode(
            ms,
            min_cm,
            max_cm,
            int(dist_cm[i]),
            _DS_TYPE,
            _DS_ID,
            log.distance_orientation,
            _DS_COVARIANCE_UNKNOWN,
        )

    # Merge the streams: sort by (record time, stream priority, index within the stream).
    all_us = np.concatenate([rec_us[s] for s in STREAMS])
    all_prio = np.concatenate([np.full(rec_us[s].size, k) for k, s in enumerate(STREAMS)])
    all_idx = np.concatenate([np.arange(rec_us[s].size) for s in STREAMS])
    order = np.lexsort((all_idx, all_prio, all_us))

    chunks: list[bytes] = []
    for seq, j in enumerate(order):
        stream = STREAMS[int(all_prio[j])]
        msg = build(stream, int(all_idx[j]))
        mav.seq = seq % 256
        chunks.append(int(all_us[j]).to_bytes(_TS_LEN, "big"))
        chunks.append(msg.pack(mav))
    return b"".join(chunks)


def write_tlog(path: str | Path, log: TelemetryLog) -> Path:
    """Write `log` to `path` as a ``.tlog`` (see `tlog_bytes`), atomically; return the path."""
    return write_bytes_atomic(path, tlog_bytes(log))


# ----------------------------------------------------------------------------------------------
# Reader


class _Record(NamedTuple):
    """One accepted record: receive time (unix µs, None if corrupt), source ids, the message."""

    t_us: int | None
    system_id: int
    component_id: int
    type_name: str
    msg: Any  # a pymavlink message, or None for ids unknown to the common dialect


@dataclass(frozen=True)
class _Scan:
    records: list[_Record]
    n_bad: int
    truncated: bool


def read_tlog(path: str | Path, system_id: int | None = None) -> TlogReadResult:
    """Read a ``.tlog`` file into a `TelemetryLog` of one vehicle, plus a report.

    Args:
        path: The ``.tlog`` file.
        system_id: MAVLink system to read. By default the system with the most ATTITUDE
            messages (then the most other telemetry, then the lowest id), never the ground
            station's 255 unless asked for. Within the system, the component with the most
            ATTITUDE messages (then other telemetry, then autopilot heartbeats) is read, so
            heartbeats of cameras or companion computers are not mixed in.

    The boot time ``boot_unix_s`` is the median of ``time_unix_usec - time_boot_ms`` over the
    SYSTEM_TIME messages that carry a unix time (non-zero); without them, the median of record
    timestamp minus ``time_boot_ms`` over all timed messages (this includes the link latency).
    Each stream is sorted by time (stable) and messages repeating a ``time_boot_ms`` are dropped
    (the first one in the file is kept). ``time_boot_ms`` is unwrapped across its 2**32 ms
    rollover; an autopilot reboot inside the log (a backward jump of the boot clock) is only
    logged as a warning, the two boots are not separated.

    Raises:
        TelemetryError: the file is missing or unreadable, holds no valid MAVLink message, or
            holds no message of the requested (or of any non-GCS) system.
    """
    path = Path(path)
    if not path.is_file():
        raise TelemetryError(f"telemetry log not found: {path}")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise TelemetryError(f"cannot read telemetry log {path}: {exc}") from exc

    scan = _scan_records(data, path)
    if not any(r.msg is not None for r in scan.records):
        raise TelemetryError(f"{path}: no MAVLink messages found ({len(data)} bytes)")

    sysid, compid = _choose_source(scan.records, system_id, path)
    mine = [r for r in scan.records if r.system_id == sysid and r.component_id == compid]
    counts: dict[str, int] = {}
    for r in mine:
        counts[r.type_name] = counts.get(r.type_name, 0) + 1
    counts = dict(sorted(counts.items()))

    log = _assemble_log([r for r in mine if r.type_name in STREAMS], sysid, compid, path)
    gaps = _find_gaps(log)
    for gap in gaps:
        logger.info("%s: %s gap from t = %.3f s to %.3f s", path, *gap)
    return TlogReadResult(
        log=log,
        n_records=len(scan.records),
        n_bad=scan.n_bad,
        gaps=gaps,
        truncated=scan.truncated,
        counts=counts,
    )


def _scan_records(data: bytes, path: Path) -> _Scan:
    """Split `data` into records, skipping bad regions and a truncated tail (see module doc)."""
    parser = mavlink.MAVLink(None)
    n = len(data)
    records: list[_Record] = []
    n_bad = 0
    truncated = False
    bad_start: int | None = None
    last_us: int | None = None
    ofs = 0
    while ofs < n:
        kind, end, rec = _classify(data, ofs, last_us, parser, resync=bad_start is not None)
        if kind == "ok":
            assert rec is not None
            if bad_start is not None:
                n_bad += 1
                if n_bad <= _MAX_BAD_WARNINGS:
                    logger.warning(
                        "%s: skipped %d bad bytes at offset %d", path, ofs - bad_start, bad_start
                    )
                bad_start = None
            records.append(rec)
            # only a stamp that fits the previous one becomes the reference for the next
            assert rec.t_us is not None
            if last_us is None or abs(rec.t_us - last_us) <= _MAX_TS_JUMP_US:
                last_us = rec.t_us
            ofs = end
        elif kind == "short" and bad_start is None:
            truncated = True
            logger.warning(
                "%s: last record truncated (%d bytes at offset %d ignored)", path, n - ofs, ofs
            )
            break
        else:
            if bad_start is None:
                bad_start = ofs
            ofs += 1
    if bad_start is not None:
        n_bad += 1
        logger.warning(
            "%s: skipped %d bad bytes at offset %d up to the end of the file",
            path,
            n - bad_start,
            bad_start,
        )
    if n_bad > _MAX_BAD_WARNINGS:
        logger.warning("%s: %d bad regions skipped in total", path, n_bad)
    # A record whose frame is intact but whose stamp is far (> 3 days) from the median stamp, or
    # does not fit int64, has a corrupt stamp: keep the message, forget the stamp, count it bad.
    stamps = sorted(r.t_us for r in records if r.t_us is not None and r.t_us < 2**63)
    if records:
        median_us = stamps[len(stamps) // 2] if stamps else 0
        n_stamps = 0
        for i, r in enumerate(records):
            if r.t_us is not None and (
                r.t_us >= 2**63 or abs(r.t_us - median_us) > _MAX_TS_JUMP_US
            ):
                records[i] = r._replace(t_us=None)
                n_stamps += 1
        if n_stamps:
            n_bad += n_stamps
            logger.warning("%s: %d records with corrupt timestamps", path, n_stamps)
    return _Scan(records=records, n_bad=n_bad, truncated=truncated)


def _classify(
    data: bytes, ofs: int, last_us: int | None, parser: Any, resync: bool
) -> tuple[str, int, _Record | None]:
    """Look for a record at `ofs`: ("ok", end, record), ("short", 0, None) or ("bad", 0, None)."""
    n = len(data)
    if n - ofs < _MIN_RECORD_HEAD:
        return "short", 0, None
    pos = ofs + _TS_LEN
    marker = data[pos]
    if marker == _MARKER_V2:
        incompat = data[pos + 2]
        if incompat & ~mavlink.MAVLINK_IFLAG_SIGNED:
            return "bad", 0, None
        signed = incompat & mavlink.MAVLINK_IFLAG_SIGNED
        frame_len = 12 + data[pos + 1] + (mavlink.MAVLINK_SIGNATURE_BLOCK_LEN if signed else 0)
        header = (5, 6, 7)  # offsets of system id, component id, message id (3 bytes)
    elif marker == _MARKER_V1:
        frame_len = 8 + data[pos + 1]
        header = (3, 4, 5)
    else:
        return "bad", 0, None
    end = pos + frame_len
    if end > n:
        return "short", 0, None

    t_us = int.from_bytes(data[ofs:pos], "big")
    if last_us is None:
        plausible = _ABS_TS_MIN_US <= t_us <= _ABS_TS_MAX_US
    else:
        plausible = abs(t_us - last_us) <= _MAX_TS_JUMP_US
    sys_ofs, comp_ofs, id_ofs = header
    msgid = data[pos + id_ofs]
    if marker == _MARKER_V2:
        msgid |= (data[pos + id_ofs + 1] << 8) | (data[pos + id_ofs + 2] << 16)

    if msgid in mavlink.mavlink_map:
        if resync and not plausible:
            return "bad", 0, None
        try:
            msg = parser.decode(bytearray(data[pos:end]))
        except mavlink.MAVError:
            return "bad", 0, None
        type_name = msg.get_type()
    else:
        # Unknown to the common dialect: no CRC to check, so ask for a plausible time and a
        # next record that starts like one.
        next_ok = end == n or n - end < _MIN_RECORD_HEAD or data[end + _TS_LEN] in _MARKERS
        if not (plausible and next_ok):
            return "bad", 0, None
        msg = None
        type_name = f"UNKNOWN_{msgid}"
    rec = _Record(t_us, data[pos + sys_ofs], data[pos + comp_ofs], type_name, msg)
    return "ok", end, rec


def _choose_source(records: list[_Record], system_id: int | None, path: Path) -> tuple[int, int]:
    """Pick the (system, component) to read (see `read_tlog`)."""
    # score per (system, component): ATTITUDE count, other telemetry count, autopilot heartbeats
    scores: dict[tuple[int, int], list[int]] = {}
    for r in records:
        if r.type_name not in STREAMS:
            continue
        score = scores.setdefault((r.system_id, r.component_id), [0, 0, 0])
        if r.type_name == "ATTITUDE":
            score[0] += 1
        elif r.type_name != "HEARTBEAT":
            score[1] += 1
        elif r.msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID:
            score[2] += 1
    systems = sorted({s for s, _ in scores})
    if system_id is None:
        candidates = [key for key in scores if key[0] != GCS_SYSTEM_ID]
        if not candidates:
            raise TelemetryError(
                f"{path}: no telemetry from a vehicle (systems sending telemetry: {systems})"
            )
        sys_score: dict[int, list[int]] = {}
        for (s, _), score in scores.items():
            if s != GCS_SYSTEM_ID:
                total = sys_score.setdefault(s, [0, 0, 0])
                total[:] = [a + b for a, b in zip(total, score, strict=True)]
        system_id = max(sys_score, key=lambda s: (sys_score[s], -s))
        if len(sys_score) > 1:
            logger.info("%s: several vehicles %s; reading system %d", path, systems, system_id)
    comps = [c for s, c in scores if s == system_id]
    if not comps:
        raise TelemetryError(
            f"{path}: no telemetry from system {system_id} (systems sending telemetry: {systems})"
        )
    compid = max(comps, key=lambda c: (scores[(system_id, c)], -c))
    return system_id, compid


def _assemble_log(records: list[_Record], sysid: int, compid: int, path: Path) -> TelemetryLog:
    """Turn the records of one source into a sorted, de-duplicated `TelemetryLog`."""
    timed = [r for r in records if r.type_name != "HEARTBEAT"]
    raw_ms = np.array([r.msg.time_boot_ms for r in timed], dtype=np.float64)
    # Unwrap the uint32 millisecond counter in file order; then warn about reboots.
    ms = np.rint(np.unwrap(raw_ms, period=float(_BOOT_MS_PERIOD))).astype(np.int64)
    if ms.size > 1 and np.min(np.diff(ms)) < -_REBOOT_JUMP_S * 1e3:
        i = int(np.argmin(np.diff(ms)))
        logger.warning(
            "%s: boot clock jumps back from %.3f s to %.3f s (autopilot reboot?); "
            "the boots are not separated",
            path,
            ms[i] / 1e3,
            ms[i + 1] / 1e3,
        )
    # receive stamps (µs); -1 marks a corrupt stamp
    rec_us = np.array([-1 if r.t_us is None else r.t_us for r in timed], dtype=np.int64)
    kinds = np.array([r.type_name for r in timed], dtype=object)

    boot_unix_s = _estimate_boot(timed, ms, rec_us, kinds, records, path)

    def stream(name: str) -> tuple[np.ndarray, list[Any]]:
        """Times (s) and messages of one stream, sorted (stable) with repeated times dropped."""
        sel = np.flatnonzero(kinds == name) if kinds.size else np.zeros(0, dtype=np.int64)
        return _sort_unique(name, ms[sel], [timed[i].msg for i in sel], path, 1000)

    att_t, att = stream("ATTITUDE")
    pos_t, pos = stream("LOCAL_POSITION_NED")
    dist_t, dist = stream("DISTANCE_SENSOR")
    st_t, _ = stream("SYSTEM_TIME")

    hb = [r for r in records if r.type_name == "HEARTBEAT" and r.t_us is not None]
    boot_us = int(np.rint(boot_unix_s * 1e6))
    hb_us = np.array([r.t_us for r in hb], dtype=np.int64) - boot_us
    hb_t, _ = _sort_unique("HEARTBEAT", hb_us, hb, path, 1_000_000)

    dist_min, dist_max, orientation = 0.1, 40.0, mavlink.MAV_SENSOR_ROTATION_PITCH_270
    if dist:
        # Several rangefinders: keep the most frequent (id, orientation), preferring downward.
        sensors: dict[tuple[int, int], int] = {}
        for m in dist:
            sensors[(m.id, m.orientation)] = sensors.get((m.id, m.orientation), 0) + 1
        best = max(sensors, key=lambda k: (sensors[k], k[1] == orientation, -k[0]))
        if len(sensors) > 1:
            logger.warning(
                "%s: rangefinders (id, orientation) %s; reading %s only", path, sensors, best
            )
        keep = [i for i, m in enumerate(dist) if (m.id, m.orientation) == best]
        dist_t, dist = dist_t[keep], [dist[i] for i in keep]
        orientation = best[1]
        lo, hi = dist[-1].min_distance / 100.0, dist[-1].max_distance / 100.0
        if lo > hi:
            logger.warning("%s: DISTANCE_SENSOR min %.2f m > max %.2f m; swapped", path, lo, hi)
            lo, hi = hi, lo
        dist_min, dist_max = lo, hi

    return TelemetryLog(
        system_id=sysid,
        component_id=compid,
        boot_unix_s=boot_unix_s,
        attitude_t=att_t,
        attitude_rpy=_fields(att, ("roll", "pitch", "yaw")),
        attitude_rates=_fields(att, ("rollspeed", "pitchspeed", "yawspeed")),
        position_t=pos_t,
        position_ned=_fields(pos, ("x", "y", "z")),
        velocity_ned=_fields(pos, ("vx", "vy", "vz")),
        distance_t=dist_t,
        distance_m=np.array([m.current_distance / 100.0 for m in dist], dtype=np.float64),
        system_time_t=st_t,
        heartbeat_t=hb_t,
        distance_min_m=dist_min,
        distance_max_m=dist_max,
        distance_orientation=orientation,
    )


def _estimate_boot(
    timed: list[_Record],
    ms: np.ndarray,
    rec_us: np.ndarray,
    kinds: np.ndarray,
    records: list[_Record],
    path: Path,
) -> float:
    """Unix time (s) of the autopilot's boot (see `read_tlog`)."""
    if timed:
        is_st = kinds == "SYSTEM_TIME"
        unix_us = np.array(
            [r.msg.time_unix_usec if r.type_name == "SYSTEM_TIME" else 0 for r in timed],
            dtype=np.int64,
        )
        ok = is_st & (unix_us > 0)
        if np.any(ok):
            return float(np.median(unix_us[ok] - ms[ok] * 1000)) / 1e6
        ok = rec_us >= 0
        if np.any(ok):
            logger.info("%s: no SYSTEM_TIME with a unix time; boot time from record times", path)
            return float(np.median(rec_us[ok] - ms[ok] * 1000)) / 1e6
    stamps = [r.t_us for r in records if r.t_us is not None]
    if not stamps:
        raise TelemetryError(f"{path}: no usable time in the log")
    logger.warning("%s: no timed message; boot time set to the first record's time", path)
    return min(stamps) / 1e6


def _sort_unique(
    name: str, ticks: np.ndarray, msgs: list[Any], path: Path, ticks_per_s: int
) -> tuple[np.ndarray, list[Any]]:
    """Stable-sort one stream by integer `ticks`, drop repeated ticks; return times (s)."""
    ticks = np.asarray(ticks, dtype=np.int64)
    order = np.argsort(ticks, kind="stable")
    if ticks.size > 1 and np.any(np.diff(ticks) < 0):
        logger.info("%s: %s messages out of time order; sorted", path, name)
    ticks = ticks[order]
    keep = np.ones(ticks.size, dtype=bool)
    keep[1:] = np.diff(ticks) != 0
    if not np.all(keep):
        logger.info("%s: %d repeated %s messages dropped", path, int(np.sum(~keep)), name)
    return ticks[keep] / ticks_per_s, [msgs[int(i)] for i in order[keep]]


def _fields(msgs: list[Any], names: tuple[str, str, str]) -> np.ndarray:
    """(len(msgs), 3) float64 array of three message fields."""
    out = np.array([[getattr(m, f) for f in names] for m in msgs], dtype=np.float64)
    return out.reshape(len(msgs), 3)


def _find_gaps(log: TelemetryLog) -> tuple[Gap, ...]:
    """Steps longer than 5x their stream's median step and than 0.5 s."""
    gaps: list[Gap] = []
    for name, t in (
        ("HEARTBEAT", log.heartbeat_t),
        ("SYSTEM_TIME", log.system_time_t),
        ("ATTITUDE", log.attitude_t),
        ("LOCAL_POSITION_NED", log.position_t),
        ("DISTANCE_SENSOR", log.distance_t),
    ):
        if t.size < 3:
            continue
        dt = np.diff(t)
        limit = max(_GAP_FACTOR * float(np.median(dt)), _GAP_MIN_S)
        for i in np.flatnonzero(dt > limit):
            gaps.append(Gap(name, float(t[i]), float(t[i + 1])))
    return tuple(gaps)


# ----------------------------------------------------------------------------------------------
# Validation helpers


def _scalar(name: str, value: Any) -> float:
    """`value` as a finite float, or TelemetryError naming the field."""
    try:
        out = float(value)
    except (TypeError, ValueError) as exc:
        raise TelemetryError(f"TelemetryLog.{name}: expected a number, got {value!r}") from exc
    if not math.isfinite(out):
        raise TelemetryError(f"TelemetryLog.{name}: must be finite, got {out}")
    return out


def _array(
    name: str, value: Any, shape: tuple[int | None, ...], t_name: str | None = None
) -> np.ndarray:
    """A read-only float64 copy of `value` with `shape` (None = any length), all finite."""
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TelemetryError(f"TelemetryLog.{name}: not a numeric array ({exc})") from exc
    if arr.ndim != len(shape) or any(
        s is not None and s != a for s, a in zip(shape, arr.shape, strict=True)
    ):
        want = ", ".join("N" if s is None else str(s) for s in shape)
        extra = f" to match {t_name}" if t_name else ""
        raise TelemetryError(
            f"TelemetryLog.{name}: expected shape ({want}){extra}, got {arr.shape}"
        )
    bad = ~np.isfinite(arr)
    if np.any(bad):
        first = tuple(int(i) for i in np.argwhere(bad)[0])
        raise TelemetryError(
            f"TelemetryLog.{name}: values must be finite, got {arr[first]} at index {first}"
        )
    arr.setflags(write=False)
    return arr
