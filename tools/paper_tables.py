"""The paper's Tables I and II beside ours, over several simulator seeds.

    .venv/bin/python tools/paper_tables.py [--seeds 7 8 9] [--work runs/paper_tables]
                                           [--config configs/sim/paper_model_tunnel.yaml]
                                           [--reuse] [--readme README.md]
                                           [--about centroid]

For every seed: simulate the config's survey, run the front-end, solve with `none`, the two
single-step ablations, `sequential` and `graph`, evaluate; then print markdown tables (mean ± std
across seeds of each seed's value) and, with --readme, replace the block between the markers
`<!-- paper-tables:begin -->` and `<!-- paper-tables:end -->` in that file.
--reuse keeps surveys and measurements already in --work (same seed) instead of recomputing;
--from-json only re-makes the tables from WORK/seed*/summary.json. --block NAME replaces the
block between `<!-- NAME:begin -->` and `<!-- NAME:end -->` instead (e.g. paper-regime).
--about READING... adds, for each further reading of eq. 5's scale centre, a front-end on a copy
of the survey and the rows of the runs that use stabilised rays, labelled "<run> (<reading>)"
(the unlabelled rows use the config's own reading; the paper's is `origin`).
Runtime: about 4 minutes per seed on 2 cores (simulation 30 s, front-end ~3 min), ~3 more per
further reading.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from tunnelgraph.config import Config, load_config
from tunnelgraph.evaluation.tables import (
    PAPER_I,
    PAPER_I_COMPARED_UNIT,
    PAPER_II,
    PAPER_KEY,
    table_one_rows,
)
from tunnelgraph.io.survey import load_survey
from tunnelgraph.stages import frontend_survey, load_inputs, simulate_survey, solve_survey

RUNS = (  # name, method, stabilization, pose_adjustment
    ("none", "none", False, False),
    ("stabilization only", "sequential", True, False),
    ("pose adjustment only", "sequential", False, True),
    ("sequential", "sequential", True, True),
    ("graph", "graph", False, False),
)
AXES = ("lateral", "vertical", "axial")


def with_switches(cfg: Config, stab: bool, adj: bool) -> Config:
    seq = cfg.solve.sequential.model_copy(update={"stabilization": stab, "pose_adjustment": adj})
    return cfg.model_copy(update={"solve": cfg.solve.model_copy(update={"sequential": seq})})


def with_about(cfg: Config, about: str) -> Config:
    stab = cfg.frontend.stabilization.model_copy(update={"about": about})
    return cfg.model_copy(
        update={"frontend": cfg.frontend.model_copy(update={"stabilization": stab})}
    )


def run_seed(
    cfg: Config, name: str, seed: int, work: Path, reuse: bool, about: tuple[str, ...] = ()
) -> dict[str, dict]:
    """Simulate, front-end, solve and evaluate one seed; the metrics of every run by label.

    about: further readings of eq. 5's scale centre (`frontend.stabilization.about`) beside
    the config's own: each gets its own front-end on a copy of the survey, and the runs that
    use stabilised rays are solved again on it, labelled "<run> (<reading>)"."""
    root = work / f"seed{seed}" / "survey"
    sim_cfg = cfg.simulation.model_copy(update={"seed": seed})
    scfg = cfg.model_copy(update={"simulation": sim_cfg})
    if not (reuse and (root / "survey.yaml").exists()):
        t0 = time.perf_counter()
        simulate_survey(scfg, root, name, force=True)
        logging.info("seed %d: simulated in %.0f s", seed, time.perf_counter() - t0)
    if not (reuse and (root / "frontend" / "measurements.npz").exists()):
        t0 = time.perf_counter()
        frontend_survey(scfg, load_survey(root))
        logging.info("seed %d: front-end in %.0f s", seed, time.perf_counter() - t0)
    out = {}
    inputs = load_inputs(root)
    for label, method, stab, adj in RUNS:
        res = work / f"seed{seed}" / label.replace(" ", "_")
        out[label] = solve_survey(with_switches(scfg, stab, adj), inputs, method, res).metrics
    for reading in about:
        alt, acfg = work / f"seed{seed}" / f"survey_{reading}", with_about(scfg, reading)
        if not (reuse and (alt / "frontend" / "measurements.npz").exists()):
            shutil.rmtree(alt, ignore_errors=True)
            shutil.copytree(root, alt, ignore=shutil.ignore_patterns("frontend"))
            frontend_survey(acfg, load_survey(alt))
        alt_inputs = load_inputs(alt)
        for label, method, stab, adj in RUNS:
            if stab:
                lab = f"{label} ({reading})"
                res = work / f"seed{seed}" / lab.replace(" ", "_").replace("(", "").replace(")", "")
                sw = with_switches(acfg, stab, adj)
                out[lab] = solve_survey(sw, alt_inputs, method, res).metrics
    return out


def pm(values: list[float | None], digits: int = 0) -> str:
    v = np.array([x for x in values if x is not None], float)
    if v.size == 0:
        return "n/a"
    sd = v.std(ddof=1) if v.size > 1 else 0.0
    return f"{v.mean():.{digits}f} ± {sd:.{digits}f}"


def tables(results: dict[int, dict[str, dict]], config: str, command: str) -> str:
    """The markdown tables of every seed's metrics; `command` regenerates them."""
    seeds = sorted(results)
    labels = list(results[seeds[0]])  # RUNS, then the further eq. 5 readings' runs
    extra = [lab[len("sequential (") : -1] for lab in labels if lab.startswith("sequential (")]
    lines = [
        f"Config `{config}`, seeds {', '.join(map(str, seeds))}; every value is the mean ± std "
        f"across seeds of that seed's value (regenerate: `{command}`).",
        "",
        "**Table II — checkpoint error (mm), mean over the checkpoint sections of each survey**: "
        "*pose-only* maps each marker through its section's true and estimated poses; *paper "
        "way* locates it from the measurement camera's detection of its origin and the laser "
        "points nearest it (assumed calibration), so it adds the light section's range error",
        "",
        "| method | metric | lateral (paper x) | vertical | axial | paper x / y / z |",
        "|---|---|---|---|---|---|",
    ]
    for label in labels:
        paper = PAPER_II.get(label)
        ptxt = " / ".join(f"{m} ± {sd}" for m, sd in paper) if paper else ""
        for name, key in (("pose-only", "checkpoint_error_mm"), ("paper way", PAPER_KEY)):
            cells = [
                pm([((results[s][label].get(key) or {}).get(a) or {}).get("mean") for s in seeds])
                for a in AXES
            ]
            lines.append(
                f"| {label} | {name} | "
                + " | ".join(cells)
                + f" | {ptxt if name != 'pose-only' else ''} |"
            )
    lines += [
        "",
        "**Diagnostics** (per seed: mean over the 4 joints; d̄ error = angle of a window's mean "
        "travel direction to the true tunnel axis)",
        "",
        "| method | joint rotation error (deg) | d̄ error (deg) | final rotation error (deg) "
        "| pose error RMS (mm) | cloud to surface p95 (mm) |",
        "|---|---|---|---|---|---|",
    ]
    for label in labels:
        jr, de, fr, pr, cs = [], [], [], [], []
        for s in seeds:
            m = results[s][label]
            jr.append(float(np.mean([j["joint_rotation_error_deg"] for j in m["joints"]])))
            errs = [
                e
                for j in m["joints"]
                for e in (j["d_end_error_deg"], j["d_begin_error_deg"])
                if e is not None
            ]
            de.append(float(np.mean(errs)) if errs else None)
            fr.append(m["rotation_error_deg"]["final"])
            pr.append(m["pose_error_mm"]["rms"])
            cs.append(m["cloud_to_surface_mm"]["p95"])
        lines.append(f"| {label} | {pm(jr, 2)} | {pm(de, 1)} | {pm(fr, 2)} | {pm(pr)} | {pm(cs)} |")
    lines += [
        "",
        "**Table I — travel directions d**: the caption's statistic (mean angle of each inlier d "
        "to its window mean d̄) and the body text's (angular std of the inlier d of each window "
        "about their mean, `rings.angular_std`), each the mean across seeds of that seed's mean; "
        f"the paper's values read as deg and as rad (we compare with the {PAPER_I_COMPARED_UNIT} "
        "reading: its 0.3 rad outlier threshold acts only then)",
        "",
        "| | no stabilisation | stabilised |" + "".join(f" stabilised ({r}) |" for r in extra),
        "|---|---|---|" + "---|" * len(extra),
    ]
    per_seed = [
        table_one_rows(results[s]["sequential"]["direction_angle_deg"]["by_variant"]) for s in seeds
    ]
    per_reading = [
        [
            table_one_rows(results[s][f"sequential ({r})"]["direction_angle_deg"]["by_variant"])
            for s in seeds
        ]
        for r in extra
    ]
    for i, (row_label, _) in enumerate(per_seed[0]):
        digits = 2 if "(deg)" in row_label else 4
        cells = [pm([r[i][1][v][0] for r in per_seed], digits) for v in ("raw", "stab")]
        cells += [pm([r[i][1]["stab"][0] for r in rows], digits) for rows in per_reading]
        lines.append(f"| {row_label} | " + " | ".join(cells) + " |")
    for unit in ("deg", "rad"):
        other, conv, dig = ("rad", np.radians, 4) if unit == "deg" else ("deg", np.degrees, 1)
        cells = [
            f"{PAPER_I[v][0]:.2f} ± {PAPER_I[v][1]:.2f} {unit} "
            f"({conv(PAPER_I[v][0]):.{dig}f} ± {conv(PAPER_I[v][1]):.{dig}f} {other})"
            for v in ("raw", "stab")
        ]
        note = ", compared" if unit == PAPER_I_COMPARED_UNIT else ""
        blank = " |" * len(extra)
        lines.append(f"| paper, read as {unit}{note} | {cells[0]} | {cells[1]} |{blank}")
    return "\n".join(lines) + "\n"


