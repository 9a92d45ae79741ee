"""AR-marker landmarks of the registration camera and the paper's drift stabilization (eq. 5-7).

Frames and units:
- Pixels (u, v): OpenCV convention, origin at the centre of the top-left pixel, x right, y down.
- Rays: undistorted points (x, y) on the normalised image plane z = 1 of the registration
  camera Q (OpenCV camera axes), the paper's "ray vectors" (dimensionless, ~ pixels / f).
- Marker corners: ArUco order, top-left, top-right, bottom-right, bottom-left (clockwise in the
  image for a marker seen from its front).
- Times: seconds on the camera clock (the survey's `frames.time`).

Stages:
1. `detect_markers`: ArUco detection in one image (the only function touching OpenCV; cv2 is
   imported lazily so the geometry below works without it).
2. `observations_from_survey`: the raw detections of a survey as `LandmarkObservations`, kept as
   is for a later factor graph.
3. `marker_rays`: one ray per detection, the undistorted intersection of the corner diagonals
   (the exact image of the marker centre under perspective, unlike the corner mean).
4. `choose_landmark_pair`, `stabilization_params` (eq. 6, 7), `stabilize_rays` (eq. 5) and
   `stabilize_cycle`: the sequential baseline's drift stabilization, by default exactly as the
   paper writes it (translation first, then scaling about the image-plane origin); two other
   readings of eq. 5's scale centre (L1's reference ray, the landmarks' centroid) on request.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Literal, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..cameras import PinholeCamera
from ..errors import TunnelgraphError
from ..records import LandmarkObservations

if TYPE_CHECKING:  # pragma: no cover - typing only; cv2 is imported lazily at run time
    import cv2

logger = logging.getLogger(__name__)

Array = NDArray[np.float64]
I32 = NDArray[np.int32]
F32 = NDArray[np.float32]
B = NDArray[np.bool_]

RefineMethod = Literal["subpix", "contour", "none", "edges"]
StabilizeAbout = Literal["origin", "landmark", "centroid"]
STABILIZE_ABOUT: tuple[str, ...] = ("origin", "landmark", "centroid")

# Relative tolerance below which two diagonals count as parallel (degenerate quadrilateral).
_PARALLEL_TOL = 1e-12


def _readonly(a: ArrayLike, dtype: type | np.dtype) -> np.ndarray:
    """A read-only copy of `a` (never flips the flags of the caller's array)."""
    out = np.array(a, dtype=dtype, copy=True)
    out.flags.writeable = False
    return out


# --- 1. detection -----------------------------------------------------------------------------


@dataclass(frozen=True)
class DetectorSettings:
    """The few ArUco detector knobs worth exposing; defaults are OpenCV's own.

    Mapped one to one onto `cv2.aruco.DetectorParameters` by `detector_parameters`.
    Window sizes are in pixels.
    """

    adaptive_thresh_win_size_min: int = 3
    """Smallest adaptive-threshold window (px, odd, >= 3)."""
    adaptive_thresh_win_size_max: int = 23
    """Largest adaptive-threshold window (px)."""
    adaptive_thresh_win_size_step: int = 10
    """Step between tried adaptive-threshold windows (px)."""
    min_marker_perimeter_rate: float = 0.03
    """Smallest marker perimeter as a fraction of the image's larger side."""
    corner_refinement_win_size: int = 5
    """Half-size (px) of the sub-pixel refinement window (upper bound, see the next knob)."""
    relative_corner_refinement_win_size: float = 0.3
    """Refinement window relative to the marker's module (bit cell) size; OpenCV uses the
    smaller of this and `corner_refinement_win_size`."""
    corner_refinement_max_iterations: int = 30
    """Iteration limit of the corner refinement."""
    corner_refinement_min_accuracy: float = 0.1
    """Stop refining once a corner moves less than this (px)."""

    def __post_init__(self) -> None:
        if self.adaptive_thresh_win_size_min < 3:
            raise TunnelgraphError(
                "DetectorSettings.adaptive_thresh_win_size_min must be >= 3, "
                f"got {self.adaptive_thresh_win_size_min}"
            )
        if self.adaptive_thresh_win_size_max < self.adaptive_thresh_win_size_min:
            raise TunnelgraphError(
                "DetectorSettings.adaptive_thresh_win_size_max must be >= "
                f"adaptive_thresh_win_size_min ({self.adaptive_thresh_win_size_min}), "
                f"got {self.adaptive_thresh_win_size_max}"
            )
        if self.adaptive_thresh_win_size_step <= 0:
            raise TunnelgraphError(
                "DetectorSettings.adaptive_thresh_win_size_step must be positive, "
                f"got {self.adaptive_thresh_win_size_step}"
            )
        positive = {
            "min_marker_perimeter_rate": self.min_marker_perimeter_rate,
            "corner_refinement_win_size": self.corner_refinement_win_size,
            "relative_corner_refinement_win_size": self.relative_corner_refinement_win_size,
            "corner_refinement_max_iterations": self.corner_refinement_max_iterations,
            "corner_refinement_min_accuracy": self.corner_refinement_min_accuracy,
        }
        for name, value in positive.items():
            if not np.isfinite(value) or value <= 0:
                raise TunnelgraphError(f"DetectorSettings.{name} must be positive, got {value}")


@dataclass(frozen=True)
class MarkerDetections:
    """ArUco detections of one image, sorted by id.

    ids: (K,) int32 marker ids. corners: (K, 4, 2) float32 pixels in ArUco order (TL, TR, BR,
    BL). rejected_count: number of candidate quadrilaterals OpenCV rejected (no valid code).
    """

    ids: I32
    corners: F32
    rejected_count: int

    def __len__(self) -> int:
        return int(self.ids.shape[0])


_REFINE_NAMES: dict[str, str] = {
    "none": "CORNER_REFINE_NONE",
    "subpix": "CORNER_REFINE_SUBPIX",
    "contour": "CORNER_REFINE_CONTOUR",
    "edges": "CORNER_REFINE_SUBPIX",  # then `edge_corners`
}


def aruco_dictionary(name: str) -> cv2.aruco.Dictionary:
    """The predefined OpenCV ArUco dictionary `name` (e.g. "DICT_6X6_250").

    Raises TunnelgraphError naming `name` when OpenCV has no such dictionary.
    """
    import cv2

    ok = isinstance(name, str) and name.startswith("DICT_")
    code = getattr(cv2.aruco, name, None) if ok else None
    if not isinstance(code, int):
        raise TunnelgraphError(
            f"unknown OpenCV ArUco dictionary {name!r} (expected e.g. 'DICT_4X4_50' or "
            "'DICT_6X6_250')"
        )
    return cv2.aruco.getPredefinedDictionary(code)


def detector_parameters(
    settings: DetectorSettings | None = None, refine: RefineMethod = "subpix"
) -> cv2.aruco.DetectorParameters:
    """`cv2.aruco.DetectorParameters` from `settings` (None: OpenCV defaults) and `refine`."""
    import cv2

    if refine not in _REFINE_NAMES:
        raise TunnelgraphError(
            f"unknown corner refinement {refine!r} (expected one of {sorted(_REFINE_NAMES)})"
        )
    s = settings if settings is not None else DetectorSettings()
    p = cv2.aruco.DetectorParameters()
    p.adaptiveThreshWinSizeMin = int(s.adaptive_thresh_win_size_min)
    p.adaptiveThreshWinSizeMax = int(s.adaptive_thresh_win_size_max)
    p.adaptiveThreshWinSizeStep = int(s.adaptive_thresh_win_size_step)
    p.minMarkerPerimeterRate = float(s.min_marker_perimeter_rate)
    p.cornerRefinementWinSize = int(s.corner_refinement_win_size)
    p.relativeCornerRefinmentWinSize = float(s.relative_corner_refinement_win_size)  # sic
    p.cornerRefinementMaxIterations = int(s.corner_refinement_max_iterations)
    p.cornerRefinementMinAccuracy = float(s.corner_refinement_min_accuracy)
    p.cornerRefinementMethod = int(getattr(cv2.aruco, _REFINE_NAMES[refine]))
    return p


def _grey_uint8(image: object) -> NDArray[np.uint8]:
    """Validate an image and return it as a contiguous (H, W) uint8 grey image."""
    import cv2

    if not isinstance(image, np.ndarray):
        raise TunnelgraphError(
            f"detect_markers: expected a numpy image, got {type(image).__name__}"
        )
    if image.dtype != np.uint8:
        raise TunnelgraphError(
            f"detect_markers: expected a uint8 image, got dtype {image.dtype} "
            "(convert with np.clip(...).astype(np.uint8) first)"
        )
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (1, 3, 4)):
        raise TunnelgraphError(
            "detect_markers: expected a grey (H, W) or BGR (H, W, 3) image, "
            f"got shape {image.shape}"
        )
    if image.shape[0] == 0 or image.shape[1] == 0:
        raise TunnelgraphError(f"detect_markers: empty image of shape {image.shape}")
    img = np.ascontiguousarray(image)
    if img.ndim == 3 and img.shape[2] == 3:
        return cast(NDArray[np.uint8], cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))
    if img.ndim == 3 and img.shape[2] == 4:
        return cast(NDArray[np.uint8], cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY))
    return np.ascontiguousarray(img.reshape(img.shape[0], img.shape[1]))


