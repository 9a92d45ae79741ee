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
from typing import cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import TunnelgraphError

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


# --- colour frames ---


@dataclass(frozen=True)
class LineSettings:
    """Laser-line extraction from colour frames (see `laser_centres`)."""

    method: str = "barycentre"  # or "steger"
    rays: int = 720
    min_score_dn: float = 12.0
    min_area_px: int = 6
    max_width_px: float = 12.0


def laser_score(bgr: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """The colour test: G - max(R, B) (saturating at 0), high only on green light. Grey lining,
    white or warm lamps and black-and-white markers score ~0."""
    import cv2

    b, g, r = cv2.split(bgr)
    return cast(NDArray[np.uint8], cv2.subtract(g, cv2.max(r, b)))


def line_mask(score: NDArray[np.uint8], s: LineSettings) -> NDArray[np.bool_]:
    """`line_and_blobs`' line pixels."""
    return line_and_blobs(score, s)[0]


def line_and_blobs(
    score: NDArray[np.uint8], s: LineSettings
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Pixels of the line-like parts of score > min_score_dn, and of the blobs cut out.

    Blobs (green signs, a reflection) are cut out first: pixels farther than max_width_px / 2
    from the background are blob cores, and the cores grown by that distance are removed, so a
    line touching a blob loses only the blob's footprint. Of the connected components left,
    those smaller than min_area_px (noise) or less than three times longer (bounding box) than
    wide (twice their largest distance to the background) are dropped."""
    mask, blob = _line_and_blobs(score, s)
    if blob is None:
        return mask.view(bool), np.zeros(score.shape, bool)
    return mask.view(bool), _full_size(blob, score.shape).view(bool)


def _full_size(blob: NDArray[np.uint8], shape: tuple[int, ...]) -> NDArray[np.uint8]:
    """A blob mask at the analysis scale (`_line_and_blobs`) at the frame's size."""
    f = shape[0] // blob.shape[0]
    return np.repeat(np.repeat(blob, f, axis=0), f, axis=1)[: shape[0], : shape[1]]


def _line_and_blobs(
    score: NDArray[np.uint8], s: LineSettings
) -> tuple[NDArray[np.uint8], NDArray[np.uint8] | None]:
    """`line_and_blobs` as 0/1 uint8 images, the blobs at the analysis scale (full, or half
    for frames of 2 Mpx or more: `_blob_at`; None when there are none). Full-frame passes
    are OpenCV's and per-pixel work is done on the thresholded pixels only; frames of 2 Mpx or
    more are analysed (distances, components) on a 2x2 max-pooled mask, which is 4x cheaper
    and changes widths and lengths by at most a pixel."""
    import cv2

    h, w = score.shape
    out = np.zeros((h, w), np.uint8)
    _, m = cv2.threshold(score, s.min_score_dn, 1, cv2.THRESH_BINARY)
    pts = cv2.findNonZero(m)
    if pts is None:
        return out, None
    pts = pts.reshape(-1, 2)
    uu, vv = pts[:, 0], pts[:, 1]
    f = 2 if h * w >= 2_000_000 else 1
    if f == 2:  # max-pool 2x2 (odd sizes padded by one)
        mp = cv2.copyMakeBorder(m, 0, h % 2, 0, w % 2, cv2.BORDER_CONSTANT, value=0)
        mc = np.ascontiguousarray(
            cv2.dilate(mp, np.ones((2, 2), np.uint8), anchor=(0, 0))[::2, ::2]
        )
    else:
        mc = m
    uc, vc = uu // f, vv // f
    dt = cv2.distanceTransform(mc, cv2.DIST_L2, 3)
    half = 0.5 * s.max_width_px / f + 0.5 * (f - 1)  # pooling widens a line by <= 1 px
    _, core = cv2.threshold(dt, half, 1, cv2.THRESH_BINARY)
    blob_c: NDArray[np.uint8] | None = None
    if cv2.countNonZero(core):
        k = 2 * int(np.ceil(half)) + 3
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
        blob_c = cast(NDArray[np.uint8], cv2.dilate(core.astype(np.uint8), kernel))
        mc = cv2.subtract(mc, blob_c)
    n, lab, st, _ = cv2.connectedComponentsWithStats(mc, connectivity=8)
    lab_p = lab[vc, uc]  # 0 for pixels cut out with a blob
    # each component's largest distance to the background (on the pooled pixels)
    cc = cv2.findNonZero(mc)
    width = np.zeros(n)
    if cc is not None:
        cc = cc.reshape(-1, 2)
        lab_c = lab[cc[:, 1], cc[:, 0]]
        d_c = dt[cc[:, 1], cc[:, 0]]
        order = np.argsort(lab_c, kind="stable")
        starts = np.flatnonzero(np.r_[True, np.diff(lab_c[order]) != 0])
        width[lab_c[order][starts]] = np.maximum.reduceat(d_c[order], starts)
    width = 2.0 * f * np.maximum(width - 0.5 * (f - 1), 0.5)
    area = st[:, cv2.CC_STAT_AREA] * f * f
    length = np.maximum(st[:, cv2.CC_STAT_WIDTH], st[:, cv2.CC_STAT_HEIGHT]) * f
    keep = (area >= s.min_area_px) & (length >= 3.0 * width)
    keep[0] = False
    kp = keep[lab_p]
    out[vv[kp], uu[kp]] = 1
    return out, blob_c


def polar_centres(
    uv: ArrayLike,
    weight: ArrayLike,
    centre: ArrayLike,
    n_rays: int = 720,
    max_spread_px: float = 4.0,
) -> LineCentres:
    """One line centre per angular bin of `n_rays` around `centre` (u, v): the barycentre of
    the bin's line pixels uv (N, 2) weighted by `weight` (N,) (the score). It uses the line's
    pixels only (no resampling, so its cost is the line's length, not the frame's size). A bin
    whose pixels spread more than `max_spread_px` along the bin's ray (weighted RMS about
    their mean radius: across the line for a ring around the centre) holds two crossings or a
    blob and gives no centre."""
    p = np.asarray(uv, float).reshape(-1, 2)
    w = np.asarray(weight, float).reshape(-1)
    c = np.asarray(centre, float).reshape(2)
    if p.shape[0] == 0:
        return LineCentres(np.zeros((0, 2)), np.zeros(0))
    du, dv = p[:, 0] - c[0], p[:, 1] - c[1]
    b = (np.floor(np.mod(np.arctan2(dv, du), 2 * np.pi) / (2 * np.pi) * n_rays)).astype(int)
    b = np.minimum(b, n_rays - 1)
    rho = np.hypot(du, dv)
    sw = np.bincount(b, w, n_rays)
    ok = sw > 0
    inv = 1.0 / np.where(ok, sw, 1.0)
    cu = np.bincount(b, w * p[:, 0], n_rays) * inv
    cv = np.bincount(b, w * p[:, 1], n_rays) * inv
    mean_r = np.bincount(b, w * rho, n_rays) * inv
    var = np.bincount(b, w * rho * rho, n_rays) * inv - mean_r**2
    ok &= var <= max_spread_px**2
    peak = sw / np.maximum(np.bincount(b, None, n_rays), 1)
    return LineCentres(np.stack([cu, cv], axis=1)[ok], peak[ok])


def laser_centres(
    bgr: NDArray[np.uint8],
    s: LineSettings,
    centre: ArrayLike | None = None,
    r_range: tuple[float, float] | None = None,
    background: NDArray[np.uint8] | None = None,
) -> LineCentres:
    """Sub-pixel laser centres (N, 2) of one colour frame (BGR uint8).

    Colour test (`laser_score`), minus the score of a laser-off frame when `background` is
    given (the blink pair: static green light, a cable or a sign, cancels), blob cutting and
    filtering (`line_and_blobs`), grown by 2 px so that the line's flanks count; then the
    centre across the line: the score barycentre in `rays` angular bins around `centre`
    (default: the score-weighted centroid of the line pixels, inside the ring;
    `polar_centres`), or Steger's detector. Pixels outside the radii `r_range` about the
    centre are ignored."""
    import cv2

    if bgr.ndim != 3 or bgr.shape[2] != 3:
        raise TunnelgraphError(
            f"laser_centres: expected an (H, W, 3) colour frame, got {bgr.shape}"
        )
    score = laser_score(bgr)
    if background is not None:
        if background.shape != score.shape:
            raise TunnelgraphError(
                f"laser_centres: background {background.shape} and frame {score.shape} differ"
            )
        score = cast(NDArray[np.uint8], cv2.subtract(score, background))
    return centres_from_score(score, s, centre, r_range)


def centres_from_score(
    score: NDArray[np.uint8],
    s: LineSettings,
    centre: ArrayLike | None = None,
    r_range: tuple[float, float] | None = None,
) -> LineCentres:
    """`laser_centres` on a score image (uint8)."""
    import cv2

    mask, blob = _line_and_blobs(score, s)
    grown = cv2.dilate(mask, np.ones((5, 5), np.uint8))
    if s.method == "steger":
        if blob is not None:
            grown = cv2.subtract(grown, np.ascontiguousarray(_full_size(blob, score.shape)))
        img = np.where(grown > 0, score, 0).astype(np.float64)
        res = steger_centres(img, sigma=1.2, threshold=2.0)
        iv = np.round(res.uv).astype(int)
        keep = mask[iv[:, 1], iv[:, 0]] > 0 if len(iv) else np.zeros(0, bool)
        return LineCentres(res.uv[keep], res.strength[keep])
    pts = cv2.findNonZero(grown)
    if pts is None:
        return LineCentres(np.zeros((0, 2)), np.zeros(0))
    uv = pts.reshape(-1, 2)
    if blob is not None:  # the line's flanks stop at a blob
        f = score.shape[0] // blob.shape[0]
        uv = uv[blob[uv[:, 1] // f, uv[:, 0] // f] == 0]
    w = score[uv[:, 1], uv[:, 0]].astype(np.float64)
    uv = uv.astype(np.float64)
    if centre is None:
        centre = (w @ uv) / max(float(w.sum()), 1e-9)
    c = np.asarray(centre, float)
    if r_range is not None:
        r2 = np.sum((uv - c) ** 2, axis=1)
        keep = (r2 >= r_range[0] ** 2) & (r2 <= r_range[1] ** 2)
        uv, w = uv[keep], w[keep]
    if len(uv) == 0:
        return LineCentres(np.zeros((0, 2)), np.zeros(0))
    # bins at least 2 px wide along the line: a narrower wedge holds too few pixel centres
    # to be symmetric about the line (0.2-0.5 px errors on an 80 px ring at 720 bins)
    r_med = float(np.median(np.hypot(uv[:, 0] - c[0], uv[:, 1] - c[1])))
    n = int(max(8, min(s.rays, np.floor(2 * np.pi * r_med / 2.0))))
    return polar_centres(uv, w, c, n)
