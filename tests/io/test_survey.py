"""Tests of the survey folder format (`tunnelgraph.io.survey`).

Every test starts from the simulated tiny survey (`tiny_sim`, built once per session): a round
trip through `write_survey` / `load_survey` / `load_truth` must be exact, and a corpus of
surveys with exactly one thing broken must each be rejected with a one-line SurveyFormatError
that names the file and the offending key.
"""

from __future__ import annotations

import dataclasses
import re
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from tunnelgraph.errors import SurveyFormatError
from tunnelgraph.io.atomic import write_npz_atomic
from tunnelgraph.io.survey import FRAMES, MANIFEST, load_survey, load_truth, write_survey
from tunnelgraph.records import Frames, Survey, Truth

# dtypes `load_survey` promises for every frames array (see the `Frames` annotations)
FRAME_DTYPES = {
    "time": np.float64,
    "cycle": np.int32,
    "section": np.int32,
    "handoff": np.bool_,
    "laser_on": np.bool_,
    "q_px": np.float32,
    "q_offsets": np.int64,
    "p_px": np.float32,
    "p_offsets": np.int64,
    "lm_frame": np.int32,
    "lm_id": np.int32,
    "lm_corners": np.float32,
}


def _write(root: Path, sim: Any, **kw: Any) -> Path:
    return write_survey(root, sim.survey, sim.truth, extra_files=sim.tlogs, **kw)


@pytest.fixture
def survey_dir(tmp_path: Path, tiny_sim: Any) -> Path:
    """A fresh, valid copy of the tiny survey on disk."""
    return _write(tmp_path / "s", tiny_sim)


# --- 1. round trip ----------------------------------------------------------------------------


def test_round_trip_frames_are_exact(survey_dir: Path, tiny_sim: Any) -> None:
    loaded = load_survey(survey_dir)
    want = tiny_sim.survey.frames.to_arrays()
    got = loaded.frames.to_arrays()
    assert set(got) == set(want) == set(FRAME_DTYPES)
    for name, arr in want.items():
        assert got[name].dtype == FRAME_DTYPES[name], name
        np.testing.assert_array_equal(got[name], arr, strict=True, err_msg=name)
    assert loaded.frames.p_points is None
    assert loaded.frames.n == tiny_sim.survey.frames.n == 301
    # the ragged accessors see the same rows
    for i in (0, 150, loaded.frames.n - 1):
        np.testing.assert_array_equal(loaded.frames.q_pixels(i), tiny_sim.survey.frames.q_pixels(i))
        np.testing.assert_array_equal(loaded.frames.p_pixels(i), tiny_sim.survey.frames.p_pixels(i))


def test_round_trip_fisheye_markers(survey_dir: Path, tiny_sim: Any) -> None:
    want = tiny_sim.survey.fisheye_markers
    got = load_survey(survey_dir).fisheye_markers
    assert want is not None and got is not None and len(got) == len(want) > 0
    np.testing.assert_array_equal(got.frame, want.frame)
    np.testing.assert_array_equal(got.id, want.id)
    # stored as float32 pixels
    np.testing.assert_allclose(got.corners, want.corners, atol=1e-3, rtol=0)


def test_round_trip_manifest_is_exact(survey_dir: Path, tiny_sim: Any) -> None:
    s: Survey = tiny_sim.survey
    loaded = load_survey(survey_dir)
    assert loaded.root == survey_dir
    assert loaded.name == s.name == "tiny"
    assert loaded.fps == s.fps
    # frozen dataclasses compare field by field; floats survive YAML exactly (repr round trip)
    assert loaded.measurement_camera == s.measurement_camera
    assert loaded.registration_camera == s.registration_camera
    assert type(loaded.measurement_camera) is type(s.measurement_camera)
    assert type(loaded.registration_camera) is type(s.registration_camera)
    assert loaded.laser == s.laser
    np.testing.assert_array_equal(loaded.bTp, s.bTp, strict=True)
    np.testing.assert_array_equal(loaded.bTq, s.bTq, strict=True)
    assert loaded.cycles == s.cycles
    assert len(loaded.cycles) == 2
    assert loaded.landmark_dictionary == s.landmark_dictionary
    assert loaded.landmark_size == s.landmark_size
    assert loaded.telemetry_clock_offset_s == s.telemetry_clock_offset_s


