"""A solve's output folder (layout in docs/results.md).

    RESULT/
      config.resolved.yaml   the config the solve ran with
      solution.yaml          method, registration variant, per-joint corrections, timings
      poses.npz              frames (K,), poses (K, 4, 4) Q_1 <- P, cycle_poses (C, 4, 4),
                             graph only: covariances (K, 6, 6) marginals [rot rad, trans m],
                             right perturbation, and their 1-sigma `sigmas` (K, 6); NaN for
                             the sections solve.graph.marginals left out (keyframes,
                             checkpoints), both absent with marginals none
      poses.tum              the same poses as TUM text: time tx ty tz qx qy qz qw
      cloud.ply              merged cloud in Q_1 (binary PLY: x y z, cycle, section, frame, time,
                             [intensity], [extra dimensions])
      cloud.las              the same cloud as LAS 1.4 (format 6 + WKT CRS + extra bytes;
                             io/exports.py)
      cloud.e57              the same cloud as E57 (xyz, timeStamp, [intensity]; io/exports.py)
      poses.csv              the poses with their 1-sigma marginals (graph; `nan` where no
                             marginal was computed, empty without any) [and extra columns],
                             io/exports.py
      landmarks.csv          marker corners in Q_1 (id, corner, x, y, z, 1-sigma per axis),
                             also in poses.npz (landmark_*), when the solution has them
      metrics.json           only with ground truth (schema: evaluate.METRICS_SCHEMA)
      pose_errors.csv        only with ground truth: per-section errors along the chainage

Every file is written atomically; a failed solve leaves earlier files as they were.
"""

from __future__ import annotations

import io
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from ..errors import SurveyFormatError, TunnelgraphError
from ..records import Calibration, Joint, LandmarkEstimate, Solution
from .atomic import npz_bytes, write_bytes_atomic, write_text_atomic

POSES_NPZ = "poses.npz"
POSES_TUM = "poses.tum"
CLOUD_PLY = "cloud.ply"
CLOUD_LAS = "cloud.las"
CLOUD_E57 = "cloud.e57"
POSES_CSV = "poses.csv"
METRICS = "metrics.json"
SOLUTION = "solution.yaml"
POSE_ERRORS = "pose_errors.csv"
LANDMARKS_CSV = "landmarks.csv"


def rotation_to_quaternion(R: NDArray[np.float64]) -> NDArray[np.float64]:
    """(K, 4) unit quaternions (x, y, z, w), w >= 0, of rotation matrices (K, 3, 3)."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(R).as_quat()
    return np.where(q[:, 3:4] < 0, -q, q)


def tum_text(times: NDArray[np.float64], poses: NDArray[np.float64]) -> str:
    """TUM trajectory text (one pose per line: time tx ty tz qx qy qz qw)."""
    q = rotation_to_quaternion(poses[:, :3, :3]) if len(poses) else np.zeros((0, 4))
    lines = ["# tunnelgraph poses: Q_1 <- measurement camera; time (s) tx ty tz (m) qx qy qz qw"]
    for t, T, qq in zip(times, poses, q, strict=True):
        vals = [f"{t:.6f}", *(f"{v:.9f}" for v in T[:3, 3]), *(f"{v:.12f}" for v in qq)]
        lines.append(" ".join(vals))
    return "\n".join(lines) + "\n"


def read_tum(path: str | Path) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(times (K,), poses (K, 4, 4)) from a TUM file; SurveyFormatError naming the line."""
    from scipy.spatial.transform import Rotation

    rows = []
    for n, line in enumerate(Path(path).read_text().splitlines(), start=1):
        if not line.strip() or line.startswith("#"):
            continue
        parts = line.split()
        try:
            vals = [float(v) for v in parts]
        except ValueError:
            raise SurveyFormatError(f"{path}: line {n}: not numbers") from None
        if len(vals) != 8 or not np.all(np.isfinite(vals)):
            raise SurveyFormatError(f"{path}: line {n}: expected 8 finite numbers")
        rows.append(vals)
    a = np.array(rows, float).reshape(-1, 8)
    T = np.repeat(np.eye(4)[None], a.shape[0], axis=0)
    if a.shape[0]:
        T[:, :3, :3] = Rotation.from_quat(a[:, 4:8]).as_matrix()
        T[:, :3, 3] = a[:, 1:4]
    return a[:, 0], T


