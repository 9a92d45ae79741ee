"""Tests of tunnelgraph.frontend.landmarks: ArUco detection, marker rays, eq. 5-7 stabilization."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from tunnelgraph import geometry as geo
from tunnelgraph.cameras import PinholeCamera
from tunnelgraph.errors import TunnelgraphError
from tunnelgraph.frontend.landmarks import (
    DetectorSettings,
    LandmarkPair,
    choose_landmark_pair,
    detect_markers,
    detector_parameters,
    diagonal_intersection,
    marker_rays,
    observations_from_survey,
    stabilization_params,
    stabilize_cycle,
    stabilize_rays,
)
from tunnelgraph.records import LandmarkObservations

from conftest import shared_file

# --- helpers ----------------------------------------------------------------------------------


def _read_image(name: str) -> np.ndarray:
    img = cv2.imread(str(shared_file("markers", name)), cv2.IMREAD_COLOR)
    assert img is not None, name
    return img


def _rms(err: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(np.asarray(err) ** 2, axis=-1))))


def _render_marker(
    corners: np.ndarray,
    size: tuple[int, int] = (320, 240),
    supersample: int = 4,
    noise: float = 2.0,
    seed: int = 0,
    marker_id: int = 7,
) -> np.ndarray:
    """Grey image (H, W) of a DICT_4X4_50 marker whose outer corners land exactly on `corners`.

    Pixel-centre convention: output pixel j covers [j - 0.5, j + 0.5]. The marker is warped
    with a homography into a `supersample` x larger image and box-downsampled (INTER_AREA), so
    the edges are anti-aliased without being shifted; contrast 25..229 plus Gaussian noise.
    """
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    side, border = 600, 100
    marker = cv2.aruco.generateImageMarker(dictionary, marker_id, side, borderBits=1)
    src = np.full((side + 2 * border, side + 2 * border), 255, np.uint8)
    src[border : border + side, border : border + side] = marker
    lo, hi = border - 0.5, border + side - 0.5  # outer edges of the black border in src
    src_c = np.array([[lo, lo], [hi, lo], [hi, hi], [lo, hi]], np.float32)
    dst_c = (supersample * (np.asarray(corners) + 0.5) - 0.5).astype(np.float32)
    H = cv2.getPerspectiveTransform(src_c, dst_c)
    w, h = size
    big = cv2.warpPerspective(
        src, H, (w * supersample, h * supersample), flags=cv2.INTER_LINEAR, borderValue=255
    )
    img = cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA).astype(float) * 0.8 + 25.0
    rng = np.random.default_rng(seed)
    return np.clip(np.round(img + rng.normal(0.0, noise, img.shape)), 0, 255).astype(np.uint8)


_SYNTH_BASE = np.array([[95.3, 62.7], [221.8, 78.1], [208.4, 187.6], [83.9, 171.2]])


def _synthetic_cases(n: int = 8) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(1)
    cases = []
    for k in range(n):
        truth = _SYNTH_BASE + rng.uniform(-2.0, 2.0, _SYNTH_BASE.shape)
        cases.append((truth, _render_marker(truth, seed=k)))
    return cases


def _is_convex(q: np.ndarray) -> bool:
    e = np.roll(q, -1, axis=0) - q
    z = e[:, 0] * np.roll(e, -1, axis=0)[:, 1] - e[:, 1] * np.roll(e, -1, axis=0)[:, 0]
    return bool(np.all(z > 0) or np.all(z < 0))


def _obs(rows: list[tuple[int, int, np.ndarray]], fps: float = 30.0) -> LandmarkObservations:
    """Observations from (frame, id, corners (4, 2)) rows."""
    frame = np.array([r[0] for r in rows], dtype=np.int32)
    ids = np.array([r[1] for r in rows], dtype=np.int32)
    corners = np.array([r[2] for r in rows], dtype=float).reshape(-1, 4, 2)
    times = np.arange(int(frame.max()) + 1 if len(rows) else 1) / fps
    return observations_from_survey(frame, ids, corners, times)


def _square_px(centre: tuple[float, float], half: float = 10.0) -> np.ndarray:
    cx, cy = centre
    return np.array(
        [
            [cx - half, cy - half],
            [cx + half, cy - half],
            [cx + half, cy + half],
            [cx - half, cy + half],
        ]
    )


CAM0 = PinholeCamera(640, 480, 500.0, 500.0, 319.5, 239.5)  # no distortion


def _project_world(cam: PinholeCamera, qTw: np.ndarray, pts: np.ndarray) -> np.ndarray:
    uv, ok = cam.project(geo.transform_points(qTw, pts))
    assert ok.all()
    return uv


# --- detection: real photographs --------------------------------------------------------------


def test_single_markers_real_photo_ids_geometry_and_pnp():
    img = _read_image("singlemarkersoriginal.jpg")
    det = detect_markers(img, "DICT_6X6_250")
    assert det.ids.tolist() == [23, 40, 62, 98, 124, 203]  # sorted by id
    assert det.ids.dtype == np.int32 and det.corners.dtype == np.float32
    assert det.corners.shape == (6, 4, 2) and det.rejected_count >= 0
    h, w = img.shape[:2]
    c = det.corners.astype(float)
    assert np.all((c[..., 0] >= 0) & (c[..., 0] <= w - 1) & (c[..., 1] >= 0) & (c[..., 1] <= h - 1))
    for q in c:
        assert _is_convex(q)
        sides = np.linalg.norm(np.roll(q, -1, axis=0) - q, axis=1)
        assert sides.min() > 15.0 and sides.max() < 100.0  # ~24..48 px in this photo
        assert sides.max() / sides.min() < 2.5

    fs = cv2.FileStorage(
        str(shared_file("markers", "tutorial_camera_params.yml")), cv2.FILE_STORAGE_READ
    )
    K = fs.getNode("camera_matrix").mat()
    dist = fs.getNode("distortion_coefficients").mat()
    fs.release()
    assert K.shape == (3, 3) and dist.size == 5
    half = 0.5  # marker side unknown; any positive size gives the same reprojection
    obj = np.array([[-half, half, 0], [half, half, 0], [half, -half, 0], [-half, -half, 0]])
    for q in c:
        ok, rvec, tvec = cv2.solvePnP(obj, q, K, dist, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        assert ok
        proj, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
        err = np.linalg.norm(proj.reshape(4, 2) - q, axis=1)
        assert err.max() < 1.0  # measured 0.08..0.15 px


def test_real_photo_grey_and_bgr_agree():
    img = _read_image("singlemarkersoriginal.jpg")
    a = detect_markers(img, "DICT_6X6_250")
    b = detect_markers(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), "DICT_6X6_250")
    np.testing.assert_array_equal(a.ids, b.ids)
    np.testing.assert_allclose(a.corners, b.corners, atol=1e-4)


@pytest.mark.parametrize("refine", ["none", "subpix", "contour"])
def test_charuco_photos_marker_counts(refine):
    full = detect_markers(_read_image("choriginal.jpg"), "DICT_6X6_250", refine=refine)
    occluded = detect_markers(
        _read_image("chocclusion_original.jpg"), "DICT_6X6_250", refine=refine
    )
    assert len(full) == 17 and full.ids.tolist() == list(range(17))
    assert len(occluded) == 13
    assert set(occluded.ids.tolist()) < set(full.ids.tolist())  # 11, 13, 14, 16 hidden


def test_other_dictionaries_in_real_photo_and_a_4x4_false_positive():
    img = _read_image("singlemarkersoriginal.jpg")
    for name in ("DICT_5X5_250", "DICT_7X7_250", "DICT_APRILTAG_36h11"):
        det = detect_markers(img, name)
        assert len(det) == 0 and det.corners.shape == (0, 4, 2) and det.ids.shape == (0,)
    # A 16-bit 4x4 code is easy to mimic: the printed "fragile" (wine-glass) symbol on the
    # cardboard box decodes as DICT_4X4_50 id 17 with zero bit errors, far from every real
    # 6x6 marker. Surveys should use large dictionaries and whitelist their landmark ids.
    det = detect_markers(img, "DICT_4X4_50")
    assert det.ids.tolist() == [17]
    centre = diagonal_intersection(det.corners.astype(float))[0]
    real = diagonal_intersection(detect_markers(img, "DICT_6X6_250").corners.astype(float))
    assert centre[1] < 100.0 and np.linalg.norm(real - centre, axis=1).min() > 80.0


# --- detection: errors and settings -----------------------------------------------------------


def test_unknown_dictionary_is_named():
    img = np.full((50, 50), 255, np.uint8)
    with pytest.raises(TunnelgraphError, match="DICT_9X9_77"):
        detect_markers(img, "DICT_9X9_77")
    with pytest.raises(TunnelgraphError, match="getPredefinedDictionary"):
        detect_markers(img, "getPredefinedDictionary")  # an attribute, but not a dictionary


@pytest.mark.parametrize(
    ("image", "match"),
    [
        (np.zeros((0, 0), np.uint8), "empty"),
        (np.zeros((0, 10, 3), np.uint8), "empty"),
        (np.zeros((20, 20), np.float32), "uint8"),
        (np.zeros((20, 20), np.uint16), "uint8"),
        (np.zeros(20, np.uint8), "shape"),
        (np.zeros((20, 20, 2), np.uint8), "shape"),
        (np.zeros((2, 20, 20, 3), np.uint8), "shape"),
        ([[0, 1], [2, 3]], "numpy"),
    ],
)
def test_degenerate_images_raise(image, match):
    with pytest.raises(TunnelgraphError, match=match):
        detect_markers(image, "DICT_4X4_50")


def test_unknown_refinement_raises():
    with pytest.raises(TunnelgraphError, match="refinement"):
        detect_markers(np.full((30, 30), 255, np.uint8), "DICT_4X4_50", refine="apriltag")  # type: ignore[arg-type]


def test_detector_settings_defaults_are_opencvs_and_map_onto_parameters():
    ref = cv2.aruco.DetectorParameters()
    p = detector_parameters(DetectorSettings(), "none")
    for name in (
        "adaptiveThreshWinSizeMin",
        "adaptiveThreshWinSizeMax",
        "adaptiveThreshWinSizeStep",
        "minMarkerPerimeterRate",
        "cornerRefinementWinSize",
        "relativeCornerRefinmentWinSize",
        "cornerRefinementMaxIterations",
        "cornerRefinementMinAccuracy",
    ):
        assert getattr(p, name) == pytest.approx(getattr(ref, name)), name
    s = DetectorSettings(
        adaptive_thresh_win_size_min=5,
        adaptive_thresh_win_size_max=35,
        adaptive_thresh_win_size_step=6,
        min_marker_perimeter_rate=0.01,
        corner_refinement_win_size=7,
        relative_corner_refinement_win_size=0.5,
        corner_refinement_max_iterations=60,
        corner_refinement_min_accuracy=0.01,
    )
    p = detector_parameters(s, "subpix")
    assert (p.adaptiveThreshWinSizeMin, p.adaptiveThreshWinSizeMax) == (5, 35)
    assert p.adaptiveThreshWinSizeStep == 6 and p.cornerRefinementWinSize == 7
    assert p.cornerRefinementMaxIterations == 60
    assert p.minMarkerPerimeterRate == pytest.approx(0.01)
    assert p.relativeCornerRefinmentWinSize == pytest.approx(0.5)
    assert p.cornerRefinementMinAccuracy == pytest.approx(0.01)
    assert p.cornerRefinementMethod == cv2.aruco.CORNER_REFINE_SUBPIX
    assert (
        detector_parameters(None, "contour").cornerRefinementMethod
        == cv2.aruco.CORNER_REFINE_CONTOUR
    )


@pytest.mark.parametrize(
    "kwargs",
    [
        {"adaptive_thresh_win_size_min": 2},
        {"adaptive_thresh_win_size_min": 9, "adaptive_thresh_win_size_max": 7},
        {"adaptive_thresh_win_size_step": 0},
        {"min_marker_perimeter_rate": 0.0},
        {"corner_refinement_win_size": 0},
        {"corner_refinement_min_accuracy": float("nan")},
    ],
)
def test_detector_settings_validation(kwargs):
    with pytest.raises(TunnelgraphError):
        DetectorSettings(**kwargs)


def test_custom_settings_still_detect_real_markers():
    s = DetectorSettings(corner_refinement_win_size=3, corner_refinement_max_iterations=50)
    det = detect_markers(_read_image("singlemarkersoriginal.jpg"), "DICT_6X6_250", params=s)
    assert det.ids.tolist() == [23, 40, 62, 98, 124, 203]


# --- detection: sub-pixel accuracy on a synthetic image -------------------------------------


def test_synthetic_marker_subpixel_accuracy():
    errors: dict[str, list[np.ndarray]] = {"none": [], "subpix": [], "contour": []}
    centre_errors: dict[str, list[np.ndarray]] = {k: [] for k in errors}
    extra: list[np.ndarray] = []
    for truth, img in _synthetic_cases():
        for method in errors:
            det = detect_markers(img, "DICT_4X4_50", refine=method)  # type: ignore[arg-type]
            assert det.ids.tolist() == [7]
            c = det.corners[0].astype(float)
            errors[method].append(c - truth)
            centre_errors[method].append(
                diagonal_intersection(c[None])[0] - diagonal_intersection(truth[None])[0]
            )
            if method == "subpix":
                # An extra cv2.cornerSubPix pass with OpenCV's default 5 px window.
                crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-3)
                c2 = cv2.cornerSubPix(
                    img, det.corners[0].reshape(-1, 1, 2).copy(), (5, 5), (-1, -1), crit
                )
                extra.append(c2.reshape(4, 2) - truth)
    rms = {k: _rms(np.array(v)) for k, v in errors.items()}
    centre_rms = {k: _rms(np.array(v)) for k, v in centre_errors.items()}
    # Measured (8 poses, noise 2 grey levels): none 0.67, subpix 0.16, contour 0.77 px RMS.
    assert rms["subpix"] < 0.2
    assert rms["subpix"] < 0.5 * rms["none"]
    assert rms["contour"] > rms["subpix"]
    # The extra pass is the same algorithm again: no gain worth a second call (measured 0.159).
    assert _rms(np.array(extra)) > rms["subpix"] - 0.03
    # Corner errors are mostly a symmetric inward shift, which the diagonal intersection
    # cancels: centre RMS measured none 0.28, subpix 0.05, contour 0.02 px.
    assert centre_rms["subpix"] < 0.1 and centre_rms["contour"] < 0.1
    assert centre_rms["none"] < rms["none"]


# --- observations -----------------------------------------------------------------------------


def _foreshortened_marker(quad, seed: int, size=(400, 600)) -> np.ndarray:
    """A grey frame: DICT_4X4_50 id 7 with a two-module quiet zone, its black square warped to
    `quad` (4, 2) px (ArUco order), a 0.8 px blur and 2 DN of noise, on a dim background."""
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    sheet = np.pad(cv2.aruco.generateImageMarker(d, 7, 60), 20, constant_values=255)
    sheet = sheet.astype(np.float32) * 0.6 + 20
    src = np.array([[20, 20], [80, 20], [80, 80], [20, 80]], np.float32) - 0.5
    H = cv2.getPerspectiveTransform(src, np.asarray(quad, np.float32))
    img = cv2.warpPerspective(sheet, H, (size[1], size[0]), flags=cv2.INTER_AREA)
    cover = cv2.warpPerspective(np.ones_like(sheet), H, (size[1], size[0]))
    img = img * cover + 70.0 * (1 - cover)
    img = cv2.GaussianBlur(img, (0, 0), 0.8) + np.random.default_rng(seed).normal(0, 2, size)
    return np.clip(img, 0, 255).astype(np.uint8)


def test_zoomed_detection_maps_corners_back():
    """A marker the plain detector finds: the zoomed detection (whole frame and a box) gives
    the same corners in the frame's pixels (pixel-centre convention of the upsampling)."""
    from tunnelgraph.frontend.landmarks import detect_markers_zoomed

    quad = np.array([[300, 200], [340, 204], [340, 250], [300, 246]], float)
    img = _foreshortened_marker(quad, 0)
    plain = detect_markers(img, "DICT_4X4_50", refine="edges")
    for box in (None, (250, 150, 400, 300)):
        z = detect_markers_zoomed(img, "DICT_4X4_50", 2.0, "edges", box)
        assert list(z.ids) == list(plain.ids) == [7]
        assert np.abs(z.corners[0] - plain.corners[0]).max() < 0.15
        assert np.abs(z.corners[0] - quad).max() < 0.3


