"""The sequential correction (eq. 1, 3, 9, 10) on constructed cases with known answers."""

import numpy as np
import pytest

from tunnelgraph import geometry as geo
from tunnelgraph.backend.sequential import (
    SequentialSettings,
    adjust_joint,
    chain,
    rodrigues_align,
    solve_none,
    solve_sequential,
)
from tunnelgraph.errors import TunnelgraphError
from tunnelgraph.records import CycleInfo, DirectionWindow, FrontendResult
from tunnelgraph.rings import knn_inliers, mean_direction

AXIS = np.array([1.0, 0.0, 0.0])  # tunnel axis in the world (= true Q_1)
wRp = geo.rot_y(np.pi / 2)  # P's z (laser-plane normal) along the tunnel axis


def ring(n: int = 720, radius: float = 4.0, ahead: float = 0.45) -> np.ndarray:
    """A circular laser ring in P (plane z = ahead), a little elliptic so it has a shape."""
    a = 2 * np.pi * np.arange(n) / n
    return np.stack([radius * np.cos(a), 0.8 * radius * np.sin(a), np.full(n, ahead)], axis=1)


def result(qTp: np.ndarray, section: np.ndarray) -> FrontendResult:
    F = qTp.shape[0]
    pts = np.tile(section.astype(np.float32), (F, 1))
    off = np.arange(F + 1, dtype=np.int64) * section.shape[0]
    return FrontendResult(
        pts,
        np.zeros(pts.shape[0], np.float32),
        off,
        qTp,
        np.tile(np.eye(6) * 1e-6, (F, 1, 1)),
        np.zeros(F, np.int8),
        np.full(F, 400, np.int32),
        np.full(F, 400, np.int32),
        np.full(F, 0.5, np.float32),
        np.full(F, 5, np.int32),
        np.ones(F, np.float32),
    )


def window(cycle: int, side: str, mean: np.ndarray) -> DirectionWindow:
    m = mean / np.linalg.norm(mean)
    return DirectionWindow(
        cycle, side, np.zeros((1, 2), np.int64), m[None], 0.1 * m[None], np.ones(1, bool), m
    )


def survey_case(bend_deg: float = 1.5, bend_axis=(1.0, 0.0, 0.0)):
    """Two cycles of 10 sections, 0.1 m apart; cycle 2's first registration is off by a
    rotation about its ring's centre (the weakly observed tilt of a far registration),
    bend_axis in P coordinates (P's z is the travel direction).

    Returns (truth wTp, true Q_1 <- Q_2, result with the bent registration, windows, cycles).
    """
    F = 20
    x = np.r_[np.arange(10) * 0.1, 0.9 + np.arange(10) * 0.1]  # frame 9 and 10: same pose
    wTp = np.stack(
        [
            geo.make_pose(wRp @ geo.rot_z(0.01 * k), [xi, 0.05 * np.sin(k), 0.0])
            for k, xi in enumerate(x)
        ]
    )
    wTp[10] = wTp[9]
    wTq = [np.eye(4), geo.make_pose(geo.rot_z(0.04) @ geo.rot_x(-0.02), [6.0, 0.3, 0.2])]
    cyc = np.r_[np.zeros(10, int), np.ones(10, int)]
    qTp = np.stack([geo.invert_pose(wTq[cyc[i]]) @ wTp[i] for i in range(F)])
    sec = ring()
    g = sec.mean(axis=0)
    E = geo.exp_so3(np.radians(bend_deg) * np.asarray(bend_axis) / np.linalg.norm(bend_axis))
    G = geo.make_pose(np.eye(3), g) @ geo.make_pose(E, [0, 0, 0]) @ geo.make_pose(np.eye(3), -g)
    qTp[10] = qTp[10] @ G
    cycles = (CycleInfo(1, 0, 9), CycleInfo(2, 10, 19))
    wins = (
        window(1, "begin", AXIS),
        window(1, "end", AXIS),
        window(2, "begin", wTq[1][:3, :3].T @ AXIS),  # the true direction, in Q_2
        window(2, "end", wTq[1][:3, :3].T @ AXIS),
    )
    return wTp, wTq[1], result(qTp, sec), wins, cycles


