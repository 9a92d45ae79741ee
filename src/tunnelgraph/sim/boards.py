"""Rendered calibration-board images (issue 18 items 2-3): what a camera records of a printed
ChArUco or checkerboard held in front of it, through the exact camera model, to test the
calibration verbs against known intrinsics.

`render_board` traces every pixel of the board's footprint (supersampled) through the camera
model to the board's plane and takes the printed sheet's albedo there (black 0.05, white 0.85,
a white paper margin one square wide); the rest of the image is a dim, uniform background (the
fisheye's outside its image circle is black). Optics and sensor as the survey renderer's: a
Gaussian blur, shot-like and read noise, 8-bit clipping. Nothing in it is a measurement: the
corners come from OpenCV's detector run on these images.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
from numpy.typing import NDArray

from ..calibrate.boards import BoardSpec
from ..cameras import FisheyeCamera, PinholeCamera
from ..records import LaserPlane
from .render import camera_rays

Array = NDArray[np.float64]
Camera = FisheyeCamera | PinholeCamera
TEXTURE_PX_PER_SQUARE = 96


@dataclass(frozen=True)
class BoardLook:
    """Photometry of a board image: sheet illumination (DN for albedo 1), background level (DN),
    blur (px, Gaussian σ), read noise (DN, σ), shot-noise gain (DN per electron), supersampling
    per pixel side."""

    light_dn: float = 230.0
    background_dn: float = 40.0
    blur_px: float = 0.7
    read_noise_dn: float = 1.5
    gain_dn: float = 0.1
    supersample: int = 3


def board_albedo(spec: BoardSpec, px_per_square: int = TEXTURE_PX_PER_SQUARE) -> Array:
    """The printed sheet's albedo (float32 image): the board plus a white margin one square
    wide; pixel (c, r) covers board x in [c/pps - 1, (c+1)/pps - 1) squares."""
    img = spec.image(px_per_square).astype(np.float32) / 255.0
    img = np.pad(img, px_per_square, constant_values=1.0)
    return (0.05 + 0.80 * img).astype(np.float32)


def _footprint(cam: Camera, cTb: Array, spec: BoardSpec) -> tuple[int, int, int, int] | None:
    """The pixel box (u0, v0, u1, v1) holding the sheet's image, or None when it is not seen."""
    sx, sy = spec.squares
    s = spec.square_m
    f = np.linspace(0.0, 1.0, 41)[:, None]
    c = np.array([[-s, -s], [(sx + 1) * s, -s], [(sx + 1) * s, (sy + 1) * s], [-s, (sy + 1) * s]])
    border = np.vstack([c[i] + f * (c[(i + 1) % 4] - c[i]) for i in range(4)])
    b = np.column_stack([border, np.zeros(len(border))])
    uv, ok = cam.project(b @ cTb[:3, :3].T + cTb[:3, 3])
    if ok.sum() < 0.5 * len(ok):
        return None
    uv = uv[ok]
    u0, v0 = np.floor(uv.min(axis=0)).astype(int) - 2
    u1, v1 = np.ceil(uv.max(axis=0)).astype(int) + 2
    u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, cam.width - 1), min(v1, cam.height - 1)
    return None if u1 <= u0 or v1 <= v0 else (int(u0), int(v0), int(u1), int(v1))


@dataclass(frozen=True)
class BoardLaser:
    """The laser sheet drawn on the board (laser-plane calibration): the true plane in the
    camera frame, the line's peak brightness on white (DN, green channel) and the sheet's
    Gaussian half-thickness σ (m) where it meets the board."""

    plane: LaserPlane
    power_dn: float = 90.0
    sigma_m: float = 0.0012


