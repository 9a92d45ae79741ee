"""Laser-line extraction benchmark on rendered frames: accuracy against the renderer's true
centre line and speed, per camera, method and compression.

    .venv/bin/python tools/bench_laserline.py [--config configs/sim/paper_model_tunnel.yaml]
        [--frames 6] [--repeat 3]

Frames of both cameras are rendered (`sim/render.py`, at the config's resolution: the real sizes
for the paper config; the render time per frame is printed too) at `--frames` instants spread
over the survey, then JPEG-compressed at the render config's quality and decoded again, as the
video chapters are. The extracted centres are compared with the true centre line (distance to
the densified polyline): "matched" counts centres within 3 px of it, the RMS is over those, and
"outliers" counts the others. Timings are wall clock of `laser_centres` on a decoded frame,
one process, OpenCV on one thread (decoding not included); target (issue 7): >= 30 frames/s
at the registration camera's full resolution on one core.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import cv2
import numpy as np
from scipy.spatial import cKDTree

from tunnelgraph.config import load_config
from tunnelgraph.frontend.laserline import LineSettings, laser_centres
from tunnelgraph.sim.media import build_scene, exposure_on, laser_view, look_from_config
from tunnelgraph.sim.render import arm_mask, densify, render_view
from tunnelgraph.sim.simulate import (
    arm_sectors,
    body_T_cameras,
    build_cameras,
    build_lasers,
    build_motion,
    build_tunnel,
    place_landmarks,
    plan_timeline,
)


def truth_distance(uv: np.ndarray, line: np.ndarray) -> np.ndarray:
    if len(uv) == 0 or len(line) < 2:
        return np.full(len(uv), np.inf)
    d, _ = cKDTree(densify(line, closed=False, step=0.05)).query(uv)
    return d


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="configs/sim/paper_model_tunnel.yaml")
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    cv2.setNumThreads(1)  # the target is per core
    cfg = load_config(args.config).simulation
    tunnel = build_tunnel(cfg)
    p_cam, _, q_cam, _ = build_cameras(cfg)
    laser, _ = build_lasers(cfg)
    bTp, bTq = body_T_cameras(cfg)
    tl = plan_timeline(cfg)
    motion = build_motion(cfg, tunnel, tl)
    ids, wTm, _ = place_landmarks(cfg, tunnel, tl)
    scene = build_scene(cfg, tunnel, ids, wTm)
    look = look_from_config(cfg.render)
    sectors = arm_sectors(cfg)
    arms = arm_mask(p_cam, sectors)
    times = np.linspace(0.05, 0.95, args.frames) * tl.duration
    frames = {"measurement": [], "registration": []}
    render_s = {"measurement": 0.0, "registration": 0.0}
    for k, t in enumerate(times):
        wTp = motion.measurement(np.array([t]))[0] @ bTp
        wTq = motion.registration(np.array([t]))[0] @ bTq
        on = float(exposure_on(cfg, np.array([t]))[0])
        view, _ = laser_view(tunnel, laser, wTp, cfg.render.ring_points, on)
        for cam, T, a, name in (
            (p_cam, wTp, arms, "measurement"),
            (q_cam, wTq, None, "registration"),
        ):
            t0 = time.perf_counter()
            img, line = render_view(cam, T, scene, look, view, 100 + k, a)
            render_s[name] += time.perf_counter() - t0
            if a is not None:
                iv = np.clip(np.round(line).astype(int), 0, [cam.width - 1, cam.height - 1])
                line = line[~a[iv[:, 1], iv[:, 0]]]
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, cfg.render.jpeg_quality])
            frames[name].append((cv2.imdecode(buf, cv2.IMREAD_COLOR), line))
    print(f"config {args.config}: {args.frames} frames per camera, JPEG q{cfg.render.jpeg_quality}")
    for name, sec in render_s.items():
        print(f"rendering the {name} camera: {1000 * sec / args.frames:.0f} ms/frame")
    print(
        "| camera | size | method | centres/frame | matched | outliers | RMS px | ms/frame | fps |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    base = LineSettings()
    for name, cam in (("registration", q_cam), ("measurement", p_cam)):
        r_img = 0.5 * min(cam.width, cam.height)
        centre = (cam.cx, cam.cy) if name == "measurement" else None
        rr = (0.05 * r_img, r_img) if name == "measurement" else None
        for method in ("barycentre", "steger"):
            s = replace(base, method=method)
            errs, n_out, n_all, dt = [], 0, 0, 0.0
            for img, line in frames[name]:
                laser_centres(img, s, centre, rr)  # warm-up
                t0 = time.perf_counter()
                for _ in range(args.repeat):
                    res = laser_centres(img, s, centre, rr)
                dt += (time.perf_counter() - t0) / args.repeat
                d = truth_distance(res.uv, line)
                errs.append(d[d < 3.0])
                n_out += int(np.sum(d >= 3.0))
                n_all += len(d)
            e = np.concatenate(errs)
            nf = len(frames[name])
            ms = 1000 * dt / nf
            rms = np.sqrt(np.mean(e**2))
            print(
                f"| {name} | {cam.width}x{cam.height} | {method} | {n_all / nf:.0f} "
                f"| {len(e)} | {n_out} | {rms:.3f} | {ms:.0f} | {1000 / ms:.0f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
