"""Benchmark the simulator: wall time, throughput and output sizes, printed as a table.

    .venv/bin/python tools/bench_simulate.py [CONFIG ...] [--workers N]

Default: configs/sim/paper_model_tunnel.yaml with 1 and 2 workers.
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
from pathlib import Path

from tunnelgraph.config import load_config
from tunnelgraph.io.survey import write_survey
from tunnelgraph.sim.simulate import simulate

ROOT = Path(__file__).resolve().parents[1]


def size_mb(path: Path) -> float:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) / 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "configs", nargs="*", default=[str(ROOT / "configs/sim/paper_model_tunnel.yaml")]
    )
    ap.add_argument("--workers", type=int, nargs="*", default=[1, 2])
    args = ap.parse_args()
    rows = []
    for cpath in args.configs:
        base = load_config(cpath).simulation
        for w in args.workers:
            cfg = base.model_copy(update={"workers": w})
            t0 = time.perf_counter()
            sim = simulate(cfg)
            t1 = time.perf_counter()
            with tempfile.TemporaryDirectory() as tmp:
                out = write_survey(Path(tmp) / "s", sim.survey, sim.truth, extra_files=sim.tlogs)
                t2 = time.perf_counter()
                f = sim.survey.frames
                rows.append(
                    (
                        Path(cpath).name,
                        w,
                        f.n,
                        f.time[-1],
                        t1 - t0,
                        t2 - t1,
                        f.n / (t2 - t0),
                        len(f.p_px) / f.n,
                        len(f.q_px) / f.n,
                        len(f.lm_id),
                        (out / "frames.npz").stat().st_size / 1e6,
                        size_mb(out / "telemetry"),
                        size_mb(out),
                    )
                )
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    head = (
        "config",
        "workers",
        "frames",
        "video s",
        "simulate s",
        "write s",
        "frames/s",
        "p px/frame",
        "q px/frame",
        "landmark dets",
        "frames.npz MB",
        "tlogs MB",
        "total MB",
    )
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for r in rows:
        print(
            f"| {r[0]} | {r[1]} | {r[2]} | {r[3]:.0f} | {r[4]:.1f} | {r[5]:.1f} | {r[6]:.0f} | "
            f"{r[7]:.0f} | {r[8]:.0f} | {r[9]} | {r[10]:.1f} | {r[11]:.2f} | {r[12]:.1f} |"
        )
    print(f"\npeak RSS of this process: {peak:.0f} MB (worker processes not included)")


if __name__ == "__main__":
    main()
