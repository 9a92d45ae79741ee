"""The gravity family's reference directions (`families.gravity_references`): each UAV's own
cycle-1 down through its initial poses, or the registration UAV's for both."""

from __future__ import annotations

import numpy as np
import pytest

from tunnelgraph import geometry as geo
from tunnelgraph.backend.graph.families import Context, GraphInput, Keys, gravity_references
from tunnelgraph.records import CycleInfo, Gravity

DOWN_W = np.array([0.0, 0.0, 1.0])  # the true down in Q_1 (a level registration camera)


def context(chain_pitch_deg: float, registration_gravity: bool = True) -> Context:
    """Ten frames of one cycle: the registration camera hovers level at Q_1; the measurement
    camera is turned 20 deg in yaw, and its initial poses (the chained registrations) carry an
    extra pitch of `chain_pitch_deg` that its true attitude does not have. Both UAVs measure
    the true down in their own frames."""
    F = 10
    true_R = geo.exp_so3(np.radians([0.0, 0.0, 20.0]))
    bias = geo.exp_so3(np.radians([0.0, chain_pitch_deg, 0.0]))
    X0, R0 = {}, {}
    for i in range(F):
        X0[i] = np.eye(4)
        X0[i][:3, :3] = bias @ true_R
        X0[i][:3, 3] = [8.0 + 0.01 * i, 0.0, 0.0]
        R0[i] = np.eye(4)
    down_x = np.repeat((true_R.T @ DOWN_W)[None], F, axis=0)
    down_q = np.repeat(DOWN_W[None], F, axis=0)
    ok = np.ones(F, bool)
    gravity = {"measurement": Gravity(down_x, ok)}
    if registration_gravity:
        gravity["registration"] = Gravity(down_q, ok)
    data = GraphInput(
        res=None,  # type: ignore[arg-type]  # gravity_references reads no registration
        cycles=(CycleInfo(1, 0, F - 1),),
        handoff=np.zeros(F, bool),
        odometry={},
        gravity=gravity,
    )
    return Context(data, np.arange(F), X0, R0, [], 30.0, False, Keys.make())


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b, -1.0, 1.0))))


def test_own_reference_inherits_the_chains_pitch() -> None:
    refs = gravity_references(context(1.5), "own")
    assert angle_deg(refs["registration"], DOWN_W) == pytest.approx(0.0, abs=1e-6)
    assert angle_deg(refs["measurement"], DOWN_W) == pytest.approx(1.5, abs=1e-6)


def test_shared_reference_is_the_registration_uavs_for_both() -> None:
    refs = gravity_references(context(1.5), "shared")
    assert np.allclose(refs["measurement"], refs["registration"])
    assert angle_deg(refs["measurement"], DOWN_W) == pytest.approx(0.0, abs=1e-6)


def test_shared_without_the_registration_uavs_gravity_keeps_the_own() -> None:
    refs = gravity_references(context(1.5, registration_gravity=False), "shared")
    assert set(refs) == {"measurement"}
    assert angle_deg(refs["measurement"], DOWN_W) == pytest.approx(1.5, abs=1e-6)
