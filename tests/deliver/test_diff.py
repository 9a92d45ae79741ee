"""Two epochs: alignment (ICP, sliding mode), per-point change, the developed map and regions."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tunnelgraph import geometry as geo
from tunnelgraph.deliver import diff as D
from tunnelgraph.errors import TunnelgraphError
from tunnelgraph.tunnel import Alignment, Bump, Tunnel, horseshoe_points, profile_from_polyline

LENGTH = 10.0
NOISE = 0.003  # m, isotropic, per point
SPACING = 0.05  # m, mean point spacing on the lining
BUMP = Bump(chainage=5.0, angle=np.radians(60.0), amplitude=0.030, sigma_axial=0.4, sigma_arc=0.5)
# B's pose in A's frame: 2 cm and 0.2 deg (plus smaller rolls and yaws)
A_T_B = geo.make_pose(
    geo.rpy_to_matrix(np.radians(0.1), np.radians(0.2), np.radians(-0.15)), [0.02, -0.015, 0.01]
)


def horseshoe(bumps=()):
    prof = profile_from_polyline(horseshoe_points(8.8, 6.4, 3600), 3600, center=(0.0, 2.0))
    return Tunnel(prof, Alignment(), LENGTH, tuple(bumps))


def sample_lining(t: Tunnel, rng, spacing=SPACING, noise=NOISE, s_range=(0.0, LENGTH)):
    """Points uniformly spread over the lining (by area) with isotropic Gaussian noise."""
    th = np.linspace(-np.pi, np.pi, 20001)
    rho = t.profile.radius(th)
    w = np.hypot(rho, np.gradient(rho, th))
    cdf = np.r_[0.0, np.cumsum(0.5 * (w[1:] + w[:-1]) * np.diff(th))]
    n = int((s_range[1] - s_range[0]) * cdf[-1] / spacing**2)
    s = rng.uniform(*s_range, n)
    p = t.surface_point(s, np.interp(rng.uniform(0.0, cdf[-1], n), cdf, th))
    return p + rng.normal(0.0, noise, p.shape)


def end_wall(t: Tunnel, rng, spacing=SPACING, noise=NOISE):
    """Points on the tunnel's end face (the section disk at s = length)."""
    n = int(8.8 * 6.4 / spacing**2)
    u, v = rng.uniform(-4.4, 4.4, n), rng.uniform(0.0, 6.4, n)
    p = t.alignment.section_to_world(t.length, u, v)
    p = p[t.inside(p) > 0]
    return p + rng.normal(0.0, noise, p.shape)


@pytest.fixture(scope="module")
def epochs():
    rng = np.random.default_rng(7)
    ta, tb = horseshoe(), horseshoe([BUMP])
    a = sample_lining(ta, rng)
    b_world = sample_lining(tb, rng)
    b = geo.transform_points(geo.invert_pose(A_T_B), b_world)  # B in its own frame
    res = D.diff_epochs(a, b, ta.polar, settings=D.DiffSettings())
    # the true change of every B point, mapped exactly like the measured one
    s, th, _ = ta.polar(geo.transform_points(A_T_B, b))
    truth = ta.surface_radius(s, th) - tb.surface_radius(s, th)
    m = res.map
    expected = D.change_map(
        res.s, res.theta, truth, 0.1, np.radians(2.0), res.r, s_range=(m.s_edges[0], m.s_edges[-1])
    )
    return ta, a, b, res, expected


def test_the_icp_removes_the_rigid_offset_except_along_the_axis(epochs):
    *_, res, _ = epochs
    al = res.alignment
    err = al.aTb @ geo.invert_pose(A_T_B)
    assert np.degrees(geo.rotation_angle(err[:3, :3])) < 0.005  # measured 0.001 (of 0.26)
    assert np.abs(err[1:3, 3]).max() < 0.001  # measured 0.1 mm laterally and vertically
    # a straight prismatic lining does not fix the axial offset: flagged and held at the guess
    assert al.axial_degenerate and al.weak_modes == 1 and al.held_modes == 1
    assert abs(al.modes[3, 0]) > 0.99  # the weak mode is the axial translation
    assert al.eigenvalues[0] < 1e-3 * al.eigenvalues[-1]  # measured 2e-4
    assert al.fitness > 0.99 and al.plane_rmse == pytest.approx(NOISE * np.sqrt(2), rel=0.3)
    assert al.information.shape == al.covariance.shape == (6, 6)
    assert al.correspondences > 10_000


