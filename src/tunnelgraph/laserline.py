"""Sub-pixel laser-line centres from camera frames (issue 7, first part: extraction only).

The ring laser is a closed curve in both cameras, around a known point (the fisheye's principal
point; the ring's projected centre in the registration camera). Two estimators of the line
centre across the line, both on grey images (float, any scale):
- `radial_centres`: grey barycentre of the background-subtracted profile along rays from that
  point, one centre per ray (the classic light-section estimator; unbiased for a symmetric
  cross-profile, including a saturated flat top);
- `steger_centres`: Steger's curvilinear-structure detector: Gaussian derivatives, the Hessian's
  strongest negative curvature gives the line normal n, and the second-order Taylor step along
  n to the ridge gives the sub-pixel centre; one centre per ridge pixel.
`blink_difference` subtracts a laser-off frame from a laser-on frame (the paper's Raspberry Pi
blinks the laser), which removes lamps and lit lining that do not blink.

Not yet (issue 7): rendering frames in the simulator, the front-end on media, camera sync.
Pixel convention: (u, v) = (column, row), pixel centres at integers (as `cameras.py`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import TunnelgraphError

Array = NDArray[np.float64]


@dataclass(frozen=True)
class LineCentres:
    """Sub-pixel centres (N, 2) (u, v) with their peak strength (N,) (image units)."""

    uv: Array
    strength: Array


def _grey(img: ArrayLike, name: str) -> Array:
    a = np.asarray(img, dtype=np.float64)
    if a.ndim != 2 or a.shape[0] < 3 or a.shape[1] < 3:
        raise TunnelgraphError(f"{name}: expected a 2-D grey image, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise TunnelgraphError(f"{name}: contains NaN or inf")
    return a


def blink_difference(on: ArrayLike, off: ArrayLike) -> Array:
    """Laser-on minus laser-off frame, negative values clipped to 0."""
    a, b = _grey(on, "on"), _grey(off, "off")
    if a.shape != b.shape:
        raise TunnelgraphError(f"blink_difference: shapes differ, {a.shape} and {b.shape}")
    return np.clip(a - b, 0.0, None)


def radial_centres(
    img: ArrayLike,
    centre: ArrayLike,
    r_min: float,
    r_max: float,
    n_rays: int = 720,
    threshold: float = 20.0,
    half_window: float = 10.0,
    step: float = 0.5,
) -> LineCentres:
    """One line centre per ray from `centre` (u, v) between radii r_min and r_max (px).

    Along each ray the image is sampled every `step` px (bilinear) and its median (the
    background) subtracted; the strongest sample above `threshold` is the peak, and the centre
    is the barycentre of the contiguous run of samples above `threshold` around it (unbiased
    for a symmetric cross-profile, a saturated flat top included). Rays with no sample above
    the threshold, or whose run is wider than 2 `half_window` px (a blob, not a line), give no
    centre."""
    from scipy.ndimage import map_coordinates

    a = _grey(img, "img")
    c = np.asarray(centre, float).reshape(2)
    if not 0 <= r_min < r_max:
        raise TunnelgraphError(f"radial_centres: need 0 <= r_min < r_max, got {r_min}, {r_max}")
    phi = 2 * np.pi * np.arange(n_rays) / n_rays
    r = np.arange(r_min, r_max, step)
    u = c[0] + np.cos(phi)[:, None] * r[None, :]
    v = c[1] + np.sin(phi)[:, None] * r[None, :]
    prof = map_coordinates(a, [v.ravel(), u.ravel()], order=1, mode="constant", cval=np.nan)
    prof = prof.reshape(n_rays, r.size)
    bg = np.nanmedian(np.where(np.isfinite(prof), prof, np.nan), axis=1)  # all-NaN rays: NaN
    p = np.nan_to_num(prof - np.nan_to_num(bg, nan=0.0)[:, None], nan=0.0)
    k = np.argmax(p, axis=1)
    rows = np.arange(n_rays)
    peak = p[rows, k]
    ok = np.isfinite(bg) & (peak > threshold)
    # the contiguous run above the threshold around the peak (a saturated top is flat, so no
    # fixed window around one peak sample is centred), capped at +-half_window around the peak
    j = np.arange(r.size)
    below = p <= threshold
    left = np.maximum.accumulate(np.where(below, j, -1), axis=1)[rows, k]
    right = np.minimum.accumulate(np.where(below, j, r.size)[:, ::-1], axis=1)[:, ::-1][rows, k]
    run = (j[None, :] > left[:, None]) & (j[None, :] < right[:, None])
    w = np.where(run, p, 0.0)
    sw = w.sum(axis=1)
    rc = (w * r[None, :]).sum(axis=1) / np.where(sw > 0, sw, 1.0)
    ok &= (sw > 0) & ((right - left) * step <= 2 * half_window + 2 * step)
    uv = np.stack([c[0] + np.cos(phi) * rc, c[1] + np.sin(phi) * rc], axis=1)
    return LineCentres(uv[ok], peak[ok])


def steger_centres(img: ArrayLike, sigma: float, threshold: float) -> LineCentres:
    """Ridge centres of bright lines (Steger 1998). `sigma` (px): Gaussian scale, about the
    line's half-width / sqrt(3); `threshold`: minimum of -(second derivative across the line),
    in image units / px^2, at scale sigma.

    Per pixel: derivatives r_u, r_v, r_uu, r_uv, r_vv of the smoothed image; n = eigenvector of
    the Hessian with the most negative eigenvalue; t = -(r . n) / (n^T H n); the pixel is a
    centre when that eigenvalue < -threshold and the step t n stays inside the pixel
    (|t n_u|, |t n_v| <= 0.5); the centre is the pixel plus t n."""
    from scipy.ndimage import gaussian_filter

    a = _grey(img, "img")
    if sigma <= 0:
        raise TunnelgraphError(f"steger_centres: sigma must be > 0, got {sigma}")
    d = {o: gaussian_filter(a, sigma, order=o) for o in ((0, 1), (1, 0), (0, 2), (1, 1), (2, 0))}
    ru, rv = d[(0, 1)], d[(1, 0)]  # order is (rows = v, columns = u)
    ruu, ruv, rvv = d[(0, 2)], d[(1, 1)], d[(2, 0)]
    # eigen-decomposition of [[ruu, ruv], [ruv, rvv]]: the smaller eigenvalue and its vector
    tr, det = ruu + rvv, ruu * rvv - ruv**2
    lam = 0.5 * tr - np.sqrt(np.maximum(0.25 * tr**2 - det, 0.0))
    nu, nv = ruv, lam - ruu  # (H - lam I) n = 0
    alt = np.abs(ruv) < 1e-12  # diagonal Hessian: the axis with the smaller entry
    nu = np.where(alt, (ruu <= rvv).astype(float), nu)
    nv = np.where(alt, (ruu > rvv).astype(float), nv)
    norm = np.hypot(nu, nv)
    norm = np.where(norm > 0, norm, 1.0)
    nu, nv = nu / norm, nv / norm
    curv = ruu * nu**2 + 2 * ruv * nu * nv + rvv * nv**2
    t = -(ru * nu + rv * nv) / np.where(curv != 0, curv, -1e-300)
    ok = (lam < -threshold) & (np.abs(t * nu) <= 0.5) & (np.abs(t * nv) <= 0.5)
    vv, uu = np.nonzero(ok)
    uv = np.stack([uu + (t * nu)[ok], vv + (t * nv)[ok]], axis=1)
    return LineCentres(uv, -lam[ok])
