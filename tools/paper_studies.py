"""The paper's named future work as two studies (issue 17, item 6): landmark spacing, and
curved tunnels with the non-linear joint direction.

    .venv/bin/python tools/paper_studies.py spacing --work DIR
        [--out docs/studies/landmark_spacing.md] [--seeds 501-503] [--reuse] [--length 18]
        [--fps 7.5] [--from-json FILE.json]
    .venv/bin/python tools/paper_studies.py curvature --work DIR
        [--out docs/studies/curvature.md] [--seeds 501-503] [--reuse] [--length 12]
        [--fps 10] [--from-json FILE.json]
    .venv/bin/python tools/paper_studies.py report --out docs/studies
        (re-makes both tables and all plots from docs/studies/*.json, no runs)

Protocol
- Surveys: configs/sim/paper_model_tunnel.yaml shortened as tools/bench_generalization.py does
  (its `shortening`, `case_data`: one fixed `tunnel.length` per study, the paper's 7
  checkpoint sections x 4 markers spread over it, both cameras at `--fps`), on fresh seeds
  501, 502, 503 (never used for a decision; the tool refuses the tuning seeds 7-9). No
  default was chosen on these results.
- Spacing study (`--length` 18 m: every case has at least 2 cycles, the 12 m case one full
  12 m cycle and a 6 m one; 18 m rather than 24 m to keep both studies within an hour of CPU
  on this machine, shared with other jobs; `--fps` 7.5 for the same reason, 13 mm between
  sections, curvature 10 fps): the simulator puts
  `landmarks.per_cycle` markers per cycle, all at one chainage, `landmarks.ahead_m` 6.5 m
  ahead of that cycle's registration hover point (0.5 m before the cycle's first section),
  at the polar angles `landmarks.angles_deg` across the section. So the landmark groups are
  one cycle length apart along the tunnel: spacing = `flight.cycle_length_m` (3, 6, 9,
  12 m with 2 markers per group); and `per_cycle` 1, 2, 4 at 6 m (4 markers at -15, 195,
  15, 165 deg: the default angle list [-15, 195] would put markers 3 and 4 onto 1 and 2).
  The registration camera hovers 7 m behind each cycle's first section, so a 12 m cycle
  ends 19 m from it: the table reports the registered fraction of each case's sections (and
  of the last 10 % of every cycle's sections, the farthest) so a geometry that fails is seen.
- Curvature study (`--length` 12 m: two 6 m cycles, one joint): horizontal radius
  `tunnel.alignment.radius` straight, +-600, +-300, +-150 m (positive turns left). Methods
  none, sequential with `solve.sequential.joint_direction` mean (the paper) and arc (the
  direction of a constant-curvature fit at the joint, backend/sequential.py), and graph.
- Per (case, seed, method): metrics.json's checkpoint error per axis (lateral, vertical,
  axial; mean over the checkpoint sections), worst axis, pose error RMS (as
  tools/bench_generalization.py's `extract`); for the sequential solves the mean absolute
  eq. 9 joint rotation (deg). Cells: mean over seeds / worst seed. A failing run is recorded
  with its message and never stops the study.
- Cost: one survey at a time in this process (`simulation.workers` and `frontend.workers` 1);
  run it under `nice`. Measured costs are in the tables' headers.

Outputs: the markdown table on stdout and in --out (atomically), the raw per-run numbers as
JSON beside it (same name, .json), the plots beside it as PNG (NAME_*.png). Survey folders:
WORK/CASE/seedN/survey, results WORK/CASE/seedN/METHOD; --reuse keeps a survey and its
front-end output when complete for the same simulation and front-end config.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from bench_generalization import (
    AXES,
    CHECKPOINT_SECTIONS,
    PAPER_CONFIG,
    REPO,
    TUNING_SEEDS,
    Case,
    Job,
    _error,
    _fmt,
    _seed_text,
    _timed,
    case_data,
    case_lines,
    extract,
    flat_overrides,
    parse_seeds,
    publish,
    row_stats,
    run_job,
)

from tunnelgraph.config import Config, load_config, parse_config
from tunnelgraph.io.atomic import write_bytes_atomic, write_text_atomic

log = logging.getLogger("paper_studies")
DEFAULT_SEEDS = "501-503"
FAR_SHARE = 0.1  # the last 10 % of a cycle's sections: the farthest from the hover point


@dataclass(frozen=True)
class StudyCase:
    """One point of a study: a bench_generalization `Case` and where it sits on the plot."""

    case: Case
    group: str  # one curve of the plots: e.g. "spacing" or "per_cycle"
    x: float  # its abscissa: spacing (m), markers per cycle, or curvature 1000/R (1/km)
    label: str  # the abscissa as text


@dataclass(frozen=True)
class Study:
    """A study: its cases, methods (row name -> (method, joint_direction)), default length."""

    name: str
    title: str
    length_m: float  # default survey length (m)
    fps: float  # default frame rate of both cameras (Hz)
    cases: tuple[StudyCase, ...]
    methods: tuple[tuple[str, str, str | None], ...]  # (row, method, joint_direction)
    groups: dict[str, str]  # group -> x-axis label of its plot


FOUR_ANGLES = [-15.0, 195.0, 15.0, 165.0]  # deg; the default list cycles over 2 angles
BASE_METHODS: tuple[tuple[str, str, str | None], ...] = (
    ("none", "none", None),
    ("sequential", "sequential", "mean"),
    ("graph", "graph", None),
)


def spacing_study() -> Study:
    """Landmark spacing (= cycle length) 3-12 m, and 1, 2, 4 markers per cycle at 6 m."""
    cases = []
    for cyc in (3.0, 6.0, 9.0, 12.0):
        cases.append(
            StudyCase(
                Case(
                    f"cycle_{cyc:g}m",
                    f"cycles (and landmark groups) every {cyc:g} m, 2 markers per cycle"
                    + (" (the paper's design)" if cyc == 6.0 else ""),
                    {"flight": {"cycle_length_m": cyc}},
                ),
                "spacing",
                cyc,
                f"{cyc:g} m",
            )
        )
    for n in (1, 4):
        lm: dict[str, Any] = {"per_cycle": n}
        if n == 4:
            lm["angles_deg"] = FOUR_ANGLES
        cases.append(
            StudyCase(
                Case(
                    f"per_cycle_{n}",
                    f"{n} marker{'s' if n > 1 else ''} per cycle, cycles of 6 m"
                    + (
                        " (the sequential method's stabilisation needs a pair: its rays stay "
                        "unstabilised)"
                        if n == 1
                        else " at -15, 195, 15, 165 deg"
                    ),
                    {"landmarks": lm},
                ),
                "per_cycle",
                float(n),
                str(n),
            )
        )
    return Study(
        "spacing",
        "Landmark spacing",
        18.0,
        7.5,
        tuple(cases),
        BASE_METHODS,
        {"spacing": "landmark spacing = cycle length (m)", "per_cycle": "markers per cycle"},
    )


def curvature_study() -> Study:
    """Horizontal radius straight, +-600, +-300, +-150 m (positive left)."""
    cases = [
        StudyCase(Case("straight", "straight tunnel (the paper's)"), "radius", 0.0, "straight")
    ]
    for radius in (600, 300, 150):
        for hand, sign in (("left", 1.0), ("right", -1.0)):
            cases.append(
                StudyCase(
                    Case(
                        f"R{radius}_{hand}",
                        f"horizontal curve of radius {radius} m turning {hand}",
                        {"tunnel": {"alignment": {"radius": sign * radius}}},
                    ),
                    "radius",
                    sign * 1000.0 / radius,
                    f"{'+' if sign > 0 else '-'}{radius}",
                )
            )
    cases.sort(key=lambda c: c.x)
    methods = (
        ("none", "none", None),
        ("sequential (mean)", "sequential", "mean"),
        ("sequential (arc)", "sequential", "arc"),
        ("graph", "graph", None),
    )
    return Study(
        "curvature",
        "Curved tunnels",
        12.0,
        10.0,
        tuple(cases),
        methods,
        {"radius": "curvature 1000/R (1/km; + left, - right)"},
    )


STUDIES = {"spacing": spacing_study, "curvature": curvature_study}
OUT_NAMES = {"spacing": "landmark_spacing.md", "curvature": "curvature.md"}
TITLES = {"spacing": "Landmark spacing", "curvature": "Curved tunnels"}


# --- runs ----------------------------------------------------------------------------------------


def registered_fractions(inputs: Any) -> dict[str, float]:
    """Share of the cycles' laser-on sections the front-end registered (raw), overall and over
    the last FAR_SHARE of each cycle's laser-on sections (the farthest from the registration
    camera). Laser-off frames (the laser blinks) have nothing to register and are left out."""
    ok = inputs.data.raw.ok
    lit = np.asarray(inputs.survey.frames.laser_on, bool)
    n_all = n_ok = n_far = n_far_ok = 0
    for c in inputs.data.cycles:
        idx = np.arange(c.first_frame, c.last_frame + 1)
        idx = idx[lit[idx]]
        far = idx[idx.size - max(1, math.ceil(FAR_SHARE * idx.size)) :] if idx.size else idx
        n_all, n_ok = n_all + idx.size, n_ok + int(ok[idx].sum())
        n_far, n_far_ok = n_far + far.size, n_far_ok + int(ok[far].sum())
    return {
        "registered": n_ok / max(n_all, 1),
        "registered_far": n_far_ok / max(n_far, 1),
        "cycles": len(inputs.data.cycles),
        "landmark_views": int(inputs.data.landmarks.frame.size)
        if inputs.data.landmarks is not None
        else 0,
    }


def joint_stats(metrics: dict[str, Any]) -> dict[str, float | None]:
    """From a metrics.json dict: the mean over joints of the rotation error of Q_{c-1} <- Q_c
    against the truth (deg) and of the two windows' direction errors (deg, sequential only)."""
    joints = metrics.get("joints") or []

    def mean(keys: tuple[str, ...]) -> float | None:
        v = [float(j[k]) for j in joints for k in keys if j.get(k) is not None]
        v = [x for x in v if math.isfinite(x)]
        return sum(v) / len(v) if v else None

    return {
        "joint_error_deg": mean(("joint_rotation_error_deg",)),
        "direction_error_deg": mean(("d_end_error_deg", "d_begin_error_deg")),
    }


