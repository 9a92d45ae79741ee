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

Then the laser plane (issue 18 item 3) per seed: a sheet tilted N(0, 0.2 deg) about x and y,
0.45 m + N(0, 5 mm) ahead, drawn on `--laser-views` rendered colour images of a board
(small markers, `LASER_BOARD`) held where the sheet crosses it, located through the fisheye
*as this seed calibrated it* (the intrinsics' error is in the result). Targets: tilt within
0.01 deg, offset within 0.3 mm.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np

from tunnelgraph import geometry as geo
from tunnelgraph.calibrate.boards import BoardSpec, detect_board
from tunnelgraph.calibrate.intrinsics import calibrate_intrinsics, params_of
from tunnelgraph.calibrate.laser import fit_laser_plane, laser_points
from tunnelgraph.cameras import FisheyeCamera, PinholeCamera
from tunnelgraph.config import SimulationConfig
from tunnelgraph.records import LaserPlane
from tunnelgraph.sim.boards import (
    BoardLaser,
    BoardLook,
    board_albedo,
    calibration_poses,
    laser_board_poses,
    render_board,
)
from tunnelgraph.sim.simulate import build_cameras

BOARD = BoardSpec("charuco", (9, 7), 0.04, 0.03, "DICT_5X5_100")
LASER_BOARD = BoardSpec("charuco", (8, 6), 0.06, 0.036, "DICT_4X4_50")
Camera = FisheyeCamera | PinholeCamera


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


def run(cam: FisheyeCamera | PinholeCamera, n_views: int, seed: int) -> tuple[str, Camera]:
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
    row = (
        f"| {model} {cam.width}x{cam.height} | {seed} | {len(views)}/{n_views} | "
        f"{fit.rms_px:.3f} | {100 * e[0] / cam.fx:+.4f} | {100 * e[1] / cam.fy:+.4f} | "
        f"{100 * s[0] / cam.fx:.4f} | {e[2]:+.3f} / {e[3]:+.3f} | {s[2]:.3f} / {s[3]:.3f} | "
        f"{fit.max_theta_deg:.0f} | {fit.n_rejected} | {t1 - t0:.0f} + {t2 - t1:.1f} |"
    )
    return row, fit.camera


def run_laser(true_cam: FisheyeCamera, calibrated: FisheyeCamera, n_views: int, seed: int) -> str:
    """The laser plane of one seed (tilts N(0, 0.2 deg), offset 0.45 m + N(0, 5 mm)) from
    `n_views` rendered images of its line on a board, through the camera as calibrated."""
    rng = np.random.default_rng([seed, 20])
    tx, ty = rng.normal(0.0, 0.2, 2)
    offset = 0.45 + rng.normal(0.0, 0.005)
    n = geo.rot_x(np.deg2rad(tx)) @ geo.rot_y(np.deg2rad(ty)) @ [0.0, 0.0, 1.0]
    plane = LaserPlane((float(n[0]), float(n[1]), float(n[2])), float(offset))
    albedo = board_albedo(LASER_BOARD)
    look = BoardLook(light_dn=110.0)
    t0 = time.perf_counter()
    per_view = []
    for cTb in laser_board_poses(true_cam, LASER_BOARD, plane, n_views, rng):
        img = render_board(true_cam, cTb, LASER_BOARD, rng, look, albedo, BoardLaser(plane))
        view = detect_board(img, LASER_BOARD, "v")
        if view is not None:
            per_view.append(laser_points(img, calibrated, view, LASER_BOARD))
    fit = fit_laser_plane(per_view)
    return (
        f"| {true_cam.width}x{true_cam.height} | {seed} | {len(fit.points_per_view)}/{n_views} | "
        f"{fit.n_points} | {fit.tilt_x_deg - tx:+.4f} / {fit.tilt_y_deg - ty:+.4f} | "
        f"{fit.sigma_tilt_x_deg:.4f} / {fit.sigma_tilt_y_deg:.4f} | "
        f"{1e3 * (fit.offset_m - offset):+.3f} | {1e3 * fit.sigma_offset_m:.3f} | "
        f"{1e3 * fit.rms_m:.2f} | {time.perf_counter() - t0:.0f} |"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[701, 702, 703])
    ap.add_argument("--views", type=int, nargs=2, default=[30, 40], help="fisheye, pinhole")
    ap.add_argument("--scale", type=float, default=1.0, help="resolution scale of both cameras")
    ap.add_argument("--laser-views", type=int, default=16, help="laser images per seed (0: none)")
    ap.add_argument("--out", help="also write the table to this markdown file")
    args = ap.parse_args()
    lines = [
        "| camera | seed | views found | RMS px | fx err % | fy err % | σ fx % | "
        "cx / cy err px | σ cx / cy px | max off-axis deg | rejected | render + fit s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    print("\n".join(lines), flush=True)
    calibrated = {}
    for seed in args.seeds:
        fish, pin = unknown_cameras(seed, args.scale)
        for cam, n in ((fish, args.views[0]), (pin, args.views[1])):
            row, est = run(cam, n, seed)
            lines.append(row)
            print(row, flush=True)
            if isinstance(est, FisheyeCamera):
                calibrated[seed] = (fish, est)
    if args.laser_views:
        head = [
            "",
            "| fisheye | seed | images used | points | tilt x / y err deg | σ tilt x / y deg | "
            "offset err mm | σ offset mm | RMS mm | s |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        lines += head
        print("\n".join(head), flush=True)
        for seed, (true_cam, est) in calibrated.items():
            lines.append(run_laser(true_cam, est, args.laser_views, seed))
            print(lines[-1], flush=True)
    if args.out:
        from pathlib import Path

        from tunnelgraph.io.atomic import write_text_atomic

        write_text_atomic(Path(args.out), "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
