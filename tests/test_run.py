"""`tunnelgraph run`: stages, reuse, exports (LAS, CSV, TUM) and the report's integrity."""

import base64
import html.parser
import json
import logging
import re
import struct

import numpy as np
import pytest
import yaml

from tunnelgraph.cli import main
from tunnelgraph.io.deliverables import read_frame
from tunnelgraph.io.results import read_ply, read_tum

from conftest import ROOT

TINY = (ROOT / "configs/sim/tiny.yaml").read_text() + "frontend: {workers: 2}\n"

# Every test here uses a full `tunnelgraph run` of tiny.yaml (simulate, front-end, solve,
# report: ~30 s), several run it again: all slow.
pytestmark = pytest.mark.slow
RUN_METHODS = ("none", "sequential", "graph")


@pytest.fixture(scope="module")
def ran(tmp_path_factory):
    d = tmp_path_factory.mktemp("run")
    cfg = d / "tiny.yaml"
    cfg.write_text(TINY)
    out = d / "out"
    assert main(["run", str(cfg), "--out", str(out), "-q"]) == 0
    return cfg, out


def read_las_independently(path):
    """LAS 1.4 point format 6 + our extra bytes, parsed with struct (not laspy)."""
    b = path.read_bytes()
    assert b[:4] == b"LASF"
    major, minor = b[24], b[25]
    offset = struct.unpack_from("<I", b, 96)[0]
    fmt = b[104] & 0x3F
    rec_len = struct.unpack_from("<H", b, 105)[0]
    scale = np.array(struct.unpack_from("<3d", b, 131))
    off = np.array(struct.unpack_from("<3d", b, 155))
    n = struct.unpack_from("<Q", b, 247)[0]
    dt = np.dtype(
        {
            "names": ["X", "Y", "Z", "gps_time", "cycle", "section", "frame"],
            "formats": ["<i4", "<i4", "<i4", "<f8", "<u2", "<u4", "<u4"],
            "offsets": [0, 4, 8, 22, 30, 32, 36],
            "itemsize": rec_len,
        }
    )
    rec = np.frombuffer(b, dtype=dt, count=n, offset=offset)
    xyz = np.stack([rec["X"], rec["Y"], rec["Z"]], axis=1) * scale + off
    return (major, minor, fmt), xyz, rec


def test_every_stage_wrote_its_files(ran):
    _, out = ran
    for m in ("none", "sequential", "graph"):
        for f in ("poses.npz", "poses.tum", "poses.csv", "cloud.ply", "cloud.las", "metrics.json"):
            assert (out / m / f).exists(), (m, f)
    assert (out / "survey" / "frontend" / "measurements.npz").exists()
    for f in ("report.html", "summary.md", "clouds.png", "checkpoints.png"):
        assert (out / "report" / f).exists()


def test_las_reads_back_equal_to_the_ply(ran):
    _, out = ran
    version, xyz, rec = read_las_independently(out / "graph" / "cloud.las")
    assert version == (1, 4, 6)
    ply = read_ply(out / "graph" / "cloud.ply")
    assert len(rec) == len(ply)
    p = np.stack([ply["x"], ply["y"], ply["z"]], axis=1).astype(float)
    assert np.abs(xyz - p).max() < 1e-4  # the 0.1 mm LAS scale
    for k in ("cycle", "section", "frame"):
        assert np.array_equal(rec[k], ply[k]), k
    assert np.allclose(rec["gps_time"], ply["time"])


