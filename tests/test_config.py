from pathlib import Path

import pytest
import yaml
from pydantic import ValidationError

from tunnelgraph.config import Config, config_to_yaml, load_config, parse_config
from tunnelgraph.errors import ConfigError

from conftest import ROOT

CONFIGS = sorted((ROOT / "configs").rglob("*.yaml"))


def test_there_are_configs():
    assert any(p.name == "paper_model_tunnel.yaml" for p in CONFIGS)


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_config_loads(path):
    cfg = load_config(path)
    assert isinstance(cfg, Config)
    # The resolved dump is itself a valid config giving the same model.
    again = parse_config(yaml.safe_load(config_to_yaml(cfg)))
    assert again == cfg


def test_defaults_match_the_paper_setup():
    sim = Config().simulation
    assert (sim.tunnel.profile.width, sim.tunnel.profile.height) == (8.8, 6.4)
    assert (sim.measurement_camera.width, sim.measurement_camera.height) == (2880, 2880)
    assert (sim.registration_camera.width, sim.registration_camera.height) == (2720, 1530)
    # the flight is not the paper's by default but the plan's for the profile (test_plan.py);
    # configs/sim/paper_model_tunnel.yaml gives the paper's 6 m cycles
    paper = load_config(ROOT / "configs/sim/paper_model_tunnel.yaml").simulation
    assert paper.flight.cycle_length_m == 6.0


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "c.yaml"
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    "text,expected",
    [
        (
            "simulation: {flight: {cycle_length_m: -1}}",
            "simulation.flight.cycle_length_m: Input should be greater than 0 (got -1)",
        ),
        ("simulation: {flihgt: {}}", "simulation.flihgt: unknown key"),
        ("simulation: {seed: abc}", "simulation.seed: Input should be a valid integer"),
        ("simulation: {checkpoints: {angles_deg: [1, x]}}", "simulation.checkpoints.angles_deg[1]"),
        (
            "simulation: {tunnel: {profile: {kind: polyline}}}",
            "simulation.tunnel.profile: kind 'polyline' needs 'path'",
        ),
        (
            "simulation: {tunnel: {profile: {kind: oval}}}",
            "simulation.tunnel.profile.kind: Input should be",
        ),
        ("- a\n- b\n", "(top level): expected a mapping"),
        ("simulation: {seed: [1\n", "not valid YAML"),
        ("simulation: {tunnel: {alignment: {radius: 5}}}", "|radius| must be at least 20 m"),
        ("simulation: {landmarks: {dictionary: DICT_9X9_5}}", "unknown ArUco dictionary"),
        ("simulation: {tunnel: {length: 300}}", "DICT_4X4_50 has 50 ids but 50 cycles x 2"),
    ],
)
def test_config_errors_name_file_and_key(tmp_path, text, expected):
    p = write(tmp_path, text)
    with pytest.raises(ConfigError) as exc:
        load_config(p)
    msg = str(exc.value)
    assert msg.startswith(str(p)), msg
    assert expected in msg
    assert "\n" not in msg


def test_missing_config_file(tmp_path):
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(tmp_path / "nope.yaml")


def test_empty_file_gives_defaults(tmp_path):
    assert load_config(write(tmp_path, "")) == Config()


def test_relative_paths_resolve_against_the_config_folder(tmp_path):
    (tmp_path / "sub").mkdir()
    p = tmp_path / "sub" / "c.yaml"
    flight = (
        "flight: {cycle_length_m: 6.0, registration: {standoff_m: 7.0}}, "
        "landmarks: {ahead_m: 6.5, angles_deg: [-15.0, 195.0]}"
    )
    p.write_text(
        "simulation: {tunnel: {profile: {kind: polyline, path: ../prof.txt}}, " + flight + "}\n"
    )
    cfg = load_config(p)
    assert cfg.simulation.tunnel.profile.path == (tmp_path / "prof.txt").resolve()
    # without a flight the plan reads the profile: a missing file is a config error
    p.write_text("simulation: {tunnel: {profile: {kind: polyline, path: ../prof.txt}}}\n")
    with pytest.raises(ConfigError, match=r"tunnel\.profile\.path: .*prof\.txt: cannot read"):
        load_config(p)


def test_config_is_immutable():
    cfg = Config()
    with pytest.raises(ValidationError):
        cfg.simulation.seed = 3  # type: ignore[misc]
