"""The front-end's cross-sections against the true lining, by angle around the ring: how far a
single section-scale parameter is from describing the triangulation's error on a simulated
survey (run `tunnelgraph frontend` on it first).

    .venv/bin/python tools/diag_section_shape.py SURVEY [--every 400]

For every `every`-th frame: each triangulated ring point (front-end, measurement camera P)
against the true laser ray at the same ring angle cast onto the true lining (the simulator's
world, seen from the true pose), as the radial error r_measured / r_true - 1. Prints the
median per 30° of ring angle with the true radius, then the least-squares split of the errors
into one scale (what `section_scale` models) and an in-plane shift (a dipole around the ring)
and what is left.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from tunnelgraph import geometry as geo
from tunnelgraph.config import load_config
from tunnelgraph.io.survey import load_truth
from tunnelgraph.sim.simulate import build_tunnel, ring_world


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("survey", type=Path)
    ap.add_argument("--every", type=int, default=400)
    args = ap.parse_args()
    root = args.survey
    cfg = load_config(root / "ground_truth" / "config.resolved.yaml").simulation
    tunnel = build_tunnel(cfg)
    truth = np.load(root / "ground_truth" / "truth.npz")
    meas = np.load(root / "frontend" / "measurements.npz")
    plane = load_truth(root).laser
    off = meas["p_offsets"]
    rows = []
    for k in range(0, len(off) - 1, args.every):
        y = meas["p_y"][off[k] : off[k + 1]].astype(float)
        phi = meas["p_phi"][off[k] : off[k + 1]].astype(float)
        if len(y) < 50:
            continue
        w = ring_world(tunnel, truth["wTp"][k][None], plane, phi[None])[0]
        yt = geo.transform_points(geo.invert_pose(truth["wTp"][k]), w)
        ok = np.isfinite(yt).all(axis=1)
        r_t = np.linalg.norm(yt[ok, :2], axis=1)
        rows.append(np.c_[phi[ok], r_t, np.linalg.norm(y[ok, :2], axis=1) / r_t - 1.0])
    a = np.vstack(rows)
    deg = np.degrees(a[:, 0]) % 360
    print("| ring angle | points | true radius m | radial error (median) |\n|---|---|---|---|")
    for lo in range(0, 360, 30):
        s = (deg >= lo) & (deg < lo + 30)
        if s.any():
            print(
                f"| {lo}–{lo + 30}° | {s.sum()} | {a[s, 1].mean():.2f} "
                f"| {100 * np.median(a[s, 2]):+.2f} % |"
            )
    # radial error e = scale + (dx cos phi + dy sin phi) / r  (a shift of the ring in its plane)
    A = np.c_[np.ones(len(a)), np.cos(a[:, 0]) / a[:, 1], np.sin(a[:, 0]) / a[:, 1]]
    x, *_ = np.linalg.lstsq(A, a[:, 2], rcond=None)
    left = a[:, 2] - A @ x
    print(
        f"\nscale {100 * x[0]:+.2f} %, in-plane shift ({1e3 * x[1]:+.1f}, {1e3 * x[2]:+.1f}) mm; "
        f"radial error RMS {100 * np.sqrt(np.mean(a[:, 2] ** 2)):.2f} % -> after the scale "
        f"alone {100 * np.std(a[:, 2]):.2f} % -> after scale and shift "
        f"{100 * np.sqrt(np.mean(left**2)):.2f} %"
    )


if __name__ == "__main__":
    main()
