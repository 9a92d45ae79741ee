"""`tunnelgraph run CONFIG --out DIR`: from a config to the report in one go.

Stages, each a call into `stages.py` (`run` reads as their list; `StageCache` keeps the
bookkeeping):
1. survey: the config's `survey` folder, or simulate the config's `simulation` into DIR/survey;
2. front-end: SURVEY/frontend/measurements.npz;
3. solve (+ evaluate with ground truth, + exports) with every method of `solve.methods` into
   DIR/METHOD (poses NPZ/TUM/CSV, cloud PLY/LAS, metrics.json);
4. report: DIR/report/{report.html, summary.md, *.png}.

Re-running reuses a finished stage when its inputs are unchanged and its outputs are intact, and
says so (and why not, when it recomputes):
- simulate: its key (SHA-256 of the `simulation` section) is in DIR/stages.yaml;
- front-end: the survey's measurements are reused when they are newer than its frames and
  SURVEY/frontend/config.resolved.yaml holds this config's `frontend` section (whoever made
  them), otherwise recomputed;
- solve METHOD: its key covers the `solve` and `evaluation` sections and the size and mtime of
  the measurements and the ground truth it read.
A finished stage records [size, SHA-256] of every file it wrote beside its key; a missing or
changed output means the stage is recomputed (the front-end's measurements, which
`tunnelgraph frontend` may also write, are checked by content: NPZ CRCs, YAML parses).
A stage's record is removed from stages.yaml before the stage writes anything and written back
when it succeeds, so an interrupted stage never looks finished. `force` recomputes every stage.
A failing stage raises; what earlier stages wrote stays (every file is atomic).
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from .config import Config, config_to_yaml
from .errors import SurveyFormatError, TunnelgraphError
from .io.atomic import check_output_dir, folder_lock, write_text_atomic
from .io.survey import TRUTH_NPZ
from .records import MethodResult, Survey

log = logging.getLogger(__name__)
STAGES = "stages.yaml"
Progress = Callable[[str, int], Callable[[int], None]]  # (label, total) -> advance(n)


@dataclass
class RunResult:
    survey: Path
    metrics: dict[str, dict[str, Any]] = field(default_factory=dict)
    stages: list[list[str]] = field(default_factory=list)  # [stage, ran|reused, seconds]
    report: Path | None = None


def _key(*parts: Any) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(json.dumps(p, sort_keys=True, default=str).encode())
    return h.hexdigest()[:16]


def _dump(model: Any) -> Any:
    return model.model_dump(mode="json")


# settings that change how a stage runs, never what it writes (same bytes whatever their value:
# fixed chunks, tested), left out when deciding whether a finished stage can be reused
EXECUTION_ONLY = {
    "simulation": ("workers",),
    "frontend": ("workers", "executor", "scheduler", "scheduler_timeout_s"),
}


def _result_settings(section: str, model: Any) -> Any:
    """A config section's dump without its execution-only keys (EXECUTION_ONLY)."""
    d = _dump(model)
    for k in EXECUTION_ONLY.get(section, ()):
        d.pop(k, None)
    return d


def _fingerprint(path: Path) -> list[int] | None:
    """(size, mtime ns) of a file, None when missing: changes whenever it is rewritten."""
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    return [st.st_size, st.st_mtime_ns]


def _frontend_matches(root: Path, cfg: Config) -> bool:
    """The survey's measurements exist, are newer than its frames and were made with this
    front-end config."""
    from .config import parse_config

    folder = root / "frontend"
    meas, used = folder / "measurements.npz", folder / "config.resolved.yaml"
    frames = _fingerprint(root / "frames.npz")
    mine = _fingerprint(meas)
    if mine is None or frames is None or not used.exists() or mine[1] < frames[1]:
        return False
    try:
        old = parse_config(yaml.safe_load(used.read_text()) or {}, str(used))
    except (TunnelgraphError, yaml.YAMLError, OSError):  # unreadable record: recompute
        return False
    return bool(
        _result_settings("frontend", old.frontend) == _result_settings("frontend", cfg.frontend)
    )


def _no_progress(label: str, total: int) -> Callable[[int], None]:
    return lambda n: None


def file_digest(path: Path) -> list[Any]:
    """[size, SHA-256] of a file: what a finished stage records of each output."""
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return [path.stat().st_size, h.hexdigest()]


