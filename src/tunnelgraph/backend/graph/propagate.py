"""The calibration's uncertainty carried into the sections' marginals (`solve.graph.calibration.
propagate`).

The graph solves in two stages (`solve.py`): the calibration c (section bias B, section scale
s, the odometry scales k) is estimated on a thinned graph of the first cycles, then held fixed
while the full-rate graph solves every pose. Held fixed, its error reaches every pose while
its uncertainty reaches none of the marginals: the axial error of a section is mostly the
section scale's error times the registered depth, and a marginal that leaves it out is
overconfident by an order of magnitude there.

First-order propagation, as a two-step adjustment does it: with Σ_c the calibration stage's
joint marginal covariance of c (tangent space: B's rotation and translation, then s, then the
fisheye's intrinsics correction, then each k) and S = ∂x̂/∂c the sensitivity of the second
stage's solution, each section's covariance becomes Σ_x + S Σ_c Sᵀ. S is taken along the
eigenvectors of Σ_c: the calibration moved by one standard deviation along eigenvector j
(`perturbed`), the factors that read it remade (`_Mover`: registrations, odometry, travel
directions; the others are the same objects), and one Gauss-Newton step from the second
stage's optimum gives the solution's first-order move D_j; then S Σ_c Sᵀ = Σ_j D_j D_jᵀ. The
stage-2 information about c itself is not counted again: the calibration's σ is the
calibration stage's.
"""

from __future__ import annotations

import logging
import time
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from ...records import Calibration
from . import heap
from .families import FAMILIES, Factors

if TYPE_CHECKING:
    from ...config import GraphConfig
    from .families import GraphInput
    from .solve import Built, Optimized

log = logging.getLogger(__name__)
Array = NDArray[np.float64]


def calibration_layout(units: list[str], n: int | None = None) -> dict[str, slice]:
    """Where each calibration block lies in the calibration's tangent vector (the order of
    `calibration_keys`): B (6), s (1), the fisheye correction c (4), one odometry scale per
    UAV of `units` (sorted), keyed `odometry_scale_<uav>`, then, when the vector's length `n`
    has one more entry, the registration camera's relative focal (refined), or with three more
    its focal, k1 and k2 (a Cal3Bundler: its distortion refined too; k2 held)."""
    dims = [("section_bias", 6), ("section_scale", 1), ("fisheye", 4)]
    dims += [(f"odometry_scale_{u}", 1) for u in sorted(units)]
    extra = 0 if n is None else n - 11 - len(units)
    if extra >= 1:
        dims.append(("registration_focal", 1))
    if extra >= 3:
        dims += [("registration_k1", 1), ("registration_k2", 1)]
    out, start = {}, 0
    for name, n in dims:
        out[name] = slice(start, start + n)
        start += n
    return out


def calibration_keys(b: Built) -> list[int]:
    """The calibration variables of a calibrating graph, in tangent order: B, s, c (the
    fisheye's intrinsics), k (by UAV)."""
    k = b.ctx.keys
    keys = [k.bias, k.scale, k.fisheye] + [k.odometry_scale[u] for u in sorted(k.odometry_scale)]
    return keys + ([k.registration_focal] if b.ctx.registration_focal else [])


def calibration_covariance(b: Built, o: Optimized) -> Array:
    """(N, N) joint marginal covariance of the calibration at the calibration stage's
    solution: B (right perturbation [rotation rad, translation m]), s, c, each UAV's k (sorted
    by UAV), the registration camera's intrinsics when refined (its focal, or its focal, k1
    and k2: N = 6 + 1 + 4 + U + 1 or 3; `calibration_layout`)."""
    import gtsam

    keys = calibration_keys(b)
    marg = gtsam.Marginals(b.graph, o.result)
    kv = gtsam.KeyVector()
    for key in keys:
        kv.append(key)
    joint = marg.jointMarginalCovariance(kv)
    stops = np.cumsum([joint.at(k, k).shape[0] for k in keys])  # each variable's dimension
    blocks = [slice(int(a), int(e)) for a, e in zip(np.r_[0, stops[:-1]], stops, strict=True)]
    cov = np.zeros((blocks[-1].stop, blocks[-1].stop))
    for ka, sa in zip(keys, blocks, strict=True):
        for kc, sc in zip(keys, blocks, strict=True):
            cov[sa, sc] = joint.at(ka, kc)
    return 0.5 * (cov + cov.T)


def perturbed(cal: Calibration, d: Array) -> Calibration:
    """The calibration moved by tangent vector d (`calibration_covariance`'s order)."""
    import gtsam

    d = np.asarray(d, float)
    at = calibration_layout(list(cal.odometry_scale), len(d))
    B = gtsam.Pose3(cal.section_bias).retract(d[at["section_bias"]]).matrix()
    odo = {u: k + float(d[at[f"odometry_scale_{u}"]][0]) for u, k in cal.odometry_scale.items()}
    c = np.asarray(cal.fisheye, float) + d[at["fisheye"]]
    fish = (float(c[0]), float(c[1]), float(c[2]), float(c[3]))
    s = cal.section_scale + float(d[at["section_scale"]][0])
    e, kappa = cal.registration_focal, cal.registration_k1
    if "registration_focal" in at:
        e += float(d[at["registration_focal"]][0])
    if "registration_k1" in at:
        kappa += float(d[at["registration_k1"]][0])
    return Calibration(np.ascontiguousarray(B), s, odo, fish, e, kappa)


MOVED = ("registration", "odometry_measurement", "odometry_registration", "travel")