def test_round_trip_telemetry_files(survey_dir: Path, tiny_sim: Any) -> None:
    loaded = load_survey(survey_dir)
    assert set(loaded.telemetry) == {"measurement", "registration"}
    for name, path in loaded.telemetry.items():
        rel = f"telemetry/{name}.tlog"
        assert path == survey_dir / rel
        assert path.is_file()
        assert path.read_bytes() == tiny_sim.tlogs[rel]


def test_round_trip_truth_is_exact(survey_dir: Path, tiny_sim: Any) -> None:
    t: Truth = tiny_sim.truth
    got = load_truth(survey_dir)
    for name, arr in t.to_arrays().items():
        np.testing.assert_array_equal(getattr(got, name), arr, strict=True, err_msg=name)
    assert got.wTp.shape == got.wTq.shape == (tiny_sim.survey.frames.n, 4, 4)
    assert got.measurement_camera == t.measurement_camera
    assert got.registration_camera == t.registration_camera
    assert got.laser == t.laser
    assert got.profile_center == t.profile_center
    assert got.alignment_radius == t.alignment_radius
    assert got.alignment_grade == t.alignment_grade
    assert got.clock_offset_s == t.clock_offset_s
    assert got.tunnel_heading_rad == t.tunnel_heading_rad


def test_write_is_byte_deterministic(tmp_path: Path, tiny_sim: Any) -> None:
    a = _write(tmp_path / "a", tiny_sim)
    b = _write(tmp_path / "b", tiny_sim)
    files_a = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    assert files_a == files_b
    assert {str(p) for p in files_a} == {
        MANIFEST,
        FRAMES,
        "ground_truth/truth.npz",
        "ground_truth/truth.yaml",
        "telemetry/measurement.tlog",
        "telemetry/registration.tlog",
    }
    for rel in files_a:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel


def test_write_refuses_existing_folder_without_force(survey_dir: Path, tiny_sim: Any) -> None:
    (survey_dir / "stale.txt").write_text("left by an older run")
    with pytest.raises(SurveyFormatError, match="already exists") as exc:
        _write(survey_dir, tiny_sim)
    assert str(survey_dir) in str(exc.value)
    # nothing was touched and no temporary folder was left behind
    assert (survey_dir / "stale.txt").read_text() == "left by an older run"
    assert sorted(p.name for p in survey_dir.parent.iterdir()) == ["s"]


def test_write_force_replaces_folder(survey_dir: Path, tiny_sim: Any) -> None:
    (survey_dir / "stale.txt").write_text("left by an older run")
    renamed = dataclasses.replace(tiny_sim.survey, name="tiny-v2")
    out = write_survey(survey_dir, renamed, tiny_sim.truth, extra_files=tiny_sim.tlogs, force=True)
    assert out == survey_dir
    assert not (survey_dir / "stale.txt").exists()
    assert load_survey(survey_dir).name == "tiny-v2"
    # neither the temporary sibling (.s.XXXX) nor the backup (.s.old) is left in the parent
    assert sorted(p.name for p in survey_dir.parent.iterdir()) == ["s"]


def test_failed_forced_write_keeps_old_folder(survey_dir: Path, tiny_sim: Any) -> None:
    bad_frames = dataclasses.replace(tiny_sim.survey.frames, lm_id=np.array([None], dtype=object))
    bad = dataclasses.replace(tiny_sim.survey, name="broken", frames=bad_frames)
    with pytest.raises(TypeError, match="pickle"):
        write_survey(survey_dir, bad, tiny_sim.truth, extra_files=tiny_sim.tlogs, force=True)
    assert load_survey(survey_dir).name == "tiny"
    assert sorted(p.name for p in survey_dir.parent.iterdir()) == ["s"]


# --- 2. corpus of malformed surveys -----------------------------------------------------------

