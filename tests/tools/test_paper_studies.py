"""tools/paper_studies.py: its cases, and its tables and plots on fake results (no runs)."""

from __future__ import annotations

import json
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from conftest import ROOT

sys.path.insert(0, str(ROOT / "tools"))
import paper_studies as ps  # noqa: E402

from tunnelgraph.config import load_config, parse_config  # noqa: E402
from tunnelgraph.records import CycleInfo  # noqa: E402


def metrics(lat: float, ver: float, ax: float, rms: float, joint: float | None = None):
    m = {
        "checkpoint_mm": {"lateral": lat, "vertical": ver, "axial": ax},
        "checkpoint_sections": 7,
        "pose_rms_mm": rms,
        "nees_mean": None,
        "nees_dof": None,
        "solve_seconds": 0.1,
        "coverage": None,
    }
    if joint is not None:
        m["joint_correction_deg"] = joint
    m["joint_error_deg"] = rms / 100
    m["direction_error_deg"] = None if joint is None else 5.0
    return {"metrics": m, "error": None}


def fake_doc() -> dict:
    """Curvature-study results for two cases and two seeds; seed 502 of R150_left failed."""
    study = ps.curvature_study()
    names = ["straight", "R150_left"]
    runs = []
    for i, seed in enumerate((501, 502)):
        for j, name in enumerate(names):
            failed = name == "R150_left" and seed == 502
            base = 10.0 * (1 + i + 2 * j)  # straight: 10, 20; R150_left: 30, (failed)
            runs.append(
                {
                    "case": name,
                    "seed": seed,
                    "survey": "x",
                    "costs": {"simulate": {"cpu_s": 5.0}, "frontend": {"cpu_s": 20.0}},
                    "reused": False,
                    "log": {"count": 0, "first": []},
                    "error": {"error": "frontend: boom", "where": "x.py:1"} if failed else None,
                    "methods": {}
                    if failed
                    else {
                        "none": metrics(base, base + 1, base + 2, 5 * base),
                        "sequential (mean)": metrics(base, base, 3 * base, 6 * base, 0.5),
                        "sequential (arc)": metrics(base, base, 2 * base, 4 * base, 0.25),
                        "graph": metrics(1.0, 2.0, 3.0, 4.0),
                    },
                    "survey_stats": None
                    if failed
                    else {
                        "registered": 0.9 + 0.05 * i,
                        "registered_far": 0.5 + 0.1 * i,
                        "cycles": 2,
                        "landmark_views": 100,
                    },
                }
            )
    cases = {
        sc.case.name: {
            "description": sc.case.description,
            "overrides": [],
            "group": sc.group,
            "x": sc.x,
            "label": sc.label,
        }
        for sc in study.cases
        if sc.case.name in names
    }
    return {
        "study": "curvature",
        "config": "configs/sim/paper_model_tunnel.yaml",
        "seeds": [501, 502],
        "length_m": 12.0,
        "fps": 10.0,
        "paper": {"length_m": 30.0, "fps": 30.0, "cycle_length_m": 6.0, "speed_mps": 0.1},
        "wall_s": 120.0,
        "cases": cases,
        "methods": [row for row, _, _ in study.methods],
        "groups": study.groups,
        "runs": runs,
    }


def row(table: str, case: str, method: str) -> list[str]:
    for line in table.splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if cells[:2] == [case, method]:
            return cells
    raise AssertionError(f"no row {case} / {method}")


