"""The joint factor graph (`--method graph`).

Variables (`gtsam.symbol_shorthand` / `gtsam.symbol`):
- `X(i)`: Pose3 world <- measurement camera P of frame i, for every frame with a usable
  registration, hand-off frames included (the measurement UAV holds still while the
  registration UAV moves, so those sections tie the cycles together);
- `R(i)`: Pose3 world <- registration camera Q of the same frame i. The hover drift lives in
  the chain of `R(i)` of a cycle; the cycle frame Q_c is `R` at the cycle's first usable frame.
  World = Q_1 (a prior fixes `R` of the first usable frame of cycle 1: the gauge);
- `l(4m + c)`: Point3, corner c of marker m (positions unknown, as in the paper);
- calibration: `b0` Pose3 section bias, `s0` Vector1 section scale, `k0` / `k1` Vector1
  odometry translation scale of the measurement / registration UAV.

Factors (each family can be switched off):
- registration: `BetweenFactorPose3(R(i), X(i), qTp_i)` with the front-end's covariance scaled
  by `registration_sigma_scale` (the front-end's Hessian covariance is 2-3x optimistic: measured
  frame-to-frame jitter 0.19/0.30/0.10 deg against reported 0.09/0.11/0.035 deg), robust (Huber);
- telemetry odometry: `BetweenFactorPose3` between consecutive frames of each UAV from the
  autopilot's attitude and optical-flow position, composed over missing frames, robust;
- hover: `BetweenFactorPose3(R(i), R(j), identity)` between consecutive usable frames of a
  cycle, a random walk of the hovering registration camera (sigma per sqrt(s));
- hand-off: `BetweenFactorPose3(X(i), X(j), identity)` between consecutive usable frames from
  the last section of a cycle to the first of the next (the measurement UAV holds still while
  the registration UAV moves), the hover wander's sigmas split over the steps;
- landmark rays: `GenericProjectionFactorCal3_S2(R(i), l)` per marker corner (undistorted, unit
  focal), the corners initialised by planar PnP; `RangeFactor3` between the corners of a marker
  (sides, diagonals) give the printed size, the survey's metric scale;
- joint linearity (custom, 3 poses): within L of each joint, sections every `step` m keep equal
  relative motion, e = Log((A^-1 B)^-1 (B^-1 C)) (a line or a constant-curvature arc), plus in
  `straight` mode rotation-only `BetweenFactorPose3(identity)` between them (equal rotations);
- gravity: `AttitudeFactorPose3` on X(i) and R(i), one per `gravity_every_s` (off by default,
  see the config);
- gauge: `PriorFactorPose3(R(first), identity)`.
- calibration (custom factors, so estimated on a graph of every `section_bias_stride`-th frame,
  then applied to the measurements and the full-rate graph solved with native factors):
  - section bias B: the systematic pose error of the triangulated section in P (a tilted laser
    plane), roll about the ring axis held (unobservable), translation held by default;
  - section scale s: the ring's scale error (fisheye focal length); the registrations become
    e = Log(qTp^-1 S_s(R^-1 X B)), S_s scaling the translation;
  - odometry scales k: e = Log(T^-1 S_k(A^-1 B)) per odometry factor (optical-flow scale).
- travel directions (off by default): `BetweenFactorPose3(X(a), X(b))` between sections
  `travel_every` frames apart, measured by the translation-only CPD of ring b (turned by the
  initial relative rotation) onto ring a in P_a; its information is rank 2: only where ring b's
  centroid lands across the tunnel, including the lever arm of a rotation error.
Not yet: height-above-floor priors (issue 5).

Tangent conventions: GTSAM Pose3, [rotation, translation], right perturbation, as the front-end
writes its covariances.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import geometry as geo
from .errors import TunnelgraphError
from .frontend import FrontendResult
from .sequential import Solution, chain, compose, unadjusted_joints
from .survey import CycleInfo

log = logging.getLogger(__name__)
Array = NDArray[np.float64]


@dataclass(frozen=True)
class GraphSettings:
    """The `solve.graph` config section."""

    registration: bool = True
    registration_sigma_scale: float = 3.0
    telemetry_odometry: bool = True
    odometry_sigma_scale: float = 1.0
    hover: bool = True
    hover_sigma_m_per_sqrt_s: float = 0.01
    hover_sigma_deg_per_sqrt_s: float = 0.05
    handoff: bool = True
    handoff_sigma_m: float = 0.03
    handoff_sigma_deg: float = 0.5
    gravity: bool = False  # see the config's description
    gravity_sigma_deg: float = 0.1
    gravity_every_s: float = 1.0
    section_bias: bool = True
    section_bias_sigma_deg: float = 3.0
    section_bias_sigma_m: float = 0.001
    section_bias_stride: int = 30
    calibration_cycles: int = 5  # the calibration stage uses the first n cycles
    section_scale: bool = True
    section_scale_sigma: float = 0.05
    odometry_scale: bool = True
    odometry_scale_sigma: float = 0.05
    robust: str = "huber"  # "huber" | "cauchy" | "none"
    robust_k: float = 1.345
    landmarks: bool = True
    joint_linearity: bool = False
    joint_linearity_mode: str = "straight"  # "straight" | "constant_curvature"
    joint_linearity_length_m: float = 1.0  # L: the window on each side of a joint
    joint_linearity_step_m: float = 0.25  # spacing of the sections the factors tie
    joint_linearity_sigma_deg: float = 0.1  # per step: rotation change / curvature change
    joint_linearity_sigma_m: float = 0.005  # per step: off the line (lateral, vertical)
    joint_linearity_axial_sigma_m: float = 0.02  # per step: uneven advance along the line
    travel: bool = False
    travel_every: int = 30  # pair sections this many usable frames apart
    travel_sigma_m: float = 0.003  # lateral sigma of one ring-to-ring displacement
    travel_points: int = 300  # ring points per section used by the CPD
    landmark_every: int = 10  # use the marker observations of every n-th graph frame
    landmark_size_sigma_m: float = 0.0005  # printed marker's side/diagonal tolerance (scale)
    frame_stride: int = 1  # use every n-th usable frame (plus each cycle's first and last)
    max_iterations: int = 100
    relative_tolerance: float = 1e-4
    marginals: bool = True


@dataclass(frozen=True)
class Odometry:
    """Relative-motion priors between consecutive frames of one UAV (from the measurements)."""

    T: Array  # (F-1, 4, 4) camera frame i <- camera frame i+1 (i.e. ciTcj)
    cov: Array  # (F-1, 6, 6)
    valid: NDArray[np.bool_]


@dataclass(frozen=True)
class Gravity:
    """Direction of gravity (down) in one UAV's camera frame per frame, from roll/pitch."""

    down_c: Array  # (F, 3) unit
    valid: NDArray[np.bool_]  # (F,)


