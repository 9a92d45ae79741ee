"""Control points: the survey delivered in the surveyor's coordinate system (CRS).

A solution lives in Q_1 (the registration camera at the first section of cycle 1). Markers
whose corners (or centres) a surveyor measured in the CRS are control points: matched to the
solution's marker-corner estimates (`records.LandmarkEstimate`), they fix a similarity
(7-parameter Helmert) transformation

    x_crs = s R x_q1 + t        (s scale, R rotation CRS <- Q_1, t the CRS position of Q_1's origin)

fitted by weighted least squares: the closed form of Umeyama (1991, eq. 40-42) with one
scalar weight per point (3 / trace of its covariance), then Gauss-Newton with the full 3x3
weights (`refine`; it changes the estimate only when the weights are anisotropic or the
estimate's own covariance is included). With `fixed_scale` the scale is held at 1 (6-parameter
rigid transformation): the survey has metric scale from the printed marker size.

Reported (`HelmertFit`, `control_document`):
- the parameters' covariance (a priori, from the given sigmas; a posteriori = times the
  variance factor), in the order [scale, rx, ry, rz, tx, ty, tz]: the rotations are a small
  rotation *about the CRS axes* applied after R (left perturbation, R <- Exp(dw) R), because
  R itself is arbitrary (Q_1 is a camera frame), so small-angle Bursa-Wolf angles do not
  apply. Units in control.yaml: scale in ppm, rotations in arc-seconds (the EPSG/ISO 19111
  unit of Helmert rotations), translations in mm;
- per control point its residual (CRS axes, mm) and Baarda's normalised residual per axis,
  w_k = (W r)_k / sqrt((W Q_rr W)_kk), with Q_rr = Sigma - J Q_xx J^T the residuals' covariance
  (so a point's own leverage is accounted for), computed with the *a priori* sigmas;
- the a posteriori variance factor Omega / r (r = 3n - 6 or 7) with its chi^2(r)/r interval at
  `alpha` (two-sided);
- a point is flagged when its largest |w| exceeds the critical value of `alpha` = 0.001
  spread over the 3n tested coordinates (Bonferroni): the graph's own data-snooping rule
  (`backend/graph/variance.global_test`; Baarda's 3.29 for a single test). The chance that a
  clean set of control points flags any point is then at most 0.001; a blunder of 10 sigma on
  a point with redundancy number ~0.8 gives |w| ~ 9, beyond the ~4.3 of 20 points.

Control-point file (`read_control_points`): UTF-8 CSV, header `id,corner,x,y,z,sigma_m`; one
row per measured point: the marker id (integer >= 0), the corner (0-3 in ArUco order TL, TR,
BR, BL, or `c` for the marker's centre), its CRS coordinates x, y, z (m) and its 1-sigma
sigma_m (m, isotropic); blank lines and lines starting with `#` are ignored. A centre's
estimate is the mean of the marker's four corners, with the mean of their covariances (the
corners are strongly correlated through the camera pose that placed them).
"""

from __future__ import annotations

import csv
import io
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .. import geometry as geo
from ..errors import TunnelgraphError
from ..records import CycleInfo, LandmarkEstimate, LandmarkRays, Solution

log = logging.getLogger(__name__)
Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

HEADER = ("id", "corner", "x", "y", "z", "sigma_m")
CENTRE = -1  # the corner index of a marker centre
CONTROL_YAML = "control.yaml"
PARAMETERS = ("scale", "rx", "ry", "rz", "tx", "ty", "tz")
ARCSEC = 180.0 / math.pi * 3600.0  # arc-seconds per radian
ALPHA = 0.001  # significance of the global test and of data snooping (the graph's)


# --- the control points ---------------------------------------------------------------------------


@dataclass(frozen=True)
class ControlPoints:
    """Surveyed marker points in the CRS: id (N,), corner (N,) 0-3 or CENTRE (-1), xyz (N, 3)
    in m, sigma_m (N,) 1-sigma in m, line (N,) the file line of each (for messages)."""

    id: IntArray
    corner: IntArray
    xyz: Array
    sigma_m: Array
    line: IntArray
    source: str = "<control points>"

    def __len__(self) -> int:
        return int(self.id.shape[0])

    def label(self, k: int) -> str:
        """'id/corner' of point k (corner 'c' for a centre)."""
        c = "c" if self.corner[k] == CENTRE else str(int(self.corner[k]))
        return f"{int(self.id[k])}/{c}"