def edge_corners(grey: NDArray[np.uint8], quad: ArrayLike, modules: int) -> Array | None:
    """Corners (4, 2) of a marker's black square refined from its four edges: along each side
    (its middle 60 %), the grey profile across the edge is sampled between the middles of the
    black border module and the white quiet-zone module (the module across an edge is the
    marker's width across it over `modules`: on a foreshortened wall marker seen from afar the
    sides along the tunnel are 4x shorter than the others, and sizing the module by the side's
    own length sampled the long sides' profiles across neighbouring modules, ±7 % on the short
    sides at 20 px; now < 1 %, tools/bench_frames_only.py note); the edge point is where it crosses
    halfway between the two levels (unbiased for a symmetric blur, unlike a corner detector on
    a blurred L-corner, which pulls into the dark square); a line fitted to each side's points
    and the intersections of neighbouring lines give the corners. `quad` (4, 2): the detector's
    corners in ArUco order; `modules`: the marker's width in modules (data bits + 2). None when
    a side has too few usable profiles."""
    from scipy.ndimage import map_coordinates, spline_filter

    q = np.asarray(quad, float).reshape(4, 2)
    # the marker's neighbourhood as cubic-spline coefficients (a bilinear profile of a blurred
    # edge a few px wide is biased by the interpolation itself)
    pad = 0.5 * float(np.max(np.ptp(q, axis=0))) + 6.0
    lo = np.maximum(np.floor(q.min(axis=0) - pad).astype(int), 0)
    hi = np.minimum(np.ceil(q.max(axis=0) + pad).astype(int) + 1, [grey.shape[1], grey.shape[0]])
    if np.any(hi - lo < 4):
        return None
    g = spline_filter(np.asarray(grey[lo[1] : hi[1], lo[0] : hi[0]], float), order=3)
    q = q - lo
    centre = q.mean(axis=0)
    lines = []
    for i in range(4):
        a, b = q[i], q[(i + 1) % 4]
        length = float(np.linalg.norm(b - a))
        if length < 4.0:
            return None
        t = (b - a) / length
        n = np.array([t[1], -t[0]])
        if np.dot(n, (a + b) / 2 - centre) < 0:
            n = -n  # outwards
        # module size across this edge (px): the marker's width across it (from the opposite
        # side's middle), not this side's length, which differs on a foreshortened marker
        opposite = 0.5 * (q[(i + 2) % 4] + q[(i + 3) % 4])
        m = abs(float(np.dot(opposite - a, n))) / modules
        k = max(5, int(length / 1.5))
        s = np.linspace(0.2, 0.8, k) * length
        o = np.linspace(-0.5 * m, 0.5 * m, max(9, int(m / 0.1)))
        pts = a[None, None, :] + s[:, None, None] * t + o[None, :, None] * n
        prof = map_coordinates(
            g, [pts[..., 1].ravel(), pts[..., 0].ravel()], order=3, prefilter=False, mode="nearest"
        )
        prof = prof.reshape(k, len(o))
        dark, bright = prof[:, 0], prof[:, -1]
        ok = bright - dark > 4.0
        mid = 0.5 * (dark + bright)
        edge = []
        for j in np.flatnonzero(ok):
            above = np.flatnonzero(prof[j] >= mid[j])
            if above.size == 0 or above[0] == 0:
                continue
            c = above[0]
            f0, f1 = prof[j, c - 1], prof[j, c]
            oc = o[c - 1] + (mid[j] - f0) / (f1 - f0) * (o[c] - o[c - 1])
            edge.append(a + s[j] * t + oc * n)
        if len(edge) < 3:
            return None
        e = np.array(edge)
        ctr = e.mean(axis=0)
        _, _, vt = np.linalg.svd(e - ctr)
        lines.append((ctr, vt[0]))  # point, direction
    out = np.zeros((4, 2))
    for i in range(4):  # corner i is where side i-1 (from corner i-1) meets side i
        (p1, d1), (p2, d2) = lines[i - 1], lines[i]
        A = np.array([d1, -d2]).T
        if abs(np.linalg.det(A)) < 1e-9:
            return None
        u = np.linalg.solve(A, p2 - p1)
        out[i] = p1 + u[0] * d1
    if np.max(np.linalg.norm(out - q, axis=1)) > 0.25 * float(np.linalg.norm(q[1] - q[0])):
        return None  # not the square the detector found
    return out + lo


