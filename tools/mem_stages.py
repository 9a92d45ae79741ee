"""Peak memory of each stage of one graph solve on a tiled survey (issue 15's memory).

    .venv/bin/python tools/mem_stages.py --survey runs/paper_model_tunnel/survey --copies 10

The survey's cycles repeated `copies` times (`bench_solve.tile_input`; 10 copies ~300 m, 33 ~1
km), solved with the defaults; a thread samples the resident set every 20 ms, and every call of
the solve's stages (build, chunked initial values, optimise, marginals, the model test's parts,
...) prints its RSS at entry, its sampled peak and its RSS at exit (MB), indented by nesting,
then the run's summary line (`bench_solve.length_run`, whose peak is the kernel's maxrss).
Sampling can miss a peak shorter than 20 ms.
"""

from __future__ import annotations

import argparse
import functools
import importlib
import json
import os
import sys
import threading
import time
from typing import Any

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import bench_solve  # noqa: E402

PAGE = os.sysconf("SC_PAGE_SIZE")
STAGES = {
    "tunnelgraph.backend.graph.solve": [
        "calibration_stage",
        "calibrated_input",
        "run_stage",
        "build",
        "chunked_init",
        "optimize",
        "estimate_noise",
        "self_check",
        "stage_marginals",
        "marginals",
        "to_solution",
        "calibration_uncertainty",
    ],
    "tunnelgraph.backend.graph.variance": [
        "kind_statistics",
        "whitened_system",
        "hat_diagonal_traces",
    ],
    "tunnelgraph.backend.graph.propagate": ["propagated_covariances"],
}


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * PAGE / 2**20


class Sampler:
    """The peak RSS seen while each open stage runs (every open stage, nested ones too)."""

    def __init__(self, period: float = 0.02) -> None:
        self.open: dict[int, float] = {}
        self.lock = threading.Lock()
        self.next = 0
        threading.Thread(target=self._run, args=(period,), daemon=True).start()

    def _run(self, period: float) -> None:
        while True:
            r = rss_mb()
            with self.lock:
                for k, v in self.open.items():
                    if r > v:
                        self.open[k] = r
            time.sleep(period)

    def wrap(self, owner: Any, name: str) -> None:
        fn = getattr(owner, name)

        @functools.wraps(fn)
        def staged(*args: Any, **kwargs: Any) -> Any:
            r0, t0 = rss_mb(), time.perf_counter()
            with self.lock:
                token, self.next = self.next, self.next + 1
                self.open[token] = r0
                level = len(self.open) - 1
            try:
                return fn(*args, **kwargs)
            finally:
                with self.lock:
                    peak = self.open.pop(token)
                print(
                    f"{'  ' * level}{name:28s} entry {r0:7.0f}  peak {peak:7.0f}  exit "
                    f"{rss_mb():7.0f} MB  {time.perf_counter() - t0:7.1f} s",
                    flush=True,
                )

        setattr(owner, name, staged)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--survey", required=True)
    ap.add_argument("--copies", type=int, default=10)
    ap.add_argument("--variant", default="chunked+lm", choices=list(bench_solve.VARIANTS))
    args = ap.parse_args()
    sampler = Sampler()
    for module, names in STAGES.items():
        mod = importlib.import_module(module)
        for n in names:
            sampler.wrap(mod, n)
    variance = importlib.import_module("tunnelgraph.backend.graph.variance")
    sampler.wrap(variance.NormalSolver, "__init__")
    print(json.dumps(bench_solve.length_run(args.survey, args.copies, args.variant)))


if __name__ == "__main__":
    main()
