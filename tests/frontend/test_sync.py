"""Camera sync from the laser blink: synthetic blink patterns with a known clock offset."""

import numpy as np
import pytest

from tunnelgraph.errors import TunnelgraphError
from tunnelgraph.frontend.sync import edges, estimate_offset

FPS = 30.0


def laser_on(T, period=4.0013, off=0.2, phase=0.37):
    """The Raspberry Pi's blink: off for `off` s every `period` s of its own clock, which is not
    locked to the cameras' (1.3 ms per period of drift here)."""
    return ((T - phase) % period) >= off


def cameras(offset, duration=120.0, fps_b=FPS, jitter=0.0, seed=0, period=4.0013):
    """Frame times on each camera's own clock and the states each sees. A's clock is the true
    time; B's clock reads true time + offset; B starts at a random phase of A's frames."""
    rng = np.random.default_rng(seed)
    t_a = np.arange(0, duration, 1 / FPS)
    t_b = np.arange(0, duration, 1 / fps_b) + rng.uniform(0, 1 / fps_b) + offset
    true_b = t_b - offset + rng.normal(0, jitter, t_b.shape)
    return t_a, laser_on(t_a, period), t_b, laser_on(true_b, period)


def test_edges_are_the_frames_around_each_change():
    e = edges([0.0, 1.0, 2.0, 3.0, 4.0], [True, True, False, False, True])
    assert list(e.t0) == [1.0, 3.0] and list(e.t1) == [2.0, 4.0]
    assert list(e.rising) == [False, True]


@pytest.mark.parametrize("offset", [0.1234, -1.05, 1.7777])
def test_offset_to_a_small_fraction_of_a_frame(offset):
    t_a, on_a, t_b, on_b = cameras(offset)
    r = estimate_offset(t_a, on_a, t_b, on_b, search=(-1.9, 1.9))
    assert abs(r.offset_s - offset) < 0.1 / FPS, (r, offset)  # issue: one frame or better
    assert abs(r.offset_s - offset) < 4 * r.std_error_s and r.std_error_s < 0.1 / FPS
    assert r.interval_s <= 1.01 / FPS and not r.ambiguous
    assert r.edges_used >= 0.9 * r.edges_a


def test_misdetected_frames_do_not_break_it():
    t_a, on_a, t_b, on_b = cameras(0.5)
    rng = np.random.default_rng(1)
    flip = rng.choice(on_b.size, 6, replace=False)
    on_b = on_b.copy()
    on_b[flip] = ~on_b[flip]  # six frames read wrong: spurious edge pairs
    r = estimate_offset(t_a, on_a, t_b, on_b, search=(-1.9, 1.9))
    assert abs(r.offset_s - 0.5) < 0.2 / FPS, r


def test_a_blink_locked_to_the_frames_reports_its_coarse_resolution():
    t_a, on_a, t_b, on_b = cameras(0.5, period=4.0)  # exactly 120 frames
    r = estimate_offset(t_a, on_a, t_b, on_b, search=(-1.9, 1.9))
    assert abs(r.offset_s - 0.5) < 1.0 / FPS  # still one frame or better
    assert r.interval_s > 1.5 / FPS  # and it says the edges could not narrow it


def test_a_search_wider_than_the_blink_period_is_flagged_ambiguous():
    t_a, on_a, t_b, on_b = cameras(0.5)
    r = estimate_offset(t_a, on_a, t_b, on_b, search=(-5.0, 5.0))
    assert r.ambiguous  # 0.5 and 0.5 - 4 s match the same edges


def test_no_blink_is_an_error():
    t = np.arange(0, 10, 1 / FPS)
    with pytest.raises(TunnelgraphError, match="no blink edge"):
        estimate_offset(t, np.ones(t.size, bool), t, laser_on(t), search=(-1, 1))
