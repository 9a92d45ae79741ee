"""The survey format: the contract between the simulator, the front-end and every solver.

A survey is a folder (see `datasets/README.md` for the full specification):

    survey.yaml              manifest: version, units, frames, cameras, laser plane, landmarks,
                             cycles, file names
    frames.npz               per-frame arrays and ragged pixel lists (CSR offsets); optional
                             ck_frame / ck_id / ck_px: the measurement camera's detections of
                             the checkpoint markers' origins (`records.CheckpointDetections`)
    telemetry/*.{tlog,bin,ulg}  one flight log per UAV (optional)
    ground_truth/truth.npz   simulator truth; never read by a solver
    ground_truth/truth.yaml

`load_survey` validates everything a solver relies on and raises SurveyFormatError naming the
file and key on the first inconsistency. `write_survey` writes a whole folder atomically.
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from ..cameras import FisheyeCamera, PinholeCamera
from ..config import aruco_dictionary_size
from ..errors import SurveyFormatError
from ..geometry import rpy_to_matrix
from ..records import (
    TRUTH_ARRAYS,
    CheckpointDetections,
    CycleInfo,
    Frames,
    LaserPlane,
    MarkerDetections,
    Survey,
    Truth,
)
from .atomic import current_umask, npz_bytes, write_bytes_atomic
from .yamlfile import DuplicateKeyError, load_yaml, yaml_error_text

log = logging.getLogger(__name__)
FORMAT_VERSION = 1
MANIFEST = "survey.yaml"
FRAMES = "frames.npz"
TRUTH_NPZ = "ground_truth/truth.npz"
# the frames' per-frame pixels as the front-end extracted them from the survey's media (the
# frames.npz arrays; written by `stages.frontend_survey`, read by the relinearised passes)
MEDIA_FRAMES = "frontend/media_frames.npz"
# what the last front-end run on the survey's media found (written by
# `stages.frontend_survey`); its presence says the measurements came from the media
MEDIA_RECORD = "frontend/media.yaml"
TRUTH_YAML = "ground_truth/truth.yaml"
F64 = NDArray[np.float64]
F32 = NDArray[np.float32]
I32 = NDArray[np.int32]
I64 = NDArray[np.int64]
B = NDArray[np.bool_]


# --- manifest <-> objects -------------------------------------------------------------------


def _camera_dict(cam: FisheyeCamera | PinholeCamera) -> dict[str, Any]:
    base = {
        "width": cam.width,
        "height": cam.height,
        "fx": float(cam.fx),
        "fy": float(cam.fy),
        "cx": float(cam.cx),
        "cy": float(cam.cy),
    }
    if isinstance(cam, FisheyeCamera):
        return {
            "model": "opencv_fisheye",
            **base,
            "k": [float(x) for x in cam.k],
            "fov_deg": float(cam.fov_deg),
        }
    return {"model": "opencv_pinhole", **base, "dist": [float(x) for x in cam.dist]}


def _pose_list(T: F64) -> list[list[float]]:
    return [[float(x) for x in row] for row in np.asarray(T)]


def manifest_dict(s: Survey) -> dict[str, Any]:
    """The manifest mapping written to survey.yaml."""
    return {
        "format_version": FORMAT_VERSION,
        "name": s.name,
        "units": {"length": "m", "angle": "rad", "time": "s"},
        "frames_convention": {
            "camera": "OpenCV: x right, y down, z forward",
            "body": "MAVLink FRD: x forward, y right, z down",
            "pose": "aTb maps points from frame b to frame a",
        },
        "fps": float(s.fps),
        "cameras": {
            "measurement": _camera_dict(s.measurement_camera),
            "registration": _camera_dict(s.registration_camera),
        },
        "laser_plane": {
            "frame": "measurement camera",
            "normal": list(s.laser.normal),
            "offset": float(s.laser.offset),
        },
        "extrinsics": {"bTp": _pose_list(s.bTp), "bTq": _pose_list(s.bTq)},
        "landmarks": {"dictionary": s.landmark_dictionary, "marker_size": float(s.landmark_size)},
        "cycles": [
            {
                "index": c.index,
                "first_frame": c.first_frame,
                "last_frame": c.last_frame,
                "handoff_first": c.handoff_first,
                "handoff_last": c.handoff_last,
            }
            for c in s.cycles
        ],
        "files": {
            "frames": FRAMES,
            "telemetry": {
                k: os.path.relpath(v, s.root) if Path(v).is_absolute() else str(v)
                for k, v in s.telemetry.items()
            },
        },
        "telemetry_clock_offset_s": dict(s.telemetry_clock_offset_s),
    } | (
        {
            "media": {
                k: {
                    "frames": _rel(v, s.root),
                    **(
                        {"calibration": _rel(s.calibration_files[k], s.root)}
                        if k in s.calibration_files
                        else {}
                    ),
                }
                for k, v in s.media.items()
            }
        }
        if s.media
        else {}
    )


def _rel(p: Path, root: Path) -> str:
    return os.path.relpath(p, root) if Path(p).is_absolute() else str(p)


class _Reader:
    """Typed access to a nested manifest mapping with error messages naming file and key."""

    def __init__(self, source: str, data: Any) -> None:
        self.source = source
        self.data = data

    def fail(self, key: str, what: str) -> SurveyFormatError:
        return SurveyFormatError(f"{self.source}: {key}: {what}")

    def get(self, key: str, kind: Callable[[Any], Any] | type, *, optional: bool = False) -> Any:
        node: Any = self.data
        for part in key.split("."):
            if not isinstance(node, dict) or part not in node:
                if optional:
                    return None
                raise self.fail(key, "missing")
            node = node[part]
        if kind is float:
            if isinstance(node, bool) or not isinstance(node, int | float) or not np.isfinite(node):
                raise self.fail(key, f"expected a finite number, got {node!r}")
            return float(node)
        if kind is int:
            if isinstance(node, bool) or not isinstance(node, int):
                raise self.fail(key, f"expected an integer, got {node!r}")
            return node
        if kind is str:
            if not isinstance(node, str):
                raise self.fail(key, f"expected a string, got {node!r}")
            return node
        if kind is list or kind is dict:
            if not isinstance(node, kind):
                raise self.fail(key, f"expected a {kind.__name__}, got {type(node).__name__}")
            return node
        return kind(node)

    def vector(self, key: str, n: int) -> F64:
        v = self.get(key, list)
        try:
            arr = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            raise self.fail(key, f"expected {n} numbers") from None
        if arr.shape != (n,) or not np.all(np.isfinite(arr)):
            raise self.fail(key, f"expected {n} finite numbers, got {v!r}")
        return arr

    def pose(self, key: str) -> F64:
        """A 4x4 pose aTb: a 4x4 list, or ``{translation_m: [x, y, z], rpy_deg: [r, p, y]}``."""
        node = self.get(key, lambda x: x)
        if isinstance(node, dict):
            return self._pose_from_rpy(key, node)
        v = self.get(key, list)
        try:
            T = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            raise self.fail(key, "expected a 4x4 matrix") from None
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise self.fail(key, "expected a 4x4 matrix of finite numbers")
        R = T[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or abs(np.linalg.det(R) - 1) > 1e-6:
            raise self.fail(key, "rotation part is not a proper rotation matrix")
        if not np.allclose(T[3], [0, 0, 0, 1]):
            raise self.fail(key, "last row must be [0, 0, 0, 1]")
        return T

    def _pose_from_rpy(self, key: str, node: dict[str, Any]) -> F64:
        """bTc from the camera's origin in the body frame and its roll/pitch/yaw (degrees).

        R = Rz(yaw) Ry(pitch) Rx(roll) (`geometry.rpy_to_matrix`), the rotation taking camera
        axes (OpenCV: x right, y down, z forward) to body axes (FRD); see datasets/README.md."""
        extra = sorted(set(node) - {"translation_m", "rpy_deg"})
        if extra:
            raise self.fail(f"{key}.{extra[0]}", "unknown key (expected translation_m and rpy_deg)")
        t = self.vector(f"{key}.translation_m", 3)
        rpy = self.vector(f"{key}.rpy_deg", 3)
        if np.any(np.abs(rpy) > 360.0):
            raise self.fail(f"{key}.rpy_deg", f"angles must be within +-360 degrees, got {rpy}")
        r, p, y = np.deg2rad(rpy)
        T = np.eye(4)
        T[:3, :3] = rpy_to_matrix(r, p, y)
        T[:3, 3] = t
        return T


def _camera_from(r: _Reader, key: str, model: str) -> FisheyeCamera | PinholeCamera:
    got = r.get(f"{key}.model", str)
    if got != model:
        raise r.fail(f"{key}.model", f"expected '{model}', got '{got}'")
    w, h = r.get(f"{key}.width", int), r.get(f"{key}.height", int)
    for name, size in (("width", w), ("height", h)):
        if size <= 0:
            raise r.fail(f"{key}.{name}", "image size must be positive")
    fx, fy = r.get(f"{key}.fx", float), r.get(f"{key}.fy", float)
    for name, focal in (("fx", fx), ("fy", fy)):
        if focal <= 0:
            raise r.fail(f"{key}.{name}", "focal lengths must be positive")
    cx, cy = r.get(f"{key}.cx", float), r.get(f"{key}.cy", float)
    if model == "opencv_fisheye":
        k = tuple(r.vector(f"{key}.k", 4))
        fov = r.get(f"{key}.fov_deg", float)
        if not 0 < fov <= 360:
            raise r.fail(f"{key}.fov_deg", f"expected 0 < fov_deg <= 360, got {fov}")
        return FisheyeCamera(w, h, fx, fy, cx, cy, k, fov)  # type: ignore[arg-type]
    dist = tuple(r.vector(f"{key}.dist", 5))
    return PinholeCamera(w, h, fx, fy, cx, cy, dist)  # type: ignore[arg-type]


def _laser_from(r: _Reader, key: str) -> LaserPlane:
    n = r.vector(f"{key}.normal", 3)
    if abs(np.linalg.norm(n) - 1.0) > 1e-6:
        raise r.fail(f"{key}.normal", f"must be a unit vector (norm {np.linalg.norm(n):.6g})")
    return LaserPlane(tuple(float(x) for x in n), r.get(f"{key}.offset", float))  # type: ignore[arg-type]


# --- frames validation ----------------------------------------------------------------------

_FRAME_SPEC: dict[str, tuple[str, tuple[int | None, ...]]] = {
    # name: (dtype kind, shape with None = any length); F = number of frames checked later
    "time": ("f", (None,)),
    "cycle": ("i", (None,)),
    "section": ("i", (None,)),
    "handoff": ("b", (None,)),
    "laser_on": ("b", (None,)),
    "q_px": ("f", (None, 2)),
    "q_offsets": ("i", (None,)),
    "p_px": ("f", (None, 2)),
    "p_offsets": ("i", (None,)),
    "lm_frame": ("i", (None,)),
    "lm_id": ("i", (None,)),
    "lm_corners": ("f", (None, 4, 2)),
}


def _check_frames(
    src: str, arrays: dict[str, np.ndarray], cycles: tuple[CycleInfo, ...], manifest: str
) -> Frames:
    def fail(key: str, what: str) -> SurveyFormatError:
        return SurveyFormatError(f"{src}: {key}: {what}")

    for name, (kind, shape) in _FRAME_SPEC.items():
        if name not in arrays:
            raise fail(name, "missing array")
        a = arrays[name]
        if a.dtype.kind not in (kind, "u" if kind == "i" else kind):
            raise fail(name, f"expected dtype kind '{kind}', got {a.dtype}")
        if a.ndim != len(shape) or any(
            s is not None and s != d for s, d in zip(shape, a.shape, strict=True)
        ):
            want = "x".join("N" if s is None else str(s) for s in shape)
            raise fail(name, f"expected shape ({want}), got {a.shape}")
        if kind == "f" and not np.all(np.isfinite(a)):
            raise fail(name, "contains NaN or infinite values")
    n = arrays["time"].shape[0]
    if n == 0:
        raise fail("time", "survey has no frames")
    for name in ("cycle", "section", "handoff", "laser_on"):
        if arrays[name].shape[0] != n:
            raise fail(name, f"length {arrays[name].shape[0]} differs from time ({n} frames)")
    if np.any(np.diff(arrays["time"]) <= 0):
        raise fail("time", "time stamps must increase strictly")
    for px, off in (("q_px", "q_offsets"), ("p_px", "p_offsets")):
        o = arrays[off]
        if o.shape[0] != n + 1:
            raise fail(off, f"expected {n + 1} offsets (frames + 1), got {o.shape[0]}")
        if o[0] != 0 or o[-1] != arrays[px].shape[0] or np.any(np.diff(o) < 0):
            raise fail(off, f"offsets must start at 0, not decrease and end at len({px})")
    if "p_points" in arrays:
        pp = arrays["p_points"]
        if pp.shape != (arrays["p_px"].shape[0], 3) or not np.all(np.isfinite(pp)):
            raise fail("p_points", "expected finite (len(p_px), 3) cross-section points")
    k = arrays["lm_frame"].shape[0]
    if arrays["lm_id"].shape[0] != k or arrays["lm_corners"].shape[0] != k:
        raise fail("lm_id", "lm_frame, lm_id and lm_corners must have equal lengths")
    if k and (arrays["lm_frame"].min() < 0 or arrays["lm_frame"].max() >= n):
        raise fail("lm_frame", f"frame index out of range 0..{n - 1}")
    if k and arrays["lm_id"].min() < 0:
        raise fail("lm_id", "marker ids must be non-negative")
    cyc, sec = arrays["cycle"], arrays["section"]
    if cycles[-1].last_frame >= n:
        raise SurveyFormatError(
            f"{manifest}: cycles[{len(cycles) - 1}].last_frame: frame {cycles[-1].last_frame} "
            f"beyond the {n} frames of {src}"
        )
    expect_handoff = np.zeros(n, dtype=bool)
    for c in cycles:
        if c.handoff_first >= 0:
            expect_handoff[c.handoff_first : c.handoff_last + 1] = True
    wrong = np.flatnonzero(arrays["handoff"] != expect_handoff)
    if wrong.size:
        raise fail(
            "handoff",
            f"frame {wrong[0]}: flag disagrees with the manifest's hand-off "
            "ranges (cycles[i].handoff_first..handoff_last)",
        )
    for c in cycles:
        rng = slice(c.first_frame, c.last_frame + 1)
        if np.any(cyc[rng] != c.index) or np.any(arrays["handoff"][rng]):
            raise fail(
                "cycle",
                f"frames {c.first_frame}..{c.last_frame} must be non-hand-off "
                f"frames of cycle {c.index} as the manifest says",
            )
        if not np.array_equal(sec[rng], np.arange(1, c.last_frame - c.first_frame + 2)):
            raise fail("section", f"cycle {c.index}: sections must run 1..S over its frames")
    return Frames(
        time=arrays["time"].astype(np.float64),
        cycle=arrays["cycle"].astype(np.int32),
        section=arrays["section"].astype(np.int32),
        handoff=arrays["handoff"].astype(bool),
        laser_on=arrays["laser_on"].astype(bool),
        q_px=arrays["q_px"].astype(np.float32),
        q_offsets=arrays["q_offsets"].astype(np.int64),
        p_px=arrays["p_px"].astype(np.float32),
        p_offsets=arrays["p_offsets"].astype(np.int64),
        lm_frame=arrays["lm_frame"].astype(np.int32),
        lm_id=arrays["lm_id"].astype(np.int32),
        lm_corners=arrays["lm_corners"].astype(np.float32),
        p_points=arrays["p_points"].astype(np.float32) if "p_points" in arrays else None,
    )


def load_media_frames(survey: Survey) -> Frames:
    """SURVEY/frontend/media_frames.npz (`MEDIA_FRAMES`): the frames as the front-end extracted
    them from the survey's media, validated like frames.npz against the survey's cycles."""
    path = Path(survey.root) / MEDIA_FRAMES
    if not path.is_file():
        raise SurveyFormatError(f"{path}: file not found (run the front-end on the media again)")
    return _check_frames(
        str(path), _read_npz(path), survey.cycles, str(Path(survey.root) / MANIFEST)
    )


CHECKPOINT_ARRAYS = ("ck_frame", "ck_id", "ck_px")


def _detection_group(
    src: str,
    arrays: dict[str, np.ndarray],
    names: tuple[str, str, str],
    shape: tuple[int, ...],
    ids: str,
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """An optional group of frames.npz detections, frame (K,) int >= 0, id (K,) int >= 0 and
    points (K, *shape) finite, which go together: None when none is there, else the three
    arrays; a one-line error naming the array for a missing one, a wrong dtype kind, a wrong
    shape, a non-finite point or a negative index (`ids`: what the ids number)."""
    if not any(k in arrays for k in names):
        return None
    for name in names:
        if name not in arrays:
            together = ", ".join(names[:-1]) + f" and {names[-1]}"
            raise SurveyFormatError(f"{src}: {name}: missing array ({together} go together)")
    for name, kind in zip(names, ("iu", "iu", "f"), strict=True):
        if arrays[name].dtype.kind not in kind:
            raise SurveyFormatError(
                f"{src}: {name}: expected dtype kind '{kind[0]}', got {arrays[name].dtype}"
            )
    f, i, p = (arrays[k] for k in names)
    k = f.shape[0] if f.ndim == 1 else -1
    if k < 0 or i.shape != (k,) or p.shape != (k, *shape):
        want = ", ".join(str(x) for x in shape)
        raise SurveyFormatError(
            f"{src}: {names[0]}: expected {names[0]} (K,), {names[1]} (K,), {names[2]} (K, "
            f"{want}), got {f.shape}, {i.shape}, {p.shape}"
        )
    if not np.all(np.isfinite(p)):
        raise SurveyFormatError(f"{src}: {names[2]}: contains NaN or infinite values")
    if k and f.min() < 0:
        raise SurveyFormatError(f"{src}: {names[0]}: frame indices must be non-negative")
    if k and i.min() < 0:
        raise SurveyFormatError(f"{src}: {names[1]}: {ids} ids must be non-negative")
    return f, i, p


def _check_checkpoints(
    src: str, arrays: dict[str, np.ndarray], n: int
) -> CheckpointDetections | None:
    """The optional checkpoint-marker detections of frames.npz (`records.CheckpointDetections`):
    all or none of ck_frame (K,) int in 0..n-1, ck_id (K,) int >= 0, ck_px (K, 2) finite
    pixels; None when absent (surveys of the earlier format, surveys without markers).
    Detections of frames >= n (a survey cut from a longer one) are kept with a warning: no
    frame of this survey matches them, so the evaluation never uses them."""
    group = _detection_group(src, arrays, CHECKPOINT_ARRAYS, (2,), "checkpoint")
    if group is None:
        return None
    f, i, px = group
    beyond = int(np.count_nonzero(f >= n))
    if beyond:  # e.g. a survey cut from a longer one: kept, and never matched to a frame
        log.warning(
            "%s: %d checkpoint detection(s) refer to frames beyond the survey's %d; the "
            "evaluation ignores them",
            src,
            beyond,
            n,
        )
    return CheckpointDetections(f.astype(np.int32), i.astype(np.int32), px.astype(np.float64))


FISHEYE_MARKER_ARRAYS = ("fm_frame", "fm_id", "fm_corners")


def _check_fisheye_markers(
    src: str, arrays: dict[str, np.ndarray], n: int
) -> MarkerDetections | None:
    """The optional measurement-camera landmark detections of frames.npz
    (`records.MarkerDetections`): all or none of fm_frame (K,) int >= 0, fm_id (K,) int >= 0,
    fm_corners (K, 4, 2) finite pixels; None when absent. Detections of frames >= n (a survey
    cut from a longer one) are left out with a warning."""
    group = _detection_group(src, arrays, FISHEYE_MARKER_ARRAYS, (4, 2), "marker")
    if group is None:
        return None
    f, i, c = group
    keep = f < n
    if not keep.all():  # e.g. a survey cut from a longer one: those frames are not in it
        log.warning(
            "%s: %d fisheye marker detection(s) refer to frames beyond the survey's %d; left out",
            src,
            int(np.count_nonzero(~keep)),
            n,
        )
    return MarkerDetections(
        f[keep].astype(np.int32), i[keep].astype(np.int32), c[keep].astype(np.float64)
    )


def fisheye_marker_arrays(det: MarkerDetections) -> dict[str, np.ndarray]:
    """frames.npz arrays of the measurement camera's landmark detections."""
    return {
        "fm_frame": np.asarray(det.frame, np.int32),
        "fm_id": np.asarray(det.id, np.int32),
        "fm_corners": np.asarray(det.corners, np.float32),
    }