def gravity_in_camera(roll: Array, pitch: Array, valid: NDArray[np.bool_], bTc: Array) -> Gravity:
    """Gravity in the camera frame from the autopilot's roll/pitch (body FRD in NED)."""
    r, p = np.nan_to_num(roll), np.nan_to_num(pitch)
    down_b = np.stack([-np.sin(p), np.sin(r) * np.cos(p), np.cos(r) * np.cos(p)], axis=1)
    return Gravity(down_b @ bTc[:3, :3], valid & np.isfinite(roll) & np.isfinite(pitch))


@dataclass(frozen=True)
class LandmarkRays:
    """Marker corner observations of the registration camera, undistorted to z = 1."""

    frame: NDArray[np.int64]  # (K,)
    id: NDArray[np.int64]  # (K,)
    corners: Array  # (K, 4, 2) normalised coordinates, ArUco order TL, TR, BR, BL
    size_m: float  # marker side (m), for the initial corner positions only
    sigma: float  # corner noise in normalised units (px / focal length)


def largest_views(ids: ArrayLike, corners: ArrayLike, rows: ArrayLike) -> dict[int, int]:
    """For each marker id, the row (of `rows`) of its largest view: the longest shortest side
    of the corner quadrilateral (K, 4, 2); the first such row on ties."""
    c = np.asarray(corners, float)
    side = np.linalg.norm(c - np.roll(c, -1, axis=1), axis=2).min(axis=1)
    out: dict[int, int] = {}
    for j in np.argsort(-side, kind="stable"):
        out.setdefault(int(np.asarray(ids)[j]), int(np.asarray(rows)[j]))
    return out


def marker_corners_3d(size: float) -> Array:
    """Corners (4, 3) of a square marker in its own frame, ArUco order, z = 0."""
    h = size / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def corners_in_camera(corners_n: Array, size: float) -> Array | None:
    """Marker corners (4, 3) in the camera frame by planar PnP on normalised corners."""
    import cv2

    ok, rvec, tvec = cv2.solvePnP(
        marker_corners_3d(size),
        np.asarray(corners_n, np.float64).reshape(4, 1, 2),
        np.eye(3),
        None,
        flags=cv2.SOLVEPNP_IPPE_SQUARE,
    )
    if not ok:
        return None
    R, _ = cv2.Rodrigues(rvec)
    pts = marker_corners_3d(size) @ R.T + tvec.reshape(1, 3)
    return pts if np.all(pts[:, 2] > 0) else None


@dataclass(frozen=True)
class GraphInput:
    res: FrontendResult
    cycles: tuple[CycleInfo, ...]
    handoff: NDArray[np.bool_]  # (F,) frame is in a hand-off (registration UAV moving)
    odometry: dict[str, Odometry]  # "measurement" / "registration"
    gravity: dict[str, Gravity] = field(default_factory=dict)
    landmarks: LandmarkRays | None = None


def _robust(base, settings: GraphSettings):  # type: ignore[no-untyped-def]
    """`base` wrapped in the configured robust loss (every measurement factor uses this)."""
    import gtsam

    if settings.robust == "none":
        return base
    m = gtsam.noiseModel.mEstimator
    loss = {"huber": m.Huber, "cauchy": m.Cauchy}.get(settings.robust)
    if loss is None:
        raise TunnelgraphError(f"unknown robust loss {settings.robust!r}")
    return gtsam.noiseModel.Robust.Create(loss.Create(settings.robust_k), base)


