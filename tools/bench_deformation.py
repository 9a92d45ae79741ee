"""Deformation benchmark (issue 19, item 3): lining bumps found in the graph's cloud, and
false alarms on an undeformed tunnel.

    .venv/bin/python tools/bench_deformation.py simulate --work runs/bench_deformation
        [--seeds 401-404] [--undeformed 401-402] [--tuning]
    .venv/bin/python tools/bench_deformation.py report --work runs/bench_deformation
        [--seeds ...] [--undeformed ...] [--tuning] [--out FILE.md]

Protocol
- Surveys: the paper config (configs/sim/paper_model_tunnel.yaml: 30 m, 30 fps, 5 cycles),
  solved with `graph` only. A *deformed* survey of seed N adds 5 bumps to the lining drawn
  from `numpy.random.default_rng(N)`: chainages 2-28 m at least 4 m apart, polar angle
  uniform over the ring, amplitude 20-60 mm of either sign (inward or outward), widths
  (sigma along the tunnel and along the lining) 0.3-0.8 m. An *undeformed* survey is the
  paper config of that seed as is.
- Tuning set: seeds 7, 8, 9 (deformed and undeformed). The analysis defaults
  (`deliver.deformation`: threshold, background window, minimum area) may be chosen on these
  only; `--tuning` runs exactly them and labels the table as in-sample.
- Report set: fresh seeds, by default 401-404 deformed and 401-402 undeformed.
- Truth: the simulator moves the lining along the radius about the profile centre (a
  `tunnel.Bump`); the analysis measures along the design's normal, so a bump's true amplitude
  is its radial amplitude times the cosine between the radius and the normal at its centre
  (1 on the arch and the walls, 0.69-0.74 on the invert of the 8.8 m x 6.4 m horseshoe).
  Bumps count as >= 20 mm by that normal amplitude.
- Matching: a detection matches a true bump when its chainage is within 0.5 m and its arc
  distance along the lining within 0.5 m; each bump takes its nearest detection. Per bump of
  |amplitude| >= 20 mm: detected, amplitude error (mm), chainage error (m), arc position
  error (m). False alarms: detections matching no bump, per survey and per 100 m of tunnel,
  on the undeformed surveys and on the deformed surveys away from their bumps.
- Targets (the issue): for bumps >= 20 mm, amplitude within 5 mm and position within 0.2 m.
"""

from __future__ import annotations

import argparse
import copy
import json
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]
PAPER_CONFIG = REPO / "configs" / "sim" / "paper_model_tunnel.yaml"
TUNING = (7, 8, 9)


