"""Build, optimise and read out the joint graph (`--method graph`).

`solve_graph` runs two stages when a calibration family is on: the calibration (section bias
and scale, odometry scales) is estimated on a graph of every `calibration.stride`-th frame of
the first `calibration.cycles` cycles, whose registration and odometry factors are custom
(Python callbacks, ~100x slower than native); then the registrations and the odometry are
corrected and the full-rate graph is solved with native factors only. Each stage is
`build` -> (`chunked_init`) -> `optimize` -> `marginals` -> `to_solution`.

Optimisers (`solve.graph.optimizer`): Levenberg-Marquardt, or Gauss-Newton driven one
`iterate()` at a time (`gauss_newton`): GTSAM's own `GaussNewtonOptimizer.optimize()` treats a
rise in error as convergence (`checkConvergence`: absolute decrease <= tolerance) and returns
the raised values, so the loop here keeps the last good values and hands them to LM when a step
raises the error or the linear system is indeterminant. Robust M-estimators (Huber, ...) live in
the factors' noise models and are re-weighted at every linearisation by either optimiser.

Memory and stack: the optimiser (and its Bayes tree) is freed before `Marginals` builds its own;
`solve_graph` runs in a thread whose stack grows with the number of variables (`with_stack`):
GTSAM's elimination and Bayes-tree code recurse along the tree's depth, and a 200k-variable
pose chain overflowed the default 8 MB stack (measured: a 100k chain needs 8-12 MB).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, TypeVar, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ... import geometry as geo
from ...cameras import FisheyeCamera
from ...config import GraphConfig
from ...errors import TunnelgraphError
from ...records import (
    FISHEYE_KEYS,
    Calibration,
    CycleInfo,
    FrontendResult,
    LandmarkEstimate,
    LandmarkRays,
    LaserPlane,
    MarkerBearings,
    Odometry,
    Solution,
)
from ..sequential import chain, compose, unadjusted_joints
from . import heap
from .factors import focal_sensitivity, registration_camera_params
from .families import (
    CALIBRATION_FAMILIES,
    FAMILIES,
    Context,
    Counts,
    Factors,
    GraphInput,
    Keys,
    add_calibration,
    add_odometry_scale_priors,
    count_kinds,
    distortion_on,
    fisheye_on,
    in_cycle,
)
from .variance import KindStats, SharedNormal

log = logging.getLogger(__name__)
Array = NDArray[np.float64]
T = TypeVar("T")

# stack of the solve thread: 512 B per variable (~5x the ~100 B per elimination-tree level a
# pose chain needed), at least 64 MiB; virtual memory only until touched
STACK_BYTES_PER_VARIABLE = 512
STACK_MIN_BYTES = 64 << 20


def solved_frames(
    res: FrontendResult, cycles: tuple[CycleInfo, ...], stride: int
) -> NDArray[np.int64]:
    """Usable frames from the first section of cycle 1 to the last of the last cycle; with
    `stride` > 1 every n-th of them plus each cycle's first and last (the joints)."""
    ok = res.ok.copy()
    ok[: cycles[0].first_frame] = False
    ok[cycles[-1].last_frame + 1 :] = False
    frames = np.nonzero(ok)[0].astype(np.int64)
    if stride > 1 and frames.size:
        keep = np.zeros(frames.size, bool)
        keep[::stride] = True
        ends = [f for c in cycles if in_cycle(frames, c).size for f in in_cycle(frames, c)[[0, -1]]]
        keep[np.isin(frames, ends)] = True
        frames = frames[keep]
    return frames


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


@dataclass(frozen=True)
class Built:
    """A built graph: factors, initial values, the context and the factor counts."""

    graph: Any  # gtsam.NonlinearFactorGraph
    values: Any  # gtsam.Values
    ctx: Context
    first: int  # the gauge frame (first solved frame of cycle 1)
    kinds: list[str]  # the kind of every factor, in graph order
    seconds: float
    init: dict[str, object] = field(default_factory=dict)  # how `values` were made (chunked)

    @property
    def counts(self) -> Counts:
        """Factors per kind (the gauge and the calibration priors left out)."""
        return count_kinds(self.kinds, skip=("gauge", "calibration_prior", "odometry_scale_prior"))


def context(
    data: GraphInput, cfg: GraphConfig, fps: float, scales: dict[str, float] | None = None
) -> Context:
    """What every family builder reads (`families.Context`): the solved frames
    (`solved_frames`), their initial values chained from the registrations (eq. 1, 3), the
    joints, the keys and switches. TunnelgraphError without a usable registration."""
    res, cycles = data.res, data.cycles
    frames = solved_frames(res, cycles, cfg.frame_stride)
    if frames.size == 0:
        raise TunnelgraphError("no usable registration: nothing to solve")
    rel, joint_ab = chain(res.qTp, res.ok, cycles)
    X0, R0 = initial_values(res, cycles, frames, compose(rel))
    dist = distortion_on(data, cfg)
    focal = (cfg.calibrating and cfg.registration_focal.enabled) or dist
    return Context(
        data,
        frames,
        X0,
        R0,
        joint_ab,
        fps,
        cfg.calibrating,
        Keys.make(),
        dict(scales or {}),
        fisheye_on(data, cfg),
        focal,
        dist,
    )


def build(
    data: GraphInput, cfg: GraphConfig, fps: float, scales: dict[str, float] | None = None
) -> Built:
    """The graph of every enabled family (`families.FAMILIES`, in order) with its initial
    values: poses chained from the registrations (eq. 1, 3), the gauge on R(first).
    `scales`: sigma multipliers per factor kind (an estimated noise model, `variance.py`)."""
    import gtsam
    from gtsam.symbol_shorthand import R as Rk
    from gtsam.symbol_shorthand import X as Xk

    t0 = time.perf_counter()
    ctx = context(data, cfg, fps, scales)
    frames, cycles, X0, R0 = ctx.frames, data.cycles, ctx.X0, ctx.R0
    g = Factors()
    v = gtsam.Values()
    for i in frames:
        v.insert(Xk(int(i)), gtsam.Pose3(X0[int(i)]))
        v.insert(Rk(int(i)), gtsam.Pose3(R0[int(i)]))
    first = int(in_cycle(frames, cycles[0])[0])
    gauge = gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)
    g.add("gauge", gtsam.PriorFactorPose3(Rk(first), gtsam.Pose3(R0[first]), gauge))
    if ctx.calibrating:
        add_calibration(g, v, ctx, cfg)
    for name, add in FAMILIES.items():
        if getattr(cfg, name).enabled:
            add(g, v, ctx, cfg)
    if ctx.calibrating:
        add_odometry_scale_priors(g, v, ctx, cfg)
    return Built(g.graph, v, ctx, first, g.kinds, time.perf_counter() - t0)


