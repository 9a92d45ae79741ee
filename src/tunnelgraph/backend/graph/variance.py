"""The noise model estimated from the survey: variance component estimation (VCE) per factor
kind, and the adjustment's self-checks (global model test per kind, largest normalised
residuals, calibration pulls).

Every factor kind k (registration, each UAV's odometry, hover, hand-off, marker corners, ...)
has a variance factor s_k^2 that multiplies its configured covariances. Förstner's iterative
estimator (as geodetic adjustment software uses it, e.g. Koch, *Parameter Estimation and
Hypothesis Testing in Linear Models*, §3.6): after a solve,

    s_k^2 <- s_k^2 * Omega_k / r_k,    r_k = n_k - tr(H_kk),    H = A (A^T A)^-1 A^T,

with A the whitened (and robust-reweighted) Jacobian at the solution, Omega_k the kind's sum
of squared whitened residuals, n_k its residual dimensions and r_k its redundancy (the part of
its n_k residuals not absorbed by the estimate). At convergence Omega_k / r_k = 1 for every
kind: the configured sigmas are only starting values. tr(H_kk) of every kind at once comes
from Hutchinson's estimator, E[z^T P_k H z] = tr(H_kk) for Rademacher z, with one sparse
factorisation of A^T A (GTSAM's elimination, `NormalSolver`) and `probes` solves.

Kinds whose redundancy is too small to estimate (`min_redundancy`) keep their sigmas; the
printed marker size (a known print tolerance), the gauge and the calibration priors are never
estimated.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import heap

log = logging.getLogger(__name__)
Array = NDArray[np.float64]

# kinds whose factors follow each other in time (one per solved frame or step): their
# residuals' lag-1 autocorrelation measures how much of their error is slow (drift, bias)
TIME_SERIES_KINDS = frozenset(
    {"registration", "odometry_measurement", "odometry_registration", "hover", "gravity"}
)
FIXED_KINDS = frozenset(
    {"gauge", "calibration_prior", "odometry_scale_prior", "landmark_sizes"}
)  # never estimated: a gauge, priors, and the printed marker size (a known print tolerance)


@dataclass(frozen=True)
class KindStats:
    """Residual statistics of one factor kind at a solution.

    factors: count; rows: residual dimensions n_k; omega: sum of squared whitened (robust
    reweighted) residuals; redundancy: r_k = n_k - tr(H_kk) (Hutchinson estimate);
    max_w: the largest normalised residual |e_i| / (sigma sqrt(r_i)) over the kind's scalar
    residuals, with r_i approximated by the kind's mean redundancy fraction (data snooping);
    worst_factor: the factor index of that residual."""

    kind: str
    factors: int
    rows: int
    omega: float
    redundancy: float
    max_w: float
    worst_factor: int
    rho: float = 0.0  # lag-1 autocorrelation of consecutive factors' residuals (time series)

    @property
    def variance_factor(self) -> float:
        """Omega_k / r_k: 1 when the kind's sigmas fit its residuals (NaN without redundancy)."""
        return self.omega / self.redundancy if self.redundancy > 0 else float("nan")


LINEARISED_FACTORS = 1 << 14  # factors linearised (or conditionals packed) at a time


@dataclass(frozen=True)
class Columns:
    """The columns of a graph's variables: `keys` ascending, each variable's dimension and
    its first column in key order (`start`, with the total at the end); `dim_of` the
    dimension by key."""

    keys: NDArray[np.uint64]
    dim: NDArray[np.int64]
    start: NDArray[np.int64]
    dim_of: dict[int, int]

    @staticmethod
    def of(values: Any) -> Columns:
        zero = values.zeroVectors()
        keys = sorted(values.keys())
        dim = [len(zero.at(k)) for k in keys]
        return Columns(
            np.array(keys, np.uint64),
            np.array(dim, np.int64),
            np.r_[0, np.cumsum(dim, dtype=np.int64)],
            dict(zip(keys, dim, strict=True)),
        )

    def width(self, keys: Iterable[int]) -> int:
        """The number of columns of the variables `keys` together (a dense block's width)."""
        return sum(self.dim_of[k] for k in keys)

    @property
    def n(self) -> int:
        return int(self.start[-1])


