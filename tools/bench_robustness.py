"""Gross registration errors (issue 16, item 9): the graph's robust losses on surveys where a
fifth of the frames' registrations are wrong, caused in the simulated registration camera.

    .venv/bin/python tools/bench_robustness.py [--seeds 201,202] [--work runs/bench_robustness]
        [--out FILE.md] [--jobs 2] [--fraction 0.23] [--burst 15] [--length 8] [--fps 15]
        [--reuse] [--tuning] [--from-json FILE.json]

Protocol
- Surveys: configs/sim/paper_model_tunnel.yaml shortened as tools/bench_generalization.py
  does (its `shortening`: 8 m, the 7 checkpoint sections spread over it, 15 fps), on fresh
  seeds (default 201, 202; the tuning seeds 7-9 only with --tuning, which labels the table
  as the tuning set, to choose a default on). Per seed three surveys of the
  same flight and pixels: `clean` (no faults), `faulty` (each frame faulty with probability
  `--fraction`) and `faulty_bursts` (bursts of `--burst` frames, 1 s at 15 fps, each faulty
  with that probability: a reflection that stays in view while the UAVs move).
- Faults are sensor-level (`simulation.registration_camera.faults`, sim/simulate.py): on a
  faulty frame the registration camera sees a second laser ring, the ring the laser would
  cast from an emitter 0.1-0.25 m ahead or behind (a reflection of the sheet on a wet
  lining), traced on the true lining, while an arc of 180-270 deg of the true ring is hidden.
  Nothing is injected into the measurements: the front-end's registration runs on these
  pixels, and whatever it makes of them goes to the back-ends.
- Gross registration: a raw registration the front-end passes as `ok` that differs from the
  same frame's registration in the clean survey by more than 5 cm or 1 deg (the clean
  survey's registrations already carry the calibration's systematic error of ~10 cm against
  the truth, so the truth is no reference for "wrong"). The table gives the fraction of the
  `ok` registrations (those the graph uses) that are gross, and how the faulty frames ended.
- Methods: `none`, `sequential` and the graph with `solve.graph.robust.loss` huber, cauchy,
  gnc (TLS) and gnc with Geman-McClure (both with the calibration stage on Cauchy), and gnc
  (TLS) with the calibration stage on Huber (`gnc_cal_huber`) and on Huber
  after a GNC screening of its registrations (`gnc_cal_screened`, the gnc default since it was
  chosen on the tuning seeds); every other setting is the default. Per row the mean
  over seeds of the checkpoint error per axis (mm), the worst axis (largest mean), its ratio
  to the same loss's worst axis on the clean surveys and to clean huber's (the default), the
  solve seconds, and for GNC the registrations it rejected.
- Target (issue 16): worst axis <= 1.5x the clean run's.

Outputs: the markdown table on stdout and in --out (atomically); the raw per-run numbers in
WORK/results.json, from which --from-json re-makes the table. Cost: ~4 min per seed on one
core (three surveys of ~1,400 frames: simulation 8 s, front-end 45-60 s each; twelve solves).
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from bench_generalization import (
    AXES,
    DEFAULT_FPS,
    DEFAULT_LENGTH_M,
    PAPER_CONFIG,
    TUNING_SEEDS,
    _error,
    _timed,
    deep_merge,
    extract,
    parse_seeds,
    publish,
    shortening,
    survey_key,
)

from tunnelgraph import geometry as geo
from tunnelgraph.config import load_config, parse_config
from tunnelgraph.io.atomic import write_text_atomic

DEFAULT_SEEDS = "201,202"
GROSS_M, GROSS_DEG = 0.05, 1.0
# (row name, method, solve.graph.robust overrides)
RUNS: tuple[tuple[str, str, dict[str, Any]], ...] = (
    ("none", "none", {}),
    ("sequential", "sequential", {}),
    ("huber", "graph", {"loss": "huber"}),
    ("cauchy", "graph", {"loss": "cauchy"}),
    ("gnc", "graph", {"loss": "gnc", "gnc": {"calibration_loss": "cauchy"}}),
    ("gnc_gm", "graph", {"loss": "gnc", "gnc": {"loss": "gm", "calibration_loss": "cauchy"}}),
    ("gnc_cal_huber", "graph", {"loss": "gnc", "gnc": {"calibration_loss": "huber"}}),
    ("gnc_cal_screened", "graph", {"loss": "gnc", "gnc": {"calibration_loss": "screened"}}),
)


def cases(fraction: float, burst: int) -> dict[str, dict[str, Any]]:
    """Case name -> `simulation.registration_camera.faults`."""
    return {
        "clean": {},
        "faulty": {"fraction": fraction, "burst_frames": 1},
        "faulty_bursts": {"fraction": fraction, "burst_frames": burst},
    }


def case_data(seed: int, length: float, fps: float, faults: dict[str, Any]) -> dict[str, Any]:
    """The full config (JSON-able dict) of one survey."""
    data = load_config(PAPER_CONFIG).model_dump(mode="json")
    sim = data["simulation"]
    deep_merge(sim, shortening(length, fps))
    deep_merge(sim, {"registration_camera": {"faults": faults}})
    sim["seed"] = seed
    sim["workers"] = 1
    data["frontend"]["workers"] = 1
    data["solve"]["output"].update(cloud=False, las=False)
    return data


@dataclass(frozen=True)
class Job:
    seed: int
    cases: tuple[tuple[str, dict[str, Any]], ...]  # (name, full config); clean first
    work: str
    reuse: bool = False


def pose_delta(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(translation m, rotation deg) of a^-1 b per frame."""
    d = geo.invert_pose(a) @ b
    return np.linalg.norm(d[:, :3, 3], axis=1), np.degrees(geo.rotation_angle(d[:, :3, :3]))


