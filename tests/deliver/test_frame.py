"""The tunnel frame: fitted from a synthetic lining, compared with the true world frame."""

from __future__ import annotations

import numpy as np
import pytest

from tunnelgraph import geometry as geo
from tunnelgraph.deliver.frame import down_in_q1, fit_alignment, tunnel_frame

from synthetic import horseshoe, lining


def _down(qTp, down):
    return down_in_q1(qTp, down, np.ones(len(down), bool))


def _errors(tf, tunnel, wTq, q):
    """Offsets of the fitted section coordinates from the true ones (chainage shift removed)."""
    s, u, v = tf.to_tunnel(q)
    st, ut, vt = tunnel.alignment.world_to_section(geo.transform_points(wTq, q))
    ds = s - st
    return ds - np.median(ds), u - ut, v - vt


@pytest.mark.parametrize("radius", [None, 150.0, -300.0])
def test_design_fit_recovers_the_tunnel_frame(radius):
    rng = np.random.default_rng(1)
    tunnel, wTq, q, _, qTp, down = lining(rng, radius=radius, grade=0.01)
    tf = tunnel_frame(qTp, q, _down(qTp, down), profile=horseshoe())
    assert tf.fit == "design" and tf.up_source == "telemetry"
    ds, du, dv = _errors(tf, tunnel, wTq, q)
    # 3 mm noise on 480k points: the fit's placement is good to well under a millimetre;
    # 2 mm leaves room for the linear interpolation of the polar profile
    assert np.percentile(np.abs(du), 99) < 2e-3
    assert np.percentile(np.abs(dv), 99) < 2e-3
    assert np.percentile(np.abs(ds), 99) < 2e-3
    assert tf.rms_m == pytest.approx(0.003, rel=0.15)  # the noise it was given
    if radius is not None:
        assert tf.alignment.radius == pytest.approx(radius, rel=0.01)
    assert tf.alignment.grade == pytest.approx(0.01, abs=1e-4)


def test_axis_fit_without_design_is_centred_at_the_invert():
    rng = np.random.default_rng(2)
    tunnel, wTq, q, _, qTp, down = lining(rng, radius=300.0)
    tf = tunnel_frame(qTp, q, _down(qTp, down))
    assert tf.fit == "axis"
    ds, du, dv = _errors(tf, tunnel, wTq, q)
    # the axis is the middle of the width and the lowest lining point per metre: its noise is
    # that of extreme percentiles of 3 mm noise (~1 cm) averaged along the fit
    assert abs(np.median(du)) < 0.01 and abs(np.median(dv)) < 0.01
    # the gravity vector is exact here: z of E is up, so heights do not tilt across the width
    _, u, v = tf.to_tunnel(q)
    assert np.polyfit(u, dv, 1)[0] == pytest.approx(0.0, abs=1e-3)


def test_no_telemetry_falls_back_to_camera_axes():
    rng = np.random.default_rng(3)
    tunnel, wTq, q, _, qTp, _ = lining(rng)
    tf = tunnel_frame(qTp, q, profile=horseshoe())
    assert tf.up_source == "camera-y"
    # the design fit takes out the camera's roll (0.86 deg) up to its prior; the pitch of
    # the camera's y axis (1.1 deg) tilts the grade instead
    ds, du, dv = _errors(tf, tunnel, wTq, q)
    assert np.percentile(np.abs(du), 95) < 0.03


def test_fit_alignment_straight_line():
    p = np.stack([np.linspace(0, 20, 30), 0.5 + 0.1 * np.linspace(0, 20, 30), np.full(30, 1.0)], 1)
    eTl, al = fit_alignment(p, radius=np.inf)
    e = geo.transform_points(eTl, p)
    s, u, v = al.world_to_section(e)
    assert np.allclose(u, 0.0, atol=1e-9) and np.allclose(v, 0.0, atol=1e-9)
    assert s[0] == pytest.approx(0.0, abs=1e-9)
    assert s[-1] == pytest.approx(np.hypot(20, 2), rel=1e-9)