@pytest.mark.parametrize("short", [20, 28])
def test_edge_corners_of_a_foreshortened_marker(short):
    """A wall marker seen from afar: sides along the tunnel 3-4x shorter than the others. The
    edge profiles are sized by the marker's width across each edge, so the short sides measure
    their true length (sizing them by each side's own length sampled the long sides across
    neighbouring modules: 3-5 % errors on the short sides, measured)."""
    for s in range(4):
        quad = np.array([[300, 120], [300 + short, 126], [300 + short, 206], [300, 206]], float)
        quad += [0.3 * s, 0.17 * s]
        d = detect_markers(_foreshortened_marker(quad, s), "DICT_4X4_50", refine="edges")
        assert list(d.ids) == [7]
        side = np.linalg.norm(d.corners[0] - np.roll(d.corners[0], -1, axis=0), axis=1)
        true = np.linalg.norm(quad - np.roll(quad, -1, axis=0), axis=1)
        assert np.abs(side / true - 1).max() < 0.01, side / true - 1


def test_tracker_finds_small_views_a_single_frame_misses():
    """A 10 px-wide foreshortened marker over 12 noisy frames: the single-frame detector
    decodes some; the tracker (a zoomed pass on the first frame, then zoomed boxes where the
    marker was last seen) finds it in every frame the single-frame detector does and more, at
    the true corners; a tracked box never reports another marker's id."""
    from tunnelgraph.frontend.landmarks import MarkerTracker

    quad = np.array([[300, 200], [310, 205], [310, 253], [300, 248]], float)
    frames = [_foreshortened_marker(quad, s) for s in range(12)]
    plain = [7 in detect_markers(f, "DICT_4X4_50", refine="edges").ids for f in frames]
    trk = MarkerTracker("DICT_4X4_50")
    found = []
    for f in frames:
        d = trk.detect(f)
        assert set(d.ids.tolist()) <= {7}
        found.append(len(d) == 1)
        if found[-1]:
            assert np.abs(d.corners[0] - quad).max() < 1.0
    assert all(f for f, p in zip(found, plain, strict=True) if p)
    assert sum(found) >= sum(plain) + 2
    # a frame without the marker ends the track after keep_frames frames
    blank = np.full((400, 600), 70, np.uint8)
    for _ in range(trk.keep_frames + 2):
        assert len(trk.detect(blank)) == 0
    assert trk._last == {}


