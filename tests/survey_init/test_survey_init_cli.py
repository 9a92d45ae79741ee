"""`tunnelgraph survey init` end to end on small synthetic recordings (image folders whose
textures slide as a flying camera's would, a blinking ring), and its bad inputs: one line naming
the file (and key), exit code 2, before the frames are read."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import yaml
from survey_init_recording import FPS, HANDOFF, Q_LATE, N, laser_on, make_recording, rig_dict

from tunnelgraph.cli import main
from tunnelgraph.io.survey import load_survey


@pytest.fixture(scope="module")
def rec(tmp_path_factory):
    return make_recording(tmp_path_factory.mktemp("rec"))


def _init(rec, out, *extra):
    return main([*rec.args(out), "-q", *extra])


def test_survey_init_finds_the_handoff_and_pairs_the_cameras(rec, tmp_path, caplog):
    out = tmp_path / "survey"
    with caplog.at_level("INFO", logger="tunnelgraph"):
        assert _init(rec, out) == 0
    printed = caplog.text
    assert "2 cycles, 1 hand-offs" in printed and "hand-off -> cycle 2" in printed
    s = load_survey(out)
    assert s.frames.n == N and s.fps == FPS
    assert len(s.cycles) == 2
    c = s.cycles[1]
    # the edges lie where the move's speed leaves its still level: within 1 s of the truth
    assert abs(c.handoff_first - HANDOFF[0]) <= FPS and abs(c.handoff_last - HANDOFF[1]) <= FPS
    assert s.cycles[0].last_frame == c.handoff_first - 1
    np.testing.assert_array_equal(s.frames.laser_on, laser_on(np.arange(N)))
    rec_yaml = yaml.safe_load((out / "survey_init.yaml").read_text())
    assert rec_yaml["sync"]["offset_frames"] == -Q_LATE  # it started 3 frames late
    assert rec_yaml["motion_sources"] == {
        "measurement": "image motion",
        "registration": "image motion",
    }
    # the frames are linked, the calibrations copied
    assert (out / "media" / "measurement").is_symlink()
    assert (out / "media" / "registration.yaml").read_bytes() == (
        rec.registration_calibration.read_bytes()
    )


def test_copy_media_and_a_boundaries_override(rec, tmp_path):
    b = tmp_path / "boundaries.yaml"
    b.write_text(
        yaml.safe_dump(
            {
                "cycles": [
                    {"first_frame": 0, "last_frame": 59},
                    {"first_s": 10.0, "last_s": 19.9, "handoff": {"first_s": 6.0, "last_s": 9.9}},
                ]
            }
        )
    )
    out = tmp_path / "survey"
    assert _init(rec, out, "--boundaries", str(b), "--copy-media") == 0
    s = load_survey(out)
    assert [(c.first_frame, c.last_frame, c.handoff_first, c.handoff_last) for c in s.cycles] == [
        (0, 59, -1, -1),
        (100, 199, 60, 99),
    ]
    assert not (out / "media" / "measurement").is_symlink()
    assert len(list((out / "media" / "measurement").iterdir())) == N


def test_an_existing_folder_needs_force(rec, tmp_path, capsys):
    out = tmp_path / "survey"
    out.mkdir()
    assert _init(rec, out) == 2
    assert "already exists" in capsys.readouterr().err


@pytest.fixture
def no_frames_read(monkeypatch):
    """Fail the test if a frame pass starts: the checks come first."""
    import tunnelgraph.survey_init.signals as sig

    def boom(*a, **k):
        raise AssertionError("frames were read before the inputs were checked")

    monkeypatch.setattr(sig, "camera_signals", boom)


def _err(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


def test_a_missing_media_path_is_named(rec, tmp_path, capsys, no_frames_read):
    args = rec.args(tmp_path / "s")
    args[args.index("--registration") + 1] = str(tmp_path / "nowhere")
    assert main(args) == 2
    assert str(tmp_path / "nowhere") in _err(capsys)


def test_an_unreadable_calibration_is_named(rec, tmp_path, capsys, no_frames_read):
    bad = tmp_path / "cal.yaml"
    bad.write_text("%YAML:1.0\n---\nmodel: opencv_fisheye\nimage_width: 96\n")
    args = rec.args(tmp_path / "s")
    args[args.index("--measurement-calibration") + 1] = str(bad)
    assert main(args) == 2
    err = _err(capsys)
    assert str(bad) in err and "image_height" in err


@pytest.mark.parametrize(
    "content, key",
    [
        ({"cycles": [{"first_frame": 0}]}, "cycles[0]"),
        ({"cycles": [{"first_frame": 0, "last_frame": 9, "first_s": 1.0}]}, "cycles[0]"),
        ({"cycles": [{"first_frame": 0, "last_frame": 9, "extra": 1}]}, "cycles[0].extra"),
        ({"cycles": []}, "cycles"),
        ({"cycles": [{"first_frame": 0, "last_frame": 500}]}, "cycles[0].last"),
        (
            {
                "cycles": [
                    {"first_frame": 0, "last_frame": 50},
                    {"first_frame": 40, "last_frame": 60},
                ]
            },
            "cycles[1].first",
        ),
        (
            {
                "cycles": [
                    {"first_frame": 0, "last_frame": 50},
                    {
                        "first_frame": 60,
                        "last_frame": 90,
                        "handoff": {"first_frame": 55, "last_frame": 70},
                    },
                ]
            },
            "cycles[1].handoff",
        ),
    ],
)
def test_a_malformed_boundaries_file_is_named(rec, tmp_path, capsys, no_frames_read, content, key):
    b = tmp_path / "b.yaml"
    b.write_text(yaml.safe_dump(content))
    assert _init(rec, tmp_path / "s", "--boundaries", str(b)) == 2
    err = _err(capsys)
    assert str(b) in err and key in err


def test_boundaries_that_are_not_yaml_are_named(rec, tmp_path, capsys, no_frames_read):
    b = tmp_path / "b.yaml"
    b.write_text("cycles: [first_frame: 0\n")
    assert _init(rec, tmp_path / "s", "--boundaries", str(b)) == 2
    err = _err(capsys)
    assert str(b) in err and "not valid YAML" in err


@pytest.mark.parametrize(
    "edit, key",
    [
        (lambda r: r["laser_plane"].update(normal=[0.0, 0.5, 0.5]), "laser_plane.normal"),
        (lambda r: r["landmarks"].update(dictionary="DICT_9X9_1"), "landmarks.dictionary"),
        (lambda r: r["extrinsics"]["bTp"].update(rpy_deg=[0, 0, 400]), "extrinsics.bTp"),
        (lambda r: r.pop("landmarks"), "landmarks"),
        (lambda r: r.update(lasr_plane={}), "lasr_plane"),
    ],
)
def test_a_bad_rig_file_is_named(rec, tmp_path, capsys, no_frames_read, edit, key):
    rig = rig_dict()
    edit(rig)
    p = tmp_path / "rig.yaml"
    p.write_text(yaml.safe_dump(rig))
    args = rec.args(tmp_path / "s")
    args[args.index("--rig") + 1] = str(p)
    assert main(args) == 2
    err = _err(capsys)
    assert str(p) in err and key in err


def test_image_folders_need_a_frame_rate(rec, tmp_path, capsys, no_frames_read):
    args = rec.args(tmp_path / "s")
    i = args.index("--fps")
    del args[i : i + 2]
    assert main(args) == 2
    assert "--fps" in _err(capsys)


def test_no_blink_is_named(tmp_path, capsys):
    r = make_recording(tmp_path / "rec", blink=False)
    assert main([*r.args(tmp_path / "s"), "-q"]) == 2
    err = _err(capsys)
    assert "no laser blink found" in err and str(r.measurement) in err


def test_no_handoff_is_named(tmp_path, capsys):
    r = make_recording(tmp_path / "rec", handoff=False)
    assert main([*r.args(tmp_path / "s"), "-q"]) == 2
    err = _err(capsys)
    assert "no hand-off found" in err and str(r.registration) in err and "--boundaries" in err
    assert not (tmp_path / "s").exists()


def test_a_log_too_short_for_the_frames_is_named(rec, tmp_path, capsys, no_frames_read):
    from tunnelgraph.io.tlog import TelemetryLog, tlog_bytes

    t = np.arange(0.0, 5.0, 0.1)  # 5 s of log for 20 s of frames
    z = np.zeros((t.size, 3))
    lg = TelemetryLog(1, 1.7e9, t, z, z, t, z, z, t, np.ones(t.size), t, t)
    p = tmp_path / "m.tlog"
    p.write_bytes(tlog_bytes(lg))
    assert _init(rec, tmp_path / "s", "--measurement-log", str(p)) == 2
    assert str(p) in _err(capsys)


def test_frames_of_the_wrong_size_are_named(rec, tmp_path, capsys, no_frames_read):
    d = tmp_path / "reg"
    shutil.copytree(rec.registration, d)
    import cv2

    first = sorted(d.iterdir())[0]
    cv2.imwrite(str(first), np.zeros((10, 10, 3), np.uint8))
    args = rec.args(tmp_path / "s")
    args[args.index("--registration") + 1] = str(d)
    assert main(args) == 2
    err = _err(capsys)
    assert str(d) in err and "10x10" in err


def test_the_cli_and_the_library_give_the_same_survey(rec, tmp_path):
    from tunnelgraph.config import SurveyInitConfig
    from tunnelgraph.survey_init.build import InitRequest, init_survey

    assert _init(rec, tmp_path / "cli") == 0
    req = InitRequest(
        media={"measurement": rec.measurement, "registration": rec.registration},
        calibration={
            "measurement": rec.measurement_calibration,
            "registration": rec.registration_calibration,
        },
        rig=rec.rig,
        out=tmp_path / "lib",
        fps=FPS,
    )
    res = init_survey(req, SurveyInitConfig())
    a, b = load_survey(tmp_path / "cli"), load_survey(tmp_path / "lib")
    assert a.cycles == b.cycles == res.segmentation.cycles
    for k in ("time", "cycle", "section", "handoff", "laser_on"):
        np.testing.assert_array_equal(getattr(a.frames, k), getattr(b.frames, k))


def test_survey_init_help(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["survey", "init", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "usage: tunnelgraph survey init" in out and "--boundaries" in out
