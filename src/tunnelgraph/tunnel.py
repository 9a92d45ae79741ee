"""Tunnel geometry: design cross-section, alignment, lining surface and exact ray casting.

Frames
- World W: origin on the alignment at chainage 0 at invert (floor) level; x along the tunnel
  axis at the start, y to the left, z up (right-handed).
- Section coordinates (s, u, v): s chainage along the horizontal alignment (m), u lateral
  offset to the left of the alignment (m), v height above the invert (m). Sections are vertical
  planes normal to the horizontal alignment; a vertical grade shifts each section up by g*s.

The lining is described in polar form around a profile centre (u_c, v_c): radius rho(theta)
sampled on a uniform angle grid and linearly interpolated in theta, minus optional smooth bumps
(local deformations). This polar function *is* the true surface: every ring point, visibility
test and surface distance uses it, so "on the surface" is exact to floating-point precision.
Profiles must be star-shaped about their centre (true for horseshoe, circular and the usual
design sections).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property, lru_cache
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import TunnelgraphError

Array = NDArray[np.float64]
TWO_PI = 2.0 * np.pi


@dataclass(frozen=True)
class Profile:
    """A closed design cross-section in polar form about (u_c, v_c).

    `rho[k]` is the radius (m) at angle `theta_k = -pi + k * 2pi / n` (rad, counter-clockwise
    from the +u axis); the last sample wraps to the first.
    """

    center_u: float
    center_v: float
    rho: Array
    name: str = "profile"

    @property
    def n(self) -> int:
        return int(self.rho.shape[0])

    def radius(self, theta: ArrayLike) -> Array:
        """Design radius (m) at polar angle `theta` (rad), linear interpolation in theta."""
        x = (np.asarray(theta, dtype=float) + np.pi) * (self.n / TWO_PI)
        x = np.mod(x, self.n)
        k = np.floor(x).astype(np.int64)
        f = x - k
        k = np.minimum(k, self.n - 1)
        return self.rho[k] * (1.0 - f) + self.rho[(k + 1) % self.n] * f

    def polyline(self) -> Array:
        """The profile as an (n, 2) closed polyline of (u, v) points (m)."""
        theta = -np.pi + np.arange(self.n) * (TWO_PI / self.n)
        return np.stack(
            [self.center_u + self.rho * np.cos(theta), self.center_v + self.rho * np.sin(theta)],
            axis=1,
        )

    @property
    def width(self) -> float:
        pts = self.polyline()
        return float(pts[:, 0].max() - pts[:, 0].min())

    @property
    def height(self) -> float:
        pts = self.polyline()
        return float(pts[:, 1].max() - pts[:, 1].min())


def profile_from_polyline(
    points: ArrayLike, n: int = 7200, center: tuple[float, float] | None = None, name: str = ""
) -> Profile:
    """Build a polar `Profile` from a closed polyline or an unordered point set of (u, v) in m.

    The points are ordered by polar angle about `center` (default: the mean of the points),
    joined into a closed polygon and intersected exactly with `n` uniformly spaced rays from the
    centre. Raises TunnelgraphError if the shape is not star-shaped about the centre.
    """
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 3:
        raise TunnelgraphError(f"profile {name!r}: need at least 3 points of (x, y)")
    if not np.all(np.isfinite(pts)):
        raise TunnelgraphError(f"profile {name!r}: non-finite coordinates")
    c = pts.mean(axis=0) if center is None else np.asarray(center, dtype=float)
    c = c.astype(float)
    ang = np.arctan2(pts[:, 1] - c[1], pts[:, 0] - c[0])
    turn = np.diff(np.unwrap(np.r_[ang, ang[:1]]))
    if np.all(turn >= -1e-12) or np.all(turn <= 1e-12):
        poly = pts  # an ordered outline going once around the centre
    else:
        # An unordered point set (a digitised section): order it by polar angle, then make
        # sure the result is a plausible outline and not a zig-zag between two branches.
        poly = pts[np.argsort(ang, kind="stable")]
        edges = np.linalg.norm(np.roll(poly, -1, axis=0) - poly, axis=1)
        radius = np.median(np.linalg.norm(poly - c, axis=1))
        if edges.max() > 0.2 * radius:
            raise TunnelgraphError(
                f"profile {name!r}: the points do not form a star-shaped outline about "
                f"({c[0]:.3f}, {c[1]:.3f}) (a gap of {edges.max():.3f} m after ordering them "
                "by angle)"
            )
    # Uniform rays from the centre, intersected with every polygon edge (exact, vectorised).
    theta = -np.pi + np.arange(n) * (TWO_PI / n)
    d = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    a = poly - c
    b = np.roll(poly, -1, axis=0) - c
    e = b - a
    # Solve t*d = a + w*e for t >= 0, 0 <= w <= 1.
    denom = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (a[None, :, 0] * e[None, :, 1] - a[None, :, 1] * e[None, :, 0]) / denom
        w = (a[None, :, 0] * d[:, None, 1] - a[None, :, 1] * d[:, None, 0]) / denom
    ok = (np.abs(denom) > 1e-15) & (w >= -1e-12) & (w <= 1 + 1e-12) & (t > 0)
    hits = np.where(ok, t, np.inf)
    rho = hits.min(axis=1)
    if not np.all(np.isfinite(rho)):
        raise TunnelgraphError(f"profile {name!r}: not closed around its centre")
    # Star-shapedness: each ray must cross the boundary exactly once (ignoring vertex doubles).
    far = np.where(ok & (hits > rho[:, None] * (1 + 1e-6) + 1e-9), 1, 0).sum(axis=1)
    if np.any(far > 0):
        raise TunnelgraphError(
            f"profile {name!r}: not star-shaped about its centre ({c[0]:.3f}, {c[1]:.3f})"
        )
    return Profile(center_u=float(c[0]), center_v=float(c[1]), rho=rho, name=name)


def horseshoe_points(width: float, height: float, samples: int = 7200) -> Array:
    """Arched section: flat invert, vertical walls, semicircular crown of radius width/2 (m).

    The arch vertices sit on the polar grid of a `samples`-point Profile centred at the arch
    centre (0, height - width/2), so that profile's crown is an exact circle.
    """
    n_arc = samples // 2 + 1
    r = width / 2.0
    wall = height - r
    if wall < 0:
        raise TunnelgraphError(f"horseshoe profile: height {height} < width/2 {r}")
    phi = np.linspace(0.0, np.pi, n_arc)
    arch = np.stack([r * np.cos(phi), wall + r * np.sin(phi)], axis=1)
    corners = np.array([[-r, 0.0], [r, 0.0]])
    return np.vstack([corners[1:], arch, corners[:1]])


def circle_points(diameter: float, n: int = 7200) -> Array:
    """Circular section of the given diameter (m) with its lowest point at v = 0.

    Vertices sit on the polar grid of an n-point Profile centred at (0, diameter/2), so that
    profile is an exact circle."""
    r = diameter / 2.0
    phi = np.linspace(-np.pi, np.pi, n, endpoint=False)
    return np.stack([r * np.cos(phi), r + r * np.sin(phi)], axis=1)


def read_profile_file(path: str | Path) -> Array:
    """Read a design profile: whitespace `x y` in metres per line; `#` lines are comments.

    The file is read as bytes so comments in any encoding are ignored. The points are shifted so
    that the section is centred laterally and its lowest point is at v = 0.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise TunnelgraphError(f"{path}: cannot read profile file ({exc.strerror})") from None
    rows = []
    for lineno, line in enumerate(raw.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith(b"#"):
            continue
        parts = line.split()
        try:
            rows.append((float(parts[0]), float(parts[1])))
        except (ValueError, IndexError):
            raise TunnelgraphError(
                f"{path}:{lineno}: expected two numbers 'x y' in metres"
            ) from None
    pts = np.array(rows, dtype=float).reshape(-1, 2)
    if len(pts) < 3:
        raise TunnelgraphError(f"{path}: a profile needs at least 3 points, found {len(pts)}")
    pts[:, 0] -= 0.5 * (pts[:, 0].min() + pts[:, 0].max())
    pts[:, 1] -= pts[:, 1].min()
    return pts


def design_profile(
    kind: str,
    width: float = 8.8,
    height: float = 6.4,
    diameter: float = 8.0,
    path: str | Path | None = None,
    samples: int = 7200,
) -> Profile:
    """A design cross-section: "horseshoe" (width x height, m), "circular" (diameter, m) or
    "polyline" (read from `path`, `read_profile_file`), as a `samples`-point polar Profile.
    Cached (the exact ray intersection is O(samples x vertices)); a file's profile is cached
    on its path, size and modification time; the returned radii are read-only."""
    stamp = None
    if kind == "polyline" and path is not None and Path(path).is_file():
        st = Path(path).stat()
        stamp = (st.st_size, st.st_mtime_ns)
    return _design_profile(
        kind,
        float(width),
        float(height),
        float(diameter),
        None if path is None else str(path),
        stamp,
        int(samples),
    )


@lru_cache(maxsize=16)
def _design_profile(
    kind: str,
    width: float,
    height: float,
    diameter: float,
    path: str | None,
    stamp: tuple[int, int] | None,
    samples: int,
) -> Profile:
    prof = _build_design_profile(kind, width, height, diameter, path, samples)
    prof.rho.flags.writeable = False
    return prof


def _build_design_profile(
    kind: str, width: float, height: float, diameter: float, path: str | None, samples: int
) -> Profile:
    if kind == "horseshoe":
        return profile_from_polyline(
            horseshoe_points(width, height, samples),
            samples,
            center=(0.0, height - width / 2),
            name="horseshoe",
        )
    if kind == "circular":
        return profile_from_polyline(
            circle_points(diameter, samples), samples, center=(0.0, diameter / 2), name="circular"
        )
    if kind != "polyline" or path is None:
        raise TunnelgraphError(f"profile: unknown kind {kind!r} (or a polyline without a path)")
    return profile_from_polyline(read_profile_file(path), samples, name=Path(path).name)


@dataclass(frozen=True)
class Alignment:
    """Horizontal alignment (straight or circular arc) plus a constant vertical grade.

    `radius`: signed horizontal radius (m); positive turns left (+y), None or inf for straight.
    `grade`: rise per metre of chainage (dimensionless).
    """

    radius: float | None = None
    grade: float = 0.0

    @property
    def straight(self) -> bool:
        return self.radius is None or not np.isfinite(self.radius)

    def heading(self, s: ArrayLike) -> Array:
        """Heading of the horizontal tangent at chainage s, rad counter-clockwise from world x."""
        s = np.asarray(s, dtype=float)
        return np.zeros_like(s) if self.straight else s / float(self.radius)  # type: ignore[arg-type]

    def section_to_world(self, s: ArrayLike, u: ArrayLike, v: ArrayLike) -> Array:
        """World points (..., 3) from section coordinates (m)."""
        s, u, v = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (s, u, v)))
        z = v + self.grade * s
        if self.straight:
            return np.stack([s, u, z], axis=-1)
        R = float(self.radius)  # type: ignore[arg-type]
        phi = s / R
        return np.stack([(R - u) * np.sin(phi), R - (R - u) * np.cos(phi), z], axis=-1)

    def world_to_section(self, p: ArrayLike) -> tuple[Array, Array, Array]:
        """Section coordinates (s, u, v) of world points (..., 3)."""
        p = np.asarray(p, dtype=float)
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        if self.straight:
            s, u = x, y
        else:
            R = float(self.radius)  # type: ignore[arg-type]
            sg = np.sign(R)
            u = R - sg * np.hypot(x, R - y)
            s = R * np.arctan2(sg * x, sg * (R - y))
        return s, u, z - self.grade * s

    def frame(self, s: ArrayLike) -> Array:
        """wTs (..., 4, 4): section frame at chainage s (x tangent, y left, z up), on the invert."""
        s = np.asarray(s, dtype=float)
        h = self.heading(s)
        c, sn = np.cos(h), np.sin(h)
        T = np.zeros(s.shape + (4, 4))
        T[..., 0, 0], T[..., 1, 0] = c, sn
        T[..., 0, 1], T[..., 1, 1] = -sn, c
        T[..., 2, 2] = 1.0
        T[..., :3, 3] = self.section_to_world(s, 0.0, 0.0)
        T[..., 3, 3] = 1.0
        return T