def test_observations_sorted_by_frame_then_id():
    c = [_square_px((100.0 + 10 * k, 100.0)) for k in range(4)]
    obs = observations_from_survey(
        np.array([3, 1, 3, 1]), np.array([5, 9, 2, 4]), np.array(c), np.array([0.0, 0.5, 1.0, 1.5])
    )
    assert obs.frame.tolist() == [1, 1, 3, 3] and obs.id.tolist() == [4, 9, 2, 5]
    np.testing.assert_array_equal(obs.time, [0.5, 0.5, 1.5, 1.5])
    np.testing.assert_array_equal(obs.corners[0], c[3])
    assert obs.corners.dtype == np.float64 and obs.frame.dtype == np.int32
    with pytest.raises(ValueError):
        obs.corners[0, 0, 0] = 1.0  # read-only record


def test_observations_validation():
    c = np.zeros((2, 4, 2))
    with pytest.raises(TunnelgraphError, match="outside"):
        observations_from_survey(np.array([0, 5]), np.array([1, 2]), c, np.zeros(3))
    with pytest.raises(TunnelgraphError, match="expected"):
        observations_from_survey(np.array([0, 1]), np.array([1]), c, np.zeros(3))
    with pytest.raises(TunnelgraphError, match="integers"):
        observations_from_survey(np.array([0.0, 1.0]), np.array([1, 2]), c, np.zeros(3))
    with pytest.raises(TunnelgraphError, match="finite"):
        LandmarkObservations(np.array([0]), np.array([1]), np.full((1, 4, 2), np.nan), np.zeros(1))
    empty = observations_from_survey(
        np.zeros(0, int), np.zeros(0, int), np.zeros((0, 4, 2)), np.zeros(3)
    )
    assert len(empty) == 0


