"""Stage runners with their IO: read a survey's files, call the pure stages, write results.

The CLI verbs (and later `run`) are thin wrappers around these.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .backend.graph import calibrated_sections, gravity_in_camera
from .backend.sequential import SequentialSettings
from .backend.solve import solve
from .config import Config, SimulationConfig, config_to_yaml
from .deliver.deformation import DeformationSettings, analyse
from .deliver.frame import TunnelFrame, down_in_q1, tunnel_frame
from .errors import SurveyFormatError, TunnelgraphError
from .evaluation.metrics import EvaluationSettings, evaluate, merged_cloud
from .io.measurements import direction_windows, load_measurement_arrays, results_from_arrays
from .io.results import load_solution, write_metrics, write_solution
from .io.survey import (
    MEDIA_FRAMES,
    MEDIA_RECORD,
    TRUTH_NPZ,
    load_media_frames,
    load_survey,
    load_truth,
)
from .records import (
    CycleInfo,
    FrontendResult,
    LandmarkRays,
    MarkerBearings,
    MethodResult,
    Odometry,
    Solution,
    SolveInput,
    Survey,
    Truth,
)
from .tunnel import Profile, design_profile

if TYPE_CHECKING:
    from .deliver.control import ControlFit
    from .records import Measurements
    from .sim.simulate import SimulatedSurvey

log = logging.getLogger(__name__)
# ArUco sub-pixel corners, either camera: ~0.3 px measured, 0.5 px assumed (the noise model's)
CORNER_SIGMA_PX = 0.5


def simulate_survey(
    cfg: Config,
    out: str | Path,
    name: str,
    force: bool = False,
    progress: Callable[[int], None] | None = None,
    render_progress: Callable[[int], None] | None = None,
) -> SimulatedSurvey:
    """Simulate `cfg.simulation` into the survey folder `out` (with the resolved config); with
    `simulation.render.enabled` also render both cameras' frames into out/media/ (in
    `render_stage`, so that an interrupted render resumes)."""
    import dataclasses
    import shutil

    from .io.survey import write_survey
    from .sim.simulate import simulate

    sim = simulate(cfg.simulation, name=name, progress=progress)
    extra = dict(sim.tlogs)
    extra["ground_truth/config.resolved.yaml"] = config_to_yaml(cfg).encode()
    if not cfg.simulation.render.enabled:
        write_survey(out, sim.survey, sim.truth, extra_files=extra, force=force)
        return sim
    from .sim.media import render_media

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = render_stage(out, cfg.simulation)
    (stage / "media").mkdir(exist_ok=True)
    t = sim.truth
    try:
        extra |= render_media(cfg.simulation, sim, stage, render_progress)
    except BaseException:
        kept = len(list((stage / "chapters").glob("*.npz")))
        if kept:
            log.warning(
                "%s: render stopped; %d chapters kept in %s: the same command resumes",
                out,
                kept,
                stage,
            )
        else:  # nothing to resume: leave no folder behind
            shutil.rmtree(stage, ignore_errors=True)
        raise
    media = stage / "media"
    survey = dataclasses.replace(
        sim.survey,
        media={c: Path("media") / c for c in ("measurement", "registration")},
        calibration_files={c: Path("media") / f"{c}.yaml" for c in ("measurement", "registration")},
    )
    write_survey(out, survey, t, extra_files=extra, force=force, extra_dirs={"media": media})
    shutil.rmtree(stage, ignore_errors=True)
    return dataclasses.replace(sim, survey=survey)


def render_stage(out: Path, sim_cfg: SimulationConfig) -> Path:
    """The folder beside `out` that a render of `sim_cfg` into `out` works in: kept when the
    render stops (an error, Ctrl-C, a killed job), so that the same command resumes it with
    the chapters already rendered; replaced when the simulation config (seed included, the
    worker count not) or the tunnelgraph version differ; removed once the survey is written."""
    import hashlib
    import json
    import shutil

    from . import __version__

    data = sim_cfg.model_dump(mode="json", exclude={"workers"})
    key = hashlib.sha256(json.dumps([__version__, data], sort_keys=True).encode()).hexdigest()
    stage = out.parent / f".{out.name}.render"
    stamp = stage / "config.sha256"
    if stage.exists() and (not stamp.is_file() or stamp.read_text().strip() != key):
        log.info("%s: an unfinished render of another config; starting afresh", stage)
        shutil.rmtree(stage)
    stage.mkdir(exist_ok=True)
    if not stamp.is_file():
        stamp.write_text(key + "\n")
    return stage


MIN_SECTIONS = 2  # cross-section frames a survey needs (one section has no travel direction)


def frontend_survey(
    cfg: Config,
    survey: Survey,
    progress: Callable[[int], None] | None = None,
    media_progress: Callable[[int], None] | None = None,
) -> Measurements:
    """Run the front-end on a loaded survey and write SURVEY/frontend/ (measurements.npz,
    summary.yaml, the resolved config). A survey with media (and `frontend.media.source` auto or
    media) is first extracted from its frames (`media.extract_media`); SURVEY/frontend/media.yaml
    then records the cameras' sync and the extraction counts. The front-end folder is checked
    first and locked while the front-end runs (`io.atomic.folder_lock`), whoever calls."""
    from .io.atomic import check_output_dir, folder_lock

    folder = Path(survey.root) / "frontend"
    check_output_dir(folder, "the survey's front-end folder")
    with folder_lock(folder, "the survey's front-end folder"):
        return _frontend_locked(cfg, survey, progress, media_progress)


def _frontend_locked(
    cfg: Config,
    survey: Survey,
    progress: Callable[[int], None] | None,
    media_progress: Callable[[int], None] | None,
) -> Measurements:
    import dataclasses

    import yaml

    from .frontend.run import run_frontend, settings_from_config
    from .io.atomic import npz_bytes, write_bytes_atomic
    from .io.measurements import write_measurements

    src = cfg.frontend.media.source
    if src == "media" and not survey.media:
        raise TunnelgraphError(
            f"{survey.root}: frontend.media.source is 'media' but the survey has no media"
        )
    record = None
    if survey.media and src != "pixels":
        from .frontend.distributed import executor_settings
        from .frontend.media import extract_media

        ex = extract_media(
            survey,
            cfg.frontend.media,
            cfg.frontend.workers,
            media_progress,
            executor_settings(cfg.frontend),
        )
        survey = dataclasses.replace(survey, frames=ex.frames)
        record = media_record(ex)
    sections = int(np.count_nonzero((survey.frames.section > 0) & survey.frames.laser_on))
    if sections < MIN_SECTIONS:
        raise TunnelgraphError(
            f"{survey.root}: frames: {sections} cross-section frame(s) with the laser on; "
            f"a survey needs at least {MIN_SECTIONS}"
        )
    m = run_frontend(survey, settings_from_config(cfg.frontend), progress=progress)
    if not m.raw.ok.any():
        raise TunnelgraphError(
            f"{survey.root}: frames: no frame registered (0 of {survey.frames.n}): the "
            "registration camera's laser pixels give no pose, so there is nothing to solve; "
            "nothing was written"
        )
    resolved = cfg.model_copy(update={"survey": Path(survey.root)})
    write_measurements(survey.root, m, config_to_yaml(resolved))
    media_yaml = Path(survey.root) / MEDIA_RECORD
    media_frames = Path(survey.root) / MEDIA_FRAMES
    if record is not None:
        # the extracted pixels, for the relinearised passes (they re-run the front-end)
        write_bytes_atomic(media_frames, npz_bytes(survey.frames.to_arrays()))
        write_bytes_atomic(media_yaml, yaml.safe_dump(record, sort_keys=False).encode())
    else:
        media_yaml.unlink(missing_ok=True)
        media_frames.unlink(missing_ok=True)
    return m


def media_record(ex: Any) -> dict[str, Any]:
    """What the media extraction found, for SURVEY/frontend/media.yaml."""
    s = ex.sync
    c = ex.counts
    return {
        "registration_offset_s": float(ex.offset_s),
        "registration_offset_frames": int(ex.offset_frames),
        "sync": None
        if s is None
        else {
            "offset_s": s.offset_s,
            "std_error_s": s.std_error_s,
            "interval_s": s.interval_s,
            "edges_used": s.edges_used,
            "edges_measurement": s.edges_a,
            "edges_registration": s.edges_b,
            "ambiguous": s.ambiguous,
        },
        "frames": {k: int(v.size) for k, v in c.items()},
        "median_centres_per_frame": {
            k: float(np.median(v)) if v.size else 0.0 for k, v in c.items()
        },
        "laser_on_frames": {
            "measurement": int(ex.frames.laser_on.sum()),
            "registration": int(ex.laser_on_registration.sum()),
        },
        "landmark_detections": int(ex.frames.lm_id.size),
    }


def sequential_settings(cfg: Config) -> SequentialSettings:
    s = cfg.solve.sequential
    return SequentialSettings(
        s.stabilization, s.pose_adjustment, s.joint_translation, joint_direction=s.joint_direction
    )


def evaluation_settings(cfg: Config) -> EvaluationSettings:
    e = cfg.evaluation
    return EvaluationSettings(e.relative_length_m, e.max_checkpoint_distance_m, e.cloud_points)


def load_solve_input(survey: Survey) -> SolveInput:
    """The front-end's registrations and travel-direction windows of a survey."""
    return solve_input(survey, load_measurement_arrays(survey.root))


