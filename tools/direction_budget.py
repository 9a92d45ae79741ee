"""Error budget of the travel directions d (eq. 8): which input makes Table I and d̄ wrong.

    PYTHONPATH=src python tools/direction_budget.py [--config configs/sim/paper_model_tunnel.yaml]
        [--seed 7] [--length 12] [--fps 30] [--rows KEY,KEY,...] [--work DIR] [--reuse]
        [--out docs/direction_budget.md] [--json FILE]

One simulated survey (default: the paper config shortened to 12 m = 2 cycles, one joint, seed
7). Every row runs the front-end's own direction windows (`frontend.run._windows`: the joint
windows of `direction.py`, the translation-only CPD of eq. 8, the k-NN filter and the mean d̄)
on inputs of which some are swapped for the simulator's truth:

- rings: `true` = the simulator's true ring points in the true measurement-camera frame (noise
  free, every laser ray, no occlusion) or `estimated` = the light-section triangulation of the
  fisheye's laser pixels with the assumed calibration (`lightsection.cross_section`);
- poses: `true` = the true qTp relative to the registration camera at the cycle's first frame
  Q_c (no hover drift), `drifting` = the true pose relative to the registration camera of the
  same frame (an exact registration without stabilisation), or `registered` = the front-end's
  2D-3D registration (`run_tracking`) on raw rays or on rays stabilised by eq. 5-7 with one
  reading of the scale centre (`stabilization.about`);
- sim: simulator parameters changed for the row (re-simulated sensor data, same seed).

Columns: "Table I" = every statistic `evaluation.metrics.direction_spread` returns for the
row's windows (whatever that function reports, in its units); "d̄ error" = angle (deg) of
each window's mean direction to the true tunnel axis in the true Q_c at the joint section's
chainage (as `metrics.evaluate`'s `d_end_error_deg`), mean and range over the windows (both
ends of every cycle). Runtime on the default survey: ~1 CPU-minute per registered row,
seconds for the others. --work keeps one JSON per finished row (with --reuse, rows whose
inputs are unchanged are read back instead of recomputed).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import shlex
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from tunnelgraph import geometry as geo
from tunnelgraph.config import Config, SimulationConfig, load_config
from tunnelgraph.evaluation.metrics import _true_axis_in_q, chainage_of, direction_spread
from tunnelgraph.frontend.landmarks import observations_from_survey
from tunnelgraph.frontend.lightsection import cross_section
from tunnelgraph.frontend.run import (
    FrontendSettings,
    _stabilization,
    _windows,
    registration_rays,
    run_tracking,
    settings_from_config,
)
from tunnelgraph.io.atomic import write_text_atomic
from tunnelgraph.records import STATUS_CODES, DirectionWindow, FrontendResult, Survey, Truth
from tunnelgraph.sim.simulate import SimulatedSurvey, simulate

log = logging.getLogger("direction_budget")
Array = NDArray[np.float64]

Rings = Literal["true", "estimated"]
Poses = Literal["true", "drifting", "registered"]
Rays = Literal["raw", "origin", "landmark", "centroid"]

FISHEYE_NOISE = "measurement_camera.pixel_noise_px"
DRIFT_OFF: tuple[tuple[str, Any], ...] = tuple(
    (f"flight.registration.drift.{k}", 0.0)
    for k in ("position_sigma_m", "roll_pitch_sigma_deg", "yaw_sigma_deg", "oscillation_m")
)


@dataclass(frozen=True)
class Case:
    """One row of the budget: which inputs of the direction windows are true, which estimated.

    sim: simulator overrides (dotted key path under `simulation`, value) for this row's survey.
    rays: the registration's rays when poses = "registered" (raw, or stabilised about ...).
    """

    key: str
    label: str
    rings: Rings
    poses: Poses
    rays: Rays = "raw"
    sim: tuple[tuple[str, Any], ...] = ()


CASES: tuple[Case, ...] = (
    Case("floor", "true rings, true poses (the CPD's own floor)", "true", "true"),
    Case("rings", "estimated rings, true poses", "estimated", "true"),
    Case("drifting", "perfect registration in the drifting camera frame", "estimated", "drifting"),
    Case(
        "raw",
        "registered, raw rays, fisheye noise 0.3 px",
        "estimated",
        "registered",
        sim=((FISHEYE_NOISE, 0.3),),
    ),
    Case(
        "raw_007",
        "same, fisheye noise 0.07 px",
        "estimated",
        "registered",
        sim=((FISHEYE_NOISE, 0.07),),
    ),
    Case(
        "nodrift",
        "hover drift off, fisheye noise 0.3 px",
        "estimated",
        "registered",
        sim=((FISHEYE_NOISE, 0.3), *DRIFT_OFF),
    ),
    Case(
        "nodrift_007",
        "hover drift off, fisheye noise 0.07 px",
        "estimated",
        "registered",
        sim=((FISHEYE_NOISE, 0.07), *DRIFT_OFF),
    ),
    Case(
        "origin",
        "stabilised as written (scaled about the image origin)",
        "estimated",
        "registered",
        "origin",
    ),
    Case(
        "centroid",
        "stabilised, scaled about the landmarks' centroid",
        "estimated",
        "registered",
        "centroid",
    ),
    Case(
        "landmark",
        "stabilised, scaled about L1's reference ray",
        "estimated",
        "registered",
        "landmark",
    ),
)


@dataclass(frozen=True)
class WindowError:
    """d̄ of one window against the truth: cycle, side, angle (deg) to the true axis, pairs."""

    cycle: int
    side: str
    dbar_error_deg: float | None
    pairs: int
    inliers: int


@dataclass(frozen=True)
class RowResult:
    """One measured row: the case, `direction_spread`'s output and the per-window d̄ errors."""

    case: Case
    spread: dict[str, Any]
    windows: tuple[WindowError, ...]
    seconds: float
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def dbar_errors(self) -> Array:
        """The finite per-window d̄ errors (deg)."""
        v = [w.dbar_error_deg for w in self.windows if w.dbar_error_deg is not None]
        return np.asarray(v, float)


