"""Cross-sections from synthetic tunnel coordinates: a horseshoe on a curved, graded alignment
with one bump, rings every 1 cm, 720 points per ring, 2 mm isotropic noise.

Tolerances follow from the noise: a +-5 cm slab holds ~10 rings, ~20 points per 1 deg bin, so a
bin's median has a standard error of about 1.25 * 2 mm / sqrt(20) = 0.56 mm (measured: an RMS of
~0.65 mm over the bins); 4 mm is > 5 of those, far above the largest of 360 bins but well below
the 30 mm bump or any sign, mirror or centre mistake.
"""

from __future__ import annotations

import csv
import io

import ezdxf
import numpy as np
import pytest

from tunnelgraph.deliver.sections import (
    SECTIONS_CSV_HEADER,
    SUMMARY_CSV_HEADER,
    chainages_every,
    cross_sections,
    sections_csv,
    sections_dxf,
    sections_summary_csv,
    simplify_closed,
)
from tunnelgraph.errors import TunnelgraphError
from tunnelgraph.tunnel import (
    Alignment,
    Bump,
    Tunnel,
    circle_points,
    horseshoe_points,
    profile_from_polyline,
)

NOISE_M = 0.002
BIN_TOL_M = 0.004  # > 5 standard errors of one bin's median (module docstring)
RMS_TOL_M = 0.0008
BUMP = Bump(chainage=10.0, angle=np.deg2rad(90.5), amplitude=0.03, sigma_axial=0.4, sigma_arc=0.3)
PROFILE = profile_from_polyline(horseshoe_points(8.8, 6.4), center=(0.0, 2.0))
TUNNEL = Tunnel(PROFILE, Alignment(radius=300.0, grade=0.01), length=20.0, bumps=(BUMP,))
GAP = (14.0, 14.5)  # no rings between these chainages (m)


def lining_points(tunnel, rng, rings, per_ring=720, noise=NOISE_M):
    """(s, u, v) of noisy lining points: `per_ring` random angles on each ring chainage (m)."""
    s = np.repeat(rings, per_ring)
    theta = rng.uniform(-np.pi, np.pi, s.size)
    p = tunnel.surface_point(s, theta) + rng.normal(0.0, noise, (s.size, 3))
    return tunnel.alignment.world_to_section(p)


@pytest.fixture(scope="module")
def cloud():
    rings = np.arange(2001) * 0.01
    rings = rings[(rings < GAP[0]) | (rings > GAP[1])]
    return lining_points(TUNNEL, np.random.default_rng(1), rings)


@pytest.fixture(scope="module")
def sections(cloud):
    return cross_sections(*cloud, at=[5.0, 10.0, 14.25], half_width=0.05, profile=PROFILE)


def polar_about_centre(u, v):
    return np.arctan2(v - PROFILE.center_v, u - PROFILE.center_u)


def test_outline_matches_the_lining_to_noise_level(sections):
    for sec in sections[:2]:
        truth = TUNNEL.surface_radius(sec.chainage_m, sec.angle_rad)
        err = sec.radius_m - truth
        assert sec.closed and sec.coverage == 1.0 and not sec.warnings
        assert np.max(np.abs(err)) < BIN_TOL_M
        assert np.sqrt(np.mean(err**2)) < RMS_TOL_M
        # The (u, v) outline is the truth at the bin angle (left positive, v above the invert).
        true_u = PROFILE.center_u + truth * np.cos(sec.angle_rad)
        true_v = PROFILE.center_v + truth * np.sin(sec.angle_rad)
        assert np.max(np.hypot(sec.outline_u - true_u, sec.outline_v - true_v)) < BIN_TOL_M
        # Every slab point is counted in exactly one bin.
        assert sec.bin_points.sum() == sec.n_points > 5000


def test_deviation_at_the_bump_is_its_amplitude(sections):
    at5, at10 = sections[0], sections[1]
    expected = PROFILE.radius(at10.angle_rad) - TUNNEL.surface_radius(10.0, at10.angle_rad)
    assert np.max(np.abs(at10.deviation_m - expected)) < BIN_TOL_M
    st = at10.stats
    # Positive = intrusion, as Bump.amplitude; the slab and bin average lower the peak by
    # < 0.2 mm, the max over noisy bins near the peak raises it by ~1 mm.
    assert st.max_m == pytest.approx(BUMP.amplitude, abs=0.003)
    assert abs(st.angle_max_deg - np.rad2deg(BUMP.angle)) <= 2.0
    assert st.n_bins == 360 and st.min_m > -BIN_TOL_M
    assert st.rms_m == pytest.approx(np.sqrt(np.mean(at10.deviation_m**2)))
    # Far from the bump the section is on design: zero mean within a few standard errors.
    assert abs(at5.stats.mean_m) < 2e-4
    assert max(abs(at5.stats.min_m), at5.stats.max_m) < BIN_TOL_M
    assert at5.stats.rms_m < RMS_TOL_M


