"""Per-frame signals of one camera's recording, read in one pass over its frames.

For every frame k of a camera (its own numbering):
- `laser_px`: pixels whose laser colour score G - max(R, B) (`laserline.laser_score`) reaches
  `laser_min_score_dn`: high while the laser is lit, low in the blink's off frames;
- `motion`: the image motion, the mean absolute difference (DN) of the frames k - h and k + h
  (h = round(lag x fps / 2), at least 1), each averaged over blocks of `thumbnail_px` pixels,
  on the mean of the red and blue channels (the green laser ring moves with the measurement UAV,
  not with the camera): near the noise level while the camera hovers, large while it flies past
  the textured lining, lamps and markers. NaN within h of either end.
Frames are read through `io.media.read_frames`; this module and `video_fps` (the frame rate a
video container states) are the IO edge of `survey init`; only arrays come out.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..errors import TunnelgraphError
from ..io import media as mio

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class CameraSignals:
    """One camera's per-frame signals (its own frame numbering, see module doc)."""

    laser_px: NDArray[np.int64]  # (N,) laser-coloured pixels per frame
    motion: F64  # (N,) image motion (DN), NaN near the ends
    width: int  # frame size read (px), before any crop
    height: int


def video_fps(index: mio.MediaIndex) -> float | None:
    """The frame rate a video container states (Hz), None for images."""
    import cv2

    part = index.parts[0]
    if not part.video:
        return None
    cap = cv2.VideoCapture(str(part.path))
    try:
        fps = float(cap.get(cv2.CAP_PROP_FPS))
    finally:
        cap.release()
    return fps if fps > 0 else None


def blink_states(counts: NDArray[np.int64], fps: float, window_s: float, fraction: float):
    """Laser on/off per frame from its laser pixel counts (pure): off where a frame's count is
    below `fraction` of the running median over `window_s` seconds around it. The blink's off
    frames are few and short, so the running median is the lit level, which changes as the
    ring's distance does; green-tinted background pixels keep an off frame's count well above
    zero (a third of the lit count in the registration camera), which a fraction of the
    survey-wide median misses."""
    from scipy.ndimage import median_filter

    k = max(3, int(round(window_s * fps)) | 1)
    level = median_filter(np.asarray(counts, float), size=k, mode="reflect")
    return np.asarray(counts, float) >= fraction * level


def half_lag(lag_s: float, fps: float) -> int:
    """Frames h on each side of the image-motion difference (>= 1)."""
    return max(1, int(round(0.5 * lag_s * fps)))


def _thumbnail(img: NDArray[np.uint8], block: int) -> NDArray[np.float32]:
    import cv2

    rb = 0.5 * (img[:, :, 0].astype(np.float32) + img[:, :, 2].astype(np.float32))
    h, w = rb.shape
    if block <= 1:
        return rb
    size = (max(1, w // block), max(1, h // block))
    return np.asarray(cv2.resize(rb, size, interpolation=cv2.INTER_AREA), np.float32)


def camera_signals(
    index: mio.MediaIndex,
    size: tuple[int, int],
    fps: float,
    min_score_dn: float,
    lag_s: float,
    block: int,
) -> CameraSignals:
    """Laser pixel counts and image motion of every frame of one camera (module doc).

    Args:
        index: the camera's frames (`io.media.index_media`).
        size: (height, width) of the calibration; a frame one row or column larger (padded
            odd-sized video) is cropped to it.
        fps: frame rate (Hz).
        min_score_dn: laser colour-score threshold (DN).
        lag_s: image-motion lag (s), `SurveyInitConfig.motion_lag_s`.
        block: thumbnail block size (px).
    """
    from ..frontend.laserline import laser_score

    h_cal, w_cal = size
    h = half_lag(lag_s, fps)
    n = index.count
    counts = np.zeros(n, np.int64)
    motion = np.full(n, np.nan)
    buf: deque[NDArray[np.float32]] = deque(maxlen=2 * h + 1)
    shape = (0, 0)
    k = -1
    for k, img in enumerate(mio.read_frames(index, 0, n)):
        shape = img.shape[:2]
        img = img[:h_cal, :w_cal]
        counts[k] = int(np.count_nonzero(laser_score(img) >= min_score_dn))
        buf.append(_thumbnail(img, block))
        if len(buf) == buf.maxlen:
            motion[k - h] = float(np.mean(np.abs(buf[-1] - buf[0])))
    if k + 1 != n:
        raise TunnelgraphError(f"{index.root}: expected {n} frames, read {k + 1}")
    return CameraSignals(counts, motion, int(shape[1]), int(shape[0]))
