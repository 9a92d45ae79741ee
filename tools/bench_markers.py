"""ArUco corner bias on rendered markers: how far inward (towards the marker's centre) the
detected corners lie, against marker size, optical blur, noise and JPEG.

    .venv/bin/python tools/bench_markers.py [--seeds 5]

One printed marker (DICT_4X4_50, 0.4 m, white quiet zone) faces a 480 x 270 pinhole camera
(f = 300 px) at 3, 7 and 11 m in the default tunnel, lit by one lamp, not saturated. It is
rendered by `render.render_view` and detected by `landmarks.detect_markers`, with OpenCV's
sub-pixel corner refinement ("subpix") and with the corners of the fitted edges ("edges").
The bias is the mean over the 4 corners and the seeds of the error's component towards the
marker's centre (px); positive = the marker measures small.
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np

from tunnelgraph import geometry as geo
from tunnelgraph.cameras import PinholeCamera
from tunnelgraph.config import SimulationConfig
from tunnelgraph.frontend.landmarks import detect_markers
from tunnelgraph.sim.render import Look, Marker, aruco_sheet, make_scene, render_view
from tunnelgraph.sim.simulate import build_tunnel

CAM = PinholeCamera(480, 270, 300.0, 300.0, 239.5, 134.5, (-0.05, 0.01, 0.0, 0.0, 0.0))
WTC = geo.make_pose(np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]]), (5.0, 0.0, 3.0))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=5)
    args = ap.parse_args()
    tunnel = build_tunnel(SimulationConfig())
    albedo, ratio = aruco_sheet("DICT_4X4_50", 7)
    cases = (("sharp", 0.0, 0, False), ("blur 0.7 px", 0.7, 0, False))
    cases += (("blur, noise", 0.7, 1, False), ("blur, noise, JPEG q92", 0.7, 1, True))
    refines = ("subpix", "edges")
    heads = [f"{c[0]}, {r}" for c in cases for r in refines]
    print("| marker side px | " + " | ".join(heads) + " |")
    print("|---" * (len(heads) + 1) + "|")
    for ahead in (3.0, 7.0, 11.0):
        c = np.array([5.0 + ahead, 0.3, 3.2])
        h, hs = 0.2, 0.2 * ratio
        sq = np.array([[0, 1, 1], [0, -1, 1], [0, -1, -1], [0, 1, -1]], float)
        inner = c + h * sq
        scene = make_scene(
            tunnel,
            [[6.0, 3.0, 4.0]],
            [],
            (Marker(c + hs * sq, albedo),),
            Look(),
            np.random.default_rng(0),
        )
        want, _ = CAM.project(geo.transform_points(geo.invert_pose(WTC), inner))
        side = float(np.linalg.norm(want - np.roll(want, -1, axis=0), axis=1).mean())
        cells = []
        for _, blur, noise, jpeg in cases:
            look = Look(
                blur_px=blur, read_noise_dn=1.5 * noise, shot_gain=0.08 * noise, lamp_power=3000.0
            )
            bias: dict[str, list[float]] = {r: [] for r in refines}
            for seed in range(args.seeds):
                img, _ = render_view(CAM, WTC, scene, look, None, seed=seed)
                if jpeg:
                    _, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 92])
                    img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
                for r in refines:
                    det = detect_markers(img, "DICT_4X4_50", refine=r)  # type: ignore[arg-type]
                    if len(det.ids) == 0:
                        continue
                    u = want.mean(axis=0) - want
                    u /= np.linalg.norm(u, axis=1, keepdims=True)
                    bias[r].append(float(np.sum((det.corners[0] - want) * u, axis=1).mean()))
            for r in refines:
                b = bias[r]
                cells.append(f"{np.mean(b):.2f} ({len(b)}/{args.seeds})" if b else "not found")
        print(f"| {side:.0f} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
