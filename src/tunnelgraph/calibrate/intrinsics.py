"""Camera intrinsics from board views (issue 18 item 2): a least-squares bundle fit of the
project's two camera models, with reprojection RMS, per-parameter σ and coverage warnings.

Models (`cameras.py`): `fisheye` is OpenCV's Kannala-Brandt model written with the angle from
the optical axis (atan2), so it holds beyond 180° (the measurement camera's 235°), where
`cv2.fisheye.calibrate` cannot go (it works on the plane z = 1); `pinhole` is OpenCV's
radial-tangential model (k1, k2, p1, p2, k3), the registration camera's.

The fit: unknowns are the intrinsics (less any held fixed) and one board pose cTb per view
(rotation vector, translation); residuals are the detected corner pixels minus the projected
board corners; scipy's trust-region least squares with the Jacobian's sparsity (each view's
pose touches its own rows only). Initial values: the pinhole from OpenCV's closed-form
`initCameraMatrix2D`, the fisheye from the stated field of view (or a focal length) refined by a
1-D search; each view's pose from the homography between the board plane and the corners' rays
(a relation that holds for rays in any direction, so views beyond 90° off-axis start well).
Corners farther than 5 σ from the fit are dropped and the fit repeated, every corner
(the dropped ones too) tested again against each new fit, until the inlier set holds. σ of every
parameter: the diagonal of s² (JᵀJ)⁻¹ with s² the residual variance per coordinate.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from ..cameras import FisheyeCamera, PinholeCamera, fisheye_focal_for_fov
from ..errors import CalibrationError
from .boards import BoardSpec, BoardView

Array = NDArray[np.float64]
Model = Literal["fisheye", "pinhole"]
Camera = FisheyeCamera | PinholeCamera

NAMES: dict[str, tuple[str, ...]] = {
    "fisheye": ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4"),
    "pinhole": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"),
}
MIN_VIEWS = 3  # below this the intrinsics are not determined at all
WARN_VIEWS = 8  # below this a warning
REJECT_SIGMA = 5.0  # corners farther than this many σ (per coordinate) are outliers
MAX_REJECTION_ROUNDS = 4  # fit, test every corner, refit while the inlier set changes
COVERAGE_CELLS = 10  # the image (or the fisheye's image circle) in 10 x 10 cells


@dataclass(frozen=True)
class IntrinsicsFit:
    """A calibration: the camera, σ of each free parameter (`names`, same units as the camera's
    fields: px, or none for distortion coefficients; NaN for a parameter held fixed), the
    reprojection RMS (px, sqrt of the mean squared corner residual), per-view RMS (px), each used
    view's board pose cTb (V, 4, 4, camera <- board), corner counts, the fraction of the image
    covered by corners, the largest off-axis angle reached (deg) and the coverage warnings."""

    camera: Camera
    names: tuple[str, ...]
    sigma: Array
    rms_px: float
    view_rms_px: Array
    sources: tuple[str, ...]
    cTb: Array
    n_points: int
    n_rejected: int
    coverage: float
    max_theta_deg: float
    warnings: tuple[str, ...]

    def sigma_of(self, name: str) -> float:
        """σ of one parameter by name (see `NAMES`)."""
        return float(self.sigma[self.names.index(name)])


def params_of(cam: Camera) -> Array:
    """A camera's parameters in `NAMES` order."""
    if isinstance(cam, FisheyeCamera):
        return np.array([cam.fx, cam.fy, cam.cx, cam.cy, *cam.k], float)
    return np.array([cam.fx, cam.fy, cam.cx, cam.cy, *cam.dist], float)


def camera_of(model: Model, q: Array, width: int, height: int, fov_deg: float) -> Camera:
    """The camera of parameters `q` (`NAMES[model]` order)."""
    fx, fy, cx, cy = (float(x) for x in q[:4])
    if model == "fisheye":
        k1, k2, k3, k4 = (float(x) for x in q[4:8])
        return FisheyeCamera(width, height, fx, fy, cx, cy, (k1, k2, k3, k4), fov_deg)
    d1, d2, d3, d4, d5 = (float(x) for x in q[4:9])
    return PinholeCamera(width, height, fx, fy, cx, cy, (d1, d2, d3, d4, d5))


