"""Live mode (`solve --method graph --incremental`): the joint graph solved by iSAM2 one cycle at
a time, the survey so far after every cycle, the batch result after the last.

The graph is the batch path's (`solve.build`, chained initial values): nothing here models
anything the batch graph does not. Its factors and variables are split by the cycle in which
they become available (`split_by_cycle`): a pose variable X(i) / R(i) in the cycle of frame i
(hand-off frames in the cycle they lead into: the hand-off ends when that cycle starts), a
marker corner in the cycle of its first observation, a factor in the cycle of its latest
variable. Each cycle's new variables start from their chained values (eq. 1, 3; moving them
rigidly onto the current estimate of the previous cycle's last section was tried and changed
nothing: final cost 3.8e-4 instead of 3.5e-4 above the optimum on the paper survey).
Then iSAM2 (Gauss-Newton; at every update, `relinearizeSkip` 1, every variable whose step
exceeds the relinearisation thresholds is relinearised; wildfire threshold 0: every clique's
step back-substituted) takes the cycle's factors in one update and further updates until one
relinearises nothing (the remaining step of every variable below the thresholds), at most
`updates` in all. The thresholds are per pose component; the translation's matters most (paper
survey: 1 mm instead of 0.3 mm left the final cost 0.3 % instead of 0.04 % above the optimum).

After the last cycle, with `final_pass` (the default), the batch optimiser (`solve.optimize`,
`solve.graph.optimizer`) runs on the whole graph from iSAM2's estimate, then the marginals and
the model test as in the batch path: the final result is the batch result reached from another
start. Without it the final poses are iSAM2's own.

Calibration (the `section_bias` / `section_scale` / `odometry_scale` families): estimated first
exactly as the batch path does (`solve._solve_graph`: a strided graph of the first
`calibration.cycles` cycles, custom factors), then the registrations and odometry corrected and
the full-rate graph run incrementally. A live survey therefore needs those cycles (or a
calibration from an earlier survey) before its first incremental update; the per-cycle times
here exclude that stage (its seconds are reported apart). Not supported: `robust.loss: gnc`
(GncLMOptimizer is a batch algorithm) and `noise.estimate` (it re-solves the whole graph).

Frames: every pose is world <- camera (X: measurement camera P, R: registration camera Q), the
world = Q_1 of the chained values; a partial solution's poses are Q_1 <- P as the batch one's.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ...config import GraphConfig
from ...errors import TunnelgraphError
from ...records import Calibration, CycleInfo, Solution
from ..sequential import unadjusted_joints
from .chunked import _CHR_SHIFT, _INDEX_MASK, LANDMARK_CHAR, POSE_CHARS, factor_spans
from .families import GraphInput
from .solve import (
    Built,
    ExtraCovariance,
    Optimized,
    build,
    calibrated_input,
    calibration_pulls,
    calibration_stage,
    landmark_links,
    optimize,
    self_check,
    stack_bytes,
    stage_marginals,
    to_solution,
    with_extra_covariance,
    with_stack,
)

log = logging.getLogger(__name__)
Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

# (cycle position k, 0-based; the survey so far, its info["incremental_cycle"] the cycle's
# `CycleUpdate.to_dict()`; seconds of that cycle's updates + read-out)
OnCycle = Callable[[int, Solution, float], None]


@dataclass(frozen=True)
class CycleSplit:
    """When each factor and variable of a built graph becomes available: `factor_cycle` (N,)
    the cycle position (0-based) each factor is added in; `key_cycle` the cycle position of
    every variable key."""

    factor_cycle: IntArray
    key_cycle: dict[int, int]


@dataclass(frozen=True)
class CycleUpdate:
    """One cycle's incremental step: its new factors and variables, the iSAM2 updates taken,
    the error of the graph so far after them, the variables relinearised in all its updates,
    and seconds (updates; updates + the partial solution's read-out)."""

    cycle: int  # CycleInfo.index
    sections: int  # sections solved so far
    factors: int
    variables: int
    updates: int
    relinearized: int
    error: float
    seconds_update: float
    seconds: float

    def to_dict(self) -> dict[str, object]:
        """The record as written to incremental.yaml."""
        return {
            "cycle": self.cycle,
            "sections": self.sections,
            "factors": self.factors,
            "variables": self.variables,
            "updates": self.updates,
            "relinearized": self.relinearized,
            "error": float(self.error),
            "seconds_update": round(self.seconds_update, 4),
            "seconds": round(self.seconds, 4),
        }


@dataclass(frozen=True)
class IncrementalResult:
    """The final solution, one record per cycle, iSAM2's own final error, whether the final
    batch pass ran, and the calibration stage's seconds (0 without one)."""

    solution: Solution
    cycles: tuple[CycleUpdate, ...]
    isam_error: float
    final_pass: bool
    seconds_calibration: float


def frame_cycles(frames: IntArray, cycles: tuple[CycleInfo, ...]) -> IntArray:
    """The cycle position (0-based) in which each frame's poses become available: the cycle
    holding it, or for a hand-off frame the cycle after it."""
    last = np.array([c.last_frame for c in cycles], np.int64)
    return np.searchsorted(last, np.asarray(frames, np.int64), side="left").astype(np.int64)


def split_by_cycle(graph: Any, values: Any, cycles: tuple[CycleInfo, ...]) -> CycleSplit:
    """`CycleSplit` of a built graph and its values (module doc): a pose variable in the cycle
    of its frame, a marker corner in the cycle of its first observation, a factor in the cycle
    of its latest variable. TunnelgraphError for a variable that is neither a pose nor a
    corner (calibration variables)."""
    span = factor_spans(graph)
    if span.other.any():
        raise TunnelgraphError(
            "incremental: the graph has calibration variables (they are estimated before the "
            "incremental pass)"
        )
    fc = np.full(graph.size(), -1, np.int64)
    has_pose = span.hi >= 0
    fc[has_pose] = frame_cycles(span.hi[has_pose], cycles)
    key_cycle: dict[int, int] = {}
    for k in values.keys():
        if (int(k) >> _CHR_SHIFT) in POSE_CHARS:
            key_cycle[int(k)] = -1
    pose_keys = np.array(list(key_cycle), np.int64)
    if pose_keys.size:
        for k, c in zip(pose_keys, frame_cycles(pose_keys & _INDEX_MASK, cycles), strict=True):
            key_cycle[int(k)] = int(c)
    for i in np.flatnonzero(has_pose):  # corners: the cycle of their first observation
        for k in span.corners[i]:
            key_cycle[k] = min(key_cycle.get(k, int(fc[i])), int(fc[i]))
    last = len(cycles) - 1
    for i in np.flatnonzero(~has_pose):  # printed sizes between corners: with the last corner
        fc[i] = max((key_cycle.setdefault(k, last) for k in span.corners[i]), default=0)
    return CycleSplit(fc, key_cycle)


def initial_values(values: Any, keys: list[int]) -> Any:
    """gtsam.Values of `keys` (poses and marker corners) copied from `values`."""
    import gtsam

    out = gtsam.Values()
    for k in keys:
        if (k >> _CHR_SHIFT) == LANDMARK_CHAR:
            out.insert(k, values.atPoint3(k))
        else:
            out.insert(k, values.atPose3(k))
    return out


def isam_params(cfg: GraphConfig) -> Any:
    """gtsam.ISAM2Params of `cfg.incremental`: Gauss-Newton, wildfire threshold 0 (every delta
    propagated), relinearisation at every update of variables whose step exceeds the
    thresholds (poses: `relinearize_rotation` rad on the rotation part of the tangent vector,
    `relinearize_translation` m on the translation part; marker corners: the latter), Cholesky."""
    import gtsam

    inc = cfg.incremental
    gn = gtsam.ISAM2GaussNewtonParams()
    gn.setWildfireThreshold(0.0)
    pose = np.r_[np.full(3, inc.relinearize_rotation), np.full(3, inc.relinearize_translation)]
    thresholds = gtsam.ISAM2ThresholdMap()
    thresholds.insert(("x", pose))
    thresholds.insert(("r", pose))
    thresholds.insert(("l", np.full(3, inc.relinearize_translation)))
    p = gtsam.ISAM2Params()
    p.setOptimizationParams(gn)
    p.setRelinearizeThreshold(thresholds)
    p.relinearizeSkip = 1
    p.enableRelinearization = True
    return p


def partial_solution(
    b: Built, estimate: Any, upto: int, info: dict[str, object] | None = None
) -> Solution:
    """The survey so far from an iSAM2 estimate: the sections of cycles 0..upto (positions) in
    Q_1 (the gauge frame), their cycle frames and joints; no covariances."""
    from gtsam.symbol_shorthand import R as Rk
    from gtsam.symbol_shorthand import X as Xk

    from ... import geometry as geo

    cycles = b.ctx.data.cycles[: upto + 1]
    q1_w = geo.invert_pose(estimate.atPose3(Rk(b.first)).matrix())
    per = [b.ctx.in_cycle(c) for c in cycles]
    sec = np.concatenate(per) if per else np.zeros(0, np.int64)
    poses = np.stack([q1_w @ estimate.atPose3(Xk(int(i))).matrix() for i in sec])
    cyc = np.stack([q1_w @ estimate.atPose3(Rk(int(s[0]))).matrix() for s in per])
    joints = unadjusted_joints(cycles, b.ctx.joint_ab[:upto], "graph (incremental)")
    return Solution("graph", sec.astype(np.int64), poses, cyc, joints, dict(info or {}))


def run_incremental(
    b: Built, cfg: GraphConfig, on_cycle: OnCycle | None = None
) -> tuple[Any, tuple[CycleUpdate, ...]]:
    """iSAM2 over the built graph one cycle at a time (module doc). Returns iSAM2's final
    estimate (gtsam.Values, every key of `b.values`) and one record per cycle; `on_cycle(k,
    survey so far, seconds)` after each cycle."""
    import gtsam

    inc = cfg.incremental
    cycles = b.ctx.data.cycles
    split = split_by_cycle(b.graph, b.values, cycles)
    by_cycle: list[list[int]] = [[] for _ in cycles]
    for key, pos in split.key_cycle.items():
        by_cycle[pos].append(key)
    isam = gtsam.ISAM2(isam_params(cfg))
    so_far = gtsam.NonlinearFactorGraph()
    records: list[CycleUpdate] = []
    estimate: Any = gtsam.Values()
    sections = 0
    for k, c in enumerate(cycles):
        t0 = time.perf_counter()
        new = gtsam.NonlinearFactorGraph()
        for i in np.flatnonzero(split.factor_cycle == k):
            new.add(b.graph.at(int(i)))
        so_far.push_back(new)
        keys = sorted(by_cycle[k])
        theta = initial_values(b.values, keys)
        r = isam.update(new, theta)
        relin = int(r.getVariablesRelinearized())
        updates = 1
        while updates < inc.updates:  # relinearise and step again until no step is large
            r = isam.update()
            updates += 1
            n = int(r.getVariablesRelinearized())
            relin += n
            if n == 0:
                break
        estimate = isam.calculateEstimate()
        err = float(so_far.error(estimate))
        t1 = time.perf_counter()
        mine = b.ctx.in_cycle(c)
        sections += int(mine.size)
        sol = partial_solution(b, estimate, k)
        seconds = time.perf_counter() - t0
        rec = CycleUpdate(
            c.index, sections, int(new.size()), len(keys), updates, relin, err, t1 - t0, seconds
        )
        sol = replace(sol, info={"incremental_cycle": rec.to_dict()})
        records.append(rec)
        log.info(
            "incremental: cycle %d: %d sections so far, +%d factors, +%d variables, %d updates "
            "(%d relinearised), error %.6g, %.2f s",
            c.index,
            sections,
            rec.factors,
            rec.variables,
            updates,
            relin,
            err,
            seconds,
        )
        if on_cycle is not None:
            on_cycle(k, sol, seconds)
    out = gtsam.Values(estimate)
    del isam  # its Bayes tree, before the final pass and the marginals build their own
    return out, tuple(records)


def _check(cfg: GraphConfig) -> None:
    if cfg.robust.loss == "gnc":
        raise TunnelgraphError(
            "--incremental: solve.graph.robust.loss gnc is a batch algorithm (use huber)"
        )
    if cfg.noise.estimate:
        raise TunnelgraphError(
            "--incremental: solve.graph.noise.estimate re-solves the whole graph (switch it off)"
        )
    if cfg.keyframe_every > 1 and "keyframe_every" in cfg.model_fields_set:
        raise TunnelgraphError(
            "--incremental: solve.graph.keyframe_every recovers the sections between keyframes "
            "after the whole graph is solved, a batch step (leave it out or set it to 1; live "
            "mode solves every section)"
        )


def calibrate_first(
    data: GraphInput, cfg: GraphConfig, fps: float
) -> tuple[GraphInput, GraphConfig, Calibration | None, dict[str, object], ExtraCovariance | None]:
    """The batch path's calibration stage (`solve._solve_graph`): (input with corrected
    registrations and odometry, the config without calibration families, the calibration, its
    record, its uncertainty for the marginals (`solve.calibration_uncertainty`)); unchanged
    input, config, None, {} and None when no calibration family is on."""
    if not cfg.calibrating:
        return data, cfg, None, {}, None
    t0 = time.perf_counter()
    st = calibration_stage(data, cfg, fps)
    cal = st.calibration
    data2, stage2 = calibrated_input(data, cal, cfg)
    info: dict[str, object] = {
        "calibration_seconds": round(time.perf_counter() - t0, 3),
        "calibration_iterations": st.iterations,
        "calibration_pulls": calibration_pulls(cal, cfg, data.fisheye_prior),
    }
    if st.sigma:
        info["calibration_sigma"] = st.sigma
    return data2, stage2, cal, info, st.extra


def solve_incremental(
    data: GraphInput,
    cfg: GraphConfig | None = None,
    fps: float = 30.0,
    checkpoint_frames: NDArray[np.int64] | None = None,
    on_cycle: OnCycle | None = None,
) -> IncrementalResult:
    """The graph solved incrementally (module doc): the calibration stage first when on, iSAM2
    one cycle at a time (`on_cycle` after each), then with `cfg.incremental.final_pass` the
    batch optimiser from iSAM2's estimate; marginals (`cfg.marginals`) and the model test as
    in the batch path. Poses in Q_1, in a thread with the batch path's stack."""
    cfg = cfg or GraphConfig()
    _check(cfg)
    return with_stack(
        lambda: _solve_incremental(data, cfg, fps, checkpoint_frames, on_cycle), stack_bytes(data)
    )


def _solve_incremental(
    data: GraphInput,
    cfg: GraphConfig,
    fps: float,
    checkpoint_frames: NDArray[np.int64] | None,
    on_cycle: OnCycle | None,
) -> IncrementalResult:
    t0 = time.perf_counter()
    data2, cfg2, cal, cal_info, extra = calibrate_first(data, cfg, fps)
    t_cal = time.perf_counter() - t0
    b = build(data2, cfg2, fps)
    t1 = time.perf_counter()
    estimate, records = run_incremental(b, cfg2, on_cycle)
    t_inc = time.perf_counter() - t1
    isam_error = float(b.graph.error(estimate))
    updates = sum(r.updates for r in records)
    if cfg2.incremental.final_pass:
        o = optimize(b, cfg2, initial=estimate)
        o = replace(o, error_initial=float(b.graph.error(b.values)))
    else:
        o = Optimized(estimate, updates, float(b.graph.error(b.values)), isam_error, t_inc, None)
        o = replace(o, path="isam2")
    covs, corner_covs, t_marg = None, None, 0.0
    if cfg2.marginals != "none":
        t2 = time.perf_counter()
        covs, corner_covs = stage_marginals(b, b, o, cfg2, checkpoint_frames)
        covs = with_extra_covariance(covs, extra, b, o)
        t_marg = time.perf_counter() - t2
    sol = to_solution(b, o, covs, t_marg, corner_covs)
    info = dict(sol.info)
    info["incremental"] = {
        "cycles": len(records),
        "updates": updates,
        "seconds": round(t_inc, 3),
        "max_cycle_seconds": round(max(r.seconds for r in records), 3),
        "isam_error_final": isam_error,
        "final_pass": cfg2.incremental.final_pass,
        "final_pass_iterations": o.iterations if cfg2.incremental.final_pass else 0,
    }
    if cfg2.noise.self_check:
        t3 = time.perf_counter()
        info["model_test"] = self_check(b, o, cfg2.noise.probes)
        info["seconds_model_test"] = round(time.perf_counter() - t3, 3)
    if cal is not None:
        info.update(cal_info)
        info["graph_seconds"] = round(time.perf_counter() - t0, 3)
    links = landmark_links(data, cfg)
    if links is not None:
        info["handoff_links"] = links
    sol = replace(sol, info=info, calibration=cal if cal is not None else sol.calibration)
    return IncrementalResult(sol, records, isam_error, cfg2.incremental.final_pass, t_cal)