def solve_sequential_variant(cfg: Config, inputs: Any, joint_direction: str) -> dict[str, Any]:
    """Sequential solve with `joint_direction` and its metrics (the evaluate of metrics.json),
    plus the mean absolute eq. 9 joint rotation (deg)."""
    from tunnelgraph.backend.solve import solve
    from tunnelgraph.stages import evaluate_solution, sequential_settings

    settings = dataclasses.replace(sequential_settings(cfg), joint_direction=joint_direction)
    sol, variant, secs = solve(
        "sequential", inputs.data, settings, cfg.solve.graph, inputs.survey.fps
    )
    metrics, _ = evaluate_solution(
        inputs.survey, inputs.truth, inputs.data, sol, variant, cfg, secs
    )
    out = extract(metrics, None) | joint_stats(metrics)
    angles = [abs(j.rotation_deg) for j in sol.joints if j.adjusted]
    out["joint_correction_deg"] = sum(angles) / len(angles) if angles else None
    return out


def run_case(study: Study, sc: StudyCase, seed: int, data: dict[str, Any], work: Path, reuse: bool):
    """Simulate (or reuse), front-end, solve every method of the study on one (case, seed).
    Never raises: errors are recorded per stage and method."""
    from tunnelgraph.stages import load_inputs

    job = Job(sc.case.name, seed, data, ((sc.case.name, data),), str(work), reuse)
    res = run_job(job)
    run = res["runs"].get(sc.case.name, {"error": res.get("error"), "methods": {}})
    rec: dict[str, Any] = {
        "case": sc.case.name,
        "seed": seed,
        "survey": res["survey"],
        "costs": res["costs"],
        "reused": res["reused"],
        "log": res["log"],
        "error": run["error"],
        "methods": {},
        "survey_stats": None,
    }
    if run["error"]:
        return rec
    base = run["methods"]
    try:
        inputs, _ = _timed(load_inputs, res["survey"])
        rec["survey_stats"] = registered_fractions(inputs)
        cfg = parse_config(data, source=f"case {sc.case.name}")
    except Exception as exc:  # recorded, the study goes on
        rec["error"] = _error(exc)
        return rec
    for row, method, direction in study.methods:
        if method != "sequential":
            m = base.get(method, {"metrics": None, "error": "not run"})
            path = work / sc.case.name / f"seed{seed}" / method / "metrics.json"
            if m.get("metrics") is not None and path.exists():
                m["metrics"] |= joint_stats(json.loads(path.read_text()))
            rec["methods"][row] = m
            continue
        try:
            m = solve_sequential_variant(cfg, inputs, direction or "mean")
            rec["methods"][row] = {"metrics": m, "error": None}
        except Exception as exc:  # recorded per run
            rec["methods"][row] = {"metrics": None, **_error(exc)}
        if direction == "mean" and base.get("sequential", {}).get("metrics"):
            # the direct solve must equal solve_survey's (the CLI path) for the paper's reading
            a = base["sequential"]["metrics"]["checkpoint_mm"]
            b = (rec["methods"][row].get("metrics") or {}).get("checkpoint_mm")
            rec["methods"][row]["same_as_cli"] = b is not None and all(
                a[k] is not None and b[k] is not None and abs(a[k] - b[k]) < 1e-6 for k in AXES
            )
    return rec