def pixels(cam: Camera, p_c: Array) -> Array:
    """Pixels (N, 2) of camera-frame points (N, 3) through the camera's distortion, with no
    field-of-view or image test (the fit needs residuals for every corner)."""
    x, y, z = p_c[:, 0], p_c[:, 1], p_c[:, 2]
    if isinstance(cam, FisheyeCamera):
        r = np.hypot(x, y)
        td = cam.distort_theta(np.arctan2(r, z))
        s = td / np.where(r > 0, r, 1.0)
        return np.stack([cam.fx * s * x + cam.cx, cam.fy * s * y + cam.cy], axis=1)
    zs = np.where(np.abs(z) > 1e-9, z, 1e-9)
    xy = cam.distort_normalized(np.stack([x / zs, y / zs], axis=1))
    return np.stack([cam.fx * xy[:, 0] + cam.cx, cam.fy * xy[:, 1] + cam.cy], axis=1)


def pose_from_rays(b_xy: Array, c_rays: Array) -> Array | None:
    """cTb of a planar board from its corners' board coordinates (N, 2) and the camera rays
    (N, 3) through them: the homography H with ray ∝ H (x, y, 1) by DLT (each ray gives two
    equations of r × H x = 0), H = λ [r1 r2 t] with λ fixed by |r1| = 1 and the sign by the
    points lying ahead along their rays; None when the views are degenerate (< 4 corners or
    collinear)."""
    if len(b_xy) < 4:
        return None
    scale = float(np.abs(b_xy).max()) or 1.0
    xh = np.column_stack([b_xy / scale, np.ones(len(b_xy))])
    rx, ry, rz = c_rays[:, 0:1], c_rays[:, 1:2], c_rays[:, 2:3]
    zero = np.zeros_like(xh)
    a = np.vstack(
        [
            np.hstack([zero, -rz * xh, ry * xh]),
            np.hstack([rz * xh, zero, -rx * xh]),
        ]
    )
    _, sv, vt = np.linalg.svd(a)
    if sv[-2] < 1e-9 * sv[0]:
        return None
    h = vt[-1].reshape(3, 3)
    h = h @ np.diag([1 / scale, 1 / scale, 1.0])  # back to metres
    lam = 2.0 / (np.linalg.norm(h[:, 0]) + np.linalg.norm(h[:, 1]))
    h = h * lam
    p = (h @ np.column_stack([b_xy, np.ones(len(b_xy))]).T).T
    if np.sum(np.einsum("ij,ij->i", p, c_rays)) < 0:
        h = -h
    r1, r2 = h[:, 0], h[:, 1]
    u, _, vt3 = np.linalg.svd(np.column_stack([r1, r2, np.cross(r1, r2)]))
    rot = u @ vt3
    if np.linalg.det(rot) < 0:
        return None
    cTb = np.eye(4)
    cTb[:3, :3], cTb[:3, 3] = rot, h[:, 2]
    return cTb


def pack_pose(cTb: Array) -> Array:
    """A pose as 6 numbers: rotation vector (rad), translation (m)."""
    return np.concatenate([Rotation.from_matrix(cTb[:3, :3]).as_rotvec(), cTb[:3, 3]])


def unpack_pose(x6: Array) -> Array:
    """The 4x4 pose of `pack_pose`'s 6 numbers."""
    cTb = np.eye(4)
    cTb[:3, :3] = Rotation.from_rotvec(x6[:3]).as_matrix()
    cTb[:3, 3] = x6[3:]
    return cTb


