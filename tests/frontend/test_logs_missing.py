"""Either UAV without a flight log, and the clock-offset search window from the time spans."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from tunnelgraph.cli import main
from tunnelgraph.config import Config, parse_config
from tunnelgraph.errors import ConfigError, TelemetryError
from tunnelgraph.frontend.run import (
    _telemetry,
    clock_search_window,
    run_frontend,
    settings_from_config,
)
from tunnelgraph.io.survey import load_survey
from tunnelgraph.io.tlog import TelemetryLog, read_tlog

from conftest import SAMPLE

TRUTH = yaml.safe_load((SAMPLE / "ground_truth" / "truth.yaml").read_text())["clock_offset_s"]


def survey_with_logs(root: Path, keep: tuple[str, ...]) -> Path:
    """A copy of the sample survey that keeps only the flight logs of the UAVs in `keep`."""
    shutil.copytree(SAMPLE, root)
    m = yaml.safe_load((root / "survey.yaml").read_text())
    m["files"]["telemetry"] = {u: p for u, p in m["files"]["telemetry"].items() if u in keep}
    if not m["files"]["telemetry"]:
        del m["files"]["telemetry"]
    m["telemetry_clock_offset_s"] = {
        u: v for u, v in m["telemetry_clock_offset_s"].items() if u in keep
    }
    for u in {"measurement", "registration"} - set(keep):
        (root / "telemetry" / f"{u}.tlog").unlink()  # nothing may read it behind our back
    (root / "survey.yaml").write_text(yaml.safe_dump(m))
    return root


# --- the clock window -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def derived():
    """The sample's front-end with the default (derived) clock window: (settings, result)."""
    settings = settings_from_config(Config().frontend.model_copy(update={"workers": 1}))
    assert settings.clock_search_s is None
    return settings, run_frontend(load_survey(SAMPLE), settings)


def test_derived_window_holds_the_true_offsets() -> None:
    s = load_survey(SAMPLE)
    for uav, path in s.telemetry.items():
        lg = read_tlog(path).log
        lo, hi = clock_search_window(lg, s.frames.time, 1.0, 1.0 / s.fps)
        assert lo < TRUTH[uav] < hi
        # the frames lie inside the log (within the margin) at both ends of the window
        b0 = max(lg.attitude_t[0], lg.position_t[0])
        b1 = min(lg.attitude_t[-1], lg.position_t[-1])
        assert b0 - 1.0 - 1 / s.fps < s.frames.time[0] + lo <= b0 - 1.0 + 1e-9
        assert b1 + 1.0 - 1e-9 <= s.frames.time[-1] + hi < b1 + 1.0 + 1 / s.fps
        assert hi - lo < 0.1 * 600  # far narrower than the old fixed +-300 s


def test_derived_window_gives_the_configured_windows_estimate(derived) -> None:
    settings, m = derived
    s = load_survey(SAMPLE)
    logs = {u: read_tlog(p).log for u, p in s.telemetry.items()}
    wide = dataclasses.replace(settings, clock_search_s=(-300.0, 300.0))
    pri, src = _telemetry(s, m.raw, wide, logs)
    for uav in logs:
        assert m.clock_offset_source[uav] == src[uav] == "estimated"
        assert m.telemetry[uav].clock_offset == pytest.approx(pri[uav].clock_offset, abs=1e-9)
        assert abs(m.telemetry[uav].clock_offset - TRUTH[uav]) < 0.1


def test_configured_window_wins(derived) -> None:
    settings, m = derived
    s = load_survey(SAMPLE)
    logs = {"measurement": read_tlog(s.telemetry["measurement"]).log}
    # a window that excludes the true offset: the estimate must stay inside it
    narrow = dataclasses.replace(settings, clock_search_s=(149.0, 151.0))
    pri, _ = _telemetry(s, m.raw, narrow, logs)
    assert 149.0 <= pri["measurement"].clock_offset <= 151.0


def _log(t0: float, t1: float) -> TelemetryLog:
    t = np.arange(t0, t1, 0.1)
    z = np.zeros((t.size, 3))
    e = np.zeros(0)
    return TelemetryLog(1, 0.0, t, z, z, t, z, z, e, e, e, e)


