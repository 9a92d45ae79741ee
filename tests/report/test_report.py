"""The report on a survey without ground truth: the survey's own quality is there and visible,
the ground-truth panels are absent (not empty), summary.md says the same, and the page renders
in a real browser (headless Chromium) without console errors."""

from __future__ import annotations

import base64
import datetime as dt
import html.parser
import re
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

from tunnelgraph.cli import main
from tunnelgraph.report.inputs import read_survey_info
from tunnelgraph.report.quality import (
    FrameStatus,
    cycle_rows,
    distance_travelled,
    pull_rows,
    registration_windows,
)

from conftest import SAMPLE

QUALITY = (  # sections a report without ground truth must show, each with a figure
    "Merged clouds: top and side views (Q₁ frame)",
    "Pose uncertainty along the survey",
    "Registration success",
    "Residuals per factor family (graph)",
)
TABLES = ("Survey", "Methods", "Registration success", "Residuals per factor family (graph)")
TRUTH_ONLY = (
    "Against ground truth",
    "Checkpoint error (Table II)",
    "Checkpoint error per axis (Table II)",
    "Pose error along the chainage",
    "Calibration of the marginals: share of sections within k sigma",
)


# --- the page as a reader sees it: sections, their tables and images --------------------------


class Page(html.parser.HTMLParser):
    """Sections of report.html by heading: their table rows (cells) and image sources."""

    def __init__(self) -> None:
        super().__init__()
        self.order: list[str] = []
        self.rows: dict[str, list[list[str]]] = {}
        self.images: dict[str, list[str]] = {}
        self.tables: dict[str, int] = {}
        self.scripts = 0
        self._head: str | None = None
        self._in_head = False
        self._cell: list[str] | None = None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag in ("h2", "h3"):
            self._in_head, self._head = True, ""
        elif tag == "tr" and self._head is not None:
            self.rows[self._head].append([])
        elif tag == "td":
            self._cell = []
        elif tag == "table" and self._head is not None:
            self.tables[self._head] += 1
        elif tag == "img" and self._head is not None:
            self.images[self._head].append(a["src"])
        elif tag == "script":
            self.scripts += 1

    def handle_endtag(self, tag):
        if tag in ("h2", "h3"):
            self._in_head = False
            assert self._head is not None
            self.order.append(self._head)
            self.rows.setdefault(self._head, [])
            self.images.setdefault(self._head, [])
            self.tables.setdefault(self._head, 0)
        elif tag == "tr" and self._head is not None and self.rows[self._head][-1] == []:
            self.rows[self._head].pop()  # the head row (th cells only)
        elif tag == "td" and self._cell is not None and self._head is not None:
            self.rows[self._head][-1].append("".join(self._cell).strip())
            self._cell = None

    def handle_data(self, data):
        if self._in_head:
            self._head = (self._head or "") + data
        elif self._cell is not None:
            self._cell.append(data)


def parse(path: Path) -> Page:
    p = Page()
    p.feed(path.read_text())
    return p


def decode(src: str) -> np.ndarray:
    assert src.startswith("data:image/png;base64,")
    img = cv2.imdecode(np.frombuffer(base64.b64decode(src.split(",", 1)[1]), np.uint8), 1)
    assert img is not None
    return img


def blank_reasons(img: np.ndarray, min_colours: int = 64) -> list[str]:
    """Why an image (H, W, 3 BGR) looks blank to a reader: few distinct colours, almost all
    white, or no coloured pixel at all (every figure and the page's plots have colour)."""
    out = []
    rgb = img.reshape(-1, 3).astype(np.uint32)
    colours = np.unique(rgb[:, 0] << 16 | rgb[:, 1] << 8 | rgb[:, 2]).size
    if colours < min_colours:
        out.append(f"only {colours} distinct colours")
    if np.mean(img.min(axis=2) < 230) < 0.01:
        out.append("almost all white")
    chroma = img.max(axis=2).astype(int) - img.min(axis=2)
    if np.mean(chroma > 60) < 0.001:
        out.append("no coloured pixel")
    return out


# --- headless Chromium -------------------------------------------------------------------------


def chromium() -> str:
    exe = shutil.which("chromium")
    if exe is None:
        pytest.fail("chromium missing: run `bash tools/ensure_system_deps.sh` as root", False)
    return exe


