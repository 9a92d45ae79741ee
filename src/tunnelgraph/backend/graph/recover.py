"""Keyframes (`solve.graph.keyframe_every`, issue 15 item 2): the global graph holds every
K-th usable frame (and each cycle's first and last, `solved_frames`), and every other section
is recovered afterwards from the factors that tie it to its neighbours: its registration, each
UAV's odometry, the hover's random walk and the hand-off's stillness (`CHAIN_FAMILIES`, the
same factors with the same noise models and robust loss the full-rate graph would give it),
with the solved keyframes held fixed.

Given the keyframes, the sections between two of them form a chain that depends on nothing
else, so the recovery is one small least-squares problem per gap, solved here as one GTSAM
graph of independent chains (each keyframe held by a prior of 1e-6, the gauge's sigma).
Factors the full-rate graph has and the recovery has not: landmark views and gravity on
the sections between keyframes (the keyframe graph carries each family's information on its
own frames: landmark views on every solved frame that sees a marker, gravity with its sigma
grown with the square root of the views it stands for), the travel and joint-linearity
families (off by default).

Covariance of a recovered section i (with `marginals` asked): its conditional covariance given
the keyframes (the recovery graph's marginal) plus the nearest keyframe a's marginal moved to
i, Ad(T_ai^-1) S_a Ad(T_ai^-1)^T (right perturbations; exact if the two keyframes around i were
perfectly correlated, which sections a few centimetres apart on one stiff chain nearly are).
"""

from __future__ import annotations

import logging
import time
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from ... import geometry as geo
from ...config import GraphConfig
from ...records import Solution

if TYPE_CHECKING:
    from .solve import Built, GraphInput, Optimized

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

# the families whose factors join consecutive frames (`families.FAMILIES`)
CHAIN_FAMILIES = ("registration", "telemetry_odometry", "hover", "handoff")
FIXED_SIGMA = 1e-6  # a keyframe's prior in the recovery graph (the gauge's)


def recovery_config(cfg: GraphConfig, stride: int) -> GraphConfig:
    """`cfg` for the recovery graph: every `stride`-th usable frame (the solve's own
    `frame_stride`), only the chain families (every other family with an `enabled` switch off,
    the calibration families included: the recovery runs on calibrated input), chained initial
    values, no marginals (the recovery takes its own), no noise estimation or model test."""
    update: dict[str, Any] = {"frame_stride": stride, "marginals": "none", "init": "chain"}
    for name in type(cfg).model_fields:
        fam = getattr(cfg, name)
        if name not in CHAIN_FAMILIES and getattr(fam, "enabled", False) is True:
            update[name] = fam.model_copy(update={"enabled": False})
    update["noise"] = cfg.noise.model_copy(update={"estimate": False, "self_check": False})
    return cfg.model_copy(update=update)


