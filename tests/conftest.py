"""Shared fixtures: project paths, the shared real-data folder, a cached tiny simulation."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"


def shared_file(*parts: str) -> Path:
    """A file of ../shared/data, or skip the test with a clear reason when it is absent."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.is_file():
        pytest.skip(f"real third-party data not available: {p} (see ../shared/data/README.md)")
    return p


@pytest.fixture(scope="session")
def tiny_config():
    from tunnelgraph.config import load_config

    return load_config(ROOT / "configs" / "sim" / "tiny.yaml")


@pytest.fixture(scope="session")
def tiny_sim(tiny_config):
    from tunnelgraph.simulate import simulate

    return simulate(tiny_config.simulation, name="tiny")


SAMPLE = ROOT / "datasets" / "sample_tiny"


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
