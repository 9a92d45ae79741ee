"""The survey's own quality, without ground truth: pure functions of arrays and the solution's
self-check records, returning table rows or PNG bytes (read by `inputs.py`, laid out by
`html.py`).

- `distance_travelled`: path length of the section poses (m), the x axis of the plots;
- `fig_sigmas`: 1-sigma marginals of the section poses (translation mm per axis of the section's
  own frame P: x right, y down, z forward; rotation deg) against the distance travelled;
- `registration_windows`, `cycle_rows`, `fig_registration`: share of laser-on frames the
  registration turned into a pose, along the survey and per cycle;
- `model_test_rows`, `fig_model_test`: the graph's model test per factor kind (variance factor
  against its chi-square interval, largest normalised residual against its critical value);
- `pull_rows`: each calibration estimate's distance from its prior, in prior sigmas.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..records import STATUS_CODES
from .plotting import COLORS, plt_agg, png

Array = NDArray[np.float64]
LOW_SUCCESS = 0.8  # a cycle registering fewer of its laser-on frames is listed as low
PULL_WARN = 3.0  # a calibration pull beyond this many prior sigmas is flagged (as the log does)


@dataclass(frozen=True)
class FrameStatus:
    """Per-frame registration outcome of a survey (all F frames).

    status: index into `records.STATUS_CODES` (0 = ok), the front-end's raw registration;
    cycle: the survey's cycle number of the frame (hand-off frames belong to the next cycle);
    laser_on: the laser was on (blink-off frames are not registration failures);
    time: frame time (s)."""

    status: NDArray[np.int8]
    cycle: NDArray[np.int32]
    laser_on: NDArray[np.bool_]
    time: Array


def distance_travelled(poses: Array) -> Array:
    """(K,) cumulative path length (m) of the section positions of poses (K, 4, 4), 0 at the
    first section: a chainage computed from the solution itself, no ground truth."""
    if len(poses) == 0:
        return np.zeros(0)
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def frame_distance(n_frames: int, frames: NDArray[np.integer], dist: Array) -> Array:
    """(F,) distance travelled (m) at every frame, interpolated between the frames that have a
    pose (held constant before the first and after the last)."""
    return np.interp(np.arange(n_frames), frames, dist) if len(frames) else np.zeros(n_frames)


def fig_sigmas(curves: dict[str, tuple[Array, Array]]) -> bytes:
    """Per method (distance m (K,), sigmas (K, 6) [rot rad, trans m]): translation sigma per
    axis of P (mm) and rotation sigma per axis (deg) against the distance travelled."""
    plt = plt_agg()
    fig, ax = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True)
    styles = ("-", "--", ":")
    for name, (d, s) in curves.items():
        c = COLORS.get(name, "tab:green")
        for i, (axis, ls) in enumerate(zip("xyz", styles, strict=True)):
            ax[0].plot(d, 1000.0 * s[:, 3 + i], ls, color=c, lw=1, label=f"{name} {axis}")
            ax[1].plot(d, np.degrees(s[:, i]), ls, color=c, lw=1, label=f"{name} {axis}")
    ax[0].set_ylabel("translation 1σ (mm)")
    ax[1].set_ylabel("rotation 1σ (deg)")
    ax[1].set_xlabel("distance travelled along the solved trajectory (m)")
    ax[0].set_title("marginals in the section's frame P: x right, y down, z forward", fontsize=9)
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(fontsize=7, ncol=3)
        a.set_ylim(bottom=0)
    return png(fig)


def registration_windows(fs: FrameStatus, window: int) -> tuple[Array, Array, Array]:
    """(first frame, last frame, share registered) of consecutive windows of `window` frames;
    the share counts laser-on frames only (NaN for a window with the laser off throughout)."""
    n = fs.status.shape[0]
    starts = np.arange(0, n, max(1, window))
    ends = np.minimum(starts + window, n) - 1
    on = np.add.reduceat(fs.laser_on.astype(float), starts) if n else np.zeros(0)
    ok = np.add.reduceat((fs.laser_on & (fs.status == 0)).astype(float), starts) if n else on
    with np.errstate(invalid="ignore", divide="ignore"):
        share = np.where(on > 0, ok / np.maximum(on, 1), np.nan)
    return starts.astype(float), ends.astype(float), share


def cycle_rows(fs: FrameStatus, low: float = LOW_SUCCESS) -> list[list[str]]:
    """Per cycle: cycle, laser-on frames, registered, share (%), commonest failure, 'LOW' when
    the share is below `low` (else 'ok')."""
    rows = []
    for c in np.unique(fs.cycle):
        sel = (fs.cycle == c) & fs.laser_on
        n = int(sel.sum())
        ok = int(np.count_nonzero(fs.status[sel] == 0))
        bad = fs.status[sel][fs.status[sel] != 0]
        if bad.size:
            codes, counts = np.unique(bad, return_counts=True)
            k = int(np.argmax(counts))
            worst = f"{STATUS_CODES[int(codes[k])]} ({int(counts[k])})"
        else:
            worst = "—"
        share = ok / n if n else float("nan")
        flag = "LOW" if n == 0 or share < low else "ok"
        pct = f"{100 * share:.1f}" if n else "—"
        rows.append([str(int(c)), str(n), str(ok), pct, worst, flag])
    return rows


def fig_registration(
    x: Array,
    share: Array,
    cycle_starts: Array,
    cycles: list[int],
    xlabel: str,
    low: float = LOW_SUCCESS,
) -> bytes:
    """Share of laser-on frames registered per window (x: window centres in `xlabel` units),
    with the start of each cycle (numbered `cycles`) and the `low` threshold."""
    plt = plt_agg()
    fig, ax = plt.subplots(figsize=(9, 3.2))
    ax.step(x, 100.0 * share, where="mid", color="tab:blue", lw=1.2, label="registered")
    ax.axhline(100.0 * low, color="tab:red", lw=0.8, ls="--", label=f"low: {100 * low:.0f} %")
    for xs, c in zip(cycle_starts, cycles, strict=True):
        ax.axvline(xs, color="0.5", lw=0.8, ls=":")
        ax.text(xs, 2, f" cycle {c}", fontsize=7, color="0.3")
    ax.set_ylim(0, 105)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("laser-on frames registered (%)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    return png(fig)


MODEL_TEST_HEAD = [
    "factor kind",
    "factors",
    "redundancy",
    "variance factor",
    "expected",
    "passed",
    "max normalised residual",
    "blunder?",
]


def _tested(test: dict[str, dict[str, Any]]) -> list[tuple[str, dict[str, Any]]]:
    return [(k, v) for k, v in test.items() if v.get("variance_factor") is not None]


def model_test_rows(test: dict[str, dict[str, Any]]) -> list[list[str]]:
    """Rows of `MODEL_TEST_HEAD` per tested factor kind (solution.yaml `model_test`)."""
    return [
        [
            k,
            str(v["factors"]),
            f"{v['redundancy']:.0f}",
            f"{v['variance_factor']:.3f}",
            "–".join(f"{x:.3f}" for x in v["interval"]),
            "yes" if v["passed"] else "NO",
            f"{v['max_normalised_residual']:.1f} "
            f"(critical {v['critical_normalised_residual']:.1f})",
            "suspected" if v["suspected_blunder"] else "no",
        ]
        for k, v in _tested(test)
    ]


def fig_model_test(test: dict[str, dict[str, Any]]) -> bytes:
    """Left: variance factor per factor kind (dimensionless, log scale; green passed, red
    failed) with its chi-square interval; right: largest normalised residual (sigmas) against
    the data-snooping critical value."""
    plt = plt_agg()
    rows = _tested(test)
    names = [k for k, _ in rows]
    y = np.arange(len(rows))
    fig, ax = plt.subplots(1, 2, figsize=(10, 0.45 * len(rows) + 1.6), sharey=True)
    vf = np.array([v["variance_factor"] for _, v in rows], float)
    lo = np.array([v["interval"][0] for _, v in rows], float)
    hi = np.array([v["interval"][1] for _, v in rows], float)
    col = ["tab:green" if v["passed"] else "tab:red" for _, v in rows]
    ax[0].barh(y, vf, color=col, alpha=0.8)
    ax[0].errorbar((lo + hi) / 2, y, xerr=(hi - lo) / 2, fmt="none", ecolor="k", capsize=3)
    ax[0].axvline(1.0, color="0.4", lw=0.8)
    ax[0].set_xscale("log")
    ax[0].set_xlabel("variance factor Ω/r (bar); black: expected interval")
    mx = np.array([v["max_normalised_residual"] for _, v in rows], float)
    crit = np.array([v["critical_normalised_residual"] for _, v in rows], float)
    blunder = [bool(v["suspected_blunder"]) for _, v in rows]
    ax[1].barh(y, mx, color=["tab:red" if b else "tab:blue" for b in blunder], alpha=0.8)
    ax[1].scatter(crit, y, marker="|", s=200, color="k", label="critical")
    ax[1].set_xlabel("largest normalised residual (σ)")
    ax[1].legend(fontsize=8)
    ax[0].set_yticks(y, names)
    ax[0].set_title("green: within its interval, red: outside", fontsize=9)
    ax[1].set_title("red: a suspected blunder", fontsize=9)
    for a in ax:
        a.grid(alpha=0.3, axis="x")
    return png(fig)


def pull_rows(pulls: dict[str, Any], warn: float = PULL_WARN) -> list[list[str]]:
    """Rows (parameter, pull in prior sigmas, 'beyond 3σ' / 'within 3σ') of solution.yaml
    `calibration_pulls`."""
    rows = []
    for k, v in pulls.items():
        p = float(v) if isinstance(v, int | float) else float("nan")
        flag = f"beyond {warn:g}σ" if abs(p) > warn else f"within {warn:g}σ"
        rows.append([k, f"{p:+.2f}" if np.isfinite(p) else "—", flag])
    return rows