def detect_markers(
    image: np.ndarray,
    dictionary: str,
    refine: RefineMethod = "subpix",
    params: DetectorSettings | None = None,
) -> MarkerDetections:
    """Detect ArUco markers of `dictionary` in a grey (H, W) or BGR (H, W, 3) uint8 image.

    Uses `cv2.aruco.ArucoDetector` with corner refinement `refine`: "subpix" (OpenCV's
    CORNER_REFINE_SUBPIX, cornerSubPix on the grey image; the default), "contour" (line fit
    to the thresholded contour), "none" (integer contour corners) or "edges" ("subpix", then
    the corners of the four sides' fitted edges, three passes of `edge_corners`: on blurred
    small markers cornerSubPix lies inside the black square, 0.27 px at 40 px and 1.9 px at
    17 px with a 0.7 px blur, the edges within 0.05 px; tools/bench_markers.py). An extra
    cv2.cornerSubPix pass after "subpix" was measured and does not help
    (tests/frontend/test_landmarks.py).
    Returns corners in pixels, ArUco order (TL, TR, BR, BL), sorted by id. Small dictionaries
    decode ordinary printed symbols as markers (a box's "fragile" icon reads as DICT_4X4_50
    id 17 in the real test photo): keep only the survey's landmark ids downstream.
    Raises TunnelgraphError for an unknown dictionary or a degenerate image.
    """
    import cv2

    grey = _grey_uint8(image)
    detector = cv2.aruco.ArucoDetector(
        aruco_dictionary(dictionary), detector_parameters(params, refine)
    )
    corners, ids, rejected = detector.detectMarkers(grey)
    if refine == "edges" and ids is not None:
        modules = int(aruco_dictionary(dictionary).markerSize) + 2
        refined = []
        for c in corners:
            q = np.asarray(c, float).reshape(4, 2)
            for _ in range(3):  # the profiles re-centre on the edges found
                r = edge_corners(grey, q, modules)
                if r is None:
                    break
                q = r
            refined.append(q.reshape(1, 4, 2).astype(np.float32))
        corners = refined
    if ids is None or len(ids) == 0:
        ids_arr = np.zeros(0, dtype=np.int32)
        corners_arr = np.zeros((0, 4, 2), dtype=np.float32)
    else:
        ids_arr = np.asarray(ids, dtype=np.int32).reshape(-1)
        corners_arr = np.asarray(corners, dtype=np.float32).reshape(-1, 4, 2)
        order = np.argsort(ids_arr, kind="stable")
        ids_arr, corners_arr = ids_arr[order], corners_arr[order]
    n_rej = 0 if rejected is None else len(rejected)
    logger.debug("detect_markers: %d markers, %d rejected candidates", len(ids_arr), n_rej)
    return MarkerDetections(
        ids=_readonly(ids_arr, np.int32),
        corners=_readonly(corners_arr, np.float32),
        rejected_count=int(n_rej),
    )


