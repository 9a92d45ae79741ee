"""The non-linear joint direction (`solve.sequential.joint_direction: arc`) on constructed
windows whose travel directions are sampled exactly from a circular arc."""

import numpy as np
import pytest
from pydantic import ValidationError
from test_sequential import result as section_result  # the records builder of its cases

from tunnelgraph import geometry as geo
from tunnelgraph.backend.sequential import (
    SequentialSettings,
    arc_basis,
    arc_joint_direction,
    fit_arc,
    heading_pitch,
    solve_sequential,
    window_direction,
)
from tunnelgraph.config import SequentialConfig
from tunnelgraph.records import CycleInfo, DirectionWindow, FrontendResult

STEP = 0.01  # m between sections
ELL = 10  # sections per ell-pair (0.1 m, the paper's ell)
L = 1.0  # m, window length (the paper's L)
N = 150  # sections per cycle (1.5 m)


def arc_path(kappa: float, u: np.ndarray, heading0: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """(positions (K, 3), unit tangents (K, 3)) in Q_1 of a level circular arc (in the x-z plane,
    about the y axis; kappa 1/m, + turns towards +x) at arc lengths u (m) from the joint."""
    psi = heading0 + kappa * u
    tangent = np.stack([np.sin(psi), np.zeros_like(u), np.cos(psi)], axis=1)
    if abs(kappa) < 1e-12:
        pos = u[:, None] * tangent[0]
    else:
        pos = np.stack(
            [
                (np.cos(heading0) - np.cos(psi)) / kappa,
                np.zeros_like(u),
                (np.sin(psi) - np.sin(heading0)) / kappa,
            ],
            axis=1,
        )
    return pos + np.array([0.3, -0.2, 2.0]), tangent


def windows_of(cycle: int, side: str, qTp: np.ndarray, first: int) -> DirectionWindow:
    """The pairs (i, i + ELL) lying wholly in the first / last L of a cycle's N sections, each d
    the unit chord of its two sections (= the arc's tangent at the pair's midpoint)."""
    k = int(round(L / STEP)) + 1  # sections spanning L
    starts = np.arange(0, k - ELL) if side == "begin" else np.arange(N - k, N - ELL)
    frames = np.stack([first + starts, first + starts + ELL], axis=1)
    t = qTp[frames[:, 1], :3, 3] - qTp[frames[:, 0], :3, 3]
    d = t / np.linalg.norm(t, axis=1, keepdims=True)
    mean = d.sum(axis=0) / np.linalg.norm(d.sum(axis=0))
    return DirectionWindow(cycle, side, frames, d, t, np.ones(len(d), bool), mean)


def result(qTp: np.ndarray) -> FrontendResult:
    """Registrations qTp of a four-point section (the back-end reads only poses and points)."""
    square = np.array([[1, 0, 0.4], [0, 1, 0.4], [-1, 0, 0.4], [0, -1, 0.4]])
    return section_result(qTp, square)


def two_cycles(kappa: float, joint_error_deg: float = 0.0):
    """Two cycles of N sections on one arc, the joint at arc length 0 (cycle 1's last section and
    cycle 2's first share one pose). Q_2 is yawed and pitched against Q_1 (level registration
    cameras: their x axes horizontal). With joint_error_deg, cycle 2's first registration is
    off by a rotation about its own origin, about an axis normal to the travel direction.

    Returns (result, windows, cycles, true Q_1 <- Q_2)."""
    u = np.r_[(np.arange(N) - (N - 1)) * STEP, np.arange(N) * STEP]
    pos, tan = arc_path(kappa, u)
    side = np.cross(tan, [0.0, 1.0, 0.0])
    wTp = np.stack(
        [
            geo.make_pose(np.stack([s, [0, 1, 0], t], axis=1), p)
            for s, t, p in zip(side, tan, pos, strict=True)
        ]
    )
    Q1TQ2 = geo.make_pose(geo.rot_y(0.05) @ geo.rot_x(-0.03), [0.2, 0.1, 1.5])
    qTp = wTp.copy()
    qTp[N:] = geo.invert_pose(Q1TQ2) @ wTp[N:]
    if joint_error_deg:
        axis = np.cross(tan[N], [0.0, 1.0, 0.0]) + [0.0, 0.5, 0.0]  # normal to travel, in Q_1
        axis_p = wTp[N, :3, :3].T @ (axis / np.linalg.norm(axis))  # the same in P
        qTp[N] = qTp[N] @ geo.make_pose(
            geo.exp_so3(np.radians(joint_error_deg) * axis_p), [0, 0, 0]
        )
    wins = (
        windows_of(1, "begin", qTp, 0),
        windows_of(1, "end", qTp, 0),
        windows_of(2, "begin", qTp, N),
        windows_of(2, "end", qTp, N),
    )
    return result(qTp), wins, (CycleInfo(1, 0, N - 1), CycleInfo(2, N, 2 * N - 1)), Q1TQ2


def rotation_error_deg(A: np.ndarray, B: np.ndarray) -> float:
    return float(np.degrees(geo.rotation_angle(A[:3, :3].T @ B[:3, :3])))


def solve(res, wins, cycles, mode: str):
    cfg = SequentialSettings(joint_translation="none", joint_direction=mode)
    return solve_sequential(res, wins, cycles, cfg)


# the analytic bias of the mean reading: the window means sit L/2 before and after the joint
# (pair midpoints spread uniformly over [ell/2, L - ell/2] from it), so they differ by kappa L
RADII = [50.0, 150.0, -150.0, 300.0, -600.0]


@pytest.mark.parametrize("radius", RADII)
def test_arc_reads_the_tangent_at_the_joint_section(radius):
    kappa = 1.0 / radius
    res, wins, _, _ = two_cycles(kappa)
    _, tan = arc_path(kappa, np.array([0.0]))
    d, fit = arc_joint_direction(wins[1], res.qTp, N - 1)
    assert fit is not None and fit.n == len(wins[1].d)
    assert np.degrees(np.arccos(min(1.0, d @ tan[0]))) < 1e-5
    assert fit.kappa_a == pytest.approx(kappa, rel=1e-4)  # heading rate = the curvature
    assert abs(fit.kappa_b) < 1e-9 and fit.rms_rad < 1e-6  # a level arc: pitch constant
    # the window's mean is the tangent L/2 before the joint, not at it
    mean_off = np.degrees(np.arccos(min(1.0, wins[1].mean @ tan[0])))
    assert mean_off == pytest.approx(np.degrees(abs(kappa) * L / 2), rel=1e-3)


@pytest.mark.parametrize("radius", RADII)
def test_exact_chaining_arc_corrects_nothing_mean_bends_by_kappa_L(radius):
    kappa = 1.0 / radius
    res, wins, cycles, Q1TQ2 = two_cycles(kappa)
    arc = solve(res, wins, cycles, "arc")
    mean = solve(res, wins, cycles, "mean")
    assert arc.joints[0].adjusted and mean.joints[0].adjusted
    assert abs(arc.joints[0].rotation_deg) < 1e-5
    assert rotation_error_deg(arc.cycle_poses[1], Q1TQ2) < 1e-5
    bias = np.degrees(abs(kappa) * L)
    assert mean.joints[0].rotation_deg == pytest.approx(bias, rel=2e-3)
    assert rotation_error_deg(mean.cycle_poses[1], Q1TQ2) == pytest.approx(bias, rel=2e-3)
    assert arc.info["joint_direction"] == "arc" and mean.info["joint_direction"] == "mean"


@pytest.mark.parametrize("radius", RADII)
@pytest.mark.parametrize("error_deg", [0.8, -2.0])
def test_arc_removes_a_known_joint_rotation_exactly(radius, error_deg):
    kappa = 1.0 / radius
    res, wins, cycles, Q1TQ2 = two_cycles(kappa, error_deg)
    chained = solve(res, wins, cycles, "arc")  # the error is in the chaining ...
    from tunnelgraph.backend.sequential import solve_none

    assert rotation_error_deg(solve_none(res, cycles).cycle_poses[1], Q1TQ2) == pytest.approx(
        abs(error_deg), rel=1e-6
    )
    assert abs(chained.joints[0].rotation_deg) == pytest.approx(abs(error_deg), rel=1e-3)
    assert rotation_error_deg(chained.cycle_poses[1], Q1TQ2) < 1e-5  # ... and arc removes it
    mean = solve(res, wins, cycles, "mean")
    assert rotation_error_deg(mean.cycle_poses[1], Q1TQ2) == pytest.approx(
        np.degrees(abs(kappa) * L), rel=5e-3
    )


def test_on_straight_data_the_two_readings_agree():
    res, wins, cycles, _ = two_cycles(0.0, 1.5)
    arc = solve(res, wins, cycles, "arc")
    mean = solve(res, wins, cycles, "mean")
    for w, a in ((wins[1], N - 1), (wins[2], N)):
        d_arc, fit = arc_joint_direction(w, res.qTp, a)
        assert fit is not None and abs(fit.kappa_a) < 1e-9 and abs(fit.kappa_b) < 1e-9
        assert np.degrees(np.arccos(min(1.0, d_arc @ w.mean))) < 1e-6
    assert arc.joints[0].rotation_deg == pytest.approx(mean.joints[0].rotation_deg, abs=1e-6)
    assert rotation_error_deg(arc.cycle_poses[1], mean.cycle_poses[1]) < 1e-6


def test_noisy_straight_windows_fit_no_curvature_at_the_price_of_noise():
    """Directions scattered by 10 deg (the measured per-d spread) about a straight axis, pairs
    spread over the window's 0.9 m ending 0.05 m before the joint: the fitted rates scatter
    about zero, and the intercept extrapolated to the joint is noisier than the mean by the
    least-squares factor sqrt(n (1/n + s_bar^2 / S_xx)) = 2.17 (n = 91, s_bar = -0.5 m)."""
    rng = np.random.default_rng(3)
    s = np.linspace(-0.95, -0.05, 91)
    sigma = np.radians(10.0)
    kappas, arc_off, mean_off = [], [], []
    for _ in range(400):
        d = np.array([0.0, 0.0, 1.0]) + rng.normal(0.0, sigma, (s.size, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        fit = fit_arc(d, s)
        assert fit is not None
        kappas.append(fit.kappa_a)
        arc_off.append(np.arccos(min(1.0, fit.direction(0.0)[2])))
        mean_off.append(np.arccos(min(1.0, d.mean(axis=0)[2] / np.linalg.norm(d.mean(axis=0)))))
    slope_sd = sigma / np.sqrt(np.sum((s - s.mean()) ** 2))  # 0.070 rad/m
    assert abs(np.mean(kappas)) < 5 * slope_sd / np.sqrt(len(kappas))
    assert np.std(kappas) == pytest.approx(slope_sd, rel=0.15)
    factor = np.sqrt(s.size * (1 / s.size + s.mean() ** 2 / np.sum((s - s.mean()) ** 2)))
    assert np.median(arc_off) / np.median(mean_off) == pytest.approx(factor, rel=0.15)


def test_heading_pitch_and_basis():
    B = arc_basis(np.array([0.0, 0.0, 2.0]))
    np.testing.assert_allclose(B, np.eye(3), atol=1e-12)
    B = arc_basis(np.array([1.0, 0.0, 0.0]))  # along x: e1 from the z axis
    np.testing.assert_allclose(B @ B.T, np.eye(3), atol=1e-12)
    a, b = heading_pitch(
        np.array([[np.sin(0.3), 0.0, np.cos(0.3)], [0.0, np.sin(-0.2), np.cos(-0.2)]]), np.eye(3)
    )
    np.testing.assert_allclose(a, [0.3, 0.0], atol=1e-12)
    np.testing.assert_allclose(b, [0.0, -0.2], atol=1e-12)


def test_too_few_pairs_fall_back_to_the_mean_and_say_so():
    d = np.tile([0.0, 0.0, 1.0], (2, 1))
    assert fit_arc(d, np.array([-0.2, -0.1])) is None  # 2 pairs
    assert fit_arc(np.tile([0.0, 0.0, 1.0], (5, 1)), np.zeros(5)) is None  # no extent
    res, wins, cycles, _ = two_cycles(1 / 150)
    w = wins[1]
    short = DirectionWindow(1, "end", w.frames[:2], w.d[:2], w.t[:2], w.inlier[:2], w.mean)
    got, note = window_direction((short,), 1, "end", res.qTp, N - 1, "arc")
    np.testing.assert_array_equal(got, w.mean)
    assert "mean used" in note
    sol = solve(res, (short, wins[2]), cycles, "arc")
    assert sol.joints[0].adjusted and "mean used" in sol.joints[0].note
    got, note = window_direction((), 1, "end", res.qTp, N - 1, "arc")
    assert np.all(np.isnan(got)) and note == ""


def test_config_field():
    assert SequentialConfig().joint_direction == "mean"  # the paper's reading is the default
    assert SequentialConfig(joint_direction="arc").joint_direction == "arc"
    with pytest.raises(ValidationError):
        SequentialConfig(joint_direction="spline")


@pytest.mark.parametrize("reading", ["mean", "arc"])
def test_the_config_selects_the_joint_direction(reading):
    """`solve.sequential.joint_direction` reaches the back-end's settings (it was dropped once)."""
    from tunnelgraph.config import Config
    from tunnelgraph.stages import sequential_settings

    cfg = Config.model_validate({"solve": {"sequential": {"joint_direction": reading}}})
    assert sequential_settings(cfg).joint_direction == reading
