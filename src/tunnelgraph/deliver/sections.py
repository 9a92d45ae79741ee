"""Cross-sections of a solved cloud at chosen chainages, with the design profile overlaid.

Frames and units
- Input points are in the section coordinates (s, u, v) of `tunnel.py`: s chainage along the
  horizontal alignment (m), u offset to the left of the alignment looking up-chainage (m),
  v height above the invert (m). Everything here is in metres unless a name says `_mm`/`_deg`.
- The section at chainage c takes every point with |s - c| <= half_width (the *slab*) and bins
  it by polar angle theta about a centre (u_c, v_c): the design profile's centre when a profile
  is given (so bins line up with `Profile.radius`), else the slab points' centroid. theta is in
  rad counter-clockwise from +u, the `Profile` convention; bin k covers
  [-pi + k*w, -pi + (k+1)*w) and is reported at its centre.
- Deviation = design radius - measured radius (m; mm in the CSV): positive where the lining is
  inside the design (an intrusion), the sign of `tunnel.Bump.amplitude`.
- DXF: each section is drawn as seen looking up-chainage, x = x0 - u (left of the alignment on
  the left of the drawing), y = v, x0 the section's slot along the drawing's x axis.

Why a slab of +-5 cm by default: consecutive measured rings are ~3 mm apart along the chainage,
so the slab holds ~33 rings (~24 000 points at 720 points per ring, ~65 per 1 deg bin). That is
enough for the per-bin median to beat the laser noise down ~8-fold and for neighbouring rings to
fill the arcs a single frame loses to occlusion, while chainage-dependent shape is barely
smeared: averaging a Gaussian deformation of axial sigma 0.3 m over +-h lowers its peak by about
h^2 / (6 sigma^2) = 0.5 % at h = 5 cm.

Outline per bin: with a profile, the median over the bin's points of the residual
rho_design(theta_i) - r_i is the bin's deviation, and the measured radius is
rho_design(theta_c) - deviation. Taking the design shape as the model *within* the bin removes
the bias a plain median radius has where the radius varies fast with angle (the invert corners of
a horseshoe). Without a profile the measured radius is the median r_i; corners are then rounded
by up to about r * w / 4. Runs of at most `max_fill_deg` of empty bins are bridged by linear
interpolation in angle (they keep a point count of 0); longer runs stay gaps (NaN).
"""

from __future__ import annotations

import csv
import io
import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:
    import ezdxf.document

from ..errors import TunnelgraphError
from ..tunnel import Profile

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

DEFAULT_HALF_WIDTH_M = 0.05
LOW_COVERAGE = 0.5  # a section whose measured bins cover less than this fraction is flagged
DESIGN_SIMPLIFY_TOL_M = 1e-4  # design polyline vertices dropped while within 0.1 mm of it
SECTIONS_CSV_HEADER = (
    "chainage_m",
    "angle_deg",
    "offset_m",
    "height_m",
    "design_offset_m",
    "design_height_m",
    "deviation_mm",
    "n_points",
)
SUMMARY_CSV_HEADER = (
    "chainage_m",
    "n_points",
    "coverage_pct",
    "mean_mm",
    "rms_mm",
    "min_mm",
    "max_mm",
    "angle_max_deg",
    "angle_min_deg",
    "warning",
)


@dataclass(frozen=True)
class DeviationStats:
    """Signed radial deviation (design - measured, m; + = intrusion) over a section's measured
    bins (bridged bins excluded). Angles (deg, about the profile centre) are the bin centres of
    the largest and the smallest deviation."""

    mean_m: float
    rms_m: float
    min_m: float
    max_m: float
    angle_max_deg: float
    angle_min_deg: float
    n_bins: int