def detect_markers_zoomed(
    grey: NDArray[np.uint8],
    dictionary: str,
    zoom: float,
    refine: RefineMethod = "edges",
    box: tuple[int, int, int, int] | None = None,
    params: DetectorSettings | None = None,
) -> MarkerDetections:
    """`detect_markers` on a copy of `grey` (or of its region `box` = (u0, v0, u1, v1), pixel
    bounds, end exclusive) upsampled by `zoom` (bicubic), corners mapped back to `grey`'s
    pixels. Upsampling adds no information, but OpenCV's candidate stage (contour polygons with
    minimum corner distances and a border margin in whole pixels) and its bit sampling
    (4 px per cell) lose markers whose short side is ~15 px; at 2x they decode
    (`MarkerTracker`). On the whole image the smallest perimeter (a fraction of the image's
    larger side) is divided by `zoom`, so the limit stays the same in `grey`'s pixels."""
    import cv2

    u0, v0, u1, v1 = box if box is not None else (0, 0, grey.shape[1], grey.shape[0])
    roi = grey[v0:v1, u0:u1]
    if roi.shape[0] < 4 or roi.shape[1] < 4:
        return MarkerDetections(
            _readonly(np.zeros(0), np.int32), _readonly(np.zeros((0, 4, 2)), np.float32), 0
        )
    big = cv2.resize(roi, None, fx=zoom, fy=zoom, interpolation=cv2.INTER_CUBIC)
    if box is None:
        s = params if params is not None else DetectorSettings()
        params = replace(s, min_marker_perimeter_rate=s.min_marker_perimeter_rate / zoom)
    det = detect_markers(big, dictionary, refine=refine, params=params)
    # pixel centres: x_big = (x + 0.5) * zoom - 0.5
    corners = (det.corners.astype(np.float64) + 0.5) / zoom - 0.5 + np.array([u0, v0], float)
    return MarkerDetections(det.ids, _readonly(corners, np.float32), det.rejected_count)


@dataclass
class MarkerTracker:
    """Marker detection along a video (issue 18 item 5): the small, far views of a marker that
    one frame's detector misses are searched where the marker was last seen.

    Per frame (`detect`, frames in time order): `detect_markers` on the frame; every `every`
    frames also `detect_markers_zoomed` on the whole frame at `zoom` (the markers no frame
    decodes at 1x); then, for every marker seen in the last `keep_frames` frames and not found
    in this one, a zoomed search of the box around its last corners, padded by `pad` times the
    box's size, keeping only that marker's id. A hovering registration camera sees each marker
    at nearly the same pixels from frame to frame, so the box holds it. The values are chosen,
    not tuned: 2x decodes the 14 px views that 1x misses and 4x loses them again (the adaptive
    threshold's window is too small); every 15 frames (0.5 s) and 30 frames of memory (1 s)
    bound the search's cost and a hover's drift in between."""

    dictionary: str
    refine: RefineMethod = "edges"
    zoom: float = 2.0
    every: int = 15
    keep_frames: int = 30
    pad: float = 0.75
    _last: dict[int, tuple[int, NDArray[np.float32]]] = field(default_factory=dict)
    _k: int = 0

    def detect(self, image: np.ndarray) -> MarkerDetections:
        grey = _grey_uint8(image)
        h, w = grey.shape
        det = detect_markers(grey, self.dictionary, refine=self.refine)
        found: dict[int, NDArray[np.float32]] = {
            int(i): c for i, c in zip(det.ids, det.corners, strict=True)
        }
        rejected = det.rejected_count
        if self._k % self.every == 0:
            z = detect_markers_zoomed(grey, self.dictionary, self.zoom, self.refine)
            for i, c in zip(z.ids, z.corners, strict=True):
                found.setdefault(int(i), c)
        for mid, (seen_at, quad) in list(self._last.items()):
            if mid in found:
                continue
            if self._k - seen_at > self.keep_frames:
                del self._last[mid]
                continue
            lo, hi = quad.min(axis=0), quad.max(axis=0)
            m = self.pad * float(np.max(hi - lo)) + 4.0
            box = (
                max(0, int(np.floor(lo[0] - m))),
                max(0, int(np.floor(lo[1] - m))),
                min(w, int(np.ceil(hi[0] + m)) + 1),
                min(h, int(np.ceil(hi[1] + m)) + 1),
            )
            z = detect_markers_zoomed(grey, self.dictionary, self.zoom, self.refine, box)
            hit = np.flatnonzero(z.ids == mid)
            if hit.size:
                found[mid] = z.corners[hit[0]]
        for mid, c in found.items():
            self._last[mid] = (self._k, c)
        self._k += 1
        ids = np.array(sorted(found), np.int32)
        corners = np.array([found[int(i)] for i in ids], np.float32).reshape(-1, 4, 2)
        return MarkerDetections(_readonly(ids, np.int32), _readonly(corners, np.float32), rejected)


