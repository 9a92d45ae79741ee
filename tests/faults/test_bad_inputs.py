"""The bad-input corpus of issue 16: every case must end in exit code 2 with one line on stderr
that names the offending file (and key, where there is one), no traceback, and nothing written
or destroyed (the test folder's files are byte-identical before and after).

Cases are built on copies of the committed sample survey (`datasets/sample_tiny`), its
front-end measurements and a `none` solve of them. Damage to measurements and results is
injected into the files (that is what is under test: the readers), never into a solver."""

from __future__ import annotations

import hashlib
import os
import shutil
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import annotated_types as at
import numpy as np
import pytest
import yaml
from pydantic import BaseModel

from tunnelgraph.cli import main
from tunnelgraph.config import Config

from conftest import SAMPLE

Build = Callable[[Path, "Fixtures"], tuple[list[str], list[str]]]  # -> (argv, must-name)


@dataclass(frozen=True)
class Fixtures:
    measured: Path  # a survey folder with front-end measurements (read-only: copy it)
    solved: Path  # a `none` result folder of it (read-only: copy it)


@dataclass(frozen=True)
class Case:
    id: str
    build: Build
    root_only: bool = False  # needs permission bits to bite (skipped when running as root)


CASES: list[Case] = []


def case(id: str, root_only: bool = False) -> Callable[[Build], Build]:
    def add(f: Build) -> Build:
        CASES.append(Case(id, f, root_only))
        return f

    return add


def write(path: Path, text: str | bytes) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text)
    return path


def good_config(tmp: Path, extra: str = "") -> Path:
    return write(tmp / "c.yaml", "frontend: {workers: 1}\n" + extra)


def frontend_argv(tmp: Path, root: Path) -> list[str]:
    return ["frontend", str(good_config(tmp)), "--survey", str(root)]


def survey_copy(tmp: Path, fx: Fixtures) -> Path:
    return Path(shutil.copytree(fx.measured, tmp / "survey"))


def raw_survey(tmp: Path) -> Path:
    """The sample survey without measurements (for the front-end verb)."""
    return Path(shutil.copytree(SAMPLE, tmp / "survey"))


# --- configs: every number of the config model, generated ------------------------------------


def _leaves(model: type[BaseModel], prefix: str = "") -> typing.Iterator[tuple[str, type, list]]:
    for name, f in model.model_fields.items():
        ann = f.annotation
        union = typing.get_origin(ann) in (typing.Union, types.UnionType)
        base = [a for a in (typing.get_args(ann) if union else (ann,)) if a is not type(None)]
        if len(base) == 1 and isinstance(base[0], type) and issubclass(base[0], BaseModel):
            yield from _leaves(base[0], f"{prefix}{name}.")
        elif len(base) == 1 and base[0] in (int, float):
            bounds = [m for m in f.metadata if isinstance(m, at.Gt | at.Ge | at.Lt | at.Le)]
            yield f"{prefix}{name}", base[0], bounds


def _violation(kind: type, bound: object) -> float:
    step = 1 if kind is int else 0.5
    if isinstance(bound, at.Gt):
        return bound.gt  # type: ignore[return-value]
    if isinstance(bound, at.Ge):
        return bound.ge - step  # type: ignore[operator]
    if isinstance(bound, at.Lt):
        return bound.lt  # type: ignore[return-value]
    return bound.le + step  # type: ignore[union-attr,operator]


def _nested(key: str, value: object) -> dict:
    out: object = value
    for part in reversed(key.split(".")):
        out = {part: out}
    return out  # type: ignore[return-value]


def _config_case(key: str, value: object) -> Build:
    def build(tmp: Path, fx: Fixtures) -> tuple[list[str], list[str]]:
        cfg = write(tmp / "bad.yaml", yaml.safe_dump(_nested(key, value)))
        return ["run", str(cfg), "--out", str(tmp / "out")], [str(cfg), key]

    return build


