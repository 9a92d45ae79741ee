"""Direction of travel of the cross-sections near cycle joints (paper section II-C, eq. 8).

Each frame the measurement camera P sees a planar laser ring `p_y` (n, 3) in its own frame (m).
The registration stage gives its pose `qTp` in the hovering registration camera frame Q_c of the
cycle. Placed in Q_c, `Y_s = R_s p_y + t_s`, two sections ell apart in a straight tunnel are the
same lining curve shifted along the tunnel axis, so the translation that aligns them (a
translation-only rigid CPD with R fixed from the registration and s = 1, eq. 8) is the
displacement `d` of the cross-section: the direction of travel, in Q_c.

What `d` measures
- Lateral (perpendicular to the tunnel axis): the lining is fixed, so with exact poses the lateral
  part of `d` is zero however the UAV wanders; registration errors (drift of the hovering camera,
  a wrong roll of one section) shift a placed ring sideways and tilt `d`. This is what Table I of
  the paper measures (angle of each `d` to the local mean).
- Axial: a straight lining is invariant along its axis, so the rings carry no axial information
  of their own. The axial part of `d` is the axial distance between the two *placed* ring planes,
  i.e. it repeats the two registered poses (translation, plus pitch/yaw lever arms). It is not an
  independent odometry measurement; only its sign and rough size matter for the unit direction.
  `cpd_translation(..., axis=a)` can hold it fixed; the pipeline does not: measured on synthetic
  rings (tools/bench_cpd.py), holding it at the ring-centroid difference changes t by < 0.03 mm
  and saves no iteration on clean rings, and is worse with outliers (the centroid difference is
  not robust, the CPD's own axial estimate with w > 0 is).

Conventions: points in metres; `d` and the means in the Q frame of their own cycle; angles in rad.
CPD naming as in eq. 8: data `X` (M points, the later section), GMM centroids `Y + t` (N points,
the earlier "reference" section Y_ref), so `t` points in the direction of travel.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.distance import cdist

from .errors import TunnelgraphError

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]
Mask = NDArray[np.bool_]

log = logging.getLogger(__name__)

_D = 3  # dimension of the point sets
_SIGMA2_FLOOR_REL = 1e-12  # sigma2 floor relative to the data's mean squared radius
_MAX_LOG = 700.0  # exp() overflow guard
_MIN_LOG = -60.0  # exponent floor of the E-step weights
_RING_CUT = 1.0  # rad, where `ring_order` starts counting


# ---------------------------------------------------------------------------------------------
# Translation-only CPD (Myronenko & Song 2010, rigid with R = I, s = 1)
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CpdResult:
    """Result of `cpd_translation`.

    t: (3,) translation (m) that moves the centroids Y onto the data X, in their common frame.
    sigma2: final isotropic GMM variance (m^2, per axis).
    iterations: EM iterations run.
    converged: the last update of t was at most `tol` (m).
    """

    t: Array
    sigma2: float
    iterations: int
    converged: bool


def _as_points(a: ArrayLike, name: str) -> Array:
    p = np.asarray(a, dtype=float)
    if p.ndim != 2 or p.shape[1] != _D or p.shape[0] == 0:
        raise TunnelgraphError(f"{name} must be a non-empty (n, 3) array, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise TunnelgraphError(f"{name} contains NaN or inf")
    return p


def _unit(v: ArrayLike, name: str) -> Array:
    a = np.asarray(v, dtype=float).reshape(_D)
    n = float(np.linalg.norm(a))
    if not np.isfinite(n) or n == 0.0:
        raise TunnelgraphError(f"{name} must be a finite non-zero 3-vector")
    return a / n


def cpd_translation(
    X: ArrayLike,
    Y: ArrayLike,
    t0: ArrayLike | None = None,
    w: float = 0.0,
    sigma2: float | None = None,
    max_iter: int = 100,
    tol: float = 1e-8,
    axis: ArrayLike | None = None,
) -> CpdResult:
    """Translation-only rigid CPD: the t maximising the likelihood of data X under a GMM at Y + t.

    X: (M, 3) data points (m). Y: (N, 3) GMM centroids (m), same frame. t0: (3,) initial
    translation (m), default 0. w: uniform outlier weight in [0, 1) (CPD's w). sigma2: initial
    variance (m^2); default the CPD initialisation sum ||x - y - t0||^2 / (3 M N). max_iter: EM
    iteration cap. tol: stop when the update of t is at most tol (m).
    axis: optional (3,) direction; when given, the component of t along it is held at t0's value
    and only the perpendicular part is estimated (the exact constrained M-step).

    E-step: P[m, n] = exp(-|x_n - y_m - t|^2 / 2 sigma2) / (sum_k exp(...) + c), with
    c = (2 pi sigma2)^(3/2) w / (1 - w) N / M (CPD eq. 7). M-step (CPD Fig. 2 with R = I, s = 1):
    t = mu_x - mu_y, sigma2 = sum P |x - y - t|^2 / (3 Np). Computed in log space, so a sigma2
    shrinking to zero (noise-free data) is safe; sigma2 is floored at 1e-12 of the data's mean
    squared radius. Vectorised on (N, M) matrices: memory 8 N M bytes per matrix.
    """
    X = _as_points(X, "X")
    Y = _as_points(Y, "Y")
    if not 0.0 <= w < 1.0:
        raise TunnelgraphError(f"w must be in [0, 1), got {w}")
    if max_iter < 1:
        raise TunnelgraphError(f"max_iter must be >= 1, got {max_iter}")
    t = np.zeros(_D) if t0 is None else np.asarray(t0, dtype=float).reshape(_D).copy()
    if not np.all(np.isfinite(t)):
        raise TunnelgraphError("t0 contains NaN or inf")
    a = None if axis is None else _unit(axis, "axis")
    t_axial = 0.0 if a is None else float(t @ a)

    M, N = X.shape[0], Y.shape[0]
    # centre on the data centroid: smaller magnitudes, less cancellation in the expanded norms
    c0 = X.mean(axis=0)
    Xc = X - c0
    Yc = Y - c0
    xx = np.einsum("ij,ij->i", Xc, Xc)  # (M,)
    floor = _SIGMA2_FLOOR_REL * max(float(xx.mean()), 1e-300)

    if sigma2 is None:
        Yt = Yc + t
        s2 = (N * xx.sum() + M * np.einsum("ij,ij->", Yt, Yt) - 2.0 * Xc.sum(0) @ Yt.sum(0)) / (
            _D * M * N
        )
    else:
        s2 = float(sigma2)
    if not np.isfinite(s2) or s2 <= 0.0:
        if sigma2 is not None:
            raise TunnelgraphError(f"sigma2 must be positive, got {sigma2}")
        s2 = floor  # X == Y + t0 up to rounding: already aligned
    s2 = max(s2, floor)
    log_ratio = np.log(w / (1.0 - w)) + np.log(N / M) if w > 0.0 else -np.inf

    converged = False
    it = 0
    while it < max_iter:
        it += 1
        # E-step (CPD eq. 7), log-sum-exp over the centroids for each data point
        Yt = Yc + t
        E = cdist(Yt, Xc, "sqeuclidean")  # (N, M); becomes the posteriors P in place
        d2min = E.min(axis=0)  # (M,) nearest centroid of each data point
        E -= d2min[None, :]
        E *= -0.5 / s2
        # weights below e^-60 (relative to the nearest centroid's 1) are irrelevant; flooring the
        # exponent keeps exp() and the sums out of the very slow subnormal range
        np.maximum(E, _MIN_LOG, out=E)
        np.exp(E, out=E)
        den = E.sum(axis=0)
        if w > 0.0:
            log_c = 0.5 * _D * np.log(2.0 * np.pi * s2) + log_ratio
            den += np.exp(np.minimum(log_c + d2min * (0.5 / s2), _MAX_LOG))
        E /= den[None, :]
        P = E

        # M-step: closed form for t (R = I, s = 1) and sigma2
        Pt1 = P.sum(axis=0)  # (M,)
        P1 = P.sum(axis=1)  # (N,)
        Np = float(P1.sum())
        if Np <= 1e-12 * M:
            log.warning("cpd_translation: every data point is an outlier (Np = %.3g)", Np)
            break
        PX = P @ Xc  # (N, 3)
        mu_x = Pt1 @ Xc / Np
        mu_y = P1 @ Yc / Np
        t_new = mu_x - mu_y
        if a is not None:
            t_new = t_new - (t_new @ a) * a + t_axial * a
        Yt = Yc + t_new
        s2_new = (
            Pt1 @ xx + P1 @ np.einsum("ij,ij->i", Yt, Yt) - 2.0 * np.einsum("ij,ij->", Yt, PX)
        ) / (_D * Np)
        s2 = max(float(s2_new), floor)

        step = float(np.linalg.norm(t_new - t))
        t = t_new
        if step <= tol:
            converged = True
            break
    return CpdResult(t=t, sigma2=float(s2), iterations=it, converged=converged)


# ---------------------------------------------------------------------------------------------
# Subsampling, pairs, k-NN outlier removal, means
# ---------------------------------------------------------------------------------------------


def ring_order(points: ArrayLike) -> IntArray:
    """Indices (n,) ordering ring points (n, 3) by polar angle about their centroid in the plane.

    The ring plane is the least-squares plane through the points. Its normal's sign and the
    zero-angle direction are tied to the coordinate axes of the points' frame, not to the data:
    the normal's largest component is made positive (in the P frame the laser-plane normal, +z),
    and angles count counter-clockwise about it from the first frame axis (x, else y, else z) at
    more than 45 deg from it, projected into the plane, starting at _RING_CUT = 1 rad. Rings of
    one camera, in its own frame, are therefore all ordered from the same physical side, also for
    mirror-symmetric profiles where data-derived axes would flip at random. Invariant to
    translation and to the input order (stable sort); a roll of the camera moves the start.
    """
    p = _as_points(points, "points")
    if p.shape[0] < 3:
        return np.arange(p.shape[0], dtype=np.int64)
    q = p - p.mean(axis=0)
    n = np.linalg.eigh(q.T @ q)[1][:, 0]  # smallest principal axis
    n = n if n[np.argmax(np.abs(n))] > 0 else -n
    ref = np.eye(_D)[int(np.argmax(np.abs(n) < 0.7))]  # first of x, y, z clearly off the normal
    e1 = ref - (ref @ n) * n
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    # angle in [0, 2 pi) from a cut at _RING_CUT rad: a non-round angle, so that points of exact,
    # symmetric synthetic rings do not sit on the cut where rounding would decide first or last
    ang = np.mod(np.arctan2(q @ e2, q @ e1) - _RING_CUT, 2.0 * np.pi)
    return np.argsort(ang, kind="stable").astype(np.int64)


def subsample_indices(points: ArrayLike, n: int) -> IntArray:
    """Indices of `n` points evenly spaced along a ring (n, 3), in ring order.

    Deterministic (no RNG): the points are sorted by polar angle about the ring centroid in the
    ring plane (`ring_order`) and every (len/n)-th one is taken (centre of each of n equal index
    bins). Even along the ring when the input is evenly sampled. With at most n points, all of
    them are returned (in ring order).
    """
    if n < 1:
        raise TunnelgraphError(f"n must be >= 1, got {n}")
    order = ring_order(points)
    k = order.shape[0]
    if k <= n:
        return order
    pick = ((np.arange(n) + 0.5) * (k / n)).astype(np.int64)
    return order[pick]


def subsample(points: ArrayLike, n: int) -> Array:
    """`n` points (n, 3) evenly spaced along the ring, see `subsample_indices`. Same frame, m."""
    p = _as_points(points, "points")
    return p[subsample_indices(p, n)]


def travel_axis(positions: ArrayLike) -> Array:
    """Unit principal direction (3,) of positions (S, 3), pointing from the first to the last.

    Over a joint window (L = 1 m of travel) the spread along the flight line dwarfs the
    registration noise and hover drift (centimetres), so this is the line of travel."""
    pos = np.asarray(positions, dtype=float)
    if pos.ndim != 2 or pos.shape[0] < 2 or not np.all(np.isfinite(pos)):
        raise TunnelgraphError("travel_axis needs (S >= 2, 3) finite positions")
    u = np.linalg.svd(pos - pos.mean(axis=0), full_matrices=False)[2][0]
    return -u if (pos[-1] - pos[0]) @ u < 0 else u


def section_pairs(
    positions: ArrayLike, ell: float = 0.1, along: ArrayLike | None = None
) -> IntArray:
    """(S', 2) index pairs (s, s'): for each section s, the first later s' at least `ell` away.

    positions: (S, 3) registered camera positions (translations of qTp, m) of one cycle, in frame
    order. ell: pair distance (m, paper: 100 mm). along: optional (3,) direction; when given,
    the distance is the advance along it (travelled distance on the flight line) instead of the
    straight-line distance. Sections with no such later section are skipped. Indices refer to
    rows of `positions`.

    Why `along`: the straight-line distance between two noisy registered positions reaches ell
    early when their lateral error (~1-2 cm per frame here) adds to the advance, which pairs
    sections only a few centimetres apart and inflates the angle of d (measured on the paper
    survey: Table I spread 20.4 -> 14.7 deg, raw registrations).
    """
    pos = np.asarray(positions, dtype=float)
    if pos.ndim != 2 or pos.shape[1] != _D:
        raise TunnelgraphError(f"positions must be (S, 3), got shape {pos.shape}")
    if not np.all(np.isfinite(pos)):
        raise TunnelgraphError("positions contain NaN or inf")
    if not ell > 0.0:
        raise TunnelgraphError(f"ell must be positive, got {ell}")
    S = pos.shape[0]
    if along is not None:
        u = np.asarray(along, dtype=float)
        if u.shape != (_D,) or not np.all(np.isfinite(u)) or np.linalg.norm(u) == 0:
            raise TunnelgraphError(f"along must be a finite non-zero (3,) vector, got {u}")
        a = pos @ (u / np.linalg.norm(u))
        out_a = []
        for s in range(S - 1):
            far = np.nonzero(a[s + 1 :] - a[s] >= ell)[0]
            if far.size:
                out_a.append((s, s + 1 + int(far[0])))
        return np.asarray(out_a, dtype=np.int64).reshape(-1, 2)
    out: list[tuple[int, int]] = []
    chunk = 64
    for s in range(S - 1):
        j0 = s + 1
        while j0 < S:
            j1 = min(S, j0 + chunk)
            far = np.nonzero(np.linalg.norm(pos[j0:j1] - pos[s], axis=1) >= ell)[0]
            if far.size:
                out.append((s, j0 + int(far[0])))
                break
            j0 = j1
    return np.asarray(out, dtype=np.int64).reshape(-1, 2)


def _angles_between(a: Array, b: Array) -> Array:
    """Angles (rad) between rows of a and b (broadcast), accurate near 0 (atan2 of |axb|, a.b)."""
    cr = np.linalg.norm(np.cross(a, b), axis=-1)
    dot = np.einsum("...i,...i->...", a, b)
    return np.arctan2(cr, dot)


def _unit_rows(v: ArrayLike, name: str) -> Array:
    d = np.asarray(v, dtype=float)
    if d.ndim != 2 or d.shape[1] != _D:
        raise TunnelgraphError(f"{name} must be (K, 3), got shape {d.shape}")
    if not np.all(np.isfinite(d)):
        raise TunnelgraphError(f"{name} contain NaN or inf")
    n = np.linalg.norm(d, axis=1)
    if np.any(n == 0.0):
        raise TunnelgraphError(f"{name} contain a zero vector")
    return d / n[:, None]


def knn_inliers(directions: ArrayLike, k: int = 3, max_angle: float = 0.3) -> Mask:
    """k-nearest-neighbour outlier removal of direction vectors (paper II-C, after ref. [17]).

    directions: (K, 3) vectors (normalised here). For each vector, its k nearest neighbours by
    angle among the others (itself excluded; ties by index) are averaged and normalised; it is an
    inlier when its angle to that mean is at most `max_angle` (rad, paper: 0.3). Returns (K,)
    bool. With fewer than k + 1 vectors there are not k neighbours: all are inliers.

    Limitation (inherent to the method): a tight cluster of k + 1 or more similar outliers (e.g.
    a long hover of the measurement UAV while the registration camera drifts) supports itself
    and survives.
    """
    d = _unit_rows(directions, "directions") if np.size(directions) else np.zeros((0, _D))
    K = d.shape[0]
    if k < 1:
        raise TunnelgraphError(f"k must be >= 1, got {k}")
    if K < k + 1:
        return np.ones(K, dtype=bool)
    A = _angles_between(d[:, None, :], d[None, :, :])  # (K, K) rad
    np.fill_diagonal(A, np.inf)
    nn = np.argsort(A, axis=1, kind="stable")[:, :k]  # (K, k)
    m = d[nn].sum(axis=1)  # (K, 3)
    norm = np.linalg.norm(m, axis=1)
    ok = norm > 0.0
    ang = np.full(K, np.pi)
    ang[ok] = _angles_between(d[ok], m[ok] / norm[ok, None])
    return ang <= max_angle


def mean_direction(directions: ArrayLike, inliers: ArrayLike | None = None) -> Array:
    """Normalised mean (3,) of the unit-normalised `directions` (K, 3) selected by `inliers`.

    Raises TunnelgraphError with no selected vector or a vanishing mean.
    """
    d = _unit_rows(directions, "directions")
    sel = np.ones(d.shape[0], dtype=bool) if inliers is None else np.asarray(inliers, dtype=bool)
    if sel.shape != (d.shape[0],):
        raise TunnelgraphError(f"inliers must be ({d.shape[0]},), got {sel.shape}")
    if not sel.any():
        raise TunnelgraphError("mean_direction: no inlier direction")
    m = d[sel].sum(axis=0)
    n = float(np.linalg.norm(m))
    if n <= 1e-12 * sel.sum():
        raise TunnelgraphError("mean_direction: the directions cancel out")
    return m / n


def angles_to_mean(directions: ArrayLike, mean: ArrayLike) -> Array:
    """Angles (K,) in rad between each direction (K, 3) and `mean` (3,); any lengths."""
    d = _unit_rows(directions, "directions") if np.size(directions) else np.zeros((0, _D))
    return _angles_between(d, _unit(mean, "mean")[None, :])


# ---------------------------------------------------------------------------------------------
# Sections of a cycle -> directions
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DirectionSettings:
    """Parameters of the direction estimate (defaults: the paper's section III values).

    ell_m: pair distance ell between registered positions (m).
    window_m: distance L from the joint section defining each joint window (m).
    m_points: data points M per later section. n_points: GMM centroids N per earlier section.
    k, max_angle_rad: k-NN outlier removal (neighbours, inlier angle in rad).
    w: CPD uniform outlier weight. max_iter, tol_m: CPD iteration cap and step tolerance (m).
    The sparse GMM (N = 100 centroids, ~0.27 m apart on a 27 m horseshoe ring) is biased by where
    each ring happens to be sampled: on synthetic rings (exact poses, 720 points, 3 mm noise) the
    angle of d to its mean is 0.59 +- 0.28 deg, above the paper's Table I (tools/bench_cpd.py).
    n_points = 300 gives 0.45 +- 0.27 deg (0.55 vs 1.33 deg with 5 % outliers) at ~3x the cost.
    pair_distance: "along_track" (default) measures ell as the advance along the window's line of
    travel (`travel_axis`), "euclidean" as the straight-line distance of registered positions.
    min_pairs: a window with fewer ell-pairs is returned empty and flagged.
    min_points: valid sections with fewer points are treated as invalid (logged).
    """

    ell_m: float = 0.1
    pair_distance: str = "along_track"  # "along_track" | "euclidean"
    window_m: float = 1.0
    m_points: int = 1000
    n_points: int = 100
    k: int = 3
    max_angle_rad: float = 0.3
    w: float = 0.0
    max_iter: int = 100
    tol_m: float = 1e-8
    min_pairs: int = 4
    min_points: int = 10


@dataclass(frozen=True)
class CycleDirections:
    """Displacements of every ell-pair of (part of) one cycle, in that cycle's Q frame.

    pairs: (K, 2) section indices (s, s') into the cycle's section list, s' later.
    t: (K, 3) CPD displacements (m) of section s' relative to s. d: (K, 3) unit directions.
    baseline: (K, 3) difference of the registered positions t_s' - t_s (m), for comparison.
    sigma2: (K,) final CPD variances (m^2). converged: (K,) CPD convergence flags.
    """

    pairs: IntArray
    t: Array
    d: Array
    baseline: Array
    sigma2: Array
    converged: Mask

    @property
    def n(self) -> int:
        return int(self.pairs.shape[0])


@dataclass(frozen=True)
class JointDirections:
    """Directions of travel on both sides of one cycle joint (c-1 -> c).

    d_end (Ke, 3): unit d of the ell-pairs in the last L of cycle c-1, in Q_{c-1}.
    inlier_end (Ke,): k-NN inliers. mean_end (3,): mean inlier direction, Q_{c-1} (NaN if not ok).
    d_begin, inlier_begin, mean_begin: the same for the first L of cycle c, in Q_c.
    pairs_end, pairs_begin (K, 2): section indices into each cycle's own section list.
    ok_end, ok_begin: False when the window had fewer than `min_pairs` pairs (arrays then empty).
    """

    d_end: Array
    inlier_end: Mask
    mean_end: Array
    d_begin: Array
    inlier_begin: Mask
    mean_begin: Array
    pairs_end: IntArray
    pairs_begin: IntArray
    ok_end: bool
    ok_begin: bool

    @property
    def angle(self) -> float:
        """Angle (rad) between the two means as raw vectors (only meaningful in one frame)."""
        return float(_angles_between(self.mean_end, self.mean_begin))


def _check_cycle(
    p_y: Sequence[ArrayLike], qTp: ArrayLike, valid: ArrayLike | None, min_points: int
) -> tuple[list[Array], Array, Mask]:
    """Validate one cycle's inputs; return the point arrays, poses and the usable-section mask."""
    T = np.asarray(qTp, dtype=float)
    S = len(p_y)
    if T.shape != (S, 4, 4):
        raise TunnelgraphError(f"qTp must be ({S}, 4, 4) for {S} sections, got {T.shape}")
    ok = np.ones(S, dtype=bool) if valid is None else np.asarray(valid, dtype=bool).copy()
    if ok.shape != (S,):
        raise TunnelgraphError(f"valid must be ({S},), got {ok.shape}")
    pts: list[Array] = []
    for s in range(S):
        p = np.asarray(p_y[s], dtype=float)
        if ok[s]:
            if p.ndim != 2 or p.shape[1] != _D:
                raise TunnelgraphError(f"section {s}: p_y must be (n, 3), got shape {p.shape}")
            if not np.all(np.isfinite(p)):
                raise TunnelgraphError(f"section {s}: p_y contains NaN or inf")
            if not np.all(np.isfinite(T[s])):
                raise TunnelgraphError(f"section {s}: qTp contains NaN or inf")
            if p.shape[0] < min_points:
                log.warning("section %d: %d points < %d, skipped", s, p.shape[0], min_points)
                ok[s] = False
        pts.append(p)
    if ok.sum() < 2:
        raise TunnelgraphError(f"fewer than 2 valid sections ({int(ok.sum())} of {S})")
    return pts, T, ok


def window_sections(
    positions: ArrayLike, valid: ArrayLike, window_m: float, at: Literal["begin", "end"]
) -> IntArray:
    """Indices (ascending) of the valid sections within `window_m` of a cycle's joint section.

    positions: (S, 3) registered positions (m); valid: (S,) mask. The joint section is the first
    valid one (at="begin") or the last (at="end"); walking away from it in frame order, sections
    are kept while their straight-line distance to the joint section is at most window_m (m).
    Straight-line rather than path length: frame-to-frame registration jitter while hovering would
    inflate a path length; in a straight tunnel both agree.
    """
    pos = np.asarray(positions, dtype=float)
    idx = np.nonzero(np.asarray(valid, dtype=bool))[0]
    if idx.size == 0:
        return idx.astype(np.int64)
    seq = idx if at == "begin" else idx[::-1]
    dist = np.linalg.norm(pos[seq] - pos[seq[0]], axis=1)
    beyond = np.nonzero(dist > window_m)[0]
    keep = seq[: beyond[0]] if beyond.size else seq
    return np.sort(keep).astype(np.int64)


def cycle_directions(
    p_y: Sequence[ArrayLike],
    qTp: ArrayLike,
    valid: ArrayLike | None = None,
    settings: DirectionSettings | None = None,
    sections: ArrayLike | None = None,
) -> CycleDirections:
    """d for every ell-pair of one cycle (or of a subset of its sections), in Q_c (eq. 8).

    p_y: S point arrays (n_s, 3) in their P frames (m). qTp: (S, 4, 4) poses in Q_c.
    valid: (S,) mask (default all). sections: optional indices restricting the pairs to these
    sections (e.g. a joint window); pairs are formed in frame order among the usable ones.
    Each later section s' gives M data points, each earlier s gives N centroids, both subsampled
    evenly along the ring in the P frame; then placed, Y = R p_y + t, and `cpd_translation` run
    from t0 = 0 (the registration already initialises R and t, as in the paper).
    Raises TunnelgraphError on malformed input, NaNs, or fewer than 2 usable sections.
    """
    cfg = settings or DirectionSettings()
    pts, T, ok = _check_cycle(p_y, qTp, valid, cfg.min_points)
    if sections is not None:
        sub = np.zeros_like(ok)
        sub[np.asarray(sections, dtype=np.int64)] = True
        ok &= sub
    use = np.nonzero(ok)[0]
    pos = T[:, :3, 3]
    if use.size >= 2:
        along = travel_axis(pos[use]) if cfg.pair_distance == "along_track" else None
        local = section_pairs(pos[use], cfg.ell_m, along)
    else:
        local = np.zeros((0, 2), np.int64)
    pairs = use[local] if local.size else np.zeros((0, 2), dtype=np.int64)

    cache: dict[tuple[int, int], Array] = {}

    def placed(s: int, n: int) -> Array:
        key = (s, n)
        if key not in cache:
            p = pts[s][subsample_indices(pts[s], n)]
            cache[key] = p @ T[s, :3, :3].T + T[s, :3, 3]
        return cache[key]

    K = pairs.shape[0]
    t = np.zeros((K, _D))
    s2 = np.zeros(K)
    conv = np.zeros(K, dtype=bool)
    for i, (s, s1) in enumerate(pairs):
        Yref = placed(int(s), cfg.n_points)  # GMM centroids: earlier section
        X = placed(int(s1), cfg.m_points)  # data: later section
        r = cpd_translation(X, Yref, w=cfg.w, max_iter=cfg.max_iter, tol=cfg.tol_m)
        t[i], s2[i], conv[i] = r.t, r.sigma2, r.converged
    if K and not conv.all():
        log.warning("cycle_directions: %d of %d CPD runs did not converge", int((~conv).sum()), K)
    norms = np.linalg.norm(t, axis=1)
    d = np.divide(t, norms[:, None], out=np.full_like(t, np.nan), where=norms[:, None] > 0)
    base = pos[pairs[:, 1]] - pos[pairs[:, 0]] if K else np.zeros((0, _D))
    return CycleDirections(pairs=pairs, t=t, d=d, baseline=base, sigma2=s2, converged=conv)


def _window_mean(
    cd: CycleDirections, cfg: DirectionSettings
) -> tuple[Array, Mask, Array, IntArray, bool]:
    """(d, inliers, mean, pairs, ok) of one joint window; empty and not ok below min_pairs."""
    good = np.all(np.isfinite(cd.d), axis=1)  # a zero displacement has no direction
    if good.sum() < cfg.min_pairs:
        empty = np.zeros((0, _D))
        return empty, np.zeros(0, bool), np.full(_D, np.nan), cd.pairs[:0], False
    d = cd.d[good]
    inl = knn_inliers(d, cfg.k, cfg.max_angle_rad)
    mean = mean_direction(d, inl) if inl.any() else np.full(_D, np.nan)
    return d, inl, mean, cd.pairs[good], bool(inl.any())


def window_inlier_angles(
    cycle: CycleDirections, sections: ArrayLike, k: int = 3, max_angle: float = 0.3
) -> Array:
    """Angles (rad) of the k-NN inlier directions of one window to their mean (Table I).

    cycle: `cycle_directions` of a whole cycle; sections: the window's section indices (e.g.
    `window_sections(..., at="begin")`). Uses the pairs with both sections in the window, which
    are exactly the pairs `cycle_directions(..., sections=...)` would form. Empty when the
    window has no pair.
    """
    sel = np.isin(cycle.pairs, np.asarray(sections, dtype=np.int64)).all(axis=1)
    sel &= np.all(np.isfinite(cycle.d), axis=1)
    d = cycle.d[sel]
    if d.shape[0] == 0:
        return np.zeros(0)
    inl = knn_inliers(d, k, max_angle)
    if not inl.any():
        return np.zeros(0)
    return angles_to_mean(d[inl], mean_direction(d, inl))


def joint_directions(
    p_y_prev: Sequence[ArrayLike],
    qTp_prev: ArrayLike,
    valid_prev: ArrayLike | None,
    p_y_next: Sequence[ArrayLike],
    qTp_next: ArrayLike,
    valid_next: ArrayLike | None,
    settings: DirectionSettings | None = None,
) -> JointDirections:
    """Mean directions of travel at the end of cycle c-1 and the beginning of cycle c (II-C).

    *_prev: the sections of cycle c-1 (point arrays in P frames, qTp (S, 4, 4) in Q_{c-1}, valid
    mask); *_next: the same for cycle c in Q_c. For each side the sections within L
    (`window_m`) of the joint section (last valid of c-1, resp. first valid of c) are taken,
    d is computed for each ell-pair (eq. 8), unit-normalised, k-NN filtered and averaged. Each
    mean stays in its own cycle frame; compare them only after mapping into one frame (eq. 9).
    A window with fewer than `min_pairs` pairs gives empty arrays, NaN mean and ok_* = False.
    """
    cfg = settings or DirectionSettings()
    sides = []
    for p_y, qTp, valid, at in (
        (p_y_prev, qTp_prev, valid_prev, "end"),
        (p_y_next, qTp_next, valid_next, "begin"),
    ):
        pts, T, ok = _check_cycle(p_y, qTp, valid, cfg.min_points)
        win = window_sections(T[:, :3, 3], ok, cfg.window_m, at)  # type: ignore[arg-type]
        cd = cycle_directions(pts, T, ok, cfg, sections=win)
        side = _window_mean(cd, cfg)
        if not side[4]:
            log.warning("joint window (%s): %d pairs, no mean direction", at, cd.n)
        sides.append(side)
    (de, ie, me, pe, oke), (db, ib, mb, pb, okb) = sides
    return JointDirections(
        d_end=de,
        inlier_end=ie,
        mean_end=me,
        d_begin=db,
        inlier_begin=ib,
        mean_begin=mb,
        pairs_end=pe,
        pairs_begin=pb,
        ok_end=oke,
        ok_begin=okb,
    )