# --- 2. observations --------------------------------------------------------------------------


def observations_from_survey(
    lm_frame: ArrayLike, lm_id: ArrayLike, lm_corners: ArrayLike, frame_times: ArrayLike
) -> LandmarkObservations:
    """`LandmarkObservations` from a survey's `frames.lm_frame, lm_id, lm_corners, time`.

    lm_frame (K,) frame indices into frame_times (F,) s; lm_id (K,); lm_corners (K, 4, 2) px.
    The result is sorted by frame, then id (stable, so duplicates keep their order).
    """
    frame = np.asarray(lm_frame)
    ids = np.asarray(lm_id)
    corners = np.asarray(lm_corners, dtype=np.float64)
    times = np.asarray(frame_times, dtype=np.float64)
    if frame.ndim != 1 or ids.shape != frame.shape or corners.shape != (frame.shape[0], 4, 2):
        raise TunnelgraphError(
            "observations_from_survey: expected lm_frame (K,), lm_id (K,), lm_corners (K, 4, 2), "
            f"got {frame.shape}, {ids.shape}, {corners.shape}"
        )
    if times.ndim != 1:
        raise TunnelgraphError(
            f"observations_from_survey: frame_times must be (F,), got {times.shape}"
        )
    if frame.size and (frame.dtype.kind not in "iu" or ids.dtype.kind not in "iu"):
        raise TunnelgraphError("observations_from_survey: lm_frame and lm_id must be integers")
    if frame.size and (frame.min() < 0 or frame.max() >= times.shape[0]):
        raise TunnelgraphError(
            f"observations_from_survey: lm_frame outside 0..{times.shape[0] - 1} "
            f"(got {frame.min()}..{frame.max()})"
        )
    frame = frame.astype(np.int64)
    order = np.lexsort((ids, frame))
    return LandmarkObservations(
        frame=frame[order], id=ids[order], corners=corners[order], time=times[frame[order]]
    )


# --- 3. rays ------------------------------------------------------------------------------


def diagonal_intersection(quads: ArrayLike) -> Array:
    """Intersection (K, 2) of the diagonals 0-2 and 1-3 of quadrilaterals (K, 4, 2).

    Any 2D frame (pixels or the normalised plane). Rows whose diagonals are parallel or do not
    cross inside both segments (a non-convex or self-intersecting quadrilateral) are NaN.
    """
    q = np.asarray(quads, dtype=np.float64)
    if q.ndim != 3 or q.shape[1:] != (4, 2):
        raise TunnelgraphError(f"diagonal_intersection: expected (K, 4, 2), got {q.shape}")
    p0, p1, p2, p3 = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    d1, d2, r = p2 - p0, p3 - p1, p1 - p0

    def cross(a: Array, b: Array) -> Array:
        return a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]

    # p0 + a d1 = p1 + b d2  ->  a = (r x d2) / (d1 x d2),  b = (r x d1) / (d1 x d2)
    den = cross(d1, d2)
    scale = np.linalg.norm(d1, axis=1) * np.linalg.norm(d2, axis=1)
    ok = np.abs(den) > _PARALLEL_TOL * np.maximum(scale, np.finfo(float).tiny)
    safe = np.where(ok, den, 1.0)
    a = cross(r, d2) / safe
    b = cross(r, d1) / safe
    ok &= (a > 0) & (a < 1) & (b > 0) & (b < 1)
    out = p0 + a[:, None] * d1
    out[~ok] = np.nan
    return out


def marker_rays(corners: ArrayLike, camera: PinholeCamera) -> Array:
    """Marker-centre rays (K, 2) on the normalised plane z = 1 of `camera` from corners (K,4,2) px.

    The corners are undistorted first, then the diagonals intersected: a projective map keeps
    lines and incidences, so this is the exact image of the square's centre, whereas the mean
    of the four corners is biased under perspective. Degenerate quadrilaterals give NaN rows
    (logged); `stabilize_cycle` treats them as not detected.
    """
    c = np.asarray(corners, dtype=np.float64)
    if c.ndim != 3 or c.shape[1:] != (4, 2):
        raise TunnelgraphError(f"marker_rays: expected corners (K, 4, 2), got {c.shape}")
    if c.shape[0] == 0:
        return np.zeros((0, 2))
    xy = camera.normalized(c.reshape(-1, 2)).reshape(-1, 4, 2)
    rays = diagonal_intersection(xy)
    bad = int(np.isnan(rays[:, 0]).sum())
    if bad:
        logger.warning("marker_rays: %d of %d quadrilaterals are degenerate (NaN)", bad, len(rays))
    return rays


# --- 4. stabilization (eq. 5-7) -------------------------------------------------------------


