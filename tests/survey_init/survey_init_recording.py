"""Small synthetic recordings for `survey init` tests: two image folders whose textures slide
(the image motion of a flying camera), a green ring that blinks in both, calibration files
and a rig file. Known truth: the hand-off frames, the registration camera's late start."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

from tunnelgraph.cameras import FisheyeCamera, PinholeCamera
from tunnelgraph.io.media import write_calibration

FPS = 10.0
N = 200
HANDOFF = (70, 99)  # frames of the one hand-off (measurement clock)
Q_LATE = 3  # the registration camera starts 3 frames late: its frame j = survey frame j + 3
BLINK_OFF = (0, 1)  # laser off in frames k with k % 40 in these (measurement clock)
P_SIZE = (96, 96)  # (width, height)
Q_SIZE = (96, 64)


@dataclass(frozen=True)
class Recording:
    measurement: Path
    registration: Path
    measurement_calibration: Path
    registration_calibration: Path
    rig: Path

    def args(self, out: Path) -> list[str]:
        """`survey init` arguments for this recording."""
        return [
            "survey",
            "init",
            "--measurement",
            str(self.measurement),
            "--registration",
            str(self.registration),
            "--measurement-calibration",
            str(self.measurement_calibration),
            "--registration-calibration",
            str(self.registration_calibration),
            "--rig",
            str(self.rig),
            "--fps",
            str(FPS),
            "--out",
            str(out),
        ]


def _ramp(k: np.ndarray, a: int, b: int, length: float) -> np.ndarray:
    """Smoothstep displacement (px) from 0 at frame a to `length` at frame b + 1."""
    x = np.clip((k - a) / (b + 1 - a), 0.0, 1.0)
    return length * (x - np.sin(2 * np.pi * x) / (2 * np.pi))


def laser_on(k: np.ndarray) -> np.ndarray:
    """The blink on the survey clock (frame k)."""
    return ~np.isin(np.asarray(k) % 40, BLINK_OFF)


def _texture(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    t = cv2.GaussianBlur(rng.uniform(40, 200, (h, w)).astype(np.float32), (0, 0), 2.0)
    return cv2.normalize(t, None, 40, 200, cv2.NORM_MINMAX)


def _frame(tex: np.ndarray, dx: float, size: tuple[int, int], ring: bool) -> np.ndarray:
    w, h = size
    m = np.float32([[1, 0, -dx], [0, 1, 0]])
    g = cv2.warpAffine(tex, m, (tex.shape[1], tex.shape[0]), flags=cv2.INTER_LINEAR)[:h, :w]
    img = np.repeat(g[:, :, None], 3, axis=2)
    if ring:  # the green laser adds to G only
        mask = np.zeros((h, w), np.uint8)
        cv2.circle(mask, (w // 2, h // 2), min(w, h) // 3, 255, 2)
        img[:, :, 1] = np.where(mask > 0, np.minimum(255, img[:, :, 1] + 150), img[:, :, 1])
    return np.clip(img, 0, 255).astype(np.uint8)


def make_recording(
    root: Path, *, blink: bool = True, handoff: bool = True, seed: int = 0
) -> Recording:
    """Write the two image folders, calibrations and rig file under `root` (module doc)."""
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    k = np.arange(N)
    # the measurement UAV flies in the middle of each cycle, the registration UAV in the hand-off
    p_dx = _ramp(k, 15, 55, 30.0) + _ramp(k, 115, 185, 30.0)
    q_dx = _ramp(k, *HANDOFF, 40.0) if handoff else np.zeros(N)
    on = laser_on(k) if blink else np.ones(N, bool)
    tex_p = _texture(rng, 200, 200)
    tex_q = _texture(rng, 200, 200)
    dirs = {}
    for cam, dx, size, frames in (
        ("measurement", p_dx, P_SIZE, k),
        ("registration", q_dx, Q_SIZE, k[Q_LATE:]),  # it starts late
    ):
        d = root / cam
        d.mkdir(exist_ok=True)
        tex = tex_p if cam == "measurement" else tex_q
        for j, kk in enumerate(frames):
            img = _frame(tex, float(dx[kk]), size, bool(on[kk]))
            cv2.imwrite(str(d / f"frame_{j:05d}.png"), img)
        dirs[cam] = d
    pw, ph = P_SIZE
    qw, qh = Q_SIZE
    p_cal, q_cal = root / "measurement.yaml", root / "registration.yaml"
    write_calibration(
        p_cal, FisheyeCamera(pw, ph, 25.0, 25.0, pw / 2 - 0.5, ph / 2 - 0.5, (0, 0, 0, 0), 235.0)
    )
    write_calibration(
        q_cal, PinholeCamera(qw, qh, 80.0, 80.0, qw / 2 - 0.5, qh / 2 - 0.5, (0,) * 5)
    )
    rig = root / "rig.yaml"
    rig.write_text(yaml.safe_dump(rig_dict()))
    return Recording(dirs["measurement"], dirs["registration"], p_cal, q_cal, rig)


def rig_dict() -> dict:
    """A valid rig file's content."""
    return {
        "laser_plane": {"normal": [0.0, 0.0, 1.0], "offset": 0.45},
        "extrinsics": {
            "bTp": {"translation_m": [0.25, 0.0, 0.15], "rpy_deg": [90.0, 0.0, 90.0]},
            "bTq": {"translation_m": [0.1, 0.0, 0.05], "rpy_deg": [93.0, 0.0, 90.0]},
        },
        "landmarks": {"dictionary": "DICT_4X4_50", "marker_size": 0.4},
    }
