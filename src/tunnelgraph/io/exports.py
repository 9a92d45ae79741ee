"""Standard exports of a solve: the merged cloud as LAS 1.4 and E57, the poses as CSV with sigmas.

Coordinate system. Every cloud export names its coordinate reference system (CRS) as OGC WKT 1
(OGC 01-009, the dialect the LAS 1.4 specification refers to; `crs_wkt`): by default a local
engineering CRS (WKT1 `LOCAL_CS`, WKT2 `ENGCRS`): right-handed Cartesian, metres, axes x, y, z
exactly as the points are given (the solve's Q_1: the registration camera at section 1 of cycle
1, OpenCV axes x right, y down, z forward), or a projected CRS from an EPSG code ("EPSG:25832",
or projected + vertical "EPSG:25832+7837") when the points have been put into it.

Time. The per-point time is the survey clock: seconds on the measurement camera's frame clock
(frames.npz `time`, the clock of poses.tum), one value per cross-section, not an absolute time.
Neither LAS nor E57 has a flag for an arbitrary clock: LAS's global-encoding bit 0 chooses
between GPS week time (seconds of the GPS week) and adjusted standard GPS time; we leave it
clear, so the file does not claim adjusted standard GPS time, and a reader that takes the values
for GPS week seconds is wrong about their origin (they are seconds from the survey clock's zero).
E57's `timeStamp` is defined relative to the scan's `acquisitionStart`, which we do not write
(no absolute date is known), so it is the same survey clock.

LAS (laspy): version 1.4, point data record format 6; coordinates in metres (scale 0.1 mm,
offset the cloud's floored minimum); the CRS as an OGC WKT VLR (record 2112) with the
global-encoding WKT bit set (formats 6-10 must use WKT); `gps_time` = the survey clock (s);
`return_number` = `number_of_returns` = 1 (one laser-line centre per ray, a single return);
`intensity` (uint16, 0 where unknown); extra bytes `cycle` (uint16), `section` (uint32, 1-based
within its cycle), `frame` (uint32) and then any float extra dimensions (float32/float64, e.g.
`chainage_m`, `offset_m`, `height_m`). CloudCompare and PDAL read extra bytes as scalar fields.

E57 (libE57Format, through pye57's bindings): one scan (Data3D) with identity pose and
`cartesianX/Y/Z` (double, m), `cartesianInvalidState` (0: every point valid), `timeStamp`
(double, s, the survey clock) and, when given, `intensity` (integer 0-65535, with
`intensityLimits` 0-65535); the CRS WKT in the root's `coordinateMetadata`. E57 has no
standard field for cycle, section or frame and we do not borrow one (its `rowIndex` and
`columnIndex` describe a scanner's grid, which a merged cloud is not): a point's frame is
recoverable from its `timeStamp` (one time per frame, the `time` column of poses.csv); cycle
and section are in cloud.ply and cloud.las. The file's GUIDs are derived from its content, so
the same cloud gives the same bytes.

CSV: one row per solved section, `frame, time, tx, ty, tz, qx, qy, qz, qw` (the pose of the
measurement camera P in the poses' frame: Q_1 <- P in poses.csv, the same pose as poses.tum)
and, where the method has marginals, the 1-sigma `sigma_rx, sigma_ry, sigma_rz` (deg) and
`sigma_x, sigma_y, sigma_z` (m) in GTSAM's tangent (right perturbation, rotation first), empty
otherwise; then any extra columns (e.g. `chainage_m`). The sigmas are in P's own tangent, so
they stay valid when the poses are moved to another frame by a fixed transform on the left.
"""

from __future__ import annotations

import hashlib
import io
import os
import re
import uuid
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from ..errors import TunnelgraphError
from .atomic import atomic_file
from .results import rotation_to_quaternion

LAS_SCALE = 1e-4  # m
POSES_CSV_HEADER = (
    "frame,time,tx,ty,tz,qx,qy,qz,qw,sigma_rx_deg,sigma_ry_deg,sigma_rz_deg,sigma_x_m,sigma_y_m,"
    "sigma_z_m"
)
Q1_CRS_NAME = "tunnelgraph Q1 (registration camera, cycle 1 section 1; x right, y down, z fwd)"
E57_SCAN_NAME = "tunnelgraph merged cloud"
# names an extra dimension may not take: the LAS format 6 dimensions and our own extra bytes
_RESERVED = {
    "x",
    "y",
    "z",
    "intensity",
    "return_number",
    "number_of_returns",
    "synthetic",
    "key_point",
    "withheld",
    "overlap",
    "scanner_channel",
    "scan_direction_flag",
    "edge_of_flight_line",
    "classification",
    "user_data",
    "scan_angle",
    "point_source_id",
    "gps_time",
    "time",
    "cycle",
    "section",
    "frame",
}
_EXTRA_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]{0,31}")


