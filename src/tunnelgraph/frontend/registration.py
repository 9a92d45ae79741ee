"""2D-3D registration of a cross-section to the registration camera's laser rays (paper eq. 4).

Given the registration camera's laser rays `q_xy` (N, 2) on its normalised image plane z = 1 and
the cross-section `p_y` (M, 3) in the measurement-camera frame, find qTp (registration camera <-
measurement camera) without point correspondences.

Method: robust projective ICP, *data to model, point to line*. The cross-section is a closed
curve (points sorted by ring angle); each observed ray is matched to the nearest segment of the
projected curve and its signed distance along the segment normal is the residual. Matching from
the data side matters: the camera sees only part of the ring (field of view, occlusion), so every
observation has a partner on the model, but not the other way round. Spurious rays and rays in
gaps of the model (the fisheye's occluded sectors) are down-weighted by a Cauchy loss.
Gauss-Newton on SE(3) with a right perturbation T Exp(xi), xi = (omega, v) - GTSAM's Pose3
tangent convention, so the covariance can go straight into a BetweenFactorPose3.
Covariance: s^2 (J^T W J)^-1 at the optimum, with s^2 the weighted residual variance.

Degenerate direction: a ring that is (nearly) rotationally symmetric - a circular bored tunnel -
leaves its roll about its own axis unobserved, but the segment normals of a noisy polyline give
that roll spurious information (J^T W J then claims ~0.06 deg while the roll random-walks by
degrees from frame to frame: 10.8 deg RMS on a circular tuning survey). The roll's information
is therefore also computed with the normals of the model's smooth shape (a Fourier series of
its radius about its best circle, `shape_harmonics` harmonics), which a lining's shape keeps
and point noise does not. When that gives a roll sigma above `degenerate_sigma_deg` (measured:
~1 deg on a 6 m circle, 0.03 deg on the paper's horseshoe), the roll about the ring's axis is
held at its initial value (the previous frame's, or the mounts' nominal relative rotation) and
reported with `free_sigma_deg` and no correlation, and the result names the direction
(`RegistrationResult.free`), so that the back-end takes it from the factors that observe it
(gravity, odometry, landmarks).

`method="model_to_data"` (experimental) swaps the roles: every projected model point is
compared with the local line (PCA of its nearest rays) of the observed curve; it tracks with less
drift but is biased where the model extends past the observed arcs, so it is not the default.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import cast

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from .. import geometry as geo

Array = NDArray[np.float64]

OK = "ok"
TOO_FEW = "too_few_points"
NOT_CONVERGED = "not_converged"
POOR_FIT = "poor_fit"
AMBIGUOUS = "ambiguous"
BEHIND = "behind_camera"


@dataclass(frozen=True)
class RegistrationSettings:
    """Parameters of the 2D-3D registration (pixels are registration-camera pixels)."""

    focal_px: float = 1620.0  # converts pixel thresholds to the normalised plane
    robust_scale_px: float = 3.0  # Cauchy scale
    max_iterations: int = 40
    method: str = "data_to_model"  # or "model_to_data" (experimental, see the note)
    data_neighbours: int = 8  # rays used to fit each observed ray's local line (model_to_data)
    anneal: tuple[float, ...] = (10.0, 3.0, 1.0)  # robust-scale multipliers, wide to final
    max_rays: int = 400  # observed rays used (evenly subsampled); the paper used N = 100
    tol: float = 1e-4  # stop when the update's norm (rad, m) falls below this
    min_points: int = 40  # fewer observed rays: flagged, no pose
    min_inlier_ratio: float = 0.4  # residual below 3 scales
    max_rms_px: float = 6.0
    max_gap_factor: float = 4.0  # model segments longer than this x median spacing are gaps
    max_rot_sigma_deg: float = 1.0  # larger marginal sigmas: flagged ambiguous
    max_trans_sigma_m: float = 0.5
    min_coverage: float = 0.25  # fraction of the ring (36 bins of 10 deg) matched by inliers
    shape_harmonics: int = 8  # the ring's smooth shape (degeneracy test): radius harmonics
    degenerate_sigma_deg: float = 0.3  # roll sigma (smooth shape) above this: held, free
    free_sigma_deg: float = 10.0  # the sigma reported along a held (free) direction


@dataclass(frozen=True)
class RegistrationResult:
    """qTp, its 6x6 covariance in the tangent space at qTp (rotation first, GTSAM order), and
    quality figures. `ok` is False when `status` names a failure; the pose is then unusable."""

    qTp: Array
    cov: Array
    status: str
    n_obs: int
    n_inliers: int
    rms_px: float
    iterations: int
    cost: float
    coverage: float = 0.0
    # (6,) tangent direction the registration does not observe (rotation about the ring's
    # axis: (n, c x n), n the section plane's unit normal, c its best circle's centre), held
    # at its initial value and reported with `free_sigma_deg`; None when the ring observes it
    free: Array | None = None

    @property
    def ok(self) -> bool:
        return self.status == OK

    @property
    def inlier_ratio(self) -> float:
        return self.n_inliers / self.n_obs if self.n_obs else 0.0


def _model_segments(
    p_y: Array, phi: Array, gap_factor: float
) -> tuple[Array, Array, NDArray[np.bool_]]:
    """Closed polyline of the ring (sorted by phi): vertices a, next vertices b, valid flags."""
    a = p_y
    b = np.roll(p_y, -1, axis=0)
    dphi = np.mod(np.roll(phi, -1) - phi, 2 * np.pi)
    med = np.median(dphi) if dphi.size else 0.0
    return a, b, dphi <= gap_factor * max(med, 1e-9)


@dataclass(frozen=True)
class DataCurve:
    """The observed laser curve on z = 1 with a local line (normal) at every ray."""

    xy: Array  # (N, 2)
    normal: Array  # (N, 2) unit
    tree: cKDTree
    lo: Array  # (2,) bounding box of the rays (the model is only compared inside it)
    hi: Array


def data_curve(q_xy: Array, k: int) -> DataCurve:
    """Fit a line through each ray's k nearest neighbours (PCA) to get the curve's normals."""
    tree = cKDTree(q_xy)
    k = min(k, q_xy.shape[0])
    _, nb = tree.query(q_xy, k=k)
    pts = q_xy[nb]  # (N, k, 2)
    c = pts - pts.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", c, c)
    _, vec = np.linalg.eigh(cov)
    normal = vec[:, :, 0]  # smallest eigenvalue: across the curve
    return DataCurve(q_xy, normal, tree, q_xy.min(axis=0), q_xy.max(axis=0))


def _residuals_m2d(T: Array, data: DataCurve, p_y: Array) -> tuple[Array, Array, Array] | None:
    """Model-to-data: each model point's distance to the local line of its nearest ray."""
    R, t = T[:3, :3], T[:3, 3]
    X = p_y @ R.T + t
    if np.any(X[:, 2] <= 1e-3):
        return None
    pm = _project(X)
    inside = np.all((pm >= data.lo) & (pm <= data.hi), axis=1)
    pm, foot = pm[inside], p_y[inside]
    _, k = data.tree.query(pm)
    nrm = data.normal[k]
    r = np.einsum("ij,ij->i", nrm, data.xy[k] - pm)
    return r, nrm, foot


