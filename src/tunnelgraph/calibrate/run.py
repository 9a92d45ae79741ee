"""`tunnelgraph calibrate camera`: images or videos of a board -> an OpenCV calibration file;
`tunnelgraph calibrate laser`: images of the laser line on a board -> the survey's laser plane.

`calibrate camera`:
1. check everything a user can get wrong before any image is decoded (inputs exist, the output
   folder is writable, the board is valid, a fisheye has its field of view);
2. read every `every`-th image, detect the board (`boards.detect_board`);
3. fit the camera model (`intrinsics.calibrate_intrinsics`);
4. write the calibration file the survey format reads (`io.media.write_calibration`), with the
   fit's reprojection RMS, σ of every parameter, corner counts, coverage and warnings as extra
   nodes.

`calibrate laser`: the same checks, then per image the board, its pose through the calibrated
measurement camera and the laser line on it (`laser.laser_points`); one plane through all
(`laser.fit_laser_plane`), written as the survey manifest's `laser_plane` plus the fit's σ.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from ..cameras import FisheyeCamera
from ..errors import CalibrationError
from ..io.atomic import check_output_dir, write_text_atomic
from ..io.media import CalibrationImages, calibration_images, write_calibration
from .boards import BoardSpec, BoardView, detect_board
from .intrinsics import NAMES, IntrinsicsFit, Model, calibrate_intrinsics
from .laser import LaserPlaneFit, fit_laser_plane, laser_points

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CameraCalibrationJob:
    """What to calibrate: the inputs (image files, image folders, videos), the board, the
    model, the fisheye's full field of view (deg, from the lens data), an optional starting
    focal length (px), parameters held fixed, every how many frames of a video or folder to
    use, and the calibration file to write."""

    inputs: tuple[Path, ...]
    board: BoardSpec
    model: Model
    out: Path
    fov_deg: float | None = None
    focal_px: float | None = None
    fix: tuple[str, ...] = ()
    every: int = 1


def _check_output(out: Path, every: int) -> None:
    """The checks both calibrations share: a frame step >= 1 and a writable .yaml output."""
    if every < 1:
        raise CalibrationError(f"--every: expected >= 1, got {every}")
    if out.suffix.lower() not in (".yaml", ".yml"):
        raise CalibrationError(f"{out}: --out must be a .yaml / .yml file (OpenCV FileStorage)")
    check_output_dir(out.parent if str(out.parent) else Path("."), "--out's folder")


def check_job(job: CameraCalibrationJob) -> CalibrationImages:
    """Every check that needs no image decoded; returns the indexed inputs."""
    if job.model == "fisheye" and job.fov_deg is None:
        raise CalibrationError("--fov-deg: a fisheye needs its full field of view (lens data)")
    if job.fov_deg is not None and not (np.isfinite(job.fov_deg) and 0 < job.fov_deg <= 360):
        raise CalibrationError(f"--fov-deg: expected 0 < fov <= 360, got {job.fov_deg}")
    if job.focal_px is not None and not (np.isfinite(job.focal_px) and job.focal_px > 0):
        raise CalibrationError(f"--focal-px: expected > 0, got {job.focal_px}")
    bad = [n for n in job.fix if n not in NAMES[job.model]]
    if bad:
        raise CalibrationError(
            f"--fix: {bad[0]!r} is not a {job.model} parameter {NAMES[job.model]}"
        )
    _check_output(job.out, job.every)
    return calibration_images(job.inputs, job.every)


def detect_views(
    images: CalibrationImages, board: BoardSpec, progress: Callable[[int], object] | None = None
) -> tuple[list[BoardView], tuple[int, int]]:
    """The board's corners in every image that shows it, and the images' size (width, height)."""
    views = []
    size: tuple[int, int] | None = None
    for name, img in images.read():
        shape = (int(img.shape[1]), int(img.shape[0]))
        if size is None:
            size = shape
        elif shape != size:
            raise CalibrationError(
                f"{name}: image is {shape[0]} x {shape[1]} px, the first was {size[0]} x {size[1]}"
            )
        v = detect_board(img, board, name)
        if v is not None:
            views.append(v)
        if progress is not None:
            progress(1)
    assert size is not None  # calibration_images never returns an empty set
    return views, size


def calibrate_camera(
    job: CameraCalibrationJob, progress: Callable[[int], object] | None = None
) -> IntrinsicsFit:
    """Run the whole job (see the module docstring) and return the fit."""
    images = check_job(job)
    views, (w, h) = detect_views(images, job.board, progress)
    log.info("board found in %d of %d images", len(views), images.count)
    fit = calibrate_intrinsics(
        views, job.board, job.model, w, h, job.fov_deg or 180.0, job.focal_px, job.fix
    )
    write_calibration(job.out, fit.camera, calibration_extras(fit, job.board))
    return fit


def calibration_extras(
    fit: IntrinsicsFit, board: BoardSpec
) -> dict[str, str | int | float | NDArray[np.float64]]:
    """The fit's quality as extra nodes of the calibration file."""
    return {
        "avg_reprojection_error": fit.rms_px,
        "parameter_names": " ".join(fit.names),
        "std_deviations": fit.sigma.reshape(1, -1),
        "n_views": len(fit.sources),
        "n_points": fit.n_points,
        "n_rejected": fit.n_rejected,
        "coverage": fit.coverage,
        "max_off_axis_deg": fit.max_theta_deg,
        "board": board_text(board),
        "warnings": "; ".join(fit.warnings) if fit.warnings else "none",
    }


def board_text(b: BoardSpec) -> str:
    """One line describing a board."""
    desc = f"{b.kind} {b.squares[0]}x{b.squares[1]} squares of {b.square_m} m"
    if b.kind == "charuco":
        desc += f", markers {b.marker_m} m, {b.dictionary}{' (legacy)' if b.legacy else ''}"
    return desc