def checkpoint_arrays(det: CheckpointDetections) -> dict[str, np.ndarray]:
    """The detections' arrays in frames.npz: ck_frame int32, ck_id int32, ck_px float32 (like
    every pixel list)."""
    return {
        "ck_frame": det.frame.astype(np.int32),
        "ck_id": det.id.astype(np.int32),
        "ck_px": det.px.astype(np.float32),
    }


def read_yaml_file(path: Path, what: str = "file") -> Any:
    """A YAML file's content; a missing, unreadable or malformed file (repeated keys too) is a
    SurveyFormatError naming it and `what` it is."""
    try:
        return load_yaml(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SurveyFormatError(f"{path}: {what} not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SurveyFormatError(f"{path}: cannot read the {what} ({exc})") from None
    except DuplicateKeyError as exc:
        raise SurveyFormatError(f"{path}: {yaml_error_text(exc)}") from None
    except yaml.YAMLError as exc:
        raise SurveyFormatError(f"{path}: not valid YAML ({yaml_error_text(exc)})") from None


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise SurveyFormatError(f"{path}: file not found") from None
    except Exception as exc:  # zipfile/numpy raise many types on corrupt archives
        raise SurveyFormatError(f"{path}: not a readable NPZ archive ({exc})") from None
    for k, v in arrays.items():
        if not isinstance(v, np.ndarray):  # np.load hands back raw bytes for non-.npy members
            raise SurveyFormatError(f"{path}: {k}: member is not a NumPy .npy array")
    return arrays


def load_survey(root: str | Path) -> Survey:
    """Load and validate a survey folder; raises SurveyFormatError naming file and key."""
    root = Path(root)
    if not root.is_dir():
        raise SurveyFormatError(f"{root}: survey folder not found")
    mpath = root / MANIFEST
    data = read_yaml_file(mpath)
    if not isinstance(data, dict):
        raise SurveyFormatError(f"{mpath}: expected a mapping at the top level")
    r = _Reader(str(mpath), data)
    version = r.get("format_version", int)
    if version != FORMAT_VERSION:
        raise r.fail(
            "format_version", f"unsupported version {version} (this reads {FORMAT_VERSION})"
        )
    units = r.get("units", dict)
    if units != {"length": "m", "angle": "rad", "time": "s"}:
        raise r.fail("units", f"must be {{length: m, angle: rad, time: s}}, got {units}")
    fps = r.get("fps", float)
    if fps <= 0:
        raise r.fail("fps", "must be positive")
    meas = _camera_from(r, "cameras.measurement", "opencv_fisheye")
    reg = _camera_from(r, "cameras.registration", "opencv_pinhole")
    laser = _laser_from(r, "laser_plane")
    cycles_raw = r.get("cycles", list)
    if not cycles_raw:
        raise r.fail("cycles", "at least one cycle is needed")
    cycles: list[CycleInfo] = []
    for i, _ in enumerate(cycles_raw):
        key = f"cycles[{i}]"
        sub = _Reader(str(mpath), {key: cycles_raw[i]})
        c = CycleInfo(
            index=sub.get(f"{key}.index", int),
            first_frame=sub.get(f"{key}.first_frame", int),
            last_frame=sub.get(f"{key}.last_frame", int),
            handoff_first=sub.get(f"{key}.handoff_first", int),
            handoff_last=sub.get(f"{key}.handoff_last", int),
        )
        if c.index != i + 1:
            raise r.fail(f"{key}.index", f"cycles must be numbered 1, 2, ... (expected {i + 1})")
        if c.first_frame < 0:
            raise r.fail(f"{key}.first_frame", "must be >= 0")
        if c.last_frame < c.first_frame:
            raise r.fail(f"{key}.last_frame", "must satisfy 0 <= first_frame <= last_frame")
        prev_last = cycles[-1].last_frame if cycles else -1
        if c.first_frame <= prev_last:
            raise r.fail(f"{key}.first_frame", "cycles must not overlap and must be in order")
        if (c.handoff_first, c.handoff_last) != (-1, -1):
            if not prev_last < c.handoff_first <= c.handoff_last:
                raise r.fail(
                    f"{key}.handoff_first",
                    f"must satisfy {prev_last} (previous cycle's last frame) < "
                    "handoff_first <= handoff_last, or both -1 for no hand-off",
                )
            if c.handoff_last >= c.first_frame:
                raise r.fail(f"{key}.handoff_last", "must be before first_frame")
        cycles.append(c)
    dictionary = r.get("landmarks.dictionary", str)
    if aruco_dictionary_size(dictionary) is None:
        raise r.fail("landmarks.dictionary", f"unknown OpenCV ArUco dictionary '{dictionary}'")
    size = r.get("landmarks.marker_size", float)
    if size <= 0:
        raise r.fail("landmarks.marker_size", "must be positive")
    frames_name = r.get("files.frames", str)
    if not (root / frames_name).is_file():
        raise r.fail("files.frames", f"{root / frames_name}: file not found")
    frame_arrays = _read_npz(root / frames_name)
    frames = _check_frames(str(root / frames_name), frame_arrays, tuple(cycles), str(mpath))
    checkpoints = _check_checkpoints(str(root / frames_name), frame_arrays, frames.n)
    fisheye_markers = _check_fisheye_markers(str(root / frames_name), frame_arrays, frames.n)
    tele: dict[str, Path] = {}
    tele_raw = r.get("files.telemetry", dict, optional=True) or {}
    for name, rel in tele_raw.items():
        if name not in ("measurement", "registration"):
            raise r.fail(f"files.telemetry.{name}", "expected 'measurement' or 'registration'")
        p = root / str(rel)
        if not p.is_file():
            raise r.fail(f"files.telemetry.{name}", f"file {p} not found")
        tele[name] = p
    offsets_raw = r.get("telemetry_clock_offset_s", dict, optional=True) or {}
    offsets: dict[str, float | None] = {}
    for name, v in offsets_raw.items():
        if name not in ("measurement", "registration"):
            raise r.fail(
                f"telemetry_clock_offset_s.{name}", "expected 'measurement' or 'registration'"
            )
        offsets[name] = None if v is None else r.get(f"telemetry_clock_offset_s.{name}", float)
    media: dict[str, Path] = {}
    calib: dict[str, Path] = {}
    for name, entry in (r.get("media", dict, optional=True) or {}).items():
        key = f"media.{name}"
        if name not in ("measurement", "registration"):
            raise r.fail(key, "expected 'measurement' or 'registration'")
        p = root / str(r.get(f"{key}.frames", str))
        if not p.exists():
            raise r.fail(f"{key}.frames", f"{p} not found")
        media[name] = p
        if isinstance(entry, dict) and entry.get("calibration") is not None:
            from .media import read_calibration

            cal = root / str(r.get(f"{key}.calibration", str))
            if not cal.is_file():
                raise r.fail(f"{key}.calibration", f"file {cal} not found")
            calib[name] = cal
            cam = read_calibration(
                cal, "opencv_fisheye" if name == "measurement" else "opencv_pinhole"
            )
            if name == "measurement":
                meas = cam
            else:
                reg = cam
    if media and set(media) != {"measurement", "registration"}:
        raise r.fail("media", "needs both cameras, measurement and registration")
    assert isinstance(reg, PinholeCamera)  # model "opencv_pinhole" always gives one
    return Survey(
        root=root,
        name=str(data.get("name", root.name)),
        fps=fps,
        measurement_camera=meas,  # type: ignore[arg-type]
        registration_camera=reg,
        laser=laser,  # type: ignore[arg-type]
        bTp=r.pose("extrinsics.bTp"),
        bTq=r.pose("extrinsics.bTq"),
        landmark_dictionary=dictionary,
        landmark_size=size,
        cycles=tuple(cycles),
        frames=frames,
        telemetry=tele,
        telemetry_clock_offset_s=offsets,
        media=media,
        calibration_files=calib,
        checkpoints=checkpoints,
        fisheye_markers=fisheye_markers,
    )


def truth_dict(t: Truth) -> dict[str, Any]:
    """Scalar part of the ground truth, written to truth.yaml."""
    return {
        "note": "simulator ground truth; solvers must not read this folder",
        "cameras": {
            "measurement": _camera_dict(t.measurement_camera),
            "registration": _camera_dict(t.registration_camera),
        },
        "laser_plane": {"normal": list(t.laser.normal), "offset": float(t.laser.offset)},
        "profile_center": [float(x) for x in t.profile_center],
        "alignment": {"radius": t.alignment_radius, "grade": float(t.alignment_grade)},
        "clock_offset_s": {k: float(v) for k, v in t.clock_offset_s.items()},
        "tunnel_heading_rad": float(t.tunnel_heading_rad),
        "residual_errors": dict(t.residual_errors),
        "arrays": sorted(t.to_arrays()),
    }


def load_truth(root: str | Path) -> Truth:
    """Load a survey's ground truth (evaluation only)."""
    root = Path(root)
    ypath = root / TRUTH_YAML
    data = read_yaml_file(ypath)
    r = _Reader(str(ypath), data)
    arrays = _read_npz(root / TRUTH_NPZ)
    missing = [k for k in TRUTH_ARRAYS if k not in arrays]
    if missing:
        raise SurveyFormatError(f"{root / TRUTH_NPZ}: {missing[0]}: missing array")
    align = r.get("alignment", dict)
    return Truth(
        measurement_camera=_camera_from(r, "cameras.measurement", "opencv_fisheye"),  # type: ignore[arg-type]
        registration_camera=_camera_from(r, "cameras.registration", "opencv_pinhole"),  # type: ignore[arg-type]
        laser=_laser_from(r, "laser_plane"),
        profile_center=tuple(r.vector("profile_center", 2)),  # type: ignore[arg-type]
        alignment_radius=None if align.get("radius") is None else float(align["radius"]),
        alignment_grade=float(align.get("grade", 0.0)),
        clock_offset_s={k: float(v) for k, v in r.get("clock_offset_s", dict).items()},
        tunnel_heading_rad=r.get("tunnel_heading_rad", float),
        residual_errors=r.get("residual_errors", dict, optional=True) or {},
        **{k: arrays[k] for k in TRUTH_ARRAYS},
    )


def _dump_yaml(data: Any) -> bytes:
    return yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=100).encode()


def write_survey(
    root: str | Path,
    survey: Survey,
    truth: Truth | None,
    extra_files: dict[str, bytes] | None = None,
    force: bool = False,
    extra_dirs: dict[str, Path] | None = None,
) -> Path:
    """Write a complete survey folder atomically.

    Everything goes into a temporary sibling folder first, which then replaces `root`; an
    existing `root` is only removed (with `force`) after the new folder is complete.
    `extra_files` maps relative paths (e.g. telemetry logs) to their bytes; `extra_dirs` maps
    relative paths to finished folders (e.g. rendered media) moved in before the swap.
    """
    root = Path(root)
    if root.exists() and not force:
        raise SurveyFormatError(f"{root}: already exists (use --force to replace it)")
    root.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{root.name}.", dir=root.parent))
    os.chmod(tmp, 0o777 & ~current_umask())  # a plain mkdir's permissions (mkdtemp's: 0700)
    try:
        files: dict[str, bytes] = {
            MANIFEST: _dump_yaml(manifest_dict(survey)),
            FRAMES: npz_bytes(
                survey.frames.to_arrays()
                | (checkpoint_arrays(survey.checkpoints) if survey.checkpoints is not None else {})
                | (
                    fisheye_marker_arrays(survey.fisheye_markers)
                    if survey.fisheye_markers is not None
                    else {}
                )
            ),
        }
        if truth is not None:
            files[TRUTH_YAML] = _dump_yaml(truth_dict(truth))
            files[TRUTH_NPZ] = npz_bytes(truth.to_arrays())
        files.update(extra_files or {})
        for rel, data in sorted(files.items()):
            write_bytes_atomic(tmp / rel, data)
        for rel, src in sorted((extra_dirs or {}).items()):
            (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
            os.replace(src, tmp / rel)
        if root.exists():
            old = root.with_name(f".{root.name}.old")
            if old.exists():
                shutil.rmtree(old)
            os.replace(root, old)
            os.replace(tmp, root)
            shutil.rmtree(old)
        else:
            os.replace(tmp, root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return root