def render_board(
    cam: Camera,
    cTb: Array,
    spec: BoardSpec,
    rng: np.random.Generator,
    look: BoardLook | None = None,
    albedo: Array | None = None,
    laser: BoardLaser | None = None,
) -> NDArray[np.uint8]:
    """An 8-bit image of the board at pose cTb (camera <- board, the `calibrate.boards` board
    frame), seen by `cam`: grey (height, width), or with `laser` a BGR image (height, width, 3)
    whose green channel also holds the laser line where the sheet cuts the board (brightness
    times the sheet's albedo, Gaussian across the line); `albedo` the sheet (`board_albedo`,
    computed when None)."""
    look = look or BoardLook()
    sheet = board_albedo(spec) if albedo is None else albedo
    pps = (sheet.shape[1]) / (spec.squares[0] + 2)
    img = np.full((cam.height, cam.width), look.background_dn, np.float32)
    line = np.zeros_like(img) if laser is not None else None
    box = _footprint(cam, cTb, spec)
    if box is not None and cTb[:3, 3] @ cTb[:3, 2] > 0:  # the printed face towards the camera
        u0, v0, u1, v1 = box
        n = look.supersample
        plane = laser.plane if laser is not None else None
        col, row, dist = _sheet_coords(cam, cTb, box, spec.square_m, pps, n, plane)
        inside = (col >= -0.5) & (col <= sheet.shape[1] - 0.5)
        inside &= (row >= -0.5) & (row <= sheet.shape[0] - 0.5)
        a = cv2.remap(sheet, col, row, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        shp = col.shape
        cover = inside.reshape(shp).astype(np.float32)
        lit = cover * a * look.light_dn + (1 - cover) * look.background_dn
        size = (u1 - u0 + 1, v1 - v0 + 1)
        img[v0 : v1 + 1, u0 : u1 + 1] = cv2.resize(lit, size, interpolation=cv2.INTER_AREA)
        if laser is not None and line is not None and dist is not None:
            g = cover * a * laser.power_dn * np.exp(-0.5 * (dist / laser.sigma_m) ** 2)
            line[v0 : v1 + 1, u0 : u1 + 1] = cv2.resize(g, size, interpolation=cv2.INTER_AREA)
    layers = [img] if line is None else [img, img, img + line]  # B, G, R order: line in G
    out = []
    for layer in layers:
        if isinstance(cam, FisheyeCamera):
            layer = np.where(_image_circle(cam), layer, 0.0).astype(np.float32)
        if look.blur_px > 0:
            layer = np.asarray(cv2.GaussianBlur(layer, (0, 0), look.blur_px), np.float32)
        electrons = np.clip(layer, 0, None) / look.gain_dn
        layer = (rng.poisson(electrons) * look.gain_dn).astype(np.float32)
        layer += rng.normal(0.0, look.read_noise_dn, layer.shape).astype(np.float32)
        out.append(np.clip(np.rint(layer), 0, 255).astype(np.uint8))
    if line is None:
        return out[0]
    return np.stack([out[0], out[2], out[1]], axis=2)  # B, G (with the line), R


def _sheet_coords(
    cam: Camera,
    cTb: Array,
    box: tuple[int, int, int, int],
    square_m: float,
    pps: float,
    n: int,
    plane: LaserPlane | None = None,
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32] | None]:
    """Sheet-texture coordinates (col, row), float32 maps of the n x n sub-pixel samples of
    every pixel of `box`, and with `plane` the board point's signed distance to it (m): exact at
    the pixel centres (ray through the camera model, cut with the board's plane), interpolated
    bilinearly between them (cv2.resize's half-pixel grid is exactly the sub-pixel grid; the
    maps are smooth, so the error is far below a texture pixel); rays that miss the plane get
    coordinates far outside the sheet."""
    import cv2

    u0, v0, u1, v1 = box
    gu, gv = np.meshgrid(np.arange(u0, u1 + 1), np.arange(v0, v1 + 1))
    rays = camera_rays(cam, np.stack([gu.ravel(), gv.ravel()], axis=1))
    normal, origin = cTb[:3, 2], cTb[:3, 3]
    den = rays @ normal
    t = (origin @ normal) / np.where(np.abs(den) > 1e-9, den, 1e-9)
    b = (t[:, None] * rays - origin) @ cTb[:3, :3]  # board-frame points
    col = (b[:, 0] / square_m + 1.0) * pps - 0.5
    row = (b[:, 1] / square_m + 1.0) * pps - 0.5
    miss = (t <= 0) | ~np.isfinite(col) | ~np.isfinite(row)
    col[miss], row[miss] = -1e6, -1e6
    chans = [col, row]
    if plane is not None:
        d = (t[:, None] * rays) @ np.asarray(plane.normal, float) - plane.offset
        chans.append(np.where(miss, 1e6, d))
    maps = np.stack(chans, axis=1).reshape(*gu.shape, len(chans))
    fine = cv2.resize(maps, (gu.shape[1] * n, gu.shape[0] * n), interpolation=cv2.INTER_LINEAR)
    dist = fine[..., 2].astype(np.float32) if plane is not None else None
    return fine[..., 0].astype(np.float32), fine[..., 1].astype(np.float32), dist


@lru_cache(maxsize=4)
def _image_circle(cam: FisheyeCamera) -> NDArray[np.bool_]:
    """Pixels inside the fisheye's field of view."""
    edge = float(cam.distort_theta(cam.max_theta))
    u, v = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    return np.hypot((u - cam.cx) / (cam.fx * edge), (v - cam.cy) / (cam.fy * edge)) <= 1.0


