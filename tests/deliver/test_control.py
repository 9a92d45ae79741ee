"""Control points and the Helmert transformation Q_1 -> CRS, on synthetic control points with
known noise: recovery, covariance against Monte Carlo, blunder flagging, residuals, the file
reader's refusals and control.yaml."""

import numpy as np
import pytest
import yaml

from tunnelgraph import geometry as geo
from tunnelgraph.deliver.control import (
    ARCSEC,
    CENTRE,
    _jacobian,
    fit_control_points,
    fit_helmert,
    landmarks_from_views,
    parse_control_points,
    read_control_points,
    umeyama,
    write_control,
)
from tunnelgraph.errors import TunnelgraphError
from tunnelgraph.records import CycleInfo, LandmarkEstimate, LandmarkRays, Solution

# a similarity far from the identity, into UTM-like coordinates
R_TRUE = geo.exp_so3([0.3, -1.2, 2.0])
S_TRUE = 1.0 + 40e-6
T_TRUE = np.array([512345.6, 5401234.5, 402.1])
SIGMA = 0.005  # m


def markers_along_a_tunnel(rng, n=12):
    """Points (n, 3) in Q_1 like marker corners on both walls of 30 m of tunnel."""
    return np.c_[
        rng.uniform(0.0, 30.0, n),
        rng.choice([-4.0, 4.0], n) + rng.normal(0, 0.2, n),
        rng.uniform(-1.0, 2.0, n),
    ]


def observe(src, rng, sigma=SIGMA):
    return S_TRUE * src @ R_TRUE.T + T_TRUE + rng.normal(0.0, sigma, src.shape)


def iso(n, sigma=SIGMA):
    return np.tile(np.eye(3) * sigma**2, (n, 1, 1))


def parameter_error(fit):
    """[ds, dw (rad, CRS axes, left), dt (m)] of a fit against the true transformation."""
    H = fit.transform
    dw = geo.log_so3(H.rotation @ R_TRUE.T)
    return np.r_[H.scale - S_TRUE, dw, H.translation - T_TRUE]


# --- the fit ----------------------------------------------------------------------------------


@pytest.mark.parametrize("fixed_scale", [False, True])
def test_noise_free_points_give_the_transformation_exactly(fixed_scale):
    rng = np.random.default_rng(0)
    src = markers_along_a_tunnel(rng)
    s = 1.0 if fixed_scale else S_TRUE
    tgt = s * src @ R_TRUE.T + T_TRUE
    fit = fit_helmert(src, tgt, iso(len(src)), fixed_scale=fixed_scale)
    H = fit.transform
    assert abs(H.scale - s) < 1e-12
    assert np.abs(H.rotation - R_TRUE).max() < 1e-10  # 1e-9 m round-off over 30 m
    assert np.abs(H.translation - T_TRUE).max() < 1e-7  # round-off of 5e6 m coordinates
    assert np.abs(fit.residuals).max() < 1e-7 and not fit.flagged.any()
    assert fit.redundancy == 3 * len(src) - (6 if fixed_scale else 7)
    assert np.allclose(H.apply(src), tgt, atol=1e-7)
    if fixed_scale:
        assert H.scale == 1.0 and not H.covariance[0].any() and not H.covariance[:, 0].any()


def test_the_jacobian_matches_numerical_derivatives():
    rng = np.random.default_rng(1)
    src = markers_along_a_tunnel(rng, 4)
    s, R, t = 1.3, geo.exp_so3([0.2, 0.5, -0.7]), np.array([1.0, 2.0, 3.0])

    def f(p):
        return (s + p[0]) * src @ (geo.exp_so3(p[1:4]) @ R).T + t + p[4:]

    J = _jacobian(src, s, R, fixed_scale=False)
    h = 1e-6
    num = np.stack([(f(h * e) - f(-h * e)) / (2 * h) for e in np.eye(7)], axis=-1)
    assert np.allclose(J, num, atol=1e-6)
    assert np.array_equal(_jacobian(src, s, R, fixed_scale=True), J[:, :, 1:])


def test_a_single_fit_lies_within_a_few_of_its_own_sigmas():
    rng = np.random.default_rng(2)
    src = markers_along_a_tunnel(rng)
    fit = fit_helmert(src, observe(src, rng), iso(len(src)))
    err = parameter_error(fit)
    # Mahalanobis distance of the 7 parameters: chi^2(7), below 24.3 with probability 0.999
    d2 = err @ np.linalg.solve(fit.transform.covariance, err)
    assert d2 < 24.3, d2
    assert np.all(np.abs(err) < 4 * fit.transform.sigmas)
    assert fit.passed and fit.interval[0] < fit.variance_factor < fit.interval[1]


