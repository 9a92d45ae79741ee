"""Rendering camera frames of the survey scene (issue 7): what the two cameras record.

`render_view` draws one colour frame (BGR, uint8, OpenCV order) of one camera from the true
geometry; nothing in it is a measurement. Layers, back to front:
1. the lining: rays of a coarse pixel grid (`grid_px`) are cast to the true lining; each hit is
   lit by the tunnel lamps (Lambert, inverse square) plus an ambient level and has a smooth,
   low-contrast albedo texture in lining coordinates (chainage, arc), so it moves with the
   scene; the grid is upsampled bilinearly (a dim, texture-poor lining);
2. the lamps: warm-white emitters on the walls, drawn as discs with a glow (they saturate);
3. ArUco markers: printed sheets (marker plus a white quiet zone) on the lining; every pixel of
   the marker's footprint is traced to the sheet's plane through the exact camera model
   (3x supersampled) and takes the sheet's albedo under the lamps' light at the marker;
4. the laser ring: a green line along the true projection of the laser plane on the lining,
   with a Gaussian cross-profile whose width is the sheet's thickness projected into the image
   and whose brightness falls with the distance from the laser (the fan spreads) and with the
   incidence on the lining; an unresolved line is dimmer, not thinner than the optics; the
   exposure's fraction with the laser on (the blink) scales it;
5. the measurement UAV's arms (fisheye only): dark sectors of the image circle;
6. optics and sensor: Gaussian blur, shot and read noise, clipping to 8 bits (saturation).
The laser centre line in pixels (the projected ring) is returned beside the image as truth.

Pixel convention: (u, v) = (column, row), pixel centres at integers (as `cameras.py`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .. import geometry as geo
from ..cameras import FisheyeCamera, PinholeCamera
from ..errors import TunnelgraphError
from ..tunnel import Tunnel, cast_rays, line_of_sight_clear

Array = NDArray[np.float64]
Camera = FisheyeCamera | PinholeCamera


def densify(uv: ArrayLike, closed: bool, step: float = 0.2) -> Array:
    """Points every <= `step` px along the polyline through uv (N, 2) (closed: back to the
    first point)."""
    p = np.asarray(uv, float).reshape(-1, 2)
    return _densify(p, np.zeros((len(p), 0)), closed, step)[0]


def _densify(p: Array, attr: Array, closed: bool, step: float) -> tuple[Array, Array]:
    """`densify` carrying per-vertex attributes (N, k), linearly interpolated."""
    if closed:
        p, attr = np.vstack([p, p[:1]]), np.vstack([attr, attr[:1]])
    if len(p) < 2:
        return p, attr
    seg = np.diff(p, axis=0)
    n = np.maximum(1, np.ceil(np.hypot(seg[:, 0], seg[:, 1]) / step).astype(int))
    i = np.repeat(np.arange(len(seg)), n)
    f = (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)) / np.repeat(n, n)
    pts = p[i] + seg[i] * f[:, None]
    at = attr[i] + (attr[i + 1] - attr[i]) * f[:, None]
    return np.vstack([pts, p[-1:]]), np.vstack([at, attr[-1:]])


def draw_lines(
    img: NDArray[np.float32],
    segments: list[tuple[Array, Array, Array, bool]],
    colour: ArrayLike,
) -> None:
    """Add bright lines to img (H, W, C) in place: each segment is (uv (n, 2), sigma (n,) px,
    peak (n,), closed). Every pixel within 4 sigma of a line gets peak * colour *
    exp(-d^2 / 2 sigma^2), d its distance to the line (densified to 0.2 px), with the sigma and
    peak of the nearest line point."""
    import cv2
    from scipy.spatial import cKDTree

    h, w = img.shape[:2]
    pts, att = [], []
    for uv, sig, pk, closed in segments:
        if len(uv) < 2:
            continue
        p, a = _densify(np.asarray(uv, float), np.stack([sig, pk], axis=1), closed, 0.2)
        pts.append(p)
        att.append(a)
    if not pts:
        return
    curve, attr = np.vstack(pts), np.vstack(att)
    reach = int(np.ceil(4 * attr[:, 0].max()))
    mask = np.zeros((h, w), np.uint8)
    for p in pts:  # pixels near the curve: a thick polyline, 4 bits of sub-pixel precision
        q = np.round(p * 16).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(mask, [q], False, 255, thickness=2 * reach + 2, shift=4)
    vv, uu = np.nonzero(mask)
    if vv.size == 0:
        return
    d, j = cKDTree(curve).query(np.stack([uu, vv], axis=1).astype(float))
    val = attr[j, 1] * np.exp(-0.5 * (d / attr[j, 0]) ** 2)
    img[vv, uu] += (val[:, None] * np.asarray(colour, float)[None, :]).astype(np.float32)


def render_line(
    uv: ArrayLike,
    shape: tuple[int, int],
    sigma_px: float,
    peak: float = 200.0,
    background: float = 10.0,
    noise: float = 0.0,
    saturation: float | None = 255.0,
    closed: bool = True,
    rng: np.random.Generator | None = None,
) -> Array:
    """A grey frame (rows, cols) with one line of constant width through uv (N, 2)."""
    if sigma_px <= 0:
        raise TunnelgraphError(f"render_line: sigma_px must be > 0, got {sigma_px}")
    h, w = shape
    p = np.asarray(uv, float).reshape(-1, 2)
    img = np.full((h, w, 1), float(background), np.float32)
    draw_lines(img, [(p, np.full(len(p), sigma_px), np.full(len(p), peak), closed)], [1.0])
    out = img[..., 0].astype(np.float64)
    if noise > 0:
        out += (rng or np.random.default_rng(0)).normal(0.0, noise, out.shape)
    return np.clip(out, 0.0, saturation) if saturation is not None else np.maximum(out, 0.0)


# --- the scene -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Look:
    """Appearance of the scene and the sensor (DN = 8-bit digital numbers)."""

    laser_peak_dn: float = 2500.0  # resolved line's green level at 1 m from the laser, normal
    laser_bgr: tuple[float, float, float] = (0.25, 1.0, 0.1)  # 520 nm on a Bayer sensor
    line_thickness_m: float = 0.01  # FWHM of the laser sheet on the lining
    lining_albedo: float = 0.35
    texture_contrast: float = 0.25  # relative albedo variation
    texture_scale_m: float = 0.6  # its typical wavelength
    ambient_dn: float = 8.0  # light level without lamps (DN at albedo 1)
    lamp_power: float = 2500.0  # lamp illumination: DN at albedo 1, 1 m, normal incidence
    lamp_dn: float = 600.0  # emitter brightness (saturates)
    lamp_radius_m: float = 0.08
    lamp_bgr: tuple[float, float, float] = (0.7, 0.9, 1.0)  # warm white
    sign_dn: float = 300.0
    sign_radius_m: float = 0.12
    sign_bgr: tuple[float, float, float] = (0.45, 1.0, 0.3)  # exit-sign green
    blur_px: float = 0.7  # optics (Gaussian sigma)
    read_noise_dn: float = 1.5
    shot_gain: float = 0.08  # shot-noise variance per DN of signal
    grid_px: int = 24  # lining ray grid spacing
    supersample: int = 3  # marker footprints


@dataclass(frozen=True)
class Marker:
    """A printed ArUco sheet: world corners (4, 3) of the whole sheet in ArUco order (top-left,
    top-right, bottom-right, bottom-left) and its albedo image (square, float)."""

    sheet_corners: Array
    albedo: NDArray[np.float32]


@dataclass(frozen=True)
class Scene:
    """Everything static: the lining, the lamps (K, 3) world, the markers, the texture."""

    tunnel: Tunnel
    lamps: Array
    signs: Array  # (K, 3) green exit signs: emitters that light nothing (spurious blobs)
    markers: tuple[Marker, ...]
    tex_freq: Array  # (k, 2) cycles per m in (chainage, arc)
    tex_phase: Array  # (k,)


def make_scene(
    tunnel: Tunnel,
    lamps: ArrayLike,
    signs: ArrayLike,
    markers: tuple[Marker, ...],
    look: Look,
    rng: np.random.Generator,
    k: int = 12,
) -> Scene:
    """The scene with a random albedo texture of `k` plane waves around `texture_scale_m`."""
    ang = rng.uniform(0, np.pi, k)
    f = rng.uniform(0.5, 2.0, k) / look.texture_scale_m
    freq = np.stack([f * np.cos(ang), f * np.sin(ang)], axis=1)
    return Scene(
        tunnel,
        np.asarray(lamps, float).reshape(-1, 3),
        np.asarray(signs, float).reshape(-1, 3),
        markers,
        freq,
        rng.uniform(0, 2 * np.pi, k),
    )


def aruco_sheet(dictionary: str, marker_id: int, margin_modules: int = 1, px_per_module: int = 8):
    """Albedo image of a printed marker with a white quiet zone `margin_modules` wide; returns
    (image, sheet side / marker side)."""
    import cv2

    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    modules = d.markerSize + 2  # data bits plus the black border
    side = modules * px_per_module
    m = cv2.aruco.generateImageMarker(d, int(marker_id), side)
    pad = margin_modules * px_per_module
    sheet = np.pad(m, pad, constant_values=255).astype(np.float32)
    albedo = 0.04 + (0.85 - 0.04) * sheet / 255.0
    return albedo.astype(np.float32), (modules + 2 * margin_modules) / modules


def camera_rays(cam: Camera, uv: ArrayLike) -> Array:
    """Unit rays (N, 3) of pixels (N, 2): the camera model's `unproject`, with OpenCV's
    iterative undistortion for the pinhole (the same model, much faster; converged to 1e-12)."""
    import cv2

    uv = np.asarray(uv, float).reshape(-1, 2)
    if isinstance(cam, FisheyeCamera) or len(uv) == 0:
        return cam.unproject(uv)
    K = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1.0]])
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    xy = cv2.undistortPoints(uv.reshape(-1, 1, 2), K, np.array(cam.dist), None, None, None, crit)
    rays = np.concatenate([xy.reshape(-1, 2), np.ones((len(uv), 1))], axis=1)
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


@lru_cache(maxsize=8)
def _grid(cam: Camera, g: int) -> tuple[int, int, Array, NDArray[np.bool_]]:
    """The lining's coarse pixel grid of a camera: (rows, cols, rays (N, 3), inside FOV)."""
    hc, wc = -(-cam.height // g) + 1, -(-cam.width // g) + 1
    uu, vv = np.meshgrid(np.arange(wc) * g + (g - 1) / 2, np.arange(hc) * g + (g - 1) / 2)
    uv = np.stack([uu.ravel(), vv.ravel()], axis=1)
    rays = camera_rays(cam, uv)
    if isinstance(cam, FisheyeCamera):
        ok = np.arctan2(np.hypot(rays[:, 0], rays[:, 1]), rays[:, 2]) <= cam.max_theta
        ok &= np.hypot(uv[:, 0] - cam.cx, uv[:, 1] - cam.cy) <= 0.5 * min(cam.width, cam.height)
    else:
        ok = np.ones(len(uv), bool)
    return hc, wc, rays, ok


def inward_normals(tunnel: Tunnel, pts: Array) -> Array:
    """Approximate lining normals (N, 3) at points on it: towards the profile centre."""
    s, _, _ = tunnel.polar(pts)
    c = tunnel.alignment.section_to_world(s, tunnel.profile.center_u, tunnel.profile.center_v)
    n = c - pts
    return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)


