"""Two epochs of one tunnel: rigid alignment of the linings and a developed change map.

Frames
- E: an engineering frame shared (to a few cm and a fraction of a degree) by both epochs' clouds:
  x along the tunnel, y to the left, z up, metres (e.g. each survey's own fitted tunnel frame).
  `aTb` maps epoch B's points into epoch A's E frame: a_p = aTb @ b_p.
- Twists and 6x6 matrices are ordered [rx, ry, rz, tx, ty, tz] (rad, m) like Open3D's, a left
  perturbation of aTb about the origin of A's frame (aTb <- Exp(xi) aTb).

Sign of a change: positive = epoch B's lining lies inside epoch A's (it moved into the tunnel,
an intrusion); negative = it moved outward. NaN where A has no surface near a point of B.

Steps (`diff_epochs` runs them in order): `align_epochs` (robust point-to-plane ICP, with a test
of the lining's weakly constrained sliding mode), `epoch_change` (per point of B, its distance to
A's local plane along A's normal), `change_map` (robust median per chainage x angle cell),
`change_regions` (connected cells over a threshold) and `render_change_map` (PNG bytes).
"""

from __future__ import annotations

import io
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage
from scipy.spatial import cKDTree

from .. import geometry as geo
from ..errors import TunnelgraphError

Array = NDArray[np.float64]
TWO_PI = 2.0 * np.pi
MAD_TO_SIGMA = 1.4826  # sigma of a normal distribution per median absolute deviation
TUKEY_C = 4.685  # Tukey biweight tuning constant (95 % efficiency under Gaussian noise)

# Polar coordinates of points in E: (chainage s m, polar angle theta rad, radius r m) about the
# profile centre, like `tunnel.Tunnel.polar`.
Polar = Callable[[Array], tuple[Array, Array, Array]]


@dataclass(frozen=True)
class DiffSettings:
    """Every setting of `diff_epochs` (units in the names' descriptions)."""

    voxel: float = 0.05  # ICP voxel size (m)
    max_corr: float = 0.10  # ICP correspondence distance (m)
    max_iterations: int = 60  # ICP iterations per robust round
    degenerate_ratio: float = 0.01  # weak mode: eigenvalue / largest of the scaled information
    hold_degenerate: bool = True  # keep the initial guess along weak modes of the alignment
    neighbours: int = 24  # A points per local plane
    radius: float = 0.15  # search radius for A's local plane (m)
    min_neighbours: int = 6  # fewer A points within `radius`: a gap (NaN)
    method: Literal["m3c2", "plane"] = "m3c2"  # see `epoch_change`
    change_voxel: float | None = None  # voxel of the neighbour sets in `epoch_change` (m)
    ds: float = 0.10  # map cell along the chainage (m)
    dtheta_deg: float = 2.0  # map cell in polar angle (deg)
    min_count: int = 3  # B points a map cell needs for a median
    threshold: float = 0.010  # |median change| of a region's cells (m)
    # smallest region reported (cells): at a sharp edge (the invert corners) a single cell reads
    # up to +-10 mm from sampling alone (how many of its neighbours fall on either face)
    min_cells: int = 2


# --- 1. alignment ------------------------------------------------------------------------------


@dataclass(frozen=True)
class EpochAlignment:
    """The rigid alignment of epoch B onto epoch A (`align_epochs`).

    `aTb` (4, 4) maps B's points into A's frame. `aTb_icp` is the ICP's own estimate; the two
    differ only when a weak mode was held at the initial guess (`held_modes` > 0).
    `fitness`: share of B's downsampled points with a correspondence within `max_corr`;
    `inlier_rmse` (m): RMS point-to-point distance of those correspondences (Open3D's);
    `plane_rmse` (m): robust sigma of the point-to-plane residuals (1.4826 MAD);
    `tukey_c` (m): the biweight's cut-off of the last round; `correspondences`: their number.
    `information`: Open3D's `get_information_matrix_from_point_clouds` (point-to-point, about
    A's origin, [rx ry rz tx ty tz]; it does *not* see the sliding of a prismatic lining, since
    every point-to-point pair constrains all three translations).
    `plane_information`: the point-to-plane Gauss-Newton matrix sum w J^T J that the ICP
    actually solves (Tukey weights w, J = [(p x n)^T, n^T], same order and origin);
    `covariance` = plane_rmse^2 * its pseudo-inverse (independent points: optimistic).
    `eigenvalues` (6,), ascending, and `modes` (6, 6), columns: of the point-to-plane
    information per correspondence about the correspondences' centroid, rotations scaled by
    `length` (m, the RMS distance of the points from that centroid) so all six are in m^2/m^2;
    a mode whose eigenvalue is below `degenerate_ratio` x the largest is weak (`weak_modes`).
    `axial_degenerate`: the translation along E's x (the tunnel axis) lies mostly (> 50 %) in
    the weak modes: the lining alone does not fix the epochs' offset along the tunnel.
    """

    aTb: Array
    aTb_icp: Array
    fitness: float
    inlier_rmse: float
    plane_rmse: float
    tukey_c: float
    correspondences: int
    information: Array
    plane_information: Array
    covariance: Array
    eigenvalues: Array
    modes: Array
    length: float
    weak_modes: int
    axial_degenerate: bool
    held_modes: int


