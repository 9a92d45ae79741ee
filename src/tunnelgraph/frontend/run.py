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
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from .. import geometry as geo
from ..cameras import FisheyeCamera
from ..config import FrontendConfig
from ..errors import TelemetryError, TunnelgraphError
from ..records import (
    STATUS_CODES,
    DirectionWindow,
    FrontendResult,
    LandmarkObservations,
    LaserPlane,
    Measurements,
    Survey,
    TelemetryPriors,
)
from ..rings import knn_inliers, mean_direction
from .direction import DirectionSettings, cycle_directions, window_sections
from .distributed import Executor, ExecutorSettings, executor, executor_settings, run_ordered
from .landmarks import (
    StabilizeAbout,
    choose_landmark_pair,
    marker_rays,
    observations_from_survey,
    stabilize_cycle,
)
from .lightsection import LightSectionSettings, cross_section, section_jacobian
from .registration import (
    RegistrationResult,
    RegistrationSettings,
    initial_guess,
    pose_sensitivity,
    register,
)
from .telemetry import TelemetryNoise, estimate_clock_offset, telemetry_priors

if TYPE_CHECKING:
    from ..io.tlog import TelemetryLog

log = logging.getLogger(__name__)
Array = NDArray[np.float64]


@dataclass(frozen=True)
class TrackingSettings:
    """How registrations are chained from frame to frame."""

    chunk_frames: int = 512  # frames per work unit (each starts with a global initialisation)
    max_jump_m: float = 0.3  # larger change of qTp from the last good frame: flagged "jump"
    max_jump_deg: float = 5.0
    reinit_after: int = 15  # frames without a good pose before a global initialisation
    workers: int = 2
    executor: ExecutorSettings | None = None  # where chunks run; None: `workers` processes

    def run_on(self) -> ExecutorSettings:
        """The executor of the chunks (`executor`, else a process pool of `workers`)."""
        return self.executor or ExecutorSettings("processes", self.workers)


@dataclass(frozen=True)
class FrameResult:
    """Everything the front-end computes for one frame."""

    p_y: Array  # (n, 3) cross-section in P (m), sorted by ring angle
    phi: Array  # (n,) ring angle (rad)
    reg: RegistrationResult
    status: str
    # (6, 4) the registered pose's sensitivity to the fisheye's intrinsics
    # (`registration.pose_sensitivity`); None without a good registration
    sensitivity: Array | None = None
    # (6, 1) its sensitivity to the registration camera's radial distortion correction
    # (`registration.ray_distortion_jacobian`); None without a good registration
    distortion_sensitivity: Array | None = None


@dataclass(frozen=True)
class ChunkInput:
    """A run of frames for one worker."""

    start: int
    p_px: list[NDArray]
    q_rays: list[NDArray]  # registration-camera rays on z = 1 (raw or stabilised)
    laser_on: NDArray[np.bool_]
    p_cam: FisheyeCamera
    laser: LaserPlane
    qRp_nominal: Array
    lightsection: LightSectionSettings
    registration: RegistrationSettings
    tracking: TrackingSettings


def _jump(a: Array, b: Array) -> tuple[float, float]:
    d = geo.invert_pose(a) @ b
    return float(np.linalg.norm(d[:3, 3])), float(np.degrees(geo.rotation_angle(d[:3, :3])))


