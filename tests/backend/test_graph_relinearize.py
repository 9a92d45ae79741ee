"""The relinearised fisheye calibration (`relinearize.py`): the outer passes' loop on a
made-up graph whose first-order step overshoots, the last pass expressed in the survey
camera's terms, the graph's prior on the total correction, and the CLI path on the sample."""

from dataclasses import replace

import numpy as np
import pytest

from tunnelgraph import geometry as geo
from tunnelgraph.cameras import FisheyeCamera, compose_fisheye, fisheye_with, invert_fisheye
from tunnelgraph.config import RelinearizeConfig
from tunnelgraph.records import (
    FISHEYE_KEYS,
    Calibration,
    CycleInfo,
    LaserPlane,
    Solution,
    SolveInput,
)
from tunnelgraph.relinearize import correction_sigma, finish, relinearize

C_STAR = np.array([-0.001, 0.4, -0.6, 0.0012])  # the correction the fake survey wants
PRIOR = (0.003, 2.0, 2.0, 0.003)


def solution(c, sigma=None) -> Solution:
    info = {}
    if sigma is not None:
        info["calibration_sigma"] = {
            "fisheye_correction": dict(zip(FISHEYE_KEYS, sigma, strict=True))
        }
    eye = np.eye(4)[None]
    cal = Calibration(fisheye=tuple(float(x) for x in c))
    return Solution("graph", np.array([0]), eye, eye, info=info, calibration=cal)


def camera() -> FisheyeCamera:
    return FisheyeCamera(2880, 2880, 698.5, 698.5, 1439.5, 1439.5, (0.012, -0.0025, 0.0, 0.0))


def fake_graph(gain: float, calls: list):
    """A pass's solve on a made-up survey: about the linearisation point l it estimates the
    correction gain x (C_STAR - l) (gain 1: an exact Gauss-Newton step; above 1: the grazing
    rays' overshoot)."""

    def run_pass(lin):
        calls.append(np.array(lin))
        step = gain * (C_STAR - lin)
        return SolveInput(None, None, {}, ()), solution(step, sigma=np.array(PRIOR) / 10)

    return run_pass


def test_damped_passes_converge_where_the_full_step_oscillates():
    """With a step that overshoots 2x, the undamped passes jump between 0 and 2 c*; halving
    the step lands on c* and stops once the correction is below the tolerance."""
    sol0 = solution(2 * C_STAR, np.array(PRIOR) / 10)
    calls: list = []
    cfg = RelinearizeConfig(passes=3, damping=0.5, tolerance=0.1)
    _, last, passes = relinearize(
        SolveInput(None, None, {}, ()), sol0, fake_graph(2.0, calls), cfg, PRIOR
    )
    assert len(calls) == 1  # pass 1 already sits on c*; its correction is 0 and ends the loop
    np.testing.assert_allclose(calls[0], C_STAR, atol=1e-15)
    np.testing.assert_allclose(
        compose_fisheye(passes[-1].linearization, passes[-1].correction), C_STAR, atol=1e-6
    )
    assert passes[-1].step_sigmas < 0.1 and len(passes) == 2
    calls.clear()
    full = RelinearizeConfig(passes=3, damping=1.0, tolerance=0.1)
    _, _, osc = relinearize(
        SolveInput(None, None, {}, ()), sol0, fake_graph(2.0, calls), full, PRIOR
    )
    assert len(calls) == 3  # never converges: it runs every pass
    totals = [compose_fisheye(p.linearization, p.correction) for p in osc]
    assert min(np.abs(t - C_STAR).max() for t in totals) > 0.5 * np.abs(C_STAR).max()


def test_no_pass_runs_when_the_first_solve_has_converged():
    calls: list = []
    sol0 = solution(np.array(PRIOR) * 0.005, np.array(PRIOR))  # 0.005 sigma
    cfg = RelinearizeConfig(passes=2)
    data = SolveInput(None, None, {}, ())
    out, last, passes = relinearize(data, sol0, fake_graph(1.0, calls), cfg, PRIOR)
    assert calls == [] and len(passes) == 1 and last is sol0 and out is data


