"""Mounting extrinsics in survey.yaml: the 4x4 form and translation + roll/pitch/yaw (degrees)."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from tunnelgraph.errors import SurveyFormatError
from tunnelgraph.io.survey import load_survey
from tunnelgraph.sim.simulate import body_T_cameras

from conftest import ROOT, SAMPLE, tiny

README = ROOT / "datasets" / "README.md"


def documented_example() -> dict:
    """The `extrinsics` block of datasets/README.md's mounting example, parsed."""
    text = README.read_text()
    m = re.search(
        r"```yaml\n(# survey\.yaml \(example; the simulator's default mounting.*?)```", text, re.S
    )
    assert m, "datasets/README.md: the mounting example block is missing"
    return yaml.safe_load(m.group(1))["extrinsics"]


def survey_with(tmp_path: Path, extrinsics: object) -> Path:
    root = tmp_path / "s"
    shutil.copytree(SAMPLE, root, ignore=shutil.ignore_patterns("ground_truth"))
    m = yaml.safe_load((root / "survey.yaml").read_text())
    m["extrinsics"] = extrinsics
    (root / "survey.yaml").write_text(yaml.safe_dump(m))
    return root


def test_documented_example_is_the_simulators_mounting(tmp_path: Path) -> None:
    ex = documented_example()
    s = load_survey(survey_with(tmp_path, ex))
    bTp, bTq = body_T_cameras(tiny())
    np.testing.assert_allclose(s.bTp, bTp, atol=1e-12)
    np.testing.assert_allclose(s.bTq, bTq, atol=1e-12)
    # the 4x4 form of the same survey gives the same poses
    four = load_survey(SAMPLE)
    np.testing.assert_allclose(s.bTp, four.bTp, atol=1e-12)
    np.testing.assert_allclose(s.bTq, four.bTq, atol=1e-12)


def test_rpy_convention_maps_camera_axes_to_body_axes(tmp_path: Path) -> None:
    """R = Rz(yaw) Ry(pitch) Rx(roll) takes camera axes to FRD body axes: [90, 0, 90] looks
    ahead (camera z -> body x, x -> body y, y -> body z); [0, 0, 0] looks down, image x forward;
    [90 + 10, 0, 90] looks ahead, tilted 10 deg up (optical axis gains a -z, i.e. up,
    component)."""
    cases = {
        (90.0, 0.0, 90.0): np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0]], dtype=float),
        (0.0, 0.0, 0.0): np.eye(3),
    }
    for rpy, R in cases.items():
        ex = {
            "bTp": {"translation_m": [0.3, -0.1, 0.2], "rpy_deg": list(rpy)},
            "bTq": {"translation_m": [0, 0, 0], "rpy_deg": [90, 0, 90]},
        }
        s = load_survey(survey_with(tmp_path / str(rpy), ex))
        np.testing.assert_allclose(s.bTp[:3, :3], R, atol=1e-12)
        np.testing.assert_allclose(s.bTp[:3, 3], [0.3, -0.1, 0.2])
    ex["bTp"] = {"translation_m": [0, 0, 0], "rpy_deg": [100, 0, 90]}
    s = load_survey(survey_with(tmp_path / "up", ex))
    axis = s.bTp[:3, 2]  # the optical axis in the body frame
    np.testing.assert_allclose(
        axis, [np.cos(np.deg2rad(10)), 0, -np.sin(np.deg2rad(10))], atol=1e-12
    )


GOOD = {"translation_m": [0.1, 0.0, 0.05], "rpy_deg": [90, 0, 90]}


@pytest.mark.parametrize(
    ("bTp", "key", "what"),
    [
        (
            {"translation_m": [0.1, 0.0], "rpy_deg": [90, 0, 90]},
            "extrinsics.bTp.translation_m",
            "3 finite",
        ),
        (
            {"translation_m": [0.1, 0, 0], "rpy_deg": [90, "up", 90]},
            "extrinsics.bTp.rpy_deg",
            "expected 3 numbers",
        ),
        (
            {"translation_m": [0.1, 0, 0], "rpy_deg": [90, float("nan"), 90]},
            "extrinsics.bTp.rpy_deg",
            "3 finite",
        ),
        ({"translation_m": [0.1, 0, 0], "rpy_deg": [90, 0, 720]}, "extrinsics.bTp.rpy_deg", "360"),
        ({"translation_m": [0.1, 0, 0]}, "extrinsics.bTp.rpy_deg", "missing"),
        ({**GOOD, "rpy_rad": [1, 2, 3]}, "extrinsics.bTp.rpy_rad", "unknown key"),
        (
            [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1.1, 0], [0, 0, 0, 1]],
            "extrinsics.bTp",
            "proper rotation",
        ),
        ([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]], "extrinsics.bTp", "4x4"),
        ("forward", "extrinsics.bTp", "expected a list"),
    ],
)
def test_bad_mounting_is_one_line_naming_file_and_key(
    tmp_path: Path, bTp, key: str, what: str
) -> None:
    root = survey_with(tmp_path, {"bTp": bTp, "bTq": GOOD})
    with pytest.raises(SurveyFormatError) as err:
        load_survey(root)
    msg = str(err.value)
    assert "\n" not in msg
    assert msg.startswith(f"{root / 'survey.yaml'}: {key}: ") and what in msg
