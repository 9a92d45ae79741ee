"""Gross outliers in the graph: graduated non-convexity (`solve.graph.robust.loss: gnc`) beside
the M-estimators, on constructed cases (and, slow, on the sample survey)."""

import numpy as np
import pytest
from test_graph import case, exact_odometry

from tunnelgraph import geometry as geo
from tunnelgraph.backend.graph import GraphInput, solve_graph
from tunnelgraph.backend.graph.factors import robust
from tunnelgraph.backend.graph.solve import gnc_known_inliers
from tunnelgraph.config import GraphConfig, RobustConfig, parse_config
from tunnelgraph.records import FrontendResult

pytest.importorskip("gtsam")

# the constructed case without the calibration stage: one graph, every factor native
NO_CALIBRATION = {
    "section_bias": {"enabled": False},
    "section_scale": {"enabled": False},
    "odometry_scale": {"enabled": False},
    "fisheye": {"enabled": False},
    "registration_focal": {"enabled": False},
    "marginals": False,
}
OUTLIERS = (3, 6, 13, 16)  # 4 of 20 registrations (neither the gauge nor a joint frame)


def with_registrations(res: FrontendResult, qTp: np.ndarray) -> FrontendResult:
    cov = np.tile(np.diag([0.003**2] * 3 + [0.01**2] * 3), (20, 1, 1))  # 0.2 deg, 1 cm
    return FrontendResult(**{**res.__dict__, "qTp": qTp, "qTp_cov": cov})


def solve_case(res: FrontendResult, loss: str, **graph):
    wTp, wTq, _, cycles = case()
    od = {"measurement": exact_odometry(wTp, 1e-3, 2e-3), "registration": exact_odometry(wTq)}
    cfg = GraphConfig(**{**NO_CALIBRATION, **graph, "robust": {"loss": loss}})
    sol = solve_graph(GraphInput(res, cycles, np.zeros(20, bool), od), cfg)
    d = geo.invert_pose(wTp[sol.frames]) @ sol.poses
    return sol, float(np.linalg.norm(d[:, :3, 3], axis=1).max())


def gross_case() -> FrontendResult:
    """20 % of the registrations grossly wrong: shifted 0.3-0.5 m and turned 5-8 deg (a fit to
    the wrong ring), the rest exact."""
    _, _, res, _ = case()
    qTp = res.qTp.copy()
    for k, i in enumerate(OUTLIERS):
        turn = geo.rot_x(np.radians(5 + k)) @ geo.rot_y(np.radians(-3))
        qTp[i] = qTp[i] @ geo.make_pose(turn, [0.3 + 0.05 * k, -0.2, 0.1 * k])
    return with_registrations(res, qTp)


def test_gnc_rejects_gross_registrations_that_least_squares_follows():
    bad = gross_case()
    _, e_none = solve_case(bad, "none")
    sol, e_gnc = solve_case(bad, "gnc")
    _, e_huber = solve_case(bad, "huber")
    assert e_none > 0.02  # least squares is dragged by the outliers
    assert e_gnc < 1e-3  # GNC drops exactly the four: the rest is exact
    assert e_gnc < 0.1 * e_huber
    assert sol.info["gnc"]["rejected"] == {"registration": len(OUTLIERS)}
    assert sol.info["gnc"]["rejected_registration_frames"] == list(OUTLIERS)
    assert sol.info["factors"]["registration"] == 20 - len(OUTLIERS)


def test_gnc_with_geman_mcclure_also_recovers():
    bad = gross_case()
    wTp, wTq, _, cycles = case()
    od = {"measurement": exact_odometry(wTp, 1e-3, 2e-3), "registration": exact_odometry(wTq)}
    cfg = GraphConfig(**NO_CALIBRATION, robust={"loss": "gnc", "gnc": {"loss": "gm"}})
    sol = solve_graph(GraphInput(bad, cycles, np.zeros(20, bool), od), cfg)
    d = geo.invert_pose(wTp[sol.frames]) @ sol.poses
    assert np.linalg.norm(d[:, :3, 3], axis=1).max() < 5e-3


def test_gnc_on_clean_registrations_equals_huber():
    """Small noise, no outlier: every factor is an inlier, GNC is least squares, and least
    squares, Huber and GNC agree."""
    _, _, res, _ = case()
    rng = np.random.default_rng(4)
    qTp = np.stack(
        [
            T @ geo.make_pose(geo.exp_so3(rng.normal(0, 0.002, 3)), rng.normal(0, 0.005, 3))
            for T in res.qTp
        ]
    )
    clean = with_registrations(res, qTp)
    s_gnc, _ = solve_case(clean, "gnc")
    s_hub, _ = solve_case(clean, "huber")
    assert s_gnc.info["gnc"]["rejected"] == {}
    d = geo.invert_pose(s_hub.poses) @ s_gnc.poses
    assert np.linalg.norm(d[:, :3, 3], axis=1).max() < 1e-3
    assert np.degrees(geo.rotation_angle(d[:, :3, :3])).max() < 0.01


