"""`tunnelgraph run CONFIG --out DIR`: from a config to the report in one go.

Stages, each a call into `pipeline.py`:
1. survey: the config's `survey` folder, or simulate the config's `simulation` into DIR/survey;
2. front-end: SURVEY/frontend/measurements.npz;
3. solve (+ evaluate with ground truth, + exports) with every method of `solve.methods` into
   DIR/METHOD (poses NPZ/TUM/CSV, cloud PLY/LAS, metrics.json);
4. report: DIR/report/{report.html, summary.md, *.png}.

Re-running with the same config reuses a finished stage when its inputs are unchanged: each
stage's key (SHA-256 of the config sections it reads and of the keys of the stages it depends
on) is kept in DIR/stages.yaml, written after the stage succeeds. `force` recomputes every
stage. A failing stage raises; what earlier stages wrote stays (every file is atomic).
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
from .errors import SurveyFormatError
from .io.atomic import write_text_atomic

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


def _no_progress(label: str, total: int) -> Callable[[int], None]:
    return lambda n: None


def run(
    cfg: Config,
    name: str,
    out: str | Path,
    force: bool = False,
    progress: Progress = _no_progress,
) -> RunResult:
    from .pipeline import frontend_survey, has_truth, load_solve_input, simulate_survey
    from .pipeline import solve_survey as solve_one
    from .report import write_report
    from .simulate import plan_timeline
    from .survey import load_survey

    out = Path(out)
    stamps_path = out / STAGES
    stamps: dict[str, str] = {}
    if stamps_path.exists() and not force:
        try:
            stamps = dict(yaml.safe_load(stamps_path.read_text()) or {})
        except yaml.YAMLError as exc:
            raise SurveyFormatError(f"{stamps_path}: not YAML ({exc}); use --force") from None
    result = RunResult(out / "survey")

    def done(stage: str, key: str) -> None:
        stamps[stage] = key
        write_text_atomic(stamps_path, yaml.safe_dump(stamps, sort_keys=True))

    def fresh(stage: str, key: str, exists: bool) -> bool:
        ok = exists and not force and stamps.get(stage) == key
        if ok:
            log.info("%s: reusing the finished stage (same inputs; --force recomputes)", stage)
        return ok

    # 1. survey
    t0 = time.perf_counter()
    if cfg.survey is not None:
        root = Path(cfg.survey)
        manifest = root / "survey.yaml"
        if not manifest.exists():
            raise SurveyFormatError(f"{manifest}: survey: no survey folder there")
        k_survey = _key("read", manifest.read_text())
        result.stages.append(["survey", f"read {root}", "0.0"])
    else:
        root = out / "survey"
        k_survey = _key("simulate", _dump(cfg.simulation))
        if fresh("simulate", k_survey, (root / "survey.yaml").exists()):
            result.stages.append(["simulate", "reused", "0.0"])
        else:
            n = int(plan_timeline(cfg.simulation).duration * cfg.simulation.measurement_camera.fps)
            simulate_survey(cfg, root, name, True, progress("simulate", n + 1))
            done("simulate", k_survey)
            result.stages.append(["simulate", "ran", f"{time.perf_counter() - t0:.1f}"])
    result.survey = root

    # 2. front-end
    t0 = time.perf_counter()
    k_fe = _key(k_survey, _dump(cfg.frontend))
    meas = root / "frontend" / "measurements.npz"
    if fresh("frontend", k_fe, meas.exists()):
        result.stages.append(["frontend", "reused", "0.0"])
    else:
        survey = load_survey(root)
        passes = 2 if cfg.frontend.stabilization.enabled else 1
        frontend_survey(cfg, survey, progress("frontend", survey.frames.n * passes))
        done("frontend", k_fe)
        result.stages.append(["frontend", "ran", f"{time.perf_counter() - t0:.1f}"])

    # 3. solve, evaluate, export
    solve_cfg = cfg.solve.model_copy(update={"methods": ["none"]})  # methods do not matter
    advance = progress("solve", len(cfg.solve.methods))
    for method in cfg.solve.methods:
        t0 = time.perf_counter()
        folder = out / method
        k_m = _key(k_fe, method, _dump(solve_cfg), _dump(cfg.evaluation))
        stage = f"solve {method}"
        if fresh(stage, k_m, (folder / "poses.npz").exists()):
            m_path = folder / "metrics.json"
            if m_path.exists():
                result.metrics[method] = json.loads(m_path.read_text())
            result.stages.append([stage, "reused", "0.0"])
        else:
            result.metrics[method] = solve_one(cfg, root, method, folder)
            done(stage, k_m)
            result.stages.append([stage, "ran", f"{time.perf_counter() - t0:.1f}"])
        advance(1)

    # 4. report (always rewritten: a few seconds)
    t0 = time.perf_counter()
    data = load_solve_input(load_survey(root))
    angles = {
        v: np.degrees(np.concatenate([w.angles for w in ws] + [np.zeros(0)]))
        for v, ws in data.windows.items()
    }
    if not has_truth(root):
        log.info("report: no ground truth, so no errors to show; poses and clouds only")
    result.stages.append(["report", "ran", ""])
    result.report = write_report(
        out, list(cfg.solve.methods), config_to_yaml(cfg), angles, result.stages
    )
    result.stages[-1][2] = f"{time.perf_counter() - t0:.1f}"
    return result


def summary_table(result: RunResult) -> str:
    """The terminal summary: checkpoint error per axis per method and the solve time."""
    lines = [
        f"{'method':<12} {'lateral mm':>14} {'vertical mm':>14} {'axial mm':>14} {'solve s':>8}"
    ]
    for method, m in result.metrics.items():
        if not m:
            lines.append(f"{method:<12} {'(no ground truth)':>44}")
            continue
        ck = m["checkpoint_error_mm"]
        cells = [
            f"{ck[a]['mean']:.0f} ± {ck[a]['std']:.0f}" if ck[a]["mean"] is not None else "—"
            for a in ("lateral", "vertical", "axial")
        ]
        secs = m.get("solve_seconds")
        lines.append(
            f"{method:<12} {cells[0]:>14} {cells[1]:>14} {cells[2]:>14} "
            f"{'' if secs is None else f'{secs:.2f}':>8}"
        )
    if result.report is not None:
        lines.append(f"report: {result.report}")
    return "\n".join(lines) + "\n"