def solve_input(survey: Survey, z: dict[str, np.ndarray]) -> SolveInput:
    """`load_solve_input` on measurement arrays already in memory (measurements.npz's, or
    `io.measurements.measurement_arrays` of a front-end just run)."""
    raw, stab = results_from_arrays(z, survey.root)
    n = survey.frames.n
    if raw.qTp.shape[0] != n:
        raise SurveyFormatError(
            f"{survey.root / 'frontend' / 'measurements.npz'}: raw_qTp: {raw.qTp.shape[0]} "
            f"frames but the survey has {n} (re-run `tunnelgraph frontend --force`)"
        )
    windows = {v: direction_windows(z, v) for v in ("raw", "stab") if f"dir_{v}_window" in z}
    odometry = {
        u: Odometry(z[f"tel_{u}_rel_T"], z[f"tel_{u}_rel_cov"], z[f"tel_{u}_rel_valid"])
        for u in ("measurement", "registration")
        if f"tel_{u}_rel_T" in z
    }
    gravity = {
        u: gravity_in_camera(z[f"tel_{u}_roll"], z[f"tel_{u}_pitch"], z[f"tel_{u}_rp_valid"], bTc)
        for u, bTc in (("measurement", survey.bTp), ("registration", survey.bTq))
        if f"tel_{u}_roll" in z
    }
    cam = survey.registration_camera
    lm_c = z["lm_corners"].astype(float)
    norm = cam.normalized(lm_c.reshape(-1, 2)).reshape(-1, 4, 2) if len(lm_c) else lm_c
    landmarks = LandmarkRays(
        z["lm_frame"].astype(np.int64),
        z["lm_id"].astype(np.int64),
        norm,
        float(survey.landmark_size),
        CORNER_SIGMA_PX / float(cam.fx),
    )
    ck = survey.checkpoints
    return SolveInput(
        raw,
        stab,
        windows,
        survey.cycles,
        survey.frames.handoff,
        odometry,
        gravity,
        landmarks,
        None if ck is None else np.unique(ck.frame).astype(np.int64),
        survey.measurement_camera,
        survey.laser,
        fisheye_marker_bearings(survey),
    )


