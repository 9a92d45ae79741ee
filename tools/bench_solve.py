"""Back-end benchmark: graph build / optimise / marginal time and memory, growth with survey
length, and the ablation of the graph's factor families.

    .venv/bin/python tools/bench_solve.py --survey runs/paper_model_tunnel/survey [--quick]

The survey must have front-end measurements and ground truth (e.g. after `make demo`).
Growth with length is measured on the survey's first 1, 2, 3, ... cycles. The ablation switches
one family off at a time (all on = the default config) and evaluates every variant.
"""

from __future__ import annotations

import argparse
import resource
import time
from dataclasses import replace

from tunnelgraph.config import Config
from tunnelgraph.evaluate import evaluate
from tunnelgraph.graph import GraphInput, GraphSettings, solve_graph
from tunnelgraph.pipeline import graph_settings, load_solve_input
from tunnelgraph.sequential import solve_none, solve_sequential
from tunnelgraph.survey import load_survey, load_truth

FAMILIES = ("telemetry_odometry", "hover", "handoff", "gravity")


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def graph_input(data, cycles) -> GraphInput:  # type: ignore[no-untyped-def]
    return GraphInput(data.raw, cycles, data.handoff, data.odometry, data.gravity)


def fmt_ck(m: dict) -> str:  # type: ignore[type-arg]
    ck = m["checkpoint_error_mm"]
    return " | ".join(
        f"{ck[a]['mean']:.0f} ± {ck[a]['std']:.0f}" for a in ("lateral", "vertical", "axial")
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--survey", required=True)
    ap.add_argument("--quick", action="store_true", help="skip the ablation")
    args = ap.parse_args()
    survey = load_survey(args.survey)
    truth = load_truth(args.survey)
    data = load_solve_input(survey)
    base = graph_settings(Config())
    fps = survey.fps

    print("## Graph cost versus survey length (first k cycles)\n")
    print(
        "| cycles | length m | frames | variables | factors | build s | optimise s | "
        "iterations | marginals s | total s (with bias stage) | peak RSS MB |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for k in range(1, len(survey.cycles) + 1):
        cyc = survey.cycles[:k]
        t0 = time.perf_counter()
        sol = solve_graph(graph_input(data, cyc), base, fps)
        total = time.perf_counter() - t0
        i = sol.info
        n_fac = sum(i["factors"].values())  # type: ignore[union-attr]
        length = k * 6.0
        print(
            f"| {k} | ~{length:.0f} | {sol.frames.size} | {i['variables']} | {n_fac} | "
            f"{i['seconds_build']:.2f} | {i['seconds_optimize']:.2f} | {i['iterations']} | "
            f"{i['seconds_marginals']:.2f} | {total:.2f} | {peak_rss_mb():.0f} |"
        )
    if args.quick:
        return

    print("\n## Ablation of the graph's factor families (checkpoint error, mm)\n")
    print(
        "| variant | lateral | vertical | axial | pose RMS mm | final rot deg | NEES (6) | "
        "solve s |"
    )
    print("|---|---|---|---|---|---|---|---|")
    wins = data.windows
    rows = [("none (chaining)", None), ("sequential (paper)", "seq"), ("graph, all families", base)]
    rows += [(f"graph without {f}", replace(base, **{f: False})) for f in FAMILIES]
    for name, st in rows:
        t0 = time.perf_counter()
        if st is None:
            sol, res, variant = solve_none(data.raw, survey.cycles), data.raw, "raw"
        elif st == "seq":
            assert data.stab is not None
            sol = solve_sequential(data.stab, wins["stab"], survey.cycles)
            res, variant = data.stab, "stab"
        else:
            assert isinstance(st, GraphSettings)
            sol, res, variant = (
                solve_graph(graph_input(data, survey.cycles), st, fps),
                data.raw,
                "raw",
            )
        secs = time.perf_counter() - t0
        m, _ = evaluate(survey, truth, res, sol, wins, variant, solve_seconds=secs)
        nees = m["nees"]["mean"]
        print(
            f"| {name} | {fmt_ck(m)} | {m['pose_error_mm']['rms']:.0f} | "
            f"{m['rotation_error_deg']['final']:.2f} | "
            f"{'—' if nees is None else f'{nees:.1f}'} | {secs:.1f} |"
        )


if __name__ == "__main__":
    main()
