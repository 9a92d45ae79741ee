"""The tunnel's own frame: chainage, offset and height of every point of a solve, z up.

A solve lives in Q_1 (the registration camera at the first section of cycle 1: y down, z
roughly along the tunnel). Engineers need the tunnel frame E of `tunnel.py`'s world: origin on
the alignment at chainage 0 at invert level, x along the tunnel at chainage 0, y left, z up, and
section coordinates (s, u, v) = chainage, offset to the left, height above the invert, which
`Alignment.world_to_section` gives once the alignment is known in E.

The frame is built in three steps, each from what a surveyor has:
1. *Up* from gravity: the registration UAV's autopilot roll/pitch, rotated into Q_1 by each
   frame's cycle pose Q_1 <- Q_c and averaged (`down_in_q1`). The measurement UAV's gravity
   rotated by the section poses would carry the sections' rotation errors (measured on the
   paper survey, seed 7: 0.67 deg off through the graph's section poses against 0.24 deg
   through its cycle poses; 0.16 / 0.21 deg through the true poses, the autopilots' own
   roll/pitch bias). Without telemetry the registration camera's y axis is taken as down, and
   the frame says so.
2. *The alignment* (horizontal curve of constant radius, or straight, and a constant grade,
   as `tunnel.Alignment`): fitted to the cloud's own axis — per metre of chainage the middle of
   the lining's width and its lowest point — or, with a design profile, fitted so that the
   profile swept along it matches the lining best (robust least squares, which also fits the
   roll about the tunnel axis that gravity leaves uncertain by its own error). A design radius
   and grade, when given, are held and only the placement is fitted.
3. Chainage 0 at the first solved section.

Without georeferencing (control points) the frame is a *local engineering* frame: a best fit,
not the design position, so a deformation that is uniform along the whole survey (the whole
lining shifted) is not visible in it — local deviations are.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .. import geometry as geo
from ..errors import TunnelgraphError
from ..tunnel import Alignment, Profile

Array = NDArray[np.float64]
log = logging.getLogger("tunnelgraph")

AXIS_BIN_M = 1.0  # chainage bins of the cloud's own axis (m)
FIT_POINTS = 60_000  # cloud points the design-profile fit uses (evenly decimated)
ROLL_PRIOR_DEG = 0.5  # gravity's roll/pitch from an autopilot: ~0.1-0.5 deg (typical spec)


@dataclass(frozen=True)
class TunnelFrame:
    """E <- Q_1 and the alignment in E: the tunnel frame of one solve.

    eTq: (4, 4) rigid transform, E <- Q_1 (metres).
    alignment: the horizontal curve and grade in E (chainage 0 at E's origin).
    up_source: "telemetry" (gravity from the measurement UAV's roll/pitch) or "camera-y"
    (assumed: the registration camera's y axis points down).
    fit: "axis" (fitted to the cloud's own axis) or "design" (fitted to the design profile).
    rms_m: with a design profile, the RMS radial misfit of the fit's inliers (m); else NaN.
    start_chainage_m: the design chainage of E's origin (the first section), added to every
    chainage `to_tunnel` returns.
    """

    eTq: Array
    alignment: Alignment
    up_source: str
    fit: str
    rms_m: float = float("nan")
    start_chainage_m: float = 0.0

    def to_engineering(self, q_points: ArrayLike) -> Array:
        """Points (N, 3) in Q_1 -> E (m)."""
        return geo.transform_points(self.eTq, np.asarray(q_points, float).reshape(-1, 3))

    def to_tunnel(self, q_points: ArrayLike) -> tuple[Array, Array, Array]:
        """(s, u, v) chainage, offset (left +) and height above the invert (m) of Q_1 points."""
        s, u, v = self.alignment.world_to_section(self.to_engineering(q_points))
        return s + self.start_chainage_m, u, v


def down_in_q1(qTc: Array, down_c: Array, valid: NDArray[np.bool_]) -> Array | None:
    """Mean gravity direction (down, unit (3,)) in Q_1 from a camera's gravity `down_c` (F, 3)
    at F frames and that camera's poses `qTc` (F, 4, 4) in Q_1 (for the registration camera,
    each frame's cycle pose); None if no valid sample."""
    ok = np.asarray(valid, bool) & np.all(np.isfinite(down_c), axis=1)
    if not ok.any():
        return None
    d = np.einsum("kij,kj->ki", qTc[ok, :3, :3], down_c[ok])
    m = d.mean(axis=0)
    return np.asarray(m / np.linalg.norm(m))


def level_rotation(down_q: Array, travel_q: Array) -> Array:
    """lRq (3, 3): a level frame L (x = horizontal travel direction, y left, z up) from Q_1."""
    z = -np.asarray(down_q, float)
    z /= np.linalg.norm(z)
    x = np.asarray(travel_q, float) - np.dot(travel_q, z) * z
    if np.linalg.norm(x) < 1e-9:
        raise TunnelgraphError("tunnel frame: the survey's travel direction is vertical")
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])


def _alignment_from(kappa: float) -> float | None:
    return None if abs(kappa) < 1e-10 else 1.0 / kappa  # R = 1e10 m: still 1e-6 m exact


def fit_alignment(
    l_axis: Array,
    radius: float | None = None,
    grade: float | None = None,
    fit_curve: bool = True,
    at: tuple[float, float] = (0.0, 0.0),
) -> tuple[Array, Alignment]:
    """(eTl (4, 4), alignment) from points (N, 3) of a level frame L (z up), ordered along the
    tunnel, that lie at section coordinates `at` = (u, v) of the alignment (0, 0: on it, at
    invert level): horizontal offsets minimised over the placement (normal offset, heading)
    and, with `fit_curve` and no `radius`, the curvature; then the invert height and the grade
    (held when `grade` is given) by linear least squares. Chainage 0 at the first point."""
    from scipy.optimize import least_squares

    p = np.asarray(l_axis, float)
    if len(p) < 2:
        raise TunnelgraphError("tunnel frame: fewer than 2 axis points (the survey is too short)")
    d = p[-1, :2] - p[0, :2]
    psi0 = float(np.arctan2(d[1], d[0]))

    def placement(x: Array) -> tuple[Array, Alignment]:
        delta, psi, kappa = x[0], x[1], x[2] if len(x) > 2 else 0.0
        if radius is not None and np.isfinite(radius):
            kappa = 1.0 / radius
        n = np.array([-np.sin(psi), np.cos(psi)])
        o = p[0, :2] + delta * n
        eRl = geo.rot_z(-psi)
        eTl = geo.make_pose(eRl, -eRl @ np.r_[o, 0.0])
        return eTl, Alignment(_alignment_from(kappa), 0.0)

    def resid(x: Array) -> Array:
        eTl, al = placement(x)
        _, u, _ = al.world_to_section(geo.transform_points(eTl, p))
        return np.asarray(u) - at[0]

    # start from a parabola in the chord's frame: its slope at the first point and curvature
    c, sn = np.cos(psi0), np.sin(psi0)
    rel = p[:, :2] - p[0, :2]
    xc, yc = rel @ np.array([c, sn]), rel @ np.array([-sn, c])
    c2, c1, _ = np.polyfit(xc, yc, 2) if len(p) >= 3 else (0.0, 0.0, 0.0)
    x0 = np.array([0.0, psi0 + np.arctan(c1), 2.0 * c2])
    if not (fit_curve and radius is None):
        x0 = x0[:2]
    # robust (a partial ring at either end of the cloud can put an axis point metres off)
    sol = least_squares(
        resid,
        x0,
        x_scale=np.r_[1.0, 0.01, 1e-3][: len(x0)],
        diff_step=1e-6,
        loss="soft_l1",
        f_scale=0.05,
    )
    eTl, al = placement(sol.x)
    s, _, z = al.world_to_section(geo.transform_points(eTl, p))
    z = z - at[1]
    if grade is None:
        vz = least_squares(lambda x: x[0] + x[1] * s - z, np.zeros(2), loss="soft_l1", f_scale=0.05)
        z0, g = float(vz.x[0]), float(vz.x[1])
    else:
        g = float(grade)
        z0 = float(np.median(z - g * s))
    eTl[2, 3] -= z0
    return eTl, Alignment(al.radius, float(g))


def cloud_axis(s: Array, u: Array, v: Array, bin_m: float = AXIS_BIN_M) -> Array:
    """The cloud's own axis in section coordinates: per chainage bin of `bin_m` the middle of
    the lining's width (0.5/99.5 percentiles of the offset) and its invert (0.5 percentile of
    the height); (M, 3) rows (s, u, v) of bins with at least 50 points and a quarter of the
    median bin's."""
    k = np.floor((s - s.min()) / bin_m).astype(np.int64)
    counts = np.bincount(k)
    enough = max(50.0, 0.25 * float(np.median(counts[counts > 0])))
    rows = []
    for b in np.unique(k):
        m = k == b
        if m.sum() < enough:  # a partial bin at either end of the cloud
            continue
        lo, hi = np.percentile(u[m], [0.5, 99.5])
        rows.append((float(np.median(s[m])), 0.5 * (lo + hi), float(np.percentile(v[m], 0.5))))
    return np.array(rows, float).reshape(-1, 3)


def _design_misfit(
    s: Array, u: Array, v: Array, profile: Profile, x: Array, length: float
) -> Array:
    """Radial misfit (m) of section points to the design profile after the placement
    correction x = (du0, du1, dv0, dv1, roll): offsets linear in chainage, roll about the
    profile centre."""
    t = (s - s.min()) / max(length, 1e-9)
    du = x[0] + x[1] * t
    dv = x[2] + x[3] * t
    cu, cv = u - du - profile.center_u, v - dv - profile.center_v
    c, sn = np.cos(x[4]), np.sin(x[4])
    uu, vv = c * cu - sn * cv, sn * cu + c * cv
    th = np.arctan2(vv, uu)
    return np.asarray(np.hypot(uu, vv) - profile.radius(th))


def tunnel_frame(
    qTp: Array,
    q_cloud: Array,
    down_q: Array | None = None,
    profile: Profile | None = None,
    radius: float | None = None,
    grade: float | None = None,
    fit_curve: bool = True,
    start_chainage_m: float = 0.0,
) -> TunnelFrame:
    """The tunnel frame of a solve from its section poses `qTp` (K, 4, 4) Q_1 <- P (in travel
    order), its merged cloud `q_cloud` (N, 3) in Q_1, gravity (down) in Q_1 `down_q` when
    telemetry has roll/pitch (`down_in_q1`), and optionally the design `profile` and a design
    `radius` (None = fitted, inf = straight) and `grade`."""
    from scipy.optimize import least_squares

    if len(qTp) < 2 or len(q_cloud) < 100:
        raise TunnelgraphError("tunnel frame: need at least 2 sections and 100 cloud points")
    down = None if down_q is None else np.asarray(down_q, float)
    up_source = "telemetry" if down is not None else "camera-y"
    if down is None:
        log.warning("tunnel frame: no roll/pitch telemetry; taking the camera's y axis as down")
        down = np.array([0.0, 1.0, 0.0])
    pos = qTp[:, :3, 3]
    lRq = level_rotation(down, pos[-1] - pos[0])
    lTq = geo.make_pose(lRq, np.zeros(3))
    # pass 1: the trajectory as a first axis; pass 2: the cloud's own axis in that frame
    eTl, al = fit_alignment(geo.transform_points(lTq, pos), radius, grade, fit_curve)
    l_cloud = geo.transform_points(lTq, q_cloud)
    s, u, v = al.world_to_section(geo.transform_points(eTl, l_cloud))
    axis = cloud_axis(s, u, v)
    if len(axis) < 2:
        raise TunnelgraphError("tunnel frame: the cloud covers less than 2 m of chainage")
    l_axis = geo.transform_points(geo.invert_pose(eTl), al.section_to_world(*axis.T))
    eTl, al = fit_alignment(l_axis, radius, grade, fit_curve)
    fit, rms = "axis", float("nan")
    if profile is not None:
        # the design profile, centred on the axis's mid-width at invert level, fitted to the
        # lining: offsets linear in chainage (heading and grade), roll with a gravity prior
        step = max(1, len(l_cloud) // FIT_POINTS)
        s, u, v = al.world_to_section(geo.transform_points(eTl, l_cloud[::step]))
        length = float(s.max() - s.min())
        sig = np.radians(ROLL_PRIOR_DEG)

        def resid(x: Array) -> Array:
            r = _design_misfit(s, u, v, profile, x, length)
            # the prior weighs like the whole cloud at 1 cm misfit
            prior = np.sqrt(len(r)) * 0.01 * x[4] / sig
            return np.r_[r, prior]

        sol = least_squares(resid, np.zeros(5), loss="soft_l1", f_scale=0.02, x_scale=0.01)
        x = sol.x
        r = _design_misfit(s, u, v, profile, x, length)
        inl = np.abs(r) < 5 * 1.4826 * np.median(np.abs(r))
        rms = float(np.sqrt(np.mean(r[inl] ** 2)))
        # fold the fit into the frame: the roll turns the level frame about its x axis (the
        # misfit turns (u, v) counter-clockwise, i.e. about +x), and the alignment is fitted
        # through the design profile's centre line, corrected by the fitted offsets
        t = (axis[:, 0] - s.min()) / max(length, 1e-9)
        centre = al.section_to_world(
            axis[:, 0],
            profile.center_u + x[0] + x[1] * t,
            profile.center_v + x[2] + x[3] * t,
        )
        roll = geo.make_pose(geo.rot_x(x[4]), np.zeros(3))
        lTq = roll @ lTq
        l_centre = geo.transform_points(roll @ geo.invert_pose(eTl), centre)
        eTl, al = fit_alignment(
            l_centre, radius, grade, fit_curve, at=(profile.center_u, profile.center_v)
        )
        fit = "design"
    eTq = eTl @ lTq
    return TunnelFrame(eTq, al, up_source, fit, rms, start_chainage_m)
