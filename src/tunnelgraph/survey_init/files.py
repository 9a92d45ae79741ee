"""The two small YAML files `tunnelgraph survey init` reads besides the recordings (IO edge).

*Rig file* (`--rig`): what no recording tells, in the survey manifest's own form
(datasets/README.md): `laser_plane` (`normal`, `offset`, in the measurement-camera frame),
`extrinsics` (`bTp`, `bTq`: `{translation_m, rpy_deg}` or a 4x4 list) and `landmarks`
(`dictionary`, `marker_size`), optionally `name`.

*Boundaries file* (`--boundaries`, datasets/README.md "Boundaries override"): a list of cycles,
each with its first and last frame (`first_frame`, `last_frame`, 0-based, inclusive) or time
(`first_s`, `last_s`, survey clock s, rounded to the nearest frame), and optionally the hand-off
just before it (`handoff: {first_frame, last_frame}` or `{first_s, last_s}`); it replaces the
automatic segmentation.

Both are checked completely before any frame is read; a problem is one `SurveyFormatError`
naming the file and the key.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import Field, ValidationError, field_validator, model_validator

from ..config import Model, Pos, aruco_dictionary_size, format_validation_error
from ..errors import SurveyFormatError
from ..geometry import rpy_to_matrix
from ..io.survey import read_yaml_file
from ..records import CycleInfo, LaserPlane

F64 = NDArray[np.float64]
Vec3 = tuple[float, float, float]


class LaserPlaneSpec(Model):
    """The assumed laser plane {x : normal . x = offset} in the measurement-camera frame."""

    frame: str = Field("measurement camera", description="informative; the plane's frame")
    normal: Vec3 = Field(description="unit normal (measurement-camera frame, OpenCV axes)")
    offset: float = Field(description="plane offset along the normal (m)")

    @field_validator("normal")
    @classmethod
    def _unit(cls, v: Vec3) -> Vec3:
        if abs(float(np.linalg.norm(v)) - 1.0) > 1e-6:
            raise ValueError(f"must be a unit vector (norm {np.linalg.norm(v):.6g})")
        return v


class MountSpec(Model):
    """A camera's pose in its UAV body frame (FRD): R = Rz(yaw) Ry(pitch) Rx(roll)."""

    translation_m: Vec3 = Field(description="optical centre in the body frame (m)")
    rpy_deg: Vec3 = Field(description="roll, pitch, yaw (deg) taking camera axes to body axes")

    @field_validator("rpy_deg")
    @classmethod
    def _range(cls, v: Vec3) -> Vec3:
        if max(abs(x) for x in v) > 360.0:
            raise ValueError("angles must be within +-360 degrees")
        return v


Matrix4 = tuple[
    tuple[float, float, float, float],
    tuple[float, float, float, float],
    tuple[float, float, float, float],
    tuple[float, float, float, float],
]


