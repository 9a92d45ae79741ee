"""PX4 ULog flight logs (``.ulg``, written on the autopilot's SD card): a reader via pyulog.

What is read
------------
The file is parsed by ``pyulog.ULog`` (only the topics below). The result is the same
`TelemetryLog` the ``.tlog`` and DataFlash readers return:

* attitude from ``vehicle_attitude`` (instance 0): the quaternion ``q = [w, x, y, z]`` (Hamilton,
  the rotation of body FRD into local NED) turned into the ZYX Euler angles of
  `geometry.matrix_to_rpy` (rad);
* body rates from ``vehicle_angular_velocity`` (``xyz``, rad/s, FRD), interpolated at the
  attitude times (clamped at the ends); without that topic, from finite differences of the
  attitude (``rates_source`` says which);
* local position and velocity (NED, m and m/s) from ``vehicle_local_position`` (instance 0),
  fields ``x, y, z, vx, vy, vz``; samples whose ``xy_valid`` or ``z_valid`` flag is false (when
  the flags are logged) or whose values are not finite are dropped and counted in ``n_bad``;
* the rangefinder from ``distance_sensor``: the downward instance (``orientation`` 25,
  ROTATION_DOWNWARD_FACING) if there is one, else instance 0 (with a warning); ``current_distance``
  (m); readings with ``signal_quality`` 0 (invalid) or outside [``min_distance``,
  ``max_distance``] are stored as ``distance_max_m + 0.01`` m, the out-of-range convention of
  `TelemetryLog`; the limits are the medians of the logged ``min_distance``/``max_distance``;
* the MAVLink system id from the ``MAV_SYS_ID`` parameter (1 if absent).

Clocks: every time is the autopilot's boot clock in seconds: ``timestamp_sample`` (µs, the time
the sample was taken) where the topic logs it, else ``timestamp`` (µs, publication time).
``boot_unix_s`` is the median of ``time_utc_usec - timestamp`` over ``vehicle_gps_position``
(or ``sensor_gps``) samples with a 3D fix (``fix_type >= 3``) and a non-zero UTC time; without
such samples it is 0 and a warning is logged. ``heartbeat_t`` and ``system_time_t`` stay empty.

Needed topics: ``vehicle_attitude`` and ``vehicle_local_position``; a log without either raises
a `TelemetryError` naming the file, the missing topic and the topics the file does hold.
``distance_sensor`` is optional (the height priors are then empty).

ULog has no checksums; pyulog skips corrupt regions when it can resynchronise (reported in
``dropouts`` when the logger itself recorded dropouts).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from tunnelgraph import geometry as geo
from tunnelgraph.errors import TelemetryError
from tunnelgraph.io.dataflash import clean_rows, find_gaps, rates_from_attitude
from tunnelgraph.io.tlog import TelemetryLog
from tunnelgraph.records import Gap

logger = logging.getLogger(__name__)

__all__ = ["ULOG_MAGIC", "UlogReadResult", "quaternion_to_matrix", "read_ulog"]

#: The first 7 bytes of every ULog file (the 8th is the format version).
ULOG_MAGIC = b"ULog\x01\x12\x35"

_TOPICS = (
    "vehicle_attitude",
    "vehicle_angular_velocity",
    "vehicle_local_position",
    "distance_sensor",
    "vehicle_gps_position",
    "sensor_gps",
)
_NEEDED = ("vehicle_attitude", "vehicle_local_position")
_DOWN = 25  # ROTATION_DOWNWARD_FACING (= MAV_SENSOR_ROTATION_PITCH_270)
_MAX_RANGE_M = 655.34  # what TelemetryLog's uint16 cm field holds
_DEFAULT_RANGE = (0.1, 40.0)
_UNIX_MIN, _UNIX_MAX = 946_684_800, 4_102_444_800  # 2000 .. 2100


@dataclass(frozen=True, eq=False)
class UlogReadResult:
    """What `read_ulog` found.

    Attributes:
        log: The telemetry as a `TelemetryLog` (boot clock, NED, FRD, radians).
        counts: Samples per topic read (``name`` or ``name/instance`` for instances > 0).
        topics: Every message format the file defines (topics and nested types, not only
            those read).
        n_bad: Samples dropped (invalid flags, non-finite values, time outliers).
        gaps: Holes in the streams read, named by topic: a step longer than 5x the stream's
            median step and 0.5 s.
        dropouts: Logger dropouts the file records (count).
        rates_source: ``"vehicle_angular_velocity"`` or ``"vehicle_attitude"`` (finite
            differences).
        gps_time: True if ``boot_unix_s`` comes from GPS UTC time (else it is 0).
    """

    log: TelemetryLog
    counts: dict[str, int]
    topics: tuple[str, ...]
    n_bad: int
    gaps: tuple[Gap, ...]
    dropouts: int
    rates_source: str
    gps_time: bool


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices from (..., 4) Hamilton quaternions ``[w, x, y, z]``.

    The quaternions are normalised first (scipy's `Rotation` does it); PX4's
    ``vehicle_attitude.q`` maps body FRD vectors into local NED, so the result is nRb."""
    q = np.asarray(q, dtype=np.float64)
    xyzw = q.reshape(-1, 4)[:, [1, 2, 3, 0]]  # scipy's scalar-last order
    return Rotation.from_quat(xyzw).as_matrix().reshape(q.shape[:-1] + (3, 3))


