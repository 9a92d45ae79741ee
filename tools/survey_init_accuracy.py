"""Segmentation accuracy of `tunnelgraph survey init` on rendered surveys treated as real.

For each seed: simulate the rendered config (or reuse OUT/s<seed>), hand `survey init`'s
stages only what a user has (the two cameras' frames, their calibration files, the flight logs,
and a rig file made of the manifest's laser plane, mountings and landmarks), and compare the
cycles found, with the logs and with the image motion alone, against the simulator's labels:
hand-offs found / expected and the largest boundary error (cycle first/last frame, hand-off
first/last frame, s).

    python tools/survey_init_accuracy.py --config configs/sim/tiny_rendered.yaml \
        --seeds 61 62 --work /work/scratch/init/acc
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import numpy as np
import yaml

from tunnelgraph.config import SurveyInitConfig
from tunnelgraph.io.survey import load_survey
from tunnelgraph.survey_init.build import InitRequest, check_inputs, survey_signals
from tunnelgraph.survey_init.segment import SegmentationError, boundary_errors, segment


def rig_file(survey: Path, out: Path) -> Path:
    """The rig file a user would write, from the survey manifest's assumed values."""
    m = yaml.safe_load((survey / "survey.yaml").read_text())
    out.write_text(yaml.safe_dump({k: m[k] for k in ("laser_plane", "extrinsics", "landmarks")}))
    return out


def request(survey: Path, rig: Path, out: Path, logs: bool) -> InitRequest:
    """The `survey init` request of a rendered survey: its media, calibrations and logs."""
    return InitRequest(
        media={c: survey / "media" / c for c in ("measurement", "registration")},
        calibration={c: survey / "media" / f"{c}.yaml" for c in ("measurement", "registration")},
        rig=rig,
        out=out,
        logs={u: survey / "telemetry" / f"{u}.tlog" for u in ("measurement", "registration")}
        if logs
        else {},
        force=True,
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", required=True)
    ap.add_argument("--seeds", type=int, nargs="+", required=True)
    ap.add_argument("--work", required=True, help="folder for the simulated surveys")
    ap.add_argument("--sync-search", type=float, nargs=2, default=None)
    a = ap.parse_args()
    work = Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    cfg = SurveyInitConfig()
    if a.sync_search is not None:
        cfg = cfg.model_copy(update={"sync_search_s": tuple(a.sync_search)})
    rows = []
    for seed in a.seeds:
        sv = work / f"s{seed}"
        if not (sv / "survey.yaml").is_file():
            subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "tunnelgraph",
                    "simulate",
                    a.config,
                    "--out",
                    str(sv),
                    "--seed",
                    str(seed),
                    "--workers",
                    "1",
                    "-q",
                    "--force",
                ],
                check=True,
            )
        truth = load_survey(sv).cycles
        req = request(sv, rig_file(sv, work / f"rig{seed}.yaml"), work / f"init{seed}", True)
        inp = check_inputs(req)
        sig = survey_signals(req, inp, cfg)
        for telemetry in (True, False):
            label = "logs" if telemetry else "no logs"
            try:
                seg = segment(sig.for_segmentation(telemetry), cfg)
            except SegmentationError as exc:
                rows.append((seed, label, 0, len(truth) - 1, float("nan"), str(exc)))
                continue
            found = sum(c.handoff_first >= 0 for c in seg.cycles)
            try:
                err = float(boundary_errors(seg.cycles, truth).max()) / inp.fps
                note = ""
            except SegmentationError as exc:
                err, note = float("nan"), str(exc)
            rows.append((seed, label, found, len(truth) - 1, err, note))
        off = {u: round(c.offset_s, 3) for u, c in sig.clock_offsets.items()}
        print(f"seed {seed}: sync {sig.sync.offset_s:.3f} s, log clock offsets {off}")
    print("| seed | motion from | hand-offs found / true | max boundary error (s) | note |")
    print("|---|---|---|---|---|")
    for seed, label, f, t, e, note in rows:
        print(f"| {seed} | {label} | {f} / {t} | {e:.3f} | {note} |")
    for label in ("logs", "no logs"):
        e = [r[4] for r in rows if r[1] == label]
        print(f"{label}: max over seeds {np.nanmax(e):.3f} s")


if __name__ == "__main__":
    main()