Mutation = Callable[[Path], None]


def _parts(key: str) -> list[str | int]:
    """'cycles[1].first_frame' -> ['cycles', 1, 'first_frame']."""
    return [int(p[1:-1]) if p.startswith("[") else p for p in re.findall(r"[^.\[\]]+|\[\d+\]", key)]


def _parent(data: Any, key: str) -> tuple[Any, str | int]:
    *path, last = _parts(key)
    for p in path:
        data = data[p]
    return data, last


def _edit_manifest(edit: Callable[[dict[str, Any]], None]) -> Mutation:
    def mutate(root: Path) -> None:
        path = root / MANIFEST
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
        edit(data)
        path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")

    return mutate


def yaml_set(key: str, value: Any) -> Mutation:
    """Set one manifest key (dotted, with [i] for list items) to `value`."""

    def edit(data: dict[str, Any]) -> None:
        node, last = _parent(data, key)
        old = node.get(last) if isinstance(node, dict) else node[last]  # new keys allowed
        assert old != value, f"mutation of {key} changes nothing"
        node[last] = value

    return _edit_manifest(edit)


def yaml_del(key: str) -> Mutation:
    """Remove one manifest key."""

    def edit(data: dict[str, Any]) -> None:
        node, last = _parent(data, key)
        del node[last]

    return _edit_manifest(edit)


def npz_edit(edit: Callable[[dict[str, np.ndarray]], None]) -> Mutation:
    """Load frames.npz, let `edit` change the dict of (copied) arrays, write it back."""

    def mutate(root: Path) -> None:
        path = root / FRAMES
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k].copy() for k in z.files}
        before = {k: v.copy() for k, v in arrays.items()}
        edit(arrays)
        assert set(arrays) != set(before) or any(
            arrays[k].dtype != before[k].dtype or not np.array_equal(arrays[k], before[k])
            for k in arrays
        ), "mutation of frames.npz changes nothing"
        write_npz_atomic(path, arrays)

    return mutate


def npz_set(name: str, fn: Callable[[np.ndarray], np.ndarray]) -> Mutation:
    """Replace one frames array by fn(array)."""

    def edit(arrays: dict[str, np.ndarray]) -> None:
        arrays[name] = fn(arrays[name])

    return npz_edit(edit)


def _with(a: np.ndarray, index: Any, value: Any) -> np.ndarray:
    a = a.copy()
    a[index] = value
    return a


def write_text(rel: str, text: str | bytes) -> Mutation:
    def mutate(root: Path) -> None:
        data = text.encode() if isinstance(text, str) else text
        (root / rel).write_bytes(data)

    return mutate


def remove(rel: str) -> Mutation:
    return lambda root: (root / rel).unlink()