class ExtrinsicsSpec(Model):
    """Both cameras' mountings, each as a map or a 4x4 matrix (body <- camera)."""

    bTp: MountSpec | Matrix4 = Field(description="measurement UAV body <- measurement camera")
    bTq: MountSpec | Matrix4 = Field(description="registration UAV body <- registration camera")

    @field_validator("bTp", "bTq")
    @classmethod
    def _proper(cls, v: MountSpec | Matrix4) -> MountSpec | Matrix4:
        if isinstance(v, MountSpec):
            return v
        T = np.asarray(v, float)
        R = T[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or abs(np.linalg.det(R) - 1) > 1e-6:
            raise ValueError("rotation part is not a proper rotation matrix")
        if not np.allclose(T[3], [0, 0, 0, 1]):
            raise ValueError("last row must be [0, 0, 0, 1]")
        return v


class LandmarksSpec(Model):
    """The ArUco landmarks set up along the tunnel."""

    dictionary: str = Field(description="OpenCV ArUco dictionary name, e.g. DICT_4X4_50")
    marker_size: Pos = Field(description="marker side length (m)")

    @field_validator("dictionary")
    @classmethod
    def _known(cls, v: str) -> str:
        if aruco_dictionary_size(v) is None:
            raise ValueError(f"unknown OpenCV ArUco dictionary '{v}'")
        return v


class RigFile(Model):
    """The rig file's top level (module doc)."""

    name: str | None = Field(None, description="survey name (default: the output folder's)")
    laser_plane: LaserPlaneSpec = Field(description="assumed laser plane")
    extrinsics: ExtrinsicsSpec = Field(description="camera mountings")
    landmarks: LandmarksSpec = Field(description="landmark markers")


@dataclass(frozen=True)
class Rig:
    """The rig file's content as survey records: laser plane, bTp, bTq (4x4), markers."""

    name: str | None
    laser: LaserPlane
    bTp: F64
    bTq: F64
    dictionary: str
    marker_size: float


def _pose(v: MountSpec | Matrix4) -> F64:
    if not isinstance(v, MountSpec):
        return np.asarray(v, float)
    T = np.eye(4)
    r, p, y = np.deg2rad(v.rpy_deg)
    T[:3, :3] = rpy_to_matrix(r, p, y)
    T[:3, 3] = v.translation_m
    return T


def _read(path: Path, what: str) -> Any:
    data = read_yaml_file(path, what)
    if not isinstance(data, dict):
        raise SurveyFormatError(f"{path}: expected a mapping at the top level")
    return data


def read_rig(path: str | Path) -> Rig:
    """The rig file (module doc) as records; SurveyFormatError names the file and key."""
    path = Path(path)
    try:
        spec = RigFile.model_validate(_read(path, "rig file"))
    except ValidationError as exc:
        raise SurveyFormatError(format_validation_error(str(path), exc)) from None
    lp = spec.laser_plane
    return Rig(
        spec.name,
        LaserPlane(tuple(float(x) for x in lp.normal), float(lp.offset)),  # type: ignore[arg-type]
        _pose(spec.extrinsics.bTp),
        _pose(spec.extrinsics.bTq),
        spec.landmarks.dictionary,
        float(spec.landmarks.marker_size),
    )


class SpanSpec(Model):
    """Frames first..last (inclusive), as frame numbers or as times (s)."""

    first_frame: int | None = Field(None, ge=0, description="first frame (0-based)")
    last_frame: int | None = Field(None, ge=0, description="last frame (inclusive)")
    first_s: float | None = Field(None, ge=0, description="or its time (s, survey clock)")
    last_s: float | None = Field(None, ge=0, description="or the last frame's time (s)")

    @model_validator(mode="after")
    def _one_kind(self) -> SpanSpec:
        frames = (self.first_frame, self.last_frame)
        times = (self.first_s, self.last_s)
        if not (
            (None not in frames and times == (None, None))
            or (None not in times and frames == (None, None))
        ):
            raise ValueError("give first_frame and last_frame, or first_s and last_s")
        return self

    def frames(self, fps: float) -> tuple[int, int]:
        """(first, last) frame numbers; times rounded to the nearest frame at `fps`."""
        if self.first_frame is not None and self.last_frame is not None:
            return self.first_frame, self.last_frame
        assert self.first_s is not None and self.last_s is not None
        return int(round(self.first_s * fps)), int(round(self.last_s * fps))


class CycleSpec(SpanSpec):
    """One cycle of the boundaries file and the hand-off just before it."""

    handoff: SpanSpec | None = Field(None, description="the hand-off before this cycle")


class BoundariesFile(Model):
    """The boundaries file's top level (module doc)."""

    cycles: list[CycleSpec] = Field(min_length=1, description="the cycles, in order")


def read_boundaries(path: str | Path, n_frames: int, fps: float) -> tuple[CycleInfo, ...]:
    """The boundaries file (module doc) as survey-format cycles for n_frames frames at fps (Hz),
    checked as `load_survey` checks a manifest's cycles; SurveyFormatError names file and key."""
    path = Path(path)
    try:
        spec = BoundariesFile.model_validate(_read(path, "boundaries file"))
    except ValidationError as exc:
        raise SurveyFormatError(format_validation_error(str(path), exc)) from None
    cycles: list[CycleInfo] = []
    for i, c in enumerate(spec.cycles):
        key = f"{path}: cycles[{i}]"
        a, b = c.frames(fps)
        ha, hb = c.handoff.frames(fps) if c.handoff is not None else (-1, -1)
        prev = cycles[-1].last_frame if cycles else -1
        if b < a:
            raise SurveyFormatError(f"{key}.last: the last frame {b} is before the first {a}")
        if a <= prev:
            raise SurveyFormatError(
                f"{key}.first: frame {a} overlaps the previous cycle (ends at frame {prev})"
            )
        if b >= n_frames:
            raise SurveyFormatError(
                f"{key}.last: frame {b} is beyond the recording's {n_frames} frames"
            )
        if c.handoff is not None and not prev < ha <= hb < a:
            raise SurveyFormatError(
                f"{key}.handoff: frames {ha}..{hb} must lie between the previous cycle's last "
                f"frame {prev} and this cycle's first {a}"
            )
        cycles.append(CycleInfo(i + 1, a, b, ha, hb))
    return tuple(cycles)