def test_log_shorter_than_the_frames_is_a_clear_error() -> None:
    frames = np.arange(0.0, 20.0, 1 / 30)
    lg = _log(100.0, 125.0)
    lo, hi = clock_search_window(lg, frames, 1.0)
    assert lo == pytest.approx(100.0 - 0.0 - 1.0)
    assert hi == pytest.approx(lg.attitude_t[-1] - frames[-1] + 1.0)
    with pytest.raises(
        TelemetryError, match=r"my log: .*cover 14\.90 s.*shorter than the 19\.97 s"
    ):
        clock_search_window(_log(100.0, 115.0), frames, 1.0, label="my log")


def test_clock_config() -> None:
    assert Config().frontend.telemetry.clock_offset_s.search_s is None
    c = parse_config({"frontend": {"telemetry": {"clock_offset_s": {"search_s": [-5, 5]}}}})
    assert settings_from_config(c.frontend).clock_search_s == (-5.0, 5.0)
    with pytest.raises(ConfigError, match="search_s"):
        parse_config({"frontend": {"telemetry": {"clock_offset_s": {"search_s": [5, -5]}}}})


# --- either UAV without a log ---------------------------------------------------------------


@pytest.mark.slow  # a front-end run and a graph solve of the sample per case (~15 s each)
@pytest.mark.parametrize("keep", [("measurement",), ("registration",), ()])
def test_frontend_and_graph_solve_without_a_log(tmp_path: Path, keep: tuple[str, ...]) -> None:
    root = survey_with_logs(tmp_path / "survey", keep)
    cfg = tmp_path / "c.yaml"
    cfg.write_text("frontend: {workers: 1}\n")
    assert main(["frontend", str(cfg), "--survey", str(root), "-q"]) == 0
    summary = yaml.safe_load((root / "frontend" / "summary.yaml").read_text())
    assert sorted(summary["telemetry"]) == sorted(keep)
    out = tmp_path / "graph"
    assert (
        main(
            ["solve", str(cfg), "--survey", str(root), "--method", "graph", "--out", str(out), "-q"]
        )
        == 0
    )
    factors = yaml.safe_load((out / "solution.yaml").read_text())["factors"]
    for uav in ("measurement", "registration"):
        assert (f"odometry_{uav}" in factors) == (uav in keep)
    assert (out / "metrics.json").is_file()


@pytest.mark.slow  # a whole `run` (front-end, graph solve, evaluation, report): ~15 s
def test_run_without_registration_log_and_a_ulog_measurement_log(tmp_path: Path) -> None:
    """`run` on a survey whose registration UAV has no log and whose measurement log is a PX4
    ULog (written from the sample's .tlog by the test writer)."""
    from conftest import load_module

    writer = load_module(
        Path(__file__).resolve().parents[1] / "io" / "ulog_writer.py", "ulog_writer"
    )
    telemetry_ulog_bytes = writer.telemetry_ulog_bytes

    root = survey_with_logs(tmp_path / "survey", ("measurement",))
    lg = read_tlog(root / "telemetry" / "measurement.tlog").log
    (root / "telemetry" / "measurement.tlog").unlink()
    (root / "telemetry" / "measurement.ulg").write_bytes(telemetry_ulog_bytes(lg))
    m = yaml.safe_load((root / "survey.yaml").read_text())
    m["files"]["telemetry"] = {"measurement": "telemetry/measurement.ulg"}
    (root / "survey.yaml").write_text(yaml.safe_dump(m))
    cfg = tmp_path / "run.yaml"
    cfg.write_text(f"survey: {root}\nfrontend: {{workers: 1}}\nsolve: {{methods: [graph]}}\n")
    assert main(["run", str(cfg), "--out", str(tmp_path / "out"), "-q"]) == 0
    summary = yaml.safe_load((root / "frontend" / "summary.yaml").read_text())
    assert list(summary["telemetry"]) == ["measurement"]
    assert abs(summary["telemetry"]["measurement"]["clock_offset_s"] - TRUTH["measurement"]) < 0.1