def parse_control_points(text: str, source: str = "<control points>") -> ControlPoints:
    """Control points from CSV text (format in the module doc); TunnelgraphError naming
    `source` and the line for a malformed row, a duplicate point or an empty file."""
    rows: list[tuple[int, int, float, float, float, float, int]] = []
    seen: dict[tuple[int, int], int] = {}
    header_seen = False
    lines = text.lstrip("\ufeff").splitlines()
    for n, raw in enumerate(lines, start=1):
        if not raw.strip() or raw.lstrip().startswith("#"):
            continue
        fields = [f.strip() for f in next(csv.reader([raw]))]
        if not header_seen:
            if tuple(f.lower() for f in fields) != HEADER:
                raise TunnelgraphError(
                    f"{source}: line {n}: expected the header {','.join(HEADER)}, got "
                    f"{raw.strip()!r}"
                )
            header_seen = True
            continue
        if len(fields) != len(HEADER):
            raise TunnelgraphError(
                f"{source}: line {n}: expected {len(HEADER)} fields ({','.join(HEADER)}), "
                f"got {len(fields)}"
            )
        try:
            mid = int(fields[0])
        except ValueError:
            raise TunnelgraphError(
                f"{source}: line {n}: id: {fields[0]!r} is not an integer"
            ) from None
        if mid < 0:
            raise TunnelgraphError(f"{source}: line {n}: id: {mid} is negative")
        c = fields[1].lower()
        if c not in ("0", "1", "2", "3", "c"):
            raise TunnelgraphError(
                f"{source}: line {n}: corner: {fields[1]!r}; expected 0-3 or c (centre)"
            )
        corner = CENTRE if c == "c" else int(c)
        try:
            vals = [float(f) for f in fields[2:]]
        except ValueError:
            raise TunnelgraphError(f"{source}: line {n}: x, y, z, sigma_m: not numbers") from None
        if not all(math.isfinite(v) for v in vals):
            raise TunnelgraphError(f"{source}: line {n}: x, y, z, sigma_m must be finite")
        if vals[3] <= 0:
            raise TunnelgraphError(f"{source}: line {n}: sigma_m: {vals[3]} must be positive")
        key = (mid, corner)
        if key in seen:
            raise TunnelgraphError(
                f"{source}: line {n}: marker {mid} corner {c} given twice (first on line "
                f"{seen[key]})"
            )
        seen[key] = n
        rows.append((mid, corner, vals[0], vals[1], vals[2], vals[3], n))
    if not header_seen:
        raise TunnelgraphError(f"{source}: empty: expected the header {','.join(HEADER)}")
    if not rows:
        raise TunnelgraphError(f"{source}: no control point after the header")
    a = np.array([r[2:6] for r in rows], float)
    return ControlPoints(
        np.array([r[0] for r in rows], np.int64),
        np.array([r[1] for r in rows], np.int64),
        a[:, :3],
        a[:, 3],
        np.array([r[6] for r in rows], np.int64),
        source,
    )