def test_the_reported_covariance_matches_the_monte_carlo_spread():
    """200 draws of 5 mm noise: the empirical sigma of each parameter is the reported one
    within 20 % (the sampling error of a sigma from 200 draws is 5 %), and the mean variance
    factor is 1 within 10 % (its own spread is sqrt(2 / 29) / sqrt(200) = 2 %)."""
    rng = np.random.default_rng(3)
    src = markers_along_a_tunnel(rng)
    errs, vfs = [], []
    for _ in range(200):
        fit = fit_helmert(src, observe(src, rng), iso(len(src)))
        errs.append(parameter_error(fit))
        vfs.append(fit.variance_factor)
    empirical = np.std(errs, axis=0, ddof=1)
    reported = fit.transform.sigmas
    ratio = empirical / reported
    assert np.all(np.abs(ratio - 1) < 0.2), ratio
    # the errors are unbiased (mean within 4 standard errors)
    assert np.all(np.abs(np.mean(errs, axis=0)) < 4 * reported / np.sqrt(200))
    assert abs(np.mean(vfs) - 1) < 0.1


def test_the_rigid_fit_matches_the_monte_carlo_spread_too():
    rng = np.random.default_rng(4)
    src = markers_along_a_tunnel(rng)
    errs = []
    for _ in range(200):
        tgt = src @ R_TRUE.T + T_TRUE + rng.normal(0.0, SIGMA, src.shape)
        fit = fit_helmert(src, tgt, iso(len(src)), fixed_scale=True)
        H = fit.transform
        errs.append(np.r_[geo.log_so3(H.rotation @ R_TRUE.T), H.translation - T_TRUE])
    ratio = np.std(errs, axis=0, ddof=1) / fit.transform.sigmas[1:]
    assert np.all(np.abs(ratio - 1) < 0.2), ratio


def test_anisotropic_weights_are_refined_to_the_weighted_optimum():
    """With very different sigmas per axis the closed form (one scalar weight per point) is
    not the weighted optimum; Gauss-Newton with the full weights reaches it (zero gradient)
    and lowers the weighted cost."""
    rng = np.random.default_rng(5)
    src = markers_along_a_tunnel(rng)
    n = len(src)
    sig = np.c_[np.full(n, 0.002), np.full(n, 0.002), np.full(n, 0.03)]  # poor heights
    A = np.stack([geo.exp_so3(rng.normal(0, 1, 3)) for _ in range(n)])
    cov = np.einsum("nij,nj,nkj->nik", A, sig**2, A)  # rotated: correlated axes
    noise = np.einsum("nij,nj->ni", A, rng.normal(0, 1, (n, 3)) * sig)
    tgt = S_TRUE * src @ R_TRUE.T + T_TRUE + noise
    W = np.linalg.inv(cov)

    def cost(fit):
        r = fit.residuals
        return float(np.einsum("ni,nij,nj->", r, W, r))

    closed = fit_helmert(src, tgt, cov, refine=False)
    gn = fit_helmert(src, tgt, cov)
    assert gn.iterations >= 2 and cost(gn) < cost(closed) - 1e-6
    H = gn.transform
    J = _jacobian(src, H.scale, H.rotation, fixed_scale=False)
    grad = np.einsum("nki,nkl,nl->i", J, W, gn.residuals)
    assert (
        np.abs(grad).max() < 1e-6 * np.abs(np.einsum("nki,nkl,nl->i", J, W, closed.residuals)).max()
    )
    assert np.isclose(cost(gn), gn.variance_factor * gn.redundancy)


def test_the_closed_form_is_umeyamas():
    rng = np.random.default_rng(6)
    src = markers_along_a_tunnel(rng)
    s, R, t = umeyama(src, S_TRUE * src @ R_TRUE.T + T_TRUE, np.ones(len(src)), False)
    assert np.isclose(s, S_TRUE) and np.allclose(R, R_TRUE) and np.allclose(t, T_TRUE)
    # a reflection is never returned: a mirrored target gives a proper rotation
    _, R2, _ = umeyama(src, src * [1, 1, -1], np.ones(len(src)), False)
    assert np.isclose(np.linalg.det(R2), 1.0)