def test_table_cells_are_mean_and_worst_seed():
    table = ps.render(fake_doc())
    # straight, none: seeds 10/11/12 and 20/21/22 -> means 15/16/17, worst 20/21/22
    none = row(table, "straight", "none")
    assert none[2:9] == ["15 / 20", "16 / 21", "17 / 22", "17", "75", "—", "0.75 / 1.00"]
    assert none[-2:] == ["2", "0"]
    arc = row(table, "straight", "sequential (arc)")
    assert arc[7:10] == ["0.25", "0.60 / 0.80", "5.0"]  # eq. 9 rotation; joint, d̄ errors
    assert row(table, "straight", "graph")[7:10] == ["—", "0.04 / 0.04", "—"]
    # the failed seed is counted, listed, and left out of the means
    cells = row(table, "R150_left", "sequential (mean)")
    assert cells[2:5] == ["30 / 30", "30 / 30", "90 / 90"] and cells[-2:] == ["1", "1"]
    assert "`R150_left` / graph, none, sequential (arc), sequential (mean), seeds 502" in table
    assert "frontend: boom" in table
    # feasibility: registered % mean / worst seed
    feas = row(table, "straight", "2")
    assert feas[2:4] == ["92.5 / 90.0", "55.0 / 50.0"]
    assert "fresh seeds 501-502" in table and "`measurement_camera.fps` 10 instead of 30" in table
    assert "`tunnel.length` 12 m instead of 30 m" in table


def test_plots_are_pngs_and_from_json_remakes_everything(tmp_path):
    doc = fake_doc()
    pngs = ps.plots(doc)
    assert set(pngs) == {"radius"}
    assert pngs["radius"][:8] == b"\x89PNG\r\n\x1a\n"
    out = tmp_path / "curvature.md"
    ps.write_outputs(doc, out)
    assert json.loads(out.with_suffix(".json").read_text())["runs"] == doc["runs"]
    assert out.read_text() == ps.render(doc)
    assert (tmp_path / "curvature_radius.png").read_bytes()[:4] == b"\x89PNG"
    assert "![radius](curvature_radius.png)" in out.read_text()


def test_registered_fractions():
    ok = np.zeros(40, bool)
    ok[0:10] = True  # cycle 1: all 10 registered
    ok[20:28] = True  # cycle 2: 8 of 10, the last 2 (its far end) not
    data = SimpleNamespace(
        raw=SimpleNamespace(ok=ok),
        cycles=(CycleInfo(1, 0, 9), CycleInfo(2, 20, 29)),
        landmarks=None,
    )
    lit = np.ones(40, bool)
    lit[5] = False  # a laser-off frame: nothing to register, left out
    survey = SimpleNamespace(frames=SimpleNamespace(laser_on=lit))
    got = ps.registered_fractions(SimpleNamespace(data=data, survey=survey))
    assert got["registered"] == pytest.approx(17 / 19)
    assert got["registered_far"] == pytest.approx(1 / 2)  # last 10 %: one section per cycle
    assert got["cycles"] == 2 and got["landmark_views"] == 0


def test_study_cases_are_valid_configs_and_say_what_they_change():
    base = load_config(ps.PAPER_CONFIG)
    sp = ps.spacing_study()
    for sc in sp.cases:
        length = sp.length_m
        sim = parse_config(ps.case_data(base, sc.case, 501, length, 10.0)).simulation
        assert sim.tunnel.length == length and sim.measurement_camera.fps == 10.0
        assert sim.tunnel.length > sim.flight.cycle_length_m  # >= 2 cycles: a joint
        if sc.group == "spacing":
            assert sim.flight.cycle_length_m == sc.x and sim.landmarks.per_cycle == 2
        else:
            assert sim.flight.cycle_length_m == 6.0 and sim.landmarks.per_cycle == sc.x
            angles = [
                sim.landmarks.angles_deg[j % len(sim.landmarks.angles_deg)]
                for j in range(int(sc.x))
            ]
            assert len(set(angles)) == len(angles)  # no two markers of a cycle on one spot
    cv = ps.curvature_study()
    radii = [
        parse_config(
            ps.case_data(base, sc.case, 501, 12.0, 10.0)
        ).simulation.tunnel.alignment.radius
        for sc in cv.cases
    ]
    assert radii == [-150, -300, -600, None, 600, 300, 150]  # sorted by curvature, both hands
    assert [m for _, m, _ in cv.methods].count("sequential") == 2
