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
for a reused result folder) and writes OUT/report/{report.html, summary.md, *.png}. Its page:
1. a header naming the survey, its date and the report's, the inputs and the software;
2. per method the sections solved, the solve time and the marginals' size;
3. the caller's `extra_sections` (deliverables such as a lining-deviation map), in order;
4. the merged clouds;
5. the survey's own quality, no ground truth needed (`quality.py`): pose sigmas along the
   distance travelled, registration success along the survey and per cycle, the travel
   directions (Table I), the graph's model test per factor family and its calibration pulls;
6. only with ground truth (metrics present): Table II beside the paper, checkpoints, pose
   errors along the chainage and the marginals' coverage;
7. the stages and the resolved config.
summary.md holds the same sections (`sections.py` renders one record into both).
"""

from __future__ import annotations

import datetime as dt
import html
import json
import platform
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..evaluation.tables import AXES, PAPER_II, PAPER_KEY, cell, checkpoint_stats, fmt
from ..io.atomic import write_bytes_atomic, write_text_atomic
from ..io.results import METRICS, POSE_ERRORS, load_solution, read_ply
from ..records import MethodResult, Solution
from .inputs import (
    MethodPoses,
    SurveyInfo,
    read_frame_status,
    read_method_poses,
    read_survey_info,
)
from .plotting import COLORS
from .plotting import plt_agg as _plt
from .plotting import png as _png
from .sections import (
    Section,
    calibration_section,
    handoff_link_section,
    methods_table,
    model_test_sections,
    registration_section,
    render_html,
    render_markdown,
    sigma_section,
)

__all__ = ["COLORS", "FIGURES", "Section", "read_method", "method_result", "write_report"]

Array = NDArray[np.float64]
# Every standard figure of a report on a survey with ground truth and the graph (file, title);
# without ground truth the last three are left out, never drawn empty.
FIGURES = (
    ("clouds.png", "Merged clouds: top and side views (Q₁ frame)"),
    ("sigmas.png", "Pose uncertainty along the survey"),
    ("registration.png", "Registration success"),
    ("directions.png", "Travel-direction angles to the window mean (Table I)"),
    ("model_test.png", "Residuals per factor family (graph)"),
    ("checkpoints.png", "Checkpoint error per axis (Table II)"),
    ("pose_errors.png", "Pose error along the chainage"),
    ("coverage.png", "Calibration of the marginals: share of sections within k sigma"),
)
TITLES = dict(FIGURES)
ExtraSection = tuple[str, bytes | None, str]  # (title, PNG bytes or None, ready HTML)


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
    # Each method's pose-only metric and, where the survey has checkpoint detections, the
    # paper's way (through the light section), which is what the paper's bars measure.
    rows = [
        (name, r.metrics[key])
        for r in results
        if r.metrics is not None
        for name, key in ((r.name, "checkpoint_error_mm"), (f"{r.name}, paper way", PAPER_KEY))
        if r.metrics.get(key)
    ]
    labels = [name for name, _ in rows] + [f"paper {m}" for m in PAPER_II]
    vals = [[m[a]["mean"] or 0.0 for a in AXES] for _, m in rows]
    errs = [[m[a]["std"] or 0.0 for a in AXES] for _, m in rows]
    vals += [[v[0] for v in PAPER_II[m]] for m in PAPER_II]
    errs += [[v[1] for v in PAPER_II[m]] for m in PAPER_II]
    fig, ax = plt.subplots(figsize=(8, 4))
    w = 0.8 / len(labels)
    x = np.arange(len(AXES))
    for k, (lab, v, e) in enumerate(zip(labels, vals, errs, strict=True)):
        name = lab.removeprefix("paper ").removesuffix(", paper way")
        color = COLORS.get(name, "tab:green")
        hatch = "//" if lab.startswith("paper") else ".." if lab.endswith("paper way") else None
        ax.bar(x + k * w, v, w, yerr=e, label=lab, color=color, hatch=hatch, alpha=0.85)
    ax.set_xticks(x + w * (len(labels) - 1) / 2, AXES)
    ax.set_ylabel("checkpoint error (mm), mean ± std")
    ax.set_yscale("log")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    ax.set_title(
        "paper: its x beside our lateral (an assumption); 'paper way': located through the "
        "light section as the paper does",
        fontsize=9,
    )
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
        with np.load(folder / "poses.npz") as z:  # exports in a tunnel frame: back to Q_1
            if "eTq" in z.files:
                qTe = np.linalg.inv(z["eTq"])
                cloud = cloud @ qTe[:3, :3].T + qTe[:3, 3]
    pe = None
    if (folder / POSE_ERRORS).exists():
        a = np.genfromtxt(folder / POSE_ERRORS, delimiter=",", names=True)
        pe = {k: np.atleast_1d(a[k]) for k in PE_KEYS}
    sol = load_solution(folder)
    sig = _sigma_q1_mm(sol.poses, sol.covariances)
    return MethodResult(name, m, cloud, pe, sig, sol.calibration, _model_test(sol))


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


def versions() -> dict[str, str]:
    from importlib import metadata

    out = {"python": platform.python_version()}
    for pkg in ("tunnelgraph", "gtsam", "numpy", "scipy", "opencv-python-headless", "laspy"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def _header(
    survey: Path | None,
    info: SurveyInfo | None,
    config_path: Path | None,
    names: list[str],
    truth: bool,
    now: dt.datetime,
) -> Section:
    """The header section: survey, dates, inputs, software."""
    rows = [
        ["survey", info.name if info is not None else "unknown"],
        ["survey date", f"{info.date} ({info.date_source})" if info else "unknown"],
        ["report date", now.isoformat(timespec="seconds")],
        ["survey folder", str(survey) if survey is not None else "not given"],
        ["config file", str(config_path) if config_path is not None else "not given"],
        ["methods", ", ".join(names)],
        [
            "ground truth",
            "yes: errors against it are shown below"
            if truth
            else "none: the survey's own quality only (no errors can be computed)",
        ],
        ["software", ", ".join(f"{k} {v}" for k, v in versions().items())],
    ]
    return Section("Survey", tables=((["item", "value"], rows),))


def _quality_sections(
    results: list[MethodResult],
    poses: dict[str, MethodPoses],
    survey: Path | None,
    fps: float | None,
    angles: dict[str, Array],
) -> list[Section]:
    """The survey's own quality (no ground truth): sigmas, registration success, travel
    directions, model test and calibration pulls."""
    text = "From the survey and the solutions alone: the same for a survey without ground truth."
    out = [Section("Survey quality", text), sigma_section(poses)]
    ref = poses.get("graph") or next(iter(poses.values()), None)
    fs = read_frame_status(survey) if survey is not None else None
    out.append(registration_section(fs, ref, fps))
    if any(a.size for a in angles.values()):
        out.append(_figure("directions.png", fig_directions(angles), 3))
    out += model_test_sections({r.name: r.model_test for r in results if r.model_test})
    links = (
        handoff_link_section(poses["graph"].info.get("handoff_links")) if "graph" in poses else None
    )
    out += [links] if links is not None else []
    for r in results:
        info = poses[r.name].info if r.name in poses else {}
        pulls = info.get("calibration_pulls")
        if r.name == "graph" or pulls:
            cal = calibration_section(r.name, r.calibration, pulls, info.get("relinearization"))
            out += [cal] if cal is not None else []
    return out


def _figure(name: str, png: bytes, level: int = 2) -> Section:
    return Section(TITLES[name], figure=name, png=png, level=level)


def _truth_sections(results: list[MethodResult]) -> list[Section]:
    """Table II beside the paper, uncovered checkpoints and the figures against ground truth
    (only called when some method has metrics)."""
    table = (TABLE_HEAD, summary_rows(results))
    out = [Section("Checkpoint error (Table II)", tables=(table,), level=3)]
    uncovered = uncovered_rows(results)
    if uncovered:
        head = ["method", "section", "chainage m", "nearest ring mm"]
        text = "Checkpoint sections no ring covers (left out of the statistics above):"
        out.append(Section("Uncovered checkpoints", text, ((head, uncovered),), level=3))
    out += [
        _figure("checkpoints.png", fig_checkpoints(results), 3),
        _figure("pose_errors.png", fig_pose_errors(results), 3),
        _figure("coverage.png", fig_coverage(results), 3),
    ]
    return out


def _extra(extra: list[ExtraSection]) -> list[Section]:
    out = []
    for i, (title, png, caption) in enumerate(extra, start=1):
        if png is not None and not png.startswith(b"\x89PNG\r\n\x1a\n"):
            raise ValueError(f"extra section {title!r}: not PNG bytes")
        fig = f"extra_{i}.png" if png is not None else None
        out.append(Section(title, figure=fig, png=png, html=caption))
    return out


STYLE = (
    "body{font-family:sans-serif;max-width:1100px;margin:auto;padding:0 1em}"
    "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:3px 8px}"
    "img{max-width:100%}pre{background:#f6f6f6;padding:8px;overflow:auto}"
)


def write_report(
    out: Path,
    results: list[MethodResult],
    config_yaml: str,
    angles: dict[str, Array],
    stages: list[list[str]] | None = None,
    *,
    survey: Path | None = None,
    config_path: Path | None = None,
    result_dirs: dict[str, Path] | None = None,
    extra_sections: list[ExtraSection] | None = None,
    now: dt.datetime | None = None,
) -> Path:
    """OUT/report/{report.html, summary.md, *.png} from the methods' result records.

    survey: the survey folder (name, date, registration status); when None, the folder
    named in a result's solution.yaml `survey`. config_path: the config file, for the header.
    result_dirs: each method's result folder (poses, marginals, model test), OUT/METHOD by
    default. extra_sections: (title, PNG bytes or None, ready HTML: an escaped caption or a
    small table) shown in order after the methods table. now: the report's date (tests)."""
    rep = out / "report"
    names = [r.name for r in results]
    dirs = {n: out / n for n in names} | dict(result_dirs or {})
    poses: dict[str, MethodPoses] = {}
    for n in names:
        p = read_method_poses(Path(dirs[n]), n)
        if p is not None:
            poses[n] = p
    if survey is None:  # the survey a solve recorded
        given = [p.info.get("survey") for p in poses.values()]
        survey = next((Path(str(s)) for s in given if s), None)
    truth = any(r.metrics is not None for r in results)
    info = read_survey_info(survey) if survey is not None else None
    when = now or dt.datetime.now().astimezone()
    title = info.name if info is not None else "unknown survey"
    sections = [
        _header(survey, info, config_path, names, truth, when),
        Section("Methods", tables=(methods_table(poses, names),)),
        *_extra(extra_sections or []),
    ]
    if any(len(r.cloud) for r in results):
        sections.append(_figure("clouds.png", fig_clouds(results)))
    sections += _quality_sections(results, poses, survey, info.fps if info else None, angles)
    if truth:  # without it these panels are left out, not drawn empty
        text = "The survey has ground truth (a simulation): every method's errors against it."
        sections += [Section("Against ground truth", text), *_truth_sections(results)]
    if stages:
        sections.append(Section("Stages", tables=((["stage", "status", "seconds"], stages),)))
    sections.append(Section("Config", "The resolved config of this run.", code=config_yaml))
    written = {s.figure for s in sections if s.figure and s.png is not None}
    for s in sections:
        if s.figure and s.png is not None:
            write_bytes_atomic(rep / s.figure, s.png)
    for old in rep.glob("*.png"):  # figures of an earlier report this one does not show
        if old.name not in written and (old.name in TITLES or old.name.startswith("extra_")):
            old.unlink()
    page = [
        "<!doctype html><html><head><meta charset='utf-8'>",
        f"<title>tunnelgraph report: {html.escape(title)}</title>",
        f"<style>{STYLE}</style></head><body>",
        f"<h1>tunnelgraph report: {html.escape(title)}</h1>",
        *(render_html(s) for s in sections),
        "</body></html>",
    ]
    write_text_atomic(rep / "report.html", "\n".join(page))
    md = [f"# tunnelgraph report: {title}", ""]
    for s in sections:
        md += render_markdown(s)
    write_text_atomic(rep / "summary.md", "\n".join(md))
    return rep / "report.html"
