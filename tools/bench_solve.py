"""Back-end benchmark: graph build / optimise / marginal time and memory, growth with survey
length, and the ablation of the graph's factor families.

    .venv/bin/python tools/bench_solve.py --survey runs/paper_model_tunnel/survey
                                          [--copies 1 10 33] [--quick]
                                          [--variants chain+lm chunked+gn]

The survey must have front-end measurements and ground truth (e.g. after `make demo`).
Growth with length: the survey's measured cycles repeated end to end (`tile_input`: every
measurement is relative, so copy k+1 hangs off copy k's last section, as at a hand-off; marker
ids are renamed per copy, frames outside the cycles dropped). 1, 10 and 33 copies of the paper
survey are ~30 m, 300 m and 1 km. Each length and solver variant runs in its own process
(peak RSS per run). Variants (`VARIANTS`): chain+lm = chained initial values and
Levenberg-Marquardt (the defaults), chunked+gn = chunked initial values and Gauss-Newton with
its LM fallback (`solve.graph.init`, `optimizer`), chunked+lm+kf10 = chunked+lm on every 10th
frame, the sections between recovered after (`solve.graph.keyframe_every`; its recovery's
seconds are in the total, its "final cost" is the keyframe graph's); "final cost" is otherwise
the full-rate graph's error at the solution, comparable between variants of one length.
Accuracy is not evaluated on the tiled surveys (their truth is not a tunnel). The ablation
switches one family at a time (`compare.ablation_variants`) and evaluates every variant.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import numpy as np

from tunnelgraph.backend.solve import solve
from tunnelgraph.config import Config
from tunnelgraph.evaluation.compare import ablation_variants
from tunnelgraph.evaluation.tables import cell, checkpoint_stats
from tunnelgraph.io.survey import load_survey, load_truth
from tunnelgraph.records import CycleInfo, FrontendResult, LandmarkRays, Odometry, SolveInput
from tunnelgraph.stages import evaluate_solution, load_solve_input, sequential_settings


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def fmt_ck(m: dict) -> str:  # type: ignore[type-arg]
    return " | ".join(cell(*v) for v in checkpoint_stats(m).values())


def tile_input(data: SolveInput, copies: int) -> SolveInput:
    """The survey's measurements repeated `copies` times end to end (see the module doc)."""
    res, cyc = data.raw, data.cycles
    F = res.qTp.shape[0]
    status = res.status.copy()
    inside = np.zeros(F, bool)
    for c in cyc:
        inside[c.first_frame : c.last_frame + 1] = True
        if c.handoff_first >= 0:
            inside[c.handoff_first : c.handoff_last + 1] = True
    status[~inside & (status == 0)] = 1  # lead-in / lead-out frames: not used

    def rep(a: np.ndarray) -> np.ndarray:
        return np.concatenate([a] * copies)

    n = F * copies
    tiled = FrontendResult(
        np.zeros((0, 3), np.float32),
        np.zeros(0, np.float32),
        np.zeros(n + 1, np.int64),
        rep(res.qTp),
        rep(res.qTp_cov),
        rep(status),
        rep(res.n_obs),
        rep(res.n_inliers),
        rep(res.rms_px),
        rep(res.iterations),
        rep(res.coverage),
    )
    cycles = []
    for k in range(copies):
        for c in cyc:
            h = (
                (c.handoff_first + k * F, c.handoff_last + k * F)
                if c.handoff_first >= 0
                else (-1, -1)
            )
            cycles.append(
                CycleInfo(len(cycles) + 1, c.first_frame + k * F, c.last_frame + k * F, *h)
            )
    odo = {}
    for u, od in data.odometry.items():
        seam_T, seam_c = np.eye(4)[None], np.eye(6)[None]
        T = [od.T] + [np.concatenate([seam_T, od.T])] * (copies - 1)
        C = [od.cov] + [np.concatenate([seam_c, od.cov])] * (copies - 1)
        V = [od.valid] + [np.r_[False, od.valid]] * (copies - 1)
        odo[u] = Odometry(np.concatenate(T), np.concatenate(C), np.concatenate(V))
    lm = data.landmarks
    lms = None
    if lm is not None:
        off = int(lm.id.max()) + 1 if lm.id.size else 0
        lms = LandmarkRays(
            np.concatenate([lm.frame + k * F for k in range(copies)]),
            np.concatenate([lm.id + k * off for k in range(copies)]),
            rep(lm.corners),
            lm.size_m,
            lm.sigma,
        )
    handoff = rep(data.handoff) if data.handoff is not None else None
    return SolveInput(tiled, None, {}, tuple(cycles), handoff, odo, {}, lms)


# name -> solve.graph overrides
VARIANTS: dict[str, dict[str, object]] = {
    "chain+lm": {"init": "chain", "optimizer": "lm"},
    "chunked+gn": {"init": "chunked", "optimizer": "gauss_newton"},
    "chunked+lm": {"init": "chunked", "optimizer": "lm"},
    "chunked+lm+kf10": {"init": "chunked", "optimizer": "lm", "keyframe_every": 10},
}