def read_control_points(path: str | Path) -> ControlPoints:
    """Read a control-point CSV file (format in the module doc)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise TunnelgraphError(f"{path}: control-point file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise TunnelgraphError(f"{path}: control-point file not readable ({exc})") from None
    return parse_control_points(text, str(path))


# --- marker estimates of the methods without corner variables ------------------------------------


def landmarks_from_views(
    sol: Solution, rays: LandmarkRays, cycles: tuple[CycleInfo, ...]
) -> LandmarkEstimate | None:
    """Marker corners in Q_1 for a solution without corner variables (`none`, `sequential`):
    planar PnP on every view of a marker in the *earliest* cycle that sees it (hand-offs left
    out: the camera moves), mapped by that cycle's frame Q_1 <- Q_c, and the per-coordinate
    median over those views. The earliest cycle, because Q_c's error grows with every joint
    of these methods; the median, because a single view at 5-8 m is poor. Measured on the
    sample survey (`none`, corner error against the truth): 22-28 mm, against 77 mm RMS
    (124 max) from each marker's largest view alone, which is often in a later cycle (single
    views spread 40-60 mm about the median). The hovering camera is taken to be Q_c for the
    whole cycle, as these methods do: the median also averages its hover drift. No
    covariance. None when no marker was seen in a cycle."""
    from ..backend.graph.families import corners_in_camera

    if len(rays.id) == 0 or len(cycles) != len(sol.cycle_poses):
        return None
    ids, corners = [], []
    for mid in np.unique(rays.id):
        for k, c in enumerate(cycles):
            rows = np.flatnonzero(
                (rays.id == mid) & (rays.frame >= c.first_frame) & (rays.frame <= c.last_frame)
            )
            rows = rows[np.all(np.isfinite(rays.corners[rows]), axis=(1, 2))]
            cams = [corners_in_camera(rays.corners[r], rays.size_m) for r in rows]
            views = [geo.transform_points(sol.cycle_poses[k], p) for p in cams if p is not None]
            if views:
                ids.append(int(mid))
                corners.append(np.median(np.stack(views), axis=0))
                break
    if not ids:
        return None
    return LandmarkEstimate(np.array(ids, np.int64), np.stack(corners), None, "cycle_views")


# --- the Helmert transformation -------------------------------------------------------------------


@dataclass(frozen=True)
class Helmert:
    """A similarity CRS <- Q_1: x_crs = scale * rotation @ x_q1 + translation (m).

    covariance: (7, 7) of [scale, rx, ry, rz (rad, small rotation about the CRS axes after
    `rotation`), tx, ty, tz (m)], a priori (from the given sigmas); the scale row and column
    are zero when the scale was held (`fixed_scale`)."""

    scale: float
    rotation: Array
    translation: Array
    covariance: Array
    fixed_scale: bool = False

    @property
    def matrix(self) -> Array:
        """The 4x4 similarity [s R | t]."""
        out = np.eye(4)
        out[:3, :3] = self.scale * self.rotation
        out[:3, 3] = self.translation
        return out

    @property
    def sigmas(self) -> Array:
        """(7,) a priori 1-sigma of [scale, rx, ry, rz (rad), tx, ty, tz (m)]."""
        return np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))

    def apply(self, q_points: Array) -> Array:
        """Points (..., 3) in Q_1 -> CRS (m)."""
        p = np.asarray(q_points, float)
        return self.scale * p @ self.rotation.T + self.translation

    def apply_poses(self, q1Tp: Array) -> Array:
        """Poses (K, 4, 4) Q_1 <- P -> CRS <- P: rotations turned by R, positions mapped by
        the similarity (the scale changes positions only: a pose stays rigid)."""
        out = np.array(q1Tp, float, copy=True)
        out[:, :3, :3] = self.rotation @ out[:, :3, :3]
        out[:, :3, 3] = self.apply(out[:, :3, 3])
        return out


@dataclass(frozen=True)
class HelmertFit:
    """A weighted Helmert fit of points (N, 3) in Q_1 onto points (N, 3) in the CRS.

    residuals: (N, 3) target - fitted (CRS axes, m). normalised: (N, 3) Baarda's w per axis
    (NaN for a coordinate with no redundancy). w_max: (N,) the largest |w| of each point.
    flagged: (N,) w_max > critical. variance_factor: Omega / redundancy (a posteriori sigma0^2;
    1 when the sigmas are right), interval: its chi^2(r)/r interval at `alpha`.
    """

    transform: Helmert
    residuals: Array
    normalised: Array
    w_max: Array
    flagged: NDArray[np.bool_]
    critical: float
    variance_factor: float
    redundancy: int
    interval: tuple[float, float]
    alpha: float
    iterations: int
    refined: bool

    @property
    def passed(self) -> bool:
        """The global test: the variance factor within its interval."""
        return self.interval[0] <= self.variance_factor <= self.interval[1]

    @property
    def covariance_a_posteriori(self) -> Array:
        """The parameters' covariance scaled by the variance factor."""
        return self.transform.covariance * self.variance_factor


