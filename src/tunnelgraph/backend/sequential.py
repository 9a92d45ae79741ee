"""The source method's back-ends: plain chaining (`none`) and the sequential correction.

Frames: the registration gives `qTp` (Q_c <- P) for every section of cycle c. The solution is
every usable section's pose in the first cycle's registration frame Q_1 (`Q1Tp`), the frame the
paper reports in.

- Chaining (eq. 1, 3): at the joint of cycles c-1 and c the measurement camera holds still, so
  the last usable section `a` of c-1 and the first usable section `b` of c share one absolute
  pose: `Q_{c-1}T_{Q_c} = Q_{c-1}T_{P_a} (Q_cT_{P_b})^-1`, and `Q1T_{Q_c}` is the product.
- Pose adjustment (eq. 9, 10): at every joint the mean travel direction at the end of c-1
  (`d_e`, in Q_{c-1}) and at the beginning of c (`d_b`, in Q_c) should agree once both are in
  one frame, because near a joint the sections move on a straight line with constant rotation.
  `d_b` mapped into Q_{c-1} by the chained rotation is turned onto `d_e` by the Rodrigues
  rotation about `d_b' x d_e` by their angle (eq. 9), applied about the origin of Q_c as the
  paper says. That rotation moves the joint section, so a translation-only 3D-3D registration of
  the last section of c-1 and the rotated first section of c restores the overlap (the paper's
  `t_hat`). The corrected joint transform is composed into every later cycle (eq. 10's
  recursion).

Eq. 9 is written in the paper for row vectors (`Y R`); this module uses column vectors
(`R y`), so the correction is the rotation that maps d_b' onto d_e, left-multiplied.

Joint direction (`joint_direction`): the paper reads each side's direction as the mean `d_bar`
of the inlier d over the window (`mean`). On a curve of curvature kappa the mean of a window
of length L that ends (or starts) at the joint is the tangent L/2 from the joint, so the two
means differ by the turn kappa (L_e + L_b) / 2 even when the chaining is exact, and eq. 9
rotates the next cycle by that much. `arc` (the non-linear joint direction the paper names as
future work) fits a constant-curvature model to each window and reads it at the joint section
(`fit_arc`, `arc_joint_direction`):

    basis  e3 = the window's mean direction, e1 = Q_c's x axis made orthogonal to e3,
           e2 = e3 x e1 (for a level camera and a level tunnel e2 is the vertical)
    heading  a_k = atan2(d_k . e1, d_k . e3),  pitch  b_k = atan2(d_k . e2, |d_k - (d_k . e2) e2|)
    model  a(s) = a_0 + kappa_a s,  b(s) = b_0 + kappa_b s

with s_k the along-track position of pair k: the midpoint of its two sections' positions in
Q_c (from their registrations), projected on e3, relative to the joint section (s <= 0 at the
end of a cycle, s >= 0 at its beginning). The four parameters are the least-squares fit over
the window's inlier pairs (the k-nearest-neighbour test has already removed the outliers);
the joint direction is the model's at s = 0: cos(b_0) (sin(a_0) e1 + cos(a_0) e3) + sin(b_0) e2.
For a circular arc about the e2 axis (a horizontal curve seen by a level camera) heading is
exactly linear in arc length and pitch constant; the projection of arc length on e3 differs
from it by (kappa s)^2 / 6, so the model is exact to that order. A straight tunnel gives
kappa_a = kappa_b = 0 up to noise, and `arc` then reads the mean's direction plus the noise of
two fitted slopes (its price: the intercept at the window's end is about 2x noisier than the
mean at its middle).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .. import geometry as geo
from ..errors import TunnelgraphError
from ..records import CycleInfo, DirectionWindow, FrontendResult, Joint, Solution
from ..rings import cpd_translation, subsample_indices

log = logging.getLogger(__name__)
Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

_MIN_ANGLE = 1e-12  # rad; smaller rotations are treated as none
_MIN_ARC_PAIRS = 3  # inlier pairs a constant-curvature fit needs (4 parameters, 2 per pair)
_MIN_ARC_SPAN_M = 1e-3  # along-track extent of a window below which no slope can be fitted


@dataclass(frozen=True)
class SequentialSettings:
    """The `solve.sequential` config section."""

    stabilization: bool = True
    pose_adjustment: bool = True
    joint_translation: str = "cpd"  # "cpd" | "none"
    cpd_m_points: int = 1000  # data points of the joint 3D-3D registration (paper's M)
    cpd_n_points: int = 100  # GMM centroids (paper's N)
    joint_direction: str = "mean"  # "mean" (paper) | "arc" (constant-curvature fit at the joint)


@dataclass(frozen=True)
class ArcFit:
    """A constant-curvature model of the travel direction along one window (module docstring).

    basis: (3, 3) rows e1, e2, e3 in Q_c. a0, b0: heading and pitch (rad) at s = 0 (the joint
    section). kappa_a, kappa_b: their rates (rad/m, = curvature of the path in the e1-e3 and
    e2-e3 planes). n: inlier pairs used. rms_rad: RMS of the heading and pitch residuals.
    """

    basis: Array
    a0: float
    b0: float
    kappa_a: float
    kappa_b: float
    n: int
    rms_rad: float

    def direction(self, s: float = 0.0) -> Array:
        """Unit travel direction (Q_c) of the model at along-track position s (m)."""
        a = self.a0 + self.kappa_a * s
        b = self.b0 + self.kappa_b * s
        e1, e2, e3 = self.basis
        return np.cos(b) * (np.sin(a) * e1 + np.cos(a) * e3) + np.sin(b) * e2


def arc_basis(e3: Array) -> Array:
    """(3, 3) rows e1, e2, e3: e3 the unit reference direction, e1 the x axis of its frame made
    orthogonal to e3 (the z axis when e3 is along x), e2 = e3 x e1."""
    e3 = np.asarray(e3, float) / np.linalg.norm(e3)
    ref = np.array([1.0, 0.0, 0.0]) if abs(e3[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    e1 = ref - (ref @ e3) * e3
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(e3, e1), e3])


def heading_pitch(d: Array, basis: Array) -> tuple[Array, Array]:
    """(heading, pitch) in rad of unit directions d (K, 3) in `basis` (`arc_basis`)."""
    c = np.asarray(d, float) @ np.asarray(basis).T  # components along e1, e2, e3
    return np.arctan2(c[:, 0], c[:, 2]), np.arctan2(c[:, 1], np.hypot(c[:, 0], c[:, 2]))


def fit_arc(d: Array, s: Array, reference: Array | None = None) -> ArcFit | None:
    """Least-squares constant-curvature fit of unit directions d (K, 3) at along-track positions
    s (K,) in m (module docstring); `reference`: the basis's e3 (default: the normalised mean of
    d). None when fewer than 3 pairs or their positions span under 1 mm."""
    d = np.asarray(d, float)
    s = np.asarray(s, float)
    if d.shape[0] < _MIN_ARC_PAIRS or np.ptp(s) < _MIN_ARC_SPAN_M:
        return None
    e3 = np.asarray(reference, float) if reference is not None else d.mean(axis=0)
    basis = arc_basis(e3)
    a, b = heading_pitch(d, basis)
    A = np.stack([np.ones_like(s), s], axis=1)
    (a0, ka), (b0, kb) = np.linalg.lstsq(A, np.stack([a, b], axis=1), rcond=None)[0].T
    res = np.concatenate([a - A @ [a0, ka], b - A @ [b0, kb]])
    rms = float(np.sqrt(np.mean(res**2)))
    return ArcFit(basis, float(a0), float(b0), float(ka), float(kb), int(d.shape[0]), rms)


def pair_positions(frames: IntArray, qTp: Array) -> Array:
    """(K, 3) position of each ell-pair in Q_c (m): the midpoint of its two sections' origins."""
    f = np.asarray(frames, np.int64).reshape(-1, 2)
    return 0.5 * (qTp[f[:, 0], :3, 3] + qTp[f[:, 1], :3, 3])