def test_observations_from_tiny_sim_round_trip(tiny_sim):
    f = tiny_sim.survey.frames
    obs = observations_from_survey(f.lm_frame, f.lm_id, f.lm_corners, f.time)
    assert len(obs) == f.lm_frame.shape[0] > 0
    key = obs.frame.astype(np.int64) * 100000 + obs.id
    assert np.all(np.diff(key) >= 0)
    np.testing.assert_array_equal(obs.time, f.time[obs.frame])
    order = np.lexsort((f.lm_id, f.lm_frame))
    np.testing.assert_array_equal(obs.frame, f.lm_frame[order])
    np.testing.assert_array_equal(obs.id, f.lm_id[order])
    np.testing.assert_array_equal(obs.corners, f.lm_corners[order].astype(np.float64))


# --- rays -------------------------------------------------------------------------------------


def test_marker_rays_diagonals_exact_corner_mean_biased():
    cam = PinholeCamera(1280, 720, 700.0, 690.0, 639.5, 359.5, (-0.12, 0.05, 0.001, -0.0005, 0.0))
    # A 0.4 m marker 2.5 m away, strongly tilted (60 deg about y, 20 deg about x).
    qTm = geo.make_pose(geo.rot_y(np.deg2rad(60.0)) @ geo.rot_x(np.deg2rad(20.0)), [0.6, -0.3, 2.5])
    h = 0.2
    local = np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])
    q_corners = geo.transform_points(qTm, local)
    uv, ok = cam.project(q_corners)
    assert ok.all()
    truth = qTm[:2, 3] / qTm[2, 3]  # the marker centre on z = 1
    rays = marker_rays(uv[None], cam)
    np.testing.assert_allclose(rays[0], truth, atol=1e-12)
    mean = cam.normalized(uv).mean(axis=0)
    bias = np.linalg.norm(mean - truth)
    assert bias > 1e-3  # measured 2.5e-3 (~1.7 px at f = 700)
    # Intersecting the distorted pixel diagonals and undistorting afterwards is also biased.
    wrong = cam.normalized(diagonal_intersection(uv[None]))[0]
    assert np.linalg.norm(wrong - truth) > 1e-5