def _check_geometry(target: Array, sigma: float) -> None:
    """Refuse fewer than 3 points, or points on a line: the rotation about that line is then
    undetermined. 'On a line' = their RMS distance from the best-fit line is not larger than
    the points' typical sigma (the rotation about the line would then be known to no better
    than ~1 rad / sqrt(n))."""
    n = target.shape[0]
    if n < 3:
        raise TunnelgraphError(
            f"control points: {n} usable point(s); a Helmert transformation needs at least 3 "
            "that are not on one line"
        )
    sv = np.linalg.svd(target - target.mean(axis=0), compute_uv=False)
    off_line = float(np.sqrt((sv[1] ** 2 + sv[2] ** 2) / n))
    if off_line <= sigma:
        raise TunnelgraphError(
            f"control points: the {n} usable points lie on one line (RMS distance from it "
            f"{off_line * 1e3:.3g} mm, not more than their sigma {sigma * 1e3:.3g} mm): the "
            "rotation about that line is undetermined; survey points off that line"
        )


def umeyama(
    source: Array, target: Array, w: Array, fixed_scale: bool
) -> tuple[float, Array, Array]:
    """(s, R, t) minimising sum_i w_i |target_i - s R source_i - t|^2 in closed form
    (Umeyama 1991, eq. 40-42, with scalar weights w (N,)); s = 1 with `fixed_scale`."""
    W = w.sum()
    mx = (w @ source) / W
    my = (w @ target) / W
    X, Y = source - mx, target - my
    C = (Y * w[:, None]).T @ X / W  # eq. 38: the weighted cross-covariance
    U, D, Vt = np.linalg.svd(C)
    S = np.diag([1.0, 1.0, -1.0 if np.linalg.det(U) * np.linalg.det(Vt) < 0 else 1.0])
    R = U @ S @ Vt  # eq. 40
    var_x = float(w @ np.einsum("ij,ij->i", X, X)) / W
    s = 1.0 if fixed_scale else float(np.trace(np.diag(D) @ S)) / var_x  # eq. 42
    return s, R, my - s * R @ mx  # eq. 41


def _jacobian(source: Array, s: float, R: Array, fixed_scale: bool) -> Array:
    """(N, 3, 7 or 6) d(s R x + t) / d[s, dw, t] with R <- Exp(dw) R (left, CRS axes)."""
    Rx = source @ R.T
    J = np.zeros((source.shape[0], 3, 7))
    J[:, :, 0] = Rx
    J[:, :, 1:4] = -s * np.stack([geo.skew(v) for v in Rx])
    J[:, :, 4:7] = np.eye(3)
    return J[:, :, 1:] if fixed_scale else J


def _weights(target_cov: Array, source_cov: Array | None, s: float, R: Array) -> Array:
    """(N, 3, 3) covariance of each residual: target + s^2 R source R^T."""
    cov = np.array(target_cov, float, copy=True)
    if source_cov is not None:
        cov += s * s * np.einsum("ij,njk,lk->nil", R, source_cov, R)
    return cov