def run_study(study: Study, seeds: list[int], length: float, fps: float, work: Path, reuse: bool):
    """Every (seed, case) of a study, seed-major (a cut-short run has every case of the first
    seeds), one at a time in this process. Returns the results document; the document so far
    is written to WORK/partial.json after every run (`--from-json` renders it)."""
    base = load_config(PAPER_CONFIG)
    paper = base.simulation
    doc: dict[str, Any] = {
        "protocol": "tools/paper_studies.py (issue 17, item 6)",
        "study": study.name,
        "config": str(PAPER_CONFIG.relative_to(REPO)),
        "seeds": seeds,
        "length_m": length,
        "fps": fps,
        "paper": {
            "length_m": paper.tunnel.length,
            "fps": paper.measurement_camera.fps,
            "cycle_length_m": paper.flight.cycle_length_m,
            "speed_mps": paper.flight.mean_speed_mps,
        },
        "wall_s": 0.0,
        "cases": {
            sc.case.name: {
                "description": sc.case.description,
                "overrides": flat_overrides(sc.case.simulation, "simulation"),
                "group": sc.group,
                "x": sc.x,
                "label": sc.label,
            }
            for sc in study.cases
        },
        "methods": [row for row, _, _ in study.methods],
        "groups": study.groups,
        "runs": [],
    }
    runs = doc["runs"]
    t0 = time.perf_counter()
    total = len(seeds) * len(study.cases)
    for seed in seeds:
        for sc in study.cases:
            data = case_data(base, sc.case, seed, length, fps)
            rec = run_case(study, sc, seed, data, work, reuse)
            runs.append(rec)
            doc["wall_s"] = time.perf_counter() - t0
            write_text_atomic(work / "partial.json", json.dumps(doc, indent=1, default=str))
            c = rec["costs"]
            cpu = sum(c.get(k, {}).get("cpu_s", 0.0) for k in ("simulate", "frontend", "solves"))
            print(
                f"[{len(runs)}/{total}] {sc.case.name} seed {seed}: {cpu:.0f} CPU-s"
                + (" [reused]" if rec["reused"] else "")
                + (f" ERROR {rec['error']['error']}" if rec["error"] else "")
                + f"; elapsed {doc['wall_s'] / 60:.1f} min",
                file=sys.stderr,
                flush=True,
            )
    return doc