def arc_joint_direction(
    window: DirectionWindow, qTp: Array, joint_frame: int
) -> tuple[Array, ArcFit | None]:
    """The window's travel direction at its joint section (Q_c, unit) by `fit_arc` over its
    inlier pairs, s measured from the joint section's position along the window's mean; and the
    fit. NaN (and None) when the window has no mean or too few inlier pairs for a fit."""
    mean = np.asarray(window.mean, float)
    inl = np.asarray(window.inlier, bool) & np.all(np.isfinite(window.d), axis=1)
    if not np.all(np.isfinite(mean)) or not inl.any():
        return np.full(3, np.nan), None
    e3 = mean / np.linalg.norm(mean)
    pos = pair_positions(window.frames[inl], qTp)
    s = (pos - qTp[joint_frame, :3, 3]) @ e3
    fit = fit_arc(window.d[inl], s, e3)
    if fit is None:
        return np.full(3, np.nan), None
    return fit.direction(0.0), fit


def rodrigues_align(a: Array, b: Array) -> tuple[Array, Array, float]:
    """(R, axis, angle): the rotation about a x b by their angle, so that R a is along b."""
    a = np.asarray(a, float) / np.linalg.norm(a)
    b = np.asarray(b, float) / np.linalg.norm(b)
    cr = np.cross(a, b)
    s, c = float(np.linalg.norm(cr)), float(np.clip(a @ b, -1.0, 1.0))
    angle = float(np.arctan2(s, c))
    if s < _MIN_ANGLE:
        if c > 0:
            return np.eye(3), np.zeros(3), 0.0
        raise TunnelgraphError("opposite mean directions at a joint: no unique rotation")
    axis = cr / s
    return geo.exp_so3(axis * angle), axis, angle


