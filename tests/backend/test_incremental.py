"""Live mode (`solve --method graph --incremental`): the split of the graph by cycle, iSAM2 one
cycle at a time against the batch graph on a small noisy survey drawn from known poses
(`test_solve_gn.survey`), the partial solutions, the CLI on the sample survey."""

import json

import numpy as np
import pytest
import yaml
from test_solve_gn import NATIVE, survey

from tunnelgraph import geometry as geo
from tunnelgraph.backend.graph import solve_graph
from tunnelgraph.backend.graph.incremental import (
    frame_cycles,
    solve_incremental,
    split_by_cycle,
)
from tunnelgraph.backend.graph.solve import build
from tunnelgraph.cli import main
from tunnelgraph.config import GraphConfig
from tunnelgraph.errors import TunnelgraphError
from tunnelgraph.records import CycleInfo

gtsam = pytest.importorskip("gtsam")
X = gtsam.symbol_shorthand.X
R = gtsam.symbol_shorthand.R

# the batch reference converged tightly, so that "the batch result" is the optimum itself
TIGHT = {"relative_tolerance": 1e-10, "max_iterations": 50}
SIG_ROT, SIG_T = 2e-3, 3e-3  # the survey's registration noise (rad, m), test_solve_gn


def distance(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(max position difference m, max rotation difference deg) of two pose stacks."""
    d = geo.invert_pose(a) @ b
    rot = max(np.degrees(np.linalg.norm(geo.log_so3(x[:3, :3]))) for x in d)
    return float(np.linalg.norm(d[:, :3, 3], axis=1).max()), float(rot)


def incremental(**inc) -> dict:
    return {"incremental": inc} if inc else {}


def test_hand_off_frames_become_available_with_the_next_cycle():
    cycles = (CycleInfo(1, 0, 4), CycleInfo(2, 8, 12))
    assert frame_cycles(np.array([0, 4, 5, 7, 8, 12]), cycles).tolist() == [0, 0, 1, 1, 1, 1]


def _tiny_graph():
    """Poses X/R of frames 0..9 (cycles 0-4, 5-9), corners l0 seen from R(2) and R(7), l1 from
    R(7) only, a range between them, a between factor across the joint."""
    g = gtsam.NonlinearFactorGraph()
    v = gtsam.Values()
    n6 = gtsam.noiseModel.Isotropic.Sigma(6, 0.1)
    n2 = gtsam.noiseModel.Isotropic.Sigma(2, 0.01)
    K = gtsam.Cal3_S2(1.0, 1.0, 0.0, 0.0, 0.0)
    l0, l1 = gtsam.symbol("l", 0), gtsam.symbol("l", 1)
    for i in range(10):
        v.insert(X(i), gtsam.Pose3())
        v.insert(R(i), gtsam.Pose3())
    v.insert(l0, np.array([0.0, 0.0, 2.0]))
    v.insert(l1, np.array([0.1, 0.0, 2.0]))
    g.add(gtsam.PriorFactorPose3(R(0), gtsam.Pose3(), n6))  # 0: cycle 0
    g.add(gtsam.BetweenFactorPose3(X(3), X(6), gtsam.Pose3(), n6))  # 1: cycle 1
    g.add(gtsam.GenericProjectionFactorCal3_S2(np.zeros(2), n2, R(2), l0, K))  # 2: cycle 0
    g.add(gtsam.GenericProjectionFactorCal3_S2(np.zeros(2), n2, R(7), l0, K))  # 3: cycle 1
    g.add(gtsam.GenericProjectionFactorCal3_S2(np.zeros(2), n2, R(7), l1, K))  # 4: cycle 1
    g.add(gtsam.RangeFactor3(l0, l1, 0.1, gtsam.noiseModel.Isotropic.Sigma(1, 1e-3)))  # 5: 1
    return g, v, (CycleInfo(1, 0, 4), CycleInfo(2, 5, 9)), (l0, l1)


def test_factors_come_with_their_latest_variable_and_corners_with_their_first_view():
    g, v, cycles, (l0, l1) = _tiny_graph()
    s = split_by_cycle(g, v, cycles)
    assert s.factor_cycle.tolist() == [0, 1, 0, 1, 1, 1]
    assert s.key_cycle[l0] == 0 and s.key_cycle[l1] == 1
    assert s.key_cycle[X(4)] == 0 and s.key_cycle[R(5)] == 1
    assert set(s.key_cycle) == set(v.keys())
    # no factor arrives before one of its variables
    for i in range(g.size()):
        assert all(s.key_cycle[k] <= s.factor_cycle[i] for k in g.at(i).keys())


def test_the_built_graph_splits_so_every_factor_has_its_variables():
    data, _ = survey(cycles=4)
    b = build(data, GraphConfig(**NATIVE), 30.0)
    s = split_by_cycle(b.graph, b.values, data.cycles)
    assert set(s.factor_cycle.tolist()) == {0, 1, 2, 3}
    for i in range(b.graph.size()):
        keys = b.graph.at(i).keys()
        assert max(s.key_cycle[k] for k in keys) == s.factor_cycle[i]
    # the joint factor (last section of cycle 1 to the first of cycle 2) arrives with cycle 2
    for i in range(b.graph.size()):
        if set(b.graph.at(i).keys()) == {X(7), X(8)}:
            assert s.factor_cycle[i] == 1


def test_calibration_variables_are_refused():
    data, _ = survey(cycles=2)
    b = build(data, GraphConfig(), 30.0)  # the calibration families on
    with pytest.raises(TunnelgraphError, match="calibration variables"):
        split_by_cycle(b.graph, b.values, data.cycles)


@pytest.fixture(scope="module")
def small():
    """(input, truth, tight batch solution, incremental with the final pass, iSAM2 alone, the
    partial solutions of the iSAM2-alone run)."""
    data, truth = survey(cycles=7, sections=8)
    batch = solve_graph(data, GraphConfig(**NATIVE, **TIGHT))
    final = solve_incremental(data, GraphConfig(**NATIVE, **TIGHT))
    parts = []
    alone = solve_incremental(
        data,
        GraphConfig(**NATIVE, **TIGHT, **incremental(final_pass=False)),
        on_cycle=lambda k, s, t: parts.append((k, s, t)),
    )
    return data, truth, batch, final, alone, parts


def test_with_the_final_pass_the_incremental_result_is_the_batch_result(small):
    _, _, batch, final, _, _ = small
    assert np.array_equal(final.solution.frames, batch.frames)
    pos, rot = distance(final.solution.poses, batch.poses)
    assert pos < 1e-3 and rot < 0.01  # issue 15: within 1 mm (and 0.01 deg)
    assert final.final_pass and final.solution.info["incremental"]["final_pass"]
    assert np.isclose(final.solution.info["error_final"], batch.info["error_final"], rtol=1e-6)
    assert final.solution.covariances is not None  # marginals as in the batch path


def test_isam2_alone_ends_near_the_batch_optimum(small):
    """iSAM2 alone (default thresholds 1e-3 rad / 3e-4 m, 4 updates per cycle) is an
    approximate optimiser: its poses are bounded by a third of the registration noise from the
    optimum, its cost by 1 % above it, and it is no farther from the truth than the chained
    (unsolved) start is."""
    data, truth, batch, _, alone, _ = small
    sol = alone.solution
    assert not alone.final_pass and sol.info["optimizer"] == "isam2"
    pos, rot = distance(sol.poses, batch.poses)
    assert pos < SIG_T / 3 and rot < np.degrees(SIG_ROT) / 3
    assert batch.info["error_final"] <= alone.isam_error * (1 + 1e-9)
    assert alone.isam_error < 1.01 * batch.info["error_final"]
    err_alone, _ = distance(truth[sol.frames], sol.poses)
    err_batch, _ = distance(truth[batch.frames], batch.poses)
    assert err_alone < 1.2 * err_batch
    assert sol.info["error_final"] < sol.info["error_initial"]


def test_each_cycle_gives_exactly_the_sections_so_far(small):
    data, _, batch, _, alone, parts = small
    assert [k for k, _, _ in parts] == list(range(len(data.cycles)))
    for k, sol, seconds in parts:
        c = data.cycles[k]
        want = batch.frames[batch.frames <= c.last_frame]
        assert np.array_equal(sol.frames, want)
        assert sol.poses.shape == (want.size, 4, 4) and sol.cycle_poses.shape[0] == k + 1
        assert len(sol.joints) == k
        rec = sol.info["incremental_cycle"]
        assert rec["cycle"] == c.index and rec["sections"] == want.size
        assert 1 <= rec["updates"] <= GraphConfig().incremental.updates
        assert seconds > 0 and rec["error"] > 0
    # the last partial solution is iSAM2's final estimate
    assert np.allclose(parts[-1][1].poses, alone.solution.poses, atol=1e-12)
    # the gauge: the first cycle frame is Q_1 itself in every partial solution
    assert all(np.allclose(s.cycle_poses[0], np.eye(4), atol=1e-9) for _, s, _ in parts)
    assert [r.cycle for r in alone.cycles] == [c.index for c in data.cycles]


def test_with_the_calibration_stage_first_the_final_result_is_the_batch_result():
    data, _ = survey(cycles=5, sections=8)
    cfg = GraphConfig(noise={"self_check": False}, **TIGHT)  # calibration families on
    batch = solve_graph(data, cfg)
    inc = solve_incremental(data, cfg)
    pos, rot = distance(inc.solution.poses, batch.poses)
    assert pos < 1e-3 and rot < 0.01
    cal, ref = inc.solution.calibration, batch.calibration
    assert cal is not None and ref is not None
    assert np.allclose(cal.section_bias, ref.section_bias, atol=1e-12)
    assert cal.section_scale == ref.section_scale
    assert inc.seconds_calibration > 0 and "calibration_seconds" in inc.solution.info


@pytest.mark.parametrize(
    ("graph", "match"),
    [
        ({"robust": {"loss": "gnc"}, "joint_linearity": {"enabled": False}}, "gnc"),
        ({"noise": {"estimate": True}}, "noise.estimate"),
        ({"keyframe_every": 10}, "keyframe_every"),
    ],
)
def test_batch_only_settings_are_refused(graph, match):
    data, _ = survey(cycles=2)
    with pytest.raises(TunnelgraphError, match=match):
        solve_incremental(data, GraphConfig(**{**NATIVE, **graph}))


def test_incremental_with_another_method_exits_2(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("{}\n")
    for method in ("none", "sequential"):
        args = ["solve", str(cfg), "--survey", str(tmp_path), "--method", method]
        assert main([*args, "--incremental", "--out", str(tmp_path / "r"), "-q"]) == 2
    assert not (tmp_path / "r").exists()


@pytest.mark.slow
def test_the_cli_live_mode_gives_the_batch_result_on_the_sample(sample_measured, tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("{}\n")
    base = ["solve", str(cfg), "--survey", str(sample_measured), "--method", "graph", "-q"]
    assert main([*base, "--out", str(tmp_path / "batch")]) == 0
    assert main([*base, "--incremental", "--out", str(tmp_path / "live")]) == 0
    batch, live = tmp_path / "batch", tmp_path / "live"
    # the same files as the batch path, plus the per-cycle record
    assert {p.name for p in batch.iterdir()} | {"incremental.npz", "incremental.yaml"} == {
        p.name for p in live.iterdir()
    }
    a, b = np.load(batch / "poses.npz"), np.load(live / "poses.npz")
    assert np.array_equal(a["frames"], b["frames"])
    pos, _ = distance(a["poses"], b["poses"])
    assert pos < 1e-3  # issue 15: the batch result within 1 mm
    # rotations: both stop at LM's relative tolerance (1e-4) from different starts, in
    # directions each section's own marginal leaves loose (sigma 0.08-0.23 deg here): within a
    # quarter of that sigma, per component, and at least as converged as the batch
    d = geo.invert_pose(a["poses"]) @ b["poses"]
    rot = np.stack([geo.log_so3(x[:3, :3]) for x in d])
    sigma = np.sqrt(a["covariances"].diagonal(axis1=1, axis2=2))
    assert np.all(np.abs(rot) <= 0.25 * sigma[:, :3])
    sa = yaml.safe_load((batch / "solution.yaml").read_text())
    sb = yaml.safe_load((live / "solution.yaml").read_text())
    assert sb["error_final"] <= sa["error_final"] * (1 + GraphConfig().relative_tolerance)
    assert sb["incremental"]["final_pass"] and sb["incremental"]["cycles"] == len(sb["joints"]) + 1
    ma = json.loads((batch / "metrics.json").read_text())
    mb = json.loads((live / "metrics.json").read_text())
    for key in ("pose_error_mm", "checkpoint_error_mm"):
        for k, v in _numbers(ma[key]).items():
            assert abs(_numbers(mb[key])[k] - v) < 1.0, (key, k)  # mm
    # the survey so far after every cycle, growing to the final sections
    z = np.load(live / "incremental.npz")
    rows = yaml.safe_load((live / "incremental.yaml").read_text())["cycles"]
    cyc = np.unique(z["cycle"])
    assert len(rows) == cyc.size >= 2 and [r["cycle"] for r in rows] == cyc.tolist()
    sizes = [int((z["cycle"] == c).sum()) for c in cyc]
    assert sizes == sorted(sizes) and sizes[-1] == a["frames"].size
    assert [r["sections"] for r in rows] == sizes
    assert np.array_equal(z["frames"][z["cycle"] == cyc[-1]], a["frames"])
    # a batch solve over the live result removes the stale per-cycle files
    assert main([*base, "--out", str(live), "--force"]) == 0
    assert not (live / "incremental.npz").exists() and not (live / "incremental.yaml").exists()


def _numbers(d, prefix=""):
    """Every number of a nested dict, by its dotted key."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_numbers(v, f"{prefix}{k}."))
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            out[f"{prefix}{k}"] = float(v)
    return out
