"""Graph families on constructed cases: travel directions (ring-to-ring alignment) and
landmark rays."""

import numpy as np
import pytest
from test_sequential import result, ring, wRp

from tunnelgraph import geometry as geo
from tunnelgraph.backend.graph import GraphInput, solve_graph
from tunnelgraph.backend.graph.families import marker_corners_3d, ring_alignment, travel_information
from tunnelgraph.config import GraphConfig
from tunnelgraph.records import CycleInfo, FrontendResult, LandmarkRays

pytest.importorskip("gtsam")

NATIVE_ONLY = dict(
    telemetry_odometry={"enabled": False},
    section_bias={"enabled": False},
    section_scale={"enabled": False},
    odometry_scale={"enabled": False},
    fisheye={"enabled": False},
    registration_focal={"enabled": False},
    marginals=False,
)


def lining(n: int = 720) -> np.ndarray:
    """The lining's cross-section in the world's y-z plane (a tunnel along world x)."""
    p = ring(n)  # in P: x, y lateral, z = 0.45 ahead
    return p[:, :2]


def ring_in_p(wTp: np.ndarray, rng=None, noise=0.0) -> np.ndarray:
    """The laser ring a camera at wTp sees: the lining at the camera's plane (P's z = 0.45),
    expressed in P (camera rotation ignored for the ring's plane: small here)."""
    yz = lining()
    ahead = 0.45
    x = wTp[0, 3] + ahead
    world = np.c_[np.full(len(yz), x), yz[:, 1], yz[:, 0]]  # lateral y, vertical z
    p = geo.transform_points(geo.invert_pose(wTp), world)
    if rng is not None:
        p = p + rng.normal(0, noise, p.shape)
    return p


def test_ring_alignment_measures_the_lateral_displacement_with_its_rotation_lever():
    wTi = geo.make_pose(wRp, [0.0, 0.0, 0.0])
    wTj = geo.make_pose(wRp @ geo.rot_z(np.radians(0.3)), [0.1, 0.02, -0.015])
    ri, rj = ring_in_p(wTi), ring_in_p(wTj)
    D = geo.invert_pose(wTi) @ wTj
    T, pbar, ok = ring_alignment(ri, rj, D[:3, :3])
    assert ok
    # with the true rotation the lateral translation is exact (P_i's x, y), axial not measured
    assert np.allclose(T[:2, 3], D[:2, 3], atol=2e-4), (T[:3, 3], D[:3, 3])
    # the information sees a rotation error only through ring j's centroid lever arm
    import gtsam

    Lam = travel_information(pbar, 0.003)
    assert np.linalg.matrix_rank(Lam, tol=1e-3) == 2
    e = gtsam.Pose3.Logmap(gtsam.Pose3(T).between(gtsam.Pose3(D)))
    assert e[:3] @ Lam[:3, :3] @ e[:3] < 1.0  # consistent at the truth (chi2 of ~0)


def survey_with_rings(jitter_m: float):
    """One hovering cycle of 40 sections 0.05 m apart (straight, a 5 cm lateral weave), the
    registrations' translations off by `jitter_m` per axis (independent per frame)."""
    rng = np.random.default_rng(4)
    F = 40
    wTp = np.stack(
        [
            geo.make_pose(wRp, [0.05 * k, 0.05 * np.sin(0.3 * k), 0.02 * np.cos(0.2 * k)])
            for k in range(F)
        ]
    )
    qTp = wTp.copy()  # Q_1 = world
    qTp[:, :3, 3] += rng.normal(0, jitter_m, (F, 3))
    rings = [ring_in_p(T, rng, 0.001).astype(np.float32) for T in wTp]
    base = result(qTp, rings[0])
    off = np.r_[0, np.cumsum([len(r) for r in rings])].astype(np.int64)
    cov = np.tile(np.diag([1e-6] * 3 + [jitter_m**2] * 3), (F, 1, 1))
    res = FrontendResult(
        **{
            **base.__dict__,
            "p_y": np.concatenate(rings),
            "p_phi": np.zeros(off[-1], np.float32),
            "p_offsets": off,
            "qTp_cov": cov,
        }
    )
    return wTp, res, (CycleInfo(1, 0, F - 1),)


