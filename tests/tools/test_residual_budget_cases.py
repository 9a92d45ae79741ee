"""tools/bench_generalization.py --budget: each residual-error budget case keeps exactly its
group of `calibration_error.residual` at the configured sigmas, and the simulator then draws
only that group."""

from __future__ import annotations

from conftest import tool_fixture

tool = tool_fixture("bench_generalization")


def test_budget_cases_keep_one_group_each(tool):
    from tunnelgraph.config import ResidualErrorConfig, load_config, parse_config
    from tunnelgraph.sim.simulate import draw_residual_errors

    base = load_config(tool.PAPER_CONFIG)
    cases = tool.budget_cases(base)
    fields = set(ResidualErrorConfig.model_fields) - {"enabled"}
    # the groups cover every residual field exactly once
    grouped = [f for g in tool.RESIDUAL_GROUPS.values() for f in g]
    assert sorted(grouped) == sorted(fields)
    assert set(cases) == {"straight", "residual_none"} | {
        f"residual_only_{g}" for g in tool.RESIDUAL_GROUPS
    }
    defaults = base.simulation.calibration_error.residual
    for name, case in cases.items():
        cfg = parse_config(tool.case_data(base, case, 7, 8.0, 15.0))
        r = cfg.simulation.calibration_error.residual
        if name == "residual_none":
            assert not r.enabled
            assert draw_residual_errors(cfg.simulation).fisheye_k1 == 0.0
            continue
        assert r.enabled
        keep = fields if name == "straight" else set(tool.RESIDUAL_GROUPS[name[14:]])
        for f in fields:
            assert getattr(r, f) == (getattr(defaults, f) if f in keep else 0.0), (name, f)
    only_cone = parse_config(
        tool.case_data(base, cases["residual_only_laser_cone"], 7, 8.0, 15.0)
    ).simulation
    d = draw_residual_errors(only_cone)
    assert d.laser_cone_deg != 0.0
    assert d.fisheye_k1 == d.registration_focal_rel == 0.0 and d.jitter_sigma_s == 0.0
    assert d.mount_p == (0.0,) * 6 and d.mount_q == (0.0,) * 6
