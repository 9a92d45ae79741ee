"""How wrong the measured cross-sections are before any correction, by distance from the fisheye:
the same laser pixels of a simulated survey triangulated through the survey's (assumed) fisheye
and laser plane and through the simulator's true ones (ground_truth/config.resolved.yaml), the
relative radial error binned by the true radius. A diagnosis of the measurement camera's
calibration errors (docs/generalization.md, "Why Maoliling misses"); needs ground truth.

    python tools/diag_ring_error.py SURVEY [--every 100] [--bin-m 1]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from tunnelgraph.config import load_config
from tunnelgraph.frontend.lightsection import triangulate
from tunnelgraph.frontend.run import LightSectionSettings
from tunnelgraph.sim.simulate import build_cameras, build_lasers


def radial_errors(survey: Path, every: int = 100) -> np.ndarray:
    """(n, 2) true radius (m) and relative radial error (measured / true - 1) of the laser
    pixels of every `every`-th frame."""
    cfg = load_config(survey / "ground_truth" / "config.resolved.yaml").simulation
    p_true, p_assumed, _, _ = build_cameras(cfg)
    l_true, l_assumed = build_lasers(cfg)
    with np.load(survey / "frames.npz") as z:
        off, px = z["p_offsets"], z["p_px"]
    st = LightSectionSettings()
    rows = []
    for f in range(0, len(off) - 1, every):
        p = px[off[f] : off[f + 1]].astype(float)
        a, ok_a = triangulate(p, p_assumed, l_assumed, st)
        t, ok_t = triangulate(p, p_true, l_true, st)
        ok = ok_a & ok_t
        ra, rt = np.hypot(a[ok, 0], a[ok, 1]), np.hypot(t[ok, 0], t[ok, 1])
        rows.append(np.c_[rt, ra / rt - 1.0])
    return np.vstack(rows) if rows else np.zeros((0, 2))


def table(err: np.ndarray, bin_m: float = 1.0) -> str:
    """A markdown table of the mean relative radial error (per mille) per radius bin."""
    out = ["| true radius (m) | mean radial error (‰) | points |", "|---|---|---|"]
    if err.shape[0] == 0:
        return "\n".join(out)
    lo = np.floor(err[:, 0].min() / bin_m) * bin_m
    while lo < err[:, 0].max():
        m = (err[:, 0] >= lo) & (err[:, 0] < lo + bin_m)
        if m.sum() >= 20:
            out.append(f"| {lo:.1f}–{lo + bin_m:.1f} | {1e3 * err[m, 1].mean():+.2f} | {m.sum()} |")
        lo += bin_m
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("survey", type=Path)
    ap.add_argument("--every", type=int, default=100, help="every n-th frame (default 100)")
    ap.add_argument("--bin-m", type=float, default=1.0, help="radius bin (m, default 1)")
    a = ap.parse_args(argv)
    truth = a.survey / "ground_truth" / "config.resolved.yaml"
    if not (a.survey / "frames.npz").is_file() or not truth.is_file():
        print(
            f"{a.survey}: needs frames.npz and {truth.name} (a simulated survey)", file=sys.stderr
        )
        return 2
    if a.every < 1 or not a.bin_m > 0:
        print("--every must be >= 1 and --bin-m > 0", file=sys.stderr)
        return 2
    print(table(radial_errors(a.survey, a.every), a.bin_m))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
