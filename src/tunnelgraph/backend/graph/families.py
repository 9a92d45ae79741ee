"""The graph's factor families: one `add_<family>(graph, values, ctx, cfg) -> counts` builder
each, and the registry `FAMILIES` (build order) from which the ablation switches derive.

A builder reads the shared, immutable `Context` (the measurements, the solved frames, the
initial values, the keys, the sigma multipliers of an estimated noise model) and its own config
model (`config.GraphConfig.<family>`), and adds its factors, each with its kind, to the
`Factors` sink (and any variables it owns to the values); counts and per-kind residual
statistics come from the sink.

Variables (`gtsam.symbol_shorthand` / `gtsam.symbol`):
- `X(i)`: Pose3 world <- measurement camera P of frame i, for every frame with a usable
  registration, hand-off frames included (the measurement UAV holds still while the
  registration UAV moves, so those sections tie the cycles together);
- `R(i)`: Pose3 world <- registration camera Q of the same frame i. The hover drift lives in
  the chain of `R(i)` of a cycle; the cycle frame Q_c is `R` at the cycle's first usable frame.
  World = Q_1 (a prior fixes `R` of the first usable frame of cycle 1: the gauge);
- `l(4m + c)`: Point3, corner c of marker m (positions unknown, as in the paper);
- calibration: `b0` Pose3 section bias, `s0` Vector1 section scale, `c0` Vector4 the
  measurement fisheye's intrinsics correction, `k0` / `k1` Vector1 odometry translation scale
  of the measurement / registration UAV.

Families (build order; each switched by `solve.graph.<family>.enabled`):
- registration: `BetweenFactorPose3(R(i), X(i), qTp_i)` with the front-end's covariance scaled
  by `sigma_scale` (the front-end's Hessian covariance is 2-3x optimistic: measured
  frame-to-frame jitter 0.19/0.30/0.10 deg against reported 0.09/0.11/0.035 deg), robust (Huber);
  with the calibration on, the custom factor e = Log((qTp Exp(S_i c))^-1 S_s(R^-1 X B)), S_i
  the registration's sensitivity to the fisheye's intrinsics (front-end);
- telemetry_odometry: `BetweenFactorPose3` between consecutive solved frames of each UAV from
  the autopilot's attitude and optical-flow position, composed over skipped frames, robust;
  with the calibration on, e = Log(T^-1 S_k(A^-1 B)) (optical-flow scale k);
- hover: `BetweenFactorPose3(R(i), R(j), identity)` between consecutive usable frames of a
  cycle, a random walk of the hovering registration camera (sigma per sqrt(s));
- handoff: `BetweenFactorPose3(X(i), X(j), identity)` between consecutive usable frames from
  the last section of a cycle to the first of the next (the measurement UAV holds still while
  the registration UAV moves), the hover wander's sigmas split over the steps;
- gravity: `AttitudeFactorPose3` on X(i) and R(i), one per `every_s`;
- joint_linearity (custom, 3 poses): within L of each joint, sections every `step_m` keep equal
  relative motion, e = Log((A^-1 B)^-1 (B^-1 C)) (a line or a constant-curvature arc), plus in
  `straight` mode rotation-only `BetweenFactorPose3(identity)` between them (equal rotations);
- travel: `BetweenFactorPose3(X(a), X(b))` between sections `every` frames apart, measured by
  the translation-only CPD of ring b (turned by the initial relative rotation) onto ring a in
  P_a; its information is rank 2: only where ring b's centroid lands across the tunnel,
  including the lever arm of a rotation error (not in the calibration stage);
- landmarks: `GenericProjectionFactorCal3_S2(R(i), l)` per marker corner (undistorted, unit
  focal), the corners initialised by planar PnP on each marker's largest view; `RangeFactor3`
  between the corners of a marker (sides, diagonals) give the printed size, the metric scale;
- fisheye_markers: `BearingFactor3D(X(i), l)` per corner the measurement fisheye sees, on
  the landmark family's corner variables (in the calibration stage a custom factor whose
  bearing moves with the fisheye's intrinsics correction, `factors.calibrated_bearing_factor`);
Calibration (`section_bias`, `section_scale`, `fisheye`, `odometry_scale`): variables with
priors, added before the families (`add_calibration`) and after them
(`add_odometry_scale_priors`, which holds the odometry scales unless marker sizes give the
survey a metric scale).
Gauge: `PriorFactorPose3(R(first), identity)`.
Robustness (`solve.graph.robust`): every measurement factor carries the Huber or Cauchy loss,
or, with `gnc`, stays least squares inside GTSAM's graduated non-convexity, which may reject
only the kinds of `robust.gnc.reject` (registrations and marker corners by default).
Not yet: height-above-floor priors.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ... import geometry as geo
from ...config import GraphConfig
from ...records import CycleInfo, FrontendResult, Gravity, LandmarkRays, MarkerBearings, Odometry
from .factors import (
    calibrated_bearing_factor,
    calibrated_factor,
    focal_prior_factor,
    noise,
    registration_camera_value,
    robust,
    scaled_odometry_factor,
    smoothness_factor,
)

Array = NDArray[np.float64]
Counts = dict[str, int]


@dataclass(frozen=True)
class GraphInput:
    """What the graph reads: the registrations and every prior of one survey."""

    res: FrontendResult
    cycles: tuple[CycleInfo, ...]
    handoff: NDArray[np.bool_]  # (F,) frame is in a hand-off (registration UAV moving)
    odometry: dict[str, Odometry]  # "measurement" / "registration"
    gravity: dict[str, Gravity] = field(default_factory=dict)
    landmarks: LandmarkRays | None = None
    fisheye_markers: MarkerBearings | None = None  # the landmarks in the measurement fisheye
    # the prior mean of the fisheye's correction (`cameras.FISHEYE_PARAMETERS`), None = 0: a
    # relinearised pass's front-end used the user's camera already corrected by some c, so
    # the prior on the total correction is one on this pass's increment about c^-1
    fisheye_prior: Array | None = None


@dataclass(frozen=True)
class Keys:
    """GTSAM keys of the graph's global variables."""

    bias: int
    scale: int
    odometry_scale: dict[str, int]  # "measurement" / "registration"
    fisheye: int  # Vector4: the fisheye's intrinsics correction (cameras.FISHEYE_PARAMETERS)
    registration_focal: int  # Cal3f: the registration camera's focal, the survey's = 1

    @staticmethod
    def make() -> Keys:
        import gtsam

        return Keys(
            gtsam.symbol("b", 0),
            gtsam.symbol("s", 0),
            {"measurement": gtsam.symbol("k", 0), "registration": gtsam.symbol("k", 1)},
            gtsam.symbol("c", 0),
            gtsam.symbol("f", 0),
        )