def test_diagonal_intersection_degenerate_rows_are_nan():
    good = _square_px((5.0, 5.0), 1.0)
    flat = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])  # collinear
    bowtie = good[[0, 2, 1, 3]]  # self-intersecting: diagonals do not cross inside
    out = diagonal_intersection(np.stack([good, flat, bowtie]))
    np.testing.assert_allclose(out[0], [5.0, 5.0])
    assert np.isnan(out[1]).all() and np.isnan(out[2]).all()
    assert marker_rays(np.zeros((0, 4, 2)), CAM0).shape == (0, 2)
    with pytest.raises(TunnelgraphError):
        marker_rays(np.zeros((3, 2)), CAM0)


def test_marker_rays_tiny_sim_close_to_truth(tiny_sim, tiny_config):
    f = tiny_sim.survey.frames
    truth = tiny_sim.truth
    obs = observations_from_survey(f.lm_frame, f.lm_id, f.lm_corners, f.time)
    # the true camera: the survey's assumed one carries the simulated calibration error
    cam = truth.registration_camera
    rays = marker_rays(obs.corners, cam)
    # True centre: the square's centre (= its diagonal intersection) seen from wTq.
    j = np.searchsorted(truth.landmark_ids, obs.id)
    assert np.array_equal(truth.landmark_ids[j], obs.id)
    w_centre = truth.landmark_corners[j].mean(axis=1)
    qTw = geo.invert_pose(truth.wTq[obs.frame])
    q_centre = np.einsum("kij,kj->ki", qTw[:, :3, :3], w_centre) + qTw[:, :3, 3]
    expected = q_centre[:, :2] / q_centre[:, 2:]
    assert np.all(np.isfinite(rays))
    # the simulator adds Gaussian noise of sigma_c px to each corner coordinate; propagated to
    # the ray, the squared Mahalanobis error of each ray is chi^2 with 2 dof: P(m > x) = e^-x/2
    sigma_c = tiny_config.simulation.landmarks.corner_noise_px
    cov = ray_covariances(obs.corners, cam, sigma_c)
    e = rays - expected
    m = np.einsum("ki,kij,kj->k", e, np.linalg.inv(cov), e)
    n = m.size
    assert m.max() <= 2 * np.log(n / 1e-4)  # the largest of n: exceeded with p = 1e-4
    # median 2 ln 2, to 4 sigma of the sample median: 1 / (2 pdf(median) sqrt(n)) = 2 / sqrt(n)
    assert np.median(m) == pytest.approx(2 * np.log(2), abs=4 * 2 / np.sqrt(n))


def ray_covariances(corners: np.ndarray, cam: PinholeCamera, sigma_px: float) -> np.ndarray:
    """(K, 2, 2) covariance of marker_rays (z = 1 plane) from independent corner noise of
    sigma_px per pixel coordinate: first-order propagation through the undistortion and the
    diagonal intersection, Jacobian by central differences (step 1e-3 px)."""
    c = np.asarray(corners, dtype=np.float64)
    J = np.zeros((c.shape[0], 2, 8))
    for k in range(8):
        dc = np.zeros(8)
        dc[k] = 1e-3
        dc = dc.reshape(4, 2)
        J[:, :, k] = (marker_rays(c + dc, cam) - marker_rays(c - dc, cam)) / 2e-3
    return sigma_px**2 * np.einsum("kij,klj->kil", J, J)


# --- eq. 5-7 ----------------------------------------------------------------------------------


def test_stabilization_params_hand_computed():
    s_r, t_r = stabilization_params([0.1, 0.2], [0.4, 0.6], [0.0, 0.1], [0.15, 0.3])
    # |(0.3, 0.4)| = 0.5 ; |(0.15, 0.2)| = 0.25 -> s_r = 2 ; t_r = (0.1, 0.2) - (0.0, 0.1)
    assert s_r == pytest.approx(2.0, abs=1e-15)
    np.testing.assert_allclose(t_r, [0.1, 0.1], atol=1e-15)
    x_hat = stabilize_rays(np.array([[0.5, 0.3], [0.1, 0.1]]), s_r, t_r)
    np.testing.assert_allclose(x_hat, [[0.2, 0.1], [0.0, 0.0]], atol=1e-15)  # (x - t) / 2


