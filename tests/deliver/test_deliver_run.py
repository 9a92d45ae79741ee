"""The deliverables of a `tunnelgraph run` (tiny survey): exports in the tunnel frame read back
by independent readers, the deformation files, and the `sections` and `diff` verbs."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import yaml

from tunnelgraph import geometry as geo
from tunnelgraph.cli import main
from tunnelgraph.io.deliverables import read_design_profile, read_frame
from tunnelgraph.io.survey import load_survey, load_truth

from conftest import ROOT

pytestmark = pytest.mark.slow
# The tiny survey without the simulator's residual calibration errors: these tests check the
# deliverables against bounds derived from the tiny graph's accuracy without them (~20-40 mm);
# the residual errors' effect on accuracy is measured by the benchmarks, not here.
TINY = (ROOT / "configs/sim/tiny.yaml").read_text().replace(
    "residual: {fisheye_edge_px: 0.5, fisheye_principal_point_px: 0.25, registration_edge_px: 0.5}",
    "residual: {enabled: false}",
) + "frontend: {workers: 2}\n"
assert "residual: {enabled: false}" in TINY


@pytest.fixture(scope="module")
def ran(tmp_path_factory):
    d = tmp_path_factory.mktemp("deliver")
    cfg = d / "tiny.yaml"
    # the fisheye's intrinsics held: this 3 m survey cannot observe them (README, "The
    # fisheye's intrinsics in the graph": refined here they improve the poses but move the
    # cloud, 22 -> 66 mm from the lining); these tests check the deliverables, not them
    cfg.write_text(
        TINY
        + "solve: {methods: [none, graph], graph: {fisheye: {enabled: false}}}\n"
        + "deliver: {sections: {at: [1.0, 2.0]}}\n"
    )
    out = d / "out"
    assert main(["run", str(cfg), "--out", str(out), "-q"]) == 0
    return out


def test_the_exports_are_in_the_tunnel_frame_for_every_reader(ran):
    import laspy
    import open3d as o3d
    import pye57
    from pyproj import CRS

    res = ran / "graph"
    tf = read_frame(res)
    with np.load(res / "poses.npz") as z:
        eTq = z["eTq"]
    assert np.allclose(eTq, tf.eTq)
    # the frame is z up: the true world's up (z) seen from E is within the autopilot's bias
    truth = load_truth(ran / "survey")
    wTq = truth.wTq[load_survey(ran / "survey").cycles[0].first_frame]  # Q_1
    up_in_e = eTq[:3, :3] @ (wTq[:3, :3].T @ np.array([0.0, 0.0, 1.0]))
    assert np.degrees(np.arccos(up_in_e[2])) < 1.0  # roll/pitch bias bound 0.3 deg x 2 UAVs
    t = o3d.t.io.read_point_cloud(str(res / "cloud.ply"))
    pts = t.point.positions.numpy().astype(float)
    s = t.point.chainage_m.numpy().ravel().astype(float)
    u = t.point.offset_m.numpy().ravel().astype(float)
    v = t.point.height_m.numpy().ravel().astype(float)
    # the fields are the section coordinates of the points along the frame's alignment
    s2, u2, v2 = tf.alignment.world_to_section(pts)
    assert np.allclose(s, s2 + tf.start_chainage_m, atol=1e-4)
    assert np.allclose(u, u2, atol=1e-4) and np.allclose(v, v2, atol=1e-4)
    # a tunnel frame: the lining spans the tunnel's width in y and its height in z
    assert 7.5 < np.percentile(u, 99.5) - np.percentile(u, 0.5) < 10.0  # 8.8 m design
    assert -0.2 < np.percentile(v, 0.5) < 0.2  # the invert at height 0
    las = laspy.read(res / "cloud.las")
    assert np.allclose(np.asarray(las.chainage_m, float), s, atol=1e-4)
    assert np.abs(np.stack([las.x, las.y, las.z], 1) - pts).max() < 2e-4
    wkt = next(r for r in las.header.vlrs if r.record_id == 2112).string
    crs = CRS.from_wkt(wkt)
    assert crs.is_engineering and "tunnel frame" in crs.name
    e57 = pye57.E57(str(res / "cloud.e57"))
    raw = e57.read_scan_raw(0, ignore_unsupported_fields=True)
    assert np.allclose(raw["cartesianX"], pts[:, 0], atol=1e-5)


def test_deformation_files_and_sections_for_the_graph(ran):
    import ezdxf

    res = ran / "graph"
    doc = yaml.safe_load((res / "deformation" / "deformation.yaml").read_text())
    assert doc["method"] == "graph" and doc["deviation_rms_mm"] > 0
    with (res / "deformation" / "stations.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert rows and all(float(r["chord_0_180_design_m"]) == pytest.approx(8.8) for r in rows)
    assert not (ran / "none" / "deformation").exists()  # deliver.deformation.methods: graph
    prof = read_design_profile(res)
    assert prof is not None and prof.width == pytest.approx(8.8, abs=1e-3)
    with (res / "sections_summary.csv").open() as f:
        summary = list(csv.DictReader(f))
    assert [float(r["chainage_m"]) for r in summary] == [1.0, 2.0]
    dxf = ezdxf.readfile(res / "sections.dxf")
    layers = {e.dxf.layer for e in dxf.modelspace()}
    assert {"MEASURED", "DESIGN", "TEXT"} <= layers
    assert dxf.header["$INSUNITS"] == 6


def test_sections_verb_every_metre(ran, tmp_path):
    out = tmp_path / "sec"
    assert main(["sections", str(ran / "graph"), "--every", "1", "--out", str(out), "-q"]) == 0
    with (out / "sections.csv").open() as f:
        rows = list(csv.DictReader(f))
    chain = sorted({float(r["chainage_m"]) for r in rows})
    assert len(chain) >= 3 and np.allclose(np.diff(chain), 1.0)


def test_diff_of_a_survey_with_itself_finds_no_change(ran, tmp_path):
    out = tmp_path / "diff"
    res = str(ran / "graph")
    assert main(["diff", res, res, "--out", str(out), "-q"]) == 0
    doc = yaml.safe_load((out / "diff.yaml").read_text())
    assert doc["regions"] == 0
    aTb = np.array(doc["aTb"])
    assert np.allclose(aTb, np.eye(4), atol=1e-3)
    assert (out / "change_map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_frame_matches_the_truth_up_to_the_survey_error(ran):
    """E <- W from the fitted frame and the truth: the alignment is straight and level and
    the frame's offset and height are those of the true axis within the graph's error."""
    res = ran / "graph"
    tf = read_frame(res)
    truth = load_truth(ran / "survey")
    # true lining points at mid-survey on the walls' mid height and the invert
    wTq = truth.wTq[load_survey(ran / "survey").cycles[0].first_frame]  # Q_1
    pts_w = np.array([[1.5, 4.4, 2.0], [1.5, -4.4, 2.0], [1.5, 0.0, 0.0]])
    s, u, v = tf.to_tunnel(geo.transform_points(geo.invert_pose(wTq), pts_w))
    # the tiny graph's checkpoint errors are ~20-40 mm: allow 0.1 m
    assert np.allclose(u, [4.4, -4.4, 0.0], atol=0.1)
    assert np.allclose(v, [2.0, 2.0, 0.0], atol=0.1)


def test_control_points_put_the_exports_in_the_surveyors_system(ran, tmp_path):
    """Control points: the true marker corners in a projected system (UTM zone 32N-sized
    coordinates, the true world turned by 37 deg and shifted) with 2 mm noise; the solve's
    exports land in that system, the LAS says EPSG:25832, control.yaml passes or flags."""
    import laspy
    from pyproj import CRS

    truth = load_truth(ran / "survey")
    rng = np.random.default_rng(5)
    R = geo.rot_z(np.radians(37.0))
    t = np.array([500_000.0, 5_400_000.0, 300.0])
    lines = ["id,corner,x,y,z,sigma_m"]
    for m, mid in enumerate(truth.landmark_ids):
        for c in range(4):
            p = R @ truth.landmark_corners[m, c] + t + rng.normal(0.0, 0.002, 3)
            lines.append(f"{int(mid)},{c},{p[0]:.4f},{p[1]:.4f},{p[2]:.4f},0.002")
    cp = tmp_path / "control.csv"
    cp.write_text("\n".join(lines) + "\n")
    cfg = tmp_path / "c.yaml"
    cfg.write_text(TINY + f"deliver: {{control: {{path: {cp}, crs: 'EPSG:25832'}}}}\n")
    out = tmp_path / "graph"
    argv = ["solve", str(cfg), "--survey", str(ran / "survey"), "--method", "graph"]
    assert main([*argv, "--out", str(out), "-q"]) == 0
    doc = yaml.safe_load((out / "control.yaml").read_text())
    assert doc["adjustment"]["points"] == 4 * len(truth.landmark_ids)
    las = laspy.read(out / "cloud.las")
    wkt = next(r for r in las.header.vlrs if r.record_id == 2112).string
    assert CRS.from_wkt(wkt).to_epsg() == 25832
    # the sections' positions in the system against the truth mapped the same way: the tiny
    # graph's marker corners are ~10-30 mm off, so the transformation is good to a few cm
    with np.load(out / "poses.npz") as z:
        frames, q_poses, eTq = z["frames"], z["poses"], z["eTq"]
    est = q_poses[:, :3, 3] @ eTq[:3, :3].T + eTq[:3, 3]
    true = truth.wTp[frames, :3, 3] @ R.T + t
    assert np.percentile(np.linalg.norm(est - true, axis=1), 95) < 0.1
    tf = read_frame(out)
    assert yaml.safe_load((out / "tunnel_frame.yaml").read_text())["exports"] == "control"
    s, _, _ = tf.to_tunnel(q_poses[:, :3, 3])
    assert np.all(np.diff(s) > -0.05)  # chainage runs along the survey