def fit_helmert(
    source: Array,
    target: Array,
    target_cov: Array,
    source_cov: Array | None = None,
    *,
    fixed_scale: bool = False,
    refine: bool = True,
    alpha: float = ALPHA,
    max_iterations: int = 20,
) -> HelmertFit:
    """Fit x_crs = s R x_q1 + t to points `source` (N, 3) in Q_1 and `target` (N, 3) in the
    CRS (m); `target_cov` (N, 3, 3) the control points' covariance (m^2), `source_cov` (N, 3,
    3) optionally the estimate's (Q_1 axes; propagated as s^2 R C R^T). Closed form, then
    Gauss-Newton with the full weights (`refine`); covariance, residuals, normalised residuals
    and the variance factor at the result (module doc). TunnelgraphError for fewer than 3 or
    collinear points, or for non-positive-definite covariances."""
    from scipy.stats import chi2, norm

    src = np.asarray(source, float).reshape(-1, 3)
    tgt = np.asarray(target, float).reshape(-1, 3)
    tcov = np.asarray(target_cov, float).reshape(-1, 3, 3)
    scov = None if source_cov is None else np.asarray(source_cov, float).reshape(-1, 3, 3)
    n = src.shape[0]
    if tgt.shape[0] != n or tcov.shape[0] != n or (scov is not None and scov.shape[0] != n):
        raise TunnelgraphError("fit_helmert: source, target and covariances differ in length")
    if not (np.all(np.isfinite(src)) and np.all(np.isfinite(tgt)) and np.all(np.isfinite(tcov))):
        raise TunnelgraphError("fit_helmert: points and covariances must be finite")
    if scov is not None and not np.all(np.isfinite(scov)):
        raise TunnelgraphError("fit_helmert: the estimate's covariances must be finite")
    typical = float(np.sqrt(np.median(np.trace(tcov, axis1=1, axis2=2)) / 3)) if n else 0.0
    _check_geometry(tgt, typical)
    u = 6 if fixed_scale else 7
    # 1. closed form with one scalar weight per point (3 / trace of its covariance)
    cov = _weights(tcov, scov, 1.0, np.eye(3))
    s, R, t = umeyama(src, tgt, 3.0 / np.trace(cov, axis1=1, axis2=2), fixed_scale)
    # 2. Gauss-Newton on the whitened residuals L^T r (W = L L^T), the full 3x3 weights
    iterations = 0
    while refine and iterations < max_iterations:
        iterations += 1
        A, b = _whitened(src, tgt, _weights(tcov, scov, s, R), s, R, t, fixed_scale)
        step = np.linalg.lstsq(A, b, rcond=None)[0]
        ds, dw, dt = (0.0, step[:3], step[3:]) if fixed_scale else (step[0], step[1:4], step[4:])
        s, R, t = s + ds, geo.exp_so3(dw) @ R, t + dt
        # converged when the step moves the fit by less than 1e-6 of the points' sigmas
        # (the round-off of CRS coordinates of ~1e6 m is ~1e-9 m)
        if float(np.sum((A @ step) ** 2)) < 1e-12:
            break
    # 3. the covariance and the residuals' statistics at the result
    cov = _weights(tcov, scov, s, R)
    try:
        Wm = np.linalg.inv(cov)
        np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        raise TunnelgraphError(
            "fit_helmert: a point's covariance is not positive definite"
        ) from None
    J = _jacobian(src, s, R, fixed_scale)
    try:
        Qxx = np.linalg.inv(np.einsum("nki,nkl,nlj->ij", J, Wm, J))
    except np.linalg.LinAlgError:
        raise TunnelgraphError(
            "fit_helmert: the estimated points are degenerate (on one line or coincident)"
        ) from None
    r = tgt - (s * src @ R.T + t)
    Qrr = cov - np.einsum("nki,ij,nlj->nkl", J, Qxx, J)  # diagonal blocks of Q_rr
    Wr = np.einsum("nkl,nl->nk", Wm, r)
    WQW = np.einsum("nij,njk,nkl->nil", Wm, Qrr, Wm)
    d = np.diagonal(WQW, axis1=1, axis2=2)
    red = np.einsum("nii->ni", np.einsum("nij,njk->nik", Qrr, Wm))  # redundancy numbers
    with np.errstate(invalid="ignore", divide="ignore"):
        w = np.where(red > 1e-6, Wr / np.sqrt(np.clip(d, 1e-300, None)), np.nan)
    w_max = np.where(
        np.all(np.isnan(w), axis=1), np.nan, np.nanmax(np.abs(np.nan_to_num(w)), axis=1)
    )
    dof = 3 * n - u
    omega = float(np.einsum("nk,nk->", r, Wr))
    vf = omega / dof
    crit = float(norm.ppf(1 - alpha / (2 * 3 * n)))
    lo, hi = float(chi2.ppf(alpha / 2, dof) / dof), float(chi2.ppf(1 - alpha / 2, dof) / dof)
    full = np.zeros((7, 7))
    sl = slice(1, 7) if fixed_scale else slice(0, 7)
    full[sl, sl] = Qxx
    H = Helmert(float(s), R, t, full, fixed_scale)
    return HelmertFit(
        H,
        r,
        w,
        w_max,
        np.nan_to_num(w_max) > crit,
        crit,
        vf,
        dof,
        (lo, hi),
        alpha,
        iterations,
        refine,
    )


def _whitened(
    src: Array, tgt: Array, cov: Array, s: float, R: Array, t: Array, fixed_scale: bool
) -> tuple[Array, Array]:
    """(A, b): the Jacobian and the residuals whitened by each point's covariance, stacked."""
    L = np.linalg.cholesky(np.linalg.inv(cov))  # W = L L^T
    J = _jacobian(src, s, R, fixed_scale)
    r = tgt - (s * src @ R.T + t)
    A = np.einsum("nki,nkj->nij", L, J).reshape(-1, J.shape[2])
    b = np.einsum("nki,nk->ni", L, r).reshape(-1)
    return A, b


