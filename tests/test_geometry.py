import numpy as np
import pytest

from tunnelgraph import geometry as geo


def test_rpy_round_trip_and_mavlink_order():
    rng = np.random.default_rng(0)
    rpy = rng.uniform([-1, -1.4, -3], [1, 1.4, 3], (100, 3))
    R = geo.rpy_to_matrix(rpy[:, 0], rpy[:, 1], rpy[:, 2])
    assert np.allclose(geo.matrix_to_rpy(R), rpy, atol=1e-12)
    # Yaw alone turns the x axis towards y (ZYX intrinsic, as MAVLink ATTITUDE).
    assert np.allclose(geo.rpy_to_matrix(0, 0, np.pi / 2) @ [1, 0, 0], [0, 1, 0])


def test_pose_inverse_and_transform():
    rng = np.random.default_rng(1)
    R = geo.exp_so3(rng.normal(size=(10, 3)))
    T = geo.make_pose(R, rng.normal(size=(10, 3)))
    assert np.allclose(T @ geo.invert_pose(T), np.eye(4), atol=1e-12)
    pts = rng.normal(size=(10, 5, 3))
    back = geo.transform_points(geo.invert_pose(T), geo.transform_points(T, pts))
    assert np.allclose(back, pts, atol=1e-12)


def test_so3_exp_log():
    rng = np.random.default_rng(2)
    w = rng.normal(size=(50, 3))
    w *= (rng.uniform(0, 3.0, 50) / np.linalg.norm(w, axis=1))[:, None]
    R = geo.exp_so3(w)
    assert np.allclose(np.swapaxes(R, 1, 2) @ R, np.eye(3), atol=1e-12)
    assert np.allclose(geo.log_so3(R), w, atol=1e-9)
    assert np.allclose(geo.rotation_angle(R), np.linalg.norm(w, axis=1), atol=1e-9)
    assert np.allclose(geo.exp_so3(np.zeros(3)), np.eye(3))


def test_se3_log_is_gtsams():
    """log_se3 and exp_se3 equal gtsam's Pose3.Logmap and Expmap (the chart of BetweenFactor
    errors and of Pose3's retract), for large rotations, small ones and none."""
    gtsam = pytest.importorskip("gtsam")
    rng = np.random.default_rng(5)
    xi = rng.normal(size=(40, 6))
    xi[:, :3] *= (rng.uniform(0, 3.0, 40) / np.linalg.norm(xi[:, :3], axis=1))[:, None]
    xi[:10, :3] *= 1e-7  # small rotations
    xi[10, :3] = 0.0
    T = np.array([gtsam.Pose3.Expmap(x).matrix() for x in xi])
    want = np.array([gtsam.Pose3.Logmap(gtsam.Pose3(t)) for t in T])
    assert np.allclose(geo.log_se3(T), want, atol=1e-9)
    assert np.allclose(want, xi, atol=1e-9)
    assert np.allclose(geo.exp_se3(xi), T, atol=1e-12)
    assert np.allclose(geo.exp_se3(xi.reshape(4, 10, 6)), T.reshape(4, 10, 4, 4), atol=1e-12)


def test_se3_adjoints_are_gtsams():
    """adjoint_se3 and ad_se3 equal gtsam's Pose3.AdjointMap and Pose3.adjointMap, batched
    and for one pose."""
    gtsam = pytest.importorskip("gtsam")
    rng = np.random.default_rng(6)
    xi = rng.normal(size=(20, 6))
    T = geo.exp_se3(xi)
    assert np.allclose(geo.adjoint_se3(T), [gtsam.Pose3(t).AdjointMap() for t in T], atol=1e-12)
    assert np.allclose(geo.adjoint_se3(T[3]), gtsam.Pose3(T[3]).AdjointMap(), atol=1e-12)
    assert np.allclose(geo.ad_se3(xi), [gtsam.Pose3.adjointMap(x) for x in xi], atol=1e-12)