def _cloud(points: Array, name: str):  # type: ignore[no-untyped-def]
    import open3d as o3d

    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise TunnelgraphError(f"epoch {name}: expected an (N, 3) point array, got {p.shape}")
    p = p[np.all(np.isfinite(p), axis=1)]
    if p.shape[0] < 10:
        raise TunnelgraphError(f"epoch {name}: {p.shape[0]} finite points, need at least 10")
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))


def _orient_to_axis(points: Array, normals: Array) -> Array:
    """Normals flipped to point towards the line parallel to E's x through the cloud's median
    (y, z): into the tunnel for a lining around that line (point-to-plane ICP does not depend
    on the sign; the orientation only makes the normals consistent)."""
    c = np.median(points[:, 1:], axis=0)
    to_axis = np.c_[np.zeros(len(points)), c[None, :] - points[:, 1:]]
    flip = np.einsum("ij,ij->i", normals, to_axis) < 0
    return np.where(flip[:, None], -normals, normals)


def _plane_residuals(
    a_pts: Array, a_nrm: Array, tree: cKDTree, q: Array, max_corr: float
) -> tuple[Array, NDArray[np.int64], NDArray[np.int64]]:
    """(point-to-plane residuals, indices into q, indices into A) of the nearest neighbours
    within `max_corr` of the points q (already in A's frame)."""
    d, j = tree.query(q, k=1, distance_upper_bound=max_corr)
    i = np.flatnonzero(np.isfinite(d)).astype(np.int64)
    j = np.asarray(j, dtype=np.int64)[i]
    r = np.einsum("ij,ij->i", q[i] - a_pts[j], a_nrm[j])
    return r, i, j


def _robust_sigma(r: Array) -> float:
    return float(MAD_TO_SIGMA * np.median(np.abs(r - np.median(r)))) if r.size else 0.0


def _plane_jacobians(q: Array, n: Array, origin: Array, length: float) -> Array:
    """(M, 6) d(residual)/d(xi) of point-to-plane residuals n.(Exp(xi) q - a) at xi = 0, xi a
    twist about `origin` with its rotation part multiplied by 1/length."""
    return np.c_[np.cross(q - origin, n) / length, n]


def _twist_about(T: Array, origin: Array) -> Array:
    """[omega, t] of T expressed about `origin`: T = Tr(origin) [Exp(omega) | t] Tr(-origin)."""
    R = T[:3, :3]
    t = T[:3, 3] + R @ origin - origin
    return np.r_[geo.log_so3(R), t]


def _pose_about(xi: Array, origin: Array) -> Array:
    R = geo.exp_so3(xi[:3])
    return geo.make_pose(R, xi[3:] - R @ origin + origin)


