"""The lining against its design profile: deviation, developed map, local deformations,
convergence, ovality and clearance.

Input: the cloud in section coordinates (s, u, v) of the tunnel frame (`deliver.frame`) and
the design `Profile` (polar about its centre). Sign convention (as `tunnel.Bump`): deviation =
design radius - measured radius, positive where the lining lies *inside* the design (intrudes
into the tunnel), in metres.

- The *developed map*: the deviation's median per cell of chainage x polar angle.
- *Local deformations*: the map minus a smooth background (a median over a window several times
  a local deformation's size, which leaves the survey's long-wave shape errors out of the
  detection), cells beyond a threshold grouped into connected regions, each measured by a
  least-squares Gaussian bump with a local linear background fitted to the map (amplitude,
  chainage, angle, widths).
- *Convergence*: at stations along the chainage, chords between standard points of the ring
  (pairs of polar angles), measured minus design; *ovality*: the spread of the diameters'
  deviation from design over the mean design diameter ((D_max - D_min) / D for a circular
  design, the common definition).
- *Clearance*: regions where the lining intrudes beyond a tolerance, listed by chainage.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..errors import TunnelgraphError
from ..tunnel import Profile

Array = NDArray[np.float64]


@dataclass(frozen=True)
class DevelopedMap:
    """Median deviation (m) per cell: `median` (S, A), NaN where no point; `count` (S, A)."""

    s_edges: Array  # (S+1,) chainage (m)
    angle_edges: Array  # (A+1,) polar angle about the profile centre (rad), -pi..pi
    median: Array
    count: NDArray[np.int64]

    @property
    def s_centres(self) -> Array:
        return np.asarray(0.5 * (self.s_edges[1:] + self.s_edges[:-1]))

    @property
    def angle_centres(self) -> Array:
        return np.asarray(0.5 * (self.angle_edges[1:] + self.angle_edges[:-1]))


@dataclass(frozen=True)
class Anomaly:
    """A local deformation: Gaussian in chainage and in arc length (as `tunnel.Bump`)."""

    chainage_m: float
    angle_deg: float  # polar angle about the profile centre (90 = crown)
    amplitude_m: float  # + inward (intrusion), - outward
    sigma_axial_m: float
    sigma_arc_m: float
    area_m2: float  # of the cells beyond the threshold
    peak_m: float  # the map's extreme cell (background removed)


@dataclass(frozen=True)
class Station:
    """Convergence and ovality at one chainage (m); chords in m, NaN where unmeasured."""

    chainage_m: float
    n_points: int
    chord_design_m: Array  # (P,) per chord pair
    chord_measured_m: Array
    ovality: float  # (max - min) of the diameters' deviation / mean design diameter


@dataclass(frozen=True)
class Violation:
    """A region where the lining intrudes beyond the clearance tolerance."""

    chainage_from_m: float
    chainage_to_m: float
    angle_from_deg: float
    angle_to_deg: float
    max_intrusion_m: float


@dataclass(frozen=True)
class Deformation:
    """Everything `analyse` measures; `noise_m`: robust σ (1.4826 MAD) of the map after its
    background is removed, the level a detection must stand out of."""

    map: DevelopedMap  # the deviation along the design's normal (m, + inward)
    local: Array  # (S, A) the map with each ring's rigid shift removed (m)
    ring_shift_m: Array  # (S, 2) that shift (u, v) per chainage row (m)
    background: Array  # (S, A) smooth part of `local` (m)
    anomalies: tuple[Anomaly, ...]
    stations: tuple[Station, ...]
    violations: tuple[Violation, ...]
    chords_deg: tuple[tuple[float, float], ...]
    threshold_m: float
    tolerance_m: float
    noise_m: float
    deviation_rms_m: float
    deviation_p95_m: float


def polar(s: Array, u: Array, v: Array, profile: Profile) -> tuple[Array, Array]:
    """(theta, r): polar angle (rad) and radius (m) of section points about the profile
    centre."""
    du, dv = np.asarray(u) - profile.center_u, np.asarray(v) - profile.center_v
    return np.arctan2(dv, du), np.hypot(du, dv)


def radial_deviation(s: Array, u: Array, v: Array, profile: Profile) -> tuple[Array, Array]:
    """(theta, deviation): design radius - measured radius (m, + inward) of every point."""
    th, r = polar(s, u, v, profile)
    return th, profile.radius(th) - r


def design_scene(profile: Profile, half_length: float = 5.0):  # type: ignore[no-untyped-def]
    """An Open3D `RaycastingScene` of the design profile swept straight along x (a closed
    prism of +-`half_length` m; points are queried at x = 0, and short triangles keep float32
    exact): in section coordinates (s, u, v) the design surface does not
    depend on the chainage, so distances to it are 2D distances to the profile."""
    import open3d as o3d

    poly = profile.polyline()
    n = len(poly)
    c = [profile.center_u, profile.center_v]
    verts = np.vstack(
        [
            np.c_[np.full(n, -half_length), poly],
            np.c_[np.full(n, half_length), poly],
            [[-half_length, *c], [half_length, *c]],
        ]
    ).astype(np.float32)
    i = np.arange(n)
    j = (i + 1) % n
    tri = np.r_[
        np.c_[i, j, n + i],
        np.c_[j, n + j, n + i],
        np.c_[np.full(n, 2 * n), j, i],
        np.c_[np.full(n, 2 * n + 1), n + i, n + j],
    ].astype(np.uint32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(verts), o3d.core.Tensor(tri))  # type: ignore[call-overload]
    return scene


def normal_deviation(u: Array, v: Array, profile: Profile) -> Array:
    """Distance (m) of section points to the design profile along its normal (the closest
    point of the profile, by Open3D's ray-casting scene), + where the point lies inside the
    design (intrusion). Unlike the radial deviation it does not grow where the lining meets
    the radius at a grazing angle (a horseshoe's invert corners)."""
    import open3d as o3d

    q = np.c_[np.zeros(len(u)), u, v].astype(np.float32)
    d = design_scene(profile).compute_distance(o3d.core.Tensor(q)).numpy().astype(float)  # type: ignore[call-overload]
    th, r = polar(u, u, v, profile)
    return np.where(r < profile.radius(th), d, -d)


MIN_CELL_POINTS = 5  # fewer: no median (1 % of a ring's pixels are spurious; occlusion edges)
MIN_VIOLATION_CELLS = 2  # a single cell at an occlusion's edge can read 100+ mm (paper, seed 7)


def developed_map(
    s: Array, theta: Array, dev: Array, ds: float, dangle: float, min_points: int = MIN_CELL_POINTS
) -> DevelopedMap:
    """The deviation's median per cell of `ds` m chainage x `dangle` rad of polar angle (NaN
    where a cell has fewer than `min_points` points; `count` keeps them all)."""
    if ds <= 0 or dangle <= 0:
        raise TunnelgraphError("developed map: cell sizes must be positive")
    s0, s1 = float(np.min(s)), float(np.max(s))
    ns = max(1, int(np.ceil((s1 - s0) / ds)))
    na = max(1, int(np.round(2 * np.pi / dangle)))
    s_edges = np.asarray(s0 + ds * np.arange(ns + 1), float)
    a_edges = np.linspace(-np.pi, np.pi, na + 1)
    i = np.clip(((s - s0) / ds).astype(np.int64), 0, ns - 1)
    j = np.clip(((theta + np.pi) / (2 * np.pi) * na).astype(np.int64), 0, na - 1)
    cell = i * na + j
    order = np.argsort(cell, kind="stable")
    cs, dv = cell[order], dev[order]
    starts = np.flatnonzero(np.r_[True, cs[1:] != cs[:-1]])
    ends = np.r_[starts[1:], len(cs)]
    med = np.full(ns * na, np.nan)
    cnt = np.zeros(ns * na, np.int64)
    for a, b in zip(starts, ends, strict=True):
        cnt[cs[a]] = b - a
        if b - a >= min_points:
            med[cs[a]] = np.median(dv[a:b])
    return DevelopedMap(s_edges, a_edges, med.reshape(ns, na), cnt.reshape(ns, na))


def inward_normals(profile: Profile, theta: Array) -> Array:
    """(A, 2) unit normals of the design profile pointing into the tunnel at polar angles
    `theta` (central differences of the polar curve)."""
    eps = 2 * np.pi / profile.n

    def pt(a: Array) -> Array:
        r = profile.radius(a)
        return np.stack([r * np.cos(a), r * np.sin(a)], axis=-1)

    tan = pt(theta + eps) - pt(theta - eps)
    n = np.stack([-tan[:, 1], tan[:, 0]], axis=-1)  # left of a counter-clockwise tangent
    return np.asarray(n / np.linalg.norm(n, axis=1, keepdims=True))


def ring_shifts(m: DevelopedMap, profile: Profile, iterations: int = 5) -> Array:
    """(S, 2) rigid (u, v) shift of each chainage row of the map that best explains its
    deviations (robust least squares, Huber weights at 1.5 robust sigma): a ring displaced by
    d reads n(theta) . d more intrusion. A local deformation covers a small part of the ring
    and hardly moves it; a pose error of the survey moves the whole ring."""
    n = inward_normals(profile, m.angle_centres)
    out = np.zeros((m.median.shape[0], 2))
    for i, row in enumerate(m.median):
        ok = np.isfinite(row)
        if ok.sum() < 20:
            continue
        A, y = n[ok], row[ok]
        w = np.ones(len(y))
        d = np.zeros(2)
        for _ in range(iterations):
            sw = np.sqrt(w)
            d = np.linalg.lstsq(A * sw[:, None], y * sw, rcond=None)[0]
            e = y - A @ d
            sig = 1.4826 * np.median(np.abs(e)) + 1e-6
            k = 1.5 * sig
            w = np.where(np.abs(e) <= k, 1.0, k / np.abs(e))
        out[i] = d
    return out


def nan_median_filter(grid: Array, size: tuple[int, int], chunk: int = 64) -> Array:
    """Median over a (size_s, size_a) window ignoring NaN; the angle axis wraps around the
    ring, the chainage axis ends at the survey's ends (windows shrink there). Vectorised over
    sliding windows, `chunk` rows at a time (memory ~ chunk x A x window)."""
    import warnings

    from numpy.lib.stride_tricks import sliding_window_view

    ks, ka = size
    ps, pa = ks // 2, ka // 2
    ns, na = grid.shape
    wrapped = np.concatenate([grid[:, na - pa :], grid, grid[:, :pa]], axis=1) if pa else grid
    padded = np.pad(wrapped, ((ps, ps), (0, 0)), constant_values=np.nan)
    out = np.empty_like(grid)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN windows give NaN
        for i0 in range(0, ns, chunk):
            i1 = min(ns, i0 + chunk)
            win = sliding_window_view(padded[i0 : i1 + 2 * ps], (ks, ka))
            out[i0:i1] = np.nanmedian(win.reshape(i1 - i0, na, -1), axis=2)
    return out


def _fit_bump(
    m: DevelopedMap, hp: Array, profile: Profile, i: int, j: int, window_m: float
) -> tuple[float, float, float, float, float] | None:
    """Least-squares Gaussian bump (amplitude, s0, theta0, sigma_s, sigma_arc) with a local
    linear background on the map cells within `window_m` of cell (i, j)."""
    from scipy.optimize import least_squares

    sc, ac = m.s_centres, m.angle_centres
    s0, a0 = sc[i], ac[j]
    rho = float(profile.radius(a0))
    S, A = np.meshgrid(sc, ac, indexing="ij")
    arc = np.angle(np.exp(1j * (A - a0))) * rho
    sel = (np.abs(S - s0) <= window_m) & (np.abs(arc) <= window_m) & np.isfinite(m.median)
    if sel.sum() < 12:
        return None
    x_s, x_a, y = S[sel] - s0, arc[sel], m.median[sel]
    amp0 = float(hp[i, j])

    def model(p: Array) -> Array:
        a, ds, da, ss, sa, b0, b1, b2 = p
        g = np.exp(-0.5 * ((x_s - ds) / ss) ** 2 - 0.5 * ((x_a - da) / sa) ** 2)
        return np.asarray(a * g + b0 + b1 * x_s + b2 * x_a)

    p0 = np.array([amp0, 0.0, 0.0, 0.4, 0.4, float(np.median(y)) - 0.0, 0.0, 0.0])
    lo = [-np.inf, -window_m, -window_m, 0.05, 0.05, -np.inf, -np.inf, -np.inf]
    hi = [np.inf, window_m, window_m, window_m, window_m, np.inf, np.inf, np.inf]
    p0[5] = float(np.median(y[np.abs(y - np.median(y)) < 3 * np.std(y) + 1e-9])) - 0.0
    sol = least_squares(lambda p: model(p) - y, p0, bounds=(lo, hi), loss="soft_l1", f_scale=0.005)
    a, ds, da, ss, sa = sol.x[:5]
    return float(a), float(s0 + ds), float(a0 + da / rho), float(ss), float(sa)


def label_ring(mask: NDArray[np.bool_]) -> NDArray[np.int64]:
    """Connected regions (8-connected) of a chainage x angle mask; the angle axis is closed,
    so regions meeting across -pi/pi are one."""
    from scipy.ndimage import label

    lab, n = label(mask, structure=np.ones((3, 3)))
    lab = np.asarray(lab, np.int64)
    if n and lab.shape[1] > 1:
        for i in range(lab.shape[0]):
            for di in (-1, 0, 1):
                k = i + di
                if not 0 <= k < lab.shape[0]:
                    continue
                a, b = lab[i, 0], lab[k, -1]
                if a and b and a != b:
                    lab[lab == b] = a
    return lab


def angle_range(angles: Array) -> tuple[float, float]:
    """(from, to) rad of the shortest arc, counter-clockwise, that holds all `angles`."""
    a = np.sort(np.mod(angles, 2 * np.pi))
    gaps = np.diff(np.r_[a, a[0] + 2 * np.pi])
    k = int(np.argmax(gaps))
    lo, hi = a[(k + 1) % len(a)], a[k]
    return float(np.angle(np.exp(1j * lo))), float(np.angle(np.exp(1j * hi)))


def regions(
    hp: Array, m: DevelopedMap, profile: Profile, threshold: float, min_area_m2: float
) -> Iterator[tuple[float, NDArray[np.bool_], float]]:
    """(sign, cells, area m^2) of every connected region of sign * hp > threshold (m), inward
    (+1) then outward (-1), of at least `min_area_m2` on the lining."""
    cell_area = np.diff(m.s_edges)[:, None] * (
        np.diff(m.angle_edges)[None, :] * profile.radius(m.angle_centres)[None, :]
    )
    for sign in (1.0, -1.0):
        lab = label_ring(np.nan_to_num(sign * hp, nan=0.0) > threshold)
        for k in np.unique(lab[lab > 0]):
            reg = lab == k
            area = float(cell_area[reg].sum())
            if area >= min_area_m2:
                yield sign, reg, area


def find_anomalies(
    m: DevelopedMap,
    background: Array,
    profile: Profile,
    threshold: float,
    min_area_m2: float,
    window_m: float,
) -> tuple[Anomaly, ...]:
    """The `regions` of |map - background| > threshold (m), each measured by `_fit_bump`."""
    hp = m.median - background
    out = []
    for sign, reg, area in regions(hp, m, profile, threshold, min_area_m2):
        vals = np.where(reg, sign * np.nan_to_num(hp, nan=0.0), -np.inf)
        i, j = np.unravel_index(int(np.argmax(vals)), vals.shape)
        fit = _fit_bump(m, hp, profile, int(i), int(j), window_m)
        peak = float(hp[i, j])
        if fit is None:
            fit = (peak, float(m.s_centres[i]), float(m.angle_centres[j]), np.nan, np.nan)
        a, s0, th, ss, sa = fit
        out.append(Anomaly(s0, float(np.degrees(np.angle(np.exp(1j * th)))), a, ss, sa, area, peak))
    return tuple(sorted(out, key=lambda x: x.chainage_m))


def _radius_at(theta: Array, dev: Array, profile: Profile, at: float, half: float) -> float:
    """Measured radius (m) at polar angle `at`: the design radius there minus the median
    deviation of the points within `half` rad (a median of radii would be biased where the
    design radius changes fast with the angle, at a horseshoe's invert corners)."""
    d = np.abs(np.angle(np.exp(1j * (theta - at))))
    sel = d <= half
    if sel.sum() < 5:
        return float("nan")
    return float(profile.radius(at)) - float(np.median(dev[sel]))


def stations(
    s: Array,
    theta: Array,
    dev: Array,
    profile: Profile,
    at: Array,
    chords_deg: tuple[tuple[float, float], ...],
    half_width_m: float,
    half_angle_deg: float = 1.0,
) -> tuple[Station, ...]:
    """Convergence chords and ovality at each chainage of `at` (m) from the points within
    `half_width_m` of it (`theta` about the profile centre, `dev` their radial deviation)."""
    half = np.radians(half_angle_deg)
    out = []
    diam_angles = np.radians(np.arange(0.0, 180.0, 5.0))
    for c in np.asarray(at, float):
        sel = np.abs(s - c) <= half_width_m
        th, dd_ = theta[sel], dev[sel]

        def point(a_deg: float, th: Array = th, dd_: Array = dd_) -> Array:
            a = np.radians(a_deg)
            rad = _radius_at(th, dd_, profile, a, half)
            return np.array([np.cos(a), np.sin(a)]) * rad

        def design(a_deg: float) -> Array:
            a = np.radians(a_deg)
            return np.array([np.cos(a), np.sin(a)]) * float(profile.radius(a))

        cd = np.array([np.linalg.norm(design(a) - design(b)) for a, b in chords_deg])
        cm = np.array([np.linalg.norm(point(a) - point(b)) for a, b in chords_deg])
        if len(th):
            dm = np.array(
                [
                    _radius_at(th, dd_, profile, a, half)
                    + _radius_at(th, dd_, profile, a + np.pi, half)
                    for a in diam_angles
                ]
            )
        else:
            dm = np.full(len(diam_angles), np.nan)
        dd = profile.radius(diam_angles) + profile.radius(diam_angles + np.pi)
        ddev = dm - dd
        ov = (
            float((np.nanmax(ddev) - np.nanmin(ddev)) / np.mean(dd))
            if np.isfinite(ddev).sum() >= 3
            else float("nan")
        )
        out.append(Station(float(c), int(sel.sum()), cd, cm, ov))
    return tuple(out)


def violations(m: DevelopedMap, tolerance: float) -> tuple[Violation, ...]:
    """Connected regions of the map intruding beyond `tolerance` (m) of at least
    `MIN_VIOLATION_CELLS` cells, by chainage; angles of a region from its first to its last
    cell counter-clockwise (the region may cross 180)."""
    lab = label_ring(np.nan_to_num(m.median, nan=-np.inf) > tolerance)
    da = np.diff(m.angle_edges)[0]
    out = []
    for k in np.unique(lab[lab > 0]):
        i, j = np.nonzero(lab == k)
        if len(i) < MIN_VIOLATION_CELLS:
            continue
        lo, hi = angle_range(m.angle_centres[j])
        out.append(
            Violation(
                float(m.s_edges[i.min()]),
                float(m.s_edges[i.max() + 1]),
                float(np.degrees(lo - 0.5 * da)),
                float(np.degrees(hi + 0.5 * da)),
                float(np.max(m.median[i, j])),
            )
        )
    return tuple(sorted(out, key=lambda x: (x.chainage_from_m, x.angle_from_deg)))


def _local_map(
    m: DevelopedMap,
    profile: Profile,
    settings: DeformationSettings,
    mask: NDArray[np.bool_] | None,
) -> tuple[Array, Array, Array]:
    """(local, ring shifts (S, 2), background): the map minus each ring's rigid shift and what
    persists along the tunnel (`systematic_m`), and that map's smooth background; the cells of
    `mask` take no part in estimating them."""
    est = m.median if mask is None else np.where(mask, np.nan, m.median)
    n = inward_normals(profile, m.angle_centres)
    if settings.ring_shift:
        shift = ring_shifts(DevelopedMap(m.s_edges, m.angle_edges, est, m.count), profile)
    else:
        shift = np.zeros((m.median.shape[0], 2))
    local = m.median - shift @ n.T
    est = est - shift @ n.T
    if settings.systematic_m > 0:
        k = max(3, int(round(settings.systematic_m / settings.cell_m)) | 1)
        sysm = nan_median_filter(est, (k, 1))
        local, est = local - sysm, est - sysm
    rho = float(np.mean(profile.rho))
    ks = max(3, int(round(settings.background_m / settings.cell_m)) | 1)
    ka = max(3, int(round(np.degrees(settings.background_m / rho) / settings.cell_deg)) | 1)
    bg = nan_median_filter(est, (ks, ka))
    if mask is not None:  # where a whole window is masked: no background (0)
        bg = np.where(np.isfinite(bg), bg, 0.0)
    return local, shift, bg


def detected_cells(
    hp: Array, m: DevelopedMap, profile: Profile, threshold: float, min_area_m2: float
) -> NDArray[np.bool_]:
    """The cells of every region of |hp| > threshold of at least `min_area_m2`."""
    out = np.zeros(hp.shape, bool)
    for _, reg, _ in regions(hp, m, profile, threshold, min_area_m2):
        out |= reg
    return out


@dataclass(frozen=True)
class DeformationSettings:
    """How `analyse` measures (see `config.DeformationAnalysisConfig` for each field)."""

    cell_m: float = 0.1
    cell_deg: float = 1.0
    background_m: float = 3.0
    threshold_m: float = 0.01
    min_area_m2: float = 0.2
    fit_window_m: float = 1.5
    tolerance_m: float = 0.05
    ring_shift: bool = True
    systematic_m: float = 20.0
    station_every_m: float = 1.0
    station_half_width_m: float = 0.05
    chords_deg: tuple[tuple[float, float], ...] = ((0.0, 180.0), (45.0, 135.0), (-90.0, 90.0))


def analyse(
    s: Array, u: Array, v: Array, profile: Profile, settings: DeformationSettings
) -> Deformation:
    """The lining's deviation from its design `profile` from cloud points in section
    coordinates (s, u, v) of the tunnel frame (m)."""
    s, u, v = (np.asarray(a, float) for a in (s, u, v))
    if len(s) < 100:
        raise TunnelgraphError("deformation: fewer than 100 cloud points")
    theta, r = polar(s, u, v, profile)
    dev = profile.radius(theta) - r  # radial: the chords' ends
    normal = normal_deviation(u, v, profile)
    m = developed_map(s, theta, normal, settings.cell_m, np.radians(settings.cell_deg))
    # the detection works on the map with each ring's rigid shift removed (the survey's pose
    # errors, largest at the cycles' hand-offs), then what persists along the tunnel at each
    # angle and a smooth background; twice: the second time without the cells the first
    # detection found, so that a deformation does not pull these estimates (measured on the
    # tuning seeds: they took 5-15 % off the amplitudes)
    local, shift, bg = _local_map(m, profile, settings, None)
    cells = detected_cells(local - bg, m, profile, settings.threshold_m, settings.min_area_m2)
    if cells.any():
        from scipy.ndimage import binary_dilation

        grow = max(1, int(round(0.5 * settings.fit_window_m / settings.cell_m)))
        cells = binary_dilation(cells, np.ones((2 * grow + 1, 2 * grow + 1), bool))
        local, shift, bg = _local_map(m, profile, settings, cells)
    lm = DevelopedMap(m.s_edges, m.angle_edges, local, m.count)
    hp = local - bg
    fin = np.isfinite(hp) & ~cells
    noise = float(1.4826 * np.median(np.abs(hp[fin] - np.median(hp[fin])))) if fin.any() else 0.0
    anomalies = find_anomalies(
        lm, bg, profile, settings.threshold_m, settings.min_area_m2, settings.fit_window_m
    )
    s0, s1 = float(s.min()), float(s.max())
    # stations whose whole slab lies within the survey
    hw = settings.station_half_width_m
    at = np.arange(np.ceil(s0 + hw), s1 - hw + 1e-9, settings.station_every_m)
    st = stations(s, theta, dev, profile, at, settings.chords_deg, settings.station_half_width_m)
    fd = normal[np.isfinite(normal)]
    return Deformation(
        m,
        local,
        shift,
        bg,
        anomalies,
        st,
        violations(m, settings.tolerance_m),
        settings.chords_deg,
        settings.threshold_m,
        settings.tolerance_m,
        noise,
        float(np.sqrt(np.mean(fd**2))),
        float(np.percentile(np.abs(fd), 95)),
    )
