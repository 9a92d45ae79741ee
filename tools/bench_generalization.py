"""Out-of-sample evaluation protocol (issue 14, item 6): every method on conditions the defaults
were not chosen on, reported on fresh seeds.

    .venv/bin/python tools/bench_generalization.py [--seeds 101-108] [--cases straight,...]
        [--work runs/bench_generalization] [--out FILE.md] [--jobs 2] [--reuse]
        [--length 8] [--fps 15] [--tuning] [--quick] [--from-json FILE.json] [--budget]

--budget runs the residual-error budget's cases instead (`budget_cases`: the straight survey
with, without and with one group of the simulator's residual errors), a diagnosis for the
tuning set: `--budget --tuning`.

Protocol
- Tuning set: seeds 7, 8, 9 of configs/sim/paper_model_tunnel.yaml. Defaults (solver sigmas,
  factor families, strides, front-end settings) may be chosen on these seeds only.
- Report set: fresh seeds that were never used for a decision, by default 101-108 (8 seeds).
  The tool refuses to report any of seeds 7-9 unless --tuning is given; --tuning runs exactly
  seeds 7, 8, 9 and labels the table "tuning set" (in-sample, not a result).
- Cases: each case is a dict of overrides merged into the paper config's `simulation` section
  (and, for the two sigma cases, into `solve.graph`):
  straight (the paper config as is); curve_R{150,300,600}_{left,right}
  (`tunnel.alignment.radius` = +-R, positive turns left); grade_3pct (`tunnel.alignment.grade`
  0.03); circular_6m (6 m circular bored tunnel, both UAVs at the circle's centre height);
  maoliling (the 16.3 m x 10.2 m Maoliling design profile, registration standoff, heights and
  landmark placement fitted to its width: see the case's description); harsh_flying (2x the
  registration UAV's hover drift and 2x the measurement UAV's wander); one_landmark
  (`landmarks.per_cycle` 1: the sequential method's stabilisation then has no landmark pair);
  sigmas_x0.5 and sigmas_x2 (the straight survey re-solved with every `sigma` field of every
  model of `solve.graph` multiplied by 0.5 / 2, the list derived from the config model).
- Methods: the config's `solve.methods` (none, sequential, graph) on every case.
- Cost: the whole default table must finish in under an hour on 2 cores, so every survey is
  shortened in the same way, stated in the table header: `tunnel.length` 8 m (a full 6 m cycle,
  the hand-off and joint, 2 m of the second cycle) instead of 30 m, the paper's 7 checkpoint
  sections spread over 0-8 m, and the cameras' frame rate 15 instead of 30 fps (half the
  frames; geometry, motion and per-frame noise unchanged). Every other parameter is the paper
  config's. Measured at 8 m / 15 fps (1,381 frames, one job per core): 58-72 CPU-s per survey
  (simulate 8-12, front-end 47-62 (Maoliling the dearest), three solves 1-2), two jobs on 2
  idle cores in 1.0 min wall, so the 96 surveys of the default table take ~50 min; 12 m at
  30 fps would take ~1 h 45. `--length 30 --fps 30` runs the paper's survey.
  Each (case, seed) runs in its own worker of a process pool (`--jobs`) with
  `simulation.workers` and `frontend.workers` 1, so the numbers do not depend on the pool.
- Per (case, seed, method): metrics.json's checkpoint error per axis (mean over the checkpoint
  sections), pose error RMS, NEES mean (dof 6), solve seconds and, when the evaluation writes
  it, `coverage`. The table gives per (case, method) the mean over seeds and the worst seed
  per axis, the worst axis (largest of the three means), NEES, coverage, solve time, the
  number of seeds with a result and the number that failed. A failing run (simulate,
  front-end or solve raising) is recorded with its message and never stops the table.

Outputs: the markdown table on stdout and in --out (atomically); the raw per-run numbers as
JSON beside it (--out with a .json suffix; without --out WORK/results.json), from which
--from-json re-makes the table without re-running. Survey folders: WORK/CASE/seedN/survey
(the sigma cases use the straight case's); results WORK/CASE/seedN/METHOD. --reuse keeps a
survey and its front-end output when the folder is complete for the same simulation and
front-end config (WORK/CASE/seedN/survey.key.json).
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import copy
import hashlib
import json
import logging
import math
import multiprocessing
import os
import resource
import sys
import time
import traceback
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from tunnelgraph.config import Config, load_config, parse_config
from tunnelgraph.io.atomic import write_text_atomic

REPO = Path(__file__).resolve().parents[1]
PAPER_CONFIG = REPO / "configs" / "sim" / "paper_model_tunnel.yaml"
MAOLILING = REPO / "tests" / "data" / "tunnel_profiles" / "maoliling_design_first_lining.txt"
TUNING_SEEDS = (7, 8, 9)
DEFAULT_SEEDS = "101-108"
QUICK_CASES = ("straight", "curve_R300_left")
DEFAULT_LENGTH_M = 8.0
DEFAULT_FPS = 15.0
CHECKPOINT_SECTIONS = 7  # as the paper: 7 sections x 4 markers, first at 0, last at the end
AXES = ("lateral", "vertical", "axial")
# CPU seconds per frame pair, measured on the paper survey shortened to 8-12 m at 15 fps and on
# the circular, Maoliling and one-landmark cases (one job per core): simulation, front-end (two
# registration passes, directions), the three solves of one case with their evaluation (a sigma
# case re-solves all three methods). For the printed estimate only.
EST_CPU_PER_FRAME = {"simulate": 0.0075, "frontend": 0.036, "solves": 0.0013}
EST_CPU_FIXED_S = 2.0  # per job: imports, loading the survey


# --- cases -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Case:
    """One condition of the table: overrides of the paper config's `simulation` section and,
    for a sigma case, a factor on every sigma of `solve.graph` (it re-solves the straight
    survey instead of simulating its own)."""

    name: str
    description: str
    simulation: dict[str, Any] = field(default_factory=dict)
    sigma_factor: float | None = None

    @property
    def survey_case(self) -> str:
        return "straight" if self.sigma_factor is not None else self.name


def sigma_paths(model: BaseModel, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    """Key paths of every numeric field whose name contains `sigma`, in `model` and every model
    nested in it, in declaration order (read from the pydantic `model_fields`)."""
    out: list[tuple[str, ...]] = []
    for name in type(model).model_fields:
        value = getattr(model, name)
        if isinstance(value, BaseModel):
            out += sigma_paths(value, (*prefix, name))
        elif "sigma" in name and _is_number(value):
            out.append((*prefix, name))
        elif "sigma" in name and isinstance(value, list | tuple) and value:
            if all(_is_number(v) for v in value):
                out.append((*prefix, name))
    return out


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _get(model: Any, path: tuple[str, ...]) -> Any:
    for key in path:
        model = getattr(model, key)
    return model


def sigma_overrides(graph: BaseModel, factor: float) -> dict[str, Any]:
    """`solve.graph` overrides that multiply every sigma field of `graph` by `factor`."""
    out: dict[str, Any] = {}
    for path in sigma_paths(graph):
        value = _get(graph, path)
        scaled = [float(v) * factor for v in value] if isinstance(value, list | tuple) else None
        node = out
        for key in path[:-1]:
            node = node.setdefault(key, {})
        node[path[-1]] = scaled if scaled is not None else float(value) * factor
    return out


def build_cases(base: Config) -> dict[str, Case]:
    """The protocol's cases; values derived from the paper config where they scale it."""
    fl = base.simulation.flight
    cases = [Case("straight", "the paper config as is")]
    for radius in (150, 300, 600):
        for hand, sign in (("left", 1.0), ("right", -1.0)):
            cases.append(
                Case(
                    f"curve_R{radius}_{hand}",
                    f"horizontal curve of radius {radius} m turning {hand}",
                    {"tunnel": {"alignment": {"radius": sign * radius}}},
                )
            )
    cases.append(
        Case("grade_3pct", "3 % vertical grade", {"tunnel": {"alignment": {"grade": 0.03}}})
    )
    cases.append(
        Case(
            "circular_6m",
            "circular bored tunnel, 6 m inner diameter. Both UAVs fly at the circle's centre, "
            "3.0 m above the invert (paper: measurement 3.0 m, registration 3.2 m; in a 6 m "
            "circle the registration camera is best centred on the ring, and both UAVs keep 3 m "
            "from the lining all round). Registration standoff 7 m kept: the 80 x 50 "
            "deg view holds the whole 3 m-radius ring from 7.3 m (only the lowest few degrees "
            "of the invert are cut in the first 0.3 m of each cycle); landmarks as the paper "
            "(in this narrow tube a marker is too foreshortened to be detected from the previous "
            "hover point, 12.5 m away, so consecutive cycles share few marker views)",
            {
                "tunnel": {"profile": {"kind": "circular", "diameter": 6.0}},
                "flight": {"measurement": {"height_m": 3.0}, "registration": {"height_m": 3.0}},
            },
        )
    )
    cases.append(
        Case(
            "circular_6m_planned",
            "circular_6m flown as `tunnelgraph plan` plans it for this profile and camera "
            "(added in session 41, after circular_6m missed): registration standoff, cycle "
            "length, landmark angles and `ahead_m` all `auto`, i.e. the plan's (standoff 7.4 m, "
            "cycle 4.9 m, landmarks on the walls at 0 / 180 deg, 4.3 m ahead of a hover point, "
            "so that each is seen from both hover points of its hand-off)",
            {
                "tunnel": {"profile": {"kind": "circular", "diameter": 6.0}},
                "flight": {
                    "measurement": {"height_m": 3.0},
                    "registration": {"height_m": 3.0, "standoff_m": "auto"},
                    "cycle_length_m": "auto",
                },
                "landmarks": {"angles_deg": "auto", "ahead_m": "auto"},
            },
        )
    )
    cases.append(
        Case(
            "maoliling",
            "the Maoliling design profile (16.3 m x 10.2 m, tests/data/tunnel_profiles/"
            "maoliling_design_first_lining.txt; its '#' lines are GBK comments, which the "
            "polyline reader skips as bytes). Both UAVs at the profile's centre height, 4.5 m "
            "above the invert (the mean of the outline, the simulator's polar centre). "
            "Registration standoff 11 m instead of 7 m: the walls at +-8.2 m enter the 80 deg "
            "view only beyond 9.7 m and, from 4.5 m with the camera's 3 deg pitch, crown and "
            "invert beyond 10.6 / 11.0 m; from 11-17 m the whole ring is in view (measured: "
            "5th-percentile 704 laser pixels per frame against 22 at 7 m). Landmarks "
            "`ahead_m` 10.5 m (standoff - 0.5 m, as the paper's 7 / 6.5 m; at 6.5 m the "
            "cycle's own wall markers lie outside its view) and `size_m` 0.6 m (at 0.4 m the "
            "views from the previous hover point, 16.5 m away and 8 m off-axis, fall below "
            "the 20 px detection limit, so no marker links two cycles; 0.6 m restores the "
            "paper's pattern of each marker seen from two hover points)",
            {
                "tunnel": {"profile": {"kind": "polyline", "path": str(MAOLILING)}},
                "flight": {
                    "measurement": {"height_m": 4.5},
                    "registration": {"height_m": 4.5, "standoff_m": 11.0},
                },
                "landmarks": {"ahead_m": 10.5, "size_m": 0.6},
            },
        )
    )
    d, w = fl.registration.drift, fl.measurement.wander
    drift = ("position_sigma_m", "oscillation_m", "roll_pitch_sigma_deg", "yaw_sigma_deg")
    wander = ("position_sigma_m", "roll_pitch_sigma_deg", "yaw_sigma_deg")
    cases.append(
        Case(
            "harsh_flying",
            "2x the registration UAV's hover drift and 2x the measurement UAV's wander",
            {
                "flight": {
                    "registration": {"drift": {k: 2.0 * getattr(d, k) for k in drift}},
                    "measurement": {"wander": {k: 2.0 * getattr(w, k) for k in wander}},
                }
            },
        )
    )
    cases.append(
        Case(
            "one_landmark",
            "one landmark per cycle (the sequential method's stabilisation needs a pair in "
            "section 1, so its rays stay unstabilised)",
            {"landmarks": {"per_cycle": 1}},
        )
    )
    for factor, label in ((0.5, "x0.5"), (2.0, "x2")):
        cases.append(
            Case(
                f"sigmas_{label}",
                f"the straight survey re-solved with every solver sigma x {factor:g}",
                sigma_factor=factor,
            )
        )
    return {c.name: c for c in cases}


