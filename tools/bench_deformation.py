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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("step", choices=["simulate", "report"])
    ap.add_argument("--work", type=Path, default=REPO / "runs" / "bench_deformation")
    ap.add_argument("--seeds", default="401-404")
    ap.add_argument("--undeformed", default="401-402")
    ap.add_argument("--tuning", action="store_true")
    ap.add_argument("--out", type=Path)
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
    raise SystemExit("report: not yet")


if __name__ == "__main__":
    sys.exit(main())