def crs_wkt(crs: str | None = None, local_name: str = Q1_CRS_NAME) -> str:
    """The OGC WKT 1 (01-009) of a cloud's coordinate system.

    `crs` None: a local engineering CRS named `local_name` (right-handed Cartesian, metres,
    axes x, y, z as the points are given; WKT1 LOCAL_CS). Otherwise an EPSG code of a projected
    CRS in metres, "EPSG:<code>" or "EPSG:<projected>+<vertical>"; TunnelgraphError naming
    `crs` when it is not such a code, unknown to PROJ, not projected or not in metres."""
    import pyproj

    if crs is None:
        q = local_name.replace('"', "'")
        wkt2 = (
            f'ENGCRS["{q}",EDATUM["{q}"],CS[Cartesian,3],'
            + ",".join(
                f'AXIS["{a}",unspecified,ORDER[{k}],LENGTHUNIT["metre",1]]'
                for k, a in enumerate("xyz", start=1)
            )
            + "]"
        )
        return str(pyproj.CRS.from_wkt(wkt2).to_wkt("WKT1_GDAL"))
    if not re.fullmatch(r"EPSG:\d+(\+\d+)?", crs.strip(), flags=re.IGNORECASE):
        raise TunnelgraphError(
            f"crs {crs!r}: expected an EPSG code like 'EPSG:25832' or 'EPSG:25832+7837'"
        )
    try:
        c = pyproj.CRS.from_user_input(crs.strip().upper())
    except pyproj.exceptions.CRSError:
        raise TunnelgraphError(f"crs {crs!r}: unknown to PROJ (no such EPSG code)") from None
    horizontal = c.sub_crs_list[0] if c.is_compound else c
    if not horizontal.is_projected:
        raise TunnelgraphError(
            f"crs {crs!r} ({c.name}): not a projected CRS; the cloud's x, y are metres"
        )
    units = {a.unit_name for a in c.axis_info}
    if units != {"metre"}:
        raise TunnelgraphError(
            f"crs {crs!r} ({c.name}): axes in {', '.join(sorted(units))}, the cloud is in metres"
        )
    return str(c.to_wkt("WKT1_GDAL"))


def check_cloud_fields(
    n: int,
    intensity: NDArray[np.integer] | None = None,
    extra: Mapping[str, NDArray[np.floating]] | None = None,
) -> tuple[NDArray[np.uint16] | None, dict[str, NDArray[np.floating]]]:
    """`intensity` as uint16 (N,) and the `extra` float dimensions (N,) each, checked against
    the cloud's N points; TunnelgraphError naming a wrong one. Extra names are identifiers of
    at most 32 characters that no standard or tunnelgraph dimension uses; float32 and float64
    arrays keep their type."""
    inten = None
    if intensity is not None:
        a = np.asarray(intensity)
        if a.shape != (n,) or not np.issubdtype(a.dtype, np.integer):
            raise TunnelgraphError(f"intensity: expected ({n},) integers, got {a.dtype} {a.shape}")
        if a.size and (a.min() < 0 or a.max() > 65535):
            raise TunnelgraphError("intensity: values outside 0..65535 (uint16)")
        inten = a.astype(np.uint16)
    out: dict[str, NDArray[np.floating]] = {}
    for name, values in (extra or {}).items():
        if not _EXTRA_NAME.fullmatch(name) or name.lower() in _RESERVED:
            raise TunnelgraphError(
                f"extra dimension {name!r}: expected an identifier of at most 32 characters "
                "that is not a standard or tunnelgraph field"
            )
        v = np.asarray(values)
        if v.shape != (n,) or v.dtype not in (np.float32, np.float64):
            raise TunnelgraphError(
                f"extra dimension {name!r}: expected ({n},) float32 or float64, "
                f"got {v.dtype} {v.shape}"
            )
        out[name] = v
    return inten, out