def _project(X: Array) -> Array:
    return X[:, :2] / X[:, 2:3]


def _residuals(
    T: Array,
    q_xy: Array,
    a: Array,
    b: Array,
    seg_ok: NDArray[np.bool_],
    with_vertices: bool = False,
) -> tuple[Array, ...] | None:
    """Signed point-to-segment distances on z = 1, their normals and the 3D foot points (P);
    `with_vertices` adds each foot's two model vertices (N, 2) and its weight on the second
    (N,): foot = (1 - lam) p[v0] + lam p[v1]."""
    R, t = T[:3, :3], T[:3, 3]
    A = a @ R.T + t
    if np.any(A[:, 2] <= 1e-3):
        return None
    pa = A[:, :2] / A[:, 2:3]
    m = a.shape[0]
    _, k = cKDTree(pa, balanced_tree=False, compact_nodes=False).query(q_xy)
    # Every model segment's image edge (vertex s to s + 1) once, then the two segments at
    # each ray's nearest vertex: (k - 1, k) and (k, k + 1).
    px, py = pa[:, 0], pa[:, 1]
    e_all = np.empty_like(pa)
    e_all[:-1] = pa[1:] - pa[:-1]
    e_all[-1] = pa[0] - pa[-1]
    ex_all, ey_all = e_all[:, 0], e_all[:, 1]
    L2_all = np.maximum(ex_all * ex_all + ey_all * ey_all, 1e-18)
    qx, qy = q_xy[:, 0], q_xy[:, 1]

    def candidate(s: NDArray[np.intp]) -> tuple[Array, Array, Array, Array, Array]:
        ex, ey, L2 = ex_all[s], ey_all[s], L2_all[s]
        rx, ry = qx - px[s], qy - py[s]
        lam = np.clip((rx * ex + ry * ey) / L2, 0.0, 1.0)
        dx, dy = rx - lam * ex, ry - lam * ey
        return ex, ey, L2, lam, np.where(seg_ok[s], dx * dx + dy * dy, np.inf)

    km = (k - 1) % m
    ex0, ey0, L20, lam0, d20 = candidate(k)
    ex1, ey1, L21, lam1, d21 = candidate(km)
    j = d21 < d20  # the segment before the nearest vertex is nearer
    best = np.where(j, km, k)
    lam_b = np.where(j, lam1, lam0)
    inv = 1.0 / np.sqrt(np.where(j, L21, L20))
    nrm = np.stack([-np.where(j, ey1, ey0) * inv, np.where(j, ex1, ex0) * inv], axis=1)
    foot = a[best] + lam_b[:, None] * (b[best] - a[best])
    # Rays whose nearest segments are both gaps: fall back to the nearest vertex.
    gap = ~np.isfinite(np.where(j, d21, d20))
    if np.any(gap):
        foot[gap] = a[k[gap]]
        dv = q_xy[gap] - pa[k[gap]]
        nrm[gap] = dv / np.maximum(np.linalg.norm(dv, axis=1), 1e-18)[:, None]
    X = foot @ R.T + t
    r = nrm[:, 0] * (q_xy[:, 0] - X[:, 0] / X[:, 2]) + nrm[:, 1] * (q_xy[:, 1] - X[:, 1] / X[:, 2])
    if not with_vertices:
        return r, nrm, foot
    v = np.stack([best, (best + 1) % m], axis=1)
    v[gap] = k[gap, None]
    lam_b = np.where(gap, 0.0, lam_b)
    return r, nrm, foot, v, lam_b


