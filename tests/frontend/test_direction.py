"""Tests of tunnelgraph.rings and tunnelgraph.frontend.direction: eq. 8 CPD, subsampling,
pairs, k-NN filter, joint directions.

Synthetic ground truth: a straight horseshoe tunnel (flat floor 8.8 m wide, walls at +-4.4 m up to
2 m, semicircular arch of radius 4.4 m) along +z of the world frame W. The camera P looks along
+z (OpenCV axes: y down); its laser plane is its z = 0 plane, so every ring is the lining cut by
that plane. Rings are sampled at the same lining points in every section (even in arc length of
the profile), so with a constant camera attitude consecutive placed rings are exact translates
along the axis, whatever the camera's lateral wander.
"""

from __future__ import annotations

import logging

import numpy as np
import pytest

from tunnelgraph.errors import TunnelgraphError
from tunnelgraph.frontend.direction import (
    DirectionSettings,
    cycle_directions,
    joint_directions,
    window_inlier_angles,
    window_sections,
)
from tunnelgraph.geometry import (
    exp_so3,
    invert_pose,
    make_pose,
    rot_x,
    rot_y,
    rot_z,
    transform_points,
)
from tunnelgraph.rings import (
    CpdResult,
    angles_to_mean,
    cpd_translation,
    knn_inliers,
    mean_direction,
    ring_order,
    section_pairs,
    subsample,
    subsample_indices,
    travel_axis,
)

Z = np.array([0.0, 0.0, 1.0])
HALF, WALL, RAD = 4.4, 2.0, 4.4
W_R_P0 = rot_z(np.pi)  # camera x -> -W x, y (down) -> -W y, z (forward) -> +W z
DENSE = DirectionSettings(m_points=200, n_points=200)  # all points of a 200-point ring


# ---- synthetic scenes ------------------------------------------------------------------------


def horseshoe(n: int) -> np.ndarray:
    """(n, 2) profile points (u lateral, v up; m), even in arc length, closed."""
    per = 2 * HALF + 2 * WALL + np.pi * RAD
    s = (np.arange(n) + 0.5) * per / n
    a, b, c = 2 * HALF, 2 * HALF + WALL, 2 * HALF + WALL + np.pi * RAD
    th = (s - b) / RAD
    u = np.where(s < a, -HALF + s, np.where(s < b, HALF, np.where(s < c, RAD * np.cos(th), -HALF)))
    v = np.where(
        s < a, 0.0, np.where(s < b, s - a, np.where(s < c, WALL + RAD * np.sin(th), WALL - (s - c)))
    )
    return np.column_stack([u, v])


def straight_run(z: np.ndarray, n_pts: int = 200, att=(0.01, 0.02, 0.0), height: float = 2.5):
    """Sections at chainages z (m) of a camera wandering +-5 cm laterally and vertically.

    Returns (p_y list in P frames, wTp (S, 4, 4)). Constant attitude (roll about x, pitch about y,
    yaw about z of W, rad) as the paper assumes within L of a joint; the laser plane is oblique
    when the attitude is not zero, the rings are then still exact translates along z.
    """
    uv = horseshoe(n_pts)
    R = rot_x(att[0]) @ rot_y(att[1]) @ rot_z(att[2]) @ W_R_P0
    n = R[:, 2]
    o = np.column_stack(
        [0.05 * np.sin(2.0 * np.pi * z / 0.7), height + 0.05 * np.cos(2.0 * np.pi * z / 0.9), z]
    )
    wTp = make_pose(np.broadcast_to(R, (len(z), 3, 3)), o)
    p_y = []
    for s in range(len(z)):
        zz = (n @ o[s] - n[0] * uv[:, 0] - n[1] * uv[:, 1]) / n[2]  # plane n.(x - o) = 0
        p_y.append(transform_points(invert_pose(wTp[s]), np.column_stack([uv, zz])))
    return p_y, wTp


def wavy_ring(n: int, phase: float = 0.0) -> np.ndarray:
    """A non-planar, non-circular closed 3D ring (n, 3), m."""
    phi = 2.0 * np.pi * (np.arange(n) + phase) / n
    r = 3.0 + 0.3 * np.sin(3.0 * phi)
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), 0.2 * np.sin(2.0 * phi)])


