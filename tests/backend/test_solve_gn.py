"""Gauss-Newton with its LM fallback, chunked initial values, the solve thread's stack and the
new solve.graph keys, on a small noisy multi-cycle survey drawn from known poses (`survey`,
also used by test_marginals_modes)."""

import subprocess
import sys
import textwrap

import numpy as np
import pytest
from pydantic import ValidationError
from test_sequential import result, ring, wRp

from tunnelgraph import geometry as geo
from tunnelgraph.backend.graph import GraphInput, solve_graph
from tunnelgraph.backend.graph.chunked import chunk_cycles_of
from tunnelgraph.backend.graph.solve import build, chunked_init, gauss_newton, levenberg_marquardt
from tunnelgraph.config import ConfigError, GraphConfig, parse_config
from tunnelgraph.records import CycleInfo, Odometry

gtsam = pytest.importorskip("gtsam")

# the native single-stage graph: no calibration variables, no marker corners
NATIVE = {
    "section_bias": {"enabled": False},
    "section_scale": {"enabled": False},
    "odometry_scale": {"enabled": False},
    "fisheye": {"enabled": False},
    "registration_focal": {"enabled": False},
    "noise": {"self_check": False},
}
SIG_ROT, SIG_T = 2e-3, 3e-3  # registration noise (rad, m)
OD_ROT, OD_T = 1e-3, 2e-3  # odometry noise per step (rad, m)


def _noisy(T: np.ndarray, rng: np.random.Generator, sr: float, st: float) -> np.ndarray:
    return T @ geo.make_pose(geo.exp_so3(rng.normal(0, sr, 3)), rng.normal(0, st, 3))


def _odometry(T: np.ndarray, rng: np.random.Generator) -> Odometry:
    rel = np.stack(
        [_noisy(geo.invert_pose(T[i]) @ T[i + 1], rng, OD_ROT, OD_T) for i in range(len(T) - 1)]
    )
    cov = np.tile(np.diag(np.r_[np.full(3, OD_ROT**2), np.full(3, OD_T**2)]), (len(rel), 1, 1))
    return Odometry(rel, cov, np.ones(len(rel), bool))


def survey(cycles: int = 7, sections: int = 8, seed: int = 3) -> tuple[GraphInput, np.ndarray]:
    """(graph input, true Q_1 <- P per frame) of `cycles` cycles of `sections` sections
    0.1 m apart along a gently weaving line; the last section of a cycle and the first of the
    next are one pose (the joint); each cycle's registration camera hovers still 1 m behind
    its first section."""
    rng = np.random.default_rng(seed)
    S, d = sections, 0.1
    wTp, wTq, cyc = [], [], []
    for c in range(cycles):
        base = c * (S - 1) * d
        q = geo.make_pose(geo.rot_z(0.02 * np.sin(c)), [base - 1.0, 0.05 * np.cos(c), 0.0])
        for k in range(S):
            x = base + k * d
            turn = geo.rot_z(0.01 * np.sin(0.7 * x)) @ geo.rot_x(0.005 * np.cos(0.3 * x))
            wTp.append(geo.make_pose(turn @ wRp, [x, 0.03 * np.sin(0.5 * x), 0.01 * x]))
            wTq.append(q)
            cyc.append(c)
    wTp_a, wTq_a = np.stack(wTp), np.stack(wTq)
    for c in range(1, cycles):  # the joint: one measurement-camera pose
        wTp_a[c * S] = wTp_a[c * S - 1]
    qTp = np.stack(
        [
            _noisy(geo.invert_pose(wTq_a[i]) @ wTp_a[i], rng, SIG_ROT, SIG_T)
            for i in range(len(wTp_a))
        ]
    )
    res = result(qTp, ring())
    cov = np.tile(np.diag(np.r_[np.full(3, SIG_ROT**2), np.full(3, SIG_T**2)]), (len(qTp), 1, 1))
    res = type(res)(**{**res.__dict__, "qTp_cov": cov})
    infos = tuple(CycleInfo(c + 1, c * S, c * S + S - 1) for c in range(cycles))
    od = {"measurement": _odometry(wTp_a, rng), "registration": _odometry(wTq_a, rng)}
    q1Tp = geo.invert_pose(wTq_a[0]) @ wTp_a
    return GraphInput(res, infos, np.zeros(len(qTp), bool), od), q1Tp


