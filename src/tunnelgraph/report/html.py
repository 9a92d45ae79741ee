"""The run report: plots (matplotlib, PNG) and a self-contained HTML page plus a Markdown summary.

Figures (each a pure function of arrays returning PNG bytes):
- `fig_clouds`: top and side views of every method's merged cloud on shared axes (the paper's
  Figs. 7 and 8), in Q_1 (z forward along the tunnel, x right, y down);
- `fig_checkpoints`: checkpoint error per axis per method beside the paper's Table II;
- `fig_pose_errors`: signed pose error along the chainage per axis and method, with the graph's
  +-1 sigma band from its marginals (position covariance rotated into Q_1, whose axes are the
  alignment's at chainage 0 for a straight start: lateral x, vertical -y, axial z);
- `fig_directions`: the travel-direction angles to their window mean (Table I), raw and
  stabilised.
`write_report` takes the methods' result records (`method_result` after a solve, `read_method`
for a reused result folder) and writes OUT/report/{report.html, summary.md, *.png}.
"""

from __future__ import annotations

import base64
import html
import io
import json
import platform
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..evaluation.tables import AXES, PAPER_II, cell, checkpoint_stats, fmt
from ..io.atomic import write_bytes_atomic, write_text_atomic
from ..io.results import METRICS, POSE_ERRORS, load_solution, read_ply
from ..records import MethodResult, Solution

Array = NDArray[np.float64]
COLORS = {"none": "tab:gray", "sequential": "tab:orange", "graph": "tab:blue"}
FIGURES = (
    ("clouds.png", "Merged clouds: top and side views (Q₁ frame)"),
    ("checkpoints.png", "Checkpoint error per axis (Table II)"),
    ("pose_errors.png", "Pose error along the chainage"),
    ("directions.png", "Travel-direction angles to the window mean (Table I)"),
    ("coverage.png", "Calibration of the marginals: share of sections within k sigma"),
)


def _png(fig) -> bytes:  # type: ignore[no-untyped-def]
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def _plt():  # type: ignore[no-untyped-def]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def fig_clouds(results: list[MethodResult]) -> bytes:
    plt = _plt()
    n = len(results)
    fig, ax = plt.subplots(2, n, figsize=(4.2 * n, 6.5), sharex=True, sharey="row", squeeze=False)
    for k, r in enumerate(results):
        p = r.cloud
        c = COLORS.get(r.name, "tab:green")
        ax[0, k].scatter(p[:, 2], p[:, 0], s=0.05, c=c, alpha=0.4, rasterized=True)
        ax[1, k].scatter(p[:, 2], -p[:, 1], s=0.05, c=c, alpha=0.4, rasterized=True)
        ax[0, k].set_title(r.name)
        ax[1, k].set_xlabel("z, along the tunnel (m)")
    ax[0, 0].set_ylabel("top view: x, across (m)")
    ax[1, 0].set_ylabel("side view: up = -y (m)")
    for a in ax.ravel():  # shared axes; not to scale (the tunnel is ~3x longer than wide)
        a.grid(alpha=0.3)
    return _png(fig)


def fig_checkpoints(results: list[MethodResult]) -> bytes:
    plt = _plt()
    rows = [(r.name, r.metrics) for r in results if r.metrics is not None]
    labels = [name for name, _ in rows] + [f"paper {m}" for m in PAPER_II]
    vals = [[m["checkpoint_error_mm"][a]["mean"] or 0.0 for a in AXES] for _, m in rows]
    errs = [[m["checkpoint_error_mm"][a]["std"] or 0.0 for a in AXES] for _, m in rows]
    vals += [[v[0] for v in PAPER_II[m]] for m in PAPER_II]
    errs += [[v[1] for v in PAPER_II[m]] for m in PAPER_II]
    fig, ax = plt.subplots(figsize=(8, 4))
    w = 0.8 / len(labels)
    x = np.arange(len(AXES))
    for k, (lab, v, e) in enumerate(zip(labels, vals, errs, strict=True)):
        name = lab.removeprefix("paper ")
        color = COLORS.get(name, "tab:green")
        hatch = "//" if lab.startswith("paper") else None
        ax.bar(x + k * w, v, w, yerr=e, label=lab, color=color, hatch=hatch, alpha=0.85)
    ax.set_xticks(x + w * (len(labels) - 1) / 2, AXES)
    ax.set_ylabel("checkpoint error (mm), mean ± std")
    ax.set_yscale("log")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    ax.set_title("paper: its x beside our lateral (an assumption)", fontsize=9)
    return _png(fig)


