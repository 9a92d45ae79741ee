"""Surveys as camera frames: a tiny survey rendered by `tunnelgraph simulate`, its frames
extracted by `tunnelgraph frontend`, against the renderer's pixel-level truth."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest
import yaml
from scipy.spatial import cKDTree

from tunnelgraph.cli import main
from tunnelgraph.config import MediaConfig, load_config
from tunnelgraph.frontend.landmarks import detect_markers
from tunnelgraph.frontend.laserline import laser_centres
from tunnelgraph.frontend.media import extract_media, line_settings
from tunnelgraph.io.measurements import load_measurement_arrays, measurement_arrays
from tunnelgraph.io.media import index_media, read_frames
from tunnelgraph.io.survey import MEDIA_FRAMES, load_media_frames, load_survey
from tunnelgraph.sim.render import densify

from conftest import ROOT

CONFIG = ROOT / "configs" / "sim" / "tiny_rendered.yaml"

# Every test here reads the survey that `tunnelgraph simulate` renders to video (~45 s),
# and some run the front-end on its frames: all slow.
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    root = tmp_path_factory.mktemp("rendered") / "survey"
    assert main(["simulate", str(CONFIG), "--out", str(root), "-q"]) == 0
    return root


def _truth(root):
    with np.load(root / "ground_truth" / "pixels.npz") as z:
        return {k: z[k] for k in z.files}


def _line(tr, key, k):
    off = tr[f"{key}_offsets"]
    return tr[f"{key}_line"][off[k] : off[k + 1]].astype(float)


def test_rendered_survey_layout(rendered):
    s = load_survey(rendered)
    assert set(s.media) == {"measurement", "registration"}
    for cam in ("measurement", "registration"):
        ix = index_media(s.media[cam])
        assert ix.count == s.frames.n
        assert all(p.path.suffix == ".avi" for p in ix.parts)
    # the calibration files are the manifest's assumed cameras
    assert s.calibration_files["registration"].name == "registration.yaml"
    m = yaml.safe_load((rendered / "survey.yaml").read_text())
    assert m["media"]["measurement"]["calibration"] == "media/measurement.yaml"
    tr = _truth(rendered)
    assert tr["p_offsets"].size == s.frames.n + 1
    assert np.ravel(tr["registration_delay_s"])[0] == pytest.approx(0.35)


@pytest.mark.parametrize("camera", ["measurement", "registration"])
def test_laser_centres_match_the_rendered_truth(rendered, camera):
    """The issue's target: centre error <= 0.3 px RMS against the true centre line (here at a
    quarter of the real resolution, after Motion-JPEG compression)."""
    s = load_survey(rendered)
    tr = _truth(rendered)
    cam = s.measurement_camera if camera == "measurement" else s.registration_camera
    key = "p" if camera == "measurement" else "q"
    r = 0.5 * min(cam.width, cam.height)
    centre = (cam.cx, cam.cy) if camera == "measurement" else None
    rr = (0.05 * r, r) if camera == "measurement" else None
    ix = index_media(s.media[camera])
    d_all, counts = [], []
    for k, img in enumerate(read_frames(ix, 0, ix.count)):
        if k % 15:
            continue
        line = _line(tr, key, k)
        got = laser_centres(img, line_settings(MediaConfig()), centre, rr)
        if len(line) < 50:  # a blink-off frame: (almost) nothing found
            assert len(got.uv) < 20
            continue
        d, _ = cKDTree(densify(line, closed=False, step=0.05)).query(got.uv)
        d_all.append(d)
        counts.append(len(got.uv))
    d = np.concatenate(d_all)
    # of <= 720 bins (at least 2 px wide each: ~565 on the registration ring at this size); the
    # arms hide ~7 % of the fisheye ring
    assert np.median(counts) > 450
    assert np.mean(d > 3.0) < 0.005  # spurious centres
    inl = d[d < 3.0]
    assert np.sqrt(np.mean(inl**2)) < 0.3, np.sqrt(np.mean(inl**2))


def test_markers_are_detected_on_rendered_frames(rendered):
    s = load_survey(rendered)
    tr = _truth(rendered)
    ix = index_media(s.media["registration"])
    err, found, want, big_found, big = [], 0, 0, 0, 0
    for k, img in enumerate(read_frames(ix, 0, ix.count)):
        if k % 10:
            continue
        det = detect_markers(img, s.landmark_dictionary)
        sel = tr["lm_frame"] == k
        for mid, corners in zip(tr["lm_id"][sel], tr["lm_corners"][sel], strict=True):
            want += 1
            side = np.linalg.norm(corners - np.roll(corners, -1, axis=0), axis=1).min()
            big += side >= 17
            hit = np.flatnonzero(det.ids == mid)
            if hit.size:
                found += 1
                big_found += side >= 17
                err.append(np.linalg.norm(det.corners[hit[0]] - corners, axis=1))
        assert set(det.ids) <= set(tr["lm_id"][sel])  # no false detections
    e = np.concatenate(err)
    # the truth lists every marker with a side >= 10 px (the pixel-list model's min_side_px);
    # at this quarter resolution those with a shortest side of 12-14 px are mostly not decoded
    # (21 % found, measured), those >= 17 px are (95 %)
    assert want > 50 and found / want > 0.6
    assert big > 40 and big_found / big > 0.9, (big_found, big)
    # small markers (~30 px) at this resolution: ~1.4 px RMS measured; 0.56 px at half res
    assert np.sqrt(np.mean(e**2)) < 2.0


def test_sync_recovers_the_registration_delay(rendered):
    s = load_survey(rendered)
    cfg = load_config(CONFIG).frontend.media
    ex = extract_media(s, cfg, workers=2)
    delay = 0.35
    # the registration clock lags: the same instant is delay earlier on it
    assert ex.sync is not None and not ex.sync.ambiguous
    assert abs(ex.offset_s + delay) <= 1.0 / s.fps  # one frame or better
    assert ex.offset_frames in (-10, -11)
    assert ex.sync.interval_s <= 2.0 / s.fps
    # blink-off frames of the measurement camera are found as such
    on = ex.frames.laser_on
    assert 0 < (~on).sum() < 0.15 * on.size
    assert np.array_equal(on, s.frames.laser_on) or np.mean(on != s.frames.laser_on) < 0.02


def test_tracked_marker_search_finds_more_true_views(rendered):
    """frontend.media.marker_search: track on the rendered frames: every view the single-frame
    search finds and more of the renderer's true (frame, id) views, no id the frame does not
    show, the extra views' corners on the true ones (the small, far views are what it adds)."""
    s = load_survey(rendered)
    tr = _truth(rendered)
    base = load_config(CONFIG).frontend.media
    got = {}
    for mode in ("frame", "track"):
        ex = extract_media(s, base.model_copy(update={"marker_search": mode}), workers=2)
        f = ex.frames
        got[mode] = {
            (int(a) + ex.offset_frames, int(i)): c
            for a, i, c in zip(f.lm_frame, f.lm_id, f.lm_corners, strict=True)
        }  # keyed by the registration camera's frame, as the truth
    truth = {
        (int(a), int(i)): c
        for a, i, c in zip(tr["lm_frame"], tr["lm_id"], tr["lm_corners"], strict=True)
    }
    assert set(got["frame"]) <= set(got["track"])
    assert set(got["track"]) <= set(truth)  # every view is one the renderer drew
    extra = set(got["track"]) - set(got["frame"])
    assert len(extra) > 0.1 * len(got["frame"]), (len(extra), len(got["frame"]))
    err = np.concatenate([np.linalg.norm(got["track"][k] - truth[k], axis=1) for k in extra])
    assert np.sqrt(np.mean(err**2)) < 1.5
    small = [
        k for k in extra if np.linalg.norm(truth[k] - np.roll(truth[k], -1, 0), axis=1).min() < 17
    ]
    assert len(small) > 0.5 * len(extra)