def stage_outputs(folder: Path, skip: tuple[str, ...] = ()) -> list[Path]:
    """Every file under `folder` (sorted), without hidden files and the sub-folders `skip`."""
    return sorted(
        p
        for p in folder.rglob("*")
        if p.is_file()
        and not any(part.startswith(".") for part in p.relative_to(folder).parts)
        and p.relative_to(folder).parts[0] not in skip
    )


def measurements_intact(root: Path) -> str | None:
    """Why SURVEY/frontend cannot be reused as it is (a missing or damaged file), or None.
    The front-end folder may be written by `tunnelgraph frontend` as well as by `run`, so it
    is checked by content: every NPZ member's CRC and the YAML records parse."""
    import zipfile

    folder = root / "frontend"
    for name in ("measurements.npz", "summary.yaml", "config.resolved.yaml"):
        if not (folder / name).is_file():
            return f"{folder / name} is missing"
    try:
        with zipfile.ZipFile(folder / "measurements.npz") as zf:
            bad = zf.testzip()
    except (zipfile.BadZipFile, OSError, EOFError) as exc:
        return f"{folder / 'measurements.npz'} is damaged ({exc})"
    if bad is not None:
        return f"{folder / 'measurements.npz'}: {bad} is damaged (CRC)"
    try:
        yaml.safe_load((folder / "summary.yaml").read_text())
    except (yaml.YAMLError, OSError, UnicodeDecodeError):
        return f"{folder / 'summary.yaml'} is damaged"
    return None


class StageCache:
    """What the finished stages of a run folder were made from and what they wrote
    (OUT/stages.yaml): per stage its key and [size, SHA-256] of every output file.

    A stage is reused only when its key matches and every recorded output is still there
    with the same bytes; otherwise it is recomputed, with a log line saying why. A stage's
    record is removed before the stage writes anything and written back when it succeeds, so
    an interrupted stage never looks finished; starting a stage also forgets the stages after
    it (a new survey invalidates its measurements and solves)."""

    ORDER = ("simulate", "frontend", "solve")

    def __init__(self, out: Path, force: bool) -> None:
        self.out, self.path, self.force = out, out / STAGES, force
        self.stamps: dict[str, Any] = {}
        if self.path.exists() and not force:
            try:
                stamps = yaml.safe_load(self.path.read_text()) or {}
            except (yaml.YAMLError, UnicodeDecodeError):
                log.info("%s: unreadable, every stage is recomputed", self.path)
                stamps = {}
            if isinstance(stamps, dict):
                self.stamps = {k: v for k, v in stamps.items() if isinstance(v, dict)}

    def _save(self) -> None:
        write_text_atomic(self.path, yaml.safe_dump(self.stamps, sort_keys=True))

    def fresh(self, stage: str, key: str) -> bool:
        """The stage finished with this key and its outputs are as it wrote them."""
        rec = self.stamps.get(stage)
        if self.force or rec is None or rec.get("key") != key:
            return False
        outputs = rec.get("outputs")
        if not isinstance(outputs, dict) or not outputs:
            return False
        for name, want in sorted(outputs.items()):
            path = self.out / name
            why = None
            if not path.is_file():
                why = "is missing"
            elif path.stat().st_size != want[0] or file_digest(path) != list(want):
                why = "changed since the stage wrote it"
            if why:
                log.info("%s: recomputing, %s %s", stage, path, why)
                return False
        log.info("%s: reusing the finished stage (same inputs; --force recomputes)", stage)
        return True

    def starting(self, stage: str) -> None:
        head = stage.split()[0]
        later = self.ORDER[self.ORDER.index(head) :]
        for k in list(self.stamps):
            if k == stage or (head != "solve" and k.split()[0] in later):
                del self.stamps[k]
        self._save()

    def done(self, stage: str, key: str, outputs: list[Path]) -> None:
        files = {p.relative_to(self.out).as_posix(): file_digest(p) for p in outputs}
        self.stamps[stage] = {"key": key, "outputs": files}
        self._save()


def run(
    cfg: Config,
    name: str,
    out: str | Path,
    force: bool = False,
    progress: Progress = _no_progress,
    config_path: Path | None = None,
) -> RunResult:
    """Config to report: survey, front-end, solve every method, report (module doc)."""
    from .stages import check_deliver_inputs

    out = Path(out)
    check_output_dir(out, "--out")
    check_deliver_inputs(cfg)
    given = None  # a config's own survey: read (and so checked) before anything is written
    if cfg.survey is not None:
        from .io.survey import load_survey

        given = load_survey(cfg.survey)
    with folder_lock(out, "the run folder"):
        cache = StageCache(out, force)
        result = RunResult(out / "survey")
        root = _survey_stage(cfg, name, out, cache, result, progress)
        _frontend_stage(cfg, root, cache, result, progress, force, given)
        results = _solve_stage(cfg, root, out, cache, result, progress, given)
        _report_stage(cfg, root, out, results, result, config_path)
    return result


