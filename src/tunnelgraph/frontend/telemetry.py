"""Autopilot telemetry for the factor graph: resampling, clock alignment and priors (no IO).

Input is a `TelemetryLog` (from ``io.flightlog.read_flight_log``: a MAVLink ``.tlog``, an
ArduPilot DataFlash ``.bin`` or a PX4 ULog ``.ulg``);
output are frozen records of arrays at the camera frame times.

Frames and clocks
-----------------
* ``n``: the autopilot's local NED frame (x north, y east, z down, m). Its yaw drifts: the
  autopilot's heading is a random walk away from true north (``yaw_drift_deg_per_min``).
* ``b``: the UAV body frame FRD (x forward, y right, z down). ``nRb`` comes from the ATTITUDE
  roll, pitch, yaw (ZYX Euler, ``geometry.rpy_to_matrix``).
* ``c``: a camera (OpenCV axes), mounted at ``bTc`` (pose of the camera in the body frame).
* Times: ``t_boot = t_cam + offset`` (`camera_to_boot`); logs are on the boot clock.

Resampling (`attitude_at`, `position_at`, `velocity_at`, `height_at`) interpolates linearly
between the two samples around each query time (angles unwrapped first). A query outside the
stream's coverage, or between two samples more than ``max_gap_s`` (0.5 s) apart, gets NaN and
``valid = False``: gaps are reported (`stream_gaps`), never interpolated across.

Noise model of the priors (`TelemetryNoise`, the same processes the simulator draws)
-------------------------------------------------------------------------------------
Each logged sample k carries an error; a value at a frame time is the linear interpolation
``(1 - a) x_k + a x_{k+1}`` of two samples, so its error is the same interpolation of theirs.
The priors propagate that exactly for two kinds of error (weights from the actual sample times):

* white noise, independent per sample (roll/pitch noise, LOCAL_POSITION_NED z, rangefinder);
* a random walk with independent steps between samples: yaw drift (step variance
  ``q**2 * dt``) and the horizontal position integrated from optical-flow velocity (step
  variance ``(sigma_v * dt)**2`` for a sample interval ``dt``).

Constant errors: the roll/pitch bias cancels in relative rotations and enters the absolute
roll/pitch and height priors as a Gaussian of sigma = its bound; the flow scale error enters
relative translations as ``flow_scale_error * |horizontal step|`` along the step.
The yaw error is assumed shared by the local position (the autopilot integrates the flow with
its own yaw), so it cancels in body-frame translations; the roll/pitch error of frame i is not.
Cross-covariances between the rotation and translation parts, and between consecutive frame
pairs (which share samples), are neglected. A floor of (1e-6)**2 on the diagonal keeps every
covariance invertible when noise terms are zero.

Covariances are in the tangent space of GTSAM's ``Pose3`` (``BetweenFactorPose3``): right
perturbation ``T_true = T_est * Exp(xi)``, ``xi = [omega, v]`` (rotation first, rad, then
translation, m, in the frame of the pose's target, i.e. frame i+1).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import signal

from tunnelgraph import geometry as geo
from tunnelgraph.io.tlog import TelemetryLog
from tunnelgraph.records import Gap

from ..records import GravityPriors, HeightPriors, RelativeMotionPriors, TelemetryPriors

logger = logging.getLogger(__name__)

Array = NDArray[np.float64]
Mask = NDArray[np.bool_]

__all__ = [
    "GravityPriors",
    "HeightPriors",
    "OffsetEstimate",
    "RelativeMotionPriors",
    "Resampled",
    "TelemetryNoise",
    "TelemetryPriors",
    "attitude_at",
    "boot_to_camera",
    "camera_to_boot",
    "estimate_clock_offset",
    "gravity_priors",
    "height_at",
    "height_priors",
    "position_at",
    "relative_motion_priors",
    "stream_gaps",
    "telemetry_priors",
    "velocity_at",
]

#: Longest step (s) between two samples that is still interpolated.
MAX_GAP_S = 0.5
_DOWN = 25  # MAV_SENSOR_ROTATION_PITCH_270: the rangefinder looks down
_COV_FLOOR = 1e-12  # (1e-6)**2 on covariance diagonals


@dataclass(frozen=True)
class TelemetryNoise:
    """Noise of the autopilot's telemetry; defaults match ``config.TelemetryConfig``.

    Attributes:
        roll_pitch_noise_deg: White noise of each ATTITUDE roll/pitch sample (deg, 1 sigma).
        roll_pitch_bias_deg: Bound of the constant roll/pitch bias (deg), used as a sigma.
        yaw_drift_deg_per_min: Yaw random walk (deg per sqrt(minute)).
        flow_velocity_noise_mps: White noise of the optical-flow velocity per LOCAL_POSITION_NED
            sample (m/s, 1 sigma); the horizontal position is its integral.
        flow_scale_error: Bound of the optical-flow scale error (fraction), used as a sigma.
        position_z_noise_m: White noise of LOCAL_POSITION_NED z per sample (m). The simulator
            derives z from the rangefinder, so map ``range_noise_m`` here.
        range_noise_m: White noise of each rangefinder (DISTANCE_SENSOR) reading (m, 1 sigma).
        max_gap_s: Longest step (s) between two samples that is still interpolated.
    """

    roll_pitch_noise_deg: float = 0.2
    roll_pitch_bias_deg: float = 0.3
    yaw_drift_deg_per_min: float = 0.5
    flow_velocity_noise_mps: float = 0.02
    flow_scale_error: float = 0.02
    position_z_noise_m: float = 0.01
    range_noise_m: float = 0.01
    max_gap_s: float = MAX_GAP_S

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"TelemetryNoise.{name} must be finite and >= 0, got {value}")
        if self.max_gap_s <= 0:
            raise ValueError(f"TelemetryNoise.max_gap_s must be > 0, got {self.max_gap_s}")

    @property
    def roll_pitch_noise_rad(self) -> float:
        """`roll_pitch_noise_deg` in rad."""
        return float(np.deg2rad(self.roll_pitch_noise_deg))

    @property
    def roll_pitch_bias_rad(self) -> float:
        """`roll_pitch_bias_deg` in rad."""
        return float(np.deg2rad(self.roll_pitch_bias_deg))

    @property
    def yaw_drift_rad_per_sqrt_s(self) -> float:
        """`yaw_drift_deg_per_min` in rad per sqrt(s): the yaw walk's sigma after t s is
        this times sqrt(t)."""
        return float(np.deg2rad(self.yaw_drift_deg_per_min) / np.sqrt(60.0))


@dataclass(frozen=True, eq=False)
class Resampled:
    """A stream resampled at query times.

    Attributes:
        t: (N,) query times (boot clock, s).
        values: (N, D) or (N,) interpolated values; NaN where not valid.
        valid: (N,) True where both surrounding samples exist, are at most ``max_gap_s`` apart
            and (for heights) are in the rangefinder's range.
    """

    t: Array
    values: Array
    valid: Mask


# ----------------------------------------------------------------------------------------------
# Resampling


@dataclass(frozen=True)
class _Where:
    """Where query times fall in a sample-time array: interval k, fraction a, validity."""

    k: NDArray[np.int64]  # (N,) left sample of the interval, in 0..n-2 (0 if n < 2)
    a: Array  # (N,) fraction in [0, 1] of the way to sample k + 1
    valid: Mask  # (N,)


def _locate(ts: Array, t: Array, max_gap_s: float) -> _Where:
    """Interval and fraction of each query time `t` in the sorted sample times `ts`."""
    n = ts.size
    t = np.asarray(t, dtype=np.float64)
    if n == 0:
        zeros = np.zeros(t.shape, dtype=np.int64)
        return _Where(zeros, np.zeros(t.shape), np.zeros(t.shape, dtype=bool))
    if n == 1:
        hit = t == ts[0]
        return _Where(np.zeros(t.shape, dtype=np.int64), np.zeros(t.shape), hit)
    k = np.clip(np.searchsorted(ts, t, side="right") - 1, 0, n - 2)
    step = ts[k + 1] - ts[k]
    with np.errstate(invalid="ignore", divide="ignore"):
        a = np.where(step > 0, (t - ts[k]) / step, 0.0)
    inside = np.isfinite(t) & (t >= ts[0]) & (t <= ts[-1])
    a = np.where(inside, np.clip(a, 0.0, 1.0), 0.0)
    # A query exactly on a sample needs no neighbour, so a long interval next to it is fine.
    valid = inside & ((step <= max_gap_s) | (a == 0.0) | (a == 1.0))
    return _Where(k.astype(np.int64), a, valid)


def _interp(values: Array, w: _Where) -> Array:
    """Linear interpolation of `values` (n, ...) at `w`; NaN where not valid."""
    if values.shape[0] == 0:
        return np.full(w.k.shape + values.shape[1:], np.nan)
    if values.shape[0] == 1:
        out = np.broadcast_to(values[0], w.k.shape + values.shape[1:]).astype(np.float64)
    else:
        a = w.a.reshape(w.a.shape + (1,) * (values.ndim - 1))
        out = (1.0 - a) * values[w.k] + a * values[w.k + 1]
    out = np.array(out, dtype=np.float64)
    out[~w.valid] = np.nan
    return out


def _used_ok(good: Mask, w: _Where) -> Mask:
    """True where every sample with a non-zero weight is `good`."""
    if good.size == 0:
        return np.zeros(w.k.shape, dtype=bool)
    if good.size == 1:
        return np.broadcast_to(good[0], w.k.shape).copy()
    return (good[w.k] | (w.a == 1.0)) & (good[w.k + 1] | (w.a == 0.0))


def _wrap(angle: Array) -> Array:
    """Angles wrapped to [-pi, pi]."""
    return np.arctan2(np.sin(angle), np.cos(angle))


def attitude_at(log: TelemetryLog, t: ArrayLike, max_gap_s: float = MAX_GAP_S) -> Resampled:
    """ATTITUDE roll, pitch, yaw (rad, (N, 3)) at boot times `t` (s).

    Each angle is unwrapped before interpolating; roll and yaw come back wrapped to [-pi, pi].
    """
    t = np.asarray(t, dtype=np.float64)
    w = _locate(log.attitude_t, t, max_gap_s)
    rpy = np.unwrap(log.attitude_rpy, axis=0) if log.attitude_t.size else log.attitude_rpy
    out = _interp(rpy, w)
    out[:, 0::2] = _wrap(out[:, 0::2])
    return Resampled(t, out, w.valid.copy())


def position_at(log: TelemetryLog, t: ArrayLike, max_gap_s: float = MAX_GAP_S) -> Resampled:
    """LOCAL_POSITION_NED position (m, (N, 3), local NED) at boot times `t` (s)."""
    t = np.asarray(t, dtype=np.float64)
    w = _locate(log.position_t, t, max_gap_s)
    return Resampled(t, _interp(log.position_ned, w), w.valid.copy())


def velocity_at(log: TelemetryLog, t: ArrayLike, max_gap_s: float = MAX_GAP_S) -> Resampled:
    """LOCAL_POSITION_NED velocity (m/s, (N, 3), local NED) at boot times `t` (s)."""
    t = np.asarray(t, dtype=np.float64)
    w = _locate(log.position_t, t, max_gap_s)
    return Resampled(t, _interp(log.velocity_ned, w), w.valid.copy())


def height_at(log: TelemetryLog, t: ArrayLike, max_gap_s: float = MAX_GAP_S) -> Resampled:
    """Height (m, (N,)) of the rangefinder above the floor: range x cos(roll) x cos(pitch).

    Assumes a downward rangefinder over a locally flat, level floor. Not valid where a
    surrounding reading is out of [distance_min_m, distance_max_m], where the attitude is not
    valid, in gaps, or at all if the rangefinder does not look down (orientation 25).
    """
    t = np.asarray(t, dtype=np.float64)
    w = _locate(log.distance_t, t, max_gap_s)
    good = (log.distance_m >= log.distance_min_m) & (log.distance_m <= log.distance_max_m)
    att = attitude_at(log, t, max_gap_s)
    valid = w.valid & _used_ok(good, w) & att.valid
    if log.distance_orientation != _DOWN and log.distance_t.size:
        logger.warning(
            "rangefinder orientation %d is not downward (25); no heights",
            log.distance_orientation,
        )
        valid[:] = False
    d = _interp(log.distance_m, w)
    h = d * np.cos(att.values[:, 0]) * np.cos(att.values[:, 1])
    h[~valid] = np.nan
    return Resampled(t, h, valid)


def _gap_intervals(ts: Array, max_gap_s: float) -> tuple[Array, Array]:
    """(starts, ends) of the sample steps longer than `max_gap_s`."""
    if ts.size < 2:
        return np.zeros(0), np.zeros(0)
    big = np.flatnonzero(np.diff(ts) > max_gap_s)
    return ts[big], ts[big + 1]


def stream_gaps(log: TelemetryLog, max_gap_s: float = MAX_GAP_S) -> tuple[Gap, ...]:
    """Steps longer than `max_gap_s` in ATTITUDE, LOCAL_POSITION_NED and DISTANCE_SENSOR."""
    gaps: list[Gap] = []
    for name, ts in (
        ("ATTITUDE", log.attitude_t),
        ("LOCAL_POSITION_NED", log.position_t),
        ("DISTANCE_SENSOR", log.distance_t),
    ):
        starts, ends = _gap_intervals(ts, max_gap_s)
        gaps += [Gap(name, float(a), float(b)) for a, b in zip(starts, ends, strict=True)]
    return tuple(gaps)


def _crosses_gap(ts: Array, t0: Array, t1: Array, max_gap_s: float) -> Mask:
    """True where a gap of the stream `ts` overlaps the open interval (t0, t1)."""
    starts, ends = _gap_intervals(ts, max_gap_s)
    if starts.size == 0:
        return np.zeros(t0.shape, dtype=bool)
    # gaps are disjoint and sorted: count those starting before t1 minus those ending by t0
    n_before_end = np.searchsorted(starts, t1, side="left")
    n_done = np.searchsorted(ends, t0, side="right")
    return n_before_end > n_done


# ----------------------------------------------------------------------------------------------
# Clocks


def camera_to_boot(t_cam: ArrayLike, offset: float) -> Array:
    """Boot-clock times (s) of camera times (s): ``t_boot = t_cam + offset``."""
    return np.asarray(t_cam, dtype=np.float64) + float(offset)


def boot_to_camera(t_boot: ArrayLike, offset: float) -> Array:
    """Camera times (s) of boot-clock times (s): ``t_cam = t_boot - offset``."""
    return np.asarray(t_boot, dtype=np.float64) - float(offset)


@dataclass(frozen=True)
class OffsetEstimate:
    """Result of `estimate_clock_offset`.

    Attributes:
        offset: Best clock offset (s), ``t_boot = t_cam + offset``; NaN if nothing overlapped.
        score: Normalised cross-correlation (Pearson, -1..1) at `offset`.
        ambiguous: True if another peak, separated from the best by a dip below
            ``ambiguity_ratio * score``, reaches that level too; or if the best lies on the
            border of the search range; or if ``score <= 0``.
        second_offset: Offset (s) of the highest other peak (NaN if none).
        second_score: Its score (NaN if none).
        n_overlap: Grid samples that entered the score at `offset`.
    """

    offset: float
    score: float
    ambiguous: bool
    second_offset: float = float("nan")
    second_score: float = float("nan")
    n_overlap: int = 0


def estimate_clock_offset(
    t_log: ArrayLike,
    sig_log: ArrayLike,
    t_cam: ArrayLike,
    sig_cam: ArrayLike,
    search: tuple[float, float],
    step: float | None = None,
    *,
    max_gap_s: float = MAX_GAP_S,
    min_overlap: float = 0.5,
    ambiguity_ratio: float = 0.8,
) -> OffsetEstimate:
    """Clock offset between a log signal and the same quantity seen from the camera side.

    Both 1-D signals (e.g. speed |v| or yaw rate) are resampled on one grid of spacing `step`
    (gaps longer than `max_gap_s` and non-finite values masked), the masked normalised cross-
    correlation (Pearson's r over the overlapping valid samples, computed with six FFT
    correlations as in Padfield 2012, "Masked object registration in the Fourier domain") is
    evaluated for every offset of the grid in `search`, and the best grid offset is refined by
    a parabola through it and its two neighbours.

    Args:
        t_log, sig_log: (M,) boot-clock times (s, sorted) and the log's signal.
        t_cam, sig_cam: (N,) camera times (s, sorted) and the camera-side signal.
        search: (lo, hi) offsets (s) to try, ``t_boot = t_cam + offset``.
        step: Grid spacing (s); default half the median camera sample interval.
        max_gap_s: Longest step (s) between samples that is still interpolated.
        min_overlap: Fraction of the valid camera samples that must overlap valid log samples.
        ambiguity_ratio: See `OffsetEstimate.ambiguous`.
    """
    t_log = np.asarray(t_log, dtype=np.float64)
    sig_log = np.asarray(sig_log, dtype=np.float64)
    t_cam = np.asarray(t_cam, dtype=np.float64)
    sig_cam = np.asarray(sig_cam, dtype=np.float64)
    lo, hi = float(search[0]), float(search[1])
    if t_log.shape != sig_log.shape or t_cam.shape != sig_cam.shape or t_log.ndim != 1:
        raise ValueError("estimate_clock_offset: times and signals must be 1-D of equal length")
    if not hi > lo:
        raise ValueError(f"estimate_clock_offset: empty search range {search}")
    nan = float("nan")
    if t_cam.size < 2 or t_log.size < 2:
        return OffsetEstimate(nan, nan, True)
    if step is None:
        step = 0.5 * float(np.median(np.diff(t_cam)))
    if not step > 0:
        raise ValueError(f"estimate_clock_offset: step must be > 0, got {step}")

    # Camera signal on its grid; log signal on the same grid shifted by every candidate.
    n_cam = int(np.floor((t_cam[-1] - t_cam[0]) / step)) + 1
    n_off = int(np.floor((hi - lo) / step)) + 1
    g_cam = t_cam[0] + step * np.arange(n_cam)
    g_log = t_cam[0] + lo + step * np.arange(n_cam + n_off - 1)
    c_val, c_ok = _grid_signal(t_cam, sig_cam, g_cam, max_gap_s)
    l_val, l_ok = _grid_signal(t_log, sig_log, g_log, max_gap_s)
    n_valid = int(np.sum(c_ok))
    if n_valid < 3 or not np.any(l_ok):
        return OffsetEstimate(nan, nan, True)
    # centre both for numerical accuracy (the score does not depend on it)
    c = np.where(c_ok, c_val - np.mean(c_val[c_ok]), 0.0)
    lv = np.where(l_ok, l_val - np.mean(l_val[l_ok]), 0.0)
    mc, ml = c_ok.astype(np.float64), l_ok.astype(np.float64)

    def corr(a: Array, b: Array) -> Array:
        return signal.correlate(a, b, mode="valid", method="fft")

    n = corr(ml, mc)
    sx, sy = corr(ml, c), corr(lv, mc)
    sxx, syy, sxy = corr(ml, c * c), corr(lv * lv, mc), corr(lv, c)
    enough = n >= max(3.0, min_overlap * n_valid) - 0.5
    n = np.where(enough, n, np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        var_c = sxx - sx * sx / n
        var_l = syy - sy * sy / n
        score = (sxy - sx * sy / n) / np.sqrt(var_c * var_l)
    # a (nearly) constant stretch of either signal has no correlation to offer
    flat_c = var_c <= 1e-9 * np.max(np.abs(c)) ** 2 * n
    flat_l = var_l <= 1e-9 * np.max(np.abs(lv)) ** 2 * n
    score = np.where(flat_c | flat_l | ~enough, np.nan, score)
    if not np.any(np.isfinite(score)):
        return OffsetEstimate(nan, nan, True)

    k = int(np.nanargmax(score))
    best = float(score[k])
    offset = lo + k * step
    # Parabolic refinement through the best grid point and its neighbours.
    at_border = k == 0 or k == score.size - 1 or not np.isfinite(score[[k - 1, k + 1]]).all()
    if not at_border:
        s0, s1, s2 = score[k - 1], score[k], score[k + 1]
        denom = s0 - 2.0 * s1 + s2
        if denom < 0:
            delta = float(np.clip(0.5 * (s0 - s2) / denom, -0.5, 0.5))
            offset += delta * step
            best = float(s1 - 0.25 * (s0 - s2) * delta)

    second_k = _second_peak(score, k, ambiguity_ratio * best)
    second_offset = lo + second_k * step if second_k is not None else nan
    second = float(score[second_k]) if second_k is not None else nan
    ambiguous = bool(
        at_border or best <= 0 or (second_k is not None and second >= ambiguity_ratio * best)
    )
    return OffsetEstimate(offset, best, ambiguous, second_offset, second, int(round(n[k])))


def _grid_signal(t: Array, sig: Array, grid: Array, max_gap_s: float) -> tuple[Array, Mask]:
    """A signal interpolated on `grid`, masked in gaps, outside coverage and at NaNs."""
    ok = np.isfinite(t) & np.isfinite(sig)
    t, sig = t[ok], sig[ok]
    w = _locate(t, grid, max_gap_s)
    return np.nan_to_num(_interp(sig, w)), w.valid


def _second_peak(score: Array, k: int, level: float) -> int | None:
    """Index of the highest local maximum outside the main lobe around `k`.

    The main lobe is the run of finite scores >= `level` that contains `k`.
    """
    finite = np.isfinite(score)
    s = np.where(finite, score, -np.inf)
    lo = k
    while lo > 0 and s[lo - 1] >= level:
        lo -= 1
    hi = k
    while hi < s.size - 1 and s[hi + 1] >= level:
        hi += 1
    left = np.concatenate([[-np.inf], s[:-1]])
    right = np.concatenate([s[1:], [-np.inf]])
    peaks = finite & (s >= left) & (s >= right)
    peaks[lo : hi + 1] = False
    if not np.any(peaks):
        return None
    idx = np.flatnonzero(peaks)
    return int(idx[np.argmax(s[idx])])


# ----------------------------------------------------------------------------------------------
# Priors


def _white_factor(wa: _Where, wb: _Where) -> Array:
    """Var(x(t_b) - x(t_a)) / sigma**2 for linearly interpolated white noise per sample."""
    a, b = wa.a, wb.a
    same = wb.k == wa.k
    adjacent = wb.k == wa.k + 1
    return np.where(
        same,
        2.0 * (b - a) ** 2,
        np.where(
            adjacent,
            (1 - a) ** 2 + (1 - a - b) ** 2 + b**2,
            (1 - a) ** 2 + a**2 + (1 - b) ** 2 + b**2,
        ),
    )


def _walk_var(wa: _Where, wb: _Where, step_var: Array) -> Array:
    """Var(x(t_b) - x(t_a)) for a linearly interpolated random walk.

    `step_var[k]` is the variance of the step between samples k and k+1; t_a <= t_b.
    """
    if step_var.size == 0:
        return np.zeros(wa.k.shape)
    a, b, ka, kb = wa.a, wb.a, wa.k, wb.k
    cum = np.concatenate([[0.0], np.cumsum(step_var)])
    inner = cum[kb] - cum[np.minimum(ka + 1, kb)]
    split = (1 - a) ** 2 * step_var[ka] + inner + b**2 * step_var[kb]
    return np.where(ka == kb, (b - a) ** 2 * step_var[ka], split)


def _euler_jacobian(roll: Array, pitch: Array) -> Array:
    """(N, 3, 3) map from (d roll, d pitch, d yaw) to the body-frame rotation vector."""
    cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    J = np.zeros(roll.shape + (3, 3))
    J[..., 0, 0] = 1.0
    J[..., 0, 2] = -sp
    J[..., 1, 1] = cr
    J[..., 1, 2] = sr * cp
    J[..., 2, 1] = -sr
    J[..., 2, 2] = cr * cp
    return J


def _floor(cov: Array) -> Array:
    """Add the diagonal floor that keeps covariances invertible."""
    n = cov.shape[-1]
    return cov + _COV_FLOOR * np.eye(n)


def _sample_steps(ts: Array) -> Array:
    return np.diff(ts) if ts.size > 1 else np.zeros(0)


def relative_motion_priors(
    log: TelemetryLog,
    t_cam: ArrayLike,
    clock_offset: float,
    bTc: ArrayLike,
    noise: TelemetryNoise | None = None,
) -> RelativeMotionPriors:
    """Relative body and camera motion between consecutive frames, with covariances.

    Args:
        log: The UAV's telemetry.
        t_cam: (F,) camera times of the frames (s), increasing.
        clock_offset: ``t_boot = t_cam + clock_offset`` (s).
        bTc: (4, 4) pose of the camera in the body frame FRD.
        noise: Noise model (defaults: `TelemetryNoise()`).
    """
    noise = noise or TelemetryNoise()
    bTc = np.asarray(bTc, dtype=np.float64)
    if bTc.shape != (4, 4):
        raise ValueError(f"relative_motion_priors: bTc must be (4, 4), got {bTc.shape}")
    t = camera_to_boot(t_cam, clock_offset)
    if t.ndim != 1:
        raise ValueError("relative_motion_priors: t_cam must be 1-D")
    gap = noise.max_gap_s
    m = max(t.size - 1, 0)
    ti, tj = t[:-1], t[1:]

    att = attitude_at(log, t, gap)
    pos = position_at(log, t, gap)
    valid = att.valid[:-1] & att.valid[1:] & pos.valid[:-1] & pos.valid[1:] & (tj > ti)
    valid &= ~_crosses_gap(log.attitude_t, ti, tj, gap)
    valid &= ~_crosses_gap(log.position_t, ti, tj, gap)

    rpy = np.where(att.valid[:, None], att.values, 0.0)
    p = np.where(pos.valid[:, None], pos.values, 0.0)
    nRb = geo.rpy_to_matrix(rpy[:, 0], rpy[:, 1], rpy[:, 2])
    Ri_T = np.swapaxes(nRb[:-1], -1, -2)
    R_rel = Ri_T @ nRb[1:]
    dp = p[1:] - p[:-1]
    t_b = np.einsum("nij,nj->ni", Ri_T, dp)
    biTbj = geo.make_pose(R_rel, t_b)

    # Rotation: roll/pitch white noise + yaw random walk, interpolated (module doc).
    wa, wb = _locate(log.attitude_t, ti, gap), _locate(log.attitude_t, tj, gap)
    sig_rp = noise.roll_pitch_noise_rad
    q = noise.yaw_drift_rad_per_sqrt_s
    var_rp = sig_rp**2 * _white_factor(wa, wb)
    var_yaw = _walk_var(wa, wb, q**2 * _sample_steps(log.attitude_t))
    S_euler = np.zeros((m, 3, 3))
    S_euler[:, 0, 0] = S_euler[:, 1, 1] = var_rp
    S_euler[:, 2, 2] = var_yaw
    J = _euler_jacobian(rpy[:-1, 0], rpy[:-1, 1])
    cov_rot = J @ S_euler @ np.swapaxes(J, -1, -2)

    # Translation in NED: integrated flow (random walk) horizontally, white noise in z, scale.
    pa, pb = _locate(log.position_t, ti, gap), _locate(log.position_t, tj, gap)
    dt_pos = _sample_steps(log.position_t)
    var_h = _walk_var(pa, pb, (noise.flow_velocity_noise_mps * dt_pos) ** 2)
    var_z = noise.position_z_noise_m**2 * _white_factor(pa, pb)
    S_n = np.zeros((m, 3, 3))
    S_n[:, 0, 0] = S_n[:, 1, 1] = var_h
    S_n[:, 2, 2] = var_z
    dp_h = dp * np.array([1.0, 1.0, 0.0])
    S_n += noise.flow_scale_error**2 * dp_h[:, :, None] * dp_h[:, None, :]
    S_b = Ri_T @ S_n @ np.swapaxes(Ri_T, -1, -2)
    # roll/pitch error of frame i rotates the step: d t_b = skew(t_b) d theta_i
    var_abs = sig_rp**2 + noise.roll_pitch_bias_rad**2
    S_abs = J @ np.diag([var_abs, var_abs, 0.0]) @ np.swapaxes(J, -1, -2)
    K = geo.skew(t_b)
    S_b += K @ S_abs @ np.swapaxes(K, -1, -2)
    # GTSAM's translation tangent is in frame i+1: v = R_rel^T d t_b
    R_rel_T = np.swapaxes(R_rel, -1, -2)
    cov_t = R_rel_T @ S_b @ R_rel

    cov_b = np.zeros((m, 6, 6))
    cov_b[:, :3, :3] = cov_rot
    cov_b[:, 3:, 3:] = cov_t
    cov_b = _floor(cov_b)

    cTb = geo.invert_pose(bTc)
    ciTcj = cTb @ biTbj @ bTc
    Ad = geo.adjoint_se3(cTb)
    cov_c = _floor(Ad @ (cov_b - _COV_FLOOR * np.eye(6)) @ Ad.T)

    for arr in (biTbj, ciTcj, cov_b, cov_c):
        arr[~valid] = np.nan
    return RelativeMotionPriors(t, biTbj, ciTcj, cov_b, cov_c, valid)


def gravity_priors(
    log: TelemetryLog,
    t_cam: ArrayLike,
    clock_offset: float,
    noise: TelemetryNoise | None = None,
) -> GravityPriors:
    """Absolute roll/pitch per frame from ATTITUDE (see `GravityPriors`)."""
    noise = noise or TelemetryNoise()
    t = camera_to_boot(t_cam, clock_offset)
    att = attitude_at(log, t, noise.max_gap_s)
    w = _locate(log.attitude_t, t, noise.max_gap_s)
    white = (1 - w.a) ** 2 + w.a**2
    sigma = np.sqrt(noise.roll_pitch_noise_rad**2 * white + noise.roll_pitch_bias_rad**2)
    r, p = att.values[:, 0], att.values[:, 1]
    down = np.stack([-np.sin(p), np.sin(r) * np.cos(p), np.cos(r) * np.cos(p)], axis=-1)
    sigma = np.where(att.valid, np.maximum(sigma, 1e-6), np.nan)
    return GravityPriors(t, r.copy(), p.copy(), sigma, down, att.valid.copy())


def height_priors(
    log: TelemetryLog,
    t_cam: ArrayLike,
    clock_offset: float,
    noise: TelemetryNoise | None = None,
) -> HeightPriors:
    """Height above the floor per frame from DISTANCE_SENSOR (see `HeightPriors`)."""
    noise = noise or TelemetryNoise()
    t = camera_to_boot(t_cam, clock_offset)
    h = height_at(log, t, noise.max_gap_s)
    att = attitude_at(log, t, noise.max_gap_s)
    w = _locate(log.distance_t, t, noise.max_gap_s)
    white = (1 - w.a) ** 2 + w.a**2
    r, p = att.values[:, 0], att.values[:, 1]
    cr, sr, cp, sp = np.cos(r), np.sin(r), np.cos(p), np.sin(p)
    d = h.values / (cr * cp)
    var_abs = noise.roll_pitch_noise_rad**2 + noise.roll_pitch_bias_rad**2
    var = (cr * cp) ** 2 * noise.range_noise_m**2 * white
    var = var + d**2 * ((sr * cp) ** 2 + (cr * sp) ** 2) * var_abs
    sigma = np.where(h.valid, np.maximum(np.sqrt(var), 1e-6), np.nan)
    return HeightPriors(t, h.values, sigma, h.valid.copy())


def telemetry_priors(
    log: TelemetryLog,
    t_cam: ArrayLike,
    clock_offset: float,
    bTc: ArrayLike,
    noise: TelemetryNoise | None = None,
) -> TelemetryPriors:
    """Relative-motion, gravity and height priors of one UAV at its camera frame times."""
    noise = noise or TelemetryNoise()
    t_cam = np.asarray(t_cam, dtype=np.float64)
    rel = relative_motion_priors(log, t_cam, clock_offset, bTc, noise)
    grav = gravity_priors(log, t_cam, clock_offset, noise)
    height = height_priors(log, t_cam, clock_offset, noise)
    t = rel.t_boot
    gaps: tuple[Gap, ...] = ()
    if t.size:
        lo, hi = float(np.min(t)), float(np.max(t))
        gaps = tuple(
            g for g in stream_gaps(log, noise.max_gap_s) if g.end_t > lo and g.start_t < hi
        )
    for g in gaps:
        logger.info("%s gap from t = %.3f s to %.3f s during the frames", *g)
    return TelemetryPriors(rel, grav, height, gaps, float(clock_offset))