def calibration_poses(
    cam: Camera, spec: BoardSpec, n: int, rng: np.random.Generator, fill: float = 0.5
) -> Array:
    """`n` board poses cTb (n, 4, 4) a careful user would hold: board centres spread evenly over
    the image (for the fisheye, over its image circle out to 5 deg inside the field edge), the
    board filling about `fill` of the image width at the centre, tilted 10-45 deg about a random
    axis and turned about its normal at random."""
    sx, sy = spec.squares
    half = 0.5 * np.array([sx * spec.square_m, sy * spec.square_m])
    poses: list[Array] = []
    while len(poses) < n:
        if isinstance(cam, FisheyeCamera):
            th = np.sqrt(rng.uniform(0.0, 1.0)) * (cam.max_theta - np.deg2rad(5.0))
            ph = rng.uniform(0.0, 2.0 * np.pi)
            d = np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])
            ang = fill * cam.width / cam.fx  # the board's angular size at the centre (rad)
        else:
            uv = rng.uniform(
                [0.1 * cam.width, 0.1 * cam.height], [0.9 * cam.width, 0.9 * cam.height]
            )
            d = cam.unproject(uv[None])[0]
            ang = fill * cam.width / cam.fx
        cTb = facing_pose(spec, (2.0 * half[0] / ang) * d, rng)
        if _footprint(cam, cTb, spec) is not None:
            poses.append(cTb)
    return np.stack(poses)


def facing_pose(spec: BoardSpec, centre_c: Array, rng: np.random.Generator) -> Array:
    """A board pose cTb with the board's centre at `centre_c` (camera frame, m), its face
    towards the camera, tilted 10-45 deg about a random in-plane axis and turned about its
    normal at random."""
    half = 0.5 * np.array([spec.squares[0] * spec.square_m, spec.squares[1] * spec.square_m])
    z = centre_c / np.linalg.norm(centre_c)  # board z (into the sheet) along the line of sight
    x = np.cross([0.0, 1.0, 0.0] if abs(z[1]) < 0.9 else [1.0, 0.0, 0.0], z)
    x /= np.linalg.norm(x)
    face = np.column_stack([x, np.cross(z, x), z])
    spin = _rot(np.array([0.0, 0.0, 1.0]), rng.uniform(-np.pi, np.pi))
    axis = rng.normal(size=3)
    axis[2] = 0.0
    tilt = _rot(axis / np.linalg.norm(axis), np.deg2rad(rng.uniform(10.0, 45.0)))
    rot = face @ tilt @ spin
    cTb = np.eye(4)
    cTb[:3, :3] = rot
    cTb[:3, 3] = centre_c - rot @ np.array([half[0], half[1], 0.0])
    return cTb


def laser_board_poses(
    cam: Camera,
    spec: BoardSpec,
    plane: LaserPlane,
    n: int,
    rng: np.random.Generator,
    distance_m: tuple[float, float] = (0.5, 0.9),
) -> Array:
    """`n` board poses cTb (n, 4, 4) for a laser-plane calibration: the board held where the
    laser sheet crosses it, its centre on the sheet up to ±0.3 of the board's height, at
    `distance_m` from the camera, all around the sheet's normal, facing the camera with the
    tilts of `facing_pose`; only poses whose board the camera sees and whose middle half the
    line crosses (a quarter to three quarters of the inner corners on each side of the sheet)."""
    nrm = np.asarray(plane.normal, float)
    e1 = np.cross(nrm, [1.0, 0.0, 0.0] if abs(nrm[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(nrm, e1)
    height = spec.squares[1] * spec.square_m
    poses: list[Array] = []
    while len(poses) < n:
        phi = rng.uniform(0.0, 2.0 * np.pi)
        dist = rng.uniform(*distance_m)
        radial = np.cos(phi) * e1 + np.sin(phi) * e2
        r = np.sqrt(max(dist**2 - plane.offset**2, 1e-6))
        on_sheet = plane.offset * nrm + r * radial
        centre = on_sheet + rng.uniform(-0.3, 0.3) * height * nrm
        cTb = facing_pose(spec, centre, rng)
        side = (spec.corners_b() @ cTb[:3, :3].T + cTb[:3, 3]) @ nrm > plane.offset
        if 0.25 <= side.mean() <= 0.75 and _footprint(cam, cTb, spec) is not None:
            poses.append(cTb)  # the line crosses the board's middle half
    return np.stack(poses)


def _rot(axis: Array, angle: float) -> Array:
    """Rotation matrix of `angle` (rad) about unit `axis`."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(axis * angle).as_matrix()
