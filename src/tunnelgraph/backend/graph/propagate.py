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
(`perturbed`) changes the whitened residuals of the factors that read it (`_Moves`:
registrations, odometry, marker corners when the registration camera is refined, travel
directions) by Δb_j, their Jacobians held, and one Gauss-Newton step from the second stage's
optimum gives the solution's first-order move D_j = (AᵀA)⁻¹ Aᵀ Δb_j, all directions from one
factorisation of the normal equations (`variance.NormalSolver`); then S Σ_c Sᵀ = Σ_j D_j D_jᵀ.
The stage-2 information about c itself is not counted again: the calibration's σ is the
calibration stage's.
"""

from __future__ import annotations

import logging
import time
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from ... import geometry as geo
from ...records import Calibration
from . import heap
from .families import FAMILIES, Factors

if TYPE_CHECKING:
    from ...config import GraphConfig
    from .families import GraphInput
    from .solve import Built, Optimized
    from .variance import SharedNormal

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


BETWEEN = ("registration", "odometry_measurement", "odometry_registration")


def _whitening(noise: Any, e: Array) -> Array:
    """The matrix a factor's noise model whitens its error `e` with, at that error: the
    square-root information, times the robust loss's square-root weight there (GTSAM's
    `Robust::WhitenSystem`)."""
    import gtsam

    if not isinstance(noise, gtsam.noiseModel.Robust):
        return np.asarray(noise.R(), np.float64)
    base: Any = noise.noise()
    loss: Any = noise.robust()
    R = np.asarray(base.R(), np.float64)
    return np.sqrt(float(loss.weight(float(np.linalg.norm(R @ e))))) * R


class _Moves:
    """b's graph (built from `data` calibrated with `cal0`) at `x_hat`, as another calibration
    would have built it, to first order: the factors that read the calibration keep their
    Jacobians (A, `whitened_system` of them alone) and their whitened residuals move (`db`,
    the change of the right-hand side): each registration's measurement is recalibrated,
    each odometry factor's translation rescaled (a composed relative motion's translation
    scales with every step's), with `focal` (the registration camera's intrinsics refined)
    each marker corner view re-imaged through the other camera; every factor keeps its noise
    model and its robust weight at `x_hat` (the odometry covariance's 1/k scaling, a fraction
    of a percent, is left). The travel directions, which read the sections, are rebuilt from
    the recalibrated input (`cfg` the whole graph config) and linearised at `x_hat`."""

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

        from .solve import registration_camera_distort, registration_camera_undistort
        from .variance import whitened_system

        self.b, self.data, self.cal0, self.cfg, self.x_hat = b, data, cal0, cfg, x_hat
        graph = gtsam.NonlinearFactorGraph()
        between: list[int] = []  # positions in `graph`
        corners: list[int] = []
        self.travel: list[int] = []
        self.travel_keys: list[tuple[int, ...]] = []
        kinds: list[str] = []
        frames: list[int] = []
        z: list[Array] = []
        hx: list[Array] = []
        noise: list[Any] = []
        uv: list[Array] = []
        corner_W: list[Array] = []
        for i, kind in enumerate(b.kinds):
            f = b.graph.at(i)
            if kind in BETWEEN:
                ka, kb = f.keys()
                between.append(graph.size())
                kinds.append(kind)
                frames.append(gtsam.Symbol(kb).index())
                z.append(f.measured().matrix())
                hx.append(x_hat.atPose3(ka).between(x_hat.atPose3(kb)).matrix())
                noise.append(f.noiseModel())
            elif kind == "landmark_corners" and focal:
                corners.append(graph.size())
                uv.append(np.asarray(f.measured(), float))
                corner_W.append(_whitening(f.noiseModel(), f.unwhitenedError(x_hat)))
            elif kind == "travel":
                self.travel.append(graph.size())
                self.travel_keys.append(tuple(f.keys()))
            else:
                continue
            graph.add(f)
        self.A, b0, row_factor = whitened_system(graph, x_hat)
        self.b0 = b0
        self.rows = row_factor.size
        first = np.searchsorted(row_factor, np.arange(graph.size()))
        self.between_rows = first[between][:, None] + np.arange(6)
        self.kinds = np.array(kinds)
        self.frames = np.array(frames, np.int64)
        self.z0 = np.array(z).reshape(-1, 4, 4)
        self.hx = np.array(hx).reshape(-1, 4, 4)
        e0 = geo.log_se3(geo.invert_pose(self.z0) @ self.hx)
        self.W = np.array([_whitening(n, e) for n, e in zip(noise, e0, strict=True)])
        self.W = self.W.reshape(-1, 6, 6)
        self.e_ref = self._between_errors(cal0)
        self.corner_rows = first[corners][:, None] + np.arange(2)
        self.corner_W = np.array(corner_W).reshape(-1, 2, 2)
        # the corner views back as the camera measured them, and through cal0's camera again
        # (the reference the moves are taken from, with the round trip's roundoff)
        c0 = cal0
        uv0 = np.array(uv).reshape(-1, 2)
        self.measured = registration_camera_distort(uv0, c0.registration_focal, c0.registration_k1)
        self.uv_ref = registration_camera_undistort(
            self.measured, c0.registration_focal, c0.registration_k1
        )
        self.travel_rows = np.flatnonzero(np.isin(row_factor, self.travel))

    def _between_errors(self, cal: Calibration) -> Array:
        """(F, 6) the between factors' errors at x_hat with their measurements as `cal`
        gives them (GTSAM's Logmap of z^-1 h(x))."""
        from .solve import calibrated_registrations

        z = self.z0.copy()
        reg = self.kinds == "registration"
        if reg.any():
            z[reg] = calibrated_registrations(self.data.res, cal)[self.frames[reg]]
        k0 = self.cal0.odometry_scale
        for u in k0:
            on = self.kinds == f"odometry_{u}"
            z[on, :3, 3] *= k0[u] / cal.odometry_scale.get(u, 1.0)
        return geo.log_se3(geo.invert_pose(z) @ self.hx)

    def db(self, cal: Calibration) -> Array:
        """The change of the moved factors' whitened right-hand side (rows of A) when `cal`
        replaces the calibration they were built with."""
        import gtsam

        from .solve import calibrated_input, registration_camera_undistort
        from .variance import whitened_system

        out = np.zeros(self.rows)
        de = self._between_errors(cal) - self.e_ref
        out[self.between_rows] = -np.einsum("fij,fj->fi", self.W, de)
        if self.measured.size:  # the camera's measurement through `cal`'s camera
            uv = registration_camera_undistort(
                self.measured, cal.registration_focal, cal.registration_k1
            )
            out[self.corner_rows] = np.einsum("fij,fj->fi", self.corner_W, uv - self.uv_ref)
        if self.travel:
            data_j, stage2 = calibrated_input(self.data, cal, self.cfg)
            fresh = Factors()
            FAMILIES["travel"](fresh, gtsam.Values(), replace(self.b.ctx, data=data_j), stage2)
            keys = [tuple(fresh.graph.at(i).keys()) for i in range(fresh.graph.size())]
            if keys != self.travel_keys:
                raise RuntimeError("the recalibrated travel directions are other factors")
            _, bt, _ = whitened_system(fresh.graph, self.x_hat)
            out[self.travel_rows] = bt - self.b0[self.travel_rows]
        return out


def propagated_covariances(
    data: GraphInput,
    cal: Calibration,
    cal_cov: Array,
    cfg: GraphConfig,
    b: Built,
    o: Optimized,
    frames: NDArray[np.int64],
    shared: SharedNormal | None = None,
) -> Array:
    """(K, 6, 6) S Σ_c Sᵀ for the sections X(frames) of the second stage (`b`, solved in `o`,
    built from the survey's input `data` calibrated with `cal`; `cfg` the whole graph config):
    the covariance the calibration's uncertainty `cal_cov` adds to each section's marginal
    (module doc). `shared`: the factorisation of b's normal equations at o, kept for the
    model test (made here when absent)."""
    from gtsam.symbol_shorthand import X as Xk

    from .variance import Columns, NormalSolver

    t0 = time.perf_counter()
    w, U = np.linalg.eigh(0.5 * (cal_cov + cal_cov.T))
    x_hat = o.result
    focal = cal_cov.shape[0] > 11 + len(cal.odometry_scale)
    mover = _Moves(b, data, cal, cfg, x_hat, focal)
    used = np.flatnonzero(w > 0)
    db = np.stack([mover.db(perturbed(cal, np.sqrt(w[j]) * U[:, j])) for j in used], axis=1)
    g = mover.A.T @ db  # (A^T A) D = A^T db: one Gauss-Newton step per direction
    del mover
    heap.release()
    normal = shared.get() if shared is not None else NormalSolver(b.graph, x_hat)
    step = normal.solve(g)
    del normal
    cols = Columns.of(x_hat)
    keys = np.array([Xk(int(i)) for i in frames], np.uint64)
    at = cols.start[np.searchsorted(cols.keys, keys)]
    D = step[at[:, None] + np.arange(6)]  # (K, 6, directions): Pose3's chart, its retract's
    add = np.einsum("kid,kjd->kij", D, D)
    heap.release()
    log.info(
        "graph: calibration uncertainty propagated into %d sections' marginals along %d "
        "directions (%.1f s)",
        len(frames),
        used.size,
        time.perf_counter() - t0,
    )
    return add