# Binary PLY property types <-> numpy; Open3D's tensor reader (open3d.t.io) keeps only float,
# double, int and uchar properties, so the writer uses those.
PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}
PLY_FIELDS = (
    ("x", "<f4", "float"),
    ("y", "<f4", "float"),
    ("z", "<f4", "float"),
    ("cycle", "<i4", "int"),
    ("section", "<i4", "int"),
    ("frame", "<i4", "int"),
    ("time", "<f8", "double"),
)
_PLY_FLOAT = {4: "float", 8: "double"}


def ply_bytes(
    points: NDArray[np.floating],
    cycle: NDArray[np.integer],
    section: NDArray[np.integer],
    frame: NDArray[np.integer],
    time: NDArray[np.float64],
    intensity: NDArray[np.integer] | None = None,
    extra: Mapping[str, NDArray[np.floating]] | None = None,
) -> bytes:
    """Binary little-endian PLY of a point cloud (N points).

    Properties: x y z (m; float for float32 points, double otherwise, so projected
    coordinates keep their millimetres), cycle, section, frame (int), time (double, s, survey
    clock), then `intensity` (int, 0-65535) when given and the `extra` float dimensions (float
    or double, as given). Every type is one Open3D's tensor reader keeps (it drops
    (u)short/uint/char), as do plyfile and CloudCompare."""
    from .exports import check_cloud_fields

    n = points.shape[0]
    inten, dims = check_cloud_fields(n, intensity, extra)
    fields = list(PLY_FIELDS)
    if points.dtype != np.float32:
        fields[:3] = [(a, "<f8", "double") for a in "xyz"]
    if inten is not None:
        fields.append(("intensity", "<i4", "int"))
    fields += [(k, f"<f{v.dtype.itemsize}", _PLY_FLOAT[v.dtype.itemsize]) for k, v in dims.items()]
    rec = np.empty(n, dtype=[(name, dt) for name, dt, _ in fields])
    rec["x"], rec["y"], rec["z"] = points[:, 0], points[:, 1], points[:, 2]
    rec["cycle"], rec["section"], rec["frame"], rec["time"] = cycle, section, frame, time
    if inten is not None:
        rec["intensity"] = inten
    for k, v in dims.items():
        rec[k] = v
    header = ["ply", "format binary_little_endian 1.0"]
    header += ["comment tunnelgraph merged cloud: x y z (m), time (s, survey clock)"]
    header += [f"element vertex {n}"] + [f"property {t} {name}" for name, _, t in fields]
    header += ["end_header"]
    return ("\n".join(header) + "\n").encode("ascii") + rec.tobytes()


def read_ply(path: str | Path) -> np.ndarray:
    """The vertices of a binary little-endian PLY whose first element is `vertex` with scalar
    properties (what `ply_bytes` writes, and the ushort/uint files of earlier versions), as a
    structured array named by the properties; SurveyFormatError otherwise."""
    data = Path(path).read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise SurveyFormatError(f"{path}: not a PLY file (no ply ... end_header)")
    head = data[:end].decode("ascii", "replace").splitlines()[1:]
    fmt, n, dtype = None, None, []
    for line in head:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format":
            fmt = words[1:]
        elif words[0] == "element":
            if n is not None:
                break  # only the first element (the vertices) is read
            if words[1:2] != ["vertex"] or len(words) != 3 or not words[2].isdigit():
                raise SurveyFormatError(f"{path}: expected 'element vertex N' first, got {line!r}")
            n = int(words[2])
        elif words[0] == "property" and n is not None:
            if len(words) != 3 or words[1] not in PLY_TYPES:
                raise SurveyFormatError(f"{path}: unsupported property {line!r}")
            dtype.append((words[2], "<" + PLY_TYPES[words[1]]))
    if fmt != ["binary_little_endian", "1.0"] or n is None:
        raise SurveyFormatError(f"{path}: expected binary_little_endian 1.0 with a vertex element")
    try:
        dt = np.dtype(dtype)
    except ValueError as exc:  # e.g. a property named twice
        raise SurveyFormatError(f"{path}: bad vertex properties ({exc})") from None
    body = data[end + len(b"end_header\n") :]
    if len(body) < n * dt.itemsize:
        raise SurveyFormatError(f"{path}: truncated ({n} vertices announced)")
    return np.frombuffer(body, dtype=dt, count=n)