for _key, _kind, _bounds in _leaves(Config):
    CASES.append(Case(f"config:{_key}=text", _config_case(_key, "not a number")))
    if _kind is float:
        CASES.append(Case(f"config:{_key}=nan", _config_case(_key, float("nan"))))
    else:
        CASES.append(Case(f"config:{_key}=1.5", _config_case(_key, 1.5)))
    for _b in _bounds:
        _v = _violation(_kind, _b)
        CASES.append(Case(f"config:{_key}={_v}", _config_case(_key, _v)))


# --- configs: hand-written --------------------------------------------------------------------

BAD_YAML = {
    "unclosed-bracket": "simulation: [\n",
    "tab-indent": "simulation:\n\tseed: 3\n",
    "duplicate-top-key": "solve: {methods: [none]}\nsolve: {methods: [graph]}\n",
    "duplicate-nested-key": "simulation:\n  seed: 1\n  seed: 2\n",
    "top-level-list": "- 1\n- 2\n",
    "top-level-scalar": "42\n",
    "unknown-top-key": "simulaton: {seed: 1}\n",
    "unknown-nested-key": "simulation: {tunnel: {lenght: 10}}\n",
    "section-not-mapping": "simulation: 5\n",
    "python-tag": "simulation: !!python/object:os.system {}\n",
    "absurd-speed": "simulation: {flight: {mean_speed_mps: 1.0e-9}}\n",
    "absurd-points": "simulation: {laser: {points_per_ring: 1000000000}}\n",
    "absurd-length": "simulation: {tunnel: {length: 1.0e+300}}\n",
    "absurd-fps": "simulation: {measurement_camera: {fps: 1.0e+7}}\n",
    "absurd-render": "simulation: {render: {enabled: true}, measurement_camera: "
    "{width: 10000000, height: 10000000}}\n",
    "infinite-length": "simulation: {tunnel: {length: .inf}}\n",
    "infinite-pixel-noise": "simulation: {measurement_camera: {pixel_noise_px: .inf}}\n",
    "minus-infinite-offset": "simulation: {flight: {start_chainage_m: -.inf}}\n",
    "nan-seed": "simulation: {seed: .nan}\n",
    "negative-seed": "simulation: {seed: -1}\n",
    "unknown-method": "solve: {methods: [bogus]}\n",
    "unknown-dictionary": "simulation: {landmarks: {dictionary: DICT_9X9_1}}\n",
    "too-many-markers": "simulation: {tunnel: {length: 300}, landmarks: {per_cycle: 8}}\n",
    "bool-for-number": "simulation: {tunnel: {length: [1, 2]}}\n",
    "empty-methods-entry": "solve: {methods: [null]}\n",
    "survey-is-list": "survey: [a, b]\n",
}
for _name, _text in BAD_YAML.items():

    def _b(tmp: Path, fx: Fixtures, text: str = _text) -> tuple[list[str], list[str]]:
        cfg = write(tmp / "bad.yaml", text)
        return ["run", str(cfg), "--out", str(tmp / "out")], [str(cfg)]

    CASES.append(Case(f"yaml:{_name}", _b))


@case("config:not-utf8")
def _(tmp, fx):
    cfg = write(tmp / "bad.yaml", b"simulation: {seed: \xff\xfe}\n")
    return ["run", str(cfg), "--out", str(tmp / "out")], [str(cfg)]


@case("config:missing-file")
def _(tmp, fx):
    return ["run", str(tmp / "nope.yaml"), "--out", str(tmp / "out")], [str(tmp / "nope.yaml")]


@case("config:is-a-folder")
def _(tmp, fx):
    (tmp / "dir.yaml").mkdir()
    return ["run", str(tmp / "dir.yaml"), "--out", str(tmp / "out")], [str(tmp / "dir.yaml")]


@case("config:survey-missing")
def _(tmp, fx):
    cfg = good_config(tmp, f"survey: {tmp / 'nowhere'}\n")
    return ["run", str(cfg), "--out", str(tmp / "out")], [str(tmp / "nowhere")]


