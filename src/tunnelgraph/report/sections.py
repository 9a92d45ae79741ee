"""The report's sections as records, rendered alike into the HTML page and its Markdown summary
(`render_html`, `render_markdown`), and the builders of the survey-quality sections (no ground
truth needed) from what `inputs.py` read."""

from __future__ import annotations

import base64
import html
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..records import Calibration
from .inputs import MethodPoses
from .quality import (
    LOW_SUCCESS,
    MODEL_TEST_HEAD,
    FrameStatus,
    cycle_rows,
    distance_travelled,
    fig_model_test,
    fig_registration,
    fig_sigmas,
    frame_distance,
    model_test_rows,
    pull_rows,
    registration_windows,
)

Table = tuple[list[str], list[list[str]]]  # (head, rows), every cell plain text


@dataclass(frozen=True)
class Section:
    """One section: a heading, a plain-text paragraph, tables, a figure (PNG written as
    OUT/report/`figure`), a fragment of ready HTML (the caller's captions) and preformatted
    text (the config), in that order."""

    title: str
    text: str = ""
    tables: tuple[Table, ...] = ()
    figure: str | None = None
    png: bytes | None = None
    html: str = ""
    code: str = ""
    level: int = 2
    alt: str = field(default="", compare=False)


def html_table(head: list[str], rows: list[list[str]]) -> str:
    th = "".join(f"<th>{html.escape(h)}</th>" for h in head)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows
    )
    return f"<table><thead><tr>{th}</tr></thead><tbody>{body}</tbody></table>"


def md_table(head: list[str], rows: list[list[str]]) -> list[str]:
    def esc(c: str) -> str:
        return c.replace("|", "\\|").replace("\n", " ")

    lines = ["| " + " | ".join(esc(h) for h in head) + " |", "|" + "---|" * len(head)]
    return lines + ["| " + " | ".join(esc(c) for c in r) + " |" for r in rows]


def render_html(s: Section) -> str:
    """The section as an HTML fragment (a <section> with its heading)."""
    out = [f"<section><h{s.level}>{html.escape(s.title)}</h{s.level}>"]
    if s.text:
        out.append(f"<p>{html.escape(s.text)}</p>")
    out += [html_table(h, r) for h, r in s.tables]
    if s.png is not None:
        b64 = base64.b64encode(s.png).decode("ascii")
        out.append(f'<img alt="{html.escape(s.alt or s.title)}" src="data:image/png;base64,{b64}">')
    if s.html:
        out.append(f"<div>{s.html}</div>")
    if s.code:
        out.append(f"<pre>{html.escape(s.code)}</pre>")
    return "\n".join(out + ["</section>"])


def render_markdown(s: Section) -> list[str]:
    """The section as Markdown lines (tables as pipe tables, the figure as a link to its PNG,
    ready HTML kept as inline HTML)."""
    out = ["#" * s.level + " " + s.title, ""]
    if s.text:
        out += [s.text, ""]
    for h, r in s.tables:
        out += [*md_table(h, r), ""]
    if s.png is not None and s.figure:
        out += [f"![{s.alt or s.title}]({s.figure})", ""]
    if s.html:
        out += [s.html, ""]
    if s.code:
        out += ["```yaml", s.code.rstrip("\n"), "```", ""]
    return out


def methods_table(poses: dict[str, MethodPoses], names: list[str]) -> Table:
    """Per method: sections with a pose, solve seconds, median and largest translation
    1-sigma (mm, per axis of P) when the method has marginals."""
    head = ["method", "sections with a pose", "solve s", "median 1σ x/y/z (P) mm", "largest 1σ mm"]
    rows = []
    for n in names:
        p = poses.get(n)
        if p is None:
            rows.append([n, "—", "—", "—", "—"])
            continue
        secs = p.info.get("solve_seconds")
        med = big = "—"
        if p.sigmas is not None and len(p.sigmas):
            t = 1000.0 * p.sigmas[:, 3:]
            med = " / ".join(f"{v:.1f}" for v in np.median(t, axis=0))
            big = f"{t.max():.1f}"
        s = f"{secs:.2f}" if isinstance(secs, int | float) else "—"
        rows.append([n, str(len(p.frames)), s, med, big])
    return head, rows