def _rays_from(camera_centre: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Rays on z = 1 of world points for an unrotated camera at camera_centre."""
    d = pts - camera_centre
    return d[:, :2] / d[:, 2:]


def test_parallel_translation_same_depth_is_removed_exactly():
    rng = np.random.default_rng(5)
    z = 4.0
    landmarks = np.array([[0.7, -0.4, z], [-0.9, 0.3, z]])
    laser = np.column_stack([rng.uniform(-2, 2, (50, 2)), np.full(50, z)])
    ref_c = np.zeros(3)
    for move in ([0.13, -0.07, 0.0], [-0.4, 0.25, 0.0]):
        c = np.array(move)
        l_ref, l_s = _rays_from(ref_c, landmarks), _rays_from(c, landmarks)
        s_r, t_r = stabilization_params(l_s[0], l_s[1], l_ref[0], l_ref[1])
        assert s_r == pytest.approx(1.0, abs=1e-12)
        for about in ("origin", "landmark"):
            x_hat = stabilize_rays(_rays_from(c, laser), s_r, t_r, about=about, x_L1_ref=l_ref[0])
            np.testing.assert_allclose(x_hat, _rays_from(ref_c, laser), rtol=0, atol=1e-12)


def test_pure_scale_with_l1_at_origin_is_removed_exactly():
    rng = np.random.default_rng(6)
    z = 5.0
    landmarks = np.array([[0.0, 0.0, z], [1.1, -0.6, z]])  # L1 on the optical axis
    laser = np.column_stack([rng.uniform(-2, 2, (40, 2)), np.full(40, z)])
    for dz in (0.3, -0.45):
        c = np.array([0.0, 0.0, dz])  # camera moves along its axis
        l_ref, l_s = _rays_from(np.zeros(3), landmarks), _rays_from(c, landmarks)
        s_r, t_r = stabilization_params(l_s[0], l_s[1], l_ref[0], l_ref[1])
        assert s_r == pytest.approx(z / (z - dz), abs=1e-12)
        np.testing.assert_allclose(t_r, 0.0, atol=1e-15)
        x_hat = stabilize_rays(_rays_from(c, laser), s_r, t_r)
        np.testing.assert_allclose(x_hat, _rays_from(np.zeros(3), laser), rtol=0, atol=1e-12)


def test_paper_order_scales_about_origin_variant_about_landmark():
    """With L1 off the axis, the paper's eq. 5 leaves a residual; the landmark variant does not."""
    z = 5.0
    landmarks = np.array([[0.8, 0.5, z], [-0.7, -0.2, z]])
    laser = np.array([[1.5, -1.0, z], [-1.2, 1.4, z], [0.0, 0.0, z]])
    c = np.array([0.0, 0.0, 0.5])
    l_ref, l_s = _rays_from(np.zeros(3), landmarks), _rays_from(c, landmarks)
    s_r, t_r = stabilization_params(l_s[0], l_s[1], l_ref[0], l_ref[1])
    ref = _rays_from(np.zeros(3), laser)
    paper = stabilize_rays(_rays_from(c, laser), s_r, t_r)
    variant = stabilize_rays(_rays_from(c, laser), s_r, t_r, about="landmark", x_L1_ref=l_ref[0])
    np.testing.assert_allclose(variant, ref, rtol=0, atol=1e-12)
    # Paper: x_hat = (x - t) / s  =>  every ray is off by -x_L1(ref) (1 - 1/s).
    np.testing.assert_allclose(
        paper - ref, np.broadcast_to(-l_ref[0] * (1 - 1 / s_r), ref.shape), atol=1e-12
    )
    assert np.abs(paper - ref).max() > 1e-3
    # And the paper's form maps L1 itself to x_L1(ref) / s_r, not x_L1(ref).
    np.testing.assert_allclose(stabilize_rays(l_s[:1], s_r, t_r)[0], l_ref[0] / s_r, atol=1e-12)


def test_stabilization_errors():
    with pytest.raises(TunnelgraphError, match="coincide"):
        stabilization_params([0, 0], [1, 1], [0.2, 0.2], [0.2, 0.2])
    with pytest.raises(TunnelgraphError, match="2-vectors"):
        stabilization_params([0, 0, 1], [1, 1], [0, 0], [1, 0])
    with pytest.raises(TunnelgraphError, match="finite"):
        stabilization_params([np.nan, 0], [1, 1], [0, 0], [1, 0])
    with pytest.raises(TunnelgraphError, match="s_r"):
        stabilize_rays(np.zeros((3, 2)), 0.0, [0, 0])
    with pytest.raises(TunnelgraphError, match="x_L1_ref"):
        stabilize_rays(np.zeros((3, 2)), 1.0, [0, 0], about="landmark")
    with pytest.raises(TunnelgraphError, match="about"):
        stabilize_rays(np.zeros((3, 2)), 1.0, [0, 0], about="centre")  # type: ignore[arg-type]
    with pytest.raises(TunnelgraphError, match="rays"):
        stabilize_rays(np.zeros((3, 3)), 1.0, [0, 0])
    assert stabilize_rays(np.zeros((0, 2)), 1.5, [0.1, 0.0]).shape == (0, 2)


# --- pair choice ------------------------------------------------------------------------------


def test_choose_pair_most_frames_then_separation():
    rows = []
    # frame 0 (section 1): markers 1, 2, 3, 4; 1-2 far apart, 3-4 close together.
    centres = {1: (50.0, 240.0), 2: (590.0, 240.0), 3: (300.0, 200.0), 4: (340.0, 200.0)}
    for f in range(6):
        for mid, c in centres.items():
            if mid == 4 and f in (2, 3):  # 4 drops out: pairs with 4 seen in fewer frames
                continue
            rows.append((f, mid, _square_px(c)))
    obs = _obs(rows)
    pair = choose_landmark_pair(obs, 0, 5)
    # 1-2, 1-3, 2-3 all co-visible in 6 frames; 1-2 has the largest separation.
    assert pair == LandmarkPair(1, 2, ref_frame=0, ref_delay=0, covisible_frames=6)
    # Restricted to frames 2..3, marker 4 is missing, same answer with ref frame 2.
    assert choose_landmark_pair(obs, 2, 3) == LandmarkPair(1, 2, 2, 0, 2)


def test_choose_pair_prefers_covisibility_over_separation():
    rows = []
    for f in range(5):
        rows.append((f, 10, _square_px((100.0, 100.0))))
        rows.append((f, 11, _square_px((140.0, 100.0))))
        if f == 0:
            rows.append((f, 12, _square_px((600.0, 400.0))))  # far, but seen once
    assert choose_landmark_pair(_obs(rows), 0, 4) == LandmarkPair(10, 11, 0, 0, 5)


def test_choose_pair_none_when_section_one_lacks_two_markers_and_delayed_reference():
    rows = [(0, 7, _square_px((100.0, 100.0)))]
    for f in range(1, 8):
        rows.append((f, 7, _square_px((100.0, 100.0))))
        if f >= 3:
            rows.append((f, 8, _square_px((400.0, 300.0))))
    obs = _obs(rows)
    assert choose_landmark_pair(obs, 0, 7) is None  # the paper's rule: section 1 only
    assert choose_landmark_pair(obs, 0, 7, max_ref_delay=2) is None  # pair first seen at 3
    pair = choose_landmark_pair(obs, 0, 7, max_ref_delay=5)
    assert pair == LandmarkPair(7, 8, ref_frame=3, ref_delay=3, covisible_frames=5)
    assert choose_landmark_pair(obs, 0, 0) is None  # a one-frame cycle with one marker
    with pytest.raises(TunnelgraphError):
        choose_landmark_pair(obs, 5, 4)
    with pytest.raises(TunnelgraphError):
        choose_landmark_pair(obs, 0, 4, max_ref_delay=-1)


def test_choose_pair_ignores_duplicate_ids():
    rows = []
    for f in range(4):
        rows.append((f, 1, _square_px((100.0, 100.0))))
        rows.append((f, 2, _square_px((500.0, 100.0))))
        rows.append((f, 3, _square_px((300.0, 300.0))))
        if f == 0:
            rows.append((f, 2, _square_px((520.0, 300.0))))  # id 2 twice in section 1
    pair = choose_landmark_pair(_obs(rows), 0, 3)
    assert pair is not None and pair.ref_frame == 0 and 2 not in (pair.id1, pair.id2)
    assert (pair.id1, pair.id2) == (1, 3)


def test_choose_pair_tiny_sim_cycle_one(tiny_sim):
    f = tiny_sim.survey.frames
    obs = observations_from_survey(f.lm_frame, f.lm_id, f.lm_corners, f.time)
    for cyc in tiny_sim.survey.cycles:
        pair = choose_landmark_pair(obs, cyc.first_frame, cyc.last_frame)
        if cyc.index == 1:
            assert pair is not None
        if pair is None:
            continue
        assert pair.ref_frame == cyc.first_frame and pair.id1 < pair.id2
        first_ids = set(obs.id[obs.frame == cyc.first_frame].tolist())
        assert {pair.id1, pair.id2} <= first_ids
        assert pair.covisible_frames > 0.8 * (cyc.last_frame - cyc.first_frame + 1)


# --- stabilize_cycle --------------------------------------------------------------------------


def _translating_scene(n_frames: int = 6, drop: tuple[int, ...] = (2,)):
    """Camera translating parallel to a wall at depth 4 m: markers and laser on the wall."""
    rng = np.random.default_rng(11)
    z = 4.0
    h = 0.15
    local = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])  # TL TR BR BL
    centres = {5: np.array([-0.8, -0.3, z]), 6: np.array([0.9, 0.4, z])}
    laser_w = np.column_stack([rng.uniform(-1.5, 1.5, (30, 2)), np.full(30, z)])
    moves = np.column_stack([rng.normal(0, 0.05, (n_frames, 2)), np.zeros(n_frames)])
    moves[0] = 0.0
    rows, laser_rays, ref_rays = [], [], None
    for f in range(n_frames):
        qTw = geo.make_pose(np.eye(3), -moves[f])
        for mid, c in centres.items():
            if mid == 6 and f in drop:
                continue
            rows.append((f, mid, _project_world(CAM0, qTw, local + c)))
        rays = CAM0.normalized(_project_world(CAM0, qTw, laser_w))
        laser_rays.append(rays)
        if f == 0:
            ref_rays = rays
    return _obs(rows), laser_rays, ref_rays