def test_csv_poses_equal_the_tum_and_carry_the_marginals(ran):
    _, out = ran
    for m in ("none", "graph"):
        rows = (out / m / "poses.csv").read_text().strip().splitlines()
        head = rows[0].split(",")
        assert head[:9] == ["frame", "time", "tx", "ty", "tz", "qx", "qy", "qz", "qw"]
        vals = [r.split(",") for r in rows[1:]]
        t, poses = read_tum(out / m / "poses.tum")
        assert len(vals) == len(t)
        got = np.array([[float(x) for x in v[1:5]] for v in vals])
        assert np.allclose(got[:, 0], t, atol=1e-6)
        assert np.allclose(got[:, 1:], poses[:, :3, 3], atol=1e-6)
        assert head[15:] == ["chainage_m", "offset_m", "height_m"]
        # the exports are in the tunnel frame: E <- Q_1 of poses.npz, and the chainage columns
        # are the section coordinates of the positions in tunnel_frame.yaml's alignment
        with np.load(out / m / "poses.npz") as z:
            eTq, q_poses = z["eTq"], z["poses"]
        e = q_poses[:, :3, 3] @ eTq[:3, :3].T + eTq[:3, 3]
        assert np.allclose(poses[:, :3, 3], e, atol=1e-6)
        tf = read_frame(out / m)
        s, u, v = tf.to_tunnel(q_poses[:, :3, 3])
        extra = np.array([[float(x) for x in r[15:18]] for r in vals])
        assert np.allclose(extra, np.stack([s, u, v], axis=1), atol=1e-5)
        sig = [v[9:15] for v in vals]
        if m == "graph":
            s = np.array(sig, float)
            z = np.load(out / m / "poses.npz")
            want = z["sigmas"].copy()
            want[:, :3] = np.degrees(want[:, :3])
            assert np.all(s > 0) and np.allclose(s, want, rtol=1e-4)
        else:
            assert all(c == "" for row in sig for c in row)


class _Html(html.parser.HTMLParser):
    def __init__(self):
        super().__init__()
        self.images, self.tables, self._rows = [], [], None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.images.append(a["src"])
        elif tag == "tbody":
            self._rows = 0
        elif tag == "tr" and self._rows is not None:
            self._rows += 1

    def handle_endtag(self, tag):
        if tag == "tbody":
            self.tables.append(self._rows)
            self._rows = None


def test_report_is_self_contained_and_every_image_decodes(ran):
    import cv2

    from tunnelgraph.report.html import FIGURES

    _, out = ran
    p = _Html()
    p.feed((out / "report" / "report.html").read_text())
    # the report's figures and the graph's lining-deviation map (deliver.deformation.methods)
    assert len(FIGURES) == 8 and len(p.images) == len(FIGURES) + 1
    for src in p.images:
        assert src.startswith("data:image/png;base64,")
        img = cv2.imdecode(np.frombuffer(base64.b64decode(src.split(",", 1)[1]), np.uint8), 1)
        assert img is not None and img.shape[0] > 100 and img.shape[1] > 100
    assert len(p.tables) >= 3 and all(n > 0 for n in p.tables)
    md = (out / "report" / "summary.md").read_text()
    assert "| graph |" in md
    links = re.findall(r"\]\(([^)]+)\)$", md, flags=re.M)
    assert len(links) == len(FIGURES) + 1  # + the deviation map (extra_N.png)
    for name in links:
        assert (out / "report" / name).exists(), name


def test_rerun_reuses_finished_stages_and_recomputes_what_changed(ran, caplog):
    cfg, out = ran
    before = {m: (out / m / "poses.npz").stat().st_mtime_ns for m in ("none", "graph")}
    with caplog.at_level(logging.INFO, logger="tunnelgraph"):
        assert main(["run", str(cfg), "--out", str(out), "-q"]) == 0
    assert caplog.text.count("reusing the finished stage") == 4  # simulate, 3 solves
    assert "frontend: reusing the survey's measurements" in caplog.text
    assert all((out / m / "poses.npz").stat().st_mtime_ns == t for m, t in before.items())
    # worker counts change how stages run, not what they write: everything is reused
    workers = cfg.parent / "workers.yaml"
    doc = yaml.safe_load((ROOT / "configs/sim/tiny.yaml").read_text())
    doc["simulation"]["workers"] = 1
    doc.setdefault("frontend", {})["workers"] = 1
    workers.write_text(yaml.safe_dump(doc))
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="tunnelgraph"):
        assert main(["run", str(workers), "--out", str(out), "-q"]) == 0
    assert caplog.text.count("reusing the finished stage") == 4
    assert "frontend: reusing the survey's measurements" in caplog.text
    # a graph setting changes only the solves
    changed = cfg.parent / "changed.yaml"
    changed.write_text(TINY + "solve: {graph: {robust: {k: 2.0}}}\n")
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="tunnelgraph"):
        assert main(["run", str(changed), "--out", str(out), "-q"]) == 0
    assert "simulate: reusing" in caplog.text and "frontend: reusing" in caplog.text
    assert "solve graph: reusing" not in caplog.text
    assert (out / "graph" / "poses.npz").stat().st_mtime_ns != before["graph"]