@dataclass(frozen=True)
class CrossSection:
    """One measured cross-section at `chainage_m`, binned by polar angle about (center_u,
    center_v) (m, section coordinates).

    Per-bin arrays have one entry per angular bin, ordered by angle from -180 deg: `angle_rad`
    bin centres, `radius_m` measured radius (NaN in a gap), `bin_points` points in the bin
    (0 where bridged or empty), `design_radius_m` and `deviation_m` (m, + = intrusion) only when
    a design profile was given. `points_u`, `points_v` are the raw slab points (m). `warnings`
    is empty for a healthy section (e.g. "no points in the slab", low coverage).
    """

    chainage_m: float
    half_width_m: float
    center_u: float
    center_v: float
    n_points: int
    points_u: Array
    points_v: Array
    angle_rad: Array
    radius_m: Array
    bin_points: NDArray[np.int64]
    design_radius_m: Array | None
    deviation_m: Array | None
    stats: DeviationStats | None
    warnings: tuple[str, ...]

    @property
    def empty(self) -> bool:
        """True when the slab holds no points (the section is flagged, not dropped)."""
        return self.n_points == 0

    @property
    def measured(self) -> NDArray[np.bool_]:
        """Bins with enough points of their own (bridged bins excluded)."""
        return np.asarray(self.bin_points > 0) & np.isfinite(self.radius_m)

    @property
    def coverage(self) -> float:
        """Fraction of the bins that are measured (0..1)."""
        return float(self.measured.mean()) if self.angle_rad.size else 0.0

    @property
    def outline_u(self) -> Array:
        """Offset u (m) of the measured outline per bin, NaN in gaps."""
        return self.center_u + self.radius_m * np.cos(self.angle_rad)

    @property
    def outline_v(self) -> Array:
        """Height v (m) of the measured outline per bin, NaN in gaps."""
        return self.center_v + self.radius_m * np.sin(self.angle_rad)

    @property
    def closed(self) -> bool:
        """True when the outline has no gap (one closed polyline)."""
        return bool(self.radius_m.size) and bool(np.all(np.isfinite(self.radius_m)))

    def outline_polylines(self) -> tuple[Array, ...]:
        """The outline split at its gaps: (m, 2) arrays of (u, v) (m) in increasing angle.

        A closed outline is one array (first vertex not repeated). Otherwise each piece runs from
        just after one gap to just before the next, across the -180/180 deg seam if need be;
        pieces of a single bin are left out (they cannot make a line).
        """
        ok = np.isfinite(self.radius_m)
        if not ok.any():
            return ()
        uv = np.stack([self.outline_u, self.outline_v], axis=1)
        if ok.all():
            return (uv,)
        n = ok.size
        start = int(np.flatnonzero(~ok)[-1]) + 1  # first bin after the last gap
        order = (start + np.arange(n)) % n
        pieces, run = [], []
        for k in order:
            if ok[k]:
                run.append(k)
            else:
                if len(run) >= 2:
                    pieces.append(uv[run])
                run = []
        if len(run) >= 2:
            pieces.append(uv[run])
        return tuple(pieces)


def chainages_every(step_m: float, s_min: float, s_max: float) -> Array:
    """Chainages (m) at every whole multiple of `step_m` within [s_min, s_max] (for `--every`)."""
    if not step_m > 0:
        raise TunnelgraphError(f"section spacing must be > 0 m, got {step_m}")
    first = np.ceil(s_min / step_m - 1e-9)
    last = np.floor(s_max / step_m + 1e-9)
    return np.arange(first, last + 1) * step_m + 0.0  # + 0.0: no -0.0 at the start