# --- survey and inputs ---------------------------------------------------------------------------


def survey_config(
    cfg: Config, seed: int, length_m: float | None, fps: float | None
) -> SimulationConfig:
    """The budget's survey: the config's simulation with seed, tunnel length (m) and frame rate
    (Hz) replaced where given, one simulation worker (the output does not depend on it)."""
    over: dict[str, Any] = {"seed": seed, "workers": 1}
    if length_m is not None:
        over["tunnel.length"] = length_m
    if fps is not None:
        over["measurement_camera.fps"] = fps
    return with_overrides(cfg.simulation, tuple(over.items()))


def with_overrides(sim: SimulationConfig, over: tuple[tuple[str, Any], ...]) -> SimulationConfig:
    """`sim` with dotted-path overrides applied and re-validated (unknown keys are errors)."""
    data = sim.model_dump()
    for path, value in over:
        node = data
        *head, last = path.split(".")
        for k in head:
            node = node[k]
        if last not in node:
            raise KeyError(f"simulation.{path}: no such key")
        node[last] = value
    return SimulationConfig.model_validate(data)


def true_qTp(survey: Survey, truth: Truth, drifting: bool) -> Array:
    """True poses (F, 4, 4) of the measurement camera P in the registration camera: in Q_c,
    the registration camera at the cycle's first frame (drifting False), or in the
    registration camera of the same frame (drifting True). Frames outside the cycles (hand-offs)
    get the same-frame pose; no direction window uses them."""
    same = geo.invert_pose(truth.wTq) @ truth.wTp
    if drifting:
        return same
    out = same.copy()
    for c in survey.cycles:
        sl = slice(c.first_frame, c.last_frame + 1)
        out[sl] = geo.invert_pose(truth.wTq[c.first_frame]) @ truth.wTp[sl]
    return out


def swapped_result(rings: list[Array], valid: NDArray[np.bool_], qTp: Array) -> FrontendResult:
    """A `FrontendResult` carrying given rings (per frame (n, 3), m, P frame) and poses, with
    frames marked ok where `valid` (else "no_laser"); the registration statistics are empty."""
    n = len(rings)
    offs = np.concatenate([[0], np.cumsum([len(r) for r in rings])]).astype(np.int64)
    p_y = np.vstack([np.asarray(r, float).reshape(-1, 3) for r in rings]).astype(np.float32)
    status = np.where(valid, 0, STATUS_CODES.index("no_laser")).astype(np.int8)
    return FrontendResult(
        p_y=p_y,
        p_phi=np.zeros(p_y.shape[0], np.float32),
        p_offsets=offs,
        qTp=np.asarray(qTp, float),
        qTp_cov=np.full((n, 6, 6), np.nan),
        status=status,
        n_obs=np.zeros(n, np.int32),
        n_inliers=np.zeros(n, np.int32),
        rms_px=np.full(n, np.nan, np.float32),
        iterations=np.zeros(n, np.int32),
        coverage=np.full(n, np.nan, np.float32),
    )