def browser_problems(page: Path, tmp: Path) -> list[str]:
    """What a person opening `page` would notice: a blank screenshot (1280 x 2000, the top of
    the page) or any console message / uncaught error Chromium logs."""
    shot = tmp / f"{page.stem}.png"
    shot.unlink(missing_ok=True)
    cmd = [
        chromium(),
        "--headless",
        "--disable-gpu",
        "--no-sandbox",
        "--hide-scrollbars",
        f"--user-data-dir={tmp / 'chromium-profile'}",
        "--enable-logging=stderr",
        "--v=0",
        f"--screenshot={shot}",
        "--window-size=1280,2000",
        page.as_uri(),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    problems = [
        line.strip()
        for line in proc.stderr.splitlines()
        if ":CONSOLE" in line or "Uncaught" in line
    ]
    img = cv2.imread(str(shot)) if shot.exists() else None
    if img is None:
        return [*problems, f"no screenshot (exit {proc.returncode}): {proc.stderr[-500:]}"]
    return problems + [f"screenshot: {r}" for r in blank_reasons(img)]


def test_the_blank_check_sees_white_grey_and_colourless_images():
    white = np.full((200, 300, 3), 255, np.uint8)
    assert "almost all white" in blank_reasons(white)
    grey = np.tile(np.arange(256, dtype=np.uint8)[None, :, None], (100, 1, 3))
    assert blank_reasons(grey) == ["no coloured pixel"]  # text alone, no figure
    rng = np.random.default_rng(0)
    assert blank_reasons(rng.integers(0, 256, (100, 100, 3), dtype=np.uint8)) == []


def test_the_browser_check_sees_a_broken_inline_script(tmp_path):
    ok = tmp_path / "ok.html"
    ok.write_text(
        "<html><body><h1>report</h1><div style='width:600px;height:300px;"
        "background:linear-gradient(90deg,#1f77b4,#ff7f0e)'></div></body></html>"
    )
    assert browser_problems(ok, tmp_path) == []
    broken = tmp_path / "broken.html"
    broken.write_text(ok.read_text().replace("</body>", "<script>notAFunction();</script></body>"))
    got = browser_problems(broken, tmp_path)
    assert any("Uncaught ReferenceError: notAFunction" in p for p in got), got


# --- a survey without ground truth, run end to end ---------------------------------------------


@pytest.fixture(scope="module")
def no_truth(tmp_path_factory):
    """`tunnelgraph run` on a copy of the sample survey without its ground_truth folder."""
    d = tmp_path_factory.mktemp("notruth")
    survey = d / "survey"
    shutil.copytree(SAMPLE, survey)
    shutil.rmtree(survey / "ground_truth")
    cfg = d / "real.yaml"
    cfg.write_text(f"survey: {survey}\nfrontend: {{workers: 2}}\n")
    out = d / "out"
    assert main(["run", str(cfg), "--out", str(out), "-q"]) == 0
    return survey, cfg, out


def _rewrite(out: Path, survey: Path, cfg: Path, **kw) -> Path:
    """The report again, with the keyword inputs `run` does not pass yet."""
    import yaml

    from tunnelgraph.io.measurements import load_direction_windows
    from tunnelgraph.report.html import read_method, write_report

    methods = ("none", "sequential", "graph")
    results = [read_method(out / m, m) for m in methods]
    angles = {
        v: np.degrees(np.concatenate([w.angles for w in ws] + [np.zeros(0)]))
        for v, ws in load_direction_windows(survey).items()
    }
    text = yaml.safe_dump({"survey": str(survey)})
    return write_report(
        out, results, text, angles, [["x", "ran", "1"]], survey=survey, config_path=cfg, **kw
    )


@pytest.mark.slow
def test_without_truth_the_survey_quality_is_shown_and_truth_panels_are_absent(no_truth):
    survey, _, out = no_truth
    rep = out / "report"
    page = parse(rep / "report.html")
    for title in QUALITY:
        assert title in page.order, (title, page.order)
        assert len(page.images[title]) == 1, title
        img = decode(page.images[title][0])
        assert img.shape[0] > 200 and img.shape[1] > 400, title
        assert blank_reasons(img) == [], title
    for title in TABLES:
        rows = page.rows[title]
        assert rows and all(r and all(c for c in r) for r in rows), (title, rows)
    for title in TRUTH_ONLY:
        assert title not in page.order, title
    for name in ("checkpoints.png", "pose_errors.png", "coverage.png"):
        assert not (rep / name).exists(), name
    assert "paper" not in (rep / "report.html").read_text().lower().split("<pre>")[0]
    assert [r[5] for r in page.rows["Registration success"]] == ["ok", "ok"]
    header = dict((r[0], r[1]) for r in page.rows["Survey"])
    assert header["survey"] == "tiny"
    assert "modification time of frames.npz" in header["survey date"]
    assert header["survey folder"] == str(survey)
    assert header["methods"] == "none, sequential, graph"
    assert header["ground truth"].startswith("none")
    assert "gtsam" in header["software"]
    # the graph's marginals and model test reached the tables
    methods = {r[0]: r for r in page.rows["Methods"]}
    assert methods["graph"][3] != "—" and methods["none"][3] == "—"
    kinds = {r[0] for r in page.rows["Residuals per factor family (graph)"]}
    assert {"registration", "hover", "odometry_measurement"} <= kinds
    cycles = page.rows["Registration success"]
    assert [r[0] for r in cycles] == ["1", "2"]
    assert all(0 < float(r[3]) <= 100 for r in cycles)
    assert "Calibration (graph)" in page.order
    pulls = [r for r in page.rows["Calibration (graph)"] if r[0] == "section_scale"]
    assert len(pulls) == 1


@pytest.mark.slow
def test_summary_md_has_the_same_sections_tables_and_figures(no_truth):
    survey, cfg, out = no_truth
    rep = _rewrite(out, survey, cfg).parent
    page = parse(rep / "report.html")
    md = (rep / "summary.md").read_text()
    heads = re.findall(r"^#{2,3} (.+)$", md, flags=re.M)
    assert heads == page.order
    links = re.findall(r"^!\[[^\]]*\]\(([^)]+)\)$", md, flags=re.M)
    assert len(links) == sum(len(v) for v in page.images.values())
    for name in links:
        png = rep / name
        assert png.exists() and blank_reasons(cv2.imread(str(png))) == [], name
    md_rows = len(re.findall(r"^\| (?!---)", md, flags=re.M))
    html_rows = sum(len(r) for r in page.rows.values()) + sum(page.tables.values())  # + heads
    assert md_rows == html_rows
    assert f"config file | {cfg}" in md


@pytest.mark.slow
def test_extra_sections_follow_the_methods_table_in_order(no_truth):
    survey, cfg, out = no_truth
    fig = (out / "report" / "registration.png").read_bytes()
    extra = [
        ("Lining deviation map", fig, "deviation from the design profile, mm &lt; 5"),
        ("Cross-sections", None, "<table><tbody><tr><td>km 0.5</td></tr></tbody></table>"),
    ]
    rep = _rewrite(out, survey, cfg, extra_sections=extra).parent
    page = parse(rep / "report.html")
    i = page.order.index("Methods")
    assert page.order[i + 1 : i + 3] == ["Lining deviation map", "Cross-sections"]
    assert len(page.images["Lining deviation map"]) == 1 and not page.images["Cross-sections"]
    assert page.rows["Cross-sections"] == [["km 0.5"]]
    text = (rep / "report.html").read_text()
    assert "mm &lt; 5" in text
    md = (rep / "summary.md").read_text()
    assert "![Lining deviation map](extra_1.png)" in md and (rep / "extra_1.png").exists()
    with pytest.raises(ValueError, match="not PNG"):
        _rewrite(out, survey, cfg, extra_sections=[("x", b"GIF89a", "")])
    _rewrite(out, survey, cfg)  # and without them again: their figure is removed
    assert not (rep / "extra_1.png").exists()


@pytest.mark.slow
def test_the_report_renders_in_chromium_without_errors(no_truth, tmp_path):
    survey, cfg, out = no_truth
    report = _rewrite(out, survey, cfg)
    assert parse(report).scripts == 0
    assert browser_problems(report, tmp_path) == []
    broken = tmp_path / "broken_report.html"
    text = report.read_text()
    broken.write_text(text.replace("</body>", "<script>window.report.draw();</script></body>"))
    got = browser_problems(broken, tmp_path)
    assert any("Uncaught TypeError" in p for p in got), got


# --- the pure pieces -----------------------------------------------------------------------------


def test_distance_travelled_is_the_path_length_of_the_positions():
    T = np.repeat(np.eye(4)[None], 4, axis=0)
    T[:, :3, 3] = [[0, 0, 0], [3, 4, 0], [3, 4, 1], [3, 4, 1]]
    assert np.allclose(distance_travelled(T), [0, 5, 6, 6])
    assert distance_travelled(np.zeros((0, 4, 4))).shape == (0,)


def test_registration_share_counts_laser_on_frames_and_flags_low_cycles():
    status = np.array([0, 0, 6, 0, 2, 2, 2, 0], np.int8)  # 6 = no_laser, 2 = not_converged
    laser = np.array([1, 1, 0, 1, 1, 1, 1, 1], bool)
    fs = FrameStatus(status, np.array([1, 1, 1, 1, 2, 2, 2, 2], np.int32), laser, np.arange(8.0))
    first, last, share = registration_windows(fs, 4)
    assert first.tolist() == [0, 4] and last.tolist() == [3, 7]
    assert np.allclose(share, [1.0, 0.25])  # the laser-off frame is not a failure
    rows = cycle_rows(fs, low=0.8)
    assert rows[0] == ["1", "3", "3", "100.0", "—", "ok"]
    assert rows[1] == ["2", "4", "1", "25.0", "not_converged (3)", "LOW"]


def test_pulls_beyond_three_sigma_are_flagged():
    rows = pull_rows({"section_scale": -3.5, "odometry_scale_measurement": 0.2})
    assert rows[0] == ["section_scale", "-3.50", "beyond 3σ"]
    assert rows[1] == ["odometry_scale_measurement", "+0.20", "within 3σ"]


def test_the_survey_date_comes_from_survey_yaml_when_it_has_one(tmp_path):
    (tmp_path / "survey.yaml").write_text("name: tunnel A\nfps: 30\ndate: 2024-05-17\n")
    info = read_survey_info(tmp_path)
    assert info is not None
    assert (info.name, info.date, info.fps) == ("tunnel A", "2024-05-17", 30.0)
    assert info.date_source == "survey.yaml key `date`"
    (tmp_path / "survey.yaml").write_text("name: tunnel B\n")
    info = read_survey_info(tmp_path)
    assert info is not None and "has no date" in info.date_source
    assert dt.datetime.fromisoformat(info.date).year >= 2024


def test_the_calibration_section_shows_the_fisheye_correction_when_there_is_one():
    from tunnelgraph.records import Calibration
    from tunnelgraph.report.sections import calibration_section

    cal = Calibration(np.eye(4), 0.99, {"measurement": 1.01}, (0.002, 0.5, -0.25, 0.001))
    sec = calibration_section("graph", cal, {})
    rows = {r[0]: r[1] for r in sec.tables[0][1]}
    assert rows["fisheye focal length correction (%)"] == "+0.200"
    assert rows["fisheye principal point correction (px)"] == "[0.50, -0.25]"
    assert rows["fisheye k1 correction"] == "+0.00100"
    held = calibration_section("graph", Calibration(np.eye(4), 0.99, {}), {})
    assert not any(r[0].startswith("fisheye") for r in held.tables[0][1])


def test_the_calibration_section_shows_the_registration_focal_when_refined():
    from tunnelgraph.records import Calibration
    from tunnelgraph.report.sections import calibration_section

    name = "registration camera focal length correction (%)"
    cal = Calibration(np.eye(4), 1.0, {}, (0.0, 0.0, 0.0, 0.0), -0.0012)
    rows = {r[0]: r[1] for r in calibration_section("graph", cal, {}).tables[0][1]}
    assert rows[name] == "-0.120"
    held = calibration_section("graph", Calibration(np.eye(4), 1.0, {}), {})
    assert name not in {r[0] for r in held.tables[0][1]}


def test_the_calibration_section_shows_the_relinearised_passes():
    from tunnelgraph.records import Calibration
    from tunnelgraph.report.sections import calibration_section

    name = "fisheye relinearised: front-end passes (each pass's correction, σ)"
    cal = Calibration(np.eye(4), 1.0, {}, (0.002, 0.5, -0.25, 0.001))
    rec = {"passes": [{"step_sigmas": 15.54}, {"step_sigmas": 7.07}], "converged": False}
    rows = {r[0]: r[1] for r in calibration_section("graph", cal, {}, rec).tables[0][1]}
    assert rows[name] == "1 (15.5, 7.1; not converged)"
    plain = calibration_section("graph", cal, {})
    assert name not in {r[0] for r in plain.tables[0][1]}