def truncate(rel: str) -> Mutation:
    def mutate(root: Path) -> None:
        data = (root / rel).read_bytes()
        (root / rel).write_bytes(data[: len(data) // 2])

    return mutate


def _swap_offsets(o: np.ndarray) -> np.ndarray:
    """Make the offsets decrease somewhere while keeping first and last (and the length)."""
    o = o.copy()
    i = int(np.flatnonzero(np.diff(o) > 0)[10]) + 1  # o[i] > o[i - 1]
    o[i - 1], o[i] = o[i], o[i - 1]
    return o


def _npy_garbage(root: Path) -> None:
    """A valid zip whose `time.npy` member is not an .npy file."""
    path = root / FRAMES
    with zipfile.ZipFile(path) as zf:
        members = {name: zf.read(name) for name in zf.namelist()}
    assert "time.npy" in members
    members["time.npy"] = b"this is not\nan npy header\n"
    with zipfile.ZipFile(path, "w") as zf:
        for name, data in members.items():
            zf.writestr(name, data)


def _object_array(root: Path) -> None:
    """frames.npz with an object array that only loads with pickle (written by np.savez)."""
    path = root / FRAMES
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["lm_id"] = np.array([None] * arrays["lm_id"].shape[0], dtype=object)
    with open(path, "wb") as f:
        np.savez(f, **arrays)


M, F = MANIFEST, FRAMES
ROT_90_Z = [[0.0, -1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]

# (mutation, file named in the message, key named in the message): for whole-file faults the
# "key" is the fault itself. Tiny survey: 301 frames, cycles 1 = frames 0..119 and
# 2 = frames 180..300 with hand-off frames 120..179.
MALFORMED = [
    # manifest as a file
    pytest.param(remove(M), M, "file not found", id="manifest-missing"),
    pytest.param(
        write_text(M, "format_version: 1\ncameras: [unclosed\n  : {\n"),
        M,
        "not valid YAML",
        id="manifest-not-yaml",
    ),
    pytest.param(
        write_text(M, b"\xff\xfe\x00garbage\x80"), M, "cannot read", id="manifest-not-utf8"
    ),
    pytest.param(
        write_text(M, "- format_version: 1\n- fps: 30\n"),
        M,
        "top level",
        id="manifest-top-level-list",
    ),
    pytest.param(write_text(M, ""), M, "top level", id="manifest-empty"),
    # manifest header
    pytest.param(yaml_set("format_version", 2), M, "format_version", id="format-version-2"),
    pytest.param(yaml_set("format_version", "1"), M, "format_version", id="format-version-str"),
    pytest.param(yaml_set("units.length", "mm"), M, "units", id="units-mm"),
    pytest.param(yaml_del("units"), M, "units", id="units-missing"),
    pytest.param(yaml_set("fps", 0.0), M, "fps", id="fps-zero"),
    pytest.param(yaml_set("fps", "30"), M, "fps", id="fps-string"),
    # cameras
    pytest.param(
        yaml_del("cameras.measurement.cy"), M, "cameras.measurement.cy", id="camera-missing-cy"
    ),
    pytest.param(
        yaml_del("cameras.registration"),
        M,
        "cameras.registration.model",
        id="camera-missing-registration",
    ),
    pytest.param(
        yaml_set("cameras.registration.model", "opencv_fisheye"),
        M,
        "cameras.registration.model",
        id="camera-model-mismatch",
    ),
    pytest.param(
        yaml_set("cameras.measurement.fx", -174.6),
        M,
        "cameras.measurement.fx",
        id="camera-negative-fx",
    ),
    pytest.param(
        yaml_set("cameras.registration.fy", -405.2),
        M,
        "cameras.registration.fy",
        id="camera-negative-fy",
    ),
    pytest.param(
        yaml_set("cameras.measurement.height", 0),
        M,
        "cameras.measurement.height",
        id="camera-zero-height",
    ),
    pytest.param(
        yaml_set("cameras.measurement.width", 720.5),
        M,
        "cameras.measurement.width",
        id="camera-float-width",
    ),
    pytest.param(
        yaml_set("cameras.registration.cx", "centre"),
        M,
        "cameras.registration.cx",
        id="camera-nonnumeric-cx",
    ),
    pytest.param(
        yaml_set("cameras.measurement.cx", float("nan")),
        M,
        "cameras.measurement.cx",
        id="camera-nan-cx",
    ),
    pytest.param(
        yaml_set("cameras.registration.dist", [-0.09, 0.07, 0.0, 0.0]),
        M,
        "cameras.registration.dist",
        id="camera-dist-length-4",
    ),
    pytest.param(
        yaml_set("cameras.measurement.k", [0.012, -0.0025, 0.0, "x"]),
        M,
        "cameras.measurement.k",
        id="camera-k-nonnumeric",
    ),
    pytest.param(
        yaml_set("cameras.measurement.fov_deg", 400.0),
        M,
        "cameras.measurement.fov_deg",
        id="camera-fov-400",
    ),
    # laser plane, extrinsics, landmarks
    pytest.param(
        yaml_set("laser_plane.normal", [0.0, 0.0, 2.0]),
        M,
        "laser_plane.normal",
        id="laser-normal-not-unit",
    ),
    pytest.param(
        yaml_set("laser_plane.normal", [0.0, 1.0]),
        M,
        "laser_plane.normal",
        id="laser-normal-length-2",
    ),
    pytest.param(
        yaml_del("laser_plane.offset"), M, "laser_plane.offset", id="laser-offset-missing"
    ),
    pytest.param(
        yaml_set("extrinsics.bTp", [[2.0 * x for x in row[:3]] + row[3:] for row in ROT_90_Z]),
        M,
        "extrinsics.bTp",
        id="extrinsic-not-rotation",
    ),
    pytest.param(
        yaml_set(
            "extrinsics.bTq",
            [
                [1.0, 0.0, 0.0, 0.0],
                [0.0, -1.0, 0.0, 0.0],
                [0.0, 0.0, 1.0, 0.0],
                [0.0, 0.0, 0.0, 1.0],
            ],
        ),
        M,
        "extrinsics.bTq",
        id="extrinsic-reflection",
    ),
    pytest.param(yaml_set("extrinsics.bTq", ROT_90_Z[:3]), M, "extrinsics.bTq", id="extrinsic-3x4"),
    pytest.param(
        yaml_set("extrinsics.bTp", [row[:3] for row in ROT_90_Z[:3]] + [[0.0, 1.0]]),
        M,
        "extrinsics.bTp",
        id="extrinsic-ragged",
    ),
    pytest.param(
        yaml_set("extrinsics.bTp", ROT_90_Z[:3] + [[0.0, 0.0, 1.0, 1.0]]),
        M,
        "extrinsics.bTp",
        id="extrinsic-bad-last-row",
    ),
    pytest.param(
        yaml_set("landmarks.marker_size", -0.4),
        M,
        "landmarks.marker_size",
        id="marker-size-negative",
    ),
    pytest.param(
        yaml_set("landmarks.dictionary", 50),
        M,
        "landmarks.dictionary",
        id="marker-dictionary-not-str",
    ),
    pytest.param(
        yaml_set("landmarks.dictionary", "DICT_4X4_5O"),
        M,
        "landmarks.dictionary",
        id="marker-dictionary-unknown",
    ),
    # cycles
    pytest.param(yaml_set("cycles", []), M, "cycles", id="cycles-empty"),
    pytest.param(yaml_set("cycles", {"index": 1}), M, "cycles", id="cycles-not-list"),
    pytest.param(yaml_set("cycles[0].index", 2), M, "cycles[0].index", id="cycle-index-order"),
    pytest.param(
        yaml_del("cycles[1].handoff_first"),
        M,
        "cycles[1].handoff_first",
        id="cycle-missing-handoff-first",
    ),
    pytest.param(
        yaml_set("cycles[1].first_frame", 100), M, "cycles[1].first_frame", id="cycles-overlap"
    ),
    pytest.param(
        yaml_set("cycles[0].last_frame", 130.0), M, "cycles[0].last_frame", id="cycle-float-frame"
    ),
    pytest.param(
        yaml_set("cycles[0].last_frame", -5),
        M,
        "cycles[0].last_frame",
        id="cycle-last-before-first",
    ),
    pytest.param(
        yaml_set("cycles[0].first_frame", -1),
        M,
        "cycles[0].first_frame",
        id="cycle-negative-first",
    ),
    pytest.param(
        yaml_set("cycles[1].last_frame", 400),
        M,
        "cycles[1].last_frame",
        id="cycle-beyond-frames",
    ),
    pytest.param(
        yaml_set("cycles[1].handoff_last", 200),
        M,
        "cycles[1].handoff_last",
        id="handoff-overlaps-cycle",
    ),
    pytest.param(
        yaml_set("cycles[1].handoff_first", 190),
        M,
        "cycles[1].handoff_first",
        id="handoff-first-after-last",
    ),
    # files and telemetry
    pytest.param(
        remove("telemetry/measurement.tlog"),
        M,
        "files.telemetry.measurement",
        id="telemetry-file-missing",
    ),
    pytest.param(
        yaml_set("files.telemetry.gps", "telemetry/measurement.tlog"),
        M,
        "files.telemetry.gps",
        id="telemetry-unknown-uav",
    ),
    pytest.param(
        yaml_set("files.telemetry", ["telemetry/measurement.tlog"]),
        M,
        "files.telemetry",
        id="telemetry-not-mapping",
    ),
    pytest.param(yaml_del("files.frames"), M, "files.frames", id="frames-name-missing"),
    pytest.param(
        yaml_set("telemetry_clock_offset_s.measurement", "soon"),
        M,
        "telemetry_clock_offset_s.measurement",
        id="clock-offset-nonnumeric",
    ),
    # frames.npz as a file
    pytest.param(remove(F), F, "file not found", id="frames-missing"),
    pytest.param(
        write_text(F, b"PK\x03\x04 definitely not a zip archive"),
        F,
        "not a readable NPZ",
        id="frames-corrupt-bytes",
    ),
    pytest.param(truncate(F), F, "not a readable NPZ", id="frames-truncated"),
    pytest.param(
        _npy_garbage,
        F,
        "time",
        id="frames-member-not-npy",
    ),
    pytest.param(_object_array, F, "not a readable NPZ", id="frames-needs-pickle"),
    # frames.npz arrays
    pytest.param(npz_edit(lambda a: a.pop("lm_id")), F, "lm_id", id="array-missing"),
    pytest.param(
        npz_set("cycle", lambda a: a.astype(np.float64)), F, "cycle", id="cycle-float-dtype"
    ),
    pytest.param(
        npz_set("handoff", lambda a: a.astype(np.int8)), F, "handoff", id="handoff-int-dtype"
    ),
    pytest.param(
        npz_set("q_px", lambda a: np.column_stack([a, a[:, :1]])), F, "q_px", id="q-px-3-columns"
    ),
    pytest.param(
        npz_set("lm_corners", lambda a: a.reshape(-1, 8)), F, "lm_corners", id="lm-corners-flat"
    ),
    pytest.param(npz_set("q_px", lambda a: _with(a, (7, 1), np.nan)), F, "q_px", id="q-px-nan"),
    pytest.param(npz_set("p_px", lambda a: _with(a, (3, 0), np.inf)), F, "p_px", id="p-px-inf"),
    pytest.param(
        npz_set("time", lambda a: _with(a, 50, a[49])), F, "time", id="time-not-increasing"
    ),
    pytest.param(npz_set("time", lambda a: a[:0]), F, "time", id="time-empty"),
    pytest.param(npz_set("laser_on", lambda a: a[:-1]), F, "laser_on", id="laser-on-short"),
    pytest.param(
        npz_set("q_offsets", lambda a: _with(a, -1, a[-1] - 1)), F, "q_offsets", id="q-offsets-end"
    ),
    pytest.param(
        npz_set("p_offsets", lambda a: _with(a, 0, 1)), F, "p_offsets", id="p-offsets-start"
    ),
    pytest.param(npz_set("q_offsets", _swap_offsets), F, "q_offsets", id="q-offsets-decreasing"),
    pytest.param(npz_set("p_offsets", lambda a: a[:-1]), F, "p_offsets", id="p-offsets-length"),
    pytest.param(
        npz_edit(lambda a: a.__setitem__("p_points", np.zeros((5, 3), np.float32))),
        F,
        "p_points",
        id="p-points-wrong-length",
    ),
    pytest.param(
        npz_set("lm_frame", lambda a: _with(a, -1, 301)), F, "lm_frame", id="lm-frame-out-of-range"
    ),
    pytest.param(
        npz_set("lm_frame", lambda a: _with(a, 0, -1)), F, "lm_frame", id="lm-frame-negative"
    ),
    pytest.param(npz_set("lm_id", lambda a: a[:-1]), F, "lm_id", id="lm-id-short"),
    pytest.param(npz_set("lm_id", lambda a: _with(a, 3, -2)), F, "lm_id", id="lm-id-negative"),
    pytest.param(
        npz_set("cycle", lambda a: _with(a, 5, 2)), F, "cycle", id="cycle-label-inconsistent"
    ),
    pytest.param(
        npz_set("handoff", lambda a: _with(a, 200, True)), F, "cycle", id="handoff-inside-cycle"
    ),
    pytest.param(
        npz_set("handoff", lambda a: _with(a, 150, False)),
        F,
        "handoff",
        id="handoff-flag-outside-manifest-range",
    ),
    pytest.param(
        npz_set("section", lambda a: _with(a, 10, 99)), F, "section", id="section-numbering"
    ),
    pytest.param(
        npz_set("section", lambda a: _with(a, slice(180, 301), a[180:301] - 1)),
        F,
        "section",
        id="section-from-zero",
    ),
    # the measurement camera's landmark detections (optional, all or none)
    pytest.param(npz_edit(lambda z: z.pop("fm_id")), F, "fm_id", id="fisheye-markers-partial"),
    pytest.param(
        npz_set("fm_corners", lambda a: _with(a, (0, 0, 0), np.nan)),
        F,
        "fm_corners",
        id="fisheye-markers-nan",
    ),
    pytest.param(
        npz_set("fm_corners", lambda a: a[:, :3]), F, "fm_frame", id="fisheye-markers-shape"
    ),
    pytest.param(
        npz_set("fm_frame", lambda a: _with(a, 0, -1)), F, "fm_frame", id="fisheye-markers-frame"
    ),
    pytest.param(
        npz_set("fm_id", lambda a: _with(a, 0, -1)), F, "fm_id", id="fisheye-markers-negative-id"
    ),
]


@pytest.mark.parametrize(("mutate", "file", "key"), MALFORMED)
def test_malformed_survey_is_rejected(
    survey_dir: Path, mutate: Mutation, file: str, key: str
) -> None:
    load_survey(survey_dir)  # the unmutated copy is valid, so the mutation is what is caught
    mutate(survey_dir)
    with pytest.raises(SurveyFormatError) as exc:
        load_survey(survey_dir)
    msg = str(exc.value)
    assert str(survey_dir / file) in msg, msg
    assert key in msg, msg
    # 3. a one-line message for the CLI, with no traceback in it or chained behind it
    assert "\n" not in msg and "\r" not in msg, msg
    assert "Traceback" not in msg, msg
    assert exc.value.__cause__ is None
    assert exc.value.__context__ is None or exc.value.__suppress_context__


def test_corpus_is_large_and_distinct() -> None:
    ids = [p.id for p in MALFORMED]
    assert len(ids) == len(set(ids)) >= 20


def test_missing_folder_is_rejected(tmp_path: Path) -> None:
    with pytest.raises(SurveyFormatError, match="survey folder not found") as exc:
        load_survey(tmp_path / "nowhere")
    assert str(tmp_path / "nowhere") in str(exc.value)
    assert "\n" not in str(exc.value)


def test_frames_dataclass_lists_every_checked_array() -> None:
    names = {f.name for f in dataclasses.fields(Frames)}
    assert names == set(FRAME_DTYPES) | {"p_points"}


def test_the_survey_folder_gets_a_plain_mkdirs_permissions(
    survey_dir: Path, tmp_path: Path
) -> None:
    """The folder is built in a temporary sibling (mkdtemp: 0700) and renamed into place; it
    must end with the permissions a plain mkdir gives, so other users can read the survey."""
    plain = tmp_path / "plain"
    plain.mkdir()
    assert (survey_dir.stat().st_mode & 0o777) == (plain.stat().st_mode & 0o777)


def test_fisheye_markers_beyond_the_frames_are_left_out(survey_dir: Path, caplog: Any) -> None:
    def edit(z: dict[str, np.ndarray]) -> None:
        z["fm_frame"] = _with(z["fm_frame"], slice(0, 3), 301)

    before = load_survey(survey_dir).fisheye_markers
    npz_edit(edit)(survey_dir)
    with caplog.at_level("WARNING"):
        after = load_survey(survey_dir).fisheye_markers
    assert before is not None and after is not None and len(after) == len(before) - 3
    assert "3 fisheye marker detection(s) refer to frames beyond" in caplog.text
