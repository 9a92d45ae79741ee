"""Calibration boards (issue 18 item 2): ChArUco and checkerboard targets and their detection.

A board's frame (OpenCV's): origin at the outer corner of the top-left square, x along the
columns, y along the rows (down the printed sheet), z = x × y into the sheet, so a camera sees
the printed face from the board's -z side. A board's corner `id` numbers the inner corners row
by row, as OpenCV's `CharucoBoard.getChessboardCorners` does (the checkerboard uses the same
numbering: (squares_x - 1) × (squares_y - 1) corners).

Detection uses OpenCV: `cv2.aruco.CharucoDetector` (markers, then the chessboard corners between
them, refined to sub-pixel) and `cv2.findChessboardCornersSB` for plain checkerboards. Both work
on any camera model: ChArUco corners are interpolated from each marker's own local homography,
so a fisheye's distortion does not stop them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from ..errors import CalibrationError

Array = NDArray[np.float64]
BoardKind = Literal["charuco", "checkerboard"]


@dataclass(frozen=True)
class BoardSpec:
    """A printed calibration board.

    `squares` is (columns, rows) of chessboard squares; `square_m` the square side (m) and
    `marker_m` the ArUco marker side (m, ChArUco only); `dictionary` the ArUco dictionary name
    (e.g. "DICT_6X6_250"); `legacy` OpenCV's pre-4.6 ChArUco layout (matters for an even number
    of rows only).
    """

    kind: BoardKind
    squares: tuple[int, int]
    square_m: float
    marker_m: float | None = None
    dictionary: str | None = None
    legacy: bool = False

    def __post_init__(self) -> None:
        sx, sy = self.squares
        if sx < 3 or sy < 3:
            raise CalibrationError(f"board squares: need at least 3 x 3, got {sx} x {sy}")
        if not (np.isfinite(self.square_m) and self.square_m > 0):
            raise CalibrationError(f"board square size: expected > 0 m, got {self.square_m}")
        if self.kind == "charuco":
            m = self.marker_m
            if m is None or not (np.isfinite(m) and 0 < m < self.square_m):
                raise CalibrationError(
                    f"board marker size: expected 0 < marker < square ({self.square_m} m), got {m}"
                )
            if self.dictionary is None or getattr(cv2.aruco, self.dictionary, None) is None:
                raise CalibrationError(
                    f"board dictionary: unknown ArUco dictionary {self.dictionary}"
                )

    @property
    def n_corners(self) -> int:
        return (self.squares[0] - 1) * (self.squares[1] - 1)

    def corners_b(self) -> Array:
        """Board-frame inner corners (n_corners, 3) in metres, indexed by corner id."""
        sx, sy = self.squares
        i, j = np.meshgrid(np.arange(1, sx), np.arange(1, sy))
        pts = np.stack([i.ravel(), j.ravel(), np.zeros(i.size)], axis=1).astype(float)
        return pts * float(self.square_m)

    def charuco(self) -> cv2.aruco.CharucoBoard:
        """The OpenCV board object (ChArUco only)."""
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, str(self.dictionary)))
        board = cv2.aruco.CharucoBoard(
            self.squares,
            float(self.square_m),
            float(self.marker_m or 0.0),
            d,
        )
        board.setLegacyPattern(self.legacy)
        return board

    def image(self, px_per_square: int) -> NDArray[np.uint8]:
        """The printed board, one pixel per 1/px_per_square of a square, no margin (uint8,
        0 black, 255 white); pixel (c, r) covers board x in [c, c+1) / px_per_square squares."""
        sx, sy = self.squares
        size = (sx * px_per_square, sy * px_per_square)
        if self.kind == "charuco":
            return np.asarray(
                self.charuco().generateImage(size, marginSize=0, borderBits=1), np.uint8
            )
        c, r = np.meshgrid(np.arange(size[0]) // px_per_square, np.arange(size[1]) // px_per_square)
        return np.where((c + r) % 2 == 0, 0, 255).astype(np.uint8)


@dataclass(frozen=True)
class BoardView:
    """The board's corners found in one image: corner ids (N,) and pixels (N, 2), (u, v) with
    (0, 0) the centre of the top-left pixel; `source` names the image."""

    source: str
    ids: NDArray[np.int64]
    px: Array


def detect_board(
    image: NDArray[np.uint8], spec: BoardSpec, source: str, min_corners: int = 6
) -> BoardView | None:
    """The board's corners in one image (grey or BGR), or None when fewer than `min_corners`
    are found. ChArUco corners come from OpenCV's CharucoDetector (marker-interpolated,
    sub-pixel refined); a checkerboard needs all its corners (findChessboardCornersSB)."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if spec.kind == "charuco":
        det = cv2.aruco.CharucoDetector(spec.charuco())
        corners, ids, _, _ = det.detectBoard(grey)
        if ids is None or len(ids) < min_corners:
            return None
        order = np.argsort(ids.ravel())
        return BoardView(
            source,
            ids.ravel()[order].astype(np.int64),
            corners.reshape(-1, 2)[order].astype(float),
        )
    pattern = (spec.squares[0] - 1, spec.squares[1] - 1)
    flags = cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
    ok, corners = cv2.findChessboardCornersSB(grey, pattern, flags=flags)
    if not ok or corners is None:
        return None
    px = corners.reshape(-1, 2).astype(float)
    px = _orient_checkerboard(px, pattern)
    return BoardView(source, np.arange(len(px), dtype=np.int64), px)


def _orient_checkerboard(px: Array, pattern: tuple[int, int]) -> Array:
    """OpenCV may return a checkerboard's corners starting from any of its corners; a plain
    checkerboard is symmetric, so its numbering is a convention: start at the corner nearest
    the image's top-left and run along the columns (the pose fit absorbs the choice)."""
    nx, ny = pattern
    grid = px.reshape(ny, nx, 2)
    candidates = [grid, grid[::-1, ::-1]]
    if nx == ny:
        candidates += [np.transpose(grid, (1, 0, 2))[::-1], np.transpose(grid, (1, 0, 2))[:, ::-1]]
    best = min(candidates, key=lambda g: float(g[0, 0].sum()))
    return np.ascontiguousarray(best.reshape(-1, 2))
