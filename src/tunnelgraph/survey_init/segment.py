"""Automatic segmentation of a survey into cycles, sections and hand-offs (pure, no IO).

What the survey format means (datasets/README.md, "Cycles and sections"): the survey
alternates *measuring* (registration UAV hovering, measurement UAV flying) and *hand-offs*
(measurement UAV hovering, registration UAV moving up). So a hand-off is a stretch where the
registration UAV moves while the measurement UAV holds still; every other frame between two
hand-offs belongs to one cycle, whose frames are its sections 1..S in order.

Inputs are one motion signal per UAV on the survey's frames (any unit, larger = faster: the
horizontal speed from a flight log in m/s, or the image motion of its camera's frames in DN),
NaN where unknown. Steps of `segment`:
1. fill gaps (linear), running median over `smooth_s`;
2. the registration UAV's still level = the signal's median (it hovers most of the time), its
   range = 99.5th percentile - still level; no move at all when the range is below
   `min_contrast` robust standard deviations (1.4826 MAD);
3. moves = runs above still + `core_fraction` x range lasting `min_handoff_s`, each widened to
   where the signal falls below still + `edge_fraction` x range and (`walk_to_foot`) on
   outwards while it keeps falling above still + 2 robust standard deviations, the foot of the
   slope; moves within `merge_gap_s` are merged;
4. a move is a hand-off when the measurement UAV holds still through it (its signal's median
   there below its 5th percentile + `still_fraction` x its 5th-95th percentile range) and it
   neither starts at the first frame nor ends at the last (a hand-off lies between two cycles);
5. cycles are the frames between consecutive hand-offs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..config import SurveyInitConfig
from ..errors import TunnelgraphError
from ..records import CycleInfo

F64 = NDArray[np.float64]


class SegmentationError(TunnelgraphError):
    """The signals hold no hand-off, or a cycle would have no frames."""


@dataclass(frozen=True)
class SegmentSignals:
    """Per-frame motion signals of the two UAVs on the survey's frames (frame i at time[i]).

    Attributes:
        time: (F,) survey frame times (s, the measurement camera's clock), increasing.
        registration: (F,) the registration UAV's motion (m/s or DN; NaN = unknown).
        measurement: (F,) the measurement UAV's motion, or None when nothing tells it.
        registration_source, measurement_source: where each came from (for the summary),
            e.g. "telemetry" or "image motion".
    """

    time: F64
    registration: F64
    measurement: F64 | None
    registration_source: str = "image motion"
    measurement_source: str = "image motion"


@dataclass(frozen=True)
class Move:
    """One stretch of registration-UAV motion: frames first..last (inclusive)."""

    first: int
    last: int
    handoff: bool
    reason: str  # why it is not a hand-off ("" when it is one)
    measurement_level: float  # the measurement UAV's median motion through it (NaN: unknown)


@dataclass(frozen=True)
class Segmentation:
    """Cycles (survey-format `CycleInfo`, 1-based, hand-off just before each) and the moves
    found, plus the levels the thresholds came from."""

    cycles: tuple[CycleInfo, ...]
    moves: tuple[Move, ...]
    registration_still: float
    registration_range: float
    source: str  # "automatic" or the boundaries file


def _fill(x: F64) -> F64:
    """NaNs replaced by linear interpolation (ends held); all-NaN -> zeros."""
    x = np.asarray(x, float)
    ok = np.isfinite(x)
    if not ok.any():
        return np.zeros_like(x)
    i = np.arange(x.size)
    return np.interp(i, i[ok], x[ok])


def _running_median(x: F64, k: int) -> F64:
    from scipy.ndimage import median_filter

    return np.asarray(median_filter(x, size=max(1, k | 1), mode="nearest"), float)


def _runs(mask: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """(first, last) inclusive index runs where mask is True."""
    d = np.diff(np.r_[0, mask.astype(np.int8), 0])
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1, strict=True))


def smoothed(x: F64, fps: float, smooth_s: float) -> F64:
    """A motion signal with gaps filled and a running median over `smooth_s` seconds."""
    return _running_median(_fill(x), int(round(smooth_s * fps)))


def find_moves(
    x: F64, fps: float, s: SurveyInitConfig
) -> tuple[list[tuple[int, int]], float, float]:
    """Stretches of motion of a smoothed signal x (steps 2-3 of the module doc): the
    (first, last) frame runs, the still level and the range."""
    still = float(np.median(x))
    rng = float(np.percentile(x, 99.5)) - still
    noise = 1.4826 * float(np.median(np.abs(x - still)))
    if not rng > s.min_contrast * max(noise, 1e-12):
        return [], still, rng
    core = x > still + s.core_fraction * rng
    edge = x > still + s.edge_fraction * rng
    moves: list[tuple[int, int]] = []
    for a, b in _runs(core):
        if (b - a + 1) / fps < s.min_handoff_s:
            continue
        while a > 0 and edge[a - 1]:
            a -= 1
        while b < x.size - 1 and edge[b + 1]:
            b += 1
        if s.walk_to_foot:  # on down the slope to its foot: where the signal stops falling
            foot = still + 2.0 * noise
            while a > 0 and foot < x[a - 1] <= x[a]:
                a -= 1
            while b < x.size - 1 and foot < x[b + 1] <= x[b]:
                b += 1
        if moves and a - moves[-1][1] - 1 <= s.merge_gap_s * fps:
            moves[-1] = (moves[-1][0], max(b, moves[-1][1]))
        else:
            moves.append((a, b))
    return moves, still, rng


def cycles_from_handoffs(n: int, handoffs: list[tuple[int, int]]) -> tuple[CycleInfo, ...]:
    """Cycles of an n-frame survey split by hand-off spans (first, last inclusive, in order):
    cycle 1 from frame 0, each later cycle from the frame after its hand-off, each ending just
    before the next hand-off (the last at frame n - 1)."""
    cycles: list[CycleInfo] = []
    start, ho = 0, (-1, -1)
    for a, b in [*handoffs, (n, n)]:
        if a - 1 < start:
            raise SegmentationError(
                f"cycle {len(cycles) + 1} would have no frames (frames {start}..{a - 1})"
            )
        cycles.append(CycleInfo(len(cycles) + 1, start, a - 1, ho[0], ho[1]))
        start, ho = b + 1, (a, b)
    return tuple(cycles)


def segment(sig: SegmentSignals, s: SurveyInitConfig) -> Segmentation:
    """Cycles, sections and hand-offs of a survey from its UAVs' motion (module doc).

    Raises:
        SegmentationError: no hand-off is found (no registration-UAV move, or none with the
            measurement UAV still and a cycle on each side).
    """
    t = np.asarray(sig.time, float)
    n = t.size
    if n < 3:
        raise SegmentationError(f"{n} frames: too few to segment")
    fps = 1.0 / float(np.median(np.diff(t)))
    q = smoothed(sig.registration, fps, s.smooth_s)
    spans, still, rng = find_moves(q, fps, s)
    p = None if sig.measurement is None else smoothed(sig.measurement, fps, s.smooth_s)
    if p is not None:
        lo, hi = np.percentile(p, [5.0, 95.0])
        p_still_max = lo + s.still_fraction * (hi - lo)
    moves = []
    for a, b in spans:
        level = float("nan") if p is None else float(np.median(p[a : b + 1]))
        reason = ""
        if a == 0 or b == n - 1:
            reason = "touches the start or end of the recording"
        elif p is not None and level > p_still_max:
            reason = "the measurement UAV was moving"
        moves.append(Move(int(a), int(b), not reason, reason, level))
    handoffs = [(m.first, m.last) for m in moves if m.handoff]
    if not handoffs:
        what = (
            f"{len(moves)} registration-UAV move(s), none a hand-off ("
            + "; ".join(f"frames {m.first}..{m.last}: {m.reason}" for m in moves)
            + ")"
            if moves
            else "the registration UAV's motion signal shows no move "
            f"(range {rng:.3g} over still level {still:.3g})"
        )
        raise SegmentationError(f"no hand-off found: {what}")
    return Segmentation(cycles_from_handoffs(n, handoffs), tuple(moves), still, rng, "automatic")


def frame_labels(
    n: int, cycles: tuple[CycleInfo, ...]
) -> tuple[NDArray[np.int32], NDArray[np.int32], NDArray[np.bool_]]:
    """Per-frame (cycle, section, hand-off) labels of the survey format for n frames: a cycle's
    frames number its sections 1..S, hand-off frames carry the cycle they lead to and section
    0, and frames in neither (e.g. before cycle 1 in an override) the next cycle (the last
    after it) and section 0."""
    cycle = np.zeros(n, np.int32)
    section = np.zeros(n, np.int32)
    handoff = np.zeros(n, bool)
    for c in reversed(cycles):
        cycle[: c.last_frame + 1] = c.index
    cycle[cycles[-1].last_frame + 1 :] = cycles[-1].index
    for c in cycles:
        section[c.first_frame : c.last_frame + 1] = np.arange(1, c.last_frame - c.first_frame + 2)
        if c.handoff_first >= 0:
            handoff[c.handoff_first : c.handoff_last + 1] = True
    return cycle, section, handoff


def boundary_errors(found: tuple[CycleInfo, ...], truth: tuple[CycleInfo, ...]) -> F64:
    """|found - truth| (frames) of every cycle's first and last frame and hand-off first and
    last frame (-1 entries, no hand-off, compared as they are); raises when the cycle counts
    differ (a hand-off missed or extra)."""
    if len(found) != len(truth):
        raise SegmentationError(f"{len(found)} cycles found, {len(truth)} expected")
    keys = ("first_frame", "last_frame", "handoff_first", "handoff_last")
    return np.array(
        [
            abs(getattr(a, k) - getattr(b, k))
            for a, b in zip(found, truth, strict=True)
            for k in keys
        ],
        float,
    )