def track_chunk(job: ChunkInput) -> list[FrameResult]:
    """Triangulate and register every frame of a chunk, tracking the pose frame to frame.

    Each frame starts from the last good pose; a global initialisation runs at the chunk's
    start and after `reinit_after` frames without a good pose. A pose that moved more than
    `max_jump_*` from the last good one is flagged "jump" (not used to continue tracking).
    """
    out: list[FrameResult] = []
    last: Array | None = None
    since = 0
    reg_s, tr = job.registration, job.tracking
    for k in range(len(job.p_px)):
        cs = cross_section(job.p_px[k], job.p_cam, job.laser, job.lightsection)
        q = job.q_rays[k]
        if not job.laser_on[k]:
            empty = RegistrationResult(
                np.eye(4), np.full((6, 6), np.nan), "no_laser", len(q), 0, np.nan, 0, np.nan
            )
            out.append(FrameResult(cs.p_y, cs.phi, empty, "no_laser"))
            continue
        if len(q) < reg_s.min_points or cs.n < 8:
            res = register(q, cs.p_y, cs.phi, np.eye(4), reg_s)  # flags too_few_points
        elif last is None or since > tr.reinit_after:
            res = initial_guess(q, cs.p_y, cs.phi, reg_s, job.qRp_nominal)
        else:
            res = register(q, cs.p_y, cs.phi, last, reg_s, anneal=(1.0,))
        sens = dist = None
        if res.ok:
            jac = section_jacobian(job.p_px[k], cs, job.p_cam, job.laser, job.lightsection)
            both = pose_sensitivity(
                q, cs.p_y, cs.phi, res.qTp, jac, reg_s, res.free is not None, distortion=True
            )
            sens, dist = both[:, : jac.shape[0]], both[:, jac.shape[0] :]
        status = res.status
        if res.ok and last is not None and since <= tr.reinit_after and _is_jump(last, res.qTp, tr):
            status = "jump"
        out.append(FrameResult(cs.p_y, cs.phi, res, status, sens, dist))
        if status == "ok":
            last, since = res.qTp, 0
        else:
            since += 1
    return out


def _is_jump(a: Array, b: Array, tr: TrackingSettings) -> bool:
    dist, ang = _jump(a, b)
    return dist > tr.max_jump_m or ang > tr.max_jump_deg


def nominal_qRp(survey: Survey) -> Array:
    """Relative camera rotation when both UAVs fly level with the same heading."""
    return survey.bTq[:3, :3].T @ survey.bTp[:3, :3]


def tracking_jobs(
    survey: Survey,
    q_rays: list[NDArray],
    lightsection: LightSectionSettings,
    registration: RegistrationSettings,
    tracking: TrackingSettings,
) -> list[ChunkInput]:
    """The survey's frames cut into the fixed work units of `tracking.chunk_frames` frames
    (the same cut on every executor and for every worker count, so the same results)."""
    from dataclasses import replace

    f = survey.frames
    reg = replace(registration, focal_px=float(survey.registration_camera.fx))
    jobs = []
    for a in range(0, f.n, tracking.chunk_frames):
        b = min(f.n, a + tracking.chunk_frames)
        jobs.append(
            ChunkInput(
                a,
                [f.p_pixels(i) for i in range(a, b)],
                q_rays[a:b],
                f.laser_on[a:b],
                survey.measurement_camera,
                survey.laser,
                nominal_qRp(survey),
                lightsection,
                reg,
                tracking,
            )
        )
    return jobs


def run_tracking(
    survey: Survey,
    q_rays: list[NDArray],
    lightsection: LightSectionSettings,
    registration: RegistrationSettings,
    tracking: TrackingSettings,
    progress: Callable[[int], None] | None = None,
    pool: Executor | None = None,
) -> FrontendResult:
    """Stages 1-2 over the whole survey, in parallel chunks, on the given per-frame rays.

    The chunks run on `pool` when given (an open `distributed.executor`), else on the executor
    of `tracking.run_on()`; the result is the same bytes on every executor."""
    jobs = tracking_jobs(survey, q_rays, lightsection, registration, tracking)

    def tick(job: ChunkInput) -> None:
        if progress:
            progress(len(job.p_px))

    chunks = run_ordered(tracking.run_on(), track_chunk, jobs, tick, pool)
    results: list[FrameResult] = [r for c in chunks for r in c]
    n = len(results)
    offs = np.concatenate([[0], np.cumsum([r.p_y.shape[0] for r in results])]).astype(np.int64)
    p_y = np.zeros((0, 3), np.float32)
    phi = np.zeros(0, np.float32)
    if offs[-1]:
        p_y = np.vstack([r.p_y for r in results]).astype(np.float32)
        phi = np.concatenate([r.phi for r in results]).astype(np.float32)
    return FrontendResult(
        p_y=p_y,
        p_phi=phi,
        p_offsets=offs,
        qTp=np.array([r.reg.qTp for r in results]).reshape(n, 4, 4),
        qTp_cov=np.array([r.reg.cov for r in results]).reshape(n, 6, 6),
        status=np.array([STATUS_CODES.index(r.status) for r in results], dtype=np.int8),
        n_obs=np.array([r.reg.n_obs for r in results], dtype=np.int32),
        n_inliers=np.array([r.reg.n_inliers for r in results], dtype=np.int32),
        rms_px=np.array([r.reg.rms_px for r in results], dtype=np.float32),
        iterations=np.array([r.reg.iterations for r in results], dtype=np.int32),
        coverage=np.array([r.reg.coverage for r in results], dtype=np.float32),
        qTp_dcam=np.array([_sensitivity(r.sensitivity, 4) for r in results]).reshape(n, 6, 4),
        qTp_dqcam=np.array([_sensitivity(r.distortion_sensitivity, 1) for r in results]).reshape(
            n, 6, 1
        ),
        qTp_free=np.array(
            [np.zeros(6) if r.reg.free is None else r.reg.free for r in results]
        ).reshape(n, 6),
    )