@dataclass(frozen=True)
class Optimized:
    """An optimiser's result: the solved values, iterations, the cost before and after."""

    result: Any  # gtsam.Values
    iterations: int  # optimiser iterations (-1 with GNC: GncLMOptimizer does not report them)
    error_initial: float
    error_final: float
    seconds: float
    weights: Array | None = None  # GNC: every factor's final weight, in graph order
    path: str = "lm"  # "lm", "gauss_newton", "gauss_newton+lm" (the fallback taken), "gnc"


def _lm_params(cfg: GraphConfig, ordering: Any, max_iterations: int | None = None) -> Any:
    import gtsam

    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations or cfg.max_iterations)
    params.setRelativeErrorTol(cfg.relative_tolerance)
    if ordering is not None:
        params.setOrdering(ordering)
    return params


def _ordering(b: Built) -> Any:
    """The calibration variables eliminated last (None without them): they touch every
    registration (it did not change the measured cost, 20.9 s against 18.5 s for 15 cycles;
    kept as the natural order for a global variable)."""
    import gtsam

    if not b.ctx.calibrating:
        return None
    k = b.ctx.keys
    last = [k.bias, k.scale, k.fisheye, *k.odometry_scale.values()]
    return gtsam.Ordering.ColamdConstrainedLastNonlinearFactorGraph(b.graph, last)


def levenberg_marquardt(
    graph: Any, start: Any, cfg: GraphConfig, ordering: Any = None, max_iterations: int = 0
) -> tuple[Any, int]:
    """(solved Values, iterations) of GTSAM's Levenberg-Marquardt from `start`; the optimiser
    is freed before returning (the values are copied out of it)."""
    import gtsam

    opt = gtsam.LevenbergMarquardtOptimizer(graph, start, _lm_params(cfg, ordering, max_iterations))
    result = gtsam.Values(opt.optimize())
    its = int(opt.iterations())
    del opt
    heap.release()
    return result, its


def gauss_newton(
    graph: Any, start: Any, cfg: GraphConfig, ordering: Any = None
) -> tuple[Any, int, str]:
    """(solved Values, iterations, path) of undamped Gauss-Newton steps from `start`, one
    `iterate()` at a time, stopping like LM (relative decrease <= `relative_tolerance`, or an
    absolute decrease <= LM's absolute tolerance). A step that raises the error (beyond the
    relative tolerance) or meets an indeterminant linear system hands the last good values to
    LM for the remaining iterations: path "gauss_newton+lm"; else "gauss_newton"."""
    import gtsam

    params = gtsam.GaussNewtonParams()
    if ordering is not None:
        params.setOrdering(ordering)
    abs_tol = gtsam.LevenbergMarquardtParams().getAbsoluteErrorTol()
    rel_tol = cfg.relative_tolerance
    opt = gtsam.GaussNewtonOptimizer(graph, start, params)
    best, err = start, float(graph.error(start))
    its, fallback = 0, ""
    while its < cfg.max_iterations:
        try:
            opt.iterate()
        except RuntimeError as exc:  # IndeterminantLinearSystemException
            fallback = f"indeterminant linear system ({str(exc).strip().splitlines()[0]})"
            break
        its += 1
        new = float(opt.error())
        log.debug("gauss-newton iteration %d: error %.9g", its, new)
        if not np.isfinite(new) or new > err * (1.0 + rel_tol):
            fallback = f"error rose from {err:.6g} to {new:.6g}"
            break
        if new > err:  # a rise within the tolerance: converged at the last good values
            break
        best = gtsam.Values(opt.values())  # a copy: iterate() replaces the optimiser's state
        decrease, err = err - new, new
        if decrease <= abs_tol or decrease <= rel_tol * (err + decrease):
            break
    del opt
    heap.release()
    if not fallback:
        return best, its, "gauss_newton"
    log.info("gauss-newton: %s after %d iterations; Levenberg-Marquardt from there", fallback, its)
    result, more = levenberg_marquardt(graph, best, cfg, ordering, max(1, cfg.max_iterations - its))
    return result, its + more, "gauss_newton+lm"


def run_optimizer(
    graph: Any, start: Any, cfg: GraphConfig, ordering: Any = None
) -> tuple[Any, int, str]:
    """(solved Values, iterations, path) of the configured optimiser (`cfg.optimizer`, without
    GNC) on any graph from `start`."""
    if cfg.optimizer == "gauss_newton":
        return gauss_newton(graph, start, cfg, ordering)
    result, its = levenberg_marquardt(graph, start, cfg, ordering)
    return result, its, "lm"


def optimize(b: Built, cfg: GraphConfig, initial: Any = None) -> Optimized:
    """The configured optimiser (`run_optimizer`: LM, or Gauss-Newton with an LM fallback) on
    the built graph (the calibration variables eliminated last), from its own initial values
    or from `initial` (Values with the same keys); with `robust.loss: gnc` inside GTSAM's
    graduated non-convexity (`_optimize_gnc`, always LM)."""
    ordering = _ordering(b)
    start = b.values if initial is None else initial
    if cfg.robust.loss == "gnc":
        return _optimize_gnc(b, cfg, _lm_params(cfg, ordering), start)
    t1 = time.perf_counter()
    result, its, path = run_optimizer(b.graph, start, cfg, ordering)
    seconds = time.perf_counter() - t1
    return Optimized(
        result,
        its,
        float(b.graph.error(start)),
        float(b.graph.error(result)),
        seconds,
        path=path,
    )


def chunked_init(b: Built, cfg: GraphConfig) -> Built:
    """The built graph with chunked initial values (`chunked.py`) when `cfg.init` is
    "chunked" and the survey has more than `chunk_cycles` cycles; unchanged otherwise (and
    for graphs with calibration variables, whose stage is bounded in length)."""
    if cfg.init != "chunked" or b.ctx.calibrating or len(b.ctx.data.cycles) <= cfg.chunk_cycles:
        return b
    from .chunked import chunked_values

    loose = cfg.model_copy(update={"relative_tolerance": cfg.chunk_tolerance})

    def solve_chunk(graph: Any, start: Any) -> tuple[Any, int]:
        result, its, _ = run_optimizer(graph, start, loose)
        return result, its

    values, record = chunked_values(
        b.graph, b.values, b.kinds, b.ctx.frames, b.ctx.data.cycles, cfg.chunk_cycles, solve_chunk
    )
    log.info(
        "graph: chunked initial values, %d chunks of %d cycles in %.1f s (%d iterations)",
        record["chunks"],
        cfg.chunk_cycles,
        record["seconds"],
        sum(record["iterations"]),
    )
    return replace(b, values=values, init=record)