def summary_lines(fit: IntrinsicsFit) -> list[str]:
    """A printable summary: each parameter with its σ, the RMS, counts, coverage (the warnings
    are `fit.warnings`)."""
    from .intrinsics import params_of

    q = params_of(fit.camera)
    lines = [
        f"{len(fit.sources)} views, {fit.n_points} corners ({fit.n_rejected} rejected), "
        f"reprojection RMS {fit.rms_px:.3f} px",
    ]
    for name, value, sig in zip(fit.names, q, fit.sigma, strict=True):
        s = "fixed" if np.isnan(sig) else f"± {sig:.3g}"
        lines.append(f"  {name:>3} = {value:.6g} {s}")
    lines.append(
        f"corners cover {100 * fit.coverage:.0f} % of the image, up to "
        f"{fit.max_theta_deg:.1f} deg off-axis"
    )
    return lines


def parse_squares(text: str) -> tuple[int, int]:
    """'9x7' -> (9, 7) (columns x rows of squares)."""
    parts = text.lower().split("x")
    try:
        sx, sy = (int(p) for p in parts)
    except ValueError:
        raise CalibrationError(
            f"--squares: expected COLUMNSxROWS, e.g. 9x7, got {text!r}"
        ) from None
    return sx, sy


def make_job(
    inputs: Sequence[str],
    out: str,
    model: Model,
    board: BoardSpec,
    fov_deg: float | None,
    focal_px: float | None,
    fix: str | None,
    every: int,
) -> CameraCalibrationJob:
    """A job from the command line's values."""
    names = tuple(n.strip() for n in fix.split(",") if n.strip()) if fix else ()
    return CameraCalibrationJob(
        tuple(Path(p) for p in inputs), board, model, Path(out), fov_deg, focal_px, names, every
    )


@dataclass(frozen=True)
class LaserCalibrationJob:
    """What to calibrate: the inputs (colour images, image folders, videos of the laser line on
    the board), the measurement camera's calibration file, the board, every how many frames to
    use, and the YAML file to write."""

    inputs: tuple[Path, ...]
    camera: Path
    board: BoardSpec
    out: Path
    every: int = 1


def check_laser_job(job: LaserCalibrationJob) -> tuple[CalibrationImages, FisheyeCamera]:
    """Every check that needs no image decoded; returns the indexed inputs and the camera."""
    from ..io.media import read_calibration

    _check_output(job.out, job.every)
    cam = read_calibration(job.camera, "opencv_fisheye")
    assert isinstance(cam, FisheyeCamera)
    return calibration_images(job.inputs, job.every), cam


def calibrate_laser(
    job: LaserCalibrationJob, progress: Callable[[int], object] | None = None
) -> LaserPlaneFit:
    """Run the whole laser job (see the module docstring) and return the fit."""
    images, cam = check_laser_job(job)
    per_view = []
    for name, img in images.read():
        if (img.shape[1], img.shape[0]) != (cam.width, cam.height):
            raise CalibrationError(
                f"{name}: image is {img.shape[1]} x {img.shape[0]} px, the camera's "
                f"calibration ({job.camera}) is {cam.width} x {cam.height}"
            )
        if np.array_equal(img[..., 0], img[..., 1]) and np.array_equal(img[..., 1], img[..., 2]):
            raise CalibrationError(
                f"{name}: the image is grey; the laser line is found by its colour"
            )
        view = detect_board(img, job.board, name)
        if view is not None:
            per_view.append(laser_points(img, cam, view, job.board))
        if progress is not None:
            progress(1)
    fit = fit_laser_plane(per_view)
    write_text_atomic(job.out, laser_yaml(fit, job))
    return fit


def laser_yaml(fit: LaserPlaneFit, job: LaserCalibrationJob) -> str:
    """The calibration file: `laser_plane` exactly as survey.yaml takes it, then the fit."""
    import yaml

    doc = {
        "laser_plane": {
            "frame": "measurement camera",
            "normal": [float(x) for x in fit.normal],
            "offset": float(fit.offset_m),
        },
        "calibration": {
            "tilt_x_deg": fit.tilt_x_deg,
            "tilt_y_deg": fit.tilt_y_deg,
            "sigma_tilt_x_deg": fit.sigma_tilt_x_deg,
            "sigma_tilt_y_deg": fit.sigma_tilt_y_deg,
            "sigma_offset_m": fit.sigma_offset_m,
            "rms_m": fit.rms_m,
            "n_points": fit.n_points,
            "n_rejected": fit.n_rejected,
            "n_images": len(fit.points_per_view),
            "camera": str(job.camera),
            "board": board_text(job.board),
            "warnings": list(fit.warnings),
        },
    }
    return yaml.safe_dump(doc, sort_keys=False)


def laser_summary_lines(fit: LaserPlaneFit) -> list[str]:
    """A printable summary of a laser-plane fit (the warnings are `fit.warnings`)."""
    n = fit.normal
    return [
        f"{len(fit.points_per_view)} images, {fit.n_points} line points "
        f"({fit.n_rejected} rejected), RMS {1e3 * fit.rms_m:.2f} mm from the plane",
        f"  normal = ({n[0]:.6f}, {n[1]:.6f}, {n[2]:.6f}), offset = "
        f"{fit.offset_m:.5f} ± {fit.sigma_offset_m * 1e3:.3f} mm",
        f"  tilt_x = {fit.tilt_x_deg:.4f} ± {fit.sigma_tilt_x_deg:.4f} deg, "
        f"tilt_y = {fit.tilt_y_deg:.4f} ± {fit.sigma_tilt_y_deg:.4f} deg",
    ]