def _sensitivity(s: Array | None, k: int) -> Array:
    """A frame's (6, k) registration sensitivity (NaN without)."""
    return np.full((6, k), np.nan) if s is None else s


def registration_rays(survey: Survey) -> list[NDArray]:
    """Raw registration-camera rays on z = 1 (undistorted with the assumed calibration)."""
    f, cam = survey.frames, survey.registration_camera
    return [
        cam.normalized(f.q_pixels(i)) if f.q_offsets[i + 1] > f.q_offsets[i] else np.zeros((0, 2))
        for i in range(f.n)
    ]


# --- the whole front-end -----------------------------------------------------------------------


@dataclass(frozen=True)
class FrontendSettings:
    """Every front-end parameter (the `frontend` section of the config, unpacked)."""

    lightsection: LightSectionSettings = LightSectionSettings()
    registration: RegistrationSettings = RegistrationSettings()
    tracking: TrackingSettings = TrackingSettings()
    direction: DirectionSettings = DirectionSettings()
    stabilize: bool = True
    stabilize_about: StabilizeAbout = "origin"  # paper: scale about the image-plane origin
    max_ref_delay: int = 0  # frames the landmark reference may lag section 1 (paper: 0)
    max_pairs_per_window: int = 100
    telemetry: bool = True
    telemetry_noise: TelemetryNoise = TelemetryNoise()
    clock_offsets: tuple[tuple[str, float], ...] = ()  # overrides of the manifest's offsets
    clock_search_s: tuple[float, float] | None = None  # None: `clock_search_window`
    clock_span_margin_s: float = 1.0


@dataclass(frozen=True)
class WindowJob:
    """One joint window's travel-direction estimation (a task for a worker): the window's
    sections only."""

    cycle: int
    side: str
    frames: NDArray[np.int64]  # (S,) the window's sections' frame indices, ascending
    p_y: list[NDArray[np.floating]]  # their points
    qTp: Array  # (S, 4, 4)
    direction: DirectionSettings


def _window_jobs(
    survey: Survey, res: FrontendResult, settings: FrontendSettings
) -> list[WindowJob]:
    jobs = []
    ds = settings.direction
    for c in survey.cycles:
        idx = np.arange(c.first_frame, c.last_frame + 1)
        qTp = res.qTp[idx]
        valid = res.ok[idx]
        for side in ("begin", "end"):
            sec = window_sections(qTp[:, :3, 3], valid, ds.window_m, side)  # type: ignore[arg-type]
            if sec.size > settings.max_pairs_per_window:
                sec = sec[:: int(np.ceil(sec.size / settings.max_pairs_per_window))]
            p_y = [res.section(int(i)) for i in idx[sec]]
            jobs.append(WindowJob(c.index, side, idx[sec], p_y, qTp[sec], ds))
    return jobs


def window_direction(job: WindowJob) -> DirectionWindow:
    """The travel directions of one joint window (`cycle_directions` on its sections)."""
    ds = job.direction
    empty = DirectionWindow(
        job.cycle,
        job.side,
        np.zeros((0, 2), np.int64),
        np.zeros((0, 3)),
        np.zeros((0, 3)),
        np.zeros(0, bool),
        np.full(3, np.nan),
    )
    if job.frames.size < 2:
        return empty
    try:
        cd = cycle_directions(job.p_y, job.qTp, None, ds)
    except TunnelgraphError as exc:
        log.warning("cycle %d %s: no travel directions (%s)", job.cycle, job.side, exc)
        return empty
    if cd.n < ds.min_pairs:
        return empty
    inl = knn_inliers(cd.d, ds.k, ds.max_angle_rad)
    pairs = job.frames[cd.pairs]
    return DirectionWindow(job.cycle, job.side, pairs, cd.d, cd.t, inl, mean_direction(cd.d, inl))


