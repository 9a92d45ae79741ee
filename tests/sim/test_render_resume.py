"""An interrupted render resumes: the chapters rendered before the stop are kept beside the
survey folder (`stages.render_stage`) and the same command renders only the rest; the survey
it writes is the uninterrupted one, byte for byte."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest

from tunnelgraph.config import load_config
from tunnelgraph.sim import media as sim_media
from tunnelgraph.stages import render_stage, simulate_survey

# one 1 m cycle at a small resolution, 16-frame chapters: 91 frames in 6 chapters, ~5 s
CONFIG = """
simulation:
  seed: 3
  workers: 1
  tunnel: {length: 1.0}
  measurement_camera: {width: 360, height: 360, pixel_noise_px: 0.3}
  registration_camera: {width: 340, height: 192}
  laser: {points_per_ring: 120}
  flight:
    registration: {standoff_m: 7.0}
    cycle_length_m: 1.0
    mean_speed_mps: 0.5
    handoff_s: 2.0
    settle_s: 0.5
  landmarks: {min_side_px: 6.0, ahead_m: 6.5, angles_deg: [-15.0, 195.0]}
  checkpoints: {spacing_m: 1.0}
  render: {enabled: true, chapter_frames: 16}
"""


def files(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name != "config.resolved.yaml"
    }


@pytest.fixture(scope="module")
def config(tmp_path_factory):
    path = tmp_path_factory.mktemp("cfg") / "resume.yaml"
    path.write_text(CONFIG)
    return load_config(path)


@pytest.fixture(scope="module")
def uninterrupted(config, tmp_path_factory):
    out = tmp_path_factory.mktemp("whole") / "s"
    simulate_survey(config, out, "resume")
    return out


@pytest.mark.slow
def test_a_stopped_render_resumes_to_the_same_bytes(
    config, uninterrupted, tmp_path, monkeypatch, caplog
):
    out = tmp_path / "s"
    real = sim_media.render_chapter
    rendered: list[int] = []

    def stop_at_third(job):
        if job.index == 2:
            raise KeyboardInterrupt  # the user's Ctrl-C, two chapters in
        rendered.append(job.index)
        return real(job)

    monkeypatch.setattr(sim_media, "render_chapter", stop_at_third)
    with pytest.raises(KeyboardInterrupt):
        simulate_survey(config, out, "resume")
    assert not out.exists()
    stage = tmp_path / ".s.render"
    assert sorted(p.name for p in (stage / "chapters").iterdir()) == [
        "chapter_0000.npz",
        "chapter_0001.npz",
    ]

    # a kept chapter whose video went missing is rendered again
    (stage / "media" / "registration" / "chapter_0001.avi").unlink()

    def count(job):
        rendered.append(job.index)
        return real(job)

    rendered.clear()
    monkeypatch.setattr(sim_media, "render_chapter", count)
    with caplog.at_level(logging.INFO, logger="tunnelgraph.sim.media"):
        simulate_survey(config, out, "resume")
    assert rendered == [1, 2, 3, 4, 5]  # only the chapters not (wholly) rendered before
    assert "resuming, 1 of 6 chapters already rendered" in caplog.text
    assert not stage.exists()  # removed once the survey is written
    assert files(out) == files(uninterrupted)


def test_the_stage_of_another_config_is_replaced(config, tmp_path):
    out = tmp_path / "s"
    stage = render_stage(out, config.simulation)
    (stage / "chapters").mkdir()
    (stage / "chapters" / "chapter_0000.npz").write_bytes(b"from seed 3")
    # the worker count does not change a frame: the stage stays
    assert render_stage(out, config.simulation.model_copy(update={"workers": 2})) == stage
    assert (stage / "chapters" / "chapter_0000.npz").exists()
    # another seed renders other frames: the stage starts afresh
    render_stage(out, config.simulation.model_copy(update={"seed": 4}))
    assert stage.is_dir() and not (stage / "chapters").exists()


def test_a_render_that_fails_before_any_chapter_leaves_no_folder(config, tmp_path, monkeypatch):
    def fail(job):
        raise RuntimeError("no codec")

    monkeypatch.setattr(sim_media, "render_chapter", fail)
    with pytest.raises(RuntimeError, match="no codec"):
        simulate_survey(config, tmp_path / "s", "resume")
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_a_render_that_cannot_fit_on_the_disk_stops_before_any_work(tmp_path, monkeypatch, capsys):
    import shutil
    from collections import namedtuple

    from tunnelgraph.cli import main

    cfg = tmp_path / "render.yaml"
    cfg.write_text(CONFIG)
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(10**9, 10**9 - 10**5, 10**5))
    assert main(["simulate", str(cfg), "--out", str(tmp_path / "s"), "-q"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "simulation.render" in err[0] and "GB free" in err[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["render.yaml"]