class _Mover:
    """b's graph (built from `data` calibrated with `cal0`), linearised at `x_hat`, as another
    calibration would have built it (`linear`): the factors that do not read the calibration
    are linearised once; each registration factor's measurement is recalibrated, each odometry
    factor's translation rescaled (a composed relative motion's translation scales with every
    step's), with `focal` (the registration camera's intrinsics refined) each marker corner
    view re-imaged through the other camera, every factor keeping its noise model (the
    odometry covariance's 1/k scaling, a fraction of a percent, is left); the travel
    directions, which read the sections, are rebuilt from the recalibrated input (`cfg` the
    whole graph config)."""

    def __init__(
        self,
        b: Built,
        data: GraphInput,
        cal0: Calibration,
        cfg: GraphConfig,
        x_hat: Any,
        focal: bool = False,
    ) -> None:
        import gtsam

        self.b, self.data, self.cal0, self.cfg, self.x_hat = b, data, cal0, cfg, x_hat
        fixed = gtsam.NonlinearFactorGraph()
        self.moved: list[tuple[str, int, int, int, Array, Any]] = []
        self.corners: list[tuple[int, int, Array, Any]] = []
        for i, kind in enumerate(b.kinds):
            f = b.graph.at(i)
            if kind == "landmark_corners" and focal:
                ka, kb = f.keys()
                self.corners.append((ka, kb, np.asarray(f.measured(), float), f.noiseModel()))
            elif kind not in MOVED:
                fixed.add(f)
            elif kind != "travel":
                ka, kb = f.keys()
                frame = gtsam.Symbol(kb).index()
                self.moved.append((kind, ka, kb, frame, f.measured().matrix(), f.noiseModel()))
        self.fixed = fixed.linearize(x_hat)
        self.ordering = gtsam.Ordering.ColamdNonlinearFactorGraph(b.graph)  # one for all steps

    def linear(self, cal: Calibration) -> Any:
        import gtsam

        from .solve import (
            calibrated_input,
            calibrated_registrations,
            registration_camera_distort,
            registration_camera_undistort,
        )

        qTp = calibrated_registrations(self.data.res, cal)
        k0 = self.cal0.odometry_scale
        ratio = {f"odometry_{u}": k0[u] / cal.odometry_scale.get(u, 1.0) for u in k0}
        graph = gtsam.NonlinearFactorGraph()
        for kind, ka, kb, frame, z, n in self.moved:
            if kind == "registration":
                z = qTp[frame]
            else:
                z = z.copy()
                z[:3, 3] *= ratio[kind]
            graph.add(gtsam.BetweenFactorPose3(ka, kb, gtsam.Pose3(z), n))
        K = gtsam.Cal3_S2(1.0, 1.0, 0.0, 0.0, 0.0)
        if self.corners:  # back to the camera's measurement, then through `cal`'s camera
            c0, c1 = self.cal0, cal
            uv = np.array([c[2] for c in self.corners])
            m = registration_camera_distort(uv, c0.registration_focal, c0.registration_k1)
            uv = registration_camera_undistort(m, c1.registration_focal, c1.registration_k1)
            for (ka, kb, _, n), z in zip(self.corners, uv, strict=True):
                graph.add(gtsam.GenericProjectionFactorCal3_S2(z, n, ka, kb, K))
        if self.cfg.travel.enabled:
            data_j, stage2 = calibrated_input(self.data, cal, self.cfg)
            fresh = Factors()
            ctx = replace(self.b.ctx, data=data_j)
            FAMILIES["travel"](fresh, gtsam.Values(), ctx, stage2)
            graph.push_back(fresh.graph)
        lin = self.fixed.clone()
        lin.push_back(graph.linearize(self.x_hat))
        return lin


def propagated_covariances(
    data: GraphInput,
    cal: Calibration,
    cal_cov: Array,
    cfg: GraphConfig,
    b: Built,
    o: Optimized,
    frames: NDArray[np.int64],
) -> Array:
    """(K, 6, 6) S Σ_c Sᵀ for the sections X(frames) of the second stage (`b`, solved in `o`,
    built from the survey's input `data` calibrated with `cal`; `cfg` the whole graph config):
    the covariance the calibration's uncertainty `cal_cov` adds to each section's marginal
    (module doc)."""
    from gtsam.symbol_shorthand import X as Xk

    t0 = time.perf_counter()
    w, U = np.linalg.eigh(0.5 * (cal_cov + cal_cov.T))
    x_hat = o.result
    poses = [x_hat.atPose3(Xk(int(i))) for i in frames]
    add = np.zeros((len(frames), 6, 6))
    used = 0
    focal = cal_cov.shape[0] > 11 + len(cal.odometry_scale)
    mover = _Mover(b, data, cal, cfg, x_hat, focal)
    for j in np.flatnonzero(w > 0):
        d = np.sqrt(w[j]) * U[:, j]
        step = mover.linear(perturbed(cal, d)).optimize(mover.ordering)
        moved = x_hat.retract(step)
        pairs = zip(poses, frames, strict=True)
        D = np.stack([p.localCoordinates(moved.atPose3(Xk(int(i)))) for p, i in pairs])
        add += D[:, :, None] * D[:, None, :]
        used += 1
    del mover
    heap.release()
    log.info(
        "graph: calibration uncertainty propagated into %d sections' marginals along %d "
        "directions (%.1f s)",
        len(frames),
        used,
        time.perf_counter() - t0,
    )
    return add