@dataclass(frozen=True)
class Context:
    """The shared, read-only state every family builder sees."""

    data: GraphInput
    frames: NDArray[np.int64]  # solved frames, ascending
    X0: dict[int, Array]  # initial world <- P per solved frame
    R0: dict[int, Array]  # initial world <- Q per solved frame
    joint_ab: list[tuple[int, int]]  # (last of cycle c-1, first of cycle c) per joint
    fps: float
    calibrating: bool  # the calibration variables are in this graph
    keys: Keys
    scales: dict[str, float] = field(default_factory=dict)  # sigma multiplier per factor kind
    fisheye: bool = False  # the fisheye's intrinsics are refined (`fisheye_on`)
    registration_focal: bool = False  # the registration camera's intrinsics variable exists
    registration_distortion: bool = False  # ... as a Cal3Bundler: its distortion refined too

    def in_cycle(self, c: CycleInfo) -> NDArray[np.int64]:
        """The solved frames of cycle c."""
        return in_cycle(self.frames, c)

    def sigma(self, kind: str) -> float:
        """The multiplier of the configured sigmas of a factor kind (1 unless the noise model
        was estimated from the survey, `variance.py`)."""
        return self.scales.get(kind, 1.0)


class Factors:
    """The graph under construction: every factor added with its kind (`registration`,
    `odometry_measurement`, `hover`, ...), so counts and per-kind residual statistics need no
    bookkeeping in the builders."""

    def __init__(self) -> None:
        import gtsam

        self.graph = gtsam.NonlinearFactorGraph()
        self.kinds: list[str] = []

    def add(self, kind: str, factor: Any) -> None:
        self.graph.add(factor)
        self.kinds.append(kind)

    def counts(self) -> Counts:
        """Factors per kind, in the order the kinds first appear."""
        return count_kinds(self.kinds)


def count_kinds(kinds: list[str], skip: tuple[str, ...] = ()) -> Counts:
    """Factors per kind (in the order the kinds first appear), the kinds in `skip` left out."""
    out: Counts = {}
    for k in kinds:
        if k not in skip:
            out[k] = out.get(k, 0) + 1
    return out