def _dpi(T: Array, foot: Array) -> Array:
    """(N, 2, 3) d pi / d X of the projection pi(X) = (x / z, y / z) at X = R foot + t."""
    X = foot @ T[:3, :3].T + T[:3, 3]
    z = X[:, 2]
    dpi = np.zeros((X.shape[0], 2, 3))
    dpi[:, 0, 0] = 1 / z
    dpi[:, 1, 1] = 1 / z
    dpi[:, 0, 2] = -X[:, 0] / z**2
    dpi[:, 1, 2] = -X[:, 1] / z**2
    return dpi


def model_sensitivity(
    T: Array,
    q_xy: Array,
    segments: tuple[Array, Array, NDArray[np.bool_]],
    c: float,
    model_jacobian: Array,
    hold: Array | None = None,
    ray_jacobian: Array | None = None,
) -> Array:
    """(6, K) first-order move of the registered pose T (right tangent, GTSAM order) when the
    model's points move by model_jacobian (K, M, 3) per unit of K parameters: the implicit
    function theorem at the optimum, d xi / d c = -H^-1 J^T W d r / d c, with the Cauchy
    weights W of scale c held (their own change is second order at a zero-residual fit).
    `hold`: the (6, 6) basis of a held direction (`roll_basis`; it does not move).
    `ray_jacobian` (L, N, 2): the observed rays' own move per unit of L more parameters (e.g.
    the registration camera's distortion), whose L columns follow the K (6, K + L)."""
    n_out = model_jacobian.shape[0] + (0 if ray_jacobian is None else ray_jacobian.shape[0])
    res = _residuals(T, q_xy, *segments, with_vertices=True)
    if res is None:
        return np.full((6, n_out), np.nan)
    r, nrm, foot, v, lam = res
    w = 1.0 / (1.0 + (r / c) ** 2)
    J = _jacobian(T, foot, nrm)
    H = J.T @ (w[:, None] * J)
    dfoot = (1.0 - lam)[None, :, None] * model_jacobian[:, v[:, 0]] + lam[
        None, :, None
    ] * model_jacobian[:, v[:, 1]]  # (K, N, 3)
    g = np.einsum("ni,nij->nj", nrm, _dpi(T, foot) @ T[:3, :3])  # (N, 3): d r / d foot = -g
    dr = -np.einsum("nj,knj->nk", g, dfoot)  # (N, K)
    if ray_jacobian is not None:  # r = n . (q - pi): d r / d q = n
        dr = np.hstack([dr, np.einsum("ni,lni->nl", nrm, ray_jacobian)])
    B = np.eye(6) if hold is None else hold
    Hy, rhs = B.T @ H @ B, B.T @ (J.T @ (w[:, None] * dr))
    if hold is not None:
        _hold_first(Hy, rhs)
    try:
        return cast(Array, -(B @ np.linalg.solve(Hy, rhs)))
    except np.linalg.LinAlgError:
        return np.full((6, n_out), np.nan)


