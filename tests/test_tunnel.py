import numpy as np
import pytest

from tunnelgraph.errors import TunnelgraphError
from tunnelgraph.tunnel import (
    Alignment,
    Bump,
    Tunnel,
    cast_rays,
    circle_points,
    horseshoe_points,
    line_of_sight_clear,
    profile_from_polyline,
    read_profile_file,
)

from conftest import shared_file


def horseshoe():
    return profile_from_polyline(horseshoe_points(8.8, 6.4), center=(0.0, 2.0))


def test_horseshoe_dimensions_and_shape():
    p = horseshoe()
    assert p.width == pytest.approx(8.8, abs=1e-9)
    assert p.height == pytest.approx(6.4, abs=1e-9)
    # Flat invert at v = 0 and vertical walls at u = +-4.4 below the springline (v = 2).
    assert p.radius(-np.pi / 2) == pytest.approx(2.0, abs=1e-12)
    assert p.radius(0.0) == pytest.approx(4.4, abs=1e-12)
    assert p.radius(np.pi / 2) == pytest.approx(4.4, abs=1e-12)  # crown of the arch


def test_circle_profile_is_exact():
    p = profile_from_polyline(circle_points(8.0, 3600), 3600, center=(0.0, 4.0))
    th = np.linspace(-np.pi, np.pi, 999)
    assert np.abs(p.radius(th) - 4.0).max() < 1e-12
    assert p.height == pytest.approx(8.0, abs=1e-12)


def test_not_star_shaped_is_rejected():
    # A "C" shape: rays from the centre cross the boundary more than once.
    t = np.linspace(0.3, 2 * np.pi - 0.3, 200)
    outer = np.stack([np.cos(t), np.sin(t)], 1) * 2
    inner = np.stack([np.cos(t[::-1]), np.sin(t[::-1])], 1) * 1.0 + [1.8, 0]
    with pytest.raises(TunnelgraphError, match="star-shaped|closed"):
        profile_from_polyline(np.vstack([outer, inner]), center=(0.0, 0.0))


def test_real_design_profile():
    pts = read_profile_file(shared_file("tunnel_profiles", "maoliling_design_first_lining.txt"))
    p = profile_from_polyline(pts, name="maoliling")
    # README: 16.3 m x 10.2 m.
    assert p.width == pytest.approx(16.3, abs=0.05)
    assert p.height == pytest.approx(10.2, abs=0.05)


def test_profile_file_errors(tmp_path):
    bad = tmp_path / "p.txt"
    bad.write_text("0 0\n1 x\n")
    with pytest.raises(TunnelgraphError, match=r"p.txt:2: expected two numbers"):
        read_profile_file(bad)
    with pytest.raises(TunnelgraphError, match="cannot read"):
        read_profile_file(tmp_path / "missing.txt")


@pytest.mark.parametrize("radius", [None, 150.0, -80.0])
@pytest.mark.parametrize("grade", [0.0, 0.03])
def test_section_coordinates_round_trip(radius, grade):
    a = Alignment(radius, grade)
    rng = np.random.default_rng(0)
    s, u, v = rng.uniform(-20, 40, 500), rng.uniform(-6, 6, 500), rng.uniform(-1, 8, 500)
    p = a.section_to_world(s, u, v)
    s2, u2, v2 = a.world_to_section(p)
    assert np.allclose(s2, s, atol=1e-9) and np.allclose(u2, u, atol=1e-9)
    assert np.allclose(v2, v, atol=1e-9)
    # Frames: origin on the centreline, x along the tangent, y to the left.
    T = a.frame(np.array([10.0]))[0]
    ahead = a.section_to_world(10.001, 0, 0) - a.section_to_world(9.999, 0, 0)
    assert np.allclose(T[:3, 0], np.r_[ahead[:2], 0] / np.linalg.norm(ahead[:2]), atol=1e-6)
    assert np.allclose(T[:3, 3], a.section_to_world(10.0, 0, 0))
    assert np.allclose(a.section_to_world(10.0, 1.0, 0) - T[:3, 3], T[:3, 1], atol=1e-9)


@pytest.mark.parametrize(
    "alignment,bumps",
    [
        (Alignment(), ()),
        (Alignment(radius=60.0, grade=0.02), ()),
        (Alignment(), (Bump(5.0, np.pi / 2, 0.1, 0.4, 0.6), Bump(5.2, 0.0, -0.05, 0.3, 0.3))),
    ],
)
def test_ring_lies_on_lining_to_1e_9(alignment, bumps):
    tun = Tunnel(horseshoe(), alignment, 30.0, bumps)
    rng = np.random.default_rng(1)
    n = 5000
    origin = alignment.section_to_world(np.full(n, 5.0), np.zeros(n), np.full(n, 3.0))
    phi = rng.uniform(0, 2 * np.pi, n)
    tilt = rng.normal(0, 0.05, n)
    d = np.stack([np.sin(tilt), np.cos(phi), np.sin(phi)], axis=1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t = cast_rays(tun, origin, d)
    assert np.all(np.isfinite(t))
    hit = origin + t[:, None] * d
    assert np.max(np.abs(tun.inside(hit))) < 1e-9
    # Nothing was skipped: just before the hit the ray is still inside.
    assert np.all(tun.inside(origin + (t - 1e-3)[:, None] * d) > 0)


def test_ray_cast_matches_analytic_circle():
    tun = Tunnel(profile_from_polyline(circle_points(8.0, n=3600), 3600, center=(0.0, 4.0)))
    rng = np.random.default_rng(2)
    phi = rng.uniform(0, 2 * np.pi, 1000)
    d = np.stack([np.zeros(1000), np.cos(phi), np.sin(phi)], 1)
    t = cast_rays(tun, np.tile([3.0, 0.0, 4.0], (1000, 1)), d)
    assert np.allclose(t, 4.0, atol=1e-9)


def test_ray_starting_outside_returns_nan():
    tun = Tunnel(horseshoe())
    t = cast_rays(tun, np.array([[0.0, 10.0, 3.0]]), np.array([[0.0, 1.0, 0.0]]))
    assert np.isnan(t[0])


def test_surface_frame_normal_points_inward():
    tun = Tunnel(horseshoe())
    # Polar angle 0 is +u (the left wall); -0.2 rad is on the wall below the springline.
    T = tun.surface_frame(5.0, -0.2)
    assert np.allclose(T[:3, 3], [5.0, 4.4, 2.0 + 4.4 * np.tan(-0.2)], atol=1e-6)
    assert np.allclose(T[:3, 2], [0, -1, 0], atol=1e-6)
    assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-9)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)


def test_line_of_sight_in_a_curve():
    # Left-hand curve of 30 m radius: the inner (left) wall hides the far part of the tunnel.
    tun = Tunnel(horseshoe(), Alignment(radius=30.0))
    eye = tun.alignment.section_to_world(0.0, 0.0, 3.0)
    near = tun.surface_point(np.array([4.0]), np.array([0.0]))
    far_outer = tun.surface_point(np.array([40.0]), np.array([np.pi]))
    clear = line_of_sight_clear(tun, eye, np.vstack([near, far_outer]))
    assert clear.tolist() == [True, False]
    straight = Tunnel(horseshoe())
    assert straight.convex_straight
    assert line_of_sight_clear(straight, eye, far_outer).all()