def estimated_rings(
    survey: Survey, settings: FrontendSettings
) -> tuple[list[Array], NDArray[np.bool_]]:
    """Light-section rings of every frame (the front-end's triangulation) and the frames with a
    usable ring (laser on, at least 8 points: what the tracking requires)."""
    f = survey.frames
    rings, valid = [], np.zeros(f.n, bool)
    for i in range(f.n):
        if not f.laser_on[i]:
            rings.append(np.zeros((0, 3)))
            continue
        cs = cross_section(
            f.p_pixels(i), survey.measurement_camera, survey.laser, settings.lightsection
        )
        rings.append(cs.p_y)
        valid[i] = cs.n >= 8
    return rings, valid


def registered_result(survey: Survey, settings: FrontendSettings, rays: Rays) -> FrontendResult:
    """The front-end's registrations of a survey on raw rays or on rays stabilised about the
    given centre, exactly as `run_frontend` computes them."""
    q_rays = registration_rays(survey)
    if rays != "raw":
        s = replace(settings, stabilize_about=rays)
        f = survey.frames
        obs = observations_from_survey(f.lm_frame, f.lm_id, f.lm_corners, f.time)
        q_rays, _, _, _ = _stabilization(survey, q_rays, obs, s)
    return run_tracking(
        survey, q_rays, settings.lightsection, settings.registration, settings.tracking
    )


def window_errors(
    survey: Survey, truth: Truth, windows: tuple[DirectionWindow, ...]
) -> tuple[WindowError, ...]:
    """Angle (deg) of each window's d̄ to the true tunnel axis in the true Q_c (the registration
    camera at the cycle's first frame) at the chainage of the window's joint section (its
    first frame for "begin", its last for "end"), as `metrics.evaluate` does for the joints."""
    first = {c.index: c.first_frame for c in survey.cycles}
    out = []
    for w in windows:
        err = None
        if w.frames.size and np.all(np.isfinite(w.mean)):
            fr = int(w.frames.min() if w.side == "begin" else w.frames.max())
            s = float(chainage_of(truth, truth.wTp[[fr]])[0])
            ax = _true_axis_in_q(truth, first[w.cycle], s)
            cos = float(np.clip(w.mean @ ax / np.linalg.norm(w.mean), -1.0, 1.0))
            err = float(np.degrees(np.arccos(cos)))
        out.append(WindowError(w.cycle, w.side, err, int(w.d.shape[0]), int(w.inlier.sum())))
    return tuple(out)


def run_case(
    case: Case, sim: SimulatedSurvey, settings: FrontendSettings
) -> tuple[tuple[DirectionWindow, ...], dict[str, Any]]:
    """The direction windows of one case on its simulated survey (and a few diagnostics)."""
    survey, truth = sim.survey, sim.truth
    extra: dict[str, Any] = {}
    if case.poses == "registered":
        res = registered_result(survey, settings, case.rays)
        extra["registered_ok_fraction"] = float(res.ok.mean())
    else:
        if case.rings == "true":
            rings = [np.asarray(p, float) for p in sim.p_true_points]
            valid = np.asarray(survey.frames.laser_on, bool).copy()
        else:
            rings, valid = estimated_rings(survey, settings)
        res = swapped_result(rings, valid, true_qTp(survey, truth, case.poses == "drifting"))
    return _windows(survey, res, settings), extra


# --- the table -----------------------------------------------------------------------------------