def fig_pose_errors(results: list[MethodResult]) -> bytes:
    plt = _plt()
    fig, ax = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    axis_of = {"lateral": 0, "vertical": 1, "axial": 2}
    for r in results:
        pe = r.pose_errors
        if pe is None:
            continue
        c = COLORS.get(r.name, "tab:green")
        for a, i in axis_of.items():
            ax[i].plot(pe["chainage_m"], pe[f"{a}_mm"], lw=0.8, color=c, label=r.name)
            if r.sigma_q1_mm is not None and len(r.sigma_q1_mm) == len(pe["chainage_m"]):
                s = r.sigma_q1_mm[:, i]
                y = pe[f"{a}_mm"]
                ax[i].fill_between(pe["chainage_m"], y - s, y + s, color=c, alpha=0.25, lw=0)
    for a, i in axis_of.items():
        ax[i].set_ylabel(f"{a} error (mm)")
        ax[i].grid(alpha=0.3)
        ax[i].set_yscale("symlog", linthresh=10.0)
    if ax[0].lines:
        ax[0].legend(fontsize=8)
    else:
        ax[0].text(0.5, 0.5, "no ground truth", ha="center", transform=ax[0].transAxes)
    ax[2].set_xlabel("chainage (m)")
    ax[0].set_title("signed error of every section; shaded: the graph's ±1σ marginal", fontsize=9)
    return _png(fig)


def fig_coverage(results: list[MethodResult]) -> bytes:
    """Observed against expected share of sections whose error lies within 1, 2, 3 sigma of
    its marginal, per axis (metrics.json `coverage`): on the diagonal when the sigmas are
    honest, below it when they are optimistic."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    ax.plot([0, 1], [0, 1], color="0.6", lw=1, label="consistent")
    shown = False
    for r in results:
        c = (r.metrics or {}).get("coverage")
        if not c:
            continue
        exp = c["expected"]
        for a, m in zip(AXES, ("o", "s", "^"), strict=True):
            ax.plot(exp, c[a], marker=m, label=f"{r.name} {a}")
        shown = True
    if not shown:
        ax.text(0.5, 0.5, "no marginals or no ground truth", ha="center", transform=ax.transAxes)
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("expected share (1σ, 2σ, 3σ)")
    ax.set_ylabel("observed share of sections")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return _png(fig)


def fig_directions(angles: dict[str, Array]) -> bytes:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 3.5))
    bins = np.linspace(0, max([float(v.max()) for v in angles.values() if v.size] + [1.0]), 40)
    names = {"raw": "no stabilisation", "stab": "stabilised"}
    for v, a in angles.items():
        if a.size:
            ax.hist(a, bins=bins, alpha=0.5, label=f"{names.get(v, v)} (mean {a.mean():.2f}°)")
    ax.set_xlabel("angle of d to its window mean d̄ (deg)")
    ax.set_ylabel("count")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax.set_title("paper: 0.17° ± 0.10° raw, 0.14° ± 0.08° stabilised", fontsize=9)
    return _png(fig)


def _subsample(points: NDArray[np.floating[Any]], max_points: int) -> Array:
    step = max(1, len(points) // max_points)
    return np.asarray(points[::step], float)


def _sigma_q1_mm(poses: Array, covs: Array | None) -> Array | None:
    """1-sigma position (K, 3) along Q_1's axes (mm) from the right-perturbation marginals."""
    if covs is None:
        return None
    R = poses[:, :3, :3]
    C = R @ covs[:, 3:, 3:] @ np.transpose(R, (0, 2, 1))
    return 1000.0 * np.sqrt(np.diagonal(C, axis1=1, axis2=2))


