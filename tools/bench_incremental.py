"""Live-mode benchmark: the graph solved by iSAM2 one cycle at a time (`--incremental`) against
the batch graph solve, on one survey with front-end measurements.

    PYTHONPATH=src .venv/bin/python tools/bench_incremental.py --survey SURVEY [--config C]
                                                               [--set incremental.updates=5]

Prints a markdown table (the log goes to stderr): per-cycle time (updates + the partial
solution's read-out; max, mean), updates per cycle, iSAM2 alone at the last cycle against the
batch result (max position difference over every section, mm; max rotation difference, deg),
the final result (after the final batch pass, when on) against the batch result, iSAM2 alone
and the batch against the optimum (`optimum`: the same calibration, the full-rate graph to
relative tolerance 1e-9), and total times (the calibration stage included in both). The three
solves run in this one process, one after the other; the survey is only read.
"""

from __future__ import annotations

import argparse
import logging
import time
from typing import Any

import numpy as np
import yaml

from tunnelgraph import geometry as geo
from tunnelgraph.backend.graph.families import GraphInput
from tunnelgraph.backend.graph.incremental import calibrate_first
from tunnelgraph.backend.graph.solve import build, optimize, stack_bytes, to_solution, with_stack
from tunnelgraph.backend.solve import solve
from tunnelgraph.config import Config, GraphConfig, load_config
from tunnelgraph.io.survey import load_survey
from tunnelgraph.records import Solution, SolveInput
from tunnelgraph.stages import load_solve_input


def distance(a: Solution, b: Solution) -> tuple[float, float]:
    """(max position difference mm, max rotation difference deg) between two solutions'
    common sections (Q_1 <- P)."""
    common, ia, ib = np.intersect1d(a.frames, b.frames, return_indices=True)
    if common.size != a.frames.size or common.size != b.frames.size:
        raise SystemExit("the two solutions cover different sections")
    d = geo.invert_pose(a.poses[ia]) @ b.poses[ib]
    pos = float(np.linalg.norm(d[:, :3, 3], axis=1).max() * 1e3)
    rot = max(float(np.degrees(np.linalg.norm(geo.log_so3(x[:3, :3])))) for x in d)
    return pos, rot


def optimum(data: SolveInput, g: GraphConfig, fps: float) -> Solution:
    """The batch graph's optimum: the calibration stage as configured (the very calibration of
    the batch and the incremental solve), the full-rate graph to relative tolerance 1e-9."""
    res = data.registrations("raw")
    handoff = data.handoff if data.handoff is not None else np.zeros(res.ok.size, bool)
    gi = GraphInput(res, data.cycles, handoff, data.odometry, data.gravity, data.landmarks)

    def work() -> Solution:
        d2, g2, _, _, _ = calibrate_first(gi, g, fps)
        b = build(d2, g2, fps)
        o = optimize(b, g2.model_copy(update={"relative_tolerance": 1e-9, "max_iterations": 200}))
        return to_solution(b, o, None, 0.0)

    return with_stack(work, stack_bytes(gi))


def with_overrides(cfg: Config, sets: list[str]) -> Config:
    """`cfg` with solve.graph keys set from KEY=VALUE strings (dotted below solve.graph)."""
    graph: dict[str, Any] = cfg.solve.graph.model_dump()
    for s in sets:
        key, value = s.split("=", 1)
        node = graph
        *path, leaf = key.split(".")
        for p in path:
            node = node[p]
        node[leaf] = yaml.safe_load(value)
    g = type(cfg.solve.graph).model_validate(graph)
    return cfg.model_copy(update={"solve": cfg.solve.model_copy(update={"graph": g})})


def main() -> None:
    """Run the batch and the incremental solve and print the comparison table."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--survey", required=True, help="survey folder with front-end measurements")
    ap.add_argument("--config", help="config whose solve.graph section is used (default: defaults)")
    ap.add_argument("--set", action="append", default=[], help="solve.graph KEY=VALUE override")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    cfg = with_overrides(load_config(args.config) if args.config else Config(), args.set)
    survey = load_survey(args.survey)
    data = load_solve_input(survey)
    g = cfg.solve.graph

    t0 = time.perf_counter()
    batch, _, _ = solve("graph", data, graph_config=g, fps=survey.fps)
    t_batch = time.perf_counter() - t0

    partial: list[Solution] = []
    seconds: list[float] = []

    def on_cycle(k: int, sol: Solution, s: float) -> None:
        partial.append(sol)
        seconds.append(s)

    tight = optimum(data, g, survey.fps)

    t1 = time.perf_counter()
    inc, _, _ = solve(
        "graph", data, graph_config=g, fps=survey.fps, incremental=True, on_cycle=on_cycle
    )
    t_inc = time.perf_counter() - t1

    alone = distance(partial[-1], batch)
    final = distance(inc, batch)
    alone_opt = distance(partial[-1], tight)
    batch_opt = distance(batch, tight)
    e_opt = float(tight.info["error_final"])  # type: ignore[arg-type]
    info: dict[str, Any] = inc.info["incremental"]  # type: ignore[assignment]
    updates = [int(p.info["incremental_cycle"]["updates"]) for p in partial]  # type: ignore[index]
    rows = [
        ("cycles", f"{len(partial)}"),
        ("sections", f"{inc.frames.size}"),
        ("per-cycle time, max / mean (s)", f"{max(seconds):.2f} / {np.mean(seconds):.2f}"),
        ("iSAM2 updates per cycle", " ".join(str(u) for u in updates)),
        (
            "iSAM2 alone vs batch: max position (mm) / rotation (deg)",
            f"{alone[0]:.3f} / {alone[1]:.5f}",
        ),
        (
            "iSAM2 alone final cost / batch cost",
            f"{info['isam_error_final']:.6g} / {batch.info['error_final']:.6g} "
            f"({info['isam_error_final'] / batch.info['error_final'] - 1:+.2e})",
        ),
        (
            "iSAM2 alone vs the optimum (full-rate graph to rel. tol. 1e-9): mm / deg",
            f"{alone_opt[0]:.3f} / {alone_opt[1]:.5f}",
        ),
        (
            "batch (default tolerance) vs the optimum: mm / deg",
            f"{batch_opt[0]:.3f} / {batch_opt[1]:.5f}",
        ),
        (
            "cost above the optimum: iSAM2 alone / batch / final",
            f"{info['isam_error_final'] / e_opt - 1:+.2e} / "
            f"{float(batch.info['error_final']) / e_opt - 1:+.2e} / "  # type: ignore[arg-type]
            f"{float(inc.info['error_final']) / e_opt - 1:+.2e}",  # type: ignore[arg-type]
        ),
        (
            f"final result (final pass {'on' if info['final_pass'] else 'off'}, "
            f"{info['final_pass_iterations']} iterations) vs batch: mm / deg",
            f"{final[0]:.4f} / {final[1]:.6f}",
        ),
        ("total time: incremental / batch (s)", f"{t_inc:.1f} / {t_batch:.1f}"),
        ("incremental updates alone, all cycles (s)", f"{info['seconds']:.1f}"),
    ]
    print("| quantity | value |\n|---|---|")
    for k, v in rows:
        print(f"| {k} | {v} |")


if __name__ == "__main__":
    main()