def _packed_rows(
    runs: Iterator[tuple[Any, int]],
    cols: Columns,
    first: NDArray[np.int64],
    n_rows: int,
    bound: int,
) -> tuple[Any, Array]:
    """(M, b): the rows of linear factor graphs `runs` ((gtsam.GaussianFactorGraph, its
    number of rows), in row order) stacked as one CSR matrix whose column of variable
    `cols.keys[i]` starts at `first[i]`, and their right-hand side. Each run's triplets
    (`sparseJacobian_`, columns in its own sorted keys' order, the last one b) are
    renumbered and written into arrays of `bound` entries (at least M's non-zeros: the
    factors' dense blocks), shrunk in place at the end, so M is never held twice."""
    import scipy.sparse as sp

    b = np.zeros(n_rows)
    data = np.empty(bound)
    indices = np.empty(bound, np.int32)
    indptr = np.zeros(n_rows + 1, np.int64)
    row0, nnz = 0, 0
    for g, rows in runs:
        at = np.searchsorted(cols.keys, np.array(g.keyVector(), np.uint64))
        local = np.r_[0, np.cumsum(cols.dim[at])]  # its columns in its own triplets
        S = g.sparseJacobian_()  # 3 x nnz: row, column (1-based), value
        del g
        i = S[0].astype(np.int64) - 1
        j = S[1].astype(np.int64) - 1
        v = S[2].copy()
        del S
        on_b = j == local[-1]  # the augmented column: b
        b[row0 + i[on_b]] += v[on_b]
        i, j, v = i[~on_b], j[~on_b], v[~on_b]
        block = np.searchsorted(local, j, side="right") - 1
        col = first[at[block]] + (j - local[block])
        run = sp.csr_matrix((v, (i, col)), shape=(rows, cols.n))
        run.sum_duplicates()
        if nnz + run.nnz > bound:
            raise RuntimeError(f"more than the {bound} non-zeros bounded")
        data[nnz : nnz + run.nnz] = run.data
        indices[nnz : nnz + run.nnz] = run.indices
        indptr[row0 + 1 : row0 + rows + 1] = run.indptr[1:] + nnz
        nnz += run.nnz
        row0 += rows
    if row0 != n_rows:
        raise RuntimeError(f"packed {row0} rows, expected {n_rows}")
    data.resize(nnz, refcheck=False)
    indices.resize(nnz, refcheck=False)
    heap.release()  # the linear runs'
    ptr = indptr.astype(np.int32) if nnz < np.iinfo(np.int32).max else indptr
    return sp.csr_matrix((data, indices, ptr), shape=(n_rows, cols.n)), b


def whitened_system(graph: Any, values: Any) -> tuple[Any, Array, NDArray[np.int64]]:
    """(A, b, row_factor): the whitened, robust-reweighted Jacobian (scipy CSR, columns the
    variables in key order) and right-hand side of `graph` linearised at `values` (rows in
    factor order), and the factor index of every row. Linearised `LINEARISED_FACTORS` factors
    at a time (`_packed_rows`), so neither the whole linear graph nor GTSAM's triplet matrix
    of it is ever in memory (at 300 m the triplets alone were 0.7 GB)."""
    import gtsam

    cols = Columns.of(values)
    dims = np.zeros(graph.size(), np.int64)
    bound = 0  # the factors' dense blocks
    for k in range(graph.size()):
        f = graph.at(k)
        dims[k] = f.dim()
        bound += int(dims[k]) * cols.width(f.keys())

    def runs() -> Iterator[tuple[Any, int]]:
        for f0 in range(0, graph.size(), LINEARISED_FACTORS):
            f1 = min(graph.size(), f0 + LINEARISED_FACTORS)
            sub = gtsam.NonlinearFactorGraph()
            for k in range(f0, f1):
                sub.add(graph.at(k))
            yield sub.linearize(values), int(dims[f0:f1].sum())

    A, b = _packed_rows(runs(), cols, cols.start[:-1], int(dims.sum()), bound)
    row_factor = np.repeat(np.arange(graph.size(), dtype=np.int64), dims)
    return A, b, row_factor