def solve(data: GraphInput, **graph):
    return solve_graph(data, GraphConfig(**{**NATIVE, **graph}))


TIGHT = {"relative_tolerance": 1e-12, "max_iterations": 50}


def test_gauss_newton_reaches_lm_solution():
    data, _ = survey()
    lm = solve(data, optimizer="lm", **TIGHT)
    gn = solve(data, optimizer="gauss_newton", **TIGHT)
    assert gn.info["optimizer"] == "gauss_newton" and lm.info["optimizer"] == "lm"
    assert np.allclose(gn.poses, lm.poses, atol=1e-8)
    assert np.isclose(gn.info["error_final"], lm.info["error_final"], rtol=1e-9)
    # the default tolerance: the same final cost to 1e-4 relative (issue 15's target)
    lm4 = solve(data, optimizer="lm")
    gn4 = solve(data, optimizer="gauss_newton")
    assert abs(gn4.info["error_final"] / lm4.info["error_final"] - 1.0) < 1e-4


def test_gauss_newton_keeps_the_huber_reweighting():
    """A gross registration: Huber down-weights it in both optimisers alike."""
    data, wTp = survey()
    qTp = data.res.qTp.copy()
    qTp[20] = qTp[20] @ geo.make_pose(geo.rot_x(0.1), [0.3, 0.0, 0.0])
    bad = GraphInput(type(data.res)(**{**data.res.__dict__, "qTp": qTp}), *_rest(data))
    out = {}
    for opt in ("lm", "gauss_newton"):
        for loss in ("huber", "none"):
            s = solve(bad, optimizer=opt, robust={"loss": loss}, **TIGHT)
            d = geo.invert_pose(wTp[s.frames]) @ s.poses
            out[opt, loss] = (np.linalg.norm(d[:, :3, 3], axis=1).max(), s)
    assert out["gauss_newton", "huber"][0] < 0.5 * out["gauss_newton", "none"][0]
    assert np.allclose(
        out["gauss_newton", "huber"][1].poses, out["lm", "huber"][1].poses, atol=1e-7
    )


def _rest(data: GraphInput):
    return data.cycles, data.handoff, data.odometry


def _atan_graph(x0: float):
    """One residual atan(x) (minimum at 0): Newton steps from |x0| > 1.39 overshoot and the
    error rises (atan(2) = 1.107, the first step lands at -3.54, atan = -1.295)."""

    def err(this, values, H):
        x = values.atVector(this.keys()[0])[0]
        if H is not None:
            H[0] = np.array([[1.0 / (1.0 + x * x)]])
        return np.array([np.arctan(x)])

    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(1), [0], err))
    v = gtsam.Values()
    v.insert(0, np.array([x0]))
    return g, v


def test_a_step_that_raises_the_error_falls_back_to_lm():
    cfg = GraphConfig(optimizer="gauss_newton", relative_tolerance=1e-10)
    g, v = _atan_graph(2.0)
    plain = gtsam.GaussNewtonOptimizer(g, v, gtsam.GaussNewtonParams())
    plain.iterate()
    assert plain.error() > g.error(v)  # the case is what it claims: GN's first step rises
    out, its, path = gauss_newton(g, v, cfg)
    assert path == "gauss_newton+lm" and its >= 2
    assert abs(out.atVector(0)[0]) < 1e-4
    # from inside the region of convergence no fallback is taken
    g, v = _atan_graph(0.5)
    out, _, path = gauss_newton(g, v, cfg)
    assert path == "gauss_newton" and abs(out.atVector(0)[0]) < 1e-6