def _jacobian(T: Array, foot: Array, nrm: Array) -> Array:
    """d r / d xi (N, 6) for r = n . (x_obs - pi(T Exp(xi) p)), xi = (omega, v).

    With g = n^T d pi / d X at X = R p + t and h = R^T g: d X / d xi = [-R [p]x, R], so
    d r / d omega = h^T [p]x = (h x p)^T and d r / d v = -h^T."""
    R = T[:3, :3]
    X = foot @ R.T + T[:3, 3]
    iz = 1.0 / X[:, 2]
    nx, ny = nrm[:, 0] * iz, nrm[:, 1] * iz
    g = np.stack([nx, ny, -(nx * X[:, 0] + ny * X[:, 1]) * iz], axis=1)
    h = g @ R
    return np.concatenate([np.cross(h, foot), -h], axis=1)


def register(
    q_xy: Array,
    p_y: Array,
    phi: Array,
    init_qTp: Array,
    settings: RegistrationSettings = RegistrationSettings(),
    anneal: tuple[float, ...] | None = None,
) -> RegistrationResult:
    """Robust point-to-line projective ICP from `init_qTp`; see the module docstring.

    q_xy: (N, 2) registration-camera rays on z = 1; p_y: (M, 3) cross-section points in P,
    sorted by their ring angle `phi` (M,) rad. `anneal`: robust-scale multipliers, wide to
    final (default `settings.anneal`; tracking from the previous frame needs only (1.0,)).
    """
    q_xy = np.asarray(q_xy, dtype=float)
    n = q_xy.shape[0]
    T = np.array(init_qTp, dtype=float)
    nan6 = np.full((6, 6), np.nan)
    if n < settings.min_points or p_y.shape[0] < 8:
        return RegistrationResult(T, nan6, TOO_FEW, n, 0, np.nan, 0, np.nan)
    if q_xy.shape[0] > settings.max_rays:  # even subsample (rays come in scan order)
        q_xy = q_xy[np.linspace(0, q_xy.shape[0] - 1, settings.max_rays).astype(int)]
    if settings.method == "model_to_data":
        curve = data_curve(q_xy, settings.data_neighbours)

        def resid(T: Array) -> tuple[Array, Array, Array] | None:
            return _residuals_m2d(T, curve, p_y)
    else:
        a, b, seg_ok = _model_segments(p_y, phi, settings.max_gap_factor)

        def resid(T: Array) -> tuple[Array, Array, Array] | None:
            return cast(tuple[Array, Array, Array] | None, _residuals(T, q_xy, a, b, seg_ok))

    c = settings.robust_scale_px / settings.focal_px

    def solve(
        T: Array, hold: Array | None
    ) -> tuple[Array, str, int, float, tuple[Array, Array, Array] | None]:
        # Graduated robust scale: wide first (large basin), then the final scale.
        total, status, c, res = 0, NOT_CONVERGED, 0.0, None
        for mult in settings.anneal if anneal is None else anneal:
            c = mult * settings.robust_scale_px / settings.focal_px
            T, status, it, res = _lm(T, resid, c, settings, hold)
            total += it
            if status == BEHIND:
                break
        return T, status, total, c, res

    basis = None
    if settings.method != "model_to_data" and p_y.shape[0] > 4 * settings.shape_harmonics + 2:
        shape = ring_shape(p_y, settings.shape_harmonics)
        basis = roll_basis(shape)
        u = basis[:, 0]
        tangents = shape.tangents(p_y)
        c_fin = (settings.anneal if anneal is None else anneal)[-1] * c

        def degenerate(T: Array) -> bool:
            sig = _smoothed_roll_sigma(T, q_xy, (a, b, seg_ok), c_fin, u, tangents)
            return sig > np.radians(settings.degenerate_sigma_deg)

    # Test for the degenerate roll at the start and again at the optimum; when the two
    # verdicts differ, solve once more with the second one (held: from the start, so that the
    # roll keeps its initial value).
    T0 = T
    held = basis is not None and degenerate(T)
    T, status, it, c, res = solve(T, basis if held else None)
    if basis is not None and status != BEHIND and res is not None:
        now = degenerate(T)
        if now != held:
            held = now
            T, status, it2, c, res = solve(T0 if held else T, basis if held else None)
            it += it2
    if not held:
        basis = None
    if status == BEHIND:
        return RegistrationResult(T, nan6, BEHIND, n, 0, np.nan, it, np.nan)
    if res is None or res[0].size < 6:
        return RegistrationResult(
            T, nan6, BEHIND if res is None else TOO_FEW, n, 0, np.nan, it, np.nan
        )
    r, nrm, foot = res
    w = 1.0 / (1.0 + (r / c) ** 2)
    s2 = float(np.sum(w * r**2) / max(np.sum(w) - 6.0, 1.0))
    cost = float(np.sum(np.log1p((r / c) ** 2)))
    # Which part of the ring the inliers cover: short arcs leave the pose ambiguous.
    foot_phi = np.arctan2(foot[:, 1], foot[:, 0])
    J = _jacobian(T, foot, nrm)
    H = J.T @ (w[:, None] * J)
    n = r.shape[0]
    inl = np.abs(r) < 3 * c
    n_inl = int(inl.sum())
    rms_px = float(np.sqrt(np.mean(r[inl] ** 2)) * settings.focal_px) if n_inl else np.inf
    try:
        if basis is None:
            cov = cast(Array, s2 * np.linalg.inv(H))
            check = cov
        else:
            cov = _held_covariance(H, s2, basis, np.radians(settings.free_sigma_deg))
            check = _held_covariance(H, s2, basis, 0.0)
    except np.linalg.LinAlgError:
        cov = check = nan6
    bins = np.unique(np.floor((foot_phi[inl] + np.pi) / (2 * np.pi) * 36).astype(int))
    coverage = bins.size / 36.0
    if status == OK:
        sig = np.sqrt(np.clip(np.diag(check), 0, None)) if np.all(np.isfinite(check)) else None
        if n_inl / n < settings.min_inlier_ratio or rms_px > settings.max_rms_px:
            status = POOR_FIT
        elif (
            sig is None
            or coverage < settings.min_coverage
            or np.degrees(sig[:3].max()) > settings.max_rot_sigma_deg
            or sig[3:].max() > settings.max_trans_sigma_m
        ):
            status = AMBIGUOUS
    free = None if basis is None else basis[:, 0].copy()
    return RegistrationResult(T, cov, status, n, n_inl, rms_px, it, cost, coverage, free)


