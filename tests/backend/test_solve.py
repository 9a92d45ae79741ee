"""`tunnelgraph solve` / `evaluate` on the sample survey: files, formats, schema, bad input."""

import json

import numpy as np
import pytest

from tunnelgraph import geometry as geo
from tunnelgraph.cli import main
from tunnelgraph.evaluation.metrics import METRICS_SCHEMA
from tunnelgraph.io.results import load_solution, read_ply, read_tum
from tunnelgraph.io.survey import load_survey

# Every test here uses `solved`: the sample survey's front-end (sample_measured, ~20 s) and
# three `tunnelgraph solve` runs: all slow.
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def solved(sample_measured, tmp_path_factory):
    out = tmp_path_factory.mktemp("solve")
    cfg = out / "c.yaml"
    cfg.write_text("{}\n")
    for m in ("none", "sequential", "graph"):
        args = ["solve", str(cfg), "--survey", str(sample_measured), "--method", m]
        assert main([*args, "--out", str(out / m)]) == 0
    return sample_measured, out


@pytest.mark.parametrize("method", ["none", "sequential", "graph"])
def test_result_folder_has_every_file(solved, method):
    _, out = solved
    names = {p.name for p in (out / method).iterdir()}
    assert {
        "config.resolved.yaml",
        "solution.yaml",
        "poses.npz",
        "poses.tum",
        "cloud.ply",
        "metrics.json",
        "pose_errors.csv",
    } <= names


def test_metrics_schema_is_stable(solved):
    _, out = solved
    m = json.loads((out / "sequential" / "metrics.json").read_text())
    assert set(m) == set(METRICS_SCHEMA)
    for key, subkeys in METRICS_SCHEMA.items():
        assert set(subkeys) <= set(m[key] if isinstance(m[key], dict) else {}), key
    for axis in ("lateral", "vertical", "axial", "norm"):
        assert set(m["checkpoint_error_mm"][axis]) == {"mean", "std", "max"}
    assert m["method"] == "sequential" and m["variant"] == "stab"
    assert m["schema_version"] == 1 and m["checkpoint_error_mm"]["n_sections"] >= 1
    assert set(m["direction_angle_deg"]["by_variant"]) == {"raw", "stab"}
    assert len(m["cycle_rotation_error_deg"]) == 2 and len(m["joints"]) == 1


def test_graph_writes_marginals_and_their_consistency(solved):
    _, out = solved
    sol = load_solution(out / "graph")
    assert sol.covariances is not None and sol.covariances.shape == (sol.frames.size, 6, 6)
    assert np.all(np.linalg.eigvalsh(sol.covariances) > 0)
    m = json.loads((out / "graph" / "metrics.json").read_text())
    assert m["nees"]["n"] == sol.frames.size and m["nees"]["mean"] > 0
    assert m["nees"]["dof"] == 6
    none = json.loads((out / "none" / "metrics.json").read_text())
    assert none["nees"]["n"] == 0 and none["nees"]["mean"] is None


def test_tum_equals_the_npz_poses_and_the_survey_clock(solved):
    root, out = solved
    sol = load_solution(out / "none")
    t, T = read_tum(out / "none" / "poses.tum")
    assert np.allclose(t, load_survey(root).frames.time[sol.frames], atol=1e-6)
    # the TUM poses are in the exports' tunnel frame: E <- Q_1 (poses.npz `eTq`) of the NPZ's
    with np.load(out / "none" / "poses.npz") as z:
        eTq = z["eTq"]
    assert np.allclose(T, np.einsum("ij,kjl->kil", eTq, sol.poses), atol=1e-8)


def test_ply_cloud_reads_back_with_open3d(solved):
    import open3d as o3d

    _, out = solved
    path = out / "none" / "cloud.ply"
    ours = read_ply(path)
    pc = o3d.io.read_point_cloud(str(path))
    xyz = np.asarray(pc.points)
    assert xyz.shape[0] == ours.shape[0] > 1000
    assert np.allclose(xyz, np.stack([ours["x"], ours["y"], ours["z"]], axis=1), atol=1e-6)
    assert set(np.unique(ours["cycle"])) == {1, 2}