def gnc_known_inliers(kinds: list[str], reject: list[str]) -> list[int]:
    """Indices of the factors GNC must not down-weight: every kind not in `reject` (the gauge
    and the priors, hover, hand-off, odometry unless listed)."""
    out = set(reject)
    return [i for i, k in enumerate(kinds) if k not in out]


def _optimize_gnc(b: Built, cfg: GraphConfig, lm: Any, start: Any) -> Optimized:
    """GTSAM's `GncLMOptimizer` (Yang et al. 2020) with `lm` inside: known inliers from
    `robust.gnc.reject`, TLS or Geman-McClure, the inlier threshold of each factor the
    chi-square quantile of its dimension at `robust.gnc.probability`."""
    import gtsam

    g = cfg.robust.gnc
    params = gtsam.GncLMParams(lm)
    params.setLossType(gtsam.GncLossType.TLS if g.loss == "tls" else gtsam.GncLossType.GM)
    if g.max_iterations != params.maxIterations:  # GTSAM prints a warning on every call
        params.setMaxIterations(g.max_iterations)
    params.setKnownInliers(gnc_known_inliers(b.kinds, list(g.reject)))
    opt = gtsam.GncLMOptimizer(b.graph, start, params)
    opt.setInlierCostThresholdsAtProbability(g.probability)
    t1 = time.perf_counter()
    result = gtsam.Values(opt.optimize())
    seconds = time.perf_counter() - t1
    weights = np.asarray(opt.getWeights(), float)
    del opt  # its Bayes tree, before the marginals build their own
    kept = _inlier_graph(b.graph, weights)
    return Optimized(
        result, -1, float(kept.error(start)), float(kept.error(result)), seconds, weights, "gnc"
    )


def _inlier_graph(graph: Any, weights: Array) -> Any:
    """The factors GNC kept (weight >= 0.5; TLS weights end at 0 or 1)."""
    import gtsam

    out = gtsam.NonlinearFactorGraph()
    for i in np.flatnonzero(weights >= 0.5):
        out.add(graph.at(int(i)))
    return out


def inliers(b: Built, o: Optimized) -> Built:
    """The built graph without the factors GNC rejected (itself without GNC): what the
    marginals, the model test and the noise model see."""
    if o.weights is None:
        return b
    keep = o.weights >= 0.5
    kinds = [k for k, m in zip(b.kinds, keep, strict=True) if m]
    return replace(b, graph=_inlier_graph(b.graph, o.weights), kinds=kinds)


def gnc_record(b: Built, o: Optimized) -> dict[str, object]:
    """Factors GNC rejected per kind and the frames of the rejected registrations, for
    solution.yaml."""
    if o.weights is None:
        return {}
    out = np.flatnonzero(o.weights < 0.5)
    return {
        "rejected": count_kinds([b.kinds[i] for i in out]),
        "rejected_registration_frames": rejected_registrations(b, o),
        "weight_min": round(float(o.weights.min()), 4),
    }


def rejected_registrations(b: Built, o: Optimized) -> list[int]:
    """The frames whose registration factor GNC rejected (none without GNC)."""
    import gtsam

    if o.weights is None:
        return []
    return [
        int(gtsam.Symbol(b.graph.at(int(i)).keys()[0]).index())
        for i in np.flatnonzero(o.weights < 0.5)
        if b.kinds[i] == "registration"
    ]


def sections(b: Built) -> NDArray[np.int64]:
    """The solved frames of the cycles (hand-off frames left out), ascending."""
    return np.concatenate([b.ctx.in_cycle(c) for c in b.ctx.data.cycles])


def corner_keys(values: Any) -> list[int]:
    """The marker-corner keys `l(4m + c)` of a Values, ascending (every marker has all four)."""
    import gtsam

    return sorted(int(k) for k in values.keys() if gtsam.Symbol(k).chr() == ord("l"))


def marginals(
    b: Built, o: Optimized, frames: NDArray[np.int64], points: list[int] | None = None
) -> tuple[Array, Array]:
    """Marginal covariances (K, 6, 6) of X(frames): world <- P, right perturbation; also
    Q_1 <- P, since world = Q_1; and (M, 3, 3) of the Point3 variables `points` (m^2, world
    axes), from the same factorisation (16 marker corners add ~nothing to its cost).
    RuntimeError when GTSAM's Cholesky finds the system indeterminant."""
    import gtsam
    from gtsam.symbol_shorthand import X as Xk

    marg = gtsam.Marginals(b.graph, o.result)
    poses = [marg.marginalCovariance(Xk(int(i))) for i in frames]
    pts = [marg.marginalCovariance(k) for k in points or []]
    del marg  # its Bayes tree, freed in this (large-stack) thread
    heap.release()
    return (
        np.stack(poses) if poses else np.zeros((0, 6, 6)),
        np.stack(pts) if pts else np.zeros((0, 3, 3)),
    )


def marginal_frames(
    b: Built, cfg: GraphConfig, checkpoint_frames: NDArray[np.int64] | None = None
) -> NDArray[np.int64]:
    """The sections whose marginals `cfg.marginals` asks for (ascending, a subset of
    `sections(b)`): all; keyframes = every `marginals_every`-th solved section of each cycle
    plus its first and last; checkpoints = the sections among `checkpoint_frames` (the frames
    in which a checkpoint marker was detected; none when not given); none = empty."""
    sec = sections(b)
    mode = cfg.marginals
    if mode == "all":
        return sec
    if mode == "keyframes":
        keep = []
        for c in b.ctx.data.cycles:
            s = b.ctx.in_cycle(c)
            if s.size:
                keep += [s[:: cfg.marginals_every], s[[0, -1]]]
        return np.unique(np.concatenate(keep)).astype(np.int64) if keep else sec[:0]
    if mode == "checkpoints":
        if checkpoint_frames is None:
            log.warning(
                "marginals: checkpoints asked but no checkpoint detections given: no section "
                "gets a marginal (the marker corners still do)"
            )
            return sec[:0]
        return np.intersect1d(sec, np.asarray(checkpoint_frames, np.int64))
    return sec[:0]


def section_covariances(b: Built, picked: NDArray[np.int64], covs: Array) -> Array:
    """(K, 6, 6) covariances of every section of `sections(b)`: `covs` at the `picked`
    sections, NaN at the others (no marginal computed there)."""
    sec = sections(b)
    out = np.full((sec.size, 6, 6), np.nan)
    out[np.searchsorted(sec, picked)] = covs
    return out