def fisheye_marker_bearings(survey: Survey) -> MarkerBearings | None:
    """The survey's landmark detections in the measurement fisheye (frames.npz fm_*) as unit
    bearings through its assumed camera; None without them, and None when the front-end read
    the survey's media (frontend/media.yaml): the detections in frames.npz are then the
    simulator's, not the frames', and a frames-only solve must not see them."""
    det = survey.fisheye_markers
    if det is None or not len(det) or (Path(survey.root) / MEDIA_RECORD).is_file():
        return None
    cam = survey.measurement_camera
    rays, dray = cam.unproject_jacobian(np.asarray(det.corners, float).reshape(-1, 2))
    return MarkerBearings(
        det.frame.astype(np.int64),
        det.id.astype(np.int64),
        rays.reshape(-1, 4, 3),
        CORNER_SIGMA_PX / float(cam.fx),
        np.moveaxis(dray, 0, -1).reshape(-1, 4, 3, 4),
    )


def frame_labels(survey: Survey) -> tuple[np.ndarray, np.ndarray]:
    """(cycle, section) number of every frame (0 for hand-off frames)."""
    cyc = np.zeros(survey.frames.n, np.int64)
    sec = np.zeros(survey.frames.n, np.int64)
    for c in survey.cycles:
        cyc[c.first_frame : c.last_frame + 1] = c.index
        sec[c.first_frame : c.last_frame + 1] = np.arange(1, c.last_frame - c.first_frame + 2)
    return cyc, sec


def has_truth(root: str | Path) -> bool:
    return (Path(root) / TRUTH_NPZ).exists()


def solution_sections(data: SolveInput, sol: Solution, variant: str) -> FrontendResult:
    """The registrations a solution used, their ring points corrected by its calibration."""
    return calibrated_sections(
        data.registrations(variant), sol.calibration, data.camera, data.laser
    )


