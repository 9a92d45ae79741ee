"""Rendering a simulated survey's camera frames (`tunnelgraph simulate` with
`simulation.render.enabled`): both cameras' frames from the simulator's world (`render.py`),
written under SURVEY/media/ as Motion-JPEG / MPEG-4 chapters or JPEG images with an OpenCV
calibration file per camera (the *assumed* calibration, as a user has it), and the pixel-level
truth in SURVEY/ground_truth/pixels.npz (the laser's centre line per frame and camera, the
markers' corners). The registration camera may start recording later
(`registration_delay_s`): its frame k is taken at k / fps + delay on the measurement camera's
clock, so the two videos are offset as real recordings are.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from .. import geometry as geo
from ..cameras import FisheyeCamera, PinholeCamera
from ..config import RenderConfig, SimulationConfig
from ..frontend.distributed import ExecutorSettings, run_ordered
from ..io import media as mio
from ..records import LaserPlane, csr
from ..tunnel import Tunnel, line_of_sight_clear
from .render import LaserView, Look, Marker, Scene, arm_mask, aruco_sheet, make_scene, render_view
from .simulate import arm_sectors, frame_time_jitter

if TYPE_CHECKING:
    from .simulate import SimulatedSurvey

log = logging.getLogger(__name__)
Array = NDArray[np.float64]
CAMERAS = ("measurement", "registration")


def look_from_config(r: RenderConfig) -> Look:
    return Look(
        laser_peak_dn=r.laser_peak_dn,
        line_thickness_m=r.line_thickness_m,
        lining_albedo=r.lining_albedo,
        texture_contrast=r.texture_contrast,
        ambient_dn=r.ambient_dn,
        lamp_power=r.lamp_power,
        blur_px=r.blur_px,
        read_noise_dn=r.read_noise_dn,
        shot_gain=r.shot_gain,
        grid_px=r.grid_px,
    )


def build_scene(cfg: SimulationConfig, tunnel: Tunnel, ids: NDArray[np.int32], wTm: Array) -> Scene:
    """Lamps on alternate walls, exit signs, and the printed markers at their true poses."""
    r = cfg.render
    s0 = cfg.flight.start_chainage_m - 15.0
    s1 = cfg.flight.start_chainage_m + cfg.tunnel.length + 15.0

    def wall_points(spacing: float, angle_deg: float, inset: float, phase: float) -> Array:
        if spacing <= 0:
            return np.zeros((0, 3))
        s = np.arange(s0 + phase * spacing, s1, spacing)
        ang = np.deg2rad(np.where(np.arange(len(s)) % 2 == 0, angle_deg, 180.0 - angle_deg))
        on = tunnel.surface_point(s, ang)
        ctr = tunnel.alignment.section_to_world(s, tunnel.profile.center_u, tunnel.profile.center_v)
        d = ctr - on
        return on + inset * d / np.linalg.norm(d, axis=1, keepdims=True)

    lamps = wall_points(r.lamp_spacing_m, r.lamp_angle_deg, 0.15, 0.3)
    signs = wall_points(r.sign_spacing_m, -8.0, 0.02, 0.7)
    markers = []
    for mid, T in zip(ids, wTm, strict=True):
        albedo, ratio = aruco_sheet(cfg.landmarks.dictionary, int(mid))
        h = 0.5 * cfg.landmarks.size_m * ratio
        local = np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])
        # 2 mm off the lining so that the sheet is in front of its curved surface
        markers.append(Marker(geo.transform_points(T, local) + 0.002 * T[:3, 2], albedo))
    look = look_from_config(r)
    return make_scene(tunnel, lamps, signs, tuple(markers), look, np.random.default_rng(cfg.seed))


def exposure_on(cfg: SimulationConfig, t: Array) -> Array:
    """Fraction of each exposure [t, t + exposure_s] with the laser on (the blink)."""
    bl = cfg.laser.blink
    if bl.period_s <= 0 or bl.off_s <= 0:
        return np.ones(np.shape(t))
    sub = np.asarray(t, float)[:, None] + cfg.render.exposure_s * (np.arange(16) + 0.5) / 16
    return np.mean(np.mod(sub, bl.period_s) >= bl.off_s, axis=1)


@dataclass(frozen=True)
class RenderJob:
    """One chapter: frames start .. start + n - 1 of both cameras."""

    index: int
    start: int
    seed: int
    scene: Scene
    look: Look
    p_cam: FisheyeCamera
    q_cam: PinholeCamera
    laser: LaserPlane
    wTp: Array  # (n, 4, 4) measurement camera at its frame times
    wTq: Array  # (n, 4, 4) registration camera at its frame times
    wTp_at_q: Array  # (n, 4, 4) measurement camera (the laser) at the registration frame times
    on_p: Array
    on_q: Array
    ring_points: int
    arm_sectors: Array
    occlusion: tuple[float, float, float]  # arcs per frame, min, max (rad)
    marker_ids: NDArray[np.int32]
    marker_corners: Array  # (L, 4, 3) world
    min_side_px: float
    out: dict[str, Path]
    fmt: str
    codec: str
    fps: float
    jpeg_quality: int
    truth: Path  # the chapter's pixel-level truth, written last: the chapter is done


@dataclass(frozen=True)
class ChapterTruth:
    p_line: list[NDArray[np.float32]]
    q_line: list[NDArray[np.float32]]
    lm_frame: NDArray[np.int32]
    lm_id: NDArray[np.int32]
    lm_corners: NDArray[np.float32]

    def to_npz(self) -> bytes:
        from ..io.atomic import npz_bytes

        p, po = csr(self.p_line)
        q, qo = csr(self.q_line)
        return npz_bytes(
            {
                "p_line": p,
                "p_offsets": po,
                "q_line": q,
                "q_offsets": qo,
                "lm_frame": self.lm_frame,
                "lm_id": self.lm_id,
                "lm_corners": self.lm_corners,
            }
        )

    @classmethod
    def from_npz(cls, path: Path) -> ChapterTruth:
        with np.load(path) as z:
            a = {k: z[k] for k in z.files}

        def rows(x: np.ndarray, off: np.ndarray) -> list[NDArray[np.float32]]:
            return [x[off[i] : off[i + 1]] for i in range(len(off) - 1)]

        return cls(
            rows(a["p_line"], a["p_offsets"]),
            rows(a["q_line"], a["q_offsets"]),
            a["lm_frame"],
            a["lm_id"],
            a["lm_corners"],
        )


def chapter_files(job: RenderJob) -> list[Path]:
    """The media files of a chapter (for images, the last frame of each camera)."""
    if job.fmt == "video":
        ext = ".avi" if job.codec == "mjpg" else ".mp4"
        return [job.out[cam] / f"chapter_{job.index:04d}{ext}" for cam in CAMERAS]
    last = job.start + job.wTp.shape[0] - 1
    return [job.out[cam] / f"{last:06d}.jpg" for cam in CAMERAS]


def chapter_done(job: RenderJob) -> bool:
    """Whether an earlier run rendered this chapter: its truth file (written last) and its
    media files are there."""
    return job.truth.is_file() and all(f.is_file() for f in chapter_files(job))


def laser_view(
    tunnel: Tunnel, laser: LaserPlane, wTp: Array, points: int, on: float
) -> tuple[LaserView, Array]:
    """The laser ring of a measurement camera at wTp as the renderer draws it: `points` rays
    evenly around the ring cast to the lining (rays that miss it are not seen), the emitter
    on the camera axis at the plane's offset, the plane's world normal; and the ring angles."""
    from .simulate import ring_world

    phi = 2 * np.pi * np.arange(points) / points
    ring = ring_world(tunnel, wTp[None], laser, phi[None])[0]
    normal = np.asarray(laser.normal)
    origin = wTp[:3, :3] @ (normal * laser.offset) + wTp[:3, 3]
    seen = np.isfinite(ring).all(axis=1)
    return LaserView(np.nan_to_num(ring), seen, origin, wTp[:3, :3] @ normal, on), phi


def render_chapter(job: RenderJob) -> ChapterTruth:
    """Render and write one chapter of both cameras; return its pixel-level truth."""
    rng = np.random.default_rng([job.seed, 5000 + job.index])
    arms = arm_mask(job.p_cam, job.arm_sectors)
    frames: dict[str, list[NDArray[np.uint8]]] = {c: [] for c in CAMERAS}
    p_line, q_line = [], []
    lm_f, lm_i, lm_c = [], [], []
    n = job.wTp.shape[0]
    rate, lo, hi = job.occlusion
    for k in range(n):
        f = job.start + k
        view, _ = laser_view(
            job.scene.tunnel, job.laser, job.wTp[k], job.ring_points, float(job.on_p[k])
        )
        img, line = render_view(job.p_cam, job.wTp[k], job.scene, job.look, view, 2 * f, arms)
        frames["measurement"].append(img)
        # the measurement camera's truth leaves out the arms' sectors
        keep = ~arms[
            np.clip(np.round(line[:, 1]).astype(int), 0, arms.shape[0] - 1),
            np.clip(np.round(line[:, 0]).astype(int), 0, arms.shape[1] - 1),
        ]
        p_line.append(line[keep].astype(np.float32))
        # registration camera: occluded arcs (as the pixel-list model) and line of sight
        view, phi = laser_view(
            job.scene.tunnel, job.laser, job.wTp_at_q[k], job.ring_points, float(job.on_q[k])
        )
        seen = view.seen.copy()
        for _ in range(rng.poisson(rate)):
            c, half = rng.uniform(0, 2 * np.pi), 0.5 * rng.uniform(lo, hi)
            seen &= np.abs(np.angle(np.exp(1j * (phi - c)))) > half
        eye = job.wTq[k, :3, 3]
        if seen.any():
            vis = line_of_sight_clear(job.scene.tunnel, eye, view.ring_w[seen])
            seen[np.flatnonzero(seen)[~vis]] = False
        view = replace(view, seen=seen)
        img, line = render_view(job.q_cam, job.wTq[k], job.scene, job.look, view, 2 * f + 1)
        frames["registration"].append(img)
        q_line.append(line.astype(np.float32))
        # marker corners in the registration camera (the same visibility as the pixel model)
        qTw = geo.invert_pose(job.wTq[k])
        for mid, cw in zip(job.marker_ids, job.marker_corners, strict=True):
            normal = np.cross(cw[3] - cw[0], cw[1] - cw[0])
            if np.dot(eye - cw.mean(axis=0), normal) <= 0:
                continue
            uv, ok = job.q_cam.project(geo.transform_points(qTw, cw))
            side = np.linalg.norm(uv - np.roll(uv, -1, axis=0), axis=1).min()
            if ok.all() and side >= job.min_side_px:
                if line_of_sight_clear(job.scene.tunnel, eye, cw).all():
                    lm_f.append(f)
                    lm_i.append(int(mid))
                    lm_c.append(uv)
        if job.fmt == "images":
            for cam in CAMERAS:
                mio.write_image(job.out[cam] / f"{f:06d}.jpg", frames[cam][-1], job.jpeg_quality)
                frames[cam].clear()
    if job.fmt == "video":
        for cam, path in zip(CAMERAS, chapter_files(job), strict=True):
            mio.write_chapter(
                path,
                frames[cam],
                job.fps,
                job.codec,
                job.jpeg_quality,
            )
    res = ChapterTruth(
        p_line,
        q_line,
        np.array(lm_f, np.int32),
        np.array(lm_i, np.int32),
        np.array(lm_c, np.float32).reshape(-1, 4, 2),
    )
    from ..io.atomic import write_bytes_atomic

    write_bytes_atomic(job.truth, res.to_npz())
    return res


def render_media(
    cfg: SimulationConfig,
    sim: SimulatedSurvey,
    root: Path,
    progress: Callable[[int], None] | None = None,
) -> dict[str, bytes]:
    """Render both cameras of the simulated survey `sim` (its world: tunnel, true sensors,
    motion) into root/media/ (which must exist) and return the files to add to the survey:
    calibration files are written here too; the returned mapping holds the pixel-level truth
    (ground_truth/pixels.npz). Each chapter's truth is kept in root/chapters/ once its frames
    are written; chapters found there (an interrupted render of the same survey into the same
    root) are not rendered again. Every frame's noise is seeded by the survey seed and the
    frame's index, so a resumed render is the uninterrupted one, byte for byte."""
    from ..io.atomic import npz_bytes

    r = cfg.render
    w, survey, t = sim.world, sim.survey, sim.truth
    tunnel, p_true, q_true, laser_true = (
        w.tunnel,
        w.measurement_camera,
        w.registration_camera,
        w.laser,
    )
    wTp = t.wTp
    marker_ids, marker_wTm, marker_corners = t.landmark_ids, t.landmark_wTm, t.landmark_corners
    times = survey.frames.time
    # true exposure times: stamps plus each camera's residual jitter (the measurement camera's
    # is the one its pixel lists and truth were simulated at)
    t_p = times + frame_time_jitter(cfg, len(times), 0)
    t_q = times + r.registration_delay_s + frame_time_jitter(cfg, len(times), 1)
    wTq = w.motion.registration(t_q) @ w.bTq
    wTp_q = w.motion.measurement(t_q) @ w.bTp
    scene = build_scene(cfg, tunnel, marker_ids, marker_wTm)
    look = look_from_config(r)
    out = {c: root / "media" / c for c in CAMERAS}
    for c in CAMERAS:
        out[c].mkdir(parents=True, exist_ok=True)
    mio.write_calibration(root / "media" / "measurement.yaml", survey.measurement_camera)
    mio.write_calibration(root / "media" / "registration.yaml", survey.registration_camera)
    mc, rc = cfg.measurement_camera, cfg.registration_camera
    sectors = arm_sectors(cfg)
    on_p, on_q = exposure_on(cfg, t_p), exposure_on(cfg, t_q)
    step = r.chapter_frames
    jobs = [
        RenderJob(
            k,
            a,
            cfg.seed,
            scene,
            look,
            p_true,
            q_true,
            laser_true,
            wTp[a : a + step],
            wTq[a : a + step],
            wTp_q[a : a + step],
            on_p[a : a + step],
            on_q[a : a + step],
            r.ring_points,
            sectors,
            (
                rc.occlusion.arcs_per_frame,
                np.deg2rad(rc.occlusion.min_deg),
                np.deg2rad(rc.occlusion.max_deg),
            ),
            np.asarray(marker_ids, np.int32),
            np.asarray(marker_corners, float),
            cfg.landmarks.min_side_px,
            out,
            r.format,
            r.codec,
            float(mc.fps),
            r.jpeg_quality,
            root / "chapters" / f"chapter_{k:04d}.npz",
        )
        for k, a in enumerate(range(0, len(times), step))
    ]
    done = {job.index: ChapterTruth.from_npz(job.truth) for job in jobs if chapter_done(job)}
    if done:
        log.info("render: resuming, %d of %d chapters already rendered", len(done), len(jobs))
        if progress:
            progress(sum(jobs[k].wTp.shape[0] for k in done))
    todo = [job for job in jobs if job.index not in done]
    tick = (lambda job: progress(job.wTp.shape[0])) if progress else None
    pool = ExecutorSettings("processes", cfg.workers)  # serial for one worker or one chapter
    for job, res in zip(todo, run_ordered(pool, render_chapter, todo, tick), strict=True):
        done[job.index] = res
    results = [done[job.index] for job in jobs]

    p_px, p_off = csr([x for res in results for x in res.p_line])
    q_px, q_off = csr([x for res in results for x in res.q_line])
    truth: dict[str, np.ndarray] = {
        "p_line": p_px,
        "p_offsets": p_off,
        "q_line": q_px,
        "q_offsets": q_off,
        "q_time": t_q,
        "lm_frame": np.concatenate([res.lm_frame for res in results]),
        "lm_id": np.concatenate([res.lm_id for res in results]),
        "lm_corners": np.concatenate([res.lm_corners for res in results]),
        "registration_delay_s": np.array(r.registration_delay_s),
    }
    return {"ground_truth/pixels.npz": npz_bytes(truth)}