def test_frontend_on_media_matches_the_pixel_list_path(rendered, tmp_path):
    """`tunnelgraph frontend` on the frames writes the same measurements as on the pixel lists,
    with a registration rate within a few points of it."""
    root = tmp_path / "survey"
    shutil.copytree(rendered, root)
    rates = {}
    for source in ("pixels", "media"):
        cfg = tmp_path / f"{source}.yaml"
        cfg.write_text(
            yaml.safe_dump(
                {
                    "frontend": {
                        "workers": 2,
                        "media": {"source": source, "sync_search_s": [-1.5, 1.5]},
                    }
                }
            )
        )
        assert main(["frontend", str(cfg), "--survey", str(root), "--force", "-q"]) == 0
        a = load_measurement_arrays(root)
        rates[source] = float(np.mean(a["raw_status"] == 0))
        media_yaml = root / "frontend" / "media.yaml"
        assert media_yaml.exists() == (source == "media")
        assert (root / MEDIA_FRAMES).exists() == (source == "media")
    rec = yaml.safe_load(media_yaml.read_text())
    assert rec["registration_offset_frames"] in (-10, -11)
    assert rec["landmark_detections"] > 100
    assert rates["media"] > rates["pixels"] - 0.05, rates
    # the extracted pixels kept for the relinearised passes: the front-end run on them gives
    # the measurements the media run wrote
    from dataclasses import replace

    from tunnelgraph.frontend.run import run_frontend, settings_from_config

    survey = load_survey(root)
    extracted = replace(survey, frames=load_media_frames(survey))
    assert extracted.frames.lm_id.size == rec["landmark_detections"]
    m = run_frontend(extracted, settings_from_config(load_config(cfg).frontend))
    want, got = load_measurement_arrays(root), measurement_arrays(m)
    assert set(got) <= set(want) and "raw_qTp" in got
    for k in got:
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)


