"""2D-3D registration: exactness, Jacobians, robustness and failure flags."""

from dataclasses import replace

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
    _se3_exp,
    initial_guess,
    pose_sensitivity,
    ray_distortion_jacobian,
    register,
    ring_shape,
    roll_basis,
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


def test_distortion_sensitivity_matches_re_registering_corrected_rays(clean):
    """The registered pose's move per unit of the registration camera's radial distortion
    correction kappa (`pose_sensitivity(distortion=True)`'s last column) against registering
    the rays corrected by +-h (q (1 -+ h |q|^2)) from the same start: within 2 % of the move;
    the other columns are the same as without it."""
    q, p, phi, qTp = frame(clean, 150)
    st = RegistrationSettings(
        focal_px=clean.survey.registration_camera.fx, tol=1e-12, max_iterations=200
    )
    res = register(q, p, phi, qTp, st)
    fields = (p * 0.01)[None]
    S = pose_sensitivity(q, p, phi, res.qTp, fields, st, distortion=True)
    assert S.shape == (6, 2)
    alone = pose_sensitivity(q, p, phi, res.qTp, fields, st)
    np.testing.assert_allclose(S[:, :1], alone, rtol=1e-9, atol=1e-12)
    h = 1e-3
    dq = ray_distortion_jacobian(q)
    a = register(q + h * dq, p, phi, res.qTp, st, anneal=(1.0,))
    b = register(q - h * dq, p, phi, res.qTp, st, anneal=(1.0,))
    E = geo.invert_pose(b.qTp) @ a.qTp
    num = np.r_[geo.log_so3(E[:3, :3]), E[:3, 3]] / (2 * h)
    assert np.linalg.norm(num[3:]) > 0.1  # a depth move of the order of the standoff
    assert np.linalg.norm(S[:, 1] - num) < 0.02 * np.linalg.norm(num), (S[:, 1], num)


def test_ray_distortion_jacobian_undoes_cal3bundler_k1():
    """The rays a camera with GTSAM's Cal3Bundler k1 = kappa (f = 1) gives (as the landmark
    corners' GeneralSFMFactor2Cal3Bundler predicts them: PinholeCamera.project; the Python
    binding's Cal3Bundler.uncalibrate leaves the distortion out), corrected by kappa times
    `ray_distortion_jacobian`, are the true rays to second order in kappa."""
    import gtsam

    rng = np.random.default_rng(3)
    x = rng.uniform(-0.8, 0.8, (50, 2))
    for kappa in (1e-3, -2e-3):
        K = gtsam.Cal3Bundler(1.0, kappa, 0.0, 0.0, 0.0)
        cam = gtsam.PinholeCameraCal3Bundler(gtsam.Pose3(), K)
        q = np.array([cam.project(np.r_[xi, 1.0]) for xi in x])
        back = q + kappa * ray_distortion_jacobian(q)
        assert np.abs(back - x).max() < 10 * kappa**2
        assert np.abs(q - x).max() > 0.2 * abs(kappa)  # the distortion itself is seen


# --- the degenerate roll of a rotationally symmetric ring ---------------------------------------


def _ring(kind, n=720, noise_m=0.0, seed=0):
    """A section in P (plane z = 0.3 m) of a 3 m circle, or of the same circle with a flat floor
    1.8 m below its centre (`kind` "floor"), sorted by ring angle, with point noise."""
    phi = np.linspace(-np.pi, np.pi, n, endpoint=False)
    r = np.full(n, 3.0)
    if kind == "floor":
        r = np.minimum(r, np.where(np.sin(phi) < 0, 1.8 / np.maximum(-np.sin(phi), 1e-9), 9.0))
    p = np.stack([r * np.cos(phi), r * np.sin(phi), np.full(n, 0.3)], axis=1)
    rng = np.random.default_rng(seed)
    return p, p + rng.normal(0.0, noise_m, p.shape) * np.array([1.0, 1.0, 0.0]), phi


def _rays(qTp, p, focal_px, noise_px, seed=1):
    X = p @ qTp[:3, :3].T + qTp[:3, 3]
    rng = np.random.default_rng(seed)
    return X[:, :2] / X[:, 2:3] + rng.normal(0.0, noise_px / focal_px, (p.shape[0], 2))


QTP = geo.make_pose(geo.rot_x(np.radians(1.0)), [0.1, 0.05, 7.0])


def _register_ring(kind, st):
    """Register a `_ring` (1 mm section noise, 0.5 px ray noise) seen from QTP, starting 2 deg
    off in roll and a few cm off in position: (result, rays, model, angles)."""
    p_true, p_model, phi = _ring(kind, noise_m=0.001)
    q = _rays(QTP, p_true, st.focal_px, 0.5)
    start = QTP @ geo.make_pose(geo.rot_z(np.radians(2.0)), [0.02, -0.01, 0.05])
    return register(q, p_model, phi, start, st), q, p_model, phi