def test_slab_without_points_is_flagged(sections):
    gap = sections[2]
    assert gap.chainage_m == 14.25 and gap.empty and gap.n_points == 0
    assert gap.warnings and "no points" in gap.warnings[0]
    assert np.all(np.isnan(gap.radius_m)) and gap.stats is None
    assert gap.outline_polylines() == () and not gap.closed
    assert np.allclose(gap.design_radius_m, PROFILE.radius(gap.angle_rad))


def test_chainages_outside_the_survey_are_refused(cloud):
    with pytest.raises(TunnelgraphError, match=r"chainage\(s\) 25, -1 m outside") as exc:
        cross_sections(*cloud, at=[5.0, 25.0, -1.0], profile=PROFILE)
    assert "\n" not in str(exc.value) and "20.00" in str(exc.value)
    with pytest.raises(TunnelgraphError, match="half-width"):
        cross_sections(*cloud, at=[5.0], half_width=0.0)
    with pytest.raises(TunnelgraphError, match="differ in length"):
        cross_sections(cloud[0], cloud[1][:-1], cloud[2], at=[5.0])


def test_gaps_split_the_outline_and_small_ones_are_bridged(cloud):
    s, u, v = cloud
    deg = np.rad2deg(polar_about_centre(u, v))
    # A 10 deg hole (a gap), a 1 deg and a 2 deg hole (bridged), all on exact bin edges.
    hole = ((deg >= 30) & (deg < 40)) | ((deg >= 60) & (deg < 61)) | ((deg >= -100) & (deg < -98))
    sec = cross_sections(s[~hole], u[~hole], v[~hole], at=[5.0], profile=PROFILE)[0]
    k = lambda a: int(a + 180)  # noqa: E731  (bin index of the bin starting at a deg)
    assert np.all(np.isnan(sec.radius_m[k(30) : k(40)]))
    bridged = [k(60), k(-100), k(-99)]
    assert np.all(sec.bin_points[bridged] == 0) and np.all(np.isfinite(sec.radius_m[bridged]))
    truth = TUNNEL.surface_radius(5.0, sec.angle_rad[bridged])
    assert np.max(np.abs(sec.radius_m[bridged] - truth)) < BIN_TOL_M
    assert sec.coverage == pytest.approx((360 - 13) / 360)
    assert sec.stats.n_bins == 360 - 13
    (piece,) = sec.outline_polylines()  # one open piece from 40.5 deg round to 29.5 deg
    assert not sec.closed and len(piece) == 350
    ang = np.rad2deg(polar_about_centre(piece[:, 0], piece[:, 1]))
    assert ang[0] == pytest.approx(40.5, abs=0.1) and ang[-1] == pytest.approx(29.5, abs=0.1)


def test_without_a_profile_bins_about_the_centroid():
    circle = profile_from_polyline(circle_points(6.0, 3600), 3600, center=(0.0, 3.0))
    tunnel = Tunnel(circle, length=4.0)
    cloud = lining_points(tunnel, np.random.default_rng(2), np.arange(401) * 0.01)
    sec = cross_sections(*cloud, at=[2.0])[0]
    assert sec.deviation_m is None and sec.design_radius_m is None and sec.stats is None
    # The centroid of random-angle points is off the true centre by ~r / sqrt(2 n) = 2.5 cm.
    assert np.hypot(sec.center_u, sec.center_v - 3.0) < 0.1
    r_true_centre = np.hypot(sec.outline_u, sec.outline_v - 3.0)
    assert np.max(np.abs(r_true_centre - 3.0)) < BIN_TOL_M
    rows = list(csv.DictReader(io.StringIO(sections_csv([sec]))))
    assert len(rows) == 360
    assert all(r["deviation_mm"] == r["design_offset_m"] == "" for r in rows)
    assert all(r["offset_m"] != "" for r in rows)


def test_csv_has_one_row_per_bin(sections):
    text = sections_csv(sections)
    reader = csv.DictReader(io.StringIO(text))
    assert tuple(reader.fieldnames) == SECTIONS_CSV_HEADER
    rows = list(reader)
    assert len(rows) == 3 * 360
    by_ch = {}
    for r in rows:
        by_ch.setdefault(r["chainage_m"], []).append(r)
    assert list(by_ch) == ["5.000", "10.000", "14.250"]
    at10 = by_ch["10.000"]
    crown = next(r for r in at10 if r["angle_deg"] == "90.50")
    assert float(crown["deviation_mm"]) == pytest.approx(1e3 * BUMP.amplitude, abs=3.0)
    # offset/height are the outline; design_* the profile at the bin angle.
    sec = sections[1]
    assert np.allclose([float(r["offset_m"]) for r in at10], sec.outline_u, atol=5e-5)
    assert np.allclose([float(r["height_m"]) for r in at10], sec.outline_v, atol=5e-5)
    design_r = np.hypot(
        [float(r["design_offset_m"]) - PROFILE.center_u for r in at10],
        [float(r["design_height_m"]) - PROFILE.center_v for r in at10],
    )
    assert np.allclose(design_r, PROFILE.radius(sec.angle_rad), atol=1e-4)
    assert sum(int(r["n_points"]) for r in at10) == sec.n_points
    gap = by_ch["14.250"]
    assert all(r["offset_m"] == r["deviation_mm"] == "" and r["n_points"] == "0" for r in gap)
    assert all(r["design_offset_m"] != "" for r in gap)

    summary = list(csv.DictReader(io.StringIO(sections_summary_csv(sections))))
    assert tuple(summary[0]) == SUMMARY_CSV_HEADER
    assert float(summary[1]["max_mm"]) == pytest.approx(1e3 * sections[1].stats.max_m, abs=0.01)
    assert summary[2]["mean_mm"] == "" and "no points" in summary[2]["warning"]


