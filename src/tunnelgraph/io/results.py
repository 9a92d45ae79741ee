"""A solve's output folder (layout in docs/results.md).

    RESULT/
      config.resolved.yaml   the config the solve ran with
      solution.yaml          method, registration variant, per-joint corrections, timings
      poses.npz              frames (K,), poses (K, 4, 4) Q_1 <- P, cycle_poses (C, 4, 4),
                             graph only: covariances (K, 6, 6) marginals [rot rad, trans m],
                             right perturbation, and their 1-sigma `sigmas` (K, 6)
      poses.tum              the same poses as TUM text: time tx ty tz qx qy qz qw
      cloud.ply              merged cloud in Q_1 (binary PLY: x y z, cycle, section, frame, time)
      cloud.las              the same cloud as LAS 1.4 (format 6 + extra bytes; io/exports.py)
      poses.csv              the poses with their 1-sigma marginals (graph), io/exports.py
      landmarks.csv          marker corners in Q_1 (id, corner, x, y, z, 1-sigma per axis),
                             also in poses.npz (landmark_*), when the solution has them
      metrics.json           only with ground truth (schema: evaluate.METRICS_SCHEMA)
      pose_errors.csv        only with ground truth: per-section errors along the chainage

Every file is written atomically; a failed solve leaves earlier files as they were.
"""

from __future__ import annotations

import io
import json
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


PLY_FIELDS = (
    ("x", "<f4", "float"),
    ("y", "<f4", "float"),
    ("z", "<f4", "float"),
    ("cycle", "<u2", "ushort"),
    ("section", "<u4", "uint"),
    ("frame", "<u4", "uint"),
    ("time", "<f8", "double"),
)


def ply_bytes(
    points: NDArray[np.float32],
    cycle: NDArray[np.integer],
    section: NDArray[np.integer],
    frame: NDArray[np.integer],
    time: NDArray[np.float64],
) -> bytes:
    """Binary little-endian PLY of a point cloud with per-point cycle/section/frame/time."""
    n = points.shape[0]
    rec = np.empty(n, dtype=[(name, dt) for name, dt, _ in PLY_FIELDS])
    rec["x"], rec["y"], rec["z"] = points[:, 0], points[:, 1], points[:, 2]
    rec["cycle"], rec["section"], rec["frame"], rec["time"] = cycle, section, frame, time
    header = ["ply", "format binary_little_endian 1.0", "comment tunnelgraph merged cloud (m)"]
    header += [f"element vertex {n}"] + [f"property {t} {name}" for name, _, t in PLY_FIELDS]
    header += ["end_header"]
    return ("\n".join(header) + "\n").encode("ascii") + rec.tobytes()


def read_ply(path: str | Path) -> np.ndarray:
    """Read back a PLY written by `ply_bytes` (structured array)."""
    data = Path(path).read_bytes()
    end = data.find(b"end_header\n")
    if end < 0:
        raise SurveyFormatError(f"{path}: not a PLY file (no end_header)")
    head = data[:end].decode("ascii").splitlines()
    n = next(int(h.split()[2]) for h in head if h.startswith("element vertex"))
    dtype = [(name, dt) for name, dt, _ in PLY_FIELDS]
    return np.frombuffer(data[end + len(b"end_header\n") :], dtype=dtype, count=n)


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
) -> Path:
    """Write config, solution.yaml, poses (NPZ, TUM, CSV) and optionally the merged cloud
    (PLY, and LAS with `las`)."""
    from .exports import las_bytes, poses_csv

    out = Path(out)
    write_text_atomic(out / "config.resolved.yaml", config_yaml)
    arrays = {"frames": sol.frames, "poses": sol.poses, "cycle_poses": sol.cycle_poses}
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
    write_text_atomic(out / POSES_TUM, tum_text(times[sol.frames], sol.poses))
    write_text_atomic(
        out / POSES_CSV, poses_csv(sol.frames, times[sol.frames], sol.poses, sol.covariances)
    )
    cal = sol.calibration.to_dict() if sol.calibration is not None else {}
    doc = {"method": sol.method, **info, **cal, "joints": [_joint_dict(j) for j in sol.joints]}
    write_text_atomic(out / SOLUTION, yaml.safe_dump(doc, sort_keys=False))
    if cloud is None or not las:  # no stale cloud from an earlier run may stay beside these poses
        (out / CLOUD_LAS).unlink(missing_ok=True)
    if cloud is None:
        (out / CLOUD_PLY).unlink(missing_ok=True)
    if cloud is not None:
        pts, fr = cloud
        assert cycle_of_frame is not None and section_of_frame is not None
        write_bytes_atomic(
            out / CLOUD_PLY,
            ply_bytes(pts, cycle_of_frame[fr], section_of_frame[fr], fr, times[fr]),
        )
        if las:
            write_bytes_atomic(
                out / CLOUD_LAS,
                las_bytes(pts, cycle_of_frame[fr], section_of_frame[fr], fr, times[fr]),
            )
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