def _survey_stage(
    cfg: Config, name: str, out: Path, cache: StageCache, result: RunResult, progress: Progress
) -> Path:
    """1. The config's survey folder, or the simulated one in OUT/survey."""
    from .sim.simulate import plan_timeline
    from .stages import simulate_survey

    t0 = time.perf_counter()
    if cfg.survey is not None:
        root = Path(cfg.survey)
        manifest = root / "survey.yaml"
        if not manifest.exists():
            raise SurveyFormatError(f"{manifest}: survey: no survey folder there")
        result.stages.append(["survey", f"read {root}", "0.0"])
    else:
        root = out / "survey"
        k_sim = _key("simulate", _result_settings("simulation", cfg.simulation))
        if cache.fresh("simulate", k_sim):
            result.stages.append(["simulate", "reused", "0.0"])
        else:
            cache.starting("simulate")
            n = int(plan_timeline(cfg.simulation).duration * cfg.simulation.measurement_camera.fps)
            simulate_survey(cfg, root, name, True, progress("simulate", n + 1))
            cache.done("simulate", k_sim, stage_outputs(root, skip=("frontend",)))
            result.stages.append(["simulate", "ran", f"{time.perf_counter() - t0:.1f}"])
    result.survey = root
    return root


def _frontend_stage(
    cfg: Config,
    root: Path,
    cache: StageCache,
    result: RunResult,
    progress: Progress,
    force: bool,
    given: Survey | None = None,
) -> None:
    """2. The front-end (on `given`, the survey already read from `root`, when there is one).
    The measurements describe themselves
    (SURVEY/frontend/config.resolved.yaml), so they are reused only when made with this
    front-end config from these survey files, whichever run (or `tunnelgraph frontend`) made
    them."""
    from .io.survey import load_survey
    from .stages import frontend_survey

    t0 = time.perf_counter()
    meas = root / "frontend" / "measurements.npz"
    damage = measurements_intact(root) if meas.exists() else None
    if damage:
        log.info("frontend: recomputing, %s", damage)
    elif not force and _frontend_matches(root, cfg):
        log.info("frontend: reusing the survey's measurements (same front-end config)")
        result.stages.append(["frontend", "reused", "0.0"])
        return
    elif meas.exists():
        log.info("frontend: replacing %s (other front-end config or inputs)", meas)
    # checked here as well as in `frontend_survey`: a failure must precede the stage record
    check_output_dir(root / "frontend", "the survey's front-end folder")
    cache.starting("frontend")
    survey = given if given is not None else load_survey(root)
    passes = 2 if cfg.frontend.stabilization.enabled else 1
    frontend_survey(cfg, survey, progress("frontend", survey.frames.n * passes))
    result.stages.append(["frontend", "ran", f"{time.perf_counter() - t0:.1f}"])


def _solve_stage(
    cfg: Config,
    root: Path,
    out: Path,
    cache: StageCache,
    result: RunResult,
    progress: Progress,
    given: Survey | None = None,
) -> list[MethodResult]:
    """3. Solve, evaluate and export every method into OUT/METHOD; the survey's inputs are
    loaded once (the survey itself not again when `given`), and only when a method must be
    solved."""
    from .report.html import read_method
    from .stages import SurveyInputs, load_inputs, solve_survey

    k_in = _key(
        _fingerprint(root / "frontend" / "measurements.npz"), _fingerprint(root / TRUTH_NPZ)
    )
    solve_cfg = cfg.solve.model_copy(update={"methods": ["none"]})  # methods do not matter
    advance = progress("solve", len(cfg.solve.methods))
    inputs: SurveyInputs | None = None
    results = []
    for method in cfg.solve.methods:
        t0 = time.perf_counter()
        folder = out / method
        k_m = _key(k_in, method, _dump(solve_cfg), _dump(cfg.evaluation))
        stage = f"solve {method}"
        if cache.fresh(stage, k_m):
            r = read_method(folder, method)
            result.stages.append([stage, "reused", "0.0"])
        else:
            cache.starting(stage)
            inputs = inputs or load_inputs(root, given)
            r = solve_survey(cfg, inputs, method, folder)
            cache.done(stage, k_m, stage_outputs(folder))
            result.stages.append([stage, "ran", f"{time.perf_counter() - t0:.1f}"])
        result.metrics[method] = r.metrics or {}
        results.append(r)
        advance(1)
    return results