def _case_key(case: Case, sim_cfg: SimulationConfig, settings: FrontendSettings) -> str:
    """A digest of everything a row depends on (for --reuse)."""
    blob = json.dumps(
        [
            case.key,
            case.rings,
            case.poses,
            case.rays,
            sim_cfg.model_dump(mode="json"),
            repr(settings),
        ],
        sort_keys=True,
        default=str,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _row_json(r: RowResult) -> dict[str, Any]:
    return {
        "key": r.case.key,
        "label": r.case.label,
        "rings": r.case.rings,
        "poses": r.case.poses,
        "rays": r.case.rays,
        "sim": dict(r.case.sim),
        "table_i": r.spread,
        "windows": [w.__dict__ for w in r.windows],
        "seconds": r.seconds,
        "extra": r.extra,
    }


def _row_from_json(case: Case, d: dict[str, Any]) -> RowResult:
    wins = tuple(WindowError(**w) for w in d["windows"])
    return RowResult(case, d["table_i"], wins, float(d["seconds"]), d.get("extra", {}))


def budget(
    cfg: Config,
    base: SimulationConfig,
    cases: tuple[Case, ...],
    workers: int = 1,
    work: Path | None = None,
    reuse: bool = False,
) -> list[RowResult]:
    """Every case measured on `base` (with the case's simulator overrides); surveys simulated
    once per distinct override set, one at a time (memory)."""
    settings = settings_from_config(cfg.frontend)
    settings = replace(settings, tracking=replace(settings.tracking, workers=workers))
    groups: dict[str, tuple[SimulationConfig, list[Case]]] = {}
    for c in cases:  # rows whose overrides resolve to the same survey share one simulation
        sim_cfg = with_overrides(base, c.sim)
        key = json.dumps(sim_cfg.model_dump(mode="json"), sort_keys=True)
        groups.setdefault(key, (sim_cfg, []))[1].append(c)
    done: dict[str, RowResult] = {}
    for sim_cfg, group in groups.values():
        todo = []
        for c in group:
            path = work / f"{c.key}-{_case_key(c, sim_cfg, settings)}.json" if work else None
            if reuse and path is not None and path.exists():
                done[c.key] = _row_from_json(c, json.loads(path.read_text()))
                log.info("%s: reused %s", c.key, path)
            else:
                todo.append((c, path))
        if not todo:
            continue
        t0 = time.perf_counter()
        sim = simulate(sim_cfg)
        log.info(
            "simulated for %s in %.0f s (%d frames)",
            ",".join(c.key for c in group),
            time.perf_counter() - t0,
            sim.survey.frames.n,
        )
        for c, path in todo:
            t0 = time.perf_counter()
            windows, extra = run_case(c, sim, settings)
            spread = direction_spread({c.key: windows})[c.key]
            row = RowResult(
                c,
                spread,
                window_errors(sim.survey, sim.truth, windows),
                time.perf_counter() - t0,
                extra,
            )
            done[c.key] = row
            log.info(
                "%s: %s, d̄ error %s (%.0f s)",
                c.key,
                spread,
                np.round(row.dbar_errors, 2),
                row.seconds,
            )
            if path is not None:
                path.parent.mkdir(parents=True, exist_ok=True)
                write_text_atomic(path, json.dumps(_row_json(row), indent=1))
        del sim
    return [done[c.key] for c in cases]


def flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested dict -> {"a.b": value} (the statistics of `direction_spread`, whatever they are)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, f"{name}."))
        else:
            out[name] = v
    return out


def _fmt(v: Any) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return f"{float(v):.2f}" if np.isfinite(v) else "n/a"
    return str(v)