@dataclass(frozen=True)
class _Problem:
    model: Model
    width: int
    height: int
    fov_deg: float
    q0: Array
    free: NDArray[np.bool_]
    b_pts: Array  # (N, 3) board corners of every observation
    px: Array  # (N, 2)
    view: NDArray[np.int64]  # (N,) view index of each observation

    def camera(self, qf: Array) -> Camera:
        q = self.q0.copy()
        q[self.free] = qf
        return camera_of(self.model, q, self.width, self.height, self.fov_deg)

    def residuals(self, x: Array) -> Array:
        nf = int(self.free.sum())
        cam = self.camera(x[:nf])
        poses = x[nf:].reshape(-1, 6)
        rot = Rotation.from_rotvec(poses[:, :3]).as_matrix()
        p_c = np.einsum("nij,nj->ni", rot[self.view], self.b_pts) + poses[self.view, 3:]
        return (pixels(cam, p_c) - self.px).ravel()

    def jacobian(self, x: Array) -> Array:
        """Dense Jacobian of `residuals` by central differences, grouped: one column at a time
        for the intrinsics, and each pose coordinate of every view at once (a view's pose
        touches only its own rows), so 2 (n_free + 6) evaluations instead of 2 (n_free + 6 V)."""
        nf = int(self.free.sum())
        n_views = (len(x) - nf) // 6
        rows = np.repeat(self.view, 2)
        jac = np.zeros((2 * len(self.px), len(x)))
        for j in range(nf + 6):
            cols = [j] if j < nf else list(nf + 6 * np.arange(n_views) + (j - nf))
            h = 1e-6 * np.maximum(1.0, np.abs(x[cols]))
            xp, xm = x.copy(), x.copy()
            xp[cols] += h
            xm[cols] -= h
            d = self.residuals(xp) - self.residuals(xm)
            if j < nf:
                jac[:, j] = d / (2 * h[0])
            else:
                col = nf + 6 * rows + (j - nf)
                jac[np.arange(len(rows)), col] = d / (2 * h[rows])
        return jac


def _problem(
    model: Model,
    width: int,
    height: int,
    fov_deg: float,
    q0: Array,
    free: NDArray[np.bool_],
    corners: Array,
    views: Sequence[BoardView],
) -> _Problem:
    """The least-squares problem of `views` (all their corners)."""
    view_idx = np.concatenate([np.full(len(v.ids), i) for i, v in enumerate(views)])
    b_pts = np.vstack([corners[v.ids] for v in views])
    px = np.vstack([v.px for v in views])
    return _Problem(model, width, height, fov_deg, q0, free, b_pts, px, view_idx.astype(np.int64))


def _solve(prob: _Problem, x0: Array) -> tuple[Array, Array, Array]:
    """Trust-region least squares with an exact (dense) step: on these small, ill-conditioned
    problems the iterative sparse solver stalls (measured: 3,000 evaluations unconverged
    against 52 on the OpenCV tutorial's four views)."""
    res = least_squares(
        prob.residuals,
        x0,
        jac=prob.jacobian,
        method="trf",
        tr_solver="exact",
        x_scale="jac",
        xtol=1e-12,
        ftol=1e-12,
        gtol=1e-12,
        max_nfev=500,
    )
    return res.x, res.fun, res.jac


def _init_views(
    cam: Camera, views: Sequence[BoardView], spec: BoardSpec
) -> tuple[list[int], list[Array], float]:
    """The views whose pose the homography gives, their cTb, and the corners' RMS (px)."""
    corners = spec.corners_b()
    keep, poses, sq = [], [], []
    for i, v in enumerate(views):
        rays = cam.unproject(v.px)
        cTb = pose_from_rays(corners[v.ids, :2], rays)
        if cTb is None:
            continue
        p_c = corners[v.ids] @ cTb[:3, :3].T + cTb[:3, 3]
        d = pixels(cam, p_c) - v.px
        keep.append(i)
        poses.append(cTb)
        sq.append(np.sum(d * d))
    n = sum(len(views[i].px) for i in keep)
    return keep, poses, float(np.sqrt(np.sum(sq) / max(n, 1)))


