import subprocess
import sys

import numpy as np
import pytest
import yaml

from tunnelgraph.cli import main
from tunnelgraph.config import Config, parse_config

from conftest import ROOT

VERBS = [
    "simulate",
    "dump-config",
    "frontend",
    "solve",
    "compare",
    "evaluate",
    "run",
    "calibrate",
    "plan",
    "survey",
]


def run_cli(*args, cwd=ROOT):
    return subprocess.run(
        [sys.executable, "-m", "tunnelgraph", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=120,
    )


def test_help_is_useful():
    r = run_cli("--help")
    assert r.returncode == 0
    for verb in VERBS:
        assert verb in r.stdout


@pytest.mark.parametrize("verb", VERBS)
def test_verb_help(verb, capsys):
    with pytest.raises(SystemExit) as exc:
        main([verb, "--help"])
    assert exc.value.code == 0
    assert "usage: tunnelgraph " + verb in capsys.readouterr().out


def test_help_does_not_import_heavy_modules():
    code = (
        "import sys; from tunnelgraph.cli import build_parser; build_parser(); "
        "print(sorted(m for m in ('gtsam', 'open3d', 'cv2', 'pymavlink', 'scipy') "
        "if m in sys.modules))"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.stdout.strip() == "[]"


def test_dump_config_round_trips(tmp_path, capsys):
    assert main(["dump-config", str(ROOT / "configs/sim/tiny.yaml")]) == 0
    data = yaml.safe_load(capsys.readouterr().out)
    assert parse_config(data).simulation.seed == 3
    assert main(["dump-config"]) == 0
    assert parse_config(yaml.safe_load(capsys.readouterr().out)) == Config()


def test_bad_config_is_one_line_and_exit_2(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("simulation: {laser: {points_per_ring: 3}}\n")
    r = run_cli("simulate", str(bad), "--out", str(tmp_path / "out"))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert str(bad) in lines[0] and "simulation.laser.points_per_ring" in lines[0]
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "out").exists()


def test_simulate_refuses_to_overwrite_and_keeps_old_results(tmp_path):
    out = tmp_path / "s"
    out.mkdir()
    (out / "keep.txt").write_text("old")
    r = run_cli("simulate", "configs/sim/tiny.yaml", "--out", str(out), "-q")
    assert r.returncode == 2 and "already exists" in r.stderr
    assert (out / "keep.txt").read_text() == "old"


def test_cli_equals_library(tmp_path, tiny_sim):
    out = tmp_path / "s"
    assert main(["simulate", str(ROOT / "configs/sim/tiny.yaml"), "--out", str(out), "-q"]) == 0
    with np.load(out / "frames.npz") as z:
        for key, arr in tiny_sim.survey.frames.to_arrays().items():
            assert np.array_equal(z[key], arr), key
    assert (out / "telemetry" / "measurement.tlog").read_bytes() == tiny_sim.tlogs[
        "telemetry/measurement.tlog"
    ]
    assert (out / "ground_truth" / "config.resolved.yaml").is_file()
