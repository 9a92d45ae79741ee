"""Back-end dispatch: a method name and the front-end's measurements -> a `Solution`.

Methods: `none` (chaining, eq. 1 and 3, on the raw registrations), `sequential` (the paper's
correction, `sequential.py`; its `stabilization` switch picks the registrations on stabilised
rays, its `pose_adjustment` switch the eq. 9-10 step) and `graph` (`graph.py`, on the raw
registrations: the graph models the hover drift itself).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from .errors import TunnelgraphError
from .frontend import DirectionWindow, FrontendResult
from .graph import GraphInput, GraphSettings, Gravity, LandmarkRays, Odometry, solve_graph
from .sequential import SequentialSettings, Solution, solve_none, solve_sequential
from .survey import CycleInfo

METHODS = ("none", "sequential", "graph")


@dataclass(frozen=True)
class SolveInput:
    """What the back-ends read from the front-end's measurements."""

    raw: FrontendResult
    stab: FrontendResult | None
    windows: dict[str, tuple[DirectionWindow, ...]]  # "raw" / "stab"
    cycles: tuple[CycleInfo, ...]
    handoff: NDArray[np.bool_] | None = None  # (F,) registration UAV moving
    odometry: dict[str, Odometry] = field(default_factory=dict)  # telemetry priors per UAV
    gravity: dict[str, Gravity] = field(default_factory=dict)
    landmarks: LandmarkRays | None = None

    def registrations(self, variant: str) -> FrontendResult:
        """The raw or the landmark-stabilised registrations ("raw" / "stab")."""
        res = self.stab if variant == "stab" else self.raw
        if res is None:
            raise TunnelgraphError(
                "the measurements have no stabilised registrations (front-end ran with "
                "frontend.stabilization.enabled: false); set solve.sequential.stabilization: false"
            )
        return res


def variant_of(method: str, settings: SequentialSettings) -> str:
    """Which registration variant a method uses: "raw" or "stab"."""
    return "stab" if method == "sequential" and settings.stabilization else "raw"


def solve(
    method: str,
    data: SolveInput,
    settings: SequentialSettings | None = None,
    graph_settings: GraphSettings | None = None,
    fps: float = 30.0,
) -> tuple[Solution, str, float]:
    """(solution, registration variant used, seconds)."""
    cfg = settings or SequentialSettings()
    if method not in METHODS:
        raise TunnelgraphError(f"unknown method {method!r} (choose from {', '.join(METHODS)})")
    variant = variant_of(method, cfg)
    res = data.registrations(variant)
    t0 = time.perf_counter()
    if method == "none":
        sol = solve_none(res, data.cycles)
    elif method == "graph":
        handoff = data.handoff if data.handoff is not None else np.zeros(res.ok.size, bool)
        gi = GraphInput(res, data.cycles, handoff, data.odometry, data.gravity, data.landmarks)
        sol = solve_graph(gi, graph_settings, fps)
    else:
        sol = solve_sequential(res, data.windows.get(variant, ()), data.cycles, cfg)
    return sol, variant, time.perf_counter() - t0