# --- tables and plots ----------------------------------------------------------------------------


def _records(doc: dict[str, Any], case: str, row: str) -> list[dict[str, Any]]:
    """Per seed {metrics, error} of one (case, method row), as `row_stats` reads them."""
    out = []
    for r in doc["runs"]:
        if r["case"] != case:
            continue
        if r["error"]:
            out.append({"metrics": None, "error": r["error"]["error"]})
            continue
        m = r["methods"].get(row) or {"metrics": None, "error": "not run"}
        err = m.get("error")
        out.append({"metrics": m.get("metrics"), "error": err if err else None})
    return out


def method_stats(doc: dict[str, Any], case: str, row: str) -> dict[str, Any]:
    """`row_stats` of one (case, method row) plus the mean eq. 9 joint rotation (deg)."""
    recs = _records(doc, case, row)
    st = row_stats(recs)
    jc = [
        r["metrics"]["joint_correction_deg"]
        for r in recs
        if r["metrics"] is not None and r["metrics"].get("joint_correction_deg") is not None
    ]
    st["joint_deg"] = sum(jc) / len(jc) if jc else None
    for key in ("joint_error_deg", "direction_error_deg"):
        v = [
            r["metrics"][key]
            for r in recs
            if r["metrics"] is not None and r["metrics"].get(key) is not None
        ]
        st[key] = (sum(v) / len(v), max(v)) if v else (None, None)
    return st


