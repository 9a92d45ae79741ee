"""Issue 16 beyond the bad-input corpus: degenerate surveys, early errors, the run-folder lock,
memory failures at the CLI boundary, the command line as people expect it."""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import textwrap

import pytest

from tunnelgraph.cli import main

from conftest import ROOT
from surveys import copy_sample, cut_sample


def _cfg(tmp, text="frontend: {workers: 1}\n"):
    p = tmp / "c.yaml"
    p.write_text(text)
    return p


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("tunnelgraph: error: "), err
    return err[0]


@pytest.mark.parametrize("n", [1, 2])
def test_a_survey_of_one_or_two_frames_is_one_line_for_every_verb(tmp_path, capsys, n):
    root = cut_sample(tmp_path / "s", n)
    cfg = _cfg(tmp_path)
    assert main(["frontend", str(cfg), "--survey", str(root)]) == 2
    assert "cross-section frame" in _one_error_line(capsys)
    assert not (root / "frontend").exists()
    for method in ("none", "sequential", "graph"):
        out = tmp_path / method
        argv = ["solve", str(cfg), "--survey", str(root), "--method", method, "--out", str(out)]
        assert main(argv) == 2
        assert "measurements.npz" in _one_error_line(capsys)
        assert not out.exists()


def test_no_registered_frame_is_one_line_and_writes_nothing(tmp_path, capsys):
    root = cut_sample(tmp_path / "s", 100, blank_registration=True)
    assert main(["frontend", str(_cfg(tmp_path)), "--survey", str(root)]) == 2
    assert "no frame registered" in _one_error_line(capsys)
    assert not (root / "frontend").exists()


@pytest.mark.slow  # > 10 s on 2 cores: out of make test-fast
def test_one_cycle_solves_and_lists_the_checkpoints_no_ring_covers(tmp_path, caplog):
    """A survey cut inside its first cycle: every method solves it; the checkpoint sections
    beyond its last ring are listed as uncovered in metrics.json, not dropped silently."""
    root = cut_sample(tmp_path / "s", 100)
    cfg = _cfg(tmp_path)
    assert main(["frontend", str(cfg), "--survey", str(root), "-q"]) == 0
    for method in ("none", "sequential", "graph"):
        out = tmp_path / method
        with caplog.at_level(logging.WARNING):
            argv = ["solve", str(cfg), "--survey", str(root), "--method", method]
            assert main([*argv, "--out", str(out)]) == 0
        ck = json.loads((out / "metrics.json").read_text())["checkpoint_error_mm"]
        far = [u for u in ck["uncovered"] if u["chainage_m"] > 2.0]
        assert far, ck["uncovered"]  # the survey ends before 2 m of chainage
        assert ck["n_sections"] + len(ck["uncovered"]) == 3  # sample: sections at 0, 1.5, 3 m
        assert "not covered by any ring" in caplog.text


def test_no_covered_checkpoint_is_said_plainly(tmp_path, caplog):
    """A survey that ends before its first covered checkpoint: the solve succeeds and says
    there is no checkpoint error to give, instead of an empty summary."""
    root = cut_sample(tmp_path / "s", 40)
    cfg = _cfg(tmp_path)
    assert main(["frontend", str(cfg), "--survey", str(root), "-q"]) == 0
    out = tmp_path / "g"
    with caplog.at_level(logging.INFO):
        argv = ["solve", str(cfg), "--survey", str(root), "--method", "none", "--out", str(out)]
        assert main(argv) == 0
    assert "no checkpoint section is covered by a ring" in caplog.text
    ck = json.loads((out / "metrics.json").read_text())["checkpoint_error_mm"]
    assert ck["n_sections"] == 0 and len(ck["uncovered"]) == 3