def perimeter(points: np.ndarray) -> float:
    """Length (m) of the closed polygon through ring points (n, 3) given in ring order."""
    return float(np.sum(np.linalg.norm(np.diff(np.vstack([points, points[:1]]), axis=0), axis=1)))


def gmm_resolution(ring_length: float, n_centroids: int, m_data: int, noise=0.0, axes=3):
    """Resolution (m) of a translation fitted by a GMM of n centroids evenly spread on a ring of
    length ring_length (m) to m data points on the same curve.

    Each data point lies within +-h/2 of its nearest centroid along the ring (h = length / n): a
    uniform offset of variance h^2 / 12, i.e. h^2 / 36 per axis of CPD's isotropic variance,
    plus the point noise^2 (m^2, per axis). A translation estimated from m residuals of that
    spread is determined to sigma / sqrt(m) per axis; returned for the norm over `axes` axes.
    The sampling bias of a sparse GMM is a deterministic residue of where the centroids sit;
    it is not derived here, but a fit no worse than this resolution is what the sampling allows.
    """
    h = ring_length / n_centroids
    return float(np.sqrt(axes * (h * h / 36.0 + noise**2) / m_data))


def naive_cpd(X, Y, t0, w, iters):
    """Loop-by-loop transcription of translation-only CPD (Myronenko & Song, R = I, s = 1)."""
    M, N = len(X), len(Y)
    t = np.array(t0, dtype=float)
    s2 = sum(np.sum((x - y - t) ** 2) for x in X for y in Y) / (3 * M * N)
    for _ in range(iters):
        c = (2 * np.pi * s2) ** 1.5 * w / (1 - w) * N / M
        P = np.zeros((N, M))
        for j, x in enumerate(X):
            g = np.array([np.exp(-np.sum((x - y - t) ** 2) / (2 * s2)) for y in Y])
            P[:, j] = g / (g.sum() + c)
        Np = P.sum()
        t = sum(P[i, j] * (X[j] - Y[i]) for i in range(N) for j in range(M)) / Np
        s2 = sum(P[i, j] * np.sum((X[j] - Y[i] - t) ** 2) for i in range(N) for j in range(M))
        s2 /= 3 * Np
    return t, s2


# ---- CPD -------------------------------------------------------------------------------------


def test_cpd_matches_naive_transcription():
    rng = np.random.default_rng(3)
    Y = rng.normal(size=(7, 3))
    X = np.vstack([Y[:5] + [0.3, -0.2, 0.1], rng.normal(size=(6, 3))]) + rng.normal(
        0, 0.05, (11, 3)
    )
    for w in (0.0, 0.2):
        t_ref, s2_ref = naive_cpd(X, Y, [0.1, 0.0, 0.0], w, iters=6)
        r = cpd_translation(X, Y, t0=[0.1, 0.0, 0.0], w=w, max_iter=6, tol=0.0)
        assert r.iterations == 6 and not r.converged
        np.testing.assert_allclose(r.t, t_ref, atol=1e-12)
        assert r.sigma2 == pytest.approx(s2_ref, rel=1e-10)


def test_cpd_recovers_translation_exactly_without_noise():
    rng = np.random.default_rng(0)
    Y = wavy_ring(150) + rng.normal(0.0, 0.01, (150, 3))  # a noisy (irregular) 3D ring
    t_true = np.array([0.031, -0.017, 0.1])
    X = (Y + t_true)[rng.permutation(150)]
    r = cpd_translation(X, Y, tol=1e-12, max_iter=200)
    assert isinstance(r, CpdResult) and r.converged
    np.testing.assert_allclose(r.t, t_true, atol=1e-9)
    assert r.sigma2 < 1e-9
    # uniform-outlier term on, still exact
    r = cpd_translation(X, Y, w=0.1, tol=1e-12, max_iter=200)
    np.testing.assert_allclose(r.t, t_true, atol=1e-9)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cpd_noise_and_outliers_bounded(seed):
    """1000 noisy data points (5 mm), 5 % outliers, 100 centroids from another sampling."""
    rng = np.random.default_rng(seed)
    t_true = np.array([0.03, -0.02, 0.1])
    Y = wavy_ring(100)
    X = wavy_ring(1000, phase=rng.uniform()) + t_true + rng.normal(0.0, 0.005, (1000, 3))
    j = rng.choice(1000, 50, replace=False)
    X[j] = rng.uniform(-3.5, 3.5, (50, 3))
    robust = cpd_translation(X, Y, w=0.05)
    plain = cpd_translation(X, Y, w=0.0)
    err_robust = np.linalg.norm(robust.t - t_true)
    assert robust.converged
    # the GMM's own spread is the sampling's, h / 6 with h = ring length / N, and the noise
    # (gmm_resolution; 10 %: the uniform-offset model ignores the ring's curvature)
    length = perimeter(wavy_ring(10000))
    assert np.sqrt(robust.sigma2) == pytest.approx(np.hypot(length / 100 / 6, 0.005), rel=0.1)
    # no worse than the resolution of the 950 inliers' residuals (GMM spread and 5 mm noise)
    assert err_robust <= gmm_resolution(length, 100, 950, noise=0.005)
    # the outlier term is what makes it robust: without it the fit is worse
    assert np.linalg.norm(plain.t - t_true) > err_robust


