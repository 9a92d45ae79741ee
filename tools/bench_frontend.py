"""Front-end benchmark: 2D-3D registration accuracy and speed, travel-direction spread.

    .venv/bin/python tools/bench_frontend.py [--quick]

Simulates one 6 m cycle of the paper geometry per noise setting (registration UAV 2 m or 7 m
behind the ring at the cycle start, so UAV distances of ~1.5-13 m are covered), registers every
frame on one core, tracked from the previous frame (as the front-end does) and, separately, from
the true pose (a perfect initialisation), and prints markdown tables.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from tunnelgraph import geometry as geo
from tunnelgraph.config import parse_config
from tunnelgraph.frontend.lightsection import LightSectionSettings, cross_section
from tunnelgraph.frontend.registration import RegistrationSettings, register
from tunnelgraph.frontend.run import FrontendSettings, TrackingSettings, run_frontend
from tunnelgraph.sim.simulate import simulate


def sim_config(
    standoff: float, q_noise: float, p_noise: float, focal_rel: float, seed: int, laser_err: bool
):
    laser = {} if laser_err else {"offset_m": 0.0, "tilt_x_deg": 0.0, "tilt_y_deg": 0.0}
    return parse_config(
        {
            "simulation": {
                "seed": seed,
                "tunnel": {"length": 6.0},
                "registration_camera": {"pixel_noise_px": q_noise},
                "measurement_camera": {"pixel_noise_px": p_noise},
                "calibration_error": {
                    "measurement": {"focal_rel": focal_rel},
                    "laser": laser,
                    "residual": {"enabled": False},
                },
                "flight": {"registration": {"standoff_m": standoff}},
            }
        }
    ).simulation


def run_registration(sim, stride: int):
    s, t = sim.survey, sim.truth
    f, qc = s.frames, s.registration_camera
    st = RegistrationSettings(focal_px=qc.fx)
    ls = LightSectionSettings()
    rows, prev, n, busy = [], None, 0, 0.0
    for i in range(f.n):
        if not f.laser_on[i] or f.handoff[i]:
            prev = None
            continue
        true = geo.invert_pose(t.wTq[i]) @ t.wTp[i]
        t0 = time.perf_counter()  # the whole per-frame front-end work: triangulate + register
        cs = cross_section(f.p_pixels(i), s.measurement_camera, s.laser, ls)
        q = qc.normalized(f.q_pixels(i))
        res = register(q, cs.p_y, cs.phi, true if prev is None else prev, st, anneal=(1.0,))
        busy += time.perf_counter() - t0
        n += 1
        prev = res.qTp if res.ok else None
        if i % stride == 0:
            ref = register(q, cs.p_y, cs.phi, true, st, anneal=(1.0,))
            d = geo.invert_pose(true) @ res.qTp
            d0 = geo.invert_pose(true) @ ref.qTp
            sig = np.sqrt(np.clip(np.diag(res.cov), 0, None)) if res.ok else np.full(6, np.nan)
            # Where the cross-section lands (what the point cloud sees), not the camera pose:
            # mean distance between the section placed with the estimate and with the truth.
            place = np.linalg.norm(
                geo.transform_points(res.qTp, cs.p_y) - geo.transform_points(true, cs.p_y), axis=1
            ).mean()
            rows.append(
                (
                    np.linalg.norm(true[:3, 3]),
                    res.ok,
                    np.degrees(geo.rotation_angle(d[:3, :3])),
                    np.linalg.norm(d[:3, 3]),
                    np.degrees(geo.rotation_angle(d0[:3, :3])),
                    np.linalg.norm(d0[:3, 3]),
                    np.degrees(np.linalg.norm(sig[:3])),
                    np.linalg.norm(sig[3:]),
                    place,
                )
            )
    fps = n / busy
    return np.array(rows, dtype=float), fps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer settings (a smoke run)")
    args = ap.parse_args()
    # (registration px noise, measurement px noise, focal error, laser-plane error on); the
    # laser-plane error is the default 1 mm offset and 0.05 deg tilts.
    settings = [
        (0.5, 0.3, 0.001, True),
        (0.5, 0.3, 0.0, True),
        (0.5, 0.0, 0.0, True),
        (0.5, 0.0, 0.0, False),
        (1.0, 0.3, 0.001, True),
    ]
    if args.quick:
        settings = settings[:1]
    print("## 2D-3D registration vs distance and noise (one core; errors are means)\n")
    print(
        "| reg px noise | meas px noise | calibration error | distance m | frames ok | rot deg "
        "tracked | rot deg truth-init | trans mm tracked | trans mm truth-init | sigma rot deg | "
        "sigma trans mm | section placement mm |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    speeds = []
    for qn, pn, fe, laser_err in settings:
        for standoff in (2.0, 7.0):
            sim = simulate(sim_config(standoff, qn, pn, fe, seed=11, laser_err=laser_err))
            rows, fps = run_registration(sim, stride=4)
            speeds.append(fps)
            for lo, hi in ((1, 4), (4, 6), (6, 8), (8, 10), (10, 13.5)):
                m = (rows[:, 0] >= lo) & (rows[:, 0] < hi)
                if not m.any():
                    continue
                ok = m & (rows[:, 1] > 0)
                mean = rows[ok].mean(axis=0) if ok.any() else np.full(rows.shape[1], np.nan)
                calib = f"focal {fe}" + (", laser 1 mm/0.05 deg" if laser_err else ", laser exact")
                print(
                    f"| {qn} | {pn} | {calib} | {lo}-{hi} (standoff {standoff:g}) | "
                    f"{ok.sum()}/{m.sum()} | {mean[2]:.3f} | {mean[4]:.3f} | "
                    f"{1000 * mean[3]:.1f} | {1000 * mean[5]:.1f} | {mean[6]:.3f} | "
                    f"{1000 * mean[7]:.1f} | {1000 * mean[8]:.1f} |"
                )
    print(
        f"\nregistration speed, one core, tracked: {np.mean(speeds):.0f} frames/s "
        f"(min {np.min(speeds):.0f}); 720 laser points per ring in both cameras\n"
    )

    print("## Travel direction, angle between d and its window mean (Table I form)\n")
    print("| survey | no stabilisation deg | stabilised deg | paper no stab. | paper stab. |")
    print("|---|---|---|---|---|")
    sim = simulate(parse_config({"simulation": {"seed": 5, "tunnel": {"length": 12.0}}}).simulation)
    m = run_frontend(
        sim.survey, FrontendSettings(tracking=TrackingSettings(workers=2), telemetry=False)
    )
    cells = []
    for key in ("raw", "stab"):
        a = np.degrees(np.concatenate([w.angles for w in m.directions[key]] + [np.zeros(0)]))
        cells.append(f"{a.mean():.2f} ± {a.std():.2f} (n={a.size})")
    print(
        f"| 12 m, 2 cycles, paper defaults | {cells[0]} | {cells[1]} | 0.17 ± 0.10 | 0.14 ± 0.08 |"
    )


if __name__ == "__main__":
    main()
