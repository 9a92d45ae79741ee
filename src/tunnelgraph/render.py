"""Rendering camera frames (issue 7, first part: the laser line only).

`render_line` draws a bright line along a curve given by pixel samples: a Gaussian cross-profile
of `sigma_px` across the curve at every pixel within 4 sigma of it (distance to the curve
densified to 0.2 px), on a flat background, with white sensor noise and saturation. This is
the laser ring as the cameras see it; the lining's texture, lamps, markers, blur and
compression are not rendered yet.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import TunnelgraphError

Array = NDArray[np.float64]


def densify(uv: ArrayLike, closed: bool, step: float = 0.2) -> Array:
    """Points every <= `step` px along the polyline through uv (N, 2) (closed: back to the
    first point)."""
    p = np.asarray(uv, float).reshape(-1, 2)
    if closed:
        p = np.vstack([p, p[:1]])
    seg = np.diff(p, axis=0)
    n = np.maximum(1, np.ceil(np.hypot(seg[:, 0], seg[:, 1]) / step).astype(int))
    parts = [p[i] + seg[i] * (np.arange(n[i])[:, None] / n[i]) for i in range(len(seg))]
    return np.vstack([*parts, p[-1:]])


def render_line(
    uv: ArrayLike,
    shape: tuple[int, int],
    sigma_px: float,
    peak: float = 200.0,
    background: float = 10.0,
    noise: float = 0.0,
    saturation: float | None = 255.0,
    closed: bool = True,
    rng: np.random.Generator | None = None,
) -> Array:
    """A grey frame (rows, cols) with the line through uv (N, 2) (u = column, v = row)."""
    from scipy.spatial import cKDTree

    if sigma_px <= 0:
        raise TunnelgraphError(f"render_line: sigma_px must be > 0, got {sigma_px}")
    h, w = shape
    img = np.full((h, w), float(background))
    curve = densify(uv, closed)
    inside = (
        (curve[:, 0] > -4 * sigma_px)
        & (curve[:, 0] < w + 4 * sigma_px)
        & (curve[:, 1] > -4 * sigma_px)
        & (curve[:, 1] < h + 4 * sigma_px)
    )
    curve = curve[inside]
    if curve.size:
        reach = int(np.ceil(4 * sigma_px))
        mask = np.zeros((h, w), bool)
        ci = np.round(curve).astype(int)
        for du in range(-reach, reach + 1):
            for dv in range(-reach, reach + 1):
                u, v = ci[:, 0] + du, ci[:, 1] + dv
                ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
                mask[v[ok], u[ok]] = True
        vv, uu = np.nonzero(mask)
        d, _ = cKDTree(curve).query(np.stack([uu, vv], axis=1).astype(float))
        img[vv, uu] += peak * np.exp(-0.5 * (d / sigma_px) ** 2)
    if noise > 0:
        img += (rng or np.random.default_rng(0)).normal(0.0, noise, img.shape)
    return np.clip(img, 0.0, saturation) if saturation is not None else np.maximum(img, 0.0)
