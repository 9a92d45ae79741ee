"""SIGKILL at each stage of `tunnelgraph run`, then the same command again: the rerun must
finish and its metrics equal an uninterrupted run's (timing fields aside)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import ROOT

pytestmark = pytest.mark.slow
METHODS = ("none", "sequential", "graph")
# passes 0: the graph's relinearised fisheye passes are not what this module tests, and in a
# subprocess the suite's pin (tests/conftest.py) does not reach them
TINY = (ROOT / "configs/sim/tiny.yaml").read_text() + (
    "frontend: {workers: 1}\nsolve: {graph: {calibration: {relinearize: {passes: 0}}}}\n"
)


def _run(cfg: Path, out: Path) -> subprocess.Popen:
    argv = [sys.executable, "-m", "tunnelgraph", "run", str(cfg), "--out", str(out), "-q"]
    return subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _metrics(out: Path) -> dict:
    def clean(m: dict) -> dict:
        return {k: v for k, v in m.items() if k != "solve_seconds"}

    return {m: clean(json.loads((out / m / "metrics.json").read_text())) for m in METHODS}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    d = tmp_path_factory.mktemp("ref")
    cfg = d / "tiny.yaml"
    cfg.write_text(TINY)
    p = _run(cfg, d / "out")
    assert p.wait(timeout=600) == 0, p.stderr.read()
    return cfg, _metrics(d / "out")


def _lock_then(delay: float):
    def ready(out: Path) -> bool:
        lock = out / ".tunnelgraph.lock"
        if not lock.exists():
            return False
        time.sleep(delay)
        return True

    return ready


# stage -> when to kill: a condition on the run folder that holds while that stage runs
KILL_WHEN = {
    "simulate": _lock_then(0.5),
    "frontend": lambda out: (out / "survey" / "survey.yaml").exists(),
    "solve": lambda out: (out / "survey" / "frontend" / "config.resolved.yaml").exists(),
    "report": lambda out: (out / "graph" / "poses.npz").exists(),
}


@pytest.mark.parametrize("stage", list(KILL_WHEN))
def test_sigkill_during_a_stage_then_rerun_equals_an_uninterrupted_run(reference, tmp_path, stage):
    cfg, want = reference
    out = tmp_path / "out"
    p = _run(cfg, out)
    deadline = time.monotonic() + 600
    while not KILL_WHEN[stage](out):
        assert p.poll() is None, f"the run ended before the {stage} stage was reached"
        assert time.monotonic() < deadline
        time.sleep(0.01)
    p.send_signal(signal.SIGKILL)
    assert p.wait(timeout=60) == -signal.SIGKILL
    again = _run(cfg, out)
    assert again.wait(timeout=600) == 0, again.stderr.read()
    assert _metrics(out) == want
    assert (out / "report" / "report.html").is_file()