def in_cycle(frames: NDArray[np.int64], c: CycleInfo) -> NDArray[np.int64]:
    """The frames (ascending) of `frames` inside cycle c."""
    return frames[(frames >= c.first_frame) & (frames <= c.last_frame)]


def gravity_in_camera(roll: Array, pitch: Array, valid: NDArray[np.bool_], bTc: Array) -> Gravity:
    """Gravity in the camera frame from the autopilot's roll/pitch (body FRD in NED)."""
    r, p = np.nan_to_num(roll), np.nan_to_num(pitch)
    down_b = np.stack([-np.sin(p), np.sin(r) * np.cos(p), np.cos(r) * np.cos(p)], axis=1)
    return Gravity(down_b @ bTc[:3, :3], valid & np.isfinite(roll) & np.isfinite(pitch))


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
    from ...rings import cpd_translation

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
    from ...rings import subsample

    return subsample(points.astype(float), n)


# --- calibration variables -------------------------------------------------------------------


def add_calibration(g: Factors, v: Any, ctx: Context, cfg: GraphConfig) -> None:
    """Section bias B and scale s with their priors, and the odometry scales' variables (their
    priors follow the landmark factors, `add_odometry_scale_priors`); each part held (tight
    prior) when its family is off."""
    import gtsam

    k = ctx.keys
    v.insert(k.bias, gtsam.Pose3())
    # rotation about P's z (the ring's own axis, the direction of travel) is not observable
    # from odometry against registrations: held at zero (measured: it wandered to 3.5 deg
    # without gravity factors and rolled the whole survey)
    on = cfg.section_bias.enabled
    rs = np.radians(cfg.section_bias.sigma_deg) if on else 1e-9
    ms = cfg.section_bias.sigma_m if on else 1e-9
    sig = np.r_[rs, rs, np.radians(0.01), np.full(3, ms)]
    prior_b = gtsam.PriorFactorPose3(k.bias, gtsam.Pose3(), gtsam.noiseModel.Diagonal.Sigmas(sig))
    g.add("calibration_prior", prior_b)
    v.insert(k.scale, np.array([1.0]))
    ss = cfg.section_scale.sigma if cfg.section_scale.enabled else 1e-9
    n_s = gtsam.noiseModel.Isotropic.Sigma(1, ss)
    g.add("calibration_prior", gtsam.PriorFactorVector(k.scale, np.array([1.0]), n_s))
    v.insert(k.fisheye, np.zeros(4))
    sc = np.array(cfg.fisheye.sigmas()) if ctx.fisheye else np.full(4, 1e-9)
    n_c = gtsam.noiseModel.Diagonal.Sigmas(sc)
    prior = ctx.data.fisheye_prior
    c0 = np.asarray(prior, float) if ctx.fisheye and prior is not None else np.zeros(4)
    g.add("calibration_prior", gtsam.PriorFactorVector(k.fisheye, c0, n_c))
    for kk in k.odometry_scale.values():
        v.insert(kk, np.array([1.0]))
    if ctx.registration_distortion:  # (f, k1, k2): GTSAM's own prior
        kf = k.registration_focal
        v.insert(kf, registration_camera_value(True))
        sf = cfg.registration_focal.sigma if cfg.registration_focal.enabled else 1e-9
        nd = gtsam.noiseModel.Diagonal.Sigmas(
            np.array([sf, cfg.registration_distortion.sigma, 1e-9])
        )
        g.add(
            "calibration_prior",
            gtsam.PriorFactorCal3Bundler(kf, registration_camera_value(True), nd),
        )
    elif ctx.registration_focal:
        v.insert(k.registration_focal, registration_camera_value(False))
        nf = gtsam.noiseModel.Isotropic.Sigma(1, cfg.registration_focal.sigma)
        g.add("calibration_prior", focal_prior_factor(nf, k.registration_focal))


def distortion_on(data: GraphInput, cfg: GraphConfig) -> bool:
    """Whether the registration camera's distortion is refined: the family on and the
    front-end's sensitivities to it in the measurements (earlier surveys hold it)."""
    return (
        cfg.calibrating and cfg.registration_distortion.enabled and (data.res.qTp_dqcam is not None)
    )


def fisheye_on(data: GraphInput, cfg: GraphConfig) -> bool:
    """Whether the fisheye's intrinsics are refined: the family on and the front-end's
    sensitivities in the measurements (surveys measured before them hold the intrinsics)."""
    return cfg.fisheye.enabled and data.res.qTp_dcam is not None


