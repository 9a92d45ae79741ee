"""Camera frames on disk: video files, video chapters, image folders; calibration files.

A camera's frames are one of
- a video file (anything OpenCV's FFmpeg backend reads: .mp4, .avi, .mkv, .mov);
- a folder of video chapters (`*.mp4` ... in name order, as action cameras split recordings);
- a folder of images (`*.jpg`, `*.jpeg`, `*.png`, `*.tif`, `*.tiff`, in name order).
Frame k of the camera is the k-th frame across the whole sequence.

Calibration files are OpenCV FileStorage YAML as `cv2.FileStorage` writes them: `model`
(`opencv_fisheye` or `opencv_pinhole`), `image_width`, `image_height`, `camera_matrix` (3x3),
`distortion_coefficients` (fisheye: k1..k4; pinhole: k1, k2, p1, p2, k3), and for the fisheye
`fov_deg`.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import cast

import numpy as np
from numpy.typing import NDArray

from ..cameras import FisheyeCamera, PinholeCamera
from ..errors import SurveyFormatError, TunnelgraphError
from .atomic import atomic_file, write_bytes_atomic

VIDEO_EXT = (".mp4", ".avi", ".mkv", ".mov", ".m4v")
IMAGE_EXT = (".jpg", ".jpeg", ".png", ".tif", ".tiff")


@dataclass(frozen=True)
class MediaPart:
    """One file of a camera's frames: frames first .. first + count - 1."""

    path: Path
    first: int
    count: int
    video: bool


@dataclass(frozen=True)
class MediaIndex:
    """Where every frame of one camera is."""

    root: Path
    parts: tuple[MediaPart, ...]

    @property
    def count(self) -> int:
        return self.parts[-1].first + self.parts[-1].count if self.parts else 0


def _video_count(path: Path) -> int:
    import cv2

    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise SurveyFormatError(f"{path}: cannot open the video")
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    if n <= 0:
        cap.release()
        raise SurveyFormatError(f"{path}: the video has no frames")
    # The container's count comes from its header: decode the last frame too, so that a
    # truncated or damaged file fails here, before any extraction work, not halfway through.
    cap.set(cv2.CAP_PROP_POS_FRAMES, n - 1)
    ok, _ = cap.read()
    cap.release()
    if not ok:
        raise SurveyFormatError(
            f"{path}: cannot decode frame {n - 1}, the last of the {n} its header announces "
            "(truncated or damaged video?)"
        )
    return n


def index_media(path: str | Path) -> MediaIndex:
    """Index a camera's frames (video file, chapter folder or image folder)."""
    p = Path(path)
    if p.is_file():
        if p.suffix.lower() not in VIDEO_EXT:
            raise SurveyFormatError(f"{p}: not a video file ({', '.join(VIDEO_EXT)})")
        return MediaIndex(p, (MediaPart(p, 0, _video_count(p), True),))
    if not p.is_dir():
        raise SurveyFormatError(f"{p}: media not found")
    files = sorted(f for f in p.iterdir() if f.is_file() and not f.name.startswith("."))
    videos = [f for f in files if f.suffix.lower() in VIDEO_EXT]
    images = [f for f in files if f.suffix.lower() in IMAGE_EXT]
    if videos and images:
        raise SurveyFormatError(f"{p}: holds both videos and images; use one kind per camera")
    parts: list[MediaPart] = []
    first = 0
    if videos:
        for f in videos:
            n = _video_count(f)
            parts.append(MediaPart(f, first, n, True))
            first += n
    else:
        parts = [MediaPart(f, k, 1, False) for k, f in enumerate(images)]
    if not parts:
        raise SurveyFormatError(f"{p}: no video or image files")
    return MediaIndex(p, tuple(parts))


def read_frames(index: MediaIndex, start: int, stop: int) -> Iterator[NDArray[np.uint8]]:
    """Frames start .. stop - 1 (BGR uint8); a frame that cannot be decoded raises an error
    naming the file and the frame."""
    import cv2

    for part in index.parts:
        a, b = max(start, part.first), min(stop, part.first + part.count)
        if a >= b:
            continue
        if not part.video:
            img = cv2.imread(str(part.path), cv2.IMREAD_COLOR)
            if img is None:
                raise SurveyFormatError(f"{part.path}: cannot decode the image (frame {a})")
            yield cast(NDArray[np.uint8], img)
            continue
        cap = cv2.VideoCapture(str(part.path))
        try:
            k = part.first
            while k < b:
                # grab() reads a frame, retrieve() decodes it: frames before `a` only the first
                ok = cap.grab()
                img = cap.retrieve()[1] if ok and k >= a else None
                if not ok or (k >= a and img is None):
                    raise SurveyFormatError(
                        f"{part.path}: cannot decode frame {k - part.first} (camera frame {k})"
                    )
                if img is not None:
                    yield cast(NDArray[np.uint8], img)
                k += 1
        finally:
            cap.release()


def write_chapter(
    path: Path, frames: list[NDArray[np.uint8]], fps: float, codec: str = "mjpg", quality: int = 92
) -> None:
    """One video file of BGR frames (`codec` mjpg: Motion-JPEG .avi at JPEG `quality`; mp4v:
    MPEG-4 part 2), written to a temporary name then renamed."""
    import cv2

    h, w = frames[0].shape[:2]
    # 4:2:0 video needs even sizes: one replicated row / column, cropped by the reader
    pad = ((0, h % 2), (0, w % 2), (0, 0))
    h, w = h + h % 2, w + w % 2
    with atomic_file(path) as tmp:
        if codec == "mjpg":  # OpenCV's own AVI writer, which honours the quality
            vw = cv2.VideoWriter(
                str(tmp),
                cv2.CAP_OPENCV_MJPEG,
                cv2.VideoWriter_fourcc(*"MJPG"),  # type: ignore[attr-defined]
                fps,
                (w, h),
                [cv2.VIDEOWRITER_PROP_QUALITY, int(quality)],
            )
        else:
            vw = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))  # type: ignore[attr-defined]
        if not vw.isOpened():
            raise TunnelgraphError(f"{path}: OpenCV cannot write {codec} video here")
        for f in frames:
            vw.write(np.pad(f, pad, mode="edge") if any(pad[0] + pad[1]) else f)
        vw.release()