def test_an_indeterminant_system_falls_back_to_lm():
    """Two points with only their distance known: GN's linear system is singular (GTSAM
    raises); LM's damping solves it."""
    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.RangeFactor3(1, 2, 1.0, gtsam.noiseModel.Isotropic.Sigma(1, 0.1)))
    v = gtsam.Values()
    v.insert(1, np.zeros(3))
    v.insert(2, np.array([2.0, 0.0, 0.0]))
    with pytest.raises(RuntimeError):
        gtsam.GaussNewtonOptimizer(g, v, gtsam.GaussNewtonParams()).iterate()
    out, _, path = gauss_newton(g, v, GraphConfig(optimizer="gauss_newton"))
    assert path == "gauss_newton+lm"
    assert np.isclose(np.linalg.norm(out.atPoint3(2) - out.atPoint3(1)), 1.0, atol=1e-3)
    ref, _ = levenberg_marquardt(g, v, GraphConfig())
    assert g.error(out) <= g.error(ref) + 1e-9


def test_chunks_share_one_cycle_and_cover_the_survey():
    assert chunk_cycles_of(7, 3) == [(0, 2), (2, 4), (4, 6)]
    assert chunk_cycles_of(8, 3) == [(0, 2), (2, 4), (4, 6), (6, 7)]
    assert chunk_cycles_of(3, 5) == [(0, 2)]
    for n, k in ((20, 5), (9, 2), (13, 4)):
        ch = chunk_cycles_of(n, k)
        assert ch[0][0] == 0 and ch[-1][1] == n - 1
        assert all(b0 == a1 for (_, b0), (a1, _) in zip(ch[:-1], ch[1:], strict=True))
        assert all(1 <= b - a <= k - 1 for a, b in ch)


def test_chunked_initial_values_are_closer_and_give_the_same_solution():
    data, _ = survey(cycles=7)
    cfg = GraphConfig(**NATIVE, init="chunked", chunk_cycles=3, **TIGHT)
    chain = build(data, cfg, 30.0)
    chunked = chunked_init(chain, cfg)
    assert chunked.init["chunks"] == 3
    a = solve(data, init="chain", **TIGHT)
    # the chunked values start much nearer the optimum than the chained ones
    best = a.info["error_final"]
    excess_chain = chain.graph.error(chain.values) - best
    assert chunked.graph.error(chunked.values) - best < 0.2 * excess_chain
    for opt in ("lm", "gauss_newton"):
        b = solve(data, init="chunked", chunk_cycles=3, optimizer=opt, **TIGHT)
        assert b.info["init"]["chunks"] == 3 and "init" not in a.info
        # one optimum (LM's absolute tolerance stops the chained run 1e-9 relative short)
        assert np.allclose(b.poses, a.poses, atol=1e-5)
        assert np.allclose(b.cycle_poses, a.cycle_poses, atol=1e-5)
        assert np.isclose(b.info["error_final"], a.info["error_final"], rtol=1e-8)


def test_short_surveys_and_calibrating_graphs_keep_the_chained_values():
    data, _ = survey(cycles=3)
    cfg = GraphConfig(**NATIVE, init="chunked", chunk_cycles=3)
    b = build(data, cfg, 30.0)
    assert chunked_init(b, cfg) is b  # one chunk would be the whole survey
    cal = GraphConfig(init="chunked", chunk_cycles=2)  # the calibration families on
    bc = build(data, cal, 30.0)
    assert chunked_init(bc, cal) is bc


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("optimizer", "newton"),
        ("init", "chunks"),
        ("chunk_cycles", 1),
        ("chunk_tolerance", 0.0),
        ("marginals", "some"),
        ("marginals_every", 0),
    ],
)
def test_bad_solver_settings_name_their_key(key, value):
    with pytest.raises(ValidationError) as exc:
        GraphConfig(**{key: value})
    assert exc.value.errors()[0]["loc"][0] == key
    with pytest.raises(ConfigError, match=rf"solve\.graph\.{key}"):
        parse_config({"solve": {"graph": {key: value}}})


