"""`checkpoint_error_paper_mm` through the whole solve path on the committed sample survey: with
its checkpoint detections, and on a copy without them (a survey of the earlier format)."""

from __future__ import annotations

import logging
import shutil

import numpy as np
import pytest

from tunnelgraph.config import parse_config
from tunnelgraph.io.survey import FRAMES, load_survey
from tunnelgraph.stages import load_inputs, solve_survey

CFG = parse_config({"solve": {"output": {"cloud": False}}})


# Both solve the sample survey (its front-end fixture and a graph solve each): slow.
pytestmark = pytest.mark.slow


def test_sample_with_detections_has_both_checkpoint_metrics(sample_measured, tmp_path):
    assert load_survey(sample_measured).checkpoints is not None
    m = solve_survey(CFG, load_inputs(sample_measured), "none", tmp_path / "none").metrics
    assert m is not None
    pose, paper = m["checkpoint_error_mm"], m["checkpoint_error_paper_mm"]
    assert paper is not None and paper["n_sections"] == pose["n_sections"] >= 1
    assert all(paper[a]["mean"] is not None for a in ("lateral", "vertical", "axial", "norm"))
    located = [x for x in paper["markers"] if x["located"]]
    assert located and all(x["plane_distance_mm"] <= 50 for x in located)


def test_survey_without_detections_loads_and_evaluates(sample_measured, tmp_path, caplog):
    root = tmp_path / "survey"
    shutil.copytree(sample_measured, root)
    with np.load(root / FRAMES) as z:
        arrays = {k: z[k] for k in z.files if not k.startswith("ck_")}
    np.savez(root / FRAMES, **arrays)
    assert load_survey(root).checkpoints is None
    with caplog.at_level(logging.INFO, logger="tunnelgraph.evaluation.metrics"):
        m = solve_survey(CFG, load_inputs(root), "none", tmp_path / "none").metrics
    assert m is not None
    assert m["checkpoint_error_paper_mm"] is None  # absent, not zero
    assert m["checkpoint_error_mm"]["n_sections"] >= 1
    assert "no checkpoint detections" in caplog.text
