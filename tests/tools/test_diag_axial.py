"""tools/diag_axial.py: the per-cycle split of the axial error into a constant and a
depth-proportional part, the rotation error's axes, and the tool on the sample survey."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import tool_fixture

tool = tool_fixture("diag_axial")


def test_the_split_recovers_each_cycles_offset_and_depth_scale(tool) -> None:
    rng = np.random.default_rng(0)
    depth = np.r_[np.linspace(7, 13, 50), np.linspace(6.5, 8.5, 30), [7.0, 7.1]]
    cycle = np.r_[np.full(50, 1), np.full(30, 2), [3, 3]]
    # cycle 1: -18 mm + 0.5 % of depth; cycle 2: +10 mm - 0.3 %; cycle 3 has two sections
    err = np.where(cycle == 1, -18.0 + 5.0 * depth, 10.0 - 3.0 * depth)
    noisy = err + np.where(cycle == 2, rng.normal(0.0, 0.5, err.size), 0.0)
    out = tool.axial_split(noisy, depth, cycle)
    assert [s.cycle for s in out] == [1, 2]  # cycle 3: too few sections to fit a line
    one, two = out
    assert one.offset_mm == pytest.approx(-18.0, abs=1e-9)
    assert one.slope_pct == pytest.approx(0.5, abs=1e-12)
    assert one.rms_left_mm == pytest.approx(0.0, abs=1e-9)
    assert one.depth_m == (7.0, 13.0) and one.sections == 50
    assert two.slope_pct == pytest.approx(-0.3, abs=0.05)
    assert 0.3 < two.rms_left_mm < 0.7
    with pytest.raises(ValueError, match="one length"):
        tool.axial_split(err[:-1], depth, cycle)


def test_a_short_depth_range_is_not_fitted(tool) -> None:
    depth = np.linspace(7.0, 7.5, 20)
    assert tool.axial_split(np.zeros(20), depth, np.ones(20, int)) == []


def test_depth_ratios_per_band(tool) -> None:
    z = np.r_[np.linspace(6.0, 6.9, 10), np.linspace(7.0, 7.9, 10), [8.5, 8.6]]
    a, b = z * 1.002, z * (1.0 - 0.003)
    out = tool.depth_ratios(z, [a, b])
    assert [(lo, hi, n) for lo, hi, n, _ in out] == [(6.0, 7.0, 10), (7.0, 8.0, 10)]  # 8-9: 2
    for _, _, _, (ra, rb) in out:
        assert ra == pytest.approx(0.002, abs=1e-12) and rb == pytest.approx(-0.003, abs=1e-12)


def test_rotation_errors_are_named_by_the_tunnel_axes(tool) -> None:
    from tunnelgraph import geometry as geo

    # tunnel start frame turned 30 deg about the vertical: x axial, y lateral, z up
    wR0 = geo.exp_so3(np.radians([0.0, 0.0, 30.0]))
    true = np.repeat(np.eye(4)[None], 2, axis=0)
    true[1, :3, :3] = geo.exp_so3(np.radians([5.0, -3.0, 40.0]))
    est = true.copy()
    # a 1.2 deg pitch error: about the tunnel's lateral axis (wR0's second column), in the world
    pitch = geo.exp_so3(np.radians(1.2) * wR0[:, 1])
    est[:, :3, :3] = pitch @ true[:, :3, :3]
    rot = tool.rotation_errors_deg(est, true, wR0)
    assert rot == pytest.approx(np.array([[0.0, 1.2, 0.0]] * 2), abs=1e-9)


@pytest.mark.slow  # the sample survey's front-end (sample_measured, shared) and a plain solve
def test_the_tool_on_the_sample_survey(tool, sample_measured, tmp_path, capsys) -> None:
    from tunnelgraph.cli import main

    cfg = tmp_path / "c.yaml"
    cfg.write_text("solve: {methods: [none]}\n")
    out = tmp_path / "none"
    argv = ["solve", str(cfg), "--survey", str(sample_measured), "--method", "none"]
    assert main([*argv, "--out", str(out), "-q"]) == 0
    capsys.readouterr()
    tool.main([str(out), str(sample_measured)])
    text = capsys.readouterr().out
    cycles = text.split("| marker |")[0]  # the cycle table comes before the markers'
    rows = [r for r in cycles.splitlines() if r.startswith("| 1 |") or r.startswith("| 2 |")]
    assert rows, text  # one row per cycle the line could be fitted on
    assert "| true depth m | frames | depth measured (median) % |" in text
    for r in rows:
        cells = [c.strip() for c in r.strip("|").split("|")]
        assert len(cells) == 7
        offset, slope, left = (float(c) for c in cells[3:6])
        assert np.isfinite([offset, slope, left]).all() and left >= 0.0