def add_odometry_scale_priors(g: Factors, v: Any, ctx: Context, cfg: GraphConfig) -> None:
    """Priors of the odometry scales. The printed marker size is the only metric scale besides
    the odometry: without marker-size factors in this graph the scales are held (measured: left
    free, the survey shrank by 5 m)."""
    import gtsam

    counts = g.counts()
    metric = counts.get("landmark_sizes", 0) > 0 and counts.get("landmark_corners", 0) > 0
    on = cfg.odometry_scale.enabled and metric
    ks = cfg.odometry_scale.sigma if on else 1e-9
    for kk in ctx.keys.odometry_scale.values():
        n1 = gtsam.noiseModel.Isotropic.Sigma(1, ks)
        g.add("odometry_scale_prior", gtsam.PriorFactorVector(kk, np.array([1.0]), n1))


# --- the chain families as arrays ------------------------------------------------------------


@dataclass(frozen=True)
class Betweens:
    """Between factors of one kind as arrays (the chain families without the calibration's
    custom factors): e = Log(T^-1 A^-1 B) with A = `sym_a`(a), B = `sym_b`(b) ("R" or "X"),
    noise of covariance `cov` (sigma multipliers applied) under the configured robust loss,
    or, with `cov` None, of diagonal `sigmas` [rotation rad x3, translation m x3] without
    one. `_add_betweens` makes them GTSAM factors; the keyframe recovery linearises them in
    numpy (`recover.py`)."""

    kind: str
    sym_a: str
    sym_b: str
    a: NDArray[np.int64]
    b: NDArray[np.int64]
    T: Array  # (n, 4, 4)
    cov: Array | None  # (n, 6, 6), robust
    sigmas: Array | None = None  # (n, 6), not robust

    def __len__(self) -> int:
        return int(self.a.size)


def _add_betweens(g: Factors, bw: Betweens, cfg: GraphConfig) -> None:
    """`bw` as `BetweenFactorPose3`s, in its order."""
    import gtsam

    sym = {"R": gtsam.symbol_shorthand.R, "X": gtsam.symbol_shorthand.X}
    ka, kb = sym[bw.sym_a], sym[bw.sym_b]
    for j in range(len(bw)):
        if bw.cov is not None:
            n = noise(bw.cov[j], cfg.robust, 1.0)
        else:
            assert bw.sigmas is not None
            n = gtsam.noiseModel.Diagonal.Sigmas(bw.sigmas[j])
        T = gtsam.Pose3(bw.T[j])
        g.add(bw.kind, gtsam.BetweenFactorPose3(ka(int(bw.a[j])), kb(int(bw.b[j])), T, n))


def registration_betweens(ctx: Context, cfg: GraphConfig) -> Betweens:
    """The registration R(i) -> X(i) of every solved frame with a finite covariance."""
    res = ctx.data.res
    scale = cfg.registration.sigma_scale * ctx.sigma("registration")
    f = ctx.frames[np.isfinite(res.qTp_cov[ctx.frames]).all(axis=(1, 2))]
    return Betweens("registration", "R", "X", f, f, res.qTp[f], res.qTp_cov[f] * scale**2)


def odometry_betweens(ctx: Context, cfg: GraphConfig, uav: str) -> Betweens | None:
    """The UAV's autopilot odometry between consecutive solved frames (composed over the
    frames between them; none across a gap); None without its odometry."""
    od = ctx.data.odometry.get(uav)
    if od is None:
        return None
    kind = f"odometry_{uav}"
    scale = cfg.telemetry_odometry.sigma_scale * ctx.sigma(kind)
    a, b = ctx.frames[:-1], ctx.frames[1:]
    T, C = od.T[a].copy(), od.cov[a] * scale**2  # consecutive frames: the prior itself
    keep = od.valid[a].copy()
    for j in np.flatnonzero(b - a > 1):  # composed over the frames between (none on a gap)
        rel = compose_relative(od, int(a[j]), int(b[j]))
        keep[j] = rel is not None
        if rel is not None:
            T[j], C[j] = rel[0], rel[1] * scale**2
    sym = "X" if uav == "measurement" else "R"
    return Betweens(kind, sym, sym, a[keep], b[keep], T[keep], C[keep])