def markdown(rows: list[RowResult], header: str) -> str:
    """The budget as a markdown table (one column per `direction_spread` statistic)."""
    stats: list[str] = []
    for r in rows:
        for k in flatten(r.spread):
            if k not in stats:
                stats.append(k)
    cols = ["case", *[f"Table I {s}" for s in stats], "d̄ error mean", "d̄ error range", "windows"]
    lines = [header, "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        f = flatten(r.spread)
        e = r.dbar_errors
        rng = f"{e.min():.1f}–{e.max():.1f}" if e.size else "n/a"
        mean = f"{e.mean():.1f}" if e.size else "n/a"
        cells = [
            r.case.label,
            *[_fmt(f.get(s)) for s in stats],
            mean,
            rng,
            f"{e.size}/{len(r.windows)}",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def survey_summary(base: SimulationConfig, config: str) -> str:
    """One paragraph naming the survey's parameters that the rows keep or change."""
    d = base.flight.registration.drift
    return (
        f"Survey: `{config}`, seed {base.seed}, tunnel length {base.tunnel.length:g} m "
        f"(cycles of {base.flight.cycle_length_m:g} m), {base.measurement_camera.fps:g} fps, "
        f"fisheye laser noise {base.measurement_camera.pixel_noise_px:g} px unless the row says "
        f"otherwise, registration camera {base.registration_camera.pixel_noise_px:g} px, hover "
        f"drift {d.position_sigma_m:g} m / {d.roll_pitch_sigma_deg:g}° roll-pitch / "
        f"{d.yaw_sigma_deg:g}° yaw (1 σ) plus a {d.oscillation_m:g} m oscillation, measurement "
        f"UAV wander {base.flight.measurement.wander.position_sigma_m:g} m."
    )


def replace_block(doc: str, block: str, text: str) -> str:
    """`doc` with the text between `<!-- BLOCK:begin -->` and `<!-- BLOCK:end -->` replaced by
    `text` (the markers kept); the markers and `text` appended when `doc` has none."""
    begin, end = f"<!-- {block}:begin -->", f"<!-- {block}:end -->"
    if begin in doc and end in doc and doc.index(begin) < doc.index(end):
        a, b = doc.index(begin) + len(begin), doc.index(end)
        return doc[:a] + "\n" + text + doc[b:]
    sep = "\n" if doc and not doc.endswith("\n") else ""
    return f"{doc}{sep}{begin}\n{text}{end}\n"


def main(argv: list[str] | None = None) -> int:
    """Parse the flags, measure the rows, print the table and write the requested files."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="configs/sim/paper_model_tunnel.yaml")
    ap.add_argument("--seed", type=int, nargs="+", default=[7], help="one table per seed")
    ap.add_argument("--length", type=float, default=12.0, help="tunnel length (m); 0: the config's")
    ap.add_argument("--fps", type=float, default=None, help="frame rate (Hz); default the config's")
    ap.add_argument(
        "--rows", default=None, help=f"comma-separated subset of {','.join(c.key for c in CASES)}"
    )
    ap.add_argument("--workers", type=int, default=1, help="front-end processes (same output)")
    ap.add_argument("--work", type=Path, default=None, help="folder for per-row JSON")
    ap.add_argument("--reuse", action="store_true", help="read rows already in --work")
    ap.add_argument(
        "--out",
        type=Path,
        default=None,
        help="markdown file: the tables replace its --block markers (appended if absent)",
    )
    ap.add_argument("--block", default="direction-budget", help="marker name in --out")
    ap.add_argument("--json", type=Path, default=None, help="write every row as JSON here")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    logging.getLogger("tunnelgraph").setLevel(logging.ERROR)

    cfg = load_config(args.config)
    keys = [c.key for c in CASES]
    want = args.rows.split(",") if args.rows else keys
    bad = [k for k in want if k not in keys]
    if bad:
        ap.error(f"unknown rows {bad}; choose from {keys}")
    cases = tuple(c for c in CASES if c.key in want)
    flags = list(argv if argv is not None else sys.argv[1:])
    shown, skip = [], False
    for a in flags:  # --work / --reuse only cache rows: the command is printed without them
        if skip or a in ("--reuse",) or a.startswith("--work="):
            skip = False
            continue
        if a == "--work":
            skip = True
            continue
        shown.append(a)
    cmd = "PYTHONPATH=src python tools/direction_budget.py " + shlex.join(shown)
    parts = [f"Regenerate: `{cmd.strip()}`\n"]
    payload: dict[str, Any] = {"config": args.config, "seeds": {}}
    for seed in args.seed:
        base = survey_config(cfg, seed, args.length or None, args.fps)
        rows = budget(cfg, base, cases, args.workers, args.work, args.reuse)
        parts.append(markdown(rows, survey_summary(base, args.config)))
        payload["seeds"][str(seed)] = {
            "simulation": base.model_dump(mode="json"),
            "rows": [_row_json(r) for r in rows],
        }
    text = "\n".join(parts)
    sys.stdout.write(text)
    if args.out is not None:
        old = args.out.read_text(encoding="utf-8") if args.out.exists() else ""
        write_text_atomic(args.out, replace_block(old, args.block, text))
    if args.json is not None:
        write_text_atomic(args.json, json.dumps(payload, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
