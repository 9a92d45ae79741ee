"""Travel directions of the cross-sections at the cycle joints (paper section II-C, eq. 8),
from the ring algorithms of `rings.py`."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import TunnelgraphError
from ..rings import (
    angles_between,
    angles_to_mean,
    cpd_translation,
    knn_inliers,
    mean_direction,
    section_pairs,
    subsample_indices,
    travel_axis,
)

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]
Mask = NDArray[np.bool_]

log = logging.getLogger(__name__)

_D = 3  # dimension of the point sets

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
        return float(angles_between(self.mean_end, self.mean_begin))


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