def _still(
    kind: str, sym: str, frames: NDArray[np.int64], sig_rot: Array, sig_m: Array
) -> Betweens:
    """Identity steps between consecutive `frames`, step k with sigmas (sig_rot[k] rad,
    sig_m[k] m): a camera that (nearly) holds still."""
    n = max(frames.size - 1, 0)
    sig = np.concatenate([np.repeat(sig_rot[:n, None], 3, 1), np.repeat(sig_m[:n, None], 3, 1)], 1)
    eye = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
    return Betweens(kind, sym, sym, frames[:-1].copy(), frames[1:].copy(), eye, None, sig)


def hover_betweens(ctx: Context, cfg: GraphConfig) -> list[Betweens]:
    """Random walk of the hovering registration camera between consecutive solved frames of
    each cycle: sigma grows with sqrt(time)."""
    s = ctx.sigma("hover")
    out = []
    for c in ctx.data.cycles:
        fc = ctx.in_cycle(c)
        w = np.sqrt(np.diff(fc) / ctx.fps)
        rot = np.radians(cfg.hover.sigma_deg_per_sqrt_s) * s * w
        m = cfg.hover.sigma_m_per_sqrt_s * s * w
        out.append(_still("hover", "R", fc, rot, m))
    return out


def handoff_betweens(ctx: Context, cfg: GraphConfig) -> list[Betweens]:
    """The measurement camera holding still across each hand-off: the hover wander's sigmas,
    split over the steps from a to b."""
    frames, s = ctx.frames, ctx.sigma("handoff")
    out = []
    for a, b in ctx.joint_ab:
        fh = frames[(frames >= a) & (frames <= b)]
        w = np.sqrt(np.diff(fh) / max(b - a, 1))
        rot, m = np.radians(cfg.handoff.sigma_deg) * s * w, cfg.handoff.sigma_m * s * w
        out.append(_still("handoff", "X", fh, rot, m))
    return out


def chain_betweens(ctx: Context, cfg: GraphConfig) -> list[Betweens]:
    """Every enabled chain family's factors (registration, each UAV's odometry, hover,
    hand-off) as arrays, in build order; a graph without the calibration variables only."""
    if ctx.calibrating:
        raise ValueError("chain_betweens: the calibration's factors are custom, not between")
    out: list[Betweens | None] = []
    if cfg.registration.enabled:
        out.append(registration_betweens(ctx, cfg))
    if cfg.telemetry_odometry.enabled:
        out += [odometry_betweens(ctx, cfg, u) for u in ("measurement", "registration")]
    if cfg.hover.enabled:
        out += hover_betweens(ctx, cfg)
    if cfg.handoff.enabled:
        out += handoff_betweens(ctx, cfg)
    return [bw for bw in out if bw is not None and len(bw)]


# --- factor families (build order) ------------------------------------------------------------


def add_registration(g: Factors, v: Any, ctx: Context, cfg: GraphConfig) -> None:
    """One registration factor R(i) -> X(i) per solved frame with a finite covariance."""
    from gtsam.symbol_shorthand import R as Rk
    from gtsam.symbol_shorthand import X as Xk

    if not ctx.calibrating:
        _add_betweens(g, registration_betweens(ctx, cfg), cfg)
        return
    res, k = ctx.data.res, ctx.keys
    scale = cfg.registration.sigma_scale * ctx.sigma("registration")
    for i in ctx.frames:
        cov = res.qTp_cov[i]
        if not np.all(np.isfinite(cov)):
            continue
        n = noise(cov, cfg.robust, scale)
        S = None if res.qTp_dcam is None else res.qTp_dcam[i]
        kc = k.fisheye if ctx.fisheye and S is not None and np.all(np.isfinite(S)) else None
        kf = k.registration_focal if ctx.registration_focal else None
        Sk = None
        if ctx.registration_distortion:
            assert res.qTp_dqcam is not None  # `distortion_on`
            Sk = res.qTp_dqcam[i]
        f = calibrated_factor(n, Rk(int(i)), Xk(int(i)), k.bias, k.scale, res.qTp[i], kc, S, kf, Sk)
        g.add("registration", f)


