"""Table II the paper's way: each checkpoint marker located through the light section.

The paper: "The 3D position of each AR marker's origin was measured using the measurement camera
image ... calculated from the 2D laser points closest to the origins of the AR markers". So the
checkpoint error includes the cross-section's own range error (calibration of the fisheye and of
the laser plane), not only the pose error that `metrics.checkpoint_errors` measures.

Construction, for one marker (`locate_marker`), with the ASSUMED calibration of the survey
(the measurement camera's model and laser plane n . x = d in P, as the front-end used them):
1. Frame: among the frames in which the marker's origin was detected (`CheckpointDetections`)
   and the method has a pose, the one where the laser line passes closest to the origin in the
   image (the paper's "frame where the laser passes the marker"): the method's section points
   (`FrontendResult`, the ring the method's cloud is made of; the graph's are corrected by its
   estimated calibration) are projected with the assumed model, and the distance of the origin
   pixel to the line through its two nearest projected points is minimised.
2. Local lining: the `neighbours` section points nearest the origin in that image, y_j (P, m):
   their centroid c, their principal direction t (the ring's tangent there) and the laser
   plane's normal n span the local lining plane {x : nu . (x - c) = 0}, nu = t x n / |t x n|
   (the lining is taken as locally extruded along n: a straight tunnel seen by a camera looking
   along it).
3. The origin's ray r = unproject(pixel) (assumed model, unit) meets that plane at
   m = r (nu . c) / (nu . r), the marker in P; the method's pose maps it to the world,
   x_hat = wTp_est m, compared with the true marker position.

Geometric error of the construction (exact poses, exact calibration, noise-free pixels): the
points and the marker lie on the lining; with a profile of curvature radius >= R, points within
H of the marker and a marker on the ring plane of a camera aligned with the tunnel, the fitted
line misses the lining curve at the marker by at most H^2 / (2 R) (the least-squares line of
points on a convex arc crosses it twice inside their span), i.e. |m - m_true| <= H^2 / (2 R)
/ |nu . r|. A marker off the ring plane by delta, seen by a camera tilted by alpha from the
tunnel axis, adds up to delta sin(alpha) / |nu . r|. Both are reported per marker
(`span_mm` = H, `incidence_cos` = |nu . r|, `plane_distance_mm` = delta).

Calibration error: a laser plane assumed at offset d + e instead of d scales every triangulated
ring point by (d + e) / d about the camera centre; rays through the centre are unchanged, so the
local plane and its intersection scale alike: m = (1 + e / d) m_true, a range error of e / d of
the marker's distance (tests/evaluation/test_paper_checkpoints.py).

Aggregation as `metrics.checkpoint_errors`: per checkpoint section the absolute per-axis errors
(lateral, vertical, axial; tunnel-start frame) averaged over its markers; mean, sample std and
max over the sections whose markers were all located in a frame whose true laser plane passes
within `max_checkpoint_distance_m` of them.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .. import geometry as geo
from ..cameras import FisheyeCamera
from ..records import CheckpointDetections, FrontendResult, LaserPlane, Truth

Array = NDArray[np.float64]
log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PaperCheckpointSettings:
    """Parameters of the construction (not tuned on any survey).

    neighbours: laser points nearest the origin in the image that define the local lining (>= 2;
    6 at the default 720 points per ring span ~ +-0.1 m of lining, curvature error < 2 mm).
    min_incidence_cos: markers whose ray meets the local lining plane at |nu . r| below this are
    not located (the intersection would amplify every error by 1 / |nu . r|).
    """

    neighbours: int = 6
    min_incidence_cos: float = 0.2


@dataclass(frozen=True)
class MarkerFix:
    """One marker located through the light section of one frame.

    m_p: (3,) marker position in P (m). image_distance_px: distance of the origin pixel to the
    laser line in the image. span_m: largest distance of the used section points from m_p (H).
    incidence_cos: |nu . r|. n_points: section points used.
    """

    m_p: Array
    image_distance_px: float
    span_m: float
    incidence_cos: float
    n_points: int


def laser_line_distance(px: Array, uv: Array) -> float:
    """Distance (px) of pixel `px` (2,) to the laser line: to the line through its two nearest
    laser pixels `uv` (n, 2) (to the nearest pixel when they coincide); inf with fewer than 2."""
    if uv.shape[0] < 2:
        return float("inf")
    d = np.linalg.norm(uv - px, axis=1)
    a, b = uv[np.argsort(d, kind="stable")[:2]]
    t = b - a
    n = float(np.linalg.norm(t))
    if n < 1e-9:
        return float(d.min())
    return float(abs(t[0] * (px[1] - a[1]) - t[1] * (px[0] - a[0])) / n)


def locate_marker(
    px: Array,
    p_y: Array,
    cam: FisheyeCamera,
    laser: LaserPlane,
    settings: PaperCheckpointSettings,
) -> MarkerFix | None:
    """The marker whose origin is seen at pixel `px` (2,), through the section points `p_y`
    (n, 3, P frame, m) of the same frame, with the assumed camera `cam` and laser plane `laser`
    (steps 2-3 of the module doc). None when fewer than `neighbours` points project into the
    image, the points do not define a tangent, or the ray meets the plane too obliquely or
    behind the camera."""
    k = max(2, int(settings.neighbours))
    uv, ok = cam.project(p_y)
    ok &= np.all(np.isfinite(p_y), axis=1)
    if int(ok.sum()) < k:
        return None
    uv, y = uv[ok], np.asarray(p_y, float)[ok]
    line_px = laser_line_distance(np.asarray(px, float), uv)
    near = np.argsort(np.linalg.norm(uv - px, axis=1), kind="stable")[:k]
    yk = y[near]
    c = yk.mean(axis=0)
    _, sv, vt = np.linalg.svd(yk - c)
    if sv[0] < 1e-9:
        return None
    n = np.asarray(laser.normal, float)
    nu = np.cross(vt[0], n / np.linalg.norm(n))
    if np.linalg.norm(nu) < 1e-6:
        return None
    nu /= np.linalg.norm(nu)
    r = cam.unproject(np.asarray(px, float)[None, :])[0]
    cos = float(nu @ r)
    if abs(cos) < settings.min_incidence_cos:
        return None
    lam = float(nu @ c) / cos
    if lam <= 0:
        return None
    m = lam * r
    span = float(np.linalg.norm(yk - m, axis=1).max())
    return MarkerFix(m, line_px, span, abs(cos), k)


def _choose_frame(
    det: CheckpointDetections,
    rows: NDArray[np.int64],
    k_of_frame: dict[int, int],
    res: FrontendResult,
    cam: FisheyeCamera,
) -> tuple[int, float] | None:
    """(detection row, image distance to the laser line) of the detection of one marker
    (`rows` into `det`) whose frame has a pose and the laser closest to the origin."""
    best: tuple[int, float] | None = None
    for r in rows:
        f = int(det.frame[r])
        if f not in k_of_frame:
            continue
        p = np.asarray(res.section(f), float)
        if p.shape[0] < 2:
            continue
        uv, ok = cam.project(p)
        dist = laser_line_distance(det.px[r], uv[ok])
        if np.isfinite(dist) and (best is None or dist < best[1]):
            best = (int(r), dist)
    return best


def paper_checkpoint_errors(
    det: CheckpointDetections,
    res: FrontendResult,
    sol_frames: NDArray[np.int64],
    est_wTp: Array,
    cam: FisheyeCamera,
    laser: LaserPlane,
    truth: Truth,
    max_checkpoint_distance_m: float,
    settings: PaperCheckpointSettings | None = None,
) -> dict[str, Any]:
    """`checkpoint_error_paper_mm`: Table II with every marker located from the measurement
    camera's image through the method's light section (module doc), in the layout of
    `metrics.checkpoint_errors` (per-axis lateral / vertical / axial mm, `norm`, `n_sections`,
    `markers`, `uncovered`) plus `settings`.

    `cam`, `laser`: the survey's ASSUMED calibration. `est_wTp`: (K, 4, 4) world <- P of the
    method's poses at `sol_frames` (through the true Q_1, `metrics.world_poses`). Markers without
    a usable detection are listed (`located` false) and their sections are left out of the
    statistics (listed in `uncovered`)."""
    from .metrics import plane_distances, section_stats, start_frame_rotation

    cfg = settings or PaperCheckpointSettings()
    pts = np.asarray(truth.checkpoint_points, float)  # (S, A, 3)
    S, A = pts.shape[:2]
    flat = pts.reshape(-1, 3)
    k_of_frame = {int(f): k for k, f in enumerate(sol_frames)}
    Rs = start_frame_rotation(truth)
    err = np.full((S * A, 3), np.nan)
    covered = np.zeros(S * A, bool)
    markers: list[dict[str, Any]] = []
    for j in range(S * A):
        entry: dict[str, Any] = {
            "section": j // A,
            "marker": j % A,
            "chainage_m": float(truth.checkpoint_chainage[j // A]),
            "located": False,
        }
        rows = np.flatnonzero(det.id == j)
        pick = _choose_frame(det, rows, k_of_frame, res, cam) if rows.size else None
        fix = None
        if pick is not None:
            f = int(det.frame[pick[0]])
            k = k_of_frame[f]
            fix = locate_marker(det.px[pick[0]], np.asarray(res.section(f), float), cam, laser, cfg)
            entry |= {"frame": f, "image_distance_px": pick[1]}
        if fix is not None:
            x_hat = geo.transform_points(est_wTp[k], fix.m_p[None, :])[0]
            e = Rs.T @ (x_hat - flat[j])  # start frame: x axial, y lateral, z vertical
            err[j] = (e[1], e[2], e[0])  # AXES order
            dist = float(plane_distances(truth.laser, truth.wTp[[f]], flat[j : j + 1])[0, 0])
            covered[j] = dist <= max_checkpoint_distance_m
            entry |= {
                "located": True,
                "covered": bool(covered[j]),
                "plane_distance_mm": dist * 1e3,
                "span_mm": fix.span_m * 1e3,
                "incidence_cos": fix.incidence_cos,
                "error_mm": [float(v) for v in err[j] * 1e3],
            }
        markers.append(entry)
    ok = covered.reshape(S, A).all(axis=1)
    out = section_stats(err, ok)
    out["markers"] = markers
    out["uncovered"] = [
        {
            "section": int(i),
            "chainage_m": float(truth.checkpoint_chainage[i]),
            "unlocated_markers": [
                m["marker"] for m in markers[i * A : (i + 1) * A] if not m.get("covered")
            ],
        }
        for i in np.flatnonzero(~ok)
    ]
    out["settings"] = {
        "neighbours": cfg.neighbours,
        "min_incidence_cos": cfg.min_incidence_cos,
        "max_checkpoint_distance_m": max_checkpoint_distance_m,
    }
    if out["uncovered"]:
        log.warning(
            "evaluation: %d of %d checkpoint sections have a marker the light section did not "
            "locate within %.0f mm of a ring (chainage %s m); left out of "
            "checkpoint_error_paper_mm",
            len(out["uncovered"]),
            S,
            max_checkpoint_distance_m * 1e3,
            ", ".join(f"{u['chainage_m']:.2f}" for u in out["uncovered"]),
        )
    return out
