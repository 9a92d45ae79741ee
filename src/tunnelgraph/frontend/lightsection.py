"""Light-section triangulation: measurement-camera laser pixels -> cross-section points.

Each laser pixel is unprojected through the (assumed) fisheye model into a ray from the camera
centre and intersected with the (assumed) laser plane n . x = d; points are in the
measurement-camera frame P (OpenCV axes), metres. Spurious pixels (lamps, reflections) become
points off the ring and are removed by a running-median test on the ring radius.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from typing import cast

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import convolve1d, median_filter
from scipy.signal import savgol_coeffs

from ..cameras import FisheyeCamera
from ..records import LaserPlane

Array = NDArray[np.float64]
Mask = NDArray[np.bool_]


@dataclass(frozen=True)
class LightSectionSettings:
    """Parameters of the triangulation and the spurious-point filter."""

    max_range_m: float = 30.0  # points farther from the camera are rejected (m)
    min_ray_plane_cos: float = 1e-3  # reject rays (nearly) parallel to the laser plane
    median_window: int = 15  # neighbours along the ring for the running median
    max_radius_dev_m: float = 0.15  # allowed deviation from the running median radius (m)
    smooth_window: int = 9  # Savitzky-Golay window along the ring (points); 0 = off


@dataclass(frozen=True)
class CrossSection:
    """One frame's cross-section: points `p_y` (n, 3) in the measurement-camera frame (m),
    the index of each into the frame's pixel list, and the ring angle used to order them."""

    p_y: Array
    pixel_index: NDArray[np.int64]
    phi: Array  # ring angle (rad) about the laser axis, ascending
    n_pixels: int

    @property
    def n(self) -> int:
        return int(self.p_y.shape[0])


def plane_basis(plane: LaserPlane) -> tuple[Array, Array, Array]:
    """(n, e1, e2): the plane normal and an orthonormal in-plane basis in the camera frame."""
    n = np.asarray(plane.normal, dtype=float)
    e1 = np.cross([0.0, 1.0, 0.0], n)
    e1 /= np.linalg.norm(e1)
    return n, e1, np.cross(n, e1)


def triangulate(
    px: NDArray, camera: FisheyeCamera, plane: LaserPlane, settings: LightSectionSettings
) -> tuple[Array, Mask]:
    """Points (n, 3) where the pixels' rays meet the laser plane, and a validity mask."""
    rays = camera.unproject(np.asarray(px, dtype=float))
    n = np.asarray(plane.normal, dtype=float)
    cos = rays @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        t = plane.offset / cos
    ok = (cos * np.sign(plane.offset) > settings.min_ray_plane_cos) & (t > 0)
    ok &= t < settings.max_range_m
    pts = rays * np.where(ok, t, 0.0)[:, None]
    return pts, ok


def ring_inliers(phi: Array, radius: Array, settings: LightSectionSettings) -> Mask:
    """Running-median test along the ring (points sorted by phi, circular window)."""
    n = radius.size
    if n < 5:
        return np.ones(n, dtype=bool)
    w = min(settings.median_window, n - (1 - n % 2))
    med = median_filter(radius, size=max(w, 1), mode="wrap")
    return np.abs(radius - med) <= settings.max_radius_dev_m


def cross_section(
    px: NDArray, camera: FisheyeCamera, plane: LaserPlane, settings: LightSectionSettings
) -> CrossSection:
    """Triangulate one frame's laser pixels and drop spurious points; sorted by ring angle."""
    px = np.asarray(px, dtype=float).reshape(-1, 2)
    pts, ok = triangulate(px, camera, plane, settings)
    idx = np.flatnonzero(ok)
    pts = pts[idx]
    _, e1, e2 = plane_basis(plane)
    phi = np.arctan2(pts @ e2, pts @ e1)
    order = np.argsort(phi, kind="stable")
    idx, pts, phi = idx[order], pts[order], phi[order]
    radius = np.hypot(pts @ e1, pts @ e2)
    keep = ring_inliers(phi, radius, settings)
    pts, idx, phi, radius = pts[keep], idx[keep], phi[keep], radius[keep]
    if settings.smooth_window > 2 and radius.size > 2 * settings.smooth_window:
        pts = smooth_ring(pts, phi, plane, settings.smooth_window)
    return CrossSection(pts, idx.astype(np.int64), phi, int(px.shape[0]))


