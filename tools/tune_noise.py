"""The noise-model decisions on the tuning set: the graph with its configured sigmas against
the noise model estimated from the survey (`solve.graph.noise`) and against the calibration's
uncertainty propagated into the marginals (`solve.graph.calibration.propagate`), on surveys of
the tuning seeds 7-9 of the paper config (simulate them with `tunnelgraph simulate ... --seed
N` and run `tunnelgraph frontend` first).

    .venv/bin/python tools/tune_noise.py --survey S7 --survey S8 --survey S9 [--work DIR]
        [--variants defaults estimate correlated propagate no-propagate]

Prints per survey and variant the checkpoint error (mm), NEES, the 3-sigma coverage per axis
and the solve time, then the mean over the surveys as markdown tables.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from tunnelgraph.config import load_config
from tunnelgraph.stages import load_inputs, solve_survey

ROOT = Path(__file__).resolve().parents[1]
# name: (row label, updates of solve.graph's sections)
VARIANTS = {
    "defaults": ("defaults (configured sigmas)", {}),
    "estimate": ("`noise.estimate`", {"noise": {"estimate": True}}),
    "correlated": (
        "`noise.estimate`, `correlated`",
        {"noise": {"estimate": True, "correlated": True}},
    ),
    "propagate": ("`calibration.propagate`", {"calibration": {"propagate": True}}),
    "no-propagate": ("`calibration.propagate: false`", {"calibration": {"propagate": False}}),
}
AXES = ("lateral", "vertical", "axial")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--survey", action="append", required=True, help="a tuning survey folder")
    ap.add_argument("--config", default=str(ROOT / "configs/sim/paper_model_tunnel.yaml"))
    ap.add_argument("--work", default=None, help="result folders (default: a temp folder)")
    ap.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=list(VARIANTS))
    args = ap.parse_args()
    base = load_config(args.config)
    work = Path(args.work or tempfile.mkdtemp(prefix="tune_noise."))
    rows: dict[str, list[dict[str, float]]] = {v: [] for v in args.variants}
    for n, root in enumerate(args.survey):
        inputs = load_inputs(root)
        for name in args.variants:
            g = base.solve.graph
            for section, update in VARIANTS[name][1].items():
                g = g.model_copy(update={section: getattr(g, section).model_copy(update=update)})
            out = base.solve.output.model_copy(update={"cloud": False})
            cfg = base.model_copy(
                update={"solve": base.solve.model_copy(update={"graph": g, "output": out})}
            )
            r = solve_survey(cfg, inputs, "graph", work / f"{n}_{name}")
            m = r.metrics or {}
            row = {a: m["checkpoint_error_mm"][a]["mean"] for a in AXES}
            row |= {"nees": m["nees"]["mean"]}
            row |= {f"cov3_{a}": m["coverage"][a][2] for a in AXES}
            row["solve_s"] = m["solve_seconds"]
            print(json.dumps({"survey": root, "variant": name, **row}), flush=True)
            rows[name].append(row)
    print(
        "\n| `solve.graph` | lateral | vertical | axial | NEES (6) | axial 3σ coverage | "
        "solve s |\n|---|---|---|---|---|---|---|"
    )
    for name, rs in rows.items():
        mean = {k: float(np.mean([r[k] for r in rs])) for k in rs[0]}
        c = [r["cov3_axial"] for r in rs]
        s = [r["solve_s"] for r in rs]
        print(
            f"| {VARIANTS[name][0]} | {mean['lateral']:.1f} | {mean['vertical']:.1f} "
            f"| {mean['axial']:.1f} | {mean['nees']:.0f} | {min(c):.2f}–{max(c):.2f} "
            f"| {min(s):.0f}–{max(s):.0f} |"
        )
    print("\n| `solve.graph` | 3σ coverage lateral | vertical | axial |\n|---|---|---|---|")
    for name, rs in rows.items():
        cells = []
        for a in AXES:
            c = [r[f"cov3_{a}"] for r in rs]
            cells.append(f"{min(c):.2f}–{max(c):.2f}")
        print(f"| {VARIANTS[name][0]} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