def _joint_dict(j: Joint) -> dict[str, Any]:
    def vec(v: NDArray[np.float64]) -> list[float | None]:
        return [float(x) if np.isfinite(x) else None for x in v]

    return {
        "cycle": j.cycle,
        "frames": [int(f) for f in j.frames],
        "adjusted": j.adjusted,
        "rotation_deg": float(j.rotation_deg),
        "axis": vec(j.axis),
        "translation_fix_m": vec(j.translation_fix_m),
        "d_end": vec(j.d_end),
        "d_begin": vec(j.d_begin),
        "note": j.note,
    }


def _joint_from_dict(d: dict[str, Any]) -> Joint:
    def vec(v: Any) -> NDArray[np.float64]:
        return np.array([np.nan if x is None else float(x) for x in v], dtype=float)

    return Joint(
        int(d["cycle"]),
        (int(d["frames"][0]), int(d["frames"][1])),
        vec(d["d_end"]),
        vec(d["d_begin"]),
        float(d["rotation_deg"]),
        vec(d["axis"]),
        vec(d["translation_fix_m"]),
        bool(d["adjusted"]),
        str(d.get("note", "")),
    )


def landmark_arrays(lm: LandmarkEstimate) -> dict[str, np.ndarray]:
    """poses.npz's arrays of a solution's marker corners: landmark_ids (M,), landmark_corners
    (M, 4, 3) Q_1 m, landmark_source (a string), landmark_covariances (M, 4, 3, 3) m^2."""
    out: dict[str, np.ndarray] = {
        "landmark_ids": lm.ids,
        "landmark_corners": lm.corners,
        "landmark_source": np.array(lm.source),
    }
    if lm.covariances is not None:
        out["landmark_covariances"] = lm.covariances
    return out


def landmarks_csv(lm: LandmarkEstimate) -> str:
    """landmarks.csv: one row per marker corner in Q_1 (m) with its 1-sigma per axis (m;
    empty without marginals); id and corner (0-3, ArUco order) as in a control-point file
    (deliver/control.py)."""
    lines = [
        f"# tunnelgraph marker corners in Q_1 ({lm.source}); m",
        "id,corner,x,y,z,sigma_x_m,sigma_y_m,sigma_z_m",
    ]
    for m, mid in enumerate(lm.ids):
        for c in range(4):
            p = lm.corners[m, c]
            if not np.all(np.isfinite(p)):
                continue
            sig = ["", "", ""]
            if lm.covariances is not None:
                sig = [f"{v:.6f}" for v in np.sqrt(np.diag(lm.covariances[m, c]))]
            lines.append(",".join([str(int(mid)), str(c), *(f"{v:.6f}" for v in p), *sig]))
    return "\n".join(lines) + "\n"


def _landmarks_from(z: Any, path: Path) -> LandmarkEstimate | None:
    """The marker corners of a poses.npz, None when it has none."""
    if "landmark_ids" not in z.files:
        return None
    try:
        cov = z["landmark_covariances"] if "landmark_covariances" in z.files else None
        src = str(z["landmark_source"].reshape(-1)[0]) if "landmark_source" in z.files else "graph"
        return LandmarkEstimate(z["landmark_ids"], z["landmark_corners"], cov, src)
    except (KeyError, TunnelgraphError) as exc:
        raise SurveyFormatError(f"{path}: landmarks: malformed ({exc})") from None


