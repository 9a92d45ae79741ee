"""`tunnelgraph plan`: the standoff range, the depth σ model, the landmark zones and the
warnings about a configured flight, on geometries whose answers are known in closed form and
on the project's configs (the paper's flight, the 16 m Maoliling profile)."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from tunnelgraph.cameras import PinholeCamera
from tunnelgraph.cli import main
from tunnelgraph.config import SimulationConfig, parse_config
from tunnelgraph.plan import (
    PlanInputs,
    check_flight,
    configured_flight_warnings,
    depth_sigma,
    inputs_from_config,
    landmark_zone,
    marker_corners,
    plan_flight,
    ring_fraction,
)
from tunnelgraph.tunnel import design_profile

from conftest import ROOT, TEST_DATA

MAOLILING = TEST_DATA / "tunnel_profiles" / "maoliling_design_first_lining.txt"


def _round_tunnel(margin: float = 10.0) -> PlanInputs:
    """A circular tunnel of radius 4 m with the camera on its axis, level, no distortion."""
    prof = design_profile("circular", diameter=8.0)
    cam = PinholeCamera(1601, 901, 800.0, 800.0, 800.0, 450.0)
    return PlanInputs(prof, cam, 0.0, camera_height_m=4.0, margin_px=margin)


@pytest.fixture(scope="module")
def round_plan():
    inp = _round_tunnel()
    return inp, plan_flight(inp)


def test_whole_ring_standoff_in_closed_form(round_plan):
    """On the axis the crown and invert are the ring's points nearest the image's top and
    bottom edges: they enter at f R / s = cy - margin."""
    inp, plan = round_plan
    assert plan.standoff_min_m == pytest.approx(800.0 * 4.0 / (450.0 - 10.0), rel=1e-6)
    assert ring_fraction(inp, 0.99 * plan.standoff_min_m) < 1.0
    assert ring_fraction(inp, 1.01 * plan.standoff_min_m) == 1.0


def test_depth_sigma_model(round_plan):
    inp, plan = round_plan
    s = 10.0
    noise = 0.5 * s**2 / (800.0 * 4.0 * np.sqrt(720))
    assert depth_sigma(inp, s) == pytest.approx(np.hypot(noise, 5e-4 * s), rel=1e-3)
    assert plan.depth_sigma_at_max_m <= inp.depth_sigma_m + 1e-9


def test_landmark_zone_shrinks_with_the_cycle_and_the_plan_keeps_slack(round_plan):
    inp, plan = round_plan
    short, long = landmark_zone(inp, 0.0, 2.0), landmark_zone(inp, 0.0, 3.0)
    assert short.ahead_min_m <= long.ahead_min_m and short.ahead_max_m >= long.ahead_max_m
    assert np.isnan(landmark_zone(inp, 0.0, 30.0).ahead_min_m)  # too far from the earlier one
    widths = [z.ahead_max_m - z.ahead_min_m for z in plan.landmarks]
    assert max(widths) >= inp.zone_width_m - 0.05 - 1e-9


def test_paper_flight_the_plan_warns_about_the_invert():
    """The paper config flies the registration UAV 7 m behind the ring at 3.2 m with the camera
    3 deg up: the flat invert enters the image only from 7.8 m (the wall and crown earlier),
    so a third of the ring's length is outside the image at each cycle's start; its 6 m cycle
    and its landmarks 6.5 m ahead are within the plan."""
    cfg = parse_config(yaml.safe_load((ROOT / "configs/sim/paper_model_tunnel.yaml").read_text()))
    inp = inputs_from_config(cfg.simulation)
    warns = configured_flight_warnings(cfg.simulation, inp)
    assert len(warns) == 1 and "seen whole from 7.8 m" in warns[0]
    vfov_low = np.arctan((inp.camera.height - 1 - inp.camera.cy - 10) / inp.camera.fy)
    # the invert below the camera: 3.2 m down, seen at the image's lower edge (less pitch)
    floor = 3.2 / np.tan(vfov_low - np.deg2rad(3.0))
    assert plan_flight(inp).standoff_min_m == pytest.approx(floor, abs=0.15)  # distortion
    ok = check_flight(inp, 8.0, 6.0, ((-15.0, 6.5), (195.0, 6.5)))
    assert ok == []


def test_wide_profile_at_the_paper_flight_warns_and_its_own_plan_does_not():
    raw = {
        "tunnel": {"profile": {"kind": "polyline", "path": str(MAOLILING)}},
        "flight": {"measurement": {"height_m": 4.5}, "registration": {"height_m": 4.5}},
    }
    paper = {
        **raw,
        "flight": {
            "measurement": {"height_m": 4.5},
            "registration": {"height_m": 4.5, "standoff_m": 7.0},
            "cycle_length_m": 6.0,
        },
        "landmarks": {"ahead_m": 6.5, "angles_deg": [-15.0, 195.0]},
    }
    sim = SimulationConfig.model_validate(paper)
    inp = inputs_from_config(sim)
    warns = configured_flight_warnings(sim, inp)
    assert any("% of the ring" in w for w in warns)
    assert any("not seen from both hover points" in w for w in warns)
    own = SimulationConfig.model_validate(raw)  # no flight given: the plan's
    assert configured_flight_warnings(own, inputs_from_config(own)) == []
    plan = plan_flight(inp)
    assert 10.0 < plan.standoff_min_m < 12.0  # walls at +-8.2 m, invert and crown
    zone = max(plan.landmarks, key=lambda z: z.ahead_max_m - z.ahead_min_m)
    planned = ((zone.angle_deg, 0.5 * (zone.ahead_min_m + zone.ahead_max_m)),)
    assert check_flight(inp, plan.standoff_min_m + 0.01, plan.cycle_length_m, planned) == []


def test_cli_writes_the_plan(tmp_path, caplog):
    out = tmp_path / "plan.yaml"
    assert main(["plan", str(ROOT / "configs/sim/paper_model_tunnel.yaml"), "--out", str(out)]) == 0
    doc = yaml.safe_load(out.read_text())
    fp = doc["flight_plan"]
    assert fp["registration_standoff_m"]["min"] < fp["registration_standoff_m"]["max"]
    assert fp["cycle_length_m"] == pytest.approx(
        fp["registration_standoff_m"]["max"] - fp["registration_standoff_m"]["min"], abs=2e-3
    )
    assert len(doc["configured_flight_warnings"]) == 1
    around = doc["flight_plan"]["landmark_places_all_angles"]
    assert around and all(z["ahead_m"][0] <= z["ahead_m"][1] for z in around)
    assert main(["plan", str(ROOT / "configs/sim/tiny.yaml"), "--depth-sigma-mm", "0"]) == 2


def test_auto_flight_is_the_plans_and_has_no_warnings():
    """`auto` standoff, cycle and landmark place on the 16 m Maoliling profile: the flight the
    plan gives (the hand analysis of tools/bench_generalization.py chose 11 m / 10.5 m with
    0.6 m markers), and the configured-flight check finds nothing to warn about."""
    raw = {
        "tunnel": {"profile": {"kind": "polyline", "path": str(MAOLILING)}},
        "flight": {
            "cycle_length_m": "auto",
            "measurement": {"height_m": 4.5},
            "registration": {"height_m": 4.5, "standoff_m": "auto"},
        },
        "landmarks": {"ahead_m": "auto", "size_m": 0.6},
    }
    sim = SimulationConfig.model_validate(raw)
    inp = inputs_from_config(sim)
    plan = plan_flight(inp)
    assert sim.flight.registration.standoff_m == pytest.approx(
        np.ceil(plan.standoff_min_m * 10) / 10
    )
    assert 0 < sim.flight.cycle_length_m <= plan.cycle_length_m
    assert configured_flight_warnings(sim, inp) == []
    # a camera that never sees the ring whole has no automatic flight: a config error
    bad = {**raw, "registration_camera": {"pitch_deg": 40.0}}
    with pytest.raises(ValueError, match="finds no flight"):
        SimulationConfig.model_validate(bad)
    # numbers stay numbers
    given = {"flight": {"registration": {"standoff_m": 7.0}, "cycle_length_m": 6.0}}
    pinned = SimulationConfig.model_validate(
        {**given, "landmarks": {"ahead_m": 6.5, "angles_deg": [-15.0, 195.0]}}
    )
    assert (pinned.flight.registration.standoff_m, pinned.flight.cycle_length_m) == (7.0, 6.0)
    assert (pinned.landmarks.ahead_m, pinned.landmarks.angles_deg) == (6.5, [-15.0, 195.0])


def test_the_default_flight_is_the_plans():
    """With no flight given, the simulator flies the plan's flight for its profile (issue 18
    item 0): the standoff where the ring is first seen whole, a cycle within the depth
    tolerance, two wall landmarks seen from both hover points; a given number stays, and the
    planned keys depend on what is given (a given cycle moves the landmarks' place)."""
    sim = SimulationConfig.model_validate({})
    inp = inputs_from_config(sim)
    plan = plan_flight(inp)
    assert sim.flight.registration.standoff_m == pytest.approx(
        np.ceil(plan.standoff_min_m * 10) / 10
    )
    assert 0 < sim.flight.cycle_length_m <= plan.cycle_length_m
    assert len(sim.landmarks.angles_deg) == 2
    assert all(
        min(abs(a), abs(a - 180.0)) <= 30.0 for a in sim.landmarks.angles_deg
    )  # on the walls
    assert configured_flight_warnings(sim, inputs_from_config(sim)) == []
    # the given cycle is flown and the landmarks are placed for it
    long = SimulationConfig.model_validate({"flight": {"cycle_length_m": 4.0}})
    assert long.flight.cycle_length_m == 4.0
    assert configured_flight_warnings(long, inputs_from_config(long)) == []
    # a resolved config (every key a number) is not re-planned: a round trip is the identity
    again = SimulationConfig.model_validate(sim.model_dump())
    assert again == sim


def test_landmark_angles_follow_a_curve():
    """On a 150 m curve the inner wall ahead leaves the image: both planned landmarks stand
    where the plan sees them from both hover points, which `check_flight` confirms; on the
    straight tunnel they stand on opposite walls."""
    from tunnelgraph.plan import landmark_angles

    straight = SimulationConfig.model_validate({})
    a, b = straight.landmarks.angles_deg
    assert abs((b - a + 180.0) % 360.0 - 180.0) >= 150.0  # opposite walls
    curve = SimulationConfig.model_validate({"tunnel": {"alignment": {"radius": 150.0}}})
    inp = inputs_from_config(curve)
    assert landmark_angles(inp, curve.flight.cycle_length_m) == tuple(curve.landmarks.angles_deg)
    assert configured_flight_warnings(curve, inp) == []


def test_a_curve_turns_the_ring_and_the_landmarks():
    """On a horizontal curve the section ahead turns with the alignment: the ring's centre
    shifts sideways by about s^2 / (2 R)."""
    from tunnelgraph.plan import ring_points

    straight = _round_tunnel()
    curve = PlanInputs(straight.profile, straight.camera, 0.0, camera_height_m=4.0, radius_m=100.0)
    s = 10.0
    shift = ring_points(curve, s).mean(axis=0) - ring_points(straight, s).mean(axis=0)
    # camera x is right: a left curve moves the ring left (negative x), by ~ s^2 / (2 R)
    assert shift[0] == pytest.approx(-(s**2) / (2 * 100.0), rel=0.05)


@pytest.mark.parametrize(("radius", "grade"), [(None, 0.0), (None, 0.03), (300.0, -0.02)])
def test_the_plans_marker_is_the_simulators(radius, grade):
    """The plan's landmark is the square the simulator sticks on the lining
    (`Tunnel.surface_frame`): flat on the surface a grade tilts and a curve turns. (A marker
    whose along-tunnel edge ignored the lining's tilt looked 2-4 % larger at the paper's
    12.5 m grazing view than the simulator drew it, so on a 3 % grade the plan took a marker
    the simulator's detector rejects for its size as seen from both hover points.)"""
    from tunnelgraph.sim.simulate import build_tunnel

    doc = yaml.safe_load((ROOT / "configs/sim/paper_model_tunnel.yaml").read_text())
    sim = doc["simulation"]
    sim["tunnel"]["alignment"] = {"radius": radius, "grade": grade}
    sim["tunnel"]["deformations"] = []
    cfg = parse_config(doc).simulation
    inp = inputs_from_config(cfg)
    tunnel = build_tunnel(cfg)
    h = 0.5 * cfg.landmarks.size_m
    local = np.array([[-h, h, 0.0, 1.0], [h, h, 0.0, 1.0], [h, -h, 0.0, 1.0], [-h, -h, 0.0, 1.0]])
    for angle in (-15.0, 60.0, 195.0):
        aheads = np.array([6.5, 12.5])
        plan_c = marker_corners(inp, angle, aheads)  # hover point at chainage 0 = world
        for k, a in enumerate(aheads):
            sim_c = (tunnel.surface_frame(float(a), np.deg2rad(angle)) @ local.T).T[:, :3]
            assert np.abs(plan_c[k] - sim_c).max() < 1e-6
