"""Standard exports of a solve: the merged cloud as LAS 1.4 and the poses as CSV with sigmas.

LAS (laspy): point data record format 6, version 1.4, coordinates in metres (scale 0.1 mm,
offset the cloud's minimum), GPS time = the survey clock (s), extra bytes `cycle` (uint16),
`section` (uint32, 1-based within its cycle) and `frame` (uint32). CloudCompare and PDAL read
the extra bytes as scalar fields.

CSV: one row per solved section, `frame, time, tx, ty, tz, qx, qy, qz, qw` (Q_1 <- P, the same
pose as poses.tum) and, where the method has marginals, the 1-sigma `sigma_rx, sigma_ry,
sigma_rz` (deg) and `sigma_x, sigma_y, sigma_z` (m) in GTSAM's tangent (right perturbation,
rotation first), empty otherwise.
"""

from __future__ import annotations

import io

import numpy as np
from numpy.typing import NDArray

from .results import rotation_to_quaternion

LAS_SCALE = 1e-4  # m
POSES_CSV_HEADER = (
    "frame,time,tx,ty,tz,qx,qy,qz,qw,sigma_rx_deg,sigma_ry_deg,sigma_rz_deg,sigma_x_m,sigma_y_m,"
    "sigma_z_m"
)


def las_bytes(
    points: NDArray[np.floating],
    cycle: NDArray[np.integer],
    section: NDArray[np.integer],
    frame: NDArray[np.integer],
    time: NDArray[np.float64],
) -> bytes:
    """A LAS 1.4 file (format 6 + extra bytes) of a merged cloud, as bytes."""
    import laspy

    pts = np.asarray(points, np.float64).reshape(-1, 3)
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = np.full(3, LAS_SCALE)
    header.offsets = np.floor(pts.min(axis=0)) if len(pts) else np.zeros(3)
    header.add_extra_dims(
        [
            laspy.ExtraBytesParams(name="cycle", type=np.uint16, description="survey cycle"),
            laspy.ExtraBytesParams(name="section", type=np.uint32, description="section"),
            laspy.ExtraBytesParams(name="frame", type=np.uint32, description="video frame"),
        ]
    )
    header.generating_software = "tunnelgraph"
    las = laspy.LasData(header)
    las.x, las.y, las.z = pts[:, 0], pts[:, 1], pts[:, 2]
    las.gps_time = np.asarray(time, np.float64)
    las.cycle = np.asarray(cycle, np.uint16)
    las.section = np.asarray(section, np.uint32)
    las.frame = np.asarray(frame, np.uint32)
    buf = io.BytesIO()
    las.write(buf)
    return buf.getvalue()


def poses_csv(
    frames: NDArray[np.integer],
    times: NDArray[np.float64],
    poses: NDArray[np.float64],
    covariances: NDArray[np.float64] | None = None,
) -> str:
    """The poses (Q_1 <- P) with their 1-sigma marginals as CSV text (see the module doc)."""
    lines = [POSES_CSV_HEADER]
    sig = None
    if covariances is not None:
        sig = np.sqrt(np.diagonal(covariances, axis1=1, axis2=2))
        sig[:, :3] = np.degrees(sig[:, :3])
    quats = rotation_to_quaternion(poses[:, :3, :3]) if len(poses) else np.zeros((0, 4))
    for k, (f, t, T) in enumerate(zip(frames, times, poses, strict=True)):
        row = [str(int(f)), f"{t:.6f}", *(f"{x:.6f}" for x in T[:3, 3])]
        row += [f"{x:.9f}" for x in quats[k]]
        row += [f"{x:.6g}" for x in sig[k]] if sig is not None else [""] * 6
        lines.append(",".join(row))
    return "\n".join(lines) + "\n"