def illumination(scene: Scene, pts: Array, normals: Array, look: Look) -> Array:
    """Light (N, 3) BGR at lining points: ambient plus every lamp, Lambert / d^2 (no shadows)."""
    e = np.full((len(pts), 3), look.ambient_dn)
    bgr = np.asarray(look.lamp_bgr)
    for lamp in scene.lamps:
        d = lamp - pts
        r2 = np.maximum(np.einsum("ij,ij->i", d, d), 1e-4)
        cos = np.clip(np.einsum("ij,ij->i", d, normals) / np.sqrt(r2), 0.0, None)
        e += (look.lamp_power * cos / r2)[:, None] * bgr[None, :]
    return e


def _albedo(scene: Scene, pts: Array, look: Look) -> Array:
    s, theta, r = scene.tunnel.polar(pts)
    arc = theta * float(np.mean(scene.tunnel.profile.rho))
    w = np.cos(
        2 * np.pi * (np.outer(s, scene.tex_freq[:, 0]) + np.outer(arc, scene.tex_freq[:, 1]))
        + scene.tex_phase[None, :]
    )
    tex = w.sum(axis=1) / np.sqrt(0.5 * len(scene.tex_phase))  # unit variance
    return look.lining_albedo * np.clip(1.0 + look.texture_contrast * tex, 0.05, None)


