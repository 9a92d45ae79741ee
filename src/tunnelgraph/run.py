"""`tunnelgraph run CONFIG --out DIR`: from a config to the report in one go.

Stages, each a call into `pipeline.py`:
1. survey: the config's `survey` folder, or simulate the config's `simulation` into DIR/survey;
2. front-end: SURVEY/frontend/measurements.npz;
3. solve (+ evaluate with ground truth, + exports) with every method of `solve.methods` into
   DIR/METHOD (poses NPZ/TUM/CSV, cloud PLY/LAS, metrics.json);
4. report: DIR/report/{report.html, summary.md, *.png}.

Re-running reuses a finished stage when its inputs are unchanged, and says so:
- simulate: its key (SHA-256 of the `simulation` section) is in DIR/stages.yaml;
- front-end: the survey's measurements are reused when they are newer than its frames and
  SURVEY/frontend/config.resolved.yaml holds this config's `frontend` section (whoever made
  them), otherwise recomputed;
- solve METHOD: its key covers the `solve` and `evaluation` sections and the size and mtime of
  the measurements and the ground truth it read.
A stage's key is removed from stages.yaml before the stage writes anything and written back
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
    return bool(_dump(old.frontend) == _dump(cfg.frontend))


def _no_progress(label: str, total: int) -> Callable[[int], None]:
    return lambda n: None


def run(
    cfg: Config,
    name: str,
    out: str | Path,
    force: bool = False,
    progress: Progress = _no_progress,
) -> RunResult:
    from .io.measurements import load_direction_windows
    from .pipeline import frontend_survey, has_truth, simulate_survey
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

    def save() -> None:
        write_text_atomic(stamps_path, yaml.safe_dump(stamps, sort_keys=True))

    def starting(stage: str) -> None:
        """Forget the stage's key before it writes anything (an interrupted stage must not
        look finished later), and the keys of every stage after it."""
        order = ["simulate", "frontend", "solve"]
        head = stage.split()[0]
        later = order[order.index(head) :]
        for k in list(stamps):
            if k == stage or (head != "solve" and k.split()[0] in later):
                del stamps[k]
        save()

    def done(stage: str, key: str) -> None:
        stamps[stage] = key
        save()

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
        result.stages.append(["survey", f"read {root}", "0.0"])
    else:
        root = out / "survey"
        k_sim = _key("simulate", _dump(cfg.simulation))
        if fresh("simulate", k_sim, (root / "survey.yaml").exists()):
            result.stages.append(["simulate", "reused", "0.0"])
        else:
            starting("simulate")
            n = int(plan_timeline(cfg.simulation).duration * cfg.simulation.measurement_camera.fps)
            simulate_survey(cfg, root, name, True, progress("simulate", n + 1))
            done("simulate", k_sim)
            result.stages.append(["simulate", "ran", f"{time.perf_counter() - t0:.1f}"])
    result.survey = root

    # 2. front-end: the measurements describe themselves (SURVEY/frontend/config.resolved.yaml),
    # so they are reused only when made with this front-end config from these survey files,
    # whichever run (or `tunnelgraph frontend`) made them
    t0 = time.perf_counter()
    meas = root / "frontend" / "measurements.npz"
    if not force and _frontend_matches(root, cfg):
        log.info("frontend: reusing the survey's measurements (same front-end config)")
        result.stages.append(["frontend", "reused", "0.0"])
    else:
        if meas.exists():
            log.info("frontend: replacing %s (other front-end config or inputs)", meas)
        starting("frontend")
        survey = load_survey(root)
        passes = 2 if cfg.frontend.stabilization.enabled else 1
        frontend_survey(cfg, survey, progress("frontend", survey.frames.n * passes))
        result.stages.append(["frontend", "ran", f"{time.perf_counter() - t0:.1f}"])
    k_in = _key(_fingerprint(meas), _fingerprint(root / "ground_truth" / "truth.npz"))

    # 3. solve, evaluate, export
    solve_cfg = cfg.solve.model_copy(update={"methods": ["none"]})  # methods do not matter
    advance = progress("solve", len(cfg.solve.methods))
    for method in cfg.solve.methods:
        t0 = time.perf_counter()
        folder = out / method
        k_m = _key(k_in, method, _dump(solve_cfg), _dump(cfg.evaluation))
        stage = f"solve {method}"
        if fresh(stage, k_m, (folder / "poses.npz").exists()):
            m_path = folder / "metrics.json"
            result.metrics[method] = json.loads(m_path.read_text()) if m_path.exists() else {}
            result.stages.append([stage, "reused", "0.0"])
        else:
            starting(stage)
            result.metrics[method] = solve_one(cfg, root, method, folder)
            done(stage, k_m)
            result.stages.append([stage, "ran", f"{time.perf_counter() - t0:.1f}"])
        advance(1)

    # 4. report (always rewritten: a few seconds)
    t0 = time.perf_counter()
    angles = {
        v: np.degrees(np.concatenate([w.angles for w in ws] + [np.zeros(0)]))
        for v, ws in load_direction_windows(root).items()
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
    from .compare import cell, checkpoint_stats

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
