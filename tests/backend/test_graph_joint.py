"""Joint-linearity factors (the paper's two joint assumptions, and the constant-curvature
variant) on constructed straight and curved surveys."""

import numpy as np
import pytest
from test_graph import factor_jacobians_match_numerical, numerical_jacobians, rand_pose
from test_graph_families import NATIVE_ONLY
from test_sequential import result, ring, wRp

from tunnelgraph import geometry as geo
from tunnelgraph.backend.graph import GraphInput, solve_graph
from tunnelgraph.backend.graph.families import joint_samples
from tunnelgraph.config import GraphConfig
from tunnelgraph.records import CycleInfo

pytest.importorskip("gtsam")

ONLY_LINEARITY = dict(  # registrations, hover, hand-off and the family under test
    **NATIVE_ONLY,
    landmarks={"enabled": False},
)


def survey(radius: float | None, bend_deg: float = 0.0):
    """Two cycles of 12 sections 0.1 m apart along an arc of `radius` m (None: straight),
    turning about the world's z; frames 11 and 12 are the hand-off (same pose). The joint
    registration of cycle 2 (frame 12) is tilted by `bend_deg` about its ring's centre."""
    s = np.r_[np.arange(12) * 0.1, 1.1 + np.arange(12) * 0.1]
    poses = []
    for si in s:
        if radius is None:
            R, t = np.eye(3), np.array([si, 0.0, 0.0])
        else:
            a = si / radius
            R, t = geo.rot_z(a), np.array([radius * np.sin(a), radius * (1 - np.cos(a)), 0.0])
        poses.append(geo.make_pose(R @ wRp, t))
    wTp = np.stack(poses)
    wTq = np.stack([np.eye(4)] * 12 + [geo.make_pose(geo.rot_z(0.03), [1.2, 0.1, 0.0])] * 12)
    qTp = np.stack([geo.invert_pose(wTq[i]) @ wTp[i] for i in range(24)])
    sec = ring()
    g = sec.mean(axis=0)
    E = geo.exp_so3(np.radians(bend_deg) * np.array([1.0, 0.0, 0.0]))
    G = geo.make_pose(np.eye(3), g) @ geo.make_pose(E, [0, 0, 0]) @ geo.make_pose(np.eye(3), -g)
    qTp[12] = qTp[12] @ G
    cycles = (CycleInfo(1, 0, 11), CycleInfo(2, 12, 23))
    return wTp, result(qTp, sec), cycles


def far_error(mode: str | None, radius: float | None, bend_deg: float) -> tuple[float, float]:
    """(position m, rotation deg) error of the last section."""
    wTp, res, cycles = survey(radius, bend_deg)
    jl = {"enabled": mode is not None, "mode": mode or "straight", "step_m": 0.2, "length_m": 0.8}
    s = GraphConfig(**ONLY_LINEARITY, joint_linearity=jl)
    sol = solve_graph(GraphInput(res, cycles, np.zeros(24, bool), {}), s)
    d = geo.invert_pose(wTp[23]) @ sol.poses[list(sol.frames).index(23)]
    return float(np.linalg.norm(d[:3, 3])), float(np.degrees(geo.rotation_angle(d[:3, :3])))


def test_smoothness_jacobians_match_numerical_derivatives():
    import gtsam

    from tunnelgraph.backend.graph.factors import smoothness_error, smoothness_factor

    rng = np.random.default_rng(11)
    for _ in range(5):
        P = [rand_pose(rng) for _ in range(3)]
        e, J = smoothness_error(*P)
        A, B, C = (gtsam.Pose3(p) for p in P)
        want = A.between(B).between(B.between(C))
        assert np.allclose(e, gtsam.Pose3.Logmap(want), atol=1e-12)
        num = numerical_jacobians(lambda a, b, c: smoothness_error(a, b, c, False)[0], P)
        for a, n in zip(J, num, strict=True):
            assert np.allclose(a, n, atol=1e-6), np.abs(a - n).max()
    v = gtsam.Values()
    for k in range(3):
        v.insert(k, gtsam.Pose3(rand_pose(rng)))
    n = gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, 0.01), np.full(3, 0.02)])
    factor_jacobians_match_numerical(smoothness_factor(n, 0, 1, 2), v)


def test_joint_samples_are_evenly_spaced_on_both_sides():
    wTp, _, _ = survey(None)
    pos = {i: wTp[i][:3, 3] for i in range(24)}
    seq = joint_samples(np.arange(24), pos, 11, 12, 0.8, 0.2)
    assert seq == [3, 5, 7, 9, 11, 14, 16, 18, 20]


def test_a_bent_joint_is_straightened_by_the_linearity_factors():
    bent = far_error(None, None, 1.5)
    fixed = far_error("straight", None, 1.5)
    assert bent[1] > 1.4 and bent[0] > 0.01  # chaining carries the 1.5 deg bend on
    # a weighted compromise with the one bent registration (Huber-weighted): 15x smaller
    assert fixed[1] < 0.15 and fixed[0] < 2e-3, fixed


def test_a_curved_tunnel_is_not_bent_straight_by_the_curvature_variant():
    """On a 20 m radius (2.9 deg/m), the straight variant pulls the exact registrations off
    the arc; the constant-curvature variant leaves them, and still removes a joint bend."""
    exact = far_error(None, 20.0, 0.0)
    straight = far_error("straight", 20.0, 0.0)
    curved = far_error("constant_curvature", 20.0, 0.0)
    assert exact[0] < 1e-4
    assert straight[1] > 0.3, straight
    assert curved[0] < 1e-4 and curved[1] < 1e-3, curved
    bent = far_error(None, 20.0, 1.5)
    fixed = far_error("constant_curvature", 20.0, 1.5)
    # the curvature of each side is free, so the bend is only partly held: 1.5 -> ~0.23 deg
    assert bent[1] > 1.4 and fixed[1] < 0.3 and fixed[0] < 5e-3, (bent, fixed)