def test_cpd_axis_holds_component():
    rng = np.random.default_rng(1)
    Y = wavy_ring(100)
    X = wavy_ring(1000, 0.3) + [0.02, 0.01, 0.1] + rng.normal(0.0, 0.002, (1000, 3))
    axis = np.array([0.0, 0.0, 2.0])  # normalised inside
    free = cpd_translation(X, Y)
    held = cpd_translation(X, Y, t0=[0.0, 0.0, 0.123], axis=axis)
    assert held.t[2] == pytest.approx(0.123, abs=1e-15)
    # the perpendicular part is re-estimated, close to the free fit
    np.testing.assert_allclose(held.t[:2], free.t[:2], atol=2e-3)


def test_cpd_rejects_bad_input():
    Y = wavy_ring(10)
    with pytest.raises(TunnelgraphError):
        cpd_translation(np.full((5, 3), np.nan), Y)
    with pytest.raises(TunnelgraphError):
        cpd_translation(Y, Y[:, :2])
    with pytest.raises(TunnelgraphError):
        cpd_translation(Y, Y, w=1.0)
    with pytest.raises(TunnelgraphError):
        cpd_translation(Y, Y, axis=[0.0, 0.0, 0.0])


# ---- subsampling, pairs ----------------------------------------------------------------------


def test_subsample_even_deterministic_and_stable():
    phi = 2.0 * np.pi * np.arange(1000) / 1000
    ring = np.column_stack([3 * np.cos(phi), 2 * np.sin(phi), np.full(1000, 0.4)])  # symmetric
    rng = np.random.default_rng(0)
    perm = rng.permutation(1000)
    idx = subsample_indices(ring[perm], 100)
    assert idx.shape == (100,) and len(set(idx.tolist())) == 100
    chosen = perm[idx]  # indices into the ordered ring
    assert np.all(np.diff(np.sort(chosen)) == 10)  # every 10th point: even along the ring
    np.testing.assert_array_equal(subsample_indices(ring[perm], 100), idx)  # deterministic
    # translated: the same points
    idx2 = subsample_indices(ring[perm] + [5.0, -2.0, 1.0], 100)
    np.testing.assert_array_equal(np.sort(perm[idx2]), np.sort(chosen))
    # tilted by a few degrees (pitch, yaw of the same camera): each pick moves by <= 1 point
    idx3 = subsample_indices(
        transform_points(make_pose(exp_so3([0.03, -0.05, 0.0]), 0), ring[perm]), 100
    )
    moved = np.abs(np.sort(perm[idx3]) - np.sort(chosen))
    assert np.all(np.minimum(moved, 1000 - moved) <= 1)
    # fewer points than asked: all of them, in ring order
    few = subsample(ring[:50], 100)
    assert few.shape == (50, 3)
    assert sorted(ring_order(ring[:50]).tolist()) == list(range(50))