def survey_stats(doc: dict[str, Any], case: str) -> dict[str, Any]:
    """Per case over seeds: registered fractions (mean, min), cycles, landmark views, CPU s."""
    runs = [r for r in doc["runs"] if r["case"] == case]
    st = [r["survey_stats"] for r in runs if r.get("survey_stats")]
    cpu = [
        sum(r["costs"][k]["cpu_s"] for k in ("simulate", "frontend") if k in r["costs"])
        for r in runs
        if "frontend" in r["costs"]  # a reused survey keeps its measured cost (survey.key.json)
    ]

    def mm(key: str) -> tuple[float | None, float | None]:
        v = [x[key] for x in st]
        return (sum(v) / len(v), min(v)) if v else (None, None)

    return {
        "n": len(st),
        "failed": sum(1 for r in runs if r["error"]),
        "registered": mm("registered"),
        "registered_far": mm("registered_far"),
        "cycles": st[0]["cycles"] if st else None,
        "landmark_views": mm("landmark_views")[0],
        "cpu_s": sum(cpu) / len(cpu) if cpu else None,
    }


def _pct(v: tuple[float | None, float | None]) -> str:
    if v[0] is None or v[1] is None:
        return "n/a"
    return f"{100 * v[0]:.1f} / {100 * v[1]:.1f}"


def shortening_text(doc: dict[str, Any]) -> str:
    """The header sentence that states every shortening of the paper survey."""
    length, fps, paper = doc["length_m"], doc["fps"], doc["paper"]
    sp = length / (CHECKPOINT_SECTIONS - 1)
    parts = [
        f"`tunnel.length` {length:g} m instead of {paper['length_m']:g} m",
        f"checkpoints {CHECKPOINT_SECTIONS} sections × 4 markers every {sp:.3g} m from 0 to "
        f"{length:g} m (`checkpoints: {{start_m: 0, spacing_m: {sp:.4g}, count: "
        f"{CHECKPOINT_SECTIONS}}}`; paper config: every 5 m over 30 m)",
    ]
    if fps != paper["fps"]:
        parts.append(
            f"`measurement_camera.fps` {fps:g} instead of {paper['fps']:g} (both cameras: "
            f"{1000 * paper['speed_mps'] / fps:.0f} mm between sections instead of "
            f"{1000 * paper['speed_mps'] / paper['fps']:.1f}; geometry, motion and per-frame "
            "noise unchanged)"
        )
    return "; ".join(parts)