def write_image(path: Path, frame: NDArray[np.uint8], jpeg_quality: int = 92) -> None:
    """One image file (format from the suffix), written to a temporary name then renamed."""
    import cv2

    ok, buf = cv2.imencode(path.suffix, frame, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    if not ok:
        raise TunnelgraphError(f"{path}: cannot encode the image")
    write_bytes_atomic(path, buf.tobytes())


# --- calibration files ---------------------------------------------------------------------------


def write_calibration(
    path: Path,
    cam: FisheyeCamera | PinholeCamera,
    extra: Mapping[str, str | int | float | NDArray[np.float64]] | None = None,
) -> None:
    """An OpenCV FileStorage YAML calibration file for one camera (atomic); `extra` adds nodes
    after the camera's (e.g. the calibration's reprojection error and σ; readers ignore them)."""
    import cv2

    with atomic_file(path) as tmp:
        fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
        fisheye = isinstance(cam, FisheyeCamera)
        fs.write("model", "opencv_fisheye" if fisheye else "opencv_pinhole")
        fs.write("image_width", int(cam.width))
        fs.write("image_height", int(cam.height))
        K = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1]], float)
        fs.write("camera_matrix", K)
        d = cam.k if isinstance(cam, FisheyeCamera) else cam.dist
        fs.write("distortion_coefficients", np.array(d, float).reshape(1, -1))
        if isinstance(cam, FisheyeCamera):
            fs.write("fov_deg", float(cam.fov_deg))
        for key, value in (extra or {}).items():
            fs.write(key, value)
        fs.release()


def read_calibration(path: str | Path, model: str) -> FisheyeCamera | PinholeCamera:
    """A camera from an OpenCV calibration file; errors name the file and the key."""
    import cv2

    p = Path(path)
    if not p.is_file():
        raise SurveyFormatError(f"{p}: calibration file not found")
    try:
        fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:  # OpenCV's parser error surfaces as either
        msg = getattr(exc, "msg", None) or str(exc).splitlines()[0]
        raise SurveyFormatError(f"{p}: not an OpenCV calibration file ({msg})") from None
    try:
        if not fs.isOpened():
            raise SurveyFormatError(f"{p}: not an OpenCV calibration file")

        def node(key: str):
            n = fs.getNode(key)
            if n.empty():
                raise SurveyFormatError(f"{p}: {key}: missing")
            return n

        got = node("model").string()
        if got != model:
            raise SurveyFormatError(f"{p}: model: expected {model}, got {got!r}")
        w, h = int(node("image_width").real()), int(node("image_height").real())
        K = node("camera_matrix").mat()
        d = node("distortion_coefficients").mat()
        if K is None or K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise SurveyFormatError(f"{p}: camera_matrix: expected a finite 3x3 matrix")
        want = 4 if model == "opencv_fisheye" else 5
        if d is None or d.size != want or not np.all(np.isfinite(d)):
            raise SurveyFormatError(f"{p}: distortion_coefficients: expected {want} numbers")
        if w <= 0 or h <= 0 or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise SurveyFormatError(f"{p}: image size and focal lengths must be positive")
        base = (w, h, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
        coeffs = tuple(float(x) for x in d.ravel())
        if model == "opencv_fisheye":
            fov = node("fov_deg").real()
            return FisheyeCamera(*base, coeffs, float(fov))  # type: ignore[arg-type]
        return PinholeCamera(*base, coeffs)  # type: ignore[arg-type]
    finally:
        fs.release()


@dataclass(frozen=True)
class CalibrationImages:
    """The images of a calibration: each input is an image file or a camera's frames
    (`index_media`: a video, a chapter folder, an image folder), of which every `every`-th
    frame is used."""

    sources: tuple[Path | MediaIndex, ...]
    every: int

    @property
    def count(self) -> int:
        """How many images `read` yields."""
        return sum(1 if isinstance(s, Path) else -(-s.count // self.every) for s in self.sources)

    def read(self) -> Iterator[tuple[str, NDArray[np.uint8]]]:
        """(name, BGR image) of every image used; a file that cannot be decoded raises an error
        naming it."""
        import cv2

        for s in self.sources:
            if isinstance(s, Path):
                img = cv2.imread(str(s), cv2.IMREAD_COLOR)
                if img is None:
                    raise SurveyFormatError(f"{s}: cannot decode the image")
                yield s.name, cast(NDArray[np.uint8], img)
                continue
            names = {
                part.first: part.path.name for part in s.parts if not part.video
            }  # an image folder's frames are named by their files, a video's by their index
            for k, img in enumerate(read_frames(s, 0, s.count)):
                if k % self.every == 0:
                    yield names.get(k, f"{s.root.name}#{k}"), img


def calibration_images(paths: tuple[Path, ...], every: int = 1) -> CalibrationImages:
    """Index the inputs of a calibration (image files, image folders, videos); an input that is
    missing or of no known kind raises an error naming it."""
    if not paths:
        raise SurveyFormatError("no calibration images given")
    sources: list[Path | MediaIndex] = []
    for p in paths:
        if p.is_file() and p.suffix.lower() in IMAGE_EXT:
            sources.append(p)
        else:
            sources.append(index_media(p))
    return CalibrationImages(tuple(sources), every)