def _lining(cam: Camera, wTc: Array, scene: Scene, look: Look) -> NDArray[np.float32]:
    """The lit lining (H, W, 3) from a coarse ray grid, upsampled bilinearly."""
    import cv2

    g = look.grid_px
    hc, wc, rays, ok = _grid(cam, g)
    d_w = rays @ wTc[:3, :3].T
    o = np.broadcast_to(wTc[:3, 3], d_w.shape)
    t = np.full(len(rays), np.nan)
    t[ok] = cast_rays(scene.tunnel, o[ok], d_w[ok], step=1.0, t_max=80.0)
    hit = np.isfinite(t)
    val = np.zeros((len(rays), 3))
    if hit.any():
        x = o[hit] + t[hit, None] * d_w[hit]
        val[hit] = _albedo(scene, x, look)[:, None] * illumination(
            scene, x, inward_normals(scene.tunnel, x), look
        )
    coarse = val.reshape(hc, wc, 3).astype(np.float32)
    big = cv2.resize(coarse, (wc * g, hc * g), interpolation=cv2.INTER_LINEAR)
    return np.ascontiguousarray(big[: cam.height, : cam.width])


def _visible(scene: Scene, eye: Array, pts: Array) -> NDArray[np.bool_]:
    return line_of_sight_clear(scene.tunnel, eye, pts, margin=0.05)