def add_telemetry_odometry(g: Factors, v: Any, ctx: Context, cfg: GraphConfig) -> None:
    """Each UAV's autopilot odometry between consecutive solved frames (composed over the
    frames between them; none across a gap)."""
    from gtsam.symbol_shorthand import R as Rk
    from gtsam.symbol_shorthand import X as Xk

    frames = ctx.frames
    for uav, key in (("measurement", Xk), ("registration", Rk)):
        if not ctx.calibrating:
            bw = odometry_betweens(ctx, cfg, uav)
            if bw is not None:
                _add_betweens(g, bw, cfg)
            continue
        od = ctx.data.odometry.get(uav)
        if od is None:
            continue
        kind = f"odometry_{uav}"
        scale = cfg.telemetry_odometry.sigma_scale * ctx.sigma(kind)
        for a, b in zip(frames[:-1], frames[1:], strict=True):
            rel = compose_relative(od, int(a), int(b))
            if rel is None:
                continue
            n = noise(rel[1], cfg.robust, scale)
            kk = ctx.keys.odometry_scale[uav]
            g.add(kind, scaled_odometry_factor(n, key(int(a)), key(int(b)), kk, rel[0]))


def add_hover(g: Factors, v: Any, ctx: Context, cfg: GraphConfig) -> None:
    """Random walk of the hovering registration camera: sigma grows with sqrt(time)."""
    for bw in hover_betweens(ctx, cfg):
        _add_betweens(g, bw, cfg)


def add_handoff(g: Factors, v: Any, ctx: Context, cfg: GraphConfig) -> None:
    """The measurement camera holds still across each hand-off: the hover wander's sigmas,
    split over the steps from a to b."""
    for bw in handoff_betweens(ctx, cfg):
        _add_betweens(g, bw, cfg)


def add_gravity(g: Factors, v: Any, ctx: Context, cfg: GraphConfig) -> None:
    """The same gravity direction in every cycle: one attitude factor per `every_s` on each
    UAV's poses, the reference taken from cycle 1's initial poses: each UAV's own, or with
    `reference: shared` the registration UAV's for both (`gravity_references`)."""
    import gtsam
    from gtsam.symbol_shorthand import R as Rk
    from gtsam.symbol_shorthand import X as Xk

    step = max(1, int(round(cfg.gravity.every_s * ctx.fps)))
    cycles = ctx.data.cycles
    sig = np.radians(cfg.gravity.sigma_deg) * ctx.sigma("gravity")
    refs = gravity_references(ctx, cfg.gravity.reference)
    for uav, key in (("measurement", Xk), ("registration", Rk)):
        grav = ctx.data.gravity.get(uav)
        if grav is None or uav not in refs:
            continue
        ref = gtsam.Unit3(refs[uav])
        for c in cycles:
            fc = ctx.in_cycle(c)
            fc = fc[grav.valid[fc]][::step]
            if fc.size == 0:
                continue
            n = gtsam.noiseModel.Isotropic.Sigma(2, sig * np.sqrt(fc.size))
            for i in fc:
                meas = gtsam.Unit3(grav.down_c[i])
                g.add("gravity", gtsam.AttitudeFactorPose3(key(int(i)), ref, n, meas))


def gravity_references(ctx: Context, reference: str) -> dict[str, Array]:
    """Each UAV's down direction in Q_1 (unit 3-vectors): the mean over cycle 1 of its measured
    down mapped through its initial poses; with `reference` "shared" the registration UAV's
    for both when it has gravity (its poses in cycle 1 are the hover's, near Q_1 itself,
    while the measurement UAV's are the chained registrations and carry their pitch bias)."""
    refs: dict[str, Array] = {}
    for uav, init in (("measurement", ctx.X0), ("registration", ctx.R0)):
        grav = ctx.data.gravity.get(uav)
        if grav is None:
            continue
        c1 = [int(i) for i in ctx.in_cycle(ctx.data.cycles[0]) if grav.valid[i]]
        if not c1:
            continue
        down_w = np.mean([init[i][:3, :3] @ grav.down_c[i] for i in c1], axis=0)
        refs[uav] = down_w / np.linalg.norm(down_w)
    if reference == "shared" and "registration" in refs and "measurement" in refs:
        refs["measurement"] = refs["registration"]
    return refs


