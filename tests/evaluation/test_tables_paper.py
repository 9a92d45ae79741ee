"""The paper-comparison tables: both Table II metrics per method, Table I's two statistics in
both units, the paper's Table I read both ways."""

from __future__ import annotations

import numpy as np

from tunnelgraph.evaluation.compare import table
from tunnelgraph.evaluation.tables import (
    PAPER_I,
    PAPER_I_COMPARED_UNIT,
    checkpoint_stats,
    table_one,
    table_one_rows,
)


def _ck(mean: float, n: int = 3) -> dict:
    return {
        a: {"mean": mean, "std": 1.5, "max": mean + 2} for a in ("lateral", "vertical", "axial")
    } | {"n_sections": n}


def test_checkpoint_stats_of_an_absent_paper_metric_are_missing_not_zero():
    m = {"checkpoint_error_mm": _ck(10.0), "checkpoint_error_paper_mm": None}
    assert checkpoint_stats(m)["lateral"] == (10.0, 1.5)
    assert checkpoint_stats(m, "checkpoint_error_paper_mm")["axial"] == (None, None)
    m["checkpoint_error_paper_mm"] = _ck(20.0, n=1)
    assert checkpoint_stats(m, "checkpoint_error_paper_mm")["axial"] == (20.0, None)


def test_compare_table_shows_both_checkpoint_metrics():
    row = {
        "label": "none",
        "checkpoint_mm": {"lateral": 11.0, "vertical": 12.0, "axial": 13.0},
        "checkpoint_std_mm": {"lateral": 1.0, "vertical": 2.0, "axial": 3.0},
        "checkpoint_paper_mm": {"lateral": 21.0, "vertical": None, "axial": 23.0},
        "checkpoint_paper_std_mm": {"lateral": 4.0, "vertical": None, "axial": 6.0},
        "pose_rms_mm": 5.0,
        "joint_rotation_deg": 0.1,
        "nees": None,
        "solve_seconds": 0.5,
    }
    md = table([row])
    line = md.splitlines()[2]
    assert "| 11 ± 1 | 12 ± 2 | 13 ± 3 | 21 ± 4 / — / 23 ± 6 |" in line
    assert "675 ± 360" in line


def test_table_one_has_both_statistics_in_both_units():
    by = {
        v: {
            "mean": np.degrees(a),
            "std": np.degrees(a / 2),
            "mean_rad": a,
            "std_rad": a / 2,
            "inlier_std_deg": {"mean": np.degrees(2 * a), "std": 1.0, "n": 4},
            "inlier_std_rad": {"mean": 2 * a, "std": np.radians(1.0), "n": 4},
        }
        for v, a in (("raw", 0.2), ("stab", 0.1))
    }
    rows = dict(table_one_rows(by))
    assert rows["ours, mean angle of d to d̄ (rad)"]["raw"] == (0.2, 0.1)
    assert rows["ours, std of inlier d per window (rad)"]["stab"] == (0.2, np.radians(1.0))
    assert np.isclose(rows["ours, std of inlier d per window (deg)"]["raw"][0], np.degrees(0.4))
    md = table_one(by)
    assert "| ours, mean angle of d to d̄ (rad) | 0.2000 ± 0.1000 | 0.1000 ± 0.0500 |" in md
    assert PAPER_I_COMPARED_UNIT == "rad" and "read as rad, compared" in md
    m, s = PAPER_I["raw"]
    assert f"{m:.2f} ± {s:.2f} rad ({np.degrees(m):.1f} ± {np.degrees(s):.1f} deg)" in md
    assert f"{m:.2f} ± {s:.2f} deg ({np.radians(m):.4f} ± {np.radians(s):.4f} rad)" in md