def evaluate_solution(
    survey: Survey,
    truth: Truth,
    data: SolveInput,
    sol: Solution,
    variant: str,
    cfg: Config,
    solve_seconds: float | None,
    sections: FrontendResult | None = None,
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Metrics of a solution; `sections`: `solution_sections`, when already computed."""
    return evaluate(
        survey,
        truth,
        sections if sections is not None else solution_sections(data, sol, variant),
        sol,
        data.windows,
        variant,
        evaluation_settings(cfg),
        solve_seconds,
    )


@dataclass(frozen=True)
class SurveyInputs:
    """A survey's inputs to every back-end and to the evaluation, loaded once (`load_inputs`)
    and passed to each method's solve."""

    survey: Survey
    data: SolveInput
    truth: Truth | None  # simulated surveys only


def load_inputs(root: str | Path, survey: Survey | None = None) -> SurveyInputs:
    """The survey (read unless given, already loaded from `root`), its front-end measurements
    and (when present) its ground truth."""
    survey = survey if survey is not None else load_survey(root)
    truth = load_truth(root) if has_truth(root) else None
    data = load_solve_input(survey)
    if not data.raw.ok.any():
        raise TunnelgraphError(
            f"{Path(root) / 'frontend' / 'measurements.npz'}: raw_status: no frame registered "
            f"(0 of {data.raw.ok.size}): nothing to solve"
        )
    return SurveyInputs(survey, data, truth)


def solve_survey(
    cfg: Config, inputs: SurveyInputs, method: str, out: str | Path, incremental: bool = False
) -> MethodResult:
    """Solve one method and write its result folder (+ metrics with ground truth); with
    `incremental` (method graph) by iSAM2 cycle by cycle, plus OUT/incremental.npz / .yaml
    (`write_incremental`).

    Returns the method's result record (metrics None without ground truth)."""
    from .report.html import method_result

    t0 = time.perf_counter()
    survey, data = inputs.survey, inputs.data
    seq = sequential_settings(cfg)
    partial: list[Solution] = []
    sol, variant, seconds = solve(
        method,
        data,
        seq,
        cfg.solve.graph,
        survey.fps,
        incremental=incremental,
        on_cycle=(lambda k, p, s: partial.append(p)) if incremental else None,
    )
    if method == "graph" and not incremental and relinearizable(cfg, survey.root):
        data, sol, extra = relinearized_solve(cfg, inputs, sol)
        inputs = replace(inputs, data=data)
        seconds += extra
    sections = solution_sections(data, sol, variant)  # once, for the cloud and the metrics
    cloud = None
    cyc, sec = frame_labels(survey)
    if cfg.solve.output.cloud:
        cloud = merged_cloud(sections, sol.frames, sol.poses, cfg.solve.output.cloud_every)
    if sol.landmarks is None and data.landmarks is not None:  # none / sequential: from views
        from .deliver.control import landmarks_from_views

        sol = replace(sol, landmarks=landmarks_from_views(sol, data.landmarks, survey.cycles))
    info = {
        "variant": variant,
        "survey": str(Path(survey.root)),
        "frames_with_pose": int(sol.frames.size),
        "solve_seconds": round(seconds, 4),
        **sol.info,
    }
    d = deliver_frames(cfg, inputs, sol, cloud, method)
    write_solution(
        out,
        sol,
        survey.frames.time,
        config_to_yaml(cfg),
        info,
        cloud,
        cyc,
        sec,
        las=cfg.solve.output.las,
        e57=cfg.deliver.e57,
        crs=d.crs,
        local_crs_name=d.crs_name,
        extra=d.cloud_extra,
        pose_extra=d.pose_extra,
        eTq=d.export_T,
    )
    write_deliverables(cfg, d, method, Path(out))
    write_incremental(Path(out), partial, data.cycles)
    metrics: dict[str, Any] | None = None
    pe: dict[str, np.ndarray] | None = None
    if inputs.truth is not None:
        metrics, pe = evaluate_solution(
            survey, inputs.truth, data, sol, variant, cfg, seconds, sections
        )
        write_metrics(out, metrics, pe)
    else:  # the new poses are written: an earlier run's metrics are stale
        for stale in ("metrics.json", "pose_errors.csv"):
            (Path(out) / stale).unlink(missing_ok=True)
    log.info(
        "%s: %d sections solved in %.2f s (%.1f s with IO) -> %s",
        method,
        sol.frames.size,
        seconds,
        time.perf_counter() - t0,
        out,
    )
    return method_result(method, sol, metrics, pe, cloud[0] if cloud is not None else None)


def from_media(cfg: Config, root: str | Path) -> bool:
    """Whether the survey's measurements came from its media (`frontend.media.source: media`,
    or frontend/media.yaml written by the last front-end run)."""
    return cfg.frontend.media.source == "media" or (Path(root) / MEDIA_RECORD).is_file()


def relinearizable(cfg: Config, root: str | Path) -> bool:
    """Whether a graph solve runs the relinearised passes: asked for (`passes` > 0), and on a
    survey measured from its media only when the front-end kept the pixels it extracted
    (frontend/media_frames.npz, written since session 38): the passes re-run the front-end
    on them. Without them a warning says the passes are skipped."""
    if not cfg.solve.graph.calibration.relinearize.passes:
        return False
    if from_media(cfg, root) and not (Path(root) / MEDIA_FRAMES).is_file():
        log.warning(
            "%s: solve.graph.calibration.relinearize: skipped, the survey's measurements came "
            "from its media and %s is missing (written by a front-end run since session 38; "
            "run `tunnelgraph frontend` again); the fisheye correction stays first order",
            root,
            MEDIA_FRAMES,
        )
        return False
    return True


def relinearized_solve(
    cfg: Config, inputs: SurveyInputs, sol: Solution
) -> tuple[SolveInput, Solution, float]:
    """The graph's fisheye calibration relinearised by front-end passes (`relinearize.py`)
    after its ordinary solve `sol`: (the input and solution in the survey camera's terms, the
    passes' seconds). Each pass runs the front-end in memory (the survey's own measurements
    stay as they are), without the stabilised registrations: the last pass's input has none.
    On a survey measured from its media the passes start from the pixels the front-end
    extracted (`load_media_frames`), not from frames.npz."""
    from .backend.solve import solve
    from .cameras import fisheye_with, invert_fisheye
    from .frontend.run import run_frontend, settings_from_config
    from .io.measurements import measurement_arrays
    from .relinearize import finish, relinearize

    survey0 = inputs.survey
    if from_media(cfg, survey0.root):  # the pixels the front-end extracted from the media
        survey0 = replace(survey0, frames=load_media_frames(survey0))
    camera = survey0.measurement_camera
    rc = cfg.solve.graph.calibration.relinearize
    # the graph reads the raw registrations only: the landmark-stabilised pass (half the
    # front-end's time) is left out
    settings = replace(settings_from_config(cfg.frontend), stabilize=False)

    def run_pass(lin: np.ndarray) -> tuple[SolveInput, Solution]:
        survey = replace(survey0, measurement_camera=fisheye_with(camera, lin))
        m = run_frontend(survey, settings)
        data = replace(
            solve_input(survey, measurement_arrays(m)), fisheye_prior=invert_fisheye(lin)
        )
        return data, solve("graph", data, None, cfg.solve.graph, survey.fps)[0]

    data, last, passes = relinearize(
        inputs.data, sol, run_pass, rc, cfg.solve.graph.fisheye.sigmas()
    )
    data, last = finish(data, last, passes, camera, rc, inputs.data)
    return data, last, sum(p.seconds for p in passes)


def write_incremental(out: Path, partial: list[Solution], cycles: tuple[CycleInfo, ...]) -> None:
    """The live mode's survey after every cycle: OUT/incremental.npz (`cycle` (N,) the cycle
    index after which, `frames` (N,), `poses` (N, 4, 4) Q_1 <- P, concatenated over cycles)
    and OUT/incremental.yaml (per cycle: sections, new factors / variables, iSAM2 updates,
    variables relinearised, error, seconds). Without partial solutions (a batch solve) both
    are removed (an earlier run's would be stale)."""
    import yaml

    from .io.atomic import write_npz_atomic, write_text_atomic

    if not partial:
        for stale in ("incremental.npz", "incremental.yaml"):
            (out / stale).unlink(missing_ok=True)
        return
    idx = [cycles[k].index for k in range(len(partial))]
    write_npz_atomic(
        out / "incremental.npz",
        {
            "cycle": np.concatenate(
                [np.full(p.frames.size, i, np.int64) for i, p in zip(idx, partial, strict=True)]
            ),
            "frames": np.concatenate([p.frames for p in partial]).astype(np.int64),
            "poses": np.concatenate([p.poses for p in partial]),
        },
    )
    rows = [p.info.get("incremental_cycle", {}) for p in partial]
    write_text_atomic(out / "incremental.yaml", yaml.safe_dump({"cycles": rows}, sort_keys=False))


def evaluate_folder(cfg: Config, root: str | Path, result: str | Path) -> dict[str, Any]:
    """Evaluate an existing result folder against the survey's ground truth."""
    if not has_truth(root):
        raise SurveyFormatError(f"{Path(root) / TRUTH_NPZ}: no ground truth to evaluate against")
    inputs = load_inputs(root)
    survey, data = inputs.survey, inputs.data
    assert inputs.truth is not None
    sol = load_solution(result)
    variant = str(sol.info.get("variant", "raw"))
    if variant not in ("raw", "stab"):
        raise SurveyFormatError(f"{Path(result) / 'solution.yaml'}: variant: raw or stab")
    if sol.frames.size and sol.frames.max() >= survey.frames.n:
        raise SurveyFormatError(f"{Path(result) / 'poses.npz'}: frames: beyond the survey's")
    secs = sol.info.get("solve_seconds")
    metrics, pe = evaluate_solution(
        survey,
        inputs.truth,
        data,
        sol,
        variant,
        cfg,
        float(secs) if isinstance(secs, int | float) else None,
    )
    write_metrics(result, metrics, pe)
    return metrics


# --- deliverables (issue 19) ----------------------------------------------------------------------

EXTRA_NAMES = ("chainage_m", "offset_m", "height_m")
TUNNEL_CRS_NAME = "tunnelgraph tunnel frame: x along the tunnel at chainage 0, y left, z up (m)"


@dataclass(frozen=True)
class Delivered:
    """The frames a solve's exports are written in (`deliver_frames`)."""

    frame: TunnelFrame | None  # the tunnel frame (chainage, offset, height), None: not found
    control: ControlFit | None  # the Helmert fit onto control points
    export_T: np.ndarray | None  # (4, 4) exports' frame <- Q_1 (None: exports in Q_1)
    crs: str | None  # EPSG code of the exports' frame
    crs_name: str | None  # name of the local engineering CRS otherwise
    suv: np.ndarray | None  # (N, 3) chainage, offset, height of the cloud's points (m)
    pose_suv: np.ndarray | None  # (K, 3) the same of the sections
    profile: Profile | None  # the design cross-section

    @property
    def cloud_extra(self) -> dict[str, np.ndarray] | None:
        """The cloud files' extra float32 fields chainage_m, offset_m, height_m."""
        if self.suv is None:
            return None
        return {k: self.suv[:, i].astype(np.float32) for i, k in enumerate(EXTRA_NAMES)}

    @property
    def pose_extra(self) -> dict[str, np.ndarray] | None:
        """poses.csv's extra columns (the same per section)."""
        if self.pose_suv is None:
            return None
        return {k: self.pose_suv[:, i] for i, k in enumerate(EXTRA_NAMES)}


def check_deliver_inputs(cfg: Config) -> None:
    """The deliverables' own inputs, read before any expensive work: the design profile, the
    control points and their CRS (TunnelgraphError naming the file or key)."""
    design_of(cfg)
    c = cfg.deliver.control
    if c.path is not None:
        from .deliver.control import read_control_points

        read_control_points(c.path)
    if c.crs is not None:
        from .io.exports import crs_wkt

        try:
            crs_wkt(c.crs)
        except TunnelgraphError as exc:
            raise TunnelgraphError(f"deliver.control.crs: {exc}") from None
        if c.path is None:
            raise TunnelgraphError(
                f"deliver.control.crs: {c.crs} needs control points (deliver.control.path) to "
                "put the survey into that system"
            )


def design_of(cfg: Config) -> Profile | None:
    """The design cross-section: `deliver.design.profile`, or the simulated tunnel's profile
    when the config simulates (its owner's drawings), else None."""
    p = cfg.deliver.design.profile
    if p is None and cfg.survey is None:
        p = cfg.simulation.tunnel.profile
    if p is None:
        return None
    return design_profile(p.kind, p.width, p.height, p.diameter, p.path, p.samples)


def registration_down(data: SolveInput, survey: Survey, sol: Solution) -> np.ndarray | None:
    """Gravity (down) in Q_1 from the registration UAV's roll/pitch through the cycle poses
    (deliver.frame.down_in_q1); None without telemetry."""
    g = data.gravity.get("registration")
    if g is None:
        return None
    cyc = np.full(survey.frames.n, -1)
    for k, c in enumerate(survey.cycles):
        cyc[c.first_frame : c.last_frame + 1] = k
    ok = g.valid & (cyc >= 0)
    if not ok.any():
        return None
    return down_in_q1(sol.cycle_poses[cyc[ok]], g.down_c[ok], np.ones(int(ok.sum()), bool))


def deliver_frames(
    cfg: Config,
    inputs: SurveyInputs,
    sol: Solution,
    cloud: tuple[np.ndarray, np.ndarray] | None,
    method: str,
) -> Delivered:
    """The tunnel frame, the control-point fit and the exports' frame of a solution.

    The tunnel frame needs the cloud; a failure to find it (a solve too poor to show a tunnel)
    is a warning and the exports stay in Q_1. With control points the exports are in their
    system (the Helmert fit) and up is that system's z."""
    dc = cfg.deliver
    profile = design_of(cfg)
    control = None
    if dc.control.path is not None:
        from .deliver.control import fit_control_points, read_control_points

        if sol.landmarks is None:
            raise TunnelgraphError(
                f"{dc.control.path}: {method} has no marker estimates to fit the control "
                "points to (no landmark was seen)"
            )
        control = fit_control_points(
            read_control_points(dc.control.path),
            sol.landmarks,
            fixed_scale=dc.control.fixed_scale,
            alpha=dc.control.alpha,
            method=method,
        )
        if not control.fit.passed:
            log.warning(
                "%s: control points: variance factor %.2f outside its interval [%.2f, %.2f]; "
                "%d point(s) flagged (control.yaml)",
                method,
                control.fit.variance_factor,
                *control.fit.interval,
                int(control.fit.flagged.sum()),
            )
    none = Delivered(None, control, None, None, None, None, None, profile)
    if dc.frame == "q1":
        return none
    if cloud is None or len(sol.frames) < 2:
        # no tunnel frame without a cloud (solve.output.cloud: false, e.g. the ablation runs)
        log.info("%s: no cloud, so no tunnel frame: the exports stay in Q_1", method)
        return none
    down: np.ndarray | None
    if control is not None:
        cT = control.fit.transform.matrix
        down = np.linalg.solve(cT[:3, :3], np.array([0.0, 0.0, -1.0]))
        down = down / np.linalg.norm(down)
    else:
        down = registration_down(inputs.data, inputs.survey, sol)
    design = dc.design
    radius = (
        None
        if design.radius == "fitted"
        else (float("inf") if design.radius == "straight" else float(design.radius))
    )
    grade = None if design.grade == "fitted" else float(design.grade)
    pts = np.asarray(cloud[0], float)
    try:
        tf = tunnel_frame(
            sol.poses, pts, down, profile, radius, grade, start_chainage_m=design.start_chainage_m
        )
    except TunnelgraphError as exc:
        log.warning("%s: %s; the exports stay in Q_1", method, exc)
        return none
    suv = np.stack(tf.to_tunnel(pts), axis=1)
    pose_suv = np.stack(tf.to_tunnel(sol.poses[:, :3, 3]), axis=1)
    if control is not None:
        T, crs, name = control.fit.transform.matrix, dc.control.crs, None
    else:
        T, crs, name = tf.eTq, None, TUNNEL_CRS_NAME
    return Delivered(tf, control, T, crs, name, suv, pose_suv, profile)


def deformation_settings(cfg: Config) -> DeformationSettings:
    d = cfg.deliver.deformation
    return DeformationSettings(
        cell_m=d.cell_m,
        cell_deg=d.cell_deg,
        background_m=d.background_m,
        threshold_m=d.threshold_mm * 1e-3,
        min_area_m2=d.min_area_m2,
        fit_window_m=d.fit_window_m,
        tolerance_m=d.tolerance_mm * 1e-3,
        ring_shift=d.ring_shift,
        systematic_m=d.systematic_m,
        station_every_m=d.station_every_m,
        station_half_width_m=d.station_half_width_m,
        chords_deg=tuple((float(a), float(b)) for a, b in d.chords_deg),
    )


def write_deliverables(cfg: Config, d: Delivered, method: str, out: Path) -> None:
    """tunnel_frame.yaml, control.yaml, deformation/ and the configured cross-sections of a
    result folder; files of an earlier run that this one does not write are removed."""
    from .deliver.plots import developed_map_png, stations_png
    from .io.deliverables import (
        DESIGN_PROFILE,
        TUNNEL_FRAME,
        remove_deformation,
        write_deformation,
        write_frame,
    )

    if d.control is not None:
        from .deliver.control import write_control

        write_control(out, d.control)
    else:
        (out / "control.yaml").unlink(missing_ok=True)
    if d.frame is None:
        for name in (TUNNEL_FRAME, DESIGN_PROFILE):
            (out / name).unlink(missing_ok=True)
        remove_deformation(out)
        remove_sections(out)
        return
    export = "control" if d.control is not None else "tunnel"
    write_frame(out, d.frame, export, d.crs, d.profile)
    dc = cfg.deliver.deformation
    assert d.suv is not None
    s, u, v = d.suv.T
    if d.profile is not None and dc.enabled and method in dc.methods:
        t0 = time.perf_counter()
        res = analyse(s, u, v, d.profile, deformation_settings(cfg))
        pngs = {
            "deviation_map.png": developed_map_png(res, f"{method}: lining against the design"),
            "stations.png": stations_png(res),
        }
        write_deformation(out, res, method, pngs)
        log.info(
            "%s: deformation: %d local deformation(s) beyond %.0f mm, %d clearance violation(s) "
            "beyond %.0f mm, deviation RMS %.1f mm (%.1f s)",
            method,
            len(res.anomalies),
            dc.threshold_mm,
            len(res.violations),
            dc.tolerance_mm,
            res.deviation_rms_m * 1e3,
            time.perf_counter() - t0,
        )
    else:
        remove_deformation(out)
    sc = cfg.deliver.sections
    if sc.at or sc.every_m is not None:
        write_sections(out, s, u, v, d.profile, sc.at, sc.every_m, sc.half_width_m)
    else:
        remove_sections(out)


SECTION_FILES = ("sections.csv", "sections_summary.csv", "sections.dxf")


def remove_sections(out: Path) -> None:
    for name in SECTION_FILES:
        (out / name).unlink(missing_ok=True)


def write_sections(
    out: Path,
    s: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    profile: Profile | None,
    at: list[float],
    every_m: float | None,
    half_width: float,
    dxf_points: int = 0,
) -> list[Path]:
    """sections.csv, sections_summary.csv and sections.dxf at chainages `at` or every
    `every_m` metres of the surveyed range."""
    from .deliver.sections import (
        chainages_every,
        cross_sections,
        sections_csv,
        sections_dxf,
        sections_summary_csv,
    )
    from .io.atomic import write_bytes_atomic, write_text_atomic

    if at:
        where = np.asarray(at, float)
    elif every_m is not None:
        where = chainages_every(float(every_m), s.min(), s.max())
    else:
        raise TunnelgraphError("sections: give chainages (at) or a spacing (every_m)")
    secs = cross_sections(s, u, v, where, half_width=half_width, profile=profile)
    write_text_atomic(out / "sections.csv", sections_csv(secs))
    write_text_atomic(out / "sections_summary.csv", sections_summary_csv(secs))
    write_bytes_atomic(out / "sections.dxf", sections_dxf(secs, profile, points=dxf_points))
    return [out / n for n in SECTION_FILES]


def sections_of_result(
    result: Path,
    out: Path,
    at: list[float],
    every_m: float | None,
    half_width: float,
    dxf_points: int = 0,
) -> list[Path]:
    """`tunnelgraph sections`: cross-sections of a result folder's cloud (its tunnel
    coordinates and design profile) into OUT."""
    from .io.deliverables import read_design_profile, read_tunnel_cloud

    profile = read_design_profile(result)
    _, suv = read_tunnel_cloud(result)
    s, u, v = suv.T
    return write_sections(out, s, u, v, profile, at, every_m, half_width, dxf_points)


def diff_results(a_dir: Path, b_dir: Path, out: Path, threshold_mm: float) -> Path:
    """`tunnelgraph diff`: the change of epoch B's lining relative to epoch A's.

    Both result folders carry tunnel coordinates. Without control points B's points start in
    A's frame through their section coordinates (the same chainage, offset and height,
    `deliver.design.start_chainage_m` making the chainages agree), with control points in
    their common system; ICP on the lining refines (deliver/diff.py: along the tunnel's axis
    the lining alone does not constrain it and the start is kept). Writes OUT/diff.yaml,
    regions.csv, change_map.png and change.ply (B's points in A's frame with `change_m`)."""
    import yaml

    from .deliver.diff import DiffSettings, diff_epochs, render_change_map
    from .io.atomic import write_bytes_atomic, write_text_atomic
    from .io.deliverables import read_design_profile, read_frame, read_tunnel_cloud
    from .io.results import ply_bytes

    fa = read_frame(a_dir)
    read_frame(b_dir)  # B must have one too
    pa, _ = read_tunnel_cloud(a_dir)
    pb, suv_b = read_tunnel_cloud(b_dir)
    profile = read_design_profile(a_dir)
    exports = [
        yaml.safe_load((d / "tunnel_frame.yaml").read_text())["exports"] for d in (a_dir, b_dir)
    ]
    if exports == ["control", "control"]:
        b_in_a = pb  # both in the control points' system
        start = "control points (a common system)"
    else:
        sb = suv_b[:, 0] - fa.start_chainage_m
        b_in_a = fa.alignment.section_to_world(sb, suv_b[:, 1], suv_b[:, 2])
        start = "section coordinates (same chainage, offset, height)"
    al = fa.alignment
    cu = profile.center_u if profile is not None else 0.0
    cv = profile.center_v if profile is not None else float(np.median(suv_b[:, 2]))

    def polar(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        s, u, v = al.world_to_section(p)
        return s + fa.start_chainage_m, np.arctan2(v - cv, u - cu), np.hypot(u - cu, v - cv)

    settings = DiffSettings(threshold=threshold_mm * 1e-3)
    d = diff_epochs(pa, b_in_a, polar, None, settings)
    e = d.alignment
    doc = {
        "a": str(a_dir),
        "b": str(b_dir),
        "start": start,
        "aTb": [[float(x) for x in row] for row in e.aTb],
        "fitness": float(e.fitness),
        "inlier_rmse_m": float(e.inlier_rmse),
        "axial_degenerate": bool(e.axial_degenerate),
        "threshold_mm": threshold_mm,
        "regions": len(d.regions),
    }
    write_text_atomic(out / "diff.yaml", yaml.safe_dump(doc, sort_keys=False))
    lines = ["sign,chainage_m,angle_deg,peak_mm,area_m2,chainage_from_m,chainage_to_m"]
    for r in d.regions:
        lines.append(
            f"{r.sign},{r.centre_chainage:.3f},{np.degrees(r.centre_angle):.2f},"
            f"{r.peak_mm:.2f},{r.area_m2:.4f},{r.chainage_range[0]:.3f},{r.chainage_range[1]:.3f}"
        )
    write_text_atomic(out / "regions.csv", "\n".join(lines) + "\n")
    png = render_change_map(d.map, d.regions, title=f"{b_dir.name} relative to {a_dir.name}")
    write_bytes_atomic(out / "change_map.png", png)
    n = len(d.b_aligned)
    z = np.zeros(n, np.int64)
    write_bytes_atomic(
        out / "change.ply",
        ply_bytes(
            d.b_aligned, z, z, z, np.zeros(n), extra={"change_m": d.change.astype(np.float32)}
        ),
    )
    log.info(
        "diff: %d change region(s) beyond %.0f mm -> %s (ICP fitness %.2f, rmse %.1f mm%s)",
        len(d.regions),
        threshold_mm,
        out,
        e.fitness,
        e.inlier_rmse * 1e3,
        ", axial translation not observable: kept from the start" if e.axial_degenerate else "",
    )
    return out