def initial_camera(
    model: Model,
    views: Sequence[BoardView],
    spec: BoardSpec,
    width: int,
    height: int,
    fov_deg: float,
    focal_px: float | None,
) -> Camera:
    """Starting intrinsics: the principal point at the image centre, no distortion, and the
    focal length given, or (pinhole) OpenCV's closed form from the views' homographies, or
    (fisheye) the equidistant focal that puts `fov_deg` on the inscribed circle, refined by a
    1-D search on the views' homography fit."""
    import cv2

    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    if focal_px is not None:
        f = float(focal_px)
    elif model == "pinhole":
        obj = [spec.corners_b()[v.ids].astype(np.float32) for v in views]
        img = [v.px.astype(np.float32) for v in views]
        K = cv2.initCameraMatrix2D(obj, img, (width, height))
        f = float(np.sqrt(K[0, 0] * K[1, 1]))
    else:
        f0 = fisheye_focal_for_fov(width, height, fov_deg, (0.0, 0.0, 0.0, 0.0))
        best = (np.inf, f0)
        for f_try in f0 * 2.0 ** np.linspace(-0.75, 0.75, 19):
            cam = camera_of(
                model, np.array([f_try, f_try, cx, cy, 0, 0, 0, 0, 0]), width, height, fov_deg
            )
            keep, _, rms = _init_views(cam, views, spec)
            if len(keep) >= max(MIN_VIEWS, len(views) // 2) and rms < best[0]:
                best = (rms, f_try)
        f = best[1]
    q = np.array([f, f, cx, cy] + [0.0] * (len(NAMES[model]) - 4))
    return camera_of(model, q, width, height, fov_deg)


def calibrate_intrinsics(
    views: Sequence[BoardView],
    spec: BoardSpec,
    model: Model,
    width: int,
    height: int,
    fov_deg: float = 180.0,
    focal_px: float | None = None,
    fix: Sequence[str] = (),
) -> IntrinsicsFit:
    """Fit `model` to board views of one camera (image `width` x `height` px). `fov_deg` is the
    fisheye's full field of view (its validity limit, from the lens data; unused for the
    pinhole); `focal_px` an optional starting focal length; `fix` names parameters held at their
    starting value (e.g. ("k3",) for a pinhole, ("k3", "k4") for a narrow fisheye)."""
    names = NAMES[model]
    bad = [n for n in fix if n not in names]
    if bad:
        raise CalibrationError(f"fix: {bad[0]!r} is not a {model} parameter (one of {names})")
    views = [v for v in views if len(v.px) >= 4]
    if len(views) < MIN_VIEWS:
        raise CalibrationError(
            f"only {len(views)} image(s) show the board; a calibration needs at least {MIN_VIEWS}"
        )
    cam0 = initial_camera(model, views, spec, width, height, fov_deg, focal_px)
    keep, poses, _ = _init_views(cam0, views, spec)
    if len(keep) < MIN_VIEWS:
        raise CalibrationError(
            f"the board's pose could be found in only {len(keep)} image(s); check the board "
            "definition (squares, sizes, dictionary) and the starting focal length"
        )
    views = [views[i] for i in keep]
    free = np.array([n not in fix for n in names])
    q0 = params_of(cam0)
    corners = spec.corners_b()
    nf = int(free.sum())
    masks = [np.ones(len(v.ids), bool) for v in views]
    for _round in range(MAX_REJECTION_ROUNDS):
        # fit the inlier corners, then test every corner (the rejected ones too) against it
        used = [i for i, m in enumerate(masks) if m.sum() >= 4]
        fit_views = [
            replace(views[i], ids=views[i].ids[masks[i]], px=views[i].px[masks[i]]) for i in used
        ]
        prob = _problem(model, width, height, fov_deg, q0, free, corners, fit_views)
        x0 = np.concatenate([q0[free], *[pack_pose(poses[i]) for i in used]])
        x, r, jac = _solve(prob, x0)
        q0 = q0.copy()
        q0[free] = x[:nf]
        for i, p in zip(used, x[nf:].reshape(-1, 6), strict=True):
            poses[i] = unpack_pose(p)
        norms = np.hypot(r[0::2], r[1::2])
        sigma_axis = float(np.median(norms)) / 1.1774  # Rayleigh median = 1.1774 σ
        threshold = REJECT_SIGMA * max(sigma_axis, 1e-3)
        every = _problem(model, width, height, fov_deg, q0, free, corners, [views[i] for i in used])
        x_all = np.concatenate([q0[free], *[pack_pose(poses[i]) for i in used]])
        r_all = every.residuals(x_all)
        n_all = np.hypot(r_all[0::2], r_all[1::2])
        new_masks = [np.zeros(len(v.ids), bool) for v in views]
        start = 0
        for i in used:
            new_masks[i] = n_all[start : start + len(views[i].ids)] <= threshold
            start += len(views[i].ids)
        if all(np.array_equal(m, k) for m, k in zip(masks, new_masks, strict=True)):
            break
        masks = new_masks
    views = fit_views
    poses = [poses[i] for i in used]
    view_idx = prob.view
    rejected = int(sum(len(m) - m.sum() for m in masks))
    cam = camera_of(model, q0, width, height, fov_deg)
    n = len(norms)
    dof = max(2 * n - len(x), 1)
    s2 = float(r @ r) / dof
    try:
        cov = np.linalg.inv(jac.T @ jac) * s2
        sig_free = np.sqrt(np.clip(np.diag(cov)[:nf], 0, None))
    except np.linalg.LinAlgError:
        sig_free = np.full(nf, np.inf)
    sigma = np.full(len(names), np.nan)
    sigma[free] = sig_free
    view_rms = np.array(
        [np.sqrt(np.mean(norms[view_idx == i] ** 2)) for i in range(len(views))], float
    )
    cov_frac, max_theta, cover_warns = coverage(cam, views, np.stack(poses), spec)
    warns = list(cover_warns)
    if not np.all(np.isfinite(sig_free)):
        warns.append("some parameters are not determined by these views (σ is infinite)")
    elif free[0] and sigma[0] > 0.01 * q0[0]:
        warns.append(
            f"the focal length is determined to {100 * sigma[0] / q0[0]:.1f} % only: add views"
        )
    return IntrinsicsFit(
        camera=cam,
        names=names,
        sigma=sigma,
        rms_px=float(np.sqrt(np.mean(norms**2))),
        view_rms_px=view_rms,
        sources=tuple(v.source for v in views),
        cTb=np.stack(poses),
        n_points=n,
        n_rejected=rejected,
        coverage=cov_frac,
        max_theta_deg=max_theta,
        warnings=tuple(warns),
    )


def coverage(
    cam: Camera, views: Sequence[BoardView], cTb: Array, spec: BoardSpec
) -> tuple[float, float, tuple[str, ...]]:
    """How well the views cover the camera: the fraction of COVERAGE_CELLS² image cells holding
    a corner (for the fisheye, of the cells inside its image circle), the largest off-axis angle
    of a corner (deg), and warnings: few views, corners far from the image's edges or the
    fisheye's field edge, boards all nearly facing the camera (the focal length is then poorly
    separated from the distance)."""
    px = np.vstack([v.px for v in views])
    cells_u = np.clip((px[:, 0] + 0.5) / cam.width * COVERAGE_CELLS, 0, COVERAGE_CELLS - 1)
    cells_v = np.clip((px[:, 1] + 0.5) / cam.height * COVERAGE_CELLS, 0, COVERAGE_CELLS - 1)
    hit = np.zeros((COVERAGE_CELLS, COVERAGE_CELLS), bool)
    hit[cells_v.astype(int), cells_u.astype(int)] = True
    centres = (np.arange(COVERAGE_CELLS) + 0.5) / COVERAGE_CELLS
    cu, cv = np.meshgrid(centres * cam.width - 0.5, centres * cam.height - 0.5)
    usable = np.ones_like(hit)
    rays = cam.unproject(px)
    theta = np.degrees(np.arctan2(np.hypot(rays[:, 0], rays[:, 1]), rays[:, 2]))
    warns = []
    if isinstance(cam, FisheyeCamera):
        edge = float(cam.distort_theta(cam.max_theta))
        ru = (cu - cam.cx) / (cam.fx * edge)
        rv = (cv - cam.cy) / (cam.fy * edge)
        usable = np.hypot(ru, rv) <= 1.0
        half = cam.fov_deg / 2
        if theta.max() < half - 10.0:
            warns.append(
                f"corners reach {theta.max():.0f} deg off-axis; the distortion up to the field "
                f"edge ({half:.0f} deg) is extrapolated: add views near the image circle's rim"
            )
    frac = float(hit[usable].mean()) if usable.any() else 0.0
    if frac < 0.5:
        warns.append(
            f"corners cover {100 * frac:.0f} % of the image; the distortion far from them is "
            "extrapolated: add views with the board near the edges and corners"
        )
    if len(views) < WARN_VIEWS:
        warns.append(f"only {len(views)} views; {WARN_VIEWS} or more give reliable σ")
    normal_c = cTb[:, :3, 2]  # board z in the camera frame
    to_board = cTb[:, :3, 3] / np.linalg.norm(cTb[:, :3, 3], axis=1, keepdims=True)
    tilt = np.degrees(np.arccos(np.clip(np.abs(np.einsum("ij,ij->i", normal_c, to_board)), 0, 1)))
    if isinstance(cam, PinholeCamera) and tilt.max() < 20.0:
        warns.append(
            f"every board faces the camera within {tilt.max():.0f} deg; tilt the board "
            "(30-45 deg) in some views so the focal length is determined"
        )
    return frac, float(theta.max()), tuple(warns)