def test_residuals_and_normalised_residuals_are_the_adjustments():
    rng = np.random.default_rng(7)
    src = markers_along_a_tunnel(rng)
    tgt = observe(src, rng)
    fit = fit_helmert(src, tgt, iso(len(src)))
    H = fit.transform
    assert np.allclose(fit.residuals, tgt - H.apply(src), atol=1e-9)
    assert np.allclose(fit.residuals, tgt - geo.transform_points(H.matrix, src), atol=1e-9)
    # isotropic sigmas: w = r / (sigma sqrt(redundancy number)); the redundancy numbers sum to
    # the redundancy
    J = _jacobian(src, H.scale, H.rotation, fixed_scale=False).reshape(-1, 7)
    Qxx = H.covariance
    red = 1 - np.einsum("ij,jk,ik->i", J, Qxx, J) / SIGMA**2
    assert np.isclose(red.sum(), fit.redundancy)
    w = fit.residuals.reshape(-1) / (SIGMA * np.sqrt(red))
    assert np.allclose(fit.normalised.reshape(-1), w)
    assert np.allclose(fit.w_max, np.abs(fit.normalised).max(axis=1))
    omega = np.sum(fit.residuals**2) / SIGMA**2
    assert np.isclose(fit.variance_factor, omega / fit.redundancy)


@pytest.mark.parametrize("seed", [8, 9, 10])
def test_a_blunder_of_ten_sigma_is_flagged(seed):
    rng = np.random.default_rng(seed)
    src = markers_along_a_tunnel(rng, 20)
    tgt = observe(src, rng)
    bad = 7
    d = rng.normal(0, 1, 3)
    tgt[bad] += 10 * SIGMA * d / np.linalg.norm(d)
    fit = fit_helmert(src, tgt, iso(len(src)))
    assert fit.flagged[bad] and int(np.argmax(fit.w_max)) == bad
    assert fit.flagged.sum() == 1, fit.w_max
    assert 4.0 < fit.critical < 4.6  # alpha 0.001 over 60 coordinates
    assert not fit.passed  # the variance factor sees it too
    clean = fit_helmert(np.delete(src, bad, 0), np.delete(tgt, bad, 0), iso(len(src) - 1))
    assert not clean.flagged.any() and clean.passed


def test_too_few_or_collinear_points_are_refused():
    rng = np.random.default_rng(11)
    src = markers_along_a_tunnel(rng, 3)
    with pytest.raises(TunnelgraphError, match="2 usable point"):
        fit_helmert(src[:2], observe(src[:2], rng), iso(2))
    line = np.c_[np.linspace(0, 30, 5), np.zeros(5), np.zeros(5)]
    tgt = observe(line, rng, 0.0) + rng.normal(0, 0.001, (5, 3))  # 1 mm off a line, 5 mm sigma
    with pytest.raises(TunnelgraphError, match="one line"):
        fit_helmert(line, tgt, iso(5))
    # three points well off a line are enough
    fit_helmert(src, observe(src, rng), iso(3))


# --- the control-point file ---------------------------------------------------------------------

GOOD = """\ufeff# surveyed 2024-05-01, EPSG:25832
id,corner,x,y,z,sigma_m
0,0,512345.100,5401234.200,402.300,0.002

 0 , 1 , 512345.5 , 5401234.2 , 402.3 , 0.002
3,c,512350.0,5401240.0,401.0,0.005
3,C,1,2,3,0.005
"""


def test_a_control_point_file_is_read(tmp_path):
    path = tmp_path / "control.csv"
    path.write_text(GOOD.replace("3,C,1,2,3,0.005\n", ""), encoding="utf-8")
    cp = read_control_points(path)
    assert len(cp) == 3 and cp.source == str(path)
    assert cp.id.tolist() == [0, 0, 3] and cp.corner.tolist() == [0, 1, CENTRE]
    assert np.allclose(cp.xyz[1], [512345.5, 5401234.2, 402.3])
    assert np.allclose(cp.sigma_m, [0.002, 0.002, 0.005])
    assert cp.line.tolist() == [3, 5, 6] and cp.label(2) == "3/c"


@pytest.mark.parametrize(
    "text, match",
    [
        ("", "empty"),
        ("# only a comment\n", "empty"),
        ("id,corner,x,y,z\n0,0,1,2,3\n", "line 1: expected the header"),
        ("id,corner,x,y,z,sigma_m\n", "no control point"),
        ("id,corner,x,y,z,sigma_m\n0,0,1,2,3\n", "line 2: expected 6 fields"),
        ("id,corner,x,y,z,sigma_m\nA,0,1,2,3,0.1\n", "line 2: id: 'A' is not an integer"),
        ("id,corner,x,y,z,sigma_m\n-1,0,1,2,3,0.1\n", "line 2: id: -1 is negative"),
        ("id,corner,x,y,z,sigma_m\n0,4,1,2,3,0.1\n", "line 2: corner: '4'"),
        ("id,corner,x,y,z,sigma_m\n0,0,1,two,3,0.1\n", "line 2: x, y, z, sigma_m: not numbers"),
        ("id,corner,x,y,z,sigma_m\n0,0,1,nan,3,0.1\n", "line 2: .*finite"),
        ("id,corner,x,y,z,sigma_m\n0,0,1,2,3,0\n", "line 2: sigma_m: 0.0 must be positive"),
        (GOOD, r"line 7: marker 3 corner c given twice \(first on line 6\)"),
    ],
)
def test_malformed_control_point_files_are_refused_with_file_and_line(text, match):
    with pytest.raises(TunnelgraphError, match=match) as exc:
        parse_control_points(text, "ctrl.csv")
    assert str(exc.value).startswith("ctrl.csv: ")