def sigma_section(poses: dict[str, MethodPoses]) -> Section:
    """1-sigma marginals along the distance travelled, for the methods that have them."""
    title = "Pose uncertainty along the survey"
    curves = {
        n: (distance_travelled(p.poses), p.sigmas)
        for n, p in poses.items()
        if p.sigmas is not None and len(p.sigmas) > 1
    }
    if not curves:
        return Section(title, "No method has marginals (only the graph computes them).", level=3)
    text = (
        "1σ of every section pose from the solution's marginals, against the distance "
        "travelled along the solved trajectory (the sections' path length, no ground truth). "
        "These sigmas come from the configured noise model; on simulated surveys they are "
        "optimistic (README, the joint graph)."
    )
    return Section(title, text, figure="sigmas.png", png=fig_sigmas(curves), level=3)


def registration_section(
    fs: FrameStatus | None,
    ref: MethodPoses | None,
    fps: float | None,
    low: float = LOW_SUCCESS,
) -> Section:
    """Share of laser-on frames registered, along the survey (windows of ~1 s) and per cycle;
    x is the distance travelled of `ref`'s poses, else the frame time."""
    title = "Registration success"
    if fs is None:
        text = "No front-end measurements found: registration status unknown."
        return Section(title, text, level=3)
    window = max(1, round(fps)) if fps else 30
    first, last, share = registration_windows(fs, window)
    mid = (first + last) / 2
    cycles = [int(c) for c in np.unique(fs.cycle)]
    starts = np.array([int(np.argmax(fs.cycle == c)) for c in cycles])
    if ref is not None and len(ref.frames) > 1:
        d = frame_distance(fs.status.shape[0], ref.frames, distance_travelled(ref.poses))
        x = np.interp(mid, np.arange(d.size), d)
        xs, xlabel = d[starts], f"distance travelled along the {ref.name} trajectory (m)"
    else:
        x = np.interp(mid, np.arange(fs.time.size), fs.time)
        xs, xlabel = fs.time[starts], "time (s)"
    rows = cycle_rows(fs, low)
    bad = [r[0] for r in rows if r[5] == "LOW"]
    on = int(fs.laser_on.sum())
    ok = int(np.count_nonzero(fs.laser_on & (fs.status == 0)))
    text = (
        f"{ok} of {on} laser-on frames registered ({100 * ok / max(on, 1):.1f} %; "
        f"{fs.status.size - on} frames with the laser off are not counted), in windows of "
        f"{window} frames. "
        + (
            f"Cycles below {100 * low:.0f} %: {', '.join(bad)}."
            if bad
            else f"No cycle below {100 * low:.0f} %."
        )
    )
    head = ["cycle", "laser-on frames", "registered", "registered %", "commonest failure", "low"]
    png = fig_registration(x, share, xs, cycles, xlabel, low)
    return Section(title, text, ((head, rows),), "registration.png", png, level=3)


def model_test_sections(tests: dict[str, dict[str, dict[str, Any]]]) -> list[Section]:
    """Per method with a self-check (the graph; solution.yaml `model_test` per factor kind):
    the model test as table and bar plot; one note when no method has one."""
    out = []
    for n, test in tests.items():
        if not model_test_rows(test):
            continue
        fig = "model_test.png" if n == "graph" else f"model_test_{n}.png"
        text = (
            "Per factor kind: the variance factor (squared normalised residuals over the "
            "redundancy; 1 when the configured sigmas are right) against its χ² interval, and "
            "the largest normalised residual against the data-snooping critical value."
        )
        tables = ((MODEL_TEST_HEAD, model_test_rows(test)),)
        png = fig_model_test(test)
        out.append(Section(f"Residuals per factor family ({n})", text, tables, fig, png, level=3))
    if not out:
        text = (
            "No model test in the results (only the graph runs it, unless "
            "solve.graph.noise.self_check is off)."
        )
        out.append(Section("Residuals per factor family", text, level=3))
    return out