def add_joint_linearity(g: Factors, v: Any, ctx: Context, cfg: GraphConfig) -> None:
    """The paper's joint assumptions as smoothness factors over sections `step_m` apart within
    `length_m` of each joint (and, `straight`, equal rotations between them)."""
    import gtsam
    from gtsam.symbol_shorthand import X as Xk

    jl = cfg.joint_linearity
    s = ctx.sigma("joint_smoothness")
    sr, sm = np.radians(jl.sigma_deg) * s, jl.sigma_m * s
    sig = np.r_[np.full(3, sr), sm, sm, jl.axial_sigma_m * s]
    n = robust(gtsam.noiseModel.Diagonal.Sigmas(sig), cfg.robust)
    sr_r = np.radians(jl.sigma_deg) * ctx.sigma("joint_rotation")
    nr = gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, sr_r), np.full(3, 1e3)])
    pos = {int(i): ctx.X0[int(i)][:3, 3] for i in ctx.frames}
    for a, b in ctx.joint_ab:
        if a not in pos or b not in pos:
            continue
        seq = joint_samples(ctx.frames, pos, a, b, jl.length_m, jl.step_m)
        for p, q, r in zip(seq[:-2], seq[1:-1], seq[2:], strict=True):
            g.add("joint_smoothness", smoothness_factor(n, Xk(p), Xk(q), Xk(r)))
        if jl.mode == "straight":  # and they keep their rotation
            for p, q in zip(seq[:-1], seq[1:], strict=True):
                g.add("joint_rotation", gtsam.BetweenFactorPose3(Xk(p), Xk(q), gtsam.Pose3(), nr))


def add_travel(g: Factors, v: Any, ctx: Context, cfg: GraphConfig) -> None:
    """Ring-to-ring alignments `every` solved frames apart (rank-2 information); not in the
    calibration stage."""
    import gtsam
    from gtsam.symbol_shorthand import X as Xk

    if ctx.calibrating:
        return
    tr, res = cfg.travel, ctx.data.res
    sigma = tr.sigma_m * ctx.sigma("travel")
    seq = ctx.frames[:: max(1, tr.every)]
    for a, b in zip(seq[:-1], seq[1:], strict=True):
        ra, rb = res.section(int(a)), res.section(int(b))
        if len(ra) < 20 or len(rb) < 20:
            continue
        R_ab = (geo.invert_pose(ctx.X0[int(a)]) @ ctx.X0[int(b)])[:3, :3]
        T, pbar, ok = ring_alignment(_sample(ra, tr.points), _sample(rb, tr.points), R_ab)
        if not ok or not np.all(np.isfinite(T)):
            continue
        n = robust(
            gtsam.noiseModel.Gaussian.Information(travel_information(pbar, sigma)), cfg.robust
        )
        g.add("travel", gtsam.BetweenFactorPose3(Xk(int(a)), Xk(int(b)), gtsam.Pose3(T), n))


