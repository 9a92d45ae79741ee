"""2D-3D registration: exactness, Jacobians, robustness and failure flags."""

import numpy as np
import pytest

from tunnelgraph import geometry as geo
from tunnelgraph.frontend.registration import (
    AMBIGUOUS,
    TOO_FEW,
    RegistrationSettings,
    _jacobian,
    _model_segments,
    _residuals,
    initial_guess,
    pose_sensitivity,
    register,
)
from tunnelgraph.sim.simulate import simulate

from conftest import NOISE_FREE, tiny


@pytest.fixture(scope="module")
def clean():
    cfg = tiny(**NOISE_FREE, laser={"points_per_ring": 720})
    sim = simulate(cfg)
    return sim


def frame(sim, i):
    s, t = sim.survey, sim.truth
    p = sim.p_true_points[i]
    phi = np.arctan2(p[:, 1], p[:, 0])
    o = np.argsort(phi)
    q = s.registration_camera.normalized(s.frames.q_pixels(i))
    qTp = geo.invert_pose(t.wTq[i]) @ t.wTp[i]
    return q, p[o], phi[o], qTp


def settings(sim):
    return RegistrationSettings(focal_px=sim.survey.registration_camera.fx)


def perturb(T, rot_deg, trans_m, seed=0):
    rng = np.random.default_rng(seed)
    w = rng.normal(size=3)
    w *= np.deg2rad(rot_deg) / np.linalg.norm(w)
    v = rng.normal(size=3)
    v *= trans_m / np.linalg.norm(v)
    return T @ geo.make_pose(geo.exp_so3(w), v)


def errors(a, b):
    d = geo.invert_pose(a) @ b
    return np.degrees(geo.rotation_angle(d[:3, :3])), np.linalg.norm(d[:3, 3])


@pytest.mark.parametrize("i", [60, 150, 250])
def test_noise_free_registration_is_exact(clean, i):
    q, p, phi, qTp = frame(clean, i)
    res = register(q, p, phi, perturb(qTp, 1.0, 0.05), settings(clean))
    assert res.ok, res.status
    rot, tr = errors(qTp, res.qTp)
    # The model is the exact ring sampled every 0.5 deg, the rays are float32 pixels.
    assert rot < 0.02 and tr < 2e-3


def test_global_initialisation_finds_the_pose(clean):
    q, p, phi, qTp = frame(clean, 200)
    res = initial_guess(q, p, phi, settings(clean), qTp[:3, :3] @ geo.rot_x(np.deg2rad(1)))
    assert res.ok
    rot, tr = errors(qTp, res.qTp)
    assert rot < 0.05 and tr < 5e-3


def test_jacobian_matches_numerical_derivative(clean):
    q, p, phi, qTp = frame(clean, 130)
    T = perturb(qTp, 0.5, 0.02, seed=3)
    a, b, ok = _model_segments(p, phi, 4.0)
    r0, nrm, foot = _residuals(T, q, a, b, ok)
    J = _jacobian(T, foot, nrm)
    eps = 1e-7
    num = np.zeros_like(J)
    for k in range(6):
        xi = np.zeros(6)
        xi[k] = eps
        Tp = T @ geo.make_pose(geo.exp_so3(xi[:3]), xi[3:])
        Tm = T @ geo.make_pose(geo.exp_so3(-xi[:3]), -xi[3:])
        # Same association (feet and normals fixed), as in the linearisation.
        rp = np.einsum("ij,ij->i", nrm, q - _proj(Tp, foot))
        rm = np.einsum("ij,ij->i", nrm, q - _proj(Tm, foot))
        num[:, k] = (rp - rm) / (2 * eps)
    assert np.allclose(J, num, atol=1e-6 * np.abs(num).max())


def _proj(T, p):
    X = p @ T[:3, :3].T + T[:3, 3]
    return X[:, :2] / X[:, 2:3]


def test_robust_to_spurious_rays(clean):
    q, p, phi, qTp = frame(clean, 200)
    rng = np.random.default_rng(1)
    lo, hi = q.min(axis=0), q.max(axis=0)
    junk = rng.uniform(lo, hi, (len(q) // 10, 2))
    res = register(np.vstack([q, junk]), p, phi, perturb(qTp, 0.5, 0.03), settings(clean))
    assert res.ok
    rot, tr = errors(qTp, res.qTp)
    assert rot < 0.1 and tr < 0.01
    assert 0.86 < res.inlier_ratio < 0.95  # the junk (1 in 11 rays) is recognised


def test_covariance_is_symmetric_positive(clean):
    q, p, phi, qTp = frame(clean, 200)
    res = register(q, p, phi, qTp, settings(clean))
    assert np.allclose(res.cov, res.cov.T)
    assert np.all(np.linalg.eigvalsh(res.cov) > 0)


def test_failures_are_flagged(clean):
    q, p, phi, qTp = frame(clean, 200)
    st = settings(clean)
    assert register(q[:10], p, phi, qTp, st).status == TOO_FEW
    # Only a short arc of the ring in view: the pose is not determined.
    uv = q * st.focal_px
    short = q[(uv[:, 0] > np.percentile(uv[:, 0], 90))]
    res = register(short, p, phi, qTp, st)
    assert not res.ok and res.status in (AMBIGUOUS, "poor_fit")


def test_pose_sensitivity_matches_re_registering_the_moved_section(clean):
    """The registered pose's first-order move when the section's points move along a smooth
    field (`pose_sensitivity`, implicit function theorem at the optimum) against registering
    the section moved +-h from the same start: within 2 % of the move."""
    q, p, phi, qTp = frame(clean, 150)
    st = RegistrationSettings(
        focal_px=clean.survey.registration_camera.fx, tol=1e-12, max_iterations=200
    )
    res = register(q, p, phi, qTp, st)
    r = np.hypot(p[:, 0], p[:, 1])
    fields = np.stack(
        [
            p * 0.01,  # a scale
            np.stack([np.cos(phi) ** 2, np.sin(2 * phi), 0 * phi], axis=1) * 0.01,
            np.stack([0 * phi, 0.01 * r * np.cos(phi), 0 * phi], axis=1),
        ]
    )
    S = pose_sensitivity(q, p, phi, res.qTp, fields, st)
    assert S.shape == (6, 3)
    h = 1e-3
    for j in range(3):
        a = register(q, p + h * fields[j], phi, res.qTp, st, anneal=(1.0,))
        b = register(q, p - h * fields[j], phi, res.qTp, st, anneal=(1.0,))
        E = geo.invert_pose(b.qTp) @ a.qTp
        num = np.r_[geo.log_so3(E[:3, :3]), E[:3, 3]] / (2 * h)
        assert np.linalg.norm(num) > 1e-3
        assert np.linalg.norm(S[:, j] - num) < 0.02 * np.linalg.norm(num), (S[:, j], num)