def _noise(cov: Array, settings: GraphSettings, scale: float = 1.0):  # type: ignore[no-untyped-def]
    import gtsam

    base = gtsam.noiseModel.Gaussian.Covariance(np.asarray(cov, float) * scale**2)
    return _robust(base, settings)


def _in_cycle(frames: NDArray[np.int64], c: CycleInfo) -> NDArray[np.int64]:
    return frames[(frames >= c.first_frame) & (frames <= c.last_frame)]


def _add_still(g, key, frames, sig_rot: Array, sig_m: Array) -> int:  # type: ignore[no-untyped-def]
    """Identity `BetweenFactorPose3` between consecutive `frames`, step k with sigmas
    (sig_rot[k] rad, sig_m[k] m): a camera that (nearly) holds still. Returns the count."""
    import gtsam

    for a, b, sr, sm in zip(frames[:-1], frames[1:], sig_rot, sig_m, strict=True):
        n = gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, sr), np.full(3, sm)])
        g.add(gtsam.BetweenFactorPose3(key(int(a)), key(int(b)), gtsam.Pose3(), n))
    return max(0, len(frames) - 1)


def compose_relative(od: Odometry, i: int, j: int) -> tuple[Array, Array] | None:
    """(T, cov) of frame i <- frame j (i < j) composed from consecutive priors; None on a gap.

    Right-perturbation propagation: T_ij = T_i,i+1 ... T_j-1,j and
    cov_(ik) = Ad(T_(k-1,k))^-1 cov_(i,k-1) Ad(T_(k-1,k))^-T + cov_(k-1,k)."""
    import gtsam

    if not od.valid[i:j].all():
        return None
    T = od.T[i].copy()
    C = od.cov[i].copy()
    for k in range(i + 1, j):
        step = od.T[k]
        A = gtsam.Pose3(geo.invert_pose(step)).AdjointMap()
        C = A @ C @ A.T + od.cov[k]
        T = T @ step
    return T, C


def calibrated_registration_error(
    qTp: Array, R: Array, X: Array, B: Array, s: float, want_jacobians: bool = True
) -> tuple[Array, list[Array]]:
    """Error and Jacobians of the registration with the cross-section's calibration (B, s).

    B: the systematic pose error of the triangulated section in P (e.g. a tilted laser plane);
    s: its scale error (a fisheye focal-length error scales the ring's radius; rays graze the
    lining at ~84 deg, so 0.1 % of focal length is ~1.5 % of radius). A ring s times too large
    projects like the true ring s times farther away, so the registration measures the relative
    pose R^-1 X B with its translation scaled by s: e = Log(qTp^-1 S_s(R^-1 X B)),
    S_s(Rd, td) = (Rd, s td). Tangent [rotation, translation], right perturbations of R, X, B;
    d S_s / d D = diag(I, s I), d S_s / d s = [0; Rd^T td]."""
    import gtsam

    Fm = {"order": "F"}
    H1, H2 = np.zeros((6, 6), **Fm), np.zeros((6, 6), **Fm)
    H3, H4 = np.zeros((6, 6), **Fm), np.zeros((6, 6), **Fm)
    H5, H6 = np.zeros((6, 6), **Fm), np.zeros((6, 6), **Fm)
    Hl = np.zeros((6, 6), **Fm)
    Rp, Xp, Bp, Mp = gtsam.Pose3(R), gtsam.Pose3(X), gtsam.Pose3(B), gtsam.Pose3(qTp)
    XB = Xp.compose(Bp, H1, H2)  # d XB / d X, d XB / d B
    D = Rp.between(XB, H3, H4)  # d D / d R, d D / d XB
    Dm = D.matrix()
    F = gtsam.Pose3(gtsam.Rot3(Dm[:3, :3]), s * Dm[:3, 3])
    E = Mp.between(F, H5, H6)  # d E / d F = H6
    e = gtsam.Pose3.Logmap(E, Hl)
    if not want_jacobians:
        return e, []
    A = Hl @ H6
    AD = A.copy()
    AD[:, 3:] *= s  # A diag(I, s I)
    Js = A[:, 3:] @ (Dm[:3, :3].T @ Dm[:3, 3])
    return e, [AD @ H3, AD @ H4 @ H1, AD @ H4 @ H2, Js.reshape(6, 1)]


def _calibrated_factor(noise, kR: int, kX: int, kB: int, kS: int, qTp: Array):  # type: ignore[no-untyped-def]
    import gtsam

    def error(this, values, jacobians):  # type: ignore[no-untyped-def]
        R = values.atPose3(kR).matrix()
        X = values.atPose3(kX).matrix()
        B = values.atPose3(kB).matrix()
        s = float(values.atVector(kS)[0])
        e, J = calibrated_registration_error(qTp, R, X, B, s, jacobians is not None)
        if jacobians is not None:
            jacobians[0], jacobians[1], jacobians[2], jacobians[3] = J
        return e

    return gtsam.CustomFactor(noise, [kR, kX, kB, kS], error)