def test_rodrigues_align_maps_a_onto_b_about_their_normal():
    a, b = np.array([1.0, 0.2, -0.1]), np.array([0.9, -0.3, 0.4])
    R, axis, angle = rodrigues_align(a, b)
    assert np.allclose(R @ (a / np.linalg.norm(a)), b / np.linalg.norm(b), atol=1e-12)
    assert abs(axis @ a) < 1e-12 and abs(axis @ b) < 1e-12
    assert np.isclose(angle, np.arccos(a @ b / np.linalg.norm(a) / np.linalg.norm(b)))
    R0, _, ang0 = rodrigues_align(a, 2 * a)
    assert ang0 == 0.0 and np.array_equal(R0, np.eye(3))
    with pytest.raises(TunnelgraphError, match="opposite"):
        rodrigues_align(a, -a)


def test_chaining_gives_the_joint_sections_one_pose():
    _, _, res, _, cycles = survey_case()
    rel, frames = chain(res.qTp, res.ok, cycles)
    assert frames == [(9, 10)]
    assert np.allclose(rel[1] @ res.qTp[10], res.qTp[9], atol=1e-12)


def test_eq9_removes_a_known_bend_about_the_cycle_origin_exactly():
    """A rotation error of Q_{c-1} <- Q_c about Q_c's origin, perpendicular to the travel
    direction, is undone exactly by eq. 9 alone (no translation fix needed)."""
    true = geo.make_pose(geo.rot_z(0.3) @ geo.rot_x(0.1), [6.0, 0.4, -0.2])
    d_world = np.array([0.98, 0.1, 0.05])
    d_end, d_begin = d_world, true[:3, :3].T @ d_world  # in Q_{c-1} and in Q_c
    axis = np.cross(d_world, [0.0, 0.0, 1.0])
    bent = true.copy()
    bent[:3, :3] = geo.exp_so3(np.radians(2.0) * axis / np.linalg.norm(axis)) @ true[:3, :3]
    fixed, _, angle, fix = adjust_joint(
        bent, d_end, d_begin, settings=SequentialSettings(joint_translation="none")
    )
    assert np.isclose(np.degrees(angle), 2.0, atol=1e-9)
    assert np.allclose(fixed, true, atol=1e-12) and not fix.any()


def test_sequential_straightens_a_bent_joint_and_none_does_not():
    wTp, q1Tq2, res, wins, cycles = survey_case(bend_deg=1.5)
    none = solve_none(res, cycles)
    seq = solve_sequential(res, wins, cycles)
    err = {}
    for name, sol in (("none", none), ("seq", seq)):
        d = geo.invert_pose(wTp[sol.frames]) @ sol.poses
        far = sol.frames == 19
        err[name] = (
            np.linalg.norm(d[far][0, :3, 3]),
            np.degrees(geo.rotation_angle(sol.cycle_poses[1][:3, :3].T @ q1Tq2[:3, :3])),
        )
    assert err["none"][1] > 1.4 and err["none"][0] > 0.01  # the bend is there
    assert err["seq"][1] < 1e-9  # rotation restored exactly
    assert err["seq"][0] < 1e-3  # translation by the joint 3D-3D registration, to < 1 mm
    j = seq.joints[0]
    assert j.adjusted and np.isclose(j.rotation_deg, 1.5, atol=1e-6)


def test_a_bend_about_the_travel_direction_is_not_observable():
    """Eq. 9 only sees rotations that turn the travel direction; a roll error stays."""
    wTp, q1Tq2, res, wins, cycles = survey_case(bend_deg=1.0, bend_axis=wRp.T @ AXIS)
    seq = solve_sequential(res, wins, cycles)
    assert seq.joints[0].rotation_deg < 1e-6
    ang = np.degrees(geo.rotation_angle(seq.cycle_poses[1][:3, :3].T @ q1Tq2[:3, :3]))
    assert np.isclose(ang, 1.0, atol=1e-6)


