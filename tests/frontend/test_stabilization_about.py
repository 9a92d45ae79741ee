"""The three readings of eq. 5's scale centre (`frontend.stabilization.about`) on constructed rays.

An image drift that is a pure shift and scale, x(s) = c0 + k (x(ref) - c0) + b, is undone
exactly by scaling about L1's reference ray or about the landmarks' centroid, whatever c0 is;
the paper's reading (scaling about the image origin) leaves every ray off by
-(1 - 1/s_r) x_L1(ref), i.e. proportionally to L1's offset from the optical axis.
"""

from __future__ import annotations

import numpy as np
import pytest

from tunnelgraph import geometry as geo
from tunnelgraph.cameras import PinholeCamera
from tunnelgraph.config import StabilizationConfig
from tunnelgraph.errors import TunnelgraphError
from tunnelgraph.frontend.landmarks import (
    choose_landmark_pair,
    observations_from_survey,
    stabilization_params,
    stabilize_cycle,
    stabilize_rays,
)
from tunnelgraph.frontend.run import settings_from_config

L1_REF = np.array([0.42, -0.17])  # off the optical axis
L2_REF = np.array([-0.31, 0.26])
CENTROID_REF = 0.5 * (L1_REF + L2_REF)


def _drift(x: np.ndarray, k: float, centre: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """Rays after an image scale k about `centre` followed by a shift (all on z = 1)."""
    return centre + k * (np.asarray(x) - centre) + shift


def _readings(x_s: np.ndarray, l1_s: np.ndarray, l2_s: np.ndarray) -> dict[str, np.ndarray]:
    """Every reading of eq. 5 applied to rays x_s with the landmarks seen at l1_s, l2_s."""
    s_r, t_r = stabilization_params(l1_s, l2_s, L1_REF, L2_REF)
    return {
        about: stabilize_rays(
            x_s, s_r, t_r, about=about, x_L1_ref=L1_REF, x_L2_ref=L2_REF, x_L2_s=l2_s
        )
        for about in ("origin", "landmark", "centroid")
    }


CENTRES = {
    "origin": np.zeros(2),
    "landmark": L1_REF,
    "centroid": CENTROID_REF,
    "elsewhere": np.array([-0.6, 0.45]),
}


@pytest.mark.parametrize("centre", list(CENTRES))
@pytest.mark.parametrize("k", [0.93, 1.08])
def test_shift_and_scale_is_undone_by_landmark_and_centroid(centre: str, k: float) -> None:
    rng = np.random.default_rng(3)
    x_ref = rng.uniform(-0.8, 0.8, (40, 2))
    c0, b = CENTRES[centre], np.array([0.021, -0.013])
    x_s = _drift(x_ref, k, c0, b)
    l1_s, l2_s = _drift(L1_REF, k, c0, b), _drift(L2_REF, k, c0, b)
    out = _readings(np.vstack([x_s, l1_s, l2_s]), l1_s, l2_s)
    want = np.vstack([x_ref, L1_REF, L2_REF])
    for about in ("landmark", "centroid"):
        np.testing.assert_allclose(out[about], want, rtol=0, atol=1e-13, err_msg=about)
    # The paper's reading: scaling about the origin after removing L1's shift leaves every ray
    # off by the same -(1 - 1/s_r) x_L1(ref), here s_r = k.
    leak = -(1.0 - 1.0 / k) * L1_REF
    np.testing.assert_allclose(out["origin"] - want, np.broadcast_to(leak, want.shape), atol=1e-13)
    assert np.linalg.norm(leak) > 1e-3  # a real leak, not a rounding residue


def test_origin_reading_is_exact_without_scale_change_or_with_l1_on_the_axis() -> None:
    rng = np.random.default_rng(4)
    x_ref = rng.uniform(-0.8, 0.8, (30, 2))
    b = np.array([-0.034, 0.018])
    # k = 1: a pure image shift is removed by every reading.
    out = _readings(_drift(x_ref, 1.0, CENTRES["elsewhere"], b), L1_REF + b, L2_REF + b)
    for about, x in out.items():
        np.testing.assert_allclose(x, x_ref, rtol=0, atol=1e-13, err_msg=about)
    # L1 on the optical axis and the scale about it: the paper's reading is exact as well.
    l1, l2, k = np.zeros(2), np.array([0.5, 0.2]), 1.07
    s_r, t_r = stabilization_params(k * l1, k * l2, l1, l2)
    np.testing.assert_allclose(stabilize_rays(k * x_ref, s_r, t_r), x_ref, rtol=0, atol=1e-13)


def test_baseline_turn_is_split_between_the_landmarks_by_the_centroid_reading() -> None:
    """A drift that also turns the landmark baseline (not a shift + scale): the landmark
    reading maps L1 exactly, the centroid reading the centroid; the two differ by the constant
    ((x_L2(s) - x_L1(s)) / s_r - (x_L2(ref) - x_L1(ref))) / 2."""
    k, phi = 1.05, np.deg2rad(2.0)
    R = np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])
    b = np.array([0.01, 0.02])

    def move(x: np.ndarray) -> np.ndarray:
        return k * (np.asarray(x) @ R.T) + b

    l1_s, l2_s = move(L1_REF), move(L2_REF)
    out = _readings(np.vstack([l1_s, l2_s]), l1_s, l2_s)
    lm, ct = out["landmark"], out["centroid"]
    np.testing.assert_allclose(lm[0], L1_REF, atol=1e-13)
    np.testing.assert_allclose(ct.mean(axis=0), CENTROID_REF, atol=1e-13)
    # Centroid: equal and opposite residuals on L1 and L2; landmark: all of it on L2.
    res_ct = ct - np.vstack([L1_REF, L2_REF])
    np.testing.assert_allclose(res_ct[0], -res_ct[1], atol=1e-13)
    np.testing.assert_allclose(lm[1] - L2_REF, res_ct[1] - res_ct[0], atol=1e-13)
    s_r = np.linalg.norm(l2_s - l1_s) / np.linalg.norm(L2_REF - L1_REF)
    diff = 0.5 * ((l2_s - l1_s) / s_r - (L2_REF - L1_REF))
    np.testing.assert_allclose(lm - ct, np.broadcast_to(diff, lm.shape), atol=1e-13)
    assert np.linalg.norm(diff) > 1e-3