def landmark_estimate(values: Any, q1_w: Array, covs: Array | None) -> LandmarkEstimate | None:
    """The solved marker corners in Q_1 (q1_w: Q_1 <- world), with their marginals rotated into
    Q_1 when given ((4M, 3, 3) in `corner_keys` order); None without landmark variables."""
    import gtsam

    keys = corner_keys(values)
    if not keys:
        return None
    idx = np.array([gtsam.Symbol(k).index() for k in keys], np.int64)
    w_pts = np.stack([np.asarray(values.atPoint3(k), float) for k in keys])
    pts = geo.transform_points(q1_w, w_pts)
    ids = np.unique(idx // 4)
    corners = np.full((ids.size, 4, 3), np.nan)
    row = np.searchsorted(ids, idx // 4)
    corners[row, idx % 4] = pts
    cov = None
    if covs is not None:
        R = q1_w[:3, :3]
        cov = np.full((ids.size, 4, 3, 3), np.nan)
        cov[row, idx % 4] = R @ covs @ R.T
    return LandmarkEstimate(ids, corners, cov, "graph")


def calibration_of(b: Built, o: Optimized) -> Calibration:
    """The estimated calibration (identity when the graph has no calibration variables)."""
    k = b.ctx.keys
    if not b.ctx.calibrating:
        return Calibration(np.eye(4), 1.0, {u: 1.0 for u in k.odometry_scale})
    fish = o.result.atVector(k.fisheye) if b.ctx.fisheye else np.zeros(4)
    focal, kappa = 0.0, 0.0
    if b.ctx.registration_focal:
        focal, kappa = registration_camera_params(
            o.result, k.registration_focal, b.ctx.registration_distortion
        )
    return Calibration(
        np.ascontiguousarray(o.result.atPose3(k.bias).matrix()),
        float(o.result.atVector(k.scale)[0]),
        {u: float(o.result.atVector(kk)[0]) for u, kk in k.odometry_scale.items()},
        (float(fish[0]), float(fish[1]), float(fish[2]), float(fish[3])),
        float(focal),
        float(kappa),
    )


def to_solution(
    b: Built,
    o: Optimized,
    covs: Array | None,
    seconds_marginals: float,
    corner_covs: Array | None = None,
) -> Solution:
    """The cycles' sections in Q_1 = the inverse of the gauge pose times the world poses, and
    the marker corners in Q_1 (`corner_covs`: their marginals in `corner_keys` order)."""
    from gtsam.symbol_shorthand import R as Rk
    from gtsam.symbol_shorthand import X as Xk

    r = o.result
    q1_w = geo.invert_pose(r.atPose3(Rk(b.first)).matrix())
    sec = sections(b)
    cycles = b.ctx.data.cycles
    poses = np.stack([q1_w @ r.atPose3(Xk(int(i))).matrix() for i in sec])
    cyc = [q1_w @ r.atPose3(Rk(int(b.ctx.in_cycle(c)[0]))).matrix() for c in cycles]
    joints = unadjusted_joints(cycles, b.ctx.joint_ab, "graph")
    info: dict[str, object] = {
        "factors": {k: int(n) for k, n in b.counts.items()},
        "variables": int(b.values.size()),
        "iterations": o.iterations,
        "error_initial": o.error_initial,
        "error_final": o.error_final,
        "seconds_build": round(b.seconds, 3),
        "seconds_optimize": round(o.seconds, 3),
        "seconds_marginals": round(seconds_marginals, 3),
        "optimizer": o.path,
        "marginal_sections": 0 if covs is None else int(np.isfinite(covs[:, 0, 0]).sum()),
    }
    if b.init:
        info["init"] = b.init
    log.info(
        "graph: %d variables, %s; error %.4g -> %.4g in %d iterations (%.1f s build, %.1f s "
        "optimise, %.1f s marginals)",
        b.values.size(),
        b.counts,
        o.error_initial,
        o.error_final,
        o.iterations,
        b.seconds,
        o.seconds,
        seconds_marginals,
    )
    landmarks = landmark_estimate(r, q1_w, corner_covs)
    return Solution(
        "graph", sec, poses, np.stack(cyc), joints, info, covs, calibration_of(b, o), landmarks
    )


def estimate_noise(
    data: GraphInput, cfg: GraphConfig, fps: float, b: Built, o: Optimized
) -> tuple[Built, Optimized, dict[str, object], dict[str, KindStats] | None]:
    """Variance component estimation (`variance.py`): re-weight every factor kind by its
    estimated variance factor and re-solve from the last solution until the sigma multipliers
    settle. Returns the final graph, its solution and the record of the iterations."""
    from .variance import kind_statistics, update_scales

    nc = cfg.noise
    t0 = time.perf_counter()
    scales: dict[str, float] = {}
    stats: dict[str, KindStats] | None = None
    history = []
    converged = False
    for it in range(nc.iterations):
        try:
            stats = kind_statistics(b.graph, o.result, b.kinds, nc.probes)
        except RuntimeError as exc:  # free directions: no redundancy to estimate from
            log.warning("noise model not estimated: the normal equations are singular (%s)", exc)
            stats = None
            break
        except MemoryError as exc:
            heap.release()
            log.warning("noise model not estimated: %s", _too_large(b, exc))
            stats = None
            break
        scales, change = update_scales(scales, stats, nc.min_redundancy, nc.correlated)
        history.append(
            {
                "variance_factors": {
                    k: round(float(s.variance_factor), 4) for k, s in stats.items()
                },
                "max_change": round(float(change), 4),
            }
        )
        log.info("noise model, iteration %d: sigma x %s", it + 1, _fmt_scales(scales))
        if change <= nc.tolerance:
            converged = True
            break
        full = build(data, cfg, fps, scales)
        o = optimize(full, cfg, initial=o.result)
        b = inliers(full, o)
        stats = None  # of the graph before this re-solve
    if history and not converged:
        log.warning(
            "noise model: the variance factors did not settle in %d iterations (last change "
            "%.0f %%); solve.graph.noise.iterations raises the limit",
            nc.iterations,
            100 * history[-1]["max_change"],  # type: ignore[operator]
        )
    record: dict[str, object] = {
        "sigma_scales": {k: round(float(v), 4) for k, v in sorted(scales.items())},
        "iterations": len(history),
        "converged": converged,
        "history": history,
        "seconds": round(time.perf_counter() - t0, 3),
    }
    return b, o, record, stats


def _too_large(b: Built, exc: MemoryError) -> str:
    """Why the residual statistics could not be computed when factorising the normal
    equations ran out of memory."""
    return (
        f"the normal equations of {b.graph.size()} factors could not be factorised for the "
        f"residual statistics ({str(exc).strip() or 'out of memory'})"
    )


def _fmt_scales(scales: dict[str, float]) -> str:
    return ", ".join(f"{k} {v:.2f}" for k, v in sorted(scales.items()))


def self_check(
    b: Built,
    o: Optimized,
    probes: int,
    stats: dict[str, KindStats] | None = None,
    shared: SharedNormal | None = None,
) -> dict[str, dict[str, Any]]:
    """The global model test per factor kind and data snooping (`variance.global_test`):
    a warning for every kind whose residuals exceed its sigmas (the configured noise is too
    optimistic) and for every suspected blunder; residuals smaller than their sigmas are
    logged only (pessimistic sigmas lose precision, not correctness). `stats`: the residual
    statistics of this very solution, when already computed (the noise model's last pass);
    `shared`: the factorisation of its normal equations, shared with the propagation."""
    from .variance import FIXED_KINDS, global_test, kind_statistics

    try:
        stats = stats or kind_statistics(b.graph, o.result, b.kinds, probes, shared=shared)
        tests = global_test(stats)
    except RuntimeError as exc:  # a graph with free directions (e.g. families switched off)
        log.info("model test skipped: the normal equations are singular (%s)", exc)
        return {}
    except MemoryError as exc:  # SciPy's SuperLU raised it at 1 km (before NormalSolver)
        heap.release()
        log.warning(
            "model test skipped: %s; the solution is unaffected (solve.graph.noise.self_check: "
            "false skips the test up front)",
            _too_large(b, exc),
        )
        return {}
    for k, r in tests.items():
        if k in FIXED_KINDS or r.get("variance_factor") is None:
            continue
        vf, (lo, hi) = r["variance_factor"], r["interval"]
        if vf > hi:
            log.warning(
                "model test: %s residuals are %.2fx the variance of their sigmas (expected "
                "%.3f-%.3f): the configured noise is too optimistic (solve.graph.noise.estimate "
                "estimates it)",
                k,
                vf,
                lo,
                hi,
            )
        elif vf < lo:
            log.info("model test: %s residuals are %.2fx the variance of their sigmas", k, vf)
        if r["suspected_blunder"]:
            log.warning(
                "data snooping: %s factor %d has a normalised residual of %.1f (critical %.1f): "
                "a suspected blunder",
                k,
                r["worst_factor"],
                r["max_normalised_residual"],
                r["critical_normalised_residual"],
            )
    return tests


def calibration_pulls(
    cal: Calibration, cfg: GraphConfig, fisheye_prior: ArrayLike | None = None
) -> dict[str, float]:
    """Each calibration estimate's distance from its prior in prior sigmas (the families that
    are on; the fisheye's prior mean `fisheye_prior`, 0 when None): a pull beyond 3 says the
    calibration absorbed something it should not have (or the prior is wrong)."""
    out: dict[str, float] = {}
    if cfg.section_scale.enabled:
        out["section_scale"] = (cal.section_scale - 1.0) / cfg.section_scale.sigma
    if cfg.section_bias.enabled:
        rot = geo.log_so3(cal.section_bias[:3, :3])
        s_rot = np.radians(cfg.section_bias.sigma_deg)
        out["section_bias_rx"] = float(rot[0] / s_rot)
        out["section_bias_ry"] = float(rot[1] / s_rot)
        for ax, v in zip("xyz", cal.section_bias[:3, 3], strict=True):
            out[f"section_bias_t{ax}"] = float(v / cfg.section_bias.sigma_m)
    if cfg.odometry_scale.enabled:
        for u, k in cal.odometry_scale.items():
            out[f"odometry_scale_{u}"] = (k - 1.0) / cfg.odometry_scale.sigma
    if cfg.fisheye.enabled and any(cal.fisheye):
        c0 = np.zeros(4) if fisheye_prior is None else np.asarray(fisheye_prior, float)
        d = np.asarray(cal.fisheye, float) - c0
        for name, dk, sig in zip(FISHEYE_KEYS, d, cfg.fisheye.sigmas(), strict=True):
            out[f"fisheye_{name}"] = dk / sig
    if cfg.registration_focal.enabled:
        out["registration_focal"] = cal.registration_focal / cfg.registration_focal.sigma
    if cfg.registration_distortion.enabled:
        out["registration_k1"] = cal.registration_k1 / cfg.registration_distortion.sigma
    for name, pull in out.items():
        if abs(pull) > 3.0:
            log.warning(
                "calibration: %s is %.1f prior sigmas from its prior: it may absorb an "
                "unmodelled error (or the prior is too tight)",
                name,
                pull,
            )
    return {k: round(float(v), 3) for k, v in out.items()}


def solve_stage(
    data: GraphInput,
    cfg: GraphConfig,
    fps: float,
    checkpoint_frames: NDArray[np.int64] | None = None,
) -> Solution:
    """One graph: build, initial values (`cfg.init`), optimise, the noise model estimated
    (with `cfg.noise.estimate`, not in the calibration stage), marginals (`cfg.marginals`:
    `marginal_frames`, NaN for the sections left out, None with none), solution."""
    return keyframe_stage(data, cfg, fps, checkpoint_frames)


def keyframe_stage(
    data: GraphInput,
    cfg: GraphConfig,
    fps: float,
    checkpoint_frames: NDArray[np.int64] | None = None,
    extra_covariance: ExtraCovariance | None = None,
) -> Solution:
    """`run_stage`'s solution; with `cfg.keyframe_every` > 1 on the keyframes only (every
    `keyframe_every`-th solved frame), the sections between them recovered after
    (`recover.recover_sections`)."""
    if cfg.keyframe_every <= 1:
        return run_stage(data, cfg, fps, checkpoint_frames, extra_covariance)[0]
    from .recover import recover_sections

    kcfg = cfg.model_copy(update={"frame_stride": cfg.frame_stride * cfg.keyframe_every})
    sol, b, o = run_stage(data, kcfg, fps, checkpoint_frames, extra_covariance)
    return recover_sections(data, kcfg, fps, b, o, sol, cfg.frame_stride)


ExtraCovariance = Callable[[Built, Optimized, NDArray[np.int64], SharedNormal | None], Array]


def run_stage(
    data: GraphInput,
    cfg: GraphConfig,
    fps: float,
    checkpoint_frames: NDArray[np.int64] | None = None,
    extra_covariance: ExtraCovariance | None = None,
) -> tuple[Solution, Built, Optimized]:
    """`solve_stage`, also returning the graph and its solution; `extra_covariance(b, o,
    frames)` (K, 6, 6) is added to the sections' marginals (the calibration's propagated
    uncertainty)."""
    full = chunked_init(build(data, cfg, fps), cfg)
    o = optimize(full, cfg)
    gnc = gnc_record(full, o)
    b = inliers(full, o)
    noise: dict[str, object] | None = None
    stats: dict[str, KindStats] | None = None
    if cfg.noise.estimate and not b.ctx.calibrating:
        b, o, noise, stats = estimate_noise(data, cfg, fps, b, o)
    covs, corner_covs, t_marg = None, None, 0.0
    shared = SharedNormal(b.graph, o.result)  # the propagation's and the model test's
    try:
        if cfg.marginals != "none":
            t2 = time.perf_counter()
            covs, corner_covs = stage_marginals(full, b, o, cfg, checkpoint_frames)
            covs = with_extra_covariance(covs, extra_covariance, b, o, shared)
            t_marg = time.perf_counter() - t2
        sol = to_solution(b, o, covs, t_marg, corner_covs)
        if o.weights is not None:
            sol = replace(sol, info={**sol.info, "gnc": gnc})
        if noise is not None:
            sol = replace(sol, info={**sol.info, "noise_model": noise})
        if cfg.noise.self_check and not b.ctx.calibrating:
            t3 = time.perf_counter()
            test = self_check(b, o, cfg.noise.probes, stats, shared)
            info = {
                **sol.info,
                "model_test": test,
                "seconds_model_test": round(time.perf_counter() - t3, 3),
            }
            sol = replace(sol, info=info)
    finally:
        shared.release()
    return sol, b, o


def with_extra_covariance(
    covs: Array | None,
    extra: ExtraCovariance | None,
    b: Built,
    o: Optimized,
    shared: SharedNormal | None = None,
) -> Array | None:
    """The section covariances `covs` plus `extra(b, o, frames, shared)` where they are
    finite (`shared`: the factorisation of b's normal equations at o, for the model test
    after)."""
    if covs is None or extra is None:
        return covs
    ok = np.isfinite(covs).all(axis=(1, 2))
    covs = covs.copy()
    covs[ok] += extra(b, o, sections(b)[ok], shared)
    return covs


def stage_marginals(
    full: Built,
    b: Built,
    o: Optimized,
    cfg: GraphConfig,
    checkpoint_frames: NDArray[np.int64] | None,
) -> tuple[Array | None, Array | None]:
    """(section covariances (K, 6, 6) with NaN where not asked, corner covariances) of the
    solution `o` on `b` (GNC's inliers of `full`, or `full` itself): when they fail on the
    inliers (GNC dropped every view of some variable), from every factor; when they fail on
    every factor (GTSAM's Cholesky finds the system indeterminant at the solution), None, None
    with a warning: no sigma is written rather than the solve lost."""
    points = corner_keys(o.result)
    for g in (b, full) if b is not full else (full,):
        picked = marginal_frames(g, cfg, checkpoint_frames)
        try:
            covs, corner_covs = marginals(g, o, picked, points)
            return section_covariances(g, picked, covs), corner_covs
        except (RuntimeError, MemoryError) as exc:  # MemoryError: std::bad_alloc
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else repr(exc)
            if g is not full:
                log.warning("marginals of GNC's inliers failed (%s); from every factor", first)
            else:
                log.warning("marginals failed (%s): no sigma is written", first)
        heap.release()  # what the failed factorisation had allocated
    return None, None


def calibration_uncertainty(
    data: GraphInput, cal: Calibration, b1: Built, o1: Optimized, cfg: GraphConfig
) -> tuple[ExtraCovariance | None, dict[str, object]]:
    """With `cfg.calibration.propagate` (and marginals asked): the calibration stage's (`b1`
    solved in `o1`, estimating `cal` from `data`) uncertainty as the second stage's extra
    covariance (`propagate.propagated_covariances`) and its sigmas for solution.yaml; (None,
    {}) otherwise, or with a warning when the stage's covariance cannot be computed."""
    if not cfg.calibration.propagate or cfg.marginals == "none":
        return None, {}
    from .propagate import calibration_covariance, propagated_covariances

    try:
        cal_cov = calibration_covariance(b1, o1)
    except RuntimeError as exc:  # GTSAM's Cholesky: the stage's system is indeterminant
        log.warning("calibration covariance failed (%s): not propagated", exc)
        return None, {}

    def extra(
        b: Built, o: Optimized, frames: NDArray[np.int64], shared: SharedNormal | None
    ) -> Array:
        return propagated_covariances(data, cal, cal_cov, cfg, b, o, frames, shared)

    return extra, calibration_sigma(cal_cov, sorted(cal.odometry_scale))


def calibration_sigma(cov: Array, units: list[str]) -> dict[str, object]:
    """The calibration stage's standard deviations, as written to solution.yaml."""
    from .propagate import calibration_layout

    sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    at = calibration_layout(units, len(sd))
    bias, fish = sd[at["section_bias"]], sd[at["fisheye"]]
    out: dict[str, object] = {
        "section_bias_rotation_deg": [float(x) for x in np.degrees(bias[:3])],
        "section_bias_translation_m": [float(x) for x in bias[3:]],
        "section_scale": float(sd[at["section_scale"]][0]),
        "fisheye_correction": dict(zip(FISHEYE_KEYS, (float(x) for x in fish), strict=True)),
        "odometry_scale": {u: float(sd[at[f"odometry_scale_{u}"]][0]) for u in units},
    }
    if "registration_focal" in at:
        out["registration_focal_rel"] = float(sd[at["registration_focal"]][0])
    if "registration_k1" in at:
        out["registration_k1"] = float(sd[at["registration_k1"]][0])
    return out


def apply_calibration(
    qTp: Array,
    B: Array,
    s: float,
    S: Array | None = None,
    c: ArrayLike | None = None,
    focal: float = 0.0,
    Sk: Array | None = None,
    kappa: float = 0.0,
) -> Array:
    """Registrations (F, 4, 4) corrected for the calibration: R^-1 X = S_s^-1(qTp Exp(S c +
    S_f e + S_k kappa)) B^-1, with S (F, 6, K) each registration's sensitivity to the
    fisheye's intrinsics and c their correction (frames whose S is not finite are left
    uncorrected by it), S_f its sensitivity to the registration camera's relative focal
    correction e = `focal` (`factors.focal_sensitivity`), S_k (F, 6, 1) to its radial
    distortion correction `kappa` (front-end)."""
    out = np.array(qTp, float, copy=True)
    xi = np.zeros(out.shape[:-2] + (6,))
    if S is not None and c is not None and np.any(np.asarray(c) != 0):
        xi += np.nan_to_num(np.asarray(S, float) @ np.asarray(c, float))  # (F, 6)
    if focal:
        xi += np.nan_to_num(focal * focal_sensitivity(out))
    if kappa and Sk is not None:
        xi += np.nan_to_num(kappa * np.asarray(Sk, float)[..., 0])
    if np.any(xi != 0):
        out = out @ geo.exp_se3(xi)
    out[..., :3, 3] /= s
    return out @ geo.invert_pose(B)


def calibrated_registrations(res: FrontendResult, cal: Calibration) -> Array:
    """(F, 4, 4) the front-end's registrations corrected by every part of `cal`
    (`apply_calibration`)."""
    return apply_calibration(
        res.qTp,
        cal.section_bias,
        cal.section_scale,
        res.qTp_dcam,
        cal.fisheye,
        cal.registration_focal,
        res.qTp_dqcam,
        cal.registration_k1,
    )


def scale_odometry(od: Odometry, k: float) -> Odometry:
    """Odometry corrected for a translation scale k: t / k, covariance with it."""
    T = od.T.copy()
    T[:, :3, 3] /= k
    J = np.diag(np.r_[np.ones(3), np.full(3, 1.0 / k)])
    return Odometry(T, J @ od.cov @ J, od.valid)


def calibrated_input(
    data: GraphInput, cal: Calibration, cfg: GraphConfig
) -> tuple[GraphInput, GraphConfig]:
    """The second stage's input and config: the registrations corrected by the calibration's
    section bias and scale, each UAV's odometry by its scale, and the config without the
    calibration families."""
    res = data.res
    fixed = calibrated_sections(replace(res, qTp=calibrated_registrations(res, cal)), cal)
    odo = {u: scale_odometry(od, cal.odometry_scale.get(u, 1.0)) for u, od in data.odometry.items()}
    stage2 = cfg
    for f in CALIBRATION_FAMILIES:
        stage2 = stage2.toggled(f, False)
    fm = data.fisheye_markers
    if fm is not None and fm.dcam is not None and any(cal.fisheye):
        fm = corrected_bearings(fm, cal.fisheye)
    lm = data.landmarks
    if lm is not None and (cal.registration_focal or cal.registration_k1):
        lm = corrected_corners(lm, cal.registration_focal, cal.registration_k1)
    return replace(data, res=fixed, odometry=odo, fisheye_markers=fm, landmarks=lm), stage2


def registration_camera_undistort(m: Array, focal: float, kappa: float) -> Array:
    """(..., 2) the true normalised rays x whose image the registration camera with focal
    correction `focal` and distortion correction `kappa` gave as m = (1 + focal)(1 + kappa
    |x|^2) x (GTSAM's Cal3Bundler on the normalised plane; `registration_camera_distort`
    inverts it), by fixed-point iteration."""
    y = np.asarray(m, float) / (1.0 + focal)
    x = y
    for _ in range(60):  # contracts by ~2 |kappa| r^2 << 1 per step
        nxt = y / (1.0 + kappa * np.sum(x * x, axis=-1, keepdims=True))
        done = not np.any(np.abs(nxt - x) > 1e-15)
        x = nxt
        if done:
            break
    return x


def registration_camera_distort(x: Array, focal: float, kappa: float) -> Array:
    """(..., 2) m = (1 + focal)(1 + kappa |x|^2) x (`registration_camera_undistort`)."""
    x = np.asarray(x, float)
    return (1.0 + focal) * (1.0 + kappa * np.sum(x * x, axis=-1, keepdims=True)) * x


def corrected_corners(lm: LandmarkRays, focal: float, kappa: float = 0.0) -> LandmarkRays:
    """The registration camera's marker corners (normalised image coordinates) as the camera
    with its focal corrected by 1 + `focal` and its distortion by `kappa` gives them
    (`registration_camera_undistort`)."""
    x = registration_camera_undistort(lm.corners, focal, kappa)
    return replace(lm, corners=x.astype(lm.corners.dtype))


def corrected_bearings(fm: MarkerBearings, c: ArrayLike) -> MarkerBearings:
    """The fisheye markers' bearings as the corrected fisheye (intrinsics moved by c) gives
    them, to first order through their sensitivity: normalise(b + dcam c)."""
    assert fm.dcam is not None
    b = fm.bearings + fm.dcam @ np.asarray(c, float)
    return replace(fm, bearings=b / np.linalg.norm(b, axis=-1, keepdims=True))


def calibrated_sections(
    res: FrontendResult,
    cal: Calibration | None,
    camera: FisheyeCamera | None = None,
    laser: LaserPlane | None = None,
) -> FrontendResult:
    """The cross-section points corrected with a solution's estimated calibration (B, s and
    the fisheye correction c): the registration saw the ring as p = s B^-1 p_c, p_c the ring
    the corrected fisheye triangulates, so p_true = B (p_c / s). p_c: each point projected
    back to its pixel with the survey's `camera` (the exact inverse of the triangulation)
    and triangulated again through the corrected one on the same `laser` plane; without the
    camera (graph inputs of the second stage, read only by the travel directions) c is left
    out. Unchanged when the solution carries no calibration (other methods, or the families
    off)."""
    if cal is None or cal.sections_unchanged:
        return res
    s, B = cal.section_scale, cal.section_bias
    p = res.p_y.astype(float)
    if any(cal.fisheye) and camera is not None and laser is not None and p.shape[0]:
        from ...cameras import fisheye_with

        p = retriangulated(p, camera, fisheye_with(camera, cal.fisheye), laser)
    p = geo.transform_points(B, p / s).astype(np.float32)
    return replace(res, p_y=p)


def retriangulated(
    p: Array, camera: FisheyeCamera, other: FisheyeCamera, laser: LaserPlane
) -> Array:
    """Ring points (N, 3) in P (m) that `camera` triangulated on the `laser` plane, as the
    `other` fisheye triangulates the same pixels: each point projected back to its pixel
    through `camera` (the exact inverse of the triangulation), its ray through `other`
    intersected with the plane; a ray that misses the plane keeps its point."""
    uv, _ = camera.project(p)
    ray = other.unproject(uv)
    cos = ray @ np.asarray(laser.normal, float)
    ok = cos * np.sign(laser.offset) > 1e-6
    return np.where(ok[:, None], ray * (laser.offset / np.where(ok, cos, 1.0))[:, None], p)


def screen_registrations(
    data: GraphInput, cfg: GraphConfig, fps: float
) -> tuple[GraphInput, list[int]]:
    """The registrations GNC rejects in the calibration stage's graph without the calibration
    variables (native factors: GNC can take them), and the input with their covariances set
    to NaN, so that the calibration stage adds no factor for them."""
    plain = cfg
    for f in CALIBRATION_FAMILIES:
        plain = plain.toggled(f, False)
    b = build(data, plain, fps)
    o = optimize(b, plain)
    rejected = rejected_registrations(b, o)
    cov = data.res.qTp_cov.copy()
    cov[rejected] = np.nan
    return replace(data, res=replace(data.res, qTp_cov=cov)), rejected


def stack_bytes(data: GraphInput) -> int:
    """Stack size (bytes) of the solve thread for a survey: `STACK_BYTES_PER_VARIABLE` per
    variable of the full-rate graph (two poses per frame, four corners per marker), at least
    `STACK_MIN_BYTES`, in whole MiB."""
    markers = 0 if data.landmarks is None else int(np.unique(data.landmarks.id).size)
    variables = 2 * int(data.res.ok.size) + 4 * markers + 16
    need = max(STACK_MIN_BYTES, STACK_BYTES_PER_VARIABLE * variables)
    return int(-(-need // (1 << 20)) << 20)


def with_stack(fn: Callable[[], T], size: int) -> T:
    """fn() run in a new thread with a `size`-byte stack (its result returned, its exception
    raised here): GTSAM recurses along the elimination tree, deeper than the main thread's
    8 MB allow for long surveys."""
    out: dict[str, Any] = {}

    def target() -> None:
        try:
            out["value"] = fn()
        except BaseException as exc:  # re-raised in the caller's thread
            out["error"] = exc

    old = threading.stack_size()
    threading.stack_size(size)
    try:
        worker = threading.Thread(target=target, name="tunnelgraph-graph-solve")
        worker.start()
    finally:
        threading.stack_size(old)
    worker.join()
    if "error" in out:
        raise out["error"]
    return out["value"]  # type: ignore[no-any-return]


def solve_graph(
    data: GraphInput,
    cfg: GraphConfig | None = None,
    fps: float = 30.0,
    checkpoint_frames: NDArray[np.int64] | None = None,
) -> Solution:
    """Build and solve the graph; poses of the cycles' sections in Q_1 (= the gauge frame),
    in two stages when calibrating (module doc), in a thread with a stack for the survey's
    size (`with_stack`). checkpoint_frames: the frames in which a checkpoint marker was
    detected (for `marginals: checkpoints`)."""
    cfg = cfg or GraphConfig()
    links = landmark_links(data, cfg)
    sol = with_stack(lambda: _solve_graph(data, cfg, fps, checkpoint_frames), stack_bytes(data))
    return sol if links is None else replace(sol, info={**sol.info, "handoff_links": links})


def landmark_links(data: GraphInput, cfg: GraphConfig) -> list[dict[str, object]] | None:
    """The landmarks' ties across every hand-off (`links.handoff_links`), a warning for each
    hand-off none ties; None without landmarks (or with the family off)."""
    from .links import handoff_links, link_warnings

    lm = data.landmarks
    if lm is None or not cfg.landmarks.enabled or len(data.cycles) < 2:
        return None
    links = handoff_links(data.cycles, lm.frame, lm.id)
    for w in link_warnings(links):
        log.warning("%s", w)
    return [li.to_dict() for li in links]


@dataclass(frozen=True)
class CalibrationStage:
    """The calibration stage's result (`calibration_stage`): the estimate, its optimiser's
    iterations, its propagated uncertainty for the second stage's marginals and its sigmas
    (`calibration_uncertainty`), and the registrations GNC's `screened` calibration left out."""

    calibration: Calibration
    iterations: int
    extra: ExtraCovariance | None
    sigma: dict[str, object]
    screened: list[int]


def calibration_stage(data: GraphInput, cfg: GraphConfig, fps: float) -> CalibrationStage:
    """The calibration estimated on every `calibration.stride`-th frame of the first
    `calibration.cycles` cycles (the batch and the incremental paths' first stage)."""
    stage1 = cfg.model_copy(
        update={"frame_stride": cfg.calibration.stride, "marginals": "none", "init": "chain"}
    )
    # the calibration is constant over a survey: estimate it on its first cycles, so this
    # stage's cost does not grow with the survey (measured: Python callbacks inside GTSAM's
    # optimiser cost superlinearly, 2.0 s for 5 cycles, 18.5 s for 15)
    data1 = replace(data, cycles=data.cycles[: cfg.calibration.cycles])
    screened: list[int] = []
    if cfg.robust.loss == "gnc":  # GncLMOptimizer cannot take the stage's custom factors
        loss = cfg.robust.gnc.calibration_loss
        if loss == "screened":
            data1, screened = screen_registrations(data1, stage1, fps)
            loss = "huber"
        stage1 = stage1.model_copy(update={"robust": cfg.robust.model_copy(update={"loss": loss})})
    est, b1, o1 = run_stage(data1, stage1, fps)
    cal = est.calibration
    assert cal is not None
    extra, sigma = calibration_uncertainty(data, cal, b1, o1, cfg)
    iterations = cast(int, est.info["iterations"])
    return CalibrationStage(cal, iterations, extra, sigma, screened)


def _solve_graph(
    data: GraphInput,
    cfg: GraphConfig,
    fps: float,
    checkpoint_frames: NDArray[np.int64] | None,
) -> Solution:
    if not cfg.calibrating:
        return solve_stage(data, cfg, fps, checkpoint_frames)
    t0 = time.perf_counter()
    st = calibration_stage(data, cfg, fps)
    t_cal = time.perf_counter() - t0
    data2, stage2 = calibrated_input(data, st.calibration, cfg)
    cal, extra, cal_sigma, screened = st.calibration, st.extra, st.sigma, st.screened
    sol = keyframe_stage(data2, stage2, fps, checkpoint_frames, extra)
    info = dict(sol.info)
    if cal_sigma:
        info["calibration_sigma"] = cal_sigma
    info["calibration_seconds"] = round(t_cal, 3)
    info["graph_seconds"] = round(time.perf_counter() - t0, 3)
    info["calibration_iterations"] = st.iterations
    info["calibration_pulls"] = calibration_pulls(cal, cfg, data.fisheye_prior)
    if cfg.robust.loss == "gnc" and cfg.robust.gnc.calibration_loss == "screened":
        info["calibration_screened_registrations"] = screened
    return replace(sol, info=info, calibration=cal)
