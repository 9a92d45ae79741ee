import cv2
import numpy as np
import pytest

from tunnelgraph.cameras import (
    FisheyeCamera,
    PinholeCamera,
    fisheye_focal_for_fov,
    pinhole_focal_for_hfov,
)


def sp360(k=(0.012, -0.0025, 0.0, 0.0)):
    f = fisheye_focal_for_fov(2880, 2880, 235.0, k)
    return FisheyeCamera(2880, 2880, f, f, 1439.5, 1439.5, k, 235.0)


def mini2(dist=(-0.09, 0.07, 0.001, -0.0005, 0.0)):
    f = pinhole_focal_for_hfov(2720, 80.0)
    return PinholeCamera(2720, 1530, f, f, 1359.5, 764.5, dist)


def test_fisheye_fov_edge_on_image_circle():
    cam = sp360()
    edge = np.deg2rad(117.5)
    uv, ok = cam.project(np.array([[np.sin(edge), 0.0, np.cos(edge)]]))
    assert ok[0]
    assert uv[0, 0] - cam.cx == pytest.approx(1440.0, abs=1e-9)


def test_fisheye_inverse_beyond_90_degrees():
    cam = sp360()
    rng = np.random.default_rng(0)
    th = rng.uniform(0, cam.max_theta, 4000)
    ph = rng.uniform(-np.pi, np.pi, 4000)
    rays = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], 1)
    uv, ok = cam.project(rays * rng.uniform(0.5, 10, (4000, 1)))
    assert ok.all()
    assert np.abs(cam.unproject(uv) - rays).max() < 1e-9
    # Outside the 235 deg field of view is rejected.
    _, ok = cam.project(np.array([[np.sin(2.1), 0, np.cos(2.1)]]))
    assert not ok[0]


def test_fisheye_matches_opencv_in_front():
    cam = sp360()
    rng = np.random.default_rng(1)
    pts = rng.uniform([-3, -3, 0.5], [3, 3, 5], (200, 3))
    K = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1]])
    ref, _ = cv2.fisheye.projectPoints(
        pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, np.array(cam.k)
    )
    uv, _ = cam.project(pts)
    assert np.abs(uv - ref.reshape(-1, 2)).max() < 1e-6


def test_pinhole_matches_opencv_and_inverts():
    cam = mini2()
    rng = np.random.default_rng(2)
    pts = rng.uniform([-4, -2.5, 4], [4, 2.5, 12], (500, 3))
    K = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1]])
    ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, np.array(cam.dist))
    uv, ok = cam.project(pts)
    assert np.abs(uv - ref.reshape(-1, 2)).max() < 1e-6
    inside = ok
    rays = cam.unproject(uv[inside])
    assert (
        np.abs(rays - pts[inside] / np.linalg.norm(pts[inside], axis=1, keepdims=True)).max() < 1e-9
    )


def test_pinhole_rejects_behind_and_folded_points():
    # Strong barrel distortion folds back far outside the image: such points must be invalid.
    cam = mini2(dist=(-0.4, 0.0, 0.0, 0.0, 0.0))
    far_side = np.array([[30.0, 0.0, 1.0]])  # 88 deg off-axis
    uv, ok = cam.project(far_side)
    assert not ok[0]
    _, ok = cam.project(np.array([[0.0, 0.0, -5.0]]))
    assert not ok[0]


def test_pinhole_fov():
    cam = mini2(dist=(0, 0, 0, 0, 0))
    half = np.deg2rad(40.0)
    uv, ok = cam.project(np.array([[np.tan(half) * 0.999, 0, 1.0], [np.tan(half) * 1.01, 0, 1.0]]))
    assert ok.tolist() == [True, False]


def test_fisheye_ray_derivatives_by_the_intrinsics_match_central_differences():
    """`unproject_jacobian` against rays of the same pixels through `fisheye_with` moved
    +-h, over the whole field (beyond 90 deg too)."""
    from tunnelgraph.cameras import FISHEYE_PARAMETERS, fisheye_with

    cam = sp360()
    rng = np.random.default_rng(2)
    th = rng.uniform(0.05, np.radians(116), 400)
    az = rng.uniform(-np.pi, np.pi, 400)
    pts = np.stack([np.sin(th) * np.cos(az), np.sin(th) * np.sin(az), np.cos(th)], axis=1)
    uv, ok = cam.project(pts)
    uv = uv[ok]
    ray, dray = cam.unproject_jacobian(uv)
    np.testing.assert_allclose(ray, cam.unproject(uv), atol=1e-12)
    assert dray.shape == (len(FISHEYE_PARAMETERS), uv.shape[0], 3)
    for j, h in enumerate((1e-6, 1e-4, 1e-4, 1e-6)):
        d = np.zeros(4)
        d[j] = h
        num = (fisheye_with(cam, d).unproject(uv) - fisheye_with(cam, -d).unproject(uv)) / (2 * h)
        assert np.abs(num).max() > 1e-6  # every parameter turns the rays
        np.testing.assert_allclose(dray[j], num, atol=1e-6 * np.abs(num).max())


def test_fisheye_with_moves_the_intrinsics():
    from tunnelgraph.cameras import fisheye_with

    cam = sp360()
    m = fisheye_with(cam, [0.001, 0.5, -0.25, 0.002])
    assert m.fx == pytest.approx(cam.fx * 1.001) and m.fy == pytest.approx(cam.fy * 1.001)
    assert (m.cx, m.cy) == (cam.cx + 0.5, cam.cy - 0.25)
    assert m.k == (cam.k[0] + 0.002, *cam.k[1:]) and m.width == cam.width


def test_fisheye_corrections_compose_and_invert():
    """Two corrections in turn equal their composition, and a correction's inverse undoes
    it (the relinearised passes' bookkeeping, `relinearize.py`)."""
    from tunnelgraph.cameras import compose_fisheye, fisheye_with, invert_fisheye

    cam = sp360()
    a, b = np.array([0.003, 0.5, -0.25, 0.002]), np.array([-0.0012, -0.1, 0.7, -0.0005])
    twice, once = fisheye_with(fisheye_with(cam, a), b), fisheye_with(cam, compose_fisheye(a, b))
    for name in ("fx", "fy", "cx", "cy"):
        assert getattr(twice, name) == pytest.approx(getattr(once, name), rel=1e-14)
    np.testing.assert_allclose(twice.k, once.k, atol=1e-15)
    assert compose_fisheye(a, b)[0] != pytest.approx(a[0] + b[0], abs=1e-7)  # focals multiply
    np.testing.assert_allclose(compose_fisheye(a, invert_fisheye(a)), 0.0, atol=1e-15)
    np.testing.assert_allclose(compose_fisheye(invert_fisheye(a), a), 0.0, atol=1e-15)
    back = fisheye_with(fisheye_with(cam, a), invert_fisheye(a))
    assert (back.fx, back.cx, back.cy) == pytest.approx((cam.fx, cam.cx, cam.cy), rel=1e-14)
