"""Where a solved simulated survey's axial error comes from: per cycle, the sections' axial
position error split into a constant and a part proportional to the registered depth (the
distance from the hovering registration camera to the section), the sections' rotation error
about the tunnel-start axes, and the markers' axial error.

    .venv/bin/python tools/diag_axial.py RUN SURVEY

RUN: a `tunnelgraph solve` output folder (poses.npz, solution.yaml); SURVEY: the simulated
survey it solved (ground_truth/, frames.npz). Prints a markdown table.

Reading it: a depth-proportional part means the registrations' depth is mis-scaled (the
section scale s, or the registration camera's focal length: both scale the ring's depth); a
constant that the markers share means the registration camera's hover poses are off; a pitch
or yaw error moves the checkpoints on the crown / floor or the walls along the axis by its
lever arm even when the section's position is right. The last table compares the front-end's
registered depth with the true one, as measured and as the solution's calibration corrects it
(`solve.apply_calibration`): where the measured depth is right and the corrected one is not,
the calibration put the scale error there. The split uses the evaluation's frame:
the solution mapped into the world through the true pose of Q_1 (`evaluation.metrics`).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml
from numpy.typing import NDArray

from tunnelgraph import geometry as geo
from tunnelgraph.backend.graph.solve import apply_calibration
from tunnelgraph.records import Calibration
from tunnelgraph.tunnel import Alignment

Array = NDArray[np.float64]


@dataclass(frozen=True)
class CycleSplit:
    """One cycle's axial error e = offset + slope * depth (least squares over its sections)."""

    cycle: int
    sections: int
    depth_m: tuple[float, float]
    offset_mm: float
    slope_pct: float  # slope in mm per m of depth, as a per cent of the depth
    rms_left_mm: float


def axial_split(err_mm: Array, depth_m: Array, cycle: NDArray[np.int64]) -> list[CycleSplit]:
    """Per cycle, the least-squares line err = offset + slope * depth; cycles with fewer than
    three sections or less than 1 m of depth range are left out (the line is not determined)."""
    err, depth, cyc = (np.asarray(a) for a in (err_mm, depth_m, cycle))
    if not (err.shape == depth.shape == cyc.shape) or err.ndim != 1:
        raise ValueError("axial_split: err, depth and cycle must be 1-D of one length")
    out = []
    for c in np.unique(cyc):
        m = cyc == c
        d, e = depth[m], err[m]
        if m.sum() < 3 or np.ptp(d) < 1.0:
            continue
        A = np.c_[np.ones(m.sum()), d]
        x, *_ = np.linalg.lstsq(A, e, rcond=None)
        left = e - A @ x
        out.append(
            CycleSplit(
                int(c),
                int(m.sum()),
                (float(d.min()), float(d.max())),
                float(x[0]),
                float(x[1] / 10.0),  # mm per m -> per cent
                float(np.sqrt(np.mean(left**2))),
            )
        )
    return out


def rotation_errors_deg(est_wT: Array, true_wT: Array, wR0: Array) -> Array:
    """(K, 3) each pose's rotation error est * true^-1 as a rotation vector in the tunnel-start
    axes (about the axis = roll, the lateral = pitch, the vertical = yaw), degrees."""
    E = np.einsum("kij,klj->kil", est_wT[:, :3, :3], true_wT[:, :3, :3])
    w = np.array([geo.log_so3(e) for e in E])
    return np.degrees(w @ wR0)


