"""The registration's error and its claimed sigma when the section (the model) is noisy
(issue 14 diagnosis: errors in the model, not only in the rays).

    .venv/bin/python tools/diag_registration_model_noise.py [--draws 30]

A constructed ring (3 m x 3 m circle, 3 m x 2 m ellipse) in the laser plane 0.45 m ahead of
P, seen 8 m ahead by a 1620 px camera: rays of the true ring (450, 0.3 px noise); the model is
the ring's 900 points with radial noise (triangulation), optionally smoothed by a moving
average over +-k neighbours (Cartesian, so it shrinks curved parts) before registering from a
pose 0.3 deg / 2 cm off. Per case over `--draws` noise draws: the RMS error per axis
(rotation deg about P's x, y, z = the ring's axis; translation mm) and the median sigma the
registration claims. The front-end registers on the unsmoothed section (k = 0): its claimed
sigmas take the model as exact, so a model's mm of noise, which tilt each segment's normal by
degrees, both move the pose and pass for information (on the circle, for the roll, which its
shape does not fix at all). Prints a markdown table.
"""

from __future__ import annotations

import argparse

import numpy as np

from tunnelgraph import geometry as geo
from tunnelgraph.frontend.registration import RegistrationSettings, register

FOCAL_PX = 1620.0


def ring(ry: float, noise_m: float, seed: int) -> tuple[np.ndarray, ...]:
    """(rays on z = 1, model points, their ring angles, the true qTp)."""
    rng = np.random.default_rng(seed)
    phi = np.linspace(-np.pi, np.pi, 900, endpoint=False)
    true = np.stack([3.0 * np.cos(phi), ry * np.sin(phi), np.full(phi.shape, 0.45)], axis=1)
    scale = 1.0 + rng.normal(0.0, noise_m / 3.0, phi.shape)
    model = true * np.stack([scale, scale, np.ones_like(scale)], axis=1)
    qTp = geo.make_pose(geo.rot_y(0.02), [0.1, -0.3, 8.0])
    X = true[::2] @ qTp[:3, :3].T + qTp[:3, 3]
    q = X[:, :2] / X[:, 2:3] + rng.normal(0.0, 0.3 / FOCAL_PX, (len(X), 2))
    return q, model, phi, qTp


def smooth(model: np.ndarray, k: int) -> np.ndarray:
    """Moving average over +-k neighbours around the closed ring."""
    if k == 0:
        return model
    w = np.ones(2 * k + 1) / (2 * k + 1)
    ext = np.concatenate([model[-k:], model, model[:k]])
    return np.stack([np.convolve(ext[:, c], w, mode="valid") for c in range(3)], axis=1)


def perturbed(T: np.ndarray, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed + 1000)
    w, v = rng.normal(size=3), rng.normal(size=3)
    w *= np.deg2rad(0.3) / np.linalg.norm(w)
    v *= 0.02 / np.linalg.norm(v)
    return T @ geo.make_pose(geo.exp_so3(w), v)


def case(ry: float, noise_m: float, k: int, draws: int) -> tuple[np.ndarray, np.ndarray]:
    errs, sigmas = [], []
    st = RegistrationSettings(focal_px=FOCAL_PX)
    for seed in range(draws):
        q, model, phi, qTp = ring(ry, noise_m, seed)
        res = register(q, smooth(model, k), phi, perturbed(qTp, seed), st)
        E = geo.invert_pose(qTp) @ res.qTp
        errs.append(np.r_[np.degrees(geo.log_so3(E[:3, :3])), 1e3 * E[:3, 3]])
        s = np.sqrt(np.clip(np.diag(res.cov), 0, None))
        sigmas.append(np.r_[np.degrees(s[:3]), 1e3 * s[3:]])
    return np.sqrt(np.mean(np.square(errs), axis=0)), np.median(sigmas, axis=0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--draws", type=int, default=30, help="noise draws per case")
    a = ap.parse_args()
    print(
        "| ring | model noise mm | smoothing k | RMS error rx / ry / rz deg | claimed σ deg "
        "| RMS error tx / ty / tz mm | claimed σ mm |"
    )
    print("|---|---|---|---|---|---|---|")
    for name, ry in (("circle 3 m", 3.0), ("ellipse 3 x 2 m", 2.0)):
        for noise, k in ((0.0, 0), (0.001, 0), (0.003, 0), (0.003, 2)):
            rms, sig = case(ry, noise, k, a.draws)
            print(
                f"| {name} | {1e3 * noise:.0f} | {k} | "
                + " / ".join(f"{x:.3f}" for x in rms[:3])
                + " | "
                + " / ".join(f"{x:.3f}" for x in sig[:3])
                + " | "
                + " / ".join(f"{x:.1f}" for x in rms[3:])
                + " | "
                + " / ".join(f"{x:.1f}" for x in sig[3:])
                + " |"
            )


if __name__ == "__main__":
    main()
