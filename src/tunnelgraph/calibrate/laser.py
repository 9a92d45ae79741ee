"""The laser plane relative to the measurement camera (issue 18 item 3), from images of the
laser line on a planar board whose pose each image gives.

Per image:
1. the board's corners (`boards.detect_board`) and its pose cTb by least squares on their
   reprojection through the calibrated camera (`board_pose`, started from the ray homography);
2. the laser line's sub-pixel centres (Steger's ridge detector on the green-minus-other
   colour score, `frontend.laserline`) inside the board's image;
3. each centre's ray cut with the board's plane: a point of the laser sheet in the camera
   frame; only points inside the board's chessboard area (half a square in from its edge),
   where the printed board is white for 1.5 pixels all around (the board's layout is known:
   where the line's brightness steps, at black squares and marker bits, its centre is biased),
   and on the straight line the sheet draws on the board.
A board with small markers (marker side about half the square) leaves white frames around
them for the line.
Then one plane through every image's points by total least squares, points farther than
4 robust σ dropped and the fit repeated. σ of the plane's tilts and offset by the jackknife
over images (leave one image out), which carries the board-pose errors each image's points
share, not only the scatter of the points; it does not carry the camera calibration's error,
which every image shares (measured: on the quarter-resolution walkthrough the offset error was
0.29 mm against a jackknife σ of 0.06 mm).

The plane is written as the survey format's `laser_plane` (`{x : normal · x = offset}` in the
measurement-camera frame) and as the tilts of the config's calibration model
(normal = Rx(tilt_x) Ry(tilt_y) (0, 0, 1)).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from ..cameras import FisheyeCamera, PinholeCamera
from ..errors import CalibrationError
from .boards import BoardSpec, BoardView
from .intrinsics import pack_pose, pixels, pose_from_rays, unpack_pose

Array = NDArray[np.float64]
Camera = FisheyeCamera | PinholeCamera
MIN_VIEWS = 3  # the jackknife needs at least three images
WARN_VIEWS = 6
REJECT_SIGMA = 4.0
LINE_SIGMA_PX = 1.5  # Steger's scale: about the line's half-width / sqrt(3)
LINE_THRESHOLD = 0.2  # ridge strength kept, as a fraction of the image's strongest ridge
WHITE_REACH_PX = 1.5  # line points kept where the board is white this far (px) around


@dataclass(frozen=True)
class LaserPlaneFit:
    """A laser-plane calibration: the unit normal (camera frame, towards +z) and offset (m),
    the config model's tilts (deg), their σ and the offset's σ (m) by the jackknife over
    images, the points' RMS distance from the plane (m), counts, and warnings."""

    normal: tuple[float, float, float]
    offset_m: float
    tilt_x_deg: float
    tilt_y_deg: float
    sigma_tilt_x_deg: float
    sigma_tilt_y_deg: float
    sigma_offset_m: float
    rms_m: float
    n_points: int
    n_rejected: int
    points_per_view: tuple[int, ...]
    warnings: tuple[str, ...]


def board_pose(cam: Camera, view: BoardView, spec: BoardSpec) -> Array | None:
    """The board's pose cTb (camera <- board) in one image: the ray homography refined by least
    squares on the corners' reprojection (px) through `cam`; None when the corners do not fix it."""
    corners = spec.corners_b()[view.ids]
    start = pose_from_rays(corners[:, :2], cam.unproject(view.px))
    if start is None:
        return None

    def residuals(x: Array) -> Array:
        cTb = unpack_pose(x)
        return (pixels(cam, corners @ cTb[:3, :3].T + cTb[:3, 3]) - view.px).ravel()

    res = least_squares(residuals, pack_pose(start), method="lm", xtol=1e-12, ftol=1e-12)
    return unpack_pose(res.x)


