"""The typed records the stages exchange: survey, front-end measurements, solutions, metrics.

Every stage reads and returns these frozen dataclasses (arrays inside, no IO, no config
objects): the survey loader and the simulator produce `Survey` (+ `Truth`), the front-end
`Measurements`, the back-ends read `SolveInput` and return `Solution` (with its `Calibration`),
the evaluation returns `Metrics`. Back-ends and IO import this module, never the front-end.
Frames and units: see docs/results.md and the survey format (datasets/README.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .cameras import FisheyeCamera, PinholeCamera
from .errors import TunnelgraphError
from .rings import angles_to_mean

Array = NDArray[np.float64]
F64 = NDArray[np.float64]
F32 = NDArray[np.float32]
I32 = NDArray[np.int32]
I64 = NDArray[np.int64]
IntArray = NDArray[np.int64]
B = NDArray[np.bool_]
Mask = NDArray[np.bool_]


def readonly(a: ArrayLike, dtype: type | np.dtype) -> np.ndarray:
    """A read-only copy of `a` (never flips the flags of the caller's array)."""
    out = np.array(a, dtype=dtype, copy=True)
    out.flags.writeable = False
    return out


# --- the survey -----------------------------------------------------------------------------------


TRUTH_ARRAYS = (
    "wTp",
    "wTq",
    "landmark_ids",
    "landmark_wTm",
    "landmark_corners",
    "checkpoint_chainage",
    "checkpoint_points",
    "profile_rho",
    "bumps",
)


def csr(lists: list[NDArray]) -> tuple[F32, I64]:
    """Ragged (k_i, 2) pixel lists as one float32 array plus offsets (frame i owns rows
    offsets[i]:offsets[i+1])."""
    off = np.concatenate([[0], np.cumsum([len(x) for x in lists])]).astype(np.int64)
    arr = np.vstack(lists).astype(np.float32) if off[-1] else np.zeros((0, 2), np.float32)
    return arr, off


@dataclass(frozen=True)
class LaserPlane:
    """Laser plane in the measurement-camera frame P: points x with normal . x = offset (m)."""

    normal: tuple[float, float, float]
    offset: float


@dataclass(frozen=True)
class CycleInfo:
    """Frame ranges of one measurement cycle (inclusive, 0-based frame indices).

    Frames first_frame..last_frame are sections 1..S of the cycle (registration UAV hovering).
    handoff_first..handoff_last are the frames just before the cycle while the registration UAV
    moves up to this cycle's hover point (-1, -1 for the first cycle).
    """

    index: int
    first_frame: int
    last_frame: int
    handoff_first: int = -1
    handoff_last: int = -1


@dataclass(frozen=True)
class CheckpointDetections:
    """The measurement camera's detections of checkpoint-marker origins (Table II the paper's
    way: the marker is located from this camera's own image and the laser points near it).

    frame: (K,) 0-based frame indices. id: (K,) checkpoint index, ``section * A + marker`` into
    the checkpoint list (the ground truth's `checkpoint_points` (S, A, 3) flattened; a real
    survey numbers its surveyed markers the same way). px: (K, 2) distorted pixels of the
    marker's origin in the measurement camera (u, v; OpenCV, origin at the top-left pixel's
    centre). Sorted by frame, then id. Stored as the optional arrays ck_frame, ck_id, ck_px of
    the survey's frames.npz (`io.survey`).
    """

    frame: NDArray[np.int32]
    id: NDArray[np.int32]
    px: NDArray[np.float64]

    def __post_init__(self) -> None:
        k = np.shape(self.frame)[0] if np.ndim(self.frame) == 1 else -1
        if k < 0 or np.shape(self.id) != (k,) or np.shape(self.px) != (k, 2):
            raise TunnelgraphError(
                "CheckpointDetections: expected frame (K,), id (K,), px (K, 2), got "
                f"{np.shape(self.frame)}, {np.shape(self.id)}, {np.shape(self.px)}"
            )
        object.__setattr__(self, "frame", readonly(self.frame, np.int32))
        object.__setattr__(self, "id", readonly(self.id, np.int32))
        object.__setattr__(self, "px", readonly(self.px, np.float64))

    def __len__(self) -> int:
        return int(self.frame.shape[0])


@dataclass(frozen=True)
class MarkerDetections:
    """The measurement camera's detections of the survey's landmarks (the AR markers the
    registration camera also sees): frame (K,) 0-based indices, id (K,) marker ids, corners
    (K, 4, 2) distorted pixels of the measurement fisheye in ArUco order (TL, TR, BR, BL;
    OpenCV, origin at the top-left pixel's centre). Sorted by frame, then id. Stored as the
    optional arrays fm_frame, fm_id, fm_corners of the survey's frames.npz (`io.survey`)."""

    frame: NDArray[np.int32]
    id: NDArray[np.int32]
    corners: NDArray[np.float64]

    def __post_init__(self) -> None:
        k = np.shape(self.frame)[0] if np.ndim(self.frame) == 1 else -1
        if k < 0 or np.shape(self.id) != (k,) or np.shape(self.corners) != (k, 4, 2):
            raise TunnelgraphError(
                "MarkerDetections: expected frame (K,), id (K,), corners (K, 4, 2), got "
                f"{np.shape(self.frame)}, {np.shape(self.id)}, {np.shape(self.corners)}"
            )
        object.__setattr__(self, "frame", readonly(self.frame, np.int32))
        object.__setattr__(self, "id", readonly(self.id, np.int32))
        object.__setattr__(self, "corners", readonly(self.corners, np.float64))

    def __len__(self) -> int:
        return int(self.frame.shape[0])


@dataclass(frozen=True)
class Frames:
    """Per-frame arrays. Ragged pixel lists: frame i owns rows offsets[i]:offsets[i+1]."""

    time: F64
    cycle: I32
    section: I32
    handoff: B
    laser_on: B
    q_px: F32
    q_offsets: I64
    p_px: F32
    p_offsets: I64
    lm_frame: I32
    lm_id: I32
    lm_corners: F32
    p_points: F32 | None = None

    @property
    def n(self) -> int:
        return int(self.time.shape[0])

    def q_pixels(self, i: int) -> F32:
        """Registration-camera laser pixels (n, 2) of frame i."""
        return self.q_px[self.q_offsets[i] : self.q_offsets[i + 1]]

    def p_pixels(self, i: int) -> F32:
        """Measurement-camera laser pixels (n, 2) of frame i."""
        return self.p_px[self.p_offsets[i] : self.p_offsets[i + 1]]

    def to_arrays(self) -> dict[str, np.ndarray]:
        out = {k: v for k, v in self.__dict__.items() if v is not None}
        return out


@dataclass(frozen=True)
class Survey:
    """A loaded survey: manifest contents plus frame arrays (no ground truth)."""

    root: Path
    name: str
    fps: float
    measurement_camera: FisheyeCamera
    registration_camera: PinholeCamera
    laser: LaserPlane
    bTp: F64  # measurement UAV body (FRD) <- measurement camera
    bTq: F64  # registration UAV body (FRD) <- registration camera
    landmark_dictionary: str
    landmark_size: float
    cycles: tuple[CycleInfo, ...]
    frames: Frames
    telemetry: dict[str, Path] = field(default_factory=dict)
    telemetry_clock_offset_s: dict[str, float | None] = field(default_factory=dict)
    media: dict[str, Path] = field(default_factory=dict)  # camera frames (io/media.py)
    calibration_files: dict[str, Path] = field(default_factory=dict)
    checkpoints: CheckpointDetections | None = None  # measurement-camera checkpoint detections
    fisheye_markers: MarkerDetections | None = None  # measurement-camera landmark detections


@dataclass(frozen=True)
class Truth:
    """Simulator ground truth (world frame W, see docs). Solvers never read this."""

    wTp: F64  # (F, 4, 4) world <- measurement camera
    wTq: F64  # (F, 4, 4) world <- registration camera
    measurement_camera: FisheyeCamera
    registration_camera: PinholeCamera
    laser: LaserPlane
    landmark_ids: I32
    landmark_wTm: F64  # (L, 4, 4) world <- marker (z into the tunnel)
    landmark_corners: F64  # (L, 4, 3) world corners in ArUco order
    checkpoint_chainage: F64  # (K,)
    checkpoint_points: F64  # (K, 4, 3)
    profile_center: tuple[float, float]
    profile_rho: F64  # (n,) polar radius samples from theta = -pi
    alignment_radius: float | None
    alignment_grade: float
    bumps: F64  # (B, 5) chainage, angle rad, amplitude, sigma_axial, sigma_arc
    clock_offset_s: dict[str, float]
    tunnel_heading_rad: float
    # the residual errors drawn for this survey (simulator's `calibration_error.residual`;
    # the true laser's cone is here, `laser` is its plane): for diagnostics only
    residual_errors: dict[str, Any] = field(default_factory=dict)

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {k: getattr(self, k) for k in TRUTH_ARRAYS}


# --- front-end measurements -----------------------------------------------------------------------


class Gap(NamedTuple):
    """A hole in one stream: no message between `start_t` and `end_t` (boot-clock seconds)."""

    stream: str
    start_t: float
    end_t: float


@dataclass(frozen=True)
class LandmarkObservations:
    """Raw marker detections of the registration camera over a survey, sorted by frame then id.

    frame: (K,) int32 0-based frame indices. id: (K,) int32 marker ids.
    corners: (K, 4, 2) float64 distorted pixels in ArUco order (TL, TR, BR, BL).
    time: (K,) float64 frame times (s, camera clock).
    """

    frame: I32
    id: I32
    corners: Array
    time: Array

    def __post_init__(self) -> None:
        k = np.shape(self.frame)[0] if np.ndim(self.frame) == 1 else -1
        if (
            k < 0
            or np.shape(self.id) != (k,)
            or np.shape(self.corners) != (k, 4, 2)
            or np.shape(self.time) != (k,)
        ):
            raise TunnelgraphError(
                "LandmarkObservations: expected frame (K,), id (K,), corners (K, 4, 2) and "
                f"time (K,), got {np.shape(self.frame)}, {np.shape(self.id)}, "
                f"{np.shape(self.corners)}, {np.shape(self.time)}"
            )
        if not (np.all(np.isfinite(self.corners)) and np.all(np.isfinite(self.time))):
            raise TunnelgraphError("LandmarkObservations: corners and times must be finite")
        object.__setattr__(self, "frame", readonly(self.frame, np.int32))
        object.__setattr__(self, "id", readonly(self.id, np.int32))
        object.__setattr__(self, "corners", readonly(self.corners, np.float64))
        object.__setattr__(self, "time", readonly(self.time, np.float64))

    def __len__(self) -> int:
        return int(self.frame.shape[0])

    def between(self, first_frame: int, last_frame: int) -> LandmarkObservations:
        """The observations of frames first_frame..last_frame (inclusive)."""
        m = (self.frame >= first_frame) & (self.frame <= last_frame)
        return LandmarkObservations(self.frame[m], self.id[m], self.corners[m], self.time[m])

    def unique_corners(self, frame: int, marker_id: int) -> Array | None:
        """Corners (4, 2) px of `marker_id` in `frame`, or None if absent or seen twice.

        A marker reported twice in one frame (a duplicate print or a false decode) is
        ambiguous and treated as not seen.
        """
        idx = np.flatnonzero((self.frame == frame) & (self.id == marker_id))
        return self.corners[idx[0]] if idx.size == 1 else None


@dataclass(frozen=True, eq=False)
class RelativeMotionPriors:
    """Relative motion between consecutive camera frames i -> i+1 ((F-1,) pairs).

    Attributes:
        t_boot: (F,) boot-clock times of the frames (s).
        biTbj: (F-1, 4, 4) pose of body frame i+1 in body frame i: rotation ``nRb_i^T nRb_i+1``
            from ATTITUDE, translation ``nRb_i^T (p_i+1 - p_i)`` from LOCAL_POSITION_NED,
            expressed in body frame i (FRD, m). NaN where not valid.
        ciTcj: (F-1, 4, 4) the same motion of the camera: ``cTb biTbj bTc``. NaN where not valid.
        cov_b: (F-1, 6, 6) covariance of `biTbj` in GTSAM Pose3 tangent order [rotation (rad),
            translation (m)], right perturbation (see the module doc).
        cov_c: (F-1, 6, 6) covariance of `ciTcj` (``Ad(cTb) cov_b Ad(cTb)^T``).
        valid: (F-1,) False where a frame has no attitude or position, or a gap of either
            stream lies between the two frames.
    """

    t_boot: Array
    biTbj: Array
    ciTcj: Array
    cov_b: Array
    cov_c: Array
    valid: Mask


@dataclass(frozen=True, eq=False)
class GravityPriors:
    """Absolute roll and pitch (the direction of gravity) per camera frame ((F,)).

    Attributes:
        t_boot: (F,) boot-clock times (s).
        roll, pitch: (F,) ATTITUDE roll and pitch (rad) of body FRD in local NED; NaN where not
            valid.
        sigma: (F,) standard deviation of each angle (rad): interpolated white noise and the
            bias bound, ``sqrt(noise**2 * w + bias**2)``.
        down_b: (F, 3) unit vector of gravity (NED down) in the body frame,
            ``[-sin p, sin r cos p, cos r cos p]``; for ``gtsam.Pose3AttitudeFactor``.
        valid: (F,) attitude available (no gap, inside the log).
    """

    t_boot: Array
    roll: Array
    pitch: Array
    sigma: Array
    down_b: Array
    valid: Mask


@dataclass(frozen=True, eq=False)
class HeightPriors:
    """Height of the rangefinder (body origin) above the floor per camera frame ((F,)).

    Attributes:
        t_boot: (F,) boot-clock times (s).
        height_m: (F,) range x cos(roll) x cos(pitch) (m); NaN where not valid.
        sigma_m: (F,) standard deviation (m): interpolated range noise and the effect of the
            roll/pitch error.
        valid: (F,) reading in range, attitude available, no gap.
    """

    t_boot: Array
    height_m: Array
    sigma_m: Array
    valid: Mask


@dataclass(frozen=True, eq=False)
class TelemetryPriors:
    """All priors of one UAV, plus the stream gaps that overlap its frames.

    Attributes:
        relative, gravity, height: See the record types.
        gaps: Gaps (`stream_gaps`) overlapping the frames' boot-clock span.
        clock_offset: The offset used (s), ``t_boot = t_cam + offset``.
    """

    relative: RelativeMotionPriors
    gravity: GravityPriors
    height: HeightPriors
    gaps: tuple[Gap, ...]
    clock_offset: float


STATUS_CODES = (
    "ok",
    "too_few_points",
    "not_converged",
    "poor_fit",
    "ambiguous",
    "behind_camera",
    "no_laser",
    "jump",
)


@dataclass(frozen=True)
class FrontendResult:
    """Per-frame front-end outputs for a whole survey (arrays indexed by frame)."""

    p_y: NDArray[np.float32]  # (Np, 3) all cross-section points, ragged by p_offsets
    p_phi: NDArray[np.float32]
    p_offsets: NDArray[np.int64]
    qTp: Array  # (F, 4, 4)
    qTp_cov: Array  # (F, 6, 6) tangent (rot, trans) at qTp
    status: NDArray[np.int8]  # (F,) index into STATUS_CODES
    n_obs: NDArray[np.int32]
    n_inliers: NDArray[np.int32]
    rms_px: NDArray[np.float32]
    iterations: NDArray[np.int32]
    coverage: NDArray[np.float32]
    # (F, 6, 4) each registration's sensitivity to the fisheye's intrinsics
    # (`cameras.FISHEYE_PARAMETERS`; NaN where none): d xi / d c, tangent at qTp
    qTp_dcam: Array | None = None
    # (F, 6, 1) its sensitivity to the registration camera's radial distortion correction
    # kappa (`registration.ray_distortion_jacobian`; NaN where none)
    qTp_dqcam: Array | None = None
    # (F, 6) the tangent direction each registration left unobserved and held (roll about the
    # ring's axis, `registration.RegistrationResult.free`; zeros where none); its covariance
    # says so (sigma `free_sigma_deg` along it)
    qTp_free: Array | None = None

    @property
    def ok(self) -> NDArray[np.bool_]:
        return self.status == 0

    @property
    def held(self) -> NDArray[np.bool_]:
        """(F,) frames whose registration held a free direction (`qTp_free` not zero)."""
        if self.qTp_free is None:
            return np.zeros(self.status.shape[0], dtype=bool)
        return np.any(self.qTp_free != 0, axis=1)

    def section(self, i: int) -> NDArray[np.float32]:
        return self.p_y[self.p_offsets[i] : self.p_offsets[i + 1]]


@dataclass(frozen=True)
class DirectionWindow:
    """Travel directions d (eq. 8) in the first or last L metres of one cycle, in Q_c."""

    cycle: int
    side: str  # "begin" | "end"
    frames: NDArray[np.int64]  # (K, 2) frame indices of each ell-pair
    d: Array  # (K, 3) unit
    t: Array  # (K, 3) m
    inlier: NDArray[np.bool_]
    mean: Array  # (3,) unit, NaN when the window has too few pairs

    @property
    def angles(self) -> Array:
        """Angles (rad) between the inlier directions and their mean (Table I)."""
        if self.d.shape[0] == 0 or not np.all(np.isfinite(self.mean)):
            return np.zeros(0)
        return angles_to_mean(self.d[self.inlier], self.mean)


@dataclass(frozen=True)
class Measurements:
    """All front-end outputs of a survey (see datasets/README.md, 'Measurements')."""

    raw: FrontendResult  # registration on raw rays
    stab: FrontendResult | None  # registration on landmark-stabilised rays (eq. 5-7)
    stab_ok: NDArray[np.bool_]  # (F,) frame's rays were stabilised
    stab_s_r: Array  # (F,) eq. 6 (NaN where not stabilised)
    stab_t_r: Array  # (F, 2) eq. 7
    landmarks: LandmarkObservations
    lm_rays: Array  # (K, 2) marker-centre rays on z = 1
    directions: dict[str, tuple[DirectionWindow, ...]]  # "raw" / "stab"
    telemetry: dict[str, TelemetryPriors]
    clock_offset_source: dict[str, str]
    seconds: dict[str, float]


# --- back-end inputs ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Odometry:
    """Relative-motion priors between consecutive frames of one UAV (from the measurements)."""

    T: Array  # (F-1, 4, 4) camera frame i <- camera frame i+1 (i.e. ciTcj)
    cov: Array  # (F-1, 6, 6)
    valid: NDArray[np.bool_]


@dataclass(frozen=True)
class Gravity:
    """Direction of gravity (down) in one UAV's camera frame per frame, from roll/pitch."""

    down_c: Array  # (F, 3) unit
    valid: NDArray[np.bool_]  # (F,)


@dataclass(frozen=True)
class LandmarkRays:
    """Marker corner observations of the registration camera, undistorted to z = 1."""

    frame: NDArray[np.int64]  # (K,)
    id: NDArray[np.int64]  # (K,)
    corners: Array  # (K, 4, 2) normalised coordinates, ArUco order TL, TR, BR, BL
    size_m: float  # marker side (m), for the initial corner positions only
    sigma: float  # corner noise in normalised units (px / focal length)


@dataclass(frozen=True)
class MarkerBearings:
    """Marker corner observations of the measurement fisheye as unit bearings in its frame P
    (the survey's assumed camera: `io.survey`'s fm_* detections unprojected)."""

    frame: NDArray[np.int64]  # (K,)
    id: NDArray[np.int64]  # (K,)
    bearings: Array  # (K, 4, 3) unit vectors in P, ArUco order TL, TR, BR, BL
    sigma: float  # corner noise as an angle (rad): px / focal length
    dcam: Array | None = None  # (K, 4, 3, 4) d bearing / d the fisheye's intrinsics correction


@dataclass(frozen=True)
class SolveInput:
    """What the back-ends read from the front-end's measurements."""

    raw: FrontendResult
    stab: FrontendResult | None
    windows: dict[str, tuple[DirectionWindow, ...]]  # "raw" / "stab"
    cycles: tuple[CycleInfo, ...]
    handoff: NDArray[np.bool_] | None = None  # (F,) registration UAV moving
    odometry: dict[str, Odometry] = field(default_factory=dict)  # telemetry priors per UAV
    gravity: dict[str, Gravity] = field(default_factory=dict)
    landmarks: LandmarkRays | None = None
    checkpoint_frames: NDArray[np.int64] | None = None  # frames with a checkpoint detection
    # the survey's (assumed) fisheye and laser plane, which triangulated the sections: a
    # solution's fisheye correction re-triangulates them (`calibrated_sections`)
    camera: FisheyeCamera | None = None
    laser: LaserPlane | None = None
    fisheye_markers: MarkerBearings | None = None  # the landmarks in the measurement fisheye
    # the graph's prior mean of the fisheye correction (None = 0): a relinearised pass's
    # `camera` is the user's already corrected (`relinearize.py`)
    fisheye_prior: Array | None = None

    def registrations(self, variant: str) -> FrontendResult:
        """The raw or the landmark-stabilised registrations ("raw" / "stab")."""
        res = self.stab if variant == "stab" else self.raw
        if res is None:
            raise TunnelgraphError(
                "the measurements have no stabilised registrations (front-end ran with "
                "frontend.stabilization.enabled: false); set solve.sequential.stabilization: false"
            )
        return res


# --- back-end outputs -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Joint:
    """What happened at the joint between cycle `cycle - 1` and `cycle`."""

    cycle: int  # the later cycle c
    frames: tuple[int, int]  # (a, b): last usable section of c-1, first usable of c
    d_end: Array  # (3,) mean direction at the end of c-1, in Q_{c-1} (NaN if none)
    d_begin: Array  # (3,) mean direction at the beginning of c, in Q_c (NaN if none)
    rotation_deg: float  # angle of the eq. 9 correction applied (0 when not adjusted)
    axis: Array  # (3,) its axis in Q_{c-1} (zeros when not adjusted)
    translation_fix_m: Array  # (3,) the joint 3D-3D registration's correction, in Q_{c-1}
    adjusted: bool
    note: str = ""


@dataclass(frozen=True)
class LandmarkEstimate:
    """A solution's marker corners in Q_1 (m), for control points (`deliver/control.py`).

    ids: (M,) marker ids, ascending. corners: (M, 4, 3) corner positions in Q_1, ArUco order
    (TL, TR, BR, BL). covariances: (M, 4, 3, 3) marginal covariance of each corner (m^2, Q_1
    axes; graph with marginals only), None otherwise. source: "graph" (the solved corner
    variables) or "cycle_views" (the median of planar PnP over a marker's registration-camera
    views in the earliest cycle that sees it, mapped by that cycle's frame Q_1 <- Q_c;
    `deliver.control.landmarks_from_views`).
    """

    ids: IntArray
    corners: Array
    covariances: Array | None = None
    source: str = "graph"

    def __post_init__(self) -> None:
        m = int(np.shape(self.ids)[0]) if np.ndim(self.ids) == 1 else -1
        if m < 0 or np.shape(self.corners) != (m, 4, 3):
            raise TunnelgraphError(
                f"LandmarkEstimate: expected ids (M,) and corners (M, 4, 3), got "
                f"{np.shape(self.ids)}, {np.shape(self.corners)}"
            )
        if self.covariances is not None and np.shape(self.covariances) != (m, 4, 3, 3):
            raise TunnelgraphError(
                f"LandmarkEstimate: covariances: expected ({m}, 4, 3, 3), got "
                f"{np.shape(self.covariances)}"
            )
        object.__setattr__(self, "ids", readonly(self.ids, np.int64))
        object.__setattr__(self, "corners", readonly(self.corners, np.float64))
        if self.covariances is not None:
            object.__setattr__(self, "covariances", readonly(self.covariances, np.float64))


@dataclass(frozen=True)
class Solution:
    """Poses of a back-end: every usable section in Q_1, and the cycle frames."""

    method: str
    frames: IntArray  # (K,) frame indices that have a pose, ascending
    poses: Array  # (K, 4, 4) Q_1 <- P of those frames
    cycle_poses: Array  # (C, 4, 4) Q_1 <- Q_c
    joints: tuple[Joint, ...] = ()
    info: dict[str, object] = field(default_factory=dict)
    covariances: Array | None = None  # (K, 6, 6) marginals [rot rad, trans m], right perturb.
    calibration: Calibration | None = None  # the graph's estimated calibration
    landmarks: LandmarkEstimate | None = None  # marker corners in Q_1 (control points)


# solution.yaml's names of `Calibration.fisheye` (`cameras.FISHEYE_PARAMETERS` with units)
FISHEYE_KEYS = ("focal_rel", "cx_px", "cy_px", "k1")


@dataclass(frozen=True)
class Calibration:
    """A solution's estimated sensor calibration (graph; identity when its families are off).

    section_bias: (4, 4) the systematic pose error B of the triangulated section in P (e.g. a
    tilted laser plane): the registration saw the ring as p = s B^-1 p_true.
    section_scale: s, the ring's scale error (a fisheye focal-length error).
    odometry_scale: each UAV's optical-flow translation scale k ("measurement", "registration").
    fisheye: the correction dc of the measurement fisheye's intrinsics
    (`cameras.FISHEYE_PARAMETERS`: relative focal, cx px, cy px, k1), the survey's model plus
    dc being the estimate (`cameras.fisheye_with`).
    registration_focal: the registration camera's relative focal correction e (its focal
    length is the survey's times 1 + e): it saw every depth 1 / (1 + e) times the true one.
    registration_k1: the registration camera's radial distortion correction kappa on the
    normalised plane (it saw the true ray x at x (1 + kappa |x|^2), after the focal's scaling).
    """

    section_bias: Array = field(default_factory=lambda: np.eye(4))
    section_scale: float = 1.0
    odometry_scale: dict[str, float] = field(default_factory=dict)
    fisheye: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    registration_focal: float = 0.0
    registration_k1: float = 0.0

    @property
    def sections_unchanged(self) -> bool:
        """True when applying it leaves the cross-section points as they are."""
        return (
            self.section_scale == 1.0
            and np.array_equal(self.section_bias, np.eye(4))
            and not any(self.fisheye)
        )

    def to_dict(self) -> dict[str, Any]:
        """The calibration as written to solution.yaml."""
        from . import geometry as geo

        B = self.section_bias
        return {
            "section_bias": {
                "rotation_deg": [float(x) for x in np.degrees(geo.log_so3(B[:3, :3]))],
                "translation_m": [float(x) for x in B[:3, 3]],
            },
            "section_bias_pose": B.tolist(),
            "section_scale": float(self.section_scale),
            "odometry_scale": {u: float(k) for u, k in self.odometry_scale.items()},
            "fisheye_correction": dict(
                zip(FISHEYE_KEYS, (float(x) for x in self.fisheye), strict=True)
            ),
            "registration_focal_rel": float(self.registration_focal),
            "registration_k1": float(self.registration_k1),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Calibration | None:
        """The calibration of a solution.yaml document; None when it has none."""
        if "section_scale" not in d and "section_bias_pose" not in d:
            return None
        B = np.asarray(d.get("section_bias_pose", np.eye(4)), float)
        if B.shape != (4, 4) or not np.all(np.isfinite(B)):
            raise TunnelgraphError("section_bias_pose: expected a finite 4x4 matrix")
        k = d.get("odometry_scale") or {}
        fc = d.get("fisheye_correction") or {}
        if not isinstance(fc, dict) or set(fc) - set(FISHEYE_KEYS):
            raise TunnelgraphError(f"fisheye_correction: expected keys among {FISHEYE_KEYS}")
        fish = tuple(float(fc.get(n, 0.0)) for n in FISHEYE_KEYS)
        if not all(np.isfinite(fish)):
            raise TunnelgraphError("fisheye_correction: expected finite numbers")
        reg = []
        for key in ("registration_focal_rel", "registration_k1"):  # absent in older files
            e = d.get(key, 0.0)
            if isinstance(e, bool) or not isinstance(e, int | float) or not np.isfinite(e):
                raise TunnelgraphError(f"{key}: expected a finite number, got {e!r}")
            reg.append(float(e))
        return cls(
            B,
            float(d.get("section_scale", 1.0)),
            {str(u): float(v) for u, v in k.items()},
            cast(tuple[float, float, float, float], fish),
            *reg,
        )


@dataclass(frozen=True)
class MethodResult:
    """One method's outcome as the summary and the report use it (from a fresh solve, or read
    back from a result folder whose stage was reused).

    metrics: the metrics.json document (schema: docs/results.md), None without ground truth.
    cloud: (n, 3) subsampled merged cloud in Q_1 (m). pose_errors: per-section errors
    (chainage_m, lateral_mm, vertical_mm, axial_mm), None without ground truth. sigma_q1_mm:
    (K, 3) 1-sigma position along Q_1's x, y, z (mm), None without marginals.
    """

    name: str
    metrics: dict[str, Any] | None
    cloud: Array
    pose_errors: dict[str, Array] | None
    sigma_q1_mm: Array | None
    calibration: Calibration | None = None
    model_test: dict[str, dict[str, Any]] | None = None  # the graph's self-check per factor kind
