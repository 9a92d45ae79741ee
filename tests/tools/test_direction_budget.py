"""tools/direction_budget.py on the tiny survey: the rows run the real estimators with the named
inputs swapped in, so the noise-free inputs give the smaller direction errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, tool_fixture

tool = tool_fixture("direction_budget")


@pytest.mark.slow  # simulates and registers the tiny survey per row (~8 s)
def test_budget_rows_on_the_tiny_survey(tool, tmp_path: Path) -> None:
    out, js = tmp_path / "budget.md", tmp_path / "budget.json"
    out.write_text(
        "# Notes kept\n\n<!-- direction-budget:begin -->\nold\n<!-- direction-budget:end -->\n"
    )
    argv = ["--config", str(ROOT / "configs/sim/tiny.yaml"), "--length", "0", "--seed", "3"]
    argv += ["--fps", "15"]
    argv += ["--rows", "floor,raw", "--out", str(out), "--json", str(js), "--work", str(tmp_path)]
    assert tool.main(argv) == 0
    rows = {r["key"]: r for r in json.loads(js.read_text())["seeds"]["3"]["rows"]}
    floor, raw = rows["floor"], rows["raw"]
    assert floor["poses"] == "true" and raw["poses"] == "registered"
    for r in (floor, raw):
        assert r["table_i"]["n"] > 20
        assert all(w["dbar_error_deg"] is not None for w in r["windows"])
    # True rings and true poses: only the CPD's own error is left, well below the raw row's.
    assert floor["table_i"]["mean"] < 0.5 * raw["table_i"]["mean"]
    e_floor = np.mean([w["dbar_error_deg"] for w in floor["windows"]])
    e_raw = np.mean([w["dbar_error_deg"] for w in raw["windows"]])
    assert e_floor < e_raw
    text = out.read_text()
    assert text.startswith("# Notes kept") and "old" not in text
    assert "true rings, true poses" in text and "Table I mean" in text
    # Per-row JSON in --work: a second run with --reuse reads them back unchanged.
    assert len(list(tmp_path.glob("floor-*.json"))) == 1
    assert tool.main(argv + ["--reuse"]) == 0
    again = {r["key"]: r for r in json.loads(js.read_text())["seeds"]["3"]["rows"]}
    assert again == rows


def test_true_poses_are_in_the_cycle_frame_or_the_drifting_one(tool) -> None:
    from tunnelgraph import geometry as geo
    from tunnelgraph.sim.simulate import simulate

    from conftest import tiny

    sim = simulate(tiny(seed=3, measurement_camera={"fps": 10.0}))
    s, t = sim.survey, sim.truth
    c = s.cycles[-1]
    fixed = tool.true_qTp(s, t, drifting=False)
    moving = tool.true_qTp(s, t, drifting=True)
    i = c.last_frame
    np.testing.assert_allclose(t.wTq[c.first_frame] @ fixed[i], t.wTp[i], atol=1e-9)
    np.testing.assert_allclose(t.wTq[i] @ moving[i], t.wTp[i], atol=1e-9)
    # The hovering camera drifts, so the two differ within a cycle (not at its first frame).
    np.testing.assert_allclose(fixed[c.first_frame], moving[c.first_frame], atol=1e-12)
    assert np.linalg.norm(geo.invert_pose(fixed[i]) @ moving[i] - np.eye(4)) > 1e-4
