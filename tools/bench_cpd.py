"""Benchmark the eq. 8 translation-only CPD against probreg and ICP: accuracy and speed.

    PYTHONPATH=src python tools/bench_cpd.py [--pairs 30] [--points 720] [--noise-mm 3]

probreg is optional (install it in a scratch venv only, it is not a project dependency):

    python3 -m venv /tmp/probreg_env && /tmp/probreg_env/bin/pip install probreg numpy scipy
    PYTHONPATH=src /tmp/probreg_env/bin/python tools/bench_cpd.py

Scene: a straight horseshoe tunnel (flat floor 8.8 m wide, walls +-4.4 m up to 2 m, semicircular
arch of radius 4.4 m; axis +z), one laser ring per section cast from a camera that wanders
+-5 cm laterally and vertically, rings ell = 0.1 m apart, placed with exact poses. The lining is
fixed, so the true displacement of every pair is exactly (0, 0, ell): any lateral component is
estimator error. Each ring is sampled uniformly in ray angle from its own camera (as a fisheye
does), so consecutive rings sample the lining at different places. Data set X: the later ring
(M points), centroids Y: the earlier ring (N points), both subsampled with
`tunnelgraph.rings.subsample`.

Columns: tilt = angle of t to the true axis; spread = angle of each unit d to the mean of all d
(the paper's Table I statistic, mean +- std); axial = |t_z - ell|; agreement = max abs(t - t_ours)
against our CPD with the same inputs and settings. Prints markdown tables; writes no files.

probreg has no translation-only CPD. Its rows: (1) probreg's E-step with an R = I, s = 1 M-step
(checks our E-step and speed), (2) its RigidCPD with update_scale=False and (3) with the scale
free. Note on (2), probreg 0.3.8: the fixed-scale sigma2 update is
(tr_xp1x + tr_yp1y - tr_atr) / (Np D), missing the factor 2 on tr_atr, so sigma2 never shrinks
(X = Y + t exactly: sigma2 stays ~6 m^2, t off by ~28 mm); the row shows that, not rigid CPD.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from tunnelgraph.rings import angles_to_mean, cpd_translation, mean_direction, subsample

Array = NDArray[np.float64]
HALF_WIDTH, WALL, RADIUS = 4.4, 2.0, 4.4  # m; arch centre at (0, WALL)


def horseshoe_rays(u0: float, v0: float, n: int) -> Array:
    """(n, 2) lining points (u lateral, v up; m) hit by n rays at even angles from (u0, v0)."""
    phi = -np.pi + (np.arange(n) + 0.5) * 2.0 * np.pi / n
    dx, dy = np.cos(phi), np.sin(phi)
    best = np.full(n, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -v0 / dy  # floor v = 0
        best = np.where((t > 0) & (np.abs(u0 + t * dx) <= HALF_WIDTH), np.minimum(best, t), best)
        for sign in (1.0, -1.0):  # walls
            t = (sign * HALF_WIDTH - u0) / dx
            v = v0 + t * dy
            best = np.where((t > 0) & (v >= 0) & (v <= WALL), np.minimum(best, t), best)
        oy = v0 - WALL  # arch
        b = u0 * dx + oy * dy
        t = -b + np.sqrt(b * b - (u0 * u0 + oy * oy - RADIUS * RADIUS))
        best = np.where((t > 0) & (v0 + t * dy >= WALL), np.minimum(best, t), best)
    return np.column_stack([u0 + best * dx, v0 + best * dy])


def make_rings(
    n_rings: int, points: int, noise: float, outliers: float, ell: float, seed: int
) -> list[Array]:
    """Placed rings (points, 3) in the tunnel frame, ell apart along +z, noisy, with outliers."""
    rng = np.random.default_rng(seed)
    rings = []
    for i in range(n_rings):
        u0, v0 = rng.uniform(-0.05, 0.05), 2.5 + rng.uniform(-0.05, 0.05)
        uv = horseshoe_rays(u0, v0, points)
        p = np.column_stack([uv, np.full(points, i * ell)]) + rng.normal(0.0, noise, (points, 3))
        k = int(round(outliers * points))
        if k:  # spurious points (reflections, lamps) anywhere inside the section's box
            j = rng.choice(points, k, replace=False)
            p[j, 0] = rng.uniform(-HALF_WIDTH, HALF_WIDTH, k)
            p[j, 1] = rng.uniform(0.0, WALL + RADIUS, k)
            p[j, 2] = i * ell + rng.normal(0.0, 0.05, k)
        rings.append(p)
    return rings


# ---- estimators: f(X data (M, 3), Y centroids (N, 3)) -> (t (3,), iterations) -----------------

Estimator = Callable[[Array, Array], tuple[Array, int]]


def ours(w: float, axis: Array | None = None) -> Estimator:
    def f(X: Array, Y: Array) -> tuple[Array, int]:
        t0 = X.mean(0) - Y.mean(0) if axis is not None else None
        r = cpd_translation(X, Y, t0=t0, w=w, axis=axis)
        return r.t, r.iterations

    return f


def ours_symmetric(w: float, n: int, m: int) -> Callable[[Array, Array], tuple[Array, int]]:
    """Needs the full rings: called with (later ring, earlier ring) before subsampling."""

    def f(B: Array, A: Array) -> tuple[Array, int]:
        r1 = cpd_translation(subsample(B, m), subsample(A, n), w=w)
        r2 = cpd_translation(subsample(A, m), subsample(B, n), w=w)
        return 0.5 * (r1.t - r2.t), r1.iterations + r2.iterations

    return f


def icp_translation(
    X: Array, Y: Array, max_iter: int = 100, tol: float = 1e-8
) -> tuple[Array, int]:
    """Point-to-point ICP, translation only: each centroid y + t to its nearest data point."""
    tree = cKDTree(X)
    t = np.zeros(3)
    it = 0
    while it < max_iter:
        it += 1
        _, j = tree.query(Y + t)
        t_new = (X[j] - Y).mean(axis=0)
        done = np.linalg.norm(t_new - t) <= tol
        t = t_new
        if done:
            break
    return t, it


def probreg_estimators(w: float) -> dict[str, Estimator]:
    """probreg's rigid CPD (R free, s = 1) and a translation-only variant on probreg's E-step."""
    try:
        from probreg import cpd as pcpd
        from probreg import transformation as ptf
    except ImportError:
        return {}

    class TranslationCPD(pcpd.RigidCPD):  # probreg E-step, M-step with R = I, s = 1
        @staticmethod
        def _maximization_step(source, target, estep_res, sigma2_p=None, update_scale=False, xp=np):
            pt1, p1, px, n_p = estep_res
            mu_x = px.sum(axis=0) / n_p
            mu_y = source.T @ p1 / n_p
            t = mu_x - mu_y
            xh, yh = target - mu_x, source - mu_y
            tr_a = np.trace(px.T @ yh - np.outer(mu_x, p1 @ yh))
            tr_x = np.sum(pt1 * np.einsum("ij,ij->i", xh, xh))
            tr_y = np.sum(p1 * np.einsum("ij,ij->i", yh, yh))
            sigma2 = max((tr_x - 2.0 * tr_a + tr_y) / (n_p * 3), np.finfo(np.float32).eps)
            q = (tr_x - 2.0 * tr_a + tr_y) / (2.0 * sigma2) + 3 * n_p * 0.5 * np.log(sigma2)
            return pcpd.MstepResult(ptf.RigidTransformation(np.eye(3), t, 1.0), sigma2, q)

    def translation(X: Array, Y: Array) -> tuple[Array, int]:
        counter = {"n": 0}
        reg = TranslationCPD(Y, update_scale=False)
        reg.set_callbacks([lambda _tf: counter.__setitem__("n", counter["n"] + 1)])
        res = reg.registration(X, w=w, maxiter=100, tol=1e-10)
        return np.asarray(res.transformation.t), counter["n"]

    def rigid(update_scale: bool) -> Estimator:
        def f(X: Array, Y: Array) -> tuple[Array, int]:
            counter = {"n": 0}
            reg = pcpd.RigidCPD(Y, update_scale=update_scale)
            reg.set_callbacks([lambda _tf: counter.__setitem__("n", counter["n"] + 1)])
            res = reg.registration(X, w=w, maxiter=100, tol=1e-10)
            tf = res.transformation
            # displacement of the centroid set's mean under (s, R, t): comparable to a translation
            c = Y.mean(axis=0)
            return np.asarray(tf.scale * tf.rot @ c + tf.t - c), counter["n"]

        return f

    return {
        "probreg CPD, t only (probreg E-step, R = I M-step)": translation,
        "probreg rigid CPD, R free, s = 1 (update_scale=False)": rigid(False),
        "probreg rigid CPD, R and s free": rigid(True),
    }


def evaluate(
    name: str, f: Estimator, pairs: list[tuple[Array, Array]], ell: float, ref: Array | None
) -> tuple[list[str], Array]:
    T = np.zeros((len(pairs), 3))
    its = 0
    t0 = time.perf_counter()
    for i, (X, Y) in enumerate(pairs):
        T[i], n = f(X, Y)
        its += n
    ms = (time.perf_counter() - t0) / len(pairs) * 1e3
    axis = np.array([0.0, 0.0, 1.0])
    tilt = np.degrees(angles_to_mean(T, axis))
    spread = np.degrees(angles_to_mean(T, mean_direction(T)))
    axial = np.abs(T[:, 2] - ell) * 1e3
    agree = "" if ref is None else f"{np.abs(T - ref).max() * 1e3:.4f}"
    row = [
        name,
        f"{tilt.mean():.3f}",
        f"{spread.mean():.3f} ± {spread.std():.3f}",
        f"{axial.mean():.3f}",
        f"{its / len(pairs):.0f}",
        f"{ms:.1f}",
        agree,
    ]
    return row, T


def table(title: str, rows: list[list[str]]) -> str:
    head = [
        "method",
        "tilt [deg]",
        "spread [deg]",
        "axial err [mm]",
        "iters",
        "ms/pair",
        "max abs(t - t_ours) [mm]",
    ]
    out = [f"\n### {title}\n", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out)


def run_scenario(title: str, args: argparse.Namespace, outliers: float, w: float) -> str:
    ell = args.ell
    rings = make_rings(args.pairs + 1, args.points, args.noise_mm * 1e-3, outliers, ell, args.seed)
    full = [(rings[i + 1], rings[i]) for i in range(args.pairs)]
    pairs = [(subsample(B, args.m), subsample(A, args.n)) for B, A in full]
    rows: list[list[str]] = []
    row, ref = evaluate(f"ours CPD (M={args.m}, N={args.n}, w={w})", ours(w), pairs, ell, None)
    rows.append(row)
    if w > 0:
        rows.append(evaluate("ours CPD, w=0", ours(0.0), pairs, ell, None)[0])
    rows.append(
        evaluate(
            "ours CPD, axial held (axis=z)", ours(w, np.array([0.0, 0.0, 1.0])), pairs, ell, ref
        )[0]
    )
    rows.append(
        evaluate("ours CPD, symmetric", ours_symmetric(w, args.n, args.m), full, ell, None)[0]
    )
    for n in (300, args.m):
        dense = [(subsample(B, args.m), subsample(A, n)) for B, A in full]
        rows.append(evaluate(f"ours CPD, N={n}", ours(w), dense, ell, None)[0])
    for name, f in probreg_estimators(w).items():
        rows.append(evaluate(name, f, pairs, ell, ref)[0])
    rows.append(
        evaluate(f"ICP p2p translation (N={args.n} -> M)", icp_translation, pairs, ell, None)[0]
    )
    dense = [(subsample(B, args.m), subsample(A, args.m)) for B, A in full]
    rows.append(evaluate("ICP p2p translation (M -> M)", icp_translation, dense, ell, None)[0])
    return table(title, rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=30)
    ap.add_argument("--points", type=int, default=720, help="points per ring (simulator default)")
    ap.add_argument("--noise-mm", type=float, default=3.0)
    ap.add_argument("--ell", type=float, default=0.1)
    ap.add_argument("--m", type=int, default=1000)
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    try:
        import probreg

        have = f"probreg {probreg.__version__}"
    except ImportError:
        have = "probreg not importable: its rows are omitted"
    print(
        f"{args.pairs} pairs, {args.points} points/ring, noise {args.noise_mm} mm, "
        f"ell {args.ell} m; {have}"
    )
    print(run_scenario("clean rings", args, outliers=0.0, w=0.0))
    print(run_scenario("5 % outliers", args, outliers=0.05, w=0.05))


if __name__ == "__main__":
    main()