# --- control points against a solution -----------------------------------------------------------


@dataclass(frozen=True)
class ControlFit:
    """A Helmert fit of a solution's markers onto control points: `fit` over the matched
    points, whose file rows are `rows` (indices into `points`); `unmatched`: the labels of the
    control points the solution has no estimate for."""

    fit: HelmertFit
    points: ControlPoints
    rows: IntArray
    unmatched: tuple[str, ...]
    estimate_source: str
    estimate_covariance: bool  # the estimate's marginals were part of the weights
    method: str = ""
    notes: tuple[str, ...] = field(default_factory=tuple)


def match_control_points(
    points: ControlPoints, est: LandmarkEstimate
) -> tuple[IntArray, Array, Array | None]:
    """(rows of `points` with an estimate, their estimates (N, 3) in Q_1, covariances (N, 3,
    3) or None): a corner's estimate is its solved corner, a centre's the mean of the four
    (covariance: the mean of theirs, module doc)."""
    where = {int(m): k for k, m in enumerate(est.ids)}
    rows, pts, covs = [], [], []
    for k in range(len(points)):
        m = where.get(int(points.id[k]))
        if m is None:
            continue
        c = int(points.corner[k])
        p = est.corners[m].mean(axis=0) if c == CENTRE else est.corners[m, c]
        if not np.all(np.isfinite(p)):
            continue
        rows.append(k)
        pts.append(p)
        if est.covariances is not None:
            cc = est.covariances[m]
            covs.append(cc.mean(axis=0) if c == CENTRE else cc[c])
    cov = np.stack(covs) if covs and est.covariances is not None else None
    return np.array(rows, np.int64), np.array(pts, float).reshape(-1, 3), cov


def fit_control_points(
    points: ControlPoints,
    est: LandmarkEstimate,
    *,
    fixed_scale: bool = False,
    refine: bool = True,
    estimate_covariance: bool = False,
    alpha: float = ALPHA,
    method: str = "",
) -> ControlFit:
    """Fit the Helmert transformation Q_1 -> CRS of a solution's marker estimates onto the
    control points. `estimate_covariance`: add the estimate's marginals to the weights (when
    it has them; the graph's marginals are optimistic, README 'The joint graph', so off by
    default). TunnelgraphError when fewer than 3 non-collinear control points match."""
    rows, src, scov = match_control_points(points, est)
    unmatched = tuple(points.label(k) for k in range(len(points)) if k not in set(rows.tolist()))
    if unmatched:
        log.warning(
            "control points: %d of %d have no marker estimate in the solution (%s): left out",
            len(unmatched),
            len(points),
            ", ".join(unmatched),
        )
    if rows.size < 3:
        raise TunnelgraphError(
            f"{points.source}: {rows.size} of {len(points)} control points match a marker the "
            f"solution estimated (markers {', '.join(str(int(i)) for i in est.ids) or 'none'}); "
            "a Helmert transformation needs at least 3 that are not on one line"
        )
    tcov = points.sigma_m[rows, None, None] ** 2 * np.eye(3)
    use_cov = estimate_covariance and scov is not None
    try:
        fit = fit_helmert(
            src,
            points.xyz[rows],
            tcov,
            scov if use_cov else None,
            fixed_scale=fixed_scale,
            refine=refine,
            alpha=alpha,
        )
    except TunnelgraphError as exc:
        raise TunnelgraphError(f"{points.source}: {exc}") from None
    for j in np.flatnonzero(fit.flagged):
        log.warning(
            "control point %s (line %d): normalised residual %.1f > %.1f: a suspected blunder",
            points.label(int(rows[j])),
            int(points.line[rows[j]]),
            fit.w_max[j],
            fit.critical,
        )
    if not fit.passed:
        log.warning(
            "control points: variance factor %.2f outside %.2f-%.2f: the sigmas of the control "
            "points (and of the estimate) do not explain the residuals",
            fit.variance_factor,
            *fit.interval,
        )
    return ControlFit(fit, points, rows, unmatched, est.source, use_cov, method)