def cross_sections(
    s: ArrayLike,
    u: ArrayLike,
    v: ArrayLike,
    at: Iterable[float],
    half_width: float = DEFAULT_HALF_WIDTH_M,
    profile: Profile | None = None,
    *,
    bin_deg: float = 1.0,
    min_bin_points: int = 3,
    max_fill_deg: float = 2.0,
    center: tuple[float, float] | None = None,
) -> tuple[CrossSection, ...]:
    """Cross-sections of a cloud in section coordinates at the chainages `at` (m).

    `s`, `u`, `v`: points (m, see the module docstring); non-finite points are ignored. Each
    section uses the points with |s - c| <= `half_width` (m), binned every `bin_deg` deg about
    `center` (default: the profile centre, else each slab's centroid); a bin with fewer than
    `min_bin_points` points counts as empty. With `profile` the signed deviation design - measured
    (m, + = intrusion) is computed per bin and summarised. Sections come back in the order of
    `at`. A slab without points gives a section with `n_points == 0` and a warning; a chainage
    outside the surveyed range [min s, max s] raises TunnelgraphError naming it.
    """
    s_, u_, v_ = (np.asarray(a, dtype=float).ravel() for a in (s, u, v))
    if not (s_.shape == u_.shape == v_.shape):
        raise TunnelgraphError(
            f"cross-sections: s, u, v differ in length ({s_.size}, {u_.size}, {v_.size})"
        )
    chainages = np.asarray(list(at), dtype=float).ravel()
    if not np.isfinite(half_width) or half_width <= 0:
        raise TunnelgraphError(f"cross-sections: slab half-width must be > 0 m, got {half_width}")
    n_bins = int(round(360.0 / bin_deg))
    if n_bins < 8 or abs(n_bins * bin_deg - 360.0) > 1e-9:
        raise TunnelgraphError(f"cross-sections: bin size {bin_deg} deg must divide 360 deg")
    if not np.all(np.isfinite(chainages)):
        raise TunnelgraphError(f"cross-sections: non-finite chainage in {chainages.tolist()}")
    keep = np.isfinite(s_) & np.isfinite(u_) & np.isfinite(v_)
    if not keep.any():
        raise TunnelgraphError("cross-sections: the cloud has no finite points")
    order = np.argsort(s_[keep], kind="stable")
    s_, u_, v_ = s_[keep][order], u_[keep][order], v_[keep][order]
    lo, hi = float(s_[0]), float(s_[-1])
    outside = [c for c in chainages.tolist() if c < lo or c > hi]
    if outside:
        listed = ", ".join(f"{c:g}" for c in outside)
        raise TunnelgraphError(
            f"chainage(s) {listed} m outside the surveyed range {lo:.3f} to {hi:.3f} m"
        )
    i0 = np.searchsorted(s_, chainages - half_width, side="left")
    i1 = np.searchsorted(s_, chainages + half_width, side="right")
    max_fill = int(np.floor(max_fill_deg / bin_deg + 1e-9))
    return tuple(
        _section(
            c,
            u_[a:b].copy(),
            v_[a:b].copy(),
            half_width,
            profile,
            n_bins,
            min_bin_points,
            max_fill,
            center,
        )
        for c, a, b in zip(chainages.tolist(), i0.tolist(), i1.tolist(), strict=True)
    )


def _section(
    chainage: float,
    pu: Array,
    pv: Array,
    half_width: float,
    profile: Profile | None,
    n_bins: int,
    min_bin_points: int,
    max_fill: int,
    center: tuple[float, float] | None,
) -> CrossSection:
    """One section from its slab points (m); see `cross_sections`."""
    n = int(pu.size)
    w = 2.0 * np.pi / n_bins
    angle = (-np.pi + (np.arange(n_bins) + 0.5) * w).astype(np.float64)
    # Polar centre: explicit, else the design centre, else the slab centroid.
    if center is not None:
        cu, cv = float(center[0]), float(center[1])
    elif profile is not None:
        cu, cv = profile.center_u, profile.center_v
    elif n:
        cu, cv = float(pu.mean()), float(pv.mean())
    else:
        cu, cv = float("nan"), float("nan")
    theta = np.arctan2(pv - cv, pu - cu)
    r = np.hypot(pu - cu, pv - cv)
    k = np.minimum(((theta + np.pi) / w).astype(np.int64), n_bins - 1)
    counts = np.bincount(k, minlength=n_bins)
    good = counts >= min_bin_points
    # Per-bin median: of the design residual with a profile, of the radius without.
    design = profile.radius(angle) if profile is not None else None
    value = profile.radius(theta) - r if profile is not None else r
    med = _binned_median(k, value, counts)
    med[~good] = np.nan
    med = _bridge(med, max_fill)
    if design is not None:
        deviation: Array | None = med
        radius = design - med
    else:
        deviation = None
        radius = med
    bin_points = np.where(good, counts, 0).astype(np.int64)
    stats = _stats(deviation, good, angle) if deviation is not None else None
    warnings = []
    if n == 0:
        warnings.append(f"no points within +-{half_width:.3f} m of chainage {chainage:.3f} m")
    elif good.mean() < LOW_COVERAGE:
        warnings.append(
            f"only {100 * good.mean():.0f}% of the outline measured at chainage {chainage:.3f} m"
        )
    for msg in warnings:
        log.warning("cross-section: %s", msg)
    arrays = [pu, pv, angle, radius, bin_points] + [a for a in (design, deviation) if a is not None]
    for arr in arrays:
        arr.setflags(write=False)
    return CrossSection(
        chainage_m=float(chainage),
        half_width_m=float(half_width),
        center_u=cu,
        center_v=cv,
        n_points=n,
        points_u=pu,
        points_v=pv,
        angle_rad=angle,
        radius_m=radius,
        bin_points=bin_points,
        design_radius_m=design,
        deviation_m=deviation,
        stats=stats,
        warnings=tuple(warnings),
    )