def test_none_errors_are_its_registrations_and_the_joint(solved):
    """Chaining (eq. 1, 3) on the committed sample (0.3 px noise, 0.1 % focal error, hover
    drift) adds nothing to the errors of its registrations but the joint's.

    delta_f = (true Q_c <- P_f)^-1 (registered Q_c <- P_f), Q_c the registration camera at the
    cycle's first frame (so delta_f holds the registration error and the hover drift since).
    The evaluation maps through the true Q_1, so a cycle-1 section errs by |t_delta_f|
    exactly. The joint's sections a, b are taken as one pose; with H = P_b <- P_a (the true
    hold, not exactly still) Q_1 <- Q_2 errs by Delta = H delta_a delta_b^-1 seen from P_b, so
    the joint's rotation error is Delta's, and a cycle-2 section at y_f (in P_b) errs by at
    most |t_delta_f| + 2 sin(|Delta| / 2) |y_f| + |t_Delta| (triangle inequality)."""
    from tunnelgraph.stages import load_inputs

    root, out = solved
    inputs = load_inputs(root)
    t, data = inputs.truth, inputs.data
    m = json.loads((out / "none" / "metrics.json").read_text())
    ref = np.zeros(t.wTp.shape[0], np.int64)
    for c in data.cycles:
        ref[c.first_frame : c.last_frame + 1] = c.first_frame
    delta = geo.invert_pose(geo.invert_pose(t.wTq[ref]) @ t.wTp) @ data.raw.qTp
    a, b = m["joints"][0]["frames"]
    Delta = geo.invert_pose(t.wTp[b]) @ t.wTp[a] @ delta[a] @ geo.invert_pose(delta[b])
    theta = geo.rotation_angle(Delta[:3, :3])
    assert m["joints"][0]["joint_rotation_error_deg"] == pytest.approx(np.degrees(theta), abs=1e-9)
    pe = np.genfromtxt(out / "none" / "pose_errors.csv", delimiter=",", names=True)
    frames = pe["frame"].astype(np.int64)
    own = np.linalg.norm(delta[frames, :3, 3], axis=1) * 1e3
    in2 = frames >= b
    # CSV values have 6 decimals (mm, deg)
    np.testing.assert_allclose(pe["translation_mm"][~in2], own[~in2], atol=1e-5)
    rot1 = [np.degrees(geo.rotation_angle(d[:3, :3])) for d in delta[frames[~in2]]]
    np.testing.assert_allclose(pe["rotation_deg"][~in2], rot1, atol=1e-5)
    y = (geo.invert_pose(t.wTp[b]) @ t.wTp[frames[in2]])[:, :3, 3]
    joint = 2 * np.sin(theta / 2) * np.linalg.norm(y, axis=1) + np.linalg.norm(Delta[:3, 3])
    assert np.all(pe["translation_mm"][in2] <= own[in2] + joint * 1e3 + 1e-5)


def test_graph_is_closer_to_the_truth_than_chaining_on_the_sample(solved):
    """The joint graph's purpose (README, "The joint graph"): on the sample its poses and its
    merged cloud are closer to the truth than chaining's."""
    _, out = solved
    none, graph = (json.loads((out / k / "metrics.json").read_text()) for k in ("none", "graph"))
    assert graph["pose_error_mm"]["rms"] < none["pose_error_mm"]["rms"]
    assert graph["cloud_to_surface_mm"]["p95"] < none["cloud_to_surface_mm"]["p95"]


def test_evaluate_verb_reproduces_the_solve_metrics(solved, tmp_path):
    import shutil

    root, out = solved
    copy = tmp_path / "copy"
    shutil.copytree(out / "sequential", copy)
    (copy / "metrics.json").unlink()
    assert main(["evaluate", "--survey", str(root), "--result", str(copy)]) == 0
    a = json.loads((out / "sequential" / "metrics.json").read_text())
    b = json.loads((copy / "metrics.json").read_text())
    assert a["checkpoint_error_mm"] == b["checkpoint_error_mm"]
    assert a["pose_error_mm"] == b["pose_error_mm"]
    assert a["joints"] == b["joints"]


def test_bad_inputs_exit_2_with_one_line(solved, tmp_path, capsys):
    root, out = solved
    cfg = tmp_path / "c.yaml"
    cfg.write_text("{}\n")
    # existing result without --force
    args = ["solve", str(cfg), "--survey", str(root), "--method", "none", "--out"]
    assert main([*args, str(out / "none")]) == 2
    assert "--force" in capsys.readouterr().err
    # a survey without front-end measurements
    import shutil

    bare = tmp_path / "bare"
    shutil.copytree(root, bare, ignore=shutil.ignore_patterns("frontend"))
    assert main([*args[:3], str(bare), *args[4:], str(tmp_path / "r")]) == 2
    assert "run `tunnelgraph frontend`" in capsys.readouterr().err
    # a corrupt solution
    bad = tmp_path / "bad"
    shutil.copytree(out / "none", bad)
    (bad / "poses.npz").write_bytes(b"not a zip")
    assert main(["evaluate", "--survey", str(root), "--result", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "poses.npz" in err and err.count("\n") == 1
    # a bad config key
    cfg.write_text("solve: {sequential: {pose_ajustment: false}}\n")
    assert main([*args, str(tmp_path / "r2")]) == 2
    assert "solve.sequential.pose_ajustment" in capsys.readouterr().err


def test_a_resolve_without_cloud_leaves_no_stale_cloud(solved, tmp_path):
    import shutil

    root, out = solved
    copy = tmp_path / "none"
    shutil.copytree(out / "none", copy)
    assert (copy / "cloud.ply").exists() and (copy / "cloud.las").exists()
    cfg = tmp_path / "c.yaml"
    cfg.write_text("solve: {output: {cloud: false}}\n")
    args = ["solve", str(cfg), "--survey", str(root), "--method", "none", "--out", str(copy)]
    assert main([*args, "--force"]) == 0
    assert not (copy / "cloud.ply").exists() and not (copy / "cloud.las").exists()