def _conditional_runs(bn: Any) -> Iterator[tuple[Any, int]]:
    """A Bayes net's conditionals, `LINEARISED_FACTORS` at a time, as linear factor graphs
    with their numbers of rows."""
    import gtsam

    for c0 in range(0, bn.size(), LINEARISED_FACTORS):
        g, rows = gtsam.GaussianFactorGraph(), 0
        for k in range(c0, min(bn.size(), c0 + LINEARISED_FACTORS)):
            c = bn.at(k)
            g.push_back(c)
            rows += int(c.rows())
        yield g, rows


class NormalSolver:
    """B -> (A^T A)^-1 B for `whitened_system`'s A of `graph` at `values`, from GTSAM's
    sequential elimination of the linearised graph from a COLAMD ordering (the factorisation
    its optimiser makes): the conditionals' rows [R S] are packed as one sparse upper
    triangular R in the Bayes net's order of its frontal variables (R^T R = A^T A; that order
    is not the one passed in, measured), scaled to a unit diagonal (R = D U), and the Bayes
    net is freed; each solve is two sparse triangular solves. One factor of
    12 bytes per non-zero stays in memory, where SciPy's SuperLU held both of L and U and
    failed to factorise the 1 km tiled survey ("Not enough memory")."""

    def __init__(self, graph: Any, values: Any) -> None:
        import gtsam

        cols = Columns.of(values)
        lin = graph.linearize(values)
        bn = lin.eliminateSequential(gtsam.Ordering.ColamdNonlinearFactorGraph(graph))
        del lin  # RuntimeError above when the system is indeterminant
        heap.release()
        # the Bayes net's order (each conditional's parents come after it): its frontals,
        # and the conditionals' dense blocks
        frontal = np.zeros(bn.size(), np.uint64)
        bound = 0
        for k in range(bn.size()):
            keys = bn.at(k).keys()
            frontal[k] = keys[0]
            bound += cols.dim_of[keys[0]] * cols.width(keys)
        pos = np.searchsorted(cols.keys, frontal)
        if pos.size != cols.keys.size or not np.array_equal(np.sort(pos), np.arange(pos.size)):
            raise RuntimeError("the elimination did not give one conditional per variable")
        first = np.empty(cols.keys.size, np.int64)  # each variable's column in that order
        first[pos] = np.r_[0, np.cumsum(cols.dim[pos])][:-1]
        # the key-order column of every column in that order
        self.perm = np.concatenate([np.arange(cols.start[k], cols.start[k + 1]) for k in pos])
        R, _ = _packed_rows(_conditional_runs(bn), cols, first, cols.n, bound)
        del bn
        heap.release()
        row = np.repeat(np.arange(R.shape[0], dtype=np.int32), np.diff(R.indptr))
        if np.any(R.indices < row):
            raise RuntimeError("the packed Cholesky factor is not upper triangular")
        del row
        d = R.diagonal()
        if not np.all(np.isfinite(d)) or np.any(d == 0.0):
            raise RuntimeError("the normal equations are singular")
        R.data /= np.repeat(d, np.diff(R.indptr))  # rows scaled in place: U = D^-1 R
        self.U, self.d2 = R, d * d  # CSR; its transpose is the CSC view of the same arrays

    def solve(self, B: Array) -> Array:
        import scipy.sparse.linalg as spla

        Bp = np.ascontiguousarray(B[self.perm])
        # R^T R x = b with R = D U: U^T w = b, then U x = D^-2 w. SciPy solves on CSC
        # arrays: U^T is U's (CSR) arrays read as CSC, U goes as the transpose of that;
        # overwrite_A lets it set the (unit, unused) diagonal in place instead of copying U
        w = spla.spsolve_triangular(
            self.U.T, Bp, lower=True, unit_diagonal=True, overwrite_A=True, overwrite_b=True
        )
        w /= self.d2.reshape(-1, *([1] * (w.ndim - 1)))
        xp = spla.spsolve_triangular(
            self.U, w, lower=False, unit_diagonal=True, overwrite_A=True, overwrite_b=True
        )
        X = np.empty_like(xp)
        X[self.perm] = xp
        return X