def seeds_of(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        if "-" in part:
            a, b = part.split("-")
            out += list(range(int(a), int(b) + 1))
        elif part:
            out.append(int(part))
    return out


def bumps_for(seed: int, n: int = 5) -> list[dict[str, float]]:
    """The seed's bumps (see the module doc), as `simulation.tunnel.deformations` entries."""
    rng = np.random.default_rng(seed)
    chain: list[float] = []
    while len(chain) < n:
        c = float(rng.uniform(2.0, 28.0))
        if all(abs(c - x) >= 4.0 for x in chain):
            chain.append(c)
    out = []
    for c in sorted(chain):
        amp = float(rng.uniform(0.02, 0.06)) * (1.0 if rng.random() < 0.5 else -1.0)
        out.append(
            {
                "chainage": round(c, 3),
                "angle_deg": round(float(rng.uniform(-180.0, 180.0)), 2),
                "amplitude": round(amp, 4),
                "sigma_axial": round(float(rng.uniform(0.3, 0.8)), 3),
                "sigma_arc": round(float(rng.uniform(0.3, 0.8)), 3),
            }
        )
    return out


def case_config(seed: int, deformed: bool) -> dict[str, Any]:
    cfg = yaml.safe_load(PAPER_CONFIG.read_text())
    cfg = copy.deepcopy(cfg)
    cfg["simulation"]["seed"] = seed
    if deformed:
        cfg["simulation"]["tunnel"]["deformations"] = bumps_for(seed)
    cfg.setdefault("solve", {})["methods"] = ["graph"]
    return cfg


def case_dir(work: Path, seed: int, deformed: bool) -> Path:
    return work / f"{'deformed' if deformed else 'undeformed'}_seed{seed}"


def simulate(work: Path, cases: list[tuple[int, bool]]) -> None:
    for seed, deformed in cases:
        d = case_dir(work, seed, deformed)
        d.mkdir(parents=True, exist_ok=True)
        (d / "config.yaml").write_text(yaml.safe_dump(case_config(seed, deformed)))
        if (d / "run" / "graph" / "poses.npz").exists():
            continue
        cmd = [sys.executable, "-m", "tunnelgraph", "-q", "run", str(d / "config.yaml")]
        cmd += ["--out", str(d / "run")]
        print(" ".join(cmd), flush=True)
        subprocess.run(cmd, check=False)


MATCH_M = 0.5  # a detection matches a bump within 0.5 m of chainage and 0.5 m of arc
ENDS_M = 1.0  # a diagnostic column: false alarms this close to the cloud's ends


@dataclass
class CaseResult:
    seed: int
    deformed: bool
    bumps: list[dict[str, Any]]  # per true bump: amplitude_mm, detected, errors
    false_alarms: int
    false_alarms_at_ends: int  # of which within ENDS_M of the cloud's first or last chainage
    length_m: float
    noise_mm: float
    rms_mm: float
    seconds: float


def analyse_case(work: Path, seed: int, deformed: bool, overrides: dict[str, Any]) -> CaseResult:
    """The deformation analysis of one solved case against its true bumps."""
    from tunnelgraph import geometry as geo
    from tunnelgraph.config import parse_config
    from tunnelgraph.deliver.deformation import analyse, inward_normals
    from tunnelgraph.evaluation.metrics import tunnel_from_truth
    from tunnelgraph.io.results import load_solution, read_ply
    from tunnelgraph.stages import (
        deformation_settings,
        deliver_frames,
        load_inputs,
    )

    d = case_dir(work, seed, deformed)
    raw = case_config(seed, deformed)
    raw["deliver"] = {"deformation": overrides}
    cfg = parse_config(raw)
    inputs = load_inputs(d / "run" / "survey")
    sol = load_solution(d / "run" / "graph")
    ply = read_ply(d / "run" / "graph" / "cloud.ply")
    pts = np.stack([ply["x"], ply["y"], ply["z"]], axis=1).astype(float)
    with np.load(d / "run" / "graph" / "poses.npz") as z:
        if "eTq" in z.files:  # exports in the tunnel frame: back to Q_1
            pts = geo.transform_points(np.linalg.inv(z["eTq"]), pts)
    t0 = time.perf_counter()
    dl = deliver_frames(cfg, inputs, sol, (pts, ply["frame"].astype(np.int64)), "graph")
    assert dl.frame is not None and dl.suv is not None and dl.profile is not None
    profile = dl.profile
    s, u, v = dl.suv.T
    res = analyse(s, u, v, profile, deformation_settings(cfg))
    seconds = time.perf_counter() - t0
    truth = inputs.truth
    assert truth is not None
    tunnel = tunnel_from_truth(truth)
    qTw = geo.invert_pose(truth.wTq[inputs.survey.cycles[0].first_frame])
    used: set[int] = set()
    rows = []
    for b in tunnel.bumps:
        w = tunnel.surface_point(b.chainage, b.angle)
        bs, bu, bv = dl.frame.to_tunnel(geo.transform_points(qTw, w[None])[0][None])
        th = float(np.arctan2(bv[0] - profile.center_v, bu[0] - profile.center_u))
        rho = float(profile.radius(th))
        best, dist = None, np.inf
        for k, a in enumerate(res.anomalies):
            ds = a.chainage_m - float(bs[0])
            da = float(np.angle(np.exp(1j * (np.radians(a.angle_deg) - th)))) * rho
            if abs(ds) <= MATCH_M and abs(da) <= MATCH_M and np.hypot(ds, da) < dist:
                best, dist = k, float(np.hypot(ds, da))
        # the simulated bump moves the lining along the radius about the profile centre; the
        # analysis measures along the design's normal: the truth it must find is the radial
        # amplitude's normal component (cos 42-46 deg on the invert, 1 on the arch and walls)
        n_in = inward_normals(profile, np.array([b.angle]))[0]
        r_in = -np.array([np.cos(b.angle), np.sin(b.angle)])
        amp = b.amplitude * float(n_in @ r_in)
        row: dict[str, Any] = {
            "amplitude_mm": amp * 1e3,
            "radial_amplitude_mm": b.amplitude * 1e3,
            "detected": best is not None,
        }
        if best is not None:
            a = res.anomalies[best]
            used.add(best)
            row["amplitude_error_mm"] = (a.amplitude_m - amp) * 1e3
            row["chainage_error_m"] = a.chainage_m - float(bs[0])
            row["arc_error_m"] = float(np.angle(np.exp(1j * (np.radians(a.angle_deg) - th)))) * rho
        rows.append(row)
    length = float(s.max() - s.min())
    lo, hi = float(s.min()), float(s.max())
    at_ends = sum(
        1
        for k, a in enumerate(res.anomalies)
        if k not in used and min(a.chainage_m - lo, hi - a.chainage_m) <= ENDS_M
    )
    return CaseResult(
        seed,
        deformed,
        rows,
        len(res.anomalies) - len(used),
        at_ends,
        length,
        res.noise_m * 1e3,
        res.deviation_rms_m * 1e3,
        seconds,
    )


def table(results: list[CaseResult], label: str, overrides: dict[str, Any]) -> str:
    """The markdown table of a set of cases."""
    bumps = [b for r in results for b in r.bumps if abs(b["amplitude_mm"]) >= 20.0]
    found = [b for b in bumps if b["detected"]]
    lines = [
        f"# Deformation benchmark ({label})",
        "",
        "`.venv/bin/python tools/bench_deformation.py report"
        + (" --tuning" if "tuning" in label else "")
        + "` on the paper config (30 m, 30 fps), graph's cloud; settings: "
        + (", ".join(f"{k}={v}" for k, v in overrides.items()) or "defaults"),
        "",
        "| case | bumps >= 20 mm | detected | max abs amplitude error mm | max chainage error m | "
        "max arc error m | false alarms (within 1 m of the ends) | map noise mm | "
        "deviation RMS mm | analysis s |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        bb = [b for b in r.bumps if abs(b["amplitude_mm"]) >= 20.0]
        ff = [b for b in bb if b["detected"]]

        def mx(key: str, ff: list[dict[str, Any]] = ff) -> str:
            return f"{max(abs(b[key]) for b in ff):.3g}" if ff else "-"

        name = f"{'deformed' if r.deformed else 'undeformed'} seed {r.seed}"
        lines.append(
            f"| {name} | {len(bb)} | {len(ff)} | {mx('amplitude_error_mm')} | "
            f"{mx('chainage_error_m')} | {mx('arc_error_m')} | {r.false_alarms} "
            f"({r.false_alarms_at_ends}) | "
            f"{r.noise_mm:.2f} | {r.rms_mm:.1f} | {r.seconds:.0f} |"
        )
    total_len = sum(r.length_m for r in results)
    fa = sum(r.false_alarms for r in results)
    fa_ends = sum(r.false_alarms_at_ends for r in results)
    amp = [abs(b["amplitude_error_mm"]) for b in found]
    pos = [max(abs(b["chainage_error_m"]), abs(b["arc_error_m"])) for b in found]
    lines += [
        "",
        f"All: {len(found)} of {len(bumps)} bumps >= 20 mm detected; amplitude error "
        + (f"mean {np.mean(amp):.1f}, max {np.max(amp):.1f} mm" if amp else "-")
        + f" (target 5 mm, {sum(a <= 5 for a in amp)} within);"
        + " position error (larger of chainage and arc) "
        + (f"mean {np.mean(pos):.2f}, max {np.max(pos):.2f} m" if pos else "-")
        + f" (target 0.2 m, {sum(p <= 0.2 for p in pos)} within); false alarms {fa} in "
        f"{total_len:.0f} m ({100 * fa / max(total_len, 1e-9):.1f} per 100 m), {fa_ends} of them "
        f"within {ENDS_M:g} m of a cloud's first or last chainage.",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("step", choices=["simulate", "report"])
    ap.add_argument("--work", type=Path, default=REPO / "runs" / "bench_deformation")
    ap.add_argument("--seeds", default="401-404")
    ap.add_argument("--undeformed", default="401-402")
    ap.add_argument("--tuning", action="store_true")
    ap.add_argument("--out", type=Path)
    ap.add_argument(
        "--set", action="append", default=[], help="deliver.deformation KEY=VALUE (tuning)"
    )
    a = ap.parse_args(argv)
    if a.tuning:
        deformed, plain = list(TUNING), list(TUNING)
    else:
        deformed, plain = seeds_of(a.seeds), seeds_of(a.undeformed)
        if set(deformed + plain) & set(TUNING):
            ap.error("seeds 7-9 are the tuning set: use --tuning")
    cases = [(s, True) for s in deformed] + [(s, False) for s in plain]
    if a.step == "simulate":
        simulate(a.work, cases)
        return 0
    overrides: dict[str, Any] = {}
    for kv in a.set:
        k, v = kv.split("=", 1)
        overrides[k] = yaml.safe_load(v)
    results = [analyse_case(a.work, s, dfm, overrides) for s, dfm in cases]
    label = "tuning set, seeds 7-9: in-sample" if a.tuning else "fresh seeds"
    text = table(results, label, overrides)
    print(text)
    if a.out is not None:
        from tunnelgraph.io.atomic import write_text_atomic

        write_text_atomic(a.out, text)
        write_text_atomic(
            a.out.with_suffix(".json"),
            json.dumps([r.__dict__ for r in results], indent=1, default=float) + "\n",
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
