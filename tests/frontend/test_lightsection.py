"""Light-section triangulation against simulator ground truth."""

import numpy as np
import pytest

from tunnelgraph import geometry as geo
from tunnelgraph.frontend.lightsection import LightSectionSettings, cross_section, triangulate
from tunnelgraph.sim.simulate import build_cameras, build_lasers, build_tunnel, simulate

from conftest import NOISE_FREE, tiny

RAW = LightSectionSettings(smooth_window=0)


@pytest.fixture(scope="module")
def clean(tiny_noise_free):
    # (cfg, simulate(cfg)) of tiny(**NOISE_FREE): one session fixture, shared with test_simulate
    return tiny_noise_free


def test_noise_free_points_lie_on_the_lining(clean):
    cfg, sim = clean
    tunnel = build_tunnel(cfg)
    f, t = sim.survey.frames, sim.truth
    worst, n = 0.0, 0
    for i in range(0, f.n, 9):
        cs = cross_section(f.p_pixels(i), sim.survey.measurement_camera, sim.survey.laser, RAW)
        if cs.n == 0:
            continue
        worst = max(worst, np.abs(tunnel.inside(geo.transform_points(t.wTp[i], cs.p_y))).max())
        n += cs.n
        assert np.all(np.diff(cs.phi) >= 0)
    assert n > 3000
    assert worst < 2e-4  # float32 pixels


@pytest.mark.slow  # a simulation of its own
def test_spurious_pixels_are_removed():
    cfg = tiny(
        **{
            **NOISE_FREE,
            "measurement_camera": {
                "pixel_noise_px": 0.0,
                "spurious_fraction": 0.2,
                "body_occlusion": [],
            },
        }
    )
    sim = simulate(cfg)
    tunnel = build_tunnel(cfg)
    f, t = sim.survey.frames, sim.truth
    kept_bad, raw_bad = 0, 0
    for i in range(0, f.n, 13):
        px = f.p_pixels(i)
        pts, ok = triangulate(px, sim.survey.measurement_camera, sim.survey.laser, RAW)
        raw_bad += int(
            np.sum(np.abs(tunnel.inside(geo.transform_points(t.wTp[i], pts[ok]))) > 0.05)
        )
        cs = cross_section(px, sim.survey.measurement_camera, sim.survey.laser, RAW)
        kept_bad += int(
            np.sum(np.abs(tunnel.inside(geo.transform_points(t.wTp[i], cs.p_y))) > 0.05)
        )
    assert raw_bad > 200
    assert kept_bad <= 0.02 * raw_bad


@pytest.mark.slow  # a simulation of its own
def test_focal_error_gives_the_expected_scale_error():
    # Circular tunnel centred on the camera axis: the lining normal is radial, so the radial
    # error is the whole error. First order for an (almost) equidistant fisheye: a relative
    # focal error e turns the ray angle theta into theta (1 - e); R = b tan(theta) gives
    # dR / R = -2 e theta / sin(2 theta).
    e = 0.002
    cfg = tiny(
        **{
            **NOISE_FREE,
            "tunnel": {"profile": {"kind": "circular", "diameter": 7.0}, "length": 1.5},
            "flight": {
                "cycle_length_m": 1.5,
                "measurement": {
                    "height_m": 3.5,
                    "wander": {
                        "position_sigma_m": 0.0,
                        "roll_pitch_sigma_deg": 0.0,
                        "yaw_sigma_deg": 0.0,
                    },
                },
            },
            "calibration_error": {
                "measurement": {"focal_rel": e},
                "laser": {"offset_m": 0.0, "tilt_x_deg": 0.0, "tilt_y_deg": 0.0},
                "residual": {"enabled": False},
            },
        }
    )
    sim = simulate(cfg)
    tunnel = build_tunnel(cfg)
    _, p_as, _, _ = build_cameras(cfg)
    laser, _ = build_lasers(cfg)
    f, t = sim.survey.frames, sim.truth
    ratios, predicted = [], []
    for i in range(0, f.n, 11):
        cs = cross_section(f.p_pixels(i), p_as, laser, RAW)
        if cs.n == 0:
            continue
        R = np.hypot(cs.p_y[:, 0], cs.p_y[:, 1])
        theta = np.arctan2(R, cs.p_y[:, 2])
        err = tunnel.inside(geo.transform_points(t.wTp[i], cs.p_y))  # R_true - R_measured
        ratios.append(-err / R)
        predicted.append(-2 * e * theta / np.sin(2 * theta))
    r, p = np.concatenate(ratios), np.concatenate(predicted)
    assert np.mean(r) == pytest.approx(np.mean(p), rel=0.1)
    assert np.mean(r) < -0.02  # a 0.2 % focal error shrinks the section by over 2 %


def test_section_jacobian_matches_the_retriangulated_section(clean):
    """How the points move with the fisheye's intrinsics (`section_jacobian`, analytic and
    without the ring's smoothing) against the same pixels triangulated and smoothed by
    `cross_section` with the camera moved +-h: within 1 % of the largest move (what the
    smoothing left out changes: up to 0.3 % here, near the floor's corners)."""
    from tunnelgraph.cameras import fisheye_with
    from tunnelgraph.frontend.lightsection import section_jacobian

    _, sim = clean
    cam, laser = sim.survey.measurement_camera, sim.survey.laser
    st = LightSectionSettings()
    px = sim.survey.frames.p_pixels(40)
    cs = cross_section(px, cam, laser, st)
    assert cs.n > 2 * st.smooth_window  # the smoothing is on
    J = section_jacobian(px, cs, cam, laser, st)
    assert J.shape == (4, cs.n, 3)
    for j, h in enumerate((1e-6, 1e-3, 1e-3, 1e-6)):
        d = np.zeros(4)
        d[j] = h
        a = cross_section(px, fisheye_with(cam, d), laser, st)
        b = cross_section(px, fisheye_with(cam, -d), laser, st)
        assert np.array_equal(a.pixel_index, cs.pixel_index)
        num = (a.p_y - b.p_y) / (2 * h)
        assert np.abs(num).max() > 1e-4
        np.testing.assert_allclose(J[j], num, atol=0.01 * np.abs(num).max())


@pytest.mark.parametrize("n,w", [(11, 11), (12, 11), (40, 7), (300, 11)])
def test_the_ring_smoothing_filter_is_scipys_savgol(n, w):
    """`smooth_ring`'s filter (fixed weights per window length) against scipy's own
    Savitzky-Golay filter with polynomial edge fits, on noisy points."""
    from scipy.signal import savgol_filter

    from tunnelgraph.frontend.lightsection import _savgol_quadratic

    rng = np.random.default_rng(n)
    x = np.cumsum(rng.normal(size=(n, 2)), axis=0) + 10.0
    want = savgol_filter(x, w, 2, axis=0, mode="interp")
    assert np.abs(_savgol_quadratic(x, w) - want).max() < 1e-12
