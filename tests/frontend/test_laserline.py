"""Laser-line centre extraction on rendered synthetic rings with a known centre curve."""

import numpy as np
import pytest

from tunnelgraph.errors import TunnelgraphError
from tunnelgraph.frontend.laserline import blink_difference, radial_centres, steger_centres

C = np.array([400.0, 380.0])


def radius(phi):
    return 300.0 + 20.0 * np.sin(3 * phi)


def d_radius(phi):
    return 60.0 * np.cos(3 * phi)


def render(peak=200.0, sigma=1.5, noise=0.0, clip=None, seed=0, shape=(760, 800)):
    """A bright ring (Gaussian cross-profile of `sigma` px across the curve) on a dark image."""
    v, u = np.mgrid[0 : shape[0], 0 : shape[1]].astype(float)
    du, dv = u - C[0], v - C[1]
    rho, phi = np.hypot(du, dv), np.arctan2(dv, du)
    scale = np.sqrt(1 + (d_radius(phi) / radius(phi)) ** 2)  # radial -> normal distance
    d = (rho - radius(phi)) / scale
    img = 10.0 + peak * np.exp(-0.5 * (d / sigma) ** 2)
    img += np.random.default_rng(seed).normal(0, noise, img.shape)
    return np.clip(img, 0, clip) if clip is not None else img


def normal_error(uv):
    du, dv = uv[:, 0] - C[0], uv[:, 1] - C[1]
    rho, phi = np.hypot(du, dv), np.arctan2(dv, du)
    return (rho - radius(phi)) / np.sqrt(1 + (d_radius(phi) / radius(phi)) ** 2)


@pytest.mark.parametrize("clip", [None, 120.0])
def test_radial_barycentre_finds_the_centre_line(clip):
    img = render(noise=2.0, clip=clip)
    got = radial_centres(img, C, 200, 360, n_rays=720)
    assert len(got.uv) == 720
    e = normal_error(got.uv)
    assert np.sqrt(np.mean(e**2)) < 0.3, np.sqrt(np.mean(e**2))  # the target
    exact = radial_centres(render(clip=clip), C, 200, 360)
    # noise-free floor: bilinear sampling and the window's edges (measured 0.013 px max, 0.054
    # saturated)
    assert np.abs(normal_error(exact.uv)).max() < 0.1


def test_steger_finds_the_centre_line():
    img = render(noise=2.0)
    got = steger_centres(img, sigma=1.5, threshold=5.0)
    assert len(got.uv) > 1500  # about one centre per pixel along the ~1900 px ring
    e = normal_error(got.uv)
    assert np.sqrt(np.mean(e**2)) < 0.3, np.sqrt(np.mean(e**2))
    exact = steger_centres(render(), sigma=1.5, threshold=5.0)
    # noise-free floor: Steger's curvature bias on a 300 px ring (measured 0.053 px max)
    assert np.abs(normal_error(exact.uv)).max() < 0.1


def test_blink_difference_removes_what_does_not_blink():
    lamp = np.zeros((760, 800))
    lamp[100:140, 600:700] = 250.0  # a lamp, lit in both frames
    on = render() + lamp
    off = np.full_like(on, 10.0) + lamp
    diff = blink_difference(on, off)
    assert diff[120, 650] == 0.0
    got = radial_centres(diff, C, 200, 360)
    assert np.sqrt(np.mean(normal_error(got.uv) ** 2)) < 0.05
    with_lamp = steger_centres(on, 1.5, 5.0)
    assert (np.abs(normal_error(with_lamp.uv)) > 5).any()  # the lamp's edges are ridges
    assert not (np.abs(normal_error(steger_centres(diff, 1.5, 5.0).uv)) > 5).any()


def test_bad_images_are_refused():
    with pytest.raises(TunnelgraphError, match="2-D"):
        radial_centres(np.zeros((3, 3, 3)), C, 1, 2)
    bad = render()
    bad[5, 5] = np.nan
    with pytest.raises(TunnelgraphError, match="NaN"):
        steger_centres(bad, 1.5, 5.0)
    with pytest.raises(TunnelgraphError, match="shapes differ"):
        blink_difference(np.zeros((5, 5)), np.zeros((5, 6)))
