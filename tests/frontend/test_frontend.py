"""The whole front-end on the committed sample survey: CLI = library, determinism, files."""

import numpy as np
import pytest
import yaml

from tunnelgraph import geometry as geo
from tunnelgraph.cli import main
from tunnelgraph.config import Config
from tunnelgraph.errors import SurveyFormatError
from tunnelgraph.frontend.run import run_frontend, settings_from_config
from tunnelgraph.io.measurements import direction_windows, load_measurement_arrays, load_results
from tunnelgraph.io.survey import load_survey, load_truth
from tunnelgraph.records import STATUS_CODES


@pytest.fixture(scope="module")
def measured(sample_measured):
    return sample_measured


@pytest.mark.slow  # the sample survey's front-end (sample_measured, ~20 s)
def test_outputs_exist_and_load(measured):
    assert (measured / "frontend" / "summary.yaml").is_file()
    assert (measured / "frontend" / "config.resolved.yaml").is_file()
    raw, stab = load_results(measured)
    n = load_survey(measured).frames.n
    assert raw.qTp.shape == (n, 4, 4) and stab is not None
    z = load_measurement_arrays(measured)
    assert set(z["status_names"]) == set(STATUS_CODES)
    wins = direction_windows(z, "stab")
    assert len(wins) == 2 * 2  # begin and end of both cycles
    assert {"tel_measurement_rel_T", "tel_registration_height"} <= set(z)


@pytest.mark.slow  # the sample survey's front-end (sample_measured, ~20 s)
def test_registrations_are_mostly_good_and_near_the_truth(measured):
    """The registrations' errors on the sample are those its calibration error implies.

    The sample is simulated with a fisheye focal error eps (its resolved config; the default
    `FisheyeErrorConfig.focal_rel` is 0.1 %) and a laser-plane offset error. A ring point at
    radius rho in the laser plane z = z0 of P lies at theta = atan(rho / z0) off the optical
    axis; reading its pixel with focal f (1 + eps) gives theta (1 - eps), i.e. rho shrinks by
    2 eps theta / sin(2 theta) (1.3 % on the walls: the grazing ray magnifies it). A ring
    scaled by s registers with P at s times its true position in Q (a projection is invariant
    to scaling about Q's origin), so the error along the line of sight is (s - 1) |t|, s the
    ring's rho^2-weighted scale; the plane-offset error scales the ring by up to
    offset_err / z0 either way.

    The simulator's residual errors (truth.yaml `residual_errors`) add, to first order: a k1
    error dk1 moves theta by -dk1 theta^3 (a scale like eps's); the laser cone c moves the sheet
    by rho tan c at radius rho (like an offset error); the registration camera's focal error
    df scales the range by df, its k1 error dk1_q by up to dk1_q r^2 at the ring's largest
    normalised image radius r. Principal-point and mounting errors and the jitter do not
    change the scale (first order) or Q <- P.
    """
    import yaml

    raw, _ = load_results(measured)
    s, t = load_survey(measured), load_truth(measured)
    lit = s.frames.laser_on
    assert raw.ok[lit].mean() > 0.85
    assert np.all(~raw.ok[~lit])  # no pose without laser light
    ok = np.flatnonzero(raw.ok)
    true = geo.invert_pose(t.wTq[ok]) @ t.wTp[ok]  # Q <- P at each frame
    sim = yaml.safe_load((measured / "ground_truth" / "config.resolved.yaml").read_text())
    err = sim["simulation"]["calibration_error"]
    eps, off = err["measurement"]["focal_rel"], err["laser"]["offset_m"]
    res = t.residual_errors
    dk1, cone = res["fisheye_k1"], np.deg2rad(res["laser_cone_deg"])
    z0 = t.laser.offset
    scale, sheet = [], []
    for f in ok:  # rho^2-weighted relative scale of each measured ring
        p = raw.section(f).astype(np.float64)
        rho = np.hypot(p[:, 0], p[:, 1])
        th = np.arctan2(rho, p[:, 2])
        dth = -eps * th - dk1 * th**3
        scale.append(np.sum(2 * dth / np.sin(2 * th) * rho**2) / np.sum(rho**2))
        sheet.append(np.max(rho) * abs(np.tan(cone)))
    scale = np.asarray(scale) + res["registration_focal_rel"]
    rng = np.linalg.norm(true[:, :3, 3], axis=1)
    los = true[:, :3, 3] / rng[:, None]
    along = np.einsum("ki,ki->k", raw.qTp[ok][:, :3, 3] - true[:, :3, 3], los) / rng
    # the noise: the registrations' own sigma along the line of sight, over sqrt(frames)
    sig = np.sqrt(np.einsum("ki,kij,kj->k", los, raw.qTp_cov[ok][:, 3:, 3:], los)) / rng
    noise = 3 * np.median(sig) / np.sqrt(ok.size)
    cam = s.registration_camera
    r_img = np.hypot(0.5 * cam.width / cam.fx, 0.5 * cam.height / cam.fy)
    either = (off + np.median(sheet)) / z0 + abs(res["registration_k1"]) * r_img**2 + noise
    lo, hi = np.median(scale) - either, np.median(scale) + either
    assert lo <= np.median(along) <= hi
    # the rotation: a ring 7-13 m away fixes its roll about the line of sight to first order
    # (the image turns), a tilt across it only through perspective, so roll errors are smaller
    d = geo.invert_pose(true) @ raw.qTp[ok]  # P_true <- P_est
    w = np.einsum("kij,kj->ki", true[:, :3, :3], geo.log_so3(d[:, :3, :3]))  # in Q, rad
    comp = np.einsum("ki,ki->k", w, los)
    roll, tilt = np.abs(comp), np.linalg.norm(w - comp[:, None] * los, axis=1)
    assert np.median(roll) < np.median(tilt)