@case("config:survey-is-a-file")
def _(tmp, fx):
    write(tmp / "file", "x")
    cfg = good_config(tmp, f"survey: {tmp / 'file'}\n")
    return ["run", str(cfg), "--out", str(tmp / "out")], [str(tmp / "file")]


# --- file system ------------------------------------------------------------------------------


def _solve_argv(tmp: Path, fx: Fixtures) -> list[str]:
    return ["solve", str(good_config(tmp)), "--survey", str(survey_copy(tmp, fx))]


OUT_PROBLEMS: dict[str, Callable[[Path], Path]] = {
    "out-is-a-file": lambda tmp: write(tmp / "taken", "a file"),
    "out-under-a-file": lambda tmp: write(tmp / "taken", "a file") / "sub" / "out",
    "out-in-proc": lambda tmp: Path("/proc/tunnelgraph-test/out"),
    "out-dangling-link": lambda tmp: (tmp / "link").symlink_to(tmp / "gone") or tmp / "link",
}
VERB_ARGV: dict[str, Callable[[Path, Fixtures, Path], list[str]]] = {
    "run": lambda tmp, fx, out: ["run", str(good_config(tmp)), "--out", str(out)],
    "simulate": lambda tmp, fx, out: ["simulate", str(good_config(tmp)), "--out", str(out)],
    "solve": lambda tmp, fx, out: [
        *_solve_argv(tmp, fx),
        "--method",
        "none",
        "--out",
        str(out),
    ],
    "compare": lambda tmp, fx, out: [
        "compare",
        str(good_config(tmp)),
        "--survey",
        str(survey_copy(tmp, fx)),
        "--out",
        str(out),
    ],
}
for _verb, _argv in VERB_ARGV.items():
    for _prob, _make in OUT_PROBLEMS.items():
        if _verb == "simulate" and _prob == "out-is-a-file":
            continue  # `simulate` refuses any existing --out (covered by test_cli)

        def _b(tmp, fx, argv=_argv, make=_make):
            out = make(tmp)
            return argv(tmp, fx, out), [str(out)]

        CASES.append(Case(f"fs:{_verb}:{_prob}", _b))


@case("fs:run:out-read-only", root_only=True)
def _(tmp, fx):
    ro = tmp / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    return ["run", str(good_config(tmp)), "--out", str(ro / "out")], [str(ro / "out")]


@case("fs:frontend:frontend-folder-is-a-file")
def _(tmp, fx):
    root = raw_survey(tmp)
    write(root / "frontend", "a file")
    return frontend_argv(tmp, root), [str(root / "frontend")]


@case("fs:run:survey-frontend-is-a-file")
def _(tmp, fx):
    root = raw_survey(tmp)
    write(root / "frontend", "a file")
    cfg = good_config(tmp, f"survey: {root}\n")
    return ["run", str(cfg), "--out", str(tmp / "out")], [str(root / "frontend")]


@case("fs:evaluate:result-missing")
def _(tmp, fx):
    root = survey_copy(tmp, fx)
    argv = ["evaluate", str(good_config(tmp)), "--survey", str(root), "--result"]
    return [*argv, str(tmp / "nope")], [str(tmp / "nope")]


@case("fs:evaluate:result-is-a-file")
def _(tmp, fx):
    root = survey_copy(tmp, fx)
    f = write(tmp / "file", "x")
    return ["evaluate", str(good_config(tmp)), "--survey", str(root), "--result", str(f)], [str(f)]


def _survey_tail(verb: str, tmp: Path) -> list[str]:
    """The arguments after `--survey DIR` that make `verb` a complete command."""
    return {
        "frontend": [],
        "solve": ["--method", "none", "--out", str(tmp / "out")],
        "compare": ["--out", str(tmp / "out")],
        "evaluate": ["--result", str(tmp)],
    }[verb]


