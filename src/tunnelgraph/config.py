"""Typed configuration: one pydantic model per stage, nested exactly like the YAML.

`load_config(path)` reads YAML (safe loader; repeated keys are errors), validates it (unknown keys
are errors)
and resolves relative paths against the config file's folder. Any problem becomes a
`ConfigError` whose one-line message names the file, the key path and what was expected.
Units: metres, seconds, degrees where a field name says `_deg`, radians nowhere in configs.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from .errors import ConfigError

Pos = Annotated[float, Field(gt=0)]
NonNeg = Annotated[float, Field(ge=0)]


class Model(BaseModel):
    """Base: unknown keys are errors, instances are immutable, floats are finite (NaN and
    infinity are refused wherever a number is asked for)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


# --- tunnel -------------------------------------------------------------------------------------


class ProfileConfig(Model):
    kind: Literal["horseshoe", "circular", "polyline"] = Field(
        "horseshoe",
        description="horseshoe: flat invert, vertical walls, semicircular crown; circular; "
        "polyline: a design section read from `path`",
    )
    width: Pos = Field(8.8, description="horseshoe: clear width (m)")
    height: Pos = Field(6.4, description="horseshoe: clear height above the invert (m)")
    diameter: Pos = Field(8.0, description="circular: inner diameter (m)")
    path: Path | None = Field(
        None, description="polyline: file of whitespace 'x y' lines in metres, '#' comments"
    )
    samples: int = Field(7200, ge=360, description="angular samples of the polar surface model")

    @model_validator(mode="after")
    def _check(self) -> ProfileConfig:
        if self.kind == "polyline" and self.path is None:
            raise ValueError("kind 'polyline' needs 'path'")
        if self.kind == "horseshoe" and self.height < self.width / 2:
            raise ValueError("horseshoe needs height >= width / 2")
        return self


class AlignmentConfig(Model):
    radius: float | None = Field(
        None, description="horizontal curve radius (m), positive turning left; null = straight"
    )
    grade: float = Field(0.0, ge=-0.2, le=0.2, description="vertical grade, rise per metre")

    @model_validator(mode="after")
    def _check(self) -> AlignmentConfig:
        if self.radius is not None and abs(self.radius) < 20.0:
            raise ValueError("|radius| must be at least 20 m")
        return self


class DeformationConfig(Model):
    chainage: float = Field(description="chainage of the bump centre (m)")
    angle_deg: float = Field(description="polar angle about the profile centre (deg, 90 = crown)")
    amplitude: float = Field(description="inward displacement of the lining (m); negative = out")
    sigma_axial: Pos = Field(0.5, description="Gaussian width along the tunnel (m)")
    sigma_arc: Pos = Field(0.5, description="Gaussian width along the lining (m)")


class TunnelConfig(Model):
    profile: ProfileConfig = Field(default_factory=ProfileConfig, description="cross-section")
    alignment: AlignmentConfig = Field(default_factory=AlignmentConfig, description="alignment")
    length: Pos = Field(30.0, description="surveyed length along the alignment (m)")
    deformations: list[DeformationConfig] = Field(
        default_factory=list, description="local bumps of the lining"
    )


# --- sensors ------------------------------------------------------------------------------------


class SectorConfig(Model):
    center_deg: float = Field(description="image azimuth of the sector centre (deg, 0 = +x)")
    width_deg: Pos = Field(description="angular width (deg)")


class MeasurementCameraConfig(Model):
    width: int = Field(2880, gt=0, description="image width (px)")
    height: int = Field(2880, gt=0, description="image height (px)")
    fov_deg: float = Field(235.0, gt=60, le=270, description="full field of view (deg)")
    k: tuple[float, float, float, float] = Field(
        (0.012, -0.0025, 0.0, 0.0), description="Kannala-Brandt coefficients k1..k4"
    )
    fx: float | None = Field(None, gt=0, description="focal (px); null = fit FOV to image circle")
    fps: Pos = Field(30.0, description="frame rate (Hz); both cameras run synchronously")
    pixel_noise_px: NonNeg = Field(0.3, description="laser centre noise (px, 1 sigma)")
    spurious_fraction: NonNeg = Field(0.01, description="spurious pixels per true laser pixel")
    body_occlusion: list[SectorConfig] = Field(
        default_factory=lambda: [
            SectorConfig(center_deg=a, width_deg=6.0) for a in (45.0, 135.0, 225.0, 315.0)
        ],
        description="image sectors hidden by the UAV's arms and legs",
    )
    lever_arm_m: tuple[float, float, float] = Field(
        (0.25, 0.0, 0.15), description="camera position in the UAV body frame FRD (m)"
    )


class OcclusionConfig(Model):
    arcs_per_frame: NonNeg = Field(0.3, description="mean number of occluded ring arcs per frame")
    min_deg: Pos = Field(3.0, description="shortest occluded arc (deg of ring)")
    max_deg: Pos = Field(20.0, description="longest occluded arc (deg of ring)")


class FaultConfig(Model):
    """Registration-camera faults on a fraction of frames (issue 16, item 9; off by default).

    On a faulty frame the registration camera sees (a) a second bright laser ring, as a
    reflection of the sheet on a wet lining or a stray second ring would draw it: the ring
    the laser would cast from an emitter displaced along its plane normal (and optionally
    across it), traced on the true lining; and (b) a large occluded arc of the true ring. The
    front-end's registration then runs on these pixels unchanged; whether it converges to the
    wrong ring is up to the estimator. Faulty frames come in bursts of `burst_frames`
    consecutive frames; each burst is faulty with probability `fraction` (seeded, drawn on
    their own stream: the other frames' pixels are those of the survey without faults). Only
    the pixel lists model faults, not the rendered frames."""

    fraction: float = Field(
        0.0, ge=0, le=1, description="probability that a burst of frames is faulty; 0 = off"
    )
    burst_frames: int = Field(1, ge=1, description="consecutive frames sharing one fault")
    ghost_axial_m: tuple[NonNeg, NonNeg] = Field(
        (0.1, 0.25),
        description="range of the second ring's emitter offset along the laser-plane normal "
        "(m; the sign drawn at random per burst)",
    )
    ghost_lateral_m: NonNeg = Field(
        0.0, description="largest offset of that emitter across the plane normal (m)"
    )
    ghost_visible: float = Field(
        1.0, ge=0, le=1, description="fraction of the second ring's samples that are lit"
    )
    occluded_deg: tuple[NonNeg, NonNeg] = Field(
        (180.0, 270.0),
        description="range of the one arc of the true ring hidden on a faulty frame (deg of "
        "ring; 0 = none)",
    )

    @model_validator(mode="after")
    def _check(self) -> FaultConfig:
        if self.ghost_axial_m[0] > self.ghost_axial_m[1]:
            raise ValueError("ghost_axial_m must be (min, max)")
        if self.occluded_deg[0] > self.occluded_deg[1] or self.occluded_deg[1] > 360:
            raise ValueError("occluded_deg must be (min, max) within 0-360")
        return self


class RegistrationCameraConfig(Model):
    width: int = Field(2720, gt=0, description="image width (px)")
    height: int = Field(1530, gt=0, description="image height (px)")
    hfov_deg: float = Field(80.0, gt=10, lt=170, description="horizontal field of view (deg)")
    dist: tuple[float, float, float, float, float] = Field(
        (-0.09, 0.07, 0.0, 0.0, 0.0), description="OpenCV distortion k1, k2, p1, p2, k3"
    )
    fx: float | None = Field(None, gt=0, description="focal (px); null = from hfov_deg")
    pixel_noise_px: NonNeg = Field(0.5, description="laser centre noise (px, 1 sigma)")
    spurious_fraction: NonNeg = Field(0.03, description="spurious pixels per true laser pixel")
    occlusion: OcclusionConfig = Field(default_factory=OcclusionConfig, description="occlusion")
    pitch_deg: float = Field(3.0, ge=-45, le=45, description="camera pitch up on its gimbal (deg)")
    faults: FaultConfig = Field(
        default_factory=FaultConfig,
        description="a second laser ring and large occlusions on a fraction of frames (off)",
    )


class BlinkConfig(Model):
    period_s: NonNeg = Field(10.0, description="blink period (s); 0 = laser always on")
    off_s: NonNeg = Field(0.2, description="time off per period (s)")


class LaserConfig(Model):
    offset_m: Pos = Field(
        0.45, description="distance of the laser plane ahead of the fisheye centre (m)"
    )
    points_per_ring: int = Field(720, ge=16, description="laser points extracted per ring")
    blink: BlinkConfig = Field(default_factory=BlinkConfig, description="laser blinking")


class FisheyeErrorConfig(Model):
    focal_rel: float = Field(0.001, description="relative error of the assumed focal length")
    k1: float = Field(0.0, description="error of the assumed k1")
    cx_px: float = Field(0.0, description="error of the assumed principal point x (px)")
    cy_px: float = Field(0.0, description="error of the assumed principal point y (px)")