def read_ulog(path: str | Path) -> UlogReadResult:
    """Read a PX4 ULog ``.ulg`` file into a `TelemetryLog` plus a report (see the module doc).

    Raises:
        TelemetryError: the file is missing, empty or not a ULog file, pyulog cannot parse it,
            or it lacks ``vehicle_attitude`` or ``vehicle_local_position``.
    """
    from pyulog import ULog

    path = Path(path)
    if not path.is_file():
        raise TelemetryError(f"ULog file not found: {path}")
    with path.open("rb") as fh:
        head = fh.read(len(ULOG_MAGIC))
    if head != ULOG_MAGIC:
        raise TelemetryError(f"{path}: not a ULog file (expected the magic bytes {ULOG_MAGIC!r})")
    try:
        ulog = ULog(str(path), message_name_filter_list=list(_TOPICS))
    except Exception as exc:  # pyulog raises ULogException, struct.error, IndexError, ...
        raise TelemetryError(f"{path}: pyulog cannot parse this ULog file ({exc!r})") from exc

    topics = tuple(sorted(ulog.message_formats))
    data: dict[tuple[str, int], dict[str, np.ndarray]] = {}
    for d in ulog.data_list:
        data[(d.name, int(d.multi_id))] = d.data
    for name in _NEEDED:
        if (name, 0) not in data:
            raise TelemetryError(
                f"{path}: no {name} samples in this ULog file (formats defined: "
                f"{', '.join(topics) or 'none'})"
            )
    counts = {
        (name if inst == 0 else f"{name}/{inst}"): int(d["timestamp"].size)
        for (name, inst), d in sorted(data.items())
    }
    n_bad = 0
    gaps: list[Gap] = []

    def clean(name: str, rows: np.ndarray) -> np.ndarray:
        nonlocal n_bad
        finite = np.all(np.isfinite(rows), axis=1)
        n_bad += int(np.sum(~finite))
        out, dropped = clean_rows(name, rows[finite], path)
        n_bad += dropped
        return out

    # Attitude: quaternion -> ZYX Euler angles of body FRD in NED.
    att_d = data[("vehicle_attitude", 0)]
    q = np.column_stack([_field(att_d, f"q[{k}]", path, "vehicle_attitude") for k in range(4)])
    att = clean("vehicle_attitude", np.column_stack([_time_s(att_d), q]))
    rpy = geo.matrix_to_rpy(quaternion_to_matrix(att[:, 1:5])) if att.shape[0] else np.zeros((0, 3))
    gaps += find_gaps("vehicle_attitude", att[:, 0])
    att_t = att[:, 0]

    # Body rates: the gyro topic if logged, else finite differences of the attitude.
    rates_source = "vehicle_attitude"
    rates = rates_from_attitude(att_t, rpy)
    gyro_d = data.get(("vehicle_angular_velocity", 0))
    if gyro_d is not None:
        xyz = [_field(gyro_d, f"xyz[{k}]", path, "vehicle_angular_velocity") for k in range(3)]
        gyro = clean("vehicle_angular_velocity", np.column_stack([_time_s(gyro_d), *xyz]))
        if gyro.shape[0] >= 2:
            rates = np.column_stack([np.interp(att_t, gyro[:, 0], gyro[:, k]) for k in (1, 2, 3)])
            rates_source = "vehicle_angular_velocity"

    # Local position and velocity (NED), valid samples only.
    pos_d = data[("vehicle_local_position", 0)]
    cols = [_field(pos_d, k, path, "vehicle_local_position") for k in ("x", "y", "z")]
    cols += [_field(pos_d, k, path, "vehicle_local_position") for k in ("vx", "vy", "vz")]
    pos_rows = np.column_stack([_time_s(pos_d), *cols])
    ok = np.ones(pos_rows.shape[0], dtype=bool)
    for flag in ("xy_valid", "z_valid"):
        if flag in pos_d:
            ok &= pos_d[flag].astype(bool)
    n_bad += int(np.sum(~ok))
    pos = clean("vehicle_local_position", pos_rows[ok])
    gaps += find_gaps("vehicle_local_position", pos[:, 0])

    dist_t, dist_m, lo, hi, orient = _rangefinder(data, path)
    if dist_t.size:
        rows = clean("distance_sensor", np.column_stack([dist_t, dist_m]))
        dist_t, dist_m = rows[:, 0], rows[:, 1]
        gaps += find_gaps("distance_sensor", dist_t)
    else:
        logger.warning("%s: no distance_sensor samples: no height priors from this log", path)

    boot_unix_s, gps_time = _boot_unix(data, path)
    sysid = int(ulog.initial_parameters.get("MAV_SYS_ID", 1))
    if not 1 <= sysid <= 255:
        sysid = 1
    log = TelemetryLog(
        system_id=sysid,
        boot_unix_s=boot_unix_s,
        attitude_t=att_t,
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
    if n_bad:
        logger.warning("%s: %d samples dropped (invalid or non-finite)", path, n_bad)
    for gap in gaps:
        logger.info("%s: %s gap from t = %.3f s to %.3f s", path, *gap)
    dropouts = len(getattr(ulog, "dropouts", []) or [])
    return UlogReadResult(log, counts, topics, n_bad, tuple(gaps), dropouts, rates_source, gps_time)


def _field(d: dict[str, np.ndarray], key: str, path: Path, topic: str) -> np.ndarray:
    if key not in d:
        raise TelemetryError(
            f"{path}: {topic} has no field {key!r} (fields: {', '.join(sorted(d))})"
        )
    return np.asarray(d[key], dtype=np.float64)


def _time_s(d: dict[str, np.ndarray]) -> np.ndarray:
    """Boot-clock times (s): ``timestamp_sample`` where logged and non-zero, else ``timestamp``."""
    t = np.asarray(d["timestamp"], dtype=np.float64)
    if "timestamp_sample" in d:
        ts = np.asarray(d["timestamp_sample"], dtype=np.float64)
        t = np.where(ts > 0, ts, t)
    return t * 1e-6


def _rangefinder(
    data: dict[tuple[str, int], dict[str, Any]], path: Path
) -> tuple[np.ndarray, np.ndarray, float, float, int]:
    """Times (s), distances (m; invalid ones as max + 0.01), limits (m) and orientation."""
    inst = sorted(i for name, i in data if name == "distance_sensor")
    if not inst:
        return np.zeros(0), np.zeros(0), *_DEFAULT_RANGE, _DOWN
    orient = {i: np.asarray(data[("distance_sensor", i)].get("orientation", [])) for i in inst}
    down = [i for i in inst if orient[i].size and np.median(orient[i]) == _DOWN]
    chosen = down[0] if down else inst[0]
    if not down:
        logger.warning(
            "%s: no downward distance_sensor (orientation %d); reading instance %d",
            path,
            _DOWN,
            chosen,
        )
    d = data[("distance_sensor", chosen)]
    t = _time_s(d)
    dist = _field(d, "current_distance", path, "distance_sensor")
    lo, hi = _DEFAULT_RANGE
    if "min_distance" in d and "max_distance" in d and t.size:
        lo = float(np.median(d["min_distance"]))
        hi = min(float(np.median(d["max_distance"])), _MAX_RANGE_M)
        if not (np.isfinite(lo) and np.isfinite(hi) and 0 <= lo <= hi):
            logger.warning("%s: distance_sensor limits %s..%s m unusable; 0.1..40 m", path, lo, hi)
            lo, hi = _DEFAULT_RANGE
    bad = (dist < lo) | (dist > hi) | ~np.isfinite(dist)
    if "signal_quality" in d:
        bad |= np.asarray(d["signal_quality"]) == 0
    dist = np.where(bad, hi + 0.01, dist)
    o = int(np.median(orient[chosen])) if orient[chosen].size else _DOWN
    return t, dist, lo, hi, o if 0 <= o <= 255 else _DOWN


def _boot_unix(data: dict[tuple[str, int], dict[str, Any]], path: Path) -> tuple[float, bool]:
    """Unix time (s) of boot from GPS UTC time, and whether GPS time was found."""
    for name in ("vehicle_gps_position", "sensor_gps"):
        d = data.get((name, 0))
        if d is None or "time_utc_usec" not in d:
            continue
        utc = np.asarray(d["time_utc_usec"], dtype=np.float64) * 1e-6
        boot = utc - np.asarray(d["timestamp"], dtype=np.float64) * 1e-6
        ok = (utc > _UNIX_MIN) & (utc < _UNIX_MAX)
        if "fix_type" in d:
            ok &= np.asarray(d["fix_type"]) >= 3
        if np.any(ok):
            return float(np.median(boot[ok])), True
    logger.warning("%s: no GPS UTC time; boot_unix_s = 0 (boot clock only)", path)
    return 0.0, False
