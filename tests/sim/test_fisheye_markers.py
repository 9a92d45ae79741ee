"""The measurement fisheye's landmark detections (`simulate.observe_landmarks_fisheye`)."""

from __future__ import annotations

import numpy as np

from tunnelgraph import geometry as geo
from tunnelgraph.sim.simulate import arm_sectors, simulate

from conftest import NOISE_FREE, merge, tiny


def test_noise_free_detections_are_the_true_projections(tiny_noise_free) -> None:
    cfg, sim = tiny_noise_free
    fm, t = sim.survey.fisheye_markers, sim.truth
    assert fm is not None and len(fm) > 100
    assert set(np.unique(fm.id)) <= set(t.landmark_ids.tolist())
    order = np.lexsort((fm.id, fm.frame))
    assert np.array_equal(order, np.arange(len(fm)))  # sorted by frame, then id
    ids = list(t.landmark_ids)
    sectors = arm_sectors(cfg)
    cam = t.measurement_camera
    for k in range(0, len(fm), 37):
        i, j = int(fm.frame[k]), ids.index(int(fm.id[k]))
        c = geo.transform_points(geo.invert_pose(t.wTp[i]), t.landmark_corners[j])
        uv, ok = cam.project(c)
        assert ok.all()
        assert np.abs(uv - fm.corners[k]).max() < 1e-3  # float32 pixels
        side = np.linalg.norm(uv - np.roll(uv, -1, axis=0), axis=1).min()
        assert side >= cfg.landmarks.min_side_px
        az = np.arctan2(uv[:, 1] - cam.cy, uv[:, 0] - cam.cx)
        for centre, half in sectors:  # never behind one of the UAV's arms
            assert np.all(np.abs(np.angle(np.exp(1j * (az - centre)))) > half)


def test_the_other_streams_are_unchanged_and_the_switch_works(tiny_noise_free) -> None:
    """Off, there are no fisheye detections and every other frame array is the same (the
    detections draw on their own random stream)."""
    _, sim = tiny_noise_free
    off = simulate(tiny(**merge(NOISE_FREE, {"landmarks": {"measurement_camera": False}})))
    assert off.survey.fisheye_markers is None
    got = off.survey.frames.to_arrays()
    for name, a in sim.survey.frames.to_arrays().items():
        np.testing.assert_array_equal(got[name], a, err_msg=name)