def depth_ratios(
    z_true: Array, z_est: list[Array], width_m: float = 1.0
) -> list[tuple[float, float, int, list[float]]]:
    """Per `width_m` band of true depth (bands with at least 5 frames): (low, high, frames, the
    median of z_est / z_true - 1 for each estimate)."""
    out = []
    for lo in np.arange(np.floor(z_true.min()), z_true.max(), width_m):
        m = (z_true >= lo) & (z_true < lo + width_m)
        if m.sum() >= 5:
            ratios = [float(np.median(z[m] / z_true[m] - 1.0)) for z in z_est]
            out.append((float(lo), float(lo + width_m), int(m.sum()), ratios))
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("survey", type=Path)
    args = ap.parse_args(argv)
    z = np.load(args.run / "poses.npz")
    truth = np.load(args.survey / "ground_truth" / "truth.npz")
    meta = yaml.safe_load((args.survey / "ground_truth" / "truth.yaml").read_text())
    frames_npz = np.load(args.survey / "frames.npz")
    al = meta["alignment"]
    wR0 = Alignment(al["radius"], al["grade"]).frame(0.0)[:3, :3]
    fr = z["frames"].astype(int)
    wq1 = truth["wTq"][int(fr[0])]
    est = np.einsum("ij,kjl->kil", wq1, z["poses"])
    true = truth["wTp"][fr]
    err = ((est[:, :3, 3] - true[:, :3, 3]) @ wR0)[:, 0] * 1e3
    wTq = truth["wTq"][fr]
    depth = np.einsum("kji,kj->ki", wTq[:, :3, :3], true[:, :3, 3] - wTq[:, :3, 3])[:, 2]
    cycle = frames_npz["cycle"][fr]
    rot = rotation_errors_deg(est, true, wR0)
    print(f"{args.run}: axial error of the sections (mm) = offset + slope x registered depth\n")
    print(
        "| cycle | sections | depth m | offset mm | slope % of depth | left RMS mm "
        "| roll / pitch / yaw error deg (mean) |"
    )
    print("|---|---|---|---|---|---|---|")
    for s in axial_split(err, depth, cycle):
        r = rot[cycle == s.cycle].mean(axis=0)
        print(
            f"| {s.cycle} | {s.sections} | {s.depth_m[0]:.1f}–{s.depth_m[1]:.1f} "
            f"| {s.offset_mm:+.1f} | {s.slope_pct:+.2f} | {s.rms_left_mm:.1f} "
            f"| {r[0]:+.2f} / {r[1]:+.2f} / {r[2]:+.2f} |"
        )
    ids = list(truth["landmark_ids"])
    rows = []
    if "landmark_ids" in z.files:
        for k, mid in enumerate(z["landmark_ids"]):
            if int(mid) not in ids:
                continue
            j = ids.index(int(mid))
            e = geo.transform_points(wq1, z["landmark_corners"][k]).mean(axis=0)
            t = truth["landmark_corners"][j].mean(axis=0)
            rows.append((int(mid), float(t @ wR0[:, 0]), float((e - t) @ wR0[:, 0]) * 1e3))
    if rows:
        print("\n| marker | true axial position m | axial error mm |\n|---|---|---|")
        for mid, ch, e in rows:
            print(f"| {mid} | {ch:.2f} | {e:+.1f} |")
    sol = yaml.safe_load((args.run / "solution.yaml").read_text())
    cal = Calibration.from_dict(sol)
    if cal is not None:
        print(f"\nestimated section scale {cal.section_scale:.5f}")
    meas = np.load(args.survey / "frontend" / "measurements.npz")
    q = meas["raw_qTp"]
    ok = np.all(np.isfinite(q), axis=(1, 2))
    wq, wp = truth["wTq"][ok], truth["wTp"][ok]
    z_true = np.einsum("kji,kj->ki", wq[:, :3, :3], wp[:, :3, 3] - wq[:, :3, 3])[:, 2]
    cols = [("measured", q[ok])]
    if cal is not None:
        dcam = meas["raw_qTp_dcam"][ok] if "raw_qTp_dcam" in meas.files else None
        corrected = apply_calibration(q[ok], cal.section_bias, cal.section_scale, dcam, cal.fisheye)
        cols.append(("with the solution's calibration", corrected))
    print(
        "\n| true depth m | frames | " + " | ".join(f"depth {n} (median) %" for n, _ in cols) + " |"
    )
    print("|---|---|" + "---|" * len(cols))
    for lo, hi, n, ratios in depth_ratios(z_true, [c[:, 2, 3] for _, c in cols]):
        print(
            f"| {lo:.0f}–{hi:.0f} | {n} | " + " | ".join(f"{100 * r:+.2f}" for r in ratios) + " |"
        )


if __name__ == "__main__":
    main()