def test_dxf_reads_back_with_layers_polylines_and_units(sections, tmp_path):
    pitch = 20.0
    data = sections_dxf(sections, PROFILE, points=100, spacing_m=pitch)
    assert data == sections_dxf(sections, PROFILE, points=100, spacing_m=pitch)  # reproducible
    path = tmp_path / "sections.dxf"
    path.write_bytes(data)
    doc = ezdxf.readfile(path)
    assert doc.header["$INSUNITS"] == 6
    assert {"MEASURED", "DESIGN", "POINTS", "TEXT"} <= {layer.dxf.name for layer in doc.layers}
    msp = doc.modelspace()
    design = msp.query('LWPOLYLINE[layer=="DESIGN"]')
    measured = msp.query('LWPOLYLINE[layer=="MEASURED"]')
    assert len(design) == 3 and all(p.closed for p in design)
    assert len(measured) == 2 and all(p.closed for p in measured)  # none at the empty slab
    assert len(msp.query('POINT[layer=="POINTS"]')) == 200
    for i, (sec, pl) in enumerate(zip(sections[:2], measured, strict=True)):
        xy = np.array(pl.get_points("xy"))
        # Looking up-chainage: x = slot - u, y = v.
        assert np.allclose(xy[:, 0], i * pitch - sec.outline_u, atol=1e-9)
        assert np.allclose(xy[:, 1], sec.outline_v, atol=1e-9)
    for i, pl in enumerate(design):
        xy = np.array(pl.get_points("xy"))
        u, v = i * pitch - xy[:, 0], xy[:, 1]
        r = np.hypot(u - PROFILE.center_u, v - PROFILE.center_v)
        assert np.allclose(
            r, PROFILE.radius(np.arctan2(v - PROFILE.center_v, u - PROFILE.center_u)), atol=1e-9
        )
        assert xy[:, 1].min() == pytest.approx(0.0, abs=1e-9)  # invert at y = 0
    texts = [t.dxf.text for t in msp.query('TEXT[layer=="TEXT"]')]
    assert any("CH 10.000" in t for t in texts)
    assert any("NO POINTS" in t for t in texts)
    assert any("max 29." in t or "max 30." in t or "max 31." in t for t in texts)


def test_dxf_open_outline_and_no_design(cloud):
    s, u, v = cloud
    deg = np.rad2deg(polar_about_centre(u, v))
    keep = ~(((deg >= 30) & (deg < 40)) | ((deg >= 150) & (deg < 160)))
    sec = cross_sections(s[keep], u[keep], v[keep], at=[5.0], center=(0.0, 2.0))
    doc = ezdxf.read(io.StringIO(sections_dxf(sec).decode("utf-8")))
    msp = doc.modelspace()
    assert len(msp.query('LWPOLYLINE[layer=="DESIGN"]')) == 0
    pieces = msp.query('LWPOLYLINE[layer=="MEASURED"]')
    assert len(pieces) == 2 and not any(p.closed for p in pieces)
    assert sorted(len(p) for p in pieces) == [110, 230]
    assert len(msp.query("POINT")) == 0


def test_design_simplification_stays_within_tolerance():
    full = PROFILE.polyline()
    kept = simplify_closed(full, 1e-4)
    assert 100 < len(kept) < len(full) / 10
    # Every original vertex within 0.1 mm of the simplified closed polyline.
    a, b = kept, np.roll(kept, -1, axis=0)
    e = b - a
    t = np.clip(
        np.einsum("nkd,kd->nk", full[:, None, :] - a[None], e) / np.einsum("kd,kd->k", e, e),
        0,
        1,
    )
    d = np.linalg.norm(full[:, None, :] - (a[None] + t[..., None] * e[None]), axis=2).min(axis=1)
    assert d.max() <= 1e-4 + 1e-12


def test_chainages_every():
    assert np.allclose(chainages_every(5.0, 0.3, 20.0), [5.0, 10.0, 15.0, 20.0])
    assert np.allclose(chainages_every(2.5, 0.0, 6.0), [0.0, 2.5, 5.0])
    assert not np.signbit(chainages_every(2.5, 0.0, 6.0)[0])  # no "-0.000" in the CSV
    with pytest.raises(TunnelgraphError):
        chainages_every(0.0, 0.0, 10.0)