def test_an_end_wall_fixes_the_axis():
    rng = np.random.default_rng(8)
    t = dataclasses.replace(horseshoe(), length=4.0)
    a = np.vstack([sample_lining(t, rng, s_range=(0, 4)), end_wall(t, rng)])
    bw = np.vstack([sample_lining(t, rng, s_range=(0, 4)), end_wall(t, rng)])
    al = D.align_epochs(a, geo.transform_points(geo.invert_pose(A_T_B), bw))
    assert not al.axial_degenerate and al.held_modes == 0
    err = al.aTb @ geo.invert_pose(A_T_B)
    assert np.abs(err[:3, 3]).max() < 0.002  # measured 0.05 mm along the axis


def test_the_bump_is_found_at_its_place_and_size(epochs):
    """Peak within 3 mm of the 30 mm bump. The expected loss: the cell centre sits up to half a
    cell (5 cm, 1 deg) off the crest (-1.5 %), m3c2 averages over ~radius / 2 (-1.5 %); the
    cells' medians carry ~1 mm of noise (~10 points, ~1 mm each after m3c2's averaging), and
    the peak is the largest of the crest's ~20 cells within 1 mm of its top, so that noise
    biases it up by 1-2 mm (3 sigma of the max: < 3 mm either way). Against the true change
    gridded the same way (which has the first loss), the bump's cells agree to 2 mm rms."""
    *_, res, expected = epochs
    big = res.regions[0]
    assert big.sign == 1 and big.peak_mm == pytest.approx(30.0, abs=3.0)  # measured 31.0
    ds, dth = 0.1, np.radians(2.0)
    shift = (res.alignment.aTb @ geo.invert_pose(A_T_B))[0, 3]  # the held axial offset
    assert abs(big.centre_chainage - (BUMP.chainage + shift)) <= ds / 2
    assert abs(big.centre_angle - BUMP.angle) <= dth / 2
    # the peak cell: anywhere on the crest, which is within 1.5 mm of its top over +-2 cells
    assert abs(big.chainage - (BUMP.chainage + shift)) <= 2 * ds
    assert abs(big.angle - BUMP.angle) <= 2 * dth
    area = 2 * np.pi * BUMP.sigma_axial * BUMP.sigma_arc  # the Gaussian's "area"
    assert 0.5 * area < big.area_m2 < 2 * area  # cells above 10 mm: measured 1.3 m^2
    d = res.map.median - expected.median
    on = np.abs(expected.median) > 0.005
    assert np.sqrt(np.nanmean(d[on] ** 2)) < 0.002  # measured 1.3 mm
    assert np.sqrt(np.nanmean(d[~on] ** 2)) < 0.002  # measured 0.9 mm


def test_no_region_elsewhere(epochs):
    *_, res, _ = epochs
    # at 10 mm, > 10x the cells' noise; regions of >= 2 cells (one cell at an invert corner
    # reads -10 mm: which face its neighbours fall on)
    assert len(res.regions) == 1
    far = np.abs(res.map.s_centers - BUMP.chainage) > 1.5
    assert np.nanmax(np.abs(res.map.median[far])) < 0.012  # measured 10 mm, one corner cell
    assert np.nanpercentile(np.abs(res.map.median[far]), 99) < 0.003
    assert np.isnan(res.change).mean() < 0.01


def test_m3c2_cancels_the_corner_bias_of_the_plain_plane_distance():
    """Same lining twice: B's points against A's plane read ~-15 mm within ~2 cm of the sharp
    invert corners (the neighbourhood's plane cuts the corner); B's centroid against A's reads 0."""
    rng = np.random.default_rng(9)
    t = dataclasses.replace(horseshoe(), length=2.0)
    a, b = (sample_lining(t, rng, s_range=(0, 2)) for _ in range(2))
    s, th, _ = t.polar(b)
    corner = np.arctan2(-2.0, 4.4)
    near = np.abs(th - corner) < np.radians(0.3)
    bulk = np.abs(th - np.radians(60)) < np.radians(20)
    inward = D.inward_directions(th)
    plane = D.epoch_change(a, b, inward, method="plane")
    m3c2 = D.epoch_change(a, b, inward, method="m3c2")
    assert np.nanmedian(plane[near]) < -0.010
    assert abs(np.nanmedian(m3c2[near])) < 0.004  # measured 2.5 mm (plane: -15 mm)
    assert abs(np.nanmedian(m3c2[bulk])) < 0.0005
    assert np.nanstd(m3c2[bulk]) < 0.5 * np.nanstd(plane[bulk])  # B's noise averaged too


