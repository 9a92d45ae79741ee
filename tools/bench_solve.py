"""Back-end benchmark: graph build / optimise / marginal time and memory, growth with survey
length, and the ablation of the graph's factor families.

    .venv/bin/python tools/bench_solve.py --survey runs/paper_model_tunnel/survey [--quick]

The survey must have front-end measurements and ground truth (e.g. after `make demo`).
Growth with length is measured on the survey's first 1, 2, 3, ... cycles. The ablation switches
one family at a time (on -> off, or off -> on for those off by default) and evaluates every
variant.
"""

from __future__ import annotations

import argparse
import resource
from dataclasses import replace

from tunnelgraph.config import Config
from tunnelgraph.evaluate import evaluate
from tunnelgraph.pipeline import graph_settings, load_solve_input, sequential_settings
from tunnelgraph.solve import solve
from tunnelgraph.survey import load_survey, load_truth

FAMILIES = ("telemetry_odometry", "hover", "handoff", "landmarks", "section_bias", "gravity")


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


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
        sol, _, total = solve("graph", replace(data, cycles=survey.cycles[:k]), None, base, fps)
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
    seq = sequential_settings(Config())
    rows = [("none (chaining)", "none", base), ("sequential (paper)", "sequential", base)]
    rows += [("graph, defaults", "graph", base)]
    rows += [
        (f"graph, {f} toggled", "graph", replace(base, **{f: not getattr(base, f)}))
        for f in FAMILIES
    ]
    for name, method, st in rows:
        sol, variant, secs = solve(method, data, seq, st, fps)
        res = data.stab if variant == "stab" else data.raw
        assert res is not None
        m, _ = evaluate(survey, truth, res, sol, data.windows, variant, solve_seconds=secs)
        nees = m["nees"]["mean"]
        print(
            f"| {name} | {fmt_ck(m)} | {m['pose_error_mm']['rms']:.0f} | "
            f"{m['rotation_error_deg']['final']:.2f} | "
            f"{'—' if nees is None else f'{nees:.1f}'} | {secs:.1f} |"
        )


if __name__ == "__main__":
    main()