@pytest.mark.slow  # sample_measured (~20 s) and a second front-end run
def test_library_equals_cli_and_workers_do_not_matter(measured):
    survey = load_survey(measured)
    cfg = Config().frontend.model_copy(update={"workers": 1})
    settings = settings_from_config(cfg)
    m = run_frontend(survey, settings)
    raw, stab = load_results(measured)
    assert np.array_equal(m.raw.status, raw.status)
    assert np.allclose(m.raw.qTp, raw.qTp, atol=0, rtol=0, equal_nan=True)
    assert np.allclose(m.stab.qTp, stab.qTp, atol=0, rtol=0, equal_nan=True)


@pytest.mark.slow  # the sample survey's front-end (sample_measured, ~20 s)
def test_refuses_to_overwrite(measured, tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("{}\n")
    assert main(["frontend", str(cfg), "--survey", str(measured), "-q"]) == 2


def test_missing_survey_is_a_clear_error(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("{}\n")
    assert main(["frontend", str(cfg), "--survey", str(tmp_path / "nope"), "-q"]) == 2
    assert main(["frontend", str(cfg), "-q"]) == 2


def test_section_1_is_the_registration_cameras_first_recorded_frame():
    """A registration camera that starts recording late (real recordings; the media path's
    first measurement frames then have no registration frame): each cycle's landmark reference
    is the first frame that camera recorded, so the cycle is still stabilised from there
    (before, no pair in the cycle's first frame left the whole cycle unstabilised)."""
    from tunnelgraph.frontend.landmarks import observations_from_survey
    from tunnelgraph.frontend.run import _stabilization, registration_rays
    from tunnelgraph.records import LandmarkObservations

    from conftest import ROOT

    survey = load_survey(ROOT / "datasets" / "sample_tiny")
    settings = settings_from_config(Config().frontend)
    f = survey.frames
    rays = registration_rays(survey)
    obs = observations_from_survey(f.lm_frame, f.lm_id, f.lm_corners, f.time)
    c1 = survey.cycles[0]
    _, ok_all, _, _ = _stabilization(survey, rays, obs, settings)
    assert ok_all[c1.first_frame : c1.last_frame + 1].mean() > 0.8
    late = 10  # frames the registration camera misses at the start
    cut = [np.zeros((0, 2)) if i < late else r for i, r in enumerate(rays)]
    keep = np.asarray(obs.frame) >= late
    obs_late = LandmarkObservations(
        obs.frame[keep], obs.id[keep], obs.corners[keep], obs.time[keep]
    )
    _, ok, s_r, _ = _stabilization(survey, cut, obs_late, settings)
    assert not ok[:late].any()
    assert ok[late : c1.last_frame + 1].mean() > 0.8
    assert s_r[late] == pytest.approx(1.0)  # the new reference


@pytest.mark.slow  # the sample survey's front-end (sample_measured, ~20 s)
def test_a_horseshoe_ring_leaves_no_direction_free_and_a_bad_free_array_is_named(
    measured, tmp_path
):
    """The sample's horseshoe profile observes its roll: no registration holds it (the held
    ones are the circular lining's, tests/frontend/test_registration.py); the per-frame free
    directions are stored and a wrong shape is one clear error naming the file and array."""
    raw, stab = load_results(measured)
    assert raw.qTp_free is not None and raw.qTp_free.shape == (raw.qTp.shape[0], 6)
    assert not np.any(raw.qTp_free) and stab is not None and not np.any(stab.qTp_free)
    summary = yaml.safe_load((measured / "frontend" / "summary.yaml").read_text())
    assert summary["roll_held"] == {"raw": 0, "stab": 0}
    z = load_measurement_arrays(measured)
    z["raw_qTp_free"] = z["raw_qTp_free"][:, :3]
    (tmp_path / "frontend").mkdir()
    np.savez(tmp_path / "frontend" / "measurements.npz", **z)
    with pytest.raises(SurveyFormatError, match=r"measurements.npz: raw_qTp_free: shape"):
        load_results(tmp_path)