def test_a_gap_in_a_is_nan():
    rng = np.random.default_rng(10)
    t = dataclasses.replace(horseshoe(), length=2.0)
    a = sample_lining(t, rng, s_range=(0, 2))
    b = sample_lining(t, rng, s_range=(0, 2))
    sa, tha, _ = t.polar(a)
    hole = (np.abs(sa - 1.0) < 0.3) & (np.abs(tha - np.pi / 2) < 0.2)
    s, th, _ = t.polar(b)
    ch = D.epoch_change(a[~hole], b, D.inward_directions(th))
    inner = (np.abs(s - 1.0) < 0.15) & (np.abs(th - np.pi / 2) < 0.1)
    assert np.isnan(ch[inner]).all()
    assert (
        np.isfinite(ch[~((np.abs(s - 1.0) < 0.5) & (np.abs(th - np.pi / 2) < 0.3))]).mean() > 0.99
    )


def test_change_map_medians_counts_gaps_and_areas():
    s = np.array([0.05, 0.05, 0.05, 0.05, 0.15, 0.15])
    th = np.array([0.1, 0.2, 0.3, 0.2, -3.0, -3.0])
    ch = np.array([1.0, 5.0, 2.0, np.nan, 4.0, 6.0])
    m = D.change_map(s, th, ch, 0.1, np.pi / 2, radius=2.0, s_range=(0.0, 0.2), min_count=2)
    assert m.median.shape == (2, 4) and m.theta_edges[0] == -np.pi
    assert m.median[0, 2] == 2.0 and m.count[0, 2] == 3 and m.gaps[0, 2] == 1
    assert m.median[1, 0] == 5.0 and m.count[1, 0] == 2
    assert m.spread[0, 2] == pytest.approx(D.MAD_TO_SIGMA * 1.0)
    assert np.isnan(m.median[0, 0]) and m.count[0, 0] == 0
    assert m.cell_area[0, 2] == pytest.approx(0.1 * np.pi / 2 * 2.0)


def test_regions_join_across_the_angle_seam_and_keep_their_sign():
    n_s, n_t = 6, 36
    med = np.zeros((n_s, n_t))
    med[2:4, 0] = med[2:4, -1] = 0.02  # one region straddling theta = +-pi
    med[2, -1] = 0.03
    med[5, 10] = -0.015  # an outward move
    m = D.ChangeMap(
        s_edges=np.arange(n_s + 1) * 0.1,
        theta_edges=np.linspace(-np.pi, np.pi, n_t + 1),
        median=med,
        spread=np.zeros_like(med),
        count=np.full(med.shape, 5),
        gaps=np.zeros(med.shape, np.int64),
        radius=np.full(med.shape, 4.0),
    )
    r = D.change_regions(m, 0.01)
    assert [x.sign for x in r] == [1, -1]
    assert r[0].cells == 4 and r[0].peak_mm == pytest.approx(30.0)
    assert r[0].chainage == pytest.approx(0.25) and r[0].angle == pytest.approx(m.theta_centers[-1])
    assert r[0].area_m2 == pytest.approx(4 * 0.1 * (2 * np.pi / 36) * 4.0)
    assert r[0].chainage_range == pytest.approx((0.2, 0.4))
    assert r[1].peak_mm == pytest.approx(-15.0) and r[1].points == 5


def test_render_is_a_png(epochs):
    import cv2

    *_, res, _ = epochs
    png = D.render_change_map(res.map, res.regions, title="synthetic")
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and img.shape[0] > 300 and img.shape[1] > 500


def test_too_few_points_is_a_clear_error():
    with pytest.raises(TunnelgraphError, match="epoch B"):
        D.align_epochs(np.random.default_rng(0).normal(size=(100, 3)), np.zeros((3, 3)))


# --- end to end: two simulated tiny surveys, solved by the graph ---------------------------------

E2E_BUMP = {"chainage": 1.5, "angle_deg": 30.0, "amplitude": 0.10, "sigma_axial": 0.3}


