"""`tunnelgraph compare`: every method and the ablation on the sample survey."""

import json

import pytest

from tunnelgraph.backend.graph import ablation_switches
from tunnelgraph.cli import main
from tunnelgraph.evaluation.tables import PAPER_II


@pytest.mark.slow  # sample_measured (~20 s), then three solves and every ablation
def test_compare_runs_every_method_and_the_ablation(sample_measured, tmp_path, capsys):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("{}\n")
    out = tmp_path / "cmp"
    args = ["compare", str(cfg), "--survey", str(sample_measured), "--out", str(out)]
    assert main([*args, "--ablation"]) == 0
    md = capsys.readouterr().out
    rows = json.loads((out / "comparison.json").read_text())
    labels = [r["label"] for r in rows]
    assert labels[:3] == ["none", "sequential", "graph"]
    assert len(rows) == 3 + len(ablation_switches())
    for r in rows:
        assert all(r["checkpoint_mm"][a] is not None for a in ("lateral", "vertical", "axial"))
        assert r["label"] in md
    # each method's result folder is a full `solve` result; ablation folders have no cloud
    for m in ("none", "sequential", "graph"):
        assert (out / m / "metrics.json").exists() and (out / m / "cloud.ply").exists()
    assert (out / "ablation" / "landmarks_off" / "metrics.json").exists()
    assert not (out / "ablation" / "landmarks_off" / "cloud.ply").exists()
    # the toggled family really differs from the defaults
    graph = next(r for r in rows if r["label"] == "graph")
    no_lm = next(r for r in rows if r["label"] == "graph, landmarks off")
    assert graph["checkpoint_mm"] != no_lm["checkpoint_mm"]
    # the paper's numbers are printed beside none and sequential
    assert f"{PAPER_II['none'][0][0]} ± {PAPER_II['none'][0][1]}" in md
    # an existing comparison is kept without --force
    assert main(args) == 2
    assert "--force" in capsys.readouterr().err
