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


@dataclass(frozen=True)
class SequentialSettings:
    """The `solve.sequential` config section."""

    stabilization: bool = True
    pose_adjustment: bool = True
    joint_translation: str = "cpd"  # "cpd" | "none"
    cpd_m_points: int = 1000  # data points of the joint 3D-3D registration (paper's M)
    cpd_n_points: int = 100  # GMM centroids (paper's N)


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


def _window_mean(windows: tuple[DirectionWindow, ...], cycle: int, side: str) -> Array:
    for w in windows:
        if w.cycle == cycle and w.side == side:
            return np.asarray(w.mean, float)
    return np.full(3, np.nan)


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
    (too few section pairs in a window) are chained without adjustment and say so.
    """
    cfg = settings or SequentialSettings()
    rel, jf = chain(res.qTp, res.ok, cycles)
    joints = []
    for k in range(1, len(cycles)):
        a, b = jf[k - 1]
        d_e = _window_mean(windows, cycles[k - 1].index, "end")
        d_b = _window_mean(windows, cycles[k].index, "begin")
        note = ""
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
    }
    return Solution("sequential", frames, poses, cyc, tuple(joints), info)