def _windows(
    survey: Survey,
    res: FrontendResult,
    settings: FrontendSettings,
    pool: Executor | None = None,
) -> tuple[DirectionWindow, ...]:
    """Every cycle's two joint windows' travel directions, one task per window."""
    jobs = _window_jobs(survey, res, settings)
    return tuple(run_ordered(settings.tracking.run_on(), window_direction, jobs, pool=pool))


def _stabilization(
    survey: Survey, rays: list[NDArray], obs: LandmarkObservations, settings: FrontendSettings
) -> tuple[list[NDArray], NDArray[np.bool_], Array, Array]:
    f = survey.frames
    out = list(rays)
    ok = np.zeros(f.n, dtype=bool)
    s_r = np.full(f.n, np.nan)
    t_r = np.full((f.n, 2), np.nan)
    seen = np.array([len(r) > 0 for r in rays], bool)  # rays: one entry per frame
    seen[np.asarray(obs.frame, np.int64)] = True
    for c in survey.cycles:
        # section 1 as the registration camera recorded it: frames before its first laser
        # pixel or marker view were not recorded by it (a camera started later, as real
        # recordings are; the pixel lists start together), so they cannot be the reference
        rec = np.flatnonzero(seen[c.first_frame : c.last_frame + 1])
        first = c.first_frame + (int(rec[0]) if rec.size else 0)
        if first > c.first_frame:
            log.info(
                "cycle %d: the registration camera's first frame is %d frames after the "
                "cycle's start; its section 1 is there",
                c.index,
                first - c.first_frame,
            )
        pair = choose_landmark_pair(obs, first, c.last_frame, settings.max_ref_delay)
        if pair is None:
            log.warning(
                "cycle %d: fewer than two landmarks in section 1; rays not stabilised", c.index
            )
        idx = range(first, c.last_frame + 1)
        st = stabilize_cycle(
            [rays[i] for i in idx],
            obs,
            pair,
            survey.registration_camera,
            first,
            settings.stabilize_about,
        )
        for k, i in enumerate(idx):
            out[i] = st.rays[k]
        ok[first : c.last_frame + 1] = st.stabilized
        s_r[first : c.last_frame + 1] = st.s_r
        t_r[first : c.last_frame + 1] = st.t_r
    return out, ok, s_r, t_r


def _camera_speed(survey: Survey, res: FrontendResult, window_s: float = 1.0) -> Array:
    """|d qt / dt| (m/s) from the registrations, NaN where a frame failed.

    Per-frame registration noise (~1 cm) differentiated at 30 Hz would swamp a 0.1 m/s flight,
    so the positions are averaged over `window_s` first (failed frames interpolated over)."""
    from scipy.ndimage import uniform_filter1d

    f = survey.frames
    ok = res.ok
    if ok.sum() < 2:
        return np.full(f.n, np.nan)
    t = np.stack([np.interp(f.time, f.time[ok], res.qTp[ok, k, 3]) for k in range(3)], axis=1)
    w = max(3, int(round(window_s * survey.fps)) | 1)
    t = uniform_filter1d(t, size=w, axis=0, mode="nearest")
    v = np.linalg.norm(np.gradient(t, f.time, axis=0), axis=1)
    return np.where(ok, v, np.nan)


def _read_logs(survey: Survey, settings: FrontendSettings) -> dict[str, TelemetryLog]:
    """Every flight log of the survey (``.tlog``, DataFlash ``.bin`` or ULog ``.ulg``, told
    apart by content), read (and so validated) before any registration."""
    from ..io.flightlog import read_flight_log

    if not (settings.telemetry and survey.telemetry):
        return {}
    span = float(survey.frames.time[-1] - survey.frames.time[0])
    logs = {}
    for uav, path in survey.telemetry.items():
        lg = read_flight_log(path).log
        for stream, t in (("ATTITUDE", lg.attitude_t), ("LOCAL_POSITION_NED", lg.position_t)):
            covered = float(t[-1] - t[0]) if t.size > 1 else 0.0
            if covered < span:
                raise TelemetryError(
                    f"{path}: {stream}: {t.size} messages over {covered:.1f} s, shorter than "
                    f"the survey's {span:.1f} s of frames (a truncated or wrong log?)"
                )
        logs[uav] = lg
    return logs