def recover_sections(
    data: GraphInput,
    cfg: GraphConfig,
    fps: float,
    b: Built,
    o: Optimized,
    sol: Solution,
    stride: int = 1,
) -> Solution:
    """`sol` (the keyframe graph `b`'s solution `o`) with every section between its keyframes
    added (module doc); `cfg` the keyframe stage's config, `stride` the solve's own
    `frame_stride` (the frames recovered are every `stride`-th usable one). The keyframes'
    poses and covariances are kept as they are."""
    import gtsam
    from gtsam.symbol_shorthand import R as Rk
    from gtsam.symbol_shorthand import X as Xk

    from .solve import build, marginals, run_optimizer, sections

    t0 = time.perf_counter()
    full = build(data, recovery_config(cfg, stride), fps, b.ctx.scales)
    kf = b.ctx.frames
    frames = full.ctx.frames
    missing = np.setdiff1d(frames, kf)
    if missing.size == 0:
        return sol
    miss = set(int(i) for i in missing)
    want = {Xk(i) for i in miss} | {Rk(i) for i in miss}
    graph = gtsam.NonlinearFactorGraph()
    kinds: list[str] = []
    touched: set[int] = set()
    for j, kind in enumerate(full.kinds):
        f = full.graph.at(j)
        keys = list(f.keys())
        if kind == "gauge" or not any(k in want for k in keys):
            continue
        graph.add(f)
        kinds.append(kind)
        touched.update(k for k in keys if k not in want)
    values = gtsam.Values()
    fixed = gtsam.noiseModel.Isotropic.Sigma(6, FIXED_SIGMA)
    for k in sorted(touched):
        pose = o.result.atPose3(k)
        values.insert(k, pose)
        graph.add(gtsam.PriorFactorPose3(k, pose, fixed))
        kinds.append("keyframe")
    # the start: each UAV's pose interpolated along the geodesic between the solved keyframes
    # either side, by frame index (frames[0] and frames[-1], cycle ends, are keyframes)
    nxt = np.searchsorted(kf, missing)
    before, after = kf[nxt - 1], kf[nxt]
    t = ((missing - before) / (after - before))[:, None]
    for sym in (Xk, Rk):
        A = np.stack([o.result.atPose3(sym(int(i))).matrix() for i in before])
        C = np.stack([o.result.atPose3(sym(int(i))).matrix() for i in after])
        P = A @ geo.exp_se3(t * geo.log_se3(geo.invert_pose(A) @ C))
        for i, pose in zip(missing, P, strict=True):
            values.insert(sym(int(i)), gtsam.Pose3(pose))
    error0 = float(graph.error(values))
    result, its, _ = run_optimizer(graph, values, cfg)
    error1 = float(graph.error(result))

    # the recovered cycle sections (hand-off frames are not sections) in Q_1
    q1_w = geo.invert_pose(o.result.atPose3(Rk(b.first)).matrix())
    all_sec = sections(full)
    new = np.setdiff1d(all_sec, sol.frames)
    poses_new = np.stack([q1_w @ result.atPose3(Xk(int(i))).matrix() for i in new])
    covs_new = None
    if sol.covariances is not None:
        covs_new = np.full((new.size, 6, 6), np.nan)
        have = np.isfinite(sol.covariances).all(axis=(1, 2))
        if have.any():
            from .solve import Built as BuiltCls

            rec = BuiltCls(graph, result, full.ctx, b.first, kinds, 0.0)
            rec_o = replace(o, result=result)
            cond, _ = marginals(rec, rec_o, new)
            kf_sec, kf_cov = sol.frames[have], sol.covariances[have]
            near = _nearest(kf_sec, new)
            for n, (i, a) in enumerate(zip(new, kf_sec[near], strict=True)):
                T_ai = geo.invert_pose(result.atPose3(Xk(int(a))).matrix())
                T_ai = T_ai @ result.atPose3(Xk(int(i))).matrix()
                Ad = gtsam.Pose3(geo.invert_pose(T_ai)).AdjointMap()
                covs_new[n] = Ad @ kf_cov[near[n]] @ Ad.T + cond[n]
    order = np.argsort(np.concatenate([sol.frames, new]), kind="stable")
    frames_out = np.concatenate([sol.frames, new])[order]
    poses = np.concatenate([sol.poses, poses_new])[order]
    covs = None
    if sol.covariances is not None and covs_new is not None:
        covs = np.concatenate([sol.covariances, covs_new])[order]
    seconds = time.perf_counter() - t0
    info = {
        **sol.info,
        "keyframes": {
            "every": int(cfg.frame_stride // max(1, stride)),
            "keyframe_sections": int(sol.frames.size),
            "recovered_sections": int(new.size),
            "recovery_factors": int(graph.size()),
            "recovery_iterations": int(its),
            "recovery_error_initial": error0,
            "recovery_error_final": error1,
            "seconds": round(seconds, 3),
        },
    }
    log.info(
        "keyframes: %d sections recovered between %d keyframes (every %d) in %.1f s, "
        "error %.4g -> %.4g in %d iterations",
        new.size,
        sol.frames.size,
        cfg.frame_stride // max(1, stride),
        seconds,
        error0,
        error1,
        its,
    )
    return replace(sol, frames=frames_out, poses=poses, covariances=covs, info=info)


def _nearest(sorted_frames: NDArray[np.int64], frames: NDArray[np.int64]) -> NDArray[np.int64]:
    """Index into `sorted_frames` (ascending, non-empty) of the nearest to each of `frames`
    (the earlier on ties)."""
    j = np.searchsorted(sorted_frames, frames)
    lo = np.clip(j - 1, 0, sorted_frames.size - 1)
    hi = np.clip(j, 0, sorted_frames.size - 1)
    take_hi = np.abs(sorted_frames[hi] - frames) < np.abs(frames - sorted_frames[lo])
    return np.where(take_hi, hi, lo)
