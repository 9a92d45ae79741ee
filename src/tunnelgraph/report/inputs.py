"""What the report reads besides the methods' result records: the survey's name and date, its
per-frame registration status, and each result folder's poses, marginals and self-checks.

Every reader returns None (and the report says what is missing) rather than raising for a
file the report can do without: the report is the last stage and must not fail a finished run.
"""

from __future__ import annotations

import datetime as dt
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ..errors import TunnelgraphError
from ..io.measurements import load_measurement_arrays
from ..io.results import POSES_NPZ, load_solution
from ..io.survey import MANIFEST
from .quality import Array, FrameStatus

log = logging.getLogger(__name__)
DATE_KEYS = ("date", "survey_date", "recorded")  # survey.yaml keys read as the survey's date
FRAMES_NPZ = "frames.npz"


@dataclass(frozen=True)
class SurveyInfo:
    """The survey as the report's header names it.

    date: ISO date or date-time of the survey; date_source says where it came from (a
    survey.yaml key, or a file's modification time)."""

    root: Path
    name: str
    date: str
    date_source: str
    fps: float | None


@dataclass(frozen=True)
class MethodPoses:
    """One result folder's poses (Q_1 <- P) with their 1-sigma marginals and solution.yaml.

    frames (K,); poses (K, 4, 4); sigmas (K, 6) [rot rad, trans m] or None without marginals;
    info: the solution.yaml document (`model_test`, `calibration_pulls`, `solve_seconds`...)."""

    name: str
    frames: np.ndarray
    poses: Array
    sigmas: Array | None
    info: dict[str, Any] = field(default_factory=dict)


def _mtime(path: Path) -> str:
    t = dt.datetime.fromtimestamp(path.stat().st_mtime).astimezone()
    return t.isoformat(timespec="seconds")


def read_survey_info(root: Path) -> SurveyInfo | None:
    """Name, date and fps of SURVEY/survey.yaml; the date is the manifest's
    (`DATE_KEYS`) or else the modification time of frames.npz (or of survey.yaml)."""
    path = root / MANIFEST
    try:
        doc = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError, UnicodeDecodeError) as exc:
        log.warning("report: %s unreadable (%s); no survey header", path, exc)
        return None
    if not isinstance(doc, dict):
        return None
    date, source = None, ""
    for k in DATE_KEYS:
        if doc.get(k) not in (None, ""):
            v = doc[k]
            date = v.isoformat() if isinstance(v, dt.date) else str(v)
            source = f"{MANIFEST} key `{k}`"
            break
    if date is None:
        f = root / FRAMES_NPZ if (root / FRAMES_NPZ).exists() else path
        date, source = _mtime(f), f"modification time of {f.name}: {MANIFEST} has no date"
    fps = doc.get("fps")
    fps = float(fps) if isinstance(fps, int | float) and fps > 0 else None
    return SurveyInfo(root, str(doc.get("name", root.name)), date, source, fps)


def read_frame_status(root: Path) -> FrameStatus | None:
    """The raw registration status of every frame (SURVEY/frontend/measurements.npz
    `raw_status`) with the frames' cycle, laser state and time (SURVEY/frames.npz)."""
    try:
        status = load_measurement_arrays(root, prefix="raw_status")["raw_status"]
        with np.load(root / FRAMES_NPZ, allow_pickle=False) as z:
            cycle, laser, time = z["cycle"], z["laser_on"], z["time"]
    except (TunnelgraphError, OSError, KeyError, ValueError) as exc:
        log.warning("report: no registration status (%s)", exc)
        return None
    if not (status.shape == cycle.shape == laser.shape == time.shape):
        log.warning("report: %s: frame counts differ from the measurements'", root / FRAMES_NPZ)
        return None
    return FrameStatus(status.astype(np.int8), cycle, laser.astype(bool), time.astype(float))


def read_method_poses(folder: Path, name: str) -> MethodPoses | None:
    """A result folder's poses, marginal sigmas and solution.yaml; None when it has none."""
    if not (folder / POSES_NPZ).exists():
        return None
    try:
        sol = load_solution(folder)
    except TunnelgraphError as exc:
        log.warning("report: %s", exc)
        return None
    cov = sol.covariances
    sig = None if cov is None else np.sqrt(np.diagonal(cov, axis1=1, axis2=2))
    return MethodPoses(name, sol.frames, sol.poses, sig, dict(sol.info))