def handoff_link_section(links: object) -> Section | None:
    """The landmarks' ties across the hand-offs (solution.yaml `handoff_links`): per hand-off
    the markers seen from both hover points and their fewest views; None without any."""
    if not isinstance(links, list) or not links:
        return None
    rows = []
    for li in links:
        marks, views = li.get("markers") or [], li.get("views") or []
        moving = li.get("while_moving") or []
        rows.append(
            [
                str(li.get("handoff")),
                " -> ".join(map(str, li.get("cycles") or [])),
                ", ".join(map(str, marks)) or "none",
                str(max(views)) if views else "—",
                ", ".join(map(str, moving)) or "—",
                "" if marks else "scale on priors",
            ]
        )
    head = ["hand-off", "cycles", "markers seen from both hover points", "views (most linked)"]
    head += ["seen while moving only", "flag"]
    text = (
        "The survey's metric scale crosses a hand-off through a marker seen from both hover "
        "points; where none is, it rests on the section- and odometry-scale priors."
    )
    return Section("Landmarks across the hand-offs (graph)", text, ((head, rows),), level=3)


def _vec(v: list[float] | None, d: int) -> str:
    return "—" if v is None else "[" + ", ".join(f"{x:.{d}f}" for x in v) + "]"


def calibration_section(
    name: str, cal: Calibration | None, pulls: object, relinearization: object = None
) -> Section | None:
    """The method's calibration estimates and their pulls (distance from the prior in prior
    sigmas, solution.yaml `calibration_pulls`), and the fisheye's relinearised passes
    (solution.yaml `relinearization`) when it ran them; None when it has neither."""
    tables: list[Table] = []
    if cal is not None:
        c = cal.to_dict()
        bias = c["section_bias"]
        rows = [
            ["section scale", f"{c['section_scale']:.5f}"],
            ["section bias rotation (deg)", _vec(bias["rotation_deg"], 3)],
            ["section bias translation (m)", _vec(bias["translation_m"], 4)],
            *([f"odometry scale, {u} UAV", f"{k:.5f}"] for u, k in c["odometry_scale"].items()),
        ]
        f = c["fisheye_correction"]
        if any(f.values()):
            rows += [
                ["fisheye focal length correction (%)", f"{100 * f['focal_rel']:+.3f}"],
                ["fisheye principal point correction (px)", _vec([f["cx_px"], f["cy_px"]], 2)],
                ["fisheye k1 correction", f"{f['k1']:+.5f}"],
            ]
        if isinstance(relinearization, dict) and relinearization.get("passes"):
            ps = relinearization["passes"]
            steps = ", ".join(f"{p['step_sigmas']:.1f}" for p in ps)
            done = "converged" if relinearization.get("converged") else "not converged"
            rows.append(
                [
                    "fisheye relinearised: front-end passes (each pass's correction, σ)",
                    f"{len(ps) - 1} ({steps}; {done})",
                ]
            )
        if c["registration_focal_rel"]:
            e = c["registration_focal_rel"]
            rows.append(["registration camera focal length correction (%)", f"{100 * e:+.3f}"])
        if c["registration_k1"]:
            rows.append(["registration camera k1 correction", f"{c['registration_k1']:+.6f}"])
        tables.append((["estimate", "value"], rows))
    if isinstance(pulls, dict) and pulls:
        tables.append((["parameter", "pull (prior σ)", "flag"], pull_rows(pulls)))
    if not tables:
        return None
    text = "Estimated calibration and each estimate's pull from its prior (a warning beyond 3σ)."
    return Section(f"Calibration ({name})", text, tuple(tables), level=3)