@dataclass(frozen=True)
class LandmarkPair:
    """The two landmarks L1 = id1, L2 = id2 used to stabilize one cycle.

    ref_frame: the frame whose rays the cycle is stabilized to. The paper uses section 1
    (the cycle's first frame); when section 1 lacks two markers and `choose_landmark_pair` was
    allowed a later reference (`max_ref_delay`), ref_frame is the first frame where the pair
    is visible and ref_delay = ref_frame - first_frame > 0. covisible_frames: frames of the
    cycle where both markers are (unambiguously) detected.
    """

    id1: int
    id2: int
    ref_frame: int
    ref_delay: int = 0
    covisible_frames: int = 0


def _visibility(obs: LandmarkObservations, frames: NDArray[np.int64], ids: I32) -> B:
    """(len(frames), len(ids)) True where a marker is detected exactly once in a frame."""
    fi = np.searchsorted(frames, obs.frame)
    ii = np.searchsorted(ids, obs.id)
    counts = np.zeros((len(frames), len(ids)), dtype=np.int64)
    np.add.at(counts, (fi, ii), 1)
    return counts == 1


def choose_landmark_pair(
    obs: LandmarkObservations, first_frame: int, last_frame: int, max_ref_delay: int = 0
) -> LandmarkPair | None:
    """The landmark pair (L1, L2) for stabilizing frames first_frame..last_frame of one cycle.

    Among the pairs of markers detected in the reference frame, take the one detected together
    in the most frames of the cycle; ties go to the larger image separation (pixels, between
    the marker centres in the reference frame, which conditions s_r best), then to the smaller
    ids. id1 < id2; L1 = id1 anchors the translation t_r (eq. 7).

    The reference is the cycle's first frame (section 1, as in the paper). With the default
    `max_ref_delay` = 0 the function returns None when fewer than two markers are detected in
    section 1: stabilization is then impossible for the cycle and the caller must flag it.
    With `max_ref_delay` = k > 0, the reference may move to the first frame within
    first_frame..first_frame + k where some pair is visible (the earliest such frame wins,
    then the rule above); `LandmarkPair.ref_frame` / `ref_delay` say so. Note that the cycle
    is then stabilized to the viewpoint at ref_frame, not at section 1, which the hand-off
    chaining (eq. 3) assumes; the drift between the two frames is not corrected.
    A marker detected twice in one frame counts as not detected there.
    """
    if last_frame < first_frame:
        raise TunnelgraphError(
            f"choose_landmark_pair: last_frame {last_frame} < first_frame {first_frame}"
        )
    if max_ref_delay < 0:
        raise TunnelgraphError(
            f"choose_landmark_pair: max_ref_delay must be >= 0, got {max_ref_delay}"
        )
    cyc = obs.between(first_frame, last_frame)
    frames = np.arange(first_frame, last_frame + 1, dtype=np.int64)
    ids = np.unique(cyc.id).astype(np.int32)
    vis = _visibility(cyc, frames, ids)
    centres_px = diagonal_intersection(cyc.corners) if len(cyc) else np.zeros((0, 2))
    best: tuple[tuple[int, int, float, int, int], LandmarkPair] | None = None
    last_ref = min(first_frame + max_ref_delay, last_frame)
    for a in range(len(ids)):
        for b in range(a + 1, len(ids)):
            both = vis[:, a] & vis[:, b]
            window = np.flatnonzero(both[: last_ref - first_frame + 1])
            if window.size == 0:
                continue
            ref = first_frame + int(window[0])
            ca = centres_px[(cyc.frame == ref) & (cyc.id == ids[a])][0]
            cb = centres_px[(cyc.frame == ref) & (cyc.id == ids[b])][0]
            sep = float(np.linalg.norm(ca - cb))
            sep = sep if np.isfinite(sep) else 0.0
            n_both = int(both.sum())
            key = (ref, -n_both, -sep, int(ids[a]), int(ids[b]))
            pair = LandmarkPair(int(ids[a]), int(ids[b]), ref, ref - first_frame, n_both)
            if best is None or key < best[0]:
                best = (key, pair)
    if best is None:
        n_first = int(vis[0].sum()) if len(ids) else 0
        logger.warning(
            "choose_landmark_pair: frames %d..%d: %d marker(s) in the reference frame and no "
            "pair within %d frame(s): this cycle cannot be stabilized",
            first_frame,
            last_frame,
            n_first,
            max_ref_delay,
        )
        return None
    pair = best[1]
    if pair.ref_delay:
        logger.info(
            "choose_landmark_pair: frames %d..%d: section 1 lacks a pair, reference moved to "
            "frame %d (markers %d, %d)",
            first_frame,
            last_frame,
            pair.ref_frame,
            pair.id1,
            pair.id2,
        )
    return pair