class LaserErrorConfig(Model):
    offset_m: float = Field(0.001, description="error of the assumed laser-plane offset (m)")
    tilt_x_deg: float = Field(0.05, description="error of the assumed plane tilt about x (deg)")
    tilt_y_deg: float = Field(0.05, description="error of the assumed plane tilt about y (deg)")


class PinholeErrorConfig(Model):
    focal_rel: float = Field(0.0, description="relative error of the assumed focal length")
    k1: float = Field(0.0, description="error of the assumed k1")


class ResidualErrorConfig(Model):
    """Errors that a good calibration and real hardware still leave, drawn per survey from
    `seed` (each value ~ N(0, sigma^2), so every seed has its own hardware). Unlike
    `calibration_error` (fixed, user-set) they are not all inside the solver's calibration
    model: a conical laser sheet, a camera-to-body mounting error and frame-time jitter have
    no parameter there. Sources of each magnitude: README, "The simulator's defaults"."""

    enabled: bool = Field(True, description="draw the residual errors (off: all zero)")
    fisheye_edge_px: NonNeg = Field(
        1.0, description="1 sigma of the fisheye k1 error, as pixels of radius at 80 deg off-axis"
    )
    fisheye_principal_point_px: NonNeg = Field(
        0.5, description="1 sigma of the fisheye principal-point error per axis (px)"
    )
    registration_focal_rel: NonNeg = Field(
        0.002, description="1 sigma of the registration camera's relative focal error"
    )
    registration_edge_px: NonNeg = Field(
        1.0, description="1 sigma of the registration k1 error, as pixels at the image's side edge"
    )
    laser_cone_deg: NonNeg = Field(
        0.02, description="1 sigma of the laser sheet's cone angle (deviation from a plane, deg)"
    )
    mounting_deg: NonNeg = Field(
        0.1, description="1 sigma per axis of each camera's rotation error against its body (deg)"
    )
    mounting_m: NonNeg = Field(
        0.002, description="1 sigma per axis of each camera's position error on its body (m)"
    )
    frame_time_jitter_s: NonNeg = Field(
        0.001, description="1 sigma of each frame's true exposure time about its time stamp (s)"
    )


class CalibrationErrorConfig(Model):
    measurement: FisheyeErrorConfig = Field(default_factory=FisheyeErrorConfig)
    laser: LaserErrorConfig = Field(default_factory=LaserErrorConfig)
    registration: PinholeErrorConfig = Field(default_factory=PinholeErrorConfig)
    residual: ResidualErrorConfig = Field(
        default_factory=ResidualErrorConfig,
        description="residual errors drawn per survey (outside the solver's calibration model)",
    )


# --- motion -------------------------------------------------------------------------------------


class WanderConfig(Model):
    position_sigma_m: NonNeg = Field(0.03, description="position wander, stationary 1 sigma (m)")
    position_tau_s: Pos = Field(8.0, description="position wander time constant (s)")
    roll_pitch_sigma_deg: NonNeg = Field(0.5, description="roll/pitch wander 1 sigma (deg)")
    yaw_sigma_deg: NonNeg = Field(1.0, description="yaw wander 1 sigma (deg)")
    attitude_tau_s: Pos = Field(10.0, description="attitude wander time constant (s)")
    oscillation_m: NonNeg = Field(0.0, description="amplitude of a hover oscillation (m)")
    oscillation_period_s: Pos = Field(4.0, description="period of the hover oscillation (s)")


class MeasurementUavConfig(Model):
    height_m: Pos = Field(3.0, description="flight height above the invert (m)")
    lateral_m: float = Field(0.0, description="lateral offset, left positive (m)")
    wander: WanderConfig = Field(default_factory=WanderConfig, description="manual-flight wander")


class RegistrationUavConfig(Model):
    standoff_m: Pos = Field(
        7.0,
        description="hover distance behind the ring at the start of each cycle (m); absent or "
        "`auto` in a simulation config: where `tunnelgraph plan` sees the ring whole (7.8 m for "
        "the 8.8 m horseshoe at 80 deg HFOV, 3 deg pitch, 3.2 m up: its walls enter the image "
        "from about 5.5 m, its invert from 7.8 m)",
    )
    height_m: Pos = Field(3.2, description="hover height above the invert (m)")
    lateral_m: float = Field(0.0, description="lateral offset, left positive (m)")
    drift: WanderConfig = Field(
        default_factory=lambda: WanderConfig(
            position_sigma_m=0.03,
            position_tau_s=20.0,
            roll_pitch_sigma_deg=0.1,
            yaw_sigma_deg=0.15,
            attitude_tau_s=15.0,
            oscillation_m=0.01,
            oscillation_period_s=4.0,
        ),
        description="hover drift: mean-reverting random walk plus oscillation",
    )


class FlightConfig(Model):
    cycle_length_m: Pos = Field(
        6.0,
        description="distance flown per measurement cycle (m); absent or `auto` in a simulation "
        "config: the longest the plan's depth tolerance and landmarks allow (tunnelgraph plan)",
    )
    start_chainage_m: float = Field(0.0, description="ring chainage at the first frame (m)")
    mean_speed_mps: Pos = Field(0.1, description="mean speed of the measurement UAV (m/s)")
    handoff_s: Pos = Field(10.0, description="time the registration UAV takes to move up (s)")
    settle_s: NonNeg = Field(2.0, description="hover before and after each hand-off move (s)")
    measurement: MeasurementUavConfig = Field(default_factory=MeasurementUavConfig)
    registration: RegistrationUavConfig = Field(default_factory=RegistrationUavConfig)


# --- landmarks, checkpoints, telemetry ----------------------------------------------------------

ARUCO_SPECIAL = {
    "DICT_ARUCO_ORIGINAL": 1024,
    "DICT_ARUCO_MIP_36h12": 250,
    "DICT_APRILTAG_16h5": 30,
    "DICT_APRILTAG_25h9": 35,
    "DICT_APRILTAG_36h10": 2320,
    "DICT_APRILTAG_36h11": 587,
}


def aruco_dictionary_size(name: str) -> int | None:
    """Number of ids of an OpenCV ArUco dictionary from its name (DICT_4X4_50 -> 50), or None."""
    if name in ARUCO_SPECIAL:
        return ARUCO_SPECIAL[name]
    parts = name.split("_")
    if len(parts) == 3 and parts[0] == "DICT" and parts[1] in ("4X4", "5X5", "6X6", "7X7"):
        if parts[2] in ("50", "100", "250", "1000"):
            return int(parts[2])
    return None


class LandmarkConfig(Model):
    dictionary: str = Field("DICT_4X4_50", description="OpenCV ArUco dictionary name")
    size_m: Pos = Field(0.4, description="marker side length (m)")
    per_cycle: int = Field(2, ge=0, le=8, description="markers per cycle")
    ahead_m: Pos = Field(
        6.5,
        description="chainage ahead of each registration hover point (m); absent or `auto` in a "
        "simulation config: the middle of the places `tunnelgraph plan` finds seen from both "
        "hover points of a hand-off",
    )
    angles_deg: list[float] = Field(
        default_factory=lambda: [-15.0, 195.0],
        description="polar angles about the profile centre, cycled over the markers (deg); "
        "absent or `auto` in a simulation config: two wall angles seen from both hover points "
        "of a hand-off, farthest apart (tunnelgraph plan)",
    )
    corner_noise_px: NonNeg = Field(0.3, description="corner detection noise (px, 1 sigma)")
    min_side_px: Pos = Field(20.0, description="smallest detectable projected side (px)")
    detection_rate: float = Field(0.98, ge=0, le=1, description="probability of a detection")
    measurement_camera: bool = Field(
        True,
        description="the measurement fisheye detects the markers too (same rules and noise, "
        "its arm sectors left out): frames.npz fm_frame, fm_id, fm_corners",
    )

    @model_validator(mode="after")
    def _check(self) -> LandmarkConfig:
        if aruco_dictionary_size(self.dictionary) is None:
            raise ValueError(f"unknown ArUco dictionary {self.dictionary!r} (e.g. DICT_4X4_50)")
        return self


class CheckpointDetectionConfig(Model):
    """The measurement camera's detections of the checkpoint markers' origins (Table II the
    paper's way, `evaluation.metrics.paper_checkpoint_errors`)."""

    enabled: bool = Field(
        True,
        description="write the detections into the survey (frames.npz ck_frame / ck_id / ck_px)",
    )
    pixel_noise_px: NonNeg = Field(
        0.5,
        description="detection noise of a marker origin (px, 1 sigma, per image axis); ArUco "
        "corners refine to ~0.1-0.3 px on sharp targets, the origin (diagonals' intersection) "
        "averages four of them; 0.5 px allows for the compressed 4K fisheye video",
    )
    window_m: Pos = Field(
        0.05,
        description="detections are written for the frames whose laser plane passes within this "
        "distance of the marker (m): the frames an operator picks where the laser crosses it",
    )