def las_bytes(
    points: NDArray[np.floating],
    cycle: NDArray[np.integer],
    section: NDArray[np.integer],
    frame: NDArray[np.integer],
    time: NDArray[np.float64],
    *,
    intensity: NDArray[np.integer] | None = None,
    extra: Mapping[str, NDArray[np.floating]] | None = None,
    crs: str | None = None,
    local_name: str = Q1_CRS_NAME,
) -> bytes:
    """A LAS 1.4 file (format 6 + extra bytes, see the module doc) of a merged cloud, as bytes.

    points (N, 3) m in the CRS `crs_wkt(crs, local_name)`; cycle, section, frame (N,); time (N,)
    s on the survey clock; intensity (N,) uint16 or None (0); extra: float dimensions (N,)."""
    import laspy
    from laspy.vlrs.known import WktCoordinateSystemVlr

    pts = np.asarray(points, np.float64).reshape(-1, 3)
    inten, dims = check_cloud_fields(pts.shape[0], intensity, extra)
    wkt = crs_wkt(crs, local_name)
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = np.full(3, LAS_SCALE)
    header.offsets = np.floor(pts.min(axis=0)) if len(pts) else np.zeros(3)
    header.add_extra_dims(
        [
            laspy.ExtraBytesParams(name="cycle", type=np.uint16, description="survey cycle"),
            laspy.ExtraBytesParams(name="section", type=np.uint32, description="section"),
            laspy.ExtraBytesParams(name="frame", type=np.uint32, description="video frame"),
        ]
        + [laspy.ExtraBytesParams(name=k, type=v.dtype, description=k) for k, v in dims.items()]
    )
    header.vlrs.append(WktCoordinateSystemVlr(wkt))
    header.global_encoding.wkt = True  # formats 6-10: the CRS is WKT
    header.global_encoding.gps_time_type = laspy.header.GpsTimeType.WEEK_TIME  # bit 0 clear
    header.system_identifier = "light-section triangulation"
    header.generating_software = "tunnelgraph"
    las = laspy.LasData(header)
    las.x, las.y, las.z = pts[:, 0], pts[:, 1], pts[:, 2]
    las.gps_time = np.asarray(time, np.float64)
    las.return_number = np.ones(len(pts), np.uint8)
    las.number_of_returns = np.ones(len(pts), np.uint8)
    if inten is not None:
        las.intensity = inten
    las.cycle = np.asarray(cycle, np.uint16)
    las.section = np.asarray(section, np.uint32)
    las.frame = np.asarray(frame, np.uint32)
    for k, v in dims.items():
        las[k] = v
    buf = io.BytesIO()
    las.write(buf)
    return buf.getvalue()


def write_e57(
    path: str | Path,
    points: NDArray[np.floating],
    time: NDArray[np.float64],
    intensity: NDArray[np.integer] | None = None,
    name: str = E57_SCAN_NAME,
    *,
    crs: str | None = None,
    local_name: str = Q1_CRS_NAME,
) -> Path:
    """Write a merged cloud as an E57 file with one scan (see the module doc), atomically.

    points (N, 3) m in the CRS `crs_wkt(crs, local_name)`, time (N,) s on the survey clock,
    intensity (N,) uint16 or None (no intensity field); `name` is the scan's name. libE57Format
    needs a file name, so the file is written beside `path` and renamed into place."""
    from pye57 import libe57 as e57

    pts = np.asarray(points, np.float64).reshape(-1, 3)
    n = pts.shape[0]
    t = np.asarray(time, np.float64)
    if t.shape != (n,):
        raise TunnelgraphError(f"time: expected ({n},), got {t.shape}")
    inten, _ = check_cloud_fields(n, intensity)
    wkt = crs_wkt(crs, local_name)
    cols: dict[str, NDArray[np.generic]] = {
        "cartesianX": np.ascontiguousarray(pts[:, 0]),
        "cartesianY": np.ascontiguousarray(pts[:, 1]),
        "cartesianZ": np.ascontiguousarray(pts[:, 2]),
        "timeStamp": np.ascontiguousarray(t),
        "cartesianInvalidState": np.zeros(n, np.int8),
    }
    if inten is not None:
        cols["intensity"] = inten
    # GUIDs from the content: the same cloud gives the same file, different clouds differ
    h = hashlib.sha256(name.encode() + wkt.encode())
    for a in cols.values():
        h.update(a.tobytes())
    file_guid = f"{{{uuid.UUID(bytes=h.digest()[:16], version=4)}}}"
    scan_guid = f"{{{uuid.UUID(bytes=h.digest()[16:], version=4)}}}"
    path = Path(path)
    with atomic_file(path) as tmp:
        os.unlink(tmp)  # libE57Format creates the file itself
        imf = e57.ImageFile(str(tmp), "w")
        try:
            imf.extensionsAdd("", e57.E57_V1_0_URI)
            root = imf.root()
            root.set("formatName", e57.StringNode(imf, "ASTM E57 3D Imaging Data File"))
            root.set("guid", e57.StringNode(imf, file_guid))
            root.set("versionMajor", e57.IntegerNode(imf, e57.E57_FORMAT_MAJOR))
            root.set("versionMinor", e57.IntegerNode(imf, e57.E57_FORMAT_MINOR))
            root.set("e57LibraryVersion", e57.StringNode(imf, e57.E57_LIBRARY_ID))
            root.set("coordinateMetadata", e57.StringNode(imf, wkt))
            root.set("data3D", e57.VectorNode(imf, True))
            root.set("images2D", e57.VectorNode(imf, True))
            scan = e57.StructureNode(imf)
            scan.set("guid", e57.StringNode(imf, scan_guid))
            scan.set("name", e57.StringNode(imf, name))
            scan.set(
                "description",
                e57.StringNode(imf, "tunnelgraph light-section cloud; timeStamp: survey clock (s)"),
            )
            # the pose of the scan in the file's frame: identity (the points are already there)
            pose = e57.StructureNode(imf)
            rot = e57.StructureNode(imf)
            for k, v in zip("wxyz", (1.0, 0.0, 0.0, 0.0), strict=True):
                rot.set(k, e57.FloatNode(imf, v))
            trans = e57.StructureNode(imf)
            for k in "xyz":
                trans.set(k, e57.FloatNode(imf, 0.0))
            pose.set("rotation", rot)
            pose.set("translation", trans)
            scan.set("pose", pose)
            if n:
                bounds = e57.StructureNode(imf)
                for k, lo, hi in zip("xyz", pts.min(axis=0), pts.max(axis=0), strict=True):
                    bounds.set(f"{k}Minimum", e57.FloatNode(imf, float(lo)))
                    bounds.set(f"{k}Maximum", e57.FloatNode(imf, float(hi)))
                scan.set("cartesianBounds", bounds)
            proto = e57.StructureNode(imf)
            for k in ("cartesianX", "cartesianY", "cartesianZ", "timeStamp"):
                proto.set(k, e57.FloatNode(imf, 0.0, e57.E57_DOUBLE))
            # every point valid (0); readers such as pye57's read_scan expect the field
            proto.set("cartesianInvalidState", e57.IntegerNode(imf, 0, 0, 2))
            if inten is not None:
                limits = e57.StructureNode(imf)
                limits.set("intensityMinimum", e57.IntegerNode(imf, 0))
                limits.set("intensityMaximum", e57.IntegerNode(imf, 65535))
                scan.set("intensityLimits", limits)
                proto.set("intensity", e57.IntegerNode(imf, 0, 0, 65535))
            points_node = e57.CompressedVectorNode(imf, proto, e57.VectorNode(imf, True))
            scan.set("points", points_node)
            root["data3D"].append(scan)
            buffers = e57.VectorSourceDestBuffer()
            for k, a in cols.items():
                buffers.append(e57.SourceDestBuffer(imf, k, a, max(n, 1), True, True))
            writer = points_node.writer(buffers)
            if n:
                writer.write(n)
            writer.close()
        except BaseException:
            imf.cancel()  # abandons the file (atomic_file removes it) without a second error
            raise
        imf.close()
    return path