@dataclass(frozen=True)
class Bump:
    """A smooth local deformation of the lining: Gaussian in chainage and in arc length.

    `amplitude` (m) is positive inward (the lining intrudes into the tunnel).
    """

    chainage: float
    angle: float  # polar angle about the profile centre, rad
    amplitude: float
    sigma_axial: float
    sigma_arc: float


@dataclass(frozen=True)
class Tunnel:
    """The true lining: a profile swept along an alignment, with optional bumps."""

    profile: Profile
    alignment: Alignment = field(default_factory=Alignment)
    length: float = 30.0
    bumps: tuple[Bump, ...] = ()

    def polar(self, p: ArrayLike) -> tuple[Array, Array, Array]:
        """(s, theta, r): chainage, polar angle and radius about the profile centre of points."""
        s, u, v = self.alignment.world_to_section(p)
        du, dv = u - self.profile.center_u, v - self.profile.center_v
        return s, np.arctan2(dv, du), np.hypot(du, dv)

    def surface_radius(self, s: ArrayLike, theta: ArrayLike) -> Array:
        """True lining radius (m) at chainage s and polar angle theta, bumps included."""
        s = np.asarray(s, dtype=float)
        theta = np.asarray(theta, dtype=float)
        rho = self.profile.radius(theta)
        for b in self.bumps:
            dth = np.angle(np.exp(1j * (theta - b.angle)))
            arc = dth * float(self.profile.radius(b.angle))
            rho = rho - b.amplitude * np.exp(
                -0.5 * ((s - b.chainage) / b.sigma_axial) ** 2 - 0.5 * (arc / b.sigma_arc) ** 2
            )
        return rho

    def inside(self, p: ArrayLike) -> Array:
        """Signed radial clearance (m): > 0 inside the lining, 0 on it, < 0 outside."""
        s, theta, r = self.polar(p)
        return self.surface_radius(s, theta) - r

    def surface_point(self, s: ArrayLike, theta: ArrayLike) -> Array:
        """World point (..., 3) on the true lining at chainage s and polar angle theta."""
        s, theta = np.broadcast_arrays(np.asarray(s, float), np.asarray(theta, float))
        rho = self.surface_radius(s, theta)
        u = self.profile.center_u + rho * np.cos(theta)
        v = self.profile.center_v + rho * np.sin(theta)
        return self.alignment.section_to_world(s, u, v)

    def surface_frame(self, s: float, theta: float) -> Array:
        """wTm (4, 4) of a flat marker on the lining: z into the tunnel, y along the profile
        towards increasing theta (up the wall), x = y cross z. Tangents by central differences
        of one polar grid step."""
        eps = TWO_PI / self.profile.n
        p = self.surface_point(s, theta)
        ys = self.surface_point(s, theta + eps) - self.surface_point(s, theta - eps)
        xs = self.surface_point(s + eps, theta) - self.surface_point(s - eps, theta)
        y = ys / np.linalg.norm(ys)
        n = np.cross(ys, xs)
        n /= np.linalg.norm(n)
        # Point the normal into the tunnel (towards the profile centre).
        centre = self.alignment.section_to_world(s, self.profile.center_u, self.profile.center_v)
        if np.dot(n, centre - p) < 0:
            n = -n
        x = np.cross(y, n)
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, n, p
        return T

    @cached_property
    def convex_straight(self) -> bool:
        """True when every lining point sees every other one (straight, convex, no bumps)."""
        if not self.alignment.straight or self.bumps:
            return False
        pts = self.profile.polyline()
        e = np.roll(pts, -1, axis=0) - pts
        cross = e[:, 0] * np.roll(e, -1, axis=0)[:, 1] - e[:, 1] * np.roll(e, -1, axis=0)[:, 0]
        return bool(np.all(cross >= -1e-9))