def test_travel_factors_remove_the_registrations_lateral_jitter():
    wTp, res, cycles = survey_with_rings(0.01)
    err = {}
    for on in (False, True):
        s = GraphConfig(
            **NATIVE_ONLY,
            travel={"enabled": on, "every": 1},
            registration={"sigma_scale": 1.0},
            hover={"sigma_m_per_sqrt_s": 1e-4},
        )
        sol = solve_graph(GraphInput(res, cycles, np.zeros(40, bool), {}), s)
        d = geo.invert_pose(wTp[sol.frames]) @ sol.poses
        err[on] = float(np.sqrt(np.mean(d[:, :2, 3] ** 2)))  # P's x, y: across the tunnel
        if on:
            assert sol.info["factors"]["travel"] == 39
    # 40 registrations alone leave the ~1 cm jitter; chained ring alignments (3 mm sigma,
    # exact up to the 1 mm ring noise) average it down to the gauge of the whole cycle
    assert err[False] > 0.006 and err[True] < 0.5 * err[False], err


def test_landmarks_seen_from_two_hover_positions_tie_the_cycles():
    """Cycle 2's joint registration is tilted by 1.5 deg (the chaining bends cycle 2); two
    markers seen from both hover positions pin the second registration camera: the bend is
    gone from the later sections (the bent section itself keeps its own registration's error)."""
    from test_sequential import survey_case

    wTp, q1Tq2, res, _, cycles = survey_case(bend_deg=1.5)
    wTq = [np.eye(4), q1Tq2]
    # two markers in front of both hover positions (Q's z), apart so they pin the rotation
    markers = [
        geo.make_pose(np.eye(3), [-2.0, 0.5, 8.0]),
        geo.make_pose(np.eye(3), [2.5, -0.5, 9.0]),
    ]
    frames, ids, obs = [], [], []
    for f in range(20):
        Q = wTq[0 if f < 10 else 1]
        for m, wTm in enumerate(markers):
            c = geo.transform_points(geo.invert_pose(Q) @ wTm, marker_corners_3d(0.4))
            frames.append(f)
            ids.append(m)
            obs.append(c[:, :2] / c[:, 2:3])
    lm = LandmarkRays(np.array(frames), np.array(ids), np.array(obs), 0.4, 0.5 / 1000.0)
    err = {}
    for on in (False, True):
        s = GraphConfig(**NATIVE_ONLY, landmarks={"enabled": on, "every": 1})
        sol = solve_graph(GraphInput(res, cycles, np.zeros(20, bool), {}, landmarks=lm), s)
        d = geo.invert_pose(wTp[sol.frames]) @ sol.poses
        later = sol.frames > 10  # the sections after the bent one (its own error stays)
        err[on] = float(np.degrees(geo.rotation_angle(d[later, :3, :3])).max())
    assert err[False] > 1.4 and err[True] < 0.05, err


def test_marker_corners_start_from_each_markers_largest_view():
    """The initial corners come from the largest view (a small, distant first view gave a
    poor start that LM did not leave on the half-resolution paper survey)."""
    from tunnelgraph.backend.graph.families import largest_views

    def quad(side, at=(0.0, 0.0)):
        return np.array([[0, 0], [side, 0], [side, side], [0, side]], float) + at

    ids = np.array([3, 3, 5, 3, 5])
    corners = np.array([quad(0.01), quad(0.05), quad(0.02), quad(0.04, (1, 1)), quad(0.03)])
    rows = np.array([10, 11, 12, 13, 14])
    assert largest_views(ids, corners, rows) == {3: 11, 5: 14}
    skew = quad(0.05)
    skew[2:, 1] = 0.004  # long but thin: its shortest side counts
    assert largest_views(np.array([1, 1]), np.array([skew, quad(0.02)]), np.array([0, 1])) == {1: 1}


def test_every_config_family_is_in_the_registry_and_switchable():
    """A family is one config model (`enabled` + sigmas) and one builder: nothing else to edit."""
    from tunnelgraph.backend.graph import FAMILIES, ablation_switches
    from tunnelgraph.backend.graph.families import CALIBRATION_FAMILIES
    from tunnelgraph.config import Family

    cfg = GraphConfig()
    in_config = {k for k in GraphConfig.model_fields if isinstance(getattr(cfg, k), Family)}
    assert in_config == set(FAMILIES) | set(CALIBRATION_FAMILIES)
    assert set(ablation_switches()) == in_config - {"registration"}
    for name in in_config:
        on = getattr(cfg, name).enabled
        assert getattr(cfg.toggled(name, not on), name).enabled is (not on)
    with pytest.raises(ValueError):
        cfg.toggled("robust", False)


def test_a_family_switched_off_adds_no_factors():
    res, cycles = survey_with_rings(0.0)[1:]
    base = GraphConfig(**NATIVE_ONLY)
    on = solve_graph(GraphInput(res, cycles, np.zeros(40, bool), {}), base).info["factors"]
    off = solve_graph(GraphInput(res, cycles, np.zeros(40, bool), {}), base.toggled("hover", False))
    assert on["hover"] > 0 and "hover" not in off.info["factors"]
    assert off.info["factors"]["registration"] == on["registration"]