@dataclass(frozen=True)
class RingShape:
    """The section's smooth shape: its plane (unit normal n, in-plane axes e1, e2), the centre
    of its best-fitting circle, and a Fourier series of its radius about that centre."""

    centre: Array  # (3,) in P
    axes: Array  # (3, 3) columns n, e1, e2
    coef: Array  # (2K + 1,) radius series: a0, (a_k, b_k) for k = 1..K

    def tangents(self, p_y: Array) -> Array:
        """(M, 3) unit tangents of the smooth shape at the angles of the points p_y."""
        d = p_y - self.centre
        phi = np.arctan2(d @ self.axes[:, 2], d @ self.axes[:, 1])
        A, dA = _fourier(phi, (self.coef.size - 1) // 2)
        rho, drho = A @ self.coef, dA @ self.coef
        c, s = np.cos(phi), np.sin(phi)
        t = np.outer(drho * c - rho * s, self.axes[:, 1]) + np.outer(
            drho * s + rho * c, self.axes[:, 2]
        )
        return t / np.maximum(np.linalg.norm(t, axis=1), 1e-18)[:, None]


def _fourier(phi: Array, k: int) -> tuple[Array, Array]:
    """Design matrices of a0 + sum a_k cos k phi + b_k sin k phi and of its phi-derivative."""
    kk = np.arange(1, k + 1)
    ang = np.outer(phi, kk)
    one = np.ones((phi.size, 1))
    A = np.hstack([one, np.cos(ang), np.sin(ang)])
    dA = np.hstack([0 * one, -kk * np.sin(ang), kk * np.cos(ang)])
    return A, dA


def ring_shape(p_y: Array, harmonics: int) -> RingShape:
    """Plane (PCA), circle (algebraic least squares in the plane) and radius series of a section."""
    cen = p_y.mean(axis=0)
    _, vec = np.linalg.eigh(np.cov((p_y - cen).T))
    axes = vec[:, [0, 2, 1]]  # n (smallest spread), e1, e2
    x, y = (p_y - cen) @ axes[:, 1], (p_y - cen) @ axes[:, 2]
    sol = np.linalg.lstsq(np.c_[2 * x, 2 * y, np.ones_like(x)], x * x + y * y, rcond=None)[0]
    centre = cen + sol[0] * axes[:, 1] + sol[1] * axes[:, 2]
    phi = np.arctan2(y - sol[1], x - sol[0])
    A, _ = _fourier(phi, harmonics)
    coef = np.linalg.lstsq(A, np.hypot(x - sol[0], y - sol[1]), rcond=None)[0]
    return RingShape(centre, axes, coef)


def roll_basis(shape: RingShape) -> Array:
    """(6, 6) tangent basis (columns; right perturbation (omega, v)) of the section's motions:
    rotations by 1 rad about the ring's axis (the normal n through the circle's centre c:
    (n, c x n)) and about the two in-plane axes through c, then the three translations.
    Column 0 is the roll about the ring's axis."""
    B = np.zeros((6, 6))
    B[:3, :3] = shape.axes
    B[3:, :3] = np.cross(shape.centre[None, :], shape.axes.T).T
    B[3:, 3:] = np.eye(3)
    return B


def _smoothed_roll_sigma(
    T: Array,
    q_xy: Array,
    segments: tuple[Array, Array, NDArray[np.bool_]],
    c: float,
    u: Array,
    tangents: Array,
) -> float:
    """Sigma (rad) of the rotation u about the ring's axis from the residuals' information with
    the model's normals those of its smooth shape (`RingShape.tangents` at the model's
    vertices, (M, 3)), projected into the image; the residuals' weighted variance at T as the
    covariance's. 0 (observed) when there are too few residuals to tell."""
    res = _residuals(T, q_xy, *segments, with_vertices=True)
    if res is None or res[0].size < 6:
        return 0.0
    r, _, foot, v, _ = res
    w = 1.0 / (1.0 + (r / c) ** 2)
    s2 = float(np.sum(w * r**2) / max(np.sum(w) - 6.0, 1.0))
    t_img = np.einsum("nij,nj->ni", _dpi(T, foot), tangents[v[:, 0]] @ T[:3, :3].T)
    nrm = np.stack([-t_img[:, 1], t_img[:, 0]], axis=1)
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1), 1e-18)[:, None]
    info = float(np.sum(w * (_jacobian(T, foot, nrm) @ u) ** 2))
    return float(np.sqrt(s2 / info)) if info > 0 else np.inf