def test_image_folders_give_the_same_pixels_as_video(rendered, tmp_path):
    s = load_survey(rendered)
    folder = tmp_path / "frames"
    folder.mkdir()
    ix = index_media(s.media["registration"])
    for k, img in enumerate(read_frames(ix, 0, 40)):
        cv2.imwrite(str(folder / f"{k:05d}.png"), img)
    iy = index_media(folder)
    assert iy.count == 40 and not iy.parts[0].video
    st = line_settings(MediaConfig())
    for a, b in zip(read_frames(ix, 20, 25), read_frames(iy, 20, 25), strict=True):
        assert np.array_equal(a, b)
        assert np.array_equal(laser_centres(a, st).uv, laser_centres(b, st).uv)


def test_corrupt_chapter_is_named(rendered, tmp_path):
    root = tmp_path / "survey"
    shutil.copytree(rendered, root)
    chapter = sorted((root / "media" / "registration").iterdir())[1]
    chapter.write_bytes(chapter.read_bytes()[:5000])
    cfg = tmp_path / "c.yaml"
    cfg.write_text("frontend: {workers: 1, media: {sync_search_s: [-1.5, 1.5]}}\n")
    before = (root / "survey.yaml").read_bytes()
    assert main(["frontend", str(cfg), "--survey", str(root), "-q"]) == 2
    assert (root / "survey.yaml").read_bytes() == before
    assert not (root / "frontend" / "measurements.npz").exists()


def test_a_truncated_chapter_fails_at_indexing_before_any_extraction(rendered, tmp_path):
    """Issue 16, item 5: media are validated before the first expensive stage."""
    from tunnelgraph.errors import SurveyFormatError

    root = tmp_path / "survey"
    shutil.copytree(rendered, root)
    chapter = sorted((root / "media" / "measurement").iterdir())[0]
    chapter.write_bytes(chapter.read_bytes()[: chapter.stat().st_size * 2 // 3])
    with pytest.raises(SurveyFormatError, match=str(chapter)):
        index_media(root / "media" / "measurement")
