"""tools/bench_generalization.py's survey key: what decides whether --reuse keeps a survey."""

from __future__ import annotations

from conftest import TEST_DATA, tool_fixture

PROFILE = TEST_DATA / "tunnel_profiles" / "maoliling_design_first_lining.txt"


tool = tool_fixture("bench_generalization")


def _cfg(path, seed=101):
    from tunnelgraph.config import parse_config

    profile = {"kind": "polyline", "path": str(path)}
    return parse_config({"simulation": {"seed": seed, "tunnel": {"profile": profile}}})


def test_a_profile_is_keyed_by_its_content_not_its_path(tool, tmp_path):
    """The same profile file in another checkout (a snapshot) keeps the key; another profile,
    or another seed, changes it."""
    a, b = tmp_path / "a" / PROFILE.name, tmp_path / "b" / PROFILE.name
    for p in (a, b):
        p.parent.mkdir()
        p.write_bytes(PROFILE.read_bytes())
    assert tool.survey_key(_cfg(a)) == tool.survey_key(_cfg(b))
    b.write_bytes(PROFILE.read_bytes() + b"\n# edited\n")
    assert tool.survey_key(_cfg(a)) != tool.survey_key(_cfg(b))
    assert tool.survey_key(_cfg(a)) != tool.survey_key(_cfg(a, seed=102))