def render(doc: dict[str, Any]) -> str:
    """The markdown tables (and notes) of a study's results document."""
    seeds = doc["seeds"]
    cases = doc["cases"]
    study = doc["study"]
    out = OUT_NAMES[study]
    runs = doc["runs"]
    fresh = [r for r in runs if "frontend" in r["costs"]]  # reused: cost when simulated
    total = sum(
        sum(r["costs"].get(k, {}).get("cpu_s", 0.0) for k in ("simulate", "frontend", "solves"))
        for r in fresh
    )
    lines = [
        f"**{TITLES[study]}** (`tools/paper_studies.py {study}`): config `{doc['config']}`, "
        f"fresh seeds {_seed_text(seeds)}, never used for a decision (tuning set: seeds 7, 8, "
        "9); no default was chosen on these results.",
        "",
        "Shortened to fit both studies in an hour of CPU on this machine: "
        + shortening_text(doc)
        + ". Every other parameter is the paper config's, changed only as each case states. "
        "Runs: `simulation.workers` 1, `frontend.workers` 1, no cloud files.",
        "",
        f"Cost (measured, CPU): {len(fresh)} surveys simulated and front-ended, "
        f"{total / 60:.0f} CPU-min in all (simulate and front-end as measured when each survey "
        f"was made, solves of the last run); wall of the last run {doc['wall_s'] / 60:.0f} min "
        f"({sum(1 for r in runs if r['reused'])} surveys reused). Regenerate: "
        "`nice -n 10 python tools/paper_studies.py "
        f"{study} --work runs/paper_studies/{study} --out docs/studies/{out}` (tables and plots "
        f"from the raw numbers: `python tools/paper_studies.py {study} --from-json "
        f"docs/studies/{Path(out).with_suffix('.json')} --out docs/studies/{out}`).",
        "",
        "**Feasibility** (per case over the seeds: share of the cycles' laser-on sections the "
        "front-end registered, mean / worst seed, overall and in the last "
        f"{100 * FAR_SHARE:.0f} % of every cycle's laser-on sections, the farthest from the "
        "registration camera; marker-corner views detected per survey; simulate + front-end "
        "CPU s per survey)",
        "",
        "| case | cycles | registered % | registered, far end % | marker views | CPU s | "
        "n | failed |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name in cases:
        st = survey_stats(doc, name)
        lines.append(
            f"| {name} | {st['cycles'] if st['cycles'] is not None else 'n/a'} | "
            f"{_pct(st['registered'])} | {_pct(st['registered_far'])} | "
            f"{_fmt(st['landmark_views'])} | {_fmt(st['cpu_s'])} | {st['n']} | "
            f"{st['failed']} |"
        )
    lines += [
        "",
        "**Accuracy** (cells: mean over seeds / worst seed of each survey's checkpoint error, "
        "mean over its checkpoint sections, mm; worst axis = largest of the three axis means; "
        "pose RMS = mean over seeds of the per-section position error RMS, mm; eq. 9 rot. = "
        "mean over seeds and joints of the eq. 9 rotation applied, deg; joint error = rotation "
        "error of Q_{c-1} <- Q_c against the truth after the method, mean over joints, mean / "
        "worst seed, deg; d̄ error = angle of the direction eq. 9 used on each side of a joint "
        "(the window mean d̄, or with arc the fit's reading at the joint) to the true tunnel "
        "axis at the joint section (metrics.json), mean over both sides, joints and seeds, deg)",
        "",
        "| case | method | lateral mm | vertical mm | axial mm | worst axis | pose RMS mm | "
        "eq. 9 rot. deg | joint error deg | d̄ error deg | n | failed |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    sections = [
        m["metrics"]["checkpoint_sections"]
        for r in runs
        for m in r["methods"].values()
        if m.get("metrics") and m["metrics"].get("checkpoint_sections") is not None
    ]
    if sections:
        at = next(i for i, t in enumerate(lines) if t.startswith("**Accuracy**"))
        lines[at] += (
            f" Checkpoint sections per survey and method: {min(sections)}-{max(sections)} of "
            f"{CHECKPOINT_SECTIONS} (a section without a ring within the evaluation's "
            "`max_checkpoint_distance_m` is left out of its survey's mean)."
        )
    errors: dict[tuple[str, str], set[tuple[str, int]]] = {}
    for name in cases:
        for row in doc["methods"]:
            s = method_stats(doc, name, row)
            axes = [
                "n/a" if s[a][0] is None else f"{_fmt(s[a][0])} / {_fmt(s[a][1])}" for a in AXES
            ]
            jd = "—" if s["joint_deg"] is None else f"{s['joint_deg']:.2f}"
            je, de = s["joint_error_deg"], s["direction_error_deg"]
            je_txt = "—" if je[0] is None else f"{je[0]:.2f} / {je[1]:.2f}"
            de_txt = "—" if de[0] is None else f"{de[0]:.1f}"
            lines.append(
                f"| {name} | {row} | "
                + " | ".join(axes)
                + f" | {_fmt(s['worst_axis'])} | {_fmt(s['pose_rms'])} | {jd} | {je_txt} | "
                f"{de_txt} | {s['n']} | {s['failed']} |"
            )
            for seed, rec in zip(seeds, _records(doc, name, row), strict=False):
                if rec["error"]:
                    errors.setdefault((name, str(rec["error"])), set()).add((row, seed))
    lines += case_lines(cases, "Cases:")
    if errors:
        lines += ["", "Failed runs:", ""]
        for (name, msg), where in errors.items():
            one = " ".join(msg.split())
            one = one if len(one) <= 300 else one[:297] + "..."
            rows = ", ".join(sorted({r for r, _ in where}))
            sd = _seed_text(sorted({sd for _, sd in where}))
            lines.append(f"- `{name}` / {rows}, seeds {sd}: {one}")
    plots_md = [f"![{g}]({Path(out).stem}_{g}.png)" for g in doc["groups"]]
    lines += ["", *plots_md]
    return "\n".join(lines) + "\n"


COLORS = {
    "none": "tab:gray",
    "sequential": "tab:orange",
    "sequential (mean)": "tab:orange",
    "sequential (arc)": "tab:red",
    "graph": "tab:blue",
}


def plots(doc: dict[str, Any]) -> dict[str, bytes]:
    """PNG bytes per group of cases (`groups`): against the group's abscissa, one line per
    method (mean over seeds), the worst-axis checkpoint error (the worst seed's worst axis as
    open markers) and the pose RMS (log scale), and the joint rotation error after the method."""
    from tunnelgraph.report.plotting import plt_agg, png

    plt = plt_agg()
    out = {}
    for group, xlabel in doc["groups"].items():
        names = [n for n, c in doc["cases"].items() if c["group"] == group]
        names.sort(key=lambda n: doc["cases"][n]["x"])
        xs = [doc["cases"][n]["x"] for n in names]
        fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
        for row in doc["methods"]:
            st = [method_stats(doc, n, row) for n in names]
            seed_worst = [
                max((s[a][1] for a in AXES if s[a][1] is not None), default=None) for s in st
            ]
            series = (
                (axes[0], [s["worst_axis"] for s in st]),
                (axes[1], [s["pose_rms"] for s in st]),
                (axes[2], [s["joint_error_deg"][0] for s in st]),
                (axes[0], seed_worst),
            )
            color = COLORS.get(row)
            for k, (ax, ys) in enumerate(series):
                pts = [(x, y) for x, y in zip(xs, ys, strict=True) if y is not None and y > 0]
                if not pts:
                    continue
                if k < 3:
                    ax.plot(*zip(*pts, strict=True), "o-", color=color, label=row)
                else:
                    ax.plot(*zip(*pts, strict=True), "o", mfc="none", color=color, alpha=0.6)
        titles = (
            "checkpoint error, worst axis (mm)\nmean over seeds; open: worst seed",
            "pose error RMS (mm), mean over seeds",
            "joint rotation error after the method (deg)\nmean over joints and seeds",
        )
        for ax, title in zip(axes, titles, strict=True):
            ax.set_yscale("log")
            ax.set_xticks(xs, [doc["cases"][n]["label"] for n in names], fontsize=8, rotation=45)
            ax.set_xlabel(xlabel)
            ax.set_title(title, fontsize=9)
            ax.grid(True, which="both", alpha=0.3)
        axes[0].legend(fontsize=8)
        fig.suptitle(
            f"{TITLES[doc['study']]}: seeds {_seed_text(doc['seeds'])}, "
            f"{doc['length_m']:g} m at {doc['fps']:g} fps",
            fontsize=10,
            y=1.06,
        )
        out[group] = png(fig)
    return out


def write_outputs(doc: dict[str, Any], out: Path) -> None:
    """The JSON beside `out`, the table in `out`, the plots beside it (all atomically)."""
    publish(doc, out.with_suffix(".json"), render, str(out))
    for name, data in plots(doc).items():
        write_bytes_atomic(out.parent / f"{out.stem}_{name}.png", data)


# --- command line --------------------------------------------------------------------------------


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = ap.add_subparsers(dest="verb", required=True)
    for name in STUDIES:
        p = sub.add_parser(name, help=f"run the {name} study")
        p.add_argument("--work", default=f"runs/paper_studies/{name}", help="survey folders")
        p.add_argument("--out", default=f"docs/studies/{OUT_NAMES[name]}", help="markdown file")
        p.add_argument("--seeds", default=DEFAULT_SEEDS, help="fresh seeds (ranges, lists)")
        p.add_argument("--length", type=float, help="survey length (m; default per study)")
        p.add_argument("--fps", type=float, help="camera frame rate (Hz; default per study)")
        p.add_argument("--reuse", action="store_true", help="keep complete surveys + front-end")
        p.add_argument("--from-json", help="re-make the table and plots from a results .json")
    p = sub.add_parser("report", help="re-make both tables and plots from their .json")
    p.add_argument("--out", default="docs/studies", help="folder of the tables and .json")
    args = ap.parse_args()

    if args.verb == "report":
        for name in STUDIES:
            out = Path(args.out) / OUT_NAMES[name]
            write_outputs(json.loads(out.with_suffix(".json").read_text()), out)
        return
    out = Path(args.out)
    if out.suffix != ".md":
        ap.error("--out is the markdown table (.md); the raw numbers go beside it as .json")
    if args.from_json:
        write_outputs(json.loads(Path(args.from_json).read_text()), out)
        return
    try:
        seeds = parse_seeds(args.seeds)
    except ValueError as exc:
        ap.error(f"--seeds: {exc}")
    tuned = sorted(set(seeds) & set(TUNING_SEEDS))
    if tuned:
        ap.error(
            f"seeds {', '.join(map(str, tuned))} belong to the tuning set (7, 8, 9); the "
            "studies report fresh seeds only"
        )
    study = STUDIES[args.verb]()
    length = args.length if args.length is not None else study.length_m
    fps = args.fps if args.fps is not None else study.fps
    doc = run_study(study, seeds, length, fps, Path(args.work).resolve(), args.reuse)
    write_outputs(doc, out)


if __name__ == "__main__":
    main()