def test_section_pairs_first_later_at_least_ell():
    x = np.array([0.0, 0.04, 0.08, 0.11, 0.11, 0.13, 0.25, 0.26])
    pos = np.column_stack([x, np.zeros_like(x), np.zeros_like(x)])
    pairs = section_pairs(pos, ell=0.1)
    expected = [(0, 3), (1, 6), (2, 6), (3, 6), (4, 6), (5, 6)]  # 6, 7 have none: skipped
    assert pairs.tolist() == [list(p) for p in expected]
    # hovering with lateral drift: distance, not chainage, decides
    pos = np.array([[0.0, 0, 0], [0.0, 0.05, 0], [0.0, 0.12, 0], [0.0, 0.0, 0]])
    assert section_pairs(pos, 0.1).tolist() == [[0, 2], [2, 3]]  # 1 has none
    assert section_pairs(pos[:1], 0.1).shape == (0, 2)
    with pytest.raises(TunnelgraphError):
        section_pairs(np.full((3, 3), np.nan))


# ---- k-NN filter, means ----------------------------------------------------------------------


def _cluster(rng, n, spread_rad):
    d = np.tile(Z, (n, 1)) + np.column_stack([rng.normal(0, spread_rad, (n, 2)), np.zeros(n)])
    return d / np.linalg.norm(d, axis=1)[:, None]


def test_knn_removes_isolated_drift_directions():
    rng = np.random.default_rng(0)
    good = _cluster(rng, 40, np.radians(0.2))
    # drift while hovering: the registration camera moved ~ell towards a wall, d points sideways
    bad = np.array([[1.0, 0.0, 0.3], [-0.2, 1.0, 0.1], [0.7, -0.7, 0.4]])
    d = np.vstack([good[:20], bad[:1], good[20:30], bad[1:], good[30:]]) * 0.1  # lengths ignored
    inl = knn_inliers(d, k=3, max_angle=0.3)
    is_bad = np.zeros(len(d), bool)
    is_bad[[20, 31, 32]] = True
    np.testing.assert_array_equal(inl, ~is_bad)
    m = mean_direction(d, inl)
    assert angles_to_mean(m[None], Z)[0] < np.radians(0.1)
    assert angles_to_mean(mean_direction(d)[None], Z)[0] > np.radians(1)  # unfiltered: pulled


def test_knn_small_sets_and_cluster_limitation():
    rng = np.random.default_rng(1)
    assert knn_inliers(np.array([[0.0, 0, 1], [1.0, 0, 0], [0, 1.0, 0]]), k=3).all()
    assert knn_inliers(np.zeros((0, 3))).shape == (0,)
    # documented limitation: k + 1 mutually similar outliers support each other
    good = _cluster(rng, 20, np.radians(0.2))
    bad = _cluster(rng, 4, np.radians(0.5)) @ rot_y(np.radians(40)).T
    inl = knn_inliers(np.vstack([good, bad]), k=3)
    assert inl.all()


def test_angles_to_mean_precise_at_small_angles():
    d = np.array([[1e-7, 0.0, 1.0], [0.0, 0.0, 5.0], [0.0, 1.0, 0.0]])
    a = angles_to_mean(d, 3 * Z)
    np.testing.assert_allclose(a, [1e-7, 0.0, np.pi / 2], rtol=1e-9, atol=1e-15)
    with pytest.raises(TunnelgraphError):
        mean_direction(d, np.zeros(3, bool))


# ---- straight tunnel: d follows the axis -----------------------------------------------------


def test_straight_tunnel_d_parallel_to_axis_despite_wander():
    p_y, wTp = straight_run(np.arange(0.0, 1.0, 0.02))
    assert np.ptp(wTp[:, 0, 3]) > 0.09  # the camera does wander
    cd = cycle_directions(p_y, wTp, None, DENSE)
    assert cd.n >= 40 and cd.converged.all()
    assert np.max(angles_to_mean(cd.d, Z)) < 1e-6
    # axial component = axial distance of the two placed (oblique) ring planes
    n = wTp[0, :3, 2]
    o = wTp[:, :3, 3]
    expect = (o[cd.pairs[:, 1]] - o[cd.pairs[:, 0]]) @ n / n[2]
    np.testing.assert_allclose(cd.t[:, 2], expect, atol=1e-9)


