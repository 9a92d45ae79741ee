"""Ring algorithms shared by the front-end and the back-ends: translation-only CPD (eq. 8),
ring ordering and subsampling, section pairs, k-NN inliers, mean directions and angles.

The travel direction of the cross-sections near cycle joints (paper section II-C, eq. 8):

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
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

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

    from scipy.spatial.distance import cdist  # here: importing scipy.spatial costs 0.25 s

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


def angles_between(a: Array, b: Array) -> Array:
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
    A = angles_between(d[:, None, :], d[None, :, :])  # (K, K) rad
    np.fill_diagonal(A, np.inf)
    nn = np.argsort(A, axis=1, kind="stable")[:, :k]  # (K, k)
    m = d[nn].sum(axis=1)  # (K, 3)
    norm = np.linalg.norm(m, axis=1)
    ok = norm > 0.0
    ang = np.full(K, np.pi)
    ang[ok] = angles_between(d[ok], m[ok] / norm[ok, None])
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
    return angles_between(d, _unit(mean, "mean")[None, :])


def angular_std(directions: ArrayLike, mean: ArrayLike | None = None) -> float:
    """Angular standard deviation (rad) of directions (K, 3) about their mean direction.

    Table I's body-text statistic ("the standard deviation of the inlier [directions] ... at the
    first and last 1 meter of every cycle"), for one window's inlier directions:
    ``sqrt(sum(theta_i^2) / (K - 1))`` with theta_i the angle of direction i to `mean` (3,)
    (default: their `mean_direction`). The directions' deviations from the mean live in the 2D
    tangent plane; this is the square root of their total variance, with the degree of freedom
    the mean consumed removed (for a 2D Gaussian spread of per-axis sigma it estimates
    sqrt(2) sigma, while the caption's mean angle estimates sqrt(pi / 2) sigma ~ 1.25 sigma).
    The std of the angles themselves is not used: angles are magnitudes, a ring of directions
    all at one angle from the mean would have zero std of angle however wide it is.
    Returns NaN with fewer than two directions (no spread is defined).
    """
    d = _unit_rows(directions, "directions") if np.size(directions) else np.zeros((0, _D))
    if d.shape[0] < 2:
        return float("nan")
    m = mean_direction(d) if mean is None else _unit(mean, "mean")
    theta = angles_between(d, m[None, :])
    return float(np.sqrt(np.sum(theta**2) / (d.shape[0] - 1)))