def _hold_first(H: Array, g: Array) -> None:
    """Hold the first coordinate of the normal equations H y = g (in a `roll_basis`, in
    place): y_0 = 0, the other coordinates solved as if it were fixed."""
    H[0, :] = H[:, 0] = g[0] = 0.0
    H[0, 0] = 1.0


def _held_covariance(H: Array, s2: float, basis: Array, free_sigma: float) -> Array:
    """Covariance with the first basis direction's information replaced: none of the data's,
    no correlation, sigma `free_sigma` (0: the other five's covariance with it held)."""
    Hy = basis.T @ H @ basis
    Hy[0, :] = 0.0
    Hy[:, 0] = 0.0
    if free_sigma > 0:
        Hy[0, 0] = s2 / free_sigma**2
        cy = s2 * np.linalg.inv(Hy)
    else:
        cy = np.zeros((6, 6))
        cy[1:, 1:] = s2 * np.linalg.inv(Hy[1:, 1:])
    return cast(Array, basis @ cy @ basis.T)


def pose_sensitivity(
    q_xy: Array,
    p_y: Array,
    phi: Array,
    qTp: Array,
    model_jacobian: Array,
    settings: RegistrationSettings = RegistrationSettings(),
    held: bool = False,
    distortion: bool = False,
) -> Array:
    """(6, K) how the pose `register` found (qTp, at the final robust scale) moves per unit of
    each of K model parameters whose effect on the section's points is `model_jacobian`
    (K, M, 3), e.g. the fisheye's intrinsics (`lightsection.section_jacobian`); the same rays
    and segments as `register` (data to model); `held`: `register` held the roll about the
    ring's axis (its result's `free`), which then does not move either. `distortion`: one
    column more (6, K + 1), the move per unit of the registration camera's radial distortion
    correction kappa (`ray_distortion_jacobian`)."""
    q_xy = np.asarray(q_xy, dtype=float)
    if q_xy.shape[0] > settings.max_rays:
        q_xy = q_xy[np.linspace(0, q_xy.shape[0] - 1, settings.max_rays).astype(int)]
    segments = _model_segments(p_y, phi, settings.max_gap_factor)
    c = settings.anneal[-1] * settings.robust_scale_px / settings.focal_px
    hold = roll_basis(ring_shape(p_y, settings.shape_harmonics)) if held else None
    rays = ray_distortion_jacobian(q_xy)[None] if distortion else None
    return model_sensitivity(qTp, q_xy, segments, c, np.asarray(model_jacobian, float), hold, rays)


