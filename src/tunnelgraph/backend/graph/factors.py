"""Error functions and GTSAM factors of the graph that are not native: the calibrated
registration, the scaled odometry and the joint smoothness, each a pure error function with
analytic Jacobians (checked against numerical derivatives in the tests) wrapped in a
`gtsam.CustomFactor`; and the noise models every family shares.

Tangent conventions: GTSAM Pose3, [rotation, translation], right perturbation.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ...config import RobustConfig
from ...errors import TunnelgraphError

Array = np.ndarray


def robust(base, cfg: RobustConfig):  # type: ignore[no-untyped-def]
    """`base` wrapped in the configured robust loss (every measurement factor uses this);
    with `gnc` the factor stays least squares (the GNC optimiser weights it, `solve.optimize`)."""
    import gtsam

    if cfg.loss in ("none", "gnc"):
        return base
    m = gtsam.noiseModel.mEstimator
    losses: dict[str, type[m.Huber] | type[m.Cauchy]] = {"huber": m.Huber, "cauchy": m.Cauchy}
    loss = losses.get(cfg.loss)
    if loss is None:
        raise TunnelgraphError(f"unknown robust loss {cfg.loss!r}")
    return gtsam.noiseModel.Robust.Create(loss.Create(cfg.k), base)


def noise(cov: Array, cfg: RobustConfig, scale: float = 1.0):  # type: ignore[no-untyped-def]
    """A robust Gaussian noise model of covariance `cov` times scale^2."""
    import gtsam

    base = gtsam.noiseModel.Gaussian.Covariance(np.asarray(cov, float) * scale**2)
    return robust(base, cfg)


def calibrated_registration_error(
    qTp: Array,
    R: Array,
    X: Array,
    B: Array,
    s: float,
    want_jacobians: bool = True,
    S: Array | None = None,
    c: Array | None = None,
) -> tuple[Array, list[Array]]:
    """Error and Jacobians of the registration with the cross-section's calibration (B, s).

    B: the systematic pose error of the triangulated section in P (e.g. a tilted laser plane);
    s: its scale error (a fisheye focal-length error scales the ring's radius; rays graze the
    lining at ~84 deg, so 0.1 % of focal length is ~1.5 % of radius). A ring s times too large
    projects like the true ring s times farther away, so the registration measures the relative
    pose R^-1 X B with its translation scaled by s: e = Log(qTp^-1 S_s(R^-1 X B)),
    S_s(Rd, td) = (Rd, s td). Tangent [rotation, translation], right perturbations of R, X, B;
    d S_s / d D = diag(I, s I), d S_s / d s = [0; Rd^T td].

    With the fisheye's intrinsics correction c (K,) and the registration's sensitivity S
    (6, K) to them (front-end), the registration the corrected camera would have given is
    qTp Exp(S c): e = Log((qTp Exp(S c))^-1 S_s(R^-1 X B)); a fifth Jacobian (6, K) by c."""
    import gtsam

    Fm: dict[str, Any] = {"order": "F"}
    H1, H2 = np.zeros((6, 6), **Fm), np.zeros((6, 6), **Fm)
    H3, H4 = np.zeros((6, 6), **Fm), np.zeros((6, 6), **Fm)
    H5, H6 = np.zeros((6, 6), **Fm), np.zeros((6, 6), **Fm)
    Hl = np.zeros((6, 6), **Fm)
    Rp, Xp, Bp, Mp = gtsam.Pose3(R), gtsam.Pose3(X), gtsam.Pose3(B), gtsam.Pose3(qTp)
    Hm = None
    if S is not None and c is not None:
        He, Hc = np.zeros((6, 6), **Fm), np.zeros((6, 6), **Fm)
        Hu = np.zeros((6, 6), **Fm)
        dM = gtsam.Pose3.Expmap(np.asarray(S, float) @ np.asarray(c, float), He)
        Mp = Mp.compose(dM, Hu, Hc)  # d M / d dM = Hc
        Hm = Hc @ He @ np.asarray(S, float)  # d M / d c
    XB = Xp.compose(Bp, H1, H2)  # d XB / d X, d XB / d B
    D = Rp.between(XB, H3, H4)  # d D / d R, d D / d XB
    Dm = D.matrix()
    F = gtsam.Pose3(gtsam.Rot3(Dm[:3, :3]), s * Dm[:3, 3])
    E = Mp.between(F, H5, H6)  # d E / d M = H5, d E / d F = H6
    e = gtsam.Pose3.Logmap(E, Hl)
    if not want_jacobians:
        return e, []
    A = Hl @ H6
    AD = A.copy()
    AD[:, 3:] *= s  # A diag(I, s I)
    Js = A[:, 3:] @ (Dm[:3, :3].T @ Dm[:3, 3])
    J = [AD @ H3, AD @ H4 @ H1, AD @ H4 @ H2, Js.reshape(6, 1)]
    if Hm is not None:
        J.append(Hl @ H5 @ Hm)
    return e, J


def focal_sensitivity(qTp: Array) -> Array:
    """(..., 6) the registrations' (..., 4, 4) first-order move per unit relative focal
    correction e of the registration camera. A pinhole whose focal length is 1 + e times the
    assumed one images a point (x, y, z) exactly as the assumed camera images (x, y, z /
    (1 + e)): the registration saw the ring's depth 1 / (1 + e) times the true one (the ring
    nearly faces the camera, so its shape is kept), and the corrected pose moves the
    translation by (0, 0, e t_z) in the camera frame Q, i.e. qTp Exp([0, R^T e_z t_z e])."""
    qTp = np.asarray(qTp, float)
    out = np.zeros(qTp.shape[:-2] + (6,))
    out[..., 3:] = qTp[..., 2, :3] * qTp[..., 2, 3][..., None]  # R^T e_z = R's third row
    return out


def registration_camera_value(distortion: bool):  # type: ignore[no-untyped-def]
    """The registration camera's intrinsics variable at the survey's calibration, in units of
    its focal on the normalised plane: a Cal3f (f = 1 + e), or with its radial distortion
    refined a Cal3Bundler (f = 1 + e, k1 = kappa, k2 held at 0; principal point 0, fixed)."""
    import gtsam

    if distortion:
        return gtsam.Cal3Bundler(1.0, 0.0, 0.0, 0.0, 0.0)
    return gtsam.Cal3f(1.0, 0.0, 0.0)


def registration_camera_params(values, kF: int, distortion: bool) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    """(e, kappa) of the registration camera's intrinsics variable (`registration_camera_value`)
    in `values`; kappa 0 for a Cal3f."""
    if distortion:
        c = values.atCal3Bundler(kF)
        return float(c.fx() - 1.0), float(c.k1())
    return float(values.atCal3f(kF).fx() - 1.0), 0.0


def calibrated_factor(  # type: ignore[no-untyped-def]
    noise,
    kR: int,
    kX: int,
    kB: int,
    kS: int,
    qTp: Array,
    kC: int | None = None,
    S=None,
    kF: int | None = None,
    Sk=None,
):
    """The registration with the section's calibration (B, s) and, with `kC`, the fisheye's
    intrinsics correction c (a VectorK) moving it by its sensitivity S (6, K); with `kF`, the
    registration camera's intrinsics (`registration_camera_value`): its focal f = 1 + e moving
    it by `focal_sensitivity` e and, with `Sk` (6, 1) (the front-end's sensitivity to the
    camera's radial distortion; the variable then a Cal3Bundler), its k1 = kappa moving it by
    Sk kappa. Every correction enters one Exp: qTp Exp(S c + S_f e + S_k kappa); the
    Cal3Bundler's k2 moves nothing (a zero column)."""
    import gtsam

    keys = [kR, kX, kB, kS] + ([] if kC is None else [kC]) + ([] if kF is None else [kF])
    cols = [] if kC is None else [np.asarray(S, float)]
    dist = kF is not None and Sk is not None
    if kF is not None:
        cols.append(focal_sensitivity(qTp).reshape(6, 1))
    if dist:
        cols.append(np.nan_to_num(np.asarray(Sk, float).reshape(6, 1)))
    Sm = np.hstack(cols) if cols else None
    nc = 0 if kC is None else cols[0].shape[1]  # the fisheye's columns of Sm

    def error(this, values, jacobians):  # type: ignore[no-untyped-def]
        R = values.atPose3(kR).matrix()
        X = values.atPose3(kX).matrix()
        B = values.atPose3(kB).matrix()
        s = float(values.atVector(kS)[0])
        parts = [] if kC is None else [values.atVector(kC)]
        if kF is not None:
            e_f, kappa = registration_camera_params(values, kF, dist)
            parts.append(np.array([e_f, kappa]) if dist else np.array([e_f]))
        c = np.concatenate(parts) if parts else None
        e, J = calibrated_registration_error(qTp, R, X, B, s, jacobians is not None, Sm, c)
        if jacobians is not None:
            for j, Jj in enumerate(J[:4]):
                jacobians[j] = Jj
            if c is not None:
                if kC is not None:
                    jacobians[4] = np.ascontiguousarray(J[4][:, :nc])
                if kF is not None:
                    Jf = J[4][:, nc:]
                    if dist:  # (f, k1, k2)
                        Jf = np.hstack([Jf, np.zeros((6, 1))])
                    jacobians[len(keys) - 1] = np.ascontiguousarray(Jf)
        return e

    return gtsam.CustomFactor(noise, keys, error)


def focal_prior_factor(noise, kF: int):  # type: ignore[no-untyped-def]
    """The registration camera's focal (a Cal3f, in units of the survey's focal) held to 1 by
    `noise` (GTSAM has no prior factor for Cal3f in Python): e = f - 1, d e / d f = 1."""
    import gtsam

    def error(this, values, jacobians):  # type: ignore[no-untyped-def]
        if jacobians is not None:
            jacobians[0] = np.ones((1, 1))
        return np.array([values.atCal3f(kF).fx() - 1.0])

    return gtsam.CustomFactor(noise, [kF], error)


def scaled_odometry_factor(noise, ka: int, kb: int, kk: int, T: Array):  # type: ignore[no-untyped-def]
    """Telemetry odometry T (a <- b) whose translation is k times the true one (optical-flow
    scale error): e = Log(T^-1 S_k(A^-1 B)), the registration's error with B = I."""
    import gtsam

    eye = np.eye(4)

    def error(this, values, jacobians):  # type: ignore[no-untyped-def]
        A = values.atPose3(ka).matrix()
        B = values.atPose3(kb).matrix()
        k = float(values.atVector(kk)[0])
        e, J = calibrated_registration_error(T, A, B, eye, k, jacobians is not None)
        if jacobians is not None:
            jacobians[0], jacobians[1], jacobians[2] = J[0], J[1], J[3]
        return e

    return gtsam.CustomFactor(noise, [ka, kb, kk], error)


def smoothness_error(
    A: Array, B: Array, C: Array, want_jacobians: bool = True
) -> tuple[Array, list[Array]]:
    """Equal relative motion over two equal steps A -> B -> C (constant velocity and turn
    rate, i.e. a straight line or a constant-curvature arc): e = Log((A^-1 B)^-1 (B^-1 C)),
    tangent [rotation, translation], right perturbations. Jacobians by the chain rule through
    GTSAM's Pose3 Jacobians."""
    import gtsam

    Fm: dict[str, Any] = {"order": "F"}
    Ha1, Hb1, Hb2, Hc2 = (np.zeros((6, 6), **Fm) for _ in range(4))
    H1, H2, Hl = (np.zeros((6, 6), **Fm) for _ in range(3))
    Ap, Bp, Cp = gtsam.Pose3(A), gtsam.Pose3(B), gtsam.Pose3(C)
    T1 = Ap.between(Bp, Ha1, Hb1)
    T2 = Bp.between(Cp, Hb2, Hc2)
    E = T1.between(T2, H1, H2)
    e = gtsam.Pose3.Logmap(E, Hl)
    if not want_jacobians:
        return e, []
    L1, L2 = Hl @ H1, Hl @ H2
    return e, [L1 @ Ha1, L1 @ Hb1 + L2 @ Hb2, L2 @ Hc2]


def smoothness_factor(noise, ka: int, kb: int, kc: int):  # type: ignore[no-untyped-def]
    import gtsam

    def error(this, values, jacobians):  # type: ignore[no-untyped-def]
        P = [values.atPose3(k).matrix() for k in (ka, kb, kc)]
        e, J = smoothness_error(*P, want_jacobians=jacobians is not None)
        if jacobians is not None:
            jacobians[0], jacobians[1], jacobians[2] = J
        return e

    return gtsam.CustomFactor(noise, [ka, kb, kc], error)


def calibrated_bearing_error(
    X: Array,
    point: Array,
    c: Array,
    b0: Array,
    J: Array,
    want_jacobians: bool = True,
) -> tuple[Array, list[Array]]:
    """A fisheye bearing to a point with the fisheye's intrinsics correction c: the measured
    direction m = normalise(b0 + J c) (b0 through the survey's fisheye, J (3, K) its
    sensitivity to c), the predicted u = Unit3(R^T (point - t)), e = m.errorVector(u) (2,).
    Jacobians (right perturbation of the pose [rotation, translation]): d p / d omega = [p]x,
    d p / d v = -I, d p / d point = R^T (p = R^T (point - t)); d m / d c = (I - m m^T) J / |b0
    + J c| taken into m's tangent by its basis; then GTSAM's Unit3 Jacobians."""
    import gtsam

    from ... import geometry as geo

    X = np.asarray(X, float)
    R, t = X[:3, :3], X[:3, 3]
    p = R.T @ (np.asarray(point, float) - t)
    w = np.asarray(b0, float) + np.asarray(J, float) @ np.asarray(c, float)
    nw = float(np.linalg.norm(w))
    m = gtsam.Unit3(w / nw)
    Fm: dict[str, Any] = {"order": "F"}
    Hu = np.zeros((2, 3), **Fm)
    u = gtsam.Unit3.FromPoint3(p, Hu)
    Hm = np.zeros((2, 2), **Fm)
    He = np.zeros((2, 2), **Fm)
    e = np.asarray(m.errorVector(u, Hm, He), float).reshape(2)
    if not want_jacobians:
        return e, []
    A = He @ Hu
    JX = np.hstack([A @ geo.skew(p), -A])
    Jp = A @ R.T
    mv = w / nw
    dm = (np.eye(3) - np.outer(mv, mv)) @ np.asarray(J, float) / nw
    Jc = Hm @ (np.asarray(m.basis(), float).T @ dm)
    return e, [JX, Jp, Jc]


def calibrated_bearing_factor(  # type: ignore[no-untyped-def]
    noise, kx: int, kl: int, kc: int, b0: Array, J: Array
):
    """`calibrated_bearing_error` as a factor on a camera pose, a point and the fisheye's
    intrinsics correction (a Vector4)."""
    import gtsam

    b0_, J_ = np.asarray(b0, float), np.asarray(J, float)

    def error(this, values, jacobians):  # type: ignore[no-untyped-def]
        X = values.atPose3(kx).matrix()
        pt = values.atPoint3(kl)
        c = values.atVector(kc)
        e, Js = calibrated_bearing_error(X, pt, c, b0_, J_, jacobians is not None)
        if jacobians is not None:
            jacobians[0], jacobians[1], jacobians[2] = Js
        return e

    return gtsam.CustomFactor(noise, [kx, kl, kc], error)
