"""The frame renderer's layers against their geometry: line profiles, markers, the colour
test and blob filtering, the blink's exposure, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from tunnelgraph import geometry as geo
from tunnelgraph.cameras import PinholeCamera
from tunnelgraph.config import SimulationConfig
from tunnelgraph.frontend.landmarks import detect_markers
from tunnelgraph.frontend.laserline import LineSettings, laser_centres, laser_score, line_mask
from tunnelgraph.sim.media import exposure_on
from tunnelgraph.sim.render import (
    LaserView,
    Look,
    Marker,
    aruco_sheet,
    draw_lines,
    make_scene,
    render_view,
)
from tunnelgraph.sim.simulate import build_tunnel

CAM = PinholeCamera(480, 270, 300.0, 300.0, 239.5, 134.5, (-0.05, 0.01, 0.0, 0.0, 0.0))
# camera at chainage 5 m, 3 m up, looking along the tunnel (z_c = world x)
WTC = geo.make_pose(np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]]), (5.0, 0.0, 3.0))


@pytest.fixture(scope="module")
def tunnel():
    return build_tunnel(SimulationConfig())


def _scene(tunnel, markers=(), signs=()):
    lamps = [[6.0, 3.0, 4.0]]
    return make_scene(tunnel, lamps, signs, tuple(markers), Look(), np.random.default_rng(0))


def test_draw_lines_profile_is_the_requested_gaussian():
    img = np.zeros((41, 200, 1), np.float32)
    u = np.linspace(10, 190, 50)
    uv = np.stack([u, np.full_like(u, 20.3)], axis=1)
    sigma = np.linspace(1.0, 2.0, 50)  # widening along the line
    draw_lines(img, [(uv, sigma, np.full(50, 100.0), False)], [1.0])
    for col, s_want in ((30, 1.0 + 20 / 180), (170, 1.0 + 160 / 180)):
        p = img[:, col, 0].astype(float)
        v = np.arange(41)
        mean = (p * v).sum() / p.sum()
        sd = np.sqrt((p * (v - mean) ** 2).sum() / p.sum())
        assert mean == pytest.approx(20.3, abs=0.01)
        assert sd == pytest.approx(s_want, rel=0.03)
        assert p.max() == pytest.approx(100 * np.exp(-0.5 * (0.3 / s_want) ** 2), rel=0.02)


def test_marker_is_drawn_where_its_corners_project(tunnel):
    albedo, ratio = aruco_sheet("DICT_4X4_50", 7)
    h, hs = 0.2, 0.2 * ratio
    c = np.array([8.0, 0.3, 3.2])
    sheet = c + np.array([[0, hs, hs], [0, -hs, hs], [0, -hs, -hs], [0, hs, -hs]])
    inner = c + np.array([[0, h, h], [0, -h, h], [0, -h, -h], [0, h, -h]])
    scene = _scene(tunnel, [Marker(sheet, albedo)])
    # lit but not saturated: a saturated white shrinks the black square by ~0.5 px (measured)
    look = Look(blur_px=0.0, read_noise_dn=0.0, shot_gain=0.0, lamp_power=3000.0)
    img, _ = render_view(CAM, WTC, scene, look, None, seed=1)
    det = detect_markers(img, "DICT_4X4_50")
    assert list(det.ids) == [7]
    want, ok = CAM.project(geo.transform_points(geo.invert_pose(WTC), inner))
    assert ok.all()
    err = np.linalg.norm(det.corners[0] - want, axis=1)
    assert err.max() < 0.3, err  # 0.10-0.14 px measured


def test_colour_test_and_blob_filter():
    h, w = 120, 300
    img = np.full((h, w, 3), 20, np.uint8)
    green = (40, 220, 30)  # BGR
    img[60:63, 10:290] = green  # a line, 3 px thick
    yy, xx = np.mgrid[0:h, 0:w]
    img[(xx - 150) ** 2 + (yy - 75) ** 2 < 15**2] = green  # a sign touching the line
    img[(xx - 40) ** 2 + (yy - 20) ** 2 < 10**2] = green  # a sign on its own
    img[(xx - 250) ** 2 + (yy - 20) ** 2 < 12**2] = 250  # a white lamp
    img[100:102, 100:102] = green  # a speck
    score = laser_score(img)
    assert score[20, 250] == 0 and score[5, 5] == 0  # white and grey score nothing
    m = line_mask(score, LineSettings())
    assert not m[20, 40] and not m[101, 100] and not m[75, 150]
    assert m[61, 10:120].all() and m[61, 185:290].all()  # the line survives beside the sign
    got = laser_centres(img, LineSettings(), centre=(150.0, -2000.0))
    # the bins at the cut see a ragged cross-section of this hard-edged line: 0.08 px there
    assert len(got.uv) > 10 and np.all(np.abs(got.uv[:, 1] - 61.0) < 0.1)


def test_exposure_integrates_the_blink():
    cfg = SimulationConfig()  # blink 10 s, 0.2 s off; exposure 8 ms
    e = cfg.render.exposure_s
    t = np.array([0.0, 0.1, 0.2 - e / 2, 0.2, 5.0])
    assert np.allclose(exposure_on(cfg, t), [0.0, 0.0, 0.5, 1.0, 1.0])


def test_render_view_is_deterministic_and_the_truth_is_the_projection(tunnel):
    phi = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    ring = np.stack([np.full_like(phi, 9.0), 3.0 * np.cos(phi), 3.0 + 2.5 * np.sin(phi)], axis=1)
    view = LaserView(ring, np.ones(400, bool), np.array([8.5, 0, 3.0]), np.array([1.0, 0, 0]), 1.0)
    scene = _scene(tunnel)
    a, line_a = render_view(CAM, WTC, scene, Look(), view, seed=4)
    b, _ = render_view(CAM, WTC, scene, Look(), view, seed=4)
    c, _ = render_view(CAM, WTC, scene, Look(), view, seed=5)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    uv, ok = CAM.project(geo.transform_points(geo.invert_pose(WTC), ring))
    assert np.allclose(line_a, uv[ok])
    off = LaserView(ring, np.ones(400, bool), view.origin_w, view.normal_w, 0.0)
    d, line_d = render_view(CAM, WTC, scene, Look(), off, seed=4)
    assert len(line_d) == 0
    s = LineSettings()
    assert len(laser_centres(a, s).uv) > 250 and len(laser_centres(d, s).uv) == 0


def test_blink_background_cancels_static_green_light():
    """A green cable is line-like, so no shape test removes it; the laser-off frame of the
    blink does: its score is subtracted from the laser-on frame's."""
    h, w = 200, 300
    base = np.full((h, w, 3), 20, np.uint8)
    base[40:43, 20:280] = (40, 200, 30)  # the cable, static
    yy, xx = np.mgrid[0:h, 0:w]
    prof = np.exp(-0.5 * (np.hypot(xx - 150, yy - 100) - 80) ** 2)  # the ring, sigma 1 px
    on = base + prof[..., None] * np.array([20.0, 180.0, 10.0])  # light adds (and saturates)
    on = np.clip(np.round(on), 0, 255).astype(np.uint8)
    s = LineSettings()
    plain = laser_centres(on, s, centre=(150.0, 100.0))
    blinked = laser_centres(on, s, centre=(150.0, 100.0), background=laser_score(base))
    r_plain = np.hypot(plain.uv[:, 0] - 150, plain.uv[:, 1] - 100)
    r_blink = np.hypot(blinked.uv[:, 0] - 150, blinked.uv[:, 1] - 100)
    assert np.mean(np.abs(r_plain - 80) > 2) > 0.05  # the cable pulls some bins off the ring
    # all but the few bins where the ring saturates on the cable
    assert len(blinked.uv) > 230 and np.mean(np.abs(r_blink - 80) < 0.2) > 0.98