PE_KEYS = ("chainage_m", "lateral_mm", "vertical_mm", "axial_mm")


def _model_test(sol: Solution) -> dict[str, dict[str, Any]] | None:
    """The graph's self-check per factor kind (solution info `model_test`), if any."""
    test = sol.info.get("model_test")
    return test if isinstance(test, dict) and test else None


def method_result(
    name: str,
    sol: Solution,
    metrics: dict[str, Any] | None,
    pose_errors: dict[str, Array] | None,
    cloud: NDArray[np.floating[Any]] | None,
    max_points: int = 60_000,
) -> MethodResult:
    """The record of a method just solved (no file is read)."""
    pts = np.zeros((0, 3)) if cloud is None else _subsample(cloud, max_points)
    pe = None if pose_errors is None else {k: np.atleast_1d(pose_errors[k]) for k in PE_KEYS}
    sig = _sigma_q1_mm(sol.poses, sol.covariances)
    return MethodResult(name, metrics, pts, pe, sig, sol.calibration, _model_test(sol))


def read_method(folder: Path, name: str, max_points: int = 60_000) -> MethodResult:
    """The record of a result folder (a reused stage): metrics, subsampled cloud, pose errors,
    Q_1 sigmas and calibration."""
    m = json.loads((folder / METRICS).read_text()) if (folder / METRICS).exists() else None
    cloud = np.zeros((0, 3))
    ply = folder / "cloud.ply"
    if ply.exists():
        rec = read_ply(ply)
        cloud = _subsample(np.stack([rec["x"], rec["y"], rec["z"]], axis=1), max_points)
    pe = None
    if (folder / POSE_ERRORS).exists():
        a = np.genfromtxt(folder / POSE_ERRORS, delimiter=",", names=True)
        pe = {k: np.atleast_1d(a[k]) for k in PE_KEYS}
    sol = load_solution(folder)
    sig = _sigma_q1_mm(sol.poses, sol.covariances)
    return MethodResult(name, m, cloud, pe, sig, sol.calibration, _model_test(sol))


def _img(png: bytes, alt: str) -> str:
    b64 = base64.b64encode(png).decode("ascii")
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{b64}">'


def _vec(v: list[float] | None, d: int) -> str:
    return "—" if v is None else "[" + ", ".join(f"{x:.{d}f}" for x in v) + "]"


def summary_rows(results: list[MethodResult]) -> list[list[str]]:
    """Table rows: method, lateral, vertical, axial (mean ± std mm), pose RMS, solve s."""
    rows = []
    for r in results:
        if r.metrics is None:
            rows.append([r.name, "—", "—", "—", "—", "—"])
            continue
        cells = [cell(*v) for v in checkpoint_stats(r.metrics).values()]
        rows.append(
            [
                r.name,
                *cells,
                fmt(r.metrics["pose_error_mm"]["rms"]),
                fmt(r.metrics.get("solve_seconds"), 2),
            ]
        )
    for m, v in PAPER_II.items():
        rows.append([f"paper, {m}", *(f"{a} ± {b}" for a, b in v), "", ""])
    return rows


def uncovered_rows(results: list[MethodResult]) -> list[list[str]]:
    """Rows (method, section, chainage m, nearest ring mm) of the uncovered checkpoints."""
    rows = []
    for r in results:
        for u in ((r.metrics or {}).get("checkpoint_error_mm") or {}).get("uncovered", []):
            d = u["plane_distance_mm"]
            rows.append([r.name, str(u["section"]), f"{u['chainage_m']:.2f}", fmt(d, 0)])
    return rows


TABLE_HEAD = ["method", "lateral mm", "vertical mm", "axial mm", "pose RMS mm", "solve s"]


def _html_table(head: list[str], rows: list[list[str]]) -> str:
    th = "".join(f"<th>{html.escape(h)}</th>" for h in head)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows
    )
    return f"<table><thead><tr>{th}</tr></thead><tbody>{body}</tbody></table>"


