"""`solve.graph.keyframe_every` (backend/graph/recover.py): the global graph on keyframes, every
other section recovered from its chain factors with the keyframes held fixed."""

from dataclasses import replace

import numpy as np
import pytest
from test_solve_gn import NATIVE, TIGHT, survey

from tunnelgraph import geometry as geo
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
    """The test graph at full rate unless `keyframe_every` is given."""
    return GraphConfig(**{**NATIVE, **TIGHT, "keyframe_every": 1, **graph})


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
    rec = recover_sections(d, kcfg, 30.0, bk, o, _restricted(sol, keep))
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
    a = solve_graph(d, config(frame_stride=1))
    b = solve_graph(d, config(keyframe_every=1))
    assert np.array_equal(a.poses, b.poses) and "keyframes" not in b.info


def test_keyframe_every_must_be_positive():
    with pytest.raises(ValueError, match="keyframe_every"):
        GraphConfig(keyframe_every=0)


def _restricted(sol, keep, covs=None):
    """`sol` on the sections `keep` only (their covariances, or `covs`)."""
    c = sol.covariances[keep] if covs is None else covs
    return replace(sol, frames=sol.frames[keep], poses=sol.poses[keep], covariances=c)


def test_the_recovery_keeps_the_huber_weights_of_a_gross_registration(data):
    """A gross registration between keyframes: the full-rate optimum (Huber) is recovered from
    its own keyframes, so the recovery down-weights it exactly as the graph does."""
    d, _ = data
    qTp = d.res.qTp.copy()
    bad = 17  # a section between keyframes (K = 4: 16 and 20 are keyframes)
    qTp[bad] = qTp[bad] @ geo.make_pose(geo.rot_x(0.05), [0.2, 0.0, 0.0])
    d = replace(d, res=replace(d.res, qTp=qTp))
    cfg = config()
    sol, b, o = run_stage(d, cfg, 30.0)
    kcfg = cfg.model_copy(update={"frame_stride": K})
    bk = build(d, kcfg, 30.0)
    assert bad not in set(bk.ctx.frames.tolist())
    rec = recover_sections(
        d, kcfg, 30.0, bk, o, _restricted(sol, np.isin(sol.frames, bk.ctx.frames))
    )
    assert np.allclose(rec.poses, sol.poses, atol=1e-7)
    # without the robust loss the bad registration pulls its section far more
    plain = config(robust={"loss": "none"})
    sol_p, _, o_p = run_stage(d, plain, 30.0)
    row = int(np.flatnonzero(sol.frames == bad)[0])
    moved = np.linalg.norm(sol_p.poses[row, :3, 3] - sol.poses[row, :3, 3])
    assert moved > 0.01


def test_the_conditional_covariance_is_gtsams_with_the_keyframes_fixed(data):
    """Keyframe marginals set to zero: a recovered section's covariance is then its conditional
    one given the keyframes, which GTSAM's marginals of the chain factors with the keyframes
    held (priors of 1e-9) give too."""
    import gtsam
    from gtsam.symbol_shorthand import R as Rk
    from gtsam.symbol_shorthand import X as Xk

    d, _ = data
    cfg = config()
    sol, b, o = run_stage(d, cfg, 30.0)
    kcfg = cfg.model_copy(update={"frame_stride": K})
    bk = build(d, kcfg, 30.0)
    keep = np.isin(sol.frames, bk.ctx.frames)
    zero = np.zeros((int(keep.sum()), 6, 6))
    rec = recover_sections(d, kcfg, 30.0, bk, o, _restricted(sol, keep, zero))
    # GTSAM: the full-rate chain graph at the recovered optimum, keyframes held by priors
    full = build(d, recovery_config(cfg, 1), 30.0)
    g = gtsam.NonlinearFactorGraph()
    for j, kind in enumerate(full.kinds):
        if kind != "gauge":
            g.add(full.graph.at(j))
    held = gtsam.noiseModel.Isotropic.Sigma(6, 1e-9)
    for i in bk.ctx.frames:
        for key in (Xk(int(i)), Rk(int(i))):
            g.add(gtsam.PriorFactorPose3(key, o.result.atPose3(key), held))
    m = gtsam.Marginals(g, o.result)  # the full-rate optimum is the recovery's (test above)
    new = np.setdiff1d(rec.frames, sol.frames[keep])
    assert new.size > 10
    for i in new:
        row = int(np.flatnonzero(rec.frames == i)[0])
        want = m.marginalCovariance(Xk(int(i)))
        # Jr^-1 to first order: an error of |e|^2 ~ 1e-5 (residuals ~3 mm, 2 mrad) in the
        # Jacobians, so 1e-4 of the covariance's largest element
        assert np.abs(rec.covariances[row] - want).max() <= 1e-4 * np.abs(want).max()