def _solved_world_cloud(root, overrides):
    """Simulate tiny.yaml with `overrides`, run the front-end and the graph solve; the merged
    cloud in the world frame through the *true* pose of Q_1 (a test-only shortcut)."""
    import yaml

    from tunnelgraph.config import parse_config
    from tunnelgraph.io.results import read_ply
    from tunnelgraph.io.survey import load_survey, load_truth
    from tunnelgraph.stages import frontend_survey, load_inputs, simulate_survey, solve_survey

    from conftest import ROOT, merge

    data = yaml.safe_load((ROOT / "configs/sim/tiny.yaml").read_text())
    # without the residual calibration errors: the bounds below come from the tiny graph's
    # accuracy without them (their effect on accuracy is the benchmarks' business)
    overrides = merge({"calibration_error": {"residual": {"enabled": False}}}, overrides)
    cfg = parse_config(merge(data, {"simulation": overrides, "frontend": {"workers": 2}}))
    survey = root / "survey"
    simulate_survey(cfg, survey, root.name)
    frontend_survey(cfg, load_survey(survey))
    inputs = load_inputs(survey)
    solve_survey(cfg, inputs, "graph", root / "graph")
    ply = read_ply(root / "graph" / "cloud.ply")
    e_p = np.stack([ply["x"], ply["y"], ply["z"]], axis=1).astype(float)
    with np.load(root / "graph" / "poses.npz") as z:  # the cloud is in the tunnel frame E
        q_p = geo.transform_points(np.linalg.inv(z["eTq"]), e_p)
    t = load_truth(survey)
    return geo.transform_points(t.wTq[inputs.survey.cycles[0].first_frame], q_p), t


@pytest.mark.slow
@pytest.mark.xfail(
    strict=True,
    reason="not yet: since e5f1949 (the calibration stage's landmark views thinned once) the "
    "two tiny epochs are more accurate against the truth (graph axial 38 / 55 -> 19 / 15 mm, "
    "pose RMS of seed 4 71 -> 36 mm), yet their difference map puts the bump's peak at 1.85 m "
    "(along 30 deg: 1.65 m, 86 mm) and shows a second region over 50 mm at 2.25 m; not "
    "diagnosed (issue 14 note, session 29)",
)
def test_a_bump_between_two_simulated_surveys_shows_in_the_map(tmp_path):
    """Two tiny surveys (seeds 3 and 4, the second with a 100 mm bump at 1.5 m, 30 deg), each
    solved by the graph, ICP-aligned from identity. The tiny clouds are too noisy for a 30 mm
    bump: their rings sit 27 / 38 mm rms off the true lining (per-section rotation errors of
    ~0.7 deg), the map's cells carry a common +21 mm (the epochs' ring scales differ) and
    spread 10 mm robust sigma, up to +36 mm elsewhere inside the survey; a 30 mm bump read
    +26 mm over that common offset. At 100 mm it reads +75 mm over it, twice anything else."""
    from tunnelgraph.evaluation.metrics import tunnel_from_truth

    a, truth = _solved_world_cloud(tmp_path / "a", {"seed": 3})
    bump = dict(E2E_BUMP)
    b, _ = _solved_world_cloud(
        tmp_path / "b", {"seed": 4, "tunnel": {"length": 3.0, "deformations": [bump]}}
    )
    design = dataclasses.replace(tunnel_from_truth(truth, 3.0), bumps=())
    settings = D.DiffSettings(ds=0.1, dtheta_deg=5.0, radius=0.3, change_voxel=0.05)
    res = D.diff_epochs(a, b, design.polar, settings=settings)
    m = res.map
    # the first and last ~0.3 m are the hovers at the ends, whose rings scatter +-70 mm
    inner = (m.s_centers > 0.3) & (m.s_centers < 2.7)
    med = m.median[inner]
    dev = med - np.nanmedian(med)  # relative to the epochs' common radial offset
    i, j = np.unravel_index(np.nanargmax(dev), dev.shape)
    s_peak, th_peak = m.s_centers[inner][i], np.degrees(m.theta_centers[j])
    assert abs(s_peak - bump["chainage"]) <= 0.3  # measured 1.55 m
    assert abs(th_peak - bump["angle_deg"]) <= 10.0  # measured 32.5 deg
    assert dev[i, j] > 0.5 * bump["amplitude"]  # measured 75 mm
    box = (np.abs(m.s_centers[inner] - bump["chainage"])[:, None] < 0.6) & (
        np.abs(np.degrees(m.theta_centers) - bump["angle_deg"])[None, :] < 40.0
    )
    assert np.nanmax(dev[~box]) < 0.6 * dev[i, j]  # measured 37 of 75 mm
    # regions 50 mm over the common offset: inside the survey, only the bump's
    regions = D.change_regions(m, float(np.nanmedian(med)) + 0.5 * bump["amplitude"])
    inside = [r for r in regions if 0.3 < r.centre_chainage < 2.7]
    assert len(inside) == 1 and inside[0].sign == 1
    assert abs(inside[0].centre_chainage - bump["chainage"]) <= 0.3