def registration_stats(clean: Any, faulty: Any, plan: Any) -> dict[str, Any]:
    """Gross registrations of a faulty survey against the clean one (same seed)."""
    from tunnelgraph.records import STATUS_CODES

    both = clean.ok & faulty.ok
    dt, da = pose_delta(clean.qTp, faulty.qTp)
    gross = both & ((dt > GROSS_M) | (da > GROSS_DEG))
    bad = plan.faulty if plan is not None else np.zeros(faulty.ok.size, bool)
    status = np.array(STATUS_CODES)[faulty.status]
    return {
        "frames": int(faulty.ok.size),
        "faulty_frames": int(bad.sum()),
        "ok": int(faulty.ok.sum()),
        "gross": int(gross.sum()),
        "gross_fraction": float(gross.sum() / max(int(faulty.ok.sum()), 1)),
        "gross_on_clean_frames": int((gross & ~bad).sum()),
        "gross_frames": [int(i) for i in np.flatnonzero(gross)],
        "faulty_status": {str(s): int((status[bad] == s).sum()) for s in np.unique(status[bad])},
        "gross_median_m": float(np.median(dt[gross])) if gross.any() else None,
        "gross_median_deg": float(np.median(da[gross])) if gross.any() else None,
    }


def run_job(job: Job) -> dict[str, Any]:
    """Simulate, run the front-end and solve every case of one seed; errors are recorded."""
    import yaml

    from tunnelgraph.io.survey import load_survey
    from tunnelgraph.sim.simulate import plan_faults
    from tunnelgraph.stages import frontend_survey, load_inputs, simulate_survey, solve_survey

    logging.getLogger("tunnelgraph").setLevel(logging.ERROR)
    out: dict[str, Any] = {"seed": job.seed, "cases": {}}
    clean_res = None
    for name, data in job.cases:
        rec: dict[str, Any] = {"error": None, "costs": {}, "runs": {}, "registrations": None}
        out["cases"][name] = rec
        root = Path(job.work) / name / f"seed{job.seed}" / "survey"
        key_file = root.parent / "survey.key.json"
        try:
            cfg = parse_config(data, source=f"case {name}")
            key = survey_key(cfg)
            old = json.loads(key_file.read_text()) if key_file.exists() else {}
            if job.reuse and old.get("key") == key and (root / "frontend").is_dir():
                rec["costs"] = old["costs"]
                rec["reused"] = True
            else:
                key_file.unlink(missing_ok=True)
                _, rec["costs"]["simulate"] = _timed(
                    simulate_survey, cfg, root, f"{name}_seed{job.seed}", True
                )
                survey = load_survey(root)
                _, rec["costs"]["frontend"] = _timed(frontend_survey, cfg, survey)
                write_text_atomic(key_file, json.dumps({"key": key, "costs": rec["costs"]}))
            inputs = load_inputs(root)
        except Exception as exc:  # recorded, the table goes on
            rec["error"] = _error(exc)
            continue
        res = inputs.data.registrations("raw")
        if name == "clean":
            clean_res = res
        if clean_res is not None:
            f = inputs.survey.frames
            plan = plan_faults(cfg.simulation, f.n, f.laser_on)  # as the simulator drew it
            rec["registrations"] = registration_stats(clean_res, res, plan)
        for row, method, robust in RUNS:
            d = json.loads(json.dumps(data))
            deep_merge(d["solve"]["graph"], {"robust": robust})
            res_dir = Path(job.work) / name / f"seed{job.seed}" / row
            try:
                solve_survey(parse_config(d), inputs, method, res_dir)
                metrics = json.loads((res_dir / "metrics.json").read_text())
                sol = yaml.safe_load((res_dir / "solution.yaml").read_text())
                m = extract(metrics, sol)
                m["gnc"] = sol.get("gnc")
                rec["runs"][row] = {"metrics": m, "error": None}
            except Exception as exc:  # recorded per run
                rec["runs"][row] = {"metrics": None, **_error(exc)}
    return out


