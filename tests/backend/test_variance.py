"""Variance component estimation per factor kind (`backend/graph/variance.py`) on constructed
graphs whose true noise is known."""

from __future__ import annotations

import numpy as np
import pytest

from tunnelgraph.backend.graph.variance import (
    NormalSolver,
    global_test,
    hat_diagonal_traces,
    kind_statistics,
    lag1_correlation,
    update_scales,
    whitened_system,
)

gtsam = pytest.importorskip("gtsam")

TRUE = {"prior": 0.05, "step": 0.01}  # m, the noise the data are drawn with
CONFIGURED = {"prior": 0.15, "step": 0.005}  # m, what the solver is told at first


def chain_data(n: int, seed: int = 3):
    """A 3D random walk of n points; a noisy absolute fix of each and noisy steps."""
    rng = np.random.default_rng(seed)
    x = np.cumsum(rng.normal(0, 0.1, (n, 3)), axis=0)
    fix = x + rng.normal(0, TRUE["prior"], x.shape)
    step = np.diff(x, axis=0) + rng.normal(0, TRUE["step"], (n - 1, 3))
    return x, fix, step


def chain_graph(fix, step, scales):
    from gtsam.symbol_shorthand import L

    g, kinds = gtsam.NonlinearFactorGraph(), []
    sp = CONFIGURED["prior"] * scales.get("prior", 1.0)
    ss = CONFIGURED["step"] * scales.get("step", 1.0)
    for i, f in enumerate(fix):
        g.add(gtsam.PriorFactorPoint3(L(i), f, gtsam.noiseModel.Isotropic.Sigma(3, sp)))
        kinds.append("prior")
    for i, d in enumerate(step):
        g.add(gtsam.BetweenFactorPoint3(L(i), L(i + 1), d, gtsam.noiseModel.Isotropic.Sigma(3, ss)))
        kinds.append("step")
    v = gtsam.Values()
    for i, f in enumerate(fix):
        v.insert(L(i), f)
    return g, kinds, gtsam.LevenbergMarquardtOptimizer(g, v).optimize()


def test_hutchinson_traces_match_the_exact_hat_matrix():
    _, fix, step = chain_data(60)
    g, kinds, sol = chain_graph(fix, step, {})
    A, _, row_factor = whitened_system(g, sol)
    Ad = A.toarray()
    H = Ad @ np.linalg.solve(Ad.T @ Ad, Ad.T)
    groups = np.array([0 if kinds[f] == "prior" else 1 for f in row_factor])
    exact = [np.trace(H[groups == k][:, groups == k]) for k in (0, 1)]
    est = hat_diagonal_traces(A, groups, 2, probes=2000, solve=NormalSolver(g, sol).solve, seed=1)
    assert np.allclose(est, exact, rtol=0.05), (est, exact)
    assert abs(sum(exact) - A.shape[1]) < 1e-6  # tr(H) = number of unknowns


def test_known_variances_are_recovered_from_wrong_starting_sigmas():
    _, fix, step = chain_data(600)
    scales: dict[str, float] = {}
    for _ in range(8):
        g, kinds, sol = chain_graph(fix, step, scales)
        stats = kind_statistics(g, sol, kinds, probes=64)
        scales, change = update_scales(scales, stats, min_redundancy=10)
        if change < 0.005:
            break
    for k in ("prior", "step"):
        got = CONFIGURED[k] * scales[k]
        assert abs(got / TRUE[k] - 1) < 0.10, (k, got, TRUE[k])
    g, kinds, sol = chain_graph(fix, step, scales)
    tests = global_test(kind_statistics(g, sol, kinds, 64))
    assert all(t["passed"] for t in tests.values()), tests


def test_the_model_test_flags_sigmas_that_are_too_small():
    _, fix, step = chain_data(300)
    g, kinds, sol = chain_graph(fix, step, {"prior": 0.1})  # told 15 mm for 50 mm noise
    tests = global_test(kind_statistics(g, sol, kinds, probes=64))
    assert not tests["prior"]["passed"] and tests["prior"]["variance_factor"] > 5
    assert not tests["step"]["passed"]  # told 5 mm for 10 mm noise: also too small
    g, kinds, sol_ok = chain_graph(fix, step, {"prior": 1 / 3, "step": 2.0})  # the truth
    assert all(t["passed"] for t in global_test(kind_statistics(g, sol_ok, kinds, 64)).values())


def test_lag1_correlation_of_drift_and_of_white_noise():
    rng = np.random.default_rng(0)
    white = rng.normal(size=(4000, 2))
    ar = np.zeros((4000, 2))
    for t in range(1, 4000):
        ar[t] = 0.9 * ar[t - 1] + rng.normal(size=2)
    assert lag1_correlation(white.ravel(), 2) < 0.05
    assert abs(lag1_correlation(ar.ravel(), 2) - 0.9) < 0.03


