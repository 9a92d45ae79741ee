"""Sensor-level simulator of the two-UAV light-section survey.

It models sensors, never answers: it produces laser pixels in both cameras, ArUco corner pixels,
the measurement camera's detections of the checkpoint markers' origins and MAVLink telemetry
from true geometry plus sensor noise, and it writes the *assumed* calibration (true calibration
plus a configured error) into the manifest. Residual hardware errors drawn per seed
(`calibration_error.residual`: fisheye and registration-camera distortion, a conical laser
sheet, camera mounting, frame-time jitter) make the true sensors differ from what the survey
states in ways the solver's calibration model does not contain. No pose is ever
perturbed to imitate an estimation error; every downstream error comes from running the
estimators on these measurements. That holds for the faults too (`registration_camera.faults`,
off by default): on a fraction of frames the registration camera sees a second laser ring and
loses most of the true one, and the front-end's registration makes of it what it makes.

Time line of one survey (camera clock, frame i at t = i / fps):
    cycle c: settle (both hover) | measure (measurement UAV flies L m) | settle
    hand-off c -> c+1: measurement UAV hovers, registration UAV moves L m forward
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import cast

import numpy as np
from numpy.typing import NDArray

from .. import geometry as geo
from ..cameras import FisheyeCamera, PinholeCamera, fisheye_focal_for_fov, pinhole_focal_for_hfov
from ..config import SimulationConfig, WanderConfig
from ..errors import TunnelgraphError
from ..frontend.distributed import ExecutorSettings, run_ordered
from ..io.tlog import TelemetryLog, tlog_bytes
from ..records import (
    CheckpointDetections,
    CycleInfo,
    Frames,
    LaserPlane,
    MarkerDetections,
    Survey,
    Truth,
    csr,
)
from ..tunnel import (
    Alignment,
    Bump,
    Tunnel,
    cast_rays,
    design_profile,
    line_of_sight_clear,
)

log = logging.getLogger(__name__)
Array = NDArray[np.float64]
CHUNK = 128  # frames per work unit; fixed so results do not depend on the worker count

# Camera axes (x right, y down, z forward) expressed in the body frame FRD.
B_R_CAM = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def world_R_ned(heading: float) -> Array:
    """wRn: NED axes in the world frame (x along the tunnel, y left, z up).

    The tunnel axis points at NED heading `heading` (rad, clockwise from north).
    """
    c, s = np.cos(heading), np.sin(heading)
    nRw = np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])
    return nRw.T


# --- building blocks from the config -----------------------------------------------------------


def build_tunnel(cfg: SimulationConfig) -> Tunnel:
    """The true lining from the config."""
    p = cfg.tunnel.profile
    prof = design_profile(p.kind, p.width, p.height, p.diameter, p.path, p.samples)
    bumps = tuple(
        Bump(d.chainage, np.deg2rad(d.angle_deg), d.amplitude, d.sigma_axial, d.sigma_arc)
        for d in cfg.tunnel.deformations
    )
    a = cfg.tunnel.alignment
    return Tunnel(prof, Alignment(a.radius, a.grade), cfg.tunnel.length, bumps)


@dataclass(frozen=True)
class ResidualErrors:
    """The residual errors drawn for one survey (`calibration_error.residual`; all zero when
    off). Pixel-model errors enter the *assumed* cameras, like `calibration_error`; the cone,
    the mounting errors and the jitter are properties of the *true* hardware that no assumed
    value can express."""

    fisheye_k1: float = 0.0
    fisheye_cx_px: float = 0.0
    fisheye_cy_px: float = 0.0
    registration_focal_rel: float = 0.0
    registration_k1: float = 0.0
    laser_cone_deg: float = 0.0  # > 0: the sheet leans forward (+z) away from the axis
    mount_p: tuple[float, ...] = (0.0,) * 6  # rotation vector (deg, 3), translation (m, 3)
    mount_q: tuple[float, ...] = (0.0,) * 6
    jitter_sigma_s: float = 0.0

    def as_dict(self) -> dict[str, float | list[float]]:
        return {k: (list(v) if isinstance(v, tuple) else float(v)) for k, v in vars(self).items()}


RESIDUAL_EDGE_THETA_DEG = 80.0  # where `fisheye_edge_px` is counted


def draw_residual_errors(cfg: SimulationConfig) -> ResidualErrors:
    """One survey's residual errors from `cfg.seed` (their own random stream)."""
    r = cfg.calibration_error.residual
    if not r.enabled:
        return ResidualErrors()
    rng = np.random.default_rng([cfg.seed, 7000])
    z = rng.standard_normal(18)
    m, q = cfg.measurement_camera, cfg.registration_camera
    fx = m.fx or fisheye_focal_for_fov(m.width, m.height, m.fov_deg, m.k)
    theta = np.deg2rad(RESIDUAL_EDGE_THETA_DEG)
    fq = q.fx or pinhole_focal_for_hfov(q.width, q.hfov_deg)
    x_edge = 0.5 * q.width / fq  # normalised radius of the image's side edge

    def mount(zz: Array) -> tuple[float, ...]:
        return tuple(float(x) for x in (*(r.mounting_deg * zz[:3]), *(r.mounting_m * zz[3:])))

    return ResidualErrors(
        fisheye_k1=float(r.fisheye_edge_px * z[0] / (fx * theta**3)),
        fisheye_cx_px=float(r.fisheye_principal_point_px * z[1]),
        fisheye_cy_px=float(r.fisheye_principal_point_px * z[2]),
        registration_focal_rel=float(r.registration_focal_rel * z[3]),
        registration_k1=float(r.registration_edge_px * z[4] / (fq * x_edge**3)),
        laser_cone_deg=float(r.laser_cone_deg * z[5]),
        mount_p=mount(z[6:12]),
        mount_q=mount(z[12:18]),
        jitter_sigma_s=float(r.frame_time_jitter_s),
    )


def frame_time_jitter(cfg: SimulationConfig, n: int, stream: int = 0) -> Array:
    """(n,) true exposure time minus time stamp of frames 0..n-1 (s): the residual jitter on
    its own random stream per camera (`stream`), clipped to 0.4 frame so frames keep their
    order."""
    sigma = draw_residual_errors(cfg).jitter_sigma_s
    if sigma == 0:
        return np.zeros(n)
    z = np.random.default_rng([cfg.seed, 7001, stream]).standard_normal(n)
    lim = 0.4 / cfg.measurement_camera.fps
    return np.clip(sigma * z, -lim, lim)