def test_stabilize_cycle_centroid_on_a_wall_seen_by_a_moving_camera() -> None:
    """Markers and laser on a fronto-parallel wall, the camera moving in 3D: the image drift is
    a shift plus scale, and stabilize_cycle's centroid and landmark readings give the reference
    rays back; the paper's reading leaves the analytic leak."""
    cam = PinholeCamera(1280, 960, 800.0, 800.0, 639.5, 479.5)
    z, h = 6.0, 0.2
    local = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])  # TL TR BR BL
    centres = {3: np.array([1.6, -0.9, z]), 8: np.array([-1.3, 0.7, z])}
    rng = np.random.default_rng(8)
    laser_w = np.column_stack([rng.uniform(-2.5, 2.5, (25, 2)), np.full(25, z)])
    moves = [np.zeros(3), np.array([0.05, -0.03, 0.2]), np.array([-0.04, 0.02, -0.3])]
    rows, laser = [], []
    for f, m in enumerate(moves):
        qTw = geo.make_pose(np.eye(3), -m)
        for mid, c in centres.items():
            uv, ok = cam.project(geo.transform_points(qTw, local + c))
            assert ok.all()
            rows.append((f, mid, uv))
        laser.append(cam.normalized(cam.project(geo.transform_points(qTw, laser_w))[0]))
    obs = observations_from_survey(
        np.array([r[0] for r in rows], np.int32),
        np.array([r[1] for r in rows], np.int32),
        np.array([r[2] for r in rows]),
        np.arange(len(moves)) / 30.0,
    )
    pair = choose_landmark_pair(obs, 0, len(moves) - 1)
    assert pair is not None and (pair.id1, pair.id2) == (3, 8)
    l1_ref = centres[3][:2] / z
    for about in ("centroid", "landmark", "origin"):
        st = stabilize_cycle(laser, obs, pair, cam, first_frame=0, about=about)
        assert st.stabilized.all() and st.about == about
        for i in range(len(moves)):
            want = laser[0]
            if about == "origin":
                want = want - (1.0 - 1.0 / st.s_r[i]) * l1_ref
            np.testing.assert_allclose(st.rays[i], want, rtol=0, atol=1e-9, err_msg=about)
        assert st.s_r[2] == pytest.approx(z / (z + 0.3), rel=1e-9)


def test_centroid_reading_needs_both_landmarks_and_the_config_offers_it() -> None:
    x = np.zeros((3, 2))
    for missing in ("x_L1_ref", "x_L2_ref", "x_L2_s"):
        kw = {"x_L1_ref": L1_REF, "x_L2_ref": L2_REF, "x_L2_s": L2_REF}
        kw[missing] = None
        with pytest.raises(TunnelgraphError, match=missing):
            stabilize_rays(x, 1.0, [0.0, 0.0], about="centroid", **kw)
    with pytest.raises(TunnelgraphError, match="x_L2_s"):
        stabilize_rays(x, 1.0, [0.0, 0.0], "centroid", L1_REF, L2_REF, [np.nan, 0.0])
    with pytest.raises(TunnelgraphError, match="about must be one of"):
        stabilize_rays(x, 1.0, [0.0, 0.0], about="centre")  # type: ignore[arg-type]
    assert StabilizationConfig().about == "origin"  # the paper as written stays the default
    from tunnelgraph.config import FrontendConfig

    fc = FrontendConfig(stabilization=StabilizationConfig(about="centroid"))
    assert settings_from_config(fc).stabilize_about == "centroid"
    with pytest.raises(ValueError):
        StabilizationConfig(about="centre")  # type: ignore[arg-type]