def write_solution(
    out: str | Path,
    sol: Solution,
    times: NDArray[np.float64],
    config_yaml: str,
    info: dict[str, Any],
    cloud: tuple[NDArray[np.float32], NDArray[np.int64]] | None = None,
    cycle_of_frame: NDArray[np.integer] | None = None,
    section_of_frame: NDArray[np.integer] | None = None,
    las: bool = False,
    *,
    e57: bool = False,
    crs: str | None = None,
    local_crs_name: str | None = None,
    intensity: NDArray[np.integer] | None = None,
    extra: Mapping[str, NDArray[np.floating]] | None = None,
    pose_extra: Mapping[str, NDArray[np.floating]] | None = None,
    eTq: NDArray[np.float64] | None = None,
) -> Path:
    """Write config, solution.yaml, poses (NPZ, TUM, CSV) and optionally the merged cloud
    (PLY, and LAS with `las`, E57 with `e57`).

    cloud: (points (N, 3) m in Q_1, frame per point (N,)); `crs` / `local_crs_name`: the
    cloud's coordinate system for LAS and E57 (`exports.crs_wkt`: an EPSG code, or by default
    the local engineering CRS named Q_1); `intensity` (N,) uint16 per point (LAS 0, PLY and E57
    without the field when None); `extra` float dimensions (N,) of the cloud (PLY and LAS);
    `pose_extra` columns (K,) appended to poses.csv. `eTq` (4, 4): the exports' frame E <- Q_1
    (rigid, or a similarity from control points): poses.tum, poses.csv and the cloud files are
    written in E, poses.npz stays in Q_1 and records `eTq`. Arguments are checked before any
    file is written; a cloud file not written this time is removed (it would be stale)."""
    from .exports import Q1_CRS_NAME, check_cloud_fields, crs_wkt, las_bytes, poses_csv, write_e57

    out = Path(out)
    name = local_crs_name or Q1_CRS_NAME
    if cloud is not None:  # refuse bad arguments before anything is written
        if cycle_of_frame is None or section_of_frame is None:
            raise TypeError("write_solution: a cloud needs cycle_of_frame and section_of_frame")
        check_cloud_fields(cloud[0].shape[0], intensity, extra)
        if las or e57:
            crs_wkt(crs, name)
    out_poses = sol.poses if eTq is None else poses_in(eTq, sol.poses)
    csv = poses_csv(sol.frames, times[sol.frames], out_poses, sol.covariances, pose_extra)
    write_text_atomic(out / "config.resolved.yaml", config_yaml)
    arrays = {"frames": sol.frames, "poses": sol.poses, "cycle_poses": sol.cycle_poses}
    if eTq is not None:
        arrays["eTq"] = np.asarray(eTq, np.float64)
    if sol.covariances is not None:
        arrays["covariances"] = sol.covariances
        arrays["sigmas"] = np.sqrt(np.diagonal(sol.covariances, axis1=1, axis2=2))
    if sol.landmarks is not None:
        arrays |= landmark_arrays(sol.landmarks)
    write_bytes_atomic(out / POSES_NPZ, npz_bytes(arrays))
    if sol.landmarks is not None:
        write_text_atomic(out / LANDMARKS_CSV, landmarks_csv(sol.landmarks))
    else:  # no stale markers beside these poses
        (out / LANDMARKS_CSV).unlink(missing_ok=True)
    write_text_atomic(out / POSES_TUM, tum_text(times[sol.frames], out_poses))
    write_text_atomic(out / POSES_CSV, csv)
    cal = sol.calibration.to_dict() if sol.calibration is not None else {}
    doc = {"method": sol.method, **info, **cal, "joints": [_joint_dict(j) for j in sol.joints]}
    write_text_atomic(out / SOLUTION, yaml.safe_dump(doc, sort_keys=False))
    # no stale cloud from an earlier run may stay beside these poses
    for fname, wanted in ((CLOUD_PLY, True), (CLOUD_LAS, las), (CLOUD_E57, e57)):
        if cloud is None or not wanted:
            (out / fname).unlink(missing_ok=True)
    if cloud is not None:
        q_pts, fr = cloud
        pts: NDArray[np.floating] = q_pts
        if eTq is not None:  # in E; float64 keeps millimetres in projected coordinates
            pts = np.asarray(q_pts, np.float64) @ eTq[:3, :3].T + eTq[:3, 3]
            if len(pts) and np.abs(pts).max() < 1e4:  # float32: spacing < 1 mm below 8 km
                pts = pts.astype(np.float32)
        assert cycle_of_frame is not None and section_of_frame is not None
        cyc, sec, t = cycle_of_frame[fr], section_of_frame[fr], times[fr]
        write_bytes_atomic(out / CLOUD_PLY, ply_bytes(pts, cyc, sec, fr, t, intensity, extra))
        if las:
            data = las_bytes(
                pts, cyc, sec, fr, t, intensity=intensity, extra=extra, crs=crs, local_name=name
            )
            write_bytes_atomic(out / CLOUD_LAS, data)
        if e57:
            write_e57(out / CLOUD_E57, pts, t, intensity, crs=crs, local_name=name)
    return out