def _roll_error_deg(qTp, est):
    """Rotation error about P's z (the ring's axis) of est against qTp."""
    d = geo.invert_pose(qTp) @ est
    return float(np.degrees(geo.log_so3(d[:3, :3])[2]))


def test_a_circular_ring_holds_its_roll_and_says_so():
    """On a circle the roll about the ring's axis is invisible to the camera: the registration
    keeps it at the start value (here 2 deg off), names the free direction and reports it
    with `free_sigma_deg`, and still finds the other five degrees of freedom."""
    st = RegistrationSettings()
    res, q, p_model, phi = _register_ring("circle", st)
    assert res.ok, res.status
    assert res.free is not None
    n = res.free[:3] / np.linalg.norm(res.free[:3])
    assert abs(n[2]) > 0.999  # the ring's axis: P's z
    assert abs(_roll_error_deg(QTP, res.qTp) - 2.0) < 0.05  # held at the start's 2 deg
    d = geo.invert_pose(QTP) @ res.qTp
    # (a ring seen head-on from 7 m trades its tilt against a sideways shift: from this start
    # the unheld registration ends 16 mm off too)
    assert np.linalg.norm(d[:3, 3]) < 0.03
    # The covariance's basis coordinate along the free direction has sigma free_sigma_deg and
    # no correlation with the other five.
    B = roll_basis(ring_shape(p_model, st.shape_harmonics))
    Binv = np.linalg.inv(B)
    cy = Binv @ res.cov @ Binv.T
    assert np.degrees(np.sqrt(cy[0, 0])) == pytest.approx(st.free_sigma_deg, rel=1e-9)
    assert np.abs(cy[0, 1:]).max() < 1e-12
    assert np.all(np.linalg.eigvalsh(res.cov) > 0)
    # The pose sensitivity does not move the held roll either.
    jac = np.stack([p_model * np.array([1.0, 0.0, 0.0])])  # an x-stretch of the model
    S = pose_sensitivity(q, p_model, phi, res.qTp, jac, st, held=True)
    assert abs(S[2, 0]) < 1e-9 * max(np.abs(S).max(), 1.0)


def test_a_ring_with_a_floor_observes_its_roll():
    """The same circle with a flat floor: the shape fixes the roll, nothing is held, and the
    roll comes back from 2 deg off."""
    st = RegistrationSettings()
    res, q, p_model, phi = _register_ring("floor", st)
    assert res.ok, res.status
    assert res.free is None
    assert abs(_roll_error_deg(QTP, res.qTp)) < 0.1


def test_the_noisy_circles_spurious_roll_information_is_not_trusted():
    """Why the test uses the ring's smooth shape: the noisy polyline's own normals claim a roll
    sigma far below a degree on the same circle (the information that let it random-walk)."""
    st = RegistrationSettings()
    p_true, p_model, phi = _ring("circle", noise_m=0.001)
    q = _rays(QTP, p_true, st.focal_px, 0.5)
    unheld = register(q, p_model, phi, QTP, replace(st, degenerate_sigma_deg=1e9))
    assert unheld.free is None
    assert np.degrees(np.sqrt(unheld.cov[2, 2])) < 0.3  # the polyline's claim
    shape = ring_shape(p_model, st.shape_harmonics)
    t = shape.tangents(p_model)
    radial = (p_model - shape.centre) * np.array([1.0, 1.0, 0.0])
    radial /= np.linalg.norm(radial, axis=1)[:, None]
    assert np.abs(np.einsum("ij,ij->i", t, radial)).max() < 0.01  # smooth: tangent to the circle


def test_ring_shape_tangents_of_an_ellipse():
    a, b = 3.0, 2.0
    phi = np.linspace(-np.pi, np.pi, 400, endpoint=False)
    p = np.stack([a * np.cos(phi), b * np.sin(phi), np.zeros_like(phi)], axis=1) + [0.4, -0.2, 1.0]
    t = ring_shape(p, 8).tangents(p)
    want = np.stack([-a * np.sin(phi), b * np.cos(phi), np.zeros_like(phi)], axis=1)
    want /= np.linalg.norm(want, axis=1)[:, None]
    assert np.abs(np.abs(np.einsum("ij,ij->i", t, want)) - 1.0).max() < 1e-3


@pytest.mark.parametrize("scale", [0.0, 1e-9, 1e-4, 0.05, 1.5])
def test_the_lm_step_is_the_se3_exponential(scale):
    """`_se3_exp` (the LM step) against the SE(3) exponential from its definition:
    (Exp(omega), J_l(omega) v), J_l = sum_k [omega]x^k / (k + 1)! (the series, to convergence)."""
    rng = np.random.default_rng(3)
    xi = rng.normal(size=6) * scale
    K = geo.skew(xi[:3])
    J, term = np.zeros((3, 3)), np.eye(3)
    for k in range(60):
        J += term
        term = term @ K / (k + 2)
    want = geo.make_pose(geo.exp_so3(xi[:3]), J @ xi[3:])
    assert np.allclose(_se3_exp(xi), want, rtol=0, atol=1e-14)
