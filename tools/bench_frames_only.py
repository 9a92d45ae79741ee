"""Frames-only against pixel lists (issue 18 item 5): the graph from a rendered survey's frames
alone, with each marker search, against the graph from the same survey's simulated pixel lists;
a markdown table of checkpoint and pose errors and of the marker views decoded.

    .venv/bin/python tools/bench_frames_only.py SURVEY --work DIR [--variants pixels frame track]
        [--config CFG] [--workers 2]

SURVEY is a folder written by `tunnelgraph simulate` with `simulation.render.enabled` (its
frames under media/, the simulated pixel lists in frames.npz, the pixel-level truth in
ground_truth/pixels.npz). Each variant gets DIR/VARIANT/survey: the survey's files with media/
linked, not copied; there the front-end runs (`frontend.media.source: pixels`, or `media` with
`frontend.media.marker_search` frame or track), then `solve --method graph`, whose metrics.json
gives the errors. CFG (optional) is a config whose frontend and solve sections are used
(default: every default). Marker views: (frame, id) pairs of the front-end's landmark
observations, against the truth's (every view the renderer drew with a side of at least the
simulator's `landmarks.min_side_px`), by the view's shortest side.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
EXE = [sys.executable, "-m", "tunnelgraph"]
SIDE_BINS = ((0.0, 20.0), (20.0, 30.0), (30.0, 60.0), (60.0, 1e9))


def survey_copy(src: Path, dst: Path) -> None:
    """dst: src's files without frontend/ and results, media/ as a symbolic link."""
    if dst.exists():
        shutil.rmtree(dst)
    dst.mkdir(parents=True)
    for p in src.iterdir():
        if p.name == "frontend":
            continue
        if p.name == "media":
            os.symlink(p.resolve(), dst / "media")
        elif p.is_dir():
            shutil.copytree(p, dst / p.name)
        else:
            shutil.copy2(p, dst / p.name)


def variant_config(base: dict, variant: str, workers: int) -> dict:
    cfg = json.loads(json.dumps(base))
    cfg.pop("survey", None)
    cfg.pop("simulation", None)
    media = cfg.setdefault("frontend", {}).setdefault("media", {})
    cfg["frontend"]["workers"] = workers
    if variant == "pixels":
        media["source"] = "pixels"
    else:
        media["source"] = "media"
        media["marker_search"] = variant
    return cfg


def sides(corners: np.ndarray) -> np.ndarray:
    c = np.asarray(corners, float).reshape(-1, 4, 2)
    return np.linalg.norm(c - np.roll(c, -1, axis=1), axis=2).min(axis=1)


def views(frame: np.ndarray, ids: np.ndarray) -> set[tuple[int, int]]:
    return set(zip(np.asarray(frame).tolist(), np.asarray(ids).tolist(), strict=True))