def test_stabilize_cycle_translation_exact_and_flags():
    obs, laser_rays, ref_rays = _translating_scene()
    pair = choose_landmark_pair(obs, 0, 5)
    assert pair is not None and (pair.id1, pair.id2, pair.ref_frame) == (5, 6, 0)
    res = stabilize_cycle(laser_rays, obs, pair, CAM0, first_frame=0)
    assert res.frames.tolist() == list(range(6))
    assert res.stabilized.tolist() == [True, True, False, True, True, True]
    assert res.fraction_stabilized == pytest.approx(5 / 6)
    for i in range(6):
        if res.stabilized[i]:
            np.testing.assert_allclose(res.rays[i], ref_rays, rtol=0, atol=1e-12)
            assert res.s_r[i] == pytest.approx(1.0, abs=1e-12)
        else:
            np.testing.assert_array_equal(res.rays[i], laser_rays[i])  # raw, untouched
            assert np.isnan(res.s_r[i]) and np.isnan(res.t_r[i]).all()
    np.testing.assert_allclose(res.t_r[0], 0.0, atol=1e-15)
    assert res.s_r[0] == 1.0
    assert not res.rays[1].flags.writeable


def test_stabilize_cycle_without_pair_flags_everything():
    obs, laser_rays, _ = _translating_scene()
    res = stabilize_cycle(laser_rays, obs, None, CAM0, first_frame=0)
    assert not res.stabilized.any() and res.pair is None
    for a, b in zip(res.rays, laser_rays, strict=True):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(TunnelgraphError, match="reference frame"):
        stabilize_cycle(laser_rays, obs, LandmarkPair(5, 6, ref_frame=2), CAM0, first_frame=0)
    with pytest.raises(TunnelgraphError, match="laser_rays"):
        stabilize_cycle([np.zeros((3, 3))], obs, None, CAM0, first_frame=0)