def add_landmarks(g: Factors, v: Any, ctx: Context, cfg: GraphConfig) -> None:
    """Marker corners: their variables (placed from each marker's largest view), the printed
    size between them, and a projection factor per corner view of every `every`-th frame of
    the survey: in a graph thinned to every `frame_stride`-th frame (the calibration stage),
    every `every // frame_stride`-th of its frames (all of them when the stride is at least
    `every`; thinning twice left the stage one landmark view in 300 frames, and on a 3 % grade,
    where a marker is seen from the next hover point in a few frames only, it lost the metric
    scale: section and odometry scales +6-10 %)."""
    import gtsam
    from gtsam.symbol_shorthand import R as Rk

    lm = ctx.data.landmarks
    if lm is None or not len(lm.id):
        return
    K = gtsam.Cal3_S2(1.0, 1.0, 0.0, 0.0, 0.0)
    n = robust(
        gtsam.noiseModel.Isotropic.Sigma(2, lm.sigma * ctx.sigma("landmark_corners")), cfg.robust
    )
    step = max(1, cfg.landmarks.every // max(1, cfg.frame_stride))
    use = set(int(i) for i in ctx.frames[::step])
    rows = np.nonzero(np.isin(lm.frame, list(use)))[0]
    rows = rows[np.all(np.isfinite(lm.corners[rows]), axis=(1, 2))]
    # each marker's corners start from its largest view (the shortest side longest): a
    # small, distant view gives a poor first placement (measured: at half resolution the
    # first views from the previous hover left a 2 deg joint error from cycle 3 on)
    largest = largest_views(lm.id[rows], lm.corners[rows], rows)
    placed: set[int] = set()
    ns = gtsam.noiseModel.Isotropic.Sigma(1, cfg.landmarks.size_sigma_m)
    for mid, k in sorted(largest.items()):
        cam = corners_in_camera(lm.corners[k], lm.size_m)
        if cam is None:
            continue
        keys = [gtsam.symbol("l", 4 * mid + c) for c in range(4)]
        for c in range(4):
            v.insert(keys[c], geo.transform_points(ctx.R0[int(lm.frame[k])], cam[c : c + 1])[0])
        placed.add(mid)
        # the printed size: sides and diagonals, the survey's metric scale
        for a, b in ((0, 1), (1, 2), (2, 3), (3, 0), (0, 2), (1, 3)):
            d = lm.size_m * (np.sqrt(2.0) if (a + b) % 2 == 0 else 1.0)
            g.add("landmark_sizes", gtsam.RangeFactor3(keys[a], keys[b], float(d), ns))
    kf = ctx.keys.registration_focal
    for row in rows:
        f, mid = int(lm.frame[row]), int(lm.id[row])
        if mid not in placed:
            continue
        keys = [gtsam.symbol("l", 4 * mid + c) for c in range(4)]
        for c in range(4):
            uv = lm.corners[row, c].astype(float)
            fc: Any
            if ctx.registration_distortion:  # focal and distortion variables: GTSAM's SfM
                fc = gtsam.GeneralSFMFactor2Cal3Bundler(uv, n, Rk(f), keys[c], kf)
            elif ctx.registration_focal:  # the focal a variable: GTSAM's own SfM factor
                fc = gtsam.GeneralSFMFactor2Cal3f(uv, n, Rk(f), keys[c], kf)
            else:
                fc = gtsam.GenericProjectionFactorCal3_S2(uv, n, Rk(f), keys[c], K)
            g.add("landmark_corners", fc)


def add_fisheye_markers(g: Factors, v: Any, ctx: Context, cfg: GraphConfig) -> None:
    """A bearing factor X(f) -> corner per corner of every marker the measurement fisheye sees
    in every `every`-th frame (thinned as the landmarks are), for the markers the landmark
    family placed (the registration camera's views hold their metric position): native
    `BearingFactor3D`, or in the calibration stage with the fisheye refined the custom factor
    that moves the bearing with the intrinsics correction. The calibration's propagated
    uncertainty (`propagate.py`) leaves out the bearings' own dependence on it."""
    import gtsam
    from gtsam.symbol_shorthand import X as Xk

    fm = ctx.data.fisheye_markers
    if fm is None or not len(fm.id):
        return
    n = robust(
        gtsam.noiseModel.Isotropic.Sigma(2, fm.sigma * ctx.sigma("fisheye_markers")), cfg.robust
    )
    step = max(1, cfg.fisheye_markers.every // max(1, cfg.frame_stride))
    use = set(int(i) for i in ctx.frames[::step])
    # in the calibration stage with the fisheye refined, each bearing moves with its intrinsics
    # correction (custom factor); the second stage reads bearings the estimate corrected
    with_c = ctx.calibrating and ctx.fisheye and fm.dcam is not None
    for row in np.flatnonzero(np.isin(fm.frame, list(use))):
        f, mid = int(fm.frame[row]), int(fm.id[row])
        keys = [gtsam.symbol("l", 4 * mid + c) for c in range(4)]
        if not all(v.exists(k) for k in keys) or not np.all(np.isfinite(fm.bearings[row])):
            continue
        for c in range(4):
            b0 = np.asarray(fm.bearings[row, c], float)
            if with_c:
                assert fm.dcam is not None
                J = np.asarray(fm.dcam[row, c], float)
                fac = calibrated_bearing_factor(n, Xk(f), keys[c], ctx.keys.fisheye, b0, J)
            else:
                fac = gtsam.BearingFactor3D(Xk(f), keys[c], gtsam.Unit3(b0), n)
            g.add("fisheye_markers", fac)


Builder = Callable[[Factors, Any, Context, GraphConfig], None]

# name (= the `solve.graph` key) -> builder, in build order
FAMILIES: dict[str, Builder] = {
    "registration": add_registration,
    "telemetry_odometry": add_telemetry_odometry,
    "hover": add_hover,
    "handoff": add_handoff,
    "gravity": add_gravity,
    "joint_linearity": add_joint_linearity,
    "travel": add_travel,
    "landmarks": add_landmarks,
    "fisheye_markers": add_fisheye_markers,
}
# families of calibration variables (`add_calibration`, `add_odometry_scale_priors`)
CALIBRATION_FAMILIES = (
    "section_bias",
    "section_scale",
    "fisheye",
    "registration_focal",
    "registration_distortion",
    "odometry_scale",
)


def ablation_switches() -> tuple[str, ...]:
    """Every family `compare --ablation` toggles: all but the registrations (without them
    there is nothing to solve), then the calibration families."""
    return tuple(f for f in FAMILIES if f != "registration") + CALIBRATION_FAMILIES