def test_gnc_with_the_calibration_stage_runs_its_calibration_on_the_cauchy_loss():
    bad = gross_case()
    wTp, wTq, _, cycles = case()
    od = {"measurement": exact_odometry(wTp, 1e-3, 2e-3), "registration": exact_odometry(wTq)}
    rob = {"loss": "gnc", "gnc": {"calibration_loss": "cauchy"}}
    cfg = GraphConfig(marginals=False, robust=rob)
    sol = solve_graph(GraphInput(bad, cycles, np.zeros(20, bool), od), cfg)
    assert "calibration_pulls" in sol.info and sol.info["gnc"]["rejected"]["registration"] >= 1


def test_gnc_can_screen_the_calibration_stages_registrations():
    bad = gross_case()
    wTp, wTq, _, cycles = case()
    od = {"measurement": exact_odometry(wTp, 1e-3, 2e-3), "registration": exact_odometry(wTq)}
    rob = {"loss": "gnc", "gnc": {"calibration_loss": "screened"}}
    cfg = GraphConfig(marginals=False, robust=rob, calibration={"stride": 1})
    sol = solve_graph(GraphInput(bad, cycles, np.zeros(20, bool), od), cfg)
    assert sol.info["calibration_screened_registrations"] == list(OUTLIERS)
    d = geo.invert_pose(wTp[sol.frames]) @ sol.poses
    assert np.linalg.norm(d[:, :3, 3], axis=1).max() < 1e-3


def test_known_inliers_are_every_kind_gnc_may_not_reject():
    kinds = ["gauge", "registration", "odometry_measurement", "registration", "hover"]
    assert gnc_known_inliers(kinds, ["registration"]) == [0, 2, 4]
    assert gnc_known_inliers(kinds, []) == [0, 1, 2, 3, 4]


def test_config_accepts_gnc_and_refuses_it_with_custom_factors():
    cfg = parse_config({"solve": {"graph": {"robust": {"loss": "gnc", "gnc": {"loss": "gm"}}}}})
    assert cfg.solve.graph.robust.loss == "gnc" and cfg.solve.graph.robust.gnc.loss == "gm"
    assert GraphConfig().robust.loss == "huber"  # the default is unchanged
    with pytest.raises(Exception, match="joint_linearity"):
        GraphConfig(robust={"loss": "gnc"}, joint_linearity={"enabled": True})
    with pytest.raises(Exception, match="reject"):
        parse_config({"solve": {"graph": {"robust": {"gnc": {"reject": ["hover"]}}}}})
    import gtsam

    base = gtsam.noiseModel.Isotropic.Sigma(6, 0.1)
    assert robust(base, RobustConfig(loss="gnc")) is base  # GNC weights least squares


@pytest.mark.slow  # the sample survey's front-end (sample_measured, ~20 s), two graph solves
def test_gnc_on_the_clean_sample_survey_is_close_to_huber(sample_measured):
    from tunnelgraph.backend.solve import solve
    from tunnelgraph.stages import load_inputs

    inputs = load_inputs(sample_measured)
    poses = {}
    # the calibration stage on Huber in both: GNC takes only the full-rate stage
    for rob in (
        {"loss": "huber"},
        {"loss": "gnc", "gnc": {"calibration_loss": "huber"}},
        {"loss": "none"},
    ):
        # the registration camera's focal held: on this sample's 1.5 m cycles it is weakly
        # observed (stage σ 0.31 %) and lands 3 prior σ off (+1.5 % against a drawn -0.08 %),
        # which moves the Huber solve itself; this test is about GNC against Huber
        g = GraphConfig(robust=rob, marginals=False, registration_focal={"enabled": False})
        sol, _, _ = solve("graph", inputs.data, None, g, inputs.survey.fps)
        poses[rob["loss"]] = sol.poses

    def off_huber(name):
        d = geo.invert_pose(poses["huber"]) @ poses[name]
        return np.linalg.norm(d[:, :3, 3], axis=1), np.degrees(geo.rotation_angle(d[:, :3, :3]))

    # On a clean survey GNC must not move the solve further from Huber than dropping
    # robustness altogether does. Measured on the sample (with the simulator's residual
    # errors): GNC 12.8 / 2.4 mm max / median, 0.05 deg median rotation; least squares
    # 16.4 / 9.9 mm, 0.33 deg.
    t_gnc, r_gnc = off_huber("gnc")
    t_ls, r_ls = off_huber("none")
    assert t_gnc.max() < t_ls.max() and np.median(t_gnc) < np.median(t_ls)
    assert np.median(r_gnc) < np.median(r_ls) and r_gnc.max() < r_ls.max()
