"""The simulator's measurement-camera detections of the checkpoint markers' origins, and the
survey format's optional frames.npz arrays ck_frame / ck_id / ck_px."""

from __future__ import annotations

import numpy as np
import pytest

from tunnelgraph import geometry as geo
from tunnelgraph.errors import SurveyFormatError
from tunnelgraph.evaluation.metrics import plane_distances
from tunnelgraph.io.survey import FRAMES, load_survey, write_survey
from tunnelgraph.sim.simulate import (
    arm_sectors,
    body_T_cameras,
    build_cameras,
    build_lasers,
    build_motion,
    build_tunnel,
    frame_labels,
    observe_checkpoints,
    place_checkpoints,
    plan_timeline,
    simulate,
)

from conftest import tiny


def world(cfg):
    """(tunnel, true fisheye, true laser, wTp, checkpoint points, arm sectors) of a config."""
    tunnel = build_tunnel(cfg)
    p_true, _, _, _ = build_cameras(cfg)
    laser, _ = build_lasers(cfg)
    bTp, _ = body_T_cameras(cfg)
    tl = plan_timeline(cfg)
    times = np.arange(int(np.floor(tl.duration * cfg.measurement_camera.fps)) + 1)
    times = times / cfg.measurement_camera.fps
    frame_labels(tl, times)
    wTp = build_motion(cfg, tunnel, tl).measurement(times) @ bTp
    _, pts = place_checkpoints(cfg, tunnel)
    return tunnel, p_true, laser, wTp, pts, arm_sectors(cfg)


def detect(cfg):
    return observe_checkpoints(cfg, *world(cfg))


def test_noise_free_detections_are_the_true_projections_near_the_ring():
    cfg = tiny(checkpoints={"detection": {"pixel_noise_px": 0.0}})
    tunnel, cam, laser, wTp, pts, _ = world(cfg)
    f, i, px = detect(cfg)
    assert f.size > 0 and np.all(np.diff(f) >= 0)
    flat = pts.reshape(-1, 3)
    x_p = geo.transform_points(geo.invert_pose(wTp[f]), flat[i][:, None, :])[:, 0]
    uv, ok = cam.project(x_p)
    assert ok.all() and np.allclose(px, uv, atol=1e-3)  # float32 pixels
    d = plane_distances(laser, wTp[f], flat[i])[np.arange(f.size), np.arange(f.size)]
    assert d.max() <= cfg.checkpoints.detection.window_m + 1e-9
    # the markers the rings pass (tiny: the section at 1.5 m) are all seen, each in > 1 frame
    seen = np.bincount(i, minlength=flat.shape[0])
    assert np.all(seen[4:8] > 1)


def test_detection_noise_has_the_configured_sigma():
    sigma = 0.5
    f0, i0, px0 = detect(tiny(checkpoints={"detection": {"pixel_noise_px": 0.0}}))
    f1, i1, px1 = detect(tiny(checkpoints={"detection": {"pixel_noise_px": sigma}}))
    assert np.array_equal(f0, f1) and np.array_equal(i0, i1)
    r = (px1.astype(float) - px0).ravel()
    assert r.size >= 40
    assert abs(r.mean()) < 4 * sigma / np.sqrt(r.size)
    assert 0.7 * sigma < r.std() < 1.3 * sigma


def test_detections_are_deterministic_per_seed():
    a, b = detect(tiny()), detect(tiny())
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x, y)
    other = detect(tiny(seed=4))
    assert not (a[0].shape == other[0].shape and np.array_equal(a[2], other[2]))


def test_disabled_detection_writes_no_arrays(tmp_path):
    cfg = tiny(checkpoints={"detection": {"enabled": False}})
    assert detect(cfg)[0].size == 0
    sim = simulate(cfg)
    assert sim.survey.checkpoints is None
    root = write_survey(tmp_path / "s", sim.survey, sim.truth, sim.tlogs)
    with np.load(root / FRAMES) as z:
        assert not {"ck_frame", "ck_id", "ck_px"} & set(z.files)
    assert load_survey(root).checkpoints is None  # a survey of the earlier format still loads


def test_survey_round_trip_keeps_the_detections(tmp_path, tiny_sim):
    det = tiny_sim.survey.checkpoints
    assert det is not None and len(det) > 0
    root = write_survey(tmp_path / "s", tiny_sim.survey, tiny_sim.truth, tiny_sim.tlogs)
    back = load_survey(root).checkpoints
    assert back is not None
    assert np.array_equal(back.frame, det.frame) and np.array_equal(back.id, det.id)
    assert np.array_equal(back.px, det.px)


def test_loader_refuses_partial_or_bad_detections(tmp_path, tiny_sim):
    root = write_survey(tmp_path / "s", tiny_sim.survey, tiny_sim.truth, tiny_sim.tlogs)
    with np.load(root / FRAMES) as z:
        arrays = {k: z[k] for k in z.files}
    assert arrays["ck_frame"].dtype == np.int32 and arrays["ck_px"].dtype == np.float32
    bad = {
        "ck_id: missing": {k: v for k, v in arrays.items() if k != "ck_id"},
        "ck_frame: frame indices must be non-negative": arrays
        | {"ck_frame": arrays["ck_frame"] - tiny_sim.survey.frames.n},
        "ck_px: contains NaN": arrays | {"ck_px": np.full_like(arrays["ck_px"], np.nan)},
        "ck_frame: expected": arrays | {"ck_px": arrays["ck_px"][:-1]},
    }
    for what, a in bad.items():
        np.savez(root / FRAMES, **a)
        with pytest.raises(SurveyFormatError, match=f"frames.npz: {what}"):
            load_survey(root)


def test_detections_beyond_the_frames_are_kept_but_never_matched(tmp_path, tiny_sim, caplog):
    """A survey cut from a longer one may keep detections of frames it no longer has."""
    root = write_survey(tmp_path / "s", tiny_sim.survey, tiny_sim.truth, tiny_sim.tlogs)
    n = tiny_sim.survey.frames.n
    with np.load(root / FRAMES) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["ck_frame"] = arrays["ck_frame"].copy()
    arrays["ck_frame"][-3:] = n + 5
    np.savez(root / FRAMES, **arrays)
    with caplog.at_level("WARNING", logger="tunnelgraph.io.survey"):
        det = load_survey(root).checkpoints
    assert det is not None and np.count_nonzero(det.frame >= n) == 3
    assert "3 checkpoint detection(s) refer to frames beyond" in caplog.text
