"""`survey_init.segment`: cycles, sections and hand-offs from synthetic motion signals whose
true boundaries are known exactly."""

from __future__ import annotations

import numpy as np
import pytest

from tunnelgraph.config import SurveyInitConfig
from tunnelgraph.records import CycleInfo
from tunnelgraph.survey_init.segment import (
    SegmentationError,
    SegmentSignals,
    boundary_errors,
    cycles_from_handoffs,
    frame_labels,
    segment,
)

FPS = 30.0
CFG = SurveyInitConfig()


def _bump(n: int, first: int, last: int, peak: float) -> np.ndarray:
    """A smoothstep move's speed, 0 outside frames first..last: peak (1 - cos 2 pi x) / 2,
    the profile the simulator flies (x - sin(2 pi x) / 2 pi)."""
    i = np.arange(n, dtype=float)
    x = (i - first) / (last + 1 - first)
    return np.where((x >= 0) & (x <= 1), 0.5 * peak * (1 - np.cos(2 * np.pi * x)), 0.0)


def _survey(handoffs, n=600, noise=0.0, seed=0):
    """Registration speed with a bump per hand-off, measurement speed with a bump in each
    cycle's middle (it flies between the hand-offs, holds still through them)."""
    rng = np.random.default_rng(seed)
    q = sum((_bump(n, a, b, 1.5) for a, b in handoffs), np.zeros(n))
    bounds = [-1, *[x for ab in handoffs for x in ab], n]
    p = np.zeros(n)
    for k in range(0, len(bounds), 2):
        a, b = bounds[k] + 1, bounds[k + 1] - 1  # a cycle's frames
        p += _bump(n, a + 15, b - 15, 0.8)
    q = q + 0.02 + noise * rng.standard_normal(n)
    p = p + 0.02 + noise * rng.standard_normal(n)
    return SegmentSignals(np.arange(n) / FPS, q, p, "telemetry", "telemetry")


def _crossing_frames(duration_frames: int, fraction: float) -> float:
    """Frames from a move's true start until its (1 - cos) speed reaches `fraction` of its
    peak: x = acos(1 - 2 f) / 2 pi of the move."""
    return np.arccos(1 - 2 * fraction) / (2 * np.pi) * duration_frames


def test_noise_free_boundaries_are_where_the_speed_crosses_the_edge_level():
    handoffs = [(150, 209), (360, 419)]
    sig = _survey(handoffs)
    seg = segment(sig, SurveyInitConfig(walk_to_foot=False))
    assert [(c.handoff_first, c.handoff_last) for c in seg.cycles[1:]] == [
        (m.first, m.last) for m in seg.moves
    ]
    # the still level is the baseline 0.02, the range the peak 1.5 (99.5th percentile a bit
    # lower): the edge level lies at edge_fraction of the peak above the baseline, within
    # one frame of the analytic crossing of the (1 - cos) profile
    lag = _crossing_frames(60, CFG.edge_fraction)
    assert lag > 3
    for c, (a, b) in zip(seg.cycles[1:], handoffs, strict=True):
        assert abs((c.handoff_first - a) - lag) <= 1.5
        assert abs((b - c.handoff_last) - lag) <= 1.5
    assert len(seg.cycles) == 3
    assert seg.cycles[0].first_frame == 0 and seg.cycles[-1].last_frame == 599


def test_walking_to_the_foot_of_the_slope_finds_the_true_boundaries():
    handoffs = [(150, 209), (360, 419)]
    seg = segment(_survey(handoffs), CFG)
    assert CFG.walk_to_foot
    # noise-free, the speed leaves the still level one frame after the move starts (it is 0
    # at x = 0) and returns to it at its last frame
    for c, (a, b) in zip(seg.cycles[1:], handoffs, strict=True):
        assert abs(c.handoff_first - a) <= 1 and abs(c.handoff_last - b) <= 1


def test_noisy_signals_find_every_handoff_within_a_second():
    handoffs = [(100, 159), (300, 359), (500, 559)]
    truth = cycles_from_handoffs(700, handoffs)
    for seed in range(3):
        seg = segment(_survey(handoffs, n=700, noise=0.01, seed=seed), CFG)
        assert len(seg.cycles) == 4
        assert boundary_errors(seg.cycles, truth).max() <= FPS  # 1 s