def deliverable_sections(out: Path, methods: list[str]) -> list[tuple[str, bytes | None, str]]:
    """The report's deliverables: per method, the tunnel frame found and, where analysed, the
    developed map of the lining against its design with its local deformations and
    clearance violations (read from OUT/METHOD/)."""
    import html as _html

    import yaml

    out_sections: list[tuple[str, bytes | None, str]] = []
    for m in methods:
        folder = out / m
        tfp = folder / "tunnel_frame.yaml"
        if not tfp.exists():
            continue
        tf = yaml.safe_load(tfp.read_text())
        al = tf["alignment"]
        radius = "straight" if al["radius_m"] is None else f"{al['radius_m']:.0f} m"
        text = (
            f"Exports in the {_html.escape(str(tf['exports']))} frame; alignment fitted to the "
            f"{_html.escape(str(tf['fit']))}: radius {radius}, grade {100 * al['grade']:.2f} %"
            f"; up from {_html.escape(str(tf['up_source']))}"
        )
        if tf.get("design_fit_rms_m") is not None:
            text += f"; design fit RMS {1e3 * tf['design_fit_rms_m']:.1f} mm"
        dfm = folder / "deformation"
        png = None
        if (dfm / "deviation_map.png").exists():
            png = (dfm / "deviation_map.png").read_bytes()
            doc = yaml.safe_load((dfm / "deformation.yaml").read_text())
            text += (
                f". Deviation from the design: RMS {doc['deviation_rms_mm']:.1f} mm, 95 % "
                f"within {doc['deviation_p95_mm']:.1f} mm; local map noise "
                f"{doc['noise_mm']:.1f} mm; {doc['anomalies']} local deformation(s) beyond "
                f"{doc['threshold_mm']:.0f} mm, {doc['violations']} clearance violation(s) "
                f"beyond {doc['tolerance_mm']:.0f} mm."
            )
            rows = (dfm / "anomalies.csv").read_text().strip().splitlines()
            if len(rows) > 1:
                head = "".join(f"<th>{_html.escape(h)}</th>" for h in rows[0].split(","))
                body = "".join(
                    "<tr>" + "".join(f"<td>{_html.escape(c)}</td>" for c in r.split(",")) + "</tr>"
                    for r in rows[1:21]
                )
                text += f"<table><tr>{head}</tr>{body}</table>"
        out_sections.append((f"{m}: the tunnel frame and the lining", png, text))
    return out_sections


def _report_stage(
    cfg: Config,
    root: Path,
    out: Path,
    results: list[MethodResult],
    result: RunResult,
    config_path: Path | None = None,
) -> None:
    """4. The report (always rewritten: a few seconds)."""
    from .io.measurements import load_direction_windows
    from .report.html import write_report

    t0 = time.perf_counter()
    angles = {
        v: np.degrees(np.concatenate([w.angles for w in ws] + [np.zeros(0)]))
        for v, ws in load_direction_windows(root).items()
    }
    if not (root / TRUTH_NPZ).exists():
        log.info("report: no ground truth, so no errors to show; poses and clouds only")
    result.stages.append(["report", "ran", ""])
    result.report = write_report(
        out,
        results,
        config_to_yaml(cfg),
        angles,
        result.stages,
        survey=root,
        config_path=config_path,
        extra_sections=deliverable_sections(out, [r.name for r in results]),
    )
    result.stages[-1][2] = f"{time.perf_counter() - t0:.1f}"


def summary_table(result: RunResult) -> str:
    """The terminal summary: checkpoint error per axis per method and the solve time."""
    from .evaluation.tables import cell, checkpoint_stats

    lines = [
        f"{'method':<12} {'lateral mm':>14} {'vertical mm':>14} {'axial mm':>14} {'solve s':>8}"
    ]
    for method, m in result.metrics.items():
        if not m:
            lines.append(f"{method:<12} {'(no ground truth)':>44}")
            continue
        cells = [cell(*v) for v in checkpoint_stats(m).values()]
        secs = m.get("solve_seconds")
        lines.append(
            f"{method:<12} {cells[0]:>14} {cells[1]:>14} {cells[2]:>14} "
            f"{'' if secs is None else f'{secs:.2f}':>8}"
        )
    if result.report is not None:
        lines.append(f"report: {result.report}")
    return "\n".join(lines) + "\n"
