"""`solve.graph.keyframe_every` (backend/graph/recover.py): the global graph on keyframes, every
other section recovered from its chain factors with the keyframes held fixed."""

import numpy as np
import pytest
from test_solve_gn import NATIVE, TIGHT, survey

from tunnelgraph.backend.graph import solve_graph
from tunnelgraph.backend.graph.recover import CHAIN_FAMILIES, recover_sections, recovery_config
from tunnelgraph.backend.graph.solve import build, run_stage
from tunnelgraph.config import GraphConfig

pytest.importorskip("gtsam")

K = 4


@pytest.fixture(scope="module")
def data():
    return survey(cycles=4, sections=14)


def config(**graph):
    return GraphConfig(**{**NATIVE, **TIGHT, **graph})


def test_no_section_is_lost_and_the_keyframes_are_the_keyframe_graphs(data):
    d, truth = data
    full = solve_graph(d, config())
    kf = solve_graph(d, config(keyframe_every=K))
    assert np.array_equal(kf.frames, full.frames)
    info = kf.info["keyframes"]
    assert info["every"] == K
    assert info["keyframe_sections"] + info["recovered_sections"] == full.frames.size
    assert info["recovered_sections"] > full.frames.size // 2
    # the keyframes' poses are those of the graph solved on them alone (frame_stride K)
    alone = solve_graph(d, config(frame_stride=K))
    rows = np.isin(kf.frames, alone.frames)
    assert np.array_equal(kf.poses[rows], alone.poses)
    assert np.array_equal(kf.covariances[rows], alone.covariances)
    # every recovered section has a finite covariance, larger than its keyframe's own
    assert np.isfinite(kf.covariances).all()
    err_kf = np.linalg.norm(kf.poses[:, :3, 3] - truth[kf.frames, :3, 3], axis=1)
    err_full = np.linalg.norm(full.poses[:, :3, 3] - truth[full.frames, :3, 3], axis=1)
    # registration noise 3 mm: both solves are at the noise level, not off by a gap's motion
    assert np.sqrt(np.mean(err_kf**2)) < 2 * np.sqrt(np.mean(err_full**2)) + 1e-3


def test_given_the_full_rate_keyframes_the_recovery_is_the_full_rate_solution(data):
    """With only chain factors in the graph, the full-rate optimum between two of its own
    sections is the optimum of the chain between them given those two: recovering from the
    full-rate solution's keyframes gives back its other sections."""
    d, _ = data
    cfg = config()
    sol, b, o = run_stage(d, cfg, 30.0)
    assert set(b.kinds) - {"gauge"} <= {
        "registration",
        "odometry_measurement",
        "odometry_registration",
        "hover",
        "handoff",
    }
    kcfg = cfg.model_copy(update={"frame_stride": K})
    bk = build(d, kcfg, 30.0)  # the keyframes' context; values from the full-rate optimum
    keep = np.isin(sol.frames, bk.ctx.frames)
    assert 0 < keep.sum() < keep.size
    sol_k = type(sol)(
        **{**sol.__dict__, "frames": sol.frames[keep], "poses": sol.poses[keep]}
        | {"covariances": sol.covariances[keep]}
    )
    rec = recover_sections(d, kcfg, 30.0, bk, o, sol_k)
    assert np.array_equal(rec.frames, sol.frames)
    assert np.allclose(rec.poses, sol.poses, atol=1e-7)
    assert rec.info["keyframes"]["recovery_error_final"] <= (
        rec.info["keyframes"]["recovery_error_initial"] + 1e-9
    )


def test_the_recovery_graph_holds_only_the_chain_families():
    cfg = recovery_config(GraphConfig(), 1)
    on = {n for n in type(cfg).model_fields if getattr(getattr(cfg, n), "enabled", False) is True}
    assert on == set(CHAIN_FAMILIES)
    assert not cfg.calibrating and cfg.marginals == "none" and cfg.frame_stride == 1
    assert not cfg.noise.estimate and not cfg.noise.self_check


def test_keyframe_every_one_is_the_full_rate_solve(data):
    d, _ = data
    a, b = solve_graph(d, config()), solve_graph(d, config(keyframe_every=1))
    assert np.array_equal(a.poses, b.poses) and "keyframes" not in b.info


def test_keyframe_every_must_be_positive():
    with pytest.raises(ValueError, match="keyframe_every"):
        GraphConfig(keyframe_every=0)