def test_a_bad_log_fails_before_any_registration(tmp_path, capsys, monkeypatch):
    import tunnelgraph.frontend.run as fr

    def never(*a, **k):
        raise AssertionError("the registration pass ran before the logs were checked")

    monkeypatch.setattr(fr, "run_tracking", never)
    root = copy_sample(tmp_path / "s")
    log = root / "telemetry" / "registration.tlog"
    log.write_bytes(log.read_bytes()[: log.stat().st_size // 3])  # truncated
    assert main(["frontend", str(_cfg(tmp_path)), "--survey", str(root)]) == 2
    assert str(log) in _one_error_line(capsys)


def test_a_second_process_on_a_locked_folder_gets_the_holders_pid(tmp_path):
    """The run folder lock: while one process holds it, `run` on the same --out exits 2 with
    one line naming the holder's pid; once the holder is gone (even by SIGKILL) it is free."""
    out = tmp_path / "out"
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            textwrap.dedent(
                f"""
                import sys, time
                from tunnelgraph.io.atomic import folder_lock
                with folder_lock({str(out)!r}, "the run folder"):
                    print("locked", flush=True)
                    time.sleep(60)
                """
            ),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        cfg = _cfg(tmp_path, "solve: {methods: [none]}\n")
        r = subprocess.run(
            [sys.executable, "-m", "tunnelgraph", "run", str(cfg), "--out", str(out)],
            capture_output=True,
            text=True,
        )
        assert r.returncode == 2
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and f"pid {holder.pid}" in lines[0], r.stderr
    finally:
        holder.kill()
        holder.wait()
    from tunnelgraph.io.atomic import folder_lock

    with folder_lock(out, "the run folder"):  # free again after the SIGKILL
        assert (out / ".tunnelgraph.lock").read_text().strip() == str(os.getpid())
    assert not (out / ".tunnelgraph.lock").exists()


def test_out_of_memory_is_one_line_at_the_cli(tmp_path, capsys, monkeypatch):
    import tunnelgraph.config as config

    def oom(*a, **k):
        raise MemoryError

    monkeypatch.setattr(config, "load_config", oom)
    assert main(["run", str(_cfg(tmp_path)), "--out", str(tmp_path / "o")]) == 2
    assert "out of memory" in _one_error_line(capsys)


def test_a_library_that_cannot_load_is_one_line_at_the_cli(tmp_path, capsys, monkeypatch):
    """What `ulimit -v` does to a compiled module's import, as one line, not a traceback."""
    import tunnelgraph.config as config

    def cannot_map(*a, **k):
        raise ImportError("failed to map segment from shared object", name="_pydantic_core")

    monkeypatch.setattr(config, "load_config", cannot_map)
    assert main(["run", str(_cfg(tmp_path)), "--out", str(tmp_path / "o")]) == 2
    line = _one_error_line(capsys)
    assert "_pydantic_core" in line and "low memory" in line


def test_version_and_verbosity_after_the_verb(tmp_path, capsys):
    from tunnelgraph import __version__

    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and __version__ in capsys.readouterr().out
    cfg = _cfg(tmp_path)
    for argv in (["dump-config", str(cfg), "-v"], ["dump-config", "-q", str(cfg)]):
        assert main(argv) == 0
        assert "frontend:" in capsys.readouterr().out
    assert main(["-v", "dump-config", str(cfg), "-q"]) == 0


@pytest.mark.slow  # > 10 s on 2 cores: out of make test-fast
def test_progress_on_a_non_terminal_stderr_is_a_line_per_interval(tmp_path):
    """On a non-terminal stderr (logs, CI, nohup) the front-end prints progress lines, not a
    bar and not silence."""
    root = copy_sample(tmp_path / "s")
    code = (
        "import sys, tunnelgraph.cli as c; c.LINE_EVERY_S = 0.5; "
        f"sys.exit(c.main(['frontend', {str(_cfg(tmp_path))!r}, '--survey', {str(root)!r}]))"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if "frontend: " in ln and "/" in ln]
    assert len(lines) >= 5 and lines[-1].endswith("s") and "done in" in lines[-1], r.stderr
    assert "\r" not in r.stderr  # no bar redraws