def test_stabilize_cycle_tiny_sim(tiny_sim, tiny_config):
    """Eq. 6-7 against the truth: the simulator's registration camera drifts (known wTq per
    frame), so the true s_r and t_r follow from projecting the true marker centres; the
    detected corners carry Gaussian noise of sigma_c px, which bounds the difference."""
    s = tiny_sim.survey
    f = s.frames
    cam = s.registration_camera
    obs = observations_from_survey(f.lm_frame, f.lm_id, f.lm_corners, f.time)
    cyc = s.cycles[0]
    pair = choose_landmark_pair(obs, cyc.first_frame, cyc.last_frame)
    assert pair is not None
    truth = tiny_sim.truth

    def true_rays(frames: np.ndarray, marker: int) -> np.ndarray:  # true centres, z = 1 of Q
        j = int(np.searchsorted(truth.landmark_ids, marker))
        centre = truth.landmark_corners[j].mean(axis=0)
        qTw = geo.invert_pose(truth.wTq[frames])
        q = np.einsum("kij,j->ki", qTw[:, :3, :3], centre) + qTw[:, :3, 3]
        return q[:, :2] / q[:, 2:]

    frames = range(cyc.first_frame, cyc.last_frame + 1)
    seen = [
        obs.unique_corners(i, pair.id1) is not None and obs.unique_corners(i, pair.id2) is not None
        for i in frames
    ]
    both = np.array([i for i, v in zip(frames, seen, strict=True) if v], dtype=np.int64)
    assert pair.ref_frame in both
    l1, l2 = true_rays(both, pair.id1), true_rays(both, pair.id2)
    ref = int(np.searchsorted(both, pair.ref_frame))
    dist = np.linalg.norm(l1 - l2, axis=1)
    s_true = dist / dist[ref]  # eq. 6 on the true rays
    t_true = l1 - l1[ref]  # eq. 7 on the true rays
    # the simulator adds Gaussian noise of sigma_c px to each corner coordinate; propagated to
    # first order: t_r differences two rays, s_r divides two distances |L1 - L2|
    sigma_c = tiny_config.simulation.landmarks.corner_noise_px
    assert sigma_c > 0
    c1 = ray_covariances(np.stack([obs.unique_corners(i, pair.id1) for i in both]), cam, sigma_c)
    c2 = ray_covariances(np.stack([obs.unique_corners(i, pair.id2) for i in both]), cam, sigma_c)
    u = (l1 - l2) / dist[:, None]
    var_d = np.einsum("ki,kij,kj->k", u, c1 + c2, u)  # of |L1 - L2|
    sigma_s = s_true * np.sqrt(var_d / dist**2 + var_d[ref] / dist[ref] ** 2)
    sigma_t = np.sqrt(np.diagonal(c1 + c1[ref], axis1=1, axis2=2))
    sigma_t[ref] = 0.0  # the reference itself: t_r = 0, s_r = 1 exactly
    sigma_s[ref] = 0.0
    laser = [
        cam.normalized(f.q_pixels(i)) if len(f.q_pixels(i)) else np.zeros((0, 2)) for i in frames
    ]
    for about in ("origin", "landmark"):
        res = stabilize_cycle(laser, obs, pair, cam, cyc.first_frame, about=about)
        assert res.stabilized.tolist() == seen
        assert res.stabilized.sum() == pair.covisible_frames
        ok = res.stabilized
        np.testing.assert_array_equal(res.frames[ok], both)
        # 5 sigma: exceeded with p ~ 6e-7 per value (a few hundred values here)
        assert np.all(np.abs(res.s_r[ok] - s_true) <= 5 * sigma_s + 1e-12)
        assert np.all(np.abs(res.t_r[ok] - t_true) <= 5 * sigma_t + 1e-12)
        for i in np.flatnonzero(~ok):
            np.testing.assert_array_equal(res.rays[i], laser[i])
        # The L1 ray is mapped onto its reference ray exactly by the landmark variant.
        if about == "landmark":
            l1_obs_ref = marker_rays(obs.unique_corners(pair.ref_frame, pair.id1)[None], cam)[0]
            for i in np.flatnonzero(ok)[:10]:
                l1_obs = marker_rays(obs.unique_corners(int(res.frames[i]), pair.id1)[None], cam)
                x = stabilize_rays(
                    l1_obs, res.s_r[i], res.t_r[i], about="landmark", x_L1_ref=l1_obs_ref
                )
                np.testing.assert_allclose(x[0], l1_obs_ref, atol=1e-12)


def test_edge_refinement_on_real_photographs_keeps_every_marker():
    """On the real photographs the edge-fitted corners find the same markers and stay within
    a module of OpenCV's (measured: median 0.3-0.5 px apart, at most 2 px on 24 px markers)."""
    for name in ("singlemarkersoriginal.jpg", "choriginal.jpg"):
        img = _read_image(name)
        a = detect_markers(img, "DICT_6X6_250")
        b = detect_markers(img, "DICT_6X6_250", refine="edges")
        assert list(a.ids) == list(b.ids) and len(a) >= 6
        d = np.linalg.norm(a.corners - b.corners, axis=2)
        side = np.linalg.norm(a.corners - np.roll(a.corners, -1, axis=1), axis=2).mean(axis=1)
        assert np.median(d) < 0.8 and np.all(d < side[:, None] / 8)