def build_cameras(
    cfg: SimulationConfig,
) -> tuple[FisheyeCamera, FisheyeCamera, PinholeCamera, PinholeCamera]:
    """(true fisheye, assumed fisheye, true pinhole, assumed pinhole)."""
    res = draw_residual_errors(cfg)
    m = cfg.measurement_camera
    fx = m.fx or fisheye_focal_for_fov(m.width, m.height, m.fov_deg, m.k)
    cx, cy = (m.width - 1) / 2.0, (m.height - 1) / 2.0
    p_true = FisheyeCamera(m.width, m.height, fx, fx, cx, cy, m.k, m.fov_deg)
    e = cfg.calibration_error.measurement
    k_as = (m.k[0] + e.k1 + res.fisheye_k1, m.k[1], m.k[2], m.k[3])
    p_as = FisheyeCamera(
        m.width,
        m.height,
        fx * (1 + e.focal_rel),
        fx * (1 + e.focal_rel),
        cx + e.cx_px + res.fisheye_cx_px,
        cy + e.cy_px + res.fisheye_cy_px,
        k_as,
        m.fov_deg,
    )
    r = cfg.registration_camera
    fq = r.fx or pinhole_focal_for_hfov(r.width, r.hfov_deg)
    qcx, qcy = (r.width - 1) / 2.0, (r.height - 1) / 2.0
    q_true = PinholeCamera(r.width, r.height, fq, fq, qcx, qcy, r.dist)
    eq = cfg.calibration_error.registration
    dist_as = (r.dist[0] + eq.k1 + res.registration_k1, *r.dist[1:])
    fq_as = fq * (1 + eq.focal_rel) * (1 + res.registration_focal_rel)
    q_as = PinholeCamera(r.width, r.height, fq_as, fq_as, qcx, qcy, dist_as)  # type: ignore[arg-type]
    return p_true, p_as, q_true, q_as


@dataclass(frozen=True)
class LaserCone(LaserPlane):
    """The true laser sheet: a shallow cone about the plane's normal through the emitter at
    offset * normal, its rays leaning `cone_deg` out of the plane (0: the plane itself).
    Simulator only; a survey's assumed laser is always a plane."""

    cone_deg: float = 0.0


def build_lasers(cfg: SimulationConfig) -> tuple[LaserCone, LaserPlane]:
    """(true, assumed) laser sheets in the measurement-camera frame.

    The true sheet is z = offset, bent into a cone by the residual error; the assumed plane is
    tilted and shifted by the configured error.
    """
    cone = draw_residual_errors(cfg).laser_cone_deg
    true = LaserCone((0.0, 0.0, 1.0), cfg.laser.offset_m, cone)
    e = cfg.calibration_error.laser
    n = geo.rot_x(np.deg2rad(e.tilt_x_deg)) @ geo.rot_y(np.deg2rad(e.tilt_y_deg)) @ [0, 0, 1.0]
    assumed = LaserPlane(tuple(float(x) for x in n), cfg.laser.offset_m + e.offset_m)  # type: ignore[arg-type]
    return true, assumed


def body_T_cameras(cfg: SimulationConfig) -> tuple[Array, Array]:
    """bTp and bTq: the cameras' design poses in their UAV body frames (FRD), as a survey
    states them."""
    bTp = geo.make_pose(B_R_CAM, cfg.measurement_camera.lever_arm_m)
    pitch = np.deg2rad(cfg.registration_camera.pitch_deg)
    # Pitching up turns the optical axis towards the camera's -y (image up).
    bTq = geo.make_pose(B_R_CAM @ geo.rot_x(pitch), (0.1, 0.0, 0.05))
    return bTp, bTq


def true_body_T_cameras(cfg: SimulationConfig) -> tuple[Array, Array]:
    """bTp and bTq as mounted: the design poses with the residual mounting error (camera
    frame) applied."""
    bTp, bTq = body_T_cameras(cfg)
    res = draw_residual_errors(cfg)

    def err(m: tuple[float, ...]) -> Array:
        return geo.make_pose(geo.exp_so3(np.deg2rad(np.asarray(m[:3]))), np.asarray(m[3:]))

    return bTp @ err(res.mount_p), bTq @ err(res.mount_q)


# --- smooth random processes -------------------------------------------------------------------


@dataclass(frozen=True)
class Wander:
    """Smooth stationary random process: sum of sinusoids drawn from an Ornstein-Uhlenbeck
    (Lorentzian) spectrum, band-limited to `f_max` Hz, plus an optional fixed oscillation.

    Evaluates exactly at any time, so positions and velocities are consistent at every rate.
    """

    amp: Array  # (dims, K)
    freq: Array  # (dims, K) Hz
    phase: Array  # (dims, K)

    @staticmethod
    def draw(
        rng: np.random.Generator,
        dims: int,
        sigma: Array | float,
        tau: float,
        osc_amp: float = 0.0,
        osc_period: float = 1.0,
        k: int = 24,
        f_max: float = 1.0,
    ) -> Wander:
        sigma = np.broadcast_to(np.asarray(sigma, dtype=float), (dims,))
        # Inverse CDF of the Lorentzian |f| spectrum 1 / (1 + (2 pi f tau)^2), truncated at f_max.
        umax = np.arctan(2 * np.pi * f_max * tau)
        f = np.tan(rng.uniform(0, umax, (dims, k))) / (2 * np.pi * tau)
        phase = rng.uniform(0, 2 * np.pi, (dims, k))
        amp = np.sqrt(2.0 / k) * sigma[:, None] * np.ones((dims, k))
        if osc_amp > 0:
            f = np.concatenate([f, np.full((dims, 1), 1.0 / osc_period)], axis=1)
            phase = np.concatenate([phase, rng.uniform(0, 2 * np.pi, (dims, 1))], axis=1)
            amp = np.concatenate([amp, np.full((dims, 1), osc_amp)], axis=1)
        return Wander(amp, f, phase)

    def __call__(self, t: Array) -> Array:
        """Values (len(t), dims)."""
        t = np.asarray(t, dtype=float)
        arg = 2 * np.pi * self.freq[None] * t[:, None, None] + self.phase[None]
        return np.sum(self.amp[None] * np.cos(arg), axis=-1)


def _smoothstep(x: Array) -> Array:
    """0 -> 1 with zero velocity at both ends (x - sin(2 pi x) / 2 pi)."""
    x = np.clip(x, 0.0, 1.0)
    return x - np.sin(2 * np.pi * x) / (2 * np.pi)