def test_probe_signs_drawn_in_row_blocks_are_one_draws_signs(monkeypatch):
    import tunnelgraph.backend.graph.variance as V

    monkeypatch.setattr(V, "PROBE_ROWS", 97)  # blocks that do not divide the rows
    Z = V.rademacher_signs(1000, 48, seed=5)
    one = np.random.default_rng(5).choice(np.array([-1.0, 1.0]), size=(1000, 48))
    assert Z.dtype == np.int8
    assert np.array_equal(Z, one)


def test_blocked_traces_equal_the_one_shot_hutchinson_estimate(monkeypatch):
    """The probes solved a few at a time give the estimate of all of them solved at once
    (the same probes), so the memory saving changes no result beyond rounding."""
    import scipy.sparse.linalg as spla

    import tunnelgraph.backend.graph.variance as V

    _, fix, step = chain_data(300)
    g, kinds, sol = chain_graph(fix, step, {})
    A, _, row_factor = whitened_system(g, sol)
    groups = np.array([0 if kinds[f] == "prior" else 1 for f in row_factor])
    Z = np.random.default_rng(2).choice(np.array([-1.0, 1.0]), size=(A.shape[0], 20))
    X = spla.splu((A.T @ A).tocsc()).solve(np.asarray(A.T @ Z))  # one solve of all probes
    one_shot = np.bincount(groups, weights=np.mean(Z * (A @ X), axis=1), minlength=2)
    monkeypatch.setattr(V, "PROBE_ROWS", 50)
    monkeypatch.setattr(V, "PROBE_COLUMNS", 3)  # 20 probes: blocks of 3, 3, ..., 2
    lu = spla.splu((A.T @ A).tocsc())
    blocked = hat_diagonal_traces(A, groups, 2, probes=20, solve=lu.solve, seed=2)
    assert np.allclose(blocked, one_shot, rtol=1e-12, atol=1e-9), (blocked, one_shot)
    gtsams = hat_diagonal_traces(A, groups, 2, probes=20, seed=2, solve=NormalSolver(g, sol).solve)
    assert np.allclose(gtsams, one_shot, rtol=1e-9, atol=1e-9), (gtsams, one_shot)


def test_the_normal_solver_from_gtsams_elimination_inverts_a_t_a(monkeypatch):
    """(A^T A)^-1 B from GTSAM's Cholesky factor packed in runs of conditionals: the dense
    inverse's, for a block of right-hand sides, again on a second call (SciPy may write the
    factor's diagonal in place), and for one vector."""
    import tunnelgraph.backend.graph.variance as V

    _, fix, step = chain_data(80)
    g, _, sol = chain_graph(fix, step, {})
    A, _, _ = whitened_system(g, sol)
    N = (A.T @ A).toarray()
    B = np.random.default_rng(4).normal(size=(A.shape[1], 5))
    exact = np.linalg.solve(N, B)
    monkeypatch.setattr(V, "LINEARISED_FACTORS", 9)  # several runs of conditionals
    normal = NormalSolver(g, sol)
    assert normal.U.shape == N.shape
    for _ in range(2):
        assert np.allclose(normal.solve(B), exact, rtol=1e-9, atol=1e-12)
    assert np.allclose(normal.solve(B[:, 0]), exact[:, 0], rtol=1e-9, atol=1e-12)


def test_the_whitened_system_linearised_in_runs_is_gtsams_whole_jacobian(monkeypatch):
    """Runs of a few factors, each renumbered from its own keys' columns, give GTSAM's
    Jacobian of the whole graph (columns the variables in key order) entry for entry."""
    import tunnelgraph.backend.graph.variance as V

    _, fix, step = chain_data(40)
    g, _, sol = chain_graph(fix, step, {})
    S = g.linearize(sol).sparseJacobian_()
    i, j = S[0].astype(int) - 1, S[1].astype(int) - 1
    n = 3 * 40
    whole = np.zeros((int(i.max()) + 1, n + 1))
    np.add.at(whole, (i, j), S[2])
    monkeypatch.setattr(V, "LINEARISED_FACTORS", 7)  # runs that share keys with the next
    A, b, row_factor = whitened_system(g, sol)
    assert A.shape == (whole.shape[0], n)
    assert np.array_equal(A.toarray(), whole[:, :n])
    assert np.array_equal(b, whole[:, n])
    assert np.array_equal(np.bincount(row_factor), [3] * g.size())