def length_run(survey_dir: str, copies: int, variant: str = "chain+lm") -> dict:  # type: ignore[type-arg]
    """One tiled solve (run in a child process): timings, sizes, peak RSS, final cost."""
    survey = load_survey(survey_dir)
    data = tile_input(load_solve_input(survey), copies)
    cfg = Config().solve.graph.model_copy(update=VARIANTS[variant])
    t0 = time.perf_counter()
    sol, _, total = solve("graph", data, None, cfg, survey.fps)
    i = sol.info
    init = i.get("init") or {}
    return {
        "variant": variant,
        "copies": copies,
        "cycles": len(data.cycles),
        "frames": int(sol.frames.size),
        "variables": i["variables"],
        "factors": sum(i["factors"].values()),  # type: ignore[union-attr]
        "build": i["seconds_build"],
        "optimise": i["seconds_optimize"],
        "iterations": i["iterations"],
        "optimizer": i.get("optimizer", "lm"),
        "init": init.get("seconds", 0.0),  # type: ignore[union-attr]
        "init_iterations": sum(init.get("iterations", [])),  # type: ignore[union-attr]
        "error_final": i["error_final"],
        "marginals": i["seconds_marginals"],
        "sigma_sections": i.get("marginal_sections", 0),
        "calibration": i.get("calibration_seconds", 0.0),
        "recovery": (i.get("keyframes") or {}).get("seconds", 0.0),  # type: ignore[union-attr]
        "total": round(total, 2),
        "wall": round(time.perf_counter() - t0, 2),
        "rss_mb": round(peak_rss_mb()),
        "section_scale": i.get("section_scale"),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--survey", required=True)
    ap.add_argument("--copies", type=int, nargs="+", default=[1, 10, 33])
    ap.add_argument("--quick", action="store_true", help="skip the ablation")
    ap.add_argument(
        "--variants", nargs="+", choices=list(VARIANTS), default=list(VARIANTS), metavar="V"
    )
    ap.add_argument("--one", type=int, help=argparse.SUPPRESS)  # child process: one length
    ap.add_argument("--variant", default="chain+lm", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one is not None:
        print(json.dumps(length_run(args.survey, args.one, args.variant)))
        return
    survey = load_survey(args.survey)
    length = float(survey.cycles[-1].index) * 6.0

    print("## Graph cost versus survey length (the survey's cycles repeated)\n")
    print(
        "| copies | ~length m | variant | cycles | frames | variables | factors | calibration "
        "stage s | build s | init s (iterations) | optimise s | iterations | optimiser | "
        "marginals s (sections with sigma) | keyframe recovery s | total s | peak RSS MB | "
        "final cost |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for k in args.copies:
        for v in args.variants:
            cmd = [sys.executable, __file__, "--survey", args.survey, "--one", str(k)]
            out = subprocess.run(
                [*cmd, "--variant", v], capture_output=True, text=True, check=False
            )
            if out.returncode != 0:
                tail = out.stderr.strip().splitlines()[-1:]
                print(f"| {k} | {k * length:.0f} | {v} | failed (exit {out.returncode}): {tail} |")
                continue
            r = json.loads(out.stdout.strip().splitlines()[-1])
            print(
                f"| {k} | {k * length:.0f} | {v} | {r['cycles']} | {r['frames']} | "
                f"{r['variables']} | {r['factors']} | {r['calibration']:.1f} | {r['build']:.1f} | "
                f"{r['init']:.1f} ({r['init_iterations']}) | {r['optimise']:.1f} | "
                f"{r['iterations']} | {r['optimizer']} | {r['marginals']:.1f} "
                f"({r['sigma_sections']}) | {r['recovery']:.1f} | "
                f"{r['total']:.1f} | {r['rss_mb']} | {r['error_final']:.7g} |",
                flush=True,
            )
    if args.quick:
        return

    truth = load_truth(args.survey)
    data = load_solve_input(survey)
    base = Config().solve.graph
    fps = survey.fps
    print("\n## Ablation of the graph's factor families (checkpoint error, mm)\n")
    print(
        "| variant | lateral | vertical | axial | pose RMS mm | final rot deg | NEES (6) | "
        "solve s |"
    )
    print("|---|---|---|---|---|---|---|---|")
    seq = sequential_settings(Config())
    rows = [("none (chaining)", "none", base), ("sequential (paper)", "sequential", base)]
    rows += [("graph, defaults", "graph", base)]
    rows += [(label, "graph", c.solve.graph) for label, c in ablation_variants(Config())]
    for name, method, st in rows:
        sol, variant, secs = solve(method, data, seq, st, fps)
        m, _ = evaluate_solution(survey, truth, data, sol, variant, Config(), secs)
        nees = m["nees"]["mean"]
        print(
            f"| {name} | {fmt_ck(m)} | {m['pose_error_mm']['rms']:.0f} | "
            f"{m['rotation_error_deg']['final']:.2f} | "
            f"{'—' if nees is None else f'{nees:.1f}'} | {secs:.1f} |"
        )


if __name__ == "__main__":
    main()
