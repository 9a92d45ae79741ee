"""The landmarks' ties across hand-offs (`backend/graph/links.py`) and the calibration stage's
landmark thinning, on constructed detections."""

import logging

import numpy as np
import pytest
from test_graph_families import NATIVE_ONLY
from test_graph_landmarks import case

from tunnelgraph.backend.graph import GraphInput, solve_graph
from tunnelgraph.backend.graph.links import handoff_links, link_warnings
from tunnelgraph.backend.graph.solve import build
from tunnelgraph.config import GraphConfig
from tunnelgraph.records import CycleInfo
from tunnelgraph.report.sections import handoff_link_section

# three cycles of 10 frames, hand-offs of 5 frames before cycles 2 and 3
CYCLES = (CycleInfo(1, 0, 9), CycleInfo(2, 15, 24, 10, 14), CycleInfo(3, 30, 39, 25, 29))


def detections(seen: dict[int, list[int]]) -> tuple[np.ndarray, np.ndarray]:
    """(frame, id) sorted by frame from {marker id: frames}."""
    pairs = sorted((f, m) for m, fs in seen.items() for f in fs)
    return np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])


def test_a_marker_seen_from_both_hover_points_ties_the_handoff():
    # marker 1: 7 views from hover 1, 3 from hover 2; marker 2: hover 2 and 3; marker 3:
    # hover 3 and the move before it only
    frame, ids = detections(
        {1: [*range(0, 7), 15, 16, 17], 2: [20, 21, 30, 31, 32, 33], 3: [26, 27, 35]}
    )
    links = handoff_links(CYCLES, frame, ids)
    assert [li.handoff for li in links] == [1, 2]
    assert links[0].cycles == (1, 2) and links[0].markers == (1,) and links[0].views == (3,)
    assert links[1].cycles == (2, 3) and links[1].markers == (2,) and links[1].views == (2,)
    assert links[1].while_moving == (3,)  # seen while moving and from hover 3, not from 2
    assert link_warnings(links) == []
    assert links[0].to_dict() == {
        "handoff": 1,
        "cycles": [1, 2],
        "markers": [1],
        "views": [3],
        "while_moving": [],
    }


def test_a_handoff_no_marker_ties_is_named_with_what_is_left():
    # marker 5 seen from hover 1 and during the move into cycle 2, never from hover 2
    frame, ids = detections({5: [2, 3, 11, 12], 6: [16, 17, 31]})
    links = handoff_links(CYCLES, frame, ids)
    assert links[0].markers == () and links[0].while_moving == (5,)
    assert links[1].markers == (6,)
    (w,) = link_warnings(links)
    assert w.startswith("hand-off 1 (cycles 1 -> 2): no landmark is seen from both hover points")
    assert "markers 5 while the registration UAV moves" in w
    # no views at all: nothing but the priors
    (w0, w1) = link_warnings(handoff_links(CYCLES, np.zeros(0, int), np.zeros(0, int)))
    assert "rests on the section- and odometry-scale priors" in w0 and "moves" not in w0
    assert w1.startswith("hand-off 2 (cycles 2 -> 3)")


def test_the_report_flags_the_untied_handoff():
    frame, ids = detections({5: [2, 3, 11, 12], 6: [16, 17, 31]})
    sec = handoff_link_section([li.to_dict() for li in handoff_links(CYCLES, frame, ids)])
    assert sec is not None
    ((head, rows),) = sec.tables
    assert rows[0][2] == "none" and rows[0][-1] == "scale on priors" and rows[0][4] == "5"
    assert rows[1][2] == "6" and rows[1][3] == "1" and rows[1][-1] == ""
    assert handoff_link_section(None) is None and handoff_link_section([]) is None


pytest.importorskip("gtsam")


def test_the_solution_says_which_markers_tie_each_handoff(caplog):
    res, cycles, lm = case()  # markers 2 and 7 seen from both hover points in every frame
    cfg = GraphConfig(**NATIVE_ONLY, landmarks={"every": 1})
    sol = solve_graph(GraphInput(res, cycles, np.zeros(20, bool), {}, landmarks=lm), cfg)
    assert sol.info["handoff_links"] == [
        {"handoff": 1, "cycles": [1, 2], "markers": [2, 7], "views": [10, 10], "while_moving": []}
    ]
    # the markers of hover 2 only: the hand-off is untied, and the log says so
    keep = lm.frame < 10
    lm1 = type(lm)(lm.frame[keep], lm.id[keep], lm.corners[keep], lm.size_m, lm.sigma)
    with caplog.at_level(logging.WARNING):
        sol = solve_graph(GraphInput(res, cycles, np.zeros(20, bool), {}, landmarks=lm1), cfg)
    assert sol.info["handoff_links"][0]["markers"] == []
    assert any("hand-off 1 (cycles 1 -> 2): no landmark" in r.message for r in caplog.records)


@pytest.mark.parametrize(
    ("stride", "every", "frames_with_views"), [(1, 4, 5), (4, 4, 8), (4, 8, 4)]
)
def test_landmark_views_are_thinned_once_per_survey_frame(stride, every, frames_with_views):
    """`landmarks.every` counts the survey's frames: a graph thinned to every `stride`-th
    frame (the calibration stage) takes every `every // stride`-th of its own frames, so a
    stride at least `every` keeps the views of all its frames (thinning twice kept 1 in
    stride x every)."""
    res, cycles, lm = case()  # 20 frames, views in every frame
    cfg = GraphConfig(**NATIVE_ONLY, frame_stride=stride, landmarks={"every": every})
    b = build(GraphInput(res, cycles, np.zeros(20, bool), {}, landmarks=lm), cfg, 30.0)
    corners = b.kinds.count("landmark_corners")
    assert corners == frames_with_views * 2 * 4  # 2 markers x 4 corners per frame
