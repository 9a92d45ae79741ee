"""Camera models: OpenCV fisheye (Kannala-Brandt) and pinhole with radial-tangential distortion.

Camera frame: OpenCV convention, x right, y down, z forward (optical axis). Pixels: (u, v) with
the origin at the centre of the top-left pixel. `project` returns pixels and a validity mask
(in front / inside the field of view, inside the image); `unproject` returns unit rays.
Both models are pure numpy, vectorised over points, and exact inverses of each other inside
their valid domain (tested to 1e-9).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]
Mask = NDArray[np.bool_]


@dataclass(frozen=True)
class FisheyeCamera:
    """OpenCV fisheye model:
    theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8),
    pixel = (fx theta_d x / r + cx, fy theta_d y / r + cy) with theta the angle from the axis.

    Angles are computed with atan2, so fields of view beyond 180 deg (the SP360's 235 deg) work.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    k: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    fov_deg: float = 235.0

    @property
    def max_theta(self) -> float:
        return np.deg2rad(self.fov_deg) / 2.0

    def distort_theta(self, theta: ArrayLike) -> Array:
        t = np.asarray(theta, dtype=float)
        t2 = t * t
        k1, k2, k3, k4 = self.k
        return t * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))

    def undistort_theta(self, theta_d: ArrayLike) -> Array:
        """Invert `distort_theta` by Newton's method (monotonic inside the field of view)."""
        td = np.asarray(theta_d, dtype=float)
        t = td.copy()
        k1, k2, k3, k4 = self.k
        for _ in range(30):
            t2 = t * t
            f = t * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) - td
            df = 1.0 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
            step = f / df
            t = t - step
            if np.all(np.abs(step) < 1e-15):
                break
        return t

    def project(self, pts: ArrayLike) -> tuple[Array, Mask]:
        """Pixels (N, 2) of camera-frame points (N, 3) and a mask of those inside FOV and image."""
        p = np.asarray(pts, dtype=float).reshape(-1, 3)
        r = np.hypot(p[:, 0], p[:, 1])
        theta = np.arctan2(r, p[:, 2])
        td = self.distort_theta(theta)
        safe = np.where(r > 0, r, 1.0)
        uv = np.stack(
            [self.fx * td * p[:, 0] / safe + self.cx, self.fy * td * p[:, 1] / safe + self.cy],
            axis=1,
        )
        ok = (theta <= self.max_theta) & in_image(uv, self.width, self.height)
        return uv, ok

    def unproject(self, uv: ArrayLike) -> Array:
        """Unit rays (N, 3) in the camera frame from pixels (N, 2)."""
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        mx = (uv[:, 0] - self.cx) / self.fx
        my = (uv[:, 1] - self.cy) / self.fy
        td = np.hypot(mx, my)
        theta = self.undistort_theta(td)
        safe = np.where(td > 0, td, 1.0)
        s = np.sin(theta) / safe
        return np.stack([mx * s, my * s, np.cos(theta)], axis=1)

    def unproject_jacobian(self, uv: ArrayLike) -> tuple[Array, Array]:
        """Unit rays (N, 3) of pixels (N, 2) and their derivatives (4, N, 3) by the intrinsics
        `FISHEYE_PARAMETERS` (relative focal, cx px, cy px, k1; `fisheye_with`'s moves), the
        pixels held: m = ((u - cx) / fx, (v - cy) / fy), theta_d = |m|, theta = the
        distortion's inverse, ray = (sin(theta) m / theta_d, cos(theta))."""
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        m = np.stack([(uv[:, 0] - self.cx) / self.fx, (uv[:, 1] - self.cy) / self.fy], axis=1)
        td = np.hypot(m[:, 0], m[:, 1])
        theta = self.undistort_theta(td)
        safe = np.where(td > 0, td, 1.0)
        e = m / safe[:, None]
        t2 = theta * theta
        k1, k2, k3, k4 = self.k
        fprime = 1.0 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
        dm = np.zeros((4, m.shape[0], 2))
        dm[0] = -m  # fx, fy times (1 + d)
        dm[1, :, 0] = -1.0 / self.fx
        dm[2, :, 1] = -1.0 / self.fy
        dtd = np.einsum("kni,ni->kn", dm, e)
        de = (dm - e[None] * dtd[:, :, None]) / safe[None, :, None]
        dtheta = dtd / fprime
        dtheta[3] = -(theta**3) / fprime  # k1, theta_d held
        st, ct = np.sin(theta), np.cos(theta)
        ray = np.stack([e[:, 0] * st, e[:, 1] * st, ct], axis=1)
        dray = np.zeros((4, m.shape[0], 3))
        dray[:, :, :2] = de * st[None, :, None] + e[None] * (ct * dtheta)[:, :, None]
        dray[:, :, 2] = -st * dtheta
        return ray, dray


