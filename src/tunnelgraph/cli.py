"""Command line: `tunnelgraph VERB CONFIG ...`. Thin: parse, load, call, report.

Heavy imports happen inside the verbs so that `--help` is instant. Every TunnelgraphError
becomes one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from . import __version__
from .errors import TunnelgraphError
from .io.atomic import check_output_dir, folder_lock

if TYPE_CHECKING:
    from .config import Config, SimulationConfig

log = logging.getLogger("tunnelgraph")
LINE_EVERY_S = 10.0  # progress line interval when stderr is not a terminal


class _LineProgress:
    """Progress for a non-terminal stderr (logs, CI, nohup): a log line every LINE_EVERY_S
    seconds while the stage runs (from a timer thread, so a stage whose work arrives in large
    pieces is not silent either) and one at the end, instead of a bar or silence."""

    def __init__(self, total: int, desc: str) -> None:
        import threading

        self.total, self.desc, self.n = total, desc, 0
        self.t0 = time.monotonic()
        self._stop = threading.Event()
        self._thread = None
        if total:
            self._thread = threading.Thread(target=self._beat, daemon=True)
            self._thread.start()

    def _beat(self) -> None:
        while not self._stop.wait(max(LINE_EVERY_S, 0.05)):
            pct = 100.0 * self.n / max(self.total, 1)
            elapsed = time.monotonic() - self.t0
            log.info("%s: %d/%d (%.0f %%, %.0f s)", self.desc, self.n, self.total, pct, elapsed)

    def update(self, n: int = 1) -> None:
        self.n += n

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
            secs = time.monotonic() - self.t0
            log.info("%s: %d/%d done in %.1f s", self.desc, self.n, self.total, secs)

    def __enter__(self) -> _LineProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _bar(total: int, desc: str, args: argparse.Namespace, enabled: bool = True) -> Any:
    """A tqdm bar on a terminal, progress lines otherwise, nothing with -q or `enabled` off."""
    if getattr(args, "quiet", False) or not enabled:
        return _LineProgress(0, desc)
    if sys.stderr.isatty():
        from tqdm import tqdm

        return tqdm(total=total, unit="frame", desc=desc, leave=True)
    return _LineProgress(total, desc)


# the paper survey's full-resolution render took 0.057 bytes per pixel (Motion-JPEG, quality 92;
# 2.8 GB for 3,961 frame pairs of 2880^2 + 2720 x 1530); half of that is surely needed
RENDER_BYTES_PER_PIXEL = 0.028


def check_render_space(sim_cfg: SimulationConfig, frames: int, out: Path, config: str) -> None:
    """Fail before a render that cannot fit on the disk of `out`'s folder (its frames and the
    staging folder of the same size live there until the survey is written)."""
    import shutil

    m, r = sim_cfg.measurement_camera, sim_cfg.registration_camera
    need = frames * (m.width * m.height + r.width * r.height) * RENDER_BYTES_PER_PIXEL
    probe = out.parent  # the nearest existing folder (the relative chain ends at ".")
    while not probe.exists():
        probe = probe.parent
    free = shutil.disk_usage(probe).free
    if free < need:
        raise TunnelgraphError(
            f"{config}: simulation.render: {frames} frame pairs need at least "
            f"{need / 1e9:.1f} GB in {probe}, {free / 1e9:.1f} GB free"
        )


def _cmd_simulate(args: argparse.Namespace) -> int:
    from .config import load_config
    from .sim.simulate import plan_timeline
    from .stages import simulate_survey

    cfg = load_config(args.config)
    out = Path(args.out)
    if out.exists() and not args.force:
        raise TunnelgraphError(f"{out}: already exists (use --force to replace it)")
    check_output_dir(out, "--out")
    sim_cfg = cfg.simulation
    if args.seed is not None:
        sim_cfg = sim_cfg.model_copy(update={"seed": args.seed})
    if args.workers is not None:
        sim_cfg = sim_cfg.model_copy(update={"workers": args.workers})
    resolved = cfg.model_copy(update={"simulation": sim_cfg})
    from .plan import configured_flight_warnings, inputs_from_config

    for w in configured_flight_warnings(sim_cfg, inputs_from_config(sim_cfg)):
        log.warning("%s: flight: %s (tunnelgraph plan)", args.config, w)
    n = int(plan_timeline(sim_cfg).duration * sim_cfg.measurement_camera.fps) + 1
    if sim_cfg.render.enabled:
        check_render_space(sim_cfg, n, out, args.config)
    t0 = time.perf_counter()
    rendering = sim_cfg.render.enabled
    with _bar(n, "simulate", args) as bar, _bar(n, "render", args, rendering) as rbar:
        sim = simulate_survey(
            resolved, out, Path(args.config).stem, args.force, bar.update, rbar.update
        )
    f = sim.survey.frames
    log.info(
        "wrote %s: %d frames, %d cycles, %d registration and %d measurement laser pixels, "
        "%d landmark detections in %.1f s",
        out,
        f.n,
        len(sim.survey.cycles),
        len(f.q_px),
        len(f.p_px),
        len(f.lm_id),
        time.perf_counter() - t0,
    )
    return 0


def _with_scheduler(cfg: Config, scheduler: str | None) -> Config:
    """`cfg` with --scheduler (if given) as frontend.scheduler, the scheduler reached (a Dask
    scheduler that does not answer fails here, before any expensive work)."""
    from .frontend.distributed import check_scheduler, executor_settings

    if scheduler is not None:
        from .config import FrontendConfig

        data = cfg.frontend.model_dump() | {"scheduler": scheduler, "executor": "dask"}
        try:
            fe = FrontendConfig.model_validate(data)
        except ValueError as exc:
            raise TunnelgraphError(
                f"--scheduler {scheduler!r}: not a scheduler address like tcp://HOST:PORT"
            ) from exc
        cfg = cfg.model_copy(update={"frontend": fe})
    check_scheduler(executor_settings(cfg.frontend))
    return cfg


def _cmd_frontend(args: argparse.Namespace) -> int:
    from .config import load_config
    from .io.survey import load_survey
    from .stages import frontend_survey

    cfg = _with_scheduler(load_config(args.config), args.scheduler)
    root = Path(args.survey) if args.survey else cfg.survey
    if root is None:
        raise TunnelgraphError(f"{args.config}: survey: no survey folder (give --survey DIR)")
    out = Path(root) / "frontend" / "measurements.npz"
    if out.exists() and not args.force:
        raise TunnelgraphError(f"{out}: already exists (use --force to recompute)")
    survey = load_survey(root)
    if args.workers is not None:
        fe = cfg.frontend.model_copy(update={"workers": args.workers})
        cfg = cfg.model_copy(update={"frontend": fe})
    passes = 2 if cfg.frontend.stabilization.enabled else 1
    media = bool(survey.media) and cfg.frontend.media.source != "pixels"
    with (
        _bar(2 * survey.frames.n, "extract", args, media) as mbar,
        _bar(survey.frames.n * passes, "frontend", args) as bar,
    ):
        m = frontend_survey(cfg, survey, bar.update, mbar.update)
    ok = float(m.raw.ok.mean())
    log.info(
        "wrote %s: %d frames, %.1f %% registered, %d landmark observations in %.1f s",
        out,
        survey.frames.n,
        100 * ok,
        len(m.landmarks.id),
        m.seconds["total"],
    )
    return 0


def _survey_root(args: argparse.Namespace, cfg_survey: Path | None) -> Path:
    root = Path(args.survey) if args.survey else cfg_survey
    if root is None:
        raise TunnelgraphError(f"{args.config}: survey: no survey folder (give --survey DIR)")
    return root


def _summary_line(m: dict) -> str:  # type: ignore[type-arg]
    from .evaluation.tables import cell, checkpoint_stats

    parts = [f"{a} {cell(*v)}" for a, v in checkpoint_stats(m).items() if v[0] is not None]
    if not parts:
        return (
            f"{m['method']}: no checkpoint section is covered by a ring, so no checkpoint "
            "error (metrics.json: checkpoint_error_mm.uncovered)"
        )
    return f"{m['method']}: checkpoint error (mm) " + ", ".join(parts)


def _cmd_solve(args: argparse.Namespace) -> int:
    from .config import load_config
    from .stages import check_deliver_inputs, load_inputs, solve_survey

    if args.incremental and args.method != "graph":
        raise TunnelgraphError(f"--incremental is a mode of --method graph, not of {args.method}")
    cfg = load_config(args.config)
    check_deliver_inputs(cfg)
    root = _survey_root(args, cfg.survey)
    out = Path(args.out)
    if (out / "poses.npz").exists() and not args.force:
        raise TunnelgraphError(f"{out}: already holds a solution (use --force to replace it)")
    check_output_dir(out, "--out")
    inputs = load_inputs(root)
    with folder_lock(out, "--out"):
        r = solve_survey(cfg, inputs, args.method, out, args.incremental)
    if r.metrics:
        log.info("%s", _summary_line(r.metrics))
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from .config import Config, load_config
    from .stages import evaluate_folder

    cfg = load_config(args.config) if args.config else Config()
    root = _survey_root(args, cfg.survey)
    if not Path(args.result).is_dir():
        raise TunnelgraphError(f"{args.result}: --result: no such result folder")
    check_output_dir(args.result, "--result")
    metrics = evaluate_folder(cfg, root, args.result)
    log.info("%s", _summary_line(metrics))
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from .config import load_config
    from .run import run, summary_table

    cfg = _with_scheduler(load_config(args.config), args.scheduler)
    bars: list[Any] = []

    def progress(label: str, total: int):  # type: ignore[no-untyped-def]
        bar = _bar(total, label, args)
        bars.append(bar)

        def advance(n: int) -> None:
            bar.update(n)
            if bar.n >= total:
                bar.close()

        return advance

    try:
        result = run(
            cfg, Path(args.config).stem, args.out, args.force, progress, Path(args.config).resolve()
        )
    finally:
        for b in bars:
            b.close()
    sys.stdout.write(summary_table(result))
    return 0


def _cmd_compare(args: argparse.Namespace) -> int:
    from .config import load_config
    from .evaluation.compare import compare
    from .stages import check_deliver_inputs

    cfg = load_config(args.config)
    check_deliver_inputs(cfg)
    root = _survey_root(args, cfg.survey)
    out = Path(args.out)
    if (out / "comparison.json").exists() and not args.force:
        raise TunnelgraphError(f"{out}: already holds a comparison (use --force to replace it)")
    check_output_dir(out, "--out")
    with folder_lock(out, "--out"):
        _, md = compare(cfg, root, out, ablation=args.ablation)
    sys.stdout.write(md)
    return 0


def _chainages(text: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise TunnelgraphError(f"--at: {text!r}: expected chainages like 5,10,15 (m)") from None


def _cmd_sections(args: argparse.Namespace) -> int:
    from .stages import sections_of_result

    result = Path(args.result)
    if not result.is_dir():
        raise TunnelgraphError(f"{result}: RESULT: no such result folder")
    at = _chainages(args.at) if args.at else []
    if not at and args.every is None:
        raise TunnelgraphError("sections: give --at CHAINAGES or --every METRES")
    if args.every is not None and not args.every > 0:
        raise TunnelgraphError(f"--every: {args.every}: must be a positive distance (m)")
    if not args.half_width > 0:
        raise TunnelgraphError(f"--half-width: {args.half_width}: must be positive (m)")
    out = Path(args.out) if args.out else result
    check_output_dir(out, "--out")
    with folder_lock(out, "--out"):
        paths = sections_of_result(result, out, at, args.every, args.half_width, args.dxf_points)
    log.info("sections: %s", ", ".join(str(p) for p in paths))
    return 0


def _cmd_diff(args: argparse.Namespace) -> int:
    from .stages import diff_results

    a, b = Path(args.a), Path(args.b)
    for p, key in ((a, "RESULT_A"), (b, "RESULT_B")):
        if not p.is_dir():
            raise TunnelgraphError(f"{p}: {key}: no such result folder")
    if not args.threshold_mm > 0:
        raise TunnelgraphError(f"--threshold-mm: {args.threshold_mm}: must be positive")
    out = Path(args.out)
    check_output_dir(out, "--out")
    with folder_lock(out, "--out"):
        diff_results(a, b, out, args.threshold_mm)
    return 0


def _cmd_plan(args: argparse.Namespace) -> int:
    import yaml

    from .config import load_config
    from .io.atomic import write_text_atomic
    from .plan import configured_flight_warnings, inputs_from_config, plan_document, plan_flight

    cfg = load_config(args.config)
    if not (args.depth_sigma_mm > 0 and args.focal_sigma_rel >= 0):
        raise TunnelgraphError("--depth-sigma-mm must be > 0 and --focal-sigma-rel >= 0")
    out = Path(args.out) if args.out else None
    if out is not None:
        check_output_dir(out.parent if str(out.parent) else Path("."), "--out's folder")
    inputs = inputs_from_config(cfg.simulation, args.depth_sigma_mm / 1e3, args.focal_sigma_rel)
    plan = plan_flight(inputs)
    configured = configured_flight_warnings(cfg.simulation, inputs)
    log.info(
        "registration standoff %.2f-%.2f m (ring seen whole from %.2f m; depth σ %.1f-%.1f mm), "
        "cycle length %.2f m",
        plan.standoff_min_m,
        plan.standoff_max_m,
        plan.standoff_min_m,
        1e3 * plan.depth_sigma_at_min_m,
        1e3 * plan.depth_sigma_at_max_m,
        plan.cycle_length_m,
    )
    for z in plan.landmarks:
        log.info(
            "landmark at %.0f deg: %.2f-%.2f m ahead of a hover point",
            z.angle_deg,
            z.ahead_min_m,
            z.ahead_max_m,
        )
    for w in plan.warnings:
        log.warning("plan: %s", w)
    for w in configured:
        log.warning("%s: flight: %s", args.config, w)
    if out is not None:
        doc = plan_document(plan, inputs, configured)
        write_text_atomic(out, yaml.safe_dump(doc, sort_keys=False, allow_unicode=True))
        log.info("wrote %s", out)
    return 0


def _board_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--board", default="charuco", choices=("charuco", "checkerboard"))
    p.add_argument("--squares", required=True, help="squares, COLUMNSxROWS (e.g. 9x7)")
    p.add_argument("--square-size", type=float, required=True, help="square side (m)")
    p.add_argument("--marker-size", type=float, help="ChArUco marker side (m)")
    p.add_argument("--dictionary", default="DICT_5X5_100", help="ArUco dictionary (ChArUco)")
    p.add_argument("--legacy-pattern", action="store_true", help="OpenCV < 4.6 ChArUco layout")


def _board(args: argparse.Namespace) -> Any:
    from .calibrate.boards import BoardSpec
    from .calibrate.run import parse_squares

    return BoardSpec(
        args.board,
        parse_squares(args.squares),
        args.square_size,
        args.marker_size,
        args.dictionary if args.board == "charuco" else None,
        args.legacy_pattern,
    )


def _cmd_calibrate_laser(args: argparse.Namespace) -> int:
    from .calibrate.run import (
        LaserCalibrationJob,
        calibrate_laser,
        check_laser_job,
        laser_summary_lines,
    )

    job = LaserCalibrationJob(
        tuple(Path(p) for p in args.inputs),
        Path(args.camera),
        _board(args),
        Path(args.out),
        args.every,
    )
    n = check_laser_job(job)[0].count
    with _bar(n, "laser", args) as bar:
        fit = calibrate_laser(job, bar.update)
    for line in laser_summary_lines(fit):
        log.info("%s", line)
    for w in fit.warnings:
        log.warning("%s", w)
    log.info("wrote %s", job.out)
    return 0


def _cmd_calibrate_camera(args: argparse.Namespace) -> int:
    from .calibrate.run import calibrate_camera, check_job, make_job, summary_lines

    board = _board(args)
    job = make_job(
        args.inputs, args.out, args.model, board, args.fov_deg, args.focal_px, args.fix, args.every
    )
    n = check_job(job).count
    with _bar(n, "detect", args) as bar:
        fit = calibrate_camera(job, bar.update)
    for line in summary_lines(fit):
        log.info("%s", line)
    for w in fit.warnings:
        log.warning("%s", w)
    log.info("wrote %s", job.out)
    return 0


def _cmd_dump_config(args: argparse.Namespace) -> int:
    from .config import Config, config_to_yaml, load_config

    cfg = load_config(args.config) if args.config else Config()
    sys.stdout.write(config_to_yaml(cfg))
    return 0


def _cmd_survey_init(args: argparse.Namespace) -> int:
    from .config import SurveyInitConfig
    from .survey_init.build import InitRequest, check_inputs, init_survey, summary_lines

    cfg = SurveyInitConfig()
    if args.sync_search is not None:
        cfg = cfg.model_copy(update={"sync_search_s": tuple(args.sync_search)})
    out = Path(args.out)
    logs = {
        k: Path(v)
        for k, v in (("measurement", args.measurement_log), ("registration", args.registration_log))
        if v is not None
    }
    req = InitRequest(
        media={"measurement": Path(args.measurement), "registration": Path(args.registration)},
        calibration={
            "measurement": Path(args.measurement_calibration),
            "registration": Path(args.registration_calibration),
        },
        rig=Path(args.rig),
        out=out,
        logs=logs,
        boundaries=None if args.boundaries is None else Path(args.boundaries),
        fps=args.fps,
        link_media=not args.copy_media,
        force=args.force,
    )
    result = init_survey(req, cfg, check_inputs(req))
    for line in summary_lines(result):
        log.info("%s", line)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="tunnelgraph",
        description="Joint factor-graph adjustment of two-UAV light-section tunnel surveys. "
        "Every verb takes a YAML config; `tunnelgraph dump-config` prints every key with its "
        "default.",
    )
    p.add_argument("--version", action="version", version=f"tunnelgraph {__version__}")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    # -v / -q after the verb as well; SUPPRESS keeps a verb from resetting the global flags
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS)
    common.add_argument(
        "-q", "--quiet", action="store_true", default=argparse.SUPPRESS, help="no progress output"
    )
    sub = p.add_subparsers(dest="verb", required=True, metavar="VERB")

    s = sub.add_parser(
        "simulate",
        parents=[common],
        help="simulate a survey (sensor level) into a survey folder",
        description="Simulate the two-UAV survey described by the config's "
        "`simulation` section and write a survey folder (manifest, frames.npz, "
        "telemetry logs, ground_truth/).",
    )
    s.add_argument("config", help="YAML config file")
    s.add_argument("--out", required=True, help="survey folder to write")
    s.add_argument("--force", action="store_true", help="replace an existing folder")
    s.add_argument("--seed", type=int, help="override simulation.seed")
    s.add_argument("--workers", type=int, help="override simulation.workers")
    s.set_defaults(func=_cmd_simulate)

    d = sub.add_parser(
        "dump-config",
        parents=[common],
        help="print a config with every default filled in",
        description="Print the resolved config (all keys, defaults filled) as "
        "YAML; without CONFIG, print the defaults.",
    )
    d.add_argument("config", nargs="?", help="YAML config file")
    d.set_defaults(func=_cmd_dump_config)

    fe = sub.add_parser(
        "frontend",
        parents=[common],
        help="triangulate, register, stabilise, travel directions, telemetry priors",
        description="Run the front-end on a survey and write "
        "SURVEY/frontend/measurements.npz (+ summary.yaml).",
    )
    fe.add_argument("config", help="YAML config file (its `frontend` section)")
    fe.add_argument("--survey", help="survey folder (default: the config's `survey`)")
    fe.add_argument("--force", action="store_true", help="recompute existing measurements")
    fe.add_argument("--workers", type=int, help="override frontend.workers")
    fe.add_argument(
        "--scheduler",
        metavar="tcp://HOST:PORT",
        help="run the per-frame work on this running Dask scheduler (frontend.scheduler)",
    )
    fe.set_defaults(func=_cmd_frontend)

    so = sub.add_parser(
        "solve",
        parents=[common],
        help="estimate every cross-section pose with one method",
        description="Solve the survey with --method none (chaining, eq. 1/3), sequential "
        "(the paper's correction, eq. 5-10) or graph (the joint GTSAM graph) and write poses "
        "(NPZ, TUM), the merged cloud (PLY), the resolved config and, with ground truth, "
        "metrics.json.",
    )
    so.add_argument("config", help="YAML config file (its `solve` section)")
    so.add_argument("--survey", help="survey folder with front-end measurements")
    so.add_argument("--method", required=True, choices=("none", "sequential", "graph"))
    so.add_argument("--out", required=True, help="result folder to write")
    so.add_argument("--force", action="store_true", help="replace an existing result")
    so.add_argument(
        "--incremental",
        action="store_true",
        help="live mode of --method graph: iSAM2 one cycle at a time (solve.graph.incremental), "
        "the survey so far after each cycle in OUT/incremental.npz / .yaml",
    )
    so.set_defaults(func=_cmd_solve)

    co = sub.add_parser(
        "compare",
        parents=[common],
        help="every method on one survey, side by side (Table II), optional ablation",
        description="Solve and evaluate the survey with every method of the config's "
        "`solve.methods` (default none, sequential, graph), print the Table II-style comparison "
        "beside the paper's values and write OUT/comparison.md/.json; each method's result "
        "folder is OUT/METHOD. --ablation adds the graph with each factor family toggled "
        "(OUT/ablation/...). Needs ground truth.",
    )
    co.add_argument("config", help="YAML config file (its `solve` section)")
    co.add_argument("--survey", help="survey folder with front-end measurements")
    co.add_argument("--out", required=True, help="folder for the results and the table")
    co.add_argument("--ablation", action="store_true", help="also toggle each graph family")
    co.add_argument("--force", action="store_true", help="replace an existing comparison")
    co.set_defaults(func=_cmd_compare)

    r = sub.add_parser(
        "run",
        parents=[common],
        help="config to report in one go: simulate, front-end, solve, evaluate, export, report",
        description="Simulate the config's survey (or read its `survey` folder), run the "
        "front-end, solve with every method of `solve.methods`, evaluate against ground truth "
        "when there is one, export (PLY, LAS, TUM, CSV) and write OUT/report/report.html and "
        "summary.md. Finished stages whose inputs are unchanged are reused (OUT/stages.yaml); "
        "--force recomputes them.",
    )
    r.add_argument("config", help="YAML config file")
    r.add_argument("--out", required=True, help="run folder")
    r.add_argument("--force", action="store_true", help="recompute every stage")
    r.add_argument(
        "--scheduler",
        metavar="tcp://HOST:PORT",
        help="run the front-end's per-frame work on this running Dask scheduler",
    )
    r.set_defaults(func=_cmd_run)

    ev = sub.add_parser(
        "evaluate",
        parents=[common],
        help="errors of a result against the survey's ground truth",
        description="Evaluate a result folder against the survey's ground truth and write "
        "metrics.json and pose_errors.csv into it.",
    )
    ev.add_argument("config", nargs="?", help="YAML config file (its `evaluation` section)")
    ev.add_argument("--survey", help="survey folder (default: the config's `survey`)")
    ev.add_argument("--result", required=True, help="result folder written by `solve`")
    ev.set_defaults(func=_cmd_evaluate)

    sc = sub.add_parser(
        "sections",
        parents=[common],
        help="cross-sections of a result at chosen chainages (CSV, DXF)",
        description="Cut the result's cloud (in its tunnel frame) at the chainages of --at "
        "or every --every metres: sections.csv (per 1 deg bin: offset, height, the design's, "
        "the deviation), sections_summary.csv and sections.dxf (measured outline, design "
        "profile, labels; metres) into --out (default: the result folder).",
    )
    sc.add_argument("result", help="result folder written by `solve` or `run`")
    sc.add_argument("--at", help="chainages (m), comma-separated, e.g. 5,10,15")
    sc.add_argument("--every", type=float, help="or one section every this many metres")
    sc.add_argument("--half-width", type=float, default=0.05, help="slab half-width (m)")
    sc.add_argument("--dxf-points", type=int, default=0, help="raw points per section in DXF")
    sc.add_argument("--out", help="folder to write (default: the result folder)")
    sc.set_defaults(func=_cmd_sections)

    df = sub.add_parser(
        "diff",
        parents=[common],
        help="change of the lining between two surveys of the same tunnel",
        description="Align epoch B's cloud onto epoch A's (through their tunnel coordinates "
        "or control points, refined by ICP on the lining) and map B's change along A's "
        "surface normal over chainage x angle: OUT/diff.yaml, regions.csv, change_map.png, "
        "change.ply.",
    )
    df.add_argument("a", metavar="RESULT_A", help="the earlier epoch's result folder")
    df.add_argument("b", metavar="RESULT_B", help="the later epoch's result folder")
    df.add_argument("--out", required=True, help="folder to write")
    df.add_argument("--threshold-mm", type=float, default=10.0, help="change regions beyond")
    df.set_defaults(func=_cmd_diff)

    pl = sub.add_parser(
        "plan",
        parents=[common],
        help="flight plan before flying: standoff range, cycle length, landmark places",
        description="From the config's design profile, registration camera, heights and "
        "landmarks: the registration standoff range in which the laser ring is seen whole and "
        "registered within the depth tolerance, the cycle length it allows, and where landmarks "
        "are seen from both hover points of a hand-off; warns about the config's own flight; "
        "writes the plan as YAML with --out.",
    )
    pl.add_argument("config", help="YAML config file (its `simulation` section)")
    pl.add_argument("--out", help="flight-plan file to write (.yaml)")
    pl.add_argument("--depth-sigma-mm", type=float, default=10.0, help="depth tolerance (mm)")
    pl.add_argument(
        "--focal-sigma-rel", type=float, default=5e-4, help="calibration's relative focal σ"
    )
    pl.set_defaults(func=_cmd_plan)

    ca = sub.add_parser(
        "calibrate",
        parents=[common],
        help="calibrate a camera or the laser plane from board images (the survey's files)",
        description="Calibrate a sensor from your own recordings.",
    )
    ca_sub = ca.add_subparsers(dest="what", required=True, metavar="WHAT")
    cc = ca_sub.add_parser(
        "camera",
        parents=[common],
        help="intrinsics from ChArUco or checkerboard images or a video",
        description="Fit the fisheye model (beyond 180 deg) or the pinhole model with "
        "distortion to a board seen in images, image folders or videos; print every parameter "
        "with its σ, the reprojection RMS and coverage warnings; write the OpenCV calibration "
        "file the survey format reads (media.<camera>.calibration).",
    )
    cc.add_argument("inputs", nargs="+", help="image files, image folders or video files")
    cc.add_argument("--model", required=True, choices=("fisheye", "pinhole"))
    _board_arguments(cc)
    cc.add_argument("--fov-deg", type=float, help="fisheye: full field of view (deg, lens data)")
    cc.add_argument("--focal-px", type=float, help="starting focal length (px), if known")
    cc.add_argument("--fix", help="parameters held at their start, e.g. k3 or k3,k4")
    cc.add_argument("--every", type=int, default=1, help="use every N-th frame of a video/folder")
    cc.add_argument("--out", required=True, help="calibration file to write (.yaml)")
    cc.set_defaults(func=_cmd_calibrate_camera)
    cl = ca_sub.add_parser(
        "laser",
        parents=[common],
        help="the laser plane from images of the laser line on a board",
        description="Find the board and the laser line on it in each image, the board's pose "
        "through the calibrated measurement camera, and one plane through the line's points; "
        "write the survey manifest's `laser_plane` with the tilts' and offset's σ.",
    )
    cl.add_argument("inputs", nargs="+", help="colour images, image folders or video files")
    cl.add_argument("--camera", required=True, help="the measurement camera's calibration file")
    _board_arguments(cl)
    cl.add_argument("--every", type=int, default=1, help="use every N-th frame of a video/folder")
    cl.add_argument("--out", required=True, help="laser-plane file to write (.yaml)")
    cl.set_defaults(func=_cmd_calibrate_laser)

    sv = sub.add_parser(
        "survey",
        parents=[common],
        help="build a survey folder from your own recordings (survey init)",
        description="Survey folders from a surveyor's recordings.",
    )
    svs = sv.add_subparsers(dest="survey_verb", required=True, metavar="SUBVERB")
    si = svs.add_parser(
        "init",
        parents=[common],
        help="a survey folder from two cameras' frames, calibrations, a rig file and logs",
        description="Pair the two cameras' frames (the laser blink both see gives their "
        "offset), segment the survey into cycles, sections and hand-offs from the registration "
        "UAV's motion (its flight log, else its frames' image motion) and the measurement "
        "UAV's stillness, print what was found and write OUT (survey.yaml, frames.npz, the "
        "frames linked or copied, calibrations and logs copied). --boundaries replaces the "
        "automatic segmentation (datasets/README.md, 'Boundaries override').",
    )
    si.add_argument(
        "--measurement",
        required=True,
        help="measurement camera: video, chapter folder or image folder",
    )
    si.add_argument("--registration", required=True, help="registration camera: likewise")
    si.add_argument(
        "--measurement-calibration", required=True, help="OpenCV calibration file (opencv_fisheye)"
    )
    si.add_argument(
        "--registration-calibration", required=True, help="OpenCV calibration file (opencv_pinhole)"
    )
    si.add_argument(
        "--rig", required=True, help="YAML: laser_plane, extrinsics, landmarks (datasets/README.md)"
    )
    si.add_argument("--measurement-log", help="measurement UAV flight log (.tlog, .bin, .ulg)")
    si.add_argument("--registration-log", help="registration UAV flight log")
    si.add_argument(
        "--boundaries", help="YAML cycles and hand-offs overriding the automatic segmentation"
    )
    si.add_argument(
        "--fps", type=float, help="frame rate (default: the videos'; needed for image folders)"
    )
    si.add_argument(
        "--sync-search",
        type=float,
        nargs=2,
        metavar=("LO", "HI"),
        help="registration clock offsets searched in the blink sync (s)",
    )
    si.add_argument(
        "--copy-media",
        action="store_true",
        help="copy the frames into OUT (default: symbolic links)",
    )
    si.add_argument("--out", required=True, help="survey folder to write")
    si.add_argument("--force", action="store_true", help="replace an existing folder")
    si.set_defaults(func=_cmd_survey_init)

    return p


def _fail(message: str) -> int:
    print(f"tunnelgraph: error: {message}", file=sys.stderr)
    return 2


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        return int(args.func(args))
    except TunnelgraphError as exc:
        return _fail(str(exc))
    except MemoryError:
        return _fail(
            f"{args.verb}: out of memory; make the survey smaller (tunnel.length, fps, "
            "points_per_ring) or free memory. Files already written are intact"
        )
    except ImportError as exc:  # e.g. `ulimit -v` too small to map a compiled library
        return _fail(f"{args.verb}: cannot load {exc.name or 'a library'} ({exc}); low memory?")
    except OSError as exc:  # a file-system failure the checks up front could not foresee
        where = exc.filename or args.verb
        return _fail(f"{where}: {exc.strerror or exc}. Files already written are intact")
    except KeyboardInterrupt:
        print("tunnelgraph: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