def run(cmd: list[str], log: Path) -> float:
    t0 = time.perf_counter()
    with log.open("a") as fh:
        fh.write("$ " + " ".join(cmd) + "\n")
        fh.flush()
        res = subprocess.run(cmd, stdout=fh, stderr=subprocess.STDOUT, check=False)
    if res.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({res.returncode}); see {log}")
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("survey", type=Path)
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--variants", nargs="+", default=["pixels", "frame", "track"])
    ap.add_argument("--config", type=Path, default=None)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    base = yaml.safe_load(args.config.read_text()) if args.config else {}
    truth = np.load(args.survey / "ground_truth" / "pixels.npz")
    fps = float(yaml.safe_load((args.survey / "survey.yaml").read_text())["fps"])
    t_corners_q = {
        (int(f), int(i)): c
        for f, i, c in zip(truth["lm_frame"], truth["lm_id"], truth["lm_corners"], strict=True)
    }
    t_side_q = {key: float(sides(c)[0]) for key, c in t_corners_q.items()}
    rows = []
    for v in args.variants:
        d = args.work / v
        d.mkdir(parents=True, exist_ok=True)
        survey_copy(args.survey, d / "survey")
        cfg_path = d / "config.yaml"
        cfg_path.write_text(yaml.safe_dump(variant_config(base, v, args.workers), sort_keys=False))
        log = d / "log.txt"
        log.write_text("")
        t_fe = run([*EXE, "frontend", str(cfg_path), "--survey", str(d / "survey")], log)
        result = d / "graph"
        t_gr = run(
            [
                *EXE,
                "solve",
                str(cfg_path),
                "--survey",
                str(d / "survey"),
                "--method",
                "graph",
                "--out",
                str(result),
                "--force",
            ],
            log,
        )
        met = json.loads((result / "metrics.json").read_text())
        m = np.load(d / "survey" / "frontend" / "measurements.npz")
        got = views(m["lm_frame"], m["lm_id"])
        # measurement frame i is paired with registration frame i + shift: the front-end's
        # own estimate, or (pixel lists) the rendered delay
        media_yaml = d / "survey" / "frontend" / "media.yaml"
        if media_yaml.is_file():
            shift = int(yaml.safe_load(media_yaml.read_text())["registration_offset_frames"])
        else:
            shift = -int(np.floor(float(np.ravel(truth["registration_delay_s"])[0]) * fps + 0.5))
        t_side = {(f - shift, i): c for (f, i), c in t_side_q.items()}
        t_views = set(t_side)
        err = [
            np.linalg.norm(c - t_corners_q[(int(f) + shift, int(i))], axis=1)
            for f, i, c in zip(m["lm_frame"], m["lm_id"], m["lm_corners"], strict=True)
            if (int(f) + shift, int(i)) in t_corners_q
        ]
        corner_rms = float(np.sqrt(np.mean(np.concatenate(err) ** 2))) if err else float("nan")
        by_bin = []
        for lo, hi in SIDE_BINS:
            want = {k for k, s in t_side.items() if lo <= s < hi}
            by_bin.append(len(want & got) / len(want) if want else float("nan"))
        ce, pe = met["checkpoint_error_mm"], met["pose_error_mm"]
        rows.append(
            {
                "variant": v,
                "checkpoint_mm": [ce[a]["mean"] for a in ("lateral", "vertical", "axial")],
                "pose_rms_mm": [pe[a]["rms"] for a in ("lateral", "vertical", "axial")],
                "pose_rms_total_mm": pe["rms"],
                "views": len(got),
                "views_true": len(got & t_views),
                "recall_by_side": by_bin,
                "corner_rms_px": corner_rms,
                "frontend_s": t_fe,
                "graph_s": t_gr,
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    (args.work / "frames_only.json").write_text(json.dumps(rows, indent=1))
    bins = " / ".join(
        f"{lo:.0f}-{hi:.0f} px" if hi < 1e8 else f"≥ {lo:.0f} px" for lo, hi in SIDE_BINS
    )
    print(f"\nSurvey `{args.survey}`; truth: {len(t_side_q)} marker views (frame, id)\n")
    print(
        "| start | checkpoint error mm (lat / vert / axial) | pose RMS mm (lat / vert / axial) "
        f"| marker views (true) | recall by shortest side ({bins}) | corner error RMS px "
        "| front-end s | graph s |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        ck = " / ".join(f"{x:.0f}" for x in r["checkpoint_mm"])
        po = " / ".join(f"{x:.0f}" for x in r["pose_rms_mm"])
        rc = " / ".join(
            "n/a" if not np.isfinite(x) else f"{100 * x:.0f} %" for x in r["recall_by_side"]
        )
        print(
            f"| {r['variant']} | {ck} | {po} | {r['views']} ({r['views_true']}) | {rc} | "
            f"{r['corner_rms_px']:.2f} | {r['frontend_s']:.0f} | {r['graph_s']:.0f} |"
        )


if __name__ == "__main__":
    main()