# The fisheye's intrinsics the graph can refine (`fisheye_with`): focal length (relative,
# fx and fy together), principal point (px), first distortion coefficient.
FISHEYE_PARAMETERS = ("focal", "cx", "cy", "k1")
FISHEYE_UNITS = ("relative", "px", "px", "1")


def fisheye_with(camera: FisheyeCamera, dc: ArrayLike) -> FisheyeCamera:
    """`camera` with its intrinsics moved by dc (`FISHEYE_PARAMETERS` order): fx, fy times
    1 + dc[0], the principal point by (dc[1], dc[2]) px, k1 by dc[3]."""
    from dataclasses import replace

    d = np.asarray(dc, dtype=float).reshape(4)
    k = (camera.k[0] + float(d[3]), *camera.k[1:])
    return replace(
        camera,
        fx=camera.fx * (1.0 + float(d[0])),
        fy=camera.fy * (1.0 + float(d[0])),
        cx=camera.cx + float(d[1]),
        cy=camera.cy + float(d[2]),
        k=k,
    )


def compose_fisheye(a: ArrayLike, b: ArrayLike) -> Array:
    """The correction c with `fisheye_with(fisheye_with(cam, a), b) == fisheye_with(cam, c)`
    (`FISHEYE_PARAMETERS` order): the relative focals multiply, the rest add."""
    x = np.asarray(a, dtype=float).reshape(4)
    y = np.asarray(b, dtype=float).reshape(4)
    return np.r_[(1.0 + x[0]) * (1.0 + y[0]) - 1.0, x[1:] + y[1:]]


def invert_fisheye(a: ArrayLike) -> Array:
    """The correction that undoes `a`: `compose_fisheye(a, invert_fisheye(a)) == 0`."""
    x = np.asarray(a, dtype=float).reshape(4)
    return np.r_[-x[0] / (1.0 + x[0]), -x[1:]]