def test_the_former_marginals_switch_still_reads():
    assert GraphConfig(marginals=True).marginals == "all"
    assert GraphConfig(marginals=False).marginals == "none"
    assert GraphConfig().marginals == "all" and GraphConfig().optimizer == "lm"


CHAIN_SCRIPT = """
import numpy as np, gtsam
from gtsam.symbol_shorthand import X
from tunnelgraph.backend.graph.solve import (
    STACK_BYTES_PER_VARIABLE, STACK_MIN_BYTES, run_optimizer, with_stack)
from tunnelgraph.config import GraphConfig
N = 200_000
g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
n = gtsam.noiseModel.Isotropic.Sigma(6, 0.01)
step = gtsam.Pose3(gtsam.Rot3.Rz(0.001), np.array([0.003, 0.0, 0.0]))
g.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), n))
p = gtsam.Pose3()
for i in range(N):
    v.insert(X(i), p)
    if i:
        g.add(gtsam.BetweenFactorPose3(X(i - 1), X(i), step, n))
    p = p.compose(step)
def work():
    out, its, path = run_optimizer(g, v, GraphConfig(optimizer="gauss_newton"))
    m = gtsam.Marginals(g, out)
    var = m.marginalCovariance(X(N - 1))[3, 3]
    del m
    return g.error(out), var
size = max(STACK_MIN_BYTES, STACK_BYTES_PER_VARIABLE * N)
err, var = with_stack(work, -(-size // (1 << 20)) << 20)
assert err < 1e-6 and var > 0, (err, var)
print("ok")
"""


@pytest.mark.slow
def test_a_200k_pose_chain_solves_in_the_solve_thread_without_a_crash():
    """Optimise and marginals of a 200k-variable chain (~7 s): the default 8 MB stack
    overflowed here (segfault, measured); the solve thread's stack does not. In a child
    process, so a crash fails this test instead of ending the run."""
    run = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(CHAIN_SCRIPT)],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert run.returncode == 0, (run.returncode, run.stderr[-2000:])
    assert run.stdout.strip().endswith("ok")


def test_the_solve_thread_returns_and_raises_like_a_call():
    from tunnelgraph.backend.graph.solve import with_stack

    assert with_stack(lambda: 41 + 1, 64 << 20) == 42

    def boom():
        raise KeyError("inside")

    with pytest.raises(KeyError, match="inside"):
        with_stack(boom, 64 << 20)


def test_running_out_of_memory_in_the_model_test_or_marginals_keeps_the_solution(
    monkeypatch, caplog
):
    """A survey too large for the model test's factorisation (SciPy's SuperLU failed so on the
    1 km tiled survey, after the whole solve) or for GTSAM's marginals: a warning, the
    solution as without them, no crash. (Fault injection: the factorisations are replaced by
    ones that raise.)"""
    import tunnelgraph.backend.graph.solve as S
    import tunnelgraph.backend.graph.variance as V

    data, _ = survey(cycles=3)
    plain = solve(data, marginals="none")

    def no_memory(*args, **kwargs):
        raise MemoryError("Not enough memory to perform factorization.")

    monkeypatch.setattr(V, "hat_diagonal_traces", no_memory)
    monkeypatch.setattr(S, "marginals", no_memory)
    with caplog.at_level("WARNING"):
        sol = solve(data, noise={"self_check": True, "estimate": True})
    assert np.array_equal(sol.poses, plain.poses)
    assert sol.info["model_test"] == {}
    assert sol.covariances is None
    text = caplog.text
    assert "model test skipped" in text and "noise model not estimated" in text
    assert "marginals failed (Not enough memory" in text