@pytest.mark.parametrize("ahead,subpix_min", [(3.0, 0.15), (7.0, 1.0)])
def test_edge_corners_remove_the_blur_bias_of_small_markers(tunnel, ahead, subpix_min):
    """OpenCV's corner refinement pulls a blurred marker's corners into the black square (the
    marker measures small: the survey's metric scale); corners from the fitted edges do not
    (tools/bench_markers.py: 0.27 / 1.86 px inward for 40 / 17 px markers, edges <= 0.05)."""
    albedo, ratio = aruco_sheet("DICT_4X4_50", 7)
    c = np.array([5.0 + ahead, 0.3, 3.2])
    sq = np.array([[0, 1, 1], [0, -1, 1], [0, -1, -1], [0, 1, -1]], float)
    scene = _scene(tunnel, [Marker(c + 0.2 * ratio * sq, albedo)])
    look = Look(lamp_power=3000.0)  # blur 0.7 px, noise on
    img, _ = render_view(CAM, WTC, scene, look, None, seed=2)
    want, _ = CAM.project(geo.transform_points(geo.invert_pose(WTC), c + 0.2 * sq))
    inward = want.mean(axis=0) - want
    inward /= np.linalg.norm(inward, axis=1, keepdims=True)
    bias = {}
    for refine in ("subpix", "edges"):
        det = detect_markers(img, "DICT_4X4_50", refine=refine)
        assert list(det.ids) == [7]
        bias[refine] = float(np.sum((det.corners[0] - want) * inward, axis=1).mean())
    assert bias["subpix"] > subpix_min and abs(bias["edges"]) < 0.1, bias
