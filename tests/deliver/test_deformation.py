"""The lining against its design: deviation map, local deformations, convergence, clearance."""

from __future__ import annotations

import numpy as np
import pytest

from tunnelgraph import geometry as geo
from tunnelgraph.deliver.deformation import DeformationSettings, analyse
from tunnelgraph.tunnel import Bump

from synthetic import horseshoe, lining

BUMPS = (
    Bump(6.0, np.radians(90.0), 0.03, 0.5, 0.5),
    Bump(12.0, np.radians(20.0), -0.025, 0.5, 0.5),
    Bump(18.0, np.radians(150.0), 0.06, 0.4, 0.6),
)


def _true_sections(tunnel, wTq, q):
    return tunnel.alignment.world_to_section(geo.transform_points(wTq, q))


@pytest.mark.slow  # > 10 s on 2 cores: out of make test-fast
def test_bumps_found_with_their_amplitude_and_place():
    rng = np.random.default_rng(4)
    tunnel, wTq, q, *_ = lining(rng, bumps=BUMPS, rings=1500, per_ring=600)
    d = analyse(*_true_sections(tunnel, wTq, q), horseshoe(), DeformationSettings())
    assert len(d.anomalies) == len(BUMPS)
    for b in BUMPS:
        a = min(d.anomalies, key=lambda x: abs(x.chainage_m - b.chainage))
        # 3 mm point noise, ~11 points a cell (1.1 mm a cell), ~300 cells under a bump
        assert a.amplitude_m == pytest.approx(b.amplitude, abs=0.002)
        assert a.chainage_m == pytest.approx(b.chainage, abs=0.05)
        assert a.angle_deg == pytest.approx(np.degrees(b.angle), abs=1.5)
        assert a.sigma_axial_m == pytest.approx(b.sigma_axial, rel=0.15)
    # the map's noise is that of a cell median, 1.2533 * sigma / sqrt(points in a cell), with
    # sigma the noise along the design's normal: at most the 3 mm radial noise, and 2.8 mm
    # over this profile (the radius meets the walls and invert obliquely)
    per_cell = 1.2533 / np.sqrt(np.median(d.map.count[d.map.count > 0]))
    assert 0.0026 * per_cell < d.noise_m < 0.003 * per_cell * 1.05


def test_undeformed_lining_has_no_anomaly_and_no_violation():
    rng = np.random.default_rng(5)
    tunnel, wTq, q, *_ = lining(rng, noise=0.005, rings=800, per_ring=400)
    # these rings are 2.8 cm apart with 400 points each (a real survey's are ~3 mm apart):
    # a 0.3 m station slab holds ~11 rings, ~24 points within 1 deg of a chord's end
    st = DeformationSettings(station_half_width_m=0.15)
    d = analyse(*_true_sections(tunnel, wTq, q), horseshoe(), st)
    assert d.anomalies == () and d.violations == ()
    assert d.deviation_rms_m == pytest.approx(0.005, rel=0.1)
    for st in d.stations:
        # a chord's end is a median of ~24 points: 1.25 * 5 mm / sqrt(24) = 1.3 mm, so a
        # chord has sigma 1.8 mm; 4 sigma over these ~60 chords
        assert np.allclose(st.chord_measured_m, st.chord_design_m, atol=0.007)
        assert st.ovality < 0.002


@pytest.mark.slow  # > 10 s on 2 cores: out of make test-fast
def test_clearance_violation_and_convergence_at_a_squeezed_ring():
    rng = np.random.default_rng(6)
    squeeze = (
        Bump(10.0, 0.0, 0.08, 0.6, 1.0),  # right wall inward 80 mm
        Bump(10.0, np.pi, 0.08, 0.6, 1.0),  # left wall inward 80 mm
    )
    tunnel, wTq, q, *_ = lining(rng, bumps=squeeze, rings=1000, per_ring=400)
    st = DeformationSettings(tolerance_m=0.05, station_half_width_m=0.15)
    d = analyse(*_true_sections(tunnel, wTq, q), horseshoe(), st)
    assert len(d.violations) == 2
    for v in d.violations:
        assert v.chainage_from_m < 10.0 < v.chainage_to_m
        assert v.max_intrusion_m == pytest.approx(0.08, abs=0.004)
    at10 = min(d.stations, key=lambda x: abs(x.chainage_m - 10.0))
    k = st.chords_deg.index((0.0, 180.0))
    conv = at10.chord_measured_m[k] - at10.chord_design_m[k]
    assert conv == pytest.approx(-0.16, abs=0.005)  # both walls 80 mm in
    far = min(d.stations, key=lambda x: abs(x.chainage_m - 3.0))
    assert far.chord_measured_m[k] - far.chord_design_m[k] == pytest.approx(0.0, abs=0.003)


def test_the_config_defaults_are_the_analysis_defaults():
    from tunnelgraph.config import Config
    from tunnelgraph.stages import deformation_settings

    assert deformation_settings(Config()) == DeformationSettings()
