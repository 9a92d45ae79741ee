"""Front-end: from a survey's pixels to the measurements both back-ends consume.

Per frame (parallel over fixed chunks of frames, so results do not depend on the worker count):
1. light-section triangulation of the measurement camera's laser pixels (`lightsection.py`);
2. 2D-3D registration of the cross-section to the registration camera's rays (`registration.py`),
   tracked from the previous frame's pose, globally initialised at a chunk's start and after a
   failure; optionally a second registration on the landmark-stabilised rays (paper eq. 5-7);
Per survey: landmark observations and rays (`landmarks.py`), travel directions at the cycle
joints (`direction.py`, eq. 8), telemetry priors (`telemetry.py`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from . import geometry as geo
from .cameras import FisheyeCamera, PinholeCamera
from .lightsection import LightSectionSettings, cross_section
from .registration import (
    RegistrationResult,
    RegistrationSettings,
    initial_guess,
    register,
)
from .survey import LaserPlane, Survey

log = logging.getLogger(__name__)
Array = NDArray[np.float64]

STATUS_CODES = (
    "ok",
    "too_few_points",
    "not_converged",
    "poor_fit",
    "ambiguous",
    "behind_camera",
    "no_laser",
    "jump",
)


@dataclass(frozen=True)
class TrackingSettings:
    """How registrations are chained from frame to frame."""

    chunk_frames: int = 512  # frames per work unit (each starts with a global initialisation)
    max_jump_m: float = 0.25  # larger frame-to-frame change of qTp triggers a global re-check
    max_jump_deg: float = 2.0
    workers: int = 2


@dataclass(frozen=True)
class FrameResult:
    """Everything the front-end computes for one frame."""

    p_y: Array  # (n, 3) cross-section in P (m), sorted by ring angle
    phi: Array  # (n,) ring angle (rad)
    reg: RegistrationResult
    status: str


@dataclass(frozen=True)
class ChunkInput:
    """A run of frames for one worker."""

    start: int
    p_px: list[NDArray]
    q_px: list[NDArray]
    laser_on: NDArray[np.bool_]
    p_cam: FisheyeCamera
    q_cam: PinholeCamera
    laser: LaserPlane
    qRp_nominal: Array
    lightsection: LightSectionSettings
    registration: RegistrationSettings
    tracking: TrackingSettings
    stab: list[tuple[float, Array] | None] | None = None  # per-frame (s_r, t_r) or None


def _jump(a: Array, b: Array) -> tuple[float, float]:
    d = geo.invert_pose(a) @ b
    return float(np.linalg.norm(d[:3, 3])), float(np.degrees(geo.rotation_angle(d[:3, :3])))


def track_chunk(job: ChunkInput) -> list[FrameResult]:
    """Triangulate and register every frame of a chunk, tracking the pose frame to frame."""
    out: list[FrameResult] = []
    prev: Array | None = None
    reg_s = job.registration
    for k in range(len(job.p_px)):
        cs = cross_section(job.p_px[k], job.p_cam, job.laser, job.lightsection)
        q = job.q_cam.normalized(job.q_px[k]) if len(job.q_px[k]) else np.zeros((0, 2))
        if not job.laser_on[k]:
            empty = RegistrationResult(
                np.eye(4), np.full((6, 6), np.nan), "no_laser", len(q), 0, np.nan, 0, np.nan
            )
            out.append(FrameResult(cs.p_y, cs.phi, empty, "no_laser"))
            continue
        if prev is None:
            res = initial_guess(q, cs.p_y, cs.phi, reg_s, job.qRp_nominal)
        else:
            res = register(q, cs.p_y, cs.phi, prev, reg_s, anneal=(1.0,))
            if res.ok:
                dist, ang = _jump(prev, res.qTp)
                if dist > job.tracking.max_jump_m or ang > job.tracking.max_jump_deg:
                    glob = initial_guess(q, cs.p_y, cs.phi, reg_s, job.qRp_nominal)
                    res = glob if glob.ok and glob.cost < res.cost else res
        status = res.status
        if res.ok and prev is not None:
            dist, ang = _jump(prev, res.qTp)
            if dist > job.tracking.max_jump_m or ang > job.tracking.max_jump_deg:
                status = "jump"
        out.append(FrameResult(cs.p_y, cs.phi, res, status))
        prev = res.qTp if status == "ok" else None
    return out


@dataclass(frozen=True)
class FrontendResult:
    """Per-frame front-end outputs for a whole survey (arrays indexed by frame)."""

    p_y: NDArray[np.float32]  # (Np, 3) all cross-section points, ragged by p_offsets
    p_phi: NDArray[np.float32]
    p_offsets: NDArray[np.int64]
    qTp: Array  # (F, 4, 4)
    qTp_cov: Array  # (F, 6, 6) tangent (rot, trans) at qTp
    status: NDArray[np.int8]  # (F,) index into STATUS_CODES
    n_obs: NDArray[np.int32]
    n_inliers: NDArray[np.int32]
    rms_px: NDArray[np.float32]
    iterations: NDArray[np.int32]
    coverage: NDArray[np.float32]
    extras: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def ok(self) -> NDArray[np.bool_]:
        return self.status == 0

    def section(self, i: int) -> NDArray[np.float32]:
        return self.p_y[self.p_offsets[i] : self.p_offsets[i + 1]]


def nominal_qRp(survey: Survey) -> Array:
    """Relative camera rotation when both UAVs fly level with the same heading."""
    return survey.bTq[:3, :3].T @ survey.bTp[:3, :3]


def run_tracking(
    survey: Survey,
    lightsection: LightSectionSettings,
    registration: RegistrationSettings,
    tracking: TrackingSettings,
    progress: Callable[[int], None] | None = None,
) -> FrontendResult:
    """Stages 1-2 over the whole survey, in parallel chunks."""
    f = survey.frames
    reg = registration
    if reg.focal_px != survey.registration_camera.fx:
        from dataclasses import replace

        reg = replace(reg, focal_px=float(survey.registration_camera.fx))
    jobs = []
    for a in range(0, f.n, tracking.chunk_frames):
        b = min(f.n, a + tracking.chunk_frames)
        jobs.append(
            ChunkInput(
                a,
                [f.p_pixels(i) for i in range(a, b)],
                [f.q_pixels(i) for i in range(a, b)],
                f.laser_on[a:b],
                survey.measurement_camera,
                survey.registration_camera,
                survey.laser,
                nominal_qRp(survey),
                lightsection,
                reg,
                tracking,
            )
        )
    results: list[FrameResult] = []
    if tracking.workers > 1 and len(jobs) > 1:
        with ProcessPoolExecutor(max_workers=tracking.workers) as ex:
            for job, res in zip(jobs, ex.map(track_chunk, jobs), strict=True):
                results += res
                if progress:
                    progress(len(job.p_px))
    else:
        for job in jobs:
            results += track_chunk(job)
            if progress:
                progress(len(job.p_px))
    n = len(results)
    offs = np.concatenate([[0], np.cumsum([r.p_y.shape[0] for r in results])]).astype(np.int64)
    return FrontendResult(
        p_y=np.vstack([r.p_y for r in results]).astype(np.float32)
        if offs[-1]
        else np.zeros((0, 3), np.float32),
        p_phi=np.concatenate([r.phi for r in results]).astype(np.float32)
        if offs[-1]
        else np.zeros(0, np.float32),
        p_offsets=offs,
        qTp=np.array([r.reg.qTp for r in results]).reshape(n, 4, 4),
        qTp_cov=np.array([r.reg.cov for r in results]).reshape(n, 6, 6),
        status=np.array([STATUS_CODES.index(r.status) for r in results], dtype=np.int8),
        n_obs=np.array([r.reg.n_obs for r in results], dtype=np.int32),
        n_inliers=np.array([r.reg.n_inliers for r in results], dtype=np.int32),
        rms_px=np.array([r.reg.rms_px for r in results], dtype=np.float32),
        iterations=np.array([r.reg.iterations for r in results], dtype=np.int32),
        coverage=np.array([r.reg.coverage for r in results], dtype=np.float32),
    )