# --- time line ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Timeline:
    """Phase boundaries (camera clock, s) and the per-frame labels."""

    duration: float
    cycle_starts: Array  # (C,) start of each cycle (its first settle)
    move_starts: Array  # (C,)
    move_ends: Array  # (C,)
    handoff_starts: Array  # (C-1,)
    handoff_ends: Array  # (C-1,)
    cycle_lengths: Array  # (C,) metres flown in each cycle


def plan_timeline(cfg: SimulationConfig) -> Timeline:
    """Cycle, move and hand-off times for the configured survey."""
    fl = cfg.flight
    n = int(np.ceil(cfg.tunnel.length / fl.cycle_length_m - 1e-9))
    lengths = np.full(n, fl.cycle_length_m)
    lengths[-1] = cfg.tunnel.length - fl.cycle_length_m * (n - 1)
    t, starts, ms, me, hs, he = 0.0, [], [], [], [], []
    for c in range(n):
        starts.append(t)
        ms.append(t + fl.settle_s)
        t = ms[-1] + lengths[c] / fl.mean_speed_mps
        me.append(t)
        t += fl.settle_s
        if c < n - 1:
            hs.append(t)
            t += fl.handoff_s
            he.append(t)
    return Timeline(
        t, np.array(starts), np.array(ms), np.array(me), np.array(hs), np.array(he), lengths
    )


def frame_labels(
    tl: Timeline, times: Array
) -> tuple[NDArray[np.int32], NDArray[np.int32], NDArray[np.bool_]]:
    """(cycle 1-based, section 1-based or 0 in hand-offs, hand-off flag) per frame time."""
    cycle = np.searchsorted(tl.cycle_starts, times, side="right").astype(np.int32)
    handoff = np.zeros(times.shape, dtype=bool)
    for a, b in zip(tl.handoff_starts, tl.handoff_ends, strict=True):
        handoff |= (times >= a) & (times < b)
    # Hand-off frames belong to the cycle the registration UAV is moving to.
    cycle = np.where(handoff, cycle + 1, cycle).astype(np.int32)
    section = np.zeros(times.shape, dtype=np.int32)
    for c in np.unique(cycle):
        idx = np.flatnonzero((cycle == c) & ~handoff)
        section[idx] = np.arange(1, idx.size + 1)
    return cycle, section, handoff


# --- motion ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Motion:
    """Callable true trajectories of both UAV bodies: wTb(t) for any camera-clock times."""

    measurement: Callable[[Array], Array]
    registration: Callable[[Array], Array]


def _body_pose(
    tunnel: Tunnel,
    heading_ned: float,
    s: Array,
    u: Array,
    v: Array,
    yaw_world: Array,
    rpy_wander: Array,
) -> Array:
    """wTb from section coordinates, world heading of the nose and attitude wander (rad)."""
    p = tunnel.alignment.section_to_world(s, u, v)
    wRn = world_R_ned(heading_ned)
    yaw_ned = heading_ned - yaw_world + rpy_wander[:, 2]  # NED yaw is clockwise
    nRb = geo.rpy_to_matrix(rpy_wander[:, 0], rpy_wander[:, 1], yaw_ned)
    return geo.make_pose(wRn @ nRb, p)


def build_motion(cfg: SimulationConfig, tunnel: Tunnel, tl: Timeline) -> Motion:
    """True motion of both UAVs (smooth, deterministic for the seed)."""
    rng = np.random.default_rng([cfg.seed, 1])
    fl = cfg.flight
    heading = np.deg2rad(cfg.telemetry.tunnel_heading_deg)
    ring_ahead = cfg.measurement_camera.lever_arm_m[0] + cfg.laser.offset_m
    s0 = fl.start_chainage_m
    cyc_start_s = s0 + np.concatenate([[0.0], np.cumsum(tl.cycle_lengths)])  # ring chainage

    def wander(w: WanderConfig) -> tuple[Wander, Wander]:
        pos = Wander.draw(
            rng, 3, w.position_sigma_m, w.position_tau_s, w.oscillation_m, w.oscillation_period_s
        )
        sig = np.deg2rad([w.roll_pitch_sigma_deg, w.roll_pitch_sigma_deg, w.yaw_sigma_deg])
        att = Wander.draw(rng, 3, sig, w.attitude_tau_s)
        return pos, att

    m_pos, m_att = wander(fl.measurement.wander)
    r_pos, r_att = wander(fl.registration.drift)

    def ring_chainage(t: Array) -> Array:
        s = np.full(t.shape, cyc_start_s[0])
        for c in range(len(tl.cycle_starts)):
            frac = (t - tl.move_starts[c]) / (tl.move_ends[c] - tl.move_starts[c])
            s = np.where(
                t >= tl.move_starts[c], cyc_start_s[c] + tl.cycle_lengths[c] * _smoothstep(frac), s
            )
        return s

    def measurement(t: Array) -> Array:
        t = np.asarray(t, dtype=float)
        w = m_pos(t)
        s = ring_chainage(t) - ring_ahead + w[:, 0]
        yaw = tunnel.alignment.heading(s)
        return _body_pose(
            tunnel,
            heading,
            s,
            fl.measurement.lateral_m + w[:, 1],
            fl.measurement.height_m + w[:, 2],
            yaw,
            m_att(t),
        )

    stations = cyc_start_s[:-1] - fl.registration.standoff_m  # hover chainage per cycle
    aims = cyc_start_s[:-1] + 0.5 * tl.cycle_lengths  # ring chainage the camera points at

    def aim_yaw(s_station: Array, s_aim: Array) -> Array:
        a = tunnel.alignment.section_to_world(s_station, fl.registration.lateral_m, 0.0)
        b = tunnel.alignment.section_to_world(s_aim, 0.0, 0.0)
        return np.arctan2(b[..., 1] - a[..., 1], b[..., 0] - a[..., 0])

    def registration(t: Array) -> Array:
        t = np.asarray(t, dtype=float)
        s = np.full(t.shape, stations[0])
        aim = np.full(t.shape, aims[0])
        for c in range(len(tl.handoff_starts)):
            frac = _smoothstep(
                (t - tl.handoff_starts[c]) / (tl.handoff_ends[c] - tl.handoff_starts[c])
            )
            moving = t >= tl.handoff_starts[c]
            s = np.where(moving, stations[c] + frac * (stations[c + 1] - stations[c]), s)
            aim = np.where(moving, aims[c] + frac * (aims[c + 1] - aims[c]), aim)
        w = r_pos(t)
        yaw = aim_yaw(s, aim)
        return _body_pose(
            tunnel,
            heading,
            s + w[:, 0],
            fl.registration.lateral_m + w[:, 1],
            fl.registration.height_m + w[:, 2],
            yaw,
            r_att(t),
        )

    return Motion(measurement, registration)


