"""Laser-line extraction on frames rendered from the simulator's geometry: the tiny survey's
fisheye camera looking at the true laser ring on the true lining."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from tunnelgraph.evaluation.metrics import tunnel_from_truth
from tunnelgraph.frontend.laserline import radial_centres
from tunnelgraph.io.survey import load_survey, load_truth
from tunnelgraph.sim.render import densify, render_line
from tunnelgraph.sim.simulate import ring_world

from conftest import SAMPLE


@pytest.fixture(scope="module")
def ring_frame():
    survey, truth = load_survey(SAMPLE), load_truth(SAMPLE)
    cam = survey.measurement_camera
    i = 40
    phi = 2 * np.pi * np.arange(2000)[None, :] / 2000
    wTp = truth.wTp[i : i + 1]
    pts = ring_world(tunnel_from_truth(truth), wTp, truth.laser, phi)[0]
    p = (np.linalg.inv(wTp[0]) @ np.c_[pts, np.ones(len(pts))].T).T[:, :3]
    uv, ok = cam.project(p)
    assert ok.all()
    return cam, uv


def test_rendered_ring_is_extracted_to_a_fraction_of_a_pixel(ring_frame):
    cam, uv = ring_frame
    shape = (cam.height, cam.width)
    img = render_line(uv, shape, sigma_px=1.2, noise=2.0, rng=np.random.default_rng(5))
    r = np.hypot(uv[:, 0] - cam.cx, uv[:, 1] - cam.cy)
    got = radial_centres(img, (cam.cx, cam.cy), r.min() - 10, r.max() + 10, n_rays=1440)
    d, _ = cKDTree(densify(uv, closed=True, step=0.05)).query(got.uv)
    assert len(got.uv) > 1300
    assert np.sqrt(np.mean(d**2)) < 0.3, np.sqrt(np.mean(d**2))  # the target
    assert np.quantile(d, 0.99) < 1.0


def test_render_line_profile_and_saturation():
    uv = np.array([[10.0, 20.3], [90.0, 20.3]])
    img = render_line(uv, (40, 100), sigma_px=1.5, peak=300.0, closed=False)
    col = img[:, 50]
    assert col.max() == 255.0  # saturated at the line
    assert abs(col[10] - 10.0) < 1e-9  # background far from it
    assert abs(np.argmax(img[:, 50]) - 20) <= 1
