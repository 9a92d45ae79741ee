"""Chunked initial values (`solve.graph.init: chunked`): initial values whose error does not
grow with the survey's length.

The chained values (eq. 1, 3) hang every cycle off the previous one through one joint
registration pair, so the joints' rotation errors add up along the survey; the global solve
then spends its iterations removing long-wavelength error (issue 15: 7 LM iterations at 30 m,
28-29 at 300 m). Here the survey is cut into chunks of `chunk_cycles` consecutive cycles,
consecutive chunks sharing one cycle: chunk k covers cycles [k (N - 1), k (N - 1) + N - 1]. Each
chunk's graph is the built graph's factors whose pose variables all lie in the chunk (the
marker corners they observe come along, with their printed-size factors), plus a gauge prior on
the chunk's first registration pose at its chained value; it is solved from the chained values.
Chunk k > 0 is then moved rigidly, by the SE(3) that puts the measurement-camera pose of the
shared cycle's first section onto chunk k-1's solved (and already moved) pose of that very
section, and its values replace the chained ones. The global pass starts from there.

Frames: every pose is world <- camera (X: measurement camera P, R: registration camera Q), the
world = Q_1 of the chained values (the global gauge); marker corners are world points (m).
Not for graphs with calibration variables (the calibration stage is bounded in length).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ...records import CycleInfo

IntArray = NDArray[np.int64]
log = logging.getLogger(__name__)
# gtsam.Symbol keys: the character in the top 8 bits, the index in the low 56
_CHR_SHIFT = 56
_INDEX_MASK = (1 << _CHR_SHIFT) - 1
POSE_CHARS = (ord("x"), ord("r"))
LANDMARK_CHAR = ord("l")

# (graph, start values) -> (solved values, iterations)
Solver = Callable[[Any, Any], tuple[Any, int]]


@dataclass(frozen=True)
class FactorSpan:
    """Where each factor of a graph sits along the survey: the smallest and largest frame index
    of its pose keys (X, R; -1 / -1 without any), whether it touches a variable that is neither
    a pose nor a marker corner, and its marker-corner keys."""

    lo: IntArray  # (N,)
    hi: IntArray  # (N,)
    other: NDArray[np.bool_]  # (N,)
    corners: list[tuple[int, ...]]  # per factor, its `l` keys


def factor_spans(graph: Any) -> FactorSpan:
    """The `FactorSpan` of every factor of a gtsam.NonlinearFactorGraph (one pass over its
    factors' keys)."""
    n = graph.size()
    lo = np.full(n, -1, np.int64)
    hi = np.full(n, -1, np.int64)
    other = np.zeros(n, bool)
    corners: list[tuple[int, ...]] = []
    pose_chars = set(POSE_CHARS)
    for i in range(n):  # plain ints: ~4x faster than numpy on a factor's 1-4 keys
        poses: list[int] = []
        lms: list[int] = []
        for k in graph.at(i).keys():
            ch = k >> _CHR_SHIFT
            if ch in pose_chars:
                poses.append(k & _INDEX_MASK)
            elif ch == LANDMARK_CHAR:
                lms.append(k)
            else:
                other[i] = True
        if poses:
            lo[i], hi[i] = min(poses), max(poses)
        corners.append(tuple(lms))
    return FactorSpan(lo, hi, other, corners)


def chunk_cycles_of(n_cycles: int, chunk: int) -> list[tuple[int, int]]:
    """Consecutive chunks (first, last cycle position, inclusive) of `chunk` cycles sharing
    one cycle, covering 0..n_cycles-1 (the last chunk may be shorter, never a single cycle
    unless the survey has one)."""
    if n_cycles <= chunk:
        return [(0, n_cycles - 1)]
    out, a = [], 0
    while a < n_cycles - 1:
        b = min(a + chunk - 1, n_cycles - 1)
        out.append((a, b))
        a = b
    return out


def _sub_values(values: Any, keys: list[int]) -> Any:
    import gtsam

    out = gtsam.Values()
    for k in keys:
        if values.exists(k):
            out.insert(k, values.atPose3(k) if _is_pose(k) else values.atPoint3(k))
    return out


def _is_pose(key: int) -> bool:
    return (int(key) >> _CHR_SHIFT) in POSE_CHARS


def chunked_values(
    graph: Any,
    values: Any,
    kinds: list[str],
    frames: IntArray,
    cycles: tuple[CycleInfo, ...],
    chunk: int,
    solve: Solver,
) -> tuple[Any, dict[str, Any]]:
    """Initial values of `graph` from its chained `values` chunk by chunk (module doc).

    frames: the solved frames (ascending); cycles: the survey's cycles; kinds: every factor's
    kind in graph order (the global gauge, kind "gauge", is replaced per chunk); solve: the
    optimiser for one chunk. Returns the new Values (every key of `values`) and a record
    (chunks, iterations per chunk, seconds)."""
    import gtsam
    from gtsam.symbol_shorthand import R as Rk
    from gtsam.symbol_shorthand import X as Xk

    t0 = time.perf_counter()
    span = factor_spans(graph)
    log.debug("chunked: factor spans in %.2f s", time.perf_counter() - t0)
    if span.other.any():
        raise ValueError("chunked initial values: the graph has calibration variables")
    gauge_kind = np.array([k == "gauge" for k in kinds])
    out = gtsam.Values(values)
    ranges = chunk_cycles_of(len(cycles), chunk)
    iterations: list[int] = []
    gauge_noise = gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)
    corner_only = (span.lo < 0) & np.array([bool(c) for c in span.corners])
    prev_anchor: Any = None  # the moved solved X of the shared section, from the last chunk
    for a, b in ranges:
        start, end = cycles[a].first_frame, cycles[b].last_frame
        mine = frames[(frames >= start) & (frames <= end)]
        if mine.size == 0:
            continue
        inside = (span.lo >= start) & (span.hi <= end) & ~gauge_kind
        sub = gtsam.NonlinearFactorGraph()
        corner_keys: set[int] = set()
        for i in np.flatnonzero(inside):
            sub.add(graph.at(int(i)))
            corner_keys.update(span.corners[i])
        for i in np.flatnonzero(corner_only):  # printed sizes between corners seen here
            if set(span.corners[i]) <= corner_keys:
                sub.add(graph.at(int(i)))
        first = int(mine[0])
        sub.add(gtsam.PriorFactorPose3(Rk(first), values.atPose3(Rk(first)), gauge_noise))
        keys = [Xk(int(f)) for f in mine] + [Rk(int(f)) for f in mine] + sorted(corner_keys)
        t1 = time.perf_counter()
        start_values = _sub_values(values, keys)
        t2 = time.perf_counter()
        solved, its = solve(sub, start_values)
        t3 = time.perf_counter()
        iterations.append(int(its))
        # the rigid move onto the previous chunk at the shared section (none for chunk 0)
        anchor = solved.atPose3(Xk(first))
        move = gtsam.Pose3() if prev_anchor is None else prev_anchor.compose(anchor.inverse())
        for k in keys:
            if _is_pose(k):
                out.update(k, move.compose(solved.atPose3(k)))
            else:
                out.update(k, move.transformFrom(solved.atPoint3(k)))
        last_cycle = cycles[b]
        shared = mine[(mine >= last_cycle.first_frame) & (mine <= last_cycle.last_frame)]
        prev_anchor = out.atPose3(Xk(int(shared[0]))) if shared.size else None
        log.debug(
            "chunked: cycles %d-%d: %d factors, values %.2f s, solve %.2f s (%d iterations), "
            "moved %.2f s",
            a + 1,
            b + 1,
            sub.size(),
            t2 - t1,
            t3 - t2,
            its,
            time.perf_counter() - t3,
        )
    record: dict[str, Any] = {
        "mode": "chunked",
        "chunk_cycles": chunk,
        "chunks": len(iterations),
        "iterations": iterations,
        "seconds": round(time.perf_counter() - t0, 3),
    }
    return out, record