# --- the table ----------------------------------------------------------------------------------


def _mean(v: list[float | None]) -> float | None:
    w = [x for x in v if x is not None]
    return float(np.mean(w)) if w else None


def _f(v: float | None, digits: int = 0, suffix: str = "") -> str:
    return "n/a" if v is None else f"{v:.{digits}f}{suffix}"


def row_values(doc: dict[str, Any], case: str, row: str) -> dict[str, Any]:
    """Means over seeds of one (case, row)."""
    pairs = [
        (r["cases"][case]["runs"].get(row, {}).get("metrics"), r["cases"][case]["registrations"])
        for r in doc["seeds_runs"]
        if case in r["cases"]
    ]
    pairs = [(m, g) for m, g in pairs if m]
    ms = [m for m, _ in pairs]
    axes = {a: _mean([m["checkpoint_mm"][a] for m in ms]) for a in AXES}
    worst = max((v for v in axes.values() if v is not None), default=None)
    rej, hit = [], []  # GNC: rejected registrations, and how many of them are gross
    for m, g in pairs:
        frames = set((m.get("gnc") or {}).get("rejected_registration_frames") or [])
        rej.append(len(frames))
        hit.append(len(frames & set((g or {}).get("gross_frames") or [])))
    gnc = any(m.get("gnc") for m in ms)
    return {
        "axes": axes,
        "worst": worst,
        "seconds": _mean([m["solve_seconds"] for m in ms]),
        "n": len(ms),
        "rejected": _mean(rej) if gnc else None,
        "rejected_gross": _mean(hit) if gnc else None,
        "per_seed_worst": [
            max(v for v in m["checkpoint_mm"].values() if v is not None) for m in ms
        ],
    }