def _binned_median(k: NDArray[np.int64], value: Array, counts: NDArray[np.int64]) -> Array:
    """Median of `value` per bin index `k` (NaN for empty bins)."""
    out = np.full(counts.size, np.nan)
    if k.size == 0:
        return out
    srt = value[np.lexsort((value, k))]
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    has = counts > 0
    lo = start[has] + (counts[has] - 1) // 2
    hi = start[has] + counts[has] // 2
    out[has] = 0.5 * (srt[lo] + srt[hi])
    return out


def _bridge(value: Array, max_fill: int) -> Array:
    """Circular runs of at most `max_fill` NaN bins filled by linear interpolation in angle."""
    out = value.copy()
    ok = np.flatnonzero(np.isfinite(value))
    if max_fill <= 0 or ok.size < 2:
        return out
    n = value.size
    for a, b in zip(ok, np.roll(ok, -1), strict=True):
        gap = int((b - a) % n) - 1
        if 0 < gap <= max_fill:
            t = np.arange(1, gap + 1) / (gap + 1)
            out[(a + np.arange(1, gap + 1)) % n] = value[a] * (1 - t) + value[b] * t
    return out


def _stats(deviation: Array, good: NDArray[np.bool_], angle: Array) -> DeviationStats | None:
    """Summary of the deviation (m) over the measured bins; None when there are none."""
    if not good.any():
        return None
    d = deviation[good]
    a = np.rad2deg(angle[good])
    return DeviationStats(
        mean_m=float(d.mean()),
        rms_m=float(np.sqrt(np.mean(d * d))),
        min_m=float(d.min()),
        max_m=float(d.max()),
        angle_max_deg=float(a[np.argmax(d)]),
        angle_min_deg=float(a[np.argmin(d)]),
        n_bins=int(good.sum()),
    )


def _fmt(x: float, digits: int) -> str:
    return "" if not np.isfinite(x) else f"{x:.{digits}f}"


def sections_csv(sections: Sequence[CrossSection]) -> str:
    """CSV text, one row per outline bin of every section (columns `SECTIONS_CSV_HEADER`).

    offset_m, height_m: the measured outline (u, v) at the bin centre (m, section coordinates),
    empty in a gap; design_offset_m, design_height_m: the design profile at the same angle;
    deviation_mm: design - measured radius (mm, + = intrusion), empty without a design or in a
    gap; n_points: the bin's own points (0 for a bridged or empty bin). angle_deg about the
    section's centre (the profile centre when a design is given).
    """
    buf = io.StringIO()
    wr = csv.writer(buf, lineterminator="\n")
    wr.writerow(SECTIONS_CSV_HEADER)
    for sec in sections:
        ou, ov = sec.outline_u, sec.outline_v
        du: Array | None
        dv: Array | None
        dev: Array | None
        if sec.design_radius_m is not None:
            du = sec.center_u + sec.design_radius_m * np.cos(sec.angle_rad)
            dv = sec.center_v + sec.design_radius_m * np.sin(sec.angle_rad)
            dev = sec.deviation_m * 1e3 if sec.deviation_m is not None else None
        else:
            du = dv = dev = None
        for i, a in enumerate(np.rad2deg(sec.angle_rad)):
            wr.writerow(
                [
                    f"{sec.chainage_m:.3f}",
                    f"{a:.2f}",
                    _fmt(ou[i], 4),
                    _fmt(ov[i], 4),
                    "" if du is None else _fmt(du[i], 4),
                    "" if dv is None else _fmt(dv[i], 4),
                    "" if dev is None else _fmt(dev[i], 2),
                    int(sec.bin_points[i]),
                ]
            )
    return buf.getvalue()