def test_straight_tunnel_paper_settings_bias_is_constant():
    """M = 1000, N = 100: the sparse GMM is biased by the sampling, not by the camera wander."""
    p_y, wTp = straight_run(np.arange(0.0, 0.5, 0.02), n_pts=1000)
    cd = cycle_directions(p_y, wTp, None, DirectionSettings())
    assert cd.converged.all()
    lateral = cd.t[:, :2]
    np.testing.assert_allclose(lateral, np.tile(lateral[0], (cd.n, 1)), atol=1e-9)
    # the GMM's spread is set by the centroid spacing h = ring length / N: sigma = h / 6
    # (gmm_resolution; 10 %: the uniform-offset model ignores the ring's corners and curvature)
    length = perimeter(horseshoe(1000))
    assert np.sqrt(cd.sigma2) == pytest.approx(np.full(cd.n, length / 100 / 6), rel=0.1)
    # the bias (there may be none) is no worse than the resolution of M residuals of that spread
    assert np.linalg.norm(lateral[0]) <= gmm_resolution(length, 100, 1000, axes=2)


@pytest.mark.parametrize(
    ("axis", "lateral_expected"),
    [((0.0, 0.0, 1.0), True), ((1.0, 0.0, 0.0), False), ((0.0, 1.0, 0.0), False)],
    ids=["roll", "pitch", "yaw"],
)
def test_rotation_error_of_one_section(axis, lateral_expected):
    """A 0.5 deg rotation error of one section, about its camera centre.

    Roll (about the tunnel axis) moves the placed ring sideways by ~ theta x (c - o), c the ring
    centroid, o the camera: d tilts. Pitch and yaw only move it along the axis (lever arm), which
    changes the length of d, not its direction: the axial component repeats the placement.
    """
    p_y, wTp = straight_run(np.arange(0.0, 1.0, 0.02))
    base = cycle_directions(p_y, wTp, None, DENSE)
    s = 20
    dR = exp_so3(np.radians(0.5) * np.asarray(axis))
    bad = wTp.copy()
    bad[s, :3, :3] = dR @ wTp[s, :3, :3]
    cd = cycle_directions(p_y, bad, None, DENSE)
    c = transform_points(wTp[s], p_y[s]).mean(axis=0)
    shift = (dR - np.eye(3)) @ (c - wTp[s, :3, 3])  # first-order displacement of the ring
    hit = np.nonzero((cd.pairs == s).any(axis=1))[0]
    assert hit.size >= 2
    for i in hit:
        sign = 1.0 if cd.pairs[i, 1] == s else -1.0
        dt = cd.t[i] - base.t[i]
        tilt = angles_to_mean(cd.d[i : i + 1], Z)[0]
        if lateral_expected:
            # CPD on the horseshoe: ~9 % more than the centroid lever arm predicts
            lat, pred = dt[:2], sign * shift[:2]
            assert np.linalg.norm(lat) == pytest.approx(np.linalg.norm(pred), rel=0.15)
            assert angles_to_mean(np.append(lat, 0)[None], np.append(pred, 0))[0] < np.radians(3)
            assert tilt == pytest.approx(np.linalg.norm(pred) / np.linalg.norm(cd.t[i]), rel=0.15)
            assert np.degrees(tilt) > 0.8
        else:
            # exactly the placement's change, mostly axial
            np.testing.assert_allclose(dt, sign * shift, atol=1e-7)
            assert abs(dt[2]) > 5 * np.linalg.norm(dt[:2])
            assert np.degrees(tilt) < 0.02
    untouched = ~(base.pairs == s).any(axis=1)
    np.testing.assert_allclose(cd.t[untouched], base.t[untouched], atol=1e-12)


# ---- joints ----------------------------------------------------------------------------------


def _two_cycles(n_pts: int = 200):
    """Cycles c-1 (z 0..2 m, Q_{c-1} = W) and c (z 2..4 m) sharing the joint pose."""
    p_prev, wTp_prev = straight_run(np.arange(0.0, 2.0001, 0.02), n_pts)
    p_next, wTp_next = straight_run(np.arange(2.0, 4.0001, 0.02), n_pts)
    np.testing.assert_allclose(wTp_prev[-1], wTp_next[0], atol=1e-12)  # hand-off
    wTq = make_pose(exp_so3([0.012, -0.008, 0.004]), [0.3, 0.1, 2.4])  # Q_c in W
    return p_prev, wTp_prev, p_next, invert_pose(wTq) @ wTp_next, wTq