def _draw_emitters(
    img: NDArray[np.float32],
    cam: Camera,
    wTc: Array,
    scene: Scene,
    pts: Array,
    radius: float,
    bgr: Array,
) -> None:
    """Self-luminous discs of `radius` m at world points (K, 3), with a faint glow."""
    import cv2

    if len(pts) == 0:
        return
    cTw = geo.invert_pose(wTc)
    c = geo.transform_points(cTw, pts)
    uv, ok = cam.project(c)
    ok &= _visible(scene, wTc[:3, 3], pts)
    for k in np.flatnonzero(ok):
        # radius in px: project a point one radius off the centre, across the view
        side = np.cross(c[k], [0.0, 1.0, 0.0])
        side = c[k] + radius * side / cast(float, max(np.linalg.norm(side), 1e-9))
        uv2, _ = cam.project(side[None])
        r = float(np.linalg.norm(uv2[0] - uv[k]))
        if not np.isfinite(r):
            continue
        ctr = tuple(int(round(x * 16)) for x in uv[k])
        # the glow: a blurred disc three times larger, in a window around it
        reach = int(np.ceil(3 * r + 3 * max(1.0, 1.5 * r))) + 1
        u0, v0 = int(uv[k, 0]) - reach, int(uv[k, 1]) - reach
        a0, b0 = max(u0, 0), max(v0, 0)
        a1, b1 = min(u0 + 2 * reach + 1, img.shape[1]), min(v0 + 2 * reach + 1, img.shape[0])
        if a1 > a0 and b1 > b0:
            glow = np.zeros((2 * reach + 1, 2 * reach + 1, img.shape[2]), np.float32)
            local = (ctr[0] - u0 * 16, ctr[1] - v0 * 16)
            cv2.circle(glow, local, max(1, int(round(3 * r * 16))), (1, 1, 1), -1, cv2.LINE_AA, 4)
            glow = cast(NDArray[np.float32], cv2.GaussianBlur(glow, (0, 0), max(1.0, 1.5 * r)))
            img[b0:b1, a0:a1] += (glow * (0.3 * bgr).astype(np.float32))[
                b0 - v0 : b1 - v0, a0 - u0 : a1 - u0
            ]
        cv2.circle(img, ctr, max(1, int(round(r * 16))), tuple(bgr.tolist()), -1, cv2.LINE_AA, 4)