def sections_summary_csv(sections: Sequence[CrossSection]) -> str:
    """CSV text, one row per section (columns `SUMMARY_CSV_HEADER`): points in the slab,
    measured coverage (%), deviation stats (mm, + = intrusion; empty without a design or
    without measured bins), angles of the extremes (deg) and the warnings joined by '; '."""
    buf = io.StringIO()
    wr = csv.writer(buf, lineterminator="\n")
    wr.writerow(SUMMARY_CSV_HEADER)
    for sec in sections:
        st = sec.stats
        vals = (
            ["", "", "", "", "", ""]
            if st is None
            else [
                f"{1e3 * st.mean_m:.2f}",
                f"{1e3 * st.rms_m:.2f}",
                f"{1e3 * st.min_m:.2f}",
                f"{1e3 * st.max_m:.2f}",
                f"{st.angle_max_deg:.2f}",
                f"{st.angle_min_deg:.2f}",
            ]
        )
        wr.writerow(
            [f"{sec.chainage_m:.3f}", sec.n_points, f"{100 * sec.coverage:.1f}", *vals]
            + ["; ".join(sec.warnings)]
        )
    return buf.getvalue()


def simplify_closed(points: Array, tol: float) -> Array:
    """Vertices of a closed (n, 2) polyline (m) kept by Douglas-Peucker within `tol` (m).

    The result is a subset of the input in the same order; every dropped vertex lies within
    `tol` of the simplified polyline."""
    pts = np.asarray(points, dtype=float)
    n = pts.shape[0]
    if n <= 3:
        return pts
    far = int(np.argmax(np.linalg.norm(pts - pts[0], axis=1)))
    keep = np.zeros(n, dtype=bool)
    keep[[0, far]] = True
    stack = [(0, far), (far, n)]  # index n stands for vertex 0 (closing the ring)
    while stack:
        a, b = stack.pop()
        if b - a < 2:
            continue
        p, q = pts[a], pts[b % n]
        mid = pts[a + 1 : b]
        e = q - p
        length = float(np.hypot(*e))
        if length == 0.0:
            dist = np.linalg.norm(mid - p, axis=1)
        else:
            dist = np.abs(e[0] * (mid[:, 1] - p[1]) - e[1] * (mid[:, 0] - p[0])) / length
        j = int(np.argmax(dist))
        if dist[j] > tol:
            keep[a + 1 + j] = True
            stack += [(a, a + 1 + j), (a + 1 + j, b)]
    return pts[keep]


def sections_dxf(
    sections: Sequence[CrossSection],
    profile: Profile | None = None,
    *,
    points: int = 0,
    spacing_m: float | None = None,
) -> bytes:
    """A DXF (R2010, units metres, $INSUNITS = 6) of the sections side by side, as bytes.

    Section i is drawn looking up-chainage with its alignment point at the invert at
    (i * spacing_m, 0): x = i * spacing_m - u, y = v (m). Layers: MEASURED (the outline as
    LWPOLYLINEs split at its gaps, one closed polyline when it has none), DESIGN (the profile as
    one closed LWPOLYLINE per section, simplified to within 0.1 mm), POINTS (at most `points`
    raw slab points per section as POINTs, evenly strided; 0 = none) and TEXT (the chainage
    above the section; points, coverage and deviation stats in mm below it). `spacing_m`
    defaults to 1.5 x the widest design or measured section, rounded up to a whole metre.
    Timestamps and GUIDs are fixed, so equal input gives equal bytes.
    """
    import ezdxf

    design = simplify_closed(profile.polyline(), DESIGN_SIMPLIFY_TOL_M) if profile else None
    # Drawing extent over all sections (m, section coordinates) for spacing and label rows.
    us = [design[:, 0]] if design is not None else []
    vs = [design[:, 1]] if design is not None else []
    for sec in sections:
        ok = np.isfinite(sec.radius_m)
        us.append(sec.outline_u[ok])
        vs.append(sec.outline_v[ok])
    u_all, v_all = np.concatenate(us + [np.zeros(0)]), np.concatenate(vs + [np.zeros(0)])
    if u_all.size:
        width = float(u_all.max() - u_all.min())
        top, bottom = float(v_all.max()), float(v_all.min())
    else:
        width, top, bottom = 5.0, 5.0, 0.0
    pitch = float(spacing_m) if spacing_m is not None else float(np.ceil(1.5 * max(width, 1.0)))
    text_h = max(0.05, round(max(width, 1.0) / 40.0, 2))

    fixed = ezdxf.options.write_fixed_meta_data_for_testing
    ezdxf.options.write_fixed_meta_data_for_testing = True  # reproducible bytes (dates, GUIDs)
    try:
        doc = _dxf_document(sections, design, pitch, top, bottom, text_h, points)
        stream = io.StringIO()
        doc.write(stream)
    finally:
        ezdxf.options.write_fixed_meta_data_for_testing = fixed
    return doc.encode(stream.getvalue())