def _external_survey_config(copy, tmp_path, extra=""):
    """A config reading the copied run folder's survey (so `run` does not re-simulate it)."""
    changed = tmp_path / "c.yaml"
    changed.write_text(TINY + f"survey: {copy / 'survey'}\n" + extra)
    return changed


def test_a_failing_stage_exits_2_and_keeps_what_was_written(ran, tmp_path, capsys):
    import shutil

    from tunnelgraph.io.survey import TRUTH_NPZ

    cfg, out = ran
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    (copy / "survey" / TRUTH_NPZ).write_bytes(b"not a zip")  # an input, not an output
    metrics = (copy / "none" / "metrics.json").read_text()
    changed = _external_survey_config(copy, tmp_path, "solve: {graph: {robust: {k: 3.0}}}\n")
    assert main(["run", str(changed), "--out", str(copy), "-q"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and TRUTH_NPZ.split("/")[-1] in err
    assert (copy / "survey" / "survey.yaml").exists()
    assert json.loads((copy / "none" / "metrics.json").read_text()) == json.loads(metrics)


def test_a_failed_stage_forgets_its_key_before_writing(ran, tmp_path):
    """A solve that fails after starting must not look finished to the next run."""
    import shutil

    import yaml

    from tunnelgraph.io.survey import TRUTH_NPZ

    cfg, out = ran
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    assert "solve none" in yaml.safe_load((copy / "stages.yaml").read_text())
    (copy / "survey" / TRUTH_NPZ).write_bytes(b"not a zip")
    assert main(["run", str(_external_survey_config(copy, tmp_path)), "--out", str(copy)]) == 2
    assert "solve none" not in yaml.safe_load((copy / "stages.yaml").read_text())


@pytest.mark.parametrize(
    "damage",
    [
        "delete graph/metrics.json",
        "truncate graph/poses.npz",
        "truncate survey/frames.npz",
        "truncate survey/frontend/measurements.npz",
        "delete survey/frontend/summary.yaml",
    ],
)
def test_a_damaged_output_is_recomputed_not_reused(ran, tmp_path, caplog, damage):
    """Issue 16: deleting or truncating a finished stage's output makes `run` recompute that
    stage (and say why), and the rerun's metrics equal the undamaged run's."""
    import shutil

    cfg, out = ran
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    assert main(["run", str(cfg), "--out", str(copy), "-q"]) == 0  # other tests change `out`
    before = {m: json.loads((copy / m / "metrics.json").read_text()) for m in RUN_METHODS}
    how, name = damage.split()
    path = copy / name
    if how == "delete":
        path.unlink()
    else:
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="tunnelgraph"):
        assert main(["run", str(cfg), "--out", str(copy), "-q"]) == 0
    assert f"recomputing, {path}" in caplog.text
    for m in RUN_METHODS:
        a = before[m]
        b = json.loads((copy / m / "metrics.json").read_text())
        drop = ("solve_seconds",)
        assert {k: v for k, v in a.items() if k not in drop} == {
            k: v for k, v in b.items() if k not in drop
        }, m


def test_measurements_are_reused_only_with_their_own_frontend_config(ran, tmp_path, caplog):
    """Two run folders on one survey with different front-end settings: each run recomputes
    the measurements the other replaced, never reuses them."""
    import shutil

    _, out = ran
    survey = tmp_path / "survey"
    shutil.copytree(out / "survey", survey)
    a = tmp_path / "a.yaml"
    a.write_text(f"survey: {survey}\nfrontend: {{workers: 2}}\nsolve: {{methods: [none]}}\n")
    b = tmp_path / "b.yaml"
    b.write_text(
        f"survey: {survey}\nfrontend: {{workers: 2, stabilization: {{enabled: false}}}}\n"
        "solve: {methods: [none], sequential: {stabilization: false}}\n"
    )
    with caplog.at_level(logging.INFO, logger="tunnelgraph"):
        assert main(["run", str(a), "--out", str(tmp_path / "ra"), "-q"]) == 0
    assert "frontend: reusing the survey's measurements" in caplog.text  # made by the fixture
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="tunnelgraph"):
        assert main(["run", str(b), "--out", str(tmp_path / "rb"), "-q"]) == 0
    assert "frontend: replacing" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="tunnelgraph"):
        assert main(["run", str(a), "--out", str(tmp_path / "ra"), "-q"]) == 0
    assert "frontend: replacing" in caplog.text and "solve none: reusing" not in caplog.text