def poses_csv(
    frames: NDArray[np.integer],
    times: NDArray[np.float64],
    poses: NDArray[np.float64],
    covariances: NDArray[np.float64] | None = None,
    extra: Mapping[str, NDArray[np.floating]] | None = None,
) -> str:
    """The poses with their 1-sigma marginals as CSV text (see the module doc).

    poses (K, 4, 4) of P in any frame (Q_1 <- P for poses.csv; an engineering frame works the
    same); times (K,) s on the survey clock; covariances (K, 6, 6) [rot rad, trans m] in P's
    tangent or None; extra: columns (K,) appended after the sigmas in the given order, e.g.
    `chainage_m`, written with 6 decimals, NaN as an empty field."""
    cols = dict(extra or {})
    names = set(POSES_CSV_HEADER.split(","))
    for name, v in cols.items():
        if not _EXTRA_NAME.fullmatch(name) or name in names:
            raise TunnelgraphError(f"poses.csv column {name!r}: expected a new identifier")
        if np.shape(v) != (len(frames),):
            raise TunnelgraphError(
                f"poses.csv column {name!r}: expected ({len(frames)},), got {np.shape(v)}"
            )
    lines = [",".join([POSES_CSV_HEADER, *cols])]
    sig = None
    if covariances is not None:
        sig = np.sqrt(np.diagonal(covariances, axis1=1, axis2=2))
        sig[:, :3] = np.degrees(sig[:, :3])
    quats = rotation_to_quaternion(poses[:, :3, :3]) if len(poses) else np.zeros((0, 4))
    for k, (f, t, T) in enumerate(zip(frames, times, poses, strict=True)):
        row = [str(int(f)), f"{t:.6f}", *(f"{x:.6f}" for x in T[:3, 3])]
        row += [f"{x:.9f}" for x in quats[k]]
        row += [f"{x:.6g}" for x in sig[k]] if sig is not None else [""] * 6
        row += [f"{float(v[k]):.6f}" if np.isfinite(v[k]) else "" for v in cols.values()]
        lines.append(",".join(row))
    return "\n".join(lines) + "\n"