for _verb in ("frontend", "solve", "compare", "evaluate"):

    def _b(tmp, fx, verb=_verb):
        argv = [verb, str(good_config(tmp)), "--survey", str(tmp / "nope")]
        return [*argv, *_survey_tail(verb, tmp)], [str(tmp / "nope")]

    CASES.append(Case(f"fs:{_verb}:survey-missing", _b))

    def _f(tmp, fx, verb=_verb):
        f = write(tmp / "file", "x")
        argv = [verb, str(good_config(tmp)), "--survey", str(f)]
        return [*argv, *_survey_tail(verb, tmp)], [str(f)]

    CASES.append(Case(f"fs:{_verb}:survey-is-a-file", _f))


# --- survey manifests -------------------------------------------------------------------------


def _manifest_case(edit: Callable[[dict], object], key: str) -> Build:
    def build(tmp: Path, fx: Fixtures) -> tuple[list[str], list[str]]:
        root = raw_survey(tmp)
        m = yaml.safe_load((root / "survey.yaml").read_text())
        edit(m)
        write(root / "survey.yaml", yaml.safe_dump(m, sort_keys=False))
        return frontend_argv(tmp, root), [
            str(root / "survey.yaml"),
            key,
        ]

    return build


def _set(path: str, value: object) -> Callable[[dict], None]:
    def edit(m: dict) -> None:
        node = m
        parts = path.split(".")
        for p in parts[:-1]:
            node = node[int(p)] if isinstance(node, list) else node[p]
        last = parts[-1]
        if isinstance(node, list):
            node[int(last)] = value
        else:
            node[last] = value

    return edit


def _drop(path: str) -> Callable[[dict], None]:
    def edit(m: dict) -> None:
        node = m
        parts = path.split(".")
        for p in parts[:-1]:
            node = node[p]
        del node[parts[-1]]

    return edit


MANIFEST_EDITS: dict[str, tuple[Callable[[dict], object], str]] = {
    "format-version": (_set("format_version", 99), "format_version"),
    "units": (_set("units", {"length": "mm", "angle": "rad", "time": "s"}), "units"),
    "fps-missing": (_drop("fps"), "fps"),
    "fps-negative": (_set("fps", -30.0), "fps"),
    "fps-nan": (_set("fps", float("nan")), "fps"),
    "fps-text": (_set("fps", "thirty"), "fps"),
    "meas-camera-missing": (_drop("cameras.measurement"), "cameras.measurement"),
    "meas-fx-nan": (_set("cameras.measurement.fx", float("nan")), "cameras.measurement.fx"),
    "meas-fx-negative": (_set("cameras.measurement.fx", -1.0), "cameras.measurement.fx"),
    "meas-model": (_set("cameras.measurement.model", "pinhole"), "cameras.measurement.model"),
    "reg-width-text": (_set("cameras.registration.width", "wide"), "cameras.registration.width"),
    "reg-dist-short": (_set("cameras.registration.dist", [0.1]), "cameras.registration.dist"),
    "laser-normal-short": (_set("laser_plane.normal", [0.0, 1.0]), "laser_plane.normal"),
    "laser-offset-nan": (_set("laser_plane.offset", float("nan")), "laser_plane.offset"),
    "bTp-3x3": (_set("extrinsics.bTp", np.eye(3).tolist()), "extrinsics.bTp"),
    "bTq-nan": (_set("extrinsics.bTq", [[float("nan")] * 4] * 4), "extrinsics.bTq"),
    "cycles-empty": (_set("cycles", []), "cycles"),
    "cycles-not-list": (_set("cycles", {"a": 1}), "cycles"),
    "cycle-index": (_set("cycles.0.index", 5), "cycles[0].index"),
    "cycle-negative-first": (_set("cycles.0.first_frame", -3), "cycles[0].first_frame"),
    "cycle-last-before-first": (_set("cycles.0.last_frame", -1), "cycles[0].last_frame"),
    "cycle-overlap": (_set("cycles.1.first_frame", 50), "cycles[1].first_frame"),
    "cycle-beyond-frames": (_set("cycles.1.last_frame", 10**6), "cycles[1].last_frame"),
    "handoff-range": (_set("cycles.1.handoff_first", 5), "cycles[1].handoff_first"),
    "dictionary": (_set("landmarks.dictionary", "DICT_BOGUS"), "landmarks.dictionary"),
    "marker-size-zero": (_set("landmarks.marker_size", 0.0), "landmarks.marker_size"),
    "frames-file-missing": (_set("files.frames", "gone.npz"), "gone.npz"),
    "telemetry-file-missing": (
        _set("files.telemetry.measurement", "telemetry/gone.tlog"),
        "files.telemetry.measurement",
    ),
    "telemetry-unknown-uav": (_set("files.telemetry.third", "x.tlog"), "files.telemetry.third"),
    "clock-offset-text": (
        _set("telemetry_clock_offset_s.measurement", "soon"),
        "telemetry_clock_offset_s.measurement",
    ),
    "media-missing-folder": (
        _set("media", {"measurement": {"frames": "media/gone"}}),
        "media.measurement.frames",
    ),
    "media-unknown-camera": (_set("media", {"thermal": {"frames": "x"}}), "media.thermal"),
}
for _name, (_edit, _key) in MANIFEST_EDITS.items():
    CASES.append(Case(f"survey:{_name}", _manifest_case(_edit, _key)))


