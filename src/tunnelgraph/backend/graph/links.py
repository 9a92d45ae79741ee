"""Which hand-offs the landmarks tie together: the survey's metric scale across each one.

The printed marker size makes the registration camera's distance to a marker metric. Across
a hand-off, the registration UAV's move is metric only through a marker seen from both hover
points (the cycle before and the cycle after): the measurement camera, held still, is seen
from both, at two depths whose difference is that move, which fixes the section scale.
Without such a marker the move rests on the views taken while the UAV flies (bridged by its
odometry, itself of unknown scale) and on the priors of the section and odometry scales: on
a 3 % grade, where the far markers fell below the detector's smallest side, the section and
both odometry scales drifted together by 6-10 %. The check reads the survey only, so it runs
before any solve and says which hand-offs carry the scale.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ...records import CycleInfo


@dataclass(frozen=True)
class HandoffLink:
    """Hand-off `handoff` (1-based, into cycle `cycles[1]` from `cycles[0]`): the markers seen
    from both hover points with, per marker, the fewer of its views from the two (frames);
    `while_moving`: markers seen during the move and from one hover point only."""

    handoff: int
    cycles: tuple[int, int]
    markers: tuple[int, ...]
    views: tuple[int, ...]
    while_moving: tuple[int, ...]

    def to_dict(self) -> dict[str, object]:
        return {
            "handoff": self.handoff,
            "cycles": list(self.cycles),
            "markers": list(self.markers),
            "views": list(self.views),
            "while_moving": list(self.while_moving),
        }


def _seen(frame: NDArray[np.int64], ids: NDArray[np.int64], a: int, b: int) -> dict[int, int]:
    """Views (frames) per marker id within frames a..b (inclusive); none when a < 0."""
    if a < 0 or b < a:
        return {}
    sel = (frame >= a) & (frame <= b)
    u, n = np.unique(ids[sel], return_counts=True)
    return {int(k): int(c) for k, c in zip(u, n, strict=True)}


def handoff_links(
    cycles: tuple[CycleInfo, ...], frame: NDArray[np.int64], ids: NDArray[np.int64]
) -> list[HandoffLink]:
    """One `HandoffLink` per hand-off of `cycles`, from marker detections (frame, id) (module
    docstring). A cycle's frames are its hover point's; a hand-off's are the move."""
    frame, ids = np.asarray(frame, np.int64), np.asarray(ids, np.int64)
    out = []
    for k in range(len(cycles) - 1):
        a, b = cycles[k], cycles[k + 1]
        before = _seen(frame, ids, a.first_frame, a.last_frame)
        after = _seen(frame, ids, b.first_frame, b.last_frame)
        moving = _seen(frame, ids, b.handoff_first, b.handoff_last)
        both = sorted(set(before) & set(after))
        bridged = sorted((set(moving) & (set(before) | set(after))) - set(both))
        out.append(
            HandoffLink(
                handoff=k + 1,
                cycles=(a.index, b.index),
                markers=tuple(both),
                views=tuple(min(before[m], after[m]) for m in both),
                while_moving=tuple(bridged),
            )
        )
    return out


def link_warnings(links: list[HandoffLink]) -> list[str]:
    """One line per hand-off that no marker seen from both hover points ties."""
    out = []
    for li in links:
        if li.markers:
            continue
        moving = (
            f"on the views of markers {', '.join(map(str, li.while_moving))} while the "
            "registration UAV moves and "
            if li.while_moving
            else ""
        )
        out.append(
            f"hand-off {li.handoff} (cycles {li.cycles[0]} -> {li.cycles[1]}): no landmark is "
            f"seen from both hover points, so the survey's scale across it rests {moving}on the "
            "section- and odometry-scale priors (place a marker where `tunnelgraph plan` says, "
            "or larger markers)"
        )
    return out