def clock_search_window(
    lg: TelemetryLog,
    t_cam: Array,
    margin_s: float = 1.0,
    step: float | None = None,
    *,
    label: str = "log",
) -> tuple[float, float]:
    """Clock offsets (s, ``t_boot = t_cam + offset``) that put the frames inside the log.

    The log's usable span [b0, b1] is where both its attitude and its position streams have
    samples; the frames span [t0, t1] (camera clock, s). Every offset in
    [b0 - t0 - margin_s, b1 - t1 + margin_s] keeps the frames within `margin_s` of the log's span.
    With `step`, the bounds are rounded outwards to multiples of it, so the estimator's grid
    holds the same offsets as a configured window on that grid (for example (-300, 300) s).

    Raises:
        TelemetryError: the window is empty: the log's span is shorter than the frames' by more
            than 2 * margin_s, or a stream has no samples.
    """
    t_cam = np.asarray(t_cam, dtype=np.float64)
    if lg.attitude_t.size == 0 or lg.position_t.size == 0 or t_cam.size == 0:
        raise TelemetryError(
            f"{label}: no clock-offset window: attitude {lg.attitude_t.size}, position "
            f"{lg.position_t.size} samples, {t_cam.size} frames"
        )
    b0 = max(float(lg.attitude_t[0]), float(lg.position_t[0]))
    b1 = min(float(lg.attitude_t[-1]), float(lg.position_t[-1]))
    t0, t1 = float(t_cam[0]), float(t_cam[-1])
    lo, hi = b0 - t0 - margin_s, b1 - t1 + margin_s
    if not hi > lo:
        raise TelemetryError(
            f"{label}: its attitude and position cover {max(b1 - b0, 0.0):.2f} s "
            f"(t = {b0:.2f} .. {b1:.2f} s), shorter than the {t1 - t0:.2f} s of frames: no clock "
            "offset puts the frames inside the log (a truncated or wrong log? set "
            "frontend.telemetry.clock_offset_s.search_s or the offset to override)"
        )
    if step is not None and step > 0:
        lo, hi = np.floor(lo / step) * step, np.ceil(hi / step) * step
    return float(lo), float(hi)


def _telemetry(
    survey: Survey,
    res: FrontendResult,
    settings: FrontendSettings,
    logs: dict[str, TelemetryLog],
) -> tuple[dict[str, TelemetryPriors], dict[str, str]]:
    f = survey.frames
    priors: dict[str, TelemetryPriors] = {}
    source: dict[str, str] = {}
    speed = _camera_speed(survey, res)
    overrides = dict(settings.clock_offsets)
    for uav, lg in logs.items():
        bTc = survey.bTp if uav == "measurement" else survey.bTq
        offset = overrides.get(uav, survey.telemetry_clock_offset_s.get(uav))
        if offset is not None:
            source[uav] = "configured"
        else:
            # Only the moving UAV's speed shows in |d qt/dt|: the measurement UAV while the
            # registration UAV hovers, and the other way round during hand-offs.
            moving = ~f.handoff if uav == "measurement" else f.handoff
            sig = np.where(moving, speed, np.nan)
            v_log = np.linalg.norm(lg.velocity_ned[:, :2], axis=1)
            step = 1.0 / survey.fps
            search = settings.clock_search_s  # a configured window wins
            if search is None:
                search = clock_search_window(
                    lg, f.time, settings.clock_span_margin_s, step, label=f"{uav} log"
                )
            est = estimate_clock_offset(lg.position_t, v_log, f.time, sig, search, step=step)
            offset = est.offset
            source[uav] = "estimated (ambiguous)" if est.ambiguous else "estimated"
            log.info(
                "%s telemetry clock offset %.3f s (%s, score %.3f)",
                uav,
                offset,
                source[uav],
                est.score,
            )
        priors[uav] = telemetry_priors(lg, f.time, offset, bTc, settings.telemetry_noise)
    return priors, source