def test_joint_directions_recover_known_rotation():
    p_prev, qTp_prev, p_next, qTp_next, wTq = _two_cycles()
    jd = joint_directions(p_prev, qTp_prev, None, p_next, qTp_next, None, DENSE)
    assert jd.ok_end and jd.ok_begin
    assert jd.inlier_end.all() and jd.inlier_begin.all()
    # windows: within L = 1 m of the joint section, pairs in frame order
    pos_prev, pos_next = qTp_prev[:, :3, 3], qTp_next[:, :3, 3]
    assert np.all(np.linalg.norm(pos_prev[jd.pairs_end] - pos_prev[-1], axis=2) <= 1.0)
    assert np.all(np.linalg.norm(pos_next[jd.pairs_begin] - pos_next[0], axis=2) <= 1.0)
    assert jd.pairs_end.shape[0] >= 40 and jd.pairs_begin.shape[0] >= 40
    assert np.all(jd.pairs_end[:, 1] > jd.pairs_end[:, 0])
    # each mean in its own cycle frame: the tunnel axis seen from Q_{c-1} (= W) and from Q_c
    qRw = wTq[:3, :3].T
    assert angles_to_mean(jd.mean_end[None], Z)[0] < 1e-6
    assert angles_to_mean(jd.mean_begin[None], qRw @ Z)[0] < 1e-6
    expected = angles_to_mean((qRw @ Z)[None], Z)[0]  # tilt of the axis by the rotation
    assert jd.angle == pytest.approx(expected, abs=1e-6)
    assert expected > np.radians(0.5)
    # mapped into one frame, the two means agree
    mapped = wTq[:3, :3] @ jd.mean_begin
    assert angles_to_mean(mapped[None], jd.mean_end)[0] < 1e-6


def test_joint_directions_paper_settings_bias_cancels():
    """With M = 1000, N = 100 each d may carry a sampling bias e of the sparse GMM. The rings
    are the same lining points seen at the same attitude on both sides of the joint, so e is
    one vector of W for every pair (test_straight_tunnel_paper_settings_bias_is_constant): each
    d is (a_i z + e) / |a_i z + e| with a_i the pair's axial placement, and the two means can
    differ only through their pairs' a_i. Predicted exactly from that model, both means must
    match it to the CPD's step tolerance, and e must stay within the sampling's resolution."""
    p_prev, qTp_prev, p_next, qTp_next, wTq = _two_cycles(n_pts=1000)
    keep_prev = np.arange(len(p_prev)) >= len(p_prev) - 52  # only the windows matter
    keep_next = np.arange(len(p_next)) < 52
    cfg = DirectionSettings()
    jd = joint_directions(p_prev, qTp_prev, keep_prev, p_next, qTp_next, keep_next, cfg)
    assert jd.ok_end and jd.ok_begin and jd.inlier_end.all() and jd.inlier_begin.all()
    # e, in W, from one pair of the same rings
    cd = cycle_directions(p_prev[:6], qTp_prev[:6], None, cfg)
    n = qTp_prev[0, :3, 2]  # laser-plane normal, W (constant attitude)

    def axial(wTp, pairs):  # axial distance of the two placed (oblique) ring planes, m
        o = wTp[:, :3, 3]
        return (o[pairs[:, 1]] - o[pairs[:, 0]]) @ n / n[2]

    e = cd.t[0] - axial(qTp_prev, cd.pairs[:1])[0] * Z
    assert np.linalg.norm(e[:2]) <= gmm_resolution(perimeter(horseshoe(1000)), 100, 1000, axes=2)

    def predicted(wTp, pairs):  # the mean of the modelled unit d, W
        d = axial(wTp, pairs)[:, None] * Z + e
        return mean_direction(d)

    pred_end = predicted(qTp_prev, jd.pairs_end)
    pred_begin = predicted(wTq @ qTp_next, jd.pairs_begin)
    # rad: CPD stops at a step <= tol_m; converging at a rate <= 0.9 per iteration it is then
    # within 9 tol_m of its fixed point, on a d of length ~ell
    tol = 10 * cfg.tol_m / cfg.ell_m
    assert angles_to_mean(jd.mean_end[None], pred_end)[0] < tol
    mapped = wTq[:3, :3] @ jd.mean_begin
    assert angles_to_mean(mapped[None], pred_begin)[0] < tol
    # hence the joint angle is the model's: the bias cancels but for the a_i of the two windows
    got = angles_to_mean(mapped[None], jd.mean_end)[0]
    assert got == pytest.approx(angles_to_mean(pred_begin[None], pred_end)[0], abs=2 * tol)