def test_a_move_while_the_measurement_uav_flies_is_not_a_handoff():
    n = 600
    sig = _survey([(150, 209), (360, 419)], n=n)
    p = sig.measurement.copy()
    p[360:420] += 0.8  # the measurement UAV moves through the second move
    seg = segment(SegmentSignals(sig.time, sig.registration, p), CFG)
    assert len(seg.cycles) == 2
    bad = [m for m in seg.moves if not m.handoff]
    assert len(bad) == 1 and bad[0].first > 300 and "measurement UAV was moving" in bad[0].reason


def test_without_a_measurement_signal_every_move_counts():
    sig = _survey([(150, 209)])
    seg = segment(SegmentSignals(sig.time, sig.registration, None), CFG)
    assert len(seg.cycles) == 2 and np.isnan(seg.moves[0].measurement_level)


def test_a_move_at_the_start_of_the_recording_is_not_a_handoff():
    sig = _survey([(300, 359)])
    q = sig.registration + _bump(600, -30, 29, 1.5)  # the recording starts mid-move
    seg = segment(SegmentSignals(sig.time, q, sig.measurement), CFG)
    assert len(seg.cycles) == 2 and seg.cycles[1].handoff_first > 250
    assert "start or end" in next(m.reason for m in seg.moves if not m.handoff)


def test_no_motion_is_no_handoff():
    n = 300
    rng = np.random.default_rng(1)
    sig = SegmentSignals(np.arange(n) / FPS, 0.02 + 0.001 * rng.standard_normal(n), None)
    with pytest.raises(SegmentationError, match="no hand-off found"):
        segment(sig, CFG)


def test_gaps_in_the_signal_are_bridged():
    handoffs = [(150, 209)]
    sig = _survey(handoffs)
    q = sig.registration.copy()
    q[170:190] = np.nan  # e.g. registration frames missing
    seg = segment(SegmentSignals(sig.time, q, sig.measurement), CFG)
    assert len(seg.cycles) == 2 and seg.cycles[1].handoff_first < 170 < seg.cycles[1].handoff_last


def test_labels_follow_the_survey_format():
    cycles = cycles_from_handoffs(20, [(5, 7), (12, 13)])
    assert cycles == (
        CycleInfo(1, 0, 4, -1, -1),
        CycleInfo(2, 8, 11, 5, 7),
        CycleInfo(3, 14, 19, 12, 13),
    )
    cycle, section, handoff = frame_labels(20, cycles)
    assert cycle.tolist() == [1] * 5 + [2] * 7 + [3] * 8
    assert section.tolist() == [1, 2, 3, 4, 5, 0, 0, 0, 1, 2, 3, 4, 0, 0, 1, 2, 3, 4, 5, 6]
    assert handoff.tolist() == [False] * 5 + [True] * 3 + [False] * 4 + [True] * 2 + [False] * 6


def test_frames_outside_every_cycle_carry_section_zero():
    cycles = (CycleInfo(1, 3, 6, -1, -1), CycleInfo(2, 10, 12, 8, 9))
    cycle, section, handoff = frame_labels(15, cycles)
    assert cycle.tolist() == [1] * 7 + [2] * 8
    assert section.tolist() == [0, 0, 0, 1, 2, 3, 4, 0, 0, 0, 1, 2, 3, 0, 0]
    assert handoff.tolist() == [False] * 8 + [True, True] + [False] * 5


def test_a_handoff_leaving_no_frames_for_a_cycle_fails():
    with pytest.raises(SegmentationError, match="cycle 2 would have no frames"):
        cycles_from_handoffs(20, [(5, 7), (8, 10)])


def test_boundary_errors_need_the_same_cycle_count():
    a = cycles_from_handoffs(20, [(5, 7)])
    b = cycles_from_handoffs(20, [(6, 8)])
    assert boundary_errors(a, b).max() == 1
    with pytest.raises(SegmentationError, match="2 cycles found, 3 expected"):
        boundary_errors(a, cycles_from_handoffs(20, [(5, 7), (12, 13)]))
