"""The whole front-end on the committed sample survey: CLI = library, determinism, files."""

import numpy as np
import pytest

from tunnelgraph import geometry as geo
from tunnelgraph.cli import main
from tunnelgraph.config import Config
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
    raw, _ = load_results(measured)
    s, t = load_survey(measured), load_truth(measured)
    lit = s.frames.laser_on
    assert raw.ok[lit].mean() > 0.85
    assert np.all(~raw.ok[~lit])  # no pose without laser light
    ok = raw.ok
    true = geo.invert_pose(t.wTq[ok]) @ t.wTp[ok]
    d = geo.invert_pose(true) @ raw.qTp[ok]
    rot = np.degrees(geo.rotation_angle(d[:, :3, :3]))
    # tiny: half-resolution images, 240 points per ring, 0.2 % focal error
    assert np.median(rot) < 2.0
    assert np.median(np.linalg.norm(d[:, :3, 3], axis=1)) < 0.15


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
