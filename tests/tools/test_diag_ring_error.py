"""tools/diag_ring_error.py: the measured rings' radial error against the simulator's true
fisheye and laser plane, on the sample survey and on a copy whose calibration errors are zero."""

from __future__ import annotations

import shutil

import numpy as np
import yaml

from conftest import ROOT, tool_fixture

SAMPLE = ROOT / "datasets" / "sample_tiny"


tool = tool_fixture("diag_ring_error")


def test_the_sample_rings_are_off_and_an_exact_calibration_gives_zero(tool, tmp_path) -> None:
    """The sample's fisheye (focal +0.1 %, residual k1 and principal point) and laser plane
    (offset 1 mm, tilt) errors make its rings a few per cent off, growing with the radius; the
    same pixels with every calibration error zeroed triangulate identically (error 0)."""
    err = tool.radial_errors(SAMPLE, every=20)
    assert err.shape[0] > 1000 and np.all(np.isfinite(err))
    assert np.abs(err[:, 1]).mean() > 0.005
    far, near = err[:, 0] > 4.0, err[:, 0] < 3.5
    assert np.abs(err[far, 1]).mean() > np.abs(err[near, 1]).mean()
    copy = tmp_path / "s"
    (copy / "ground_truth").mkdir(parents=True)
    shutil.copy(SAMPLE / "frames.npz", copy / "frames.npz")
    cfg = yaml.safe_load((SAMPLE / "ground_truth" / "config.resolved.yaml").read_text())
    ce = cfg["simulation"]["calibration_error"]
    ce["measurement"] = {k: 0.0 for k in ce["measurement"]}
    ce["laser"] = {k: 0.0 for k in ce["laser"]}
    ce["residual"]["enabled"] = False
    (copy / "ground_truth" / "config.resolved.yaml").write_text(yaml.safe_dump(cfg))
    exact = tool.radial_errors(copy, every=20)
    assert exact.shape[0] > 1000 and np.abs(exact[:, 1]).max() < 1e-9


def test_the_table_bins_by_radius_and_the_cli_rejects_a_folder_without_truth(
    tool, tmp_path, capsys
) -> None:
    err = np.c_[np.r_[np.full(30, 2.5), np.full(30, 4.2), np.full(5, 7.0)], np.full(65, 0.01)]
    lines = tool.table(err).splitlines()
    assert lines[2].startswith("| 2.0–3.0 | +10.00 | 30 |")
    assert lines[3].startswith("| 4.0–5.0 | +10.00 | 30 |")
    assert len(lines) == 4  # the 5-point bin is left out
    assert tool.main([str(tmp_path)]) == 2
    assert "needs frames.npz" in capsys.readouterr().err