def _dxf_document(
    sections: Sequence[CrossSection],
    design: Array | None,
    pitch: float,
    top: float,
    bottom: float,
    text_h: float,
    points: int,
) -> ezdxf.document.Drawing:
    """The drawing of `sections_dxf` (m): layers, one slot of `pitch` m per section."""
    import ezdxf
    from ezdxf.enums import TextEntityAlignment

    doc = ezdxf.new("R2010", setup=False)
    doc.units = ezdxf.units.M
    doc.header["$MEASUREMENT"] = 1  # metric
    for name, color in (("MEASURED", 1), ("DESIGN", 3), ("POINTS", 8), ("TEXT", 7)):
        doc.layers.add(name, color=color)
    msp = doc.modelspace()
    for i, sec in enumerate(sections):
        x0 = i * pitch
        if design is not None:
            msp.add_lwpolyline(_drawing_xy(x0, design), close=True, dxfattribs={"layer": "DESIGN"})
        for piece in sec.outline_polylines():
            msp.add_lwpolyline(
                _drawing_xy(x0, piece), close=sec.closed, dxfattribs={"layer": "MEASURED"}
            )
        if points > 0 and sec.n_points:
            idx = np.unique(np.linspace(0, sec.n_points - 1, min(points, sec.n_points)).round())
            raw = np.stack([sec.points_u, sec.points_v], axis=1)[idx.astype(np.int64)]
            for x, y in _drawing_xy(x0, raw):
                msp.add_point((x, y), dxfattribs={"layer": "POINTS"})
        lines = [f"CH {sec.chainage_m:.3f} m (looking up-chainage)"]
        info = f"n={sec.n_points}  coverage {100 * sec.coverage:.0f}%"
        lines.append(info if not sec.empty else "NO POINTS IN SLAB")
        if sec.stats is not None:
            st = sec.stats
            lines.append(
                f"dev mm: mean {1e3 * st.mean_m:.1f} rms {1e3 * st.rms_m:.1f} "
                f"min {1e3 * st.min_m:.1f} max {1e3 * st.max_m:.1f} at {st.angle_max_deg:.1f} deg"
            )
        label = msp.add_text(lines[0], height=1.5 * text_h, dxfattribs={"layer": "TEXT"})
        label.set_placement((x0, top + 2 * text_h), align=TextEntityAlignment.BOTTOM_CENTER)
        for j, line in enumerate(lines[1:], start=1):
            t = msp.add_text(line, height=text_h, dxfattribs={"layer": "TEXT"})
            t.set_placement((x0, bottom - 2 * j * text_h), align=TextEntityAlignment.TOP_CENTER)
    return doc


def _drawing_xy(x0: float, uv: Array) -> list[tuple[float, float]]:
    """Section (u, v) (m) to drawing (x, y) = (x0 - u, v), looking up-chainage."""
    return [(float(x0 - a), float(b)) for a, b in uv]