def stabilization_params(
    x_L1_s: ArrayLike, x_L2_s: ArrayLike, x_L1_ref: ArrayLike, x_L2_ref: ArrayLike
) -> tuple[float, Array]:
    """Scale s_r (eq. 6) and translation t_r (eq. 7) of section s relative to the reference.

    All inputs are 2-vectors on the normalised plane z = 1 (landmark rays L1, L2 at section s
    and in the reference frame, the paper's section 1):
        s_r = |x_L1(s) - x_L2(s)| / |x_L1(ref) - x_L2(ref)|      (eq. 6)
        t_r = x_L1(s) - x_L1(ref)                                 (eq. 7)
    Raises TunnelgraphError for non-finite inputs or coincident reference landmarks.
    """
    v = [np.asarray(x, dtype=np.float64) for x in (x_L1_s, x_L2_s, x_L1_ref, x_L2_ref)]
    if any(x.shape != (2,) for x in v):
        raise TunnelgraphError(
            f"stabilization_params: expected four 2-vectors, got shapes {[x.shape for x in v]}"
        )
    if not all(np.all(np.isfinite(x)) for x in v):
        raise TunnelgraphError("stabilization_params: landmark rays must be finite")
    l1_s, l2_s, l1_ref, l2_ref = v
    d_ref = float(np.linalg.norm(l1_ref - l2_ref))
    if d_ref <= 0.0:
        raise TunnelgraphError("stabilization_params: the two reference landmark rays coincide")
    s_r = float(np.linalg.norm(l1_s - l2_s)) / d_ref  # eq. 6
    t_r = l1_s - l1_ref  # eq. 7
    return s_r, t_r


def _vec2(name: str, v: ArrayLike | None, about: str) -> Array:
    """`v` as a finite 2-vector; TunnelgraphError naming `name` when missing or malformed."""
    if v is None:
        raise TunnelgraphError(f"stabilize_rays: about={about!r} needs {name}")
    a = np.asarray(v, dtype=np.float64)
    if a.shape != (2,) or not np.all(np.isfinite(a)):
        raise TunnelgraphError(f"stabilize_rays: {name} must be a finite 2-vector, got {v!r}")
    return a


