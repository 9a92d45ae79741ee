"""Shared fixtures: project paths, the vendored real-data folder, cached tiny simulations."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
TEST_DATA = Path(__file__).resolve().parent / "data"


def shared_file(*parts: str) -> Path:
    """A vendored third-party file of tests/data (licences: tests/data/README.md).

    The files are committed with the tests, so a missing one is a broken checkout: the test
    fails with a clear message instead of being skipped."""
    p = TEST_DATA.joinpath(*parts)
    if not p.is_file():
        pytest.fail(
            f"vendored test data missing: {p} (it is committed under tests/data/; "
            "see tests/data/README.md)",
            pytrace=False,
        )
    return p


def load_module(path: Path, name: str):
    """Import the Python file `path` (a tool or a test helper outside a package) as module
    `name`, registered in sys.modules so that its dataclasses can look their module up."""
    import importlib.util
    import sys

    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def tool_fixture(name: str):  # type: ignore[no-untyped-def]
    """A module-scoped pytest fixture giving tools/`name`.py as a module (`load_module`),
    unregistered again after the module's tests: `tool = tool_fixture("diag_axial")`."""
    import sys

    import pytest

    @pytest.fixture(scope="module")
    def tool():  # type: ignore[no-untyped-def]
        yield load_module(ROOT / "tools" / f"{name}.py", name)
        sys.modules.pop(name, None)

    return tool


def merge(a, b):
    """a updated recursively with b (dicts merged key by key)."""
    out = dict(a)
    for k, v in b.items():
        out[k] = merge(out.get(k, {}), v) if isinstance(v, dict) else v
    return out


def tiny(**over):
    """The simulation config of configs/sim/tiny.yaml with `over` merged in."""
    from tunnelgraph.config import parse_config

    data = yaml.safe_load((ROOT / "configs/sim/tiny.yaml").read_text())
    return parse_config(merge(data, {"simulation": over})).simulation


# tiny() overrides for a noise-free survey (shared by test_simulate, test_lightsection and
# test_registration)
NOISE_FREE = dict(
    measurement_camera={"pixel_noise_px": 0.0, "spurious_fraction": 0.0, "body_occlusion": []},
    registration_camera={
        "pixel_noise_px": 0.0,
        "spurious_fraction": 0.0,
        "occlusion": {"arcs_per_frame": 0.0},
    },
    calibration_error={
        "measurement": {"focal_rel": 0.0},
        "laser": {"offset_m": 0.0, "tilt_x_deg": 0.0, "tilt_y_deg": 0.0},
        "residual": {"enabled": False},
    },
    landmarks={"corner_noise_px": 0.0, "detection_rate": 1.0},
)


@pytest.fixture(scope="session")
def tiny_config():
    from tunnelgraph.config import load_config

    return load_config(ROOT / "configs" / "sim" / "tiny.yaml")


@pytest.fixture(scope="session")
def tiny_sim(tiny_config):
    from tunnelgraph.sim.simulate import simulate

    return simulate(tiny_config.simulation, name="tiny")


SAMPLE = ROOT / "datasets" / "sample_tiny"
TINY_RENDERED = ROOT / "configs" / "sim" / "tiny_rendered.yaml"


@pytest.fixture(scope="session")
def rendered_tiny(tmp_path_factory):
    """The tiny survey with both cameras' frames rendered (configs/sim/tiny_rendered.yaml, its
    own seed; ~35 s), simulated once per session through the CLI; treat it as read-only."""
    from tunnelgraph.cli import main

    sim = tmp_path_factory.mktemp("rendered_tiny") / "sim"
    assert main(["simulate", str(TINY_RENDERED), "--out", str(sim), "--workers", "1", "-q"]) == 0
    return sim


@pytest.fixture(scope="session")
def sample_measured(tmp_path_factory):
    """A copy of the committed sample survey with front-end measurements (CLI, 2 workers)."""
    import shutil

    from tunnelgraph.cli import main

    root = tmp_path_factory.mktemp("fe") / "survey"
    shutil.copytree(SAMPLE, root)
    cfg = tmp_path_factory.mktemp("cfg") / "c.yaml"
    cfg.write_text("frontend: {workers: 2}\n")
    assert main(["frontend", str(cfg), "--survey", str(root), "-q"]) == 0
    return root


@pytest.fixture(scope="session")
def tiny_noise_free():
    """(config, simulation) of tiny.yaml with NOISE_FREE: no pixel noise, spurious pixels or
    calibration error (used read-only by test_simulate and test_lightsection)."""
    from tunnelgraph.sim.simulate import simulate

    cfg = tiny(**NOISE_FREE)
    return cfg, simulate(cfg)


@pytest.fixture(scope="session", autouse=True)
def _relinearize_only_when_asked():
    """The suite's surveys are 3 m long: too short to observe the measurement fisheye (on the
    sample the relinearised passes move its focal away from the truth, session 35), and each
    pass costs a front-end run. So a test's graph solve runs the passes of
    `solve.graph.calibration.relinearize` only when its config sets `passes` itself
    (tests/backend/test_graph_relinearize.py does); the shipped default (2) is not run by the
    other tests. Session-scoped, so that module- and session-scoped fixtures (a `run` shared
    by a module's tests) solve as their tests do. Solves in a subprocess are not affected."""
    import tunnelgraph.stages as stages

    real = stages.relinearizable

    def relinearizable(cfg, root):  # type: ignore[no-untyped-def]
        if "passes" not in cfg.solve.graph.calibration.relinearize.model_fields_set:
            return False
        return real(cfg, root)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(stages, "relinearizable", relinearizable)
        yield
