"""`tunnelgraph survey init`: a survey folder from two cameras' recordings, their calibration
files, a rig file and (optionally) the UAVs' flight logs.

`init_survey` reads as its table of contents:
1. `check_inputs`: every file is found and read (calibrations, rig, boundaries, logs, the
   media indexed and their frame size checked) before any frame is decoded;
2. `signals.camera_signals` for each camera: laser pixel counts and image motion per frame;
3. blink sync: the laser states of both cameras (`signals.blink_states`) give the
   registration camera's clock offset (`frontend.sync.estimate_offset`); measurement frame i
   is paired with registration frame i + round(offset x fps);
4. each flight log's clock offset: its horizontal speed correlated with the image motion of
   its UAV's camera (`frontend.telemetry.estimate_clock_offset`);
5. segmentation (`segment.segment`) on the registration UAV's motion (its log's speed, else
   its frames' image motion) and the measurement UAV's stillness (likewise), or the
   boundaries file;
6. the survey written atomically (`io.survey.write_survey`) and loaded back (`load_survey`).
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from ..cameras import FisheyeCamera, PinholeCamera
from ..config import MediaConfig, SurveyInitConfig
from ..errors import SurveyFormatError, TunnelgraphError
from ..frontend.sync import SyncResult
from ..io import media as mio
from ..io.tlog import TelemetryLog
from ..records import CycleInfo, Frames, Survey
from .files import Rig, read_boundaries, read_rig
from .segment import Segmentation, SegmentSignals, frame_labels, segment
from .signals import CameraSignals, video_fps

log = logging.getLogger(__name__)
F64 = NDArray[np.float64]
CAMERAS = ("measurement", "registration")


@dataclass(frozen=True)
class InitRequest:
    """What the user hands over (paths as given; see the CLI's `survey init --help`)."""

    media: dict[str, Path]  # camera -> video file, chapter folder or image folder
    calibration: dict[str, Path]  # camera -> OpenCV calibration file
    rig: Path
    out: Path
    logs: dict[str, Path] = field(default_factory=dict)  # UAV -> flight log
    boundaries: Path | None = None
    fps: float | None = None  # None: from the videos' containers
    link_media: bool = True  # symlink the frames into the survey (else copy them)
    force: bool = False


@dataclass(frozen=True)
class Inputs:
    """The checked inputs: cameras, rig, media indexes, frame rate, logs, override cycles."""

    cameras: dict[str, FisheyeCamera | PinholeCamera]
    rig: Rig
    index: dict[str, mio.MediaIndex]
    fps: float
    logs: dict[str, TelemetryLog]
    clock_search: dict[str, tuple[float, float]]
    override: tuple[CycleInfo, ...] | None


@dataclass(frozen=True)
class ClockOffset:
    """A flight log's clock offset (t_boot = t_cam + offset_s) and how sure it is."""

    offset_s: float
    score: float
    ambiguous: bool


@dataclass(frozen=True)
class InitResult:
    """What `init_survey` found and wrote."""

    root: Path
    n_frames: int
    n_registration_frames: int
    fps: float
    sync: SyncResult
    offset_frames: int
    laser_on_fraction: float
    clock_offsets: dict[str, ClockOffset]
    segmentation: Segmentation
    sources: dict[str, str]  # UAV -> what its motion came from


def check_inputs(req: InitRequest) -> Inputs:
    """Read and check every input short of decoding all frames (step 1 of the module doc);
    a problem raises a TunnelgraphError naming the file (and key)."""
    from ..frontend.run import clock_search_window
    from ..io.flightlog import read_flight_log

    if Path(req.out).exists() and not req.force:
        raise SurveyFormatError(f"{req.out}: already exists (use --force to replace it)")
    for c in CAMERAS:
        if not Path(req.media[c]).exists():
            raise SurveyFormatError(f"{req.media[c]}: {c} camera's frames not found")
    cams = {
        "measurement": mio.read_calibration(req.calibration["measurement"], "opencv_fisheye"),
        "registration": mio.read_calibration(req.calibration["registration"], "opencv_pinhole"),
    }
    rig = read_rig(req.rig)
    index = {c: mio.index_media(req.media[c]) for c in CAMERAS}
    for c in CAMERAS:
        cam = cams[c]
        first = next(mio.read_frames(index[c], 0, 1))
        extra = (first.shape[0] - cam.height, first.shape[1] - cam.width)
        if extra not in ((0, 0), (cam.height % 2, cam.width % 2)):
            raise SurveyFormatError(
                f"{req.media[c]}: frames are {first.shape[1]}x{first.shape[0]} px, the "
                f"calibration {req.calibration[c]} says {cam.width}x{cam.height}"
            )
    fps = req.fps
    if fps is None:
        rates = {c: video_fps(index[c]) for c in CAMERAS}
        if None in rates.values():
            which = next(c for c in CAMERAS if rates[c] is None)
            raise SurveyFormatError(
                f"{req.media[which]}: no frame rate (image folders have none): give --fps"
            )
        fm, fr = float(rates["measurement"]), float(rates["registration"])  # type: ignore[arg-type]
        if abs(fm - fr) > 1e-3 * fm:
            raise SurveyFormatError(
                f"{req.media['registration']}: {fr:g} fps, the measurement camera "
                f"{req.media['measurement']} {fm:g} fps; both cameras must run at one rate"
            )
        fps = fm
    if not fps > 0:
        raise SurveyFormatError(f"--fps: must be positive, got {fps}")
    n = index["measurement"].count
    t = np.arange(n) / fps
    logs = {uav: read_flight_log(p).log for uav, p in req.logs.items()}
    search = {
        uav: clock_search_window(lg, t, 1.0, 1.0 / fps, label=str(req.logs[uav]))
        for uav, lg in logs.items()
    }
    override = None if req.boundaries is None else read_boundaries(req.boundaries, n, fps)
    return Inputs(cams, rig, index, float(fps), logs, search, override)


def blink_search(on: NDArray[np.bool_], fps: float, configured: tuple[float, float] | None):
    """Offsets (s) searched in the blink sync: the configured ones, else +-0.45 of the blink
    period (the median spacing of the measurement camera's switch-on edges), else +-4 s."""
    if configured is not None:
        return configured
    rise = np.flatnonzero(on[1:] & ~on[:-1])
    if rise.size >= 2:
        half = 0.45 * float(np.median(np.diff(rise))) / fps
        return (-half, half)
    return MediaConfig().sync_search_s


def _shifted(x: F64, shift: int, n: int) -> F64:
    """x[i + shift] for i in 0..n-1, NaN outside x."""
    out = np.full(n, np.nan)
    j = np.arange(n) + shift
    ok = (j >= 0) & (j < x.size)
    out[ok] = x[j[ok]]
    return out


def _log_speed(lg: TelemetryLog, t_cam: F64, offset: float) -> F64:
    """The log's horizontal speed (m/s) at camera times (NaN where it has no samples)."""
    from ..frontend.telemetry import velocity_at

    v = velocity_at(lg, t_cam + offset)
    return np.where(v.valid, np.linalg.norm(np.nan_to_num(v.values[:, :2]), axis=1), np.nan)


def _clock_offset(lg: TelemetryLog, t: F64, image_motion: F64, search, fps: float) -> ClockOffset:
    from ..frontend.telemetry import estimate_clock_offset

    speed = np.linalg.norm(lg.velocity_ned[:, :2], axis=1)
    est = estimate_clock_offset(lg.position_t, speed, t, image_motion, search, step=1.0 / fps)
    return ClockOffset(float(est.offset), float(est.score), bool(est.ambiguous))


@dataclass(frozen=True)
class SurveySignals:
    """Steps 2-4 of the module doc: the pairing and every per-frame motion signal, on the
    survey's frames (the measurement camera's, frame i at i / fps)."""

    time: F64  # (F,) s
    sync: SyncResult
    offset_frames: int  # measurement frame i <-> registration frame i + this
    laser_on: NDArray[np.bool_]  # (F,) the measurement camera's laser states
    n_registration_frames: int
    image_motion: dict[str, F64]  # UAV -> (F,) its camera's image motion (DN)
    log_speed: dict[str, F64]  # UAV -> (F,) its log's horizontal speed (m/s), when logged
    clock_offsets: dict[str, ClockOffset]

    def for_segmentation(self, telemetry: bool) -> SegmentSignals:
        """The motion `segment` reads: each UAV's log speed when `telemetry` and logged,
        else its camera's image motion."""
        pick = {
            u: ("telemetry", self.log_speed[u])
            if telemetry and u in self.log_speed
            else ("image motion", self.image_motion[u])
            for u in CAMERAS
        }
        return SegmentSignals(
            self.time,
            pick["registration"][1],
            pick["measurement"][1],
            pick["registration"][0],
            pick["measurement"][0],
        )


def survey_signals(req: InitRequest, inp: Inputs, cfg: SurveyInitConfig) -> SurveySignals:
    """Read both cameras' frames once, sync and pair them by the blink, put the logs on the
    camera clock (steps 2-4 of the module doc).

    Raises:
        TunnelgraphError: a camera shows no blink, or the blinks do not match, or a log's
            clock cannot be aligned (each names the file).
    """
    from ..frontend.sync import edges, estimate_offset
    from .signals import blink_states, camera_signals

    fps = inp.fps
    sig: dict[str, CameraSignals] = {}
    for c in CAMERAS:
        cam = inp.cameras[c]
        log.info("%s camera: reading %d frames", c, inp.index[c].count)
        sig[c] = camera_signals(
            inp.index[c],
            (cam.height, cam.width),
            fps,
            cfg.laser_min_score_dn,
            cfg.motion_lag_s,
            cfg.thumbnail_px,
        )
    # blink sync and pairing
    on = {
        c: blink_states(sig[c].laser_px, fps, cfg.blink_window_s, cfg.laser_on_fraction)
        for c in CAMERAS
    }
    t = {c: np.arange(inp.index[c].count) / fps for c in CAMERAS}
    for c in CAMERAS:
        if edges(t[c], on[c]).t1.size == 0:
            raise TunnelgraphError(
                f"{req.media[c]}: no laser blink found in the {c} camera's frames (the laser "
                f"is on in {int(on[c].sum())} of {on[c].size} frames); both cameras must see "
                "the ring blink"
            )
    search = blink_search(on["measurement"], fps, cfg.sync_search_s)
    try:
        sync = estimate_offset(
            t["measurement"], on["measurement"], t["registration"], on["registration"], search
        )
    except TunnelgraphError as exc:
        raise TunnelgraphError(
            f"{req.media['registration']}: no laser blink matched the measurement camera's "
            f"within {search[0]:.2f}..{search[1]:.2f} s ({exc})"
        ) from None
    if sync.ambiguous:
        log.warning(
            "camera sync: the blink is periodic within the search; the offset "
            "%.3f s may be off by a period",
            sync.offset_s,
        )
    shift = int(np.round(sync.offset_s * fps))
    n = inp.index["measurement"].count
    time = t["measurement"]
    motion = {
        "measurement": sig["measurement"].motion,
        "registration": _shifted(sig["registration"].motion, shift, n),
    }
    # flight logs on the camera clock
    clocks = {
        uav: _clock_offset(lg, time, motion[uav], inp.clock_search[uav], fps)
        for uav, lg in inp.logs.items()
    }
    for uav, co in clocks.items():
        if not np.isfinite(co.offset_s):
            raise TunnelgraphError(
                f"{req.logs[uav]}: cannot align the log's clock with the {uav} camera's "
                "frames (no overlap of its speed with the image motion)"
            )
    speed = {uav: _log_speed(lg, time, clocks[uav].offset_s) for uav, lg in inp.logs.items()}
    return SurveySignals(
        time,
        sync,
        shift,
        on["measurement"],
        inp.index["registration"].count,
        motion,
        speed,
        clocks,
    )


def init_survey(
    req: InitRequest, cfg: SurveyInitConfig, inputs: Inputs | None = None
) -> InitResult:
    """Build the survey folder `req.out` (module doc); returns what was found.

    Raises:
        TunnelgraphError: a bad input (named), no blink found, no hand-off found.
    """
    from ..io.survey import load_survey

    inp = inputs if inputs is not None else check_inputs(req)
    sig = survey_signals(req, inp, cfg)
    # segmentation, or the boundaries file's cycles
    signals = sig.for_segmentation(cfg.telemetry_motion)
    sources = {
        "registration": signals.registration_source,
        "measurement": signals.measurement_source,
    }
    if inp.override is not None:
        seg = Segmentation(inp.override, (), float("nan"), float("nan"), str(req.boundaries))
    else:
        try:
            seg = segment(signals, cfg)
        except TunnelgraphError as exc:
            where = req.logs.get("registration", req.media["registration"])
            if signals.registration_source == "image motion":
                where = req.media["registration"]
            raise TunnelgraphError(f"{where}: {exc}; give --boundaries to set the cycles") from None
    result = InitResult(
        req.out,
        sig.time.size,
        sig.n_registration_frames,
        inp.fps,
        sig.sync,
        sig.offset_frames,
        float(sig.laser_on.mean()),
        sig.clock_offsets,
        seg,
        sources,
    )
    write_init_survey(req, inp, result, sig.laser_on, cfg)
    load_survey(req.out)
    return result


def _calibration_name(camera: str, src: Path) -> str:
    suffix = (
        src.suffix.lower() if src.suffix.lower() in (".yaml", ".yml", ".xml", ".json") else ".yaml"
    )
    return f"media/{camera}{'.yaml' if suffix == '.yml' else suffix}"


def _media_name(camera: str, src: Path) -> str:
    return f"media/{camera}{src.suffix.lower() if src.is_file() else ''}"


def record_dict(result: InitResult, req: InitRequest, cfg: SurveyInitConfig) -> dict[str, Any]:
    """survey_init.yaml: the inputs, what was found and the settings used."""
    seg = result.segmentation
    return {
        "inputs": {
            "media": {k: str(v) for k, v in req.media.items()},
            "calibration": {k: str(v) for k, v in req.calibration.items()},
            "rig": str(req.rig),
            "logs": {k: str(v) for k, v in req.logs.items()},
            "boundaries": None if req.boundaries is None else str(req.boundaries),
        },
        "fps": result.fps,
        "frames": {"measurement": result.n_frames, "registration": result.n_registration_frames},
        "sync": {
            "registration_offset_s": result.sync.offset_s,
            "std_error_s": result.sync.std_error_s,
            "interval_s": result.sync.interval_s,
            "edges_used": result.sync.edges_used,
            "ambiguous": result.sync.ambiguous,
            "offset_frames": result.offset_frames,
        },
        "telemetry_clock_offset_s": {
            k: {"offset_s": v.offset_s, "score": v.score, "ambiguous": v.ambiguous}
            for k, v in result.clock_offsets.items()
        },
        "motion_sources": dict(result.sources),
        "segmentation": {
            "source": seg.source,
            "registration_still": seg.registration_still,
            "registration_range": seg.registration_range,
            "moves": [
                {
                    "first_frame": m.first,
                    "last_frame": m.last,
                    "handoff": m.handoff,
                    "reason": m.reason,
                    "measurement_level": m.measurement_level,
                }
                for m in seg.moves
            ],
        },
        "settings": cfg.model_dump(mode="json"),
    }


def write_init_survey(
    req: InitRequest,
    inp: Inputs,
    result: InitResult,
    laser_on: NDArray[np.bool_],
    cfg: SurveyInitConfig,
) -> Path:
    """Write the survey folder atomically: manifest, frames.npz (labels, laser states, empty
    pixel lists), calibration files and logs copied, the frames linked (or copied)."""
    from ..io.survey import write_survey

    n = result.n_frames
    cycles = result.segmentation.cycles
    cycle, section, handoff = frame_labels(n, cycles)
    empty2 = np.zeros((0, 2), np.float32)
    frames = Frames(
        time=np.arange(n) / result.fps,
        cycle=cycle,
        section=section,
        handoff=handoff,
        laser_on=np.asarray(laser_on, bool),
        q_px=empty2,
        q_offsets=np.zeros(n + 1, np.int64),
        p_px=empty2.copy(),
        p_offsets=np.zeros(n + 1, np.int64),
        lm_frame=np.zeros(0, np.int32),
        lm_id=np.zeros(0, np.int32),
        lm_corners=np.zeros((0, 4, 2), np.float32),
    )
    calib = {c: _calibration_name(c, Path(req.calibration[c])) for c in CAMERAS}
    media = {c: _media_name(c, Path(req.media[c])) for c in CAMERAS}
    tele = {u: f"telemetry/{u}{Path(p).suffix.lower() or '.log'}" for u, p in req.logs.items()}
    out = Path(req.out)
    survey = Survey(
        root=out,
        name=inp.rig.name or out.name,
        fps=result.fps,
        measurement_camera=inp.cameras["measurement"],  # type: ignore[arg-type]
        registration_camera=inp.cameras["registration"],  # type: ignore[arg-type]
        laser=inp.rig.laser,
        bTp=inp.rig.bTp,
        bTq=inp.rig.bTq,
        landmark_dictionary=inp.rig.dictionary,
        landmark_size=inp.rig.marker_size,
        cycles=cycles,
        frames=frames,
        telemetry={u: Path(p) for u, p in tele.items()},
        telemetry_clock_offset_s={u: None for u in tele},
        media={c: Path(p) for c, p in media.items()},
        calibration_files={c: Path(p) for c, p in calib.items()},
    )
    extra = {calib[c]: Path(req.calibration[c]).read_bytes() for c in CAMERAS}
    extra |= {tele[u]: Path(req.logs[u]).read_bytes() for u in tele}
    extra["survey_init.yaml"] = yaml.safe_dump(
        record_dict(result, req, cfg), sort_keys=False, width=100
    ).encode()
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.media.", dir=out.parent))
    try:
        dirs = {}
        for c in CAMERAS:
            src, dst = Path(req.media[c]).resolve(), stage / c
            if req.link_media:
                os.symlink(src, dst, target_is_directory=src.is_dir())
            elif src.is_dir():
                shutil.copytree(src, dst)
            else:
                shutil.copy2(src, dst)
            dirs[media[c]] = dst
        write_survey(out, survey, None, extra_files=extra, force=req.force, extra_dirs=dirs)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return out


def summary_lines(result: InitResult) -> list[str]:
    """The printed summary: frames, fps, pairing, clock offsets, cycles with their sections and
    hand-offs (frames and times, s)."""
    fps = result.fps
    s = result.sync
    out = [
        f"survey {result.root}: {result.n_frames} frames at {fps:g} fps "
        f"({result.n_frames / fps:.1f} s); registration camera {result.n_registration_frames} "
        "frames",
        f"blink sync: registration clock = measurement clock + {s.offset_s:.3f} s "
        f"(+-{s.std_error_s:.3f} s, {s.edges_used} edges{', AMBIGUOUS' if s.ambiguous else ''})"
        f"; measurement frame i paired with registration frame i + {result.offset_frames}; "
        f"laser on in {100 * result.laser_on_fraction:.0f} % of frames",
    ]
    for uav, co in result.clock_offsets.items():
        out.append(
            f"{uav} log: boot clock = camera clock + {co.offset_s:.2f} s (correlation "
            f"{co.score:.2f}{', AMBIGUOUS' if co.ambiguous else ''})"
        )
    seg = result.segmentation
    out.append(
        f"segmentation ({seg.source}; registration motion from {result.sources['registration']}"
        f", measurement stillness from {result.sources['measurement']}): "
        f"{len(seg.cycles)} cycles, {sum(c.handoff_first >= 0 for c in seg.cycles)} hand-offs"
    )
    for c in seg.cycles:
        if c.handoff_first >= 0:
            out.append(
                f"  hand-off -> cycle {c.index}: frames {c.handoff_first}..{c.handoff_last} "
                f"({c.handoff_first / fps:.2f}..{c.handoff_last / fps:.2f} s)"
            )
        out.append(
            f"  cycle {c.index}: sections 1..{c.last_frame - c.first_frame + 1} = frames "
            f"{c.first_frame}..{c.last_frame} "
            f"({c.first_frame / fps:.2f}..{c.last_frame / fps:.2f} s)"
        )
    for m in seg.moves:
        if not m.handoff:
            out.append(
                f"  not a hand-off: registration UAV moving in frames {m.first}..{m.last} "
                f"({m.reason})"
            )
    return out