def poses_in(eTq: NDArray[np.float64], qTp: NDArray[np.float64]) -> NDArray[np.float64]:
    """Poses (K, 4, 4) Q_1 <- P as E <- P for a rigid or similarity `eTq`: the rotation stays
    a rotation (the scale moves only the positions)."""
    s = float(np.cbrt(np.linalg.det(eTq[:3, :3])))
    R = eTq[:3, :3] / s
    out = np.array(qTp, np.float64, copy=True)
    out[:, :3, :3] = R @ qTp[:, :3, :3]
    out[:, :3, 3] = qTp[:, :3, 3] @ eTq[:3, :3].T + eTq[:3, 3]
    return out


def load_solution(folder: str | Path) -> Solution:
    """The poses of a result folder (poses.npz + solution.yaml)."""
    folder = Path(folder)
    path = folder / POSES_NPZ
    try:
        with np.load(path, allow_pickle=False) as z:
            frames, poses, cyc = z["frames"], z["poses"], z["cycle_poses"]
            covs = z["covariances"] if "covariances" in z.files else None
            landmarks = _landmarks_from(z, path)
    except SurveyFormatError:
        raise
    except FileNotFoundError:
        raise SurveyFormatError(f"{path}: no solution here (run `tunnelgraph solve`)") from None
    except KeyError as exc:
        raise SurveyFormatError(f"{path}: {exc.args[0]}: missing array") from None
    except Exception as exc:
        raise SurveyFormatError(f"{path}: not a readable NPZ archive ({exc})") from None
    if poses.shape != (frames.shape[0], 4, 4) or not np.all(np.isfinite(poses)):
        raise SurveyFormatError(f"{path}: poses: expected finite (K, 4, 4) for K frames")
    try:
        doc = yaml.safe_load((folder / SOLUTION).read_text())
        method = str(doc["method"])
    except FileNotFoundError:
        raise SurveyFormatError(f"{folder / SOLUTION}: missing") from None
    except (yaml.YAMLError, KeyError, TypeError):
        raise SurveyFormatError(f"{folder / SOLUTION}: method: missing or malformed") from None
    try:
        joints = tuple(_joint_from_dict(j) for j in doc.get("joints", []))
    except (KeyError, TypeError, ValueError, IndexError):
        raise SurveyFormatError(f"{folder / SOLUTION}: joints: malformed entry") from None
    try:
        cal = Calibration.from_dict(doc)
    except (TunnelgraphError, TypeError, ValueError, AttributeError) as exc:
        raise SurveyFormatError(f"{folder / SOLUTION}: calibration: malformed ({exc})") from None
    return Solution(
        method, frames.astype(np.int64), poses, cyc, joints, dict(doc), covs, cal, landmarks
    )


def pose_errors_csv(pe: dict[str, NDArray[Any]]) -> str:
    cols = list(pe)
    buf = io.StringIO()
    buf.write(",".join(cols) + "\n")
    for row in zip(*(pe[c] for c in cols), strict=True):
        buf.write(",".join(str(int(v)) if i == 0 else f"{v:.6f}" for i, v in enumerate(row)))
        buf.write("\n")
    return buf.getvalue()


def _json_clean(x: Any) -> Any:
    """NaN/inf -> None, numpy scalars -> Python, recursively (JSON has no NaN)."""
    if isinstance(x, dict):
        return {k: _json_clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_json_clean(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def write_metrics(out: str | Path, metrics: dict[str, Any], pe: dict[str, NDArray[Any]]) -> None:
    """metrics.json (NaN written as null) and pose_errors.csv."""
    out = Path(out)
    text = json.dumps(_json_clean(metrics), indent=2, allow_nan=False) + "\n"
    write_text_atomic(out / METRICS, text)
    write_text_atomic(out / POSE_ERRORS, pose_errors_csv(pe))
