"""Keyframes (`solve.graph.keyframe_every`, issue 15 item 2): the global graph holds every
K-th usable frame (and each cycle's first and last, `solved_frames`), and every other section
is recovered afterwards from the factors that tie it to its neighbours: its registration, each
UAV's odometry, the hover's random walk and the hand-off's stillness (`CHAIN_FAMILIES`: the
same factors, noise models and robust loss the full-rate graph would give it,
`families.chain_betweens`), with the solved keyframes held fixed.

Given the keyframes, the sections between two of them form a chain that depends on nothing
else, so the recovery is one small least-squares problem per gap (12 unknowns per frame: the
registration camera's and the measurement camera's pose), solved here in numpy for all gaps at
once: Gauss-Newton with the robust loss's weights recomputed at every step (iteratively
reweighted, as GTSAM's robust noise models do), each gap's normal equations block tridiagonal
in the frames' 12 unknowns and solved by forward and backward Schur complements (which give the
diagonal blocks of the inverse too), from poses interpolated along the geodesic between the
keyframes either side. Each between factor e = Log(T^-1 A^-1 B) is linearised with right
perturbations, d e / d B = Jr^-1(e), d e / d A = -Jr^-1(e) Ad(B^-1 A), and Jr^-1(e) =
I + ad(e) / 2 (its first order: the residuals here are millimetres and milliradians, and the
neglected term moves the optimum by |e|^2 relative).

Factors the full-rate graph has and the recovery has not: landmark views and gravity on the
sections between keyframes (the keyframe graph carries each family's information on its own
frames: landmark views on every solved frame that sees a marker, gravity with its sigma grown
with the square root of the views it stands for), the travel and joint-linearity families (off
by default).

Covariance of a recovered section i (with `marginals` asked): its conditional covariance given
the keyframes (the inverse of its gap's normal matrix at the optimum) plus the nearest
keyframe a's marginal moved to i, Ad(T_ai^-1) S_a Ad(T_ai^-1)^T (right perturbations; exact if
the two keyframes around i were perfectly correlated, which sections a few centimetres apart on
one stiff chain nearly are).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from ... import geometry as geo
from ...config import GraphConfig, RobustConfig
from ...records import Solution
from .families import Betweens, chain_betweens

if TYPE_CHECKING:
    from .solve import Built, GraphInput, Optimized

log = logging.getLogger(__name__)

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

# the families whose factors join consecutive frames (`families.FAMILIES`)
CHAIN_FAMILIES = ("registration", "telemetry_odometry", "hover", "handoff")
PART = {"R": 0, "X": 6}  # each frame's 12 unknowns: [R (rotation, translation), X (...)]


def recovery_config(cfg: GraphConfig, stride: int) -> GraphConfig:
    """`cfg` for the recovery: every `stride`-th usable frame (the solve's own
    `frame_stride`), only the chain families (every other family with an `enabled` switch off,
    the calibration families included: the recovery runs on calibrated input), no marginals
    (the recovery takes its own), no noise estimation or model test."""
    update: dict[str, Any] = {"frame_stride": stride, "marginals": "none", "init": "chain"}
    for name in type(cfg).model_fields:
        fam = getattr(cfg, name)
        if name not in CHAIN_FAMILIES and getattr(fam, "enabled", False) is True:
            update[name] = fam.model_copy(update={"enabled": False})
    update["noise"] = cfg.noise.model_copy(update={"estimate": False, "self_check": False})
    return cfg.model_copy(update=update)


@dataclass(frozen=True)
class _Chain:
    """One `Betweens` restricted to the factors that touch a recovered frame: its ends'
    positions in the frame list, each end's unknown index (-1: a fixed keyframe), its
    measurements, square-root informations (n, 6, 6) and whether the robust loss applies."""

    sym_a: str
    sym_b: str
    pa: IntArray
    pb: IntArray
    va: IntArray
    vb: IntArray
    Tinv: Array
    L: Array
    robust: bool


def _chains(bws: list[Betweens], frames: IntArray, var: IntArray) -> list[_Chain]:
    """`bws` restricted to the factors with at least one end among the unknowns (`var`: the
    unknown index of each of `frames`, -1 for a keyframe)."""
    out = []
    for bw in bws:
        pa, pb = np.searchsorted(frames, bw.a), np.searchsorted(frames, bw.b)
        keep = (var[pa] >= 0) | (var[pb] >= 0)
        if not keep.any():
            continue
        if bw.cov is not None:
            C = np.linalg.cholesky(bw.cov[keep])  # cov = C C^T: L = C^-1, L^T L = cov^-1
            L = np.linalg.inv(C)
        else:
            assert bw.sigmas is not None
            L = np.einsum("ni,ij->nij", 1.0 / bw.sigmas[keep], np.eye(6))
        out.append(
            _Chain(
                bw.sym_a,
                bw.sym_b,
                pa[keep],
                pb[keep],
                var[pa[keep]],
                var[pb[keep]],
                geo.invert_pose(bw.T[keep]),
                L,
                bw.cov is not None,
            )
        )
    return out


def _loss(x: Array, robust: bool, cfg: RobustConfig) -> tuple[Array, Array]:
    """(cost, weight) of whitened error norms `x` under the configured loss (GTSAM's Huber
    and Cauchy; least squares without `robust` or with loss none / gnc)."""
    k = cfg.k
    if robust and cfg.loss == "huber":
        small = x <= k
        return np.where(small, 0.5 * x**2, k * x - 0.5 * k**2), np.where(
            small, 1.0, k / np.maximum(x, 1e-300)
        )
    if robust and cfg.loss == "cauchy":
        return 0.5 * k**2 * np.log1p((x / k) ** 2), 1.0 / (1.0 + (x / k) ** 2)
    return 0.5 * x**2, np.ones_like(x)


def _linearise(
    chains: list[_Chain], P: dict[str, Array], cfg: RobustConfig
) -> tuple[float, list[tuple[_Chain, Array, Array, Array]]]:
    """(total cost, per chain (its chain, whitened residual rw (n, 6), whitened Jacobians
    by its first and second end (n, 6, 6))) at the poses P ("R", "X": (F, 4, 4))."""
    total, out = 0.0, []
    for c in chains:
        A, B = P[c.sym_a][c.pa], P[c.sym_b][c.pb]
        e = geo.log_se3(c.Tinv @ geo.invert_pose(A) @ B)
        Jinv = np.eye(6) + 0.5 * geo.ad_se3(e)
        JB = Jinv
        JA = -Jinv @ geo.adjoint_se3(geo.invert_pose(B) @ A)
        r = np.einsum("nij,nj->ni", c.L, e)
        cost, w = _loss(np.linalg.norm(r, axis=1), c.robust, cfg)
        total += float(cost.sum())
        sw = np.sqrt(w)[:, None]
        out.append((c, sw * r, sw[:, :, None] * (c.L @ JA), sw[:, :, None] * (c.L @ JB)))
    return total, out


@dataclass(frozen=True)
class _Blocks:
    """The normal equations of every gap at once, block tridiagonal in the frames' 12-blocks:
    `diag` (N, 12, 12) each unknown's block, `low` (N, 12, 12) the block between unknown v (rows)
    and v - 1 (columns; zero at a gap's first slot), `grad` (N, 12) J^T r."""

    diag: Array
    low: Array
    grad: Array


def _add(view: Array, rows: IntArray, values: Array) -> None:
    """view[rows] += values, rows may repeat (`view` a slice of the array to add into; rows
    strictly ascending, as every family gives them, take the fast path)."""
    if rows.size < 2 or bool((np.diff(rows) > 0).all()):
        view[rows] += values
    else:
        np.add.at(view, rows, values)


def _normal_equations(lin: list[tuple[_Chain, Array, Array, Array]], n: int) -> _Blocks:
    """J^T J and J^T r of every factor in `_Blocks` form. A factor's ends are one frame (a
    registration: R and X of one 12-block) or consecutive frames of one gap, or one end is a
    fixed keyframe."""
    diag, low, grad = np.zeros((n, 12, 12)), np.zeros((n, 12, 12)), np.zeros((n, 12))
    for c, r, JA, JB in lin:
        oa, ob = PART[c.sym_a], PART[c.sym_b]
        for v, o, J in ((c.va, oa, JA), (c.vb, ob, JB)):
            m = v >= 0
            if m.any():
                Jt = np.swapaxes(J[m], 1, 2)
                _add(diag[:, o : o + 6, o : o + 6], v[m], Jt @ J[m])
                _add(grad[:, o : o + 6], v[m], (Jt @ r[m][:, :, None])[..., 0])
        both = (c.va >= 0) & (c.vb >= 0)
        if not both.any():
            continue
        va, vb = c.va[both], c.vb[both]
        ab = np.swapaxes(JA[both], 1, 2) @ JB[both]  # rows a, columns b
        ba = np.swapaxes(ab, 1, 2)
        same, up, down = va == vb, vb == va + 1, va == vb + 1
        if not (same | up | down).all():
            raise ValueError("recover: a factor joins frames that are not consecutive")
        _add(diag[:, oa : oa + 6, ob : ob + 6], va[same], ab[same])
        _add(diag[:, ob : ob + 6, oa : oa + 6], va[same], ba[same])
        _add(low[:, ob : ob + 6, oa : oa + 6], vb[up], ba[up])  # rows b (later), columns a
        _add(low[:, oa : oa + 6, ob : ob + 6], va[down], ab[down])  # rows a (later), columns b
    return _Blocks(diag, low, grad)


def _sweeps(
    bl: _Blocks, first: IntArray, length: IntArray, covariance: bool = False
) -> tuple[Array, Array | None]:
    """(the solution x (N, 12) of H x = -grad, with `covariance` the diagonal blocks (N, 12, 12)
    of H^-1) of the block-tridiagonal systems of every gap (gap g: unknowns first[g] ..
    first[g] + length[g] - 1), by forward and backward Schur complements, all gaps at once per
    slot: S_s = D_s - C_s S_(s-1)^-1 C_s^T forward, T_s = D_s - C_(s+1)^T T_(s+1)^-1 C_(s+1)
    backward, and (H^-1)_ss = (S_s + T_s - D_s)^-1 (C_s = `low` of slot s)."""
    N = bl.diag.shape[0]
    Sinv, y, x = np.zeros((N, 12, 12)), np.zeros((N, 12)), np.zeros((N, 12))
    m = int(length.max())
    slots = [first[length > s] + s for s in range(m)]
    S = bl.diag.copy() if covariance else None
    for s, v in enumerate(slots):  # forward
        Sv, yv = bl.diag[v].copy(), -bl.grad[v]
        if s:
            C = bl.low[v]
            CS = C @ Sinv[v - 1]  # C_s S_(s-1)^-1
            Sv -= CS @ np.swapaxes(C, 1, 2)
            yv -= (CS @ y[v - 1][:, :, None])[..., 0]
        if S is not None:
            S[v] = Sv
        Sinv[v], y[v] = np.linalg.inv(Sv), yv
    Tinv = np.zeros((N, 12, 12)) if covariance else None
    T = bl.diag.copy() if covariance else None
    for s in range(m - 1, -1, -1):  # backward
        v = slots[s]
        rhs = y[v].copy()
        nxt = length[length > s] > s + 1  # these gaps have a slot s + 1
        if nxt.any():
            u = v[nxt] + 1
            Ct = np.swapaxes(bl.low[u], 1, 2)  # C_(s+1)^T: rows s, columns s + 1
            rhs[nxt] -= (Ct @ x[u][:, :, None])[..., 0]
            if T is not None and Tinv is not None:
                T[v[nxt]] -= Ct @ Tinv[u] @ bl.low[u]
        x[v] = (Sinv[v] @ rhs[:, :, None])[..., 0]
        if T is not None and Tinv is not None:
            Tinv[v] = np.linalg.inv(T[v])
    if S is None or T is None:
        return x, None
    return x, np.asarray(np.linalg.inv(S + T - bl.diag), float)


def _gauss_newton(
    chains: list[_Chain],
    P: dict[str, Array],
    pos: IntArray,
    first: IntArray,
    length: IntArray,
    cfg: GraphConfig,
) -> tuple[dict[str, Array], int, float, float, Array]:
    """(poses, iterations, initial and final cost, each unknown's conditional covariance (N,
    12, 12) at the optimum) of reweighted Gauss-Newton on the unknowns (frames `pos` of P),
    stopping on `cfg.relative_tolerance` of the cost or `cfg.max_iterations`; a step that
    raises the cost is halved (up to 10 times)."""
    cost, lin = _linearise(chains, P, cfg.robust)
    cost0, its = cost, 0
    while its < cfg.max_iterations:
        step = _sweeps(_normal_equations(lin, pos.size), first, length)[0]
        its += 1
        for _ in range(11):
            Q = _moved(P, pos, step)
            new, lin_new = _linearise(chains, Q, cfg.robust)
            if new <= cost:
                break
            step *= 0.5
        else:
            break  # no decrease along the step: at the optimum to rounding
        decrease = cost - new
        P, cost, lin = Q, new, lin_new
        if decrease <= cfg.relative_tolerance * (cost + decrease):
            break
    cov = _sweeps(_normal_equations(lin, pos.size), first, length, covariance=True)[1]
    assert cov is not None
    return P, its, cost0, cost, cov


def _moved(P: dict[str, Array], pos: IntArray, step: Array) -> dict[str, Array]:
    """P with the unknowns' poses (frames `pos`) moved by their steps (n, 12), right."""
    Q = {k: v.copy() for k, v in P.items()}
    for sym, o in PART.items():
        Q[sym][pos] = P[sym][pos] @ geo.exp_se3(step[:, o : o + 6])
    return Q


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
    from gtsam.symbol_shorthand import R as Rk
    from gtsam.symbol_shorthand import X as Xk

    from .families import in_cycle
    from .solve import context

    t0 = time.perf_counter()
    rcfg = recovery_config(cfg, stride)
    ctx = context(data, rcfg, fps, b.ctx.scales)
    frames, kf = ctx.frames, b.ctx.frames
    missing = np.setdiff1d(frames, kf)
    if missing.size == 0:
        return sol
    pos = np.searchsorted(frames, missing)
    var = np.full(frames.size, -1, np.int64)
    var[pos] = np.arange(missing.size)
    start = np.r_[True, np.diff(pos) > 1]  # a new gap after a keyframe
    first = np.flatnonzero(start)
    length = np.diff(np.r_[first, missing.size])

    # keyframes at their solved poses; the others interpolated along the geodesic between the
    # keyframes either side, by frame index (frames[0] and frames[-1], cycle ends, are keyframes)
    P: dict[str, Array] = {}
    kpos = np.searchsorted(frames, kf)
    nxt = np.searchsorted(kf, missing)
    before, after = kf[nxt - 1], kf[nxt]
    t = ((missing - before) / (after - before))[:, None]
    for sym, key in (("X", Xk), ("R", Rk)):
        arr = np.zeros((frames.size, 4, 4))
        arr[kpos] = np.stack([o.result.atPose3(key(int(i))).matrix() for i in kf])
        A, C = arr[np.searchsorted(frames, before)], arr[np.searchsorted(frames, after)]
        arr[pos] = A @ geo.exp_se3(t * geo.log_se3(geo.invert_pose(A) @ C))
        P[sym] = arr
    from threadpoolctl import threadpool_limits

    # thousands of small dense systems: one BLAS thread (measured: with a thread per core on a
    # loaded 2-core machine one batched solve of 186 108x108 systems took 12 s, 0.02 s on one)
    with threadpool_limits(1):
        chains = _chains(chain_betweens(ctx, rcfg), frames, var)
        P, its, cost0, cost1, cov12 = _gauss_newton(chains, P, pos, first, length, rcfg)

    # the recovered cycle sections (hand-off frames are not sections) in Q_1
    q1_w = geo.invert_pose(o.result.atPose3(Rk(b.first)).matrix())
    cycle_frames = np.concatenate([in_cycle(frames, c) for c in data.cycles])
    new = np.setdiff1d(cycle_frames, sol.frames)
    X_new = P["X"][np.searchsorted(frames, new)]
    covs_new = None
    if sol.covariances is not None:
        covs_new = np.full((new.size, 6, 6), np.nan)
        have = np.isfinite(sol.covariances).all(axis=(1, 2))
        if have.any():
            o6 = PART["X"]
            cond = cov12[var[np.searchsorted(frames, new)], o6 : o6 + 6, o6 : o6 + 6]
            kf_sec, kf_cov = sol.frames[have], sol.covariances[have]
            near = _nearest(kf_sec, new)
            X_a = P["X"][np.searchsorted(frames, kf_sec[near])]
            Ad = geo.adjoint_se3(geo.invert_pose(X_new) @ X_a)  # Ad(T_ai^-1), T_ai = X_a^-1 X_i
            covs_new = Ad @ kf_cov[near] @ np.swapaxes(Ad, 1, 2) + cond
    frames_out = np.concatenate([sol.frames, new])
    order = np.argsort(frames_out, kind="stable")
    poses = np.concatenate([sol.poses, q1_w @ X_new])[order]
    covs = None
    if sol.covariances is not None and covs_new is not None:
        covs = np.concatenate([sol.covariances, covs_new])[order]
    seconds = time.perf_counter() - t0
    every = cfg.frame_stride // max(1, stride)
    info = {
        **sol.info,
        "keyframes": {
            "every": int(every),
            "keyframe_sections": int(sol.frames.size),
            "recovered_sections": int(new.size),
            "recovery_factors": int(sum(c.pa.size for c in chains)),
            "recovery_iterations": int(its),
            "recovery_error_initial": cost0,
            "recovery_error_final": cost1,
            "seconds": round(seconds, 3),
        },
    }
    log.info(
        "keyframes: %d sections recovered between %d keyframes (every %d) in %.1f s, "
        "error %.4g -> %.4g in %d iterations",
        new.size,
        sol.frames.size,
        every,
        seconds,
        cost0,
        cost1,
        its,
    )
    return replace(sol, frames=frames_out[order], poses=poses, covariances=covs, info=info)


def _nearest(sorted_frames: IntArray, frames: IntArray) -> IntArray:
    """Index into `sorted_frames` (ascending, non-empty) of the nearest to each of `frames`
    (the earlier on ties)."""
    j = np.searchsorted(sorted_frames, frames)
    lo = np.clip(j - 1, 0, sorted_frames.size - 1)
    hi = np.clip(j, 0, sorted_frames.size - 1)
    take_hi = np.abs(sorted_frames[hi] - frames) < np.abs(frames - sorted_frames[lo])
    return np.where(take_hi, hi, lo)