def calibrated_sections(res: FrontendResult, info: dict[str, object]) -> FrontendResult:
    """The cross-section points corrected with a solution's estimated calibration (B, s):
    the registration saw the ring as p = s B^-1 p_true, so p_true = B (p / s). Unchanged when
    the solution carries no calibration (other methods, or the families off)."""
    s = float(info.get("section_scale", 1.0))  # type: ignore[arg-type]
    B = np.asarray(info.get("section_bias_pose", np.eye(4)), float)
    if s == 1.0 and np.array_equal(B, np.eye(4)):
        return res
    p = geo.transform_points(B, res.p_y.astype(float) / s).astype(np.float32)
    return FrontendResult(**{**res.__dict__, "p_y": p})


def apply_calibration(qTp: Array, B: Array, s: float) -> Array:
    """Registrations corrected for the calibration: R^-1 X = S_s^-1(qTp) B^-1."""
    out = np.array(qTp, float, copy=True)
    out[..., :3, 3] /= s
    return out @ geo.invert_pose(B)


def smoothness_error(
    A: Array, B: Array, C: Array, want_jacobians: bool = True
) -> tuple[Array, list[Array]]:
    """Equal relative motion over two equal steps A -> B -> C (constant velocity and turn
    rate, i.e. a straight line or a constant-curvature arc): e = Log((A^-1 B)^-1 (B^-1 C)),
    tangent [rotation, translation], right perturbations. Jacobians by the chain rule through
    GTSAM's Pose3 Jacobians."""
    import gtsam

    Fm = {"order": "F"}
    Ha1, Hb1, Hb2, Hc2 = (np.zeros((6, 6), **Fm) for _ in range(4))
    H1, H2, Hl = (np.zeros((6, 6), **Fm) for _ in range(3))
    Ap, Bp, Cp = gtsam.Pose3(A), gtsam.Pose3(B), gtsam.Pose3(C)
    T1 = Ap.between(Bp, Ha1, Hb1)
    T2 = Bp.between(Cp, Hb2, Hc2)
    E = T1.between(T2, H1, H2)
    e = gtsam.Pose3.Logmap(E, Hl)
    if not want_jacobians:
        return e, []
    L1, L2 = Hl @ H1, Hl @ H2
    return e, [L1 @ Ha1, L1 @ Hb1 + L2 @ Hb2, L2 @ Hc2]


def _smoothness_factor(noise, ka: int, kb: int, kc: int):  # type: ignore[no-untyped-def]
    import gtsam

    def error(this, values, jacobians):  # type: ignore[no-untyped-def]
        P = [values.atPose3(k).matrix() for k in (ka, kb, kc)]
        e, J = smoothness_error(*P, want_jacobians=jacobians is not None)
        if jacobians is not None:
            jacobians[0], jacobians[1], jacobians[2] = J
        return e

    return gtsam.CustomFactor(noise, [ka, kb, kc], error)


def joint_samples(
    frames: NDArray[np.int64], pos: dict[int, Array], a: int, b: int, length: float, step: float
) -> list[int]:
    """Sections every `step` m along track within `length` m before joint frame a (ending at a)
    and after joint frame b, from the initial positions `pos`: each side's advance is measured
    along that side's principal direction, the section nearest each multiple of `step` is kept.
    """

    def side(fr: NDArray[np.int64], ref: int) -> list[int]:
        if fr.size < 2:
            return []
        P = np.stack([pos[int(i)] for i in fr])
        c = P - P.mean(axis=0)
        d = np.linalg.svd(c, full_matrices=False)[2][0]
        s = np.abs((P - pos[ref]) @ d)
        out = []
        for k in range(1, int(np.floor(length / step + 1e-9)) + 1):
            j = int(np.argmin(np.abs(s - k * step)))
            if abs(s[j] - k * step) < 0.25 * step and int(fr[j]) not in out:
                out.append(int(fr[j]))
        return out

    def near(fr: NDArray[np.int64], ref: int) -> NDArray[np.int64]:
        P = np.array([pos[int(i)] for i in fr]).reshape(-1, 3)
        return fr[np.linalg.norm(P - pos[ref], axis=1) <= 2 * length]

    near_a, near_b = near(frames[frames < a], a), near(frames[frames > b], b)
    return side(np.r_[near_a, a], a)[::-1] + [a] + side(np.r_[b, near_b], b)


def ring_alignment(ring_i: Array, ring_j: Array, R_ij: Array) -> tuple[Array, Array, bool]:
    """Translation-only CPD (eq. 8) of ring j onto ring i in P_i, ring j turned by the relative
    rotation R_ij (P_i <- P_j), the axial component (P_i's z, unobservable: every ring point
    lies in its laser plane) held at the centroid difference. Returns (T, pbar, converged):
    T = (R_ij, -t) P_i <- P_j, the measured relative pose, and pbar the centroid of ring j in
    P_j (the lever arm of a rotation error, see `travel_information`)."""
    from .direction import cpd_translation

    X = ring_j @ R_ij.T
    t0 = X.mean(axis=0) - ring_i.mean(axis=0)
    c = cpd_translation(X, ring_i, t0=t0, w=0.1, axis=[0.0, 0.0, 1.0])
    return geo.make_pose(R_ij, -c.t), ring_j.mean(axis=0), bool(c.converged)


