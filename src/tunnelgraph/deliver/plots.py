"""Pictures of the deliverables (PNG bytes; matplotlib's Agg backend, imported on use)."""

from __future__ import annotations

import io
from typing import Any

import numpy as np

from .deformation import Deformation


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def developed_map_png(d: Deformation, title: str = "") -> bytes:
    """The developed (unrolled) lining: the deviation from the design over chainage x polar
    angle (mm, + = inside the design), and below it the local map the detection works on with
    the detected deformations marked."""
    plt = _plt()
    m = d.map
    ext = [m.s_edges[0], m.s_edges[-1], -180.0, 180.0]
    fig, axes = plt.subplots(2, 1, figsize=(11, 7.5), sharex=True)
    for ax, grid, label in (
        (axes[0], m.median, "deviation from the design (mm)"),
        (axes[1], d.local - d.background, "local deviation (mm), detections circled"),
    ):
        g = grid * 1e3
        fin = g[np.isfinite(g)]
        vmax = float(np.percentile(np.abs(fin), 99)) if fin.size else 1.0
        vmax = max(vmax, 2.0 * d.threshold_m * 1e3)
        im = ax.imshow(
            g.T, origin="lower", aspect="auto", cmap="RdBu_r", vmin=-vmax, vmax=vmax, extent=ext
        )
        fig.colorbar(im, ax=ax, label=label)
        ax.set_ylabel("polar angle (deg, 90 = crown)")
    for a in d.anomalies:
        axes[1].plot(a.chainage_m, a.angle_deg, "o", mfc="none", mec="k", ms=14)
        axes[1].annotate(
            f"{a.amplitude_m * 1e3:+.0f}", (a.chainage_m, a.angle_deg + 9), ha="center"
        )
    from matplotlib.patches import Rectangle

    for v in d.violations:  # outlined; a range across 180 deg drawn in two parts
        spans = (
            [(v.angle_from_deg, v.angle_to_deg)]
            if v.angle_from_deg <= v.angle_to_deg
            else [(v.angle_from_deg, 180.0), (-180.0, v.angle_to_deg)]
        )
        for a0, a1 in spans:
            w = v.chainage_to_m - v.chainage_from_m
            axes[0].add_patch(Rectangle((v.chainage_from_m, a0), w, a1 - a0, fill=False, lw=0.8))
    axes[1].set_xlabel("chainage (m)")
    if title:
        axes[0].set_title(title)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    return buf.getvalue()


def stations_png(d: Deformation) -> bytes:
    """Convergence (measured - design chord, mm) of each chord and the ovality along the
    chainage."""
    plt = _plt()
    s = np.array([st.chainage_m for st in d.stations])
    fig, axes = plt.subplots(2, 1, figsize=(11, 5.5), sharex=True)
    for k, (a, b) in enumerate(d.chords_deg):
        conv = np.array([st.chord_measured_m[k] - st.chord_design_m[k] for st in d.stations])
        axes[0].plot(s, conv * 1e3, ".-", label=f"{a:g}-{b:g} deg")
    axes[0].axhline(0.0, color="k", lw=0.5)
    axes[0].set_ylabel("convergence (mm)")
    axes[0].legend(fontsize=8)
    axes[1].plot(s, [st.ovality * 1e3 for st in d.stations], ".-")
    axes[1].set_ylabel("ovality (per mille)")
    axes[1].set_xlabel("chainage (m)")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    return buf.getvalue()