def ray_distortion_jacobian(q_xy: Array) -> Array:
    """(N, 2) the move of the rays q (N, 2) on z = 1 per unit of the registration camera's
    radial distortion correction kappa: a camera that images the true ray x at x (1 + kappa
    |x|^2) (GTSAM's Cal3Bundler k1 on the normalised plane) leaves the rays it gave
    q = x (1 + kappa |x|^2), so the corrected rays are q (1 - kappa |q|^2) to first order."""
    q = np.asarray(q_xy, float)
    return -q * np.sum(q * q, axis=1, keepdims=True)


def _lm(
    T: Array,
    resid: Callable[[Array], tuple[Array, Array, Array] | None],
    c: float,
    settings: RegistrationSettings,
    hold: Array | None = None,
) -> tuple[Array, str, int, tuple[Array, Array, Array] | None]:
    """Levenberg-Marquardt on the Cauchy cost at scale c; accepts only cost-lowering steps.
    `hold`: a (6, 6) tangent basis (`roll_basis`) whose first direction is held (no step
    along it).

    Returns the pose, status, iterations and the residuals (r, normals, feet) at the pose."""

    def evaluate(T: Array) -> tuple[float, Array, Array, Array] | None:
        res = resid(T)
        if res is None:
            return None
        r, nrm, foot = res
        return float(np.sum(np.log1p((r / c) ** 2))), r, nrm, foot

    cur = evaluate(T)
    if cur is None:
        return T, BEHIND, 0, None
    lam, status, it = 1e-4, NOT_CONVERGED, 0
    for it in range(1, settings.max_iterations + 1):
        cost, r, nrm, foot = cur
        w = 1.0 / (1.0 + (r / c) ** 2)  # Cauchy IRLS weights
        J = _jacobian(T, foot, nrm)
        if hold is not None:
            J = J @ hold
        H = J.T @ (w[:, None] * J)
        g = J.T @ (w * r)
        if hold is not None:
            _hold_first(H, g)
        accepted = False
        while lam <= 1e6:
            try:
                y = np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-15), g)
                step = cast(Array, -y if hold is None else -(hold @ y))
            except np.linalg.LinAlgError:
                break
            T_new = T @ _se3_exp(step)
            new = evaluate(T_new)
            if new is not None and new[0] <= cost:
                T, cur, accepted = T_new, new, True
                lam = max(lam / 3.0, 1e-9)
                break
            lam *= 10.0
        if not accepted:
            return T, OK, it, cur[1:]  # no step lowers the cost: a (local) minimum
        if np.linalg.norm(step) < settings.tol or cost - cur[0] < 1e-7 * max(cost, 1.0):
            return T, OK, it, cur[1:]
    return T, status, it, cur[1:]