def cast_rays(
    tunnel: Tunnel,
    origins: ArrayLike,
    directions: ArrayLike,
    step: float = 0.5,
    t_max: float = 200.0,
    tol: float = 1e-12,
) -> Array:
    """Distance t (m) along each ray to its first exit through the lining; NaN if none.

    Rays start inside the tunnel; a coarse march of `step` m brackets the first sign change of
    the clearance, then the Illinois variant of regula falsi refines it to `tol`.
    """
    o = np.asarray(origins, dtype=float).reshape(-1, 3)
    d = np.asarray(directions, dtype=float).reshape(-1, 3)
    o, d = np.broadcast_arrays(o, d)
    n = o.shape[0]
    t_lo = np.zeros(n)
    f_lo = tunnel.inside(o)
    t_hi = np.full(n, np.nan)
    f_hi = np.full(n, np.nan)
    active = f_lo > 0
    t = 0.0
    while np.any(active) and t < t_max:
        t += step
        idx = np.flatnonzero(active)
        f = tunnel.inside(o[idx] + t * d[idx])
        out = f <= 0
        done = idx[out]
        t_hi[done], f_hi[done] = t, f[out]
        keep = idx[~out]
        t_lo[keep], f_lo[keep] = t, f[~out]
        active[done] = False
    ok = np.isfinite(t_hi)
    idx = np.flatnonzero(ok)
    a, fa, b, fb = t_lo[idx], f_lo[idx], t_hi[idx], f_hi[idx]
    side = np.zeros(idx.size, dtype=np.int8)
    for _ in range(100):
        if idx.size == 0 or np.all((b - a) <= tol):
            break
        with np.errstate(divide="ignore", invalid="ignore"):
            c = (a * fb - b * fa) / (fb - fa)
        c = np.where(np.isfinite(c) & (c > a) & (c < b), c, 0.5 * (a + b))
        fc = tunnel.inside(o[idx] + c[:, None] * d[idx])
        exact = fc == 0
        left = (fc > 0) & ~exact
        # Illinois: halve the retained end's value when the same side is kept twice.
        fb = np.where(left & (side == 1), fb * 0.5, fb)
        fa = np.where(~left & ~exact & (side == -1), fa * 0.5, fa)
        a = np.where(left | exact, c, a)
        fa = np.where(left, fc, np.where(exact, 0.0, fa))
        b = np.where(~left | exact, c, b)
        fb = np.where(~left & ~exact, fc, np.where(exact, 0.0, fb))
        side = np.where(left, 1, np.where(exact, 0, -1)).astype(np.int8)
        stop = (np.abs(fc) <= tol) | ((b - a) <= tol)
        a = np.where(stop, c, a)
        b = np.where(stop, c, b)
    dist = np.full(n, np.nan)
    dist[idx] = 0.5 * (a + b)
    return dist


def line_of_sight_clear(
    tunnel: Tunnel, eye: ArrayLike, targets: ArrayLike, samples: int = 24, margin: float = 1e-3
) -> NDArray[np.bool_]:
    """True where the segment from `eye` (3,) or (N, 3) to each target stays inside the tunnel.

    The segment is sampled at `samples` interior points, leaving out the last `margin` m at the
    target (the target itself lies on the lining).
    """
    eye = np.asarray(eye, dtype=float)
    tg = np.asarray(targets, dtype=float).reshape(-1, 3)
    if tunnel.convex_straight:
        return np.ones(tg.shape[0], dtype=bool)
    vec = tg - eye
    length = np.linalg.norm(vec, axis=1)
    frac = np.linspace(0.0, 1.0, samples + 2)[1:-1]
    frac = frac[None, :] * np.clip(1.0 - margin / np.maximum(length, 1e-9), 0.0, 1.0)[:, None]
    pts = np.broadcast_to(eye, tg.shape)[:, None, :] + frac[..., None] * vec[:, None, :]
    return np.all(tunnel.inside(pts) > 0, axis=1)