def travel_information(pbar: Array, sigma: float) -> Array:
    """Information (6x6, tangent [rotation, translation] of the Between residual Log(T^-1 D))
    of one ring alignment: it fixes only where ring j's centroid lands across the tunnel,
    D pbar = T pbar in P_j's x and y; to first order R_m^T r = e_t - [pbar]x e_rot, so the
    two rows of A = [-[pbar]x, I] for x, y, each with sigma. Rank 2 (rotation and the axial
    translation are left to the other factors), regularised by 1e-9 so it is invertible."""
    A = np.hstack([-geo.skew(pbar), np.eye(3)])[:2]
    return A.T @ A / sigma**2 + 1e-9 * np.eye(6)


def _sample(points: NDArray[np.float32], n: int) -> Array:
    from .direction import subsample

    return subsample(points.astype(float), n)


def _frames(res: FrontendResult, cycles: tuple[CycleInfo, ...]) -> NDArray[np.int64]:
    """Usable frames from the first section of cycle 1 to the last of the last cycle."""
    ok = res.ok.copy()
    ok[: cycles[0].first_frame] = False
    ok[cycles[-1].last_frame + 1 :] = False
    return np.nonzero(ok)[0].astype(np.int64)


def initial_values(
    res: FrontendResult, cycles: tuple[CycleInfo, ...], frames: NDArray[np.int64], cyc: Array
) -> tuple[dict[int, Array], dict[int, Array]]:
    """(X, R) initial poses from the chained cycle frames `cyc` (Q_1 <- Q_c, eq. 1, 3) for
    cycle frames; during a hand-off the measurement camera at the previous cycle's last
    section and R from its registration."""
    X: dict[int, Array] = {}
    R: dict[int, Array] = {}
    owner = np.full(res.ok.shape[0], -1)
    for k, c in enumerate(cycles):
        owner[c.first_frame : c.last_frame + 1] = k
    last_x = None
    for i in frames:
        k = owner[i]
        if k >= 0:
            R[int(i)] = cyc[k]
            X[int(i)] = cyc[k] @ res.qTp[i]
            last_x = X[int(i)]
        else:  # hand-off: the measurement camera holds still
            assert last_x is not None
            X[int(i)] = last_x
            R[int(i)] = last_x @ geo.invert_pose(res.qTp[i])
    return X, R


def solve_graph(
    data: GraphInput, settings: GraphSettings | None = None, fps: float = 30.0
) -> Solution:
    """Build and solve the graph; poses of the cycles' sections in Q_1 (= the gauge frame).

    With `section_bias`, two stages: the bias B is estimated on a graph of every
    `section_bias_stride`-th frame whose registration factors are the custom `B` factors
    (Python callbacks, ~100x slower than native), then every registration is corrected,
    qTp B^-1, and the full-rate graph is solved with native factors only."""
    from dataclasses import replace

    cfg = settings or GraphSettings()
    if not _calibrating(cfg):
        return _solve_graph(data, cfg, fps)
    t0 = time.perf_counter()
    stage1 = replace(cfg, frame_stride=cfg.section_bias_stride, marginals=False)
    # the calibration is constant over a survey: estimate it on its first cycles, so this
    # stage's cost does not grow with the survey (measured: Python callbacks inside GTSAM's
    # optimiser cost superlinearly, 2.0 s for 5 cycles, 18.5 s for 15)
    est = _solve_graph(replace(data, cycles=data.cycles[: cfg.calibration_cycles]), stage1, fps)
    t_cal = time.perf_counter() - t0
    B = np.asarray(est.info["section_bias_pose"], float)
    scale = float(est.info["section_scale"])  # type: ignore[arg-type]
    k_od: dict[str, float] = est.info["odometry_scale"]  # type: ignore[assignment]
    res = data.res
    fixed = calibrated_sections(
        FrontendResult(**{**res.__dict__, "qTp": apply_calibration(res.qTp, B, scale)}), est.info
    )
    odo = {u: scale_odometry(od, k_od.get(u, 1.0)) for u, od in data.odometry.items()}
    stage2 = replace(cfg, section_bias=False, section_scale=False, odometry_scale=False)
    sol = _solve_graph(replace(data, res=fixed, odometry=odo), stage2, fps)
    info = dict(sol.info)
    info["section_bias"] = est.info["section_bias"]
    info["section_bias_pose"] = est.info["section_bias_pose"]
    info["section_scale"] = scale
    info["odometry_scale"] = k_od
    info["calibration_seconds"] = round(t_cal, 3)
    info["graph_seconds"] = round(time.perf_counter() - t0, 3)
    info["calibration_iterations"] = est.info["iterations"]
    return replace(sol, info=info)


def _calibrating(cfg: GraphSettings) -> bool:
    return cfg.section_bias or cfg.section_scale or cfg.odometry_scale


def _scaled_odometry_factor(noise, ka: int, kb: int, kk: int, T: Array):  # type: ignore[no-untyped-def]
    """Telemetry odometry T (a <- b) whose translation is k times the true one (optical-flow
    scale error): e = Log(T^-1 S_k(A^-1 B)), the registration's error with B = I."""
    import gtsam

    eye = np.eye(4)

    def error(this, values, jacobians):  # type: ignore[no-untyped-def]
        A = values.atPose3(ka).matrix()
        B = values.atPose3(kb).matrix()
        k = float(values.atVector(kk)[0])
        e, J = calibrated_registration_error(T, A, B, eye, k, jacobians is not None)
        if jacobians is not None:
            jacobians[0], jacobians[1], jacobians[2] = J[0], J[1], J[3]
        return e

    return gtsam.CustomFactor(noise, [ka, kb, kk], error)