def _se3_exp(xi: Array) -> Array:
    """(4, 4) Exp((omega, v)) on SE(3) = (Exp(omega), J(omega) v), J the left Jacobian of
    SO(3); Rodrigues' coefficients computed once for both (one 6-vector, the LM step)."""
    w0, w1, w2 = float(xi[0]), float(xi[1]), float(xi[2])
    th2 = w0 * w0 + w1 * w1 + w2 * w2
    th = math.sqrt(th2)
    K = np.array([[0.0, -w2, w1], [w2, 0.0, -w0], [-w1, w0, 0.0]])
    K2 = K @ K
    if th < 1e-8:
        a, b, c = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0, 1.0 / 6.0
    else:
        s, co = math.sin(th), math.cos(th)
        a, b, c = s / th, (1.0 - co) / th2, (th - s) / (th2 * th)
    T = np.eye(4)
    T[:3, :3] += a * K + b * K2
    T[:3, 3] = xi[3:] + (b * K + c * K2) @ xi[3:]
    return T


def _robust_cost(
    q_xy: Array, segments: tuple[Array, Array, NDArray[np.bool_]], qTp: Array, c: float
) -> float:
    """Mean Cauchy cost at scale c of the data-to-model residuals at a pose (initial search:
    whatever the refinement method, every ray must find the model)."""
    res = _residuals(qTp, q_xy, *segments)
    if res is None:
        return np.inf
    return float(np.mean(np.log1p((res[0] / c) ** 2)))


def initial_guess(
    q_xy: Array,
    p_y: Array,
    phi: Array,
    settings: RegistrationSettings = RegistrationSettings(),
    qRp: Array | None = None,
    starts: int = 4,
) -> RegistrationResult:
    """Global registration when no previous pose exists.

    Grid search over the measurement camera's position in front of the registration camera
    (depth 2-16 m, offsets +-1.5 m) with the nominal relative rotation `qRp` (from the UAVs'
    camera mounts; default identity: both cameras look along the tunnel); the `starts` best
    distinct candidates are refined with `register` and the lowest final cost wins.
    """
    R0 = np.eye(3) if qRp is None else np.asarray(qRp)
    sub = q_xy[:: max(1, q_xy.shape[0] // 150)]
    segments = _model_segments(p_y, phi, settings.max_gap_factor)
    c = 5.0 * settings.robust_scale_px / settings.focal_px
    cands = []
    for z in np.arange(2.0, 16.01, 0.5):
        for x in np.arange(-1.5, 1.51, 0.5):
            for y in np.arange(-1.5, 1.51, 0.5):
                T = geo.make_pose(R0, [x, y, z])
                cands.append((_robust_cost(sub, segments, T, c), T))
    cands.sort(key=lambda c: c[0])
    best: RegistrationResult | None = None
    tried: list[Array] = []
    for _, T in cands:
        if any(np.linalg.norm(T[:3, 3] - u) < 1.0 for u in tried):
            continue
        tried.append(T[:3, 3])
        res = register(q_xy, p_y, phi, T, settings)
        if res.status != BEHIND and (best is None or res.cost < best.cost):
            best = res
        if len(tried) >= starts:
            break
    assert best is not None
    return best