def versions() -> dict[str, str]:
    from importlib import metadata

    out = {"python": platform.python_version()}
    for pkg in ("tunnelgraph", "gtsam", "numpy", "scipy", "opencv-python-headless", "laspy"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def write_report(
    out: Path,
    results: list[MethodResult],
    config_yaml: str,
    angles: dict[str, Array],
    stages: list[list[str]] | None = None,
) -> Path:
    """OUT/report/{report.html, summary.md, *.png} from the methods' result records."""
    rep = out / "report"
    pngs = {
        "clouds.png": fig_clouds(results),
        "checkpoints.png": fig_checkpoints(results),
        "pose_errors.png": fig_pose_errors(results),
        "directions.png": fig_directions(angles),
        "coverage.png": fig_coverage(results),
    }
    for name, data in pngs.items():
        write_bytes_atomic(rep / name, data)
    rows = summary_rows(results)
    calib = []
    for r in results:
        if r.name == "graph" and r.calibration is not None:
            c = r.calibration.to_dict()
            bias = c["section_bias"]
            calib = [
                ["section scale", f"{c['section_scale']:.5f}"],
                ["section bias rotation (deg)", _vec(bias["rotation_deg"], 3)],
                ["section bias translation (m)", _vec(bias["translation_m"], 4)],
                ["odometry scales", str(c["odometry_scale"])],
            ]
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'><title>tunnelgraph report</title>",
        "<style>body{font-family:sans-serif;max-width:1100px;margin:auto}"
        "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:3px 8px}"
        "img{max-width:100%}pre{background:#f6f6f6;padding:8px;overflow:auto}</style></head><body>",
        "<h1>tunnelgraph report</h1>",
        "<h2>Checkpoint error (Table II)</h2>",
        _html_table(TABLE_HEAD, rows),
    ]
    uncovered = uncovered_rows(results)
    if uncovered:
        parts += [
            "<p>Checkpoint sections no ring covers (left out of the statistics above):</p>",
            _html_table(["method", "section", "chainage m", "nearest ring mm"], uncovered),
        ]
    if calib:
        parts += ["<h2>Graph calibration estimates</h2>", _html_table(["", "value"], calib)]
    tests = [r for r in results if r.model_test]
    for r in tests:
        head = [
            "factor kind",
            "factors",
            "redundancy",
            "variance factor",
            "expected",
            "passed",
            "max normalised residual",
            "blunder?",
        ]
        rows_t = [
            [
                k,
                str(v["factors"]),
                f"{v['redundancy']:.0f}",
                f"{v['variance_factor']:.3f}",
                "–".join(f"{x:.3f}" for x in v["interval"]),
                "yes" if v["passed"] else "NO",
                f"{v['max_normalised_residual']:.1f} "
                f"(critical {v['critical_normalised_residual']:.1f})",
                "suspected" if v["suspected_blunder"] else "",
            ]
            for k, v in (r.model_test or {}).items()
            if v.get("variance_factor") is not None
        ]
        parts += [f"<h2>Model test ({html.escape(r.name)})</h2>", _html_table(head, rows_t)]
    if stages:
        parts += ["<h2>Stages</h2>", _html_table(["stage", "status", "seconds"], stages)]
    for name, title in FIGURES:
        parts += [f"<h2>{html.escape(title)}</h2>", _img(pngs[name], title)]
    ver = [[k, v] for k, v in versions().items()]
    parts += ["<h2>Versions</h2>", _html_table(["package", "version"], ver)]
    parts += ["<h2>Config</h2>", f"<pre>{html.escape(config_yaml)}</pre>", "</body></html>"]
    write_text_atomic(rep / "report.html", "\n".join(parts))
    md = ["# tunnelgraph run summary", "", "| " + " | ".join(TABLE_HEAD) + " |"]
    md += ["|" + "---|" * len(TABLE_HEAD)] + ["| " + " | ".join(r) + " |" for r in rows]
    if uncovered:
        md += ["", "Checkpoint sections no ring covers (left out of the statistics):", ""]
        md += [f"- {m}: section {i} at {c} m (nearest ring {d} mm)" for m, i, c, d in uncovered]
    md += [""] + [f"![{t}]({n})" for n, t in FIGURES] + [""]
    write_text_atomic(rep / "summary.md", "\n".join(md))
    return rep / "report.html"
