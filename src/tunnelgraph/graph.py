"""The joint factor graph (`--method graph`), first slice: native GTSAM factors only.

Variables (`gtsam.symbol_shorthand`):
- `X(i)`: Pose3 world <- measurement camera P of frame i, for every frame with a usable
  registration, hand-off frames included (the measurement UAV holds still while the
  registration UAV moves, so those sections tie the cycles together);
- `R(i)`: Pose3 world <- registration camera Q of the same frame i. The hover drift lives in
  the chain of `R(i)` of a cycle; the cycle frame Q_c is `R` at the cycle's first usable frame.
World = Q_1 (a prior fixes `R` of the first usable frame of cycle 1: the gauge).

Factors (each family can be switched off; all native):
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
- gravity: `AttitudeFactorPose3` on X(i) and R(i), one per `gravity_every_s`: the direction of
  gravity from each UAV's roll/pitch must be the same world direction in every cycle. The
  world's down is that UAV's mean measured down over cycle 1 (in the initial poses), so each
  autopilot's constant attitude bias cancels; `gravity_sigma_deg` bounds what is left (bias drift
  between cycles) for each cycle as a whole (the factors of a cycle share it);
- gauge: `PriorFactorPose3(R(first), identity)`.
- section bias (calibration): one Pose3 `b0`, the systematic pose error of the triangulated
  cross-section in P (a tilted or offset laser plane, a fisheye scale error all make the ring
  look rotated/shifted relative to the camera): registrations become the custom factor
  e = Log(qTp^-1 R^-1 X B) (analytic Jacobians, tested). Observable because the telemetry's
  motion of X and the registered motion of X B disagree by B. Its translation is held at zero by
  default (`section_bias_sigma_m` 1 mm): left free it absorbs the mismatch between the
  rangefinder's height and the registrations (0.39 m on the paper survey), not a calibration.
Not yet in this slice: landmark rays, joint linearity, travel directions, height priors,
scale (focal-length) calibration, odometry scale (issue 5).

Tangent conventions: GTSAM Pose3, [rotation, translation], right perturbation, as the front-end
writes its covariances.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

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
    section_bias_stride: int = 10
    robust: str = "huber"  # "huber" | "cauchy" | "none"
    robust_k: float = 1.345
    landmarks: bool = True
    landmark_every: int = 10  # use the marker observations of every n-th graph frame
    frame_stride: int = 1  # use every n-th usable frame (plus each cycle's first and last)
    max_iterations: int = 100
    relative_tolerance: float = 1e-6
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


def biased_registration_error(
    qTp: Array, R: Array, X: Array, B: Array, want_jacobians: bool = True
) -> tuple[Array, list[Array]]:
    """Error and Jacobians of the registration with a constant section bias B (Pose3 in P).

    The registration sees the ring as if the camera were at X B (B: the systematic pose error
    of the triangulated section, e.g. from a tilted laser plane), so
    e = Log(qTp^-1 R^-1 X B), tangent [rotation, translation], right perturbations of R, X, B.
    Jacobians by the chain rule through GTSAM's own Pose3 Jacobians."""
    import gtsam

    Fm = {"order": "F"}
    H1, H2 = np.zeros((6, 6), **Fm), np.zeros((6, 6), **Fm)
    H3, H4 = np.zeros((6, 6), **Fm), np.zeros((6, 6), **Fm)
    H5, H6 = np.zeros((6, 6), **Fm), np.zeros((6, 6), **Fm)
    Hl = np.zeros((6, 6), **Fm)
    Rp, Xp, Bp, Mp = gtsam.Pose3(R), gtsam.Pose3(X), gtsam.Pose3(B), gtsam.Pose3(qTp)
    XB = Xp.compose(Bp, H1, H2)  # d XB / d X, d XB / d B
    D = Rp.between(XB, H3, H4)  # d D / d R, d D / d XB
    E = Mp.between(D, H5, H6)  # d E / d D = H6
    e = gtsam.Pose3.Logmap(E, Hl)
    if not want_jacobians:
        return e, []
    A = Hl @ H6
    return e, [A @ H3, A @ H4 @ H1, A @ H4 @ H2]