# the residual-error budget's groups: the `calibration_error.residual` fields each case keeps
RESIDUAL_GROUPS = {
    "fisheye": ("fisheye_edge_px", "fisheye_principal_point_px"),
    "registration_camera": ("registration_focal_rel", "registration_edge_px"),
    "laser_cone": ("laser_cone_deg",),
    "mounting": ("mounting_deg", "mounting_m"),
    "jitter": ("frame_time_jitter_s",),
}


def budget_cases(base: Config) -> dict[str, Case]:
    """The residual-error budget (`--budget`; issue 14, item 1): the straight survey with the
    simulator's residual errors as configured (`straight`), without them (`residual_none`), and
    with one group of them alone at its configured sigma (`residual_only_GROUP`, every other
    residual sigma 0), to show which error costs the solver what. A diagnosis, to be run on
    the tuning set."""
    r = base.simulation.calibration_error.residual
    fields = [f for g in RESIDUAL_GROUPS.values() for f in g]
    off = {"calibration_error": {"residual": {"enabled": False}}}
    cases = [
        Case("straight", "the paper config as is (every residual error at its sigma)"),
        Case("residual_none", "the paper config without residual errors", off),
    ]
    for name, group in RESIDUAL_GROUPS.items():
        only = {f: (getattr(r, f) if f in group else 0.0) for f in fields}
        kept = ", ".join(f"{f} {getattr(r, f):g}" for f in group)
        cases.append(
            Case(
                f"residual_only_{name}",
                f"the paper config with only {kept} (every other residual sigma 0)",
                {"calibration_error": {"residual": only}},
            )
        )
    return {c.name: c for c in cases}