# --- per-frame sensor models -------------------------------------------------------------------


@dataclass(frozen=True)
class ChunkJob:
    """Everything one worker needs to simulate the laser observations of a run of frames."""

    index: int
    seed: int
    tunnel: Tunnel
    p_cam: FisheyeCamera
    q_cam: PinholeCamera
    laser: LaserPlane
    wTp: Array  # (n, 4, 4)
    wTq: Array  # (n, 4, 4)
    laser_on: NDArray[np.bool_]
    points_per_ring: int
    p_noise: float
    q_noise: float
    p_spurious: float
    q_spurious: float
    body_sectors: Array  # (S, 2) centre, half-width in rad
    occ_rate: float
    occ_min: float
    occ_max: float
    faults: FaultPlan | None = None  # this chunk's rows of the survey's fault plan


@dataclass(frozen=True)
class FaultPlan:
    """Which frames carry a registration-camera fault and what it is (`FaultConfig`), per
    frame: the second ring's emitter offset in P (m) and the hidden arc of the true ring
    (centre, half-width, rad of ring angle)."""

    faulty: NDArray[np.bool_]  # (n,)
    ghost_p: Array  # (n, 3) emitter offset of the second ring in P (m)
    occluded: Array  # (n, 2) centre, half-width (rad)
    ghost_visible: float

    def rows(self, a: int, b: int) -> FaultPlan:
        return FaultPlan(
            self.faulty[a:b], self.ghost_p[a:b], self.occluded[a:b], self.ghost_visible
        )