def joint_frames(ok: NDArray[np.bool_], prev: CycleInfo, cur: CycleInfo) -> tuple[int, int]:
    """(a, b): the last usable section of `prev` and the first usable section of `cur`."""
    a_idx = np.nonzero(ok[prev.first_frame : prev.last_frame + 1])[0]
    b_idx = np.nonzero(ok[cur.first_frame : cur.last_frame + 1])[0]
    if a_idx.size == 0 or b_idx.size == 0:
        c = prev.index if a_idx.size == 0 else cur.index
        raise TunnelgraphError(f"cycle {c} has no usable registration: cannot chain the cycles")
    return prev.first_frame + int(a_idx[-1]), cur.first_frame + int(b_idx[0])


def chain(
    qTp: Array, ok: NDArray[np.bool_], cycles: tuple[CycleInfo, ...]
) -> tuple[Array, list[tuple[int, int]]]:
    """Eq. 3 per joint: (C, 4, 4) Q_{c-1} <- Q_c (identity for c = 1) and the joint frames."""
    rel = np.repeat(np.eye(4)[None], len(cycles), axis=0)
    frames = []
    for k in range(1, len(cycles)):
        a, b = joint_frames(ok, cycles[k - 1], cycles[k])
        rel[k] = qTp[a] @ geo.invert_pose(qTp[b])
        frames.append((a, b))
    return rel, frames


def _window(windows: tuple[DirectionWindow, ...], cycle: int, side: str) -> DirectionWindow | None:
    for w in windows:
        if w.cycle == cycle and w.side == side:
            return w
    return None


def window_direction(
    windows: tuple[DirectionWindow, ...],
    cycle: int,
    side: str,
    qTp: Array,
    joint_frame: int,
    mode: str = "mean",
) -> tuple[Array, str]:
    """(direction in Q_cycle, note) of one side of a joint: the window's mean d_bar (`mean`, the
    paper) or the constant-curvature fit read at the joint section `joint_frame` (`arc`). An
    arc fit that is impossible (too few inlier pairs, no extent) falls back to the mean and
    says so in the note. NaN when the window is missing or has no mean."""
    w = _window(windows, cycle, side)
    if w is None:
        return np.full(3, np.nan), ""
    if mode == "mean":
        return np.asarray(w.mean, float), ""
    if mode != "arc":
        raise TunnelgraphError(f"joint_direction {mode!r}: choose mean or arc")
    d, fit = arc_joint_direction(w, qTp, joint_frame)
    if fit is None:
        return np.asarray(w.mean, float), f"cycle {cycle} {side}: no arc fit, mean used"
    return d, ""


def adjust_joint(
    rel: Array,
    d_end: Array,
    d_begin: Array,
    section_a: NDArray[np.floating[Any]] | None = None,
    qTp_a: Array | None = None,
    section_b: NDArray[np.floating[Any]] | None = None,
    qTp_b: Array | None = None,
    settings: SequentialSettings | None = None,
) -> tuple[Array, Array, float, Array]:
    """Eq. 9 and the translation fix at one joint.

    rel: Q_{c-1} <- Q_c from the chaining. d_end (Q_{c-1}), d_begin (Q_c): mean directions.
    With the joint sections (points in their P frames) and their registrations, the rotated
    section b is registered onto section a by translation-only CPD (the paper's `t_hat`);
    without them (or with joint_translation "none") the rotation stays about Q_c's origin.
    Returns (corrected rel, axis, angle rad, translation fix in Q_{c-1}).
    """
    cfg = settings or SequentialSettings()
    R_corr, axis, angle = rodrigues_align(rel[:3, :3] @ d_begin, d_end)
    out = rel.copy()
    out[:3, :3] = R_corr @ rel[:3, :3]  # about the origin of Q_c: its position is unchanged
    fix = np.zeros(3)
    use_cpd = cfg.joint_translation == "cpd" and section_a is not None and section_b is not None
    if use_cpd:
        assert qTp_a is not None and qTp_b is not None
        pa = np.asarray(section_a, float)
        pb = np.asarray(section_b, float)
        X = geo.transform_points(qTp_a, pa[subsample_indices(pa, cfg.cpd_m_points)])
        Y = geo.transform_points(out @ qTp_b, pb[subsample_indices(pb, cfg.cpd_n_points)])
        # start from the translation that puts the two sections' origins together again
        t0 = qTp_a[:3, 3] - (out @ qTp_b)[:3, 3]
        fix = cpd_translation(X, Y, t0=t0).t
        out[:3, 3] += fix
    return out, axis, angle, fix