def stabilize_rays(
    rays: ArrayLike,
    s_r: float,
    t_r: ArrayLike,
    about: StabilizeAbout = "origin",
    x_L1_ref: ArrayLike | None = None,
    x_L2_ref: ArrayLike | None = None,
    x_L2_s: ArrayLike | None = None,
) -> Array:
    """Stabilized rays (N, 2) on z = 1 from rays (N, 2) of section s (eq. 5).

    s_r, t_r: eq. 6 and 7 (`stabilization_params`; t_r is L1's shift). Every reading is
        x_hat = c + (x - t - c) / s_r
    with a scale centre c (a ray of the reference frame) and the shift t of that centre:

    - about="origin" (default, the paper as written): c = 0, t = t_r, i.e. x_hat = A_r (x - t_r)
      with A_r scaling by 1/s_r: the translation first, then the scaling about the image-plane
      origin. For an image drift that is a pure shift and scale, x(s) = k x(ref) + b, it leaves
      every ray off by the same -(1 - 1/s_r) x_L1(ref): exact only when s_r = 1 or L1 lies on
      the optical axis (`tests/frontend/test_stabilization_about.py`).
    - about="landmark": c = x_L1(ref), t = t_r (needs `x_L1_ref`): L1 maps exactly onto its
      reference ray.
    - about="centroid": c = (x_L1(ref) + x_L2(ref)) / 2, t = (x_L1(s) + x_L2(s)) / 2 - c, the
      shift of the landmarks' centroid, = t_r + ((x_L2(s) - x_L1(s)) - (x_L2(ref) - x_L1(ref))) / 2
      with t_r on L1 (needs `x_L1_ref`, `x_L2_ref`, `x_L2_s`; x_L1(s) = x_L1(ref) + t_r).

    For a pure shift and scale the last two are the same map, its exact inverse: both landmarks
    and every other ray return onto their reference rays. They differ only when the landmarks'
    baseline x_L2 - x_L1 also turns or stretches unevenly (a 3D move of landmarks at different
    depths, an image rotation, detection noise): "landmark" then puts the whole residual on L2,
    "centroid" splits it equally between the two (and averages the two detections' noise).
    """
    x = np.asarray(rays, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 2:
        raise TunnelgraphError(f"stabilize_rays: expected rays (N, 2), got {x.shape}")
    t = np.asarray(t_r, dtype=np.float64)
    if t.shape != (2,) or not np.all(np.isfinite(t)):
        raise TunnelgraphError(f"stabilize_rays: t_r must be a finite 2-vector, got {t_r!r}")
    if not np.isfinite(s_r) or s_r <= 0:
        raise TunnelgraphError(f"stabilize_rays: s_r must be positive and finite, got {s_r}")
    if about == "origin":
        # eq. 5 as written: translate by -t_r, then scale by 1/s_r about the origin of z = 1.
        return (x - t) / s_r
    if about == "landmark":
        c = _vec2("x_L1_ref", x_L1_ref, about)
        # Translate by -t_r (L1 onto its reference ray), then scale about that ray.
        return c + (x - t - c) / s_r
    if about == "centroid":
        l1_ref = _vec2("x_L1_ref", x_L1_ref, about)
        l2_ref = _vec2("x_L2_ref", x_L2_ref, about)
        l2_s = _vec2("x_L2_s", x_L2_s, about)
        c = 0.5 * (l1_ref + l2_ref)  # centroid in the reference frame
        t_c = 0.5 * ((l1_ref + t) + l2_s) - c  # shift of the centroid (L1 at s = L1(ref) + t_r)
        # Translate the centroid onto its reference ray, then scale about it.
        return c + (x - t_c - c) / s_r
    raise TunnelgraphError(
        f"stabilize_rays: about must be one of {', '.join(STABILIZE_ABOUT)}, got {about!r}"
    )


@dataclass(frozen=True)
class CycleStabilization:
    """Per-frame result of `stabilize_cycle` for frames first_frame .. first_frame + S - 1.

    frames: (S,) frame indices. rays: S arrays (n_i, 2) on z = 1, stabilized where
    `stabilized` is True and the raw input rays elsewhere (one of the pair missing, ambiguous
    or degenerate in that frame, or no pair at all). s_r (S,) and t_r (S, 2): eq. 6-7 per frame,
    NaN where not stabilized. pair: the landmark pair used (None: nothing stabilized).
    """

    frames: NDArray[np.int64]
    rays: tuple[Array, ...]
    stabilized: B
    s_r: Array
    t_r: Array
    pair: LandmarkPair | None
    about: StabilizeAbout

    @property
    def fraction_stabilized(self) -> float:
        """Share of the frames that were stabilized (0..1)."""
        return float(self.stabilized.mean()) if self.stabilized.size else 0.0


def _pair_rays(
    obs: LandmarkObservations, pair: LandmarkPair, frame: int, camera: PinholeCamera
) -> tuple[Array, Array] | None:
    """Rays of L1 and L2 in `frame`, or None when either is missing, ambiguous or degenerate."""
    c1 = obs.unique_corners(frame, pair.id1)
    c2 = obs.unique_corners(frame, pair.id2)
    if c1 is None or c2 is None:
        return None
    r = marker_rays(np.stack([c1, c2]), camera)
    if not np.all(np.isfinite(r)):
        return None
    return r[0], r[1]


def stabilize_cycle(
    laser_rays: Sequence[ArrayLike],
    obs: LandmarkObservations,
    pair: LandmarkPair | None,
    camera: PinholeCamera,
    first_frame: int,
    about: StabilizeAbout = "origin",
) -> CycleStabilization:
    """Stabilize the laser rays of every frame of one cycle to the pair's reference frame.

    laser_rays[i]: rays (n_i, 2) on z = 1 of frame first_frame + i (registration camera Q).
    obs: the survey's landmark observations (pixels); camera: the registration camera used to
    turn marker corners into rays. Frames where one of the pair is not detected keep their raw
    rays and are flagged `stabilized = False`, never silently altered. pair None (see
    `choose_landmark_pair`) flags every frame. The reference frame's landmarks must be visible.
    about: eq. 5's scale centre, "origin" (the paper as written), "landmark" (L1's reference
    ray) or "centroid" (the pair's centroid); see `stabilize_rays`.
    """
    if about not in STABILIZE_ABOUT:
        raise TunnelgraphError(
            f"stabilize_cycle: about must be one of {', '.join(STABILIZE_ABOUT)}, got {about!r}"
        )
    n = len(laser_rays)
    raw = []
    for i, r in enumerate(laser_rays):
        a = np.asarray(r, dtype=np.float64)
        if a.size == 0:
            a = a.reshape(0, 2)
        if a.ndim != 2 or a.shape[1] != 2:
            raise TunnelgraphError(
                f"stabilize_cycle: laser_rays[{i}] must be (n, 2) rays on z = 1, got {a.shape}"
            )
        raw.append(a)
    frames = first_frame + np.arange(n, dtype=np.int64)
    s_all = np.full(n, np.nan)
    t_all = np.full((n, 2), np.nan)
    flags = np.zeros(n, dtype=bool)
    out: list[Array] = [a.copy() for a in raw]
    if pair is None:
        logger.warning(
            "stabilize_cycle: frames %d..%d: no landmark pair, rays left unstabilized",
            first_frame,
            first_frame + n - 1,
        )
    else:
        ref = _pair_rays(obs.between(pair.ref_frame, pair.ref_frame), pair, pair.ref_frame, camera)
        if ref is None:
            raise TunnelgraphError(
                f"stabilize_cycle: markers {pair.id1} and {pair.id2} are not both usable in "
                f"the reference frame {pair.ref_frame}"
            )
        l1_ref, l2_ref = ref
        in_cycle = obs.between(first_frame, first_frame + n - 1)  # fewer rows to search
        for i, f in enumerate(frames):
            cur = _pair_rays(in_cycle, pair, int(f), camera)
            if cur is None:
                continue
            s_r, t_r = stabilization_params(cur[0], cur[1], l1_ref, l2_ref)
            if s_r <= 0:  # both landmarks on one ray in this frame: no usable scale
                continue
            out[i] = stabilize_rays(
                raw[i], s_r, t_r, about=about, x_L1_ref=l1_ref, x_L2_ref=l2_ref, x_L2_s=cur[1]
            )
            s_all[i], t_all[i], flags[i] = s_r, t_r, True
        if not flags.all():
            logger.info(
                "stabilize_cycle: frames %d..%d: %d of %d frames lack markers %d/%d and keep "
                "raw rays",
                first_frame,
                first_frame + n - 1,
                int((~flags).sum()),
                n,
                pair.id1,
                pair.id2,
            )
    for a in out:
        a.flags.writeable = False
    return CycleStabilization(
        frames=_readonly(frames, np.int64),
        rays=tuple(out),
        stabilized=_readonly(flags, np.bool_),
        s_r=_readonly(s_all, np.float64),
        t_r=_readonly(t_all, np.float64),
        pair=pair,
        about=about,
    )
