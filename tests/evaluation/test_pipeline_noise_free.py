"""The whole path (simulate -> front-end -> none / sequential -> evaluate) on a noise-free tiny
survey: no pixel noise, spurious pixels, occlusions or calibration error, no hover drift, no
wander of the measurement UAV, no telemetry noise or bias.

Chaining is then exact to the registration's own floor. The sequential correction is *not*
exact: its mean travel directions d_bar carry a ~1 deg floor even on noise-free data (measured:
0.6-0.9 deg joint corrections on this survey, from CPD offsets of up to 15 mrad between rings
0.1-0.5 m apart), so its bounds below are those measured values with margin, not zero.
"""

import numpy as np
import pytest

from tunnelgraph.config import config_to_yaml, parse_config
from tunnelgraph.frontend.run import run_frontend, settings_from_config
from tunnelgraph.io.measurements import write_measurements
from tunnelgraph.io.survey import load_survey, write_survey
from tunnelgraph.sim.simulate import simulate
from tunnelgraph.stages import load_inputs, solve_survey

# Every test here uses one noise-free simulate + front-end + three solves: all slow.
pytestmark = pytest.mark.slow

QUIET = {"position_sigma_m": 0.0, "roll_pitch_sigma_deg": 0.0, "yaw_sigma_deg": 0.0}
NOISE_FREE = {
    "simulation": {
        "seed": 3,
        "tunnel": {"length": 3.0},
        "measurement_camera": {
            "width": 1440,
            "height": 1440,
            "pixel_noise_px": 0.0,
            "spurious_fraction": 0.0,
        },
        "registration_camera": {
            "width": 1360,
            "height": 765,
            "pixel_noise_px": 0.0,
            "spurious_fraction": 0.0,
            "occlusion": {"arcs_per_frame": 0.0},
        },
        "laser": {"points_per_ring": 240, "blink": {"period_s": 4.0, "off_s": 0.2}},
        "calibration_error": {
            "measurement": {"focal_rel": 0.0},
            "laser": {"offset_m": 0.0, "tilt_x_deg": 0.0, "tilt_y_deg": 0.0},
        },
        "flight": {
            "cycle_length_m": 1.5,
            "mean_speed_mps": 0.5,
            "handoff_s": 2.0,
            "settle_s": 0.5,
            "measurement": {"wander": QUIET},
            "registration": {"drift": {**QUIET, "oscillation_m": 0.0}},
        },
        "landmarks": {"min_side_px": 10.0, "corner_noise_px": 0.0},
        "checkpoints": {"spacing_m": 1.5},
        "telemetry": {
            "yaw_drift_deg_per_min": 0.0,
            "roll_pitch_noise_deg": 0.0,
            "roll_pitch_bias_deg": 0.0,
            "flow_velocity_noise_mps": 0.0,
            "flow_scale_error": 0.0,
            "range_noise_m": 0.0,
        },
        "workers": 1,
    },
    "frontend": {"workers": 2},
}


@pytest.fixture(scope="module")
def metrics(tmp_path_factory):
    cfg = parse_config(NOISE_FREE)
    root = tmp_path_factory.mktemp("nf") / "survey"
    sim = simulate(cfg.simulation, name="noise_free")
    write_survey(root, sim.survey, sim.truth, extra_files=dict(sim.tlogs))
    m = run_frontend(load_survey(root), settings_from_config(cfg.frontend))
    write_measurements(root, m, config_to_yaml(cfg))
    inputs = load_inputs(root)
    out = {
        meth: solve_survey(cfg, inputs, meth, root.parent / meth).metrics
        for meth in ("none", "sequential", "graph")
    }
    fixed = cfg.solve.graph
    for family in ("section_scale", "odometry_scale", "section_bias"):
        fixed = fixed.toggled(family, False)
    cfg_fixed = cfg.model_copy(update={"solve": cfg.solve.model_copy(update={"graph": fixed})})
    out["graph_no_calibration"] = solve_survey(
        cfg_fixed, inputs, "graph", root.parent / "g0"
    ).metrics
    return out


def test_chaining_is_exact_to_the_registration_floor(metrics):
    m = metrics["none"]
    assert m["cycle_rotation_error_deg"][1] < 0.1  # measured 0.03
    assert m["pose_error_mm"]["rms"] < 8.0  # measured 4.6
    assert m["checkpoint_error_mm"]["norm"]["mean"] < 5.0  # measured ~2


def test_sequential_stays_within_its_direction_floor(metrics):
    m = metrics["sequential"]
    j = m["joints"][0]
    assert j["adjusted"] and j["rotation_deg"] < 1.5  # measured 0.64
    assert j["d_end_error_deg"] < 2.0 and j["d_begin_error_deg"] < 2.0  # measured 1.2, 1.6
    assert m["cycle_rotation_error_deg"][1] < 1.2  # measured 0.63
    assert m["pose_error_mm"]["rms"] < 15.0  # measured 7.4
    # stabilisation changes nothing without drift: both variants give the same spread
    by = m["direction_angle_deg"]["by_variant"]
    assert np.isclose(by["raw"]["mean"], by["stab"]["mean"], rtol=0.2)


def test_graph_recovers_the_truth_tightly(metrics):
    """Registrations, exact telemetry odometry of both UAVs, hover and hand-off factors, the
    calibration held: better than chaining (measured 1.4 mm RMS)."""
    m = metrics["graph_no_calibration"]
    assert m["cycle_rotation_error_deg"][1] < 0.03
    assert m["pose_error_mm"]["rms"] < 3.0
    assert m["pose_error_mm"]["rms"] < 0.6 * metrics["none"]["pose_error_mm"]["rms"]


def test_graph_calibration_on_a_short_survey_is_within_its_observability(metrics):
    """With the default calibration families (section scale, odometry scales, section bias)
    free on this 1.5 m-cycle survey the scale is estimated from a 1.5 m depth baseline only:
    measured s = 1.0024 (truth 1), which costs 17 mm RMS along the axis at ~7 m range. Not
    tight: a known limit of short cycles (the paper survey's 6 m cycles give s to 0.05 %)."""
    m = metrics["graph"]
    assert m["cycle_rotation_error_deg"][1] < 0.05
    assert m["pose_error_mm"]["rms"] < 25.0
    assert m["pose_error_mm"]["lateral"]["rms"] < 2.0