def align_epochs(
    a: ArrayLike,
    b: ArrayLike,
    init: ArrayLike | None = None,
    voxel: float = 0.05,
    max_corr: float = 0.10,
    max_iterations: int = 60,
    degenerate_ratio: float = 0.01,
    hold_degenerate: bool = True,
    rounds: int = 3,
) -> EpochAlignment:
    """Rigid transform aTb that puts epoch B's lining onto epoch A's (both (N, 3) in m, in E).

    Open3D point-to-plane ICP on voxel-downsampled clouds (`voxel` m), A's normals estimated by
    Open3D within 3 voxels and oriented towards the tunnel axis, correspondences within
    `max_corr` m, a Tukey biweight whose cut-off is 4.685 x the robust sigma of the residuals,
    re-estimated in each of `rounds` rounds (so a local deformation, many sigmas off A's plane,
    carries no weight). The weakly constrained modes of a near-prismatic lining (sliding along
    the axis; rolling about it for a circular one) are detected from the point-to-plane
    information (Gelfand et al. 2003, geometric stability); with `hold_degenerate` the ICP's
    update along them is dropped and `aTb` keeps the initial guess there (the solution
    remapping of Zhang et al. 2016). `init` (4, 4): initial aTb (default identity).
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    T0 = np.eye(4) if init is None else np.asarray(init, dtype=float).reshape(4, 4)
    a_down = _cloud(np.asarray(a, dtype=float), "A").voxel_down_sample(voxel)
    b_down = _cloud(np.asarray(b, dtype=float), "B").voxel_down_sample(voxel)
    # 1. A's normals (Open3D, hybrid radius / k search), oriented towards the tunnel axis.
    a_down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3.0 * voxel, max_nn=30))
    a_pts = np.asarray(a_down.points)
    a_nrm = _orient_to_axis(a_pts, np.asarray(a_down.normals))
    a_down.normals = o3d.utility.Vector3dVector(a_nrm)
    b_pts = np.asarray(b_down.points)
    tree = cKDTree(a_pts)
    # 2. Robust rounds: the Tukey cut-off from the residuals at the current estimate.
    T = T0
    c = max_corr
    for _ in range(max(1, rounds)):
        r, _, _ = _plane_residuals(a_pts, a_nrm, tree, geo.transform_points(T, b_pts), max_corr)
        if r.size < 6:
            raise TunnelgraphError(
                f"align_epochs: {r.size} points of epoch B lie within {max_corr} m of epoch A "
                "at the initial guess; give a closer initial transform or a larger max_corr"
            )
        c = float(np.clip(TUKEY_C * _robust_sigma(r), 0.5 * voxel / TUKEY_C, max_corr))
        res = reg.registration_icp(
            b_down,
            a_down,
            max_corr,
            T,
            reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=c)),
            reg.ICPConvergenceCriteria(
                relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=max_iterations
            ),
        )
        T = np.asarray(res.transformation, dtype=float).copy()
    T_icp = T
    # 3. The point-to-plane information at the result, with the last round's Tukey weights.
    q = geo.transform_points(T_icp, b_pts)
    r, i, j = _plane_residuals(a_pts, a_nrm, tree, q, max_corr)
    w = np.clip(1.0 - (r / c) ** 2, 0.0, None) ** 2
    if np.count_nonzero(w) < 6:
        raise TunnelgraphError("align_epochs: fewer than 6 inlier correspondences after ICP")
    J0 = _plane_jacobians(q[i], a_nrm[j], np.zeros(3), 1.0)
    H0 = (J0 * w[:, None]).T @ J0
    sigma = _robust_sigma(r[w > 0])
    cov = np.asarray(sigma**2 * np.linalg.pinv(H0), dtype=float)
    # 4. Geometric stability: the same matrix about the centroid, rotations scaled to metres.
    centre = np.average(q[i], axis=0, weights=w)
    length = float(np.sqrt(np.average(np.sum((q[i] - centre) ** 2, axis=1), weights=w)))
    Jc = _plane_jacobians(q[i], a_nrm[j], centre, length)
    Hc = (Jc * w[:, None]).T @ Jc / w.sum()
    evals, modes = np.linalg.eigh(Hc)
    weak = evals < degenerate_ratio * evals[-1]
    e_axial = np.array([0.0, 0, 0, 1, 0, 0])
    axial_share = float(np.sum((modes[:, weak].T @ e_axial) ** 2))
    axial_degenerate = bool(axial_share > 0.5)
    # 5. Hold weak modes at the initial guess: drop the ICP's update along them.
    T_out = T_icp
    held = 0
    if hold_degenerate and weak.any():
        xi = _twist_about(T_icp @ geo.invert_pose(T0), centre)
        xi_s = np.r_[xi[:3] * length, xi[3:]]
        V = modes[:, weak]
        xi_s = xi_s - V @ (V.T @ xi_s)
        T_out = _pose_about(np.r_[xi_s[:3] / length, xi_s[3:]], centre) @ T0
        held = int(weak.sum())
    info = reg.get_information_matrix_from_point_clouds(b_down, a_down, max_corr, T_out)
    ev = reg.evaluate_registration(b_down, a_down, max_corr, T_out)
    return EpochAlignment(
        aTb=T_out,
        aTb_icp=T_icp,
        fitness=float(ev.fitness),
        inlier_rmse=float(ev.inlier_rmse),
        plane_rmse=sigma,
        tukey_c=c,
        correspondences=int(len(ev.correspondence_set)),
        information=np.asarray(info, dtype=float),
        plane_information=H0,
        covariance=cov,
        eigenvalues=evals,
        modes=modes,
        length=length,
        weak_modes=int(weak.sum()),
        axial_degenerate=axial_degenerate,
        held_modes=held,
    )


# --- 2. per-point change -----------------------------------------------------------------------


def inward_directions(theta: ArrayLike) -> Array:
    """(M, 3) unit vectors in E pointing from the lining towards the profile centre, for polar
    angles theta (rad, counter-clockwise from E's y in the y-z plane, as `Tunnel.polar`).

    Exact for a straight frame; on a curve it ignores the heading, which only tilts the vector
    about z and never flips the sign of its dot product with the lining's normal."""
    th = np.asarray(theta, dtype=float).reshape(-1)
    return np.stack([np.zeros_like(th), -np.cos(th), -np.sin(th)], axis=1)


def voxel_means(points: ArrayLike, voxel: float) -> Array:
    """(V, 3) mean of the points (N, 3) in each occupied cube of side `voxel` (m), in the order
    of the cubes' integer coordinates (deterministic)."""
    p = np.asarray(points, dtype=float).reshape(-1, 3)
    if p.shape[0] == 0:
        return p
    _, inv, cnt = np.unique(
        np.floor(p / voxel).astype(np.int64), axis=0, return_inverse=True, return_counts=True
    )
    inv = inv.reshape(-1)
    return np.stack([np.bincount(inv, weights=p[:, i]) for i in range(3)], axis=1) / cnt[:, None]


def _weighted_plane(nb: Array, w: Array) -> tuple[Array, Array, Array]:
    """(centroid (M, 3), unit normal (M, 3), eigenvalues ascending (M, 3)) of weighted points
    nb (M, k, 3) with weights w (M, k)."""
    sw = np.maximum(w.sum(axis=1), 1e-300)
    c = np.einsum("mk,mki->mi", w, nb) / sw[:, None]
    x = nb - c[:, None, :]
    cov = np.einsum("mk,mki,mkj->mij", w, x, x) / sw[:, None, None]
    lam, vec = np.linalg.eigh(cov)
    return c, vec[:, :, 0], lam


def epoch_change(
    a: ArrayLike,
    b_aligned: ArrayLike,
    inward: ArrayLike,
    method: Literal["m3c2", "plane"] = "m3c2",
    neighbours: int = 24,
    radius: float = 0.15,
    min_neighbours: int = 6,
    max_flatness: float = 0.25,
    voxel: float | None = None,
    chunk: int = 50_000,
) -> Array:
    """Signed change (m) of each point of B (M, 3, in A's frame) relative to A's lining (N, 3).

    Around each point b of B: up to `neighbours` points of A within `radius` m (KD tree),
    weighted by a Gaussian of their distance from b (sigma = radius / 2); A's local plane by
    weighted PCA (centroid c_A, normal n = smallest eigenvector, turned to agree with `inward`,
    (M, 3) approximate into-the-tunnel directions, e.g. `inward_directions(theta)`).
    - "plane" (the plain definition): change = (b - c_A) . n, B's point against A's plane.
    - "m3c2" (default; Lague et al. 2013, M3C2): change = (c_B - c_A) . n, with c_B the same
      weighted centroid of B's own neighbours of b, both sets cut at the same reach (the
      smaller of the two k-th neighbour distances and `radius`). Where both epochs sample the
      same shape, their centroids' offsets from it cancel: "plane" reads -15 to -20 mm within
      about 2 cm of a sharp invert corner and about -r^2 / (8 R) on a curved lining (R the
      lining's radius), "m3c2" reads zero there. Its price is resolution: changes are smoothed
      over about radius / 2.
    Positive = B lies inside A (an intrusion). NaN (a gap) where fewer than `min_neighbours`
    points of A are within reach, where they do not span a plane (smallest / middle PCA
    eigenvalue above `max_flatness`), or where the point (or B's centroid) lies more than
    reach / 2 along the plane from A's centroid (the edge of A's coverage).
    `voxel` (m): the neighbour sets are first reduced to one mean point per voxel, which makes
    ring-structured clouds (dense along the tunnel, sparse around each ring) locally isotropic;
    every point of B still gets its own change.
    """
    a_pts = np.asarray(a, dtype=float).reshape(-1, 3)
    a_pts = a_pts[np.all(np.isfinite(a_pts), axis=1)]
    b_pts = np.asarray(b_aligned, dtype=float).reshape(-1, 3)
    inn = np.broadcast_to(np.asarray(inward, dtype=float), b_pts.shape)
    out = np.full(b_pts.shape[0], np.nan)
    if a_pts.shape[0] < min_neighbours or b_pts.shape[0] == 0:
        return out
    b_fin = np.all(np.isfinite(b_pts), axis=1)
    b_nb = b_pts[b_fin]
    if voxel is not None:
        a_pts, b_nb = voxel_means(a_pts, voxel), voxel_means(b_nb, voxel)
    k = int(min(neighbours, a_pts.shape[0]))
    tree_a = cKDTree(a_pts)
    pad_a = np.vstack([a_pts, np.zeros((1, 3))])  # index N = "no neighbour"
    tree_b = cKDTree(b_nb) if method == "m3c2" else None
    pad_b = np.vstack([b_nb, np.zeros((1, 3))])
    kb = int(min(neighbours, b_nb.shape[0]))
    sigma = 0.5 * radius
    for lo in range(0, b_pts.shape[0], chunk):
        sel = np.flatnonzero(b_fin[lo : lo + chunk]) + lo
        p = b_pts[sel]
        # 1. A's neighbours; the reach they share with B's (m3c2) within `radius`.
        d_a, i_a = tree_a.query(p, k=k, distance_upper_bound=radius)
        d_a, i_a = d_a.reshape(len(p), k), i_a.reshape(len(p), k)
        reach = np.minimum(radius, d_a[:, -1])
        if tree_b is not None:
            d_b, i_b = tree_b.query(p, k=kb, distance_upper_bound=radius)
            d_b, i_b = d_b.reshape(len(p), kb), i_b.reshape(len(p), kb)
            reach = np.minimum(reach, d_b[:, -1])
        w_a = np.where(
            d_a <= reach[:, None], np.exp(-0.5 * (np.minimum(d_a, radius) / sigma) ** 2), 0.0
        )
        ok = np.count_nonzero(w_a, axis=1) >= min_neighbours
        if not ok.any():
            continue
        # 2. A's local plane, its normal turned into the tunnel.
        c_a, n, lam = _weighted_plane(pad_a[i_a[ok]], w_a[ok])
        n = np.where((np.einsum("ij,ij->i", n, inn[sel[ok]]) < 0)[:, None], -n, n)
        # 3. The point (plane) or B's own centroid (m3c2) against that plane.
        if tree_b is not None:
            d_b, i_b = d_b[ok], i_b[ok]
            w_b = np.where(
                d_b <= reach[ok, None], np.exp(-0.5 * (np.minimum(d_b, radius) / sigma) ** 2), 0.0
            )
            sw = w_b.sum(axis=1)
            q = np.einsum("mk,mki->mi", w_b, pad_b[i_b]) / np.where(sw > 0, sw, np.nan)[:, None]
        else:
            q = p[ok]
        off = q - c_a
        h = np.einsum("ij,ij->i", off, n)
        foot = np.linalg.norm(off - h[:, None] * n, axis=1)
        good = (lam[:, 0] <= max_flatness * lam[:, 1]) & (foot <= 0.5 * reach[ok])
        out[sel[ok]] = np.where(good, h, np.nan)
    return out


# --- 3. the developed map ----------------------------------------------------------------------


@dataclass(frozen=True)
class ChangeMap:
    """Change on a chainage x polar-angle grid (cells indexed [i_s, i_theta]).

    `s_edges` (S+1,) m, `theta_edges` (T+1,) rad from -pi to pi; `median` (S, T) robust median
    change (m, NaN with fewer than `min_count` points); `spread` (S, T) 1.4826 x the median
    absolute deviation of the cell's changes (m); `count` (S, T) points with a change; `gaps`
    (S, T) points of B in the cell with no surface of A (NaN change); `radius` (S, T) median
    distance of the cell's points from the profile centre (m), for the cell areas."""

    s_edges: Array
    theta_edges: Array
    median: Array
    spread: Array
    count: NDArray[np.int64]
    gaps: NDArray[np.int64]
    radius: Array

    @property
    def s_centers(self) -> Array:
        return 0.5 * (self.s_edges[1:] + self.s_edges[:-1])

    @property
    def theta_centers(self) -> Array:
        return 0.5 * (self.theta_edges[1:] + self.theta_edges[:-1])

    @property
    def cell_area(self) -> Array:
        """(S, T) area of each cell on the lining (m^2): ds x dtheta x radius."""
        return np.outer(np.diff(self.s_edges), np.diff(self.theta_edges)) * self.radius


def _group_median(
    key: NDArray[np.int64], v: Array, n_cells: int
) -> tuple[Array, NDArray[np.int64]]:
    """(median per cell, count per cell) of values v with cell numbers key (NaN when empty)."""
    order = np.lexsort((v, key))
    ks, vs = key[order], v[order]
    count = np.bincount(ks, minlength=n_cells).astype(np.int64)
    start = np.r_[0, np.cumsum(count)[:-1]]
    med = np.full(n_cells, np.nan)
    has = count > 0
    lo = start[has] + (count[has] - 1) // 2
    hi = start[has] + count[has] // 2
    med[has] = 0.5 * (vs[lo] + vs[hi])
    return med, count


def change_map(
    s: ArrayLike,
    theta: ArrayLike,
    change: ArrayLike,
    ds: float,
    dtheta: float,
    radius: ArrayLike,
    s_range: tuple[float, float] | None = None,
    min_count: int = 3,
) -> ChangeMap:
    """Grid per-point changes (m) by chainage s (m) and polar angle theta (rad) into cells of
    `ds` m x `dtheta` rad (rounded so that a whole number of cells spans 2 pi), the robust
    median of each cell's points with their count. `radius` (m): a float or one value per
    point (distance from the profile centre), for the cells' areas. `s_range` (m): the map's
    chainage span (default: the points' span, on multiples of ds)."""
    s = np.asarray(s, dtype=float).reshape(-1)
    th = np.asarray(theta, dtype=float).reshape(-1)
    ch = np.asarray(change, dtype=float).reshape(-1)
    r = np.broadcast_to(np.asarray(radius, dtype=float), s.shape)
    if not (s.shape == th.shape == ch.shape):
        raise TunnelgraphError(
            f"change_map: s, theta and change differ in length ({s.size}, {th.size}, {ch.size})"
        )
    if ds <= 0 or dtheta <= 0:
        raise TunnelgraphError(
            f"change_map: cell sizes must be positive (ds={ds}, dtheta={dtheta})"
        )
    n_t = max(1, round(TWO_PI / dtheta))
    theta_edges = np.linspace(-np.pi, np.pi, n_t + 1)
    fin = np.isfinite(s) & np.isfinite(th)
    if s_range is None:
        if not fin.any():
            raise TunnelgraphError("change_map: no point has a finite chainage and angle")
        lo = np.floor(s[fin].min() / ds) * ds
        hi = max(np.ceil(s[fin].max() / ds) * ds, lo + ds)
    else:
        lo, hi = float(s_range[0]), float(s_range[1])
    n_s = max(1, round((hi - lo) / ds))
    s_edges = lo + ds * np.arange(n_s + 1)
    i_s = np.floor((s - lo) / ds)
    i_t = np.floor((np.mod(th + np.pi, TWO_PI)) / (TWO_PI / n_t))
    inside = fin & (i_s >= 0) & (i_s < n_s)
    key = (np.clip(i_s, 0, n_s - 1) * n_t + np.clip(i_t, 0, n_t - 1)).astype(np.int64)
    n_cells = n_s * n_t
    valid = inside & np.isfinite(ch)
    gaps = np.bincount(key[inside & ~np.isfinite(ch)], minlength=n_cells).astype(np.int64)
    med, count = _group_median(key[valid], ch[valid], n_cells)
    dev = np.abs(ch[valid] - med[key[valid]])
    mad, _ = _group_median(key[valid], dev, n_cells)
    rad, _ = _group_median(key[valid], r[valid], n_cells)
    few = count < min_count
    med[few] = np.nan
    mad[few] = np.nan
    shape = (n_s, n_t)
    return ChangeMap(
        s_edges=s_edges,
        theta_edges=theta_edges,
        median=med.reshape(shape),
        spread=(MAD_TO_SIGMA * mad).reshape(shape),
        count=count.reshape(shape),
        gaps=gaps.reshape(shape),
        radius=rad.reshape(shape),
    )


@dataclass(frozen=True)
class ChangeRegion:
    """Connected map cells whose median change exceeds a threshold, all of one sign.

    `sign` +1 into the tunnel, -1 outward; `chainage` (m) and `angle` (rad) of the peak cell's
    centre; `centre_chainage` (m) and `centre_angle` (rad): the cells' centroid weighted by
    |change| x area (steadier than the peak on a flat crest); `peak_mm` the peak's signed median
    change; `area_m2` the cells' area on the lining; `cells` and `points` their numbers;
    `chainage_range` (m) the cells' span."""

    sign: int
    chainage: float
    angle: float
    centre_chainage: float
    centre_angle: float
    peak_mm: float
    area_m2: float
    cells: int
    points: int
    chainage_range: tuple[float, float]

    @property
    def angle_deg(self) -> float:
        return float(np.degrees(self.angle))


def _merge_across_seam(lab: NDArray[np.int32]) -> NDArray[np.int32]:
    """Labels of a (S, T) grid periodic in T: components touching across theta = +-pi joined."""
    n = int(lab.max())
    parent = np.arange(n + 1)

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = int(parent[x])
        return x

    S = lab.shape[0]
    for i in range(S):
        a = int(lab[i, 0])
        if a == 0:
            continue
        for k in (i - 1, i, i + 1):
            if 0 <= k < S and lab[k, -1]:
                ra, rb = find(a), find(int(lab[k, -1]))
                if ra != rb:
                    parent[max(ra, rb)] = min(ra, rb)
    roots = np.array([find(x) for x in range(n + 1)])
    _, dense = np.unique(roots, return_inverse=True)
    return dense.reshape(roots.shape)[lab].astype(np.int32)


def change_regions(
    cmap: ChangeMap, threshold: float, min_cells: int = 1
) -> tuple[ChangeRegion, ...]:
    """Regions of cells with |median change| >= threshold (m), 8-connected and wrapping around
    the angle, separately for intrusions and outward moves; largest |peak| first."""
    med = cmap.median
    area = cmap.cell_area
    out: list[ChangeRegion] = []
    for sign in (1, -1):
        mask = np.isfinite(med) & (sign * med >= threshold)
        lab, n = ndimage.label(mask, structure=np.ones((3, 3), dtype=int))
        if n == 0:
            continue
        if mask.shape[1] > 1:
            lab = _merge_across_seam(lab)
        for k in range(1, int(lab.max()) + 1):
            cells = lab == k
            nc = int(cells.sum())
            if nc < min_cells:
                continue
            vals = np.where(cells, sign * med, -np.inf)
            i, t = np.unravel_index(int(np.argmax(vals)), vals.shape)
            rows = np.flatnonzero(cells.any(axis=1))
            ii, tt = np.nonzero(cells)
            wc = np.abs(med[ii, tt]) * np.nan_to_num(area[ii, tt], nan=0.0) + 1e-300
            ang = cmap.theta_centers[tt]
            out.append(
                ChangeRegion(
                    sign=sign,
                    chainage=float(cmap.s_centers[i]),
                    angle=float(cmap.theta_centers[t]),
                    centre_chainage=float(np.average(cmap.s_centers[ii], weights=wc)),
                    centre_angle=float(
                        np.arctan2(
                            np.average(np.sin(ang), weights=wc), np.average(np.cos(ang), weights=wc)
                        )
                    ),
                    peak_mm=float(1e3 * med[i, t]),
                    area_m2=float(np.nansum(area[cells])),
                    cells=nc,
                    points=int(cmap.count[cells].sum()),
                    chainage_range=(
                        float(cmap.s_edges[rows[0]]),
                        float(cmap.s_edges[rows[-1] + 1]),
                    ),
                )
            )
    return tuple(sorted(out, key=lambda r: -abs(r.peak_mm)))


def render_change_map(
    cmap: ChangeMap,
    regions: tuple[ChangeRegion, ...] = (),
    vmax_mm: float | None = None,
    title: str = "",
    max_labels: int = 8,
) -> bytes:
    """PNG bytes of the developed change map: chainage (m) on x, polar angle (deg) on y, median
    change in mm on a diverging colour map centred on zero (red = into the tunnel), grey where
    no cell median exists; the first `max_labels` regions marked at their peaks. `vmax_mm`
    (default: the largest |change|, at least 1 mm) bounds the colour bar symmetrically."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    mm = 1e3 * cmap.median
    if vmax_mm is None:
        fin = np.abs(mm[np.isfinite(mm)])
        vmax_mm = max(float(fin.max()) if fin.size else 1.0, 1.0)
    span = float(cmap.s_edges[-1] - cmap.s_edges[0])
    fig = Figure(figsize=(float(np.clip(3.0 + 0.4 * span, 6.0, 16.0)), 4.8))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    colours = matplotlib.colormaps["RdBu_r"].with_extremes(bad="0.8")
    quad = ax.pcolormesh(
        cmap.s_edges,
        np.degrees(cmap.theta_edges),
        np.ma.masked_invalid(mm.T),
        cmap=colours,
        vmin=-vmax_mm,
        vmax=vmax_mm,
        shading="flat",
    )
    bar = fig.colorbar(quad, ax=ax)
    bar.set_label("change (mm), + = into the tunnel")
    for k, reg in enumerate(regions[:max_labels], start=1):
        ax.plot(reg.chainage, reg.angle_deg, marker="o", mfc="none", mec="k", ms=8)
        ax.annotate(
            f"{k}: {reg.peak_mm:+.0f} mm",
            (reg.chainage, reg.angle_deg),
            textcoords="offset points",
            xytext=(6, 6),
            fontsize=8,
        )
    ax.set_xlabel("chainage (m)")
    ax.set_ylabel("polar angle (deg, 90 = crown)")
    ax.set_yticks(np.arange(-180, 181, 45))
    ax.set_ylim(-180, 180)
    if title:
        ax.set_title(title)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    return buf.getvalue()


# --- all steps ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class EpochDiff:
    """Everything `diff_epochs` found: the alignment, per point of B its aligned position in
    A's frame (M, 3), chainage s (m), angle theta (rad), radius r (m) and change (m), the map
    and its regions."""

    alignment: EpochAlignment
    b_aligned: Array
    s: Array
    theta: Array
    r: Array
    change: Array
    map: ChangeMap
    regions: tuple[ChangeRegion, ...]


def diff_epochs(
    a: ArrayLike,
    b: ArrayLike,
    polar: Polar,
    init: ArrayLike | None = None,
    settings: DiffSettings | None = None,
) -> EpochDiff:
    """Change of epoch B's lining relative to epoch A's: align B onto A (`align_epochs`, from
    `init`), measure every point of B against A's local surface (`epoch_change`), map the
    changes by chainage and angle (`change_map`, with `polar` (points in A's frame ->
    (s, theta, r)) like `Tunnel.polar`) and find the regions over `settings.threshold`."""
    cfg = settings if settings is not None else DiffSettings()
    a_pts = np.asarray(a, dtype=float).reshape(-1, 3)
    b_pts = np.asarray(b, dtype=float).reshape(-1, 3)
    al = align_epochs(
        a_pts,
        b_pts,
        init,
        voxel=cfg.voxel,
        max_corr=cfg.max_corr,
        max_iterations=cfg.max_iterations,
        degenerate_ratio=cfg.degenerate_ratio,
        hold_degenerate=cfg.hold_degenerate,
    )
    b_al = geo.transform_points(al.aTb, b_pts)
    s, theta, r = (np.asarray(x, dtype=float) for x in polar(b_al))
    change = epoch_change(
        a_pts,
        b_al,
        inward_directions(theta),
        method=cfg.method,
        voxel=cfg.change_voxel,
        neighbours=cfg.neighbours,
        radius=cfg.radius,
        min_neighbours=cfg.min_neighbours,
    )
    cmap = change_map(
        s, theta, change, cfg.ds, np.radians(cfg.dtheta_deg), r, min_count=cfg.min_count
    )
    regions = change_regions(cmap, cfg.threshold, cfg.min_cells)
    return EpochDiff(al, b_al, s, theta, r, change, cmap, regions)