def plan_faults(cfg: SimulationConfig, n: int, laser_on: NDArray[np.bool_]) -> FaultPlan | None:
    """The survey's fault plan (None when faults are off): bursts of `burst_frames` frames,
    each faulty with probability `fraction`, drawn on their own random stream; frames with the
    laser off carry none."""
    fc = cfg.registration_camera.faults
    if fc.fraction <= 0:
        return None
    rng = np.random.default_rng([cfg.seed, 20])
    bursts = -(-n // fc.burst_frames)
    hit = rng.uniform(size=bursts) < fc.fraction
    axial = rng.uniform(*fc.ghost_axial_m, bursts) * rng.choice([-1.0, 1.0], bursts)
    ang = rng.uniform(0, 2 * np.pi, bursts)
    lat = fc.ghost_lateral_m * np.sqrt(rng.uniform(size=bursts))
    ghost = np.stack([lat * np.cos(ang), lat * np.sin(ang), axial], axis=1)
    occ = np.stack(
        [
            rng.uniform(0, 2 * np.pi, bursts),
            0.5 * np.deg2rad(rng.uniform(*fc.occluded_deg, bursts)),
        ],
        axis=1,
    )
    idx = np.arange(n) // fc.burst_frames
    return FaultPlan(hit[idx] & laser_on, ghost[idx], occ[idx], fc.ghost_visible)


def laser_rays(plane: LaserPlane, phi: Array) -> tuple[Array, Array]:
    """Emitter origin (3,) and unit emission directions (..., 3) in the camera frame (leaning
    out of the plane by a `LaserCone`'s angle)."""
    n = np.asarray(plane.normal, dtype=float)
    e1 = np.cross([0.0, 1.0, 0.0], n)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    dirs = np.cos(phi)[..., None] * e1 + np.sin(phi)[..., None] * e2
    cone = np.deg2rad(getattr(plane, "cone_deg", 0.0))
    if cone:
        dirs = np.cos(cone) * dirs + np.sin(cone) * n
    return plane.offset * n, dirs


def ring_world(tunnel: Tunnel, wTp: Array, plane: LaserPlane, phi: Array) -> Array:
    """World points (n, m, 3) where the laser rays at angles phi (n, m) meet the lining."""
    o_p, d_p = laser_rays(plane, phi)
    R, t = wTp[:, :3, :3], wTp[:, :3, 3]
    o_w = np.einsum("nij,j->ni", R, o_p) + t
    d_w = np.einsum("nij,nmj->nmi", R, d_p)
    o_all = np.broadcast_to(o_w[:, None, :], d_w.shape).reshape(-1, 3)
    dist = cast_rays(tunnel, o_all, d_w.reshape(-1, 3))
    return (o_all + dist[:, None] * d_w.reshape(-1, 3)).reshape(d_w.shape)


def _ring_angles(rng: np.random.Generator, n: int, m: int) -> Array:
    """Uniform emission angles with a random phase per frame (no fixed correspondences)."""
    return 2 * np.pi * (np.arange(m)[None, :] + rng.uniform(0, 1, (n, 1))) / m


def _raster_sort(px: Array) -> Array:
    """Order pixels as a line scan would find them (by row, then column)."""
    return px[np.lexsort((px[:, 0], np.round(px[:, 1])))] if len(px) else px


def _spurious(rng: np.random.Generator, mean: float, w: int, h: int, radius: float | None) -> Array:
    k = rng.poisson(mean)
    uv = rng.uniform([-0.5, -0.5], [w - 0.5, h - 0.5], (k, 2))
    if radius is not None:  # fisheye: only inside the image circle
        c = np.array([(w - 1) / 2, (h - 1) / 2])
        uv = uv[np.linalg.norm(uv - c, axis=1) < radius]
    return uv


def _fault_pixels(job: ChunkJob, i: int, uv: Array, phi: Array, rng: np.random.Generator) -> Array:
    """Registration-camera pixels of frame i with its fault: the true ring's pixels `uv` (at
    ring angles `phi`) less the hidden arc, plus the second ring's pixels (noisy, in view,
    line of sight clear)."""
    assert job.faults is not None
    f = job.faults
    centre, half = f.occluded[i]
    uv = uv[np.abs(np.angle(np.exp(1j * (phi - centre)))) > half]
    m = job.points_per_ring
    g_phi = _ring_angles(rng, 1, m)
    g_phi = g_phi[:, rng.uniform(size=m) < f.ghost_visible]
    wTe = job.wTp[i : i + 1] @ geo.make_pose(np.eye(3), f.ghost_p[i])
    g_world = ring_world(job.tunnel, wTe, job.laser, g_phi)[0]
    qc = job.q_cam
    g_q = geo.transform_points(geo.invert_pose(job.wTq[i]), g_world)
    g_uv, ok = qc.project(g_q)
    ok &= np.isfinite(g_q).all(axis=1)
    if np.any(ok):
        vis = line_of_sight_clear(job.tunnel, job.wTq[i, :3, 3], g_world[ok])
        ok[np.flatnonzero(ok)[~vis]] = False
    g_uv = g_uv[ok] + rng.normal(0.0, job.q_noise, (int(ok.sum()), 2))
    return np.vstack([uv, g_uv])


def simulate_chunk(job: ChunkJob) -> tuple[list[Array], list[Array], list[Array]]:
    """Laser pixels of both cameras for one chunk: lists of (k, 2) per frame, plus the true
    (noise-free, unclipped) ring points of the measurement camera in its frame for tests."""
    rng = np.random.default_rng([job.seed, 1000 + job.index])
    frng = np.random.default_rng([job.seed, 3000 + job.index])  # faults: their own stream
    n, m = job.wTp.shape[0], job.points_per_ring
    p_ring = ring_world(job.tunnel, job.wTp, job.laser, _ring_angles(rng, n, m))
    q_phi = _ring_angles(rng, n, m)
    q_ring = ring_world(job.tunnel, job.wTp, job.laser, q_phi)
    pTw = geo.invert_pose(job.wTp)
    qTw = geo.invert_pose(job.wTq)
    p_out, q_out, p_true = [], [], []
    pc = job.p_cam
    for i in range(n):
        # Measurement camera: project, clip to FOV/image and body occlusion, add noise.
        p_pts = geo.transform_points(pTw[i], p_ring[i])
        p_true.append(p_pts)
        if job.laser_on[i]:
            uv, ok = pc.project(p_pts)
            ok &= np.isfinite(p_pts).all(axis=1)
            az = np.arctan2(uv[:, 1] - pc.cy, uv[:, 0] - pc.cx)
            for centre, half in job.body_sectors:
                ok &= np.abs(np.angle(np.exp(1j * (az - centre)))) > half
            uv = uv[ok] + rng.normal(0.0, job.p_noise, (int(ok.sum()), 2))
        else:
            uv = np.zeros((0, 2))
        spur = _spurious(
            rng, job.p_spurious * m, pc.width, pc.height, 0.5 * min(pc.width, pc.height)
        )
        p_out.append(_raster_sort(np.vstack([uv, spur])))
        # Registration camera: the same light seen from behind, with its own sampling.
        qc = job.q_cam
        if job.laser_on[i]:
            q_pts = geo.transform_points(qTw[i], q_ring[i])
            uv, ok = qc.project(q_pts)
            ok &= np.isfinite(q_pts).all(axis=1)
            for _ in range(rng.poisson(job.occ_rate)):
                centre = rng.uniform(0, 2 * np.pi)
                half = 0.5 * rng.uniform(job.occ_min, job.occ_max)
                ok &= np.abs(np.angle(np.exp(1j * (q_phi[i] - centre)))) > half
            if np.any(ok):
                eye = job.wTq[i, :3, 3]
                vis = line_of_sight_clear(job.tunnel, eye, q_ring[i][ok])
                ok[np.flatnonzero(ok)[~vis]] = False
            uv = uv[ok] + rng.normal(0.0, job.q_noise, (int(ok.sum()), 2))
            n_true = len(uv)
            if job.faults is not None and job.faults.faulty[i]:
                uv = _fault_pixels(job, i, uv, q_phi[i][ok], frng)
        else:
            uv, n_true = np.zeros((0, 2)), 0
        spur = _spurious(rng, job.q_spurious * max(n_true, m // 4), qc.width, qc.height, None)
        q_out.append(_raster_sort(np.vstack([uv, spur])))
    return p_out, q_out, p_true


# --- landmarks and checkpoints -----------------------------------------------------------------


def place_landmarks(
    cfg: SimulationConfig, tunnel: Tunnel, tl: Timeline
) -> tuple[NDArray[np.int32], Array, Array]:
    """(ids, wTm (L,4,4), corners (L,4,3)) of the AR landmarks, `per_cycle` ahead of each hover."""
    lm = cfg.landmarks
    fl = cfg.flight
    starts = fl.start_chainage_m + np.concatenate([[0.0], np.cumsum(tl.cycle_lengths)[:-1]])
    stations = starts - fl.registration.standoff_m
    ids, poses = [], []
    for c, st in enumerate(stations):
        for j in range(lm.per_cycle):
            ang = np.deg2rad(lm.angles_deg[j % len(lm.angles_deg)])
            poses.append(tunnel.surface_frame(st + lm.ahead_m, ang))
            ids.append(c * lm.per_cycle + j)
    h = lm.size_m / 2
    # ArUco corner order in the marker frame (x right, y up, z towards the viewer).
    local = np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])
    wTm = np.array(poses).reshape(-1, 4, 4)
    corners = geo.transform_points(wTm, np.broadcast_to(local, (len(ids), 4, 3)))
    return np.array(ids, dtype=np.int32), wTm, corners


def observe_landmarks(
    cfg: SimulationConfig,
    tunnel: Tunnel,
    q_cam: PinholeCamera,
    wTq: Array,
    ids: NDArray[np.int32],
    wTm: Array,
    corners: Array,
) -> tuple[NDArray[np.int32], NDArray[np.int32], NDArray[np.float32]]:
    """ArUco detections (frame, id, corner pixels (K,4,2)) in the registration camera.

    A marker is detected when it faces the camera, all four corners project inside the image,
    its shortest projected side is at least `min_side_px`, the line of sight is clear, and a
    draw against `detection_rate` succeeds; corners get Gaussian noise.
    """
    rng = np.random.default_rng([cfg.seed, 3])
    return _marker_detections(cfg, tunnel, q_cam, wTq, ids, wTm, corners, rng)


def observe_landmarks_fisheye(
    cfg: SimulationConfig,
    tunnel: Tunnel,
    p_cam: FisheyeCamera,
    wTp: Array,
    ids: NDArray[np.int32],
    wTm: Array,
    corners: Array,
    sectors: Array,
) -> tuple[NDArray[np.int32], NDArray[np.int32], NDArray[np.float32]]:
    """ArUco detections (frame, id, corner pixels (K,4,2)) of the landmarks in the measurement
    fisheye, by `observe_landmarks`' rules plus the UAV's arm sectors, on their own random
    stream ([seed, 5]); sorted by frame, then id. Empty when `landmarks.measurement_camera` is
    false."""
    if not cfg.landmarks.measurement_camera or len(ids) == 0:
        return np.zeros(0, np.int32), np.zeros(0, np.int32), np.zeros((0, 4, 2), np.float32)
    rng = np.random.default_rng([cfg.seed, 5])
    return _marker_detections(cfg, tunnel, p_cam, wTp, ids, wTm, corners, rng, sectors)


def _marker_detections(
    cfg: SimulationConfig,
    tunnel: Tunnel,
    cam: PinholeCamera | FisheyeCamera,
    wTc: Array,
    ids: NDArray[np.int32],
    wTm: Array,
    corners: Array,
    rng: np.random.Generator,
    sectors: Array | None = None,
) -> tuple[NDArray[np.int32], NDArray[np.int32], NDArray[np.float32]]:
    """The detections of `observe_landmarks` in camera `cam` at poses wTc (F, 4, 4); with
    `sectors` (S, 2: centre, half-width, rad of image azimuth) corners behind the UAV's arms
    are not seen. Frame-major order (sorted by frame, then marker)."""
    lm = cfg.landmarks
    n = wTc.shape[0]
    cTw = geo.invert_pose(wTc)
    eye = wTc[:, :3, 3]
    found = np.zeros((n, len(ids)), dtype=bool)
    uv_all = np.zeros((n, len(ids), 4, 2))
    for j in range(len(ids)):
        facing = (eye - wTm[j, :3, 3]) @ wTm[j, :3, 2] > 0
        c_c = geo.transform_points(cTw, np.broadcast_to(corners[j], (n, 4, 3)))
        uv, ok = cam.project(c_c.reshape(-1, 3))
        if sectors is not None:
            az = np.arctan2(uv[:, 1] - cam.cy, uv[:, 0] - cam.cx)
            for centre, half in sectors:
                ok &= np.abs(np.angle(np.exp(1j * (az - centre)))) > half
        uv, ok = uv.reshape(n, 4, 2), cast(NDArray[np.bool_], ok.reshape(n, 4).all(axis=1))
        side = np.linalg.norm(uv - np.roll(uv, -1, axis=1), axis=2).min(axis=1)
        ok &= facing & (side >= lm.min_side_px)
        for i in np.flatnonzero(ok):
            ok[i] = line_of_sight_clear(tunnel, eye[i], corners[j]).all()
        found[:, j] = ok
        uv_all[:, j] = uv
    found &= rng.uniform(size=found.shape) <= lm.detection_rate
    fi, lj = np.nonzero(found)
    noisy = uv_all[fi, lj] + rng.normal(0, lm.corner_noise_px, (len(fi), 4, 2))
    return fi.astype(np.int32), ids[lj].astype(np.int32), noisy.astype(np.float32)


def place_checkpoints(cfg: SimulationConfig, tunnel: Tunnel) -> tuple[Array, Array]:
    """(chainages (K,), points (K, A, 3)) of the evaluation markers on the true lining."""
    ck = cfg.checkpoints
    s_end = cfg.flight.start_chainage_m + cfg.tunnel.length
    count = ck.count or int(np.floor((s_end - ck.start_m) / ck.spacing_m + 1e-9)) + 1
    s = ck.start_m + ck.spacing_m * np.arange(count)
    ang = np.deg2rad(ck.angles_deg)
    pts = tunnel.surface_point(s[:, None], ang[None, :])
    return cast(Array, s), pts


def observe_checkpoints(
    cfg: SimulationConfig,
    tunnel: Tunnel,
    p_cam: FisheyeCamera,
    laser: LaserPlane,
    wTp: Array,
    points: Array,
    sectors: Array,
) -> tuple[NDArray[np.int32], NDArray[np.int32], NDArray[np.float32]]:
    """The measurement camera's detections of the checkpoint markers' origins.

    Returns (frame (K,), id (K,), pixel (K, 2)), sorted by frame then id; id = section * A +
    marker into `points` (S, A, 3) (world, on the lining). A marker is detected in the frames
    whose TRUE laser plane passes within `checkpoints.detection.window_m` of it (the paper picks
    the frame where the laser crosses the marker), when it projects through the TRUE fisheye
    inside the field of view and the image, outside the UAV's arm sectors, with a clear line of
    sight; its true pixel gets Gaussian noise of `pixel_noise_px` per axis, drawn on its own
    random stream ([seed, 4]) in output order, so the detections are deterministic per seed.
    Empty when `checkpoints.detection.enabled` is false.
    """
    det = cfg.checkpoints.detection
    x = np.asarray(points, float).reshape(-1, 3)
    if not det.enabled or x.shape[0] == 0:
        return np.zeros(0, np.int32), np.zeros(0, np.int32), np.zeros((0, 2), np.float32)
    rng = np.random.default_rng([cfg.seed, 4])
    pTw = geo.invert_pose(wTp)
    n = np.asarray(laser.normal, float)
    fi, ji, uvs = [], [], []
    for j in range(x.shape[0]):
        x_p = geo.transform_points(pTw, x[j][None, :])[:, 0]  # (F, 3) marker in each P
        near = np.flatnonzero(np.abs(x_p @ n - laser.offset) <= det.window_m)
        if near.size == 0:
            continue
        uv, ok = p_cam.project(x_p[near])
        az = np.arctan2(uv[:, 1] - p_cam.cy, uv[:, 0] - p_cam.cx)
        for centre, half in sectors:
            ok &= np.abs(np.angle(np.exp(1j * (az - centre)))) > half
        if np.any(ok):
            clear = line_of_sight_clear(
                tunnel, wTp[near[ok], :3, 3], np.broadcast_to(x[j], (int(ok.sum()), 3))
            )
            ok[np.flatnonzero(ok)[~clear]] = False
        fi.append(near[ok])
        ji.append(np.full(int(ok.sum()), j))
        uvs.append(uv[ok])
    if not fi:
        return np.zeros(0, np.int32), np.zeros(0, np.int32), np.zeros((0, 2), np.float32)
    f, i, uv = np.concatenate(fi), np.concatenate(ji), np.concatenate(uvs)
    order = np.lexsort((i, f))
    f, i, uv = f[order], i[order], uv[order]
    uv = uv + rng.normal(0.0, det.pixel_noise_px, uv.shape)
    return f.astype(np.int32), i.astype(np.int32), uv.astype(np.float32)


# --- telemetry ---------------------------------------------------------------------------------


def _body_rates(wTb: Callable[[Array], Array], t: Array, h: float = 1e-3) -> Array:
    """Body angular rates (N, 3) rad/s by a central difference of the true attitude."""
    Ra, Rb = wTb(t - h)[:, :3, :3], wTb(t + h)[:, :3, :3]
    return geo.log_so3(np.swapaxes(Ra, -1, -2) @ Rb) / (2 * h)


def simulate_telemetry(
    cfg: SimulationConfig,
    tunnel: Tunnel,
    wTb: Callable[[Array], Array],
    duration: float,
    clock_offset: float,
    system_id: int,
    stream: int,
) -> TelemetryLog:
    """One UAV's autopilot log: attitude with yaw drift, optical-flow odometry, rangefinder.

    Boot-clock time = camera time + clock_offset. The log covers the camera recording plus 5 s
    on either side.
    """
    tc = cfg.telemetry
    rng = np.random.default_rng([cfg.seed, 10 + stream])
    heading = np.deg2rad(tc.tunnel_heading_deg)
    nRw = world_R_ned(heading).T

    def grid(rate: float) -> Array:
        t0 = np.ceil((clock_offset - 5.0) * rate) / rate
        return np.arange(t0, clock_offset + duration + 5.0, 1.0 / rate)

    # Attitude: roll/pitch with constant bias + white noise; yaw with a random-walk bias.
    ta = grid(tc.attitude_hz)
    T = wTb(ta - clock_offset)
    nRb = nRw @ T[:, :3, :3]
    rpy = geo.matrix_to_rpy(nRb)
    bias = rng.uniform(-1, 1, 2) * np.deg2rad(tc.roll_pitch_bias_deg)
    rpy[:, :2] += bias + rng.normal(0, np.deg2rad(tc.roll_pitch_noise_deg), (len(ta), 2))
    yaw_rw = np.deg2rad(tc.yaw_drift_deg_per_min) / np.sqrt(60.0) * np.sqrt(1.0 / tc.attitude_hz)
    yaw_bias = np.cumsum(rng.normal(0, yaw_rw, len(ta)))
    rpy[:, 2] = np.angle(np.exp(1j * (rpy[:, 2] + yaw_bias)))
    rates = _body_rates(wTb, ta - clock_offset)

    # Odometry: flow velocity in the body frame with scale error and noise, rotated by the
    # *estimated* yaw and integrated; height from the rangefinder.
    tp = grid(tc.position_hz)
    dt = 1.0 / tc.position_hz
    h = 1e-3
    Tp = wTb(tp - clock_offset)
    v_w = (wTb(tp - clock_offset + h)[:, :3, 3] - wTb(tp - clock_offset - h)[:, :3, 3]) / (2 * h)
    v_n = v_w @ nRw.T
    nRb_p = nRw @ Tp[:, :3, :3]
    v_b = np.einsum("nji,nj->ni", nRb_p, v_n)
    scale = 1.0 + rng.uniform(-1, 1) * tc.flow_scale_error
    v_b_meas = v_b * scale + rng.normal(0, tc.flow_velocity_noise_mps, v_b.shape)
    yaw_err = np.interp(tp, ta, yaw_bias)
    v_n_est = np.einsum("nij,nj->ni", geo.rot_z(yaw_err) @ nRb_p, v_b_meas)
    # Trapezoidal integration: position at sample k uses the velocities up to k only.
    pos = np.concatenate(
        [np.zeros((1, 3)), np.cumsum(0.5 * (v_n_est[1:] + v_n_est[:-1]) * dt, axis=0)]
    )
    # Rangefinder: along the body's down axis to the lining.
    td = grid(tc.distance_hz)
    Td = wTb(td - clock_offset)
    dist = cast_rays(tunnel, Td[:, :3, 3], Td[:, :3, 2], step=0.25)
    dist = dist + rng.normal(0, tc.range_noise_m, dist.shape)
    dist = np.where(np.isfinite(dist), dist, tc.range_max_m + 1.0)
    height_est = (
        np.interp(tp, td, np.minimum(dist, tc.range_max_m))
        * np.cos(np.interp(tp, ta, rpy[:, 0]))
        * np.cos(np.interp(tp, ta, rpy[:, 1]))
    )
    pos[:, 2] = -height_est
    vel = v_n_est.copy()
    vel[:, 2] = np.gradient(pos[:, 2], dt)
    return TelemetryLog(
        system_id=system_id,
        component_id=1,
        boot_unix_s=tc.boot_unix_s,
        attitude_t=ta,
        attitude_rpy=rpy,
        attitude_rates=rates,
        position_t=tp,
        position_ned=pos,
        velocity_ned=vel,
        distance_t=td,
        distance_m=dist,
        distance_min_m=0.1,
        distance_max_m=tc.range_max_m,
        system_time_t=grid(tc.system_time_hz),
        heartbeat_t=grid(tc.heartbeat_hz),
    )


# --- the whole survey --------------------------------------------------------------------------


@dataclass(frozen=True)
class World:
    """The simulator's true world: the tunnel, the true sensors and both UAVs' motion (what
    the renderer draws; never seen by a solver)."""

    tunnel: Tunnel
    measurement_camera: FisheyeCamera  # true
    registration_camera: PinholeCamera  # true
    laser: LaserPlane  # true
    bTp: Array  # measurement UAV body <- camera
    bTq: Array  # registration UAV body <- camera
    motion: Motion


@dataclass(frozen=True)
class SimulatedSurvey:
    """A simulated survey in memory: what goes to disk, the world it came from, and the true
    ring points for tests."""

    survey: Survey
    truth: Truth
    tlogs: dict[str, bytes]
    p_true_points: list[Array]  # per frame, true ring in the measurement-camera frame
    world: World
    faults: FaultPlan | None = None  # the registration-camera faults (not written to disk)


def arm_sectors(cfg: SimulationConfig) -> Array:
    """(n, 2) image sectors of the fisheye hidden by the UAV's arms: centre azimuth and
    half-width (rad)."""
    occ = cfg.measurement_camera.body_occlusion
    return np.array([[np.deg2rad(s.center_deg), np.deg2rad(s.width_deg) / 2] for s in occ]).reshape(
        -1, 2
    )


def simulate(
    cfg: SimulationConfig,
    name: str = "simulated",
    progress: Callable[[int], None] | None = None,
) -> SimulatedSurvey:
    """Simulate a full survey from the config (deterministic for `cfg.seed`)."""
    tunnel = build_tunnel(cfg)
    p_true, p_as, q_true, q_as = build_cameras(cfg)
    laser_true, laser_as = build_lasers(cfg)
    bTp_design, bTq_design = body_T_cameras(cfg)
    bTp, bTq = true_body_T_cameras(cfg)
    tl = plan_timeline(cfg)
    fps = cfg.measurement_camera.fps
    times = np.arange(int(np.floor(tl.duration * fps)) + 1) / fps
    cycle, section, handoff = frame_labels(tl, times)
    motion = build_motion(cfg, tunnel, tl)
    t_true = times + frame_time_jitter(cfg, len(times))
    wTbm = motion.measurement(t_true)
    wTbr = motion.registration(t_true)
    wTp = wTbm @ bTp
    wTq = wTbr @ bTq
    if not np.all(tunnel.inside(wTp[:, :3, 3]) > 0.2) or not np.all(
        tunnel.inside(wTq[:, :3, 3]) > 0.2
    ):
        raise TunnelgraphError(
            "simulation: a UAV flies within 0.2 m of the lining; "
            "check flight heights, offsets and the profile"
        )
    bl = cfg.laser.blink
    laser_on = np.ones(times.shape, dtype=bool)
    if bl.period_s > 0 and bl.off_s > 0:
        laser_on = np.mod(t_true, bl.period_s) >= bl.off_s

    mc, rc = cfg.measurement_camera, cfg.registration_camera
    sectors = arm_sectors(cfg)
    faults = plan_faults(cfg, len(times), laser_on)
    jobs = [
        ChunkJob(
            k,
            cfg.seed,
            tunnel,
            p_true,
            q_true,
            laser_true,
            wTp[a : a + CHUNK],
            wTq[a : a + CHUNK],
            laser_on[a : a + CHUNK],
            cfg.laser.points_per_ring,
            mc.pixel_noise_px,
            rc.pixel_noise_px,
            mc.spurious_fraction,
            rc.spurious_fraction,
            sectors,
            rc.occlusion.arcs_per_frame,
            np.deg2rad(rc.occlusion.min_deg),
            np.deg2rad(rc.occlusion.max_deg),
            None if faults is None else faults.rows(a, a + CHUNK),
        )
        for k, a in enumerate(range(0, len(times), CHUNK))
    ]
    p_list: list[Array] = []
    q_list: list[Array] = []
    p_true_pts: list[Array] = []
    tick = (lambda job: progress(job.wTp.shape[0])) if progress else None
    pool = ExecutorSettings("processes", cfg.workers)  # serial for one worker or one chunk
    for p, q, pt in run_ordered(pool, simulate_chunk, jobs, tick):
        p_list += p
        q_list += q
        p_true_pts += pt

    ids, wTm, corners = place_landmarks(cfg, tunnel, tl)
    lm_f, lm_id, lm_c = observe_landmarks(cfg, tunnel, q_true, wTq, ids, wTm, corners)
    fm = observe_landmarks_fisheye(cfg, tunnel, p_true, wTp, ids, wTm, corners, sectors)
    ck_s, ck_pts = place_checkpoints(cfg, tunnel)
    ck_f, ck_id, ck_px = observe_checkpoints(cfg, tunnel, p_true, laser_true, wTp, ck_pts, sectors)

    q_px, q_off = csr(q_list)
    p_px, p_off = csr(p_list)
    frames = Frames(
        time=times,
        cycle=cycle,
        section=section,
        handoff=handoff,
        laser_on=laser_on,
        q_px=q_px,
        q_offsets=q_off,
        p_px=p_px,
        p_offsets=p_off,
        lm_frame=lm_f,
        lm_id=lm_id,
        lm_corners=lm_c,
    )
    cycles = []
    for c in range(1, int(cycle.max()) + 1):
        idx = np.flatnonzero((cycle == c) & ~handoff)
        ho = np.flatnonzero((cycle == c) & handoff)
        cycles.append(
            CycleInfo(
                c,
                int(idx[0]),
                int(idx[-1]),
                int(ho[0]) if ho.size else -1,
                int(ho[-1]) if ho.size else -1,
            )
        )
    offsets = cfg.telemetry.clock_offset_s
    tlogs = {
        "telemetry/measurement.tlog": tlog_bytes(
            simulate_telemetry(
                cfg, tunnel, motion.measurement, tl.duration, offsets.measurement, 1, 0
            )
        ),
        "telemetry/registration.tlog": tlog_bytes(
            simulate_telemetry(
                cfg, tunnel, motion.registration, tl.duration, offsets.registration, 2, 1
            )
        ),
    }
    survey = Survey(
        root=Path("."),
        name=name,
        fps=fps,
        measurement_camera=p_as,
        registration_camera=q_as,
        laser=laser_as,
        bTp=bTp_design,
        bTq=bTq_design,
        landmark_dictionary=cfg.landmarks.dictionary,
        landmark_size=cfg.landmarks.size_m,
        cycles=tuple(cycles),
        frames=frames,
        telemetry={
            "measurement": Path("telemetry/measurement.tlog"),
            "registration": Path("telemetry/registration.tlog"),
        },
        telemetry_clock_offset_s={"measurement": None, "registration": None},
        checkpoints=(
            CheckpointDetections(ck_f, ck_id, ck_px.astype(np.float64))
            if cfg.checkpoints.detection.enabled
            else None
        ),
        fisheye_markers=(
            MarkerDetections(fm[0], fm[1], fm[2].astype(np.float64))
            if cfg.landmarks.measurement_camera
            else None
        ),
    )
    b = tunnel.bumps
    truth = Truth(
        wTp=wTp,
        wTq=wTq,
        measurement_camera=p_true,
        registration_camera=q_true,
        laser=LaserPlane(laser_true.normal, laser_true.offset),  # the cone: residual_errors
        landmark_ids=ids,
        landmark_wTm=wTm,
        landmark_corners=corners,
        checkpoint_chainage=ck_s,
        checkpoint_points=ck_pts,
        profile_center=(tunnel.profile.center_u, tunnel.profile.center_v),
        profile_rho=tunnel.profile.rho,
        alignment_radius=tunnel.alignment.radius,
        alignment_grade=tunnel.alignment.grade,
        bumps=np.array(
            [[x.chainage, x.angle, x.amplitude, x.sigma_axial, x.sigma_arc] for x in b]
        ).reshape(-1, 5),
        clock_offset_s={"measurement": offsets.measurement, "registration": offsets.registration},
        tunnel_heading_rad=float(np.deg2rad(cfg.telemetry.tunnel_heading_deg)),
        residual_errors=draw_residual_errors(cfg).as_dict(),
    )
    world = World(tunnel, p_true, q_true, laser_true, bTp, bTq, motion)
    return SimulatedSurvey(survey, truth, tlogs, p_true_pts, world, faults)