class SharedNormal:
    """One `NormalSolver` of `graph` at `values`, made at the first `get()` and kept for the
    next: the propagated calibration uncertainty and the model test factorise the same
    normal equations of the same solution. `release()` frees it."""

    def __init__(self, graph: Any, values: Any) -> None:
        self.graph, self.values = graph, values
        self._solver: NormalSolver | None = None

    def get(self) -> NormalSolver:
        if self._solver is None:
            self._solver = NormalSolver(self.graph, self.values)
        return self._solver

    def release(self) -> None:
        if self._solver is not None:
            self._solver = None
            heap.release()


PROBE_ROWS = 1 << 16  # rows of the probes drawn at a time
PROBE_COLUMNS = 8  # probes solved at a time


def rademacher_signs(rows: int, probes: int, seed: int) -> NDArray[np.int8]:
    """(rows, probes) random signs as int8, drawn `PROBE_ROWS` rows at a time: the same
    signs, in the same places, as one `choice([-1.0, 1.0], size=(rows, probes))` of the same
    seed (the generator's stream is consumed row-major either way, tested), in 1/8 of the
    memory of that draw's floats."""
    rng = np.random.default_rng(seed)
    signs = np.array([-1, 1], np.int8)
    Z = np.empty((rows, probes), np.int8)
    for r0 in range(0, rows, PROBE_ROWS):
        r1 = min(rows, r0 + PROBE_ROWS)
        Z[r0:r1] = rng.choice(signs, size=(r1 - r0, probes))
    return Z


def hat_diagonal_traces(
    A: Any,
    groups: NDArray[np.int64],
    n_groups: int,
    probes: int,
    solve: Callable[[Array], Array],
    seed: int = 0,
) -> Array:
    """tr(H_gg) for each row group g of H = A (A^T A)^-1 A^T, by Hutchinson's estimator with
    `probes` Rademacher vectors (deterministic for the seed); `solve(B)` = (A^T A)^-1 B (a
    `NormalSolver`'s). The probes are solved `PROBE_COLUMNS` at a time, so the memory beyond
    A and the factor is a few row vectors of A, not `probes` of them (at 300 m, 48 probes as
    floats were 1 GB per copy, and three copies were alive at once)."""
    Z = rademacher_signs(A.shape[0], probes, seed)
    total = np.zeros(n_groups)
    for c0 in range(0, probes, PROBE_COLUMNS):
        Zc = Z[:, c0 : c0 + PROBE_COLUMNS].astype(float)
        X = solve(np.asarray(A.T @ Zc))
        per_row = np.einsum("ij,ij->i", Zc, A @ X)
        total += np.bincount(groups, weights=per_row, minlength=n_groups)
    return np.asarray(total / probes, float)