def test_the_sigma_is_the_marginal_and_the_prior_without_one():
    np.testing.assert_allclose(
        correction_sigma(solution(C_STAR, [1, 2, 3, 4]), PRIOR), [1, 2, 3, 4]
    )
    np.testing.assert_allclose(correction_sigma(solution(C_STAR), PRIOR), PRIOR)
    np.testing.assert_allclose(correction_sigma(solution(C_STAR, [1, np.nan, 3, 4]), PRIOR), PRIOR)


def ring_input(cam: FisheyeCamera, laser: LaserPlane) -> SolveInput:
    """A one-frame input whose ring `cam` triangulated on `laser` (its far parts grazing)."""
    from test_sequential import result

    phi = np.linspace(-np.pi, np.pi, 60, endpoint=False)
    r = 3.0 + 0.8 * np.cos(2 * phi)
    p = np.stack([r * np.cos(phi), r * np.sin(phi), np.full_like(phi, laser.offset)], axis=1)
    res = result(np.eye(4)[None], p)
    return SolveInput(res, None, {}, (CycleInfo(1, 0, 0),), camera=cam, laser=laser)


def test_the_last_pass_reads_as_a_plain_solve_in_the_survey_camera():
    """`finish`: the sections the last pass's camera triangulated, re-expressed through the
    survey's camera, and corrected by the composed total, are the ones the pass's own camera
    and correction give; the prior offset is dropped and the record kept."""
    from tunnelgraph.backend.graph.solve import calibrated_sections

    cam, laser = camera(), LaserPlane(np.array([0.0, 0.0, 1.0]), 0.45)
    lin, c = np.array([-0.002, 0.5, -1.0, 0.0015]), np.array([0.0008, -0.2, 0.3, -0.0004])
    pass_cam = fisheye_with(cam, lin)
    data = replace(ring_input(pass_cam, laser), fisheye_prior=invert_fisheye(lin))
    B = geo.make_pose(geo.exp_so3([0.01, -0.02, 0.0]), [0.0, 0.0, 0.0])
    sol = replace(solution(c), calibration=Calibration(B, 0.99, {}, tuple(c)))
    passes = relinearize(
        data, solution(lin / 0.5, PRIOR), lambda _: (data, sol), RelinearizeConfig(passes=1), PRIOR
    )[2]
    np.testing.assert_allclose(passes[1].linearization, lin, atol=1e-15)
    original = ring_input(cam, laser)
    out, final = finish(data, sol, passes, cam, RelinearizeConfig(passes=1), original)
    np.testing.assert_allclose(final.calibration.fisheye, compose_fisheye(lin, c), atol=1e-15)
    assert out.camera is cam and out.fisheye_prior is None
    want = calibrated_sections(data.raw, sol.calibration, pass_cam, laser).p_y.astype(float)
    got = calibrated_sections(out.raw, final.calibration, cam, laser).p_y.astype(float)
    np.testing.assert_allclose(got, want, atol=2e-5)  # float32 points, 3-4 m
    assert np.abs(out.raw.p_y - data.raw.p_y).max() > 1e-3  # the points did move back
    assert final.info["relinearization"]["passes"][1]["linearization"][
        "focal_rel"
    ] == pytest.approx(lin[0])


def test_the_graph_prior_is_on_the_total_correction():
    """A pass's prior mean (`fisheye_prior`) is where the graph holds the correction when
    the prior is tight, and its pulls are taken from it."""
    from test_graph_fisheye import GRAPH, sensitivities
    from test_solve_gn import survey

    from tunnelgraph.backend.graph import solve_graph
    from tunnelgraph.backend.graph.solve import calibration_pulls
    from tunnelgraph.config import GraphConfig

    data, _ = survey(cycles=3, sections=6, seed=2)
    data = replace(data, res=replace(data.res, qTp_dcam=sensitivities(data.res.qTp)))
    tight = {
        **GRAPH,
        "fisheye": {
            "enabled": True,
            "sigma_focal": 1e-7,
            "sigma_principal_px": 1e-5,
            "sigma_k1": 1e-7,
        },
    }
    cfg = GraphConfig(**tight)
    mean = invert_fisheye([0.002, 0.5, -0.3, 0.001])
    sol = solve_graph(replace(data, fisheye_prior=mean), cfg)
    np.testing.assert_allclose(sol.calibration.fisheye, mean, rtol=1e-3, atol=1e-9)
    pulls = calibration_pulls(sol.calibration, GraphConfig(**GRAPH), mean)
    assert all(abs(pulls[f"fisheye_{k}"]) < 1e-2 for k in FISHEYE_KEYS)
    assert abs(calibration_pulls(sol.calibration, GraphConfig(**GRAPH))["fisheye_cx_px"]) > 0.2


