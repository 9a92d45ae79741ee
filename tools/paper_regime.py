"""One search run for the paper's regime (docs/paper_regime.md): simulate, front-end, solve `none`.

    .venv/bin/python tools/paper_regime.py --seed 7 [--config configs/sim/paper_model_tunnel.yaml]
        [--fps 15] [--set simulation.calibration_error.measurement.cx_px=4 ...]
        [--work /work/scratch/paper-regime/search] [--log runs.jsonl] [--label NAME] [--keep]

Only the method `none` (chaining of the raw registrations, eq. 1, 3) is solved: the search for
the regime must not see `sequential` or `graph`. The front-end runs without the
landmark-stabilised pass (`frontend.stabilization.enabled: false`), which `none` does not read
(the raw registrations do not depend on it), and with one worker; no cloud, LAS or E57 is
written (the metrics do not read them). Each `--set` is a dotted path into the config and a
YAML value. One JSON line per run (label, overrides, seed, fps, per-axis checkpoint error in mm,
joint rotation errors in deg, also as rotation vectors in Q_c's axes, pose error RMS in mm,
seconds) is appended to --log and printed.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_generalization import deep_merge  # noqa: E402

from tunnelgraph import geometry as geo  # noqa: E402
from tunnelgraph.config import Config, load_config  # noqa: E402
from tunnelgraph.io.survey import load_survey  # noqa: E402
from tunnelgraph.stages import (  # noqa: E402
    SurveyInputs,
    frontend_survey,
    load_inputs,
    simulate_survey,
    solve_survey,
)

AXES = ("lateral", "vertical", "axial")


def parse_set(items: list[str]) -> dict[str, Any]:
    """Nested override dict from `a.b.c=VALUE` strings (VALUE parsed as YAML)."""
    out: dict[str, Any] = {}
    for item in items:
        key, _, value = item.partition("=")
        node = out
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = yaml.safe_load(value)
    return out


def search_config(base: Config, overrides: dict[str, Any], seed: int, fps: float | None) -> Config:
    """The config of one search run: `base` with `overrides`, the seed, optionally the fps, one
    worker per stage, no stabilised pass and no cloud exports."""
    data = base.model_dump(mode="json")
    deep_merge(data, overrides)
    sim = data["simulation"]
    sim["seed"] = seed
    sim["workers"] = 1
    if fps is not None:
        sim["measurement_camera"]["fps"] = fps
    data["frontend"]["workers"] = 1
    data["frontend"]["stabilization"]["enabled"] = False
    data["solve"]["sequential"]["stabilization"] = False
    data["solve"]["output"].update(cloud=False, las=False)
    data["deliver"]["e57"] = False
    return Config.model_validate(data)


def summarize(metrics: dict[str, Any]) -> dict[str, Any]:
    """Checkpoint error per axis (mm, mean and std over sections), the chaining's joint rotation
    errors (deg) and the pose error RMS (mm) from a `metrics.json` dict."""
    cp = metrics["checkpoint_error_mm"]
    joints = [j["joint_rotation_error_deg"] for j in metrics["joints"]]
    return {
        **{f"{a}_mm": [round(cp[a]["mean"], 1), round(cp[a]["std"], 1)] for a in AXES},
        "joint_rotation_deg": [round(j, 2) if j is not None else None for j in joints],
        "pose_rms_mm": round(metrics["pose_error_mm"]["rms"], 1),
        "final_rotation_deg": round(metrics["rotation_error_deg"]["final"], 2),
    }


def joint_rotvecs(inputs: SurveyInputs, cycle_poses: np.ndarray) -> list[list[float]]:
    """Per joint, the rotation error of the chained Q_{c-1} <- Q_c as a rotation vector (deg)
    about the axes of Q_c (right perturbation; OpenCV camera axes: x right = lateral, y down,
    z forward; Q_c and Q_{c-1} are near-parallel), so its y component is the yaw. Same
    definition as metrics.json's joint_rotation_error_deg (true relative rotation transposed
    times the estimated one)."""
    truth, cycles = inputs.truth, inputs.survey.cycles
    assert truth is not None
    out = []
    for k in range(1, len(cycles)):
        a, b = cycles[k - 1].first_frame, cycles[k].first_frame
        true_rel = geo.invert_pose(truth.wTq[a]) @ truth.wTq[b]
        est_rel = geo.invert_pose(cycle_poses[k - 1]) @ cycle_poses[k]
        rv = np.degrees(geo.log_so3(true_rel[:3, :3].T @ est_rel[:3, :3]))
        out.append([round(float(v), 2) for v in rv])
    return out


def main() -> None:
    """Run one survey of the search and append its record to the log."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="configs/sim/paper_model_tunnel.yaml")
    ap.add_argument("--seed", type=int, required=True)
    ap.add_argument("--fps", type=float, help="measurement camera frame rate (default: config's)")
    ap.add_argument("--set", action="append", default=[], help="dotted.path=YAML value")
    ap.add_argument("--work", default="/work/scratch/paper-regime/search")
    ap.add_argument("--log", default="/work/scratch/paper-regime/search/runs.jsonl")
    ap.add_argument("--label", default="")
    ap.add_argument("--keep", action="store_true", help="keep the survey folder")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    overrides = parse_set(args.set)
    cfg = search_config(load_config(args.config), overrides, args.seed, args.fps)
    root = Path(args.work) / f"{args.label or 'run'}_s{args.seed}"
    t0 = time.perf_counter()
    simulate_survey(cfg, root / "survey", root.name, force=True)
    frontend_survey(cfg, load_survey(root / "survey"))
    inputs = load_inputs(root / "survey")
    metrics = solve_survey(cfg, inputs, "none", root / "none").metrics
    assert metrics is not None  # a simulated survey has ground truth
    with np.load(root / "none" / "poses.npz") as z:
        rotvecs = joint_rotvecs(inputs, z["cycle_poses"])
    rec = {
        "label": args.label,
        "config": args.config,
        "set": args.set,
        "seed": args.seed,
        "fps": cfg.simulation.measurement_camera.fps,
        **summarize(metrics),
        "joint_rotvec_deg": rotvecs,
        "seconds": round(time.perf_counter() - t0),
    }
    line = json.dumps(rec)
    print(line)
    with open(args.log, "a") as fh:
        fh.write(line + "\n")
    if not args.keep:
        shutil.rmtree(root / "survey")


if __name__ == "__main__":
    main()