def _draw_markers(img: NDArray[np.float32], cam: Camera, wTc: Array, scene: Scene, look: Look):
    import cv2

    cTw = geo.invert_pose(wTc)
    eye = wTc[:3, 3]
    n_ss = look.supersample
    for m in scene.markers:
        c_w = m.sheet_corners
        centre = c_w.mean(axis=0)
        x_ax, down = c_w[1] - c_w[0], c_w[3] - c_w[0]  # sheet right and down (world)
        normal = np.cross(down, x_ax)  # towards the viewer (ArUco z)
        normal /= np.linalg.norm(normal)
        if np.dot(eye - centre, normal) <= 0 or not _visible(scene, eye, centre[None])[0]:
            continue
        # footprint: the projected sheet border (distortion bends it), clipped to the image
        f = np.linspace(0, 1, 9)[:, None]
        border = np.vstack([c_w[i] + f * (c_w[(i + 1) % 4] - c_w[i]) for i in range(4)])
        uv, ok = cam.project(geo.transform_points(cTw, border))
        if not ok.any() or (~ok).sum() > 0.5 * len(ok):
            continue
        uv = uv[ok]
        u0, v0 = np.floor(uv.min(axis=0)).astype(int) - 1
        u1, v1 = np.ceil(uv.max(axis=0)).astype(int) + 1
        u0, v0 = max(u0, 0), max(v0, 0)
        u1, v1 = min(u1, cam.width - 1), min(v1, cam.height - 1)
        if u1 <= u0 or v1 <= v0:
            continue
        # supersampled pixel grid of the footprint -> rays -> the sheet's plane -> texture
        su = u0 - 0.5 + (np.arange((u1 - u0 + 1) * n_ss) + 0.5) / n_ss
        sv = v0 - 0.5 + (np.arange((v1 - v0 + 1) * n_ss) + 0.5) / n_ss
        gu, gv = np.meshgrid(su, sv)
        rays_w = camera_rays(cam, np.stack([gu.ravel(), gv.ravel()], axis=1)) @ wTc[:3, :3].T
        den = rays_w @ normal
        t = np.where(np.abs(den) > 1e-9, ((c_w[0] - eye) @ normal) / den, -1.0)
        x = eye + t[:, None] * rays_w - c_w[0]
        side_px = m.albedo.shape[0]
        col = (x @ x_ax) / (x_ax @ x_ax) * side_px - 0.5
        row = (x @ down) / (down @ down) * side_px - 0.5
        inside = (t > 0) & (col >= -0.5) & (col <= side_px - 0.5)
        inside &= (row >= -0.5) & (row <= side_px - 0.5)
        shp = gu.shape
        a = cv2.remap(
            m.albedo,
            col.reshape(shp).astype(np.float32),
            row.reshape(shp).astype(np.float32),
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )
        cover = inside.reshape(shp).astype(np.float32)
        size = (u1 - u0 + 1, v1 - v0 + 1)
        a = cv2.resize(a * cover, size, interpolation=cv2.INTER_AREA)
        cover = cv2.resize(cover, size, interpolation=cv2.INTER_AREA)
        light = illumination(scene, centre[None], normal[None], look)[0].astype(np.float32)
        roi = img[v0 : v1 + 1, u0 : u1 + 1]
        roi *= 1.0 - cover[..., None]
        roi += a[..., None] * light[None, None, :]


def arm_mask(cam: FisheyeCamera, sectors: ArrayLike) -> NDArray[np.bool_]:
    """Dark pixels (H, W) of the fisheye: outside the image circle, and in its outer half inside
    the arms' image sectors (S, 2): (azimuth centre, half width) rad."""
    yy, xx = np.mgrid[0 : cam.height, 0 : cam.width]
    du, dv = xx - cam.cx, yy - cam.cy
    az = np.arctan2(dv, du)
    arm = np.zeros(az.shape, bool)
    for centre, half in np.asarray(sectors, float).reshape(-1, 2):
        arm |= np.abs(np.angle(np.exp(1j * (az - centre)))) <= half
    r = np.hypot(du, dv)
    return (arm & (r >= 0.25 * min(cam.width, cam.height))) | (r > 0.5 * min(cam.width, cam.height))


@dataclass(frozen=True)
class LaserView:
    """The laser as one camera sees it: dense ring points (M, 3) world (ordered around the
    ring), which of them the camera may see (occlusions decided by the caller), the laser's
    origin (3,) and plane normal (3,) in the world, and the exposure's fraction lit."""

    ring_w: Array
    seen: NDArray[np.bool_]
    origin_w: Array
    normal_w: Array
    on_fraction: float


