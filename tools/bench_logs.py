"""Accuracy with each flight log missing: the tiny survey solved by the graph with both logs,
without the measurement UAV's log, without the registration UAV's log, and without either.

    PYTHONPATH=src python tools/bench_logs.py --work /tmp/bench_logs [--seeds 3 41 42]

For every seed, configs/sim/tiny.yaml is simulated once (`tunnelgraph simulate --seed`); each
variant is a copy of that survey whose `files.telemetry` lacks the dropped logs (the files are
deleted too). Each copy runs the whole front-end (`tunnelgraph frontend`, 1 worker) and
`tunnelgraph solve --method graph`; the table gives the checkpoint error per axis (mm, mean over
the survey's checkpoint sections: the tiny survey has one) from the solve's metrics.json, and the
clock offsets the front-end used (estimated, s) against the truth. Seed 3 is the tiny config's
own seed; 41 and 42 are fresh seeds (never the tuning seeds 7-9). Prints markdown; writes only
under --work. About 4 CPU-minutes for three seeds.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import yaml

from tunnelgraph.cli import main as cli

ROOT = Path(__file__).resolve().parents[1]
VARIANTS = {
    "both logs": ("measurement", "registration"),
    "no measurement log": ("registration",),
    "no registration log": ("measurement",),
    "no logs": (),
}


def variant(src: Path, dst: Path, keep: tuple[str, ...]) -> Path:
    """A copy of survey `src` at `dst` with only the flight logs of the UAVs in `keep`."""
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("frontend"))
    m = yaml.safe_load((dst / "survey.yaml").read_text())
    tele = m["files"].get("telemetry", {})
    for uav, rel in list(tele.items()):
        if uav not in keep:
            (dst / rel).unlink()
            del tele[uav]
    m["telemetry_clock_offset_s"] = {
        u: v for u, v in m.get("telemetry_clock_offset_s", {}).items() if u in keep
    }
    (dst / "survey.yaml").write_text(yaml.safe_dump(m))
    return dst


def run_seed(seed: int, work: Path, cfg: Path) -> list[dict]:  # type: ignore[type-arg]
    """Simulate one seed and solve every variant; one row per variant."""
    base = work / f"seed{seed}" / "survey"
    if base.exists():
        shutil.rmtree(base)
    sim_cfg = str(ROOT / "configs" / "sim" / "tiny.yaml")
    assert cli(["simulate", sim_cfg, "--out", str(base), "--seed", str(seed), "-q"]) == 0
    truth = yaml.safe_load((base / "ground_truth" / "truth.yaml").read_text())["clock_offset_s"]
    rows = []
    for name, keep in VARIANTS.items():
        root = variant(base, work / f"seed{seed}" / name.replace(" ", "_"), keep)
        out = root.parent / (root.name + "_graph")
        t0 = time.process_time()
        assert cli(["frontend", str(cfg), "--survey", str(root), "-q"]) == 0
        args = ["solve", str(cfg), "--survey", str(root), "--method", "graph"]
        assert cli([*args, "--out", str(out), "--force", "-q"]) == 0
        cpu = time.process_time() - t0
        ck = json.loads((out / "metrics.json").read_text())["checkpoint_error_mm"]
        summ = yaml.safe_load((root / "frontend" / "summary.yaml").read_text())["telemetry"]
        offs = ", ".join(
            f"{u[0]} {summ[u]['clock_offset_s']:.3f} ({summ[u]['clock_offset_s'] - truth[u]:+.3f})"
            for u in sorted(summ)
        )
        rows.append(
            dict(
                seed=seed,
                variant=name,
                lateral=ck["lateral"]["mean"],
                vertical=ck["vertical"]["mean"],
                axial=ck["axial"]["mean"],
                n=ck["n_sections"],
                offsets=offs or "-",
                cpu=cpu,
            )
        )
    return rows


def main() -> None:
    """Parse arguments, run every seed, print the markdown table."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--work", required=True, type=Path, help="scratch folder for the surveys")
    ap.add_argument("--seeds", type=int, nargs="+", default=[3, 41, 42])
    a = ap.parse_args()
    a.work.mkdir(parents=True, exist_ok=True)
    cfg = a.work / "frontend.yaml"
    cfg.write_text("frontend: {workers: 1}\n")
    rows = [r for s in a.seeds for r in run_seed(s, a.work, cfg)]
    head = ("seed", "logs", "lateral mm", "vertical mm", "axial mm", "sections")
    print("| " + " | ".join(head + ("clock offsets used s (error)", "CPU s")) + " |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['seed']} | {r['variant']} | {r['lateral']:.1f} | {r['vertical']:.1f} | "
            f"{r['axial']:.1f} | {r['n']} | {r['offsets']} | {r['cpu']:.0f} |"
        )
    print()
    print("| logs | mean lateral mm | mean vertical mm | mean axial mm |")
    print("|---|---|---|---|")
    for name in VARIANTS:
        sel = [r for r in rows if r["variant"] == name]
        mean = {k: sum(r[k] for r in sel) / len(sel) for k in ("lateral", "vertical", "axial")}
        print(f"| {name} | {mean['lateral']:.1f} | {mean['vertical']:.1f} | {mean['axial']:.1f} |")


if __name__ == "__main__":
    main()
