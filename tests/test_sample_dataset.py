"""The committed sample survey is exactly what the simulator makes from configs/sim/tiny.yaml."""

import io
from pathlib import Path

import numpy as np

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
        if rel.endswith(".npz") and new[rel] != old[rel]:
            same_arrays(rel, new[rel], old[rel])
            continue
        assert new[rel] == old[rel], f"{rel} differs; if intended, regenerate with `{REGEN}`"


def same_arrays(rel: str, new: bytes, old: bytes) -> None:
    """An .npz whose bytes differ holds the same arrays: the same names, dtypes and shapes,
    integers exactly, floats to 1e-12 of their magnitude (numpy's elementary functions round
    differently between releases: under numpy 2.4.6 the true registration poses moved by
    7e-18; a change of the simulator moves them by far more)."""
    a, b = np.load(io.BytesIO(new)), np.load(io.BytesIO(old))
    assert sorted(a.files) == sorted(b.files), f"{rel}: arrays differ; regenerate with `{REGEN}`"
    for k in b.files:
        x, y = a[k], b[k]
        assert (x.dtype, x.shape) == (y.dtype, y.shape), f"{rel}[{k}] differs; `{REGEN}`"
        if np.issubdtype(y.dtype, np.floating):
            tol = 1e-12 * max(1.0, float(np.nanmax(np.abs(y), initial=0.0)))
            ok = (
                np.array_equal(np.isnan(x), np.isnan(y))
                and np.nanmax(np.abs(x - y), initial=0.0) <= tol
            )
            assert ok, f"{rel}[{k}] differs beyond rounding; if intended, `{REGEN}`"
        else:
            assert np.array_equal(x, y), f"{rel}[{k}] differs; if intended, `{REGEN}`"
