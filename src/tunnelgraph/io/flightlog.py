"""Any common flight log: MAVLink ``.tlog``, ArduPilot DataFlash ``.bin`` or PX4 ULog ``.ulg``.

`read_flight_log` recognises the format from the file's first bytes, not from its name (a
DataFlash log downloaded as ``00000042.BIN`` or renamed ``.log`` is still read), and returns the
same `TelemetryLog` whichever reader ran:

* ULog: the magic ``55 4C 6F 67 01 12 35`` ("ULog" 0x01 0x12 0x35) -> `io.ulog.read_ulog`;
* DataFlash: the message head ``A3 95`` followed by the FMT type ``80`` (every DataFlash log
  opens with its format definitions) -> `io.dataflash.read_dataflash`;
* tlog: an 8-byte big-endian timestamp followed by a MAVLink v2 (``FD``) or v1 (``FE``) marker
  -> `io.tlog.read_tlog`.

A ``.tlog`` has no file header, so a file named ``*.tlog`` whose first bytes match none of these
(a recording that starts in the middle of a record) is still handed to the tlog reader, which
resynchronises on the next record. Anything else raises a `TelemetryError` naming the file, the
bytes found and the formats expected.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from tunnelgraph.errors import TelemetryError
from tunnelgraph.io.tlog import TelemetryLog
from tunnelgraph.io.ulog import ULOG_MAGIC  # pyulog itself is imported only to read
from tunnelgraph.records import Gap

logger = logging.getLogger(__name__)

__all__ = ["FlightLogFormat", "FlightLogReadResult", "detect_format", "read_flight_log"]

FlightLogFormat = Literal["tlog", "dataflash", "ulog"]

_DATAFLASH_HEAD = b"\xa3\x95\x80"
_MAVLINK_MARKERS = (0xFD, 0xFE)
_TLOG_TS_LEN = 8


@dataclass(frozen=True, eq=False)
class FlightLogReadResult:
    """What `read_flight_log` found, whatever the format.

    Attributes:
        log: The telemetry (boot clock s, local NED m, body FRD, radians).
        format: ``"tlog"``, ``"dataflash"`` or ``"ulog"``.
        counts: Messages (tlog, DataFlash) or samples (ULog) per message/topic name.
        n_bad: Skipped or rejected records (see each reader's module doc).
        gaps: Holes in the streams read.
        truncated: True if the last record was cut short (tlog, DataFlash; False for ULog).
    """

    log: TelemetryLog
    format: FlightLogFormat
    counts: dict[str, int]
    n_bad: int
    gaps: tuple[Gap, ...]
    truncated: bool


def detect_format(path: str | Path) -> FlightLogFormat:
    """The flight-log format of `path` from its first bytes (module doc).

    Raises:
        TelemetryError: the file is missing or empty, or its content is none of the three.
    """
    path = Path(path)
    if not path.is_file():
        raise TelemetryError(f"flight log not found: {path}")
    with path.open("rb") as fh:
        head = fh.read(16)
    if not head:
        raise TelemetryError(f"{path}: empty flight log")
    if head.startswith(ULOG_MAGIC):
        return "ulog"
    if head.startswith(_DATAFLASH_HEAD):
        return "dataflash"
    if len(head) > _TLOG_TS_LEN and head[_TLOG_TS_LEN] in _MAVLINK_MARKERS:
        return "tlog"
    if path.suffix.lower() == ".tlog":
        # a .tlog has no file header: a recording that starts mid-record is still a tlog, and
        # read_tlog resynchronises past the leading bytes (or says it found no MAVLink)
        return "tlog"
    raise TelemetryError(
        f"{path}: not a flight log this reader knows (first bytes {head[:12].hex(' ')}); "
        "expected a MAVLink .tlog (8-byte timestamp then FD/FE), an ArduPilot DataFlash .bin "
        "(A3 95 80) or a PX4 ULog .ulg (55 4C 6F 67 01 12 35)"
    )


def read_flight_log(path: str | Path) -> FlightLogReadResult:
    """Read a ``.tlog``, DataFlash ``.bin`` or ULog ``.ulg`` file, recognised by content.

    Raises:
        TelemetryError: unknown content (see `detect_format`) or the format's reader fails.
    """
    path = Path(path)
    fmt = detect_format(path)
    logger.debug("%s: %s flight log", path, fmt)
    if fmt == "ulog":
        from .ulog import read_ulog

        u = read_ulog(path)
        return FlightLogReadResult(u.log, fmt, u.counts, u.n_bad, u.gaps, False)
    if fmt == "dataflash":
        from .dataflash import read_dataflash

        d = read_dataflash(path)
        return FlightLogReadResult(d.log, fmt, d.counts, d.n_bad, d.gaps, d.truncated)
    from .tlog import read_tlog

    t = read_tlog(path)
    return FlightLogReadResult(t.log, fmt, t.counts, t.n_bad, t.gaps, t.truncated)