def run_frontend(
    survey: Survey, settings: FrontendSettings, progress: Callable[[int], None] | None = None
) -> Measurements:
    """All front-end stages on a survey (pure apart from reading the telemetry logs)."""
    import time

    secs: dict[str, float] = {}
    t0 = time.perf_counter()
    f = survey.frames
    logs = _read_logs(survey, settings)  # a bad log fails here, not after the registrations
    rays = registration_rays(survey)
    n_chunks = -(-f.n // settings.tracking.chunk_frames)
    # one executor (one Dask cluster) for both registration passes
    with executor(settings.tracking.run_on(), n_chunks) as pool:
        raw = run_tracking(
            survey,
            rays,
            settings.lightsection,
            settings.registration,
            settings.tracking,
            progress,
            pool,
        )
        secs["registration_raw"] = time.perf_counter() - t0
        obs = observations_from_survey(f.lm_frame, f.lm_id, f.lm_corners, f.time)
        lm_rays = (
            marker_rays(obs.corners, survey.registration_camera)
            if len(obs.id)
            else np.zeros((0, 2))
        )
        stab = None
        stab_ok = np.zeros(f.n, dtype=bool)
        s_r, t_r = np.full(f.n, np.nan), np.full((f.n, 2), np.nan)
        if settings.stabilize:
            t1 = time.perf_counter()
            srays, stab_ok, s_r, t_r = _stabilization(survey, rays, obs, settings)
            stab = run_tracking(
                survey,
                srays,
                settings.lightsection,
                settings.registration,
                settings.tracking,
                progress,
                pool,
            )
            secs["registration_stabilized"] = time.perf_counter() - t1
        t2 = time.perf_counter()
        directions = {"raw": _windows(survey, raw, settings, pool)}
        if stab is not None:
            directions["stab"] = _windows(survey, stab, settings, pool)
        secs["directions"] = time.perf_counter() - t2
    if held := int(raw.held.sum()):
        log.info(
            "registration: %d of %d frames left the roll about the ring's axis free (a "
            "rotationally symmetric ring, e.g. a circular lining): the back-end takes it "
            "from the UAVs' gravity and odometry",
            held,
            f.n,
        )
    t3 = time.perf_counter()
    tele: dict[str, TelemetryPriors] = {}
    source: dict[str, str] = {}
    if logs:
        tele, source = _telemetry(survey, raw, settings, logs)
    secs["telemetry"] = time.perf_counter() - t3
    secs["total"] = time.perf_counter() - t0
    return Measurements(raw, stab, stab_ok, s_r, t_r, obs, lm_rays, directions, tele, source, secs)


def settings_from_config(cfg: FrontendConfig) -> FrontendSettings:
    """Unpack the `frontend` config section into plain settings (the core never sees config)."""
    from dataclasses import fields

    def pick(cls, src):  # type: ignore[no-untyped-def]
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in src.model_dump().items() if k in names})

    d = cfg.direction
    t = cfg.telemetry
    clocks = tuple(
        (k, v)
        for k, v in (
            ("measurement", t.clock_offset_s.measurement),
            ("registration", t.clock_offset_s.registration),
        )
        if v is not None
    )
    return FrontendSettings(
        lightsection=pick(LightSectionSettings, cfg.lightsection),
        registration=pick(RegistrationSettings, cfg.registration),
        tracking=TrackingSettings(
            **cfg.tracking.model_dump(), workers=cfg.workers, executor=executor_settings(cfg)
        ),
        direction=pick(DirectionSettings, d),
        stabilize=cfg.stabilization.enabled,
        stabilize_about=cfg.stabilization.about,
        max_ref_delay=cfg.stabilization.max_ref_delay,
        max_pairs_per_window=d.max_pairs_per_window,
        telemetry=t.enabled,
        telemetry_noise=TelemetryNoise(
            roll_pitch_noise_deg=t.roll_pitch_noise_deg,
            roll_pitch_bias_deg=t.roll_pitch_bias_deg,
            yaw_drift_deg_per_min=t.yaw_drift_deg_per_min,
            flow_velocity_noise_mps=t.flow_velocity_noise_mps,
            flow_scale_error=t.flow_scale_error,
            position_z_noise_m=t.range_noise_m,
            range_noise_m=t.range_noise_m,
        ),
        clock_offsets=clocks,
        clock_search_s=t.clock_offset_s.search_s,
        clock_span_margin_s=t.clock_offset_s.span_margin_s,
    )