def test_a_missing_control_point_file_is_a_one_line_error(tmp_path):
    with pytest.raises(TunnelgraphError, match="not found"):
        read_control_points(tmp_path / "nope.csv")


# --- control points against a solution's markers ------------------------------------------------


def marker_estimate(rng, n_markers=4):
    """Markers of 0.4 m on both walls over 30 m, in Q_1: a LandmarkEstimate and the truth."""
    ids = np.arange(n_markers) * 3 + 1
    corners = []
    for k in range(n_markers):
        side = 1 if k % 2 else -1
        wTm = geo.make_pose(geo.rot_x(side * np.pi / 2), [8.0 * k, 4.0 * side, 0.5 * k])
        h = 0.2
        m = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], float)
        corners.append(geo.transform_points(wTm, m))
    return LandmarkEstimate(ids, np.stack(corners))


def control_text(est, rng, sigma=0.002, centres=(), drop=()):
    lines = ["id,corner,x,y,z,sigma_m"]
    for m, mid in enumerate(est.ids):
        if int(mid) in drop:
            continue
        todo = ["c"] if int(mid) in centres else [0, 1, 2, 3]
        for c in todo:
            p = est.corners[m].mean(axis=0) if c == "c" else est.corners[m, c]
            y = S_TRUE * R_TRUE @ p + T_TRUE + rng.normal(0, sigma, 3)
            lines.append(f"{mid},{c},{y[0]:.6f},{y[1]:.6f},{y[2]:.6f},{sigma}")
    return "\n".join(lines) + "\n"


def test_control_points_are_matched_to_corners_and_centres(caplog):
    rng = np.random.default_rng(12)
    est = marker_estimate(rng)
    text = control_text(est, rng, centres=(4,)) + "99,0,1,2,3,0.002\n"
    cp = parse_control_points(text, "ctrl.csv")
    cf = fit_control_points(cp, est, method="graph")
    assert cf.unmatched == ("99/0",) and "99/0" in caplog.text
    assert cf.fit.redundancy == 3 * 13 - 7  # 3 markers x 4 corners + 1 centre
    err = parameter_error(cf.fit)
    assert np.all(np.abs(err) < 4 * cf.fit.transform.sigmas)
    # far from anything it saw, the fit still maps the estimate onto the CRS to mm
    assert np.abs(cf.fit.residuals).max() < 0.01


def test_too_few_matching_control_points_are_refused():
    rng = np.random.default_rng(13)
    est = marker_estimate(rng)
    text = "id,corner,x,y,z,sigma_m\n1,0,0,0,0,0.01\n1,1,1,0,0,0.01\n77,0,0,1,0,0.01\n"
    with pytest.raises(TunnelgraphError, match="2 of 3 control points match"):
        fit_control_points(parse_control_points(text, "c.csv"), est)


def test_the_estimates_covariance_can_join_the_weights():
    """An estimate of 10 mm sigma against control points of 2 mm: with its covariance in the
    weights the variance factor is ~1 again and the parameters' sigmas grow accordingly."""
    rng = np.random.default_rng(14)
    truth = marker_estimate(rng, 8)
    noisy = truth.corners + rng.normal(0, 0.01, truth.corners.shape)
    cov = np.tile(np.eye(3) * 0.01**2, (8, 4, 1, 1))
    est = LandmarkEstimate(truth.ids, noisy, cov, "graph")
    cp = parse_control_points(control_text(truth, rng), "c.csv")
    plain = fit_control_points(cp, est)
    joint = fit_control_points(cp, est, estimate_covariance=True)
    assert plain.fit.variance_factor > 10 and not plain.fit.passed
    assert joint.estimate_covariance and joint.fit.passed
    assert np.all(joint.fit.transform.sigmas[4:] > 3 * plain.fit.transform.sigmas[4:])


