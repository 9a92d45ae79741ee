"""A constructed two-cycle survey with every calibration error the graph models, straight or on
a horizontal curve: exact measurements of known poses through known sensor errors, so that a
calibration estimate can be checked against the truth (no noise, no simulator)."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from test_sequential import result, ring

from tunnelgraph import geometry as geo
from tunnelgraph.backend.graph import GraphInput
from tunnelgraph.backend.graph.factors import focal_sensitivity
from tunnelgraph.config import GraphConfig
from tunnelgraph.records import CycleInfo, LandmarkRays, MarkerBearings, Odometry


@dataclass(frozen=True)
class Truth:
    """The sensor errors a constructed survey is measured through."""

    section_scale: float = 1.0  # the ring s times too large (a fisheye focal error)
    bias_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)  # the section's rotation error B
    focal: float = 0.0  # the registration camera's focal, 1 + focal times the survey's
    kappa: float = 0.0  # its radial distortion (Cal3Bundler k1 on the normalised plane)
    odometry_scale: tuple[float, float] = (1.0, 1.0)  # measurement, registration

    @property
    def bias(self) -> np.ndarray:
        return geo.make_pose(geo.exp_so3(np.radians(self.bias_deg)), [0.0, 0.0, 0.0])


def on_alignment(s: float, radius: float | None, offset=(0.0, 0.0)) -> np.ndarray:
    """The pose at chainage s (m) of a frame looking along the alignment (camera axes: x right,
    y down, z forward; the world is Q_1's): straight along z, or curving right (about y) with
    `radius`; `offset` (x, y) across it."""
    th = 0.0 if radius is None else s / radius
    c = (
        np.array([0.0, 0.0, s])
        if radius is None
        else radius * np.array([1.0 - np.cos(th), 0.0, np.sin(th)])
    )
    R = geo.rot_y(th)
    return geo.make_pose(R, c + R @ np.array([offset[0], offset[1], 0.0]))


def constructed_survey(truth: Truth, radius: float | None = None):
    """Two cycles: the registration camera hovers at chainage 0, then 6 m on; the measurement
    UAV flies 7 -> 12.4 and 12.4 -> 17.8 m (frames 9 and 10 at one place, the hand-off), 0.1 m
    right and 0.2 m below the axis, rolling 0.01 rad per frame. Two wall markers 4 m either
    side at chainage 13, two at 19, each hover seeing its cycle's pair, the fisheye every
    marker from every frame. Measured exactly through `truth`: registrations S_s(qTp B) with
    the depth 1 / (1 + focal) (the registration camera's; 1 / (1 + kappa r^2) more with its
    distortion), marker corners (1 + focal)(1 + kappa r^2) times their normalised
    coordinates, odometry translations times their scale, fisheye bearings exact. Returns
    (truth world <- P (F, 4, 4), the graph's input)."""
    F = 20
    z = np.r_[7.0 + 0.6 * np.arange(10), 12.4 + 0.6 * np.arange(10)]
    wTp = np.stack(
        [
            on_alignment(zi, radius, (0.1, 0.2)) @ geo.make_pose(geo.rot_z(0.01 * k), [0, 0, 0])
            for k, zi in enumerate(z)
        ]
    )
    wTp[10] = wTp[9]
    hovers = [on_alignment(0.0, radius), on_alignment(6.0, radius, (0.0, 0.1))]
    cyc = np.r_[np.zeros(10, int), np.ones(10, int)]
    wTq = np.stack([hovers[c] for c in cyc])
    qTp = np.stack([geo.invert_pose(wTq[i]) @ wTp[i] @ truth.bias for i in range(F)])
    qTp[:, :3, 3] *= truth.section_scale
    # the distortion: the ring at normalised radius r seen (1 + kappa r^2) times larger, i.e.
    # as a ring that much nearer (the front-end's sensitivity to it, S_f r^2, here exact)
    r2 = np.array([_ring_r2(T) for T in qTp])
    qTp[:, 2, 3] /= (1.0 + truth.focal) * (1.0 + truth.kappa * r2)
    dqcam = (focal_sensitivity(qTp) * r2[:, None])[:, :, None]
    h = 0.2
    markers = []
    for sm in (13.0, 19.0):
        A = on_alignment(sm, radius)
        for side in (-4.0, 4.0):  # a square facing the axis: spanned by y and the tangent
            local = np.array([[side, -h, -h], [side, -h, h], [side, h, h], [side, h, -h]])
            markers.append(geo.transform_points(A, local))
    markers_w = np.stack(markers)
    lm_f, lm_id, lm_c, fm_b = [], [], [], []
    for i in range(F):
        for mid in range(4):
            if (mid < 2) != (cyc[i] == 0):
                continue
            pq = geo.transform_points(geo.invert_pose(wTq[i]), markers_w[mid])
            pp = geo.transform_points(geo.invert_pose(wTp[i]), markers_w[mid])
            lm_f.append(i)
            lm_id.append(mid)
            x = pq[:, :2] / pq[:, 2:3]
            lm_c.append((1.0 + truth.focal) * (1.0 + truth.kappa * np.sum(x * x, 1))[:, None] * x)
            fm_b.append(pp / np.linalg.norm(pp, axis=1, keepdims=True))
    lm = LandmarkRays(np.array(lm_f), np.array(lm_id), np.array(lm_c), 2 * h, 2.5e-4)
    fm = MarkerBearings(np.array(lm_f), np.array(lm_id), np.array(fm_b), 2.5e-4)
    odo = {}
    for uav, T, k in (
        ("measurement", wTp, truth.odometry_scale[0]),
        ("registration", wTq, truth.odometry_scale[1]),
    ):
        rel = np.stack([geo.invert_pose(T[i]) @ T[i + 1] for i in range(F - 1)])
        rel[:, :3, 3] *= k
        cov = np.tile(np.diag([1e-6] * 3 + [1e-4] * 3), (F - 1, 1, 1))
        odo[uav] = Odometry(rel, cov, np.ones(F - 1, bool))
    cycles = (CycleInfo(1, 0, 9), CycleInfo(2, 10, 19))
    res = replace(result(qTp, ring()), qTp_dqcam=dqcam)
    data = GraphInput(res, cycles, np.zeros(F, bool), odo, landmarks=lm, fisheye_markers=fm)
    return wTp, data


def _ring_r2(qTp: np.ndarray) -> float:
    """The mean squared normalised radius at which the registration camera sees the ring."""
    p = geo.transform_points(qTp, ring())
    return float(np.mean(np.sum((p[:, :2] / p[:, 2:3]) ** 2, axis=1)))


def constructed_config(**families) -> GraphConfig:
    """The graph config for a constructed survey: every frame in the calibration stage and
    every marker view used, least squares, and the parts it cannot feed switched off: the
    travel directions (its ring is one constant shape in P, not a lining the section moves
    along), the noise-model estimation and self-check (noise-free residuals), the marginals
    and the calibration's propagation (unless `families` asks for them); `families`: more
    `GraphConfig` fields."""
    base = {
        "travel": {"enabled": False},
        "landmarks": {"every": 1},
        "fisheye_markers": {"every": 1},
        "calibration": {"stride": 1, "propagate": False},
        "robust": {"loss": "none"},
        "noise": {"estimate": False, "self_check": False},
        "marginals": "none",
    }
    return GraphConfig(**{**base, **families})


def camera_only_config(**families) -> GraphConfig:
    """`constructed_config` with the registration camera's intrinsics (`families`:
    `registration_focal`, `registration_distortion`) the only calibration variables: the
    section's bias and scale, the odometry scales and the fisheye held, the hover and
    hand-off priors off."""
    off = {"enabled": False}
    held = ("section_bias", "section_scale", "odometry_scale", "fisheye", "hover", "handoff")
    return constructed_config(**{**{f: off for f in held}, **families})