def kind_statistics(
    graph: Any,
    values: Any,
    kinds: list[str],
    probes: int = 48,
    seed: int = 0,
    shared: SharedNormal | None = None,
) -> dict[str, KindStats]:
    """Residual statistics of every factor kind of `graph` at `values` (the solution);
    `shared`: its normal equations' factorisation, when another stage made or will use it."""
    # first: the elimination's peak without A beside it
    normal = shared.get() if shared is not None else NormalSolver(graph, values)
    A, b, row_factor = whitened_system(graph, values)
    names = sorted(set(kinds))
    index = {k: n for n, k in enumerate(names)}
    kind_of_factor = np.array([index[k] for k in kinds], np.int64)
    groups = kind_of_factor[row_factor]
    traces = hat_diagonal_traces(A, groups, len(names), probes, normal.solve, seed)
    del normal
    heap.release()
    out = {}
    for k, n in index.items():
        rows = groups == n
        nk = int(rows.sum())
        omega = float(b[rows] @ b[rows])
        red = float(nk - traces[n])
        frac = min(max(red / nk, 1e-6), 1.0) if nk else 1.0
        w = np.abs(b[rows]) / np.sqrt(frac * max(omega / max(red, 1e-9), 1e-300))
        worst = int(np.argmax(w)) if nk else 0
        rho = lag1_correlation(b[rows], nk // max(1, int(np.sum(kind_of_factor == n))))
        out[k] = KindStats(
            k,
            int(np.sum(kind_of_factor == n)),
            nk,
            omega,
            red,
            float(w[worst]) if nk else 0.0,
            int(row_factor[np.flatnonzero(rows)[worst]]) if nk else -1,
            rho if k in TIME_SERIES_KINDS else 0.0,
        )
    return out


def lag1_correlation(residuals: Array, dim: int) -> float:
    """Mean lag-1 autocorrelation over the components of a kind's residual vectors (factors
    in time order, `dim` rows each), clipped to [0, 0.99]."""
    if dim < 1 or residuals.size < 4 * dim or residuals.size % dim:
        return 0.0
    E = residuals.reshape(-1, dim)
    E = E - E.mean(axis=0)
    num = np.sum(E[1:] * E[:-1], axis=0)
    den = np.sum(E * E, axis=0)
    ok = den > 0
    if not np.any(ok):
        return 0.0
    return float(np.clip(np.mean(num[ok] / den[ok]), 0.0, 0.99))


def update_scales(
    scales: dict[str, float],
    stats: dict[str, KindStats],
    min_redundancy: float,
    correlated: bool = False,
    bounds: tuple[float, float] = (1e-2, 1e2),
) -> tuple[dict[str, float], float]:
    """New sigma multipliers (s_k <- s_k sqrt(Omega_k / r_k)) for every estimable kind, and
    the largest relative change of a multiplier. With `correlated`, a time-series kind's
    variance is inflated by (1 + rho) / (1 - rho), the variance of a mean of AR(1) errors
    against independent ones: its factors then carry the information of independent
    measurements, not of the frame rate."""
    new = dict(scales)
    change = 0.0
    for k, st in stats.items():
        if k in FIXED_KINDS or st.redundancy < min_redundancy:
            continue
        old = scales.get(k, 1.0)
        vf = max(st.variance_factor, 1e-12)
        if correlated:
            vf *= (1.0 + st.rho) / (1.0 - st.rho)
        s = float(np.clip(old * np.sqrt(vf), *bounds))
        new[k] = s
        change = max(change, abs(s / old - 1.0))
    return new, change


def global_test(stats: dict[str, KindStats], alpha: float = 0.001) -> dict[str, dict[str, Any]]:
    """The global model test per kind: Omega_k / r_k against chi^2(r_k) / r_k at level alpha
    (two-sided); and data snooping: the largest normalised residual against the critical value
    of `alpha` spread over the kind's residuals (Bonferroni; Baarda's 3.29 for one residual),
    above which it is a suspected blunder. What a surveyor reads after an adjustment."""
    from scipy.stats import chi2, norm

    out: dict[str, dict[str, Any]] = {}
    for k, st in stats.items():
        r = st.redundancy
        if r <= 1:
            out[k] = {"factors": st.factors, "redundancy": float(r), "variance_factor": None}
            continue
        lo, hi = float(chi2.ppf(alpha / 2, r) / r), float(chi2.ppf(1 - alpha / 2, r) / r)
        vf = float(st.variance_factor)
        w_crit = float(norm.ppf(1 - alpha / (2 * max(st.rows, 1))))
        out[k] = {
            "factors": st.factors,
            "redundancy": round(float(r), 1),
            "variance_factor": round(vf, 4),
            "interval": [round(lo, 4), round(hi, 4)],
            "passed": bool(lo <= vf <= hi),
            "max_normalised_residual": round(float(st.max_w), 2),
            "critical_normalised_residual": round(w_crit, 2),
            "worst_factor": int(st.worst_factor),
            "suspected_blunder": bool(st.max_w > w_crit),
        }
    return out