# --- control.yaml ---------------------------------------------------------------------------------


def _r(x: float | np.floating[Any], nd: int) -> float | None:
    return round(float(x), nd) if math.isfinite(float(x)) else None


def _sigma_block(sig: Array, fixed_scale: bool) -> dict[str, Any]:
    """[scale, rx, ry, rz, tx, ty, tz] 1-sigma (SI) in report units."""
    return {
        "scale_ppm": None if fixed_scale else _r(sig[0] * 1e6, 4),
        "rotation_arcsec": [_r(v * ARCSEC, 4) for v in sig[1:4]],
        "translation_mm": [_r(v * 1e3, 4) for v in sig[4:7]],
    }


def control_document(cf: ControlFit) -> dict[str, Any]:
    """The control.yaml document of a fit (layout: docs/results.md, 'control.yaml')."""
    f, H, pts = cf.fit, cf.fit.transform, cf.points
    rotvec = geo.log_so3(H.rotation)
    residuals = []
    for j, k in enumerate(cf.rows):
        residuals.append(
            {
                "id": int(pts.id[k]),
                "corner": "c" if pts.corner[k] == CENTRE else int(pts.corner[k]),
                "line": int(pts.line[k]),
                "sigma_mm": _r(pts.sigma_m[k] * 1e3, 4),
                "residual_mm": [_r(v * 1e3, 3) for v in f.residuals[j]],
                "residual_norm_mm": _r(np.linalg.norm(f.residuals[j]) * 1e3, 3),
                "normalised": [_r(v, 3) for v in f.normalised[j]],
                "normalised_max": _r(f.w_max[j], 3),
                "flagged": bool(f.flagged[j]),
            }
        )
    return {
        "method": cf.method,
        "control_points": pts.source,
        "estimate": cf.estimate_source,
        "transformation": {
            "kind": "rigid (scale held at 1)" if H.fixed_scale else "similarity",
            "convention": "x_crs = scale * rotation @ x_q1 + translation (m)",
            "from": "Q_1 (registration camera at the first section of cycle 1)",
            "to": "the control points' coordinate system",
            "scale": float(H.scale),
            "scale_ppm": _r((H.scale - 1.0) * 1e6, 4),
            "rotation": [[float(v) for v in row] for row in H.rotation],
            "rotation_vector_deg": [float(v) for v in np.degrees(rotvec)],
            "translation_m": [float(v) for v in H.translation],
            "matrix": [[float(v) for v in row] for row in H.matrix],
        },
        "sigma": {
            "note": "a priori (from the given sigmas); rotations: small rotations about the CRS "
            "axes after `rotation`",
            **_sigma_block(H.sigmas, H.fixed_scale),
        },
        "sigma_a_posteriori": _sigma_block(
            H.sigmas * math.sqrt(max(f.variance_factor, 0.0)), H.fixed_scale
        ),
        "covariance": {
            "order": list(PARAMETERS),
            "units": "scale (1), rotations rad, translations m",
            "matrix": [[float(v) for v in row] for row in H.covariance],
        },
        "adjustment": {
            "points": int(cf.rows.size),
            "unmatched": list(cf.unmatched),
            "estimate_covariance_in_weights": cf.estimate_covariance,
            "refined": f.refined,
            "iterations": f.iterations,
            "redundancy": f.redundancy,
            "variance_factor": _r(f.variance_factor, 6),
            "interval": [_r(f.interval[0], 6), _r(f.interval[1], 6)],
            "passed": f.passed,
            "alpha": f.alpha,
            "critical_normalised_residual": _r(f.critical, 3),
            "flagged": [pts.label(int(cf.rows[j])) for j in np.flatnonzero(f.flagged)],
        },
        "residuals": residuals,
    }


def control_yaml(cf: ControlFit) -> str:
    """control.yaml text of a fit."""
    import yaml

    buf = io.StringIO()
    yaml.safe_dump(control_document(cf), buf, sort_keys=False, width=100)
    return buf.getvalue()


def write_control(folder: str | Path, cf: ControlFit) -> Path:
    """Write FOLDER/control.yaml atomically; its path."""
    from ..io.atomic import write_text_atomic

    return write_text_atomic(Path(folder) / CONTROL_YAML, control_yaml(cf))
