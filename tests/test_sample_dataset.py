"""The committed sample survey is exactly what the simulator makes from configs/sim/tiny.yaml."""

from pathlib import Path

from tunnelgraph.cli import main
from tunnelgraph.io.survey import load_survey, load_truth

from conftest import ROOT

SAMPLE = ROOT / "datasets" / "sample_tiny"
REGEN = "tunnelgraph simulate configs/sim/tiny.yaml --out datasets/sample_tiny --force"


def files(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
    }


def test_sample_loads():
    s = load_survey(SAMPLE)
    t = load_truth(SAMPLE)
    assert s.frames.n == t.wTp.shape[0] and len(s.cycles) == 2


def test_sample_regenerates_byte_for_byte(tmp_path):
    out = tmp_path / "sample_tiny"
    assert main(["simulate", str(ROOT / "configs/sim/tiny.yaml"), "--out", str(out), "-q"]) == 0
    new, old = files(out), files(SAMPLE)
    # The resolved config holds absolute paths only for path fields; tiny.yaml has none.
    assert sorted(new) == sorted(old), f"file lists differ; regenerate with `{REGEN}`"
    for rel in old:
        assert new[rel] == old[rel], f"{rel} differs; if intended, regenerate with `{REGEN}`"