def test_switches_and_missing_windows():
    _, _, res, wins, cycles = survey_case()
    none = solve_none(res, cycles)
    off = solve_sequential(res, wins, cycles, SequentialSettings(pose_adjustment=False))
    assert np.array_equal(off.poses, none.poses) and not off.joints[0].adjusted
    partial = tuple(w for w in wins if not (w.cycle == 2 and w.side == "begin"))
    miss = solve_sequential(res, partial, cycles)
    assert not miss.joints[0].adjusted and "no mean direction" in miss.joints[0].note
    assert np.array_equal(miss.poses, none.poses)


def test_a_cycle_without_any_registration_is_a_clear_error():
    _, _, res, _, cycles = survey_case()
    status = res.status.copy()
    status[10:] = 2
    bad = FrontendResult(**{**res.__dict__, "status": status})
    with pytest.raises(TunnelgraphError, match="cycle 2 has no usable registration"):
        solve_none(bad, cycles)


def _noisy_window(cycle: int, side: str, axis_q: np.ndarray, rng, k: int = 40, sigma_deg=0.3):
    """A joint window of k ell-pair directions: the true travel direction `axis_q` (in Q_c)
    tilted by isotropic angular noise of sigma_deg per axis, k-NN filtered and averaged as the
    front-end does (rings.knn_inliers, rings.mean_direction)."""
    u = axis_q / np.linalg.norm(axis_q)
    e1 = np.cross(u, [0.0, 0.0, 1.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    tilt = rng.normal(0.0, np.radians(sigma_deg), (k, 2))
    d = u + tilt[:, :1] * e1 + tilt[:, 1:] * e2
    d /= np.linalg.norm(d, axis=1)[:, None]
    inl = knn_inliers(d)
    return DirectionWindow(
        cycle, side, np.zeros((k, 2), np.int64), d, 0.1 * d, inl, mean_direction(d, inl)
    )


def test_sequential_beats_chaining_by_what_its_mean_directions_allow():
    """Three cycles of 31 sections 0.1 m apart on a straight line (constant attitude), exact
    rings of 100 points, centrally symmetric about their centre g. Fault injection into the
    measurements (allowed for back-end tests): the first registration of cycle 2 is turned by
    theta = 1.5 deg about g, across the travel direction, so chaining bends joint 1-2 by theta;
    joint 2-3 is chained exactly. Each mean direction d_bar averages 40 directions with 0.3 deg
    noise each, so it is off the true axis by some eps (computed, ~0.05 deg) << theta.

    What the construction implies:
    - none: every later section is turned by theta about g, displaced by 2 sin(theta/2) D at
      distance D from the rotation axis through g;
    - sequential: eq. 9 maps d_begin onto d_end, so the corrected rotation tilts the travel
      axis by at most eps_sum = eps_end + eps_begin (triangle inequality); its roll about the
      axis is second order, <= 2 theta eps_sum (BCH: the correction's axis is perpendicular to
      d_end, and a x b / 2 with |a + b| <= eps_sum), plus theta^3 for higher orders. At joint
      2-3 the chaining is exact and the correction is one rotation by <= its eps_sum. The
      translation fix registers two centrally symmetric rings: the CPD likelihood is symmetric
      about the centroid offset, so the fix puts the joint ring's centre back on the true one
      and the remaining error is a rotation about that centre (1e-6 m: CPD step tolerance and
      float32 points). A section of cycle 2 errs by <= rot_2 |c - g|, of cycle 3 by
      <= rot_2 |c - g| + rot_23 |c - g_23|.
    """
    rng = np.random.default_rng(11)
    n_per, step, theta = 31, 0.1, np.radians(1.5)
    x = np.concatenate([c * (n_per - 1) * step + np.arange(n_per) * step for c in range(3)])
    F = x.size  # the last section of a cycle and the first of the next share one pose
    wTp = np.stack([geo.make_pose(wRp, [xi, 0.0, 0.0]) for xi in x])
    wTq = [
        np.eye(4),
        geo.make_pose(geo.rot_z(0.04) @ geo.rot_x(-0.02), [3.2, 0.3, 0.2]),
        geo.make_pose(geo.rot_y(-0.03) @ geo.rot_z(0.02), [6.1, -0.2, 0.1]),
    ]
    cyc = np.repeat(np.arange(3), n_per)
    qTp = np.stack([geo.invert_pose(wTq[cyc[i]]) @ wTp[i] for i in range(F)])
    sec = ring(n=100)
    g = sec.mean(axis=0)  # ring centre in P
    b = n_per  # first section of cycle 2: the faulty registration
    E = geo.exp_so3(theta * np.array([0.0, 1.0, 0.0]))  # about P's y, across P's z (travel)
    qTp[b] = qTp[b] @ geo.make_pose(E, g - E @ g)  # turned by theta about g
    res = result(qTp, sec)
    cycles = tuple(CycleInfo(c + 1, c * n_per, (c + 1) * n_per - 1) for c in range(3))
    wins = tuple(
        _noisy_window(c + 1, side, wTq[c][:3, :3].T @ AXIS, rng)
        for c in range(3)
        for side in ("begin", "end")
    )
    eps = {
        (w.cycle, w.side): float(
            np.arccos(np.clip(w.mean @ (wTq[w.cycle - 1][:3, :3].T @ AXIS), -1.0, 1.0))
        )
        for w in wins
    }
    eps12 = eps[(1, "end")] + eps[(2, "begin")]
    eps23 = eps[(2, "end")] + eps[(3, "begin")]
    assert eps12 < 0.1 * theta  # the construction: d_bar is much better than the chaining
    rot_2 = eps12 * (1.0 + 2.0 * theta) + theta**3
    rot_23 = eps23
    none = solve_none(res, cycles)
    seq = solve_sequential(res, wins, cycles)
    g_w = geo.transform_points(wTp[b], g[None])[0]  # centre of the bend, world
    g23_w = geo.transform_points(wTp[2 * n_per], g[None])[0]  # joint 2-3 ring centre, world
    axis_w = wTp[b, :3, :3] @ [0.0, 1.0, 0.0]  # the bend's axis, world
    for sol in (none, seq):
        assert np.array_equal(sol.frames, np.arange(F))
    later = np.arange(F)[(cyc >= 1) & (np.arange(F) != b)]  # cycles 2, 3 without b
    c_true = wTp[later, :3, 3]
    r = c_true - g_w
    lever = np.linalg.norm(r - np.outer(r @ axis_w, axis_w), axis=1)  # distance to the axis
    err_none = np.linalg.norm(none.poses[later, :3, 3] - c_true, axis=1)
    err_seq = np.linalg.norm(seq.poses[later, :3, 3] - c_true, axis=1)
    np.testing.assert_allclose(err_none, 2 * np.sin(theta / 2) * lever, rtol=1e-6, atol=1e-9)
    for c, bound in ((2, rot_2), (3, rot_2 + rot_23)):
        R_err = none.cycle_poses[c - 1][:3, :3].T @ wTq[c - 1][:3, :3]
        assert geo.rotation_angle(R_err) == pytest.approx(theta, abs=1e-9)
        R_err = seq.cycle_poses[c - 1][:3, :3].T @ wTq[c - 1][:3, :3]
        assert geo.rotation_angle(R_err) <= bound
    in3 = cyc[later] == 2
    bound_pos = rot_2 * np.linalg.norm(r, axis=1) + 1e-6
    bound_pos[in3] += rot_23 * np.linalg.norm(c_true[in3] - g23_w, axis=1)
    assert np.all(err_seq <= bound_pos)
    # the improvement this implies where the bend has a lever: chaining's error minus the bound
    far = lever > 1.0
    assert np.all(bound_pos[far] < 0.25 * err_none[far])  # i.e. at least 3/4 of it removed
