"""Back-end dispatch: a method name and the front-end's measurements -> a `Solution`.

Methods: `none` (chaining, eq. 1 and 3, on the raw registrations), `sequential` (the
paper's correction, `backend/sequential.py`; its `stabilization` switch picks the
registrations on stabilised rays, its `pose_adjustment` switch the eq. 9-10 step) and
`graph` (`backend/graph/`, on the raw registrations: the graph models the hover drift
itself).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from ..config import GraphConfig
from ..errors import TunnelgraphError
from ..records import Solution, SolveInput
from .graph import GraphInput, solve_graph
from .sequential import SequentialSettings, solve_none, solve_sequential

METHODS = ("none", "sequential", "graph")


def variant_of(method: str, settings: SequentialSettings) -> str:
    """Which registration variant a method uses: "raw" or "stab"."""
    return "stab" if method == "sequential" and settings.stabilization else "raw"


def solve(
    method: str,
    data: SolveInput,
    settings: SequentialSettings | None = None,
    graph_config: GraphConfig | None = None,
    fps: float = 30.0,
    incremental: bool = False,
    on_cycle: Callable[[int, Solution, float], None] | None = None,
) -> tuple[Solution, str, float]:
    """(solution, registration variant used, seconds). incremental: the graph solved by iSAM2
    one cycle at a time (`graph/incremental.py`), `on_cycle(k, survey so far, seconds)` after
    each cycle; only with method graph."""
    cfg = settings or SequentialSettings()
    if method not in METHODS:
        raise TunnelgraphError(f"unknown method {method!r} (choose from {', '.join(METHODS)})")
    if incremental and method != "graph":
        raise TunnelgraphError(f"--incremental is a mode of --method graph, not of {method!r}")
    variant = variant_of(method, cfg)
    res = data.registrations(variant)
    t0 = time.perf_counter()
    if method == "none":
        sol = solve_none(res, data.cycles)
    elif method == "graph":
        handoff = data.handoff if data.handoff is not None else np.zeros(res.ok.size, bool)
        gi = GraphInput(
            res,
            data.cycles,
            handoff,
            data.odometry,
            data.gravity,
            data.landmarks,
            data.fisheye_markers,
            data.fisheye_prior,
        )
        if incremental:
            from .graph.incremental import solve_incremental

            inc = solve_incremental(gi, graph_config, fps, data.checkpoint_frames, on_cycle)
            sol = inc.solution
        else:
            sol = solve_graph(gi, graph_config, fps, data.checkpoint_frames)
    else:
        sol = solve_sequential(res, data.windows.get(variant, ()), data.cycles, cfg)
    return sol, variant, time.perf_counter() - t0