def scale_odometry(od: Odometry, k: float) -> Odometry:
    """Odometry corrected for a translation scale k: t / k, covariance with it."""
    T = od.T.copy()
    T[:, :3, 3] /= k
    J = np.diag(np.r_[np.ones(3), np.full(3, 1.0 / k)])
    return Odometry(T, J @ od.cov @ J, od.valid)


def _solve_graph(data: GraphInput, cfg: GraphSettings, fps: float) -> Solution:
    import gtsam
    from gtsam.symbol_shorthand import R as Rk
    from gtsam.symbol_shorthand import X as Xk

    t0 = time.perf_counter()
    res, cycles = data.res, data.cycles
    frames = _frames(res, cycles)
    if frames.size == 0:
        raise TunnelgraphError("no usable registration: nothing to solve")
    if cfg.frame_stride > 1:
        keep = np.zeros(frames.size, bool)
        keep[:: cfg.frame_stride] = True
        ends = [
            f for c in cycles if _in_cycle(frames, c).size for f in _in_cycle(frames, c)[[0, -1]]
        ]
        keep[np.isin(frames, ends)] = True
        frames = frames[keep]  # every n-th frame plus each cycle's first and last (the joints)
    rel, joint_ab = chain(res.qTp, res.ok, cycles)
    X0, R0 = initial_values(res, cycles, frames, compose(rel))
    g = gtsam.NonlinearFactorGraph()
    v = gtsam.Values()
    for i in frames:
        v.insert(Xk(int(i)), gtsam.Pose3(X0[int(i)]))
        v.insert(Rk(int(i)), gtsam.Pose3(R0[int(i)]))
    first = int(_in_cycle(frames, cycles[0])[0])
    g.add(
        gtsam.PriorFactorPose3(
            Rk(first), gtsam.Pose3(R0[first]), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)
        )
    )
    counts = {"registration": 0, "odometry_measurement": 0, "odometry_registration": 0}
    counts["handoff"] = 0
    counts["hover"] = 0
    kB, kS = gtsam.symbol("b", 0), gtsam.symbol("s", 0)
    calibrating = _calibrating(cfg)
    if calibrating:  # each part held (tight prior) when its family is off
        v.insert(kB, gtsam.Pose3())
        # rotation about P's z (the ring's own axis, the direction of travel) is not observable
        # from odometry against registrations: held at zero (measured: it wandered to 3.5 deg
        # without gravity factors and rolled the whole survey)
        rs = np.radians(cfg.section_bias_sigma_deg) if cfg.section_bias else 1e-9
        ms = cfg.section_bias_sigma_m if cfg.section_bias else 1e-9
        sig = np.r_[rs, rs, np.radians(0.01), np.full(3, ms)]
        g.add(gtsam.PriorFactorPose3(kB, gtsam.Pose3(), gtsam.noiseModel.Diagonal.Sigmas(sig)))
        v.insert(kS, np.array([1.0]))
        ss = cfg.section_scale_sigma if cfg.section_scale else 1e-9
        g.add(gtsam.PriorFactorVector(kS, np.array([1.0]), gtsam.noiseModel.Isotropic.Sigma(1, ss)))
    kK = {"measurement": gtsam.symbol("k", 0), "registration": gtsam.symbol("k", 1)}
    if calibrating:  # their priors follow the landmark factors (below)
        for kk in kK.values():
            v.insert(kk, np.array([1.0]))
    if cfg.registration:
        for i in frames:
            cov = res.qTp_cov[i]
            if not np.all(np.isfinite(cov)):
                continue
            n = _noise(cov, cfg, cfg.registration_sigma_scale)
            if calibrating:
                g.add(_calibrated_factor(n, Rk(int(i)), Xk(int(i)), kB, kS, res.qTp[i]))
            else:
                g.add(gtsam.BetweenFactorPose3(Rk(int(i)), Xk(int(i)), gtsam.Pose3(res.qTp[i]), n))
            counts["registration"] += 1
    if cfg.telemetry_odometry:
        for uav, key in (("measurement", Xk), ("registration", Rk)):
            od = data.odometry.get(uav)
            if od is None:
                continue
            for a, b in zip(frames[:-1], frames[1:], strict=True):
                rel = compose_relative(od, int(a), int(b))
                if rel is None:
                    continue
                n = _noise(rel[1], cfg, cfg.odometry_sigma_scale)
                if calibrating:
                    g.add(_scaled_odometry_factor(n, key(int(a)), key(int(b)), kK[uav], rel[0]))
                else:
                    g.add(
                        gtsam.BetweenFactorPose3(key(int(a)), key(int(b)), gtsam.Pose3(rel[0]), n)
                    )
                counts[f"odometry_{uav}"] += 1
    if cfg.hover:  # random walk: sigma grows with sqrt(time between the frames)
        for c in cycles:
            fc = _in_cycle(frames, c)
            w = np.sqrt(np.diff(fc) / fps)
            rot, m = (
                np.radians(cfg.hover_sigma_deg_per_sqrt_s) * w,
                cfg.hover_sigma_m_per_sqrt_s * w,
            )
            counts["hover"] += _add_still(g, Rk, fc, rot, m)
    if cfg.handoff:  # the hover wander's sigmas, split over the steps from a to b
        for a, b in joint_ab:
            fh = frames[(frames >= a) & (frames <= b)]
            w = np.sqrt(np.diff(fh) / max(b - a, 1))
            rot, m = np.radians(cfg.handoff_sigma_deg) * w, cfg.handoff_sigma_m * w
            counts["handoff"] += _add_still(g, Xk, fh, rot, m)
    if cfg.gravity:
        counts["gravity"] = 0
        step = max(1, int(round(cfg.gravity_every_s * fps)))
        for uav, key, init in (("measurement", Xk, X0), ("registration", Rk, R0)):
            grav = data.gravity.get(uav)
            if grav is None:
                continue
            c1 = [int(i) for i in _in_cycle(frames, cycles[0]) if grav.valid[i]]
            if not c1:
                continue
            down_w = np.mean([init[i][:3, :3] @ grav.down_c[i] for i in c1], axis=0)
            ref = gtsam.Unit3(down_w / np.linalg.norm(down_w))
            for c in cycles:
                fc = _in_cycle(frames, c)
                fc = fc[grav.valid[fc]][::step]
                if fc.size == 0:
                    continue
                n = gtsam.noiseModel.Isotropic.Sigma(
                    2, np.radians(cfg.gravity_sigma_deg) * np.sqrt(fc.size)
                )
                for i in fc:
                    meas = gtsam.Unit3(grav.down_c[i])
                    g.add(gtsam.AttitudeFactorPose3(key(int(i)), ref, n, meas))
                    counts["gravity"] += 1
    if cfg.joint_linearity:
        if cfg.joint_linearity_mode not in ("straight", "constant_curvature"):
            raise TunnelgraphError(f"unknown joint_linearity_mode {cfg.joint_linearity_mode!r}")
        counts["joint_smoothness"] = 0
        sr, sm = np.radians(cfg.joint_linearity_sigma_deg), cfg.joint_linearity_sigma_m
        sig = np.r_[np.full(3, sr), sm, sm, cfg.joint_linearity_axial_sigma_m]
        n = _robust(gtsam.noiseModel.Diagonal.Sigmas(sig), cfg)
        nr = gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, sr), np.full(3, 1e3)])
        pos = {int(i): X0[int(i)][:3, 3] for i in frames}
        for a, b in joint_ab:
            if a not in pos or b not in pos:
                continue
            seq = joint_samples(
                frames, pos, a, b, cfg.joint_linearity_length_m, cfg.joint_linearity_step_m
            )
            for p, q, r in zip(seq[:-2], seq[1:-1], seq[2:], strict=True):
                g.add(_smoothness_factor(n, Xk(p), Xk(q), Xk(r)))
                counts["joint_smoothness"] += 1
            if cfg.joint_linearity_mode == "straight":  # and they keep their rotation
                counts["joint_rotation"] = counts.get("joint_rotation", 0)
                for p, q in zip(seq[:-1], seq[1:], strict=True):
                    g.add(gtsam.BetweenFactorPose3(Xk(p), Xk(q), gtsam.Pose3(), nr))
                    counts["joint_rotation"] += 1
    if cfg.travel and not calibrating:
        counts["travel"] = 0
        seq = frames[:: max(1, cfg.travel_every)]
        for a, b in zip(seq[:-1], seq[1:], strict=True):
            ra, rb = res.section(int(a)), res.section(int(b))
            if len(ra) < 20 or len(rb) < 20:
                continue
            R_ab = (geo.invert_pose(X0[int(a)]) @ X0[int(b)])[:3, :3]
            T, pbar, ok = ring_alignment(
                _sample(ra, cfg.travel_points), _sample(rb, cfg.travel_points), R_ab
            )
            if not ok or not np.all(np.isfinite(T)):
                continue
            n = _robust(
                gtsam.noiseModel.Gaussian.Information(travel_information(pbar, cfg.travel_sigma_m)),
                cfg,
            )
            g.add(gtsam.BetweenFactorPose3(Xk(int(a)), Xk(int(b)), gtsam.Pose3(T), n))
            counts["travel"] += 1
    if cfg.landmarks and data.landmarks is not None and len(data.landmarks.id):
        counts["landmark_corners"] = 0
        lm = data.landmarks
        K = gtsam.Cal3_S2(1.0, 1.0, 0.0, 0.0, 0.0)
        n = _robust(gtsam.noiseModel.Isotropic.Sigma(2, lm.sigma), cfg)
        use = set(int(i) for i in frames[:: max(1, cfg.landmark_every)])
        rows = np.nonzero(np.isin(lm.frame, list(use)))[0]
        rows = rows[np.all(np.isfinite(lm.corners[rows]), axis=(1, 2))]
        # each marker's corners start from its largest view (the shortest side longest): a
        # small, distant view gives a poor first placement (measured: at half resolution the
        # first views from the previous hover left a 2 deg joint error from cycle 3 on)
        largest = largest_views(lm.id[rows], lm.corners[rows], rows)
        placed: set[int] = set()
        for mid, k in sorted(largest.items()):
            cam = corners_in_camera(lm.corners[k], lm.size_m)
            if cam is None:
                continue
            keys = [gtsam.symbol("l", 4 * mid + c) for c in range(4)]
            for c in range(4):
                v.insert(keys[c], geo.transform_points(R0[int(lm.frame[k])], cam[c : c + 1])[0])
            placed.add(mid)
            # the printed size: sides and diagonals, the survey's metric scale
            ns = gtsam.noiseModel.Isotropic.Sigma(1, cfg.landmark_size_sigma_m)
            for a, b in ((0, 1), (1, 2), (2, 3), (3, 0), (0, 2), (1, 3)):
                d = lm.size_m * (np.sqrt(2.0) if (a + b) % 2 == 0 else 1.0)
                g.add(gtsam.RangeFactor3(keys[a], keys[b], float(d), ns))
            counts["landmark_sizes"] = counts.get("landmark_sizes", 0) + 6
        for k in rows:
            f, mid = int(lm.frame[k]), int(lm.id[k])
            if mid not in placed:
                continue
            keys = [gtsam.symbol("l", 4 * mid + c) for c in range(4)]
            for c in range(4):
                g.add(
                    gtsam.GenericProjectionFactorCal3_S2(
                        lm.corners[k, c].astype(float), n, Rk(f), keys[c], K
                    )
                )
                counts["landmark_corners"] += 1
    if calibrating:
        # the printed marker size is the only metric scale besides the odometry: without
        # marker-size factors in this graph the odometry scales are held (measured: left free,
        # the survey shrank by 5 m)
        metric = counts.get("landmark_sizes", 0) > 0 and counts.get("landmark_corners", 0) > 0
        ks = cfg.odometry_scale_sigma if (cfg.odometry_scale and metric) else 1e-9
        for kk in kK.values():
            n1 = gtsam.noiseModel.Isotropic.Sigma(1, ks)
            g.add(gtsam.PriorFactorVector(kk, np.array([1.0]), n1))
    t_build = time.perf_counter() - t0
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(cfg.max_iterations)
    params.setRelativeErrorTol(cfg.relative_tolerance)
    if calibrating:  # the calibration touches every registration: eliminate it last (it did
        # not change the measured cost, 20.9 s against 18.5 s for 15 cycles; kept as the
        # natural order for a global variable)
        last = [kB, kS, *kK.values()]
        params.setOrdering(gtsam.Ordering.ColamdConstrainedLastNonlinearFactorGraph(g, last))
    opt = gtsam.LevenbergMarquardtOptimizer(g, v, params)
    t1 = time.perf_counter()
    result = opt.optimize()
    t_solve = time.perf_counter() - t1
    e0, e1 = g.error(v), g.error(result)
    # outputs: the cycles' sections in Q_1 = inverse of the gauge pose times world poses
    w_q1 = result.atPose3(Rk(first)).matrix()
    q1_w = geo.invert_pose(w_q1)
    sec = np.concatenate([_in_cycle(frames, c) for c in cycles])
    poses = np.stack([q1_w @ result.atPose3(Xk(int(i))).matrix() for i in sec])
    cyc = [q1_w @ result.atPose3(Rk(int(_in_cycle(frames, c)[0]))).matrix() for c in cycles]
    covs = None
    t_marg = 0.0
    if cfg.marginals:  # of X (world <- P, right perturbation): also Q_1 <- P, since world = Q_1
        t2 = time.perf_counter()
        marg = gtsam.Marginals(g, result)
        covs = np.stack([marg.marginalCovariance(Xk(int(i))) for i in sec])
        t_marg = time.perf_counter() - t2
    joints = unadjusted_joints(cycles, joint_ab, "graph")
    bias = result.atPose3(kB).matrix() if calibrating else np.eye(4)
    scale = float(result.atVector(kS)[0]) if calibrating else 1.0
    info: dict[str, object] = {
        "section_bias": {
            "rotation_deg": [float(x) for x in np.degrees(geo.log_so3(bias[:3, :3]))],
            "translation_m": [float(x) for x in bias[:3, 3]],
        },
        "section_bias_pose": bias.tolist(),
        "section_scale": scale,
        "odometry_scale": {
            u: float(result.atVector(kk)[0]) if calibrating else 1.0 for u, kk in kK.items()
        },
        "factors": {k: int(n) for k, n in counts.items()},
        "variables": int(v.size()),
        "iterations": int(opt.iterations()),
        "error_initial": float(e0),
        "error_final": float(e1),
        "seconds_build": round(t_build, 3),
        "seconds_optimize": round(t_solve, 3),
        "seconds_marginals": round(t_marg, 3),
    }
    log.info(
        "graph: %d variables, %s; error %.4g -> %.4g in %d iterations (%.1f s build, %.1f s "
        "optimise, %.1f s marginals)",
        v.size(),
        counts,
        e0,
        e1,
        opt.iterations(),
        t_build,
        t_solve,
        t_marg,
    )
    return Solution("graph", sec, poses, np.stack(cyc), joints, info, covs)