def section_jacobian(
    px: NDArray,
    cs: CrossSection,
    camera: FisheyeCamera,
    plane: LaserPlane,
    settings: LightSectionSettings,
) -> Array:
    """(4, n, 3): how the points of `cs` (made from pixels `px` by `cross_section`) move per
    unit of each of the fisheye's intrinsics (`cameras.FISHEYE_PARAMETERS`: relative focal
    length, principal point x and y in px, k1), analytically: the rays' derivatives through
    the fisheye model, then through the ray-plane intersection p = ray d / (n . ray). The
    points' smoothing along the ring (a quadratic Savitzky-Golay filter over a few degrees)
    is left out: it passes these fields, smooth around the ring, nearly unchanged (0.3 % at
    the floor's corners, tests/frontend/test_lightsection.py)."""
    px = np.asarray(px, dtype=float).reshape(-1, 2)[cs.pixel_index]
    ray, dray = camera.unproject_jacobian(px)  # (n, 3), (4, n, 3)
    n = np.asarray(plane.normal, dtype=float)
    cos = ray @ n
    t = plane.offset / cos
    return cast(Array, t[None, :, None] * (dray - ray[None] * ((dray @ n) / cos[None])[:, :, None]))


@cache
def _savgol_rows(w: int) -> Array:
    """(w, w): row i gives the value at position i of the quadratic least-squares fit to a
    window of w points (row w // 2 is the Savitzky-Golay smoothing kernel, reversed for
    convolution; it is symmetric)."""
    return np.stack([savgol_coeffs(w, 2, pos=i, use="dot") for i in range(w)])


def _savgol_quadratic(x: Array, w: int) -> Array:
    """scipy's `savgol_filter(x, w, 2, axis=0, mode="interp")` for x (n >= w, d): the
    quadratic fit over each window of w points, evaluated at its centre; the first and last
    w // 2 points take the values of the fit to the first and last windows. The fit is linear
    in x, so both are fixed (w, w) weights (`_savgol_rows`, computed once per w) instead of a
    polynomial fit per call."""
    rows, h = _savgol_rows(w), w // 2
    y = convolve1d(x, rows[h], axis=0, mode="constant")
    y[:h] = rows[:h] @ x[:w]
    y[-h:] = rows[w - h :] @ x[-w:]
    return cast(Array, y)


def smooth_ring(pts: Array, phi: Array, plane: LaserPlane, window: int, gap: float = 4.0) -> Array:
    """Denoise a cross-section along the ring: quadratic Savitzky-Golay fit of the in-plane
    coordinates over `window` neighbouring points, run separately on each stretch between gaps
    (a gap: a step in ring angle over `gap` x the median step). Quadratic local fits keep
    straight walls and circular arches unbiased; corners are rounded only over the window."""
    n_vec, e1, e2 = plane_basis(plane)
    uv = np.stack([pts @ e1, pts @ e2], axis=1)
    dphi = np.diff(phi)
    cuts = np.flatnonzero(dphi > gap * np.median(dphi)) + 1
    closed = (2 * np.pi - (phi[-1] - phi[0])) <= gap * np.median(dphi)
    w = window if window % 2 else window + 1
    out = uv.copy()
    if closed and cuts.size == 0:
        # One closed loop: pad circularly.
        pad = np.concatenate([uv[-w:], uv, uv[:w]])
        out = _savgol_quadratic(pad, w)[w:-w]
    else:
        if closed:  # join the stretch across -pi/pi
            roll = cuts[-1]
            uv_r = np.roll(uv, -roll, axis=0)
            cuts_r = np.concatenate([cuts[:-1] + (uv.shape[0] - roll), [uv.shape[0] - roll]])
            cuts_r = np.sort(np.mod(cuts_r, uv.shape[0]))
            cuts_r = cuts_r[cuts_r > 0]
        else:
            roll, uv_r, cuts_r = 0, uv, cuts
        parts = np.split(np.arange(uv.shape[0]), cuts_r)
        sm = uv_r.copy()
        for p in parts:
            if p.size >= w:
                sm[p] = _savgol_quadratic(uv_r[p], w)
        out = np.roll(sm, roll, axis=0)
    return plane.offset * n_vec + out[:, :1] * e1 + out[:, 1:] * e2