def render(doc: dict[str, Any]) -> str:
    seeds = ", ".join(str(s) for s in doc["seeds"])
    title = "# Gross registration errors: robust losses of the graph (issue 16, item 9)"
    lines = [
        title + (" — TUNING SET (seeds 7-9, in-sample, not a result)" if doc.get("tuning") else ""),
        "",
        f"Made by `{doc['command']}` ({doc['wall_s'] / 60:.0f} min wall, --jobs "
        f"{doc['jobs']}). Config `configs/sim/paper_model_tunnel.yaml` shortened to "
        f"{doc['length_m']:g} m at {doc['fps']:g} fps (tools/bench_generalization.py's "
        f"shortening), {'tuning' if doc.get('tuning') else 'fresh'} seeds {seeds}; every value "
        "a mean over the seeds. Faults are "
        "sensor-level (`simulation.registration_camera.faults`): a second laser ring (emitter "
        "0.1-0.25 m ahead or behind) and 180-270 deg of the true ring hidden on each faulty "
        f"frame; per frame (`faulty`) or in bursts of {doc['burst']} frames (`faulty_bursts`), "
        f"with probability {doc['fraction']:g}. Nothing is injected into the measurements.",
        "",
        "Gross = a raw registration the front-end passes as ok that differs from the same "
        f"frame's registration in the clean survey by > {GROSS_M * 100:.0f} cm or > "
        f"{GROSS_DEG:g} deg. Ratios: worst axis / the clean surveys' worst axis with the same "
        "loss, and / clean huber's (the default). Target: <= 1.5.",
        "",
        *(
            [
                f"The surveys and their front-end were reused from an earlier run of the same "
                f"configs (`--reuse`, {doc['reused']} of {doc['surveys']}); the wall time is "
                "this run's solves.",
                "",
            ]
            if doc.get("reused")
            else []
        ),
        "| case | loss | lateral mm | vertical mm | axial mm | worst axis mm | ratio to clean "
        "(same loss) | ratio to clean huber | solve s | gross registrations | GNC rejected "
        "registrations (of them gross) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    clean = {row: row_values(doc, "clean", row) for row, _, _ in RUNS}
    for case in doc["case_names"]:
        regs = [
            r["cases"][case]["registrations"]
            for r in doc["seeds_runs"]
            if case in r["cases"] and r["cases"][case]["registrations"]
        ]
        gross = _mean([g["gross_fraction"] for g in regs])
        for row, _, _ in RUNS:
            v = row_values(doc, case, row)
            ref, hub = clean[row]["worst"], clean["huber"]["worst"]
            ratio = v["worst"] / ref if v["worst"] is not None and ref else None
            ratio_h = v["worst"] / hub if v["worst"] is not None and hub else None
            lines.append(
                f"| {case} | {row} | {_f(v['axes']['lateral'])} | {_f(v['axes']['vertical'])} | "
                f"{_f(v['axes']['axial'])} | {_f(v['worst'])} | {_f(ratio, 2)} | "
                f"{_f(ratio_h, 2)} | {_f(v['seconds'], 1)} | {_f(gross and 100 * gross, 1, ' %')}"
                f" | {_f(v['rejected'])}"
                + (f" ({_f(v['rejected_gross'])})" if v["rejected"] is not None else "")
                + " |"
            )
    lines += ["", "**Registrations of the faulty surveys, per seed**", ""]
    lines.append(
        "| case | seed | frames | faulty frames | their front-end status | ok registrations | "
        "gross (of ok) | gross on frames without a fault | median gross error |"
    )
    lines.append("|---|---|---|---|---|---|---|---|---|")
    # the clean case's registrations are compared with themselves: not listed
    for case in doc["case_names"][1:]:
        for r in doc["seeds_runs"]:
            g = (r["cases"].get(case) or {}).get("registrations")
            if not g:
                continue
            st = ", ".join(f"{k} {v}" for k, v in sorted(g["faulty_status"].items()))
            med = (
                f"{100 * g['gross_median_m']:.0f} cm / {g['gross_median_deg']:.1f} deg"
                if g["gross_median_m"] is not None
                else "n/a"
            )
            lines.append(
                f"| {case} | {r['seed']} | {g['frames']} | {g['faulty_frames']} | {st} | "
                f"{g['ok']} | {g['gross']} ({100 * g['gross_fraction']:.1f} %) | "
                f"{g['gross_on_clean_frames']} | {med} |"
            )
    lines += ["", "**Worst axis per seed (mm)**", ""]
    lines.append("| case | loss | " + " | ".join(f"seed {s}" for s in doc["seeds"]) + " |")
    lines.append("|---|---|" + "---|" * len(doc["seeds"]))
    for case in doc["case_names"]:
        for row, _, _ in RUNS:
            v = row_values(doc, case, row)
            lines.append(
                f"| {case} | {row} | " + " | ".join(_f(w) for w in v["per_seed_worst"]) + " |"
            )
    errors = [
        f"- {r['seed']} {c}: {e['error']}"
        for r in doc["seeds_runs"]
        for c, rec in r["cases"].items()
        for e in [rec.get("error")] + [x for x in rec["runs"].values() if x.get("error")]
        if e and e.get("error")
    ]
    if errors:
        lines += ["", "**Failures**", "", *errors]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--seeds", default=DEFAULT_SEEDS, help="fresh seeds (never 7-9)")
    ap.add_argument("--work", default="runs/bench_robustness", help="survey/result folders")
    ap.add_argument("--out", help="markdown table file (the raw numbers: WORK/results.json)")
    ap.add_argument("--jobs", type=int, default=2, help="seeds run in parallel")
    ap.add_argument("--fraction", type=float, default=0.23, help="probability of a fault")
    ap.add_argument("--burst", type=int, default=15, help="frames per burst (faulty_bursts)")
    ap.add_argument("--length", type=float, default=DEFAULT_LENGTH_M, help="survey length (m)")
    ap.add_argument("--fps", type=float, default=DEFAULT_FPS, help="camera frame rate (Hz)")
    ap.add_argument("--from-json", help="re-make the table from a results .json, no runs")
    ap.add_argument(
        "--tuning", action="store_true", help="the tuning seeds 7-9 (to choose a default on)"
    )
    ap.add_argument(
        "--reuse", action="store_true", help="keep surveys + front-end made with the same config"
    )
    args = ap.parse_args()
    if args.from_json:
        table = render(json.loads(Path(args.from_json).read_text()))
        sys.stdout.write(table)
        if args.out:
            write_text_atomic(Path(args.out), table)
        return
    try:
        seeds = parse_seeds(args.seeds)
    except ValueError as exc:
        ap.error(f"--seeds: {exc}")
    if args.tuning:
        seeds = list(TUNING_SEEDS)
    elif set(seeds) & set(TUNING_SEEDS):
        ap.error(
            "seeds 7, 8, 9 are the tuning set (defaults may be chosen on them): --tuning runs "
            "them and labels the table so; report on fresh seeds"
        )
    if args.out and Path(args.out).suffix == ".json":
        ap.error("--out is the markdown table; the raw numbers go to WORK/results.json")
    work = Path(args.work).resolve()
    cs = cases(args.fraction, args.burst)
    jobs = [
        Job(
            s,
            tuple((n, case_data(s, args.length, args.fps, f)) for n, f in cs.items()),
            str(work),
            args.reuse,
        )
        for s in seeds
    ]
    t0 = time.perf_counter()
    with cf.ProcessPoolExecutor(max_workers=max(1, min(args.jobs, len(jobs)))) as ex:
        results = list(ex.map(run_job, jobs))
    command = " ".join(["python tools/bench_robustness.py", *sys.argv[1:]])
    doc = {
        "command": command.strip(),
        "seeds": seeds,
        "length_m": args.length,
        "fps": args.fps,
        "fraction": args.fraction,
        "burst": args.burst,
        "jobs": args.jobs,
        "wall_s": time.perf_counter() - t0,
        "case_names": list(cs),
        "tuning": bool(args.tuning),
        "seeds_runs": results,
        "surveys": sum(len(r["cases"]) for r in results),
        "reused": sum(bool(c.get("reused")) for r in results for c in r["cases"].values()),
    }
    publish(doc, work / "results.json", render, args.out)


if __name__ == "__main__":
    main()
