"""Camera-calibration benchmark (issue 18 item 2): `calibrate_intrinsics` on rendered ChArUco
views of the survey's two cameras at full resolution, against their known intrinsics.

    .venv/bin/python tools/bench_calibration.py [--seeds 701 702 703] [--views 30 40]
                                                [--scale 1.0] [--out table.md]

Each seed draws an unknown camera around the simulator's default design (focal ±1 %, aspect
±0.3 %, principal point ±5 px, fisheye k1 ±10 %, registration k1 ±10 %), renders `--views`
board poses a careful user would hold (`sim.boards.calibration_poses`: centres spread over
the image / image circle, board about half the image wide, tilted 10-45 deg), detects the
corners with OpenCV and fits. Targets (issue 18): focal within 0.05 %, principal point within
0.3 px. Prints one markdown row per camera and seed.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np

from tunnelgraph.calibrate.boards import BoardSpec, detect_board
from tunnelgraph.calibrate.intrinsics import calibrate_intrinsics, params_of
from tunnelgraph.cameras import FisheyeCamera, PinholeCamera
from tunnelgraph.config import SimulationConfig
from tunnelgraph.sim.boards import board_albedo, calibration_poses, render_board
from tunnelgraph.sim.simulate import build_cameras

BOARD = BoardSpec("charuco", (9, 7), 0.04, 0.03, "DICT_5X5_100")


def unknown_cameras(seed: int, scale: float) -> tuple[FisheyeCamera, PinholeCamera]:
    """The two cameras of one seed: the simulator's defaults, perturbed, at `scale` x their
    resolution."""
    rng = np.random.default_rng([seed, 18])
    fish, _, pin, _ = build_cameras(SimulationConfig(seed=seed))
    out = []
    for cam in (fish, pin):
        f = cam.fx * (1 + rng.normal(0, 0.01))
        fy = f * (1 + rng.normal(0, 0.003))
        w, h = round(cam.width * scale), round(cam.height * scale)
        cx = (w - 1) / 2 + rng.uniform(-5, 5)
        cy = (h - 1) / 2 + rng.uniform(-5, 5)
        if isinstance(cam, FisheyeCamera):
            k = (cam.k[0] * (1 + rng.normal(0, 0.1)), *cam.k[1:])
            out.append(
                replace(cam, width=w, height=h, fx=f * scale, fy=fy * scale, cx=cx, cy=cy, k=k)
            )
        else:
            d = (cam.dist[0] * (1 + rng.normal(0, 0.1)), *cam.dist[1:])
            out.append(
                replace(cam, width=w, height=h, fx=f * scale, fy=fy * scale, cx=cx, cy=cy, dist=d)
            )
    return out[0], out[1]  # type: ignore[return-value]


def run(cam: FisheyeCamera | PinholeCamera, n_views: int, seed: int) -> str:
    model = "fisheye" if isinstance(cam, FisheyeCamera) else "pinhole"
    rng = np.random.default_rng([seed, 19])
    albedo = board_albedo(BOARD)
    t0 = time.perf_counter()
    views = []
    for i, cTb in enumerate(calibration_poses(cam, BOARD, n_views, rng)):
        v = detect_board(render_board(cam, cTb, BOARD, rng, albedo=albedo), BOARD, f"v{i}")
        if v is not None:
            views.append(v)
    t1 = time.perf_counter()
    fov = cam.fov_deg if isinstance(cam, FisheyeCamera) else 180.0
    fit = calibrate_intrinsics(views, BOARD, model, cam.width, cam.height, fov_deg=fov)
    t2 = time.perf_counter()
    e = params_of(fit.camera) - params_of(cam)
    s = fit.sigma
    return (
        f"| {model} {cam.width}x{cam.height} | {seed} | {len(views)}/{n_views} | "
        f"{fit.rms_px:.3f} | {100 * e[0] / cam.fx:+.4f} | {100 * e[1] / cam.fy:+.4f} | "
        f"{100 * s[0] / cam.fx:.4f} | {e[2]:+.3f} / {e[3]:+.3f} | {s[2]:.3f} / {s[3]:.3f} | "
        f"{fit.max_theta_deg:.0f} | {fit.n_rejected} | {t1 - t0:.0f} + {t2 - t1:.1f} |"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[701, 702, 703])
    ap.add_argument("--views", type=int, nargs=2, default=[30, 40], help="fisheye, pinhole")
    ap.add_argument("--scale", type=float, default=1.0, help="resolution scale of both cameras")
    ap.add_argument("--out", help="also write the table to this markdown file")
    args = ap.parse_args()
    lines = [
        "| camera | seed | views found | RMS px | fx err % | fy err % | σ fx % | "
        "cx / cy err px | σ cx / cy px | max off-axis deg | rejected | render + fit s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    print("\n".join(lines), flush=True)
    for seed in args.seeds:
        fish, pin = unknown_cameras(seed, args.scale)
        for cam, n in ((fish, args.views[0]), (pin, args.views[1])):
            lines.append(run(cam, n, seed))
            print(lines[-1], flush=True)
    if args.out:
        from pathlib import Path

        from tunnelgraph.io.atomic import write_text_atomic

        write_text_atomic(Path(args.out), "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
