"""Front-end speed against executor and worker count (issue 15 item 6).

    PYTHONPATH=src .venv/bin/python tools/bench_dask.py [--survey DIR] [--chunks 4] [--profile]

Times the per-frame front-end work (`track_chunk`: light-section triangulation, then the 2D-3D
registration tracked frame to frame, on the raw registration rays) over the first `--chunks`
work units of the survey's frames, on: serial (in this process), a process pool of 1 and of 2
workers, a Dask LocalCluster of 1 and of 2 workers (`frontend/distributed.py`). Every row checks
that its results are the same bytes as the serial row's. Prints a markdown table: frames/s with
the executor's start-up (what a front-end stage pays) and without it, frames/s per core (per
worker), speed-up against the same executor with 1 worker, and the 1-minute load average at the
row's start: the machine may be shared, so the numbers are contended when the load exceeds the
cores. --profile adds the top functions of one chunk, serial, under cProfile.

Default survey: the committed sample (301 frames, cut into 64-frame chunks so that 2 workers
have work to split); with --survey, any survey folder (chunks of frontend.tracking.chunk_frames).
"""

from __future__ import annotations

import argparse
import cProfile
import io
import os
import pstats
import time
from dataclasses import astuple, dataclass
from pathlib import Path

import numpy as np

from tunnelgraph.config import FrontendConfig
from tunnelgraph.frontend.distributed import ExecutorSettings, executor, process_pool
from tunnelgraph.frontend.run import (
    ChunkInput,
    FrameResult,
    registration_rays,
    settings_from_config,
    track_chunk,
    tracking_jobs,
)
from tunnelgraph.io.survey import load_survey

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "datasets" / "sample_tiny"


@dataclass(frozen=True)
class Row:
    """One timed configuration."""

    name: str
    family: str  # rows of one family share the 1-worker baseline of the speed-up
    workers: int
    load: float  # 1-minute load average at the row's start
    frames: int
    total_s: float  # wall time with the executor's start-up and shut-down
    map_s: float  # wall time of the work alone (executor already up)
    same: bool  # results identical to the serial row's


def _jobs(survey_dir: Path, chunk_frames: int | None, chunks: int) -> list[ChunkInput]:
    survey = load_survey(survey_dir)
    cfg = FrontendConfig()
    if chunk_frames is not None:
        cfg = cfg.model_copy(
            update={"tracking": cfg.tracking.model_copy(update={"chunk_frames": chunk_frames})}
        )
    s = settings_from_config(cfg)
    jobs = tracking_jobs(
        survey, registration_rays(survey), s.lightsection, s.registration, s.tracking
    )
    return jobs[:chunks]


def _digest(chunks: list[list[FrameResult]]) -> bytes:
    """Every number of every frame's result, as raw bytes (equal bytes = identical results)."""
    parts: list[bytes] = []
    for fr in (r for c in chunks for r in c):
        parts += [fr.p_y.tobytes(), fr.phi.tobytes(), fr.status.encode()]
        parts += [np.asarray(v).tobytes() for v in astuple(fr.reg)]
    return b"".join(parts)


def _time_pool(jobs: list[ChunkInput], workers: int) -> tuple[float, float, bytes]:
    t0 = time.perf_counter()
    with process_pool(workers) as pool:  # the front-end's own pool (one BLAS thread each)
        list(pool.map(int, [0] * workers))  # start the processes
        t1 = time.perf_counter()
        out = list(pool.map(track_chunk, jobs))
        t2 = time.perf_counter()
    return time.perf_counter() - t0, t2 - t1, _digest(out)


def _time_executor(
    jobs: list[ChunkInput], settings: ExecutorSettings
) -> tuple[float, float, bytes]:
    t0 = time.perf_counter()
    with executor(settings, len(jobs)) as ex:
        t1 = time.perf_counter()
        out = list(ex.map(track_chunk, jobs))
        t2 = time.perf_counter()
    return time.perf_counter() - t0, t2 - t1, _digest(out)


def bench(jobs: list[ChunkInput]) -> list[Row]:
    """Time every configuration on `jobs` (one after the other)."""
    n = sum(len(j.p_px) for j in jobs)
    rows: list[Row] = []
    ref: bytes | None = None
    cases: list[tuple[str, str, int, object]] = [
        ("serial (in-process)", "serial", 1, ExecutorSettings("serial", 1)),
        ("process pool", "processes", 1, "pool"),  # the executor runs 1 worker in-process
        ("processes", "processes", 2, ExecutorSettings("processes", 2)),
        ("dask LocalCluster", "dask", 1, ExecutorSettings("dask", 1)),
        ("dask LocalCluster", "dask", 2, ExecutorSettings("dask", 2)),
    ]
    for name, family, w, how in cases:
        load = os.getloadavg()[0]
        if how == "pool":
            total, busy, out = _time_pool(jobs, w)
        else:
            assert isinstance(how, ExecutorSettings)
            total, busy, out = _time_executor(jobs, how)
        ref = out if ref is None else ref
        rows.append(Row(name, family, w, load, n, total, busy, out == ref))
    return rows


def table(rows: list[Row]) -> str:
    """The markdown table of `rows`."""
    one = {r.family: r for r in rows if r.workers == 1}
    lines = [
        "| executor | workers | load at start | frames | frames/s (with start-up) | "
        "frames/s (work only) | frames/s per core (work only) | speed-up vs 1 worker | "
        "same bytes as serial |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        base = one[r.family]
        fps, fps_map = r.frames / r.total_s, r.frames / r.map_s
        lines.append(
            f"| {r.name} | {r.workers} | {r.load:.2f} | {r.frames} | {fps:.1f} | {fps_map:.1f} | "
            f"{fps_map / r.workers:.1f} | {base.map_s / r.map_s:.2f}x | "
            f"{'yes' if r.same else 'NO'} |"
        )
    return "\n".join(lines) + "\n"


def profile(job: ChunkInput, top: int = 5) -> str:
    """cProfile of one chunk, serial: the `top` functions by own time."""
    pr = cProfile.Profile()
    pr.enable()
    track_chunk(job)
    pr.disable()
    buf = io.StringIO()
    pstats.Stats(pr, stream=buf).sort_stats("tottime").print_stats(top)
    return buf.getvalue()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--survey", type=Path, help="survey folder (default: the committed sample)")
    ap.add_argument("--chunks", type=int, default=4, help="work units to time")
    ap.add_argument("--chunk-frames", type=int, help="frames per unit (default: config's)")
    ap.add_argument("--profile", action="store_true", help="also profile one chunk, serial")
    a = ap.parse_args()
    survey = a.survey or SAMPLE
    chunk_frames = a.chunk_frames if a.chunk_frames or a.survey else 64
    jobs = _jobs(survey, chunk_frames, a.chunks)
    print(
        f"{survey}: {len(jobs)} chunks, {sum(len(j.p_px) for j in jobs)} frames, "
        f"{os.cpu_count()} cores\n"
    )
    print(table(bench(jobs)))
    if a.profile:
        print(profile(jobs[0]))


if __name__ == "__main__":
    main()