def line_centres(bgr: NDArray[np.uint8], cam: Camera, view: BoardView) -> Array:
    """Sub-pixel centres (N, 2) of the green laser line within the board's image (the
    bounding box of its detected corners, widened by a tenth)."""
    from ..frontend.laserline import laser_score, steger_centres

    if bgr.ndim != 3 or bgr.shape[2] != 3:
        raise CalibrationError(f"{view.source}: a laser calibration needs colour images")
    lo, hi = view.px.min(axis=0), view.px.max(axis=0)
    pad = 0.1 * (hi - lo) + 4
    u0, v0 = np.maximum(np.floor(lo - pad).astype(int), 0)
    u1, v1 = np.minimum(np.ceil(hi + pad).astype(int), [cam.width - 1, cam.height - 1])
    from scipy.ndimage import gaussian_filter

    score = laser_score(np.ascontiguousarray(bgr[v0 : v1 + 1, u0 : u1 + 1])).astype(float)
    first = steger_centres(score, LINE_SIGMA_PX, 0.0)
    if len(first.strength) == 0:
        return np.zeros((0, 2))
    # ridges of the line, not of the noise: strong curvature and a bright smoothed score
    smooth = gaussian_filter(score, LINE_SIGMA_PX)
    iv = np.clip(np.rint(first.uv[:, 1]).astype(int), 0, score.shape[0] - 1)
    iu = np.clip(np.rint(first.uv[:, 0]).astype(int), 0, score.shape[1] - 1)
    bright = smooth[iv, iu] >= LINE_THRESHOLD * float(smooth.max())
    keep = bright & (first.strength >= LINE_THRESHOLD * float(first.strength.max()))
    return first.uv[keep] + [u0, v0]


def points_on_board(cam: Camera, uv: Array, cTb: Array, spec: BoardSpec) -> Array:
    """Camera-frame points (N', 3) where the rays of pixels `uv` meet the board's plane,
    only those inside the chessboard area (half a square in from its outer edge) and on the
    straight line they draw on the board (4 robust σ, iterated)."""
    rays = cam.unproject(uv)
    normal, origin = cTb[:3, 2], cTb[:3, 3]
    den = rays @ normal
    t = (origin @ normal) / np.where(np.abs(den) > 1e-9, den, np.nan)
    p_c = t[:, None] * rays
    b = (p_c - origin) @ cTb[:3, :3]
    s = spec.square_m
    sx, sy = spec.squares
    inside = (t > 0) & (b[:, 0] > 0.5 * s) & (b[:, 0] < (sx - 0.5) * s)
    inside &= (b[:, 1] > 0.5 * s) & (b[:, 1] < (sy - 0.5) * s)
    p_c, b = p_c[inside], b[inside, :2]
    # only where the printed board is white all around: at the edges of black squares and
    # marker bits the line's brightness steps along its length and its centre is biased
    reach = WHITE_REACH_PX * np.linalg.norm(p_c, axis=1) / min(cam.fx, cam.fy)
    white = _all_white(spec, b, reach)
    p_c, b = p_c[white], b[white]
    if len(b) < 3:
        return p_c
    # the sheet cuts the board along a straight line: keep the points on it (robust TLS)
    keep = np.ones(len(b), bool)
    for _ in range(6):
        c = b[keep].mean(axis=0)
        normal = np.linalg.svd(b[keep] - c, full_matrices=False)[2][1]
        r = np.abs((b - c) @ normal)
        sigma = 1.4826 * float(np.median(r[keep])) or 1e-9
        new = r <= REJECT_SIGMA * sigma
        if np.array_equal(new, keep) or new.sum() < 3:
            break
        keep = new
    return p_c[keep]


def _all_white(spec: BoardSpec, b: Array, reach_m: Array) -> NDArray[np.bool_]:
    """True where the printed board is white within `reach_m` (m) of board points b (N, 2)
    (sampled on a ring of 16 points and the centre, from the board's own image)."""
    pps = 40
    img = spec.image(pps)
    ang = np.linspace(0.0, 2.0 * np.pi, 16, endpoint=False)
    offs = np.vstack([[0.0, 0.0], np.column_stack([np.cos(ang), np.sin(ang)])])
    ok = np.ones(len(b), bool)
    for o in offs:
        q = (b + o[None, :] * reach_m[:, None]) / spec.square_m * pps
        c = np.clip(np.floor(q[:, 0]).astype(int), 0, img.shape[1] - 1)
        r = np.clip(np.floor(q[:, 1]).astype(int), 0, img.shape[0] - 1)
        ok &= img[r, c] > 127
    return ok