def _runs(mask: NDArray[np.bool_]) -> tuple[list[NDArray[np.int64]], bool]:
    """Index runs of True in a cyclic mask; (runs, closed) with closed when all are True."""
    if mask.all():
        return [np.arange(mask.size)], True
    if not mask.any():
        return [], False
    start = int(np.flatnonzero(~mask)[0])  # rotate so that the sequence starts at a gap
    idx = (np.arange(mask.size) + start) % mask.size
    m = mask[idx]
    edges = np.flatnonzero(np.diff(np.r_[0, m.astype(int), 0]))
    return [idx[a:b] for a, b in zip(edges[::2], edges[1::2], strict=True)], False


def _laser_segments(
    cam: Camera, wTc: Array, laser: LaserView, scene: Scene, look: Look
) -> tuple[list[tuple[Array, Array, Array, bool]], Array]:
    """Line segments to draw and the visible centre line (K, 2) px (truth)."""
    cTw = geo.invert_pose(wTc)
    pts = laser.ring_w
    uv, ok = cam.project(geo.transform_points(cTw, pts))
    ok &= laser.seen & np.isfinite(pts).all(axis=1)
    if not ok.any() or laser.on_fraction <= 0:
        return [], np.zeros((0, 2))
    good = np.where(ok[:, None], pts, 0.0)
    # width: the sheet's thickness at the lining, projected
    half = 0.5 * look.line_thickness_m * laser.normal_w
    a, _ = cam.project(geo.transform_points(cTw, good + half))
    b, _ = cam.project(geo.transform_points(cTw, good - half))
    sig_geo = np.linalg.norm(a - b, axis=1) / 2.355
    sig = np.sqrt(sig_geo**2 + 0.3**2)  # not thinner than a pixel's footprint
    # brightness: the fan spreads with the distance; Lambert at the lining
    ray = good - laser.origin_w
    dist = np.maximum(np.linalg.norm(ray, axis=1), 0.05)
    cos_i = np.abs(np.einsum("ij,ij->i", ray / dist[:, None], inward_normals(scene.tunnel, good)))
    peak = laser.on_fraction * look.laser_peak_dn * cos_i / dist * sig_geo / sig
    runs, closed = _runs(ok)
    segs = [(uv[r], sig[r], peak[r], closed) for r in runs]
    return segs, uv[ok]


def render_view(
    cam: Camera,
    wTc: Array,
    scene: Scene,
    look: Look,
    laser: LaserView | None,
    seed: int,
    arms: NDArray[np.bool_] | None = None,
) -> tuple[NDArray[np.uint8], Array]:
    """One frame (H, W, 3) BGR uint8 of camera `cam` at pose wTc, and the laser's true centre
    line (K, 2) px. `arms` (H, W): pixels hidden by the UAV's arms (`arm_mask`).
    Deterministic for `seed` (OpenCV's RNG)."""
    import cv2

    img = _lining(cam, wTc, scene, look)
    _draw_emitters(
        img,
        cam,
        wTc,
        scene,
        scene.lamps,
        look.lamp_radius_m,
        look.lamp_dn * np.array(look.lamp_bgr),
    )
    _draw_emitters(
        img,
        cam,
        wTc,
        scene,
        scene.signs,
        look.sign_radius_m,
        look.sign_dn * np.array(look.sign_bgr),
    )
    _draw_markers(img, cam, wTc, scene, look)
    truth = np.zeros((0, 2))
    if laser is not None:
        segs, truth = _laser_segments(cam, wTc, laser, scene, look)
        draw_lines(img, segs, look.laser_bgr)
    if arms is not None:  # dark: zero where the mask is set
        cv2.subtract(img, img, dst=img, mask=arms.view(np.uint8))
    if look.blur_px > 0:
        img = cast(NDArray[np.float32], cv2.GaussianBlur(img, (0, 0), look.blur_px))
    # shot and read noise: sigma^2 = read^2 + gain * signal
    sd = cv2.max(img, 0.0) * look.shot_gain + look.read_noise_dn**2
    cv2.sqrt(sd, sd)
    noise = np.empty_like(img)
    cv2.setRNGSeed(int(seed) % (2**31 - 1))
    cv2.randn(noise, 0.0, 1.0)  # type: ignore[call-overload]
    img += cv2.multiply(noise, sd)
    return cast(NDArray[np.uint8], cv2.convertScaleAbs(cv2.max(img, 0.0))), truth
