"""Laser-line extraction benchmark: accuracy (RMS distance of the centres to the true centre
curve) and speed of the radial grey barycentre and Steger's detector on rendered rings.

    .venv/bin/python tools/bench_laserline.py [--repeat 3]

Rings are rendered as in tests/test_laserline.py (a Gaussian cross-profile across a wavy
circle on a dark background, white noise, optional saturation), at the registration camera's
full resolution (2720 x 1530) and the fisheye's (2880 x 2880). Timings are single-process wall
clock; target (issue 7): >= 30 frames/s at the registration camera's resolution on one core.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import test_laserline as T  # noqa: E402
from test_laserline import normal_error  # noqa: E402

from tunnelgraph.laserline import radial_centres, steger_centres  # noqa: E402


def ring_image(shape, peak, sigma, noise, clip, seed=0):
    T.C = np.array([shape[1] / 2, shape[0] / 2])
    return T.render(peak=peak, sigma=sigma, noise=noise, clip=clip, seed=seed, shape=shape)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    print("| image | line sigma px | noise | saturated | method | centres | RMS px | ms/frame |")
    print("|---|---|---|---|---|---|---|---|")
    for shape in ((1530, 2720), (2880, 2880)):
        for sigma, noise, clip in ((1.5, 2.0, None), (1.5, 8.0, None), (3.0, 2.0, 120.0)):
            img = ring_image(shape, 200.0, sigma, noise, clip)
            for name, fn in (
                ("barycentre", lambda im: radial_centres(im, T.C, 200, 360, n_rays=720)),
                ("steger", lambda im, s=sigma * (2 if clip else 1): steger_centres(im, s, 5.0)),
            ):
                fn(img)  # warm-up (imports, caches)
                t = time.perf_counter()
                for _ in range(args.repeat):
                    got = fn(img)
                ms = 1000 * (time.perf_counter() - t) / args.repeat
                e = normal_error(got.uv)
                rms = float(np.sqrt(np.mean(e**2))) if e.size else float("nan")
                print(
                    f"| {shape[1]}x{shape[0]} | {sigma} | {noise} | {clip is not None} | {name} "
                    f"| {len(got.uv)} | {rms:.3f} | {ms:.0f} |",
                    flush=True,
                )


if __name__ == "__main__":
    main()
