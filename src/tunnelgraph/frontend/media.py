"""Extracting the front-end's pixel lists from camera frames (the front-end on a survey with
`files.media`): per frame, the laser centres (`laserline.laser_centres`) and, in the
registration camera, the ArUco corners; the laser's blink seen by both cameras gives their time
offset (`sync.estimate_offset`), and each measurement frame is paired with the registration
frame nearest in time. The result is the survey's `Frames` with pixel lists, so every later
stage runs unchanged.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import cast

import numpy as np
from numpy.typing import NDArray

from ..config import MediaConfig
from ..errors import TunnelgraphError
from ..io import media as mio
from ..records import Frames, Survey, csr
from .distributed import ExecutorSettings, run_ordered
from .laserline import LineSettings, centres_from_score, laser_score
from .sync import SyncResult, estimate_offset

log = logging.getLogger(__name__)
Array = NDArray[np.float64]
CAMERAS = ("measurement", "registration")


def _background_frames(m: MediaConfig, fps: float) -> int:
    return int(np.floor(m.blink_background_s * fps))


def line_settings(m: MediaConfig) -> LineSettings:
    return LineSettings(m.method, m.rays, m.min_score_dn, m.min_area_px, m.max_width_px)


@dataclass(frozen=True)
class ExtractJob:
    """Frames start .. stop - 1 of one camera."""

    camera: str
    index: mio.MediaIndex
    start: int
    stop: int
    line: LineSettings
    centre: tuple[float, float] | None  # ray origin (fisheye: principal point)
    r_range: tuple[float, float] | None
    dictionary: str | None  # ArUco dictionary (registration camera) or None
    size: tuple[int, int]  # (height, width) of the camera; video may pad an odd size by one
    background_frames: int = 0  # blink background: laser-off frames at most this old
    marker_refine: str = "edges"
    marker_search: str = "frame"  # or "track": landmarks.MarkerTracker along the part


@dataclass(frozen=True)
class ExtractResult:
    camera: str
    start: int
    centres: list[NDArray[np.float32]]
    lm_frame: NDArray[np.int32]
    lm_id: NDArray[np.int32]
    lm_corners: NDArray[np.float32]


def extract_part(job: ExtractJob) -> ExtractResult:
    """Laser centres (and marker corners) of every frame of a work unit."""
    import cv2

    from .landmarks import MarkerTracker, detect_markers

    centres, lf, li, lc = [], [], [], []
    tracker = (
        MarkerTracker(job.dictionary, refine=job.marker_refine)  # type: ignore[arg-type]
        if job.dictionary is not None and job.marker_search == "track"
        else None
    )
    h, w = job.size
    bg: NDArray[np.uint8] | None = None  # the last laser-off frame's score (blink background)
    bg_at = -(10**9)
    for k, img in enumerate(mio.read_frames(job.index, job.start, job.stop)):
        img = img[:h, :w]
        score = laser_score(img)
        use = bg if k - bg_at <= job.background_frames else None
        res = centres_from_score(
            score if use is None else cast(NDArray[np.uint8], cv2.subtract(score, use)),
            job.line,
            job.centre,
            job.r_range,
        )
        if job.background_frames > 0 and len(res.uv) < 0.05 * job.line.rays:
            bg, bg_at = score, k  # the laser is off: this is the background
        centres.append(res.uv.astype(np.float32))
        if job.dictionary is not None:
            det = (
                tracker.detect(img)
                if tracker is not None
                else detect_markers(img, job.dictionary, refine=job.marker_refine)  # type: ignore[arg-type]
            )
            lf += [job.start + k] * len(det)
            li += list(det.ids)
            lc += list(det.corners)
    if len(centres) != job.stop - job.start:
        raise TunnelgraphError(
            f"{job.index.root}: expected frames {job.start}..{job.stop - 1}, read {len(centres)}"
        )
    return ExtractResult(
        job.camera,
        job.start,
        centres,
        np.array(lf, np.int32),
        np.array(li, np.int32),
        np.array(lc, np.float32).reshape(-1, 4, 2),
    )


def _units(index: mio.MediaIndex, chunk: int) -> list[tuple[int, int]]:
    """Work units: one per video file (decoding is sequential), chunks of images."""
    out = []
    for part in index.parts:
        if part.video:
            out.append((part.first, part.first + part.count))
    if not out:
        out = [(a, min(a + chunk, index.count)) for a in range(0, index.count, chunk)]
    return out


@dataclass(frozen=True)
class MediaExtraction:
    """The extracted survey frames, the cameras' offset and what was counted on the way."""

    frames: Frames
    sync: SyncResult | None
    offset_s: float  # registration camera clock minus measurement camera clock, used
    offset_frames: int  # measurement frame i is paired with registration frame i + this
    laser_on_registration: NDArray[np.bool_]
    counts: dict[str, NDArray[np.int64]]


def laser_states(counts: NDArray[np.int64], fraction: float) -> NDArray[np.bool_]:
    """Laser on where a frame has at least `fraction` of the median count of the frames with
    any centre (the blink's off frames have none or a few)."""
    pos = counts[counts > 0]
    if pos.size == 0:
        return np.zeros(counts.shape, bool)
    return counts >= fraction * float(np.median(pos))


