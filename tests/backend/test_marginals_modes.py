"""`solve.graph.marginals`: all / keyframes / checkpoints / none compute the marginals they say,
leave NaN (or, with none, nothing) elsewhere, and the result folder writes exactly that."""

import numpy as np
import pytest
from test_solve_gn import NATIVE, survey

from tunnelgraph.backend.graph import solve_graph
from tunnelgraph.config import GraphConfig
from tunnelgraph.io.results import load_solution, write_solution

pytest.importorskip("gtsam")

CYCLES, SECTIONS = 4, 12


@pytest.fixture(scope="module")
def data():
    return survey(cycles=CYCLES, sections=SECTIONS)[0]


def run(data, mode, checkpoint_frames=None, **graph):
    cfg = GraphConfig(**{**NATIVE, "marginals": mode, **graph})
    return solve_graph(data, cfg, checkpoint_frames=checkpoint_frames)


def finite_frames(sol) -> set[int]:
    ok = np.isfinite(sol.covariances).all(axis=(1, 2))
    assert np.isnan(sol.covariances[~ok]).all()  # a section has all or nothing
    return set(sol.frames[ok].tolist())


@pytest.fixture(scope="module")
def everything(data):
    return run(data, "all")


def test_all_gives_every_section_a_marginal(everything):
    assert finite_frames(everything) == set(everything.frames.tolist())
    assert everything.info["marginal_sections"] == everything.frames.size


def test_keyframes_are_every_kth_section_and_each_cycles_ends(data, everything):
    sol = run(data, "keyframes", marginals_every=5)
    want = set()
    for c in data.cycles:
        s = list(range(c.first_frame, c.last_frame + 1))
        want |= set(s[::5]) | {s[0], s[-1]}
    assert finite_frames(sol) == want
    assert sol.info["marginal_sections"] == len(want)
    # the same factorisation: the kept marginals are the `all` ones
    rows = np.isin(sol.frames, sorted(want))
    assert np.allclose(sol.covariances[rows], everything.covariances[rows], rtol=1e-9, atol=0)
    assert np.array_equal(sol.poses, everything.poses)  # marginals do not touch the solution


def test_checkpoints_are_the_sections_a_checkpoint_was_detected_in(data, everything):
    detected = np.array([3, 4, 17, 30, 1000])  # 1000: no such section
    sol = run(data, "checkpoints", checkpoint_frames=detected)
    assert finite_frames(sol) == {3, 4, 17, 30}
    rows = np.isin(sol.frames, [3, 4, 17, 30])
    assert np.allclose(sol.covariances[rows], everything.covariances[rows], rtol=1e-9, atol=0)
    # without detections: no section has a marginal, none pretends to
    bare = run(data, "checkpoints")
    assert finite_frames(bare) == set() and bare.info["marginal_sections"] == 0


def test_none_computes_no_marginal(data, everything):
    sol = run(data, "none")
    assert sol.covariances is None and sol.info["marginal_sections"] == 0
    assert sol.info["seconds_marginals"] == 0.0
    assert np.array_equal(sol.poses, everything.poses)


@pytest.mark.parametrize("mode", ["keyframes", "none"])
def test_the_result_folder_writes_what_the_mode_computed(data, tmp_path, mode):
    sol = run(data, mode, marginals_every=5)
    times = np.arange(data.res.ok.size) / 30.0
    write_solution(tmp_path, sol, times, "{}\n", dict(sol.info))
    z = np.load(tmp_path / "poses.npz")
    rows = (tmp_path / "poses.csv").read_text().splitlines()[1:]
    sig_fields = [r.split(",")[9:15] for r in rows]
    if mode == "none":
        assert "covariances" not in z.files and "sigmas" not in z.files
        assert all(f == [""] * 6 for f in sig_fields)
        assert load_solution(tmp_path).covariances is None
        return
    have = np.isfinite(z["sigmas"]).all(axis=1)
    assert have.sum() == sol.info["marginal_sections"] and 0 < have.sum() < len(rows)
    assert np.isnan(z["sigmas"][~have]).all()
    for k, f in enumerate(sig_fields):  # `nan` exactly where no marginal was computed
        assert (f == ["nan"] * 6) == (not have[k]), (k, f)
    back = load_solution(tmp_path)
    assert np.array_equal(np.isnan(back.covariances), np.isnan(sol.covariances))


@pytest.mark.slow  # the sample survey's front-end (sample_measured) and two graph solves
@pytest.mark.parametrize("mode", ["checkpoints", "keyframes"])
def test_modes_through_the_pipeline(sample_measured, tmp_path, mode):
    """`solve` on the sample survey: with `checkpoints` the σ rows are exactly the sections in
    whose frames a checkpoint marker was detected (frames.npz ck_frame); with `keyframes` a
    subset; NEES and coverage in metrics.json come from the sections that have σ."""
    import json

    from tunnelgraph.cli import main

    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"solve: {{graph: {{marginals: {mode}}}}}\n")
    out = tmp_path / "graph"
    argv = ["solve", str(cfg), "--survey", str(sample_measured), "--method", "graph", "-q"]
    assert main([*argv, "--out", str(out)]) == 0
    sol = load_solution(out)
    has = finite_frames(sol)
    if mode == "checkpoints":
        ck = set(np.unique(np.load(sample_measured / "frames.npz")["ck_frame"]).tolist())
        assert has == ck & set(sol.frames.tolist()) and has
    else:
        assert 0 < len(has) < 0.2 * sol.frames.size
    m = json.loads((out / "metrics.json").read_text())
    assert m["nees"]["n"] == len(has) and m["nees"]["mean"] is not None
