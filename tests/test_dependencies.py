"""The whole stack imports in this environment (catches missing system libraries early)."""

import importlib

import pytest


@pytest.mark.parametrize(
    "module", ["gtsam", "numpy", "scipy", "cv2", "open3d", "pymavlink", "yaml", "pydantic", "tqdm"]
)
def test_import(module):
    importlib.import_module(module)


def test_native_pieces_work():
    import cv2
    import gtsam
    import numpy as np
    import open3d as o3d

    pose = gtsam.Pose3(gtsam.Rot3.Yaw(0.1), gtsam.Point3(1, 2, 3))
    assert np.allclose(pose.inverse().compose(pose).matrix(), np.eye(4))
    assert hasattr(cv2.aruco, "ArucoDetector")
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.eye(3)))
    assert len(pc.points) == 3