def test_joint_window_too_few_pairs_is_flagged(caplog):
    p_prev, qTp_prev, p_next, qTp_next, _ = _two_cycles()
    valid_next = np.zeros(len(p_next), bool)
    valid_next[:4] = True  # 6 cm of travel: no pair at ell = 0.1 m
    with caplog.at_level(logging.WARNING, logger="tunnelgraph.frontend.direction"):
        jd = joint_directions(p_prev, qTp_prev, None, p_next, qTp_next, valid_next, DENSE)
    assert jd.ok_end and not jd.ok_begin
    assert jd.d_begin.shape == (0, 3) and jd.pairs_begin.shape == (0, 2)
    assert np.all(np.isnan(jd.mean_begin))
    assert "no mean direction" in caplog.text


def test_cycle_input_validation_and_mask():
    p_y, wTp = straight_run(np.arange(0.0, 0.5, 0.02))
    valid = np.ones(len(p_y), bool)
    valid[5] = False
    p_bad = list(p_y)
    p_bad[5] = np.full((200, 3), np.nan)  # invalid sections may hold anything
    cd = cycle_directions(p_bad, wTp, valid, DENSE)
    assert not (cd.pairs == 5).any()
    p_bad[6] = np.full((200, 3), np.nan)
    with pytest.raises(TunnelgraphError, match="NaN"):
        cycle_directions(p_bad, wTp, valid, DENSE)
    with pytest.raises(TunnelgraphError, match="fewer than 2"):
        cycle_directions(p_y, wTp, np.eye(len(p_y), dtype=bool)[0], DENSE)
    with pytest.raises(TunnelgraphError):
        cycle_directions(p_y, wTp[:-1], None, DENSE)


def test_window_statistics_match_restricted_run():
    p_y, wTp = straight_run(np.arange(0.0, 2.0, 0.023))
    pos, valid = wTp[:, :3, 3], np.ones(len(p_y), bool)
    cd = cycle_directions(p_y, wTp, valid, DENSE)
    for at in ("begin", "end"):
        win = window_sections(pos, valid, 1.0, at)
        restricted = cycle_directions(p_y, wTp, valid, DENSE, sections=win)
        sel = np.isin(cd.pairs, win).all(axis=1)
        np.testing.assert_array_equal(restricted.pairs, cd.pairs[sel])
        np.testing.assert_allclose(restricted.t, cd.t[sel], atol=1e-12)
        ang = window_inlier_angles(cd, win)
        assert ang.shape == (sel.sum(),) and np.all(ang < 1e-6)
    begin = window_sections(pos, valid, 1.0, "begin")
    assert begin[0] == 0 and np.linalg.norm(pos[begin[-1]] - pos[0]) <= 1.0
    assert np.linalg.norm(pos[begin[-1] + 1] - pos[0]) > 1.0


def test_along_track_pairs_ignore_lateral_jitter():
    """Straight-line distances of noisy positions reach ell before the camera has advanced
    ell; along the line of travel they do not."""
    rng = np.random.default_rng(5)
    x = np.arange(0.0, 1.0, 0.01)
    pos = np.stack([x, rng.normal(0, 0.03, x.size), rng.normal(0, 0.03, x.size)], axis=1)
    axis = travel_axis(pos)
    assert np.degrees(np.arccos(axis @ [1.0, 0.0, 0.0])) < 3.0
    adv = lambda p: pos[p[:, 1], 0] - pos[p[:, 0], 0]  # noqa: E731
    eu = section_pairs(pos, 0.1)
    al = section_pairs(pos, 0.1, along=[1.0, 0.0, 0.0])
    assert np.median(adv(eu)) <= 0.08 and adv(eu).min() < 0.03  # jitter counts as advance
    assert np.all(adv(al) >= 0.1 - 1e-12) and np.all(adv(al) < 0.12)
    with pytest.raises(TunnelgraphError):
        section_pairs(pos, 0.1, along=[0.0, 0.0, 0.0])
    with pytest.raises(TunnelgraphError):
        travel_axis(pos[:1])