def update_readme(path: Path, block: str, name: str) -> None:
    """Replace the text between `<!-- NAME:begin -->` and `<!-- NAME:end -->` in `path`."""
    BEGIN, END = f"<!-- {name}:begin -->", f"<!-- {name}:end -->"
    text = path.read_text()
    if BEGIN not in text or END not in text:
        raise SystemExit(f"{path}: markers {BEGIN} / {END} not found")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    path.write_text(f"{head}{BEGIN}\n{block}{END}{tail}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="configs/sim/paper_model_tunnel.yaml")
    ap.add_argument("--seeds", type=int, nargs="+", default=[7, 8, 9])
    ap.add_argument("--work", default="runs/paper_tables")
    ap.add_argument("--reuse", action="store_true", help="keep existing surveys/measurements")
    ap.add_argument(
        "--about",
        nargs="*",
        default=[],
        choices=["origin", "landmark", "centroid"],
        help="further readings of eq. 5's scale centre, each with its own front-end and rows",
    )
    ap.add_argument("--readme", help="markdown file whose marked block is replaced")
    ap.add_argument("--block", default="paper-tables", help="name of the marked block")
    ap.add_argument(
        "--from-json", action="store_true", help="tables from WORK/seed*/summary.json, no runs"
    )
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logging.getLogger("tunnelgraph").setLevel(logging.WARNING)
    cfg = load_config(args.config)
    work = Path(args.work)
    results = {}
    for seed in args.seeds:
        summary = work / f"seed{seed}" / "summary.json"
        if args.from_json:
            results[seed] = json.loads(summary.read_text())
            continue
        results[seed] = run_seed(
            cfg, Path(args.config).stem, seed, work, args.reuse, tuple(args.about)
        )
        summary.write_text(json.dumps(results[seed], indent=1))
    command = " ".join(
        ["python tools/paper_tables.py", f"--config {args.config}", "--seeds"]
        + [str(s) for s in args.seeds]
        + ([f"--about {' '.join(args.about)}"] if args.about else [])
        + ["--readme README.md"]
        + ([f"--block {args.block}"] if args.block != "paper-tables" else [])
    )
    block = tables(results, args.config, command)
    sys.stdout.write(block)
    if args.readme:
        update_readme(Path(args.readme), block, args.block)


if __name__ == "__main__":
    main()