@case("survey:manifest-missing")
def _(tmp, fx):
    root = raw_survey(tmp)
    (root / "survey.yaml").unlink()
    return frontend_argv(tmp, root), [str(root / "survey.yaml")]


@case("survey:manifest-not-yaml")
def _(tmp, fx):
    root = raw_survey(tmp)
    write(root / "survey.yaml", "cycles: [\n")
    return frontend_argv(tmp, root), [str(root / "survey.yaml")]


@case("survey:manifest-duplicate-key")
def _(tmp, fx):
    root = raw_survey(tmp)
    text = (root / "survey.yaml").read_text()
    write(root / "survey.yaml", text + "fps: 25.0\n")
    return frontend_argv(tmp, root), [
        str(root / "survey.yaml"),
        "duplicate key 'fps'",
    ]


@case("survey:manifest-top-level-list")
def _(tmp, fx):
    root = raw_survey(tmp)
    write(root / "survey.yaml", "- a\n")
    return frontend_argv(tmp, root), [str(root / "survey.yaml")]


# --- frames.npz -------------------------------------------------------------------------------


def _npz_damage(path: Path, how: str | bytes | Callable[[dict], None]) -> None:
    """Damage an NPZ file: replace its bytes, truncate it, overwrite it with random bytes,
    delete it, or rewrite it with its arrays edited in place."""
    if isinstance(how, bytes):
        write(path, how)
    elif how == "truncate":
        write(path, path.read_bytes()[: path.stat().st_size // 2])
    elif how == "random":
        write(path, os.urandom(2048))
    elif how == "delete":
        path.unlink()
    else:
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files}
        how(arrays)  # type: ignore[operator]
        with path.open("wb") as f:
            np.savez(f, **arrays)


def _frames_case(edit: Callable[[dict], None] | bytes | str, key: str) -> Build:
    def build(tmp: Path, fx: Fixtures) -> tuple[list[str], list[str]]:
        root = raw_survey(tmp)
        path = root / "frames.npz"
        _npz_damage(path, edit)
        return frontend_argv(tmp, root), [str(path), key]

    return build


def _arr(name: str, fn: Callable[[np.ndarray], np.ndarray]) -> Callable[[dict], None]:
    def edit(a: dict) -> None:
        a[name] = fn(a[name])

    return edit


def _pop(name: str) -> Callable[[dict], None]:
    def edit(a: dict) -> None:
        del a[name]

    return edit


def _nan_at(x: np.ndarray) -> np.ndarray:
    x = x.astype(float if x.dtype.kind != "f" else x.dtype).copy()
    x.flat[len(x.flat) // 2] = np.nan
    return x


FRAME_EDITS: dict[str, tuple[Callable[[dict], None] | bytes | str, str]] = {
    "random-bytes": (os.urandom(4096), ""),
    "empty-file": (b"", ""),
    "text-file": (b"frames go here\n", ""),
    "truncated": ("truncate", ""),
    **{f"missing-{k}": (_pop(k), k) for k in ("time", "q_px", "q_offsets", "lm_corners")},
    "time-nan": (_arr("time", _nan_at), "time"),
    "q_px-nan": (_arr("q_px", _nan_at), "q_px"),
    "p_px-inf": (
        _arr("p_px", lambda x: np.where(np.arange(x.size).reshape(x.shape) == 3, np.inf, x)),
        "p_px",
    ),
    "time-not-increasing": (_arr("time", lambda t: t[::-1].copy()), "time"),
    "time-2d": (_arr("time", lambda t: t[:, None]), "time"),
    "time-text": (_arr("time", lambda t: t.astype(str)), "time"),
    "cycle-short": (_arr("cycle", lambda c: c[:-1]), "cycle"),
    "q_offsets-short": (_arr("q_offsets", lambda o: o[:-2]), "q_offsets"),
    "q_offsets-decreasing": (_arr("q_offsets", lambda o: o[::-1].copy()), "q_offsets"),
    "p_offsets-end": (_arr("p_offsets", lambda o: o + 1), "p_offsets"),
    "lm_corners-shape": (_arr("lm_corners", lambda c: c[:, :2]), "lm_corners"),
    "lm_frame-range": (_arr("lm_frame", lambda f: f + 10**6), "lm_frame"),
    "lm_id-negative": (_arr("lm_id", lambda i: i - 1000), "lm_id"),
    "handoff-flags": (_arr("handoff", lambda h: ~h), "handoff"),
    "no-frames": (
        lambda a: a.update(
            {
                k: v[:0]
                for k, v in a.items()
                if k in ("time", "cycle", "section", "handoff", "laser_on")
            }
        ),
        "time",
    ),
}
for _name, (_edit, _key) in FRAME_EDITS.items():
    CASES.append(Case(f"frames:{_name}", _frames_case(_edit, _key)))


# --- telemetry logs ---------------------------------------------------------------------------

LOG_DAMAGE: dict[str, Callable[[bytes], bytes]] = {
    "random": lambda b: os.urandom(len(b)),
    "empty": lambda b: b"",
    "first-100-bytes": lambda b: b[:100],
    "text": lambda b: b"this is not a MAVLink log\n" * 50,
    "zeros": lambda b: bytes(len(b)),
}
for _uav in ("measurement", "registration"):
    for _name, _damage in LOG_DAMAGE.items():

        def _b(tmp, fx, uav=_uav, damage=_damage):
            root = raw_survey(tmp)
            path = root / "telemetry" / f"{uav}.tlog"
            write(path, damage(path.read_bytes()))
            return frontend_argv(tmp, root), [str(path)]

        CASES.append(Case(f"tlog:{_uav}:{_name}", _b))


# --- measurements, results, ground truth ------------------------------------------------------


def _no_registration(a: dict) -> None:
    """Every frame's registration marked failed (fault injected into the measurements)."""
    ok = list(a["status_names"]).index("ok") if "status_names" in a else 0
    for p in ("raw", "stab"):
        if f"{p}_status" in a:
            s = a[f"{p}_status"].copy()
            s[s == ok] = (ok + 1) % max(2, len(a.get("status_names", [0, 1])))
            a[f"{p}_status"] = s


MEAS_DAMAGE: dict[str, tuple[str | Callable[[dict], None], str]] = {
    "truncated": ("truncate", ""),
    "random": ("random", ""),
    "deleted": ("delete", ""),
    "missing-raw_qTp": (_pop("raw_qTp"), "raw_qTp"),
    "no-registration": (_no_registration, "raw_status"),
}
for _name, (_how, _key) in MEAS_DAMAGE.items():
    for _verb in ("solve", "compare"):

        def _b(tmp, fx, how=_how, key=_key, verb=_verb):
            root = survey_copy(tmp, fx)
            path = root / "frontend" / "measurements.npz"
            _npz_damage(path, how)
            tail = ["--method", "graph"] if verb == "solve" else []
            argv = [verb, str(good_config(tmp)), "--survey", str(root), *tail]
            return [*argv, "--out", str(tmp / "out")], [str(path), key]

        CASES.append(Case(f"measurements:{_verb}:{_name}", _b))


RESULT_DAMAGE: dict[str, tuple[str, str | Callable[[dict], None] | bytes]] = {
    "poses-truncated": ("poses.npz", "truncate"),
    "poses-random": ("poses.npz", "random"),
    "poses-deleted": ("poses.npz", "delete"),
    "poses-nan": ("poses.npz", _arr("poses", _nan_at)),
    "poses-missing-frames": ("poses.npz", _pop("frames")),
    "solution-deleted": ("solution.yaml", "delete"),
    "solution-not-yaml": ("solution.yaml", b"method: [\n"),
    "solution-no-method": ("solution.yaml", b"joints: []\n"),
}
for _name, (_file, _how) in RESULT_DAMAGE.items():

    def _b(tmp, fx, file=_file, how=_how):
        root = survey_copy(tmp, fx)
        result = Path(shutil.copytree(fx.solved, tmp / "result"))
        path = result / file
        _npz_damage(path, how)
        argv = ["evaluate", str(good_config(tmp)), "--survey", str(root), "--result"]
        return [*argv, str(result)], [str(path)]

    CASES.append(Case(f"result:{_name}", _b))


for _name, _how in (("truncated", "truncate"), ("random", "random")):
    for _verb in ("solve", "evaluate"):

        def _b(tmp, fx, how=_how, verb=_verb):
            from tunnelgraph.io.survey import TRUTH_NPZ

            root = survey_copy(tmp, fx)
            path = root / TRUTH_NPZ
            _npz_damage(path, how)
            if verb == "solve":
                argv = ["solve", str(good_config(tmp)), "--survey", str(root), "--method"]
                return [*argv, "none", "--out", str(tmp / "out")], [str(path)]
            result = Path(shutil.copytree(fx.solved, tmp / "result"))
            argv = ["evaluate", str(good_config(tmp)), "--survey", str(root), "--result"]
            return [*argv, str(result)], [str(path)]

        CASES.append(Case(f"truth:{_verb}:{_name}", _b))


# --- deliverables (issue 19): control points, CRS, design profile; sections and diff ----------

CONTROL_ROWS = {
    "header": ("id,x,y,z\n1,0,0,0\n", "header"),
    "not-a-number": ("id,corner,x,y,z,sigma_m\n1,0,a,0,0,0.002\n", "line 2"),
    "bad-corner": ("id,corner,x,y,z,sigma_m\n1,7,0,0,0,0.002\n", "line 2"),
    "negative-sigma": ("id,corner,x,y,z,sigma_m\n1,0,0,0,0,-1\n", "line 2"),
    "nan": ("id,corner,x,y,z,sigma_m\n1,0,nan,0,0,0.002\n", "line 2"),
    "duplicate": ("id,corner,x,y,z,sigma_m\n1,0,0,0,0,0.002\n1,0,1,1,1,0.002\n", "line 3"),
}
for _name, (_text, _key) in CONTROL_ROWS.items():

    def _b(tmp, fx, text=_text, key=_key):
        cp = write(tmp / "control.csv", text)
        cfg = good_config(tmp, f"deliver: {{control: {{path: {cp}}}}}\n")
        return ["run", str(cfg), "--out", str(tmp / "out")], [str(cp), key]

    CASES.append(Case(f"deliver:control:{_name}", _b))


@case("deliver:control:missing-file")
def _(tmp, fx):
    cfg = good_config(tmp, f"deliver: {{control: {{path: {tmp / 'none.csv'}}}}}\n")
    argv = ["solve", str(cfg), "--survey", str(survey_copy(tmp, fx)), "--method", "none"]
    return [*argv, "--out", str(tmp / "o")], ["none.csv"]


@case("deliver:crs:unknown")
def _(tmp, fx):
    cp = write(tmp / "control.csv", "id,corner,x,y,z,sigma_m\n1,0,0,0,0,0.002\n")
    cfg = good_config(tmp, f"deliver: {{control: {{path: {cp}, crs: 'EPSG:999999'}}}}\n")
    return ["run", str(cfg), "--out", str(tmp / "out")], ["deliver.control.crs", "999999"]


@case("deliver:crs:without-control-points")
def _(tmp, fx):
    cfg = good_config(tmp, "deliver: {control: {crs: 'EPSG:25832'}}\n")
    return ["run", str(cfg), "--out", str(tmp / "out")], ["deliver.control.path"]


@case("deliver:design:profile-missing")
def _(tmp, fx):
    cfg = good_config(
        tmp, f"deliver: {{design: {{profile: {{kind: polyline, path: {tmp / 'p.txt'}}}}}}}\n"
    )
    return ["run", str(cfg), "--out", str(tmp / "out")], [str(tmp / "p.txt")]


@case("deliver:design:radius-too-small")
def _(tmp, fx):
    cfg = good_config(tmp, "deliver: {design: {radius: 5}}\n")
    return ["run", str(cfg), "--out", str(tmp / "out")], ["deliver.design"]


@case("deliver:sections:no-cloud")
def _(tmp, fx):
    res = Path(shutil.copytree(fx.solved, tmp / "res"))
    (res / "cloud.ply").unlink()
    return ["sections", str(res), "--at", "1"], ["cloud.ply"]


@case("deliver:sections:outside-the-survey")
def _(tmp, fx):
    res = Path(shutil.copytree(fx.solved, tmp / "res"))
    return ["sections", str(res), "--at", "1,500"], ["500"]


@case("deliver:sections:bad-chainages")
def _(tmp, fx):
    res = Path(shutil.copytree(fx.solved, tmp / "res"))
    return ["sections", str(res), "--at", "1,x"], ["--at"]


@case("deliver:sections:no-where")
def _(tmp, fx):
    res = Path(shutil.copytree(fx.solved, tmp / "res"))
    return ["sections", str(res)], ["--every"]


@case("deliver:diff:missing-result")
def _(tmp, fx):
    res = Path(shutil.copytree(fx.solved, tmp / "res"))
    return ["diff", str(res), str(tmp / "gone"), "--out", str(tmp / "o")], ["RESULT_B"]


# --- the test ---------------------------------------------------------------------------------


def snapshot(root: Path) -> dict[str, str]:
    """Every path under `root` with its content hash ('dir' for folders)."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if p.is_symlink():
            out[rel] = "link:" + os.readlink(p)
        elif p.is_dir():
            out[rel] = "dir"
        else:
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


@pytest.fixture(scope="module")
def fixtures(sample_measured, tmp_path_factory):
    solved = tmp_path_factory.mktemp("solved") / "none"
    cfg = tmp_path_factory.mktemp("cfg") / "c.yaml"
    cfg.write_text("frontend: {workers: 1}\n")
    argv = ["solve", str(cfg), "--survey", str(sample_measured), "--method", "none"]
    assert main([*argv, "--out", str(solved)]) == 0
    return Fixtures(sample_measured, solved)


def test_the_corpus_is_large_and_covers_every_kind_of_input():
    kinds = {c.id.split(":")[0] for c in CASES}
    assert len(CASES) >= 150
    assert {
        "config",
        "yaml",
        "fs",
        "survey",
        "frames",
        "tlog",
        "measurements",
        "result",
        "deliver",
    } <= kinds
    assert len({c.id for c in CASES}) == len(CASES)  # unique ids


@pytest.mark.parametrize("c", CASES, ids=[c.id for c in CASES])
def test_bad_input_is_one_clear_line_exit_2_and_nothing_written(c, tmp_path, fixtures, capsys):
    if c.root_only and os.geteuid() == 0:
        pytest.skip("root ignores permission bits")
    work = tmp_path / "w"
    work.mkdir()
    argv, names = c.build(work, fixtures)
    before = snapshot(work)
    capsys.readouterr()
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("tunnelgraph: error: "), err
    assert "Traceback" not in err
    for name in names:
        assert name in lines[0], (name, lines[0])
    assert snapshot(work) == before