def _biased_factor(noise, kR: int, kX: int, kB: int, qTp: Array):  # type: ignore[no-untyped-def]
    import gtsam

    def error(this, values, jacobians):  # type: ignore[no-untyped-def]
        R = values.atPose3(kR).matrix()
        X = values.atPose3(kX).matrix()
        B = values.atPose3(kB).matrix()
        e, J = biased_registration_error(qTp, R, X, B, jacobians is not None)
        if jacobians is not None:
            jacobians[0], jacobians[1], jacobians[2] = J
        return e

    return gtsam.CustomFactor(noise, [kR, kX, kB], error)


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
    if not cfg.section_bias:
        return _solve_graph(data, cfg, fps)
    t0 = time.perf_counter()
    stage1 = replace(cfg, frame_stride=cfg.section_bias_stride, marginals=False)
    est = _solve_graph(data, stage1, fps)
    B = np.asarray(est.info["section_bias_pose"], float)
    res = data.res
    fixed = FrontendResult(**{**res.__dict__, "qTp": res.qTp @ geo.invert_pose(B)})
    sol = _solve_graph(replace(data, res=fixed), replace(cfg, section_bias=False), fps)
    info = dict(sol.info)
    info["section_bias"] = est.info["section_bias"]
    info["section_bias_stage_seconds"] = round(time.perf_counter() - t0, 3)
    info["section_bias_stage_iterations"] = est.info["iterations"]
    return replace(sol, info=info)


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
    kB = gtsam.symbol("b", 0)
    if cfg.section_bias:
        v.insert(kB, gtsam.Pose3())
        # rotation about P's z (the ring's own axis, the direction of travel) is not observable
        # from odometry against registrations: held at zero (measured: it wandered to 3.5 deg
        # without gravity factors and rolled the whole survey)
        rs = np.radians(cfg.section_bias_sigma_deg)
        sig = np.r_[rs, rs, np.radians(0.01), np.full(3, cfg.section_bias_sigma_m)]
        g.add(gtsam.PriorFactorPose3(kB, gtsam.Pose3(), gtsam.noiseModel.Diagonal.Sigmas(sig)))
    if cfg.registration:
        for i in frames:
            cov = res.qTp_cov[i]
            if not np.all(np.isfinite(cov)):
                continue
            n = _noise(cov, cfg, cfg.registration_sigma_scale)
            if cfg.section_bias:
                g.add(_biased_factor(n, Rk(int(i)), Xk(int(i)), kB, res.qTp[i]))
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
                g.add(gtsam.BetweenFactorPose3(key(int(a)), key(int(b)), gtsam.Pose3(rel[0]), n))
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
    if cfg.landmarks and data.landmarks is not None and len(data.landmarks.id):
        counts["landmark_corners"] = 0
        lm = data.landmarks
        K = gtsam.Cal3_S2(1.0, 1.0, 0.0, 0.0, 0.0)
        n = _robust(gtsam.noiseModel.Isotropic.Sigma(2, lm.sigma), cfg)
        use = set(int(i) for i in frames[:: max(1, cfg.landmark_every)])
        placed: set[int] = set()
        for k in np.nonzero(np.isin(lm.frame, list(use)))[0]:
            f, mid = int(lm.frame[k]), int(lm.id[k])
            if not np.all(np.isfinite(lm.corners[k])):
                continue
            keys = [gtsam.symbol("l", 4 * mid + c) for c in range(4)]
            if mid not in placed:
                cam = corners_in_camera(lm.corners[k], lm.size_m)
                if cam is None:
                    continue
                for c in range(4):
                    v.insert(keys[c], geo.transform_points(R0[f], cam[c : c + 1])[0])
                placed.add(mid)
            for c in range(4):
                g.add(
                    gtsam.GenericProjectionFactorCal3_S2(
                        lm.corners[k, c].astype(float), n, Rk(f), keys[c], K
                    )
                )
                counts["landmark_corners"] += 1
    t_build = time.perf_counter() - t0
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(cfg.max_iterations)
    params.setRelativeErrorTol(cfg.relative_tolerance)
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
    bias = result.atPose3(kB).matrix() if cfg.section_bias else np.eye(4)
    info: dict[str, object] = {
        "section_bias": {
            "rotation_deg": [float(x) for x in np.degrees(geo.log_so3(bias[:3, :3]))],
            "translation_m": [float(x) for x in bias[:3, 3]],
        },
        "section_bias_pose": bias.tolist(),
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
