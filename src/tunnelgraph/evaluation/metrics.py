"""Evaluation of a solution against the simulator's ground truth (`metrics.json`).

Frames and axes
- A solution gives Q_1 <- P per section. It is mapped into the world through the *true* pose of
  Q_1 (the registration camera at the first section of cycle 1, the frame the landmark
  stabilisation refers to), never through a fitted alignment: any alignment would hide the
  drift and bending the methods are about.
- Errors are reported in the tunnel-start frame (`Alignment.frame(0)`): **lateral** = width
  direction (left positive), **vertical** = up, **axial** = along the tunnel at its start. The
  paper's Table II axes: its body text calls x the width direction; we map x -> lateral and
  report y, z as vertical and axial, an assumption (the paper does not say which is which).

Metrics (schema in `METRICS_SCHEMA`, pinned by a test; see docs/results.md)
- Checkpoint error (Table II): for each checkpoint marker the estimated section whose true laser
  plane passes closest to it; the marker expressed in that section's frame with the true pose and
  mapped back with the estimated one. Per checkpoint section the absolute per-axis errors are
  averaged over its markers (the paper: "averaged over the four AR markers"); mean, sample std
  and max over the sections.
- Pose error along the chainage (unaligned): translation and rotation of every estimated
  section against the truth.
- Relative pose error over `relative_length_m` of chainage (one cycle): translation error of the
  relative pose between sections that far apart, in % of that length.
- Cloud to surface: first-order normal distance of merged-cloud points to the true lining.
- Checkpoint error the paper's way (Table II, `paper_checkpoints.py`): each marker located
  from the measurement camera's detection of its origin and the laser points nearest it in that
  image, with the assumed calibration, mapped by the method's pose; same axes and aggregation.
  Absent (null) when the survey has no checkpoint detections or is a rendered-frames survey.
- Direction spread (Table I), per registration variant (no stabilisation = raw, stabilised =
  stab), both of the paper's statistics in deg and rad: the caption's angle of each inlier
  travel direction d to its window mean d_bar (mean, std over all inliers), and the body text's
  standard deviation of the inlier directions of each window (`rings.angular_std`; mean, std
  over the windows).
- NEES (methods with marginal covariances): normalised error squared of every pose, expected 6.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .. import geometry as geo
from ..records import DirectionWindow, FrontendResult, LaserPlane, Solution, Survey, Truth
from ..rings import angular_std
from ..tunnel import Alignment, Bump, Profile, Tunnel
from .paper_checkpoints import PaperCheckpointSettings, paper_checkpoint_errors

Array = NDArray[np.float64]
log = logging.getLogger(__name__)

SCHEMA_VERSION = 1
AXES = ("lateral", "vertical", "axial")
# key -> required sub-keys (a test pins this; extend, never rename)
METRICS_SCHEMA: dict[str, tuple[str, ...]] = {
    "schema_version": (),
    "method": (),
    "survey": (),
    "variant": (),
    "frames_with_pose": (),
    "checkpoint_error_mm": (
        "lateral",
        "vertical",
        "axial",
        "norm",
        "n_sections",
        "markers",
        "uncovered",
    ),
    "checkpoint_error_paper_mm": (),  # null without checkpoint detections
    "direction_angle_deg": (
        "mean",
        "std",
        "n",
        "mean_rad",
        "std_rad",
        "inlier_std_deg",
        "inlier_std_rad",
        "variant",
        "by_variant",
    ),
    "pose_error_mm": ("rms", "max", "final", "lateral", "vertical", "axial"),
    "rotation_error_deg": ("rms", "max", "final"),
    "relative_error_pct": ("length_m", "mean", "rms", "max", "n"),
    "cycle_rotation_error_deg": (),
    "joints": (),
    "cloud_to_surface_mm": ("mean", "p95", "rms", "n"),
    "nees": ("mean", "median", "dof", "n", "position_mean"),
    "solve_seconds": (),
}
STAT_KEYS = ("mean", "std", "max")


@dataclass(frozen=True)
class EvaluationSettings:
    relative_length_m: float = 6.0
    max_checkpoint_distance_m: float = 0.05
    cloud_points: int = 200_000
    paper_checkpoints: PaperCheckpointSettings = PaperCheckpointSettings()


def tunnel_from_truth(t: Truth, length: float | None = None) -> Tunnel:
    """The true lining as a `Tunnel` (profile samples, alignment, bumps) from ground truth."""
    prof = Profile(t.profile_center[0], t.profile_center[1], np.asarray(t.profile_rho, float))
    bumps = tuple(Bump(*map(float, b)) for b in np.asarray(t.bumps).reshape(-1, 5))
    span = float(length) if length is not None else float(t.checkpoint_chainage.max(initial=30.0))
    return Tunnel(prof, Alignment(t.alignment_radius, t.alignment_grade), span, bumps)


def start_frame_rotation(t: Truth) -> Array:
    """wR of the tunnel-start frame (x axial, y lateral/left, z up)."""
    return Alignment(t.alignment_radius, t.alignment_grade).frame(0.0)[:3, :3]


def world_poses(sol: Solution, t: Truth, q1_frame: int) -> Array:
    """(K, 4, 4) world <- P of the solution, through the true pose of Q_1."""
    return np.einsum("ij,kjl->kil", t.wTq[q1_frame], sol.poses)


def _stats(x: Array) -> dict[str, float | None]:
    x = np.asarray(x, float)
    if x.size == 0:
        return {"mean": None, "std": None, "max": None}
    return {
        "mean": float(x.mean()),
        "std": float(x.std(ddof=1)) if x.size > 1 else 0.0,
        "max": float(x.max()),
    }


def plane_distances(laser: LaserPlane, wTp: Array, points: Array) -> Array:
    """(P, K) distances (m) of world points (P, 3) to the laser planes of poses (K, 4, 4)."""
    n = np.asarray(laser.normal, float)
    n = n / np.linalg.norm(n)
    nw = wTp[:, :3, :3] @ n  # (K, 3)
    off = laser.offset / float(np.linalg.norm(laser.normal)) + np.einsum(
        "kj,kj->k", nw, wTp[:, :3, 3]
    )
    return np.abs(points @ nw.T - off[None, :])


def section_stats(err: np.ndarray, ok: ArrayLike) -> dict[str, Any]:
    """Table II statistics from per-marker errors `err` (S*A, 3; m, AXES order) of S checkpoint
    sections: per axis and for the norm, the stats of each section's mean absolute error (mm)
    over the sections `ok` (S,), and their count."""
    ok = np.asarray(ok, bool)
    S = ok.shape[0]
    per_section = np.abs(err).reshape(S, -1, 3).mean(axis=1) * 1e3  # (S, 3)
    out: dict[str, Any] = {a: _stats(per_section[ok, i]) for i, a in enumerate(AXES)}
    norm = np.linalg.norm(err, axis=1).reshape(S, -1).mean(axis=1) * 1e3
    out["norm"] = _stats(norm[ok])
    out["n_sections"] = int(ok.sum())
    return out


def checkpoint_errors(
    sol_frames: NDArray[np.int64], est_wTp: Array, t: Truth, settings: EvaluationSettings
) -> dict[str, Any]:
    """Table II: per-axis checkpoint errors (mm) with the section chosen for each marker."""
    pts = np.asarray(t.checkpoint_points, float)  # (S, A, 3)
    S, A = pts.shape[:2]
    true_wTp = t.wTp[sol_frames]
    if true_wTp.shape[0] == 0:  # no section has a pose: every checkpoint is uncovered
        out: dict[str, Any] = {a: _stats(np.zeros(0)) for a in (*AXES, "norm")}
        uncovered = [
            {"section": i, "chainage_m": float(c), "plane_distance_mm": None}
            for i, c in enumerate(t.checkpoint_chainage)
        ]
        log.warning("evaluation: no section has a pose, so no checkpoint is covered")
        return out | {"n_sections": 0, "markers": [], "uncovered": uncovered}
    dist = plane_distances(t.laser, true_wTp, pts.reshape(-1, 3))  # (S*A, K)
    best = np.argmin(dist, axis=1)
    Rs = start_frame_rotation(t)
    err = np.zeros((S * A, 3))
    markers = []
    for j, k in enumerate(best):
        x = pts.reshape(-1, 3)[j : j + 1]
        m_p = geo.transform_points(geo.invert_pose(true_wTp[k]), x)
        x_hat = geo.transform_points(est_wTp[k], m_p)[0]
        x = x[0]
        e = Rs.T @ (x_hat - x)  # start frame: x axial, y lateral, z vertical
        err[j] = (e[1], e[2], e[0])  # AXES order
        markers.append(
            {
                "section": j // A,
                "marker": j % A,
                "chainage_m": float(t.checkpoint_chainage[j // A]),
                "frame": int(sol_frames[k]),
                "plane_distance_mm": float(dist[j, k] * 1e3),
                "covered": bool(dist[j, k] <= settings.max_checkpoint_distance_m),
                "error_mm": [float(v) for v in err[j] * 1e3],
            }
        )
    covered = np.array([m["covered"] for m in markers]).reshape(S, A).all(axis=1)
    out = section_stats(err, covered)
    out["markers"] = markers
    # sections whose markers no estimated laser plane passes within the distance: listed,
    # never dropped silently (their errors are not in the statistics)
    out["uncovered"] = [
        {
            "section": int(i),
            "chainage_m": float(t.checkpoint_chainage[i]),
            "plane_distance_mm": max(m["plane_distance_mm"] for m in markers[i * A : (i + 1) * A]),
        }
        for i in np.flatnonzero(~covered)
    ]
    if out["uncovered"]:
        log.warning(
            "evaluation: %d of %d checkpoint sections are not covered by any ring within "
            "%.0f mm (chainage %s m); their errors are left out",
            len(out["uncovered"]),
            S,
            settings.max_checkpoint_distance_m * 1e3,
            ", ".join(f"{u['chainage_m']:.2f}" for u in out["uncovered"]),
        )
    return out


def chainage_of(t: Truth, wTp: Array) -> Array:
    s, _, _ = Alignment(t.alignment_radius, t.alignment_grade).world_to_section(wTp[:, :3, 3])
    return np.asarray(s, float)


def pose_errors(sol_frames: NDArray[np.int64], est_wTp: Array, t: Truth) -> dict[str, Array]:
    """Per-section errors along the chainage: position (mm, start-frame axes) and rotation."""
    true = t.wTp[sol_frames]
    Rs = start_frame_rotation(t)
    d = (est_wTp[:, :3, 3] - true[:, :3, 3]) @ Rs * 1e3  # rows: (lateral, vertical, axial)
    dR = np.swapaxes(true[:, :3, :3], 1, 2) @ est_wTp[:, :3, :3]
    return {
        "frame": sol_frames,
        "chainage_m": chainage_of(t, true),
        "lateral_mm": d[:, 1],
        "vertical_mm": d[:, 2],
        "axial_mm": d[:, 0],
        "translation_mm": np.linalg.norm(d, axis=1),
        "rotation_deg": np.degrees(geo.rotation_angle(dR)),
    }


def relative_errors(
    chainage: Array, est_wTp: Array, true_wTp: Array, length: float
) -> NDArray[np.float64]:
    """Translation error (% of `length`) of relative poses between sections `length` apart.

    For every section the first later section at least `length` further along the chainage
    is paired with it (sections are in time order; chainage increases with time on average)."""
    order = np.argsort(chainage, kind="stable")
    s = chainage[order]
    j = np.searchsorted(s, s + length)
    ok = j < s.size
    if not ok.any():
        return np.zeros(0)
    i0, i1 = order[ok], order[j[ok]]
    inv = geo.invert_pose
    e = np.array(
        [
            np.linalg.norm(
                (inv(est_wTp[a]) @ est_wTp[b])[:3, 3] - (inv(true_wTp[a]) @ true_wTp[b])[:3, 3]
            )
            for a, b in zip(i0, i1, strict=True)
        ]
    )
    return 100.0 * e / length


def surface_distances(tunnel: Tunnel, points: Array) -> NDArray[np.float64]:
    """First-order normal distance (m) of world points to the true lining.

    The radial clearance dr about the profile centre scaled by rho / sqrt(rho^2 + rho'^2), the
    cosine between the radial direction and the profile normal (bumps ignored in the slope)."""
    s, theta, _ = tunnel.polar(points)
    dr = tunnel.inside(points)
    h = 1e-4
    rho = tunnel.profile.radius(theta)
    drho = (tunnel.profile.radius(theta + h) - tunnel.profile.radius(theta - h)) / (2 * h)
    return np.abs(dr) * rho / np.hypot(rho, drho)


def merged_cloud(
    res: FrontendResult, sol_frames: NDArray[np.int64], poses: Array, every: int = 1
) -> tuple[NDArray[np.float32], NDArray[np.int64]]:
    """(points (P, 3) float32 in the poses' frame, frame index per point) of every n-th section."""
    pts, fr = [], []
    for k in range(0, sol_frames.size, max(1, every)):
        i = int(sol_frames[k])
        p = res.section(i).astype(np.float64)
        if p.shape[0] == 0:
            continue
        pts.append(geo.transform_points(poses[k], p).astype(np.float32))
        fr.append(np.full(p.shape[0], i, np.int64))
    if not pts:
        return np.zeros((0, 3), np.float32), np.zeros(0, np.int64)
    return np.concatenate(pts), np.concatenate(fr)


def _mean_std(x: Array, scale: float) -> tuple[float | None, float | None]:
    x = np.asarray(x, float) * scale
    return (
        float(x.mean()) if x.size else None,
        float(x.std(ddof=1)) if x.size > 1 else None,
    )


def direction_spread(windows: dict[str, tuple[DirectionWindow, ...]]) -> dict[str, Any]:
    """Table I per variant, both of the paper's statistics, in deg and rad.

    Caption ("angle between d and d_bar"): `mean`, `std` (deg; `mean_rad`, `std_rad`) of the
    angles of every inlier d to its window mean, pooled over the windows, `n` of them.
    Body text ("the standard deviation of the inlier[s] of the k-nearest neighbors at the first
    and last 1 meter of every cycle"): per window the angular standard deviation of its inlier
    directions about their mean (`rings.angular_std`), then `inlier_std_deg` /
    `inlier_std_rad` = {mean, std, n} over the windows with at least two inliers."""
    out: dict[str, Any] = {}
    for variant, wins in windows.items():
        a = np.concatenate([w.angles for w in wins] + [np.zeros(0)])  # rad
        sig = np.array(
            [
                angular_std(w.d[w.inlier], w.mean)
                for w in wins
                if int(w.inlier.sum()) >= 2 and np.all(np.isfinite(w.mean))
            ]
        )
        m_deg, s_deg = _mean_std(a, 180.0 / np.pi)
        m_rad, s_rad = _mean_std(a, 1.0)
        w_deg, ws_deg = _mean_std(sig, 180.0 / np.pi)
        w_rad, ws_rad = _mean_std(sig, 1.0)
        out[variant] = {
            "mean": m_deg,
            "std": s_deg,
            "n": int(a.size),
            "mean_rad": m_rad,
            "std_rad": s_rad,
            "inlier_std_deg": {"mean": w_deg, "std": ws_deg, "n": int(sig.size)},
            "inlier_std_rad": {"mean": w_rad, "std": ws_rad, "n": int(sig.size)},
        }
    return out


def paper_checkpoints_or_none(
    survey: Survey,
    truth: Truth,
    res: FrontendResult,
    sol: Solution,
    est_wTp: Array,
    settings: EvaluationSettings,
) -> dict[str, Any] | None:
    """`checkpoint_error_paper_mm` (`paper_checkpoints.paper_checkpoint_errors`) with the
    survey's assumed calibration, or None, with a log line saying why: the survey has no
    checkpoint detections (frames.npz ck_frame / ck_id / ck_px), or it is a rendered-frames
    survey (the simulator renders no checkpoint markers, so its images could not give them:
    the metric is available on pixel-list surveys only)."""
    det = survey.checkpoints
    if survey.media:
        log.info(
            "evaluation: rendered-frames survey: checkpoint markers are not rendered, so "
            "checkpoint_error_paper_mm is absent (available on pixel-list surveys only)"
        )
        return None
    if det is None or len(det) == 0:
        log.info(
            "evaluation: the survey has no checkpoint detections (frames.npz ck_frame, ck_id, "
            "ck_px), so checkpoint_error_paper_mm is absent"
        )
        return None
    return paper_checkpoint_errors(
        det,
        res,
        sol.frames,
        est_wTp,
        survey.measurement_camera,
        survey.laser,
        truth,
        settings.max_checkpoint_distance_m,
        settings.paper_checkpoints,
    )


def tangent_errors(est_wTp: Array, true_wTp: Array) -> Array:
    """Pose errors (K, 6) Log(true^-1 est) in GTSAM's Pose3 tangent [rotation, translation]
    (right perturbation, the convention of the graph's marginals)."""
    est, true = np.asarray(est_wTp, float), np.asarray(true_wTp, float)
    if est.shape != true.shape:
        raise ValueError(f"{est.shape[0]} estimated poses against {true.shape[0]} true ones")
    return geo.log_se3(geo.invert_pose(true) @ est).reshape(-1, 6)


def nees(xi: Array, cov: Array) -> tuple[Array, Array]:
    """Normalised estimation error squared per pose (6 dof) and of its position part (3 dof),
    for the errors `xi` of `tangent_errors`; its expectation is 6 (resp. 3) when the
    covariances are consistent with the actual errors."""
    full, pos = np.empty(len(cov)), np.empty(len(cov))
    for k in range(len(cov)):
        full[k] = xi[k] @ np.linalg.solve(cov[k], xi[k])
        pos[k] = xi[k, 3:] @ np.linalg.solve(cov[k][3:, 3:], xi[k, 3:])
    return full, pos


def coverage(xi: Array, cov: Array) -> dict[str, list[float]]:
    """Fraction of sections whose error (`tangent_errors`) lies within 1, 2 and 3 sigma of the
    marginals, per translation axis of the measurement camera (x lateral, y vertical, z
    axial: the camera looks along the tunnel); consistent marginals give 0.683 / 0.954 /
    0.997."""
    z = np.abs(xi[:, 3:]) / np.sqrt(np.diagonal(cov, axis1=1, axis2=2)[:, 3:])
    return {
        a: [float(np.mean(z[:, i] <= n)) for n in (1, 2, 3)]
        for i, a in enumerate(("lateral", "vertical", "axial"))
    }


def _rms(x: Array) -> float | None:
    return float(np.sqrt(np.mean(np.square(x)))) if np.size(x) else None


def _true_axis_in_q(t: Truth, q_frame: int, chainage: float) -> Array:
    """The tunnel axis (direction of increasing chainage) at `chainage`, in the true Q frame."""
    al = Alignment(t.alignment_radius, t.alignment_grade)
    a = al.section_to_world(chainage + 0.5, 0.0, 0.0) - al.section_to_world(chainage - 0.5, 0, 0)
    return t.wTq[q_frame][:3, :3].T @ (a / np.linalg.norm(a))


def evaluate(
    survey: Survey,
    truth: Truth,
    res: FrontendResult,
    sol: Solution,
    windows: dict[str, tuple[DirectionWindow, ...]],
    variant: str,
    settings: EvaluationSettings | None = None,
    solve_seconds: float | None = None,
) -> tuple[dict[str, Any], dict[str, Array]]:
    """(metrics dict in the `METRICS_SCHEMA` layout, per-section pose errors)."""
    cfg = settings or EvaluationSettings()
    cycles = survey.cycles
    q1 = cycles[0].first_frame
    est = world_poses(sol, truth, q1)
    ck = checkpoint_errors(sol.frames, est, truth, cfg)
    pe = pose_errors(sol.frames, est, truth)
    last = int(np.argmax(pe["chainage_m"])) if sol.frames.size else 0
    rel = relative_errors(pe["chainage_m"], est, truth.wTp[sol.frames], cfg.relative_length_m)
    # merged cloud, evenly decimated to about cloud_points points
    n_total = int(np.diff(res.p_offsets)[sol.frames].sum())
    every = max(1, int(np.ceil(n_total / cfg.cloud_points)))
    cloud, _ = merged_cloud(res, sol.frames, est, every)
    tunnel = tunnel_from_truth(truth)
    dist = surface_distances(tunnel, cloud.astype(np.float64)) * 1e3
    ck_paper = paper_checkpoints_or_none(survey, truth, res, sol, est, cfg)
    spread = direction_spread(windows)
    chosen = spread.get(variant) or direction_spread({variant: ()})[variant]
    # per cycle: rotation error of Q_1 <- Q_c (true Q_c at its first section)
    cyc_err = []
    for k, c in enumerate(cycles):
        true_rel = geo.invert_pose(truth.wTq[q1]) @ truth.wTq[c.first_frame]
        dR = true_rel[:3, :3].T @ sol.cycle_poses[k][:3, :3]
        cyc_err.append(float(np.degrees(geo.rotation_angle(dR))))
    joints = []
    for j in sol.joints:
        prev, cur = cycles[j.cycle - 2], cycles[j.cycle - 1]
        k = j.cycle - 1
        true_rel = geo.invert_pose(truth.wTq[prev.first_frame]) @ truth.wTq[cur.first_frame]
        est_rel = geo.invert_pose(sol.cycle_poses[k - 1]) @ sol.cycle_poses[k]
        entry: dict[str, Any] = {
            "cycle": j.cycle,
            "joint_rotation_error_deg": float(
                np.degrees(geo.rotation_angle(true_rel[:3, :3].T @ est_rel[:3, :3]))
            ),
            "frames": list(j.frames),
            "adjusted": j.adjusted,
            "rotation_deg": j.rotation_deg,
            "translation_fix_mm": [float(v) * 1e3 for v in j.translation_fix_m],
            "note": j.note,
        }
        for key, d, q, fr in (
            ("d_end_error_deg", j.d_end, prev.first_frame, j.frames[0]),
            ("d_begin_error_deg", j.d_begin, cur.first_frame, j.frames[1]),
        ):
            if np.all(np.isfinite(d)):
                s = float(chainage_of(truth, truth.wTp[[fr]])[0])
                ax = _true_axis_in_q(truth, q, s)
                entry[key] = float(
                    np.degrees(np.arccos(np.clip(d @ ax / np.linalg.norm(d), -1, 1)))
                )
            else:
                entry[key] = None
        joints.append(entry)
    metrics: dict[str, Any] = {
        "schema_version": SCHEMA_VERSION,
        "method": sol.method,
        "survey": survey.name,
        "variant": variant,
        "frames_with_pose": int(sol.frames.size),
        "checkpoint_error_mm": ck,
        "checkpoint_error_paper_mm": ck_paper,
        "direction_angle_deg": {**chosen, "variant": variant, "by_variant": spread},
        "pose_error_mm": {
            "rms": _rms(pe["translation_mm"]),
            "max": float(pe["translation_mm"].max()) if sol.frames.size else None,
            "final": float(pe["translation_mm"][last]) if sol.frames.size else None,
            **{a: {"rms": _rms(pe[f"{a}_mm"])} for a in AXES},
        },
        "rotation_error_deg": {
            "rms": _rms(pe["rotation_deg"]),
            "max": float(pe["rotation_deg"].max()) if sol.frames.size else None,
            "final": float(pe["rotation_deg"][last]) if sol.frames.size else None,
        },
        "relative_error_pct": {
            "length_m": cfg.relative_length_m,
            "mean": float(rel.mean()) if rel.size else None,
            "rms": _rms(rel),
            "max": float(rel.max()) if rel.size else None,
            "n": int(rel.size),
        },
        "cycle_rotation_error_deg": cyc_err,
        "joints": joints,
        "cloud_to_surface_mm": {
            "mean": float(dist.mean()) if dist.size else None,
            "p95": float(np.percentile(dist, 95)) if dist.size else None,
            "rms": _rms(dist),
            "n": int(dist.size),
        },
        "nees": {"mean": None, "median": None, "dof": 6, "n": 0, "position_mean": None},
        "solve_seconds": solve_seconds,
    }
    cov = sol.covariances
    # solve.graph.marginals keyframes / checkpoints: NaN where none was computed
    has = np.isfinite(cov).all(axis=(1, 2)) if cov is not None else np.zeros(0, bool)
    if cov is not None and has.any():
        xi = tangent_errors(est[has], truth.wTp[sol.frames[has]])
        full, pos = nees(xi, cov[has])
        metrics["nees"] = {
            "mean": float(full.mean()),
            "median": float(np.median(full)),
            "dof": 6,
            "n": int(full.size),
            "position_mean": float(pos.mean()),
        }
        metrics["coverage"] = {
            **coverage(xi, cov[has]),
            "expected": [0.683, 0.954, 0.997],
        }
    return metrics, pe