def extract_media(
    survey: Survey,
    m: MediaConfig,
    workers: int,
    progress: Callable[[int], None] | None = None,
    parallel: ExecutorSettings | None = None,
) -> MediaExtraction:
    """Pixel lists of both cameras from the survey's media, paired in time (see module doc).

    The per-part extraction runs on the executor `parallel` (serial, processes or Dask; see
    `distributed.py`), by default a process pool of `workers`; the same bytes on every one."""
    if not survey.media:
        raise TunnelgraphError(f"{survey.root}: the survey has no media (files.media)")
    index = {c: mio.index_media(survey.media[c]) for c in CAMERAS}
    n = survey.frames.n
    if index["measurement"].count != n:
        raise TunnelgraphError(
            f"{survey.media['measurement']}: {index['measurement'].count} frames, but the "
            f"survey has {n} (frames.npz: time)"
        )
    p, q = survey.measurement_camera, survey.registration_camera
    for c, cam in (("measurement", p), ("registration", q)):
        first = next(mio.read_frames(index[c], 0, 1))
        extra = (first.shape[0] - cam.height, first.shape[1] - cam.width)
        if extra not in ((0, 0), (cam.height % 2, cam.width % 2)):
            raise TunnelgraphError(
                f"{survey.media[c]}: frames are {first.shape[1]}x{first.shape[0]} px, the "
                f"calibration says {cam.width}x{cam.height} (cameras.{c}; an odd size may "
                "be padded by one row or column for video)"
            )
    s = line_settings(m)
    r_img = 0.5 * min(p.width, p.height)
    jobs = [
        ExtractJob(
            "measurement",
            index["measurement"],
            a,
            b,
            s,
            (p.cx, p.cy),
            (0.05 * r_img, r_img),
            None,
            (p.height, p.width),
            _background_frames(m, survey.fps),
        )
        for a, b in _units(index["measurement"], 128)
    ] + [
        ExtractJob(
            "registration",
            index["registration"],
            a,
            b,
            s,
            None,
            None,
            survey.landmark_dictionary,
            (q.height, q.width),
            _background_frames(m, survey.fps),
            m.marker_refine,
            m.marker_search,
        )
        for a, b in _units(index["registration"], 128)
    ]

    def tick(job: ExtractJob) -> None:
        if progress:
            progress(job.stop - job.start)

    results = run_ordered(
        parallel or ExecutorSettings("processes", workers), extract_part, jobs, tick
    )
    cent = {c: [x for r in results if r.camera == c for x in r.centres] for c in CAMERAS}
    counts = {c: np.array([len(x) for x in cent[c]], np.int64) for c in CAMERAS}
    on = {c: laser_states(counts[c], m.laser_on_fraction) for c in CAMERAS}
    fps = survey.fps
    t_p = np.arange(len(cent["measurement"])) / fps
    t_q = np.arange(len(cent["registration"])) / fps
    sync = None
    if m.registration_offset_s is not None:
        offset = float(m.registration_offset_s)
    else:
        try:
            sync = estimate_offset(t_p, on["measurement"], t_q, on["registration"], m.sync_search_s)
        except TunnelgraphError as exc:
            raise TunnelgraphError(
                f"{survey.root}: cannot synchronise the cameras from the laser blink ({exc}); "
                "set frontend.media.registration_offset_s"
            ) from None
        offset = sync.offset_s
        if sync.ambiguous:
            log.warning(
                "camera sync: the blink is periodic within frontend.media.sync_search_s %s; "
                "the offset %.3f s may be off by a period",
                m.sync_search_s,
                offset,
            )
    shift = int(np.round(offset * fps))
    # registration frame paired with measurement frame i: same instant, t_q = t_p + offset
    j = np.arange(n) + shift
    valid = (j >= 0) & (j < len(cent["registration"]))
    empty = np.zeros((0, 2), np.float32)
    q_list = [cent["registration"][jj] if ok else empty for jj, ok in zip(j, valid, strict=True)]
    reg = [r for r in results if r.camera == "registration"]
    lf = np.concatenate([r.lm_frame for r in reg]) - shift
    li = np.concatenate([r.lm_id for r in reg])
    lc = np.concatenate([r.lm_corners for r in reg])
    keep = (lf >= 0) & (lf < n)
    lf, li, lc = lf[keep], li[keep], lc[keep]
    order = np.lexsort((li, lf))

    p_px, p_off = csr(cent["measurement"])
    q_px, q_off = csr(q_list)
    frames = replace(
        survey.frames,
        laser_on=on["measurement"],
        p_px=p_px,
        p_offsets=p_off,
        q_px=q_px,
        q_offsets=q_off,
        lm_frame=lf[order].astype(np.int32),
        lm_id=li[order].astype(np.int32),
        lm_corners=lc[order].astype(np.float32),
        p_points=None,
    )
    return MediaExtraction(frames, sync, offset, shift, on["registration"], counts)