def compose(rel: Array) -> Array:
    """(C, 4, 4) Q_1 <- Q_c from the per-joint Q_{c-1} <- Q_c (eq. 1)."""
    out = np.empty_like(rel)
    out[0] = np.eye(4)
    for k in range(1, rel.shape[0]):
        out[k] = out[k - 1] @ rel[k]
    return out


def _section_frames(ok: NDArray[np.bool_], cycles: tuple[CycleInfo, ...]) -> IntArray:
    inside = np.zeros_like(ok)
    for c in cycles:
        inside[c.first_frame : c.last_frame + 1] = True
    return np.nonzero(ok & inside)[0].astype(np.int64)


def place(
    res: FrontendResult, cycles: tuple[CycleInfo, ...], cycle_poses: Array
) -> tuple[IntArray, Array]:
    """(frames, Q_1 <- P) of every usable section given Q_1 <- Q_c."""
    frames = _section_frames(res.ok, cycles)
    cyc_of = np.empty(res.ok.shape[0], np.int64)
    for k, c in enumerate(cycles):
        cyc_of[c.first_frame : c.last_frame + 1] = k
    poses = np.einsum("kij,kjl->kil", cycle_poses[cyc_of[frames]], res.qTp[frames])
    return frames, poses


def unadjusted_joints(
    cycles: tuple[CycleInfo, ...], joint_ab: list[tuple[int, int]], note: str
) -> tuple[Joint, ...]:
    """Joint records of a method that applies no eq. 9 correction."""
    nan, zero = np.full(3, np.nan), np.zeros(3)
    return tuple(
        Joint(cycles[k + 1].index, ab, nan, nan, 0.0, zero, zero, False, note)
        for k, ab in enumerate(joint_ab)
    )


def solve_none(res: FrontendResult, cycles: tuple[CycleInfo, ...]) -> Solution:
    """Chaining of the registrations across cycles (eq. 1, 3), no correction at all."""
    rel, jf = chain(res.qTp, res.ok, cycles)
    cyc = compose(rel)
    frames, poses = place(res, cycles, cyc)
    return Solution("none", frames, poses, cyc, unadjusted_joints(cycles, jf, "method none"))


def solve_sequential(
    res: FrontendResult,
    windows: tuple[DirectionWindow, ...],
    cycles: tuple[CycleInfo, ...],
    settings: SequentialSettings | None = None,
) -> Solution:
    """The paper's sequential correction on one registration variant (raw or stabilised).

    res and windows must come from the same variant. Joints whose mean directions are missing
    (too few section pairs in a window) are chained without adjustment and say so. The two
    directions at each joint are read as `settings.joint_direction` says (`window_direction`);
    the joint records' d_end / d_begin are the directions used (with `arc`, the fits' readings
    at the joint sections).
    """
    cfg = settings or SequentialSettings()
    rel, jf = chain(res.qTp, res.ok, cycles)
    joints = []
    for k in range(1, len(cycles)):
        a, b = jf[k - 1]
        mode = cfg.joint_direction
        d_e, note_e = window_direction(windows, cycles[k - 1].index, "end", res.qTp, a, mode)
        d_b, note_b = window_direction(windows, cycles[k].index, "begin", res.qTp, b, mode)
        note = "; ".join(n for n in (note_e, note_b) if n)
        if note:
            log.warning("joint %d/%d: %s", cycles[k - 1].index, cycles[k].index, note)
        adjusted = False
        axis, angle, fix = np.zeros(3), 0.0, np.zeros(3)
        if not cfg.pose_adjustment:
            note = "pose adjustment off"
        elif not (np.all(np.isfinite(d_e)) and np.all(np.isfinite(d_b))):
            note = "no mean direction on one side of the joint; chained without adjustment"
            log.warning("joint %d/%d: %s", cycles[k - 1].index, cycles[k].index, note)
        else:
            rel[k], axis, angle, fix = adjust_joint(
                rel[k], d_e, d_b, res.section(a), res.qTp[a], res.section(b), res.qTp[b], cfg
            )
            adjusted = True
        joints.append(
            Joint(
                cycles[k].index,
                (a, b),
                d_e,
                d_b,
                float(np.degrees(angle)),
                axis,
                fix,
                adjusted,
                note,
            )
        )
    cyc = compose(rel)
    frames, poses = place(res, cycles, cyc)
    info: dict[str, object] = {
        "stabilization": cfg.stabilization,
        "pose_adjustment": cfg.pose_adjustment,
        "joint_direction": cfg.joint_direction,
    }
    return Solution("sequential", frames, poses, cyc, tuple(joints), info)
