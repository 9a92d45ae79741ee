"""Registration bias against the simulator's ground truth, by depth (issue 14 diagnosis).

    .venv/bin/python tools/diag_registration_bias.py SURVEY [--variant raw|stab]

For every usable registration qTp of a simulated survey (with front-end measurements), the
error E = qTp_true^-1 qTp in P (right perturbation): rotation vector (deg, about P's x, y, z:
OpenCV axes, so y ~ the tunnel's vertical, the yaw of the section) and translation (mm, z ~
depth along the tunnel), mean and spread per depth band of the measurement camera in front of
the registration camera. A bias that grows with depth is a calibration error the registration
converts into pose (a laser-plane tilt moves the ring across the tunnel; a fisheye focal error
scales it), not noise. (`tools/bench_frontend.py` measures the error magnitudes on freshly
simulated cycles; this reads the signed bias of an existing survey's front-end output.)
"""

from __future__ import annotations

import argparse

import numpy as np

from tunnelgraph import geometry as geo
from tunnelgraph.stages import load_inputs

BANDS = ((0.0, 8.0), (8.0, 10.0), (10.0, 12.0), (12.0, 40.0))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("survey", help="simulated survey folder with front-end measurements")
    ap.add_argument("--variant", choices=("raw", "stab"), default="raw")
    a = ap.parse_args()
    inp = load_inputs(a.survey)
    if inp.truth is None:
        raise SystemExit(f"{a.survey}: no ground truth (simulated surveys only)")
    t, res = inp.truth, inp.data.registrations(a.variant)
    rows, depth = [], []
    for i in np.nonzero(res.ok)[0]:
        true = geo.invert_pose(t.wTq[i]) @ t.wTp[i]
        E = geo.invert_pose(true) @ res.qTp[i]
        rows.append(np.r_[np.degrees(geo.log_so3(E[:3, :3])), E[:3, 3] * 1e3])
        depth.append(true[2, 3])
    e, d = np.array(rows), np.array(depth)
    print("| depth m | n | rotation x / y / z deg (mean ± sd) |", end=" ")
    print("translation x / y / z mm (mean ± sd) |")
    print("|---|---|---|---|")
    for lo, hi in BANDS:
        m = (d >= lo) & (d < hi)
        if not m.any():
            continue
        mu, sd = e[m].mean(axis=0), e[m].std(axis=0)
        rot = " / ".join(f"{x:+.2f} ± {s:.2f}" for x, s in zip(mu[:3], sd[:3], strict=True))
        tr = " / ".join(f"{x:+.1f} ± {s:.1f}" for x, s in zip(mu[3:], sd[3:], strict=True))
        print(f"| {lo:.0f}-{hi:.0f} | {int(m.sum())} | {rot} | {tr} |")


if __name__ == "__main__":
    main()
