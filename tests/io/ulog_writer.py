"""A small PX4 ULog writer for tests, written from the file-format specification
(https://docs.px4.io/main/en/dev_log/ulog_file_format), not from pyulog's code.

Layout (all little endian): a 16-byte header (magic ``ULog`` 01 12 35, version 1, uint64 start
timestamp µs), then messages, each a 3-byte header (uint16 size of the payload, uint8 type):

* 'B' flag bits: compat_flags[8], incompat_flags[8], appended_offsets[3] (uint64) — first;
* 'I' information: uint8 key length, key ``"<type> <name>"``, value bytes;
* 'P' parameter: as 'I', type ``int32_t`` or ``float``;
* 'F' format: ``"name:type field;type field;..."`` (arrays as ``float[4] q``; explicit
  ``_padding`` fields; the first field is ``uint64_t timestamp``);
* 'A' add subscription: uint8 multi_id, uint16 msg_id, topic name;
* 'D' data: uint16 msg_id, the fields packed without implicit padding; trailing ``_padding``
  fields of the format are not written.

`telemetry_ulog_bytes` turns a `TelemetryLog` into the PX4 topics the reader uses, with field
lists modelled on PX4's uORB messages (a subset of their fields, in their order).
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from tunnelgraph.io.tlog import TelemetryLog

MAGIC = b"ULog\x01\x12\x35"
_CODES = {
    "uint64_t": "Q",
    "int64_t": "q",
    "uint32_t": "I",
    "int32_t": "i",
    "uint16_t": "H",
    "int16_t": "h",
    "uint8_t": "B",
    "int8_t": "b",
    "float": "f",
    "double": "d",
    "bool": "?",
    "char": "c",
}

# PX4-like topic layouts (a subset of each uORB message's fields).
ATTITUDE = [
    ("uint64_t", "timestamp"),
    ("uint64_t", "timestamp_sample"),
    ("float[4]", "q"),
    ("float[4]", "delta_q_reset"),
    ("uint8_t", "quat_reset_counter"),
    ("uint8_t[7]", "_padding0"),
]
ANGULAR_VELOCITY = [
    ("uint64_t", "timestamp"),
    ("uint64_t", "timestamp_sample"),
    ("float[3]", "xyz"),
    ("uint8_t[4]", "_padding0"),
]
LOCAL_POSITION = [
    ("uint64_t", "timestamp"),
    ("uint64_t", "timestamp_sample"),
    ("float", "x"),
    ("float", "y"),
    ("float", "z"),
    ("float", "vx"),
    ("float", "vy"),
    ("float", "vz"),
    ("bool", "xy_valid"),
    ("bool", "z_valid"),
    ("bool", "v_xy_valid"),
    ("bool", "v_z_valid"),
]
DISTANCE_SENSOR = [
    ("uint64_t", "timestamp"),
    ("uint32_t", "device_id"),
    ("float", "min_distance"),
    ("float", "max_distance"),
    ("float", "current_distance"),
    ("float", "variance"),
    ("int8_t", "signal_quality"),
    ("uint8_t", "type"),
    ("uint8_t", "orientation"),
    ("uint8_t[1]", "_padding0"),
]
GPS = [
    ("uint64_t", "timestamp"),
    ("uint64_t", "time_utc_usec"),
    ("double", "lat"),
    ("double", "lon"),
    ("uint8_t", "fix_type"),
    ("uint8_t[7]", "_padding0"),
]


def _struct_code(fields: list[tuple[str, str]]) -> str:
    code = "<"
    for typ, _ in fields:
        base, _, n = typ.partition("[")
        code += (n.rstrip("]") if n else "") + _CODES[base]
    return code


class UlogWriter:
    """Build a ULog file in memory: definitions first, then subscriptions and data."""

    def __init__(self, start_us: int) -> None:
        self.out = bytearray(MAGIC + b"\x01" + struct.pack("<Q", start_us))
        self._msg(b"B", bytes(16) + struct.pack("<3Q", 0, 0, 0))
        self.layouts: dict[str, list[tuple[str, str]]] = {}
        self.ids: dict[tuple[str, int], int] = {}
        self._subscribed: dict[int, str] = {}

    def _msg(self, kind: bytes, payload: bytes) -> None:
        self.out += struct.pack("<HB", len(payload), ord(kind)) + payload

    def info(self, typ: str, key: str, value: bytes) -> None:
        """An 'I' message, e.g. ``info("char[5]", "sys_name", b"PX4..")``."""
        k = f"{typ} {key}".encode()
        self._msg(b"I", bytes([len(k)]) + k + value)

    def param(self, key: str, value: int | float) -> None:
        """A 'P' message: int32_t for an int, float otherwise."""
        typ, code = ("int32_t", "<i") if isinstance(value, int) else ("float", "<f")
        k = f"{typ} {key}".encode()
        self._msg(b"P", bytes([len(k)]) + k + struct.pack(code, value))

    def format(self, name: str, fields: list[tuple[str, str]]) -> None:
        """An 'F' message defining topic `name`."""
        text = name + ":" + "".join(f"{t} {f};" for t, f in fields)
        self._msg(b"F", text.encode())
        self.layouts[name] = fields

    def subscribe(self, name: str, multi_id: int = 0) -> int:
        """An 'A' message; returns the new msg_id."""
        msg_id = len(self.ids)
        self.ids[(name, multi_id)] = msg_id
        self._subscribed[msg_id] = name
        self._msg(b"A", struct.pack("<BH", multi_id, msg_id) + name.encode())
        return msg_id

    def data(self, msg_id: int, values: dict[str, float | int | tuple]) -> None:
        """A 'D' message; `values` gives every non-padding field (arrays as tuples). As the
        spec says, a padding field at the end of the format is not written."""
        fields = list(self.layouts[self._subscribed[msg_id]])
        while fields and fields[-1][1].startswith("_padding"):
            fields.pop()
        flat: list[float | int | bool] = []
        for typ, name in fields:
            base, _, n = typ.partition("[")
            if name.startswith("_padding"):
                flat.extend([0] * int(n.rstrip("]")))
                continue
            v = values[name]
            if n:
                flat.extend(v)  # type: ignore[arg-type]
            else:
                flat.append(bool(v) if base == "bool" else v)  # type: ignore[arg-type]
        self._msg(b"D", struct.pack("<H", msg_id) + struct.pack(_struct_code(fields), *flat))

    def bytes(self) -> bytes:
        return bytes(self.out)


def rpy_to_quaternion(rpy: np.ndarray) -> np.ndarray:
    """(N, 4) ``[w, x, y, z]`` of R = Rz(yaw) Ry(pitch) Rx(roll), from half-angle products."""
    r, p, y = (0.5 * rpy[:, k] for k in range(3))
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.column_stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def _us(t: float) -> int:
    return int(round(t * 1e6))


def telemetry_ulog_bytes(
    log: TelemetryLog,
    *,
    topics: tuple[str, ...] = (
        "vehicle_attitude",
        "vehicle_angular_velocity",
        "vehicle_local_position",
        "distance_sensor",
        "vehicle_gps_position",
    ),
    sys_id: int | None = None,
) -> bytes:
    """`log` as a PX4 ULog file holding `topics` (boot clock µs; the rangefinder as instance 1,
    downward, behind a forward-looking instance 0 that always reads 5 m)."""
    t_all = [a for a in (log.attitude_t, log.position_t, log.distance_t) if a.size]
    w = UlogWriter(_us(min(float(a[0]) for a in t_all)) if t_all else 0)
    w.info("char[3]", "sys_name", b"PX4")
    w.param("MAV_SYS_ID", log.system_id if sys_id is None else sys_id)
    layouts = {
        "vehicle_attitude": ATTITUDE,
        "vehicle_angular_velocity": ANGULAR_VELOCITY,
        "vehicle_local_position": LOCAL_POSITION,
        "distance_sensor": DISTANCE_SENSOR,
        "vehicle_gps_position": GPS,
    }
    for name in topics:
        w.format(name, layouts[name])
    rows: list[tuple[int, int, dict]] = []  # (time µs, msg_id, values), merged in time order
    if "vehicle_attitude" in topics:
        mid = w.subscribe("vehicle_attitude")
        q = rpy_to_quaternion(log.attitude_rpy)
        for t, qi in zip(log.attitude_t, q, strict=True):
            v = dict(timestamp=_us(t) + 150, timestamp_sample=_us(t), q=tuple(qi))
            rows.append((_us(t) + 150, mid, v | {"delta_q_reset": (0, 0, 0, 0)}))
            rows[-1][2]["quat_reset_counter"] = 0
    if "vehicle_angular_velocity" in topics:
        mid = w.subscribe("vehicle_angular_velocity")
        for t, r in zip(log.attitude_t, log.attitude_rates, strict=True):
            rows.append(
                (
                    _us(t) + 100,
                    mid,
                    dict(timestamp=_us(t) + 100, timestamp_sample=_us(t), xyz=tuple(r)),
                )
            )
    if "vehicle_local_position" in topics:
        mid = w.subscribe("vehicle_local_position")
        for t, p, vel in zip(log.position_t, log.position_ned, log.velocity_ned, strict=True):
            v = dict(timestamp=_us(t) + 200, timestamp_sample=_us(t))
            v |= dict(zip(("x", "y", "z"), p, strict=True)) | dict(
                zip(("vx", "vy", "vz"), vel, strict=True)
            )
            v |= dict(xy_valid=True, z_valid=True, v_xy_valid=True, v_z_valid=True)
            rows.append((_us(t) + 200, mid, v))
    if "distance_sensor" in topics:
        fwd, down = w.subscribe("distance_sensor", 0), w.subscribe("distance_sensor", 1)
        lo, hi = log.distance_min_m, log.distance_max_m
        for t, d in zip(log.distance_t, log.distance_m, strict=True):
            base = dict(
                timestamp=_us(t),
                device_id=1,
                min_distance=lo,
                max_distance=hi,
                variance=0.0,
                type=0,
            )
            rows.append(
                (_us(t), fwd, base | dict(current_distance=5.0, signal_quality=100, orientation=0))
            )
            good = lo <= d <= hi
            rows.append(
                (
                    _us(t),
                    down,
                    base
                    | dict(current_distance=d, signal_quality=100 if good else 0, orientation=25),
                )
            )
    if "vehicle_gps_position" in topics and log.position_t.size:
        mid = w.subscribe("vehicle_gps_position")
        for t in log.position_t[::5]:
            utc = _us(log.boot_unix_s + t)
            rows.append(
                (
                    _us(t),
                    mid,
                    dict(timestamp=_us(t), time_utc_usec=utc, lat=47.0, lon=8.0, fix_type=3),
                )
            )
    rows.sort(key=lambda r: (r[0], r[1]))
    for _, mid, v in rows:
        w.data(mid, v)
    return w.bytes()


def write_telemetry_ulog(path: str | Path, log: TelemetryLog, **kwargs: object) -> Path:
    """Write `telemetry_ulog_bytes(log, **kwargs)` to `path`; return the path."""
    path = Path(path)
    path.write_bytes(telemetry_ulog_bytes(log, **kwargs))  # type: ignore[arg-type]
    return path