def shortening(length: float, fps: float) -> dict[str, Any]:
    """Simulation overrides that shorten every case alike."""
    return {
        "tunnel": {"length": length},
        "checkpoints": {
            "start_m": 0.0,
            "spacing_m": length / (CHECKPOINT_SECTIONS - 1),
            "count": CHECKPOINT_SECTIONS,
        },
        "measurement_camera": {"fps": fps},
    }


def deep_merge(into: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(into.get(key), dict):
            deep_merge(into[key], value)
        else:
            into[key] = copy.deepcopy(value)
    return into


def case_data(
    base: Config, case: Case, seed: int, length: float, fps: float, survey_only: bool = False
) -> dict[str, Any]:
    """The full config (JSON-able dict) of one case and seed; `survey_only`: the config its
    survey is simulated with (a sigma case's survey is the straight one)."""
    data = base.model_dump(mode="json")
    sim = data["simulation"]
    deep_merge(sim, shortening(length, fps))
    deep_merge(sim, case.simulation)
    sim["seed"] = seed
    sim["workers"] = 1
    data["frontend"]["workers"] = 1
    data["solve"]["output"].update(cloud=False, las=False)  # metrics do not read the files
    if case.sigma_factor is not None and not survey_only:
        deep_merge(data["solve"]["graph"], sigma_overrides(base.solve.graph, case.sigma_factor))
    return data


def survey_key(cfg: Config) -> str:
    """Hash of everything a survey and its front-end output depend on; a design profile file by
    its content, not its path (a snapshot of the repository elsewhere reuses the surveys)."""
    sim = cfg.simulation.model_dump(mode="json")
    profile = sim["tunnel"]["profile"]
    if profile.get("path") and Path(profile["path"]).is_file():
        profile["path"] = hashlib.sha256(Path(profile["path"]).read_bytes()).hexdigest()
    fe = cfg.frontend.model_dump(mode="json")
    blob = json.dumps({"simulation": sim, "frontend": fe}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def flat_overrides(d: dict[str, Any], prefix: str = "") -> list[str]:
    out = []
    for key, value in d.items():
        path = f"{prefix}.{key}" if prefix else key
        if isinstance(value, dict):
            out += flat_overrides(value, path)
        else:
            text = Path(value).name if key == "path" else value
            out.append(f"{path}: {_num(text)}")
    return out


def _num(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


# --- one job: a survey (simulate, front-end) and every case solved on it ------------------------


@dataclass(frozen=True)
class Job:
    survey_case: str
    seed: int
    survey_data: dict[str, Any]
    cases: tuple[tuple[str, dict[str, Any]], ...]  # (case name, its full config)
    work: str
    reuse: bool


class _Collect(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(f"{record.levelname} {record.name}: {record.getMessage()}")


def _error(exc: BaseException) -> dict[str, str]:
    tb = traceback.extract_tb(exc.__traceback__)
    where = f"{Path(tb[-1].filename).name}:{tb[-1].lineno}" if tb else ""
    return {"error": f"{type(exc).__name__}: {exc}".strip(), "where": where}


def _unique(msgs: list[str], limit: int = 20) -> dict[str, Any]:
    seen: dict[str, int] = {}
    for m in msgs:
        seen[m] = seen.get(m, 0) + 1
    return {"count": len(msgs), "first": [f"{m} (x{n})" for m, n in list(seen.items())[:limit]]}


def _timed(fn: Any, *args: Any) -> tuple[Any, dict[str, float]]:
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn(*args)
    return out, {"wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0}


def extract(metrics: dict[str, Any], solution: dict[str, Any] | None) -> dict[str, Any]:
    """The numbers the table needs from metrics.json (and the graph's calibration)."""
    ck = metrics.get("checkpoint_error_mm") or {}
    nees = metrics.get("nees") or {}
    out: dict[str, Any] = {
        "checkpoint_mm": {a: (ck.get(a) or {}).get("mean") for a in AXES},
        "checkpoint_sections": ck.get("n_sections"),
        "pose_rms_mm": (metrics.get("pose_error_mm") or {}).get("rms"),
        "nees_mean": nees.get("mean"),
        "nees_dof": nees.get("dof"),
        "solve_seconds": metrics.get("solve_seconds"),
        "coverage": metrics.get("coverage"),
    }
    if solution:
        keys = ("section_scale", "odometry_scale", "calibration_pulls")
        cal = {k: solution[k] for k in keys if k in solution}
        if cal:
            out["calibration"] = cal
    return out


def run_job(job: Job) -> dict[str, Any]:
    """Simulate (or reuse) the job's survey, run the front-end, solve every case and method.
    Never raises: errors are recorded per stage, case and method."""
    import yaml

    from tunnelgraph.io.survey import load_survey
    from tunnelgraph.stages import frontend_survey, load_inputs, simulate_survey, solve_survey

    collect = _Collect()
    tg = logging.getLogger("tunnelgraph")
    tg.addHandler(collect)
    tg.setLevel(logging.WARNING)
    tg.propagate = False
    base = Path(job.work) / job.survey_case / f"seed{job.seed}"
    root = base / "survey"
    key_file = base / "survey.key.json"
    result: dict[str, Any] = {
        "survey_case": job.survey_case,
        "seed": job.seed,
        "survey": str(root),
        "costs": {},
        "reused": False,
        "error": None,
        "runs": {},
    }
    costs = result["costs"]
    inputs = None
    stage = "config"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("default")
        try:
            scfg = parse_config(job.survey_data, source=f"case {job.survey_case}")
            key = survey_key(scfg)
            old = json.loads(key_file.read_text()) if key_file.exists() else {}
            complete = (root / "survey.yaml").exists() and (
                root / "frontend" / "measurements.npz"
            ).exists()
            if job.reuse and complete and old.get("key") == key:
                result["reused"] = True
                costs.update(old.get("costs", {}))
            else:
                key_file.unlink(missing_ok=True)
                stage = "simulate"
                name = f"{job.survey_case}_seed{job.seed}"
                _, costs["simulate"] = _timed(simulate_survey, scfg, root, name, True)
                stage = "frontend"
                _, costs["frontend"] = _timed(lambda: frontend_survey(scfg, load_survey(root)))
                write_text_atomic(key_file, json.dumps({"key": key, "costs": costs}, indent=1))
            stage = "load"
            inputs, costs["load"] = _timed(load_inputs, root)
            costs["frames"] = int(inputs.survey.frames.n)
        except Exception as exc:  # recorded, the table goes on
            err = _error(exc)
            err["error"] = f"{stage}: {err['error']}"
            result["error"] = err
            for case_name, _ in job.cases:
                result["runs"][case_name] = {"error": err, "methods": {}}
        if inputs is not None:
            solve_cost: dict[str, float] = {"wall_s": 0.0, "cpu_s": 0.0}
            for name, data in job.cases:
                run: dict[str, Any] = {"error": None, "methods": {}}
                result["runs"][name] = run
                try:
                    cfg = parse_config(data, source=f"case {name}")
                except Exception as exc:  # recorded per run
                    run["error"] = _error(exc)
                    continue
                for method in cfg.solve.methods:
                    out = Path(job.work) / name / f"seed{job.seed}" / method
                    t0, c0 = time.perf_counter(), time.process_time()
                    try:
                        solve_survey(cfg, inputs, method, out)
                        metrics = json.loads((out / "metrics.json").read_text())
                        sol = yaml.safe_load((out / "solution.yaml").read_text())
                        run["methods"][method] = {"metrics": extract(metrics, sol), "error": None}
                    except Exception as exc:  # recorded per run
                        run["methods"][method] = {"metrics": None, **_error(exc)}
                    solve_cost["wall_s"] += time.perf_counter() - t0
                    solve_cost["cpu_s"] += time.process_time() - c0
            costs["solves"] = solve_cost
    tg.removeHandler(collect)
    result["log"] = _unique(
        collect.messages + [f"{w.category.__name__}: {w.message}" for w in caught]
    )
    result["worker_maxrss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return result


def failed_job(job: Job, message: str) -> dict[str, Any]:
    err = {"error": message, "where": ""}
    return {
        "survey_case": job.survey_case,
        "seed": job.seed,
        "survey": str(Path(job.work) / job.survey_case / f"seed{job.seed}" / "survey"),
        "costs": {},
        "reused": False,
        "error": err,
        "runs": {name: {"error": err, "methods": {}} for name, _ in job.cases},
        "log": {"count": 0, "first": []},
    }


def run_jobs(jobs: list[Job], workers: int) -> list[dict[str, Any]]:
    """Every job in a process pool; jobs hit by a dead worker are retried once, each alone."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")  # one BLAS thread per job (inherited by the workers)
    ctx = multiprocessing.get_context("spawn")
    results: list[dict[str, Any]] = []
    t_start = time.perf_counter()
    cpu_done = 0.0
    crashed: list[Job] = []

    def report(res: dict[str, Any]) -> None:
        nonlocal cpu_done
        results.append(res)
        c = res["costs"]
        cpu = sum(c.get(k, {}).get("cpu_s", 0.0) for k in ("simulate", "frontend", "load"))
        cpu += c.get("solves", {}).get("cpu_s", 0.0)
        cpu_done += cpu
        n_err = sum(
            1
            for r in res["runs"].values()
            for m in ([r] if r["error"] else r["methods"].values())
            if m.get("error")
        )
        elapsed = time.perf_counter() - t_start
        left = len(jobs) - len(results)
        eta = elapsed / len(results) * left
        print(
            f"[{len(results)}/{len(jobs)}] {res['survey_case']} seed {res['seed']}: "
            f"{_cost_text(c, res['reused'])}"
            + (f", {n_err} failed" if n_err else "")
            + f"; elapsed {elapsed / 60:.1f} min, ~{eta / 60:.1f} min left",
            file=sys.stderr,
            flush=True,
        )

    with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as ex:
        futures = {ex.submit(run_job, j): j for j in jobs}
        for fut in cf.as_completed(futures):
            job = futures[fut]
            try:
                report(fut.result())
            except cf.process.BrokenProcessPool:
                crashed.append(job)
            except Exception as exc:  # e.g. an unpicklable result
                report(failed_job(job, f"worker: {type(exc).__name__}: {exc}"))
    for job in crashed:  # alone in a fresh worker, so a crash names its own job
        with cf.ProcessPoolExecutor(max_workers=1, mp_context=ctx) as ex:
            try:
                report(ex.submit(run_job, job).result())
            except Exception as exc:  # recorded per run
                report(failed_job(job, f"worker process died ({type(exc).__name__})"))
    return results


def _cost_text(c: dict[str, Any], reused: bool) -> str:
    parts = []
    for k in ("simulate", "frontend", "solves"):
        if k in c:
            parts.append(f"{k} {c[k]['cpu_s']:.0f} s")
    text = ", ".join(parts) + " CPU" if parts else "no cost recorded"
    if "frames" in c:
        text += f" ({c['frames']} frames)"
    return text + (" [survey reused]" if reused else "")


# --- the table ---------------------------------------------------------------------------------


def publish(
    doc: dict[str, Any], json_path: Path, render: Callable[[dict[str, Any]], str], out: str | None
) -> None:
    """The raw numbers to `json_path`, the rendered table to stdout and to `out` (atomically)."""
    write_text_atomic(json_path, json.dumps(doc, indent=1, default=str) + "\n")
    table = render(doc)
    sys.stdout.write(table)
    if out:
        write_text_atomic(Path(out), table)
    print(f"raw numbers: {json_path}", file=sys.stderr)


def _mean(v: list[float]) -> float | None:
    return sum(v) / len(v) if v else None


def _fmt(v: float | None, digits: int = 0) -> str:
    if v is None or not math.isfinite(v):
        return "n/a"
    if abs(v) >= 1e5:
        return f"{v:.2g}"
    return f"{v:.{digits}f}"


def _fmt_nees(v: float | None) -> str:
    if v is None:
        return "—"
    return _fmt(v, 1 if abs(v) < 100 else 0)


def _leaves(d: Any, path: tuple[str, ...] = ()) -> list[tuple[tuple[str, ...], float]]:
    if isinstance(d, dict):
        out = []
        for k, v in d.items():
            if str(k) not in ("n", "dof", "count", "expected"):
                out += _leaves(v, (*path, str(k)))
        return out
    if isinstance(d, list):
        return [leaf for i, v in enumerate(d) for leaf in _leaves(v, (*path, str(i)))]
    if _is_number(d) and math.isfinite(float(d)):
        return [(path, float(d))]
    return []


def coverage_cell(values: list[Any]) -> str:
    """Mean over seeds of every numeric leaf of the `coverage` entries, grouped by all but the
    last key: e.g. `lateral 66/93/99` for {lateral: {1: .66, 2: .93, 3: .99}}; in % when the
    values are fractions."""
    present = [v for v in values if v is not None]
    if not present:
        return "—"
    sums: dict[tuple[str, ...], list[float]] = {}
    for v in present:
        for path, x in _leaves(v):
            sums.setdefault(path, []).append(x)
    if not sums:
        return "—"
    means = {p: sum(x) / len(x) for p, x in sums.items()}
    pct = 100.0 if all(m <= 1.0 for m in means.values()) else 1.0
    groups: dict[tuple[str, ...], list[str]] = {}
    for p, m in means.items():
        groups.setdefault(p[:-1], []).append(f"{m * pct:.0f}")
    return "; ".join((" ".join(g) + " " if g else "") + "/".join(v) for g, v in groups.items())


def row_stats(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Per-axis mean and worst over the seeds of one (case, method)."""
    ok = [r["metrics"] for r in records if r.get("metrics") is not None]
    out: dict[str, Any] = {"n": len(ok), "failed": sum(1 for r in records if r.get("error"))}
    for a in AXES:
        v = [m["checkpoint_mm"][a] for m in ok if m["checkpoint_mm"][a] is not None]
        out[a] = (_mean(v), max(v) if v else None)
    means = [out[a][0] for a in AXES if out[a][0] is not None]
    out["worst_axis"] = max(means) if len(means) == len(AXES) else None
    out["pose_rms"] = _mean([m["pose_rms_mm"] for m in ok if m["pose_rms_mm"] is not None])
    out["nees"] = _mean([m["nees_mean"] for m in ok if m["nees_mean"] is not None])
    out["solve_s"] = _mean([m["solve_seconds"] for m in ok if m["solve_seconds"] is not None])
    out["coverage"] = coverage_cell([m.get("coverage") for m in ok])
    return out


def _seed_text(seeds: list[int]) -> str:
    seeds = sorted(seeds)
    parts, i = [], 0
    while i < len(seeds):
        j = i
        while j + 1 < len(seeds) and seeds[j + 1] == seeds[j] + 1:
            j += 1
        parts.append(str(seeds[i]) if i == j else f"{seeds[i]}-{seeds[j]}")
        i = j + 1
    return ", ".join(parts)


def render(doc: dict[str, Any]) -> str:
    """The markdown table (and notes) of a results document."""
    seeds = doc["seeds"]
    cases = doc["cases"]
    methods = doc["methods"]
    runs = {(r["case"], r["seed"]): r for r in doc["runs"]}
    length, fps = doc["length_m"], doc["fps"]
    paper = doc["paper"]
    label = (
        "**TUNING SET** (seeds 7, 8, 9: the seeds defaults may be chosen on; in-sample, not an "
        "out-of-sample result)"
        if doc["tuning"]
        else f"fresh seeds {_seed_text(seeds)}, never used for a decision (tuning set: seeds "
        "7, 8, 9)"
    )
    short = []
    if length != paper["length_m"]:
        cyc = paper["cycle_length_m"]
        n_full = math.floor(length / cyc + 1e-9)
        rest = length - n_full * cyc
        parts = [f"{cyc:g}"] * n_full + ([f"{rest:g}"] if rest > 1e-9 else [])
        short.append(
            f"`tunnel.length` {length:g} m (cycles of {' + '.join(parts)} m: "
            f"{len(parts) - 1} joint{'s' if len(parts) != 2 else ''}) instead of "
            f"{paper['length_m']:g} m"
        )
    sp = length / (CHECKPOINT_SECTIONS - 1)
    short.append(
        f"checkpoints {CHECKPOINT_SECTIONS} sections × 4 markers every {sp:.3g} m from 0 to "
        f"{length:g} m (`checkpoints: {{start_m: 0, spacing_m: {sp:.4g}, count: "
        f"{CHECKPOINT_SECTIONS}}}`; paper config: every 5 m over 30 m)"
    )
    if fps != paper["fps"]:
        short.append(
            f"`measurement_camera.fps` {fps:g} instead of {paper['fps']:g} (both cameras: "
            f"{1000 * paper['speed_mps'] / fps:.1f} mm between sections instead of "
            f"{1000 * paper['speed_mps'] / paper['fps']:.1f}; geometry, motion and per-frame "
            "noise unchanged)"
        )
    lines = [
        f"**Out-of-sample evaluation** (`tools/bench_generalization.py`): config "
        f"`{doc['config']}`, {label}.",
        "",
        (
            "Shortened to fit the table in under an hour on 2 cores, the same for every case: "
            if length != paper["length_m"] or fps != paper["fps"]
            else "Not shortened (the paper's survey length and frame rate): "
        )
        + "; ".join(short)
        + ". Every other parameter is the paper config's, changed only as each case states "
        "below. Runs: `simulation.workers` 1, `frontend.workers` 1, no cloud files (the "
        "metrics do not read them).",
        "",
        _cost_line(doc),
        "",
        "Cells: mean over seeds / worst seed of each survey's checkpoint error (mean over its "
        "checkpoint sections, mm). worst axis = largest of the three axis means. pose RMS = "
        "mean over seeds of the per-section position error RMS (mm). NEES = mean over seeds of "
        "the mean NEES per section (expected 6; — without marginals). coverage = per axis, "
        "the share of sections whose error lies within 1σ/2σ/3σ of its marginal (%, mean over "
        "seeds; expected 68/95/99.7; — when metrics.json has none). n = seeds with a result, "
        "failed = seeds whose run raised (messages below).",
        "",
        "| case | method | lateral mm | vertical mm | axial mm | worst axis | pose RMS mm "
        "| NEES | coverage 1/2/3σ % | solve s | n | failed |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    errors: dict[tuple[str, str], dict[str, set[Any]]] = {}  # (case, message) -> methods, seeds
    for name in cases:
        for method in methods:
            recs = []
            for seed in seeds:
                r = runs.get((name, seed))
                if r is None:
                    continue
                if r["error"]:
                    rec = {"metrics": None, "error": r["error"]["error"]}
                else:
                    m = r["methods"].get(method)
                    rec = (
                        {"metrics": None, "error": "not run"}
                        if m is None
                        else {"metrics": m["metrics"], "error": m.get("error")}
                    )
                if rec["error"]:
                    e = errors.setdefault((name, rec["error"]), {"methods": set(), "seeds": set()})
                    e["methods"].add(method)
                    e["seeds"].add(seed)
                recs.append(rec)
            s = row_stats(recs)
            axes = [
                "n/a" if s[a][0] is None else f"{_fmt(s[a][0])} / {_fmt(s[a][1])}" for a in AXES
            ]
            lines.append(
                f"| {name} | {method} | "
                + " | ".join(axes)
                + f" | {_fmt(s['worst_axis'])} | {_fmt(s['pose_rms'])} | {_fmt_nees(s['nees'])}"
                f" | {s['coverage']} | {_fmt(s['solve_s'], 2)} | {s['n']} | {s['failed']} |"
            )
    lines += case_lines(cases, "Cases (shortened as above):")
    if errors:
        lines += ["", "Failed runs:", ""]
        for (name, msg), e in errors.items():
            one = " ".join(msg.split())
            if len(one) > 300:
                one = one[:297] + "..."
            ms = ", ".join(m for m in methods if m in e["methods"])
            lines.append(f"- `{name}` / {ms}, seeds {_seed_text(sorted(e['seeds']))}: {one}")
    return "\n".join(lines) + "\n"


def case_lines(cases: dict[str, dict[str, Any]], heading: str) -> list[str]:
    """Markdown list of the cases: each name, its description and its config overrides."""
    lines = ["", heading, ""]
    for name, c in cases.items():
        over = "; ".join(f"`{o}`" for o in c["overrides"]) or "none"
        lines.append(f"- `{name}`: {c['description']}. Overrides: {over}.")
    return lines


def _cost_line(doc: dict[str, Any]) -> str:
    jobs = doc["jobs_runs"]
    fresh = [j for j in jobs if not j["reused"] and "frontend" in j["costs"]]
    if not fresh:
        return "Cost: every survey reused (no simulation cost measured in this run)."
    sim = _mean([j["costs"]["simulate"]["cpu_s"] for j in fresh]) or 0.0
    fe = _mean([j["costs"]["frontend"]["cpu_s"] for j in fresh]) or 0.0
    sol = _mean([j["costs"].get("solves", {}).get("cpu_s", 0.0) for j in fresh]) or 0.0
    frames = _mean([j["costs"].get("frames", 0) for j in fresh]) or 0.0
    total_cpu = sum(
        sum(j["costs"].get(k, {}).get("cpu_s", 0.0) for k in ("simulate", "frontend", "solves"))
        for j in jobs
        if not j["reused"]
    )
    return (
        f"Cost (measured, CPU seconds): per survey {sim + fe + sol:.0f} s (simulate {sim:.0f}, "
        f"front-end {fe:.0f}, solves of its cases {sol:.0f}; {frames:.0f} frames), "
        f"{len(fresh)} surveys simulated, {total_cpu / 60:.0f} CPU-min in all; wall "
        f"{doc['wall_s'] / 60:.0f} min with --jobs {doc['workers']}."
    )


# --- command line ------------------------------------------------------------------------------


def parse_seeds(text: str) -> list[int]:
    """'101-108', '101,103,105-107' -> sorted unique seeds."""
    out: set[int] = set()
    for part in text.replace(" ", ",").split(","):
        if not part:
            continue
        if "-" in part:
            a, b = part.split("-", 1)
            lo, hi = int(a), int(b)
            if hi < lo:
                raise ValueError(f"empty seed range {part!r}")
            out.update(range(lo, hi + 1))
        else:
            out.add(int(part))
    if not out:
        raise ValueError("no seeds")
    return sorted(out)


def make_jobs(
    base: Config,
    all_cases: dict[str, Case],
    names: list[str],
    seeds: list[int],
    length: float,
    fps: float,
    work: Path,
    reuse: bool,
) -> tuple[list[Job], dict[str, list[Case]]]:
    """One job per survey (case that simulates, seed); the sigma cases ride on the straight
    survey's job. Returns the jobs and the cases grouped by survey case."""
    groups: dict[str, list[Case]] = {}
    for c in all_cases.values():
        if c.name in names:
            groups.setdefault(c.survey_case, []).append(c)
    jobs = []
    for survey_case, cs in groups.items():
        for seed in seeds:
            jobs.append(
                Job(
                    survey_case,
                    seed,
                    case_data(base, all_cases[survey_case], seed, length, fps, True),
                    tuple((c.name, case_data(base, c, seed, length, fps)) for c in cs),
                    str(work),
                    reuse,
                )
            )
    return jobs, groups


def estimate_cpu(jobs: list[Job]) -> float:
    """Estimated CPU seconds of the jobs (frames from the simulator's timeline)."""
    from tunnelgraph.sim.simulate import plan_timeline

    per = EST_CPU_PER_FRAME
    cpu = 0.0
    for j in jobs:
        sim = parse_config(j.survey_data).simulation
        frames = plan_timeline(sim).duration * sim.measurement_camera.fps
        cpu += EST_CPU_FIXED_S + frames * (per["simulate"] + per["frontend"])
        cpu += frames * per["solves"] * len(j.cases)
    return cpu


def estimate_text(jobs: list[Job], workers: int, full: list[Job] | None) -> str:
    cores = max(1, min(workers, os.cpu_count() or 1, len(jobs)))
    cpu = estimate_cpu(jobs)
    text = (
        f"estimate: {len(jobs)} surveys, {sum(len(j.cases) for j in jobs)} (case, seed) solves, "
        f"~{cpu / 60:.0f} CPU-min, ~{cpu / cores / 60:.0f} min wall on {cores} idle cores"
    )
    if full is not None:
        fcpu = estimate_cpu(full)
        fcores = max(1, min(workers, os.cpu_count() or 1))
        text += (
            f"; the full default table ({len(full)} surveys) ~{fcpu / 60:.0f} CPU-min, "
            f"~{fcpu / fcores / 60:.0f} min on {fcores} cores"
        )
    return text + " (without --reuse; per-frame CPU costs measured on the shortened survey)"


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--seeds", help=f"report seeds, ranges and lists (default {DEFAULT_SEEDS})")
    ap.add_argument("--cases", help="comma-separated case names (default: all)")
    ap.add_argument("--work", default="runs/bench_generalization", help="survey/result folders")
    ap.add_argument("--out", help="markdown table file; the raw numbers go beside it as .json")
    ap.add_argument("--jobs", type=int, default=2, help="(case, seed) jobs run in parallel")
    ap.add_argument("--reuse", action="store_true", help="keep complete surveys + front-end")
    ap.add_argument("--tuning", action="store_true", help="run the tuning set, seeds 7-9")
    ap.add_argument("--quick", action="store_true", help="smoke run: 1 seed, 2 cases")
    ap.add_argument("--from-json", help="re-make the table from a results .json, no runs")
    ap.add_argument("--length", type=float, default=DEFAULT_LENGTH_M, help="survey length (m)")
    ap.add_argument("--fps", type=float, default=DEFAULT_FPS, help="camera frame rate (Hz)")
    ap.add_argument("--list-cases", action="store_true", help="print the cases and exit")
    ap.add_argument(
        "--budget",
        action="store_true",
        help="the residual-error budget's cases (budget_cases) instead of the protocol's",
    )
    args = ap.parse_args()

    if args.from_json:
        doc = json.loads(Path(args.from_json).read_text())
        table = render(doc)
        sys.stdout.write(table)
        if args.out:
            write_text_atomic(Path(args.out), table)
        return

    base = load_config(PAPER_CONFIG)
    all_cases = budget_cases(base) if args.budget else build_cases(base)
    if args.list_cases:
        for c in all_cases.values():
            print(f"{c.name}: {c.description}")
        return
    if args.tuning and args.seeds:
        ap.error("give either --tuning (seeds 7, 8, 9) or --seeds, not both")
    try:
        seeds = list(TUNING_SEEDS) if args.tuning else parse_seeds(args.seeds or DEFAULT_SEEDS)
    except ValueError as exc:
        ap.error(f"--seeds: {exc}")
    tuned = sorted(set(seeds) & set(TUNING_SEEDS))
    if tuned and not args.tuning:
        ap.error(
            f"seeds {', '.join(map(str, tuned))} belong to the declared tuning set (seeds 7, 8, "
            "9 of the paper config, on which defaults may be chosen); they are never reported "
            "as out-of-sample results. Use --tuning to run the tuning set (the table is then "
            "labelled 'tuning set'), or choose fresh seeds."
        )
    if args.cases:
        names = [n.strip() for n in args.cases.split(",") if n.strip()]
        unknown = [n for n in names if n not in all_cases]
        if unknown:
            ap.error(f"unknown case(s) {', '.join(unknown)}; known: {', '.join(all_cases)}")
    else:
        names = list(all_cases)
    if args.quick:
        seeds = seeds[:1]
        names = list(QUICK_CASES) if not args.cases else names
    if args.jobs < 1:
        ap.error("--jobs must be at least 1")
    selected = {n: all_cases[n] for n in all_cases if n in names}
    if args.out and Path(args.out).suffix == ".json":
        ap.error("--out is the markdown table; the raw numbers go beside it as .json")
    work = Path(args.work).resolve()

    jobs, groups = make_jobs(base, all_cases, names, seeds, args.length, args.fps, work, args.reuse)
    full = None
    default_seeds = list(TUNING_SEEDS) if args.tuning else parse_seeds(DEFAULT_SEEDS)
    if set(names) != set(all_cases) or seeds != default_seeds:  # part of it: say what all costs
        full = make_jobs(
            base, all_cases, list(all_cases), default_seeds, args.length, args.fps, work, False
        )[0]
    print(estimate_text(jobs, args.jobs, full), file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    job_results = run_jobs(jobs, args.jobs)
    wall = time.perf_counter() - t0

    runs = []
    for jr in job_results:
        for name, r in jr["runs"].items():
            runs.append({"case": name, "seed": jr["seed"], "survey": jr["survey"], **r})
    runs.sort(key=lambda r: (list(selected).index(r["case"]), r["seed"]))
    job_results.sort(key=lambda j: (list(groups).index(j["survey_case"]), j["seed"]))
    fl = base.simulation
    doc = {
        "protocol": "tools/bench_generalization.py (issue 14, item 6)",
        "config": str(PAPER_CONFIG.relative_to(REPO)),
        "tuning": bool(args.tuning),
        "seeds": seeds,
        "length_m": args.length,
        "fps": args.fps,
        "paper": {
            "length_m": fl.tunnel.length,
            "fps": fl.measurement_camera.fps,
            "cycle_length_m": fl.flight.cycle_length_m,
            "speed_mps": fl.flight.mean_speed_mps,
        },
        "methods": list(base.solve.methods),
        "workers": args.jobs,
        "wall_s": wall,
        "cases": {
            c.name: {
                "description": c.description,
                "overrides": (
                    flat_overrides(c.simulation, "simulation")
                    + flat_overrides(
                        sigma_overrides(base.solve.graph, c.sigma_factor), "solve.graph"
                    )
                    if c.sigma_factor is not None
                    else flat_overrides(c.simulation, "simulation")
                ),
                "survey_case": c.survey_case,
            }
            for c in selected.values()
        },
        "runs": runs,
        "jobs_runs": [
            {k: j.get(k) for k in ("survey_case", "seed", "costs", "reused", "log")}
            | {"worker_maxrss_mb": j.get("worker_maxrss_mb")}
            for j in job_results
        ],
    }
    json_path = Path(args.out).with_suffix(".json") if args.out else work / "results.json"
    publish(doc, json_path, render, args.out)


if __name__ == "__main__":
    main()
