"""Time offset between two cameras from the laser's blink, which both of them see (issue 7).

Each camera gives a per-frame laser-on/off state (from the ring's brightness, e.g. the number of
laser pixels found) and its frame times on its own clock. A blink edge (off -> on or on -> off)
happens at one true instant T; camera A sees it between its frames k-1 and k, camera B between
m-1 and m, so the offset o (t_B = t_A + o for the same instant) lies in the interval
(t_B[m-1] - t_A[k], t_B[m] - t_A[k-1]). Edges fall at random phases of the two frame clocks,
and the intersection of many such intervals (taken robustly: the offset inside the most
intervals, so a few misread frames drop out) bounds o to about one frame (`interval_s`; two
cameras at one frame rate cannot do better as a hard bound). Within it, the mean of the edges'
midpoint differences estimates o far below one frame when the edges fall at varying phases of
the frame clock (each midpoint is off by a uniform +-half frame), with `std_error_s`. A blink
locked to the frames (its period an exact multiple of the frame time) has no phase diversity:
the estimate is then only good to the interval, ~2 frames wide, which `interval_s` shows.

Steps: `edges` of each state sequence; a coarse search over `search` (s) counting the edges of
the same kind that the offset maps within one frame of each other; then the most-covered
offset among the edge intervals of the matched pairs. A periodic blink is ambiguous modulo its
period: the result says so when another candidate more than three frames away matches at
least 80 % as many edges.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import TunnelgraphError

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Edges:
    """Blink edges of one camera: the frame time before (t0) and after (t1) each change, and
    whether it switched on (rising)."""

    t0: Array
    t1: Array
    rising: NDArray[np.bool_]


@dataclass(frozen=True)
class SyncResult:
    offset_s: float  # t_B = t_A + offset for the same instant
    std_error_s: float  # of the mean over edges (valid when edge phases vary; see module doc)
    interval_s: float  # width of the offset interval every used edge allows (a hard bound)
    edges_used: int  # matched edge pairs whose intervals contain the offset
    edges_a: int
    edges_b: int
    ambiguous: bool  # another offset in the search matched as many edges


def edges(t: ArrayLike, on: ArrayLike) -> Edges:
    """The state changes of a per-frame on/off sequence with frame times t (s, increasing)."""
    tt = np.asarray(t, float)
    s = np.asarray(on, bool)
    if tt.shape != s.shape or tt.ndim != 1:
        raise TunnelgraphError(f"edges: times {tt.shape} and states {s.shape} differ")
    if tt.size > 1 and not np.all(np.diff(tt) > 0):
        raise TunnelgraphError("edges: frame times must increase")
    k = np.nonzero(s[1:] != s[:-1])[0] + 1
    return Edges(tt[k - 1], tt[k], s[k])


def estimate_offset(
    t_a: ArrayLike,
    on_a: ArrayLike,
    t_b: ArrayLike,
    on_b: ArrayLike,
    search: tuple[float, float],
    frame_s: float | None = None,
) -> SyncResult:
    """The clock offset of camera B relative to camera A (t_B = t_A + offset) in `search` (s)."""
    ea, eb = edges(t_a, on_a), edges(t_b, on_b)
    if ea.t1.size == 0 or eb.t1.size == 0:
        raise TunnelgraphError("estimate_offset: a camera saw no blink edge")
    if frame_s is None:
        frame_s = float(np.median(np.diff(np.asarray(t_a, float))))
    lo, hi = search
    cand = np.arange(lo, hi + frame_s / 4, frame_s / 4)

    def matches(o: float) -> tuple[int, NDArray[np.int64]]:
        # for each A edge the B edge of the same kind nearest to it once shifted by o
        mid_a, mid_b = 0.5 * (ea.t0 + ea.t1), 0.5 * (eb.t0 + eb.t1)
        j = np.searchsorted(mid_b, mid_a + o)
        best = np.full(mid_a.size, -1)
        err = np.full(mid_a.size, np.inf)
        for jj in (j - 1, j):
            ok = (jj >= 0) & (jj < mid_b.size)
            jc = np.clip(jj, 0, mid_b.size - 1)
            d = np.abs(mid_b[jc] - mid_a - o)
            better = ok & (eb.rising[jc] == ea.rising) & (d < err)
            best = np.where(better, jc, best)
            err = np.where(better, d, err)
        hit = err < frame_s
        return int(hit.sum()), np.where(hit, best, -1)

    counts = np.array([matches(float(o))[0] for o in cand])
    top = int(np.argmax(counts))
    far = np.abs(cand - cand[top]) > 3.0 * frame_s  # nearer ones match within a frame anyway
    # a periodic blink: one period away all edges but those at the ends match again
    ambiguous = bool(far.any() and counts[far].max() >= 0.8 * counts[top])
    _, pair = matches(float(cand[top]))
    ia = np.nonzero(pair >= 0)[0]
    if ia.size == 0:
        raise TunnelgraphError("estimate_offset: no blink edge matched between the cameras")
    jb = pair[ia]
    lo_i = eb.t0[jb] - ea.t1[ia]  # the offset interval each matched edge allows
    hi_i = eb.t1[jb] - ea.t0[ia]
    # the most-covered point: sweep the interval ends
    ends = np.r_[lo_i, hi_i]
    kind = np.r_[np.ones(ia.size), -np.ones(ia.size)]
    order = np.lexsort((-kind, ends))  # at equal ends, open before close
    cover = np.cumsum(kind[order])
    k = int(np.argmax(cover))
    left = ends[order][k]
    right = ends[order][k + 1] if k + 1 < ends.size else left
    # the offset itself: the mean of the matched edges' midpoint differences, over the pairs
    # consistent with the most-covered point (a misread frame's spurious edges drop out). Each
    # camera's midpoint is off by a uniform +-half frame, zero-mean when the edge phases vary,
    # so the mean is unbiased with a standard error of ~0.41 frame / sqrt(n).
    x = 0.5 * (left + right)
    keep = (lo_i <= x) & (hi_i >= x)
    d = 0.5 * (eb.t0[jb] + eb.t1[jb])[keep] - 0.5 * (ea.t0[ia] + ea.t1[ia])[keep]
    n = int(keep.sum())
    return SyncResult(
        offset_s=float(d.mean()),
        std_error_s=float(d.std(ddof=1) / np.sqrt(n)) if n > 1 else float("inf"),
        interval_s=float(right - left),
        edges_used=n,
        edges_a=int(ea.t1.size),
        edges_b=int(eb.t1.size),
        ambiguous=ambiguous,
    )