def _plane(points: Array) -> tuple[Array, float]:
    """Total-least-squares plane (unit normal towards +z, offset) of points (N, 3)."""
    c = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - c, full_matrices=False)
    n = vt[2] if vt[2][2] >= 0 else -vt[2]
    return n, float(n @ c)


def tilts_deg(normal: Array) -> tuple[float, float]:
    """(tilt_x, tilt_y) in deg with normal = Rx(tilt_x) Ry(tilt_y) (0, 0, 1)."""
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    return float(np.degrees(np.arctan2(-n[1], n[2]))), float(np.degrees(np.arcsin(n[0])))


def fit_laser_plane(points_per_view: Sequence[Array]) -> LaserPlaneFit:
    """One plane through every image's sheet points (see the module docstring)."""
    views = [np.asarray(p, float).reshape(-1, 3) for p in points_per_view]
    views = [p for p in views if len(p) >= 3]
    if len(views) < MIN_VIEWS:
        raise CalibrationError(
            f"the laser line was found on the board in only {len(views)} image(s); "
            f"a laser calibration needs at least {MIN_VIEWS}"
        )
    keep = [np.ones(len(p), bool) for p in views]
    for _ in range(4):
        pts = np.vstack([p[k] for p, k in zip(views, keep, strict=True)])
        n, d = _plane(pts)
        r = np.abs(pts @ n - d)
        sigma = 1.4826 * float(np.median(r)) or 1e-9
        new = [np.abs(p @ n - d) <= REJECT_SIGMA * sigma for p in views]
        if all(np.array_equal(a, b) for a, b in zip(keep, new, strict=True)):
            break
        keep = new
    used = [p[k] for p, k in zip(views, keep, strict=True)]
    pts = np.vstack(used)
    n, d = _plane(pts)
    tx, ty = tilts_deg(n)
    # jackknife over images: each image's points share its board-pose error
    m = len(used)
    loo = []
    for i in range(m):
        ni, di = _plane(np.vstack([u for j, u in enumerate(used) if j != i]))
        loo.append([*tilts_deg(ni), di])
    loo_a = np.array(loo)
    sig = np.sqrt((m - 1) / m * np.sum((loo_a - loo_a.mean(axis=0)) ** 2, axis=0))
    warns = []
    if m < WARN_VIEWS:
        warns.append(f"only {m} images; {WARN_VIEWS} or more give a reliable σ")
    sv = np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False)
    if sv[1] < 0.1 * sv[0]:
        warns.append(
            "the points lie nearly on one line: hold the board at other places around the ring"
        )
    res = pts @ n - d
    return LaserPlaneFit(
        normal=(float(n[0]), float(n[1]), float(n[2])),
        offset_m=d,
        tilt_x_deg=tx,
        tilt_y_deg=ty,
        sigma_tilt_x_deg=float(sig[0]),
        sigma_tilt_y_deg=float(sig[1]),
        sigma_offset_m=float(sig[2]),
        rms_m=float(np.sqrt(np.mean(res**2))),
        n_points=len(pts),
        n_rejected=int(sum(len(p) for p in views) - len(pts)),
        points_per_view=tuple(len(u) for u in used),
        warnings=tuple(warns),
    )


def laser_points(bgr: NDArray[np.uint8], cam: Camera, view: BoardView, spec: BoardSpec) -> Array:
    """Steps 1-3 of the module docstring for one image: the sheet's points (N, 3), camera
    frame (m); empty when the board's pose or the line is not found."""
    cTb = board_pose(cam, view, spec)
    if cTb is None:
        return np.zeros((0, 3))
    uv = line_centres(bgr, cam, view)
    return points_on_board(cam, uv, cTb, spec) if len(uv) else np.zeros((0, 3))