class CheckpointConfig(Model):
    start_m: float = Field(0.0, description="chainage of the first checkpoint section (m)")
    spacing_m: Pos = Field(6.0, description="distance between checkpoint sections (m)")
    count: int | None = Field(None, ge=1, description="number of sections; null = fill length")
    angles_deg: list[float] = Field(
        default_factory=lambda: [-10.0, 45.0, 135.0, 190.0],
        description="polar angles of the markers in each section (deg)",
    )
    detection: CheckpointDetectionConfig = Field(
        default_factory=CheckpointDetectionConfig,
        description="the measurement camera's detections of the markers' origins",
    )


class ClockOffsetConfig(Model):
    measurement: float = Field(153.25, description="boot-clock time at camera time 0 (s)")
    registration: float = Field(87.7, description="boot-clock time at camera time 0 (s)")


class TelemetryConfig(Model):
    attitude_hz: Pos = Field(25.0, description="ATTITUDE rate (Hz)")
    position_hz: Pos = Field(10.0, description="LOCAL_POSITION_NED rate (Hz)")
    distance_hz: Pos = Field(10.0, description="DISTANCE_SENSOR rate (Hz)")
    system_time_hz: Pos = Field(2.0, description="SYSTEM_TIME rate (Hz)")
    heartbeat_hz: Pos = Field(1.0, description="HEARTBEAT rate (Hz)")
    clock_offset_s: ClockOffsetConfig = Field(default_factory=ClockOffsetConfig)
    boot_unix_s: float = Field(1.7e9, description="unix time of the autopilots' boot (s)")
    tunnel_heading_deg: float = Field(37.0, description="NED heading of the tunnel axis (deg)")
    yaw_drift_deg_per_min: NonNeg = Field(0.5, description="yaw bias random walk (deg/sqrt-min)")
    roll_pitch_noise_deg: NonNeg = Field(0.2, description="roll/pitch white noise (deg)")
    roll_pitch_bias_deg: NonNeg = Field(0.3, description="constant roll/pitch bias bound (deg)")
    flow_velocity_noise_mps: NonNeg = Field(0.02, description="optical-flow velocity noise (m/s)")
    flow_scale_error: NonNeg = Field(0.02, description="optical-flow scale error bound")
    range_noise_m: NonNeg = Field(0.01, description="rangefinder noise (m, 1 sigma)")
    range_max_m: Pos = Field(12.0, description="rangefinder maximum distance (m)")


class RenderConfig(Model):
    """Camera frames rendered from the true scene (`sim/render.py`); off by default."""

    enabled: bool = Field(False, description="also render both cameras' frames (media/)")
    format: Literal["video", "images"] = Field(
        "video", description="video chapters of `chapter_frames` frames, or JPEG images"
    )
    codec: Literal["mjpg", "mp4v"] = Field(
        "mjpg",
        description="video codec: Motion-JPEG .avi at jpeg_quality, or MPEG-4 part 2 .mp4 at "
        "OpenCV's fixed bitrate (blurs the markers' corners to ~1 px)",
    )
    jpeg_quality: int = Field(92, ge=10, le=100, description="JPEG quality (images, mjpg)")
    chapter_frames: int = Field(128, ge=16, description="frames per video chapter / work unit")
    registration_delay_s: float = Field(
        0.0, description="the registration camera starts recording this much later (s)"
    )
    exposure_s: NonNeg = Field(0.008, description="exposure time (s); the blink is integrated")
    ring_points: int = Field(1440, ge=64, description="ring samples drawn per frame")
    laser_peak_dn: Pos = Field(2500.0, description="line brightness at 1 m from the laser (DN)")
    line_thickness_m: Pos = Field(0.01, description="laser sheet thickness on the lining (m)")
    lining_albedo: Pos = Field(0.35, description="mean lining albedo")
    texture_contrast: NonNeg = Field(0.25, description="relative albedo variation")
    ambient_dn: NonNeg = Field(8.0, description="light without lamps (DN at albedo 1)")
    lamp_spacing_m: Pos = Field(10.0, description="lamps on alternate walls every ... (m)")
    lamp_angle_deg: float = Field(
        25.0, description="lamp polar angle about the profile centre on the left wall (deg)"
    )
    lamp_power: NonNeg = Field(2500.0, description="lamp light at 1 m (DN at albedo 1)")
    sign_spacing_m: NonNeg = Field(
        7.0, description="green exit signs on the walls every ... (m); 0 = none"
    )
    blur_px: NonNeg = Field(0.7, description="optical blur (px, Gaussian sigma)")
    read_noise_dn: NonNeg = Field(1.5, description="sensor read noise (DN)")
    shot_gain: NonNeg = Field(0.08, description="shot-noise variance per DN")
    grid_px: int = Field(24, ge=4, description="lining ray grid spacing (px)")


BYTES_PER_LASER_POINT = 80  # simulator and front-end peak, measured: 1.1 GB for the paper survey


def physical_memory_bytes() -> int:
    """The machine's physical memory (bytes); a large number where it cannot be read."""
    import os

    try:
        return int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return 2**50