def test_control_yaml_is_written_atomically_and_deterministically(tmp_path):
    rng = np.random.default_rng(15)
    est = marker_estimate(rng)
    text = control_text(est, rng)
    lines = text.splitlines()
    y = [float(v) for v in lines[6].split(",")[2:5]]
    lines[6] = ",".join(lines[6].split(",")[:2] + [f"{y[0] + 0.05:.6f}"] + lines[6].split(",")[3:])
    cf = fit_control_points(parse_control_points("\n".join(lines) + "\n", "c.csv"), est)
    path = write_control(tmp_path, cf)
    assert path == tmp_path / "control.yaml" and [p.name for p in tmp_path.iterdir()] == [
        "control.yaml"
    ]
    doc = yaml.safe_load(path.read_text())
    tr = doc["transformation"]
    assert np.allclose(np.array(tr["matrix"]), cf.fit.transform.matrix)
    assert np.isclose(tr["scale_ppm"], (cf.fit.transform.scale - 1) * 1e6, atol=1e-4)
    sig = cf.fit.transform.sigmas
    assert np.allclose(doc["sigma"]["rotation_arcsec"], sig[1:4] * ARCSEC, atol=1e-4)
    assert np.allclose(doc["sigma"]["translation_mm"], sig[4:] * 1e3, atol=1e-4)
    assert doc["adjustment"]["points"] == 16 and doc["adjustment"]["flagged"] == ["4/1"]
    row = next(r for r in doc["residuals"] if r["id"] == 4 and r["corner"] == 1)
    assert row["flagged"] and row["line"] == 7 and abs(row["residual_mm"][0]) > 30
    assert len(doc["residuals"]) == 16 and doc["covariance"]["order"][0] == "scale"
    first = path.read_bytes()
    write_control(tmp_path, cf)
    assert path.read_bytes() == first


# --- the markers of `none` / `sequential` -------------------------------------------------------


def test_markers_are_placed_from_the_earliest_cycle_that_sees_them():
    """Two cycles. Marker 5 is seen in both (from cycle 1, noisy, and from cycle 2, exact):
    its estimate is the median over cycle 1's views, mapped by Q_1 <- Q_1 (one bad view out
    of three is outvoted); marker 9, seen only from cycle 2, is mapped by Q_1 <- Q_2; views
    during the hand-off (frames 10-14) are not used."""
    q1Tq2 = geo.make_pose(geo.rot_z(0.1) @ geo.rot_x(-0.05), [0.5, 0.2, 6.0])
    cyc = np.stack([np.eye(4), q1Tq2])
    q1Tm = {
        5: geo.make_pose(geo.rot_y(0.3), [0.4, -0.2, 9.0]),
        9: geo.make_pose(geo.rot_y(-0.2), [-0.6, 0.3, 10.0]),
    }
    h = 0.2
    m3 = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], float)
    cycles = (CycleInfo(1, 0, 9), CycleInfo(2, 15, 24, 10, 14))
    seen = [(2, 0, 5, 0.0), (3, 0, 5, 0.0), (4, 0, 5, 0.01), (12, 1, 9, 0.05), (20, 1, 5, 0.0)]
    seen += [(21, 1, 9, 0.0)]
    frames, ids, obs = [], [], []
    for f, k, mid, bad in seen:
        c = geo.transform_points(geo.invert_pose(cyc[k]) @ q1Tm[mid], m3)
        frames.append(f)
        ids.append(mid)
        obs.append(c[:, :2] / c[:, 2:3] + bad)  # `bad`: a shifted view (normalised units)
    rays = LandmarkRays(np.array(frames), np.array(ids), np.array(obs), 0.4, 1e-3)
    sol = Solution("none", np.arange(3), np.tile(np.eye(4), (3, 1, 1)), cyc)
    est = landmarks_from_views(sol, rays, cycles)
    assert est is not None and est.source == "cycle_views" and est.covariances is None
    assert est.ids.tolist() == [5, 9]
    for k, mid in enumerate(est.ids):
        assert np.allclose(est.corners[k], geo.transform_points(q1Tm[int(mid)], m3), atol=1e-9)
    # a wrong cycle frame shows: marker 9 comes from cycle 2 only
    wrong = Solution("none", sol.frames, sol.poses, np.stack([np.eye(4), np.eye(4)]))
    far = landmarks_from_views(wrong, rays, cycles)
    assert far is not None and np.allclose(far.corners[0], est.corners[0])
    assert not np.allclose(far.corners[1], est.corners[1], atol=0.1)
    none = LandmarkRays(np.zeros(0, int), np.zeros(0, int), np.zeros((0, 4, 2)), 0.4, 1e-3)
    assert landmarks_from_views(sol, none, cycles) is None