@pytest.mark.slow
def test_solve_with_relinearised_passes_on_the_sample(sample_measured, tmp_path, caplog):
    """`tunnelgraph solve` with one relinearised pass on the sample: solution.yaml records
    both passes, its fisheye correction is the last pass's total, the second pass ran about
    half the first's correction, and the survey's own measurements are left as they were;
    with media the passes run on the pixels the front-end extracted (frontend/media_frames.npz)
    and are skipped, with a warning, when those are missing."""
    import hashlib
    import logging
    import shutil

    import yaml

    from tunnelgraph.cli import main

    npz = sample_measured / "frontend" / "measurements.npz"
    before = hashlib.sha256(npz.read_bytes()).hexdigest()
    cfg = tmp_path / "c.yaml"
    cfg.write_text(
        "frontend: {workers: 1}\n"
        "solve: {graph: {calibration: {relinearize: {passes: 1, tolerance: 1.0e-6}}}}\n"
    )
    out = tmp_path / "r"
    args = ["solve", str(cfg), "--survey", str(sample_measured), "--method", "graph"]
    assert main([*args, "--out", str(out), "-q"]) == 0
    doc = yaml.safe_load((out / "solution.yaml").read_text())
    rec = doc["relinearization"]
    assert len(rec["passes"]) == 2 and rec["seconds"] > 0
    total = rec["passes"][-1]["total"]
    got = doc["fisheye_correction"]
    assert got == pytest.approx(total, abs=1e-12)
    first = rec["passes"][0]["correction"]
    assert rec["passes"][1]["linearization"]["focal_rel"] == pytest.approx(0.5 * first["focal_rel"])
    assert hashlib.sha256(npz.read_bytes()).hexdigest() == before
    # media input without the extracted pixels (a front-end run before session 38): the
    # passes are skipped with a warning naming the key, the solve goes on
    media = tmp_path / "m.yaml"
    media.write_text(
        "frontend: {workers: 1, media: {source: media}}\n"
        "solve: {graph: {calibration: {relinearize: {passes: 1, tolerance: 1.0e-6}}}}\n"
    )
    root = tmp_path / "copy"
    shutil.copytree(sample_measured, root)
    (root / "frontend" / "media.yaml").write_text("frames: {}\n")
    with caplog.at_level(logging.WARNING):
        args = ["solve", str(media), "--survey", str(root), "--method", "graph"]
        assert main([*args, "--out", str(tmp_path / "m"), "-q"]) == 0
    assert "solve.graph.calibration.relinearize: skipped" in caplog.text
    doc = yaml.safe_load((tmp_path / "m" / "solution.yaml").read_text())
    assert "relinearization" not in doc
    # with them (here: the sample's own pixels, as if extracted) the passes run on them, not
    # on frames.npz: blanking frames.npz's pixels changes nothing
    import numpy as np

    from tunnelgraph.io.atomic import npz_bytes

    with np.load(root / "frames.npz") as z:
        arrays = {k: z[k] for k in z.files}
    (root / "frontend" / "media_frames.npz").write_bytes(npz_bytes(arrays))
    blanked = tmp_path / "blanked"
    shutil.copytree(root, blanked)
    blank = dict(arrays, p_px=arrays["p_px"][:0], p_offsets=np.zeros_like(arrays["p_offsets"]))
    blank.pop("p_points", None)
    (blanked / "frames.npz").write_bytes(npz_bytes(blank))
    got = {}
    for name, r in (("intact", root), ("blanked", blanked)):
        caplog.clear()
        with caplog.at_level(logging.WARNING):
            args = ["solve", str(media), "--survey", str(r), "--method", "graph"]
            assert main([*args, "--out", str(tmp_path / name), "-q"]) == 0
        assert "relinearize: skipped" not in caplog.text
        doc = yaml.safe_load((tmp_path / name / "solution.yaml").read_text())
        assert len(doc["relinearization"]["passes"]) == 2
        got[name] = doc["fisheye_correction"]
    assert got["blanked"] == got["intact"]