def simulation_budget(sim: SimulationConfig) -> tuple[float, float]:
    """(frames, peak bytes) a simulation will need, estimated from the config alone (the
    timeline of `sim.simulate.plan_timeline`, two cameras' laser points per frame and, when
    rendering, three frames of each camera in memory)."""
    fl = sim.flight
    cycles = max(1.0, -(-sim.tunnel.length // fl.cycle_length_m))
    duration = cycles * 2 * fl.settle_s + sim.tunnel.length / fl.mean_speed_mps
    duration += (cycles - 1) * fl.handoff_s
    frames = duration * sim.measurement_camera.fps + 1
    nbytes = frames * sim.laser.points_per_ring * 2 * BYTES_PER_LASER_POINT
    if sim.render.enabled:
        for cam in (sim.measurement_camera, sim.registration_camera):
            nbytes += 3 * 4 * float(cam.width) * float(cam.height)
    return frames, nbytes


class SimulationConfig(Model):
    seed: int = Field(7, ge=0, description="seed of every random draw")
    tunnel: TunnelConfig = Field(default_factory=TunnelConfig)
    measurement_camera: MeasurementCameraConfig = Field(default_factory=MeasurementCameraConfig)
    registration_camera: RegistrationCameraConfig = Field(default_factory=RegistrationCameraConfig)
    laser: LaserConfig = Field(default_factory=LaserConfig)
    calibration_error: CalibrationErrorConfig = Field(default_factory=CalibrationErrorConfig)
    flight: FlightConfig = Field(default_factory=FlightConfig)
    landmarks: LandmarkConfig = Field(default_factory=LandmarkConfig)
    checkpoints: CheckpointConfig = Field(default_factory=CheckpointConfig)
    telemetry: TelemetryConfig = Field(default_factory=TelemetryConfig)
    render: RenderConfig = Field(default_factory=RenderConfig, description="rendered frames")
    workers: int = Field(2, ge=1, le=64, description="processes for ray casting (same bytes)")

    @model_validator(mode="before")
    @classmethod
    def _planned_flight(cls, data: Any, info: ValidationInfo) -> Any:
        """flight.registration.standoff_m, flight.cycle_length_m, landmarks.angles_deg and
        landmarks.ahead_m when absent or `auto`: the values `tunnelgraph plan` gives for this
        profile and camera (`plan.planned_flight`), resolved here so that every stage sees
        numbers (a resolved config holds them)."""
        if not isinstance(data, dict) or (info.context or {}).get("planning"):
            return data
        from .plan import planned_flight

        return planned_flight(data)

    @model_validator(mode="after")
    def _check(self) -> SimulationConfig:
        frames, nbytes = simulation_budget(self)
        ram = physical_memory_bytes()
        if nbytes > ram:
            raise ValueError(
                f"the survey asked for is too large for this machine: {frames:.3g} frames "
                f"x {self.laser.points_per_ring} laser points x 2 cameras need ~"
                f"{nbytes / 2**30:.3g} GiB, this machine has {ram / 2**30:.3g} GiB "
                "(keys: tunnel.length, flight.mean_speed_mps, flight.handoff_s, "
                "flight.settle_s, measurement_camera.fps, laser.points_per_ring"
                + (", measurement_camera.width/height" if self.render.enabled else "")
                + ")"
            )
        if self.registration_camera.faults.fraction > 0 and self.render.enabled:
            raise ValueError(
                "registration_camera.faults are simulated in the pixel lists only; switch "
                "render.enabled off or set faults.fraction to 0"
            )
        cycles = int(-(-self.tunnel.length // self.flight.cycle_length_m))
        need = cycles * self.landmarks.per_cycle
        have = aruco_dictionary_size(self.landmarks.dictionary) or 0
        if need > have:
            raise ValueError(
                f"landmarks.dictionary {self.landmarks.dictionary} has {have} ids but "
                f"{cycles} cycles x {self.landmarks.per_cycle} markers need {need}"
            )
        return self


# --- front-end ----------------------------------------------------------------------------------


class LightSectionConfig(Model):
    max_range_m: Pos = Field(30.0, description="reject triangulated points farther than this (m)")
    median_window: int = Field(15, ge=3, description="running-median window along the ring")
    max_radius_dev_m: Pos = Field(0.15, description="spurious-point test: deviation (m)")
    smooth_window: int = Field(9, ge=0, description="Savitzky-Golay window (points); 0 = off")


class RegistrationConfig(Model):
    method: Literal["data_to_model", "model_to_data"] = Field(
        "data_to_model",
        description="residuals: every ray to the projected section (default) "
        "or every section point to the observed curve (experimental)",
    )
    robust_scale_px: Pos = Field(3.0, description="Cauchy scale of the ray residuals (px)")
    max_iterations: int = Field(40, ge=1, description="Levenberg-Marquardt iterations per stage")
    tol: Pos = Field(1e-4, description="stop when the update's norm is below this (rad, m)")
    max_rays: int = Field(400, ge=20, description="rays used per frame (evenly subsampled)")
    min_points: int = Field(40, ge=6, description="fewer rays: flagged too_few_points")
    min_inlier_ratio: float = Field(0.4, ge=0, le=1, description="flag poor_fit below this")
    max_rms_px: Pos = Field(6.0, description="flag poor_fit above this inlier RMS (px)")
    max_rot_sigma_deg: Pos = Field(1.0, description="flag ambiguous above this sigma (deg)")
    max_trans_sigma_m: Pos = Field(0.5, description="flag ambiguous above this sigma (m)")
    min_coverage: float = Field(
        0.25, ge=0, le=1, description="flag ambiguous below this ring fraction matched by inliers"
    )
    shape_harmonics: int = Field(
        8, ge=1, le=40, description="the ring's smooth shape for the roll test: radius harmonics"
    )
    degenerate_sigma_deg: Pos = Field(
        0.3,
        description="roll about the ring's axis with a sigma above this from the ring's smooth "
        "shape (a circular lining): held and left to the back-end (deg)",
    )
    free_sigma_deg: Pos = Field(10.0, description="the sigma reported along a held roll (deg)")


class TrackingConfig(Model):
    chunk_frames: int = Field(512, ge=16, description="frames per parallel work unit")
    max_jump_m: Pos = Field(0.3, description="flag a pose moved more than this from the last")
    max_jump_deg: Pos = Field(5.0, description="flag a pose rotated more than this from the last")
    reinit_after: int = Field(
        15, ge=1, description="frames without a good pose before a global re-initialisation"
    )


class StabilizationConfig(Model):
    enabled: bool = Field(True, description="also register on landmark-stabilised rays")
    about: Literal["origin", "landmark", "centroid"] = Field(
        "origin",
        description="eq. 5 scale centre on the image plane: origin (the paper as written), "
        "landmark (L1's reference ray) or centroid (the two landmarks' reference centroid; "
        "with landmark, the exact inverse of an image shift plus scale)",
    )
    max_ref_delay: int = Field(
        0, ge=0, description="frames the landmark reference may lag section 1 (paper: 0)"
    )


class DirectionConfig(Model):
    ell_m: Pos = Field(0.1, description="distance between the paired sections (paper: 100 mm)")
    pair_distance: Literal["along_track", "euclidean"] = Field(
        "along_track",
        description="ell measured along the window's line of travel or as straight-line distance",
    )
    window_m: Pos = Field(1.0, description="window L on each side of a joint (paper: 1000 mm)")
    m_points: int = Field(1000, ge=10, description="data points M per section (paper: 1000)")
    n_points: int = Field(100, ge=10, description="GMM centroids N per section (paper: 100)")
    k: int = Field(3, ge=1, description="k-nearest-neighbour outlier removal (paper: 3)")
    max_angle_rad: Pos = Field(0.3, description="inlier angle to the neighbours' mean (paper)")
    w: float = Field(0.0, ge=0, lt=1, description="CPD uniform outlier weight")
    max_pairs_per_window: int = Field(100, ge=4, description="sections used per window (stride)")


class FrontendClockConfig(Model):
    measurement: float | None = Field(
        None, description="boot-clock time at camera time 0 (s); null: manifest, else estimated"
    )
    registration: float | None = Field(None, description="as above, registration UAV")
    search_s: tuple[float, float] | None = Field(
        None,
        description="offsets searched (s), t_boot = t_cam + offset; null: derived from the log's "
        "and the frames' time spans (every offset that puts the frames inside the log's attitude "
        "and position streams, widened by span_margin_s on each side)",
    )
    span_margin_s: float = Field(
        1.0,
        ge=0,
        description="slack (s) on each side of the derived window (search_s null): offsets that "
        "put up to this much of the frames outside the log are searched too",
    )

    @model_validator(mode="after")
    def _ordered(self) -> FrontendClockConfig:
        if self.search_s is not None and not self.search_s[1] > self.search_s[0]:
            raise ValueError(f"search_s: expected [lo, hi] with hi > lo, got {list(self.search_s)}")
        return self


class FrontendTelemetryConfig(Model):
    enabled: bool = Field(True, description="compute telemetry priors when logs exist")
    clock_offset_s: FrontendClockConfig = Field(default_factory=FrontendClockConfig)
    roll_pitch_noise_deg: NonNeg = Field(0.2, description="attitude white noise (deg)")
    roll_pitch_bias_deg: NonNeg = Field(0.3, description="attitude bias bound (deg)")
    yaw_drift_deg_per_min: NonNeg = Field(0.5, description="yaw random walk (deg/sqrt-min)")
    flow_velocity_noise_mps: NonNeg = Field(0.02, description="optical-flow velocity noise")
    flow_scale_error: NonNeg = Field(0.02, description="optical-flow scale error bound")
    range_noise_m: NonNeg = Field(0.01, description="rangefinder noise (m)")


class MediaConfig(Model):
    """Extraction from camera frames (surveys with `files.media`; `frontend/laserline.py`,
    `frontend/sync.py`)."""

    source: Literal["auto", "pixels", "media"] = Field(
        "auto", description="auto: the frames when the survey has media, else its pixel lists"
    )
    method: Literal["barycentre", "steger"] = Field(
        "barycentre", description="sub-pixel line centre across the line"
    )
    rays: int = Field(720, ge=32, description="line centres sought per ring (radial rays)")
    min_score_dn: Pos = Field(12.0, description="laser colour score G - max(R, B) threshold")
    min_area_px: int = Field(6, ge=1, description="smaller connected components are dropped")
    max_width_px: Pos = Field(
        12.0,
        description="parts wider than this are blobs, cut out (px; JPEG's half-resolution "
        "chroma widens the line's colour score: 8 px cut the near fisheye ring at 4K)",
    )
    blink_background_s: NonNeg = Field(
        0.0,
        description="subtract the colour score of the last laser-off frame at most this old "
        "(s; 0 = off): static green light cancels (for a hovering camera)",
    )
    marker_refine: Literal["edges", "subpix"] = Field(
        "edges",
        description="ArUco corners: from the four fitted edges (unbiased under blur) or "
        "OpenCV's cornerSubPix (pulls blurred small markers' corners inward, ~2 % of the size)",
    )
    marker_search: Literal["frame", "track"] = Field(
        "frame",
        description="ArUco markers: each frame alone, or also searched at 2x where a marker was "
        "seen in the last second and on the whole frame at 2x every 15 frames (the small, far "
        "views a single frame's detector misses; frontend/landmarks.py MarkerTracker)",
    )
    laser_on_fraction: float = Field(
        0.3, gt=0, lt=1, description="laser on when a frame has this fraction of the median count"
    )
    sync_search_s: tuple[float, float] = Field(
        (-4.0, 4.0), description="camera offsets searched (s); keep within half a blink period"
    )
    registration_offset_s: float | None = Field(
        None, description="registration camera clock minus measurement camera's; null = blink"
    )


class FrontendConfig(Model):
    lightsection: LightSectionConfig = Field(default_factory=LightSectionConfig)
    registration: RegistrationConfig = Field(default_factory=RegistrationConfig)
    tracking: TrackingConfig = Field(default_factory=TrackingConfig)
    stabilization: StabilizationConfig = Field(default_factory=StabilizationConfig)
    direction: DirectionConfig = Field(default_factory=DirectionConfig)
    telemetry: FrontendTelemetryConfig = Field(default_factory=FrontendTelemetryConfig)
    media: MediaConfig = Field(default_factory=MediaConfig)
    workers: int = Field(2, ge=1, le=64, description="processes for the per-frame work")
    executor: Literal["processes", "dask"] = Field(
        "processes",
        description="where the per-chunk work runs (same bytes either way): processes (a local "
        "process pool of `workers`) or dask (a Dask LocalCluster of `workers` processes, or the "
        "cluster of `scheduler`)",
    )
    scheduler: str | None = Field(
        None,
        pattern=r"^[a-z][a-z0-9+]*://\S+$",
        description="address of a running Dask scheduler, e.g. tcp://HOST:PORT (implies "
        "executor dask; its workers, not `workers`, do the work); null = none",
    )
    scheduler_timeout_s: float = Field(
        10.0, gt=0, description="seconds to try reaching `scheduler` before giving up"
    )


# --- back-ends and evaluation ---------------------------------------------------------------------


class SequentialConfig(Model):
    """The paper's sequential correction and its ablation switches."""

    stabilization: bool = Field(
        True, description="use the registrations on landmark-stabilised rays (eq. 5-7)"
    )
    pose_adjustment: bool = Field(
        True, description="rotate each cycle so the joint travel directions agree (eq. 9, 10)"
    )
    joint_translation: Literal["cpd", "none"] = Field(
        "cpd",
        description="translation fix after the rotation: 3D-3D registration of the two joint "
        "sections (paper) or none (keep the rotation about the Q_c origin)",
    )
    joint_direction: Literal["mean", "arc"] = Field(
        "mean",
        description="the travel direction each side of a joint is read as in eq. 9: the mean "
        "d_bar over the window of length L (paper), or arc: a least-squares constant-curvature "
        "fit (heading and pitch of the inlier d linear in the along-track position of each "
        "pair, from the sections' registrations) evaluated at the joint section, which removes "
        "the curve's turn kappa L between the two window means (backend/sequential.py)",
    )


class OutputConfig(Model):
    cloud: bool = Field(True, description="write the merged point cloud (PLY)")
    cloud_every: int = Field(1, ge=1, description="write every n-th cross-section to the cloud")
    las: bool = Field(True, description="also write the merged cloud as LAS 1.4 (laspy)")


class Family(Model):
    """A factor family of the graph: `enabled` switches it (ablation, `compare --ablation`)."""

    enabled: bool = Field(True, description="build this family's factors")


class RegistrationFamily(Family):
    """2D-3D registration factors between R(i) and X(i)."""

    sigma_scale: Pos = Field(
        3.0,
        description="scale of the front-end's registration sigmas (its Hessian covariance is "
        "2-3x optimistic, measured)",
    )


class OdometryFamily(Family):
    """Relative-motion factors from each UAV's autopilot log."""

    sigma_scale: Pos = Field(1.0, description="scale of the telemetry sigmas")


class HoverFamily(Family):
    """Random walk of the hovering registration camera."""

    sigma_m_per_sqrt_s: Pos = Field(0.01, description="its position sigma (m/sqrt(s))")
    sigma_deg_per_sqrt_s: Pos = Field(0.05, description="its rotation sigma (deg/sqrt(s))")


class HandoffFamily(Family):
    """The measurement camera holds still across each hand-off."""

    sigma_m: Pos = Field(0.03, description="its position sigma (hover wander, m)")
    sigma_deg: Pos = Field(0.5, description="its rotation sigma (deg)")


class GravityFamily(Family):
    """Same gravity direction in every cycle (roll/pitch), the reference taken from cycle 1's
    initial poses. On by default since the fisheye's intrinsics are refined (decided on the
    tuning set, seeds 7-9 of the paper config: worst axis 44 / 63 / 174 -> 33 / 54 / 44 mm);
    it is also what holds a circular ring's roll, which the registrations leave free. Out of
    sample on 8 m surveys it costs the other profiles 10-16 mm axial (README, "Out-of-sample
    evaluation")."""

    enabled: bool = Field(True, description="build this family's factors")
    sigma_deg: Pos = Field(
        0.1, description="tilt sigma of a whole cycle relative to cycle 1 (attitude-bias drift)"
    )
    every_s: Pos = Field(1.0, description="one gravity factor per this many seconds")
    reference: Literal["own", "shared"] = Field(
        "own",
        description="the down direction each UAV's attitude is held to: `own` = its own "
        "measured down through its initial poses in cycle 1 (the measurement UAV's through "
        "the chained registrations, so it inherits their cycle-1 pitch bias); `shared` = the "
        "registration UAV's for both (one gravity; the two autopilots' attitude biases are "
        "not modelled, so the measurement UAV's absolute tilt sigma is optimistic by them)",
    )


class SectionBiasFamily(Family):
    """The cross-section's systematic pose error (calibration)."""

    sigma_deg: Pos = Field(3.0, description="prior sigma of its rotation (deg)")
    sigma_m: Pos = Field(
        0.001, description="prior sigma of its translation (m; ~0 = rotation only)"
    )


class SectionScaleFamily(Family):
    """The cross-section's scale error (a fisheye focal error scales the ring, hence the
    registered depth); observable from the hand-off sections registered from two distances."""

    sigma: Pos = Field(0.05, description="prior sigma of that scale (fraction)")


class FisheyeFamily(Family):
    """The measurement fisheye's intrinsics refined with the survey (calibration): each
    registration moves by its front-end sensitivity to them (measurements' `qTp_dcam`), so
    the cross-section's non-rigid shape error (the grazing rays amplify a fraction of a pixel
    into percent of range) is estimated, not absorbed by the bias and scale. The priors are
    the accuracy of the camera's own calibration (what `tunnelgraph calibrate camera`
    reports); surveys without sensitivities hold it."""

    sigma_focal: Pos = Field(
        0.003, description="prior sigma of the relative focal length (fx and fy together)"
    )
    sigma_principal_px: Pos = Field(2.0, description="prior sigma of cx and cy (px)")
    sigma_k1: Pos = Field(0.003, description="prior sigma of the first distortion coefficient")

    def sigmas(self) -> tuple[float, float, float, float]:
        """The prior sigmas in `cameras.FISHEYE_PARAMETERS` order."""
        p = self.sigma_principal_px
        return (self.sigma_focal, p, p, self.sigma_k1)


class RegistrationFocalFamily(Family):
    """The registration camera's focal length refined with the survey (calibration): a focal
    error e scales every depth it measures by 1 / (1 + e) (the ring's registered distance and
    the markers' alike, so the survey's length along the tunnel); observable where the
    measurement fisheye measures the same markers (`fisheye_markers`). The prior is the
    accuracy of the camera's own calibration (what `tunnelgraph calibrate camera` reports;
    a factory calibration is good to ~0.5 %). On by default since session 33, decided on the
    tuning sets: worst axis 30 m paper config 20.8 / 20.9 / 37.2 -> 14.3 / 18.2 / 16.5 mm, 8 m
    straight protocol 10.5 / 12.8 / 30.6 -> 9.3 / 5.0 / 16.2 mm."""

    sigma: Pos = Field(
        0.005, description="prior sigma of the relative focal length (fx and fy together)"
    )


class RegistrationDistortionFamily(Family):
    """The registration camera's radial distortion refined with the survey (calibration): the
    k1 error kappa of its calibration on the normalised plane (a ray at radius r seen at
    r (1 + kappa r^2)), which bends the ring's registered depth with the ring's size in the
    image and the markers' corners with their place in it. Its variable shares the focal's
    (a Cal3Bundler instead of a Cal3f; `registration_focal`'s sigma stays the focal's; with
    that family off the focal is held). Needs the front-end's sensitivity of each
    registration to it (measurements' `qTp_dqcam`); surveys measured before it hold it."""

    enabled: bool = False
    sigma: Pos = Field(
        0.002,
        description="prior sigma of the k1 correction on the normalised plane (0.002: 1.9 px at "
        "the side edge of an 80 deg camera of 1621 px focal; a lab calibration's residual is "
        "of the order of a pixel there)",
    )


class OdometryScaleFamily(Family):
    """Each UAV's optical-flow (odometry translation) scale."""

    sigma: Pos = Field(0.05, description="prior sigma of those scales (fraction)")


class JointLinearityFamily(Family):
    """The paper's joint assumptions: within L of each joint the sections move with equal steps
    (a line, or a constant-curvature arc) and keep their rotation."""

    enabled: bool = Field(False, description="build this family's factors")
    mode: Literal["straight", "constant_curvature"] = Field(
        "straight",
        description="straight: one line, equal rotations; constant_curvature: equal relative "
        "motion per step (an arc), for curved alignments",
    )
    length_m: Pos = Field(1.0, description="L: window on each side of a joint")
    step_m: Pos = Field(0.25, description="spacing of the tied sections (m)")
    sigma_deg: Pos = Field(
        0.1, description="per step: rotation change (straight) / turn-rate change (curved)"
    )
    sigma_m: Pos = Field(0.005, description="per step: off the line (m)")
    axial_sigma_m: Pos = Field(0.02, description="per step: uneven advance along the line (m)")


class TravelFamily(Family):
    """Travel-direction factors: translation-only CPD (eq. 8) of neighbouring rings in their own
    frames, constraining only where one ring lands across the tunnel (rank-2 information;
    rotation and the axial advance left to the other factors); off by default: measured no gain
    on the paper survey at ~6 s of CPD."""

    enabled: bool = Field(False, description="build this family's factors")
    every: int = Field(30, ge=1, description="pair sections this many usable frames apart")
    sigma_m: Pos = Field(0.003, description="lateral sigma of one ring alignment (m)")
    points: int = Field(300, ge=20, description="ring points per section for the CPD")


class LandmarksFamily(Family):
    """Marker-corner projection factors (landmark rays) and the printed marker size."""

    every: int = Field(
        10,
        ge=1,
        description="use the marker observations of every n-th frame (of the survey: in the "
        "calibration stage's thinned graph, of every frame it has once its stride reaches n)",
    )
    size_sigma_m: Pos = Field(
        0.0005,
        description="tolerance of the printed marker size (sides, diagonals): the survey's "
        "metric scale once the odometry scales are free",
    )


class FisheyeMarkersFamily(Family):
    """The landmarks' corners seen by the measurement fisheye: a bearing factor from the section
    pose X(i) to each corner variable the registration camera's landmark factors hold, so the
    sections' position along the tunnel is tied to the markers directly (without it the
    registered depth scale rests on the measurement UAV's optical flow over the hand-offs). The
    bearings move with the fisheye's intrinsics correction (a custom factor in the calibration
    stage, corrected bearings after it). On by default, decided on the tuning sets by a rule
    written before the runs (mean worst axis falls on both, no seed more than 10 % worse):
    worst axis 30 m paper config seeds 7-9 32.7 / 54.3 / 44.4 -> 20.8 / 20.9 / 37.2 mm, 8 m
    protocol 19.8 / 63.2 / 32.0 -> 10.5 / 12.8 / 30.6 mm. Surveys without fisheye detections
    (rendered frames: no fisheye ArUco detection yet) build none."""

    enabled: bool = Field(True, description="build this family's factors")
    every: int = Field(
        10,
        ge=1,
        description="use the fisheye's marker observations of every n-th frame (the landmarks' "
        "thinning rule)",
    )


class RelinearizeConfig(Model):
    """Outer passes of the measurement fisheye's calibration (`relinearize.py`): the graph's
    fisheye correction enters its registrations to first order (each registration's
    sensitivity, computed by the front-end about the survey's camera), and on grazing rays
    that first order overshoots. Each pass re-runs the front-end's light-section and
    registrations through the survey's camera corrected so far (moved by `damping` times
    the last pass's correction) and solves the graph again, its fisheye prior still on the
    total correction, until a pass's correction is below `tolerance` of its sigma. On by
    default since session 36 (rule 10, decided on the tuning seeds 7-9, mean worst-axis
    checkpoint error: 8 m Maoliling 56.6 -> 16.5 mm, 8 m circle 20.9 -> 16.1, 8 m straight
    10.2 -> 9.9, 30 m paper config 16.4 -> 11.3; docs/generalization.md, "Session 35")."""

    passes: int = Field(
        2,
        ge=0,
        le=10,
        description="front-end passes after the first solve (0 = off); each costs one "
        "front-end run (light-section and registrations) and one graph solve (on the 30 m "
        "paper survey ~5 min per pass on 2 cores)",
    )
    damping: float = Field(
        0.5,
        gt=0,
        le=1,
        description="fraction of a pass's correction the next pass's camera takes (1 = the "
        "full Gauss-Newton step; measured on the tuning seed 9 of the Maoliling profile: the "
        "undamped steps overshoot 1.4-2.8x and oscillate)",
    )
    tolerance: Pos = Field(
        0.1,
        description="stop when every component of a pass's fisheye correction is below this "
        "many of its sigmas (the calibration stage's marginal; the prior's without one)",
    )


class CalibrationStageConfig(Model):
    """The calibration stage (section bias and scale, odometry scales): estimated first on a
    thinned graph with custom factors, then applied before the full-rate native solve."""

    stride: int = Field(
        30,
        ge=1,
        description="the calibration is estimated on every n-th frame (custom factors are slow)",
    )
    cycles: int = Field(
        5,
        ge=1,
        description="the calibration stage uses the survey's first n cycles (the calibration is "
        "constant; its custom factors cost superlinearly inside GTSAM, so the stage is bounded)",
    )
    propagate: bool = Field(
        True,
        description="add the calibration's uncertainty to every section's marginal: the "
        "stage's joint covariance of the calibration through the second stage's first-order "
        "sensitivity (backend/graph/propagate.py; one factorisation, one solve per direction "
        "of the calibration's covariance). On by default, decided on the tuning seeds 7-9 "
        "(tools/tune_noise.py --variants defaults propagate): NEES 391 / 843 / 1034 -> 79 / "
        "124 / 123, no axis's 3-sigma coverage lower on any seed, the poses unchanged",
    )
    relinearize: RelinearizeConfig = Field(
        default_factory=RelinearizeConfig,
        description="outer passes relinearising the fisheye calibration (off by default)",
    )


class NoiseModelConfig(Model):
    """The noise model estimated from the survey (`backend/graph/variance.py`): variance
    component estimation per factor kind, the configured sigmas only its starting values."""

    estimate: bool = Field(
        False,
        description="estimate every factor kind's variance factor from the survey's residuals "
        "(Förstner's iterative VCE) and re-solve until they settle",
    )
    iterations: int = Field(6, ge=1, le=50, description="at most this many re-solves")
    tolerance: Pos = Field(
        0.05, description="stop when no sigma multiplier changes by more than this fraction"
    )
    probes: int = Field(
        48, ge=4, le=1000, description="Hutchinson probes for the redundancy of each kind"
    )
    min_redundancy: Pos = Field(
        20.0, description="kinds with less redundancy keep their configured sigmas"
    )
    self_check: bool = Field(
        True,
        description="after every solve: the global model test per factor kind (chi^2 of the "
        "normalised residuals per redundancy) and data snooping for blunders, in "
        "solution.yaml and the log (~3 s on the paper survey)",
    )
    correlated: bool = Field(
        False,
        description="inflate each time-series kind's variance by (1 + rho) / (1 - rho) from "
        "its residuals' lag-1 autocorrelation rho (errors that drift slowly carry less "
        "information than the frame rate suggests)",
    )


GncKind = Literal[
    "registration",
    "landmark_corners",
    "travel",
    "odometry_measurement",
    "odometry_registration",
    "gravity",
]


class GncConfig(Model):
    """Graduated non-convexity (GTSAM's `GncLMOptimizer`, `solve.graph.robust.loss: gnc`):
    the factors of the `reject` kinds start as least squares and are turned, step by step,
    into a truncated loss that drops those whose cost exceeds the inlier threshold; every
    other factor is a known inlier (never down-weighted)."""

    loss: Literal["tls", "gm"] = Field(
        "tls", description="tls: truncated least squares; gm: Geman-McClure"
    )
    reject: list[GncKind] = Field(
        ["registration", "landmark_corners"],
        description="factor kinds GNC may down-weight (the front-end's per-frame measurements); "
        "priors, hover, hand-off and the rest are known inliers",
    )
    probability: float = Field(
        0.99,
        gt=0,
        lt=1,
        description="inlier cost threshold of a factor: the chi-square quantile of its "
        "dimension at this probability (whitened)",
    )
    max_iterations: int = Field(100, ge=1, description="GNC steps (each a full LM solve)")
    calibration_loss: Literal["huber", "cauchy", "none", "screened"] = Field(
        "screened",
        description="loss of the calibration stage, whose custom factors GncLMOptimizer cannot "
        "take (it clones every factor); screened (default, chosen on the tuning seeds 7-9 by "
        "tools/bench_robustness.py --tuning): Huber on the registrations that GNC keeps in the "
        "same thinned graph without the calibration variables (one more, native, GNC solve); "
        "cauchy: the most outlier-tolerant of the M-estimators",
    )


class RobustConfig(Model):
    loss: Literal["huber", "cauchy", "gnc", "none"] = Field(
        "huber",
        description="robust loss of the measurement factors; gnc: graduated non-convexity "
        "(`gnc`), least squares inside",
    )
    k: Pos = Field(1.345, description="huber/cauchy: robust loss threshold (whitened units)")
    gnc: GncConfig = Field(default_factory=GncConfig, description="loss gnc: its settings")


class IncrementalConfig(Model):
    """Live mode (`solve --method graph --incremental`, `backend/graph/incremental.py`): iSAM2
    one cycle at a time."""

    relinearize_rotation: Pos = Field(
        1e-3,
        description="iSAM2 relinearises a pose whose Gauss-Newton step turns it by more than "
        "this (rad, per tangent component; checked at every update, relinearizeSkip 1)",
    )
    relinearize_translation: Pos = Field(
        3e-4,
        description="... or moves it (or a marker corner) by more than this (m, per component). "
        "Chosen on the paper survey (seed 7), 4 updates per cycle: 1e-3 rad / 3e-4 m: max 1.4 s "
        "per cycle, iSAM2's final cost 3.6e-4 above the optimum; 1e-3 / 1e-3: 3e-3 above; "
        "3e-4 / 1e-4: 2e-4 above, but max 2.0-2.4 s per cycle",
    )
    updates: int = Field(
        4,
        ge=1,
        description="most iSAM2 update() calls per cycle: the first adds the cycle's factors, "
        "the others relinearise and step again until one relinearises no variable (on the "
        "paper survey every cycle uses them all)",
    )
    final_pass: bool = Field(
        True,
        description="after the last cycle, the batch optimiser (`optimizer`) on the whole graph "
        "from iSAM2's estimate: the final result is the batch one; false: iSAM2's own",
    )


class GraphConfig(Model):
    """The joint factor graph: one model per factor family (`enabled` plus its sigmas), in the
    order the graph builds them (`backend/graph/families.py`)."""

    registration: RegistrationFamily = Field(default_factory=RegistrationFamily)
    telemetry_odometry: OdometryFamily = Field(default_factory=OdometryFamily)
    hover: HoverFamily = Field(default_factory=HoverFamily)
    handoff: HandoffFamily = Field(default_factory=HandoffFamily)
    gravity: GravityFamily = Field(default_factory=GravityFamily)
    section_bias: SectionBiasFamily = Field(default_factory=SectionBiasFamily)
    section_scale: SectionScaleFamily = Field(default_factory=SectionScaleFamily)
    fisheye: FisheyeFamily = Field(default_factory=FisheyeFamily)
    registration_focal: RegistrationFocalFamily = Field(default_factory=RegistrationFocalFamily)
    registration_distortion: RegistrationDistortionFamily = Field(
        default_factory=RegistrationDistortionFamily
    )
    odometry_scale: OdometryScaleFamily = Field(default_factory=OdometryScaleFamily)
    joint_linearity: JointLinearityFamily = Field(default_factory=JointLinearityFamily)
    travel: TravelFamily = Field(default_factory=TravelFamily)
    landmarks: LandmarksFamily = Field(default_factory=LandmarksFamily)
    fisheye_markers: FisheyeMarkersFamily = Field(default_factory=FisheyeMarkersFamily)
    calibration: CalibrationStageConfig = Field(default_factory=CalibrationStageConfig)
    robust: RobustConfig = Field(default_factory=RobustConfig)
    noise: NoiseModelConfig = Field(default_factory=NoiseModelConfig)
    frame_stride: int = Field(1, ge=1, description="solve every n-th usable frame")
    keyframe_every: int = Field(
        1,
        ge=1,
        description="keyframes (backend/graph/recover.py): the global graph holds every n-th "
        "solved frame (and each cycle's first and last); every other section is recovered "
        "after it from its registration, odometry, hover and hand-off factors with the "
        "keyframes held fixed, so no section is lost (1 = every section in the global graph). "
        "10 (the landmark family's step) passed rule R41-1 on the tuning seeds 8 and 9 (every "
        "axis within 1 mm of full rate, NEES lower; docs/bench_s41/keyframes.md); not the "
        "default yet: the robust loss gnc does not reach the recovered sections",
    )
    max_iterations: int = Field(
        100, ge=1, description="optimiser iterations (Gauss-Newton and its LM fallback together)"
    )
    relative_tolerance: Pos = Field(
        1e-4,
        description="stop on this relative error decrease (1e-4: final cost within 0.01 % of "
        "1e-6's on the paper survey, in 7 instead of 11 iterations)",
    )
    optimizer: Literal["lm", "gauss_newton"] = Field(
        "lm",
        description="lm: Levenberg-Marquardt; gauss_newton: undamped steps driven one at a "
        "time, falling back to LM from the last good values when a step raises the error or "
        "the linear system is indeterminant (robust.loss gnc always runs GTSAM's GncLM)",
    )
    init: Literal["chain", "chunked"] = Field(
        "chunked",
        description="initial values: chain = the registrations chained cycle to cycle (eq. 1, "
        "3; the joints' rotation error accumulates along the survey); chunked = each run of "
        "`chunk_cycles` cycles solved alone from the chained values and attached rigidly to "
        "the previous run at their shared cycle (backend/graph/chunked.py; the same as chain "
        "up to `chunk_cycles` cycles; 300 m tiled: 3 instead of 24 LM iterations)",
    )
    chunk_cycles: int = Field(
        5,
        ge=2,
        description="cycles per chunk of init: chunked (consecutive chunks share one cycle; "
        "5 = the paper survey's length, whose chained solve converges in 7 iterations)",
    )
    chunk_tolerance: Pos = Field(
        1e-2,
        description="a chunk's solve stops on this relative error decrease (init: chunked; "
        "only initial values: the global pass then converges to `relative_tolerance`)",
    )
    marginals: Literal["all", "keyframes", "checkpoints", "none"] = Field(
        "all",
        description="marginal covariances computed: all = every section; keyframes = every "
        "`marginals_every`-th section of each cycle plus its first and last; checkpoints = "
        "the sections in which a checkpoint marker was detected; none = no marginals (no "
        "sigma is written). The sections left out get NaN covariances; the marker corners' "
        "marginals come with every mode but none (true / false: all / none)",
    )
    marginals_every: int = Field(
        10, ge=1, description="section step of marginals: keyframes (sections ~3 mm apart)"
    )
    incremental: IncrementalConfig = Field(
        default_factory=IncrementalConfig,
        description="live mode (solve --incremental): iSAM2 one cycle at a time",
    )

    @field_validator("marginals", mode="before")
    @classmethod
    def _marginals_bool(cls, v: Any) -> Any:
        if isinstance(v, bool):  # the former switch: true = every section, false = none
            return "all" if v else "none"
        return v

    @model_validator(mode="after")
    def _check(self) -> GraphConfig:
        if self.robust.loss == "gnc" and self.joint_linearity.enabled:
            raise ValueError(
                "robust.loss gnc cannot take joint_linearity's custom factors (GncLMOptimizer "
                "clones every factor); switch one of them off"
            )
        return self

    def toggled(self, family: str, enabled: bool) -> GraphConfig:
        """This config with one family switched on or off."""
        fam = getattr(self, family)
        if not isinstance(fam, Family):
            raise ValueError(f"{family!r} is not a factor family of solve.graph")
        return self.model_copy(update={family: fam.model_copy(update={"enabled": enabled})})

    @property
    def calibrating(self) -> bool:
        """Whether any calibration family (section bias, section scale, fisheye intrinsics,
        registration focal length and distortion, odometry scale) is on."""
        return (
            self.section_bias.enabled
            or self.section_scale.enabled
            or self.fisheye.enabled
            or self.registration_focal.enabled
            or self.registration_distortion.enabled
            or self.odometry_scale.enabled
        )


class SolveConfig(Model):
    methods: list[Literal["none", "sequential", "graph"]] = Field(
        ["none", "sequential", "graph"], min_length=1, description="methods `run` solves with"
    )
    sequential: SequentialConfig = Field(default_factory=SequentialConfig)
    graph: GraphConfig = Field(default_factory=GraphConfig)
    output: OutputConfig = Field(default_factory=OutputConfig)


class EvaluationConfig(Model):
    relative_length_m: Pos = Field(
        6.0, description="chainage distance of the relative pose error (one cycle, m)"
    )
    max_checkpoint_distance_m: Pos = Field(
        0.05, description="flag a checkpoint whose nearest estimated ring plane is farther (m)"
    )
    cloud_points: int = Field(
        200_000, ge=1000, description="merged-cloud points sampled for the surface distance"
    )


# --- deliverables -------------------------------------------------------------------------------


class DesignConfig(Model):
    """What the tunnel's design says (drawings a tunnel owner has)."""

    profile: ProfileConfig | None = Field(
        None,
        description="design cross-section; null: the simulated tunnel's profile when the "
        "config simulates (its owner's drawings), else none (no deformation analysis)",
    )
    radius: float | Literal["fitted", "straight"] = Field(
        "fitted",
        description="design horizontal radius (m, positive turning left), 'straight', or "
        "'fitted' to the cloud",
    )
    grade: float | Literal["fitted"] = Field(
        "fitted", description="design vertical grade (rise per metre) or 'fitted' to the cloud"
    )
    start_chainage_m: float = Field(
        0.0, description="design chainage of the first solved section (m)"
    )

    @model_validator(mode="after")
    def _check(self) -> DesignConfig:
        if not isinstance(self.radius, str) and abs(self.radius) < 20.0:
            raise ValueError("|radius| must be at least 20 m")
        if not isinstance(self.grade, str) and abs(self.grade) > 0.2:
            raise ValueError("|grade| must be at most 0.2")
        return self


class ControlConfig(Model):
    """Surveyed marker coordinates: a Helmert transformation from Q_1 into their system."""

    path: Path | None = Field(
        None,
        description="control-point CSV `id,corner,x,y,z,sigma_m` (corner 0-3 or c; m); "
        "null = no georeferencing",
    )
    crs: str | None = Field(
        None,
        description="EPSG code of the control points' system (e.g. EPSG:25832, a projected "
        "CRS in metres), written into the LAS/E57; null = a local engineering CRS",
    )
    fixed_scale: bool = Field(
        False, description="6-parameter rigid fit (scale 1) instead of the 7-parameter Helmert"
    )
    alpha: float = Field(
        0.001, gt=0, lt=0.5, description="significance of the data snooping of the residuals"
    )


class DeformationAnalysisConfig(Model):
    """The lining against the design profile (deliver/deformation.py)."""

    enabled: bool = Field(True, description="analyse when a design profile is known")
    methods: list[Literal["none", "sequential", "graph"]] = Field(
        ["graph"], description="methods whose cloud is analysed (each takes ~20 s per 30 m)"
    )
    cell_m: Pos = Field(0.1, description="developed map: cell length along the chainage (m)")
    cell_deg: Pos = Field(1.0, description="developed map: cell width in polar angle (deg)")
    ring_shift: bool = Field(
        True, description="remove each ring's rigid shift (the survey's pose error) first"
    )
    systematic_m: NonNeg = Field(
        20.0,
        description="remove what persists along this chainage window at each angle (front-end "
        "corner rounding, calibration shape errors); 0 = keep",
    )
    background_m: Pos = Field(
        3.0, description="window of the smooth background removed before detection (m)"
    )
    threshold_mm: Pos = Field(10.0, description="detection threshold on the local map (mm)")
    min_area_m2: Pos = Field(0.2, description="smallest detected region (m^2)")
    fit_window_m: Pos = Field(1.5, description="half-size of a detection's Gaussian fit (m)")
    tolerance_mm: Pos = Field(
        50.0, description="clearance tolerance: intrusion beyond the design listed (mm)"
    )
    station_every_m: Pos = Field(1.0, description="convergence/ovality stations every (m)")
    station_half_width_m: Pos = Field(0.05, description="half-width of a station's slab (m)")
    chords_deg: list[tuple[float, float]] = Field(
        [(0.0, 180.0), (45.0, 135.0), (-90.0, 90.0)],
        description="convergence chords between polar angles about the profile centre (deg)",
    )


class SectionsConfig(Model):
    """Cross-sections `run` writes (also `tunnelgraph sections`)."""

    at: list[float] = Field(default_factory=list, description="chainages (m)")
    every_m: Pos | None = Field(None, description="or one every this many metres")
    half_width_m: Pos = Field(0.05, description="slab half-width along the chainage (m)")


class DeliverConfig(Model):
    """What tunnel engineers take away: frames, exports, control, deformation, sections."""

    frame: Literal["tunnel", "q1"] = Field(
        "tunnel",
        description="exports' coordinates: 'tunnel' (chainage frame, z up; or the control "
        "points' system) or 'q1' (the solver's frame, the first registration camera)",
    )
    e57: bool = Field(True, description="also write the merged cloud as E57")
    design: DesignConfig = Field(default_factory=DesignConfig)
    control: ControlConfig = Field(default_factory=ControlConfig)
    deformation: DeformationAnalysisConfig = Field(default_factory=DeformationAnalysisConfig)
    sections: SectionsConfig = Field(default_factory=SectionsConfig)


class Config(Model):
    """A tunnelgraph config file. Later stages add their sections here."""

    frontend: FrontendConfig = Field(default_factory=FrontendConfig, description="front-end")
    solve: SolveConfig = Field(default_factory=SolveConfig, description="back-ends")
    evaluation: EvaluationConfig = Field(
        default_factory=EvaluationConfig, description="evaluation against ground truth"
    )
    deliver: DeliverConfig = Field(
        default_factory=DeliverConfig, description="deliverables of every solve"
    )

    simulation: SimulationConfig = Field(
        default_factory=SimulationConfig, description="the simulated survey"
    )
    survey: Path | None = Field(
        None, description="an existing survey folder to process instead of simulating"
    )


# --- loading ------------------------------------------------------------------------------------


def _fmt_loc(loc: tuple[Any, ...]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "(top level)"


def format_validation_error(source: str, exc: ValidationError) -> str:
    """One line: `source: key.path: message (got value)` plus a count of further errors."""
    errs = exc.errors(include_url=False)
    e = errs[0]
    loc = _fmt_loc(tuple(p for p in e["loc"] if not str(p).startswith("function-")))
    msg = e["msg"].removeprefix("Value error, ")
    if e["type"] == "extra_forbidden":
        msg = "unknown key (check the spelling; `tunnelgraph dump-config` lists every key)"
    got = e.get("input")
    got_txt = (
        ""
        if e["type"] in ("missing", "extra_forbidden") or isinstance(got, dict)
        else (f" (got {got!r})")
    )
    more = (
        f" (and {len(errs) - 1} more error{'s' if len(errs) > 2 else ''})" if len(errs) > 1 else ""
    )
    return f"{source}: {loc}: {msg}{got_txt}{more}"


def _resolve_paths(data: Any, base: Path) -> Any:
    """Resolve the config's relative path fields against `base` (the config file's folder)."""
    if isinstance(data, dict):
        out = {}
        for k, v in data.items():
            if k in ("path", "survey") and isinstance(v, str) and not Path(v).is_absolute():
                out[k] = str((base / v).resolve())
            else:
                out[k] = _resolve_paths(v, base)
        return out
    if isinstance(data, list):
        return [_resolve_paths(v, base) for v in data]
    return data


def parse_config(data: Any, source: str = "<config>", base: Path | None = None) -> Config:
    """Validate a parsed YAML mapping into a `Config`; relative paths resolve against `base`."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(
            f"{source}: (top level): expected a mapping of keys, got {type(data).__name__}"
        )
    if base is not None:
        data = _resolve_paths(data, base)
    try:
        return Config.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(source, exc)) from None


def load_config(path: str | Path) -> Config:
    """Read and validate a YAML config file; raises ConfigError with a one-line message."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read config file ({exc})") from None
    from .io.yamlfile import DuplicateKeyError, load_yaml, yaml_error_text  # keeps io unloaded

    try:
        data = load_yaml(text)
    except DuplicateKeyError as exc:
        raise ConfigError(f"{path}: {yaml_error_text(exc)}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({yaml_error_text(exc)})") from None
    return parse_config(data, source=str(path), base=path.parent.resolve())


def config_to_yaml(config: BaseModel) -> str:
    """The resolved config (defaults filled in) as YAML text, in declaration order."""
    data = config.model_dump(mode="json")
    return yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=100)


# --- survey init (`tunnelgraph survey init`, survey_init/) ----------------------------------------


class SurveyInitConfig(Model):
    """Building a survey folder from two cameras' recordings: the per-frame signals read from
    the frames (`survey_init/signals.py`) and the automatic segmentation into cycles, sections
    and hand-offs (`survey_init/segment.py`). Defaults chosen on the tiny rendered survey
    (configs/sim/tiny_rendered.yaml) with the tuning seeds 7, 8, 9."""

    laser_min_score_dn: Pos = Field(
        12.0, description="a pixel is laser when its colour score G - max(R, B) reaches this (DN)"
    )
    laser_on_fraction: float = Field(
        0.6,
        gt=0,
        lt=1,
        description="laser on in a frame with at least this fraction of the running median "
        "laser pixel count (tuning seeds: off frames hold 0.15 (measurement camera) and 0.28 "
        "(registration camera) of the lit count)",
    )
    blink_window_s: Pos = Field(
        2.0, description="window of that running median (s); keep above twice the blink's off time"
    )
    sync_search_s: tuple[float, float] | None = Field(
        None,
        description="registration-camera clock offsets searched in the blink sync (s); null: "
        "+-0.45 of the blink period measured in the measurement camera (a periodic blink is "
        "ambiguous beyond half a period)",
    )
    thumbnail_px: int = Field(
        8, ge=1, description="frames are averaged over blocks of this many pixels per side"
    )
    motion_lag_s: Pos = Field(
        0.2,
        description="image motion of frame i: mean absolute difference of the red and blue "
        "channels' thumbnails of frames i - lag/2 and i + lag/2 (DN; the green laser left out)",
    )
    smooth_s: Pos = Field(
        0.3, description="running median of each motion signal over this window (s)"
    )
    core_fraction: float = Field(
        0.4,
        gt=0,
        lt=1,
        description="a registration UAV move is where its motion signal exceeds the still "
        "level (median) by this fraction of its range (still level to 99.5th percentile)",
    )
    edge_fraction: float = Field(
        0.05,
        gt=0,
        lt=1,
        description="each move extends to where its motion falls below the still level plus "
        "this fraction of the range: the hand-off's boundaries (0.02-0.15 on the tuning seeds: "
        "max error 4-9 frames, lower is closer; 0.05 keeps a margin over the still level's "
        "noise)",
    )
    walk_to_foot: bool = Field(
        True,
        description="then walk each boundary on outwards while the signal keeps falling and "
        "stays above the still level plus 2 robust standard deviations (the foot of the move's "
        "slope; a slow start is otherwise cut by edge_fraction of its duration)",
    )
    min_contrast: Pos = Field(
        8.0,
        description="no move at all when the signal's range is below this many robust "
        "standard deviations (1.4826 MAD) of the signal",
    )
    min_handoff_s: Pos = Field(0.5, description="shorter moves are not hand-offs (s)")
    merge_gap_s: NonNeg = Field(0.5, description="moves closer than this are one (s)")
    still_fraction: float = Field(
        0.3,
        gt=0,
        lt=1,
        description="the measurement UAV holds still through a hand-off when its motion's "
        "median there is below its 5th percentile plus this fraction of the 5th-95th range",
    )
    telemetry_motion: bool = Field(
        True,
        description="with a flight log, segment on its horizontal speed (aligned to the frames "
        "by correlation with the image motion) instead of the image motion",
    )