@dataclass(frozen=True)
class PinholeCamera:
    """OpenCV pinhole model with distortion (k1, k2, p1, p2, k3) on the normalised plane z = 1."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)

    @cached_property
    def max_radius(self) -> float:
        """Largest normalised radius where the distortion is still monotonic and the image ends.

        Points beyond it are rejected by `project` so that a distortion polynomial folding back
        can never place an out-of-view point inside the image.
        """
        corners = np.array(
            [[0, 0], [self.width - 1, 0], [0, self.height - 1], [self.width - 1, self.height - 1]],
            dtype=float,
        )
        xn = self.undistort_normalized(
            np.stack(
                [(corners[:, 0] - self.cx) / self.fx, (corners[:, 1] - self.cy) / self.fy], axis=1
            )
        )
        r_img = float(np.hypot(xn[:, 0], xn[:, 1]).max()) * 1.05
        k1, k2, _, _, k3 = self.dist
        r = np.linspace(0.0, 3.0 * r_img, 3001)
        dr = 1 + 3 * k1 * r**2 + 5 * k2 * r**4 + 7 * k3 * r**6
        bad = np.flatnonzero(dr <= 0.05)
        r_mono = r[bad[0]] if bad.size else np.inf
        return min(r_img, float(r_mono))

    def distort_normalized(self, xy: ArrayLike) -> Array:
        xy = np.asarray(xy, dtype=float)
        x, y = xy[..., 0], xy[..., 1]
        k1, k2, p1, p2, k3 = self.dist
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.stack([xd, yd], axis=-1)

    def undistort_normalized(self, xyd: ArrayLike) -> Array:
        """Invert the distortion by Gauss-Newton with the analytic 2x2 Jacobian."""
        xyd = np.asarray(xyd, dtype=float).reshape(-1, 2)
        xy = xyd.copy()
        k1, k2, p1, p2, k3 = self.dist
        for _ in range(50):
            x, y = xy[:, 0], xy[:, 1]
            r2 = x * x + y * y
            radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dradial = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d radial / d r2
            res = self.distort_normalized(xy) - xyd
            j00 = radial + 2 * x * x * dradial + 2 * p1 * y + 6 * p2 * x
            j01 = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y
            j10 = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y
            j11 = radial + 2 * y * y * dradial + 6 * p1 * y + 2 * p2 * x
            det = j00 * j11 - j01 * j10
            dx = (j11 * res[:, 0] - j01 * res[:, 1]) / det
            dy = (-j10 * res[:, 0] + j00 * res[:, 1]) / det
            xy = xy - np.stack([dx, dy], axis=1)
            if np.all(np.abs(dx) + np.abs(dy) < 1e-15):
                break
        return xy

    def project(self, pts: ArrayLike, min_depth: float = 0.05) -> tuple[Array, Mask]:
        """Pixels (N, 2) of camera-frame points (N, 3) and a mask of those visible in the image."""
        p = np.asarray(pts, dtype=float).reshape(-1, 3)
        z = p[:, 2]
        zs = np.where(np.abs(z) > 1e-12, z, 1e-12)
        xy = p[:, :2] / zs[:, None]
        xyd = self.distort_normalized(xy)
        uv = np.stack([self.fx * xyd[:, 0] + self.cx, self.fy * xyd[:, 1] + self.cy], axis=1)
        ok = (z > min_depth) & (np.hypot(xy[:, 0], xy[:, 1]) <= self.max_radius)
        ok &= in_image(uv, self.width, self.height)
        return uv, ok

    def normalized(self, uv: ArrayLike) -> Array:
        """Undistorted points (N, 2) on the normalised image plane z = 1 (the paper's rays)."""
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        xyd = np.stack([(uv[:, 0] - self.cx) / self.fx, (uv[:, 1] - self.cy) / self.fy], axis=1)
        return self.undistort_normalized(xyd)

    def unproject(self, uv: ArrayLike) -> Array:
        """Unit rays (N, 3) in the camera frame from pixels (N, 2)."""
        xy = self.normalized(uv)
        rays = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def in_image(uv: ArrayLike, width: int, height: int) -> Mask:
    """True where pixel coordinates fall inside a width x height image."""
    uv = np.asarray(uv, dtype=float)
    return (
        np.isfinite(uv).all(axis=-1)
        & (uv[..., 0] >= -0.5)
        & (uv[..., 0] <= width - 0.5)
        & (uv[..., 1] >= -0.5)
        & (uv[..., 1] <= height - 0.5)
    )


def fisheye_focal_for_fov(width: int, height: int, fov_deg: float, k: ArrayLike) -> float:
    """Focal length (px) that puts the edge of the field of view on the image circle."""
    cam = FisheyeCamera(width, height, 1.0, 1.0, 0.0, 0.0, tuple(k), fov_deg)  # type: ignore[arg-type]
    return 0.5 * min(width, height) / float(cam.distort_theta(cam.max_theta))


def pinhole_focal_for_hfov(width: int, hfov_deg: float) -> float:
    """Focal length (px) giving the horizontal field of view `hfov_deg` (ignoring distortion)."""
    return 0.5 * width / np.tan(np.deg2rad(hfov_deg) / 2.0)
